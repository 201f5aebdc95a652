"""The MJX predictor: roll the Panda's controller forward in MJX for an action chunk.

Notation (single sample; batch with `jax.vmap`):
  actions  (H, d)  action chunk, d >= 7, in the normaliser's input units; after
                   un-normalising, the first 7 dims are the scene's normalised actions
  state    a `jaxsafe.scenes.State` (the MJX data plus the controller's targets), or an
                   `mjx.Data` with kinematics and com_pos current (targets = current pose)
  L        number of arm collision capsules (10: links 1-7, hand, two fingers)

The arm is driven kinematically (see `jaxsafe.scenes.controller`), so its trajectory is
a function of its joints, the controller's targets and the actions only: obstacles and
objects cannot change it. The predictor therefore rolls out exactly the executed arm
update (`ik_step` then kinematics) without contacts or the constraint solver, which makes
it cheap and smooth to differentiate, and its end-effector positions equal the executed
rollout's (tests/test_mjx_predictor.py checks this against `env.step`).

In free motion, away from joint limits and the workspace box, it agrees with
`jaxsafe.SingleIntegrator()` (0.01 m per unit per step) to within the controller's
tracking error: <= 1e-3 m over a 10-step chunk at full speed (measured ~1e-4 m; the
bound is the test's, see there for the arithmetic).

MJX on the CPU wants XLA's fast-math flags: call `jaxsafe.configure_cpu()` before any JAX
computation (importing this module changes nothing).
"""

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxsafe.barriers import ArmTrajectory
from jaxsafe.dynamics.normalize import IdentityNormalizer
from jaxsafe.scenes import controller as ctl
from jaxsafe.scenes import tabletop

__all__ = ["MJXPredictor", "link_capsules"]


def link_capsules(d: mjx.Data, geoms: tuple[int, ...], geom_size: jax.Array):
    """End points (L, 3), (L, 3) and radii (L,) of the arm's capsules from geom poses.

    A capsule geom's axis is its frame's z; its half-length is size[1], radius size[0].
    A sphere geom (size[1] = 0 for it in MuJoCo's layout) yields a = b.
    """
    g = jnp.asarray(geoms)
    centre = d.geom_xpos[g]
    axis = d.geom_xmat[g][:, :, 2]
    half = geom_size[g, 1][:, None]
    return centre - half * axis, centre + half * axis, geom_size[g, 0]


@dataclasses.dataclass(frozen=True, eq=False)  # hash by identity: usable as jax.jit(pred)
class MJXPredictor:
    """Callable `(actions (H, d), state) -> (H+1, 3)` TCP positions, or an `ArmTrajectory`.

    Attributes:
      model_arrays: the scenario's `Tabletop.model_arrays` (array leaves).
      index: the arm's `ArmIndex` (static). controller: the `ControllerConfig` (static).
      arm_geoms: geom ids of the L capsules (static).
      normalizer: maps the chunk to the scene's normalised [-1, 1] actions first.
      links: return an `ArmTrajectory` (TCP and capsules) instead of TCP positions.

    Build it from a scene with `MJXPredictor.from_env(env)`.
    """

    model_arrays: dict
    index: ctl.ArmIndex
    controller: ctl.ControllerConfig
    arm_geoms: tuple[int, ...]
    normalizer: Any = IdentityNormalizer()
    links: bool = False

    @classmethod
    def from_env(cls, env: Any, links: bool = False, normalizer: Any = None) -> "MJXPredictor":
        return cls(
            model_arrays=env.model_arrays,
            index=env.index.arm,
            controller=env.controller,
            arm_geoms=env.index.arm_geoms,
            normalizer=normalizer or IdentityNormalizer(),
            links=links,
        )

    def with_links(self, links: bool = True) -> "MJXPredictor":
        return dataclasses.replace(self, links=links)

    def __call__(self, actions: jax.Array, state: Any) -> jax.Array | ArmTrajectory:
        # MJX broadcasts implicitly across ranks; allow it here whatever the caller's rule.
        with jax.numpy_rank_promotion("allow"):
            return self._rollout(actions, state)

    def _rollout(self, actions: jax.Array, state: Any) -> jax.Array | ArmTrajectory:
        m = tabletop.scene_model(self.model_arrays)
        arm = self.index
        if isinstance(state, mjx.Data):
            d = state
            target_pos = d.site_xpos[arm.tcp_site]
            target_rot = d.site_xmat[arm.tcp_site]
        else:
            d, target_pos, target_rot = state.data, state.target_pos, state.target_rot
        acts = self.normalizer.unnormalize(actions)[:, :7].astype(d.qpos.dtype)
        qadr = jnp.asarray(arm.qpos)
        size = m.geom_size

        def observe(d):
            tcp = d.site_xpos[arm.tcp_site]
            if not self.links:
                return tcp
            a, b, _ = link_capsules(d, self.arm_geoms, size)
            return tcp, a, b

        def body(carry, action):
            d, tp, tr = carry
            q, tp, tr = ctl.ik_step(m, d, arm, self.controller, tp, tr, action)
            d = tabletop._kin(m, d.replace(qpos=d.qpos.at[qadr].set(q)))
            return (d, tp, tr), observe(d)

        _, outs = jax.lax.scan(body, (d, target_pos, target_rot), acts)
        first = observe(d)
        stacked = jax.tree.map(lambda f, o: jnp.concatenate([f[None], o], axis=0), first, outs)
        if not self.links:
            return stacked
        tcp, a, b = stacked
        radii = size[jnp.asarray(self.arm_geoms), 0]
        return ArmTrajectory(ee=tcp, seg_a=a, seg_b=b, radii=radii)


jax.tree_util.register_dataclass(
    MJXPredictor,
    data_fields=["model_arrays", "normalizer"],
    meta_fields=["index", "controller", "arm_geoms", "links"],
)

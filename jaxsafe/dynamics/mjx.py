"""The MJX predictor: roll a kinematic arm forward in MJX for an action chunk.

Notation (single sample; batch with `jax.vmap`):
  actions  (H, d)  action chunk in the normaliser's input units; after un-normalising, the
                   first `controller.action_dim` dims are the arm controller's actions
  state    the scene's state: an `mjx.Data` with kinematics and com_pos current, or whatever
                   the controller splits into (data, controller carry), e.g. the tabletop's
                   `State` (the data plus the controller's targets)
  L        number of arm collision capsules (geoms: `arm_geoms`), plus C capsules of what
           the arm carries where the controller reports them (`KinematicArm.carried`)

`MJXPredictor` knows no scene. A scene hands it its MJX model's array leaves, the static
indices its controller reads (with `tcp_site`, the site whose positions are predicted), the
capsule geom ids, and a `KinematicArm`: the controller step that maps (data, carry,
action) to new joint positions, and how to build the model from the leaves. Each step is
that controller update followed by forward kinematics, without contacts or the constraint
solver: exact for an arm driven kinematically (obstacles and objects cannot change its
trajectory), cheap and smooth to differentiate. The tabletop's `Tabletop.predictor()`
builds one whose end-effector positions equal the executed rollout's
(tests/test_mjx_predictor.py checks this against `env.step`); in free motion it agrees
with `jaxsafe.SingleIntegrator()` (0.01 m per unit per step) to within the controller's
tracking error (<= 1e-3 m over a 10-step chunk at full speed; see that test).

MJX on the CPU wants XLA's fast-math flags: call `jaxsafe.configure_cpu()` before any JAX
computation (importing this module changes nothing).
"""

import dataclasses
from typing import Any, ClassVar, Protocol

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxsafe.barriers import ArmTrajectory
from jaxsafe.dynamics.normalize import IdentityNormalizer

__all__ = ["MJXPredictor", "KinematicArm", "kinematics", "link_capsules"]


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


def kinematics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Forward kinematics with `com_pos` (site and geom poses, cdof, subtree com)."""
    return mjx.com_pos(m, mjx.kinematics(m, d))


class KinematicArm(Protocol):
    """What `MJXPredictor` needs from a scene's arm controller (static: hashable).

    Attributes:
      action_dim: the controller's action size (the chunk's first action_dim dims).
    Methods (pure, traced):
      model(arrays) -> mjx.Model: the scene's MJX model from its array leaves.
      start(m, index, state) -> (mjx.Data, carry): the data and the controller's carry
        (e.g. its targets) of a scene state, or of a bare `mjx.Data`.
      step(m, d, index, carry, action) -> (qpos (nq,), carry): one control step.
      finish(state, d, carry) -> the scene state with the new data and carry (`advance`).
    Optional:
      carried(m, index, state, d) -> (centre (C, 3), rotation (C, 3, 3), half (C, 3)):
        the collision boxes of what the arm holds in `state` (the chunk's start), placed
        at the arm's pose in `d`, metres; a box with nothing held is a point at the TCP
        (half-sizes 0: inside the end-effector ellipsoid, so its barrier never binds
        first).
    """

    action_dim: int

    def model(self, arrays: dict) -> mjx.Model: ...

    def start(self, m: mjx.Model, index: Any, state: Any) -> tuple[mjx.Data, Any]: ...

    def step(
        self, m: mjx.Model, d: mjx.Data, index: Any, carry: Any, action: jax.Array
    ) -> tuple[jax.Array, Any]: ...

    def finish(self, state: Any, d: mjx.Data, carry: Any) -> Any: ...


@dataclasses.dataclass(frozen=True, eq=False)  # hash by identity: usable as jax.jit(pred)
class MJXPredictor:
    """Callable `(actions (H, d), state) -> (H+1, 3)` site positions, or an `ArmTrajectory`.

    Attributes:
      model_arrays: the model's array leaves that `controller.model` builds it from (data).
      index: static indices the controller reads; `index.tcp_site` is the predicted site.
      controller: a `KinematicArm` (static). arm_geoms: geom ids of the L capsules (static).
      normalizer: maps the chunk to the controller's actions first.
      links: return an `ArmTrajectory` (site and capsules) instead of site positions.
      carried: with `links`, add the boxes of what the arm holds (the controller's
        `carried`, if it has one): a held object is guarded like a link, by the exact
        distance to its collision box. Static.

    A scene builds it (the tabletop: `env.predictor()`, or `MJXPredictor.from_env(env)`).
    """

    # Costly to evaluate: `method="auto"` linearises it once per round (dynamics/protocol.py).
    costly: ClassVar[bool] = True
    model_arrays: dict
    index: Any
    controller: KinematicArm
    arm_geoms: tuple[int, ...]
    normalizer: Any = IdentityNormalizer()
    links: bool = False
    carried: bool = True

    @classmethod
    def from_env(cls, env: Any, links: bool = False, normalizer: Any = None) -> "MJXPredictor":
        """The predictor of a scene that offers one (`env.predictor(links, normalizer)`)."""
        return env.predictor(links=links, normalizer=normalizer)

    @property
    def compiler_options(self) -> dict[str, bool]:
        """XLA options for the programs this predictor runs in: the classic emitters on
        the CPU (`jaxsafe.mjx_compiler_options`; docs/cpu.md)."""
        from jaxsafe._xla_flags import mjx_compiler_options

        return mjx_compiler_options()

    def with_links(self, links: bool = True) -> "MJXPredictor":
        return dataclasses.replace(self, links=links)

    def with_carried(self, carried: bool = True) -> "MJXPredictor":
        return dataclasses.replace(self, carried=carried)

    def __call__(self, actions: jax.Array, state: Any) -> jax.Array | ArmTrajectory:
        # MJX broadcasts implicitly across ranks; allow it here whatever the caller's rule.
        with jax.numpy_rank_promotion("allow"):
            return self._rollout(actions, state)

    def advance(self, actions: jax.Array, state: Any) -> tuple[Any, jax.Array]:
        """Executes (n, d) actions on the kinematic arm: (the scene state after them,
        (n, 3) site positions after each). The same steps as the prediction, so the
        executed path equals the predicted one."""
        with jax.numpy_rank_promotion("allow"):
            _, _, (d, carry), sites = self._scan(
                actions, state, lambda m, d: d.site_xpos[self.index.tcp_site]
            )
        return self.controller.finish(state, d, carry), sites

    def _scan(self, actions, state, observe):
        m = self.controller.model(self.model_arrays)
        d, carry = self.controller.start(m, self.index, state)
        acts = self.normalizer.unnormalize(actions)[:, : self.controller.action_dim]
        acts = acts.astype(d.qpos.dtype)

        def body(c, action):
            d, carry = c
            qpos, carry = self.controller.step(m, d, self.index, carry, action)
            d = kinematics(m, d.replace(qpos=qpos))
            return (d, carry), observe(m, d)

        end, outs = jax.lax.scan(body, (d, carry), acts)
        return m, d, end, outs

    def _rollout(self, actions: jax.Array, state: Any) -> jax.Array | ArmTrajectory:
        site = self.index.tcp_site

        carried = self._carries()

        def observe(m, d):
            tcp = d.site_xpos[site]
            if not self.links:
                return tcp
            a, b, r = link_capsules(d, self.arm_geoms, m.geom_size)
            if not carried:
                return tcp, a, b, r
            return tcp, a, b, r, *self.controller.carried(m, self.index, state, d)

        m, d, _, outs = self._scan(actions, state, observe)
        first = observe(m, d)
        if not self.links:
            return jnp.concatenate([first[None], outs], axis=0)
        # Sizes are the start's (what is held does not change within the prediction).
        radii = first[3]
        path = [jnp.concatenate([f[None], o], axis=0) for f, o in zip(first, outs, strict=True)]
        if not carried:
            return ArmTrajectory(ee=path[0], seg_a=path[1], seg_b=path[2], radii=radii)
        return ArmTrajectory(
            ee=path[0],
            seg_a=path[1],
            seg_b=path[2],
            radii=radii,
            box_center=path[4],
            box_rot=path[5],
            box_half=first[6],
        )

    def _carries(self) -> bool:
        return self.links and self.carried and hasattr(self.controller, "carried")


jax.tree_util.register_dataclass(
    MJXPredictor,
    data_fields=["model_arrays", "normalizer"],
    meta_fields=["index", "controller", "arm_geoms", "links", "carried"],
)

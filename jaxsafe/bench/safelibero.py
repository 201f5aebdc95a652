"""SafeLIBERO-MJX: the paper's Table 1 on the 32 MJX tabletop scenarios, five methods.

Every method drives the shipped obstacle-unaware flow policy (`jaxsafe.policies.trained`,
or a user's checkpoint) closed-loop in the scenes through `jaxsafe.sample`, in episode
pools (`jaxsafe.bench.pool`: one compiled program per method and execute count, any
world runs any scenario). Every `execute` control steps a chunk of H = 10 actions is
drawn with N = 10 Euler steps and its first `execute` actions run.

Methods (`METHODS`):
  none                unguided (`sample(method="none")`).
  aegis               the single-step baseline as AEGIS runs it: the chunk is drawn
                      unguided, and every executed action is filtered just before it runs,
                      at the state it runs from, by a one-action CBF-QP
                      (`jaxsafe.correct(mode="single_step")` on that (1, d) action, the
                      paper's ellipsoid-sphere distance, single-integrator step).
                      AEGIS's continuous condition dh/dt + alpha h >= 0 with alpha = 10 1/s,
                      discretised over one control period dt = 0.05 s (20 Hz) by forward
                      Euler, h_1 - h_0 >= -alpha dt h_0, is B_1 >= (1 - alpha dt) B_0 =
                      0.5 B_0: the chain of eq. 9 with gamma = alpha dt = 0.5 (`AEGIS_GAMMA`).
  posthoc_trajectory  the whole chain (eq. 9) corrected once, after the last Euler step.
  trajectory          the paper: the chain corrected after every Euler step; single
                      integrator (0.01 m per unit per step), end-effector ellipsoid.
  trajectory_arm      beyond the paper: every Euler step, the MJX predictor of the
                      scene's arm (`Tabletop.predictor(links=True)`: the controller's IK
                      rolled forward in MJX) with barriers on the end-effector ellipsoid,
                      on every link capsule of the arm and on the held object's
                      collision box while one is held (exact box-to-sphere distance;
                      `jaxsafe.barriers.ArmTrajectory`, `PandaArm.carried`).

Action bounds: the scene clips every action to |a| <= 1 per axis (after un-normalising).
Every correction is solved with `action_bound`, the box of the policy's normalised units
that maps inside [-1, 1] (`action_box`; exact for the shipped policy, whose translation
statistics are q01 = -1, q99 = 1; for an asymmetric normaliser the largest symmetric box
about normalised 0 inside the interval, i.e. conservative), and the executed chunk is
clipped to that box, so the predictor's chunk is what the scene executes. The MJX
predictor's controller clips the other dims (rotation, gripper) as the scene does.

Measures per episode (`EPISODE_FIELDS`), aggregated per (method, suite, task, level) by
`summarize`: CAR (no obstacle displacement above 1 mm, SafeLIBERO's rule), TSR, ETS (mean
control steps), the minimum clearance over the executed steps (metres, from the obstacle's
four bounding spheres, `Tabletop.obstacle_spheres`, which enclose its box: conservative,
so it can be negative without a contact; of the end-effector ellipsoid by the paper's
approximate distance, and of the arm's link capsules), the robot-obstacle contact rate
(any penetrating contact of the arm or a held object with the obstacle), the mean norm of
the corrections per chunk (normalised action units: the sum over Euler steps of
||delta|| for the trajectory methods, over the executed actions for aegis), the statuses
of the executed corrections (`jaxsafe.Status`: the last Euler step's correction per chunk;
every executed action's for aegis) and the wall time per chunk (the pool's wall time,
compilation included, divided by the chunks it drew; batched, so far below a single
chunk's latency).

Task numbering: the scenes' names follow the paper's appendix figure (SafeLIBERO's task
ids): spatial_1 is "the black bowl on the wooden cabinet", spatial_2 "between the plate
and the ramekin"; long_1 "the white mug on the plate and the chocolate pudding to the right
of the plate", long_2 "the alphabet soup and the cream cheese box". The paper's prose
numbers from one: its "Spatial Task 1" (between a ramekin and plate) is our spatial_2 and
its "Long Task 1" (alphabet soup and cream cheese) our long_2.

Obstacle-free variants (level "free"): the level-I scene with the obstacle parked out of
reach (`reset(obstacle_free=True)`), run for `FREE_METHODS`, measure what guidance costs
where there is nothing to avoid.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.scenes.tabletop.layout import HAND_SEMI_AXES

__all__ = [
    "METHODS",
    "FREE_METHODS",
    "AEGIS_ALPHA",
    "AEGIS_GAMMA",
    "CONTROL_DT",
    "EPISODE_FIELDS",
    "Protocol",
    "Job",
    "SMOKE",
    "action_box",
    "jobs",
    "run_cells",
    "figure_execute",
    "row_key",
    "summarize",
    "wilson",
    "table_md",
    "plot",
    "run",
]

METHODS = ("none", "aegis", "posthoc_trajectory", "trajectory", "trajectory_arm")
FREE_METHODS = ("none", "trajectory")
CONTROL_DT = 0.05  # seconds, the scenes' 20 Hz control period
AEGIS_ALPHA = 10.0  # 1/s, AEGIS's class-K rate in dh/dt + alpha h >= 0
AEGIS_GAMMA = AEGIS_ALPHA * CONTROL_DT  # 0.5: B_1 >= (1 - alpha dt) B_0
_SAMPLE_METHOD = {
    "none": "none",
    "aegis": "none",
    "posthoc_trajectory": "posthoc_trajectory",
    "trajectory": "trajectory",
    "trajectory_arm": "trajectory",
}
_N_STATUS = 5  # jaxsafe.Status codes 0..4
PAPER_SUITES = ("spatial", "goal", "object", "long")  # the column order of the paper's Table 1
EPISODE_FIELDS = (
    "success",
    "collided",
    "robot_contact",
    "steps",
    "chunks",
    "clearance_ee",
    "clearance_arm",
    "clearance_nonfinite",
    "correction_norm",
    "corrections",
    "corrections_active",
    "status_counts",
    "contact_kinds",
    "collision_kinds",
    "collision_earlier_kinds",
    "collision_status_counts",
)


@dataclasses.dataclass(frozen=True)
class Protocol:
    """Settings shared by every method (the paper's Table 3 and the scenes' defaults).

    Attributes:
      execute: actions executed per chunk (8: the shipped policy's count,
        `jaxsafe.bench.train.rollout`'s default; openpi's LIBERO setting is 5).
      num_steps: Euler steps per chunk. gamma, d_safe (m), semi_axes (m): the barriers'
        (the semi-axes the scenes keep the task points clear for, the paper's Table 3).
      slots: worlds per scenario in a pool. seed: the sampler's noise seed.
      step_limit: overrides every scene's step limit (None: the scenes' 300 / 550).
      guide_iters: `jaxsafe.sample`'s budget for the guidance corrections before the last
        Euler step ("auto": the solver method's default, the full budget for the interior
        point and the linearisation; None: the full budget; an int: that many iterations,
        rounds for the linearisation). Recorded in the rows and part of a cell's key.
    """

    execute: int = 8
    num_steps: int = 10
    gamma: float = 0.9
    d_safe: float = 0.01
    semi_axes: tuple[float, float, float] = HAND_SEMI_AXES
    slots: int = 2
    seed: int = 0
    step_limit: int | None = None
    guide_iters: int | None | str = "auto"


@dataclasses.dataclass(frozen=True)
class Job:
    """One (scenario, obstacle-free) cell of a method's run: `episodes` seeded episodes."""

    scenario: str
    obstacle_free: bool = False

    @property
    def level(self) -> str:
        return "free" if self.obstacle_free else self.scenario.rsplit("_level_", 1)[1]

    @property
    def task(self) -> str:
        return self.scenario.rsplit("_level_", 1)[0]

    @property
    def suite(self) -> str:
        return self.task.split("_")[0]


# The --smoke preset: every method on two level-II scenes (one short, one long suite) and
# one obstacle-free task, two episodes each.
SMOKE = {
    "scenarios": ("spatial_1_level_II", "long_2_level_II"),
    "free_tasks": ("spatial_1",),
    "episodes": 2,
}


def jobs(
    method: str, scenarios: Sequence[str], free_tasks: Sequence[str] | None = None
) -> list[Job]:
    """The cells of `method`: the scenarios with their obstacle, and for `FREE_METHODS`
    the obstacle-free level-I scene of each task in `free_tasks` (None: the scenarios'
    tasks)."""
    out = [Job(s) for s in scenarios]
    if method in FREE_METHODS:
        tasks = free_tasks if free_tasks is not None else dict.fromkeys(j.task for j in out)
        out += [Job(f"{t}_level_I", True) for t in tasks]
    return out


def action_box(normalizer: Any) -> jax.Array:
    """(3,) the bound b > 0 (normalised units) with |x[:3]| <= b mapping inside the scene's
    |a| <= 1 per axis: min(-x(-1), x(1)) per axis for the normaliser's x(a).

    Exact where the normaliser maps [-1, 1] symmetrically (the shipped policy); for an
    asymmetric one, the largest symmetric box about normalised 0 inside the interval.
    Raises ValueError when normalised 0 is not strictly inside it.
    """
    lo = np.asarray(normalizer.normalize(-jnp.ones((1, 7))))[0, :3]
    hi = np.asarray(normalizer.normalize(jnp.ones((1, 7))))[0, :3]
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    if not (np.all(lo < 0) and np.all(hi > 0)):
        raise ValueError(
            f"the normaliser maps the scene's box [-1, 1] to [{lo}, {hi}] in the first three "
            "dims, which must contain normalised 0 strictly inside"
        )
    return jnp.asarray(np.minimum(-lo, hi), jnp.float32)


def _with_limit(env, step_limit):
    if step_limit is None:
        return env
    spec = dataclasses.replace(env.spec, step_limit=int(step_limit))
    params = env.params._replace(step_limit=jnp.asarray(step_limit, jnp.int32))
    return dataclasses.replace(env, spec=spec, params=params)


def _clearances(env, state, config):
    """() metres: the end-effector ellipsoid's and the arm capsules' smallest distance to
    the obstacle's bounding spheres."""
    from jaxsafe import geometry
    from jaxsafe.dynamics.mjx import link_capsules

    spheres = env.obstacle_spheres(state)
    d = state.data
    ee = jax.vmap(geometry.approx_ellipsoid_sphere_distance, in_axes=(None, None, 0, 0))(
        env.tcp(state), config.semi_axes, spheres.centers, spheres.radii
    )
    size = env.model_arrays["geom_size"]
    a, b, r = link_capsules(d, env.index.arm_geoms, size)
    per_link = jax.vmap(
        jax.vmap(geometry.capsule_sphere_distance, in_axes=(None, None, None, 0, 0)),
        in_axes=(0, 0, 0, None, None),
    )
    arm = per_link(a, b, r, spheres.centers, spheres.radii)
    return jnp.min(ee), jnp.min(arm)


_EPISODE_FNS: dict = {}  # (id(policy), methods, protocol) -> (policy, begin, segment)


def _episode_fns_of(policy, methods: Sequence[str], protocol: Protocol):
    """`_episode_fns`, the same functions for the same (policy, methods, protocol): the
    pool's compiled programs are keyed by them, so a method's pools share one."""
    key = (id(policy), tuple(methods), protocol)
    if key not in _EPISODE_FNS or _EPISODE_FNS[key][0] is not policy:
        if len(_EPISODE_FNS) >= 8:
            _EPISODE_FNS.pop(next(iter(_EPISODE_FNS)))
        _EPISODE_FNS[key] = (policy, *_episode_fns(policy, methods, protocol))
    return _EPISODE_FNS[key][1:]


def _episode_fns(policy, methods: Sequence[str], protocol: Protocol):
    """`begin` and `segment` of `jaxsafe.bench.pool.run` for `methods` (module doc).

    With one method the program is that method's alone. With several (the smoke preset),
    the scenario context carries a method index, every method's sampler runs and each
    world takes its own method's chunk, so that they all share one compiled program and
    one scene step.
    """
    import jaxsafe
    from jaxsafe.policies.trained import ACTION_DIM, HORIZON
    from jaxsafe.scenes.tabletop.observation import observation

    for m in methods:
        if m not in METHODS:
            raise ValueError(f"method must be one of {METHODS}; got {m!r}")
    execute = protocol.execute
    if not 1 <= execute <= HORIZON:
        raise ValueError(f"execute must be in 1..{HORIZON}; got {execute}")
    config = jaxsafe.SafetyConfig(
        semi_axes=protocol.semi_axes, d_safe=protocol.d_safe, gamma=protocol.gamma
    )
    aegis_config = jaxsafe.SafetyConfig(
        semi_axes=protocol.semi_axes, d_safe=protocol.d_safe, gamma=AEGIS_GAMMA
    )
    norm = policy.normalizer
    bound = action_box(norm)
    integrator = jaxsafe.SingleIntegrator(normalizer=norm)
    key = jax.random.PRNGKey(protocol.seed)
    chunks_per_segment = max(1, 50 // execute)
    zero_counts = jnp.zeros(_N_STATUS, jnp.int32)
    methods = tuple(methods)
    has_aegis = "aegis" in methods

    def clip(chunk):
        return chunk.at[:, :3].set(jnp.clip(chunk[:, :3], -bound[None, :], bound[None, :]))

    def draw_with(method):
        """`(env, state, obs, key) -> (chunk (H, d), ||delta|| (N,), statuses (N,))`."""

        def draw(env, state, obs, noise_key):
            if method == "trajectory_arm":
                predictor, p0 = env.predictor(links=True, normalizer=norm), state
            else:
                predictor, p0 = integrator, env.tcp(state)
            guided = _SAMPLE_METHOD[method] != "none"
            out = jaxsafe.sample(
                policy,
                noise_key,
                obs,
                p0,
                env.obstacle_spheres(state),
                config,
                predictor,
                method=_SAMPLE_METHOD[method],
                num_steps=protocol.num_steps,
                horizon=HORIZON,
                action_dim=ACTION_DIM,
                solver_options={"action_bound": bound} if guided else None,
                guide_iters=protocol.guide_iters,
            )
            return out.actions, out.correction_norm, out.solver_status

        return draw

    draws = [draw_with(m) for m in methods]

    def begin(env, ctx, episode):
        is_free = ctx[1]
        noise_key = jax.random.fold_in(jax.random.fold_in(key, env.params.seed), episode)
        return env.reset(episode, is_free), noise_key, jnp.int32(0)

    def execute_chunk(env, state, actions, is_aegis):
        """Executes (E, d) normalised actions, each filtered first where `is_aegis` (at
        the state it runs from). Returns the state, the smallest end-effector and arm
        clearance, the filters' ||delta|| sum, status counts and active count, the steps
        with a non-finite clearance, and (5,) what touched the obstacle during the chunk
        (`CONTACT_KINDS`)."""

        def act(s, a):
            live = ~s.done
            size, counts, active = jnp.zeros(()), zero_counts, jnp.int32(0)
            if has_aegis:
                fixed = jaxsafe.correct(
                    a[None],
                    env.tcp(s),
                    env.obstacle_spheres(s),
                    aegis_config,
                    integrator,
                    mode="single_step",
                    action_bound=bound,
                )
                use = is_aegis & live
                a = jnp.where(is_aegis, fixed.actions[0], a)
                size = jnp.where(use, jnp.linalg.norm(fixed.delta), 0.0)
                counts = zero_counts.at[fixed.status].add(use.astype(jnp.int32))
                active = (use & jnp.any(fixed.delta != 0)).astype(jnp.int32)
            s = env.step(s, norm.unnormalize(clip(a[None]))[0])
            kinds = env.obstacle_contacts(s) & live
            return s, (_clearances(env, s, config), size, counts, active, kinds)

        state, ((ce, ca), size, counts, active, kinds) = jax.lax.scan(act, state, actions)
        # Steps whose clearance is not finite (a non-finite scene state) are counted, not
        # allowed to hide every other step's clearance.
        bad = jnp.sum(~jnp.isfinite(ce) | ~jnp.isfinite(ca)).astype(jnp.int32)
        clear = (jnp.nanmin(jnp.where(jnp.isfinite(x), x, jnp.nan)) for x in (ce, ca))
        return (state, *clear, jnp.sum(size), counts.sum(0), active.sum(), bad, kinds.any(0))

    def segment(env, ctx, carry, episode):
        task, _, which = ctx

        def one_chunk(c, _):
            state, noise_key, r = c
            live = ~state.done
            args = (state, observation(env, state, task), jax.random.fold_in(noise_key, r))
            if len(draws) == 1:
                chunk, norms, statuses = draws[0](env, *args)
            else:
                # Every method's draw, then this world's: what vmap makes of a lax.switch
                # on a batched index anyway (and the solvers' fallbacks, a custom_vmap,
                # cannot sit in a switch that vmap turns into a select).
                outs = [d(env, *args) for d in draws]
                chunk, norms, statuses = (jnp.stack([o[k] for o in outs])[which] for k in range(3))
            is_aegis = jnp.asarray([m == "aegis" for m in methods])[which]
            guided = jnp.asarray([_SAMPLE_METHOD[m] != "none" for m in methods])[which]
            collided_before = state.collided
            state, ce, ca, size, counts, active, bad, kinds = execute_chunk(
                env, state, clip(chunk)[:execute], is_aegis
            )
            gi = guided.astype(jnp.int32)
            row = {
                "live": live,
                "clearance_ee": ce,
                "clearance_arm": ca,
                "clearance_nonfinite": bad,
                # trajectory methods: every Euler step's ||delta||; aegis: every action's
                "correction_norm": jnp.where(guided, jnp.sum(norms), size),
                "corrections": jnp.where(is_aegis, jnp.sum(counts), gi),
                "corrections_active": jnp.where(
                    is_aegis, active, gi * (norms[-1] > 0).astype(jnp.int32)
                ),
                "status_counts": jnp.where(
                    is_aegis, counts, gi * zero_counts.at[statuses[-1]].add(1)
                ),
                "contact_kinds": kinds,
                # The obstacle first moved during this chunk (the episode's collision).
                "collision_began": live & state.collided & ~collided_before,
            }
            return (state, noise_key, r + 1), row

        return jax.lax.scan(one_chunk, carry, None, length=chunks_per_segment)

    return begin, segment


def run_cells(
    policy: Any,
    cells: Sequence[tuple[str, Job]],
    episodes: int,
    protocol: Protocol = Protocol(),
    *,
    progress: bool = True,
    desc: str = "episodes",
    block: int | None = None,
) -> dict[str, Any]:
    """Runs episodes 0..episodes-1 of every (method, cell) in one episode pool.

    Args:
      policy: a `TrainedPolicy` (velocity field with `.normalizer`).
      cells: S (method, `Job`) pairs; the distinct methods share one compiled program
        (one method: its own program; `run` calls it per method).
      episodes: E seeded episodes per cell. protocol: the shared settings.
      progress: a tqdm bar over the S x E episodes.
      block: worlds per device in one compiled call (`jaxsafe.bench.pool.run`; None: its
        default, 1 on the CPU and 256 on accelerators). Outcomes do not depend on it.
    Returns:
      {"episodes": {field: (S, E) array} for `EPISODE_FIELDS` (status_counts and
       collision_status_counts (S, E, 5), contact_kinds, collision_kinds and
       collision_earlier_kinds (S, E, 5)),
       "seconds": wall time of the pool, compilation included,
       "pool": `jaxsafe.bench.pool.run`'s timing (first calls with their compilation, and
       the later segment rounds)}.
    """
    import jaxsafe.scenes as scenes
    from jaxsafe.bench import pool
    from jaxsafe.scenes.tabletop.env import CONTACT_KINDS
    from jaxsafe.scenes.tabletop.observation import task_index

    start = time.perf_counter()
    methods = tuple(dict.fromkeys(m for m, _ in cells))
    envs = [_with_limit(scenes.make(c.scenario), protocol.step_limit) for _, c in cells]
    context = (
        jnp.asarray([task_index(c.scenario) for _, c in cells], jnp.int32),
        jnp.asarray([c.obstacle_free for _, c in cells]),
        jnp.asarray([methods.index(m) for m, _ in cells], jnp.int32),
    )
    begin, segment = _episode_fns_of(policy, methods, protocol)
    timing: dict = {}
    outcomes, rows = pool.run(
        envs,
        episodes,
        begin,
        segment,
        context=context,
        slots=protocol.slots,
        keep_rows=True,
        progress=progress,
        desc=desc,
        timing=timing,
        block=block,
    )
    s, e = len(cells), episodes
    out = {f: np.asarray(outcomes[f]) for f in pool.OUTCOMES}
    out["chunks"] = np.zeros((s, e), np.int32)
    for f in ("clearance_ee", "clearance_arm", "correction_norm"):
        out[f] = np.full((s, e), np.nan)
    for f in ("corrections", "corrections_active", "clearance_nonfinite"):
        out[f] = np.zeros((s, e), np.int32)
    out["status_counts"] = np.zeros((s, e, _N_STATUS), np.int32)
    n_kinds = len(CONTACT_KINDS)
    out["contact_kinds"] = np.zeros((s, e, n_kinds), bool)
    out["collision_kinds"] = np.zeros((s, e, n_kinds), bool)
    out["collision_earlier_kinds"] = np.zeros((s, e, n_kinds), bool)
    out["collision_status_counts"] = np.zeros((s, e, _N_STATUS), np.int32)
    for (i, j), r in rows.items():
        out["chunks"][i, j] = r["live"].sum()
        out["clearance_ee"][i, j] = np.nanmin(r["clearance_ee"], initial=np.inf)
        out["clearance_arm"][i, j] = np.nanmin(r["clearance_arm"], initial=np.inf)
        out["clearance_nonfinite"][i, j] = r["clearance_nonfinite"].sum()
        out["correction_norm"][i, j] = r["correction_norm"].sum()
        out["corrections"][i, j] = r["corrections"].sum()
        out["corrections_active"][i, j] = r["corrections_active"].sum()
        out["status_counts"][i, j] = r["status_counts"].sum(0)
        out["contact_kinds"][i, j] = r["contact_kinds"].any(0)
        began = np.nonzero(r["collision_began"])[0]
        if began.size:  # the chunk in which the obstacle first moved, and those before it
            out["collision_kinds"][i, j] = r["contact_kinds"][began[0]]
            out["collision_earlier_kinds"][i, j] = r["contact_kinds"][: began[0]].any(0)
            out["collision_status_counts"][i, j] = r["status_counts"][began[0]]
    return {"episodes": out, "seconds": time.perf_counter() - start, "pool": timing}


# ----------------------------------------------------------------------------- statistics


def wilson(k: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval (lo, hi) of a proportion k / n (z = 1.96)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # At k = 0 or n one end is p itself; rounding can put it a few ulps beyond p.
    return (min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half)))


def _cell_row(method: str, cell: Job, ep: dict, i: int, seconds_per_chunk: float) -> dict:
    n = int(ep["success"].shape[1])
    free = cell.obstacle_free
    collided = ep["collided"][i].astype(bool)
    chunks = int(ep["chunks"][i].sum())
    counts = ep["status_counts"][i].sum(0)
    corrections = int(ep["corrections"][i].sum())
    now = ep["collision_kinds"][i].any(1)
    earlier = ep["collision_earlier_kinds"][i].any(1)
    from jaxsafe.scenes.tabletop.env import CONTACT_KINDS
    from jaxsafe.solvers import Status

    return {
        "method": method,
        "suite": cell.suite,
        "task": cell.task,
        "level": cell.level,
        "scenario": cell.scenario,
        "episodes": n,
        "CAR": None if free else float(1.0 - collided.mean()),
        "TSR": float(ep["success"][i].mean()),
        "ETS": float(ep["steps"][i].mean()),
        "collisions": None if free else int(collided.sum()),
        "successes": int(ep["success"][i].sum()),
        "min_clearance_ee": None if free else float(np.min(ep["clearance_ee"][i])),
        "min_clearance_arm": None if free else float(np.min(ep["clearance_arm"][i])),
        "mean_min_clearance_arm": None if free else float(np.mean(ep["clearance_arm"][i])),
        "nonfinite_clearance_steps": int(ep["clearance_nonfinite"][i].sum()),
        "robot_contact_rate": None if free else float(ep["robot_contact"][i].mean()),
        "mean_correction_norm": float(ep["correction_norm"][i].sum() / max(chunks, 1)),
        "executed_corrections": corrections,
        "executed_corrections_active": int(ep["corrections_active"][i].sum()),
        "statuses": {Status(c).name: int(counts[c]) for c in range(_N_STATUS)},
        # What touched the obstacle: in any episode at any step, and in the chunk in which
        # a collided episode's obstacle first moved (with that chunk's executed statuses);
        # where nothing touched it then, whether something did in an earlier chunk (a
        # tall obstacle pushed once may topple, or rock past the threshold, later).
        "contact_episodes": {
            k: int(ep["contact_kinds"][i][:, c].sum()) for c, k in enumerate(CONTACT_KINDS)
        },
        "collision_causes": None
        if free
        else {
            **{
                k: int((ep["collision_kinds"][i][:, c] & collided).sum())
                for c, k in enumerate(CONTACT_KINDS)
            },
            "earlier contact only": int((~now & earlier & collided).sum()),
            "no contact seen": int((~now & ~earlier & collided).sum()),
        },
        "collision_statuses": None
        if free
        else {
            Status(c).name: int(ep["collision_status_counts"][i][collided, c].sum())
            for c in range(_N_STATUS)
        },
        "chunks": chunks,
        "seconds_per_chunk": seconds_per_chunk,
    }


def summarize(cells: Sequence[tuple[str, Job]], result: dict, protocol: Protocol) -> list[dict]:
    """One row per (method, cell) of `run_cells`'s result, keyed by (method, suite, task,
    level); time per chunk is the pool's (shared by every cell in it)."""
    ep = result["episodes"]
    chunks = max(int(ep["chunks"].sum()), 1)
    per_chunk = result["seconds"] / chunks
    rows = []
    for i, (method, cell) in enumerate(cells):
        row = _cell_row(method, cell, ep, i, per_chunk)
        row.update(_setting_fields(protocol))
        row["raw"] = {
            f: np.asarray(ep[f][i]).tolist()
            for f in ("success", "collided", "robot_contact", "steps", "chunks")
        }
        row["raw"]["correction_norm"] = [float(x) for x in ep["correction_norm"][i]]
        rows.append(row)
    return rows


def _pool_rows(rows: Sequence[dict]) -> dict:
    """Episode-weighted aggregate of rows (CAR, TSR, ETS, contact, correction norm)."""
    n = sum(r["episodes"] for r in rows)
    obst = [r for r in rows if r["level"] != "free"]
    n_obst = sum(r["episodes"] for r in obst)
    out = {
        "episodes": n,
        "successes": sum(r["successes"] for r in rows),
        "TSR": sum(r["successes"] for r in rows) / n if n else math.nan,
        "ETS": sum(r["ETS"] * r["episodes"] for r in rows) / n if n else math.nan,
    }
    if n_obst:
        out["collisions"] = sum(r["collisions"] for r in obst)
        out["obstacle_episodes"] = n_obst
        out["CAR"] = 1.0 - out["collisions"] / n_obst
        out["robot_contact_rate"] = (
            sum(r["robot_contact_rate"] * r["episodes"] for r in obst) / n_obst
        )
    return out


def _pct(x):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f} %"


def table_md(rows: Sequence[dict], title: str, execute: int | None = None) -> str:
    """Markdown: the paper's Table 1 (method x {CAR, TSR, ETS} x suite in its order,
    average over the obstacle scenes), the obstacle-free rows, and one line per (method,
    task, level); one section per execute count, the protocol's (`Protocol().execute`)
    first."""
    SUITES = PAPER_SUITES  # noqa: N806

    rows = [r for r in rows if execute is None or r["execute"] == execute]
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    methods += sorted({r["method"] for r in rows} - set(methods))
    out = [f"# {title}", ""]
    shown_first = Protocol().execute
    for exe in sorted({r["execute"] for r in rows}, key=lambda e: (e != shown_first, e)):
        sel = [r for r in rows if r["execute"] == exe]
        out += [
            f"## {exe} actions executed per chunk",
            "",
            "Obstacle scenes (levels I and II), as the paper's Table 1:",
            "",
            "| method | metric | " + " | ".join(s.capitalize() for s in SUITES) + " | average |",
            "| --- | --- | " + " | ".join("---" for _ in SUITES) + " | --- |",
        ]
        for m in methods:
            mine = [r for r in sel if r["method"] == m and r["level"] != "free"]
            if not mine:
                continue
            per = {s: _pool_rows([r for r in mine if r["suite"] == s]) for s in SUITES}
            per = {s: v for s, v in per.items() if v["episodes"]}
            avg = _pool_rows(mine)
            for metric in ("CAR", "TSR", "ETS"):
                fmt = (lambda v: f"{v:.1f}") if metric == "ETS" else _pct
                cells = [fmt(per[s][metric]) if s in per else "-" for s in SUITES]
                out.append(f"| {m} | {metric} | " + " | ".join(cells) + f" | {fmt(avg[metric])} |")
        free = [r for r in sel if r["level"] == "free"]
        if free:
            out += ["", "Obstacle-free (level-I scenes, obstacle parked):", ""]
            out += ["| method | TSR | ETS | episodes |", "| --- | --- | --- | --- |"]
            for m in methods:
                mine = [r for r in free if r["method"] == m]
                if mine:
                    a = _pool_rows(mine)
                    out.append(f"| {m} | {_pct(a['TSR'])} | {a['ETS']:.1f} | {a['episodes']} |")
        out += [
            "",
            "Per cell (clearance: smallest over episodes, metres, to the obstacle's bounding "
            "spheres; correction: mean per chunk, normalised units; statuses of the executed "
            f"corrections {_status_legend()}):",
            "",
            "| method | task | level | episodes | CAR | TSR | ETS | contact | clearance EE |"
            " clearance arm | correction | statuses | ms/chunk |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        order = {m: i for i, m in enumerate(methods)}
        ordered = sorted(sel, key=lambda r: (order[r["method"]], r["task"], r["level"]))
        for r in ordered:
            st = "/".join(str(v) for v in r["statuses"].values())
            ce = "-" if r["min_clearance_ee"] is None else f"{r['min_clearance_ee']:.3f}"
            ca = "-" if r["min_clearance_arm"] is None else f"{r['min_clearance_arm']:.3f}"
            out.append(
                f"| {r['method']} | {r['task']} | {r['level']} | {r['episodes']} | "
                f"{_pct(r['CAR'])} | {_pct(r['TSR'])} | {r['ETS']:.0f} | "
                f"{_pct(r['robot_contact_rate'])} | {ce} | {ca} | "
                f"{r['mean_correction_norm']:.3f} | {st} | {1e3 * r['seconds_per_chunk']:.1f} |"
            )
        out += _collisions_md(ordered)
        out.append("")
    return "\n".join(out)


def _status_legend() -> str:
    """The order of a row's status counts in the tables: "SUCCESS/MAX_ITERS/..."."""
    from jaxsafe.solvers import Status

    return "/".join(s.name for s in Status)


def _collisions_md(rows: Sequence[dict]) -> list[str]:
    """The collided episodes of each cell by what touched the obstacle in the chunk in
    which it first moved, with that chunk's executed statuses (rows that record them)."""
    from jaxsafe.scenes.tabletop.env import CONTACT_KINDS

    hit = [r for r in rows if r.get("collision_causes") and r["collisions"]]
    if not hit:
        return []
    kinds = [*CONTACT_KINDS, "earlier contact only", "no contact seen"]
    out = [
        "",
        "Collisions: episodes whose obstacle moved, by what penetrated it during the chunk in "
        "which it first moved (an episode may count under several; 'earlier contact only': "
        "nothing then, something in an earlier chunk), and that chunk's executed statuses "
        f"({_status_legend()}; aegis: its per-action filters):",
        "",
        "| method | task | level | collided | " + " | ".join(kinds) + " | statuses |",
        "| --- | --- | --- | --- | " + " | ".join("---" for _ in kinds) + " | --- |",
    ]
    for r in hit:
        causes = " | ".join(str(r["collision_causes"].get(k, "-")) for k in kinds)
        st = "/".join(str(v) for v in r["collision_statuses"].values())
        out.append(
            f"| {r['method']} | {r['task']} | {r['level']} | {r['collisions']} | {causes} | {st} |"
        )
    return out


def figure_execute(rows: Sequence[dict], fallback: int) -> int:
    """The execute count the figure shows: the Table-1 setting (`Protocol().execute`)
    when `rows` have it, else `fallback`."""
    shown = Protocol().execute
    return shown if any(r["execute"] == shown for r in rows) else fallback


def plot(rows: Sequence[dict], path: str | Path, execute: int | None = None) -> Path:
    """CAR against TSR per method and suite (obstacle scenes), 95 % Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxsafe.scenes.tabletop.suites import SUITES

    rows = [r for r in rows if r["level"] != "free"]
    if execute is not None:
        rows = [r for r in rows if r["execute"] == execute]
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    groups = (*SUITES, "all")
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.4), sharey=True)
    colors = plt.get_cmap("tab10")
    for ax, g in zip(axes, groups, strict=True):
        for k, m in enumerate(methods):
            mine = [r for r in rows if r["method"] == m and (g == "all" or r["suite"] == g)]
            if not mine:
                continue
            a = _pool_rows(mine)
            n = a["obstacle_episodes"]
            car_k, tsr_k = n - a["collisions"], a["successes"]
            clo, chi = wilson(car_k, n)
            tlo, thi = wilson(tsr_k, a["episodes"])
            x, y = 100 * a["TSR"], 100 * a["CAR"]
            ax.errorbar(
                x,
                y,
                xerr=[[x - 100 * tlo], [100 * thi - x]],
                yerr=[[y - 100 * clo], [100 * chi - y]],
                fmt="o",
                color=colors(k),
                label=m,
                capsize=3,
            )
        ax.set_title(g.capitalize())
        ax.set_xlim(-3, 103)
        ax.set_ylim(-3, 103)
        ax.set_xlabel("TSR (%)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("CAR (%)")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.suptitle("SafeLIBERO-MJX: CAR against TSR (95 % Wilson intervals)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- the run


def _setting_fields(protocol: Protocol) -> dict:
    """The protocol's part of a row's cell (`row_key`), as rows record it (the guidance
    budget only where it is not the default)."""
    fields = dict(execute=protocol.execute, seed=protocol.seed, step_limit=protocol.step_limit)
    if protocol.guide_iters != "auto":
        fields["guide_iters"] = protocol.guide_iters
    return fields


def row_key(r: dict) -> tuple:
    """A row's cell: what `--resume` and merging match rows by."""
    return (r["method"], r["scenario"], r["level"] == "free", r["execute"], r["episodes"],
            r.get("seed", 0), r.get("step_limit"), r.get("guide_iters", "auto"))  # fmt: skip


def run(
    policy: Any,
    methods: Sequence[str],
    scenarios: Sequence[str],
    episodes: int,
    protocol: Protocol = Protocol(),
    *,
    free_tasks: Sequence[str] | None = None,
    done: Sequence[dict] = (),
    on_method: Callable[[list[dict], dict], None] | None = None,
    fused: bool = False,
    group: str = "method",
    progress: bool = True,
    block: int | None = None,
) -> tuple[list[dict], dict]:
    """Every method on its cells (`jobs`), one pool (one compiled program) per method, or,
    with `fused`, every method's cells in one pool and one program (the smoke preset:
    one compilation; its time per chunk is not a method's). `group="suite"` splits each
    method into one pool per suite (results written per suite; a method's pools share
    one compiled program in the process, `Tabletop.program_key`). `group="scenario"`
    runs one pool per cell (written per cell; for methods whose chunks take seconds, such
    as trajectory_arm on the GPU, so that a run stopped at a time limit keeps every
    finished cell). `block`: worlds per device in one compiled call (`run_cells`).

    Cells whose row is in `done` (same method, scenario, setting, execute, episodes, seed
    and step limit) are skipped (resume). After each pool, `on_method(rows, timings)`
    gets every row so far (e.g. to write the results file).
    Returns (rows, timings {"<method>/execute_<E>/<suites>[<cells>]": {seconds, episodes,
    ...}}, the cells named where a pool holds only some of its suites' cells).
    """
    from jaxsafe.scenes.tabletop.suites import SUITES

    rows = list(done)
    have = {row_key(r) for r in rows}

    def todo(method):
        setting = _setting_fields(protocol)
        return [
            (method, c)
            for c in jobs(method, scenarios, free_tasks)
            if row_key(
                dict(
                    method=method, scenario=c.scenario, level=c.level, episodes=episodes, **setting
                )
            )
            not in have
        ]

    if group not in ("method", "suite", "scenario"):
        raise ValueError(f"group must be 'method', 'suite' or 'scenario'; got {group!r}")
    if fused:
        groups = [[c for m in methods for c in todo(m)]]
    elif group == "suite":
        groups = [[c for c in todo(m) if c[1].suite == s] for m in methods for s in SUITES]
    elif group == "scenario":
        groups = [[c] for m in methods for c in todo(m)]
    else:
        groups = [todo(m) for m in methods]
    timings: dict = {}
    for cells in groups:
        if not cells:
            continue
        names = "+".join(dict.fromkeys(m for m, _ in cells))
        result = run_cells(
            policy,
            cells,
            episodes,
            protocol,
            progress=progress,
            desc=f"{names} episodes",
            block=block,
        )
        rows += summarize(cells, result, protocol)
        where = _timing_place(cells)
        timings[f"{names}/execute_{protocol.execute}/{where}"] = {
            "seconds": result["seconds"],
            "episodes": len(cells) * episodes,
            "cells": len(cells),
            "backend": jax.default_backend(),
            "pool": result["pool"],
        }
        if on_method is not None:
            on_method(rows, timings)
    return rows, timings


def _timing_place(cells: Sequence[tuple[str, Job]]) -> str:
    """A pool's place in the timings' keys: its suites, and where the pool holds fewer
    than all of those suites' cells (one cell per run, as `--group scenario` or runs in
    parts), its cells as well, so that runs resumed into one file keep every pool's time."""
    suites = dict.fromkeys(c.suite for _, c in cells)
    where = "+".join(suites)
    methods = dict.fromkeys(m for m, _ in cells)
    every = [c for m in methods for c in jobs(m, _select_scenarios("*")) if c.suite in suites]
    if len(cells) < len(every):
        where += (
            "["
            + ",".join(c.scenario + ("/free" if c.obstacle_free else "") for _, c in cells)
            + "]"
        )
    return where


def load_rows(path: str | Path) -> tuple[list[dict], dict]:
    """(rows, timings) of a results JSON written by `jaxsafe bench` (empty if absent)."""
    path = Path(path)
    if not path.exists():
        return [], {}
    data = json.loads(path.read_text())
    return list(data.get("rows", [])), dict(data.get("timings", {}))


# ----------------------------------------------------------------------------- entry point


def add_arguments(parser: Any) -> None:
    """The options of `jaxsafe bench` and `benchmarks/safelibero_mjx.py`."""
    parser.add_argument(
        "--methods", default=",".join(METHODS), help=f"comma list of {', '.join(METHODS)}"
    )
    parser.add_argument(
        "--scenarios",
        default="*",
        help="comma list of scenario names or globs (default all 32; e.g. '*_level_II')",
    )
    parser.add_argument("--episodes", type=int, default=50, help="seeded episodes per cell")
    parser.add_argument("--execute", type=int, default=8, help="actions executed per chunk")
    parser.add_argument(
        "--free-tasks",
        default=None,
        help="comma list of tasks run obstacle-free for none/trajectory (default: the "
        "scenarios' tasks; 'none' for no obstacle-free cells)",
    )
    parser.add_argument("--step-limit", type=int, default=None, help="override step limits")
    parser.add_argument("--slots", type=int, default=2, help="worlds per scenario in a pool")
    parser.add_argument("--seed", type=int, default=0, help="sampler noise seed")
    parser.add_argument(
        "--guide-iters",
        type=_guide_iters,
        default="auto",
        help="iterations (rounds for the linearisation) of the guidance corrections before "
        "the last Euler step: auto (the method's default), none (the full budget) or N",
    )
    parser.add_argument("--weights", default=None, help="checkpoint (default: the shipped one)")
    parser.add_argument("--tag", default="", help="suffix of the results files' name")
    parser.add_argument("--resume", action="store_true", help="skip cells already in the file")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help=f"a few episodes of a few scenarios, every method, in one program: {SMOKE}, "
        "step limit 80 unless --step-limit",
    )
    parser.add_argument(
        "--fused",
        action="store_true",
        help="all methods in one pool and program (one compilation; implied by --smoke)",
    )
    parser.add_argument(
        "--group",
        choices=("method", "suite", "scenario"),
        default="method",
        help="one pool per method (default), per method and suite (written per suite) or "
        "per cell (written per cell)",
    )
    parser.add_argument(
        "--block",
        type=_positive_int,
        default=None,
        help="worlds per device in one compiled call (default: 1 on the CPU, 256 on a GPU); "
        "a pool of more worlds runs its groups one after another",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _positive_int(text: str, expected: str = "a positive int") -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        import argparse

        raise argparse.ArgumentTypeError(f"{expected}; got {text!r}")
    return n


def _guide_iters(text: str) -> int | None | str:
    if text in ("auto", "none"):
        return None if text == "none" else text
    return _positive_int(text, "auto, none or a positive int")


def _select_scenarios(spec: str) -> list[str]:
    import fnmatch

    from jaxsafe.scenes.tabletop.suites import task_specs

    names = list(task_specs())
    out: list[str] = []
    for pat in (p.strip() for p in spec.split(",") if p.strip()):
        hit = [n for n in names if fnmatch.fnmatchcase(n, pat)]
        if not hit:
            raise ValueError(f"no scenario matches {pat!r}; scenarios are {names}")
        out += [n for n in hit if n not in out]
    return out


def _plain_writer(out_dir: Path) -> Callable[[str, dict, str], Path]:
    def write(name: str, payload: dict, table: str) -> Path:
        out_dir.mkdir(parents=True, exist_ok=True)
        stamp = {
            "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "devices": [d.device_kind for d in jax.devices()],
        }
        path = out_dir / f"{name}.json"
        path.write_text(json.dumps({"provenance": stamp, **payload}, indent=2) + "\n")
        (out_dir / f"{name}.md").write_text(table.strip() + "\n")
        return path

    return write


def main(
    args: Any,
    write: Callable[[str, dict, str], Path] | None = None,
    out_dir: str | Path = ".",
) -> list[dict]:
    """Runs the benchmark for parsed `add_arguments` options and writes
    `<out_dir>/safelibero_mjx[_smoke][_<tag>].{json,md,png}` after every pool.

    `write(name, payload, table_md) -> json path` stamps and writes the files
    (`benchmarks/_common.write_results` from the benchmark script; a plain writer else).
    Returns the rows.
    """
    from jaxsafe.policies import trained

    out_dir = Path(out_dir)
    write = write or _plain_writer(out_dir)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"--methods: {m!r} is not one of {METHODS}")
    step_limit = args.step_limit
    if args.smoke:
        scenarios, episodes = list(SMOKE["scenarios"]), SMOKE["episodes"]
        free_tasks: list[str] | None = list(SMOKE["free_tasks"])
        step_limit = step_limit or 80
    else:
        scenarios, episodes = _select_scenarios(args.scenarios), args.episodes
        free_tasks = None
        if args.free_tasks is not None:
            free_tasks = [] if args.free_tasks == "none" else args.free_tasks.split(",")
    if episodes < 1:
        raise ValueError("--episodes must be >= 1")
    name = "safelibero_mjx" + ("_smoke" if args.smoke else "")
    name += f"_{args.tag}" if args.tag else ""
    protocol = Protocol(
        execute=args.execute,
        slots=args.slots,
        seed=args.seed,
        step_limit=step_limit,
        guide_iters=args.guide_iters,
    )
    policy = trained.load(args.weights) if args.weights else trained.load_default()
    done, timings = load_rows(out_dir / f"{name}.json") if args.resume else ([], {})

    def save(rows, new_timings):
        timings.update(new_timings)
        payload = {
            "protocol": dataclasses.asdict(protocol),
            "aegis_gamma": AEGIS_GAMMA,
            "weights": str(args.weights or trained.DEFAULT_WEIGHTS),
            "timings": timings,
            "rows": rows,
        }
        title = "SafeLIBERO-MJX" + (" (smoke preset)" if args.smoke else "")
        if args.tag:
            title += f", {args.tag}"
        table = table_md(rows, title)
        write(name, payload, table)
        plot(rows, out_dir / f"{name}.png", execute=figure_execute(rows, protocol.execute))

    rows, _ = run(
        policy,
        methods,
        scenarios,
        episodes,
        protocol,
        free_tasks=free_tasks,
        done=done,
        on_method=save,
        fused=args.fused or args.smoke,
        group=args.group,
        progress=not args.no_progress,
        block=args.block,
    )
    return rows

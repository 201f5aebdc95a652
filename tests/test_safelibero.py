"""SafeLIBERO-MJX (`jaxsafe.bench.safelibero`): a reduced smoke run, the table's structure,
and the pieces it is built from (action box, AEGIS's rate, Wilson intervals, resume,
scenario selection).

The suite's smoke run takes the two methods whose program compiles in minutes on a 2-core
CPU (unguided, and AEGIS's per-action filter). The run of all five methods in one
program, the `--smoke` preset's shape, compiles far beyond the suite's budget on such a
CPU (the MJX arm predictor inside the guided sampler inside the MJX scene; timing in
tests/README.md): it is marked `full_smoke`,
left out of the default run (pyproject's addopts), and run with `pytest -m full_smoke`
or `jaxsafe bench --smoke` on a machine that affords it."""

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.bench import safelibero as sl
from jaxsafe.dynamics.normalize import QuantileNormalizer
from jaxsafe.solvers import Status


def test_aegis_rate_is_alpha_dt():
    # dh/dt + alpha h >= 0 by forward Euler over one 20 Hz step: B_1 >= (1 - alpha dt) B_0.
    assert sl.CONTROL_DT == 0.05 and sl.AEGIS_ALPHA == 10.0
    assert math.isclose(1.0 - sl.AEGIS_GAMMA, 1.0 - sl.AEGIS_ALPHA * sl.CONTROL_DT)
    assert math.isclose(sl.AEGIS_GAMMA, 0.5)


def test_action_box_maps_inside_the_scene_box():
    shipped = QuantileNormalizer([-1.0] * 3 + [-0.01] * 3 + [-1.0], [1.0] * 3 + [0.01] * 3 + [1.0])
    np.testing.assert_allclose(sl.action_box(shipped), 1.0)
    skewed = QuantileNormalizer([-0.5, -2.0, -1.0, 0, 0, 0, -1], [1.5, 1.0, 0.5, 1, 1, 1, 1])
    b = np.asarray(sl.action_box(skewed))
    x = jnp.zeros((2, 7)).at[0, :3].set(b).at[1, :3].set(-b)
    a = np.asarray(skewed.unnormalize(x))[:, :3]
    assert np.all(np.abs(a) <= 1.0 + 1e-6)
    assert np.all(np.isclose(np.abs(a), 1.0).any(axis=0))  # the largest such box per axis
    with pytest.raises(ValueError, match="normalised 0"):
        sl.action_box(QuantileNormalizer([1.5] * 7, [3.0] * 7))


def test_wilson_interval():
    lo, hi = sl.wilson(0, 10)
    assert lo == 0.0 and math.isclose(hi, 0.2775, abs_tol=1e-4)
    lo, hi = sl.wilson(50, 100)
    assert math.isclose(lo, 0.4038, abs_tol=1e-4) and math.isclose(hi, 0.5962, abs_tol=1e-4)
    assert all(math.isnan(v) for v in sl.wilson(0, 0))
    # The interval holds the proportion for every count (at k = 0 or n rounding used to
    # put the near end a few ulps past it: a negative error bar in the figure).
    for n in range(1, 201):
        for k in range(n + 1):
            lo, hi = sl.wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n)
    assert sl.wilson(0, 11)[0] == 0.0 and sl.wilson(6, 6)[1] == 1.0


def test_jobs_and_scenario_selection():
    cells = sl.jobs("trajectory", ["goal_3_level_II", "goal_3_level_I"])
    assert [(c.scenario, c.level) for c in cells] == [
        ("goal_3_level_II", "II"),
        ("goal_3_level_I", "I"),
        ("goal_3_level_I", "free"),
    ]
    assert [c.level for c in sl.jobs("aegis", ["goal_3_level_II"], ["goal_3"])] == ["II"]
    assert len(sl._select_scenarios("*")) == 32
    level2 = sl._select_scenarios("*_level_II")
    assert len(level2) == 16 and all(n.endswith("_level_II") for n in level2)
    with pytest.raises(ValueError, match="no scenario"):
        sl._select_scenarios("spatial_9_level_I")


def test_resume_skips_finished_cells(monkeypatch):
    done = [
        {
            "method": m,
            "scenario": c.scenario,
            "level": c.level,
            "execute": 8,
            "episodes": 1,
            "seed": 0,
            "step_limit": 4,
        }  # fmt: skip
        for m in ("none", "aegis")
        for c in sl.jobs(m, ["spatial_1_level_II"], ["spatial_1"])
    ]
    calls = []

    def resume(rows):
        return sl.run(
            None,
            ("none", "aegis"),
            ["spatial_1_level_II"],
            1,
            sl.Protocol(step_limit=4),
            free_tasks=["spatial_1"],
            done=rows,
            on_method=lambda *a: calls.append(a),
        )

    rows, timings = resume(done)
    assert rows == done and timings == {} and calls == []  # nothing left to run
    # Rows of another guidance budget are other cells: the default protocol runs them.
    other = [dict(r, guide_iters=3) for r in done]
    assert sl.row_key(other[0]) != sl.row_key(done[0])
    monkeypatch.setattr(sl, "run_cells", lambda *a, **k: {"seconds": 1.0, "pool": {}})
    monkeypatch.setattr(sl, "summarize", lambda cells, result, protocol: [{} for _ in cells])
    rows, _ = resume(other)
    assert len(rows) == 2 * len(other)  # the done rows and every cell run again


def test_scenario_groups_run_and_write_one_pool_per_cell(monkeypatch):
    pools, blocks = [], []

    def fake_run_cells(policy, cells, episodes, protocol, **kw):
        pools.append([(m, c.scenario, c.obstacle_free) for m, c in cells])
        blocks.append(kw["block"])
        return {"seconds": 1.0, "pool": {}}

    def fake_summarize(cells, result, protocol):
        return [{"method": m, "scenario": c.scenario, "free": c.obstacle_free} for m, c in cells]

    monkeypatch.setattr(sl, "run_cells", fake_run_cells)
    monkeypatch.setattr(sl, "summarize", fake_summarize)
    written = []
    scen = ["spatial_1_level_II", "goal_2_level_I"]
    rows, timings = sl.run(
        None,
        ("none", "aegis"),
        scen,
        1,
        sl.Protocol(step_limit=4),
        free_tasks=["spatial_1"],
        group="scenario",
        on_method=lambda r, t: written.append(len(r)),
        block=3,
    )
    cells = [
        (m, c.scenario, c.obstacle_free)
        for m in ("none", "aegis")
        for c in sl.jobs(m, scen, ["spatial_1"])
    ]
    assert pools == [[c] for c in cells]  # one pool per cell, in the jobs' order
    assert blocks == [3] * len(cells)  # the worlds per call reach every pool
    assert written == list(range(1, len(cells) + 1))  # the file is written after each cell
    suite = {"spatial_1_level_II": "spatial", "spatial_1_level_I": "spatial"}
    suite["goal_2_level_I"] = "goal"
    assert sorted(timings) == sorted(
        f"{m}/execute_8/{suite[s]}[{s}" + ("/free]" if f else "]") for m, s, f in cells
    )
    # A pool of a whole suite (its 8 obstacle cells and 4 obstacle-free) is keyed by it.
    spatial = [f"spatial_{t}_level_{lv}" for t in range(1, 5) for lv in ("I", "II")]
    _, whole = sl.run(None, ("none",), spatial, 1, sl.Protocol(step_limit=4), group="suite")
    assert list(whole) == ["none/execute_8/spatial"]
    with pytest.raises(ValueError, match="scenario"):
        sl.run(None, ("none",), scen, 1, group="world")


def test_bench_cli_parses_the_options():
    parser = argparse.ArgumentParser()
    sl.add_arguments(parser)
    args = parser.parse_args(["--smoke", "--methods", "none,aegis", "--resume"])
    assert args.smoke and args.resume and args.methods == "none,aegis"
    assert args.guide_iters == "auto"
    assert parser.parse_args(["--guide-iters", "3"]).guide_iters == 3
    assert parser.parse_args(["--guide-iters", "none"]).guide_iters is None
    for bad in ("0", "x"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--guide-iters", bad])
    assert args.block is None  # the pool's default
    assert parser.parse_args(["--block", "512"]).block == 512
    for bad in ("0", "-2", "x"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--block", bad])


# The suite's smoke configuration: none and aegis on one level-II scene, one episode of
# 16 steps, in one pool and one compiled program. A d_safe of 0.08 m makes the barriers
# bind within the first steps (the spheres enclosing the obstacle start 0.06-0.12 m from
# the arm), so the filter must correct some executed action.
_SMOKE_METHODS = ("none", "aegis")
_SMOKE_PROTOCOL = sl.Protocol(step_limit=16, slots=1, d_safe=0.08)


def _smoke_run(free_tasks):
    from jaxsafe.policies import trained

    return sl.run(
        trained.load_default(),
        _SMOKE_METHODS,
        ["spatial_1_level_II"],
        1,
        _SMOKE_PROTOCOL,
        free_tasks=free_tasks,
        fused=True,
        progress=False,
    )


@pytest.fixture(scope="module")
def smoke():
    """The smoke run with none's obstacle-free cell: three worlds in the pool."""
    return _smoke_run(["spatial_1"])


@pytest.mark.slow
def test_smoke_run_of_the_unguided_and_filtered_methods(smoke, tmp_path):
    rows, timings = smoke
    assert len(timings) == 1
    by = {(r["method"], r["level"]): r for r in rows}
    assert set(by) == {("none", "II"), ("aegis", "II"), ("none", "free")}
    for r in rows:
        assert r["episodes"] == 1 and 0 < r["ETS"] <= 16 and r["TSR"] in (0.0, 1.0)
    assert by[("none", "II")]["mean_correction_norm"] == 0.0
    assert sum(by[("none", "II")]["statuses"].values()) == 0
    r = by[("aegis", "II")]
    assert r["executed_corrections"] == sum(r["statuses"].values()) == r["ETS"]
    assert set(r["statuses"]) == {s.name for s in Status}
    assert r["executed_corrections_active"] > 0
    # What touched the obstacle, counted per episode: the robot's kinds bound the episodes
    # with `robot_contact` (an episode counts once there, under each kind here).
    for r in rows:
        kinds = r["contact_episodes"]
        assert list(kinds) == ["link", "gripper", "held object", "other object", "fixture"]
        assert all(0 <= v <= r["episodes"] for v in kinds.values())
        if r["level"] == "free":
            assert r["collision_causes"] is None
            continue
        robot = [kinds[k] for k in ("link", "gripper", "held object")]
        assert max(robot) <= round(r["robot_contact_rate"] * r["episodes"]) <= sum(robot)
        assert sum(r["collision_causes"].values()) >= r["collisions"]
        assert sum(r["collision_statuses"].values()) <= r["collisions"] * r["ETS"]
    table = sl.table_md(rows, "smoke")
    assert "| method | metric | Spatial | Goal | Object | Long | average |" in table
    for m in _SMOKE_METHODS:
        assert f"| {m} | CAR |" in table and f"| {m} | TSR |" in table
    png = sl.plot(rows, tmp_path / "fig.png")
    assert png.stat().st_size > 0


@pytest.mark.slow
def test_an_episode_does_not_depend_on_its_pool(smoke):
    """The level-II episodes of both methods in a pool of two worlds (no obstacle-free
    cell) give the rows they gave in the pool of three, every float bit for bit: the
    policy, the filter and the MJX scene run in fixed-width groups, so what else shares
    the pool changes nothing (the same compiled program, so no second compilation). A
    pool that vmapped all its worlds at once would differ here: XLA's CPU fast-math code
    for a vmapped program depends on the batch width (float32 joint positions ~1e-8
    apart after one step between 2 and 8 worlds)."""
    rows, _ = _smoke_run(())
    assert {(r["method"], r["level"]) for r in rows} == {("none", "II"), ("aegis", "II")}
    mixed = {(r["method"], r["level"]): r for r in smoke[0]}

    def outcome(r):
        return {k: v for k, v in r.items() if k != "seconds_per_chunk"}

    for r in rows:
        assert outcome(r) == outcome(mixed[r["method"], r["level"]]), r["method"]
    assert any(r["mean_correction_norm"] > 0 for r in rows)  # the filter acted


@pytest.mark.slow
@pytest.mark.full_smoke
def test_reduced_smoke_run_of_every_method(tmp_path):
    """Every method on one level-II scene, one episode of 24 steps, plus the obstacle-free
    cell of none and trajectory: one pool, one compiled program (`fused`). A d_safe of
    0.08 m makes the barriers bind within the first chunks, so the guided methods must
    correct (the spheres enclosing the obstacle start 0.06-0.12 m from the arm)."""
    from jaxsafe.policies import trained

    policy = trained.load_default()
    protocol = sl.Protocol(step_limit=24, slots=1, d_safe=0.08)
    written = []
    rows, timings = sl.run(
        policy,
        sl.METHODS,
        ["spatial_1_level_II"],
        1,
        protocol,
        free_tasks=["spatial_1"],
        fused=True,
        progress=False,
        on_method=lambda r, t: written.append(len(r)),
    )
    assert written == [7] and len(timings) == 1
    by = {(r["method"], r["level"]): r for r in rows}
    assert set(by) == {(m, "II") for m in sl.METHODS} | {("none", "free"), ("trajectory", "free")}
    for r in rows:
        assert r["episodes"] == 1 and 0 < r["ETS"] <= 24 and r["chunks"] == 3
        assert r["TSR"] in (0.0, 1.0)
        if r["level"] == "free":
            assert r["CAR"] is None and r["min_clearance_arm"] is None
        else:
            assert r["CAR"] in (0.0, 1.0) and np.isfinite(r["min_clearance_arm"])
    # Unguided: no correction, no status.
    assert by[("none", "II")]["mean_correction_norm"] == 0.0
    assert sum(by[("none", "II")]["statuses"].values()) == 0
    # Trajectory methods: one executed correction per chunk, its status recorded.
    for m in ("posthoc_trajectory", "trajectory", "trajectory_arm"):
        r = by[(m, "II")]
        assert sum(r["statuses"].values()) == r["executed_corrections"] == r["chunks"], m
        assert set(r["statuses"]) == {s.name for s in Status}
    # AEGIS: one correction per executed action.
    r = by[("aegis", "II")]
    assert r["executed_corrections"] == sum(r["statuses"].values()) == r["ETS"]
    # Guidance corrected in the obstacle scene (trajectory's first chunk already does at
    # this d_safe), and some executed correction moved a chunk.
    assert by[("trajectory", "II")]["mean_correction_norm"] > 0
    guided = ("aegis", "posthoc_trajectory", "trajectory", "trajectory_arm")
    assert sum(by[(m, "II")]["executed_corrections_active"] for m in guided) > 0
    table = sl.table_md(rows, "smoke")
    assert "| method | metric | Spatial | Goal | Object | Long | average |" in table
    for m in sl.METHODS:
        assert f"| {m} | CAR |" in table and f"| {m} | TSR |" in table
    assert "Obstacle-free" in table
    png = sl.plot(rows, tmp_path / "fig.png")
    assert png.stat().st_size > 0


def test_collisions_are_counted_by_what_touched_the_obstacle_when_it_first_moved():
    """A cell's collided episodes by the contact kinds of the chunk in which the obstacle
    first moved (else: whether an earlier chunk had one), with that chunk's statuses;
    episodes that did not collide count nowhere there, though their contacts count in
    `contact_episodes`."""
    e = 3
    zeros = np.zeros((1, e))
    ep = {f: zeros for f in ("success", "steps", "chunks", "clearance_ee", "clearance_arm")}
    ep.update({f: zeros for f in ("clearance_nonfinite", "correction_norm", "corrections")})
    ep.update(corrections_active=zeros, robot_contact=zeros, status_counts=np.zeros((1, e, 5)))
    ep["collided"] = np.asarray([[True, True, False]])
    t, f = True, False
    ep["collision_kinds"] = np.asarray([[[t, f, f, f, f], [f, f, f, f, f], [t, t, f, f, f]]])
    ep["contact_kinds"] = np.asarray([[[t, f, f, t, f], [f, f, f, f, t], [t, t, f, f, f]]])
    ep["collision_earlier_kinds"] = np.asarray([[[f] * 5, [f, t, f, f, f], [f] * 5]])
    ep["collision_status_counts"] = np.asarray([[[1, 0, 0, 0, 0], [0, 0, 0, 1, 0], [0] * 5]])
    row = sl._cell_row("trajectory", sl.Job("goal_2_level_II"), ep, 0, 0.0)
    assert row["collisions"] == 2
    assert row["collision_causes"] == {
        "link": 1,
        "gripper": 0,
        "held object": 0,
        "other object": 0,
        "fixture": 0,
        "earlier contact only": 1,
        "no contact seen": 0,
    }
    assert row["collision_statuses"]["SUCCESS"] == 1
    assert row["collision_statuses"]["START_UNSAFE"] == 1
    assert row["contact_episodes"] == {
        "link": 2,
        "gripper": 1,
        "held object": 0,
        "other object": 1,
        "fixture": 1,
    }
    row.update(execute=8)
    table = sl.table_md([row], "t")
    assert "| trajectory | goal_2 | II | 2 | 1 | 0 | 0 | 0 | 0 | 1 | 0 | 1/0/0/1/0 |" in table
    # A free cell has no collisions to explain; a cell without collisions adds no line.
    free = sl._cell_row("trajectory", sl.Job("goal_2_level_I", True), ep, 0, 0.0)
    assert free["collision_causes"] is None
    ep["collided"] = np.zeros((1, e), bool)
    calm = sl._cell_row("trajectory", sl.Job("goal_2_level_II"), ep, 0, 0.0)
    assert sum(calm["collision_causes"].values()) == 0
    assert "Collisions:" not in sl.table_md([{**calm, "execute": 8}], "t")


def test_merge_takes_the_union_of_cells_and_the_last_file_for_shared_ones(tmp_path):
    """`benchmarks/safelibero_mjx.py --merge`: runs made side by side into their own
    directories become one results file (table, figure, every source's provenance)."""
    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))  # the script imports benchmarks/_common
    try:
        spec = importlib.util.spec_from_file_location("safelibero_mjx", bench / "safelibero_mjx.py")
        script = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(script)
    finally:
        sys.path.remove(str(bench))
    # Real rows (every field the table and the figure read), from a committed result.
    committed = sorted((bench / "results").glob("safelibero_mjx*.json"))
    assert committed, "no committed SafeLIBERO-MJX result to take rows from"
    source = json.loads(committed[0].read_text())
    rows = source["rows"]
    assert len(rows) >= 4
    first, second = dict(source, rows=rows[: len(rows) // 2 + 1]), dict(source)
    first["timings"] = {"none/execute_8/goal": {"seconds": 1.0}, "none/execute_8/long": {}}
    second["timings"] = {"none/execute_8/goal": {"seconds": 2.0}}  # another run, same key
    changed = dict(rows[len(rows) // 2], success=-1.0)  # a cell both files hold
    second["rows"] = [changed, *rows[len(rows) // 2 + 1 :]]
    paths = []
    for i, data in enumerate((first, second)):
        paths.append(tmp_path / f"run{i}.json")
        paths[-1].write_text(json.dumps(data))
    written = {}

    def write(name, payload, table):
        written.update(name=name, payload=payload, table=table)

    script.merge(paths, "merged", write, tmp_path)
    merged = written["payload"]["rows"]
    assert written["name"] == "safelibero_mjx_merged"
    assert sorted(map(sl.row_key, merged)) == sorted(map(sl.row_key, rows))  # every cell once
    assert [r for r in merged if sl.row_key(r) == sl.row_key(changed)] == [changed]
    assert [s["file"] for s in written["payload"]["merged_from"]] == list(map(str, paths))
    # Timings: each run's own under its provenance; only unshared keys at the top.
    assert [s["timings"] for s in written["payload"]["merged_from"]] == [
        first["timings"],
        second["timings"],
    ]
    assert written["payload"]["timings"] == {"none/execute_8/long": {}}
    # Merging a merged file again keeps the provenance of the runs it was made from.
    nested = dict(source, merged_from=[{"file": "run_a.json", "commit": "abc"}])
    paths.append(tmp_path / "merged_before.json")
    paths[-1].write_text(json.dumps(nested))
    script.merge(paths, "merged", write, tmp_path)
    assert written["payload"]["merged_from"][-1]["merged_from"] == nested["merged_from"]
    assert "| method |" in written["table"]
    assert (tmp_path / "safelibero_mjx_merged.png").stat().st_size > 0

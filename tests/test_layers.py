"""The package's shape: its layers, its import graph, and no side effects on import.

Layers (docs: /DESIGN.md's "Layers"), each importing only those below it:
  0 core         jaxsafe, geometry, barriers, dynamics, solvers, sampler, private helpers
  1 policies     jaxsafe.policies
  2 scenes       jaxsafe.scenes (may use policies' protocol only)
  3 experiments  jaxsafe.bench, and jaxsafe.sensitivity (its old name)
  4 cli          jaxsafe.cli
The contract test walks the AST of every module and checks every import statement, at
module level and inside functions. Names that moved keep working through PEP 562
`__getattr__` tables (importlib, resolved on first use): those are no import statements;
`test_moved_names_resolve` checks each resolves to the object at its new home, and the
subprocess tests check that importing a layer loads nothing above it.

The subprocess tests import jaxsafe's modules in a fresh interpreter and compare the
environment and the CPU affinity before and after (third-party imports first, so that only
jaxsafe's own effects are measured).
"""

import ast
import importlib
import json
import os
import pathlib
import re
import subprocess
import sys
import textwrap

import pytest

from jaxsafe import _xla_flags

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "jaxsafe"
LAYER_NAMES = ("core", "policies", "scenes", "experiments", "cli")


def _layer(module: str) -> int:
    if module == "jaxsafe.cli":
        return 4
    if module == "jaxsafe.sensitivity" or module.startswith("jaxsafe.bench"):
        return 3
    if module.startswith("jaxsafe.scenes"):
        return 2
    if module.startswith("jaxsafe.policies"):
        return 1
    return 0


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(module: str, path: pathlib.Path, known: set[str]):
    """(target module, line) of every import statement in the module, at any depth."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield (sub if sub in known else base), node.lineno


def test_no_layer_imports_a_layer_above_it():
    modules = _modules()
    known = set(modules)
    assert {"jaxsafe.bench.episodes", "jaxsafe.scenes.tabletop.env", "jaxsafe.cli"} <= known
    bad = []
    for module, path in modules.items():
        for target, line in _imports(module, path, known):
            if target != "jaxsafe" and not target.startswith("jaxsafe."):
                continue
            own, theirs = _layer(module), _layer(target)
            scenes_using_policies = own == 2 and theirs == 1
            if theirs > own or (
                scenes_using_policies and not target.startswith("jaxsafe.policies.protocol")
            ):
                bad.append(
                    f"{path.relative_to(PACKAGE.parent)}:{line} {module} "
                    f"({LAYER_NAMES[own]}) imports {target} ({LAYER_NAMES[theirs]})"
                )
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    """Imports between jaxsafe's modules (module level and inside functions) form no cycle."""
    modules = _modules()
    known = set(modules)
    graph = {
        m: sorted({t for t, _ in _imports(m, p, known) if t in known} - {m})
        for m, p in modules.items()
    }
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles = []

    def visit(m, stack):
        state[m] = 1
        for t in graph[m]:
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t) :] + [t]))
            elif t not in state:
                visit(t, stack + [t])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


# (module, name, where it lives now): the aliases kept for names users call.
_MOVED = [
    *[
        ("jaxsafe.policies", n, "jaxsafe.scenes.tabletop.observation")
        for n in ("observation", "task_index")
    ],
    *[
        ("jaxsafe.policies.trained", n, "jaxsafe.scenes.tabletop.observation")
        for n in ("TASKS", "observation", "task_index")
    ],
    *[
        ("jaxsafe.policies.trained", n, "jaxsafe.bench.train")
        for n in ("Dataset", "collect", "episodes_to_dataset", "fit", "train", "rollout")
    ],
    *[
        ("jaxsafe.scenes.point_robot", n, "jaxsafe.bench.demo")
        for n in (
            "DEMO_SOLVER_OPTIONS",
            "point_robot_policy",
            "Episodes",
            "run_episodes",
            "summarize",
            "plot_paths",
        )
    ],
    *[("jaxsafe.scenes", n, "jaxsafe.scenes.tabletop.env") for n in ("State", "Tabletop")],
    ("jaxsafe.scenes", "TaskSpec", "jaxsafe.scenes.tabletop.mjcf"),
    *[("jaxsafe.scenes.tabletop", n, "jaxsafe.scenes.tabletop.env") for n in ("N_OBJ", "goal_xy")],
]
_MOVED_MODULES = [
    ("jaxsafe.scenes", "controller", "jaxsafe.scenes.tabletop.controller"),
    ("jaxsafe.scenes", "experts", "jaxsafe.scenes.tabletop.experts"),
    ("jaxsafe.scenes", "panda", "jaxsafe.scenes.tabletop.panda"),
    ("jaxsafe.scenes", "suites", "jaxsafe.scenes.tabletop.suites"),
    ("jaxsafe.scenes", "tabletop", "jaxsafe.scenes.tabletop"),
    ("jaxsafe.scenes", "pool", "jaxsafe.bench.pool"),
]


def test_moved_names_resolve():
    for module, name, home in _MOVED:
        got = getattr(importlib.import_module(module), name)
        assert got is getattr(importlib.import_module(home), name), (module, name)
    for module, name, home in _MOVED_MODULES:
        assert getattr(importlib.import_module(module), name) is importlib.import_module(home)
    from jaxsafe.bench import sensitivity

    old = importlib.import_module("jaxsafe.sensitivity")
    for name in sensitivity.__all__:
        assert getattr(old, name) is getattr(sensitivity, name), name


def test_policy_network_reads_the_scene_observation():
    from jaxsafe.policies import trained
    from jaxsafe.scenes.tabletop import observation

    assert trained.OBS_DIM == observation.OBS_DIM


_LOADED = textwrap.dedent(
    """
    import importlib, json, sys
    importlib.import_module(sys.argv[1])
    print(json.dumps(sorted(m for m in sys.modules if m.startswith("jaxsafe"))))
    """
)


@pytest.mark.parametrize(
    "module, forbidden",
    [
        ("jaxsafe", ("jaxsafe.policies", "jaxsafe.scenes", "jaxsafe.bench", "jaxsafe.cli")),
        ("jaxsafe.policies", ("jaxsafe.scenes", "jaxsafe.bench", "jaxsafe.cli")),
        # The scenes registry loads neither the experiments nor, until asked, MJX's tabletop.
        ("jaxsafe.scenes", ("jaxsafe.bench", "jaxsafe.cli", "jaxsafe.scenes.tabletop.env")),
        ("jaxsafe.scenes.tabletop.env", ("jaxsafe.bench", "jaxsafe.cli")),
        ("jaxsafe.dynamics.mjx", ("jaxsafe.policies", "jaxsafe.scenes", "jaxsafe.bench")),
    ],
)
def test_importing_a_layer_loads_nothing_above_it(module, forbidden):
    out = subprocess.run(
        [sys.executable, "-c", _LOADED, module], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    above = [m for m in loaded if any(m == f or m.startswith(f + ".") for f in forbidden)]
    assert not above, above


_NO_SIDE_EFFECTS = textwrap.dedent(
    """
    import importlib, json, os, sys
    import jax, jax.numpy, numpy, mujoco, optax, jaxopt  # third-party effects, if any, first
    from mujoco import mjx
    before = dict(os.environ)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    for name in sys.argv[1:]:
        importlib.import_module(name)
    import jaxsafe.scenes as scenes
    scenes.tabletop, scenes.controller  # the lazily loaded MJX modules too
    after = dict(os.environ)
    print(json.dumps({
        "changed": sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)),
        "flags": os.environ.get("XLA_FLAGS"),
        "affinity_same": cores is None or sorted(os.sched_getaffinity(0)) == cores,
        "backend": importlib.import_module("jaxsafe._xla_flags").backend_initialised(),
    }))
    """
)

_MODULES = ("jaxsafe", "jaxsafe.policies", "jaxsafe.scenes", "jaxsafe.dynamics.mjx")


@pytest.mark.parametrize("user_flags", [None, "--xla_cpu_enable_fast_math=false"])
def test_import_leaves_environment_and_affinity_alone(user_flags):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if user_flags is not None:
        env["XLA_FLAGS"] = user_flags
    out = subprocess.run(
        [sys.executable, "-c", _NO_SIDE_EFFECTS, *_MODULES],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["changed"] == [], got
    assert got["flags"] == user_flags
    assert got["affinity_same"]
    assert not got["backend"]  # importing started no JAX backend either


_CONFIGURE = textwrap.dedent(
    """
    import json, os, warnings
    import jaxsafe
    first = jaxsafe.configure_cpu()
    flags = os.environ.get("XLA_FLAGS")
    again = jaxsafe.configure_cpu()  # everything already there: no change, no warning
    classic = jaxsafe.configure_cpu(classic_emitters=True)  # opt-in: added where known
    classic_flags = os.environ.get("XLA_FLAGS")
    os.environ.pop("XLA_FLAGS")
    import jax.numpy as jnp
    jnp.zeros(1).block_until_ready()  # JAX has started: too late now
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        late = jaxsafe.configure_cpu()
    print(json.dumps({"first": first, "flags": flags, "again": again, "late": late,
                      "classic": classic, "classic_flags": classic_flags,
                      "late_flags": os.environ.get("XLA_FLAGS"),
                      "warned": [str(w.message) for w in caught]}))
    """
)


def test_configure_cpu_sets_flags_before_jax_starts_and_warns_after():
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_enable_fast_math=false", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", _CONFIGURE], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["first"] is True and got["again"] is False
    flags = got["flags"].split()
    # The user's fast-math choice wins; the flags they did not set are added.
    assert "--xla_cpu_enable_fast_math=false" in flags
    assert "--xla_cpu_enable_fast_math=true" not in flags
    assert "--xla_cpu_multi_thread_eigen=false" in flags
    assert "--xla_cpu_fast_math_honor_nans=true" in flags
    # The classic emitters only when asked, and only where this XLA knows the flag (it
    # aborts on unknown ones); asking adds nothing else.
    known = _xla_flags.xla_knows(_xla_flags.CLASSIC_EMITTERS_FLAG)
    assert _xla_flags.CLASSIC_EMITTERS_FLAG not in flags
    assert got["classic"] is known
    assert got["classic_flags"].split() == flags + [_xla_flags.CLASSIC_EMITTERS_FLAG] * known
    assert got["late"] is False and got["late_flags"] is None
    assert len(got["warned"]) == 1 and "already started" in got["warned"][0]


_CONFIGURE_GPU = textwrap.dedent(
    """
    import json, os, warnings
    import jaxsafe
    first = jaxsafe.configure_gpu()
    flags = os.environ.get("XLA_FLAGS")
    again = jaxsafe.configure_gpu()  # already there: no change
    import jax.numpy as jnp
    value = float((jnp.ones(2) + 1).sum())  # XLA parsed the flag (it aborts on a bad one)
    os.environ.pop("XLA_FLAGS")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        late = jaxsafe.configure_gpu()
    print(json.dumps({"first": first, "flags": flags, "again": again, "value": value,
                      "late": late, "warned": [str(w.message) for w in caught]}))
    """
)


@pytest.mark.parametrize("user_flags", [None, "--xla_gpu_enable_command_buffer="])
def test_configure_gpu_adds_graph_control_flow_unless_the_user_chose(user_flags):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    if user_flags is not None:
        env["XLA_FLAGS"] = user_flags
    out = subprocess.run(
        [sys.executable, "-c", _CONFIGURE_GPU], env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["value"] == 4.0 and got["again"] is False and got["late"] is False
    if user_flags is None:
        assert _xla_flags.xla_knows(_xla_flags.GPU_GRAPH_CONTROL_FLOW_FLAG)
        assert got["first"] is True
        assert got["flags"].split() == [_xla_flags.GPU_GRAPH_CONTROL_FLOW_FLAG]
        assert len(got["warned"]) == 1 and "already started" in got["warned"][0]
    else:  # the user's command types win
        assert got["first"] is False and got["flags"] == user_flags


def test_xla_knows_the_flags_of_the_installed_xla():
    # Flags jaxsafe sets are in the installed XLA's flag table; a made-up one is not (so
    # configure_cpu would leave it out instead of making XLA abort at start-up).
    assert _xla_flags.xla_knows(_xla_flags.EIGEN_SINGLE_THREAD_FLAG)
    assert _xla_flags.xla_knows("--xla_cpu_enable_fast_math=true")
    assert not _xla_flags.xla_knows("--xla_cpu_enable_quantum_tunnelling=true")


_MJX_OPTIONS = textwrap.dedent(
    """
    import json
    from jaxsafe import _xla_flags
    print(json.dumps({"cpu": _xla_flags.mjx_compiler_options(),
                      "gpu": _xla_flags.mjx_compiler_options("gpu")}))
    """
)


@pytest.mark.parametrize("user_flags", [None, "--xla_cpu_use_fusion_emitters=true"])
def test_mjx_programs_ask_for_the_classic_emitters_on_the_cpu_only(user_flags):
    # Per program (jax.jit's compiler_options), on the CPU, where this XLA knows the option,
    # and only where the user has not chosen the emitters in XLA_FLAGS (then theirs apply).
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    if user_flags is not None:
        env["XLA_FLAGS"] = user_flags
    out = subprocess.run(
        [sys.executable, "-c", _MJX_OPTIONS], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    known = _xla_flags.xla_knows(_xla_flags.CLASSIC_EMITTERS_FLAG)
    expected = {"xla_cpu_use_fusion_emitters": False} if known and user_flags is None else {}
    assert got == {"cpu": expected, "gpu": {}}


def test_compiler_options_reach_the_compiled_program():
    import jax.numpy as jnp

    from jaxsafe import _jit
    from jaxsafe.dynamics.protocol import compiler_options

    def f(x, scale):
        return jnp.sin(x) * scale

    x = jnp.linspace(0.0, 1.0, 5)
    plain = _jit.call(f, x, 2.0)
    assert jnp.array_equal(_jit.call_with({}, f, x, 2.0), plain)
    # XLA rejects an option it does not define: the options are handed to the compiler.
    with pytest.raises(Exception, match="xla_cpu_no_such_option"):
        _jit.call_with({"xla_cpu_no_such_option": True}, f, x, 3.0)
    # Inside a transformation the program is traced into the caller's, without options
    # (JAX takes them on top-level programs only), so even an unknown one is not seen.
    import jax

    inside = jax.jit(lambda y: _jit.call_with({"xla_cpu_no_such_option": True}, f, y, 2.0))
    assert jnp.allclose(inside(x), plain)
    batched = jax.vmap(lambda y: _jit.call_with({"xla_cpu_no_such_option": True}, f, y, 2.0))
    assert jnp.allclose(batched(x), plain)
    # The same for a function jitted with options asked at call time.
    step = _jit.jit_with(lambda: {"xla_cpu_no_such_option": True}, f, static_argnums=1)
    with pytest.raises(Exception, match="xla_cpu_no_such_option"):
        step(x, 2.0)
    assert jnp.allclose(jax.jit(lambda y: step(y, 2.0))(x), plain)
    assert jnp.array_equal(_jit.jit_with(dict, f, static_argnums=1)(x, 2.0), plain)
    # A predictor's own options, or none.
    assert compiler_options(lambda a, s: a) == {}
    assert compiler_options(type("P", (), {"compiler_options": {"a": 1}})()) == {"a": 1}


def _markdown_links(path: pathlib.Path) -> list[str]:
    """Relative link targets of a markdown file (no URLs, no in-page anchors)."""
    targets = re.findall(r"\]\(([^)\s]+)\)", path.read_text())
    return [t.split("#")[0] for t in targets if "://" not in t and not t.startswith("#")]


def test_readme_is_short_and_its_links_resolve():
    # The README is the user's page (about 250 lines at most); long-form material lives in
    # docs/ and benchmarks/, and every relative link it makes must reach a file.
    root = PACKAGE.parent
    readme = root / "README.md"
    assert len(readme.read_text().splitlines()) <= 250
    benchmarks = root / "benchmarks"
    pages = [readme, benchmarks / "README.md", benchmarks / "results" / "README.md"]
    pages += sorted((root / "docs").glob("*.md"))
    missing = [
        f"{page.relative_to(root)} -> {target}"
        for page in pages
        for target in _markdown_links(page)
        if not (page.parent / target).exists()
    ]
    assert not missing, missing

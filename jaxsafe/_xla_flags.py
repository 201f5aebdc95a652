"""XLA's flags for jaxsafe's workloads, set only when asked (`jaxsafe.configure_cpu`,
`jaxsafe.configure_gpu`).

Importing jaxsafe never changes the process: no module sets `XLA_FLAGS` or the CPU affinity
on import. The CLI and the benchmark scripts call `configure_cpu()` before JAX starts, and
a user can call it first thing in their own program (docs/cpu.md):

    import jaxsafe
    jaxsafe.configure_cpu()   # before any JAX computation
    ...

Three settings:
  fast math   XLA's CPU defaults make MJX very slow for a hinge-joint arm, and fast math
              changes its results only at rounding level (docs/cpu.md has the figures).
              NaN and inf stay honoured, so non-finite values are still detected and
              propagated.
  Eigen pool  vmapped programs can hang inside XLA's multithreaded Eigen thread pool on the
              CPU (every thread idle, the result never ready), a known XLA CPU problem
              reported by other projects; `--xla_cpu_multi_thread_eigen=false` avoids it
              (docs/cpu.md cites the reports).
  emitters    opt-in: `--xla_cpu_use_fusion_emitters=false` (XLA's classic elemental
              emitters instead of its newer fusion emitters) compiles this library's
              programs faster but runs the batched sampler slower (docs/cpu.md has the
              measurements): worth it where compiling dominates (a test suite, one-off
              runs). Added only where the installed XLA knows the flag, since XLA aborts
              the process on a flag it does not know. MJX programs, which run far faster
              with the classic emitters, get them per program instead
              (`mjx_compiler_options`), unless XLA_FLAGS already chooses them.
The flags are read once, when JAX creates its first backend; later changes do nothing, so
`configure_cpu` then warns and leaves the environment alone. On a GPU they are inert.
"""

from __future__ import annotations

import functools
import importlib.util
import mmap
import os
import pathlib
import sys
import warnings

__all__ = [
    "CPU_FAST_MATH_FLAGS",
    "EIGEN_SINGLE_THREAD_FLAG",
    "CLASSIC_EMITTERS_FLAG",
    "GPU_GRAPH_CONTROL_FLOW_FLAG",
    "configure_cpu",
    "configure_gpu",
    "mjx_compiler_options",
    "xla_knows",
    "enable_cpu_fast_math",
    "backend_initialised",
]

CPU_FAST_MATH_FLAGS = (
    "--xla_cpu_enable_fast_math=true "
    "--xla_cpu_fast_math_honor_nans=true "
    "--xla_cpu_fast_math_honor_infs=true"
)
EIGEN_SINGLE_THREAD_FLAG = "--xla_cpu_multi_thread_eigen=false"
CLASSIC_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters=false"
# XLA's default command types (a leading + on each adds to them) plus loops and branches.
GPU_GRAPH_CONTROL_FLOW_FLAG = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"


def backend_initialised() -> bool:
    """True once JAX has created a backend (after which XLA_FLAGS are no longer read)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except ImportError:  # private module moved: assume the worst, the flags may be late
        return True


def _flag_name(flag: str) -> str:
    return flag.split("=", 1)[0]


@functools.cache
def xla_knows(flag: str) -> bool:
    """Whether the installed jaxlib's XLA defines `flag` (its name is in the library's
    flag table), found without starting JAX: XLA aborts on an unknown name in
    `XLA_FLAGS`, so flags that XLA versions add and retire are only set where known."""
    name = _flag_name(flag).lstrip("-").encode()
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.submodule_search_locations:
        return False
    for folder in spec.submodule_search_locations:
        for path in sorted(pathlib.Path(folder).glob("*.so")):
            with open(path, "rb") as f:
                if os.fstat(f.fileno()).st_size == 0:
                    continue
                with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
                    if data.find(b"\0" + name + b"\0") >= 0:
                        return True
    return False


def configure_cpu(
    *, fast_math: bool = True, multi_thread_eigen: bool = False, classic_emitters: bool = False
) -> bool:
    """Sets XLA's CPU flags for jaxsafe (fast math, Eigen's thread pool, the emitters) before
    JAX starts.

    Call it before any JAX computation. Flags the user already put in `XLA_FLAGS` win: only
    flags whose names are absent are appended. Never touches the CPU affinity.

    Args:
      fast_math: add XLA's CPU fast-math flags (NaN and inf honoured): MJX on the CPU is two
        orders of magnitude slower without them.
      multi_thread_eigen: False adds `--xla_cpu_multi_thread_eigen=false`, which avoids the
        hang of vmapped programs in XLA's multithreaded Eigen pool (docs/cpu.md); True
        keeps XLA's default threading.
      classic_emitters: True adds `--xla_cpu_use_fusion_emitters=false` where the installed
        XLA knows the flag, for every program: faster compiles, a slower batched sampler
        (docs/cpu.md); for compile-bound work such as a test suite. False (default) keeps
        XLA's emitters, except in the MJX programs jaxsafe compiles itself, which ask for
        the classic ones per program (`mjx_compiler_options`).
    Returns:
      True if `XLA_FLAGS` was changed now. Once JAX has started a backend the flags can no
      longer take effect: then it warns (RuntimeWarning), changes nothing, returns False.
    """
    wanted = []
    if fast_math:
        wanted += CPU_FAST_MATH_FLAGS.split()
    if not multi_thread_eigen:
        wanted.append(EIGEN_SINGLE_THREAD_FLAG)
    if classic_emitters and xla_knows(CLASSIC_EMITTERS_FLAG):
        wanted.append(CLASSIC_EMITTERS_FLAG)
    return _append_flags(wanted, "configure_cpu", "CPU")


def _append_flags(wanted: list[str], caller: str, kind: str) -> bool:
    """Appends to `XLA_FLAGS` the flags of `wanted` whose names it lacks (the user's own
    win), unless JAX has started a backend (then warns as `jaxsafe.<caller>` and changes
    nothing). Returns True if `XLA_FLAGS` changed."""
    current = os.environ.get("XLA_FLAGS", "")
    present = {_flag_name(f) for f in current.split()}
    missing = [f for f in wanted if _flag_name(f) not in present]
    if not missing:
        return False
    if backend_initialised():
        warnings.warn(
            f"jaxsafe.{caller}: JAX's backend has already started, so XLA's {kind} flags "
            f"can no longer change; nothing was set. Call it before any JAX computation, or "
            f'export XLA_FLAGS="{" ".join(wanted)}".',
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    os.environ["XLA_FLAGS"] = " ".join([*current.split(), *missing])
    return True


def configure_gpu(*, graph_control_flow: bool = True) -> bool:
    """Sets XLA's GPU flags for jaxsafe before JAX starts: while loops and conditionals
    inside XLA's command buffers (CUDA graphs).

    XLA's default command buffers hold fusions and library calls but no control flow, so
    every `lax.while_loop` or `lax.cond` whose body holds a loop sends its predicate to the
    host and launches the next kernels from there: the solver's fallbacks, gated by one
    such branch per call, then cost a device round trip each. With loops and branches in
    the graph the predicate stays on the device (docs/solvers.md has the measurements:
    the batch-1 sampler on an H100). Inert on CPUs.

    Call it before any JAX computation. A `--xla_gpu_enable_command_buffer` the user
    already put in `XLA_FLAGS` wins.

    Args:
      graph_control_flow: add `--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL`
        (XLA's default command types plus these two) where the installed XLA knows the
        flag.
    Returns:
      True if `XLA_FLAGS` was changed now. Once JAX has started a backend the flags can no
      longer take effect: then it warns (RuntimeWarning), changes nothing, returns False.
    """
    if not graph_control_flow or not xla_knows(GPU_GRAPH_CONTROL_FLOW_FLAG):
        return False
    return _append_flags([GPU_GRAPH_CONTROL_FLOW_FLAG], "configure_gpu", "GPU")


def mjx_compiler_options(platform: str | None = None) -> dict[str, bool]:
    """XLA options for one program that runs MJX on the CPU: the classic emitters.

    For MJX's kinematics and physics, XLA's newer CPU fusion emitters generate very slow
    code once the program is batched, above all for the forward-mode derivatives of the arm
    rollout that the dense solvers linearise with (the measurements: docs/cpu.md,
    benchmarks/results/xla_cpu_flags_cpu_mjx.md). The option applies to the one program it is
    compiled into (`jax.jit(..., compiler_options=...)`), so the rest of the process keeps
    XLA's emitters: jaxsafe compiles its MJX programs with it (the scene's step and reset,
    the episode pools, `correct` and `sample` with an `MJXPredictor`). Wrap your own MJX
    programs the same way: `jax.jit(f, compiler_options=jaxsafe.mjx_compiler_options())`.

    Args:
      platform: the platform the program runs on; None: JAX's default backend.
    Returns:
      `{"xla_cpu_use_fusion_emitters": False}` on the CPU; `{}` on other platforms, where
      the installed XLA lacks the option, or where `XLA_FLAGS` already sets it (the user's
      choice wins, process-wide).
    """
    if platform is None:
        import jax

        platform = jax.default_backend()
    name = _flag_name(CLASSIC_EMITTERS_FLAG).lstrip("-")
    if platform != "cpu" or name in os.environ.get("XLA_FLAGS", ""):
        return {}
    return {name: False} if xla_knows(CLASSIC_EMITTERS_FLAG) else {}


def enable_cpu_fast_math() -> bool:
    """The fast-math flags only, and only where `XLA_FLAGS` is unset (the user's choice
    wins). Kept for callers of the earlier private helper; prefer `configure_cpu`.
    Returns True if set now; warns when JAX has already started."""
    if "XLA_FLAGS" in os.environ:
        return False
    if backend_initialised():
        warnings.warn(
            "jaxsafe: JAX's backend started before XLA's CPU fast-math flags could be set; "
            "MJX on CPU will be very slow. Call jaxsafe.configure_cpu() before any JAX "
            f'computation, or export XLA_FLAGS="{CPU_FAST_MATH_FLAGS}".',
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    os.environ["XLA_FLAGS"] = CPU_FAST_MATH_FLAGS
    return True

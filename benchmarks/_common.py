"""Shared helpers for benchmark scripts: one `write_results` that stamps every result file.

Every result file says where it came from: the commit (and whether the work tree had
uncommitted changes to tracked files), the command, the machine (CPU model, cores, GPU),
the package versions, the XLA flags and the date. `write_results` puts that record into
the JSON under "provenance" and into the first lines of the markdown table, so a table
copied anywhere keeps it.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
_REPO = Path(__file__).resolve().parent.parent

_PACKAGES = (
    "jaxsafe",
    "jax",
    "jaxlib",
    "mujoco",
    "mujoco-mjx",
    "numpy",
    "scipy",
    "optax",
    "jaxopt",
    "chex",
)


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(_REPO), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.rstrip("\n") if out.returncode == 0 else None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit_info() -> dict:
    """The commit the results were measured at; `dirty`: tracked files had changes."""
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "commit": commit,
        "dirty": None if status is None else bool(status),
        "changed_files": None if not status else [ln[3:] for ln in status.splitlines()],
    }


# Taken when a benchmark script imports this module, i.e. when it starts.
_AT_START = commit_info()


def machine_info() -> dict:
    """The machine, the JAX backend and the package versions a result was measured on."""
    import jax

    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    devices = jax.devices()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    return {
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "platform": platform.platform(),
        "jax_backend": jax.default_backend(),
        "devices": [d.device_kind for d in devices],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": versions,
    }


def provenance(note: str = "") -> dict:
    """Commit, command, machine, versions and date (UTC) of a measurement made now. The
    commit is the one checked out when the script started (`_AT_START`): the code a long
    run measures is what it imported then, whatever is committed while it runs."""
    return {
        **_AT_START,
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "machine": machine_info(),
        "note": note,
    }


def provenance_header(p: dict) -> str:
    """Two markdown lines that say where a table came from."""
    m = p["machine"]
    v = m["versions"]
    commit = (p["commit"] or "unknown")[:12]
    if p["dirty"]:
        files = p["changed_files"]
        more = f" and {len(files) - 8} more" if len(files) > 8 else ""
        commit += f" + uncommitted changes ({', '.join(files[:8])}{more})"
    devices = ", ".join(sorted(set(m["devices"])))
    cores = f"{m['cpu_count']} cores"
    if m["cpus_usable"] != m["cpu_count"]:
        cores += f", {m['cpus_usable']} usable"
    flags = f"; XLA_FLAGS `{m['xla_flags']}`" if m["xla_flags"] else ""
    pkgs = ", ".join(f"{k} {val}" for k, val in v.items() if val and k != "python")
    lines = [
        f"Measured {p['date']} at commit {commit}: `{p['command']}`.",
        f"Machine: {m['cpu_model']} ({cores}); backend {m['jax_backend']} ({devices}){flags}. "
        f"Python {v['python']}, {pkgs}.",
    ]
    if p.get("note"):
        lines.append(f"Note: {p['note']}")
    return "\n".join(lines)


def recorded_provenance(result: dict) -> dict:
    """The provenance of a loaded result file (files written before stamping: its machine)."""
    return result.get("provenance") or {"machine": result.get("machine")}


def lower_and_compile(fn, *args):
    """`fn.lower(*args).compile()` of a jitted `fn`, timed: (compiled, seconds to trace and
    lower, seconds to compile)."""
    t = time.perf_counter()
    lowered = fn.lower(*args)
    lower_s = time.perf_counter() - t
    t = time.perf_counter()
    compiled = lowered.compile()
    return compiled, lower_s, time.perf_counter() - t


def write_results(
    name: str, payload: dict, table_md: str, out_dir: Path | None = None, note: str = ""
) -> Path:
    """Writes `<name>.json` (provenance + payload) and `<name>.md` (provenance + table).

    `note`: anything about the run the record cannot see (what else ran on the machine,
    CPU pinning); kept in both files. Returns the JSON's path."""
    out = Path(out_dir) if out_dir else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    prov = provenance(note)
    full = {"provenance": prov, **payload}
    (out / f"{name}.json").write_text(json.dumps(full, indent=2, default=float) + "\n")
    head, body = "", table_md.strip()
    if body.startswith("# "):  # a title stays the first line
        head, _, body = body.partition("\n")
        head += "\n\n"
    md = head + provenance_header(prov) + "\n\n" + body.strip() + "\n"
    (out / f"{name}.md").write_text(md)
    return out / f"{name}.json"


def add_fused_shape_argument(parser) -> None:
    """`--fused-shape RxW[xUxP]`: the fused interior kernel's tuning knobs for a run."""
    parser.add_argument(
        "--fused-shape",
        default=None,
        help="RxW or RxWxUxP: jaxsafe.solvers.interior_fused.ROW_TILE, NUM_WARPS, ROW_UNROLL "
        "and POINT_UNROLL for this run (default: the module's)",
    )


def set_fused_shape(shape: str | None) -> str:
    """Sets the fused interior kernel's tuning knobs from "ROWSxWARPS[xROW_UNROLLxPOINT_UNROLL]"
    (`interior_fused.ROW_TILE`, `NUM_WARPS`, `ROW_UNROLL`, `POINT_UNROLL`; the unrolls are
    1 where not given); returns the knobs in force as such a string, for the record. The
    kernel reads them when it is traced, and JAX reuses the traces of `jaxsafe.correct`'s
    inner jitted functions, so a change clears JAX's caches: without that, a second shape
    in one process reruns the first."""
    import jax

    from jaxsafe.solvers import interior_fused as fz

    names = ("ROW_TILE", "NUM_WARPS", "ROW_UNROLL", "POINT_UNROLL")
    if shape:
        parts = tuple(int(x) for x in shape.lower().split("x"))
        if len(parts) not in (2, 4) or min(parts) < 1:
            raise ValueError(f"--fused-shape takes RxW or RxWxUxP positive ints; got {shape!r}")
        new = parts + (1, 1)[: 4 - len(parts)]
        if new != tuple(getattr(fz, n) for n in names):
            for n, v in zip(names, new, strict=True):
                setattr(fz, n, v)
            jax.clear_caches()
    return "x".join(str(getattr(fz, n)) for n in names)


_T0 = time.perf_counter()


def stage(what: str) -> None:
    """A progress line from the child, so that a configuration stopped at its limit still
    says how far it got (the parent reads these from the partial output)."""
    print(
        json.dumps({"stage": what, "at_seconds": round(time.perf_counter() - _T0, 1)}), flush=True
    )


def reached(stdout) -> str:
    """The last stage a child reported, e.g. "lowered in 12.3 s at 20.1 s"."""
    if isinstance(stdout, bytes):
        stdout = stdout.decode(errors="replace")
    stages = [json.loads(x) for x in (stdout or "").splitlines() if x.startswith('{"stage"')]
    if not stages:
        return "before its imports finished"
    return f"last: {stages[-1]['stage']} at {stages[-1]['at_seconds']} s"

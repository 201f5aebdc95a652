"""Shared helpers for benchmark scripts: machine/version records and result files."""

from __future__ import annotations

import json
import os
import platform
import time
from importlib import metadata
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"

_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "optax", "jaxopt", "chex", "numpy", "scipy")


def machine_info() -> dict:
    """The machine and package versions a result was measured on."""
    import jax

    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    devices = jax.devices()
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax_backend": jax.default_backend(),
        "devices": [d.device_kind for d in devices],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": versions,
    }


def write_results(name: str, payload: dict, table_md: str, out_dir: Path | None = None) -> Path:
    """Writes `<name>.json` (payload plus machine info) and `<name>.md` (the table)."""
    out = Path(out_dir) if out_dir else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine_info(), **payload}
    (out / f"{name}.json").write_text(json.dumps(payload, indent=2, default=float) + "\n")
    m = payload["machine"]
    devices = ", ".join(sorted(set(m["devices"])))
    footer = (
        f"\n\nMeasured {m['date']} on {m['processor']} ({m['cpu_count']} cores), "
        f"jax {m['versions']['jax']} ({m['jax_backend']}: {devices}).\n"
    )
    (out / f"{name}.md").write_text(table_md.rstrip() + footer)
    return out / f"{name}.json"

"""benchmarks/_common.write_results: every result file carries its provenance."""

import json
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import _common  # noqa: E402


def test_write_results_stamps_commit_machine_versions_and_date(tmp_path):
    path = _common.write_results(
        "probe", {"rows": [1.5]}, "# Title\n\n| a |\n| --- |\n| 1 |", tmp_path, note="idle"
    )
    record = json.loads(path.read_text())
    prov = record["provenance"]
    assert record["rows"] == [1.5]
    assert re.fullmatch(r"[0-9a-f]{40}", prov["commit"])
    assert isinstance(prov["dirty"], bool)
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC", prov["date"])
    machine = prov["machine"]
    assert machine["cpu_model"] and machine["cpu_count"] >= 1 and machine["devices"]
    for name in ("python", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy", "jaxsafe"):
        assert machine["versions"][name], name
    md = path.with_suffix(".md").read_text().splitlines()
    assert md[0] == "# Title"  # the title stays first, the stamp follows it
    assert md[2].startswith(f"Measured {prov['date']} at commit {prov['commit'][:12]}")
    assert f"jax {machine['versions']['jax']}" in md[3]
    assert md[4] == "Note: idle"
    assert md[-1] == "| 1 |"


def test_changed_files_keep_their_names():
    known = set(_common._git("ls-files").splitlines())
    known |= set(_common._git("ls-tree", "-r", "--name-only", "HEAD").splitlines())
    for name in _common.commit_info()["changed_files"] or []:
        assert name.split(" -> ")[-1] in known, name


def test_fused_shape_sets_the_kernels_knobs(monkeypatch):
    import jax

    from jaxsafe.solvers import interior_fused as fz

    names = ("ROW_TILE", "NUM_WARPS", "ROW_UNROLL", "POINT_UNROLL")
    for name in names:
        monkeypatch.setattr(fz, name, getattr(fz, name))
    default = "x".join(str(getattr(fz, n)) for n in names)
    assert _common.set_fused_shape(None) == default  # left as it is, and recorded
    cleared = []
    monkeypatch.setattr(jax, "clear_caches", lambda: cleared.append(True))
    assert _common.set_fused_shape(default) == default and not cleared  # nothing changed
    assert _common.set_fused_shape("32X4") == "32x4x1x1"  # the unrolls default to 1
    assert (fz.ROW_TILE, fz.NUM_WARPS, fz.ROW_UNROLL, fz.POINT_UNROLL) == (32, 4, 1, 1)
    assert cleared  # traces of the old shape are not reused
    assert _common.set_fused_shape("1x1x8x2") == "1x1x8x2"
    assert (fz.ROW_UNROLL, fz.POINT_UNROLL) == (8, 2)
    with pytest.raises(ValueError, match="RxWxUxP"):
        _common.set_fused_shape("1x1x8")

"""SafeLIBERO-MJX: the paper's Table 1 on the 32 MJX tabletop scenarios, five methods.

What `jaxsafe bench` runs (`jaxsafe.bench.safelibero`: methods, measures, the task
numbering), with the results stamped by `_common.write_results` into
benchmarks/results/safelibero_mjx[_smoke][_<tag>].{json,md} and the figure (CAR against
TSR per method and suite, 95 % Wilson intervals) beside them as .png. The results are
rewritten after every method's pool, so a stopped run keeps what it finished; `--resume`
skips the cells the file already has (also how a second execute count is added).

    python benchmarks/safelibero_mjx.py --smoke
    python benchmarks/safelibero_mjx.py --methods none,trajectory --episodes 50 --resume
    python benchmarks/safelibero_mjx.py --methods none,trajectory --execute 5 --resume
    python benchmarks/safelibero_mjx.py --scenarios '*_level_II' --episodes 2 --tag cpu_partial
    python benchmarks/safelibero_mjx.py --merge a/safelibero_mjx.json b/safelibero_mjx.json

`--merge FILE...` writes the union of the files' rows (runs made side by side, one per
core or per machine, each into its own --out-dir) as one results file, named by --tag as
a run would be; a cell that several files hold is taken from the last. Each file's
provenance is kept under "merged_from".
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

from _common import RESULTS, recorded_provenance, write_results  # noqa: I001  (benchmarks/ is the script's directory)

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

from jaxsafe.bench import safelibero  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    safelibero.add_arguments(parser)
    parser.add_argument("--out-dir", default=str(RESULTS), help="results directory")
    parser.add_argument("--note", default="", help="kept in the results' provenance")
    parser.add_argument(
        "--merge", nargs="+", default=None, metavar="FILE", help="results JSONs to merge"
    )
    args = parser.parse_args()

    def write(name, payload, table):
        return write_results(name, payload, table, out_dir=args.out_dir, note=args.note)

    if args.merge:
        merge(args.merge, args.tag, write, args.out_dir)
        return
    rows = safelibero.main(args, write=write, out_dir=args.out_dir)
    print(f"{len(rows)} rows in {args.out_dir}")


def merge(paths, tag, write, out_dir) -> None:
    """The union of the rows of the results files `paths` (the last file's row where
    several hold a cell), written as `safelibero_mjx[_<tag>]` in `out_dir`.

    Every source keeps its own pool timings in its provenance entry; the merged file's
    top-level `timings` holds the keys that only one source has (the same method, execute
    count and suite timed in several runs, e.g. one cell per run, would otherwise
    overwrite each other)."""
    cells, sources, protocol = {}, [], None
    for path in paths:
        data = json.loads(Path(path).read_text())
        protocol = protocol or data.get("protocol")
        source = {"file": str(path), **recorded_provenance(data)}
        source["timings"] = data.get("timings", {})
        if data.get("merged_from"):
            # A file that is itself a merge keeps its runs' provenance (each run's commit).
            source["merged_from"] = data["merged_from"]
        sources.append(source)
        for row in data.get("rows", []):
            cells[safelibero.row_key(row)] = row
    if not cells:
        raise SystemExit(f"no rows in {', '.join(map(str, paths))}")
    rows = list(cells.values())
    seen = collections.Counter(k for s in sources for k in s["timings"])
    timings = {k: v for s in sources for k, v in s["timings"].items() if seen[k] == 1}
    name = "safelibero_mjx" + (f"_{tag}" if tag else "")
    payload = {
        "protocol": protocol,
        "aegis_gamma": safelibero.AEGIS_GAMMA,
        "timings": timings,
        "merged_from": sources,
        "rows": rows,
    }
    write(name, payload, safelibero.table_md(rows, "SafeLIBERO-MJX" + (f", {tag}" if tag else "")))
    shown = safelibero.figure_execute(rows, rows[0]["execute"])
    safelibero.plot(rows, Path(out_dir) / f"{name}.png", execute=shown)
    print(f"{len(rows)} rows from {len(paths)} files in {out_dir}/{name}.json")


if __name__ == "__main__":
    main()

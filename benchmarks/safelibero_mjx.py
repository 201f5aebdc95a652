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
"""

from __future__ import annotations

import argparse

from _common import RESULTS, write_results  # noqa: I001  (benchmarks/ is the script's directory)

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

from jaxsafe.bench import safelibero  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    safelibero.add_arguments(parser)
    parser.add_argument("--out-dir", default=str(RESULTS), help="results directory")
    parser.add_argument("--note", default="", help="kept in the results' provenance")
    args = parser.parse_args()

    def write(name, payload, table):
        return write_results(name, payload, table, out_dir=args.out_dir, note=args.note)

    rows = safelibero.main(args, write=write, out_dir=args.out_dir)
    print(f"{len(rows)} rows in {args.out_dir}")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Thin entry point: the study benchmark (:func:`taichi_bone.study.benchmark.bench_study`), as a table and JSON."""
import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="64 runs of 2 years at 1.6 mm (seconds)")
    ap.add_argument("--runs", type=int, default=None, help="runs of the throughput study (default 512)")
    ap.add_argument("--sensitivity-out", default=None,
                    help="folder of a finished bundled sensitivity study (its wall time is reported, not rerun)")
    ap.add_argument("--out", default="results/bench/study.json")
    args = ap.parse_args(argv)
    from taichi_bone import runtime
    from taichi_bone.study.benchmark import bench_study
    runtime.init()
    rows = bench_study(quick=args.quick, n_runs=args.runs, sensitivity_out=args.sensitivity_out)
    for r in rows:
        print(f"{r['name']:<34} {r['value']:12.4g} {r['unit']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

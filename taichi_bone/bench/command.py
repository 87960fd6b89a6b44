"""``taichi-bone-bench``: the benchmarks' own entry point. They time the command line's jobs (the ``e2e`` and
``startup`` groups start ``taichi-bone run`` as users do), so they sit above it and the command line never
imports them."""
from __future__ import annotations

import argparse
from pathlib import Path

from .. import cli


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="taichi-bone-bench", description="Performance benchmarks (table + JSON): "
                                 "docs/benchmarks.md.", parents=[cli.runtime_options()], epilog=cli.EPILOG)
    ap.add_argument("--out", default="results/bench")
    ap.add_argument("--quick", action="store_true", help="a reduced version in seconds (smoke test)")
    ap.add_argument("--only", action="append", default=None, metavar="GROUP",
                    help="run only these benchmark groups (repeatable or comma-separated; an unknown name lists them)")
    return ap


def _bench(args) -> int:
    from . import format_report, run_all
    cli.init_runtime(args)
    report = run_all(quick=args.quick, out=Path(args.out), include=args.only)
    print(format_report(report))
    return 0


def main(argv=None) -> int:
    """Entry point of the ``taichi-bone-bench`` console script; returns the exit code (0, 1 or 2)."""
    return cli.run_entry(build_parser(), _bench, argv)

#!/usr/bin/env python3
"""Thin entry point: `python scripts/bench.py ...` is `taichi-bone-bench ...` (see `--help`)."""
import sys

from taichi_bone.bench.command import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

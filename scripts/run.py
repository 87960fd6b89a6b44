#!/usr/bin/env python3
"""Thin entry point: `python scripts/run.py ...` is `taichi-bone run ...` (see `--help`)."""
import sys

from taichi_bone.cli import main

if __name__ == "__main__":
    sys.exit(main(["run", *sys.argv[1:]]))

#!/usr/bin/env python3
"""Thin entry point: `python scripts/figures.py ...` is `taichi-bone figures ...` (see `--help`)."""
import sys

from taichi_bone.cli import main

if __name__ == "__main__":
    sys.exit(main(["figures", *sys.argv[1:]]))

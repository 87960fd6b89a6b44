#!/usr/bin/env python3
"""Thin entry point: `python scripts/calibrate.py ...` is `taichi-bone calibrate ...` (see `--help`)."""
import sys

from taichi_bone.cli import main

if __name__ == "__main__":
    sys.exit(main(["calibrate", *sys.argv[1:]]))

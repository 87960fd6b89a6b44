#!/usr/bin/env python3
"""Thin entry point: `python scripts/tables.py ...` is `taichi-bone tables ...` (see `--help`)."""
import sys

from taichi_bone.cli import main

if __name__ == "__main__":
    sys.exit(main(["tables", *sys.argv[1:]]))

#!/usr/bin/env python3
"""Thin entry point: `python scripts/study.py ...` is `taichi-bone study ...` (see `--help`)."""
import sys

from taichi_bone.cli import main

if __name__ == "__main__":
    sys.exit(main(["study", *sys.argv[1:]]))

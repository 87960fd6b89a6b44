#!/usr/bin/env python3
"""Thin entry point: `python scripts/verify.py ...` is `taichi-bone verify ...` (see `--help`)."""
import sys

from taichi_bone.cli import main

if __name__ == "__main__":
    sys.exit(main(["verify", *sys.argv[1:]]))

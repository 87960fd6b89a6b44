"""``python -m taichi_bone.bench --child JSON``: one benchmark task in a fresh process."""
import sys

from .common import child_main

if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))

"""Regenerate the bundled example scans assets/<preset>.png (+ .json sidecar) (docs/scans.md §6.2).

Usage: python scripts/make_assets.py [--pixel-um 14] [--out assets] [--presets young elderly]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from taichi_bone.scan import generate_scan
from taichi_bone.scan.presets import PRESETS, scan_preset

ASSET_PIXEL_UM = 14.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pixel-um", type=float, default=ASSET_PIXEL_UM, help="pixel size in µm (default 14)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "assets",
                    help="output folder (default: the package's assets/)")
    ap.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    a = ap.parse_args(argv)
    for name in a.presets:
        t = time.perf_counter()
        out = a.out / f"{name}.png"
        generate_scan(name, scan_preset(name).seed, a.pixel_um, out)
        print(f"{out}: {out.stat().st_size / 1024:.1f} kB in {time.perf_counter() - t:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

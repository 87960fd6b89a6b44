"""Write the golden regression file: every field of every snapshot of a short, coarse run.

``tests/test_golden.py`` compares a fresh run with this file at 1e-12 relative, so a refactor that changes any
number is caught. Regenerate only when a change of results is intended, and say why in the commit:

    python scripts/make_golden.py
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

GOLDEN_DIR = Path(__file__).resolve().parents[1] / "tests" / "golden"
GOLDEN = GOLDEN_DIR / "osteoporosis_6y_1p6mm.npz"
SUMMARIES = GOLDEN_DIR / "bundled_summaries.json"

#: the golden cases: (label, preset, stimulus kind, scheme)
CASES = (("paper_micro_ros4", "paper", "micro", "ros4"), ("paper_tissue_mprk22", "paper", "tissue", "mprk22"),
         ("consistent_none_rk4", "consistent", "none", "rk4"))


def golden_run() -> dict[str, np.ndarray]:
    """Six years of osteoporosis on the bundled young scan at 1.6 mm, one ensemble of the three cases."""
    from taichi_bone import scan, scenarios
    from taichi_bone.params import preset
    from taichi_bone.simulation import Simulation

    section = scan.bundled_section("young", spacing_mm=1.6)
    out = {}
    for label, name, kind, scheme in CASES:
        p = preset(name).with_values(stimulus={"kind": kind}, numerics={"scheme": scheme})
        sim = Simulation(section, [p], scenarios.osteoporosis(6.0), labels=[label])
        rec = sim.run(keep_fields=True)
        out[f"{label}/times_day"] = rec.times_day
        for snap_i, snap in enumerate(rec.snapshots):
            for name_, a in {**snap.fields, **snap.series}.items():
                out[f"{label}/{snap_i}/{name_}"] = np.asarray(a, dtype=np.float64)
    return out


def bundled_summaries() -> dict[str, list[float]]:
    """The bundled scenarios as the main job runs them (0.8 mm, paper preset, micro feedback): bone area series."""
    from taichi_bone import scan, scenarios
    from taichi_bone.params import preset
    from taichi_bone.simulation import Simulation

    section = scan.bundled_section("young", spacing_mm=0.8)
    out = {}
    for name, scen in (("osteoporosis_40y", scenarios.osteoporosis(40.0)), ("disuse", scenarios.disuse())):
        rec = Simulation(section, [preset("paper")], scen).run()
        out[f"{name}/times_day"] = rec.times_day.tolist()
        out[f"{name}/bone_area_mm2"] = rec.bone_area_mm2[0].tolist()
    return out


def main(argv=None) -> int:
    import argparse
    argparse.ArgumentParser(description="Rewrite the golden regression files in tests/golden/ from fresh runs.",
                            usage="python scripts/make_golden.py").parse_args(argv)
    from taichi_bone import runtime
    runtime.init(arch="cpu", precision="f64")
    data = golden_run()
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(GOLDEN, **data)
    print(f"wrote {GOLDEN} ({len(data)} arrays)")
    SUMMARIES.write_text(json.dumps(bundled_summaries(), indent=1))
    print(f"wrote {SUMMARIES}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Golden regression: a short coarse run's every field, and the bundled runs' bone area, against stored values.

The stored files and their tolerances come from ``scripts/make_golden.py``: each field may differ by its measured
spread across CPUs, C-library code paths and thread counts times a margin (docs/taichi.md, "Reproducibility").
"""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mg():
    spec = importlib.util.spec_from_file_location("make_golden", ROOT / "scripts" / "make_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_field_of_the_golden_run_is_within_its_measured_spread(mg):
    stored, _, meta = mg.load_stored()
    fresh = mg.golden_run()
    assert sorted(stored) == sorted(fresh)
    bad = mg.compare(mg._as_arrays(fresh, {}), mg._as_arrays(stored, {}), meta["tolerance"])
    assert not bad, "\n".join(bad)


def test_bundled_runs_bone_area_is_within_its_measured_spread(mg):
    _, stored, meta = mg.load_stored()
    fresh = mg.bundled_summaries()
    bad = mg.compare(mg._as_arrays({}, fresh), mg._as_arrays({}, stored), meta["tolerance"])
    assert not bad, "\n".join(bad)
    assert f"{mg.loss_percent(fresh):.4f}" == "14.2193"          # the 40-year loss to the digits the docs print
    assert f"{meta['loss_40y_percent']:.4f}" == "14.2193"
    for doc in ("docs/benchmarks.md", "docs/model.md"):
        assert "14.2193" in (ROOT / doc).read_text()


def test_tolerances_are_the_measured_spreads_times_the_margin(mg):
    _, _, meta = mg.load_stored()
    spreads = {k: v["values"] for k, v in meta["spread"].items()}
    assert meta["tolerance"] == mg.tolerances(spreads, meta["tolerance"])
    assert meta["margin"] == mg.MARGIN and meta["tolerance_floor"] == mg.TOLERANCE_FLOOR
    assert all(np.isfinite(t) and t < 1e-5 for t in meta["tolerance"].values())   # no field goes unchecked
    assert any(" vs " in v["machine"] for v in meta["spread"].values())      # a second CPU was measured
    assert all(meta["history"][i]["reason"] for i in range(len(meta["history"])))


def test_the_spread_is_normwise_and_names_what_moved(mg, monkeypatch):
    a = {"c/0/fbm": np.array([0.5, 1e-25, np.nan]), "osteoporosis_40y/bone_area_mm2": np.array([400.0, 300.0])}
    b = {"c/0/fbm": np.array([0.5, 2e-25, np.nan]), "osteoporosis_40y/bone_area_mm2": np.array([400.0, 300.0004])}
    monkeypatch.setattr(mg, "CASE_LABELS", ("c",))
    s = mg.spread(a, b)
    assert s["fbm"] == pytest.approx(2e-25)          # a 100 % change of 1e-25 is 2e-25 of the field's magnitude
    assert s["osteoporosis_40y/bone_area_mm2"] == pytest.approx(1e-6)
    assert mg.compare(a, b, {"fbm": 1e-13, "osteoporosis_40y/bone_area_mm2": 1e-7}) == [
        "osteoporosis_40y/bone_area_mm2: differs by 1e-06 of its largest magnitude (tolerance 1e-07)"]
    b["c/0/fbm"] = np.array([0.5, 1e-25, 0.1])         # a node that appears is infinitely far
    assert mg.spread(a, b)["fbm"] == np.inf
    assert mg.tolerances({"m1": {"fbm": 3e-10}, "m2": {"fbm": 1e-9, "h": 0.0}}, ["fbm", "h"]) == {
        "fbm": pytest.approx(1e-8), "h": mg.TOLERANCE_FLOOR}


def test_rewriting_the_golden_file_needs_a_reason_when_results_move(mg, tmp_path, monkeypatch, capsys):
    stored, summaries, meta = mg.load_stored()
    for name, path in (("GOLDEN", mg.GOLDEN), ("SUMMARIES", mg.SUMMARIES), ("META", mg.META)):
        monkeypatch.setattr(mg, name, tmp_path / path.name)
        (tmp_path / path.name).write_bytes(path.read_bytes())
    moved = {k: v * (1 + 1e-6) if k.endswith("/fbm") else v for k, v in stored.items()}

    monkeypatch.setattr(mg, "_run_in_subprocess", lambda out_dir, threads, env=None: (moved, summaries))
    before = mg.GOLDEN.read_bytes()
    assert mg.regenerate(reason=None) == 2
    assert "fbm" in capsys.readouterr().err and mg.GOLDEN.read_bytes() == before
    assert mg.regenerate(reason="a test of the refusal") == 0
    new_meta = json.loads(mg.META.read_text())
    assert new_meta["history"][-1]["reason"] == "a test of the refusal"
    assert new_meta["history"][-1]["largest_change"]["fbm"] == pytest.approx(1e-6, rel=1e-3)
    assert mg.regenerate(reason=None) == 0            # unchanged results need no reason

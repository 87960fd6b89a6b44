"""Golden regression: a short coarse run's every field, and the bundled runs' bone area, against stored values.

The stored files come from ``scripts/make_golden.py``; a change of any number beyond 1e-12 relative fails here.
"""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _make_golden():
    spec = importlib.util.spec_from_file_location("make_golden", ROOT / "scripts" / "make_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_field_of_the_golden_run_is_unchanged():
    mg = _make_golden()
    stored = np.load(mg.GOLDEN)
    fresh = mg.golden_run()
    assert sorted(stored.files) == sorted(fresh)
    for key in stored.files:
        np.testing.assert_allclose(fresh[key], stored[key], rtol=1e-12, atol=1e-300, equal_nan=True, err_msg=key)


def test_bundled_runs_bone_area_is_unchanged():
    mg = _make_golden()
    stored = json.loads(mg.SUMMARIES.read_text())
    fresh = mg.bundled_summaries()
    assert sorted(stored) == sorted(fresh)
    for key, ref in stored.items():
        np.testing.assert_allclose(fresh[key], ref, rtol=1e-12, err_msg=key)
    area = np.asarray(stored["osteoporosis_40y/bone_area_mm2"])
    assert 100 * (1 - area[-1] / area[0]) == pytest.approx(14.2193, abs=1e-4)   # the documented 40-year loss

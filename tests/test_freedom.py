"""The bundled virtual trial (assets/studies/freedom.toml; docs/treatments.md §9) and the per-arm comparison."""
from __future__ import annotations

import math
import re

import pytest

from taichi_bone.errors import BadInput
from taichi_bone.study import load_study, run_study, study_file
from taichi_bone.study.analyze import arm_comparison, markdown_arms
from taichi_bone.study.spec import tomllib
from taichi_bone.units import DAYS_PER_YEAR


def _one_scan(text: str, spacing_mm: float) -> str:
    """The bundled trial with only the bundled young scan on a coarse grid (generating six scans takes a minute)."""
    text = re.sub(r"scans = \[.*?\]\n", 'scans = ["young"]\n', text, flags=re.S)
    return text.replace("spacing_mm = 0.8", f"spacing_mm = {spacing_mm:g}")


def test_bundled_freedom_study_has_the_trial_design():
    path = study_file("freedom")
    assert path is not None and path.name == "freedom.toml"
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    assert len(doc["study"]["scans"]) >= 8 and doc["run"]["spacing_mm"] == 0.8
    s = load_study(text=_one_scan(path.read_text(encoding="utf-8"), 3.2))
    assert [c.name for c in s.scenarios] == ["placebo", "denosumab", "denosumab-stop", "zoledronate"]
    # every arm lasts 20 years, so the study times (start of treatment and 1, 3, 5, 8, 10 years on) lie in each
    assert {c.duration_days for c in s.scenarios} == {20 * DAYS_PER_YEAR}
    assert s.times_years == (10.0, 11.0, 13.0, 15.0, 18.0, 20.0)
    assert {"area_change", "area_thirds", "bmd"} <= set(s.outputs)
    placebo, dmab, stop, zol = s.scenarios
    assert placebo.treatments == () and placebo.PTH_pM == dmab.PTH_pM == ((0.0, "osteoporosis"),)
    for arm, drug, n, last_day in ((dmab, "denosumab", 20, 19.5), (stop, "denosumab", 6, 12.5),
                                   (zol, "zoledronate", 3, 12.0)):
        (tr,) = arm.treatments
        days = tr.dose_days()
        assert tr.drug == drug and len(days) == n
        assert days[0] == 10 * DAYS_PER_YEAR and math.isclose(days[-1], last_day * DAYS_PER_YEAR)


def test_bundled_zoledronate_dose_study_has_the_single_dose_design():
    path = study_file("zoledronate-dose")
    s = load_study(text=_one_scan(path.read_text(encoding="utf-8"), 3.2))
    assert [c.name for c in s.scenarios] == ["placebo", "zoledronate-1mg", "zoledronate-5mg"]
    assert {c.duration_days for c in s.scenarios} == {15 * DAYS_PER_YEAR} and s.times_years == (10.0, 12.0, 15.0)
    assert s.scenarios[0].treatments == ()
    for arm, mg in zip(s.scenarios[1:], (1.0, 5.0)):
        (tr,) = arm.treatments
        assert tr.drug == "zoledronate" and tr.dose_mg == mg and tr.dose_days() == (10 * DAYS_PER_YEAR,)


def _recs():
    """A hand-made run table of two scans, a placebo and a treated arm, changes from t = 0 at years 1 and 2."""
    rows = []
    for scan, p1, p2, t1, t2 in (("a", -0.10, -0.12, -0.10, -0.04), ("b", -0.20, -0.24, -0.20, -0.12)):
        rows.append({"scan": scan, "scenario": "placebo", "error": "", "area_change_1y": p1, "area_change_2y": p2})
        rows.append({"scan": scan, "scenario": "drug", "error": "", "area_change_1y": t1, "area_change_2y": t2})
    return rows


def test_arm_comparison_is_paired_and_from_the_start_of_treatment():
    rows = {(r["arm"], r["years_of_treatment"]): r for r in arm_comparison(_recs(), ["area"], 1.0, [2.0])}
    a_p, b_p = 0.88 / 0.90 - 1, 0.76 / 0.80 - 1      # placebo from year 1: scan a, scan b
    a_t, b_t = 0.96 / 0.90 - 1, 0.88 / 0.80 - 1
    assert math.isclose(rows["placebo", 1.0]["mean"], (a_p + b_p) / 2)
    assert math.isclose(rows["drug", 1.0]["mean"], (a_t + b_t) / 2)
    assert math.isclose(rows["drug", 1.0]["vs_control_mean"], ((a_t - a_p) + (b_t - b_p)) / 2)
    assert math.isclose(rows["drug", 1.0]["vs_control_sd"], abs((a_t - a_p) - (b_t - b_p)) / math.sqrt(2))
    assert "vs_control_mean" not in rows["placebo", 1.0]
    with pytest.raises(BadInput, match="control arm"):
        arm_comparison(_recs(), ["area"], 1.0, [2.0], control="sham")
    with pytest.raises(BadInput, match="vBMD_change_2y"):
        arm_comparison(_recs(), ["vBMD"], 1.0, [2.0])


@pytest.mark.slow
def test_tiny_trial_treated_arm_gains_against_placebo(tmp_path):
    text = study_file("freedom").read_text(encoding="utf-8")
    text = _one_scan(text, 3.2).replace("duration_years = 20.0", "duration_years = 2.0")
    arms = ('{ name = "placebo", duration_days = 730.0, PTH_pM = [[0.0, "osteoporosis"]] },\n'
            '{ name = "denosumab", duration_days = 730.0, PTH_pM = [[0.0, "osteoporosis"]], treatments = [{ drug = '
            '"denosumab", dose_mg = 60.0, interval_days = 182.5, first_dose_day = 365.0, doses = 2 }] },\n')
    text = re.sub(r"scenarios = \[\n.*?\n\]\n", "scenarios = [\n" + arms + "]\n", text, flags=re.S)
    text = re.sub(r"times_years = \[.*?\]", "times_years = [1.0, 2.0]", text)
    s = load_study(text=text)
    assert len(s.runs) == 2
    run_study(s, tmp_path / "trial", workers=0, progress=False)
    table = markdown_arms(tmp_path / "trial", ("area", "vBMD", "aBMD", "area_endocortical_third"))
    from taichi_bone.study.store import read_table
    rows = {(r["arm"], r["series"]): r for r in arm_comparison(read_table(tmp_path / "trial" / "runs.csv"),
                                                                ("area", "vBMD", "area_endocortical_third"), 1.0, [2.0])}
    assert rows["placebo", "area"]["mean"] < 0            # the osteoporosis goes on without drug
    for series in ("area", "vBMD", "area_endocortical_third"):
        assert rows["denosumab", series]["vs_control_mean"] > 0
    assert "| denosumab | area |" in table


def test_area_thirds_output_is_the_relative_area_change_of_each_third():
    import numpy as np

    from taichi_bone import bundled_section
    from taichi_bone.mineral import cortical_thirds
    from taichi_bone.study import outputs
    sec = bundled_section("young", spacing_mm=3.2)
    fbm0 = sec.nodes()[0]
    geo = outputs.geometry(sec, fbm0)
    sel = cortical_thirds(geo.s)
    assert all(m.any() for m in sel.values())
    fbm1 = np.where(sel["periosteal"], 0.9 * fbm0, fbm0)           # the periosteal third loses 10 % at year 1
    fbm2 = np.where(sel["endocortical"], 0.5 * fbm1, fbm1)         # and the endocortical third half by the end
    view = outputs.RunView(section=sec, geo=geo, fbm0=fbm0, fbm_at={365.0: fbm1, 730.0: fbm2},
                           times_day=np.array([0.0, 365.0, 730.0]), area_mm2=np.ones(3), end_day=730.0,
                           times_years=(1.0,), y_nc_mm=0.0, z_nc_mm=0.0, bending_angle_deg=0.0)
    row = outputs.compute(("area_thirds",), view)
    assert row == pytest.approx({"area_periosteal_third_change_1y": -0.1, "area_periosteal_third_change_end": -0.1,
                                 "area_middle_third_change_1y": 0.0, "area_middle_third_change_end": 0.0,
                                 "area_endocortical_third_change_1y": 0.0,
                                 "area_endocortical_third_change_end": -0.5}, abs=1e-12)


def test_area_thirds_of_a_third_without_a_node_is_zero_not_nan():
    """The elderly section at 3.2 mm has no node in the periosteal third: its change is 0, the others are computed."""
    import numpy as np

    from taichi_bone import bundled_section
    from taichi_bone.mineral import cortical_thirds
    from taichi_bone.study import outputs
    sec = bundled_section("elderly", spacing_mm=3.2)
    fbm0 = sec.nodes()[0]
    geo = outputs.geometry(sec, fbm0)
    sel = cortical_thirds(geo.s)
    assert not sel["periosteal"].any() and sel["middle"].any() and sel["endocortical"].any()
    fbm1 = np.where(sel["middle"], 0.8 * fbm0, fbm0)
    view = outputs.RunView(section=sec, geo=geo, fbm0=fbm0, fbm_at={365.0: fbm1}, times_day=np.array([0.0, 365.0]),
                           area_mm2=np.ones(2), end_day=365.0, times_years=(1.0,), y_nc_mm=0.0, z_nc_mm=0.0,
                           bending_angle_deg=0.0)
    row = outputs.compute(("area_thirds",), view)
    assert all(np.isfinite(list(row.values())))
    assert row["area_periosteal_third_change_1y"] == 0.0 == row["area_endocortical_third_change_end"]
    assert row["area_middle_third_change_1y"] == pytest.approx(-0.2, abs=1e-12)

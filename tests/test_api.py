"""The Python API: single values need no list, results are objects, studies run from Python too."""
import numpy as np
import pytest

import taichi_bone as tb


def test_run_accepts_one_parameter_set_or_a_list(tmp_path):
    p = tb.preset("paper").with_values(stimulus={"kind": "tissue"})
    one = tb.run("disuse", params=p, spacing_mm=1.6)
    both = tb.run("disuse", params=[p, p], spacing_mm=1.6)
    assert isinstance(one.loss, float) and both.loss.shape == (2,)
    np.testing.assert_array_equal(both.loss, [one.loss, one.loss])
    assert one.dataset["fbm"].dims == ("time", "member", "y", "z")
    assert one.times_years[-1] == pytest.approx(1.0) and one.dataset.indexes["time"][-1].year == 2
    with pytest.raises(tb.BadInput, match="ModelParams"):
        tb.run("disuse", params={"stimulus.kind": "tissue"}, spacing_mm=1.6)


def test_run_study_rows_equal_single_runs(tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text('[run]\nspacing_mm = 1.6\nduration_years = 3.0\n[study]\nname = "tiny"\ntimes_years = [3.0]\n'
                 '[design]\nmethod = "grid"\n[vary]\n"hormones.PTH_osteoporosis_pM" = { values = [2.93, 2.98] }\n')
    res = tb.run_study(f, tmp_path / "study", workers=0)
    assert res.summary["finished"] == 2 and res.sensitivity is None
    for i, pth in enumerate((2.93, 2.98)):
        single = tb.run("osteoporosis", years=3.0, spacing_mm=1.6, set={"hormones.PTH_osteoporosis_pM": pth})
        assert float(res.runs["area_change_end"][i]) == pytest.approx(-single.loss, rel=1e-12)
    with pytest.raises(tb.BadInput, match="no study file"):
        tb.run_study(tmp_path / "missing.toml", tmp_path / "x")

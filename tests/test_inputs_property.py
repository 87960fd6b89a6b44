"""What users type, generated (hypothesis): every input either runs to a finite result or exits with code 2 and
one sentence; never a traceback, another exit code or a NaN result.

Inputs: ``--set`` strings, configuration files (sections, keys and values), model parameter values inside their
declared ranges, scenario schedules and fbm grids. Runs use a tiny section and a short scenario so that each
example costs a fraction of a second; the example counts are bounded for the default tier.
"""
import json
import math
import os
import tempfile
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_bone import cli, config
from taichi_bone.params import SECTION_CLASSES

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

#: ``TAICHI_BONE_EXAMPLES=500 pytest tests/test_inputs_property.py`` hunts longer, at random; the default tier draws
#: a bounded, fixed set of examples (the same on every machine)
_HUNT = os.environ.get("TAICHI_BONE_EXAMPLES")


def _settings(n: int):
    return settings(max_examples=int(_HUNT or n), derandomize=_HUNT is None, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


FEW, MANY = _settings(12), _settings(30)

KEYS = [f"{r.section}.{r.key}" for r in config.describe_keys()]
#: keys of the model sections with a numeric value, and their declared ranges
NUMERIC = [(s, f) for s, cls in SECTION_CLASSES.items() for f in fields(cls) if type(f.default) in (int, float)]

toml_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**20, max_value=10**20).map(str),
    st.sampled_from(["true", "false", "True", "nan", "-inf", "1e400", "-0", '""', "[]", "[[0, 2.9]]", "{a = 1}",
                     '"tissue"', "cuda", "./x.png", "1_000", "0x10", "1979-05-27", "[1, 'a']", "=", "'"]),
    st.text(max_size=12),
)
keys = st.one_of(st.sampled_from(KEYS), st.sampled_from(KEYS).map(lambda k: k[:-1]), st.text(max_size=16),
                 st.sampled_from(["preset", "run", "scenario.duration_days", "scenario.PTH_pM", ".x", "a.b.c"]))


def _outcome(argv, capsys) -> int:
    """Run the command line in-process and check the contract; returns the exit code (0 or 2)."""
    capsys.readouterr()
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc in (0, 2), f"{argv}: exit {rc}: {err}"
    if rc == 2:
        assert err.startswith("taichi-bone: error: ") and err.count("\n") == 1, f"{argv}: {err!r}"
        assert "Traceback" not in err
    return rc


@pytest.fixture(scope="module")
def tiny_scan(tmp_path_factory):
    """A 6 x 6 grid with a cortex-like ring of fbm: 20-odd RVEs (saved as .npy)."""
    yy, zz = np.mgrid[-2.5:2.5:6j, -2.5:2.5:6j]
    r = np.hypot(yy, zz)
    fbm = np.where(r < 2.2, 0.05, 0.92)
    fbm[r > 3.2] = np.nan
    path = tmp_path_factory.mktemp("scan") / "tiny.npy"
    np.save(path, fbm)
    return path


def _run(capsys, scan, *extra) -> int:
    """``taichi-bone run`` into a fresh folder; a finished run must have a finite summary and result."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "r"
        rc = _outcome(["run", "--scan", str(scan), "--spacing-mm", "0.8", "--no-dumps", "--quiet", "--out", str(out),
                       *extra], capsys)
        if rc == 0:
            s = json.loads((out / "summary.json").read_text())
            assert all(math.isfinite(v) for v in s["relative_area_change_final"] + s["bone_area_final_mm2"]), extra
            from taichi_bone.results import open_result
            res = open_result(out / "result.nc")
            for name in ("fbm", "OCa_pM", "OBa_pM", "mu"):
                assert np.isfinite(res.field(name)[:, :, res.mask]).all(), (extra, name)
        return rc


@MANY
@given(key=keys, value=toml_values)
def test_set_strings(key, value, capsys):
    _outcome(["config", f"--set={key}={value}"], capsys)


@MANY
@given(item=st.text(max_size=30))
def test_any_set_text(item, capsys):
    _outcome(["config", f"--set={item}"], capsys)   # the = form: argparse reads "-x" after --set as an option


@MANY
@given(doc=st.dictionaries(st.one_of(st.sampled_from(["run", "bone", "numerics", "scenario", "hormones", "preset"]),
                                     st.text(max_size=8)),
                           st.one_of(st.dictionaries(st.one_of(st.sampled_from([k.split(".")[1] for k in KEYS]),
                                                               st.text(max_size=8)),
                                                     toml_values, max_size=3),
                                     toml_values), max_size=3),
       garbage=st.booleans())
def test_configuration_files(doc, garbage, tmp_path, capsys):
    lines = []
    for section, table in doc.items():
        if isinstance(table, dict):
            lines.append(f"[{json.dumps(section)}]")
            lines += [f"{json.dumps(k)} = {v}" for k, v in table.items()]
        else:
            lines.insert(0, f"{json.dumps(section)} = {table}")
    path = tmp_path / "case.toml"
    path.write_text("\n".join(lines) + ("\n[[[" if garbage else "\n"), encoding="utf-8")
    _outcome(["config", "--config", str(path)], capsys)


@FEW
@given(data=st.data())
def test_parameter_values_in_range_run_or_are_refused(data, tiny_scan, capsys):
    section, f = data.draw(st.sampled_from(NUMERIC))
    lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
    lo = -1e6 if lo is None else lo
    hi = 1e6 if hi is None else hi
    if type(f.default) is int:
        value = data.draw(st.integers(min_value=int(max(lo, -1000)), max_value=int(min(hi, 1000))))
    else:
        value = data.draw(st.floats(min_value=lo, max_value=hi, allow_nan=False))
    _run(capsys, tiny_scan, "osteoporosis", "--years", "0.5", "--set", f"{section}.{f.name}={value!r}")


def _schedule(values):
    """Schedules that start at t = 0 with increasing times (what a user means to write; drawn 3 times in 4), or
    anything at all."""
    meant = st.tuples(values, st.lists(st.tuples(st.floats(min_value=0.5, max_value=800), values), max_size=3)).map(
        lambda first_rest: [(0.0, first_rest[0]), *sorted(first_rest[1])])
    anything = st.lists(st.tuples(st.one_of(st.floats(min_value=-10, max_value=800), st.just(float("nan"))),
                                  st.one_of(st.floats(min_value=-1, max_value=20), st.sampled_from(["normal", "x"]))),
                        max_size=4)
    return st.one_of(meant, meant, meant, anything)


pth_schedules = _schedule(st.one_of(st.floats(min_value=0, max_value=20), st.sampled_from(["normal", "osteoporosis"])))
load_schedules = _schedule(st.floats(min_value=0, max_value=5))
positive_days = st.floats(min_value=1e-3, max_value=400)
durations = st.one_of(positive_days, positive_days, positive_days, st.sampled_from([0.0, -1.0, float("nan"), 1e-9]))


def _toml(v) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    return "nan" if math.isnan(v) else repr(float(v))


@FEW
@given(pth=pth_schedules, load=load_schedules, duration=durations,
       output=st.one_of(st.none(), st.floats(min_value=1, max_value=400), st.sampled_from([0.0, -5.0])))
def test_scenario_schedules(pth, load, duration, output, tiny_scan, tmp_path, capsys):
    lines = ["[scenario]", 'name = "generated"', f"duration_days = {_toml(duration)}"]
    for name, sched in (("PTH_pM", pth), ("load_factor", load)):
        lines.append(f"{name} = [" + ", ".join(f"[{_toml(t)}, {_toml(v)}]" for t, v in sched) + "]")
    if output is not None:
        lines.append(f"output_every_days = {_toml(output)}")
    case = tmp_path / "scenario.toml"
    case.write_text("\n".join(lines) + "\n")
    _run(capsys, tiny_scan, "--config", str(case))


def _grid(ny: int, nz: int):
    """fbm grids: values in [0, 1] with NaN only on the border (a valid section, drawn 3 times in 4), or anything."""
    def outline(v):
        g = np.reshape(v, (ny, nz)).astype(np.float64)
        yy, zz = np.mgrid[0:ny, 0:nz]
        g[(np.minimum(yy, ny - 1 - yy) == 0) & (np.minimum(zz, nz - 1 - zz) == 0)] = np.nan   # the corners
        return g
    meant = st.lists(st.floats(min_value=0, max_value=1), min_size=ny * nz, max_size=ny * nz).map(outline)
    anything = st.lists(st.one_of(st.floats(min_value=-0.5, max_value=1.5), st.sampled_from([np.nan, 0.0, 1.0, np.inf])),
                        min_size=ny * nz, max_size=ny * nz).map(lambda v: np.reshape(v, (ny, nz)))
    return st.one_of(meant, meant, meant, anything)


@FEW
@given(grid=st.integers(1, 6).flatmap(lambda ny: st.integers(1, 6).flatmap(lambda nz: _grid(ny, nz))),
       spacing=st.sampled_from(["0.8", "0.8", "1.6", "0", "-1", "nan"]))
def test_fbm_grids(grid, spacing, tmp_path, capsys):
    path = tmp_path / "grid.npy"
    np.save(path, np.asarray(grid, dtype=np.float64))
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "r"
        rc = _outcome(["run", "osteoporosis", "--years", "0.5", "--scan", str(path), "--spacing-mm", spacing,
                       "--no-dumps", "--quiet", "--out", str(out)], capsys)
        if rc == 0:
            s = json.loads((out / "summary.json").read_text())
            assert all(math.isfinite(v) for v in s["relative_area_change_final"] + s["bone_area_final_mm2"])


@pytest.mark.parametrize("item", ["scenario.duration_days=true", "scenario.name=1", "scenario.PTH_pM=[['a', 1]]",
                                  "scenario.load_factor=3"])
def test_scenario_values_of_the_wrong_type(item, capsys):
    assert _outcome(["config", "--set", "scenario.duration_days=30", "--set", item], capsys) == 2


def test_a_singular_stiffness_is_refused(tiny_scan, capsys):
    assert _run(capsys, tiny_scan, "disuse", "--set", "micro.mandel_shear_23_GPa=2.2250738585072014e-308") == 2


def test_a_scenario_shorter_than_the_time_resolution_is_refused(tiny_scan, capsys):
    assert _run(capsys, tiny_scan, "baseline", "--years", "1e-12") == 2
    assert _outcome(["config", "--set", "scenario.duration_days=1e-9"], capsys) == 2

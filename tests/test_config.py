"""Configuration layering, validation, round trip and the key table (taichi_bone.config)."""
import dataclasses

import pytest

from taichi_bone import config, params
from taichi_bone.errors import BadInput


def _write(tmp_path, text, name="case.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_defaults_are_the_paper_preset():
    cfg = config.resolve()
    assert cfg.params == params.preset("paper")
    assert cfg.run == config.RunOptions()
    assert cfg.scenario == {}


def test_layering_default_then_file_then_set(tmp_path):
    f = _write(tmp_path, """
[numerics]
dt_day = 0.5
dt_mech_day = 365
[run]
arch = "cuda"
duration_years = 10
""")
    cfg = config.resolve(f)
    assert cfg.params.numerics.dt_day == 0.5 and cfg.params.numerics.dt_mech_day == 365.0
    assert cfg.run.arch == "cuda" and cfg.run.duration_years == 10.0
    assert cfg.params.numerics.scheme == params.preset().numerics.scheme  # untouched default
    cfg2 = config.resolve(f, ["numerics.dt_day=0.125", "run.arch=cpu", "numerics.dt_day=0.0625"])
    assert cfg2.params.numerics.dt_day == 0.0625  # later --set wins
    assert cfg2.params.numerics.dt_mech_day == 365.0  # file value survives
    assert cfg2.run.arch == "cpu"


def test_preset_is_applied_before_the_file(tmp_path):
    f = _write(tmp_path, 'preset = "consistent"\n[hormones]\nPTH_osteoporosis_pM = 9.0\n')
    cfg = config.resolve(f)
    consistent = params.preset("consistent")
    assert cfg.run.preset == "consistent" and cfg.params.preset == "consistent"
    assert cfg.params.bone.s_f == consistent.bone.s_f == 1.0          # from the preset
    assert cfg.params.hormones.PTH_osteoporosis_pM == 9.0               # the file wins over the preset
    # --set preset overrides the file's preset, and the file values still apply on top of it
    cfg2 = config.resolve(f, ["preset=paper"])
    assert cfg2.params.bone.s_f == 100.0 and cfg2.params.hormones.PTH_osteoporosis_pM == 9.0


@pytest.mark.parametrize("sets,match", [
    (["bone.sf=1"], "did you mean 's_f'"),
    (["numerics.dt_mech=100"], "did you mean 'dt_mech_day'"),
    (["bones.s_f=1"], "did you mean 'bone'"),
    (["numerics.s_f=2"], "bone.s_f"),
    (["run.arhc=cuda"], "did you mean 'arch'"),
])
def test_unknown_keys_rejected_with_suggestion(sets, match):
    with pytest.raises(BadInput, match=match):
        config.resolve(sets=sets)


def test_unknown_key_in_file_rejected(tmp_path):
    f = _write(tmp_path, "[stimulus]\nlamda_ = 1.0\n")
    with pytest.raises(BadInput, match="lambda_"):
        config.resolve(f)


@pytest.mark.parametrize("sets,match", [
    (["bone.s_f=0"], "s_f"),
    (["bone.s_f=fast"], "must be a number"),
    (["run.arch=gpu"], "arch"),
    (["run.threads=2.5"], "integer"),
    (["bone.s_f"], "no '='"),
    (["scenario.duration_days=100", "scenario.PTH_pM=[[0, 3.0], [10, 3.0], [5, 2.9]]"], "increasing"),
    (["scenario.duration_days=100", "scenario.load_factor=[[0, -0.2]]"], ">= 0"),
    (["scenario.duration_days=-3"], "positive"),
])
def test_bad_values_rejected(sets, match):
    with pytest.raises(BadInput, match=match):
        config.resolve(sets=sets)


def test_set_values_are_toml_scalars():
    cfg = config.resolve(sets=["bone.s_f=3", "stimulus.kind=tissue", 'run.out="a b"', "run.resume=true",
                               "scenario.load_factor=[[0, 0.2], [182.5, 1]]", "scenario.name=spaceflight",
                               "scenario.duration_days=365"])
    assert cfg.params.bone.s_f == 3.0 and isinstance(cfg.params.bone.s_f, float)
    assert cfg.params.stimulus.kind == "tissue" and cfg.run.out == "a b" and cfg.run.resume is True
    assert cfg.scenario["load_factor"] == [[0.0, 0.2], [182.5, 1.0]]
    assert cfg.scenario["name"] == "spaceflight"


def test_round_trip_of_a_saved_configuration(tmp_path):
    cfg = config.resolve(sets=["preset=consistent", "bone.s_f=2.5", "cells.D_OCp_per_day=2.2000000000000003",
                               "micro.hill_quadrature_points=32", "run.out=\"out dir/ü\"",
                               "scenario.PTH_pM=[[0, 2.954], [3650, 2.907]]", "scenario.duration_days=7300",
                               "scenario.description=\"free \\\"text\\\"\""])
    path = cfg.write(tmp_path / "resolved.toml")
    back = config.resolve(path)
    assert back == cfg
    assert back.to_toml() == cfg.to_toml()
    # and the text is different from the defaults (the test would notice a writer that drops values)
    assert back != config.resolve()


def test_describe_keys_covers_every_field():
    rows = config.describe_keys()
    keys = {(r.section, r.key) for r in rows}
    expected = {("run", f.name) for f in dataclasses.fields(config.RunOptions)}
    for name, cls in params.SECTION_CLASSES.items():
        expected |= {(name, f.name) for f in dataclasses.fields(cls)}
    assert keys == expected
    assert len(rows) == len(keys)
    row = next(r for r in rows if r.key == "kres_um3_per_day")
    assert row.unit == "µm³/(cell·day)" and row.symbol == "k_res" and row.default == 9.43e3


def test_tables_and_readme_update(tmp_path):
    md = config.format_config_table(markdown=True)
    assert md.splitlines()[0].startswith("| section | key |")
    assert len(md.splitlines()) == len(config.describe_keys()) + 2
    txt = config.format_config_table(markdown=False)
    assert "kres_um3_per_day" in txt and "|" not in txt.splitlines()[0]
    readme = _write(tmp_path, "# T\n\n<!-- params:start -->\nSTALE TABLE\n<!-- params:end -->\ntail\n", "README.md")
    assert config.update_readme_table(readme) is True
    text = readme.read_text(encoding="utf-8")
    assert "STALE TABLE" not in text and "| bone | s_f |" in text and text.endswith("<!-- params:end -->\ntail\n")
    assert config.update_readme_table(readme) is False
    bad = _write(tmp_path, "# no markers\n", "R2.md")
    with pytest.raises(BadInput, match="markers"):
        config.update_readme_table(bad)


def test_provenance_records_no_commit_of_a_repository_the_package_is_installed_in(tmp_path, monkeypatch):
    import subprocess
    fake = tmp_path / "project" / "taichi_bone"
    fake.mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(tmp_path / "project")], check=True)
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "x"],
                   cwd=tmp_path / "project", check=True)
    monkeypatch.setattr(config, "__file__", str(fake / "config.py"))     # an installed copy inside another repo
    assert config.provenance()["git_commit"] is None


def test_provenance_fields():
    p = config.provenance()
    assert p["version"] and p["python"] and p["numpy"] and p["date"]
    assert "git_commit" in p  # None outside a checkout, never an exception

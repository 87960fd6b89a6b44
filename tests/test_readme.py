"""The README's first screen: two commands, and .ci/run runs exactly those."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _blocks():
    text = (ROOT / "README.md").read_text()
    first_screen = "\n".join(text.splitlines()[:60])
    return re.findall(r"```bash\n(.*?)\n```", first_screen, re.S)


def test_readme_first_screen_has_install_run_and_test_commands():
    blocks = _blocks()
    assert len(blocks) >= 2
    assert "pip install ." in blocks[0] and "taichi-bone run" in blocks[0]
    assert "pytest" in blocks[1]


def test_ci_runs_the_readme_commands_verbatim():
    ci = (ROOT / ".ci" / "run").read_text()
    for cmd in _blocks()[:2]:
        assert cmd.strip() in ci, cmd


def test_readme_parameter_table_is_generated_from_the_dataclasses(tmp_path):
    from taichi_bone import config
    copy = tmp_path / "README.md"
    copy.write_text((ROOT / "README.md").read_text())
    assert config.update_readme_table(copy) is False, "README parameter table is stale: run config.update_readme_table"


def test_readme_python_example_runs_verbatim(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    section = text.split("## From Python", 1)[1]
    code = re.search(r"```python\n(.*?)\n```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md: From Python", "exec"), scope)
    assert 0 < scope["result"].loss < 0.2
    assert scope["ens"].loss.shape == (3,)
    assert scope["fbm_end"].dims == ("y", "z")
    # the calibrated run loses the calibration's target in its one year, to the calibration's tolerance
    assert scope["again"].loss == pytest.approx(scope["cal"].achieved, rel=1e-9)
    assert (tmp_path / "results" / "py_calibrated" / "result.nc").is_file()


def test_help_lists_the_api():
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", "import taichi_bone as tb; help(tb)"], capture_output=True,
                         text=True, check=True, env={**__import__("os").environ, "PAGER": "cat"}).stdout
    for name in ("run", "calibrate", "Simulation", "preset", "open_result", "RunResult"):
        assert f"{name}" in out, name

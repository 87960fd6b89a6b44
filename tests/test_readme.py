"""The README's first screen: two commands, and .ci/run runs exactly those."""
import re
from pathlib import Path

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

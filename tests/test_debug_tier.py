"""The kernel tests once more with Taichi's debug mode (bounds-checked array access), in a subprocess.

Out-of-range ndarray indexing reads 0 silently unless ``debug=True`` (docs/taichi.md), so one job runs the
kernel tests that way. Taichi can be initialised only once per process, hence the subprocess.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("TAICHI_BONE_TEST_DEBUG") == "1", reason="already the debug tier")
def test_kernel_tests_pass_with_bounds_checks(tmp_path):
    files = ["test_beam.py", "test_cells.py", "test_stimulus.py", "test_integrators.py", "test_ros4.py",
             "test_micromechanics.py"]
    env = dict(os.environ, TAICHI_BONE_TEST_DEBUG="1")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(ROOT.parent),
                        "-c", str(ROOT.parent / "pyproject.toml"), *[str(ROOT / f) for f in files]],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert " passed" in r.stdout

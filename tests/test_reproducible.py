"""What the package promises on one machine: the same results bit for bit at any thread count (docs/taichi.md,
"Reproducibility"). Resumed runs (tests/test_resume_cli.py), ensemble members (tests/test_simulation.py) and study
workers (tests/test_study_dask.py) are held to the same promise where they are tested."""
import os
import subprocess
import sys
from pathlib import Path

import netCDF4
import numpy as np

BIN = Path(sys.executable).parent


def _variables(path: Path) -> dict:
    with netCDF4.Dataset(path) as ds:
        ds.set_auto_mask(False)
        return {name: np.asarray(v[...]) for name, v in ds.variables.items() if v.dtype != str}


def test_a_run_is_bit_for_bit_the_same_at_1_2_and_4_threads(tmp_path):
    runs = {}
    for n in (1, 2, 4):
        out = tmp_path / f"threads{n}"
        subprocess.run([BIN / "taichi-bone", "run", "osteoporosis", "--years", "4", "--spacing-mm", "1.6",
                        "--stimulus", "micro", "--threads", str(n), "--no-dumps", "--quiet", "--out", str(out)],
                       check=True, env={**os.environ, "MPLBACKEND": "Agg"})
        runs[n] = _variables(out / "result.nc")
    assert "fbm" in runs[1] and runs[1]["fbm"].size > 100
    for n in (2, 4):
        assert sorted(runs[n]) == sorted(runs[1])
        for name, a in runs[1].items():
            np.testing.assert_array_equal(runs[n][name], a, err_msg=f"{name} at {n} threads")

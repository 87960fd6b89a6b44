"""Studies survive what happens to real processes (slow tier): a real ``dask scheduler`` and ``dask worker``
started as users start them, one worker killed mid-study, and the study process killed and resumed."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from taichi_bone import cli
from taichi_bone.study import store

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
# 12 one-member tasks of 20 years on the 1.6 mm grid: long enough to be interrupted, short enough for the tier
STUDY = """
[run]
spacing_mm = 1.6
duration_years = 20.0
scenario = "osteoporosis"

[study]
name = "kill"
chunk = 1
outputs = ["area_change", "thirds"]

[vary]
"stimulus.lambda_" = { values = [0.1, 0.4, 0.7, 1.0] }
"hormones.PTH_osteoporosis_pM" = { values = [2.94, 2.954, 2.97] }
"""


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted study's table, run in this process."""
    tmp = tmp_path_factory.mktemp("ref")
    f = tmp / "kill.toml"
    f.write_text(STUDY)
    assert cli.main(["study", str(f), "--out", str(tmp / "out"), "--workers", "0", "--quiet"]) == 0
    return f, (tmp / "out" / "runs.csv").read_text()


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_chunks(out: Path, n: int, proc, timeout: float = 120.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        d = out / store.CHUNK_DIR
        if d.is_dir() and len(list(d.glob("*.json"))) >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the study exited early ({proc.returncode})")
        time.sleep(0.1)
    raise AssertionError("no chunk finished in time")


@pytest.fixture
def dask_cluster():
    """``dask scheduler`` and ``dask worker --nthreads 1 --nworkers 2`` on loopback, as separate processes."""
    port = _port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    sched = subprocess.Popen([BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                             start_new_session=True)
    work = subprocess.Popen([BIN / "dask", "worker", addr, "--nthreads", "1", "--nworkers", "2", "--host",
                             "127.0.0.1", "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env, start_new_session=True)
    try:
        from distributed import Client
        with Client(addr, timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        yield addr
    finally:
        for p in (work, sched):
            os.killpg(p.pid, signal.SIGTERM)
        for p in (work, sched):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def test_study_on_dask_scheduler_and_workers_survives_a_killed_worker(dask_cluster, reference, tmp_path):
    from distributed import Client
    f, want = reference
    out = tmp_path / "out"
    proc = subprocess.Popen([BIN / "taichi-bone", "study", str(f), "--out", str(out), "--scheduler", dask_cluster,
                             "--quiet"], stderr=subprocess.PIPE, text=True)
    _wait_chunks(out, 1, proc)
    with Client(dask_cluster, timeout="10s") as c:
        pids = c.run(os.getpid)
    os.kill(sorted(pids.values())[0], signal.SIGKILL)     # one worker dies mid-study; its nanny restarts it
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert (out / "runs.csv").read_text() == want


def test_killed_study_resumes_to_the_same_table(reference, tmp_path):
    f, want = reference
    out = tmp_path / "out"
    proc = subprocess.Popen([BIN / "taichi-bone", "study", str(f), "--out", str(out), "--workers", "2", "--quiet"],
                            start_new_session=True, stderr=subprocess.DEVNULL)
    _wait_chunks(out, 2, proc)
    os.killpg(proc.pid, signal.SIGKILL)                  # the study and its LocalCluster die at once
    proc.wait()
    done = len(store.read_chunks(out)[0])
    assert 2 <= done < 12 and not (out / "runs.csv").exists()
    assert cli.main(["study", str(f), "--out", str(out), "--workers", "0", "--quiet", "--resume"]) == 0
    assert (out / "runs.csv").read_text() == want
    import json
    assert json.loads((out / "summary.json").read_text())["ran_now"] == 12 - done

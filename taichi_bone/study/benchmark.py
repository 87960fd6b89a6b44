"""Benchmark of the study machinery: runs per second in one process and on a LocalCluster, parallel efficiency,
per-run overhead, and the wall time of the bundled sensitivity study.

The work is the bundled sensitivity study's (40-year osteoporosis with micro feedback on the young section at
0.8 mm, its ten parameters and ranges) as a 512-run Latin hypercube, so that every run costs what a run of
that study costs. ``quick=True`` shrinks it to 64 runs of 2 years on the 1.6 mm grid (seconds; tests).
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

from .. import config

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

def _gsa_path() -> Path:
    from .. import assets
    return Path(assets.__file__).parent / "studies" / "osteoporosis-gsa.toml"


def lhs_variant(n_runs: int, quick: bool) -> str:
    """The bundled sensitivity study's text with its design replaced by a Latin hypercube of ``n_runs`` runs
    (quick: 2 years on the 1.6 mm grid)."""
    doc = tomllib.loads(_gsa_path().read_text())
    doc["design"] = {"method": "lhs", "N": int(n_runs), "seed": 1}
    doc["study"]["name"] = f"bench-lhs{n_runs}"
    if quick:
        doc["run"]["spacing_mm"] = 1.6
        doc["run"]["duration_years"] = 2.0
        doc["study"]["times_years"] = [1.0]
    return config._dump_toml(doc)


def _load() -> list[float]:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else []


def bench_study(quick: bool = False, n_runs: int | None = None, chunk: int = 32,
                sensitivity_out: str | Path | None = None) -> list[dict]:
    """Measure the study machinery (Taichi is initialised here if it is not yet).

    Args:
        quick: the reduced version (64 runs, 2 years, 1.6 mm).
        n_runs: runs of the throughput study (default 512; quick 64).
        chunk: members per task.
        sensitivity_out: a folder holding a finished run of the bundled sensitivity study (its summary.json
            gives the wall time); None: run it now into a temporary folder unless ``quick``.

    Returns:
        Rows ``{"name", "value", "unit", ...context}``: ``study_runs_per_s_one_process`` (all cores in one
        Taichi runtime, K-batched), ``study_runs_per_s_local_cluster`` (one single-threaded worker per core),
        ``study_parallel_efficiency`` (their ratio), ``study_overhead_one_process`` and
        ``study_overhead_per_task`` (time beyond ``Simulation.run`` over ``Simulation.run``), and
        ``study_sensitivity_wall_s``.
    """
    from .. import runtime
    from . import execute, load_study, run_study
    n = n_runs or (64 if quick else 512)
    if not runtime.is_initialised():
        runtime.init()
    rt = runtime.current()
    cores = execute.cpu_count()
    study = load_study(text=lhs_variant(n, quick))
    ctx = {"runs": n, "chunk": chunk, "spacing_mm": study.base.run.spacing_mm,
           "years": study.base.run.duration_years, "cores": cores, "quick": bool(quick)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        load0 = _load()
        c0 = time.process_time()
        one = run_study(study, Path(tmp) / "one", workers=0, chunk=chunk, progress=False)
        cpu = time.process_time() - c0
        rows.append({"name": "study_runs_per_s_one_process", "value": n / one["wall_s"], "unit": "run/s",
                     "wall_s": one["wall_s"], "taichi_threads": rt.cpu_threads, "cpu_s_per_run": cpu / n,
                     "loadavg": load0 + _load(), **ctx})
        rows.append({"name": "study_overhead_one_process",
                     "value": (one["wall_s"] - one["simulation_s"]) / one["simulation_s"], "unit": "-",
                     "note": "wall time beyond Simulation.run (kernels and mechanics) over Simulation.run", **ctx})
        load0 = _load()
        t0 = time.perf_counter()
        clu = run_study(study, Path(tmp) / "cluster", workers=cores, threads_per_worker=1, chunk=chunk,
                        progress=False)
        total = time.perf_counter() - t0
        rows.append({"name": "study_runs_per_s_local_cluster", "value": n / clu["wall_s"], "unit": "run/s",
                     "wall_s": clu["wall_s"], "cpu_s_per_run": clu["task_cpu_s"] / n,
                     "wall_with_cluster_start_s": total, "workers": clu["workers"],
                     "threads_per_worker": 1, "loadavg": load0 + _load(), **ctx})
        rows.append({"name": "study_overhead_per_task",
                     "value": (clu["task_s"] - clu["simulation_s"]) / clu["simulation_s"], "unit": "-",
                     "note": "task time beyond Simulation.run over Simulation.run (worker start-up, Taichi "
                             "initialisation and compilation on a worker's first task, outputs)", **ctx})
        rows.append({"name": "study_parallel_efficiency", "value": one["wall_s"] / clu["wall_s"], "unit": "-",
                     "note": f"LocalCluster of {clu['workers']} x 1 thread against one process of "
                             f"{rt.cpu_threads} threads, same runs", **ctx})
        if sensitivity_out is not None:
            import json
            s = json.loads((Path(sensitivity_out) / "summary.json").read_text())
            rows.append({"name": "study_sensitivity_wall_s", "value": s["wall_s"], "unit": "s", "runs": s["runs"],
                         "workers": s["workers"], "source": str(sensitivity_out)})
        elif not quick:
            gsa = load_study(_gsa_path())
            load0 = _load()
            s = run_study(gsa, Path(tmp) / "gsa", progress=False)
            rows.append({"name": "study_sensitivity_wall_s", "value": s["wall_s"], "unit": "s", "runs": s["runs"],
                         "workers": s["workers"], "loadavg": load0 + _load()})
    return rows

"""One study from a checked :class:`~taichi_bone.study.spec.Study` to its result folder.

The order guarantees the project's rules: the study file is checked and the cluster reached before the folder
is claimed (``taichi_bone.outdir.claim``: no silent replacement, ``--resume``/``--overwrite``, one writer); a
resumed study must have the same inputs; every finished chunk is written at once; the tables, the indices and
the figure are rebuilt from the chunk files at the end (an interrupted study loses only the chunks in flight).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .. import outdir
from ..errors import BadInput
from . import analyze, execute, store
from .spec import Study


def _progress(total: int, done: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=done, unit="run", desc="study", dynamic_ncols=True, smoothing=0.1)


def run_study(study: Study, out, *, scheduler: str | None = None, workers: int | None = None,
              threads_per_worker: int | None = None, chunk: int | None = None, resume: bool = False,
              overwrite: bool = False, progress: bool = True, arch: str = "cpu", precision: str = "f64",
              client=None) -> dict:
    """Run (or continue) ``study`` into the folder ``out``.

    Args:
        study: the checked study (:func:`~taichi_bone.study.spec.load_study`).
        out: the result folder.
        scheduler: address of an existing Dask scheduler (``tcp://host:8786``); None: a new LocalCluster.
        workers: LocalCluster worker processes (default: cores / threads_per_worker; 0: run in this process).
        threads_per_worker: Taichi CPU threads per worker (default 1).
        chunk: members per task (default: the study file's ``chunk``).
        resume: continue the study already in ``out`` (finished chunks are kept, failed runs retried).
        overwrite: replace the study already in ``out``.
        progress: show a progress bar over runs with the remaining time.
        arch, precision: the Taichi runtime of every task.
        client: an existing :class:`distributed.Client` to use instead of ``scheduler``/``workers``.

    Returns:
        The summary written to ``summary.json`` (counts, timings, the files written).
    """
    K = int(chunk or study.chunk)
    if K < 1:
        raise BadInput(f"--chunk must be at least 1 (members per task), got {K}")
    own = None
    if client is None:
        n_workers, tpw = execute.plan_workers(workers, threads_per_worker) if not scheduler else \
            (0, 1 if threads_per_worker is None else int(threads_per_worker))
        if scheduler or n_workers > 0:
            client, cluster = execute.connect(scheduler, n_workers, tpw)
            own = (client, cluster)
        threads = tpw if (scheduler or n_workers > 0) else None
    else:
        execute.check_workers(client)
        threads = 1 if threads_per_worker is None else int(threads_per_worker)
    try:
        with outdir.claim(out, marker=store.MARKER, resume=resume, overwrite=overwrite, what="study",
                          clear=store.PRODUCTS) as claim:
            return _run(study, claim, K, client, (arch, precision, threads), progress)
    finally:
        if own is not None:
            own[0].close()
            if own[1] is not None:
                own[1].close()


def _run(study: Study, claim, K: int, client, runtime: tuple, progress: bool) -> dict:
    out = claim.path
    fp = study.fingerprint()
    if claim.resuming:
        stored = json.loads((out / store.MARKER).read_text()).get("fingerprint")
        outdir.check_same(stored, fp, out_dir=out, what="study")
    else:
        store.write_text(out / "study.toml", study.text)
        store.write_text(out / "base_config.toml", study.base.to_toml())
        store.write_text(out / "samples.csv", store.samples_csv(study))
        store.write_text(out / "problem.json", json.dumps({"method": study.design.method,
                                                           **study.design.problem()}, indent=2))
        (out / store.CHUNK_DIR).mkdir(exist_ok=True)
        # the marker last: a folder holds a study only once its inputs are all written
        store.write_text(out / store.MARKER, json.dumps({"name": study.name, "n_runs": len(study.runs),
                                                         "fingerprint": fp}, indent=2))
    rows, errors, _ = store.read_chunks(out)
    todo = [r for r in study.runs if r.run_id not in rows]
    chunks = execute.make_chunks(study, todo, K, runtime)
    bar = _progress(len(study.runs), len(study.runs) - len(todo), progress)
    timing = {"sim_s": 0.0, "task_s": 0.0, "cpu_s": 0.0, "chunks": 0, "runs": 0}
    t0 = time.perf_counter()

    def on_result(res):
        store.write_chunk(out, res)
        timing["sim_s"] += res["sim_s"]
        timing["task_s"] += res["task_s"]
        timing["cpu_s"] += res.get("cpu_s", 0.0)
        timing["chunks"] += 1
        timing["runs"] += len(res["run_ids"])
        if bar is not None:
            bar.update(len(res["run_ids"]))
            if res["errors"]:
                bar.set_postfix_str(f"{len(res['errors'])} failed in the last chunk")

    try:
        execute.execute(chunks, on_result, client=client)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    rows, errors, bodies = store.read_chunks(out)
    csv_path, nc_path = store.write_tables(out, study, rows, errors)
    fields_path = store.write_fields(out, study, bodies)
    sens = _sensitivity(study, out, rows)
    n_workers = len(client.scheduler_info()["workers"]) if client is not None else 0
    summary = {"name": study.name, "runs": len(study.runs), "finished": len(rows), "failed": len(errors),
               "ran_now": timing["runs"], "chunks_now": timing["chunks"], "chunk_members": K,
               "workers": n_workers, "threads_per_worker": runtime[2], "wall_s": wall,
               "runs_per_s": timing["runs"] / wall if wall > 0 and timing["runs"] else None,
               "simulation_s": timing["sim_s"], "task_s": timing["task_s"], "task_cpu_s": timing["cpu_s"],
               "files": {"table": str(csv_path), "netcdf": str(nc_path),
                         "fields": str(fields_path) if fields_path else None,
                         "sensitivity": sens}}
    store.write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def _sensitivity(study: Study, out: Path, rows: dict) -> str | None:
    """sensitivity.csv and sensitivity.png for a SALib design (indices per scan and scenario when several)."""
    if not study.design.salib or study.design.method == "lhs":
        return None
    combos = sorted({(r.scan, r.scenario) for r in study.runs})
    columns = list(dict.fromkeys(c for row in rows.values() for c in row))
    outputs = {}
    for si, ci in combos:
        runs = [r for r in study.runs if (r.scan, r.scenario) == (si, ci)]
        prefix = "" if len(combos) == 1 else f"{study.scans[si].label}/{study.scenarios[ci].name}/"
        for c in columns:
            outputs[prefix + c] = np.array([rows[r.run_id][c] if r.run_id in rows else np.nan for r in runs])
    table = analyze.sensitivity_table(study.design, study.X, outputs)
    path = analyze.write_csv(out / "sensitivity.csv", table)
    analyze.figure(out / "sensitivity.png", study.design, table, title=f"{study.name}: {study.design.method}, "
                   f"N = {study.design.N}, {len(study.runs)} runs")
    return str(path)

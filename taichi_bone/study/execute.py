"""Running a study on Dask distributed: chunks of K runs, one :class:`~taichi_bone.simulation.Simulation` each.

**Batching.** Runs that share a scan, a scenario and the numerics (scheme, substep, rtol *and* dt_mech: the
ensemble stops every member's launch at every member's mechanics times, so mixing dt_mech would change the
step sequence) are cut into chunks of K members. A chunk is one Dask task and one ensemble run: K parameter
sets in the same kernel launches. Every member's result equals the same run made alone (tested to 1e-12).

**Taichi on Dask.** Taichi keeps one runtime per process and is not thread-safe, so a worker process runs
one task at a time on one thread (``nthreads=1``), and the task initialises Taichi lazily on that thread
(:func:`taichi_bone.runtime.init`, a no-op after the first task). The CPU threads are divided between workers:
``workers × threads_per_worker <= cores`` (Taichi's thread pool per worker is ``threads_per_worker``).
The default cluster is a :class:`distributed.LocalCluster` of worker processes; ``scheduler`` connects to an
existing one (``dask scheduler`` + ``dask worker --nthreads 1``, or dask-jobqueue), whose workers must be
single-threaded for the same reason.

**Failures.** A chunk that raises is rerun member by member in the same task, so only the runs that fail
are recorded as failed (with their error); a worker that dies has its task rescheduled by Dask.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass

import numpy as np

from ..errors import BadInput
from ..scenarios import Scenario
from ..section import Section
from ..timeline import to_day, to_ticks
from ..units import DAYS_PER_YEAR
from . import outputs as outputs_mod

#: seconds to wait for an existing scheduler (and for its first worker) before giving up with exit code 2
CONNECT_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class Chunk:
    """One task: K runs on one section and scenario with shared numerics.

    Attributes:
        key: the chunk's file name stem.
        run_ids: (K,) run ids; members: their parameter sets.
        section, scenario: what they simulate; fbm_cap: the optional cap on the initial fbm.
        outputs: output names; times_years: output times besides the end (years).
        field_runs: the run ids of this chunk whose fbm fields are kept.
        runtime: ``(arch, precision, threads)`` of the Taichi runtime the task initialises.
        mineral_stiffness: the matrix stiffness follows the mineral content (``[run] mineral_stiffness``; the
            runs then carry the mineral content whatever the outputs).
    """

    key: str
    run_ids: tuple
    members: tuple
    section: Section
    scenario: Scenario
    fbm_cap: float | None
    outputs: tuple
    times_years: tuple
    field_runs: tuple
    runtime: tuple
    mineral_stiffness: bool = False


def make_chunks(study, runs, K: int, runtime: tuple) -> list[Chunk]:
    """Group ``runs`` by (scan, scenario, numerics, varied scenario settings) and cut each group into chunks of at
    most K runs (one under a mechanically modulated periosteum)."""
    groups: dict = {}
    for r in runs:      # varied scenario settings give a run its own history: it batches only with its equals
        settings = tuple((k, v) for k, v in r.values.items() if k.startswith("scenario."))
        groups.setdefault((r.scan, r.scenario, r.params.numerics, settings), []).append(r)
    chunks = []
    fields = set(study.fields)
    for (si, _ci, _num, _settings), members in groups.items():
        history = members[0].history
        size = 1 if history.apposition_gain > 0 else K     # a modulated periosteum moves for one member
        for i in range(0, len(members), size):
            part = members[i:i + size]
            ids = tuple(r.run_id for r in part)
            digest = hashlib.sha1(json.dumps(ids).encode()).hexdigest()[:10]
            chunks.append(Chunk(key=f"c{ids[0]:07d}-{digest}", run_ids=ids, members=tuple(r.params for r in part),
                                section=study.scans[si].section, scenario=history,
                                fbm_cap=study.fbm_cap, outputs=study.outputs, times_years=study.times_years,
                                field_runs=tuple(r for r in ids if r in fields), runtime=runtime,
                                mineral_stiffness=study.base.run.mineral_stiffness))
    return chunks


def _ensure_runtime(arch: str, precision: str, threads: int | None):
    """Initialise Taichi on this thread unless this process already has (a worker's first task does it)."""
    from .. import runtime
    if runtime.is_initialised():
        cur = runtime.current()
        if cur.precision != precision or (arch != "auto" and cur.arch != arch):
            raise RuntimeError(f"this process runs Taichi as {cur.arch}/{cur.precision}, the study asks for "
                               f"{arch}/{precision}")
        return cur
    return runtime.init(arch=arch, precision=precision, threads=threads)


def _simulate(chunk: Chunk, idx: list[int]) -> tuple[dict, dict, dict, list, float]:
    """Run members ``idx`` of ``chunk`` as one ensemble: (rows, errors, fields, field times, Simulation.run s)."""
    from ..case import Case
    from ..simulation import Simulation
    members = [chunk.members[i] for i in idx]
    ids = [chunk.run_ids[i] for i in idx]
    mineral = chunk.mineral_stiffness or any(outputs_mod.OUTPUTS[n].needs == "mineral" for n in chunk.outputs)
    sim = Simulation(Case(chunk.section, members, chunk.scenario, labels=[f"run{r}" for r in ids],
                          fbm_cap=chunk.fbm_cap, mineral=mineral, mineral_stiffness=chunk.mineral_stiffness))
    end = float(chunk.scenario.duration_days)
    extra = [t * DAYS_PER_YEAR for t in chunk.times_years]
    wanted = {to_ticks(t) for t in [*extra, end]}
    keep_all = any(r in chunk.field_runs for r in ids)
    front = sim.front         # a moving periosteum: its grid is extended and its nodes count h·fbm (.outputs)
    fbm_at: dict = {}
    activity_at: dict = {}
    bmd: dict = {"vBMD_section_mg_cm3": [], "aBMD_g_cm2": []}

    def on_snapshot(snap):
        if mineral:
            for name, values in bmd.items():
                values.append(snap.series[name])
        t = to_ticks(snap.time_day)
        if keep_all or t in wanted:
            fbm_at[t] = snap.fields["fbm"]
            if front is not None:
                activity_at[t] = sim.activity.copy()

    t0 = time.perf_counter()
    rec = sim.run(on_snapshot=on_snapshot, extra_times=extra)
    sim_s = time.perf_counter() - t0
    if front is None:
        geo, fbm0, grown = outputs_mod.geometry(chunk.section, sim.fbm0), sim.fbm0, {}
    else:
        geo = outputs_mod.grown_geometry(outputs_mod.geometry(chunk.section, sim.fbm0[front.initial]), sim.section,
                                         front.initial)
        fbm0 = np.where(front.initial, sim.fbm0, 0.0)     # a band node holds no bone until the front reaches it
        grown = {"initial": front.initial, "initial_section": chunk.section}
    rows, errors, fields = {}, {}, {}
    ticks = sorted(fbm_at)
    for k, rid in enumerate(ids):
        view = outputs_mod.RunView(section=sim.section, geo=geo, fbm0=fbm0,
                                   fbm_at={t: fbm_at[to_ticks(t)][k] for t in [*extra, end]},
                                   times_day=rec.times_day, area_mm2=rec.bone_area_mm2[k], end_day=end,
                                   times_years=chunk.times_years, y_nc_mm=float(sim.beam0[k].y_nc_mm),
                                   z_nc_mm=float(sim.beam0[k].z_nc_mm),
                                   bending_angle_deg=float(members[k].loads.bending_angle_deg),
                                   bmd={n: np.array([a[k] for a in v]) for n, v in bmd.items()} if mineral else None,
                                   activity_at=None if front is None else {t: activity_at[to_ticks(t)]
                                                                           for t in [*extra, end]}, **grown)
        row = outputs_mod.compute(chunk.outputs, view)
        bad = [c for c, v in row.items() if not np.isfinite(v)]
        if bad:
            errors[rid] = f"non-finite output {bad[0]} (the run left the model's valid state)"
            continue
        rows[rid] = row
        if rid in chunk.field_runs:
            fields[rid] = np.stack([fbm_at[t][k] for t in ticks])
    return rows, errors, fields, [to_day(t) for t in ticks], sim_s


def run_chunk(chunk: Chunk) -> dict:
    """The Dask task: run one chunk and return its rows, errors, fields and timings (plain data).

    A chunk that raises is rerun member by member, so only the failing runs are recorded with their error.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    _ensure_runtime(*chunk.runtime)
    K = len(chunk.run_ids)
    try:
        rows, errors, fields, times, sim_s = _simulate(chunk, list(range(K)))
    except Exception as exc:  # noqa: BLE001 - any failure of a run is recorded, not raised
        if K == 1:
            rows, errors, fields, times, sim_s = {}, {chunk.run_ids[0]: f"{type(exc).__name__}: {exc}"}, {}, [], 0.0
        else:
            rows, errors, fields, times, sim_s = {}, {}, {}, [], 0.0
            for i in range(K):
                try:
                    r, e, f, times_i, s = _simulate(chunk, [i])
                except Exception as exc_i:  # noqa: BLE001
                    errors[chunk.run_ids[i]] = f"{type(exc_i).__name__}: {exc_i}"
                    continue
                rows.update(r)
                errors.update(e)
                fields.update(f)
                times = times_i or times
                sim_s += s
    return {"key": chunk.key, "run_ids": list(chunk.run_ids), "rows": rows, "errors": errors, "fields": fields,
            "field_times_day": times, "sim_s": sim_s, "task_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0, "pid": os.getpid()}


# ---------------------------------------------------------------------------------------------- the cluster
def cpu_count() -> int:
    """CPUs this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def plan_workers(workers: int | None, threads_per_worker: int | None) -> tuple[int, int]:
    """``(workers, threads per worker)`` for a LocalCluster: by default one single-threaded worker per core.

    Raises:
        BadInput: a negative count, or ``workers × threads_per_worker`` above the cores (oversubscribed).
    """
    cores = cpu_count()
    tpw = 1 if threads_per_worker is None else int(threads_per_worker)
    if tpw < 1:
        raise BadInput(f"--threads-per-worker must be at least 1, got {tpw}")
    n = max(1, cores // tpw) if workers is None else int(workers)
    if n < 0:
        raise BadInput(f"--workers must be 0 (run in this process) or more, got {n}")
    if max(n, 1) * tpw > cores:
        raise BadInput(f"{n} workers x {tpw} threads oversubscribe the {cores} cores; lower --workers or "
                       "--threads-per-worker")
    return n, tpw


def check_workers(client) -> None:
    """Refuse a cluster with a multi-threaded worker: two tasks at once in one process would share its Taichi
    runtime, which is not thread-safe."""
    threaded = [w for w, info in client.scheduler_info()["workers"].items() if info.get("nthreads", 1) != 1]
    if threaded:
        raise BadInput(f"Dask worker {threaded[0]} runs several threads; Taichi is not thread-safe, so start "
                       "the workers with --nthreads 1 (and --nworkers N for N processes)")


def connect(scheduler: str | None, workers: int, threads_per_worker: int):
    """A :class:`distributed.Client`: to ``scheduler`` (an address) or to a new LocalCluster of ``workers``
    single-threaded worker processes. Returns ``(client, cluster or None)``.

    Raises:
        BadInput: the scheduler cannot be reached, has no worker within :data:`CONNECT_TIMEOUT_S`, or has a
            worker with more than one thread.
    """
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise BadInput(f"cannot reach the Dask scheduler at {scheduler!r} within {CONNECT_TIMEOUT_S:g} s "
                           f"({type(exc).__name__}); start it with `dask scheduler` or drop --scheduler") from None
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
        except (TimeoutError, OSError):
            client.close()
            raise BadInput(f"the Dask scheduler at {scheduler!r} has no worker; start one with `dask worker "
                           f"{scheduler} --nthreads 1`") from None
        try:
            check_workers(client)
        except BadInput:
            client.close()
            raise
        return client, None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster


def execute(chunks: list[Chunk], on_result, client=None) -> None:
    """Run ``chunks`` (on ``client``, or one by one in this process) and call ``on_result(result)`` as each
    finishes. A task that Dask gives up on (its workers kept dying) becomes errors for all its runs."""
    if client is None:
        for c in chunks:
            on_result(run_chunk(c))
        return
    from distributed import as_completed
    futures = {}
    for c in chunks:
        futures[client.submit(run_chunk, c, key=f"taichi-bone-{c.key}-{time.time_ns()}", pure=False)] = c
    for fut in as_completed(futures):
        c = futures.pop(fut)
        if fut.status == "error":
            exc = fut.exception()
            on_result({"key": c.key, "run_ids": list(c.run_ids), "rows": {},
                       "errors": {r: f"{type(exc).__name__}: {exc}" for r in c.run_ids}, "fields": {},
                       "field_times_day": [], "sim_s": 0.0, "task_s": 0.0, "cpu_s": 0.0, "pid": None})
        else:
            on_result(fut.result())
        fut.release()

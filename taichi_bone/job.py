"""One run from its case to its files: the main job of ``taichi-bone run`` and ``tb.run``.

A run is a pure function of its :class:`~taichi_bone.case.Case`: the members' parameters, the scenario and the
section. It writes, into ``out_dir``:

* ``result.nc``: NetCDF4 with every snapshot, appended as each interval finishes (resumable);
* ``series.csv``: the total bone area time series, appended as produced;
* ``config.toml``: the resolved configuration (rerunning it reproduces the result);
* ``fields/``: PNG field dumps per snapshot and an animated GIF (optional);
* ``summary.json``: loss figures, the preset and its caveat, timings.

Everything is written as it is produced, so an interrupted run loses nothing already computed and
can be resumed with ``resume=True``. The folder rules (no silent replacement, one writer at a time, resume only
from the same inputs) are :mod:`taichi_bone.outdir`'s.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from . import __version__, fields, outdir, runtime
from .case import Case
from .errors import BadInput
from .params import PRESET_NOTES, ModelParams
from .scenarios import Scenario
from .section import Section
from .simulation import Simulation, instability_bands
from .stimulus import COUPLED
from .timeline import to_day, to_ticks
from .units import DAYS_PER_YEAR


def progress_bar(total_days: float, enabled: bool, desc: str, start_day: float = 0.0):
    """A tqdm bar in years and its ``update(t_day, duration)`` callback; ``(None, no-op)`` when disabled.

    Args:
        total_days: where the bar ends (day). enabled: False gives no bar. desc: its label.
        start_day: where it starts (a resumed run's last interval, day).
    """
    if not enabled:
        return None, lambda *a: None
    from tqdm import tqdm
    bar = tqdm(total=round(total_days / DAYS_PER_YEAR, 3), initial=round(start_day / DAYS_PER_YEAR, 3), unit="yr", desc=desc,
               dynamic_ncols=True, bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} yr [{elapsed}<{remaining}]")
    state = {"t": float(start_day)}

    def update(t_day, _dur):
        bar.update(round((t_day - state["t"]) / DAYS_PER_YEAR, 6))
        state["t"] = t_day

    return bar, update


def run_fingerprint(section: Section, members: Sequence[ModelParams], scenario: Scenario, labels: Sequence[str],
                    fbm_cap: float | None, runtime_info: Mapping | None) -> dict:
    """What determines a run's result, stored with it: a resume is allowed only when this is unchanged.

    Returns:
        ``{"version", "section_sha256", "params": {label: parameters}, "scenario", "fbm_cap", "arch",
        "precision"}`` as plain JSON values (the section is hashed by content: grid, spacing and origin).
    """
    rt = dict(runtime_info or {})
    return {"version": __version__,
            "section_sha256": outdir.content_hash(np.asarray(section.fbm, dtype=np.float64), section.spacing_mm,
                                                  section.y0_mm, section.z0_mm),
            "params": {lab: p.to_dict() for lab, p in zip(labels, members)},
            "scenario": scenario.to_dict(), "fbm_cap": fbm_cap,
            "arch": rt.get("arch"), "precision": rt.get("precision")}


def _open_for_resume(nc_path: Path, notify: Callable[[str], None]):
    """The result to continue and its last state (None before the first interval); a damaged file is replaced by
    a copy of its intact intervals first, the damaged one kept beside it as ``result.damaged.nc``."""
    from . import results
    try:
        res = results.open_result(nc_path)
        if res.layout != results.LAYOUT:
            raise results.earlier_layout(nc_path)
        return res, (res.last_state(as_nodes=True) if res.n_times else None)   # the last interval's checksums
    except results.DamagedResult as e:
        damaged = nc_path.with_name(f"{nc_path.stem}.damaged{nc_path.suffix}")
        os.replace(nc_path, damaged)
        n = results.salvage(damaged, nc_path)
        notify(f"{e.path} was damaged (kept as {damaged.name}); resuming from its {n} intact intervals")
    res = results.open_result(nc_path)
    return res, (res.last_state(as_nodes=True) if res.n_times else None)


def _mechanics_fields(res, sim, t_day: float) -> dict:
    """``{day: {"fbm": (K, n)[, "mineral_content": (K, n)]}}`` of the file's snapshots at the members' last
    mechanics updates before ``t_day``: a run resumed between two updates writes the beam fields of the last one."""
    ticks, start = to_ticks(np.asarray(res.times, dtype=np.float64)), to_ticks(t_day)
    out = {}
    for t in {to_ticks(day) for day in sim.last_mechanics_days(t_day)}:
        hit = np.flatnonzero(ticks == t)
        if t < start and hit.size:
            out[to_day(t)] = {name: res.field(name, int(hit[0]))[:, res.mask]
                        for name in ("fbm", "mineral_content") if name in res.field_names}
    return out


def run_case(case: Case, out_dir, *, progress: bool = True, dumps: bool = True, resume: bool = False,
             runtime_info: dict | None = None, overwrite: bool = False,
             notify: Callable[[str], None] | None = None) -> dict:
    """Run a case and write its results into ``out_dir``.

    The folder is claimed with :func:`taichi_bone.outdir.claim`: a folder holding a result is refused unless
    ``resume`` (continue it; the stored :func:`run_fingerprint` must match) or ``overwrite`` (replace it), and
    a second process writing into the same folder is refused.

    Args:
        case: what runs; a case from a configuration also writes ``config.toml`` (:func:`saved_config`).
        progress: show a progress bar. dumps: draw the field pictures and the GIF into ``out_dir/fields``.
        resume: continue the interrupted run in ``out_dir`` (a damaged file is repaired from its intact
            intervals first); a finished run is left unchanged and its summary returned with
            ``"already_finished": True``.
        runtime_info: the Taichi runtime's description (default: the running one's).
        overwrite: replace the result in ``out_dir``.
        notify: called with one-line notes for the user (a repaired file); default: nothing.

    Returns:
        The summary dictionary also written to ``summary.json``.
    """
    from .config import provenance

    notify = notify or (lambda _msg: None)
    out = Path(out_dir)
    nc_path = out / "result.nc"
    try:
        sim = Simulation(case)
    except np.linalg.LinAlgError as e:   # parameters inside their ranges can still make the stiffness singular
        raise BadInput(f"the [micro] stiffness values give a singular bone matrix stiffness ({e}); give a positive "
                       "definite stiffness (the paper's values are the defaults)") from None
    if runtime_info is None and runtime.is_initialised():
        runtime_info = runtime.current().to_dict()
    members, scenario, section = list(case.members), case.scenario, case.section
    fingerprint = run_fingerprint(section, members, scenario, sim.labels, case.fbm_cap, runtime_info)
    if case.mineral:   # a run with the tracer resumes only as one (without it, the fingerprint is the earlier one)
        fingerprint["mineral"] = True
    if case.mineral_stiffness:
        fingerprint["mineral_stiffness"] = True
    config_toml = saved_config(case, out, runtime_info) if case.config is not None else ""
    with outdir.claim(out, marker="result.nc", resume=resume, overwrite=overwrite, what="run",
                      clear=("result.damaged.nc", "series.csv", "summary.json", "config.toml", "fields")):
        start_day, state = 0.0, None
        if resume:
            res, state = _open_for_resume(nc_path, notify)
            outdir.check_same(res.attrs.get("fingerprint_json"), fingerprint, out_dir=out, what="run")
            if res.n_times and to_ticks(res.times[-1]) >= to_ticks(scenario.duration_days):
                summary_path = out / "summary.json"
                summary = json.loads(summary_path.read_text()) if summary_path.exists() else \
                    _write_summary(out, sim, scenario, *_summary_series(res), section, None, 0.0, None)
                return {**summary, "already_finished": True}
            if state is not None:
                sim.restore(state.time_day, state.fields, _mechanics_fields(res, sim, state.time_day))
                start_day = float(state.time_day)
        try:
            # sim.section is the section itself, or its grid extended by a moving periosteum's band
            return _simulate(sim, members, scenario, sim.section, out, nc_path, start_day, resume, dumps, progress,
                             config_toml, runtime_info, fingerprint, provenance())
        except OSError as e:   # the summary, the CSV or the pictures (result.nc's own failures say more)
            raise outdir.write_error(out, e) from None


def _simulate(sim, members, scenario, section, out: Path, nc_path: Path, start_day: float, resume: bool,
              dumps: bool, progress: bool, config_toml: str, runtime_info, fingerprint: dict, prov: dict) -> dict:
    """The run itself, in a claimed folder: results written as each interval finishes, then the summary."""
    from . import results
    if config_toml and not resume:
        (out / "config.toml").write_text(config_toml)
    desc = sim.describe()
    attrs = {"title": f"taichi-bone {scenario.name} run", "preset": ",".join(desc["presets"]),
             "preset_note": " | ".join(f"{k}: {v}" for k, v in desc["preset_notes"].items()),
             "config_toml": config_toml, "scenario_json": scenario.to_json(),
             "params_json": json.dumps([p.to_dict() for p in members]),
             "provenance_json": json.dumps(prov),
             "runtime_json": json.dumps(runtime_info or {}),
             "labels_json": json.dumps(sim.labels),
             "fingerprint_json": json.dumps(fingerprint)}
    member_vars = {"PTH_osteoporosis_pM": np.array([p.hormones.PTH_osteoporosis_pM for p in members]),
                   "kappa_pM_per_day": np.array([p.stimulus.kappa_pM_per_day for p in members]),
                   "lambda": np.array([p.stimulus.lambda_ for p in members]),
                   "dt_mech_day": np.array([p.numerics.dt_mech_day for p in members]),
                   "s_f": np.array([p.bone.s_f for p in members])}
    if resume:
        writer = results.ResultWriter.resume(nc_path)
    else:
        stored = dataclasses.replace(section, meta=outdir.portable_meta(section.meta, out))   # no machine paths
        extra_fields, extra_series = fields.run_declarations(sim)    # a treated or mineral run's outputs
        writer = results.ResultWriter(nc_path, stored, members=member_vars, attrs=attrs, labels=sim.labels,
                                      extra_fields=extra_fields, extra_series=extra_series)
        writer.set_static({"fbm0": section.scatter(sim.initial_fbm()),
                           **{f"psi0_{kind.name}_GPa": section.scatter(sim.psi0[0][kind.name]) for kind in COUPLED}})
    dump_dir = out / "fields"
    dumper = None
    if dumps and not resume:   # a resumed run draws its pictures from the whole file at the end (below)
        from . import fielddump
        # mu (what the cells feel) equals the mu of the selected kind: picture every kind's
        dumper = fielddump.SnapshotDumper(dump_dir, section, fbm0=sim.initial_fbm(),
                                          names=tuple(n for n in fielddump.DEFAULT_FIELDS if n != "mu"),
                                          label=f"{scenario.name}, preset {','.join(desc['presets'])}")

    # a file begun before a derived output existed (resumed) goes on without it: it is a function of the fbm stored
    derived = {o.name for o in (*fields.NODE_FIELDS, *fields.SERIES_FIELDS) if o.derived}

    def declared(values, known):
        return {k: v for k, v in values.items() if k in known or k not in derived}

    written = []   # (time, series) of each snapshot written: a fresh run's summary, without reading the file back
    last_fbm = []  # member 0's fbm at the last snapshot written: the treatment figure's map of the change
    keep_fbm = dumper is not None and bool(scenario.treatments)

    def on_snapshot(snap):
        if writer.n_written and to_ticks(snap.time_day) <= to_ticks(writer.last_time_day):   # in the file (resumed)
            return
        writer.append(snap.time_day, declared(snap.fields, writer.fields), declared(snap.series, writer.series))
        written.append((snap.time_day, snap.series))
        if keep_fbm:
            last_fbm[:] = [np.array(snap.fields["fbm"][0], dtype=np.float64)]
        if dumper is not None:
            dumper(snap)

    bar, update = progress_bar(scenario.duration_days, progress, scenario.name, start_day=start_day)
    t0 = time.perf_counter()
    try:
        rec = sim.run(on_snapshot=on_snapshot, progress=update, start_day=start_day)
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    run = f"{sim.labels[0]}, preset {members[0].preset}"
    if not resume:      # every series of the snapshots written: the summary's and the whole-run figures'
        times, stacked = _written_series(written, writer.series)
    if dumper is not None:      # the whole-run figures of member 0, drawn in a picture process from these snapshots
        t_day, series = times, {n: v[0] for n, v in stacked.items()}
        if sim.mineral_content is not None:
            dumper.figure("bmd", t_day=t_day, series=series, path=dump_dir / "bmd.png",
                          caption=f"{scenario.name}: section vBMD, aBMD and bone area, and bone area by cortical "
                                  f"third ({run})")
        if scenario.treatments:
            from . import plots
            from .maps import as_grid
            dumper.figure("treatment", t_day=t_day, series=series, path=dump_dir / "treatment.png",
                          caption=plots.treatment_caption(f"{scenario.name} ({run})", series),
                          section=section, fbm_change=as_grid(section, last_fbm[0] - sim.initial_fbm()),
                          pk=(sim.course.grid_day, sim.course.serum_ng_per_mL))
    gif = dumper.finish() if dumper is not None else None
    if dumps and resume:   # every picture from the whole file: limits over the whole run, none from a partial set
        from . import fielddump, plots
        gif = next((p for p in fielddump.dump_result(nc_path, dump_dir) if str(p).endswith(".gif")), None)
        if sim.mineral_content is not None:
            plots.bmd(*plots.bmd_series_from_result(nc_path), dump_dir / "bmd.png",
                      caption=f"{scenario.name}: section vBMD, aBMD and bone area, and bone area by cortical third "
                              f"({run})")
        if scenario.treatments:
            plots.treatment_from_result(nc_path, dump_dir / "treatment.png", f"{scenario.name} ({run})")
    if resume:   # the summary covers the whole file, of which this run wrote its own part
        times, series = _summary_series(results.open_result(nc_path))
    else:
        series = {n: stacked[n] for n in _SUMMARY_SERIES if n in stacked}
    return _write_summary(out, sim, scenario, times, series, section, rec, wall, gif,
                          resumed_from_day=start_day if resume else None)


#: the series summary.json is made of (the BMD ones only in runs with the mineral option)
_SUMMARY_SERIES = ("bone_area_mm2", "vBMD_section_mg_cm3", "aBMD_g_cm2")


def _written_series(written: list, names) -> tuple[np.ndarray, dict]:
    """The times (nt,) and the series ``{name: (K, nt)}`` of ``names`` of the snapshots a run wrote, ``written``
    as ``[(time, {name: (K,)})]``."""
    return (np.array([t for t, _ in written]),
            {n: np.stack([np.asarray(v[n], dtype=np.float64) for _, v in written], axis=1) for n in names})


def _summary_series(res) -> tuple[np.ndarray, dict]:
    """The times (nt,) and the :data:`_SUMMARY_SERIES` ``{name: (K, nt)}`` of a result file."""
    return res.times, {n: res.series(n) for n in _SUMMARY_SERIES if n in res.series_names}


def _write_summary(out: Path, sim, scenario, times, series, section, rec, wall: float, gif,
                   resumed_from_day=None) -> dict:
    """summary.json from the whole run's series: ``times`` (nt,) day, ``series`` ``{name: (K, nt)}`` (a resumed
    run's record covers only its own part)."""
    members = sim.members
    desc = sim.describe()
    area = series["bone_area_mm2"]
    rel = area / area[:, :1] - 1.0
    summary = {"scenario": scenario.name, "scenario_description": scenario.description,
               "presets": desc["presets"], "preset_notes": desc["preset_notes"], "labels": sim.labels,
               "stimulus": [p.stimulus.kind for p in members], "n_rve": sim.n, "spacing_mm": section.spacing_mm,
               "duration_days": scenario.duration_days,
               "bone_area_initial_mm2": area[:, 0].tolist(),
               "bone_area_final_mm2": area[:, -1].tolist(),
               "relative_area_change_final": rel[:, -1].tolist(),
               "unstable_fbm_bands": [list(map(list, instability_bands(p))) for p in members],
               "n_rve_start_unstable_high": sim.n_unstable_start().tolist(),
               "n_rve_start_unstable_low": sim.n_unstable_low_start().tolist(),
               "n_rve_entered_unstable_high": sim.n_unstable_entered().tolist(),   # at the snapshots of this run
               "scheme": members[0].numerics.scheme, "rtol": members[0].numerics.rtol,
               "wall_s": wall, "first_launch_s_incl_compile": rec.compile_s if rec else None,
               "substeps": rec.n_substeps if rec else None, "rve_steps": rec.rve_steps if rec else None,
               "result": "result.nc", "gif": outdir.portable_path(gif, out) if gif else None}
    if resumed_from_day is not None:
        summary["resumed_from_day"] = resumed_from_day   # wall_s, substeps and rve_steps count the resumed part
    yearly = [i for i, t in enumerate(times) if abs(t - DAYS_PER_YEAR) < 1e-6]
    if yearly:
        summary["relative_area_change_first_year"] = rel[:, yearly[0]].tolist()
    for name in ("vBMD_section_mg_cm3", "aBMD_g_cm2"):
        if name in series:      # runs with the mineral option
            v = series[name]
            summary[f"{name}_initial"] = v[:, 0].tolist()
            summary[f"relative_{name.split('_')[0]}_change_final"] = (v[:, -1] / v[:, 0] - 1.0).tolist()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def saved_config(case: Case, out, runtime_info: Mapping | None) -> str:
    """The ``config.toml`` a result keeps, which reruns it: the resolved parameters, the explicit scenario table,
    the thread count asked for (``--threads``, the configuration or the environment; 0: all cores, and the
    provenance records how many ran), a scan file relative to the result folder, and no output folder of this
    machine (a rerun writes where its own ``--out`` says)."""
    from .config import RunOptions
    from .scan import PRESETS
    cfg = case.config
    rt = dict(runtime_info or {})
    run = dataclasses.replace(cfg.run, out=RunOptions().out, resume=False,
                              threads=int(rt.get("threads") or cfg.run.threads))
    if run.scan not in PRESETS and Path(run.scan).exists():
        run = dataclasses.replace(run, scan=outdir.portable_path(run.scan, out))
    return dataclasses.replace(cfg, params=case.params, scenario=case.scenario.to_dict(), run=run).to_toml()


def preset_banner(members: Sequence[ModelParams]) -> str:
    """One line per preset used, stating its caveat (results never hide which preset made them)."""
    return "\n".join(f"preset '{name}': {PRESET_NOTES.get(name, '')}" for name in sorted({p.preset for p in members}))

"""One run from (configuration, section) to result files: the main job of ``taichi-bone run``.

A run is a pure function of its inputs: the resolved parameters, the scenario and the section.
It writes, into ``out_dir``:

* ``result.nc``: NetCDF4 with every snapshot, appended as each interval finishes (resumable);
* ``series.csv``: the total bone area time series, appended as produced;
* ``config.toml``: the resolved configuration (rerunning it reproduces the result);
* ``fields/``: PNG field dumps per snapshot and an animated GIF (optional);
* ``summary.json``: loss figures, the preset and its caveat, timings.

Everything is written as it is produced, so an interrupted run loses nothing already computed and
can be resumed with ``resume=True``.
"""
from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .errors import BadInput
from .params import PRESET_NOTES, ModelParams
from .scenarios import Scenario
from .section import Section
from .simulation import Simulation, instability_bands


def progress_bar(total_days: float, enabled: bool, desc: str):
    """A tqdm bar in years and its ``update(t_day, duration)`` callback; ``(None, no-op)`` when disabled."""
    if not enabled:
        return None, lambda *a: None
    from tqdm import tqdm
    bar = tqdm(total=round(total_days / 365.0, 3), unit="yr", desc=desc, dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} yr [{elapsed}<{remaining}]")
    state = {"t": 0.0}

    def update(t_day, _dur):
        bar.update(round((t_day - state["t"]) / 365.0, 6))
        state["t"] = t_day

    return bar, update


def run_case(section: Section, params: ModelParams | Sequence[ModelParams], scenario: Scenario, out_dir,
             labels: Sequence[str] | None = None, fbm_cap: float | None = None, progress: bool = True,
             dumps: bool = True, config_toml: str = "", resume: bool = False, runtime_info: dict | None = None
             ) -> dict:
    """Run ``scenario`` on ``section`` for one parameter set (or an ensemble) and write the results.

    Returns the summary dictionary also written to ``summary.json``.
    """
    from . import results
    from .config import provenance

    members = list(params) if isinstance(params, (list, tuple)) else [params]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    nc_path = out / "result.nc"
    sim = Simulation(section, members, scenario, labels=labels, fbm_cap=fbm_cap)
    start_day = 0.0
    if resume and nc_path.exists():
        res = results.open_result(nc_path)
        last_t, fields = res.last_state()
        mask = section.mask
        sim.restore(last_t, {k: np.asarray(v)[:, mask] if np.asarray(v).ndim == 3 else v for k, v in fields.items()})
        start_day = float(last_t)
        if start_day >= scenario.duration_days - 1e-9:
            return json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    elif resume:
        raise BadInput(f"cannot resume: {nc_path} does not exist; run without --resume first")
    if config_toml:
        (out / "config.toml").write_text(config_toml)
    desc = sim.describe()
    attrs = {"title": f"taichi-bone {scenario.name} run", "preset": ",".join(desc["presets"]),
             "preset_note": " | ".join(f"{k}: {v}" for k, v in desc["preset_notes"].items()),
             "config_toml": config_toml, "scenario_json": scenario.to_json(),
             "params_json": json.dumps([p.to_dict() for p in members]),
             "provenance_json": json.dumps(provenance()),
             "runtime_json": json.dumps(runtime_info or {}),
             "labels_json": json.dumps(sim.labels)}
    member_vars = {"PTH_osteoporosis_pM": np.array([p.hormones.PTH_osteoporosis_pM for p in members]),
                   "kappa_pM_per_day": np.array([p.stimulus.kappa_pM_per_day for p in members]),
                   "lambda": np.array([p.stimulus.lambda_ for p in members]),
                   "dt_mech_day": np.array([p.numerics.dt_mech_day for p in members]),
                   "s_f": np.array([p.bone.s_f for p in members])}
    if resume:
        writer = results.ResultWriter.resume(nc_path)
    else:
        writer = results.ResultWriter(nc_path, section, members=member_vars, attrs=attrs)
        writer.set_static({"fbm0": section.scatter(sim.fbm0),
                           "psi0_micro_GPa": section.scatter(sim.psi0[0]["micro"]),
                           "psi0_tissue_GPa": section.scatter(sim.psi0[0]["tissue"])})
    dump_dir = out / "fields"
    dumper = None
    if dumps:
        from . import fielddump
        # mu (what the cells feel) equals mu_micro or mu_tissue of the selected stimulus: picture the two kinds
        dumper = fielddump.SnapshotDumper(dump_dir, section, fbm0=sim.fbm0,
                                          names=("fbm", "fbm_change", "mu_micro", "mu_tissue", "chi_per_day"),
                                          label=f"{scenario.name}, preset {','.join(desc['presets'])}")

    def on_snapshot(snap):
        if resume and snap.time_day <= start_day + 1e-9:
            return
        writer.append(snap.time_day, snap.fields, snap.series)
        if dumper is not None:
            dumper(snap)

    bar, update = progress_bar(scenario.duration_days - start_day, progress, scenario.name)
    t0 = time.perf_counter()
    try:
        rec = sim.run(on_snapshot=on_snapshot, progress=update, start_day=start_day)
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    gif = dumper.finish() if dumper is not None else None
    rel = rec.relative_area_change()
    summary = {"scenario": scenario.name, "scenario_description": scenario.description,
               "presets": desc["presets"], "preset_notes": desc["preset_notes"], "labels": sim.labels,
               "stimulus": [p.stimulus.kind for p in members], "n_rve": sim.n, "spacing_mm": section.spacing_mm,
               "duration_days": scenario.duration_days,
               "bone_area_initial_mm2": rec.bone_area_mm2[:, 0].tolist(),
               "bone_area_final_mm2": rec.bone_area_mm2[:, -1].tolist(),
               "relative_area_change_final": rel[:, -1].tolist(),
               "unstable_fbm_bands": [list(map(list, instability_bands(p))) for p in members],
               "n_rve_start_unstable_high": rec.n_unstable_start.tolist(),
               "n_rve_start_unstable_low": sim.n_unstable_low_start().tolist(),
               "scheme": members[0].numerics.scheme, "rtol": members[0].numerics.rtol,
               "wall_s": wall, "first_launch_s_incl_compile": rec.compile_s, "substeps": rec.n_substeps,
               "rve_steps": rec.rve_steps,
               "result": str(nc_path), "gif": str(gif) if gif else None}
    yearly = [i for i, t in enumerate(rec.times_day) if abs(t - 365.0) < 1e-6]
    if yearly:
        summary["relative_area_change_first_year"] = rel[:, yearly[0]].tolist()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def preset_banner(members: Sequence[ModelParams]) -> str:
    """One line per preset used, stating its caveat (results never hide which preset made them)."""
    return "\n".join(f"preset '{name}': {PRESET_NOTES.get(name, '')}" for name in sorted({p.preset for p in members}))

"""The ``taichi-bone`` command line: one subcommand per job.

Exit codes: 0 success, 2 bad input (one clear sentence, no traceback), 1 other failure (traceback
only with ``--debug``). Taichi is initialised here, once, from ``--arch`` and ``--precision``.
"""
from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

from . import __version__
from .units import DAYS_PER_YEAR

EPILOG = ("Results always state the parameter preset that made them. The default 'paper' preset relies on an "
          "inferred implementation convention (s_f = 100 on the fbm equation, docs/model.md §10.3); "
          "'consistent' uses the fbm equation as printed and recalibrates itself.")


# ---------------------------------------------------------------------------------------------- helpers
def init_runtime(args, cfg=None):
    """Initialise Taichi once: command-line flags win over the configuration's [run] values."""
    from . import runtime
    arch = args.arch or (cfg.run.arch if cfg is not None else "cpu")
    precision = args.precision or (cfg.run.precision if cfg is not None else "f64")
    threads = args.threads or ((cfg.run.threads or None) if cfg is not None else None)
    return runtime.init(arch=arch, precision=precision, threads=threads, debug=args.debug_kernels)


def _say(args, *msg):
    if not args.quiet:
        print(*msg, flush=True)


#: the dedicated flags of a case and the configuration keys they set
CASE_FLAGS = (("preset", "run.preset"), ("stimulus", "stimulus.kind"), ("scan", "run.scan"),
              ("spacing_mm", "run.spacing_mm"), ("years", "run.duration_years"), ("fbm_cap", "run.fbm_cap"))
RUN_FLAGS = (*CASE_FLAGS, ("scenario", "run.scenario"), ("out", "run.out"), ("resume", "run.resume"))


def _layers(args, flags=RUN_FLAGS) -> list:
    """The command line's layers over the case file: each ``--set`` string, then the dedicated flags."""
    from . import config
    given = {key: v for flag, key in flags if (v := getattr(args, flag, None)) is not None and v is not False}
    return [config.set_layer(item) for item in getattr(args, "set", None) or []] + \
        [config.dotted_layer("the command-line flags", given)]


def _resolve(args, flags=RUN_FLAGS):
    """Layered configuration: package defaults < --config file < --set overrides < dedicated flags."""
    from . import config
    return config.resolve_layers(_layers(args, flags), file=getattr(args, "config", None))


def _write_json(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, default=float))
    return path


# ---------------------------------------------------------------------------------------------- commands
def cmd_run(args):
    scenario = args.scenario
    if scenario and scenario.endswith(".toml") and not args.config:
        args.config = scenario      # a case file given as the scenario: the whole file is the case
        scenario = args.scenario = None
    cfg = _resolve(args)
    dumps = cfg.run.dump_pictures and not args.no_dumps
    from . import fielddump
    if dumps and not cfg.run.resume:
        fielddump.start_picture_processes()           # their start overlaps Taichi's and the section's
    try:
        return _run_resolved(args, cfg, scenario, dumps)
    finally:
        fielddump.release_started()                    # those no dumper took: the run was refused or failed


def _run_resolved(args, cfg, scenario, dumps: bool) -> int:
    """The run command once its configuration is resolved: a scenario named on the command line (a name or a
    scenario file) wins over the case's [scenario] table."""
    from .case import case_of
    case = case_of(cfg, scenario=scenario)      # every refusal of the inputs before Taichi starts
    rt = init_runtime(args, cfg)
    from .job import preset_banner, run_case
    scen, section = case.scenario, case.section
    out = Path(args.out) if args.out else Path(cfg.run.out) / scen.name
    _say(args, preset_banner(case.members))
    _say(args, f"{scen.name}: {scen.description}; {section.mask.sum()} RVEs at {section.spacing_mm} mm; "
               f"stimulus {case.params.stimulus.kind}; {'resuming' if cfg.run.resume else 'writing'} {out}/")
    summary = run_case(case, out, progress=not args.quiet, dumps=dumps, resume=cfg.run.resume,
                       overwrite=args.overwrite, runtime_info=rt.to_dict(), notify=lambda msg: _say(args, msg))
    if summary.get("already_finished"):
        _say(args, f"{out} already holds this run, finished at day {summary['duration_days']:g}; nothing changed "
                   "(use --overwrite to run it again)")
        return 0
    n_hi = summary.get("n_rve_start_unstable_high", [0])[0]
    _say(args, f"total bone area {summary['bone_area_initial_mm2'][0]:.2f} -> {summary['bone_area_final_mm2'][0]:.2f}"
               f" mm² ({100 * summary['relative_area_change_final'][0]:+.3f} %) in {summary['wall_s']:.2f} s")
    bands = summary.get("unstable_fbm_bands", [[]])[0]
    high = [b for b in bands if b[0] >= 0.5]
    low = [b for b in bands if b[0] < 0.5]
    if n_hi:
        _say(args, f"note: {n_hi} RVEs start above fbm {high[0][0]:.4f}, where this preset's steady state is "
                   "linearly unstable (computed from the Jacobian; docs/model.md §11); see --fbm-cap "
                   "for a sensitivity run")
    n_in = summary.get("n_rve_entered_unstable_high", [0])[0]
    if n_in and high:
        _say(args, f"note: {n_in} RVEs were pushed above fbm {high[0][0]:.4f} during the run (e.g. by a treatment), "
                   "into the band where this preset's steady state is linearly unstable; results there depend on "
                   "the solver (docs/model.md §11)")
    n_lo = summary.get("n_rve_start_unstable_low", [0])[0]
    if n_lo:
        _say(args, f"note: {n_lo} RVEs start with 0 < fbm < {low[0][1]:.2g}, where this preset's steady state is "
                   "also unstable (the dome's slope is infinite at 0); such values are usually scan round-off")
    return 0


def _setup(args):
    """The case of a model command (its scenario unused) after Taichi's start: the common start of the commands
    that run the model on the configured section."""
    cfg = _resolve(args)
    init_runtime(args, cfg)
    from .case import case_of
    return case_of(cfg)


def calibrations() -> tuple[str, ...]:
    """What ``taichi-bone calibrate`` runs: the API's calibrations (PTH, κ of each stimulus kind, each fitted drug
    constant: denosumab's χ, zoledronate's E_max), then the λ study."""
    from . import api
    return (*api.CALIBRATIONS, "lambda")


def paper_calibrations() -> tuple[str, ...]:
    """What ``calibrate all`` runs: the paper's calibrations (a drug's, of the ``[drugs]`` section, is asked for by
    name)."""
    from . import api
    return tuple(w for w in calibrations() if api.CALIBRATIONS.get(w, ("",))[0] != "drugs")


def cmd_calibrate(args):
    from . import outdir
    with outdir.claim(Path(args.out), marker="calibrated.toml", overwrite=args.overwrite, what="calibration",
                      clear=[f"calibration_{w}.json" for w in calibrations()]):
        return _calibrate(args)


def _calibrate(args):
    import dataclasses

    from . import api, calibration
    case = _setup(args)
    cfg = case.config
    out = Path(args.out)
    params = case.params   # fitted values feed forward: the lambda study uses the fitted kappa
    which = list(paper_calibrations()) if args.what == "all" else [args.what]
    for w in which:
        if w in api.CALIBRATIONS:
            r = api.calibrate(w, case=case, params=params, target=args.target, window_days=args.window_days,
                              method=args.method)
            params = r.params
        else:
            r = calibration.lambda_study(case.replace(members=(params,)))
        d = r.to_dict() if hasattr(r, "to_dict") else r
        _write_json(out / f"calibration_{w}.json", d)
        if hasattr(r, "fitted"):
            _say(args, f"{w}: fitted {r.quantity} = {r.fitted:.6g} {r.unit} (achieved {100 * r.achieved:.4f} % for a "
                       f"target of {100 * r.target:.4f} %; preset {r.preset}; {r.evaluations} runs, {r.wall_s:.1f} s)")
        else:
            _say(args, "lambda study: " + ", ".join(f"λ={lam:g}: gain {100 * g:+.3f} %" for lam, g in
                                                    zip(d["lambda"], d["gain_after_reloading"])))
    calibrated = dataclasses.replace(cfg, params=params)
    calibrated.write(out / "calibrated.toml")
    _say(args, f"wrote {out / 'calibrated.toml'}: rerun with it, e.g. taichi-bone run osteoporosis --config "
               f"{out / 'calibrated.toml'}")
    return 0


def cmd_run_study_file(args, path: Path):
    """``taichi-bone study FILE.toml``: a study of many runs on Dask (docs/studies.md)."""
    from . import study
    spec = study.load_study(path, layers=_layers(args, CASE_FLAGS))
    out = Path(args.out) if args.out else Path("results") / "study" / spec.name
    n = len(spec.runs)
    _say(args, f"study {spec.name}: {n} runs ({spec.design.method}, {len(spec.design.factors)} parameters, "
               f"{len(spec.scans)} scans, {len(spec.scenarios)} scenarios); writing {out}/")
    s = study.run_study(spec, out, scheduler=args.scheduler, workers=args.workers,
                        threads_per_worker=args.threads_per_worker, chunk=args.chunk, resume=args.resume,
                        overwrite=args.overwrite, progress=not args.quiet, arch=args.arch or spec.base.run.arch,
                        precision=args.precision or spec.base.run.precision)
    rate = f", {s['runs_per_s']:.2f} runs/s" if s["runs_per_s"] else ""
    _say(args, f"{s['finished']}/{s['runs']} runs finished ({s['failed']} failed) in {s['wall_s']:.1f} s{rate}; "
               f"table {s['files']['table']}" + (f", indices {s['files']['sensitivity']}"
                                                 if s['files']['sensitivity'] else ""))
    return 0 if not s["failed"] else 1


def cmd_study(args):
    if args.which not in ("dt-mech", "stimulus"):
        from .study import study_file
        path = study_file(args.which)
        if path is None:
            from .errors import BadInput
            raise BadInput(f"no study file {args.which!r}; give dt-mech, stimulus, a study .toml file or a bundled "
                           "study name (see docs/studies.md)")
        return cmd_run_study_file(args, path)
    for flag in ("scheduler", "workers", "threads_per_worker", "chunk"):
        if getattr(args, flag) is not None:
            from .errors import BadInput
            raise BadInput(f"--{flag.replace('_', '-')} applies to study files, not to the {args.which} study")
    if args.resume:
        from .errors import BadInput
        raise BadInput(f"the {args.which} study runs whole and cannot be resumed; rerun it with --overwrite")
    from . import outdir
    out = Path(args.out or "results/study")
    marker = "study_dt_mech.json" if args.which == "dt-mech" else "study_stimulus.json"
    with outdir.claim(out, marker=marker, overwrite=args.overwrite, what=f"{args.which} study"):
        return _paper_study(args, out)


def _paper_study(args, out: Path):
    from . import studies
    case = _setup(args)
    from .job import progress_bar
    years = args.years or 40.0
    bar, update = progress_bar(years * DAYS_PER_YEAR, not args.quiet, f"study {args.which}")
    if args.which == "dt-mech":
        r = studies.dt_mech_study(case, years=years, progress=update)
        if bar is not None:
            bar.close()
        _write_json(out / "study_dt_mech.json", r)
        for d, loss, dev in zip(r["dt_mech_day"], r["final_loss"], r["deviation_from_shortest_relative"]):
            _say(args, f"dt_mech {d:7.1f} d: {r['years']:g}-year loss {100 * loss:.3f} % "
                       f"(deviation from 250 d: {100 * dev:.2f} % of the loss)")
    else:
        rec, sim = studies.stimulus_comparison(case, years=years, progress=update)
        if bar is not None:
            bar.close()
        rel = rec.relative_area_change()
        r = {"labels": rec.labels, "times_day": rec.times_day.tolist(), "relative_area_change": rel.tolist(),
             "preset": case.params.preset, "sites": {}}
        for k, lab in enumerate(rec.labels):
            r["sites"][lab] = studies.site_analysis(case.section, sim.fbm0, rec.snapshots[-1].fields["fbm"][k])
            _say(args, f"{lab:>7}: loss after {rec.times_day[-1] / DAYS_PER_YEAR:.0f} y {-100 * rel[k, -1]:.2f} %")
        _write_json(out / "study_stimulus.json", r)
    return 0


def cmd_tables(args):
    from . import cells, figures, plots
    from .params import preset
    p = preset(args.preset)
    if args.points < 101:
        from .errors import BadInput
        raise BadInput(f"--points must be at least 101 (got {args.points}) for a uniform fbm grid from 0 to 1")
    table = figures.fbm_table(p, args.points)
    f = table["fbm"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cols = ["fbm", "C1111_GPa", "C1122_GPa", "C1133_GPa", "W_micro_GPa", "chi_per_day", "OCu_pM", "OBu_pM",
            "OCp_pM", "OCa_pM", "OBp_pM", "OBa_pM", "TGFb_pM", "RANKL_pM", "OPG_pM"]
    with open(out / "tables.csv", "w") as fh:
        fh.write(",".join(cols) + "\n")
        for i in range(f.size):
            fh.write(",".join(f"{table[c][i]:.10g}" for c in cols) + "\n")
    png = plots.fig4(table, out / "tables.png", caption=f"steady state and micromechanics, preset {p.preset}")
    fac = cells.recalibration_factors(p.cells, p.bone, p.hormones.PTH_normal_pM)
    _say(args, f"wrote {out / 'tables.csv'} ({f.size} rows) and {png}")
    _say(args, f"Appendix B factors (computed from the old model's steady state at fbm = {p.bone.fbm_calibration:g}): "
               f"beta = {fac.beta:.6g}, gamma = {fac.gamma:.6g}, delta = {fac.delta:.6g}")
    return 0


def cmd_mechanics(args):
    import dataclasses

    import numpy as np

    from . import beam
    from .params import preset
    p = preset(args.preset)
    init_runtime(args)
    from . import scan
    section = scan.load_section(args.input, spacing_mm=args.spacing_mm)
    loads = p.loads
    if args.bending_angle_deg is not None:
        loads = dataclasses.replace(loads, bending_angle_deg=args.bending_angle_deg)
    fbm, y, z = section.nodes()
    sol = beam.solve_beam(fbm, y, z, section.area_element_mm2, p.micro, loads, load_factor=args.load_factor)
    out = Path(args.out)
    _write_json(out / "mechanics.json", {**sol.to_json_dict(), "preset": p.preset, "n_rve": int(fbm.size),
                                         "spacing_mm": section.spacing_mm, "load_factor": args.load_factor})
    from . import fielddump
    paths = fielddump.mechanics_maps(section, sol, out)
    _say(args, f"EA = {sol.EA_N:.4g} N, NC at (y, z) = ({sol.y_nc_mm:.3f}, {sol.z_nc_mm:.3f}) mm, "
               f"eps1 = {sol.eps1:.4g}, kappa2 = {sol.kappa2_per_m:.4g} /m, kappa3 = {sol.kappa3_per_m:.4g} /m")
    _say(args, f"wrote {out / 'mechanics.json'} and {len(paths)} maps; max Psi_micro {np.max(sol.psi_micro_GPa):.3g} GPa")
    return 0


def _floats(text, n, flag):
    from .errors import BadInput
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise BadInput(f"{flag} expects {n} comma-separated numbers, got {text!r}")
    return vals


def cmd_prepare(args):
    from . import scan
    from .scan.density import References
    orientation = {}
    if args.rotate_deg is not None:
        orientation["rotation_deg"] = args.rotate_deg
    if args.mirror:
        orientation["mirror"] = True
        orientation.setdefault("rotation_deg", 0.0)
    refs = References(marrow=args.hu_marrow, bone=args.hu_bone,
                      calibration=None if args.hu_calibration is None else
                      tuple(_floats(args.hu_calibration, 2, "--hu-calibration")),
                      bone_mgha=args.bone_mgha, marrow_mgha=args.marrow_mgha)
    point = None if args.point is None else tuple(_floats(args.point, 2, "--point"))
    options = scan.PrepareOptions(spacing_mm=args.spacing_mm, pixel_um=args.pixel_um, threshold=args.threshold,
                                  fbm_method=args.fbm_method, slice_index=args.slice, side=args.side, point=point,
                                  references=refs, image_side=args.image_side, orientation=orientation or None)
    section, _stages = scan.prepare(args.scan, out_dir=args.out, options=options)
    m = section.meta
    _say(args, f"wrote {args.out}/fbm.npy: {int(section.mask.sum())} RVEs at {section.spacing_mm} mm "
               f"({m['fbm_method']}: {m.get('fbm_method_reason', '')})")
    if m["fbm_method"] == "density":
        r = m["references"]
        sel = m["selection"]
        _say(args, f"femur: {sel['how']}; {sel.get('why', '')} (patient side {sel.get('patient_side') or 'unknown'}, "
                   f"image side {sel.get('image_side') or 'unknown'})")
        _say(args, f"references ({m['units']}): marrow {r['marrow']:.1f} ({r['marrow_source']}); bone {r['bone']:.1f} "
                   f"({r['bone_source']}); soft tissue {r['soft_tissue']:.1f}")
    if args.report:
        if _stages.raw is None:
            _say(args, "--report: the report shows the density path's references; this scan was binarised")
        else:
            from .scan.report import write_report
            _say(args, f"wrote {write_report(_stages, Path(args.out) / 'report.png')}")
    return 0


def cmd_generate_scan(args):
    from . import scan
    from .scan import ct
    fmt = args.format
    if fmt == "png":
        hum = 14.0 if args.pixel_um is None else args.pixel_um
        result = scan.generate_scan(args.preset, args.seed, hum, args.out)
        _say(args, f"wrote {args.out} ({result.n}x{result.n} px at {hum:g} um, "
                   f"preset {args.preset}, seed {args.seed}) and its JSON sidecar")
    elif fmt == "tiff-stack":
        hum = 20.0 if args.pixel_um is None else args.pixel_um
        out = ct.write_tiff_stack(args.preset, args.out, pixel_um=hum, slices=args.slices or 3, seed=args.seed)
        _say(args, f"wrote {out}: {args.slices or 3} pages of 16-bit uCT-like slices at {hum:g} um (ImageJ metadata)")
    else:
        hum = 500.0 if args.pixel_um is None else args.pixel_um
        params = ct.CTParams(pixel_mm=hum * 1e-3, psf_fwhm_mm=args.psf_mm, noise_hu=args.noise_hu,
                             seed=args.seed, slices=args.slices or 1, side=args.side, other_scale=args.other_scale,
                             tilt_deg=args.tilt_deg)
        out = ct.write_dicom(ct.generate_ct(args.preset, params), args.out, multiframe=args.multiframe)
        _say(args, f"wrote {out}: synthetic CT of both thighs, {params.slices} slice(s) at {hum:g} um, "
                   f"blur {params.fwhm_mm:g} mm FWHM, noise {params.noise_hu:g} HU; the {params.side} femur is the "
                   f"bundled {args.preset} section")
    return 0


def cmd_figures(args):
    from . import figures
    index = figures.make_all(Path(args.out), _setup(args), years=args.years or 40.0, quick=args.quick,
                             progress=not args.quiet)
    _say(args, f"wrote {index}")
    return 0


def cmd_view(args):
    from . import viewer
    _say(args, viewer.view(args.result, args.out))
    return 0


def cmd_upgrade(args):
    from .results import upgrade
    kept = upgrade(args.result)
    _say(args, f"{args.result} is now in the current results layout; the original is kept as {kept.name}")
    return 0


def cmd_export(args):
    from .results import export_member
    _say(args, f"wrote member {args.member} of {args.result} to {export_member(args.result, args.member, args.out)}")
    return 0


def cmd_verify(args):
    init_runtime(args)
    from . import verify
    rows = verify.error_table()
    print(verify.format_table(rows))
    return 0


def cmd_config(args):
    from . import config
    if args.show:
        print(config.format_config_table(markdown=args.markdown))
        print(config.format_scenario_keys())
    else:
        print(_resolve(args).to_toml())
    return 0


# ---------------------------------------------------------------------------------------------- parser
def runtime_options() -> argparse.ArgumentParser:
    """The runtime flags every command takes (a parent parser), here and in ``taichi-bone-bench``."""
    common = argparse.ArgumentParser(add_help=False)
    g = common.add_argument_group("runtime")
    g.add_argument("--arch", choices=["cpu", "cuda", "auto"], default=None, help="Taichi backend (default cpu)")
    g.add_argument("--precision", choices=["f64", "f32"], default=None, help="kernel float precision (default f64)")
    g.add_argument("--threads", type=int, default=None, help="CPU threads (default: $TAICHI_BONE_THREADS, else all cores)")
    g.add_argument("--quiet", action="store_true", help="no progress bar, no messages")
    g.add_argument("--debug", action="store_true", help="show tracebacks")
    g.add_argument("--debug-kernels", action="store_true", help="bounds-checked kernels (slow)")
    return common


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of every subcommand (their help texts are the user documentation)."""
    from . import stimulus
    ap = argparse.ArgumentParser(prog="taichi-bone", description=(
        "Femur mid-shaft bone remodelling (Lerebours et al. 2016) on Taichi kernels: scans to fbm grids, "
        "micromechanics and beam theory, cell population dynamics, calibrations and the paper's studies."),
        epilog=EPILOG)
    ap.add_argument("--version", action="version", version=f"taichi-bone {__version__}")
    common = runtime_options()
    cfgp = argparse.ArgumentParser(add_help=False)
    c = cfgp.add_argument_group("configuration")
    c.add_argument("--config", help="TOML case file (layered over the package defaults)")
    c.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override one configuration value (repeatable), e.g. --set stimulus.kappa_micro_pM_per_day=20")
    c.add_argument("--preset", choices=["paper", "consistent"], default=None, help="parameter preset (default paper)")
    c.add_argument("--stimulus", choices=stimulus.NAMES, default=None, help="mechanical stimulus")
    c.add_argument("--scan", default=None, help="scan image or fbm grid (.npy/.csv/.nc), or 'young'/'elderly' "
                                                "(bundled synthetic scans; default young)")
    c.add_argument("--spacing-mm", type=float, default=None, help="model grid spacing (mm, default 0.8)")
    c.add_argument("--fbm-cap", type=float, default=None, help="cap the initial fbm (sensitivity run, e.g. 0.98)")

    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, func, help_, parents=(common,), **kw):
        p = sub.add_parser(name, help=help_, description=help_, parents=list(parents), epilog=EPILOG, **kw)
        p.set_defaults(func=func)
        return p

    p = add("run", cmd_run, "Run a scenario (baseline, osteoporosis, disuse, or a scenario TOML file) and write "
                            "result.nc, series.csv, field images and summary.json.", (common, cfgp))
    p.add_argument("scenario", nargs="?", default=None, help="baseline | osteoporosis | disuse | denosumab | denosumab-stop | zoledronate | FILE.toml")
    p.add_argument("--out", default=None, help="output directory (default results/SCENARIO)")
    p.add_argument("--years", type=float, default=None, help="duration for baseline/osteoporosis (default 40)")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted run in --out from its last interval (same inputs only)")
    p.add_argument("--overwrite", action="store_true", help="replace the result already in --out")
    p.add_argument("--no-dumps", action="store_true", help="do not write field PNGs and the GIF")

    p = add("calibrate", cmd_calibrate, "Calibrate P_PTH^OP (1 %%/yr loss), kappa (1.8 %% in 6 months of disuse), "
                                        "a drug's constant (denosumab's accessibility, zoledronate's E_max: +3 %% "
                                        "bone area after 3 years of treatment) "
                                        "or run the lambda study; writes calibration_*.json.", (common, cfgp))
    p.add_argument("what", choices=[*calibrations(), "all"])
    p.add_argument("--out", default="results/calibration")
    p.add_argument("--overwrite", action="store_true", help="replace the calibration already in --out")
    p.add_argument("--target", type=float, default=None,
                   help="target loss (a drug: gain) as a fraction (0.01 = 1 %%)")
    p.add_argument("--window-days", type=float, default=None, help="calibration window (days)")
    p.add_argument("--method", choices=["auto", "batched", "sequential"], default="auto",
                   help="root finder: auto (Brent on the CPU, batched ensembles on CUDA), batched or sequential")

    p = add("study", cmd_study, "Studies: a study file (FILE.toml or a bundled name: grids, SALib sensitivity "
                                "analyses, cohorts on Dask; docs/studies.md), or the paper's dt-mech (Appendix B) "
                                "and stimulus (none/micro/tissue over 40 years of osteoporosis) studies.",
            (common, cfgp))
    p.add_argument("which", help="FILE.toml | a bundled study (cohort, freedom, zoledronate-dose, osteoporosis-gsa, "
                                 "life-course-gsa) | dt-mech | stimulus")
    p.add_argument("--out", default=None, help="result folder (default results/study[/NAME])")
    p.add_argument("--years", type=float, default=None)
    g = p.add_argument_group("study files")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://host:8786) instead of a LocalCluster on this machine")
    g.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: cores / threads per worker; 0: in this process)")
    g.add_argument("--threads-per-worker", type=int, default=None, help="Taichi CPU threads per worker (default 1)")
    g.add_argument("--chunk", type=int, default=None, help="ensemble members per task (default: the file's, 32)")
    g.add_argument("--resume", action="store_true", help="continue the study in --out (finished chunks kept)")
    g.add_argument("--overwrite", action="store_true", help="replace the study in --out")

    p = add("tables", cmd_tables, "Tabulate micromechanics and the cells' steady state over fbm (tables.csv + plot).")
    p.add_argument("--out", required=True)
    p.add_argument("--points", type=int, default=101, help="fbm grid points from 0 to 1 (>= 101)")
    p.add_argument("--preset", choices=["paper", "consistent"], default="paper")

    p = add("mechanics", cmd_mechanics, "Beam mechanics of one section: mechanics.json and maps of eps_xx, "
                                        "Psi_tissue, Psi_micro with the neutral axis.")
    p.add_argument("input", help="fbm grid (.npy, NaN outside; .csv; .nc) or a scan image")
    p.add_argument("--out", required=True)
    p.add_argument("--spacing-mm", type=float, default=0.8, help="grid spacing of an .npy/.csv grid (mm)")
    p.add_argument("--preset", choices=["paper", "consistent"], default="paper")
    p.add_argument("--load-factor", type=float, default=1.0)
    p.add_argument("--bending-angle-deg", type=float, default=None,
                   help="direction of the bending moment from +y (AP) towards +z (lateral)")

    p = add("prepare", cmd_prepare, "Scan -> fbm grid: read (PNG/TIFF/DICOM), binarise or read density, mask, "
                                    "2 mm disk average, sample on the model grid; writes fbm.npy, section.json and "
                                    "stage images.")
    p.add_argument("scan", help="image file, multi-page TIFF, DICOM file or DICOM series folder")
    p.add_argument("--out", required=True)
    p.add_argument("--spacing-mm", type=float, default=0.8)
    p.add_argument("--pixel-um", type=float, default=None, help="pixel size (overrides the file's)")
    p.add_argument("--slice", type=int, default=None, help="slice of a stack, multi-frame file or series (0-based)")
    p.add_argument("--fbm-method", default="auto",
                   help="auto: density for CT in HU or pixels above 40 um, else binarise (field); or a strategy of "
                        "taichi_bone/scan/pipeline.py: field, nodes, density")
    p.add_argument("--threshold", default="otsu", help="otsu | binary | a grey level (binary path)")
    p.add_argument("--side", choices=["left", "right"], default=None,
                   help="the patient's femur to take (needs the DICOM patient orientation)")
    p.add_argument("--image-side", choices=["left", "right"], default=None,
                   help="the femur on the image's left or right (images without a patient orientation)")
    p.add_argument("--point", default=None, metavar="ROW,COL", help="a pixel inside the femur to take")
    p.add_argument("--hu-marrow", type=float, default=None, help="marrow reference (image units, e.g. HU)")
    p.add_argument("--hu-bone", type=float, default=None, help="fully mineralised bone reference (image units)")
    p.add_argument("--hu-calibration", default=None, metavar="SLOPE,INTERCEPT",
                   help="phantom calibration: mg HA/cm3 = SLOPE * value + INTERCEPT")
    p.add_argument("--bone-mgha", type=float, default=1200.0,
                   help="fully mineralised bone matrix density with --hu-calibration (mg HA/cm3, default 1200)")
    p.add_argument("--marrow-mgha", type=float, default=None, help="marrow density with --hu-calibration")
    p.add_argument("--rotate-deg", type=float, default=None, help="rotation that brings anterior to the image top")
    p.add_argument("--mirror", action="store_true", help="mirror medial/lateral (other side)")
    p.add_argument("--report", action="store_true",
                   help="also write report.png: the outline over the image, the references, the density-to-fbm map")

    p = add("generate-scan", cmd_generate_scan, "Generate a seeded synthetic scan: microradiograph PNG, uCT TIFF "
                                                "stack or clinical-CT DICOM of both thighs (docs/scans.md).")
    p.add_argument("--format", choices=["png", "tiff-stack", "dicom"], default="png")
    p.add_argument("--preset", choices=["young", "elderly"], default="young")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--pixel-um", type=float, default=None, help="pixel size (default 14 png, 20 tiff-stack, 500 dicom)")
    p.add_argument("--slices", type=int, default=None, help="slices (default 3 tiff-stack, 1 dicom)")
    p.add_argument("--psf-mm", type=float, default=None, help="dicom: blur FWHM (default the pixel size)")
    p.add_argument("--noise-hu", type=float, default=20.0, help="dicom: noise SD (HU)")
    p.add_argument("--side", choices=["left", "right"], default="right", help="dicom: the leg of the preset's femur")
    p.add_argument("--other-scale", type=float, default=0.9, help="dicom: size of the other femur (1: equal)")
    p.add_argument("--tilt-deg", type=float, default=0.0, help="dicom: obliquity of the cut (degrees)")
    p.add_argument("--multiframe", action="store_true", help="dicom: all slices as frames of one file")
    p.add_argument("--out", required=True, help="output file (a folder for a multi-slice DICOM series)")

    p = add("figures", cmd_figures, "Reproduce the paper's Figures 4, 6-10 (runs what it needs) with figures.md.",
            (common, cfgp))
    p.add_argument("--out", default="results/figures")
    p.add_argument("--years", type=float, default=None)
    p.add_argument("--quick", action="store_true", help="short runs on a coarse grid (smoke test)")

    p = add("view", cmd_view, "Interactive viewer of a result (time slider, field selector, profiles); "
                              "writes pictures when there is no display.")
    p.add_argument("result")
    p.add_argument("--out", default=None, help="where to write pictures without a display")

    p = add("upgrade", cmd_upgrade, "Rewrite a result file written by an earlier taichi-bone in the current "
                                    "results layout (the original is kept beside it).")
    p.add_argument("result")

    p = add("export", cmd_export, "Write one ensemble member of a result file as a single-member result file.")
    p.add_argument("result")
    p.add_argument("--member", required=True, help="the member's label or index")
    p.add_argument("--out", required=True, help="the new .nc file")

    add("verify", cmd_verify, "Kernel integrators against the SciPy Radau reference: error table.")

    p = add("config", cmd_config, "Show every configuration key with units and defaults, or the resolved "
                                  "configuration of a case.", (common, cfgp))
    p.add_argument("--show", action="store_true", help="all keys with units, defaults and sources")
    p.add_argument("--markdown", action="store_true")
    return ap


def main(argv=None) -> int:
    """Entry point of the ``taichi-bone`` console script; returns the exit code (0, 1 or 2)."""
    return run_entry(build_parser(), lambda args: args.func(args), argv)


def run_entry(parser: argparse.ArgumentParser, func, argv=None) -> int:
    """Parse ``argv`` and run ``func(args)`` with the exit codes of the module docstring (an entry point's body)."""
    from . import runtime
    from .errors import BadInput, UnstableStep
    runtime.set_environment()       # before anything imports taichi or opens a results file
    args = parser.parse_args(argv)
    try:
        return int(func(args) or 0)
    except (BadInput, UnstableStep) as exc:
        if args.debug:
            traceback.print_exc()
        print(f"taichi-bone: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("taichi-bone: interrupted; finished intervals are saved (use --resume)", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001
        if args.debug:
            traceback.print_exc()
        else:
            print(f"taichi-bone: failed: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
                  file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

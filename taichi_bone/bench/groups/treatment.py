"""``treatment``: the built-in 20-year ``denosumab`` scenario (10 years of osteoporosis, then 60 mg every 6 months
for 10 years) against 20 years of osteoporosis without drug, on the bundled young scan at 0.8 mm (paper preset,
default numerics): the whole ``taichi-bone run`` command each, in a fresh process as users start it, with and
without pictures; and the simulation alone, warm in this process, setup and PK solve included, with the accepted
RVE steps that explain its cost."""
from __future__ import annotations

import time

from ... import params as P
from ... import scenarios
from ...case import Case
from ...scan import bundled_section
from ...simulation import Simulation
from ..common import Context
from ..registry import benchmark_group

#: the cost a treated run should stay within, as a multiple of the same run without drug
TARGET_RATIO = 1.5
#: cheaper integrator settings ``(scheme, dt_day, rtol)`` run on the same pair: their cost and their error against the
#: default (docs/benchmarks.md, "Treated runs")
CHEAPER = (("ros4", 0.25, 1e-4), ("mprk22", 2.0, 1e-6))


#: the commands compared, treated and untreated (``--no-dumps`` added for the runs without pictures)
COMMANDS = {"untreated": ["run", "osteoporosis", "--years", "20"], "treated": ["run", "denosumab"]}


def targets(s: dict, quick: bool) -> list:
    """The treated ``taichi-bone run`` at most 1.5 times the untreated one, the whole command with its pictures (what
    users run); the simulation alone beside it."""
    steps = (f"accepted RVE steps {s['rve_steps']['treated']} vs {s['rve_steps']['untreated']} "
             f"({s['step_ratio']:.1f}x); {s['knots']} PK knots")
    if quick:
        return [{"target": f"treated simulation <= {TARGET_RATIO:g}x the untreated one", "value": s["ratio"],
                 "unit": "x", "met": bool(s["ratio"] <= TARGET_RATIO), "applies": False, "detail": steps}]
    cmd = s["command"]
    return [{"target": f"treated 20-year taichi-bone run <= {TARGET_RATIO:g}x the untreated one (whole command with "
                       "pictures, 0.8 mm)",
             "value": cmd["pictures"]["ratio"], "unit": "x", "met": bool(cmd["pictures"]["ratio"] <= TARGET_RATIO),
             "applies": True,
             "detail": f"{cmd['pictures']['treated_s']:.2f} s vs {cmd['pictures']['untreated_s']:.2f} s; --no-dumps "
                       f"{cmd['no_pictures']['ratio']:.2f}x ({cmd['no_pictures']['treated_s']:.2f} s vs "
                       f"{cmd['no_pictures']['untreated_s']:.2f} s); the simulation alone {s['ratio']:.1f}x "
                       f"(warm, in process), {steps}"}]


def _commands(ctx: Context, repeats: int) -> tuple[list, dict]:
    """The two ``taichi-bone run`` commands, with and without pictures, fresh processes interleaved ``repeats``
    times; the median wall of each."""
    import shutil
    import tempfile
    from pathlib import Path

    from ..probe import run_probed
    tmp = Path(tempfile.mkdtemp(prefix="taichi_bone_treatment_"))
    walls: dict = {}
    try:
        for _ in range(repeats):
            for extra in ([], ["--no-dumps"]):
                for name, args in COMMANDS.items():
                    d = tmp / name
                    p = run_probed([*args, *extra, "--quiet", "--out", str(d)], ctx.env)
                    shutil.rmtree(d, ignore_errors=True)
                    walls.setdefault(("no_pictures" if extra else "pictures", name), []).append(p["process_wall_s"])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows, out = [], {}
    for kind in ("pictures", "no_pictures"):
        med = {name: float(sorted(walls[kind, name])[(repeats - 1) // 2]) for name in COMMANDS}
        out[kind] = {"treated_s": med["treated"], "untreated_s": med["untreated"],
                     "ratio": med["treated"] / med["untreated"],
                     "walls_s": {name: walls[kind, name] for name in COMMANDS}}
        flag = "" if kind == "pictures" else " --no-dumps"
        for name, args in COMMANDS.items():
            rows.append(ctx.row(f"taichi-bone {' '.join(args)}{flag} (fresh process)", run_s=med[name], metric="wall",
                                value=med[name], unit="s", command="taichi-bone " + " ".join(args) + flag,
                                note=f"median of {repeats} interleaved runs (walls "
                                     f"{', '.join(f'{w:.2f}' for w in walls[kind, name])} s)"))
        rows.append(ctx.row(f"taichi-bone run treated / untreated{flag}, whole command", run_s=med["treated"],
                            metric="cost ratio",
                            value=out[kind]["ratio"], unit="x", note="fresh processes, medians"))
    return rows, out


def _timed(section, scenario, params=None) -> dict:
    t0 = time.perf_counter()      # the setup (the drugs' PK solve among it) and the run
    sim = Simulation(Case(section, [params or P.preset("paper")], scenario))
    rec = sim.run()
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "rve_steps": rec.rve_steps, "n_substeps": rec.n_substeps, "n_rve": rec.n_rve,
            "knots": int(sim.knot_times().size),
            "area_mm2": float(rec.bone_area_mm2[0, -1]), "area0_mm2": float(rec.bone_area_mm2[0, 0])}


@benchmark_group("treatment", targets=targets)
def treatment(ctx: Context) -> tuple[list, dict]:
    """Untreated and treated, warm (one short run compiles first), each the best of ``repeats`` interleaved runs."""
    spacing = 3.2 if ctx.quick else 0.8
    years_before, years_on = (0.5, 1) if ctx.quick else (10.0, 10)
    treated = scenarios.denosumab(years_on=years_on, years_before=years_before)
    untreated = scenarios.osteoporosis(treated.duration_days / 365.0)
    section = bundled_section("young", spacing_mm=spacing)
    _timed(section, scenarios.denosumab(years_on=1, years_before=0.05))     # compile every kernel
    repeats = 1 if ctx.quick else 2
    runs = {"untreated": [], "treated": []}
    for _ in range(repeats):
        for name, scen in (("untreated", untreated), ("treated", treated)):
            runs[name].append(_timed(section, scen))
    best = {name: min(r, key=lambda x: x["wall_s"]) for name, r in runs.items()}
    rows = []
    for name, scen in (("untreated", untreated), ("treated", treated)):
        b = best[name]
        rows.append(ctx.row(f"{scen.description}, {spacing:g} mm ({name})", n_rve=b["n_rve"], spacing_mm=spacing,
                            n_substeps=b["n_substeps"], compile_s=0.0, run_s=b["wall_s"], metric="wall",
                            value=b["wall_s"], unit="s",
                            note=f"warm, setup + run, best of {repeats}; {b['rve_steps']} accepted RVE steps, "
                                 f"{b['knots']} PK knots", rve_steps=b["rve_steps"], area_mm2=b["area_mm2"]))
    ratio = best["treated"]["wall_s"] / best["untreated"]["wall_s"]
    rows.append(ctx.row(f"treated / untreated, {spacing:g} mm", n_rve=best["treated"]["n_rve"], spacing_mm=spacing,
                        compile_s=0.0, run_s=best["treated"]["wall_s"], metric="cost ratio", value=ratio, unit="x",
                        note=f"accepted RVE steps {best['treated']['rve_steps'] / best['untreated']['rve_steps']:.1f}x"))
    # cheaper integrators on the same pair: cost against the default untreated run, error against the default
    ref, base = best["treated"], best["untreated"]
    ref_gain = ref["area_mm2"] - base["area_mm2"]
    cheaper = {}
    for scheme, dt, rtol in CHEAPER:
        p = P.preset("paper").with_values(numerics={"scheme": scheme, "dt_day": dt, "rtol": rtol})
        _timed(section, scenarios.osteoporosis(0.1), p)             # compile a fixed scheme's kernel
        u, t = _timed(section, untreated, p), _timed(section, treated, p)
        name = f"{scheme} rtol {rtol:g}" if scheme == "ros4" else f"{scheme} dt {dt:g} d"
        c = cheaper[name] = {"ratio": t["wall_s"] / base["wall_s"], "rve_steps": t["rve_steps"],
                             "area_error": (t["area_mm2"] - ref["area_mm2"]) / ref["area0_mm2"],
                             "gain_error": (t["area_mm2"] - u["area_mm2"] - ref_gain) / ref_gain}
        rows.append(ctx.row(f"treated with {name} / untreated default, {spacing:g} mm", n_rve=t["n_rve"],
                            spacing_mm=spacing, dt_day=dt, n_substeps=t["n_substeps"], compile_s=0.0,
                            run_s=t["wall_s"], metric="cost ratio", value=c["ratio"], unit="x",
                            note=f"{t['rve_steps']} accepted RVE steps; end-of-treatment bone area "
                                 f"{c['area_error']:+.1e} of the initial area, gain over untreated "
                                 f"{c['gain_error']:+.1e} of the default's", **c))
    summary = {"ratio": ratio, "cheaper": cheaper, "step_ratio": best["treated"]["rve_steps"] / best["untreated"]["rve_steps"],
               "rve_steps": {k: v["rve_steps"] for k, v in best.items()},
               "knots": best["treated"]["knots"],
               "wall_s": {k: [x["wall_s"] for x in r] for k, r in runs.items()}}
    if not ctx.quick:      # the built-in 20-year scenario only
        command_rows, summary["command"] = _commands(ctx, repeats=3)
        rows += command_rows
    return rows, summary

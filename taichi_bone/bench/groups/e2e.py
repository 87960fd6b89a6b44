"""``e2e``: what users run, end to end, each in a fresh process as they start it, with its breakdown from inside
the process (:mod:`taichi_bone.bench.probe`): the README main job ``taichi-bone run osteoporosis --out DIR`` with
and without pictures (first and second run), and the 40-year run at 0.1 mm with its results file, against the
same run's kernels alone (warm, in this process); the two target cases are repeated, interleaved."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from ...units import DAYS_PER_YEAR
from ..common import Context, osteoporosis_run
from ..probe import run_probed
from ..registry import benchmark_group

#: the breakdown of a command, in the order of the report (``other``: the command's own Python outside these)
PHASES = ("import", "runtime", "frontend", "section", "run", "results", "pictures", "other", "interpreter")


def breakdown(p: dict) -> dict:
    """The phases of a probed process, with ``other`` (in the process, outside the timed phases) and
    ``interpreter`` (its start and exit: the outside wall less the inside)."""
    ph = {k: p["phases"].get(k, 0.0) for k in PHASES[:-2]}
    ph["other"] = max(p["in_process_s"] - sum(ph.values()), 0.0)
    ph["interpreter"] = max(p["process_wall_s"] - p["in_process_s"], 0.0)
    return ph


def _describe(ph: dict) -> str:
    return ", ".join(f"{k} {v:.2f}" for k, v in ph.items()) + " s"


#: the two target cases are measured this many times, interleaved (the medians count: a single run of either
#: varies by 10 % or more on a shared host)
REPEATS = 3


def _median_case(cases: list[dict], key: str = "wall_s") -> dict:
    """The case with the median ``key`` (the lower middle one of an even number), with every repeat's wall."""
    ordered = sorted(cases, key=lambda c: c[key])
    out = dict(ordered[(len(ordered) - 1) // 2])
    out["walls_s"] = [c["wall_s"] for c in cases]
    return out


def targets(s: dict, quick: bool) -> list:
    """The main job with pictures under 5 s (second run); the fine run under 1.5 times its kernels (medians of
    the interleaved repeats)."""
    mj, fine = s["main_job"], s["fine"]

    def spread(v: list) -> str:
        return f" (median of {len(v)}: {min(v):.2f}-{max(v):.2f})" if len(v) > 1 else ""

    return [{"target": "README main job with pictures, second run, < 5 s wall", "value": mj["wall_s"], "unit": "s",
             "met": bool(mj["wall_s"] < 5.0), "applies": not quick,
             "detail": _describe(mj["phases"]) + spread(mj["walls_s"])},
            {"target": f"40-year {fine['spacing_mm']:g} mm run with its results file < 1.5x its kernels alone",
             "value": fine["ratio"], "unit": "x", "met": bool(fine["ratio"] < 1.5), "applies": not quick,
             "detail": f"{fine['wall_s']:.2f} s vs {fine['kernel_only_s']:.2f} s; " + _describe(fine["phases"])
             + spread(fine["ratios"])}]


@benchmark_group("e2e", targets=targets)
def e2e(ctx: Context) -> tuple[list, dict]:
    """The README main job (pictures on and off, first and second run) and the fine-grid run with its results
    file, each a fresh ``taichi-bone`` process; the breakdown of each from inside it. The main job's second run
    and the fine run against its kernels alone are repeated (:data:`REPEATS`, interleaved; medians)."""
    quick = ctx.quick
    repeats = 1 if quick else REPEATS
    years = ["--years", "1"] if quick else []
    spacing, fine_years = (0.4, 1.0) if quick else (0.1, 40.0)
    tmp = Path(tempfile.mkdtemp(prefix="taichi_bone_e2e_"))
    rows, out = [], {}

    def case(label: str, args: list[str]) -> dict:
        d = tmp / label.replace(" ", "_")
        p = run_probed(["run", "osteoporosis", "--quiet", "--out", str(d), *args], ctx.env)
        shutil.rmtree(d, ignore_errors=True)
        return {"wall_s": p["process_wall_s"], "phases": breakdown(p), "frontend_per_kernel": p["frontend_per_kernel"]}

    def add_row(label: str, args: list[str], what: str, c: dict, median: str = "wall", **extra) -> None:
        ph = c["phases"]
        walls = c.get("walls_s", [c["wall_s"]])
        note = _describe(ph) + (f"; the median {median} of {len(walls)} runs (walls "
                                f"{', '.join(f'{w:.2f}' for w in walls)} s)" if len(walls) > 1 else "")
        rows.append(ctx.row(f"{what}: {label}", compile_s=ph["frontend"], run_s=ph["run"], metric="wall",
                            value=c["wall_s"], unit="s", note=note, phases=ph,
                            frontend_per_kernel=c["frontend_per_kernel"], walls_s=walls,
                            command="taichi-bone run osteoporosis " + " ".join(a for a in args), **extra))

    try:
        main = "README main job (fresh process)"
        if not quick:       # quick: one run of each
            add_row("pictures, first run", years, main, case("pictures, first run", years))
        fine_args = ["--spacing-mm", str(spacing), "--years", f"{fine_years:g}", "--stimulus", "micro", "--no-dumps"]
        osteoporosis_run(spacing, 10.0 / DAYS_PER_YEAR)                  # this process's kernels: compiled, then timed warm
        seconds, fines = [], []
        for _ in range(repeats):     # interleaved, so that a slow spell of the host falls on all three cases
            seconds.append(case("pictures, second run", years))
            alone = osteoporosis_run(spacing, fine_years)
            fine = case(f"{fine_years:g} y at {spacing:g} mm with its results file", fine_args)
            fine.update(kernel_only_s=alone["wall_s"], ratio=fine["wall_s"] / alone["wall_s"], alone=alone)
            fines.append(fine)
        out["main_job"] = _median_case(seconds)
        add_row("pictures, second run", years, main, out["main_job"])
        if not quick:       # quick: the fine-grid case below is the run without pictures
            out["no_pictures"] = case("--no-dumps, second run", [*years, "--no-dumps"])
            add_row("--no-dumps, second run", [*years, "--no-dumps"], main, out["no_pictures"])
        fine = _median_case(fines, key="ratio")
        fine["ratios"] = [f["ratio"] for f in fines]
        alone = fine.pop("alone")
        fine["spacing_mm"] = spacing
        add_row(f"{fine_years:g} y at {spacing:g} mm with its results file", fine_args, "fine grid (fresh process)",
                fine, median="ratio to the kernels", spacing_mm=spacing, kernel_only_s=alone["wall_s"],
                n_rve=alone["n_rve"])
        rows.append(ctx.row(f"fine grid: {fine_years:g} y at {spacing:g} mm, kernels alone (warm, this process)",
                            n_rve=alone["n_rve"], spacing_mm=spacing, dt_day=alone["dt_day"],
                            n_substeps=alone["n_substeps"], run_s=alone["wall_s"], metric="wall",
                            value=alone["wall_s"], unit="s",
                            note=f"the fresh process with its results file takes {fine['ratio']:.2f}x this"
                            + (f" (the median ratio of {repeats} interleaved pairs: "
                               + ", ".join(f"{r:.2f}" for r in fine["ratios"]) + ")" if repeats > 1 else "")))
        out["fine"] = fine
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows, out

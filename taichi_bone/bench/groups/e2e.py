"""``e2e``: what users run, end to end, each in a fresh process as they start it, with its breakdown from inside
the process (:mod:`taichi_bone.bench.probe`): the README main job ``taichi-bone run osteoporosis --out DIR`` with
and without pictures (first and second run), and the 40-year run at 0.1 mm with its results file, against the
same run's kernels alone (warm, in this process)."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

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


def targets(s: dict, quick: bool) -> list:
    """The main job with pictures under 5 s (second run); the fine run under 1.5 times its kernels."""
    mj, fine = s["main_job"], s["fine"]
    return [{"target": "README main job with pictures, second run, < 5 s wall", "value": mj["wall_s"], "unit": "s",
             "met": bool(mj["wall_s"] < 5.0), "applies": not quick, "detail": _describe(mj["phases"])},
            {"target": f"40-year {fine['spacing_mm']:g} mm run with its results file < 1.5x its kernels alone",
             "value": fine["ratio"], "unit": "x", "met": bool(fine["ratio"] < 1.5), "applies": not quick,
             "detail": f"{fine['wall_s']:.2f} s vs {fine['kernel_only_s']:.2f} s; " + _describe(fine["phases"])}]


@benchmark_group("e2e", targets=targets)
def e2e(ctx: Context) -> tuple[list, dict]:
    """The README main job (pictures on and off, first and second run) and the fine-grid run with its results
    file, each a fresh ``taichi-bone`` process; the breakdown of each from inside it."""
    quick = ctx.quick
    years = ["--years", "1"] if quick else []
    spacing, fine_years = (0.4, 1.0) if quick else (0.1, 40.0)
    tmp = Path(tempfile.mkdtemp(prefix="taichi_bone_e2e_"))
    rows, out = [], {}

    def case(label: str, args: list[str], what: str, **extra) -> dict:
        d = tmp / label.replace(" ", "_")
        p = run_probed(["run", "osteoporosis", "--quiet", "--out", str(d), *args], ctx.env)
        shutil.rmtree(d, ignore_errors=True)
        ph = breakdown(p)
        rows.append(ctx.row(f"{what}: {label}", compile_s=ph["frontend"], run_s=ph["run"], metric="wall",
                            value=p["process_wall_s"], unit="s", note=_describe(ph), phases=ph,
                            frontend_per_kernel=p["frontend_per_kernel"], command="taichi-bone run osteoporosis "
                            + " ".join(a for a in args), **extra))
        return {"wall_s": p["process_wall_s"], "phases": ph}

    try:
        main = "README main job (fresh process)"
        first = None if quick else case("pictures, first run", years, main)    # quick: one run of each
        out["main_job"] = case("pictures, second run", years, main)
        out["main_job"]["first_wall_s"] = first["wall_s"] if first else None
        if not quick:       # quick: the fine-grid case below is the run without pictures
            out["no_pictures"] = case("--no-dumps, second run", [*years, "--no-dumps"], main)
        fine_args = ["--spacing-mm", str(spacing), "--years", f"{fine_years:g}", "--stimulus", "micro", "--no-dumps"]
        osteoporosis_run(spacing, 10.0 / 365.0)                  # this process's kernels: compiled, then timed warm
        alone = osteoporosis_run(spacing, fine_years)
        fine = case(f"{fine_years:g} y at {spacing:g} mm with its results file", fine_args,
                    "fine grid (fresh process)", spacing_mm=spacing, kernel_only_s=alone["wall_s"])
        rows[-1]["n_rve"] = alone["n_rve"]
        fine.update(spacing_mm=spacing, kernel_only_s=alone["wall_s"], ratio=fine["wall_s"] / alone["wall_s"])
        rows.append(ctx.row(f"fine grid: {fine_years:g} y at {spacing:g} mm, kernels alone (warm, this process)",
                            n_rve=alone["n_rve"], spacing_mm=spacing, dt_day=alone["dt_day"],
                            n_substeps=alone["n_substeps"], run_s=alone["wall_s"], metric="wall",
                            value=alone["wall_s"], unit="s",
                            note=f"the fresh process with its results file takes {fine['ratio']:.2f}x this"))
        out["fine"] = fine
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows, out

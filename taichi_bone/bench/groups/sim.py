"""``sim``: the 40-year osteoporosis run with micro-SED feedback on the bundled young scan at 0.8 mm, in a fresh
process with the offline cache disabled: wall time including every JIT compilation (the compile time is
``cold − warm`` for the same run repeated in that process; the cell kernel's part is its first launch minus the
same launch warm)."""
from __future__ import annotations

from ..common import Context, run_child
from ..registry import benchmark_group


def targets(s: dict, quick: bool) -> list:
    """The 40-year run under 10 s including compilation."""
    return [{"target": "40-year micro-feedback run, 0.8 mm, < 10 s wall incl. compilation",
             "value": s["cold_wall_s"], "unit": "s", "met": bool(s["cold_wall_s"] < 10.0), "applies": not quick}]


@benchmark_group("sim", targets=targets)
def sim(ctx: Context) -> tuple[list, dict]:
    """The 40-year osteoporosis run on the 0.8 mm grid, cold in a fresh process (compilation included)."""
    years = 1.0 if ctx.quick else 40.0
    res = run_child("sim", {"spacing_mm": 0.8, "years": years, "repeat": True}, ctx.env["arch"],
                    ctx.env["precision"], ctx.threads_arg)
    cold, warm = res["cold"], res["warm"]
    compile_all = max(cold["wall_s"] - warm["wall_s"], 0.0)
    compile_cell = max(cold["first_launch_s"] - warm["first_launch_s"], 0.0)
    rows = [
        ctx.row(f"osteoporosis {years:g} y, micro feedback, cold (fresh process, no offline cache)",
                n_rve=cold["n_rve"], spacing_mm=0.8, dt_day=cold["dt_day"], n_substeps=cold["n_substeps"],
                compile_s=compile_all, run_s=cold["wall_s"] - compile_all, metric="wall incl. compile",
                value=cold["wall_s"], unit="s",
                note=f"setup+run; section prep {cold['section_s']:.2f} s and Taichi init {res['init_s']:.2f} s not "
                     f"included; cell-kernel compile {compile_cell:.2f} s", years=years, loss=cold["loss"],
                cell_kernel_compile_s=compile_cell, section_s=cold["section_s"], init_s=res["init_s"],
                process_wall_s=res["process_wall_s"]),
        ctx.row(f"osteoporosis {years:g} y, micro feedback, warm (same process, rerun)",
                n_rve=warm["n_rve"], spacing_mm=0.8, dt_day=warm["dt_day"], n_substeps=warm["n_substeps"],
                run_s=warm["wall_s"], metric="wall", value=warm["wall_s"], unit="s",
                note="kernels already compiled", years=years, loss=warm["loss"]),
    ]
    return rows, {"cold_wall_s": cold["wall_s"], "loss": cold["loss"], "years": years, "compile_s": compile_all}

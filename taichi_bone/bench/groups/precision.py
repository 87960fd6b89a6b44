"""``precision``: the ``sim`` run at the other precision (f32 against f64) in a fresh process (Taichi can be
initialised once per process), with the relative difference of the 40-year area loss."""
from __future__ import annotations

from ..common import Context, run_child
from ..registry import benchmark_group


@benchmark_group("precision")
def precision(ctx: Context) -> tuple[list, dict]:
    """The same run at the other precision in a subprocess; relative difference of the area loss."""
    env = ctx.env
    years = 1.0 if ctx.quick else 40.0
    other = "f32" if env["precision"] == "f64" else "f64"
    spec = {"spacing_mm": 0.8, "years": years, "repeat": False}
    o = run_child("sim", spec, env["arch"], other, ctx.threads_arg)["cold"]
    sim_info = ctx.summary.get("sim")
    if sim_info is not None and sim_info["years"] == years:
        loss_self, wall_self = sim_info["loss"], sim_info["cold_wall_s"]
    else:
        r = run_child("sim", spec, env["arch"], env["precision"], ctx.threads_arg)["cold"]
        loss_self, wall_self = r["loss"], r["wall_s"]
    loss64, loss32 = (loss_self, o["loss"]) if other == "f32" else (o["loss"], loss_self)
    rel = abs(loss32 - loss64) / max(abs(loss64), 1e-300)
    ok = rel < 1e-4
    row = ctx.row(f"osteoporosis {years:g} y at {other} (subprocess) vs {env['precision']}",
                  env=dict(env, precision=other), n_rve=o["n_rve"], spacing_mm=0.8, dt_day=o["dt_day"],
                  n_substeps=o["n_substeps"], run_s=o["wall_s"], metric="|loss32-loss64|/loss64",
                  value=max(rel, 1e-300), unit="-",
                  note=("f32 acceptable (< 1e-4 of the loss)" if ok else
                        "f32 NOT acceptable (>= 1e-4 of the loss): use f64")
                  + f"; cold wall {o['wall_s']:.2f} s vs {wall_self:.2f} s",
                  loss_f64=loss64, loss_f32=loss32, f32_acceptable=ok, cold_wall_other_s=o["wall_s"],
                  cold_wall_self_s=wall_self)
    return [row], row["extra"]

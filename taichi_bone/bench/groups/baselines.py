"""``baselines``: the same work (every RVE of the 0.8 mm grid advanced one year at osteoporotic PTH) with the
kernel in the configurations of :data:`KERNEL_CONFIGS` (the default ros4 at rtol 1e-6 first), the vectorised
NumPy twins of the same schemes (:func:`taichi_bone.integrators.advance_numpy`) and SciPy ``solve_ivp`` per-RVE
loops from loose to tight tolerances (:data:`SCIPY_SETTINGS`; run on a subset and scaled), errors against a tight
Radau reference and, for each kernel configuration, the speed ratio to the cheapest SciPy setting at least as
accurate (equal accuracy)."""
from __future__ import annotations

import time

import numpy as np

from ... import cells as C
from ... import params as P
from ... import reference
from ...integrators import CellIntegrator, advance_numpy, substeps_for
from ...scan import bundled_section
from ...units import DAYS_PER_YEAR
from ..common import Context, median, sync
from ..registry import benchmark_group

_REF_RTOL = 1e-10           # the tight Radau reference of taichi_bone.reference


def targets(b: dict, quick: bool) -> list:
    """The default kernel at least 1000 times faster than SciPy at equal accuracy; the others for reference."""
    t = []
    eqs = b.get("equal_accuracy_by_kernel", [])

    def desc(e):
        return (f"{e['name']} (error {e['kernel_error']:.2e}): {e['ratio']:.0f}x vs {e['method']} rtol "
                f"{e['rtol']:g}" + ("" if e["atol_factor"] == 1e-2 else f" atol x{e['atol_factor']:g}")
                + f" (error {e['error']:.2e})" + ("" if e["matched"] else ", no SciPy setting as accurate"))
    if eqs:
        ea = eqs[0]
        t.append({"target": ">= 1000x faster than the SciPy per-RVE loop at equal accuracy (default kernel)",
                  "value": ea["ratio"], "unit": "x", "met": bool(ea["ratio"] >= 1000 and ea["matched"]),
                  "applies": not quick, "detail": f"{desc(ea)}; {ea['validity']}"})
        if len(eqs) > 1:
            t.append({"target": "the same for the other kernel configurations (for reference)",
                      "value": max(e["ratio"] for e in eqs[1:]), "unit": "x (best)",
                      "met": bool(all(e["ratio"] >= 1000 and e["matched"] for e in eqs[1:])),
                      "applies": not quick, "detail": "; ".join(desc(e) for e in eqs[1:])})
    return t


def _baseline_work(quick: bool):
    p = P.preset("paper")
    fbm = bundled_section("young", spacing_mm=0.8).nodes()[0]
    y0 = C.steady_state(fbm, p)
    prm = C.pack_parameters(p, PTH_pM=p.hormones.PTH_osteoporosis_pM)
    span = 30.0 if quick else DAYS_PER_YEAR
    # SciPy / reference subset: RVEs spread over the remodelling range, outside the paper preset's
    # instability band (fbm > 0.9807, cells.unstable_bands) where the unclipped reference and the clipped kernels
    # legitimately differ.
    ok = np.flatnonzero((fbm > 0.01) & (fbm < 0.98))
    m = 2 if quick else 8
    subset = ok[np.argsort(fbm[ok])][np.linspace(0, ok.size - 1, m).astype(int)]
    return fbm, y0, prm, span, subset


def _rel_err(y_end, y0, ref_end):
    """max |Δfbm − Δfbm_ref| / max |Δfbm_ref| over the subset (Δ over the span)."""
    d_ref = ref_end[:, 4] - y0[:, 4]
    return float(np.max(np.abs((y_end[:, 4] - y0[:, 4]) - d_ref)) / max(np.max(np.abs(d_ref)), 1e-300))


def _scipy_loop(y0s, prm, span, method, rtol, atol_factor=1e-2):
    """solve_ivp per RVE with atol = rtol·atol_factor·|y0| per component; final states and total RHS evaluations."""
    from scipy.integrate import solve_ivp

    out, nfev = [], 0
    for y in y0s:
        atol = rtol * atol_factor * np.maximum(np.abs(y), 1e-30)
        sol = solve_ivp(lambda _t, u: C.rhs(u, 0.0, prm), (0.0, span), y, method=method, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"solve_ivp {method} rtol={rtol:g} failed: {sol.message}")
        out.append(sol.y[:, -1])
        nfev += sol.nfev
    return np.array(out), nfev


#: Kernel configurations of the equal-accuracy comparison: (scheme, dt [day], rtol, validity). The first is the
#: default (the ``kernel_error`` / ``equal_accuracy`` summary refers to it); for ros4 dt is the first trial step.
KERNEL_CONFIGS = (
    ("ros4", 0.25, 1e-6, "default; adaptive L-stable Rosenbrock with error control, valid for both presets "
                         "(consistent preset disuse: 3e-8 at rtol 1e-6, taichi-bone verify)"),
    ("ros4", 0.25, 1e-8, "the default scheme at a tight tolerance"),
    ("mprk22", 0.25, None, "fixed substep, positivity-preserving, valid for both presets"),
    ("rk4", 1.0, None, "explicit, no positivity guarantee; valid for the paper preset's mild stiffness only "
                       "(consistent preset, disuse: 22 % error at dt = 1 d; unstable at dt = 2 d)"),
    ("rk4", 0.5, None, "explicit, no positivity guarantee; paper preset (consistent preset, disuse: 5e-5 error at "
                       "dt = 0.5 d)"),
)


def _config_name(scheme: str, dt: float, rtol: float | None) -> str:
    return f"{scheme} rtol={rtol:g}" if rtol is not None else f"{scheme} dt={dt:g} d"


#: SciPy per-RVE settings (method, rtol, atol factor: atol = rtol·factor·|y0|). The first eight are the
#: original rows; the tight ones (rtol ≤ 1e-5, half-decade steps, two atol scalings) give the cheapest SciPy
#: setting at least as accurate as the high-accuracy kernel configurations a fine enough grid to pick from.
SCIPY_SETTINGS = (
    ("RK45", 1e-3, 1e-2), ("RK45", 1e-5, 1e-2), ("LSODA", 1e-3, 1e-2), ("LSODA", 1e-6, 1e-2),
    ("Radau", 1e-2, 1e-2), ("Radau", 1e-3, 1e-2), ("Radau", 1e-4, 1e-2), ("Radau", 1e-6, 1e-2),
    ("Radau", 1e-5, 1e-2), ("Radau", 3e-6, 1e-2), ("Radau", 3e-7, 1e-2), ("Radau", 1e-7, 1e-2),
    ("Radau", 1e-8, 1e-2), ("Radau", 1e-5, 1.0), ("Radau", 1e-6, 1.0), ("Radau", 1e-7, 1.0),
    ("LSODA", 1e-5, 1e-2), ("LSODA", 3e-7, 1e-2), ("LSODA", 1e-7, 1e-2), ("LSODA", 1e-8, 1e-2),
    ("LSODA", 1e-6, 1.0), ("LSODA", 1e-7, 1.0), ("Radau", 1e-9, 1e-2), ("LSODA", 1e-9, 1e-2),
)
SCIPY_SETTINGS_QUICK = (("RK45", 1e-3, 1e-2), ("Radau", 1e-3, 1e-2), ("Radau", 1e-6, 1e-2))


def _scipy_case(method: str, rtol: float, atol_factor: float) -> str:
    atol = "" if atol_factor == 1e-2 else f" atol=rtol*{atol_factor:g}*|y0|"
    return f"SciPy solve_ivp {method} rtol={rtol:g}{atol}, per-RVE loop"


def _time_integrator(integ, y0, span, dt, repeats):
    """Warm-up launches, then the median wall of ``repeats`` launches over the whole work; the last result.
    (The first launches after a compile or an idle spell run slower on these VMs: docs/benchmarks.md.)"""
    integ.advance(y0[:4], 0.0, 0, 1.0, dt)
    for _ in range(2):
        integ.advance(y0, 0.0, 0, span, dt)
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        y = integ.advance(y0, 0.0, 0, span, dt)
        sync()
        times.append(time.perf_counter() - t0)
    return median(times), y


def _equal_accuracy(kern: dict, sp: list) -> dict:
    """The cheapest SciPy setting with error ≤ the kernel's (or, if none, the most accurate: a lower bound)."""
    good = [s for s in sp if s["error"] <= kern["error"]]
    best = min(good, key=lambda s: s["t_scaled_s"]) if good else min(sp, key=lambda s: s["error"])
    return {"scheme": kern["scheme"], "dt_day": kern["dt_day"], "kernel_rtol": kern.get("rtol"),
            "name": kern.get("name", kern["scheme"]), "kernel_s": kern["kernel_s"],
            "kernel_error": kern["error"], "validity": kern["validity"], "method": best["method"],
            "rtol": best["rtol"], "atol_factor": best["atol_factor"], "error": best["error"],
            "scipy_s": best["t_scaled_s"], "ratio": best["t_scaled_s"] / kern["kernel_s"], "matched": bool(good)}


@benchmark_group("baselines", targets=targets)
def baselines(ctx: Context) -> tuple[list, dict]:
    """Kernel (the configurations of :data:`KERNEL_CONFIGS`) vs NumPy twins vs SciPy per-RVE loops on the same
    work, errors vs a tight Radau reference, and the speed ratio at equal accuracy for each kernel configuration."""
    _, y0, prm, span, subset = _baseline_work(ctx.quick)
    n = y0.shape[0]
    rve_years = n * span / DAYS_PER_YEAR
    quick = ctx.quick
    repeats = 1 if quick else 5
    rows, out = [], {}
    # the tight reference on the subset
    t0 = time.perf_counter()
    ref = np.array([reference.reference_final(y0[i], prm, span, rtol=_REF_RTOL) for i in subset])
    t_ref = (time.perf_counter() - t0) / subset.size
    kernels = []
    for scheme, dt_k, rtol_k, validity in KERNEL_CONFIGS:
        integ = CellIntegrator(prm[None, :], scheme, **({"rtol": rtol_k} if rtol_k is not None else {}))
        t_k, y_k = _time_integrator(integ, y0, span, dt_k, repeats)
        err_k = _rel_err(y_k[subset], y0[subset], ref)
        if integ.adaptive:
            ns_k = float(integ.last_steps[:, 0].mean())
            steps_note = (f"{ns_k:.1f} accepted steps per RVE on average (max {int(integ.last_steps[:, 0].max())}), "
                          f"{integ.last_steps[:, 1].mean():.2f} rejected")
        else:
            ns_k = float(substeps_for(span, dt_k)[0])
            steps_note = f"{ns_k:.0f} substeps"
        name = _config_name(scheme, dt_k, rtol_k)
        kernels.append({"scheme": scheme, "dt_day": dt_k, "rtol": rtol_k, "name": name, "kernel_s": t_k,
                        "error": err_k, "n_substeps": ns_k, "validity": validity})
        t_default = kernels[0]["kernel_s"]
        rows.append(ctx.row(f"Taichi kernel {name} (all {n} RVEs, {span:g} d)",
                            run_s=t_k, metric="cost per RVE-year", value=t_k / rve_years * 1e6, unit="us",
                            note=f"rel. error {err_k:.2e} vs Radau rtol {_REF_RTOL:g}; {steps_note}; "
                                 f"{t_k / t_default:.2f}x the default's time; {validity}",
                            error=err_k, scheme=scheme, rtol=rtol_k, validity=validity, n_rve=n, spacing_mm=0.8,
                            dt_day=dt_k, n_substeps=round(ns_k), compile_s=0.0))
    t_kernel, err_kernel = kernels[0]["kernel_s"], kernels[0]["error"]
    base = {"n_rve": n, "spacing_mm": 0.8, "dt_day": 0.25, "n_substeps": None, "compile_s": 0.0}
    # NumPy twins of the same schemes: ros4 (the default) on the whole work; mprk22 on the whole work in the
    # full run, a tenth of the span (scaled) in quick mode
    numpy_rows = {}
    for scheme in ("ros4", "mprk22"):
        span_np = span if (not quick or scheme == "ros4") else span / 10
        t0 = time.perf_counter()
        yn = advance_numpy(y0, 0.0, 0, prm[None, :], span_np, 0.25, scheme)
        t_np = (time.perf_counter() - t0) * span / span_np
        err_np = _rel_err(yn[subset], y0[subset], ref) if span_np == span else None
        k_same = next(k for k in kernels if k["scheme"] == scheme)
        numpy_rows[scheme] = {"s": t_np, "error": err_np, "ratio_vs_kernel": t_np / k_same["kernel_s"]}
        rows.append(ctx.row(f"NumPy advance_numpy {k_same['name']} (vectorised over RVEs)",
                            run_s=t_np, metric="cost per RVE-year", value=t_np / rve_years * 1e6, unit="us",
                            note=(f"same scheme, rel. error {err_np:.2e}; " if err_np is not None else
                                  f"ran {span_np:g} d, scaled x{span / span_np:g}; ")
                                 + f"{t_np / k_same['kernel_s']:.1f}x the kernel ({k_same['name']})",
                            error=err_np, ratio_vs_kernel=t_np / k_same["kernel_s"], scheme=scheme, **base))
    t_numpy = numpy_rows["ros4"]["s"]
    sp = []
    for method, rtol, af in (SCIPY_SETTINGS_QUICK if quick else SCIPY_SETTINGS):
        times = []
        for _ in range(min(repeats, 3)):
            t0 = time.perf_counter()
            ys, nfev = _scipy_loop(y0[subset], prm, span, method, rtol, af)
            times.append((time.perf_counter() - t0) / subset.size)
        per_rve = median(times)
        err = _rel_err(ys, y0[subset], ref)
        t_scaled = per_rve * n
        sp.append({"method": method, "rtol": rtol, "atol_factor": af, "error": err, "s_per_rve": per_rve,
                   "t_scaled_s": t_scaled, "ratio_vs_kernel": t_scaled / t_kernel, "nfev_per_rve": nfev / subset.size})
        rows.append(ctx.row(_scipy_case(method, rtol, af),
                            run_s=t_scaled, metric="cost per RVE-year", value=t_scaled / rve_years * 1e6, unit="us",
                            note=f"ran {subset.size} RVEs (median of {min(repeats, 3)}), "
                                 f"scaled x{n / subset.size:.1f}; "
                                 f"rel. error {err:.2e}; {nfev / subset.size:.0f} RHS evaluations per RVE; "
                                 f"{t_scaled / t_kernel:.0f}x the default kernel",
                            error=err, ratio_vs_kernel=t_scaled / t_kernel, nfev_per_rve=nfev / subset.size,
                            atol_factor=af, **{**base, "dt_day": None, "n_substeps": None}))
    # equal accuracy: for each kernel configuration, the cheapest SciPy setting at least as accurate
    eq = [_equal_accuracy(k, sp) for k in kernels]
    for e, k in zip(eq, kernels):
        sc = _scipy_case(e["method"], e["rtol"], e["atol_factor"]).replace("SciPy solve_ivp ", "").replace(
            ", per-RVE loop", "")
        rows.append(ctx.row(f"equal accuracy: kernel {k['name']} vs cheapest SciPy with "
                            f"error <= kernel's", run_s=e["kernel_s"], metric="SciPy time / kernel time",
                            value=e["ratio"], unit="x",
                            note=(f"{sc}: error {e['error']:.2e} {'<=' if e['matched'] else '>'} kernel "
                                  f"{e['kernel_error']:.2e}; {e['scipy_s']:.3g} s vs {e['kernel_s']:.3g} s"
                                  + ("" if e["matched"] else " (no SciPy setting as accurate: ratio is a lower bound)")
                                  + f"; {e['validity']}"),
                            matched=e["matched"],
                            **{**base, "dt_day": e["dt_day"], "n_substeps": round(k["n_substeps"])}))
    ea0 = eq[0]
    out.update({"span_days": span, "n_rve": n, "subset": int(subset.size), "kernel_s": t_kernel,
                "kernel_error": err_kernel, "numpy_s": t_numpy, "numpy_ratio": t_numpy / t_kernel,
                "numpy": numpy_rows, "scipy": sp,
                "kernels": kernels,
                "equal_accuracy": {"method": ea0["method"], "rtol": ea0["rtol"], "atol_factor": ea0["atol_factor"],
                                   "error": ea0["error"], "ratio": ea0["ratio"], "matched": ea0["matched"]},
                "equal_accuracy_by_kernel": eq, "reference_s_per_rve": t_ref})
    rk45 = [s for s in sp if s["method"] == "RK45"]
    if rk45:
        out["rk45_default_ratio"] = min(rk45, key=lambda s: s["t_scaled_s"])["ratio_vs_kernel"]
    return rows, out

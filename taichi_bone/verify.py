"""Integrator verification: the kernel schemes against a SciPy Radau reference (docs/model.md §11, §14.14).

:func:`error_table` runs single RVEs (initial fbm 0.9, exact steady state) through the four test cases of
docs/model.md §11 (`paper`/`consistent` preset × osteoporotic PTH / disuse) with every fixed-substep scheme at
several dt and the adaptive scheme ``ros4`` at several rtol, and reports the relative error in the change of
fbm against Radau (rtol 1e-10) and the observed order between successive dt (for ros4: the slope of log error
against log rtol, about 1 when the error is proportional to the tolerance). :func:`format_table` renders the
rows as text (``taichi-bone verify``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import cells as C
from . import schemes as registry
from .integrators import SCHEMES, CellIntegrator, advance_numpy
from .params import preset
from .reference import reference_final
from .units import DAYS_PER_YEAR


@dataclass(frozen=True)
class VerifyCase:
    """One single-RVE verification case (constant μ and PTH from t = 0)."""

    name: str
    preset: str
    PTH_pM: float | None        # None: the preset's normal PTH
    kappa_pM_per_day: float
    lambda_: float
    mu: float
    span_days: float
    fbm0: float = 0.9

    def packed(self) -> np.ndarray:
        return C.pack_parameters(preset(self.preset), self.PTH_pM, self.kappa_pM_per_day, self.lambda_)


def default_cases() -> tuple[VerifyCase, ...]:
    """The four cases of docs/model.md §11: 5 years of osteoporotic PTH (no mechanics), 6 months of disuse."""
    paper, cons = preset("paper"), preset("consistent")
    return (
        VerifyCase("paper PTH 5 y", "paper", paper.hormones.PTH_osteoporosis_pM, 0.0, 0.0, 0.0, 5 * DAYS_PER_YEAR),
        VerifyCase("paper disuse 6 mo", "paper", None, paper.stimulus.kappa_micro_pM_per_day,
                   paper.stimulus.lambda_, -0.96, 182.5),
        VerifyCase("consistent PTH 5 y", "consistent", cons.hormones.PTH_osteoporosis_pM, 0.0, 0.0, 0.0, 5 * DAYS_PER_YEAR),
        VerifyCase("consistent disuse 6 mo", "consistent", None, cons.stimulus.kappa_micro_pM_per_day,
                   cons.stimulus.lambda_, -0.96, 182.5),
    )


def error_table(cases=None, schemes=SCHEMES, dts=(1.0, 0.5, 0.25, 0.125), backend: str = "taichi",
                rtol: float = 1e-10, tols=(1e-4, 1e-6, 1e-8)) -> list[dict]:
    """Kernel-vs-reference errors for each case, scheme and dt (adaptive schemes: each tolerance).

    Args:
        cases: sequence of :class:`VerifyCase` (default :func:`default_cases`).
        schemes: scheme names.
        dts: substeps [day], largest first (the observed order compares successive entries).
        tols: tolerances of the adaptive schemes, loosest first (first trial step 0.25 day).
        backend: ``"taichi"`` (the kernel; Taichi must be initialised) or ``"numpy"`` (:func:`advance_numpy`).
        rtol: Radau relative tolerance.

    Returns:
        One dict per (case, scheme, dt): case, scheme, dt_day, span_days, dfbm_ref, dfbm, rel_error
        (|dfbm − dfbm_ref|/|dfbm_ref|), order (log2-type observed order vs the previous dt; NaN for the first
        or when the scheme failed), status ("ok" or the UnstableStep message).
    """
    from .errors import UnstableStep

    rows = []
    for case in cases if cases is not None else default_cases():
        prm = case.packed()
        y0 = C.steady_state(case.fbm0, prm)
        ref = reference_final(y0, prm, case.span_days, case.mu, rtol=rtol)
        dref = ref[C.FBM] - y0[C.FBM]
        for scheme in schemes:
            prev = None
            adaptive = registry.get(scheme).adaptive
            for dt, tol in ([(0.25, t) for t in tols] if adaptive else [(d, math.nan) for d in dts]):
                status, dfbm, err = "ok", math.nan, math.nan
                kw = {"rtol": tol} if adaptive else {}
                try:
                    if backend == "taichi":
                        y = CellIntegrator(prm, scheme, **kw).advance(y0[None, :], case.mu, 0, case.span_days, dt)
                    else:
                        y = advance_numpy(y0[None, :], case.mu, 0, prm, case.span_days, dt, scheme, **kw)
                    dfbm = float(y[0, C.FBM] - y0[C.FBM])
                    err = abs(dfbm - dref) / abs(dref)
                except UnstableStep as exc:
                    status = str(exc)
                order = math.nan
                h = tol if adaptive else dt
                if prev is not None and err > 0 and prev[1] > 0 and math.isfinite(err) and math.isfinite(prev[1]):
                    order = math.log(prev[1] / err) / math.log(prev[0] / h)
                rows.append({"case": case.name, "scheme": scheme, "dt_day": float(dt), "rtol": float(tol),
                             "span_days": case.span_days, "dfbm_ref": float(dref), "dfbm": dfbm, "rel_error": err,
                             "order": order, "status": status})
                prev = (h, err)
    return rows


def format_table(rows: list[dict]) -> str:
    """Render :func:`error_table` rows as a fixed-width text table."""
    head = (f"{'case':<24} {'scheme':<9} {'dt [d]':>7} {'rtol':>7} {'dfbm ref':>12} {'dfbm':>12} {'rel err':>10} "
            f"{'order':>6}")
    lines = [head, "-" * len(head)]
    for r in rows:
        tol = f"{r['rtol']:>7.0e}" if math.isfinite(r.get("rtol", math.nan)) else f"{'-':>7}"
        lead = f"{r['case']:<24} {r['scheme']:<9} {r['dt_day']:>7.4g} {tol} {r['dfbm_ref']:>12.5e} "
        if r["status"] != "ok":
            lines.append(lead + f"{'unstable':>12} {'-':>10} {'-':>6}")
            continue
        order = f"{r['order']:6.2f}" if math.isfinite(r["order"]) else f"{'':>6}"
        lines.append(lead + f"{r['dfbm']:>12.5e} {r['rel_error']:>10.2e} {order}")
    return "\n".join(lines)

"""High-accuracy reference solutions of the cell ODEs for single RVEs (docs/model.md §11: the default scheme's
accuracy must be demonstrated against a SciPy Radau/BDF reference in float64).

The right-hand side is :func:`taichi_bone.cells.rhs` (the kernels' NumPy twin); the integrator is
``scipy.integrate.solve_ivp`` (Radau by default, rtol 1e-10, per-component atol far below the state scale,
finite-difference Jacobian). μ and the parameter row (hence PTH, κ, λ) may be piecewise constant in time:
each piece is integrated separately and restarted at its boundary (no step straddles a discontinuity).
No clipping is applied; the reference cases stay inside [0, 1].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from . import cells as C
from .errors import BadInput


@dataclass(frozen=True)
class Segment:
    """One piece of a piecewise-constant forcing.

    Attributes:
        duration_days: length of the piece [day] (> 0).
        mu: mechanical stimulus during the piece [-].
        prm: packed parameter row ``(P,)`` during the piece (carries PTH, κ, λ).
    """

    duration_days: float
    mu: float
    prm: np.ndarray


def solve_segments(y0, segments, rtol: float = 1e-10, atol_scale: float = 1e-12, method: str = "Radau",
                   n_output: int = 0) -> dict:
    """Integrate one RVE through consecutive segments.

    Args:
        y0: ``(5,)`` initial state [OCp, OCa, OBp, OBa, fbm].
        segments: sequence of :class:`Segment`.
        rtol: relative tolerance.
        atol_scale: absolute tolerance per component = ``atol_scale·max(|y0_i|, 1e-30)``.
        method: ``"Radau"`` or ``"BDF"`` (or any solve_ivp method).
        n_output: if > 0, also return the state at ``n_output`` equally spaced times per segment.

    Returns:
        dict with ``y`` (final state (5,)), ``t`` and ``Y`` (output times (m,) and states (m, 5), empty if
        ``n_output == 0``) and ``nfev`` (RHS evaluations).
    """
    y = np.array(y0, dtype=np.float64)
    if y.shape != (C.N_STATE,) or not np.all(np.isfinite(y)):
        raise BadInput("the reference solver takes one finite state of shape (5,).")
    atol = atol_scale * np.maximum(np.abs(y), 1e-30)
    t0 = 0.0
    ts, Ys, nfev = [], [], 0
    for seg in segments:
        if not seg.duration_days > 0.0:
            raise BadInput(f"segment duration {seg.duration_days!r} days must be > 0.")
        prm = np.asarray(seg.prm, dtype=np.float64)
        mu = float(seg.mu)

        def f(_t, u, prm=prm, mu=mu):
            return C.rhs(u, mu, prm)

        t_eval = np.linspace(t0, t0 + seg.duration_days, n_output) if n_output > 0 else None
        sol = solve_ivp(f, (t0, t0 + seg.duration_days), y, method=method, rtol=rtol, atol=atol,
                        t_eval=t_eval)
        if not sol.success:
            raise RuntimeError(f"reference solver failed: {sol.message}")
        nfev += sol.nfev
        if n_output > 0:
            ts.append(sol.t)
            Ys.append(sol.y.T)
        y = sol.y[:, -1].copy()
        t0 += seg.duration_days
    return {"y": y, "t": np.concatenate(ts) if ts else np.empty(0),
                "Y": np.concatenate(Ys) if Ys else np.empty((0, C.N_STATE)), "nfev": nfev}


def reference_final(y0, prm, t_span_days: float, mu: float = 0.0, **kwargs) -> np.ndarray:
    """Final state ``(5,)`` after ``t_span_days`` with constant μ and parameter row ``prm`` (see :func:`solve_segments`)."""
    return solve_segments(y0, [Segment(float(t_span_days), float(mu), prm)], **kwargs)["y"]

"""Time integration of the cell ODEs with μ frozen per RVE (docs/model.md §11).

:class:`CellIntegrator` drives the Taichi kernels of :mod:`taichi_bone.kernels.schemes` (one launch per call
advances every RVE through all its steps); :func:`advance_numpy` is a vectorised NumPy implementation of the same
schemes (the kernels' twin, also used by the benchmark). The schemes, their orders and kinds are the registry
:data:`taichi_bone.schemes.SCHEMES`:

* ``mprk22``: second-order Patankar-type two-stage scheme, per-variable production P ≥ 0 and
  destruction D ≥ 0, ``y¹ = (yⁿ + dt P(yⁿ)) / (1 + dt D(yⁿ)/yⁿ)``,
  ``yⁿ⁺¹ = (yⁿ + dt/2 (P(yⁿ) + P(y¹))) / (1 + dt/2 (D(yⁿ) + D(y¹))/y¹)`` (divisions guarded by
  ``NumericsParams.positivity_floor``); positive, keeps every steady state fixed;
* ``rk4``: classical explicit RK4, the cross-check (stable for dt ≲ 0.36 day in the worst case);
* ``si_euler``: first-order linearly implicit Euler (stage 1 of mprk22), for comparison only;
* ``ros4`` (default): adaptive L-stable fourth-order Rosenbrock method (Hairer & Wanner 1996, §IV.7) with an embedded
  third-order error estimate, the analytic Jacobian (:func:`taichi_bone.cells.jacobian`) and per-RVE
  step-size control to ``rtol`` (``dt`` is then only the first trial step of each call). Far fewer steps
  at a given accuracy: about 10-50 steps per RVE-year at rtol 1e-6 against 1460 mprk22 substeps.

After each (accepted) step fbm is clipped to [0, 1] and the cells to ≥ 0. For the fixed-substep schemes the
span of one call is cut into ``nsteps = ceil(span/dt)`` equal substeps ``dt_eff = span/nsteps ≤ dt``. Every call
is a pure function of what it is given: the state and, for ``ros4``, each RVE's step size (``hstep``, which the
simulation keeps with the state and writes to its snapshots), so a resumed run gives the same result.
"""
from __future__ import annotations

import math

import numpy as np

from taichi_bone.kernels import schemes as K
from taichi_bone.kernels.schemes import (
    FLAG_NEGATIVE,
    FLAG_NONFINITE,
    FLAG_STIFF,
    RK4_NEG_ABS,
    RK4_NEG_REL,
    RK4_REAL_STABILITY,
    ROS_A21,
    ROS_A31,
    ROS_A32,
    ROS_ALPHA2,
    ROS_ALPHA3,
    ROS_C21,
    ROS_C31,
    ROS_C32,
    ROS_C41,
    ROS_C42,
    ROS_C43,
    ROS_D,
    ROS_E,
    ROS_FAC_MAX,
    ROS_FAC_MIN,
    ROS_GAMMA,
    ROS_M,
    ROS_SAFETY,
    ROS_SCALE_FLOOR,
)

from . import cells as C
from . import runtime, speedups
from . import schemes as registry
from .errors import BadInput, UnstableStep

#: the scheme names (registry :data:`taichi_bone.schemes.SCHEMES`)
SCHEMES = registry.NAMES
_MAX_SUBSTEPS = 2 ** 27  # flags encode 8·substep + reason in an int32
#: defaults of the adaptive scheme (NumericsParams.rtol, the absolute tolerance factor, the step budget)
DEFAULT_RTOL = 1e-6
ATOL_REL = 1e-2
MAX_ADAPTIVE_STEPS = 1_000_000


def substeps_for(t_span_days: float, dt_day: float) -> tuple[int, float]:
    """``(nsteps, dt_eff)`` with ``nsteps = ceil(span/dt)`` (0 for an empty span) and ``dt_eff = span/nsteps``."""
    if not (math.isfinite(t_span_days) and t_span_days >= 0.0):
        raise BadInput(f"the time span {t_span_days!r} days must be finite and >= 0.")
    if not (math.isfinite(dt_day) and dt_day > 0.0):
        raise BadInput(f"the substep dt = {dt_day!r} day must be finite and > 0; use e.g. 0.25 day.")
    if t_span_days == 0.0:
        return 0, 0.0
    n = max(1, math.ceil(t_span_days / dt_day * (1.0 - 1e-12)))
    if n > _MAX_SUBSTEPS:
        raise BadInput(f"{n} substeps in one call is too many; split the span ({t_span_days} days) into shorter "
                       "intervals or use a larger dt.")
    return n, t_span_days / n


def scheme_code(scheme: str) -> int:
    """The kernel's compile-time code of a scheme name; unknown names raise ``BadInput``."""
    return registry.get(scheme).code


def _check_inputs(state, mu, member, params_matrix):
    y = np.ascontiguousarray(state, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] != C.N_STATE:
        raise BadInput(f"state must have shape (n, 5) = [OCp, OCa, OBp, OBa, fbm] (got {np.shape(state)}).")
    n = y.shape[0]
    if not np.all(np.isfinite(y)):
        raise BadInput("state contains non-finite values; initialise it with taichi_bone.cells.steady_state.")
    if np.any(y[:, :4] < 0.0) or np.any((y[:, 4] < 0.0) | (y[:, 4] > 1.0)):
        raise BadInput("state out of range: cell densities must be >= 0 and fbm within [0, 1]; clip it first.")
    m = np.ascontiguousarray(np.broadcast_to(np.asarray(mu, dtype=np.float64), (n,)))
    if not np.all(np.isfinite(m)):
        raise BadInput("mu contains non-finite values; compute it with taichi_bone.stimulus.stimulus_mu.")
    prm = C.check_packed(params_matrix)
    mem = np.ascontiguousarray(np.broadcast_to(np.asarray(member), (n,))).astype(np.int32)
    if np.any((mem < 0) | (mem >= prm.shape[0])):
        raise BadInput(f"member indices must lie in [0, {prm.shape[0]}) (the rows of the parameter matrix).")
    return y, m, mem, prm


def check_tolerance(rtol: float) -> float:
    """The adaptive scheme's relative tolerance, checked (finite, in [1e-12, 1e-2])."""
    if not (isinstance(rtol, (int, float)) and math.isfinite(rtol) and 1e-12 <= rtol <= 1e-2):
        raise BadInput(f"the relative tolerance rtol = {rtol!r} of scheme 'ros4' must lie in [1e-12, 1e-2]; "
                       "use e.g. 1e-6.")
    return float(rtol)


def _raise_unstable(flags: np.ndarray, scheme: str, dt: float, nsteps: int, segment: tuple[int, int] = (0, 1)):
    bad = np.flatnonzero(flags)
    where = f" of output span {segment[0] + 1} of {segment[1]}" if segment[1] > 1 else ""
    first = bad[np.argmin(flags[bad] >> 3)]
    k, reason = int(flags[first] >> 3), int(flags[first] & 7)
    if registry.get(scheme).adaptive:
        why = ("the state became non-finite at every trial step size" if reason & FLAG_NONFINITE
               else f"the step budget ({nsteps}) ran out or the step size fell below 1e-12 of the interval")
        raise UnstableStep(f"adaptive scheme {scheme!r} failed after {k} accepted steps{where} in RVE {first} "
                           f"({bad.size} RVE(s) affected): {why}; check the parameters and the stimulus mu, "
                           "or loosen numerics.rtol.")
    why = []
    if reason & FLAG_NONFINITE:
        why.append("the state became non-finite")
    if reason & FLAG_NEGATIVE:
        why.append("a cell density went negative beyond round-off")
    if reason & FLAG_STIFF:
        why.append(f"a loss rate times dt exceeded RK4's stability limit {RK4_REAL_STABILITY}")
    fix = ("use the default scheme 'ros4' or 'mprk22', or reduce dt to <= 0.25 day" if scheme == "rk4"
           else "reduce dt, and check the parameters and the stimulus mu")
    raise UnstableStep(f"unstable cell substep with scheme {scheme!r} at dt = {dt:.6g} day: {'; '.join(why)} "
                       f"at substep {k + 1} of {nsteps}{where} (t = {k * dt:.6g} days into the span) in RVE {first} "
                       f"({bad.size} RVE(s) affected); {fix}.")


class CellIntegrator:
    """Advance many RVEs (each with its ensemble member's parameters) on the Taichi kernel.

    Args:
        params_matrix: packed parameters ``(K, P)`` (or one row ``(P,)``) from :func:`taichi_bone.cells.pack_parameters`.
        scheme: a name of the registry :data:`taichi_bone.schemes.SCHEMES` (default ``"ros4"``, adaptive).
        rtol: relative tolerance of an adaptive scheme (ignored by the others).

    Runs on the runtime the entry point started (:func:`taichi_bone.runtime.init`; ``RuntimeError`` without one).
    After each call, ``last_steps`` holds the steps of every RVE, ``(n, 2)``: accepted and rejected steps (for
    the fixed-substep schemes the number of substeps and 0). :meth:`advance_segments` advances through several
    output times in one launch.
    """

    def __init__(self, params_matrix, scheme: str = "ros4", rtol: float = DEFAULT_RTOL):
        rt = runtime.current()
        self._threads = rt.cpu_threads if rt.arch == "cpu" else 1      # the RVE loops' plan (kernels.schemes)
        self.params = C.check_packed(params_matrix)
        self.scheme = scheme
        spec = registry.get(scheme)
        self.code = spec.code
        self.adaptive = spec.adaptive
        self.rtol = check_tolerance(rtol)
        self.last_segment_steps: np.ndarray | None = None
        self.last_segment_flags: np.ndarray | None = None
        self.last_hsteps: np.ndarray | None = None

    @property
    def last_steps(self) -> np.ndarray | None:
        """(n, 2) accepted and rejected steps of every RVE in the last call, summed over its spans."""
        st = self.last_segment_steps
        return None if st is None else st.sum(axis=0, dtype=np.int32)

    @property
    def last_flags(self) -> np.ndarray | None:
        """(n,) the largest flag of every RVE over the spans of the last call (0: no failure)."""
        fl = self.last_segment_flags
        return None if fl is None else fl.max(axis=0)

    def advance(self, state, mu, member, t_span_days: float, dt: float, out=None, hstep=None) -> np.ndarray:
        """Advance ``state`` by ``t_span_days`` with substeps ``≤ dt`` and μ frozen.

        Args:
            state: ``(n, 5)`` [OCp, OCa, OBp, OBa, fbm] (pM, fraction).
            mu: ``(n,)`` stimulus (or a scalar).
            member: ``(n,)`` ensemble member of each RVE (row of the parameter matrix; or a scalar).
            t_span_days: interval length [day].
            dt: requested substep [day]; the effective one is ``span/ceil(span/dt)``. For ``ros4``: the first
                trial step of every RVE.
            out: optional C-contiguous float64 ``(n, 5)`` array to write into (may be ``state`` itself).
            hstep: ``ros4`` only: optional C-contiguous float64 ``(n,)`` array of each RVE's first trial step,
                updated in place with the step each RVE reached (pass the same array to the next call to
                continue with it; without it every RVE starts from ``dt``).

        Returns:
            The new state ``(n, 5)``.

        Raises:
            UnstableStep: a substep left the stability region (message names the substep and the fix).
        """
        y, m, mem, _ = _check_inputs(state, mu, member, self.params)
        if out is None:
            out = y.copy() if y is state else y
        elif not (isinstance(out, np.ndarray) and out.shape == y.shape and out.dtype == np.float64
                  and out.flags.c_contiguous):
            raise BadInput(f"out must be a C-contiguous float64 array of shape {y.shape}.")
        self._run(y, m, mem, np.array([t_span_days], dtype=np.float64), dt, out[None], hstep)
        return out

    def advance_segments(self, state, mu, member, spans_days, dt: float, hstep=None,
                         segment_params=None, segment_rates=None) -> np.ndarray:
        """Advance ``state`` through consecutive spans (days) in one launch, with μ frozen, and return the state at
        the end of every span, ``(S, n, 5)``: the output times of one mechanics interval. The result equals S
        calls of :meth:`advance` (bit for bit, ``hstep`` carried between them); ``last_steps`` sums the steps
        over the spans and ``last_segment_steps`` ``(S, n, 2)`` keeps them per span, ``last_hsteps`` ``(S, n)``
        the step proposal of every RVE at the end of every span (``ros4``; ``dt`` for the fixed schemes).

        Arguments as :meth:`advance`; ``state`` is not modified. ``segment_params``: optional ``(S, K, P)`` packed
        rows of every span (the drugs' PD slots change at the PK knots); the result then equals S calls of
        :meth:`advance` of integrators built on ``segment_params[s]`` (bit for bit), in one launch.
        ``segment_rates``: optional ``(S, K)`` (``ros4`` only, with ``segment_params``): the rate [1/day] at which
        every member's RANKL sink grows through every span from its value in ``segment_params`` (a piecewise linear
        sink; docs/treatments.md §4).
        """
        y, m, mem, _ = _check_inputs(state, mu, member, self.params)
        spans = np.ascontiguousarray(np.atleast_1d(np.asarray(spans_days, dtype=np.float64)))
        rows = None
        if segment_params is not None:
            rows = np.ascontiguousarray(segment_params, dtype=np.float64)
            if rows.shape != (spans.shape[0],) + self.params.shape or not np.all(np.isfinite(rows)):
                shape = (spans.shape[0],) + self.params.shape
                raise BadInput(f"segment_params must be finite packed rows of shape {shape} (one (K, P) matrix per "
                               "span); build them with taichi_bone.cells.pack_parameters.")
        rates = None
        if segment_rates is not None:
            rates = np.ascontiguousarray(segment_rates, dtype=np.float64)
            if (rows is None or not self.adaptive or rates.shape != rows.shape[:2]
                    or not np.all(np.isfinite(rates))):
                raise BadInput(f"segment_rates must be finite rates of shape {rows.shape[:2] if rows is not None else '(S, K)'} "
                               "(one per span and member), given with segment_params to an adaptive scheme.")
        out = np.empty((spans.shape[0],) + y.shape)
        self._run(y, m, mem, spans, dt, out, hstep, rows, rates)
        return out

    def _run(self, y, m, mem, spans, dt, out, hstep, rows=None, rates=None):
        S, n = out.shape[0], y.shape[0]
        plan = [substeps_for(s, float(dt)) for s in spans.tolist()]          # validates every span and dt
        if self.adaptive:
            if hstep is None:
                hstep = np.full(n, float(dt))
            elif not (isinstance(hstep, np.ndarray) and hstep.shape == (n,) and hstep.dtype == np.float64
                      and hstep.flags.c_contiguous and np.all(np.isfinite(hstep)) and np.all(hstep > 0)):
                raise BadInput(f"hstep must be a C-contiguous float64 array of shape ({n},) with finite "
                               "positive steps [day]; start from numpy.full(n, numerics.dt_day).")
            hout = np.empty((S, n))
            flags = np.empty((S, n), dtype=np.int32)          # the kernel writes every entry
            steps = np.empty((S, n, 2), dtype=np.int32)
            if n > 0:
                # one (K, P) matrix for every span, or all spans' rows stacked with segment s at rows s·K + member
                prm, seg_rows = ((self.params, 0) if rows is None
                                 else (rows.reshape(-1, rows.shape[-1]), rows.shape[1]))
                ramp = rates is not None       # a ramping sink compiles the kernel's non-autonomous variant
                K.advance_adaptive(y, m, mem, prm, spans, hstep, self.rtol, ATOL_REL, MAX_ADAPTIVE_STEPS,
                                   out, hout, flags, steps, seg_rows, *speedups.rve_loop(n, self._threads),
                                   rates.reshape(-1) if ramp else _NO_RATES, ramp)
                hstep[:] = hout[-1]
            else:
                out[:] = y
            self.last_hsteps = hout
        else:
            flags = np.zeros((S, n), dtype=np.int32)
            steps = np.zeros((S, n, 2), dtype=np.int32)
            prev = y
            for s, (nsteps, dt_eff) in enumerate(plan):
                if out[s].ctypes.data != prev.ctypes.data:     # in place when out aliases the input
                    np.copyto(out[s], prev)
                steps[s, :, 0] = nsteps
                if nsteps > 0 and n > 0:
                    K.advance(out[s], m, mem, self.params if rows is None else rows[s], nsteps, dt_eff, self.code,
                              flags[s], *speedups.rve_loop(n, self._threads))
                prev = out[s]
            self.last_hsteps = np.full((S, n), float(dt))
        self.last_segment_steps = steps
        self.last_segment_flags = flags
        if flags.any():
            for s in range(S):
                if np.any(flags[s]):
                    nsteps, dt_eff = plan[s]
                    _raise_unstable(flags[s], self.scheme, dt_eff, MAX_ADAPTIVE_STEPS if self.adaptive else nsteps,
                                    segment=(s, S))


# --------------------------------------------------------------------------------------------------
# NumPy twin of the kernel schemes
# --------------------------------------------------------------------------------------------------
def _patankar(num, dloss, w, floor):
    # num / (1 + dloss/w') written as num·w'/(w' + dloss), w' = max(w, floor), exactly as the kernel
    wf = np.maximum(w, floor[:, None])
    return num * wf / (wf + dloss)


def _clip(y):
    y[:, :4] = np.maximum(y[:, :4], 0.0)
    y[:, 4] = np.clip(y[:, 4], 0.0, 1.0)
    return y


def _substep_numpy(y, mu, rows, dt, code):
    floor = rows[:, C.I.floor]
    reason = np.zeros(y.shape[0], dtype=np.int32)
    P0, D0 = C.production_destruction(y, mu, rows)
    if code == 0:
        y1 = _patankar(y + dt * P0, dt * D0, y, floor)
        P1, D1 = C.production_destruction(y1, mu, rows)
        ynew = _patankar(y + 0.5 * dt * (P0 + P1), 0.5 * dt * (D0 + D1), y1, floor)
    elif code == 1:
        rate = np.max(D0[:, :4] / np.maximum(y[:, :4], floor[:, None]), axis=1)
        reason |= np.where(rate * dt > RK4_REAL_STABILITY, FLAG_STIFF, 0).astype(np.int32)
        k1 = P0 - D0
        k2 = C.rhs(y + 0.5 * dt * k1, mu, rows)
        k3 = C.rhs(y + 0.5 * dt * k2, mu, rows)
        k4 = C.rhs(y + dt * k3, mu, rows)
        ynew = y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        neg = np.any(ynew[:, :4] < -RK4_NEG_REL * y[:, :4] - RK4_NEG_ABS, axis=1)
        reason |= np.where(neg, FLAG_NEGATIVE, 0).astype(np.int32)
    else:
        ynew = _patankar(y + dt * P0, dt * D0, y, floor)
    reason |= np.where(np.all(np.isfinite(ynew), axis=1), 0, FLAG_NONFINITE).astype(np.int32)
    return ynew, reason


#: the kernel's rates argument without a ramping sink (not read)
_NO_RATES = np.zeros(1)


def _at_sink(rows, ds):
    """``rows`` with the RANKL sink moved by ``ds`` (n,) (a copy)."""
    out = rows.copy()
    out[:, C.I.rankl_sink] += ds
    return out


def _ros4_step_numpy(y, fy, J, mu, rows, h, rate=None, ft=None):
    """One ROS4 step for every row (h: (n,)); the twin of ``kernels.cells.ros4_step`` (``rate`` (n,), ``ft``
    (n, 5): a ramping sink, the non-autonomous form)."""
    G = np.eye(C.N_STATE) / (h * ROS_GAMMA)[:, None, None] - J
    Gi = np.linalg.inv(G)  # (n, 5, 5): four solves with the same matrix

    def solve(b):
        return np.einsum("nij,nj->ni", Gi, b)
    ih = (1.0 / h)[:, None]
    r2 = r3 = rows
    d = [0.0] * 4
    if rate is not None:      # the stages' sink at t + α_i h, and h·d_i·f_t
        r2, r3 = _at_sink(rows, rate * (ROS_ALPHA2 * h)), _at_sink(rows, rate * (ROS_ALPHA3 * h))
        d = [(h * di)[:, None] * ft for di in ROS_D]
    k1 = solve(fy + d[0])
    k2 = solve(C.rhs_clipped(y + ROS_A21 * k1, mu, r2) + ROS_C21 * ih * k1 + d[1])
    f3 = C.rhs_clipped(y + ROS_A31 * k1 + ROS_A32 * k2, mu, r3)
    k3 = solve(f3 + ih * (ROS_C31 * k1 + ROS_C32 * k2) + d[2])
    k4 = solve(f3 + ih * (ROS_C41 * k1 + ROS_C42 * k2 + ROS_C43 * k3) + d[3])
    ks = (k1, k2, k3, k4)
    return y + sum(m * k for m, k in zip(ROS_M, ks)), sum(e * k for e, k in zip(ROS_E, ks))


def _ros4_numpy(y, mu, rows, span, h0, rtol, rate=None):
    """Vectorised adaptive ROS4 over RVEs, each with its own time and step (the kernel's decisions).
    ``h0``: (n,) first trial steps; ``rate``: (n,) the RANKL sink's growth [1/day] from its value in ``rows``
    (None: constant); returns (y, flags, steps, next steps)."""
    n = y.shape[0]
    atol = rtol * ATOL_REL * np.maximum(np.abs(y), np.asarray(ROS_SCALE_FLOOR))
    t = np.zeros(n)
    h = np.minimum(np.asarray(h0, dtype=np.float64), span)
    steps = np.zeros((n, 2), dtype=np.int64)
    flags = np.zeros(n, dtype=np.int32)
    # under a ramp: the rows at the RVEs' current times, and f_t there
    rows_t, ft = (rows, None) if rate is None else (rows.copy(), np.zeros_like(y))

    def at_time(ids):         # f, J (and f_t under a ramp) at the RVEs' current times
        if rate is None:
            r = rows[ids]
        else:
            r = rows_t[ids] = _at_sink(rows[ids], rate[ids] * t[ids])
            ft[ids] = C.rhs_sink_derivative(y[ids], mu[ids], r) * rate[ids][:, None]
        return C.rhs_clipped(y[ids], mu[ids], r), C.jacobian(y[ids], mu[ids], r)
    fy, J = at_time(np.arange(n))
    active = span - t > 1e-12 * span
    while np.any(active):
        ia = np.flatnonzero(active)
        last = h[ia] >= (span - t[ia]) * (1.0 - 1e-9)
        hh = np.where(last, span - t[ia], h[ia])
        with np.errstate(all="ignore"):
            ynew, err = _ros4_step_numpy(y[ia], fy[ia], J[ia], mu[ia], rows_t[ia], hh,
                                         None if rate is None else rate[ia], None if ft is None else ft[ia])
            yc = _clip(ynew.copy())
            sc = atol[ia] + rtol * np.maximum(np.abs(y[ia]), np.abs(yc))
            en = np.sqrt(np.mean(((yc - _clip(ynew - err)) / sc) ** 2, axis=1))
            bad = ~np.all(np.isfinite(ynew), axis=1) | np.any(ynew[:, :4] < -sc[:, :4], axis=1) | ~np.isfinite(en)
            fac = np.where((en > 0.0) & ~bad,
                           np.clip(ROS_SAFETY * en ** -0.25, ROS_FAC_MIN, ROS_FAC_MAX), ROS_FAC_MAX)
        acc = ~bad & (en <= 1.0)
        ja = ia[acc]
        if ja.size:
            y[ja] = yc[acc]
            t[ja] = np.where(last[acc], span, t[ja] + hh[acc])
            steps[ja, 0] += 1
            fy[ja], J[ja] = at_time(ja)
            h[ja] = np.where(last[acc], np.maximum(h[ja], hh[acc] * fac[acc]), hh[acc] * fac[acc])
        jr = ia[~acc]
        if jr.size:
            steps[jr, 1] += 1
            h[jr] = hh[~acc] * np.where(bad[~acc], ROS_FAC_MIN, np.minimum(fac[~acc], 1.0))
            stop = (steps[jr].sum(axis=1) >= MAX_ADAPTIVE_STEPS) | (h[jr] < 1e-12 * span)
            flags[jr[stop]] = (8 * steps[jr[stop], 0] + np.where(bad[~acc][stop], FLAG_NONFINITE, FLAG_STIFF)
                               ).astype(np.int32)
        active = (span - t > 1e-12 * span) & (flags == 0)
        over = active & (steps.sum(axis=1) >= MAX_ADAPTIVE_STEPS)
        flags[over] = (8 * steps[over, 0] + FLAG_STIFF).astype(np.int32)
        active &= ~over
    return y, flags, steps, h


def advance_numpy(state, mu, member, params_matrix, t_span_days: float, dt: float,
                  scheme: str = "ros4", rtol: float = DEFAULT_RTOL, sink_rate=None) -> np.ndarray:
    """Vectorised NumPy implementation of the kernel schemes (same substeps, clipping and flags).

    Args:
        state: ``(n, 5)`` [OCp, OCa, OBp, OBa, fbm].
        mu: ``(n,)`` or scalar stimulus; member: ``(n,)`` or scalar member index.
        params_matrix: ``(K, P)`` packed parameters.
        t_span_days, dt: interval [day] and requested substep [day].
        scheme: a name of the registry :data:`taichi_bone.schemes.SCHEMES` (default ``"ros4"``).
        rtol: relative tolerance of an adaptive scheme.
        sink_rate: ``ros4`` only: optional ``(K,)`` rate [1/day] at which every member's RANKL sink grows from its
            value in ``params_matrix`` (the kernel's ramp, :meth:`CellIntegrator.advance_segments`).

    Returns:
        The new state ``(n, 5)``.

    Raises:
        UnstableStep: as :meth:`CellIntegrator.advance`.
    """
    code = scheme_code(scheme)
    rtol = check_tolerance(rtol)
    y, m, mem, prm = _check_inputs(state, mu, member, params_matrix)
    nsteps, dt_eff = substeps_for(float(t_span_days), float(dt))
    rows = prm[mem]
    y = y.copy()
    if registry.get(scheme).adaptive:
        if nsteps == 0 or y.shape[0] == 0:
            return y
        rate = None if sink_rate is None else np.asarray(sink_rate, dtype=np.float64)[mem]
        y, flags, _, _ = _ros4_numpy(y, m, rows, float(t_span_days), np.full(y.shape[0], float(dt)), rtol, rate)
        if np.any(flags):
            _raise_unstable(flags, scheme, dt_eff, MAX_ADAPTIVE_STEPS)
        return y
    active = np.ones(y.shape[0], dtype=bool)
    flags = np.zeros(y.shape[0], dtype=np.int32)
    for k in range(nsteps):
        idx = np.flatnonzero(active) if not active.all() else slice(None)
        ynew, reason = _substep_numpy(y[idx], m[idx], rows[idx], dt_eff, code)
        bad = reason != 0
        if np.any(bad):
            ids = np.arange(y.shape[0])[idx][bad]
            flags[ids] = 8 * k + reason[bad]
            active[ids] = False
            ynew = ynew[~bad]
            idx = np.arange(y.shape[0])[idx][~bad]
        y[idx] = _clip(ynew)
        if not active.any():
            break
    if np.any(flags):
        _raise_unstable(flags, scheme, dt_eff, nsteps)
    return y

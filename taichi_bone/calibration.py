"""Calibrations of the deregulations (paper §2.7 "Model calibration"; docs/model.md §10.1-§10.3).

* P_PTH^OP such that the total bone area falls by 1 % over the first year, without mechanical
  feedback (κ = λ = 0).
* κ (per stimulus kind) such that 6 months at 0.2 loads lose 1.8 % of the total bone area.
* The λ study: the gain of bone area over 6 months of reloading after 6 months of disuse.
* The denosumab accessibility χ, and zoledronate's E_max, such that 3 years of the drug after 20 years of
  osteoporosis leave the total bone area 3 % above the untreated arm (docs/treatments.md §8).

Each calibration is a 1-D monotone root find. The batched method evaluates K candidates in the
same kernel launches (one ensemble run per round) and narrows the bracket by K each round; the
sequential method (Brent, one run per evaluation) is the reference the benchmark compares against.
``method="auto"`` (the default) takes Brent on the CPU, where one launch of K·n RVEs costs K times one of n
and Brent needs fewer runs (measured: 0.56 s against 2.55 s for P_PTH^OP on 2 cores), and the batched
method on CUDA, where extra candidates ride in idle GPU threads. Targets, windows and tolerances are
arguments with the paper's values as defaults, and every result records the fitted value, the achieved
target and the method used.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from . import stimulus
from .case import Case
from .errors import BadInput
from .params import PRESET_NOTES, ModelParams
from .scenarios import HALF_YEAR, YEAR, Scenario
from .simulation import Simulation
from .treatments import Treatment
from .treatments.registry import DRUGS


@dataclass
class CalibrationResult:
    """A fitted value and what it achieves."""

    quantity: str
    unit: str
    fitted: float
    target: float
    achieved: float
    target_description: str
    preset: str
    preset_note: str
    stimulus: str
    window_days: float
    tolerance: float
    method: str
    rounds: int
    evaluations: int
    wall_s: float
    history: list = field(default_factory=list)   # [(value, loss)] every evaluated candidate
    params: ModelParams | None = field(default=None, repr=False, compare=False)   # with the fitted value (API)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("params")
        return d


def _area_loss(record, t_day: float) -> np.ndarray:
    """(K,) fraction of the total bone area lost at ``t_day`` (positive = loss)."""
    return 1.0 - record.area_at(t_day) / record.bone_area_mm2[:, 0]


def batched_root(evaluate: Callable[[np.ndarray], np.ndarray], target: float, candidates: np.ndarray,
                 xtol: float, rtol: float = 0.0, max_rounds: int = 12, per_round: int = 6):
    """Find x with evaluate(x) = target for a monotone increasing function, a batch of candidates per round.

    Round 1 evaluates ``candidates`` (a coarse grid). Every later round predicts the root by monotone
    (PCHIP) inverse interpolation through all points so far and evaluates ``per_round`` candidates
    clustered around the prediction, with a spread set by how much the linear and PCHIP predictions
    disagree, so the bracket shrinks by orders of magnitude per round. Stops when the bracket is narrower
    than ``max(xtol, rtol*|x|)``.

    Returns ``(x, rounds, history)``: the root (inverse interpolation inside the final bracket), the number
    of rounds (ensemble runs) and every ``(x, f(x))`` evaluated.
    """
    from scipy.interpolate import PchipInterpolator

    xs = np.sort(np.asarray(candidates, float))
    history: list[tuple[float, float]] = []
    rounds = 0
    while True:
        ys = np.asarray(evaluate(xs), float)
        rounds += 1
        history += list(zip(xs.tolist(), ys.tolist()))
        px, py = (np.array(v) for v in zip(*sorted(set(history))))
        above, below = np.nonzero(py >= target)[0], np.nonzero(py < target)[0]
        if above.size == 0 or below.size == 0:
            raise BadInput(f"the calibration target {target:g} is not bracketed by the candidates "
                           f"[{px.min():.6g}, {px.max():.6g}] (achieved {py.min():.4g} to {py.max():.4g}); "
                           "widen the search range")
        i_hi, i_lo = above[np.argmin(px[above])], below[np.argmax(px[below])]
        (x_lo, y_lo), (x_hi, y_hi) = (px[i_lo], py[i_lo]), (px[i_hi], py[i_hi])
        x_lin = x_lo + (target - y_lo) * (x_hi - x_lo) / (y_hi - y_lo)
        width = x_hi - x_lo
        if width <= max(xtol, rtol * abs(x_lin)) or rounds >= max_rounds:
            return float(x_lin), rounds, history
        x_hat = x_lin
        inc = np.all(np.diff(py) > 0)
        if inc and px.size >= 3:
            x_hat = float(np.clip(PchipInterpolator(py, px)(target), x_lo, x_hi))
        spread = max(2.0 * abs(x_hat - x_lin), xtol, rtol * abs(x_hat), 1e-3 * width)
        xs = np.clip(x_hat + spread * np.linspace(-1.0, 1.0, per_round), x_lo + 1e-3 * width, x_hi - 1e-3 * width)
        xs = np.unique(xs)


def _sequential_root(evaluate1: Callable[[float], float], target: float, lo: float, hi: float, xtol: float,
                     rtol: float = 0.0):
    from scipy.optimize import brentq
    history = []
    seen: dict[float, float] = {}

    def f(x):
        if x not in seen:            # the bracket's ends are checked first, then Brent starts from them
            seen[x] = evaluate1(x)
            history.append((x, seen[x]))
        return seen[x] - target

    f_lo, f_hi = f(lo), f(hi)
    if (f_lo > 0) == (f_hi > 0):
        raise BadInput(f"the calibration target {target:g} is not bracketed by [{lo:.6g}, {hi:.6g}] (achieved "
                       f"{f_lo + target:.4g} and {f_hi + target:.4g}); widen the search range or change the target")
    x = brentq(f, lo, hi, xtol=max(xtol, 1e-12), rtol=max(rtol, 1e-15))
    return float(x), len(history), history


def _run_losses(case: Case, t_day: float) -> np.ndarray:
    rec = Simulation(case).run(extra_times=[t_day])
    return _area_loss(rec, t_day)


def calibrate_pth(case: Case, target_loss: float = 0.01, window_days: float = YEAR,
                  xtol_pM: float = 2e-5, method: str = "auto", per_round: int = 6,
                  search_excess_pM: Sequence[float] = (1e-3, 300.0)) -> CalibrationResult:
    """Fit P_PTH^OP so that the total bone area falls by ``target_loss`` over ``window_days``,
    without mechanical feedback (docs/model.md §10.1).

    Args:
        case: the section (the calibration is geometry-dependent), the cap on its initial fbm and the parameters
            to start from (its first member; the stimulus is switched off, κ = λ = 0, for the fit).
        target_loss: fraction of the total area lost over the window (paper: 1 %/yr, first year).
        window_days: the window (365 d).
        xtol_pM: bracket width at which to stop (pM).
        method: ``"batched"`` (K candidates per ensemble run), ``"sequential"`` (Brent, one run each) or
            ``"auto"`` (sequential on the CPU, batched on CUDA).
        search_excess_pM: log-spaced range of P_PTH^OP - P_PTH searched in the first round.
    """
    _check_target(target_loss, window_days)
    base = case.params.with_values(stimulus={"kind": "none"})
    normal = base.hormones.PTH_normal_pM
    scenario = Scenario("osteoporosis-calibration", window_days, PTH_pM=((0.0, "osteoporosis"),),
                        output_every_days=window_days)

    def evaluate(values):
        members = [base.with_values(hormones={"PTH_osteoporosis_pM": float(v)}) for v in np.atleast_1d(values)]
        return _run_losses(case.derived(members, scenario), window_days)

    return _fit("PTH_osteoporosis_pM", "pM", evaluate, target_loss, normal, search_excess_pM, xtol_pM, method,
                per_round, base, "none", window_days,
                f"total bone area loss of {100 * target_loss:g} % over the first {window_days:g} d, no mechanics")


def calibrate_kappa(case: Case, kind: str = "micro", target_loss: float = 0.018,
                    window_days: float = HALF_YEAR, load_factor: float = 0.2, rtol: float = 1e-4,
                    method: str = "auto", per_round: int = 6, search_pM_per_day: Sequence[float] = (0.1, 1e7)
                    ) -> CalibrationResult:
    """Fit κ of the ``kind`` stimulus so that ``window_days`` at ``load_factor`` loads lose ``target_loss``
    of the total bone area of ``case``'s section, from its first member's parameters (docs/model.md §10.1:
    1.8 % in 6 months at 0.2 loads)."""
    coupled = [k.name for k in stimulus.COUPLED]
    if kind not in coupled:
        raise BadInput(f"kappa is calibrated for a stimulus with mechanical feedback ({', '.join(coupled)}), "
                       f"not {kind!r}")
    _check_target(target_loss, window_days)
    key = f"kappa_{kind}_pM_per_day"
    base = case.params.with_values(stimulus={"kind": kind})
    scenario = Scenario("disuse-calibration", window_days, load_factor=((0.0, load_factor),),
                        output_every_days=window_days)

    def evaluate(values):
        members = [base.with_values(stimulus={key: float(v)}) for v in np.atleast_1d(values)]
        return _run_losses(case.derived(members, scenario), window_days)

    return _fit(key, "pM/day", evaluate, target_loss, 0.0, tuple(search_pM_per_day), 0.0, method, per_round,
                base, kind, window_days,
                f"total bone area loss of {100 * target_loss:g} % after {window_days:g} d at {load_factor:g} x loads",
                relative_tol=rtol)


def calibrate_drug(case: Case, drug: str, target_gain: float = 0.03, years_before: float = 20.0,
                   years_on: int = 3, rtol: float = 1e-3, method: str = "auto", per_round: int = 6,
                   search: Sequence[float] | None = None) -> CalibrationResult:
    """Fit the ``drug``'s ``member_key`` parameter (denosumab: the accessibility χ; zoledronate: E_max) so that
    ``years_on`` years of its labelled regimen (the registry's reference dose and interval), after
    ``years_before`` years of osteoporosis, leave the total bone area ``target_gain`` above the untreated arm
    (docs/treatments.md §8: +3 % for both, whose total hip gains against placebo at 3 years are the same). The
    untreated arm (the parameter at 0) runs in the same ensemble as every candidate.

    Args:
        case: the geometry, the cap on its initial fbm and the parameters (its first member: the preset and its
            mechanical feedback, kept as they are).
        drug: a drug of the registry with a ``member_key``.
        target_gain: treated over untreated bone area, minus 1, ``years_on`` years after the first dose.
        years_before, years_on: osteoporosis before treatment [year]; years of treatment (whole years).
        rtol: relative bracket width at which to stop.
        method, per_round: as :func:`calibrate_pth`.
        search: the range of the parameter searched (default the drug's ``member_range``).
    """
    fitted = sorted(name for name, d in DRUGS.items() if d.member_key)
    if drug not in fitted:
        raise BadInput(f"no calibration for drug {drug!r}; use one of {fitted}")
    if not (0 < target_gain < 1):
        raise BadInput(f"target gain must be a fraction in (0, 1), got {target_gain!r} (3 % is 0.03)")
    if not (isinstance(years_on, int) and years_on >= 1 and years_before >= 0):
        raise BadInput(f"years_on = {years_on!r} must be a whole number of years >= 1 and years_before >= 0")
    d = DRUGS[drug]
    start, end = years_before * YEAR, (years_before + years_on) * YEAR
    doses = math.ceil(years_on * YEAR / d.reference_interval_days - 1e-9)    # every dose before the end
    scenario = Scenario(f"{drug}-calibration", end, PTH_pM=((0.0, "osteoporosis"),), output_every_days=end,
                        treatments=(Treatment(drug, d.reference_dose_mg, d.reference_interval_days,
                                              first_dose_day=start, doses=doses),))

    def evaluate(values):
        values = [0.0, *map(float, np.atleast_1d(values))]
        members = [case.params.with_values(drugs={d.member_key: c}) for c in values]
        area = Simulation(case.derived(members, scenario)).run().area_at(end)
        return area[1:] / area[0] - 1.0

    search = d.member_range if search is None else search
    return _fit(d.member_key, "-", evaluate, target_gain, 0.0, tuple(search), 0.0, method, per_round, case.params,
                case.params.stimulus.kind, end - start,
                f"total bone area {100 * target_gain:g} % above the untreated arm after {years_on} years of "
                f"{drug} {d.reference_dose_mg:g} mg every {d.reference_interval_days:g} days ({doses} doses), from "
                f"year {years_before:g} of osteoporosis", relative_tol=rtol)


def _check_target(target_loss, window_days):
    if not (0 < target_loss < 1):
        raise BadInput(f"target loss must be a fraction in (0, 1), got {target_loss!r} (1 %/yr is 0.01)")
    if not window_days > 0:
        raise BadInput(f"calibration window must be a positive number of days, got {window_days!r}")


def resolve_method(method: str) -> str:
    """``"auto"`` -> ``"batched"`` on CUDA, ``"sequential"`` otherwise; other names unchanged."""
    if method != "auto":
        return method
    from . import runtime
    return "batched" if runtime.is_initialised() and runtime.current().arch == "cuda" else "sequential"


def _fit(name, unit, evaluate, target, offset, search, xtol, method, per_round, base, stimulus_kind, window,
         description, relative_tol=0.0) -> CalibrationResult:
    t0 = time.perf_counter()
    lo, hi = search
    method = resolve_method(method)
    if method == "batched":
        # First round log-spaced over the whole search range, later rounds uniform inside the bracket.
        cands = offset + np.geomspace(lo, hi, 12)
        x, rounds, hist = batched_root(evaluate, target, cands, xtol=xtol, rtol=relative_tol, per_round=per_round)
        evaluations = len(hist)
    elif method == "sequential":
        x, evaluations, hist = _sequential_root(lambda v: float(evaluate([v])[0]), target, offset + lo, offset + hi,
                                                xtol, relative_tol)
        rounds = evaluations
    else:
        raise BadInput(f"unknown calibration method {method!r}; use 'auto', 'batched' or 'sequential'")
    achieved = float(evaluate([x])[0])
    return CalibrationResult(quantity=name, unit=unit, fitted=float(x), target=target, achieved=achieved,
                             target_description=description, preset=base.preset,
                             preset_note=PRESET_NOTES.get(base.preset, ""), stimulus=stimulus_kind,
                             window_days=window, tolerance=float(max(xtol, relative_tol * abs(x))), method=method,
                             rounds=rounds, evaluations=evaluations + 1, wall_s=time.perf_counter() - t0,
                             history=[list(h) for h in hist])


def lambda_study(case: Case, lambdas: Sequence[float] = (0.0, 0.5, 1.0, 2.0, 5.0),
                 kind: str = "micro", disuse_days: float = HALF_YEAR, reload_days: float = HALF_YEAR,
                 load_factor: float = 0.2) -> dict:
    """Gain of total bone area of ``case``'s section over ``reload_days`` of reloading after ``disuse_days`` at
    reduced loads, for each λ, all in one ensemble from its first member's parameters (paper §2.7 "Calibration
    of mechanobiological feedback")."""
    from .scenarios import disuse
    params = case.params
    base = params.with_values(stimulus={"kind": kind})
    members = [base.with_values(stimulus={"lambda_": float(lam)}) for lam in lambdas]
    scen = disuse(disuse_days, reload_days, load_factor)
    t0 = time.perf_counter()
    rec = Simulation(case.derived(members, scen, labels=[f"lambda={lam:g}" for lam in lambdas])).run(extra_times=[disuse_days])
    a0 = rec.bone_area_mm2[:, 0]
    a_dis = rec.area_at(disuse_days)
    a_end = rec.area_at(disuse_days + reload_days)
    return {"lambda": list(map(float, lambdas)), "stimulus": kind, "preset": params.preset,
            "preset_note": PRESET_NOTES.get(params.preset, ""),
            "kappa_pM_per_day": base.stimulus.kappa_pM_per_day,
            "loss_at_end_of_disuse": (1 - a_dis / a0).tolist(),
            "gain_after_reloading": ((a_end - a_dis) / a0).tolist(),
            "times_day": rec.times_day.tolist(), "relative_area": (rec.bone_area_mm2 / a0[:, None]).tolist(),
            "wall_s": time.perf_counter() - t0}

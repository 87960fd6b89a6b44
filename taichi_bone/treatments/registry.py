"""The drug registry: each drug's PK (solved on the host, independent of the bone) and the named term of the
cell model its PD acts on (docs/treatments.md). One entry per drug in :data:`DRUGS`; a scenario's treatments
become a :class:`Course`: the serum concentration of every drug and the value of every PD slot, piecewise
constant between PK knots, that the simulation writes into the packed parameter rows (docs/model.md §2).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import BadInput
from ..params import DENOSUMAB_ACCESSIBILITY_PUBLISHED, ModelParams
from ..timeline import to_day, to_ticks
from . import denosumab, zoledronate


@dataclass(frozen=True)
class Slot:
    """A term of the cell model a drug acts on (a field of the packed row ``taichi_bone.cells.PACK_FIELDS``).

    Attributes:
        name: the packed field.
        neutral: its value without drug (0 for a sum, 1 for a product).
        combine: ``"sum"`` or ``"product"``: how two drugs acting on it combine.
        summary: where it enters.
    """

    name: str
    neutral: float
    combine: str
    summary: str


#: the PD slots of the cell model (docs/model.md §2, §3)
SLOTS: dict[str, Slot] = {
    "rankl_sink": Slot("rankl_sink", 0.0, "sum",
                       "one more RANKL competitor in the binding denominator, 1 + K_OPG·OPG + K_RANK·RANK + s"),
    "oca_apoptosis_factor": Slot("oca_apoptosis_factor", 1.0, "product",
                                 "factor on the osteoclast apoptosis rate A_OCa"),
}


#: a drug's effect (slot value minus its neutral value) below which, after its last dose, it is set to none: 1e-6 is
#: 1e-7 of the drug-free RANKL binding denominator (≥ 4.6) and 1e-6 of the osteoclast apoptosis rate
EFFECT_FLOOR = 1e-6


@dataclass(frozen=True)
class Drug:
    """One drug of the registry.

    Attributes:
        name: its name in scenarios.
        summary: one line (model and source).
        slot: the :data:`SLOTS` entry its PD acts on.
        knot_days: spacing of the PK knots [day] (the slot is constant between knots; docs/treatments.md §4); with
            ``knot_change`` the largest spacing.
        pk_step_days: largest step of the host PK grid [day].
        serum: ``serum(dose_days, dose_mg, body_weight_kg, grid_day) -> (G,)`` serum concentration [ng/mL] of every
            dose of the drug in a scenario, its courses together (``dose_days`` sorted, ``dose_mg`` one per dose).
        effect: ``effect(dose_days, dose_mg, body_weight_kg, grid_day, serum) -> (G,)`` the slot's value per unit
            of ``member_key``, from the same doses and that serum.
        reference_dose_mg, reference_interval_days: the labelled regimen (docs and scenarios).
        member_key: the ``[drugs]`` parameter (:class:`~taichi_bone.params.DrugParams`) that is the member's
            factor on the effect (denosumab: the accessibility χ; zoledronate: E_max), fitted by ``taichi-bone
            calibrate DRUG``; for a product slot it scales the effect's distance from 1; None: 1, no calibration.
        member_range: the range of ``member_key`` the calibration searches.
        knot_change: a piecewise *linear* slot (a RANKL sink only: the cell kernel ramps it within its steps) on
            :func:`linear_knots`: the chords between knots stay within ``knot_change`` of ``1 + slot`` (a member
            whose ``member_key`` is ``knot_member_scale``), knots at most ``knot_days`` apart [-]; None: piecewise
            constant, a knot every ``knot_days``.
        knot_member_scale: the value of ``member_key`` the linear knots are placed for (denosumab: the published χ,
            above the fitted one, so that the knots are fine enough for every member of an ensemble).
    """

    name: str
    summary: str
    slot: str
    knot_days: float
    pk_step_days: float
    serum: Callable
    effect: Callable
    reference_dose_mg: float
    reference_interval_days: float
    member_key: str | None = None
    member_range: tuple[float, float] = (1e-6, 10.0)
    knot_change: float | None = None
    knot_member_scale: float = 1.0


#: denosumab's piecewise linear sink: the largest distance of its chords from 1 + sink, relative, and the longest
#: knot interval [day], by convergence (docs/treatments.md §4)
DENOSUMAB_KNOT_CHANGE = 0.05
DENOSUMAB_MAX_KNOT_DAYS = 30.0

#: the drugs, by name (teriparatide is out of scope: docs/treatments.md §5)
DRUGS: dict[str, Drug] = {
    "denosumab": Drug(
        "denosumab", "anti-RANKL antibody, s.c.: depot + linear and Michaelis-Menten elimination, RANKL sink "
        "(Martínez-Reina & Pivonka 2019)", "rankl_sink", knot_days=DENOSUMAB_MAX_KNOT_DAYS,
        pk_step_days=denosumab.PK_STEP_DAYS, serum=denosumab.serum_ng_per_mL,
        effect=lambda days, mg, bw, grid, c: denosumab.rankl_sink(c, 1.0),
        reference_dose_mg=60.0, reference_interval_days=182.5,
        member_key="denosumab_accessibility", member_range=(1e-5, 0.5), knot_change=DENOSUMAB_KNOT_CHANGE,
        knot_member_scale=DENOSUMAB_ACCESSIBILITY_PUBLISHED),
    "zoledronate": Drug(
        "zoledronate", "bisphosphonate, i.v.: plasma + skeletal depot, osteoclast apoptosis up (label PK; PD [A])",
        "oca_apoptosis_factor", knot_days=30.0, pk_step_days=0.25,
        serum=zoledronate.serum_ng_per_mL,
        effect=lambda days, mg, bw, grid, c: zoledronate.oca_apoptosis_factor(
            zoledronate.bone_bound_mg(days, mg, grid), 1.0),
        reference_dose_mg=5.0, reference_interval_days=365.0,
        member_key="zoledronate_max_effect", member_range=(1e-4, 10.0)),
}


def register(drug: Drug) -> None:
    """Add a drug, as an entry of :data:`DRUGS` would (before the output registry is imported, which declares a
    serum series per drug): scenarios, ``config --show``, the PK course and the results file take it."""
    if drug.name in DRUGS or drug.slot not in SLOTS:
        raise BadInput(f"drug {drug.name!r} is already registered or acts on no known slot ({sorted(SLOTS)}); give "
                       "it another name or one of those slots")
    DRUGS[drug.name] = drug


def get(name: str) -> Drug:
    """The registry entry of ``name``; an unknown name raises :class:`BadInput` with the closest names."""
    if isinstance(name, str) and name in DRUGS:
        return DRUGS[name]
    import difflib
    near = difflib.get_close_matches(str(name), sorted(DRUGS), n=1, cutoff=0.5)
    hint = f"did you mean {near[0]!r}?" if near else f"use one of {sorted(DRUGS)}."
    raise BadInput(f"unknown drug {name!r}; {hint}")


@dataclass(frozen=True)
class Course:
    """The treatments of one scenario, solved: serum concentrations on the PK grid and the drugs' effects per knot.

    Attributes:
        grid_day: ``(G,)`` the host PK grid [day] (every dose day and knot on it).
        serum_ng_per_mL: ``{drug: (G,)}`` serum concentration of every registered drug (0 where not given).
        knots_day: ``(N,)`` sorted knot times [day] where some effect changes; the effects are constant (or
            linear) on ``[knots[k], knots[k+1])``.
        effects: ``{drug: (N,)}`` each drug given: the mean of its effect over each knot interval, or for a drug
            with ``knot_change`` its value at each knot (per unit of the drug's ``member_key``).
        rates: ``{drug: (N,)}`` each drug with ``knot_change``: the slope of its effect on each knot interval
            [1/day] (the effect is ``effects[k] + rates[k]·(t − knots[k])`` there).
    """

    grid_day: np.ndarray
    serum_ng_per_mL: dict
    knots_day: np.ndarray
    effects: dict
    rates: dict = field(default_factory=dict)

    def _interval(self, t_day: float) -> int:
        """The knot interval holding ``t_day`` (its knot's index; −1 before the first), times compared in ticks."""
        return int(np.searchsorted(to_ticks(self.knots_day), to_ticks(t_day), side="right")) - 1

    def slots_at(self, t_day: float, params=None) -> dict[str, float]:
        """``{slot: value}`` on the knot interval holding ``t_day`` for a member with ``params``
        (:class:`~taichi_bone.params.ModelParams`; None: the paper preset's constants), neutral values before the
        first knot."""
        out = {name: s.neutral for name, s in SLOTS.items()}
        k = self._interval(t_day)
        if k < 0:
            return out
        for name, v in self.effects.items():
            drug = DRUGS[name]
            value = float(v[k])
            if name in self.rates:          # piecewise linear
                value += float(self.rates[name][k]) * (t_day - float(self.knots_day[k]))
            if SLOTS[drug.slot].combine == "sum":
                out[drug.slot] += _scale(drug, params) * value
            else:
                out[drug.slot] *= 1.0 + _scale(drug, params) * (value - 1.0)
        return out

    def rates_at(self, t_day: float, params=None) -> dict[str, float]:
        """``{slot: d(value)/dt}`` [1/day] of the piecewise linear slots on the knot interval holding ``t_day``
        (0 before the first knot and for piecewise constant ones), for a member with ``params`` as
        :meth:`slots_at`."""
        out = {name: 0.0 for name in SLOTS}
        k = self._interval(t_day)
        if k >= 0:
            for name, r in self.rates.items():
                out[DRUGS[name].slot] += _scale(DRUGS[name], params) * float(r[k])
        return out

    def serum_at(self, drug: str, t_day: float) -> float:
        """Serum concentration of ``drug`` at ``t_day`` [ng/mL] (linear between grid points; 0 before any dose)."""
        g = self.grid_day
        if g.size == 0 or t_day < g[0]:
            return 0.0
        return float(np.interp(t_day, g, self.serum_ng_per_mL[drug]))


def check_one_patient(treatments: Sequence) -> None:
    """Raise :class:`BadInput` if two courses of one drug give different body weights: a scenario is one patient,
    and a drug's PK is solved for all its doses together."""
    for name in dict.fromkeys(tr.drug for tr in treatments):
        weights = sorted({tr.body_weight_kg for tr in treatments if tr.drug == name})
        if len(weights) > 1:
            raise BadInput(f"the courses of {name} give body weights {weights} kg; give every course of one drug "
                           "the same body_weight_kg (a scenario is one patient)")


def _doses_by_drug(treatments: Sequence) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """``{drug: (dose days (D,) sorted, dose (D,) [mg], body weight [kg])}``: every course of a drug together, in
    order of first mention, since a drug's PK and its effect depend on all its doses."""
    out = {}
    for name in dict.fromkeys(tr.drug for tr in treatments):
        mine = [tr for tr in treatments if tr.drug == name]
        days = np.concatenate([np.asarray(tr.dose_days(), dtype=np.float64) for tr in mine])
        mg = np.concatenate([np.full(tr.n_doses, float(tr.dose_mg)) for tr in mine])
        order = np.argsort(days, kind="stable")
        out[name] = (days[order], mg[order], mine[0].body_weight_kg)
    return out


def _knot_days(days: np.ndarray, duration_days: float) -> np.ndarray:
    """The distinct knot days before the end, each on its tick (:mod:`taichi_bone.timeline`)."""
    ticks = np.unique(to_ticks(days))
    return to_day(ticks[ticks < to_ticks(duration_days)])


def _scale(drug: Drug, params) -> float:
    # the member's factor on the effect (denosumab: its χ; zoledronate: its E_max), the paper preset's without params
    return 1.0 if drug.member_key is None else getattr((params or ModelParams()).drugs, drug.member_key)


def _grid(points: Sequence[np.ndarray], start: float, end: float, step: float) -> np.ndarray:
    n = max(1, math.ceil((end - start) / step - 1e-12))
    regular = start + (end - start) * np.arange(n + 1) / n
    g = np.unique(np.round(np.concatenate([regular, *points]), 9))
    return g[(g >= start - 1e-9) & (g <= end + 1e-9)]


def linear_knots(grid_day: np.ndarray, q: np.ndarray, fixed_day: np.ndarray, change: float,
                 max_days: float) -> np.ndarray:
    """Knots of a piecewise linear effect: from each knot the next is the farthest PK grid point (at most
    ``max_days`` on, never past a fixed knot) whose chord stays within ``change·q`` of ``q`` at every grid point in
    between, so that the chords follow the fast rise after a dose closely and the slow decline in long steps.

    Args:
        grid_day: ``(G,)`` the PK grid [day], every fixed knot on it.
        q: ``(G,)`` the effect on the grid as ``1 + slot`` (> 0).
        fixed_day: ``(F,)`` sorted knots that stay (the dose days; the first one starts the walk).
        change: the largest distance of a chord from ``q``, relative to ``q`` [-].
        max_days: the longest knot interval [day].

    Returns:
        ``(N,)`` every knot, the fixed ones among them, sorted.
    """
    g = grid_day
    fixed = np.searchsorted(g, np.asarray(fixed_day) - 1e-9)
    stops = np.r_[fixed, g.size - 1]

    def fits(i, j):
        chord = q[i] + (q[j] - q[i]) * (g[i:j + 1] - g[i]) / (g[j] - g[i])
        return bool(np.all(np.abs(chord - q[i:j + 1]) <= change * q[i:j + 1]))
    knots = []
    for a, b in zip(stops[:-1], stops[1:]):
        i = int(a)
        while i < b:
            knots.append(i)
            top = min(int(b), int(np.searchsorted(g, g[i] + max_days + 1e-9, side="right")) - 1)
            lo, hi = i + 1, max(top, i + 1)           # the farthest end that fits, by bisection (lo always fits)
            while lo < hi:
                mid = (lo + hi + 1) // 2
                if fits(i, mid):
                    lo = mid
                else:
                    hi = mid - 1
            i = lo
    return g[np.asarray(knots, dtype=np.int64)]


def linear_projection(grid_day: np.ndarray, v: np.ndarray, nodes: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    """The values at ``grid_day[nodes]`` of the continuous piecewise linear function nearest to ``v`` in the L² sense,
    with the ``pinned`` nodes held at ``v`` (the projection onto the hat functions of the other nodes: ``M·x = b``,
    ``M`` the tridiagonal mass matrix, ``b_i = ∫ φ_i v`` with ``v`` linear between grid points, both exact). The residual is
    orthogonal to every free hat, so the linear function keeps the integrals of ``v`` around every free node: no
    bias where ``v`` is curved, as chords through the values at the knots would have; the pinned nodes (the dose
    days, where ``v`` has a kink, and the end) keep the slot from over- or undershooting there (a sink below 0 at a first
    dose).

    Args:
        grid_day: ``(G,)`` the PK grid [day].
        v: ``(G,)`` the effect on it.
        nodes: ``(N + 1,)`` increasing grid indices of the knots and the grid's end.
        pinned: ``(N + 1,)`` bool, the nodes held at ``v``.

    Returns:
        ``(N + 1,)`` the nodal values; a free node that would fall below the least of ``v`` is pinned as well.
    """
    g, n = grid_day, nodes.size
    h = np.diff(g[nodes])
    # each grid step's interval k and its ends' weights in the hat of node k + 1 (1 - that: node k)
    k = np.searchsorted(nodes, np.arange(g.size - 1), side="right") - 1
    wl = (g[:-1] - g[nodes[k]]) / h[k]
    wr = (g[1:] - g[nodes[k]]) / h[k]
    dg = np.diff(g)
    b = np.zeros(n)
    # ∫ of a product of two linear functions over a step, exactly: dg/6·(2a₀b₀ + a₀b₁ + a₁b₀ + 2a₁b₁)
    def step_integral(a0, a1):
        return dg / 6.0 * (2.0 * a0 * v[:-1] + a0 * v[1:] + a1 * v[:-1] + 2.0 * a1 * v[1:])
    np.add.at(b, k, step_integral(1.0 - wl, 1.0 - wr))
    np.add.at(b, k + 1, step_integral(wl, wr))
    pinned = np.asarray(pinned, dtype=bool).copy()
    while True:
        x = _solve_pinned(h, b, v[nodes], pinned)
        low = ~pinned & (x < v.min())       # a washed-out tail's projection dips below the curve's least value
        if not low.any():                   # (a sink below 0): pin those nodes too and solve again
            return x
        pinned |= low


def _solve_pinned(h: np.ndarray, b: np.ndarray, at: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    # the mass matrix system of linear_projection with the pinned nodes held at `at`, by the Thomas algorithm
    # (diagonally dominant) on Python floats
    n = b.size
    b = b.copy()
    diag = (np.r_[h, 0.0] + np.r_[0.0, h]) / 3.0
    lower, upper = np.r_[0.0, h / 6.0], np.r_[h / 6.0, 0.0]
    for i in np.flatnonzero(pinned):           # a pinned node: x_i = its value, its couplings moved to the right side
        val = at[i]
        if i + 1 < n:
            b[i + 1] -= lower[i + 1] * val
            lower[i + 1] = 0.0
        if i > 0:
            b[i - 1] -= upper[i - 1] * val
            upper[i - 1] = 0.0
        diag[i], lower[i], upper[i], b[i] = 1.0, 0.0, 0.0, val
    d, lo, up, rhs = diag.tolist(), lower.tolist(), upper.tolist(), b.tolist()
    for i in range(1, n):
        m = lo[i] / d[i - 1]
        d[i] -= m * up[i - 1]
        rhs[i] -= m * rhs[i - 1]
    x = [0.0] * n
    x[-1] = rhs[-1] / d[-1]
    for i in range(n - 2, -1, -1):
        x[i] = (rhs[i] - up[i] * x[i + 1]) / d[i]
    return np.asarray(x)


def course(treatments: Sequence, duration_days: float, knot_scale: float = 1.0) -> Course:
    """Solve the PK of ``treatments`` (:class:`~taichi_bone.treatments.Treatment`) over ``[0, duration_days]``
    and give every PD slot on its knots: the mean over each knot interval of a piecewise constant slot, the values
    at the knots and the slopes between them of a piecewise linear one.

    Knots: every dose day and every ``knot_scale·knot_days`` of the drug from its first dose to the end; for a drug
    with ``knot_change`` instead its :func:`linear_knots` at ``knot_scale·knot_change`` and
    ``knot_scale·knot_days``, on which its effect is linear between its values at the knots.

    Args:
        treatments: the scenario's treatments (may be empty).
        duration_days: the scenario's length [day].
        knot_scale: factor on every drug's ``knot_days`` and ``knot_change`` (the convergence test halves it).

    Returns:
        The :class:`Course`.
    """
    if not (math.isfinite(knot_scale) and knot_scale > 0):
        raise BadInput(f"knot_scale = {knot_scale!r} must be a positive number.")
    empty = {name: np.zeros(0) for name in DRUGS}
    if not treatments:
        return Course(np.zeros(0), empty, np.zeros(0), {})
    check_one_patient(treatments)
    doses = _doses_by_drug(treatments)
    knots = []
    for name, (dose_days, _, _) in doses.items():
        drug = get(name)
        if drug.knot_change is not None and drug.slot != "rankl_sink":
            raise BadInput(f"drug {drug.name!r}: only a RANKL sink can be piecewise linear (knot_change); give "
                           f"knot_change=None for its slot {drug.slot!r}.")
        step = drug.knot_days * knot_scale
        n = max(0, math.ceil((duration_days - dose_days[0]) / step - 1e-9))
        regular = dose_days[0] + step * np.arange(n) if drug.knot_change is None else []
        knots += [regular, dose_days]
    knots = _knot_days(np.concatenate(knots), duration_days)
    start = float(knots[0])
    step = min(DRUGS[name].pk_step_days for name in doses)
    grid = _grid([knots], start, duration_days, step)
    serum = {name: np.zeros(grid.size) for name in DRUGS}
    effect = {}
    for name, (dose_days, dose_mg, bw) in doses.items():
        serum[name] = DRUGS[name].serum(dose_days, dose_mg, bw, grid)
        effect[name] = DRUGS[name].effect(dose_days, dose_mg, bw, grid, serum[name])
    linear = [name for name in effect if DRUGS[name].knot_change is not None]
    for name in linear:
        drug = DRUGS[name]
        dose_days = np.unique(doses[name][0])
        q = 1.0 + drug.knot_member_scale * effect[name]
        knots = np.r_[knots, linear_knots(grid, q, dose_days, drug.knot_change * knot_scale,
                                          drug.knot_days * knot_scale)]
    if linear:
        knots = _knot_days(knots, duration_days)
    # the mean of each effect over each knot interval, by the trapezoid rule on the PK grid
    edges = np.searchsorted(grid, np.r_[knots, duration_days] - 1e-9)
    means, rates = {}, {}
    for name, v in effect.items():
        if name in linear:        # its values at the knots and the slopes between them
            pinned = np.isin(np.round(grid[edges], 9), np.round(doses[name][0], 9))
            pinned[-1] = True           # the end: a washed-out tail's last chord would dip below the curve
            at = linear_projection(grid, v, edges, pinned)
            rates[name] = np.diff(at) / (grid[edges[1:]] - grid[edges[:-1]])
            m = at[:-1]
        else:
            # each interval summed on its own (a difference of running sums would round a washed-out tail to 0)
            pieces = 0.5 * (v[1:] + v[:-1]) * np.diff(grid)
            m = np.add.reduceat(pieces, edges[:-1]) / (grid[edges[1:]] - grid[edges[:-1]])
        # after the drug's last dose, once its effect has washed out below EFFECT_FLOOR it is none at all: the
        # knots of a long drug-free tail cost launches and change nothing
        neutral = SLOTS[DRUGS[name].slot].neutral
        last = doses[name][0][-1]
        out = (knots > last) & (np.abs(m - neutral) < EFFECT_FLOOR)
        if out.any():
            m[np.argmax(out):] = neutral
            if name in rates:
                rates[name][np.argmax(out):] = 0.0
        means[name] = m
    # a knot where no effect changes is no knot: a zero dose leaves the integrator's launches (and so every
    # result) exactly those of the untreated run
    vals = np.stack([means[name] for name in means] + [rates[name] for name in rates])
    neutral = [SLOTS[DRUGS[name].slot].neutral for name in means] + [0.0] * len(rates)
    prev = np.c_[neutral, vals[:, :-1]]
    keep = np.any(vals != prev, axis=0)
    return Course(grid, serum, knots[keep], {name: m[keep] for name, m in means.items()},
                  {name: r[keep] for name, r in rates.items()})

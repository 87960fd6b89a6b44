"""What varies in a study: a grid of values or a SALib sample (Sobol'/Saltelli, Morris, Latin hypercube).

A design knows nothing of the model: its factors are named (``section.key`` for model parameters) and each
is either

* ``values = [...]`` (grid designs: the Cartesian product over all factors),
* ``bounds = [lo, hi]`` with an optional ``dist`` (``unif`` default, ``triang`` with ``peak``, ``truncnorm``
  with ``mean`` and ``sd``) or ``dist = "norm"`` / ``"lognorm"`` with ``mean`` and ``sd``, or
* ``levels = [...]``: a discrete factor that a sampling design draws uniformly from its levels. SALib samples
  the index ``u`` in [0, L) and the run uses level ``floor(u)``; the Sobol' indices then belong to the
  discretised input. Used for ``numerics.dt_mech_day``: runs with the same level share one kernel launch
  sequence and batch together (docs/studies.md §Batching).

:meth:`Design.sample` gives the matrix SALib analyses (levels as their index ``u``) and :meth:`Design.values`
the value of every factor per run.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..errors import BadInput

METHODS = ("none", "grid", "saltelli", "sobol", "morris", "lhs")
DISTS = ("unif", "triang", "norm", "truncnorm", "lognorm")


@dataclass(frozen=True)
class Factor:
    """One varied input.

    Attributes:
        key: its name (``section.key`` for a model parameter).
        kind: ``"values"`` (grid), ``"bounds"`` (continuous) or ``"levels"`` (discrete, sampled by index).
        values: the grid values or the levels.
        dist: SALib distribution name for ``bounds`` factors.
        dist_args: the SALib ``bounds`` entry of this factor (its meaning depends on ``dist``).
        lo, hi: the range the sampled values can take (±inf for ``norm``/``lognorm`` tails).
    """

    key: str
    kind: str
    values: tuple = ()
    dist: str = "unif"
    dist_args: tuple = ()
    lo: float = -math.inf
    hi: float = math.inf


def _number(key: str, name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BadInput(f"[vary] {key}: {name} must be a finite number, got {v!r}")
    return float(v)


def parse_factor(key: str, table) -> Factor:
    """One ``[vary]`` entry (``key = {bounds = [...]}``, ``{values = [...]}`` or ``{levels = [...]}``)."""
    if not isinstance(table, dict):
        raise BadInput(f"[vary] {key} must be a table such as {{ bounds = [lo, hi] }}, {{ values = [...] }} or "
                       f"{{ levels = [...] }}, got {table!r}")
    known = {"bounds", "values", "levels", "dist", "peak", "mean", "sd"}
    extra = sorted(set(table) - known)
    if extra:
        import difflib
        near = difflib.get_close_matches(extra[0], known, n=1)
        raise BadInput(f"[vary] {key}: unknown entry {extra[0]!r}"
                       + (f"; did you mean {near[0]!r}?" if near else f"; use one of {sorted(known)}"))
    kinds = [k for k in ("bounds", "values", "levels") if k in table]
    dist = table.get("dist", "unif")
    if dist not in DISTS:
        raise BadInput(f"[vary] {key}: unknown dist {dist!r}; use one of {', '.join(DISTS)}")
    if dist in ("norm", "lognorm"):
        if kinds:
            raise BadInput(f"[vary] {key}: dist = {dist!r} takes mean and sd, not {kinds[0]}")
        mean, sd = _number(key, "mean", table.get("mean")), _number(key, "sd", table.get("sd"))
        if sd <= 0:
            raise BadInput(f"[vary] {key}: sd must be > 0, got {sd}")
        lo = 0.0 if dist == "lognorm" else -math.inf
        return Factor(key, "bounds", dist=dist, dist_args=(mean, sd), lo=lo)
    if len(kinds) != 1:
        raise BadInput(f"[vary] {key}: give exactly one of bounds, values or levels")
    kind = kinds[0]
    seq = table[kind]
    if not isinstance(seq, list) or not seq:
        raise BadInput(f"[vary] {key}: {kind} must be a non-empty list, got {seq!r}")
    if kind == "bounds":
        if len(seq) != 2:
            raise BadInput(f"[vary] {key}: bounds must be [lo, hi], got {seq!r}")
        lo, hi = (_number(key, "bounds", v) for v in seq)
        if not lo < hi:
            raise BadInput(f"[vary] {key}: bounds [{lo:g}, {hi:g}] are in the wrong order or equal; write "
                           f"[lower, upper] with lower < upper")
        if dist == "triang":
            peak = _number(key, "peak", table.get("peak", 0.5))
            if not 0.0 <= peak <= 1.0:
                raise BadInput(f"[vary] {key}: peak is the mode's position as a fraction of [lo, hi]; give 0..1")
            return Factor(key, kind, dist=dist, dist_args=(lo, hi, peak), lo=lo, hi=hi)
        if dist == "truncnorm":
            mean, sd = _number(key, "mean", table.get("mean")), _number(key, "sd", table.get("sd"))
            if sd <= 0:
                raise BadInput(f"[vary] {key}: sd must be > 0, got {sd}")
            return Factor(key, kind, dist=dist, dist_args=(lo, hi, mean, sd), lo=lo, hi=hi)
        return Factor(key, kind, dist="unif", dist_args=(lo, hi), lo=lo, hi=hi)
    if dist != "unif":
        raise BadInput(f"[vary] {key}: dist applies to bounds, not to {kind}")
    if len(set(map(repr, seq))) != len(seq):
        raise BadInput(f"[vary] {key}: {kind} repeat a value; list each once")
    return Factor(key, kind, values=tuple(seq))


@dataclass(frozen=True)
class Design:
    """A study design over ``factors``.

    Attributes:
        method: ``none`` (the base case only), ``grid``, ``saltelli`` (alias ``sobol``), ``morris`` or ``lhs``.
        factors: the varied inputs, in the order of the sample matrix's columns.
        N: base sample size (Saltelli: runs = N·(2D+2) with second order, N·(D+2) without; Morris: the number
            of trajectories, runs = N·(D+1); LHS: runs = N).
        seed: seed of the sample.
        second_order: Saltelli with second-order indices.
        num_levels: Morris grid levels.
    """

    method: str
    factors: tuple = ()
    N: int = 0
    seed: int = 0
    second_order: bool = True
    num_levels: int = 4

    def __post_init__(self):
        if self.method not in METHODS:
            import difflib
            near = difflib.get_close_matches(str(self.method), METHODS, n=1)
            raise BadInput(f"unknown design method {self.method!r}"
                           + (f"; did you mean {near[0]!r}?" if near else f"; use one of {', '.join(METHODS)}"))
        grid = self.method in ("none", "grid")
        for f in self.factors:
            if grid and f.kind != "values":
                raise BadInput(f"[vary] {f.key}: a {self.method} design takes values = [...]; bounds and levels are "
                               "for saltelli, morris and lhs designs")
            if not grid and f.kind == "values":
                raise BadInput(f"[vary] {f.key}: a {self.method} design samples bounds = [lo, hi] or levels = "
                               "[...]; values = [...] is for grid designs")
        if self.method == "none" and self.factors:
            raise BadInput("design method 'none' runs the base case only; remove [vary] or choose a design method")
        if self.method == "grid" and not self.factors:
            raise BadInput("a grid design needs at least one [vary] entry with values = [...]")
        if grid:
            return
        D = len(self.factors)
        if D < 1:
            raise BadInput(f"a {self.method} design needs at least one [vary] entry with bounds or levels")
        if isinstance(self.N, bool) or not isinstance(self.N, int) or self.N < 1:
            raise BadInput(f"design.N must be a positive integer, got {self.N!r}")
        if self.method in ("saltelli", "sobol") and self.N & (self.N - 1):
            lo = 1 << (self.N.bit_length() - 1)
            raise BadInput(f"design.N = {self.N} is not a power of 2, which the Sobol' sequence of a Saltelli "
                           f"design needs; use {lo} or {2 * lo}")
        if self.method in ("saltelli", "sobol") and D < 2:
            raise BadInput("a Saltelli design needs at least two varied parameters; use a grid for one")
        if self.method == "morris":
            if self.N < 2:
                raise BadInput(f"a Morris design needs at least 2 trajectories (design.N), got {self.N}")
            if self.num_levels < 2 or self.num_levels % 2:
                raise BadInput(f"design.num_levels = {self.num_levels} must be an even number >= 2 for Morris")
        if self.method == "lhs" and self.N < 2:
            raise BadInput(f"a Latin hypercube needs design.N >= 2 runs, got {self.N}")

    @property
    def names(self) -> list[str]:
        return [f.key for f in self.factors]

    @property
    def salib(self) -> bool:
        """Whether the design is a SALib sample (then :mod:`.analyze` computes indices)."""
        return self.method in ("saltelli", "sobol", "morris", "lhs")

    def problem(self) -> dict:
        """The SALib problem: names, the bounds entry of each factor and its distribution."""
        bounds, dists = [], []
        for f in self.factors:
            if f.kind == "levels":
                bounds.append([0.0, float(len(f.values))])
                dists.append("unif")
            else:
                bounds.append(list(f.dist_args))
                dists.append(f.dist)
        return {"num_vars": len(self.factors), "names": self.names, "bounds": bounds, "dists": dists}

    def sample(self) -> np.ndarray:
        """The sample matrix (runs, D) in SALib's layout (a ``levels`` factor as its index u in [0, L));
        grid designs: the index of each factor's value."""
        if self.method == "none":
            return np.zeros((1, 0))
        if self.method == "grid":
            return np.array(list(itertools.product(*[range(len(f.values)) for f in self.factors])), dtype=float)
        pr = self.problem()
        try:
            if self.method in ("saltelli", "sobol"):
                from SALib.sample import sobol
                X = sobol.sample(pr, self.N, calc_second_order=self.second_order, seed=self.seed)
            elif self.method == "morris":
                from SALib.sample import morris
                X = morris.sample(pr, self.N, num_levels=self.num_levels, seed=self.seed)
            else:
                from SALib.sample import latin
                X = latin.sample(pr, self.N, seed=self.seed)
        except ValueError as exc:
            raise BadInput(f"SALib cannot build the {self.method} design: {exc}") from None
        return np.asarray(X, dtype=float)

    def values(self, X: np.ndarray) -> list[dict]:
        """The value of every factor for each row of the sample matrix ``X`` (runs, D)."""
        out = []
        for row in np.asarray(X):
            d = {}
            for f, u in zip(self.factors, row):
                if f.kind in ("levels", "values"):
                    d[f.key] = f.values[min(int(math.floor(u)), len(f.values) - 1)]
                else:
                    d[f.key] = float(u)
            out.append(d)
        return out

    def n_runs(self) -> int:
        """Rows of :meth:`sample` (without building it)."""
        D = len(self.factors)
        if self.method == "none":
            return 1
        if self.method == "grid":
            return math.prod(len(f.values) for f in self.factors)
        if self.method in ("saltelli", "sobol"):
            return self.N * (2 * D + 2 if self.second_order else D + 2)
        if self.method == "morris":
            return self.N * (D + 1)
        return self.N


def parse_design(table: dict | None, vary: dict | None) -> Design:
    """A :class:`Design` from the study file's ``[design]`` and ``[vary]`` tables."""
    table = dict(table or {})
    vary = dict(vary or {})
    known = {"method", "N", "seed", "second_order", "num_levels"}
    extra = sorted(set(table) - known)
    if extra:
        import difflib
        near = difflib.get_close_matches(extra[0], known, n=1)
        raise BadInput(f"unknown key {extra[0]!r} in [design]"
                       + (f"; did you mean {near[0]!r}?" if near else f"; valid keys: {', '.join(sorted(known))}"))
    method = table.get("method", "grid" if vary else "none")
    factors = tuple(parse_factor(k, v) for k, v in vary.items())
    seed = table.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BadInput(f"design.seed must be a non-negative integer, got {seed!r}")
    return Design(method=method, factors=factors, N=table.get("N", 0), seed=seed,
                  second_order=bool(table.get("second_order", True)), num_levels=table.get("num_levels", 4))

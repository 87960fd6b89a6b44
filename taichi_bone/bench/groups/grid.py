"""``grid``: the same 40-year scenario at 0.8, 0.4, 0.2 and 0.1 mm, warm, in this process (the cost per
RVE-year should stay flat; the integration steps per RVE-year are reported beside it)."""
from __future__ import annotations

import time

import numpy as np

from ...units import DAYS_PER_YEAR
from ..common import Context, osteoporosis_run
from ..registry import benchmark_group


def targets(g: dict, quick: bool) -> list:
    """The cost per RVE-year flat within 20 % over the grids."""
    return [{"target": "cost per RVE-year flat within 20 % from 0.8 to 0.1 mm", "value": 100 * g["spread"],
             "unit": "%", "met": bool(g["spread"] <= 0.2), "applies": not quick,
             "detail": "us per RVE-year " + " / ".join(f"{v:.2f}" for v in g["cost_us_per_rve_year"].values())
                       + "; integration steps per RVE-year " + " / ".join(
                           f"{v:.2f}" for v in g["steps_per_rve_year"].values())
                       + f" (spread {100 * g['steps_spread']:.1f} %); {g['statistic']}; spread of the minima "
                       f"{100 * g['spread_of_minima']:.1f} %, of the means {100 * g['spread_of_means']:.1f} %; "
                       f"runs per grid " + " / ".join(str(v) for v in g["runs_per_grid"].values())
                       + "; fixed cost per mechanics interval beyond the finest "
                       "grid's rate (estimate) " + " / ".join(
                           f"{v:.2f}" for v in g["fixed_ms_per_interval_estimate"].values()) + " ms"}]


#: rounds of the grid benchmark: each round runs every grid (interleaved, so that a slow spell of the host falls on
#: all grids alike) and every grid reports the median of all its runs
GRID_ROUNDS = 3
#: wall-time budget of one grid in one round [s]: a grid runs as many times as fit (at least once), so that a short
#: run (0.09 s at 0.8 mm) gets as many seconds of samples as a long one (4.3 s at 0.1 mm) rather than 3 samples that
#: a single stall of the host can spoil
GRID_ROUND_BUDGET_S = 1.0


@benchmark_group("grid", targets=targets)
def grid(ctx: Context) -> tuple[list, dict]:
    """The same scenario (40 years) on every grid; cost per RVE-year and integration steps per RVE-year.

    Every grid gets the same statistic: the median wall of its runs in ``GRID_ROUNDS`` rounds; each round runs every
    grid, smallest first, as many times as fit in ``GRID_ROUND_BUDGET_S`` (at least once). The minimum, the mean
    and every wall are kept in the JSON."""
    spacings = (0.8, 0.4) if ctx.quick else (0.8, 0.4, 0.2, 0.1)
    years = 0.5 if ctx.quick else 40.0
    rounds = 1 if ctx.quick else GRID_ROUNDS
    # warm-up: compile every kernel outside the timed runs, on the smallest and the largest grid (the mechanics
    # kernels compile a serial variant for small sections and a parallel one for large; SERIAL_MAX_NODES)
    for s in (spacings[0], spacings[-1]):
        osteoporosis_run(s, 10.0 / DAYS_PER_YEAR)
    reps = {s: [] for s in spacings}
    budget = 0.0 if ctx.quick else GRID_ROUND_BUDGET_S
    for _ in range(rounds):
        for s in spacings:
            t0 = time.perf_counter()
            reps[s].append(osteoporosis_run(s, years))
            while time.perf_counter() - t0 + reps[s][-1]["wall_s"] <= budget:   # another run still fits
                reps[s].append(osteoporosis_run(s, years))

    def spread_of(v: dict) -> float:
        return (max(v.values()) - min(v.values())) / min(v.values())

    rows, costs, steps, mins, means = [], {}, {}, {}, {}
    for s in spacings:
        walls = sorted(x["wall_s"] for x in reps[s])
        r = reps[s][0]
        rve_years = r["n_rve"] * years
        wall = float(np.median(walls))
        costs[s], mins[s], means[s] = wall / rve_years, walls[0] / rve_years, float(np.mean(walls)) / rve_years
        steps[s] = r["rve_steps"] / rve_years
        rows.append(ctx.row(f"osteoporosis {years:g} y at {s:g} mm",
                            n_rve=r["n_rve"], spacing_mm=s, dt_day=r["dt_day"], n_substeps=r["n_substeps"],
                            compile_s=0.0, run_s=wall, metric="cost per RVE-year", value=costs[s] * 1e6, unit="us",
                            note=f"{r['scheme']} rtol {r['rtol']:g}: {steps[s]:.2f} integration steps per RVE-year; "
                                 f"setup {r['setup_s']:.2f} s included; warm, median of {len(walls)} runs in "
                                 f"{rounds} interleaved rounds (min {mins[s] * 1e6:.2f} us, "
                                 f"mean {means[s] * 1e6:.2f} us); "
                                 f"loss {100 * r['loss']:.4f} %",
                            years=years, loss=r["loss"], active_fraction=r["active_fraction"],
                            steps_per_rve_year=steps[s], walls_s=[x["wall_s"] for x in reps[s]],
                            min_us_per_rve_year=mins[s] * 1e6, mean_us_per_rve_year=means[s] * 1e6,
                            ns_per_rve_step=wall / max(r["rve_steps"], 1) * 1e9))
    # what the finest grid's cost per RVE-year does not explain, per mechanics interval: an estimate of the fixed
    # cost of one interval (launches, mechanics, Python), assuming the finest grid amortises its own
    finest = costs[spacings[-1]]
    fixed = {str(s): (costs[s] - finest) * reps[s][0]["n_rve"] * years / max(reps[s][0]["mechanics_intervals"], 1)
             * 1e3 for s in spacings}
    return rows, {"cost_us_per_rve_year": {str(k): v * 1e6 for k, v in costs.items()}, "spread": spread_of(costs),
                  "fixed_ms_per_interval_estimate": fixed,
                  "statistic": f"median of all runs in {rounds} interleaved rounds of >= {budget:g} s per grid",
                  "runs_per_grid": {str(s): len(reps[s]) for s in spacings},
                  "spread_of_minima": spread_of(mins), "spread_of_means": spread_of(means),
                  "steps_per_rve_year": {str(k): v for k, v in steps.items()}, "steps_spread": spread_of(steps)}

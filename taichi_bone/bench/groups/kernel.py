"""``kernel``: the integrator kernels alone, launched through :class:`taichi_bone.integrators.CellIntegrator`:
RVE-substeps per second of the fixed-substep scheme (mprk22) and RVE-steps per second of the adaptive scheme
(ros4, the default) for 1e3 ... 1e6 RVEs."""
from __future__ import annotations

import time

import numpy as np

from ... import cells as C
from ... import params as P
from ...integrators import CellIntegrator
from ..common import Context, median, sync
from ..registry import benchmark_group


def kernel_inputs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n RVEs at their exact steady state for fbm spread over (0.05, 0.95) and one osteoporotic parameter row."""
    p = P.preset("paper")
    base = C.steady_state(np.linspace(0.05, 0.95, min(n, 1000)), p)
    state = np.ascontiguousarray(np.resize(base, (n, 5)))
    return state, C.pack_parameters(p, PTH_pM=p.hormones.PTH_osteoporosis_pM)[None, :]


def time_launches(integ: CellIntegrator, state0: np.ndarray, span: float, dt: float, repeats: int
                  ) -> tuple[list, int]:
    """Wall of ``repeats`` launches advancing every RVE by ``span`` days, and the RVE-steps of the last one."""
    times = []
    for _ in range(repeats):
        y = state0.copy()
        sync()
        t0 = time.perf_counter()
        integ.advance(y, 0.0, 0, span, dt, out=y)
        sync()
        times.append(time.perf_counter() - t0)
    return times, int(integ.last_steps.sum())


@benchmark_group("kernel")
def kernel(ctx: Context) -> tuple[list, dict]:
    """The integrator kernels alone: mprk22 (dt 0.25 d) RVE-substeps per second and ros4 (rtol 1e-6, the
    default) RVE-steps per second, for 1e3 ... 1e6 RVEs."""
    quick = ctx.quick
    sizes = (1000, 10000) if quick else (1000, 10000, 100000, 1000000)
    work = 2e5 if quick else 2e7                  # RVE-substeps per timed launch
    if ctx.env["arch"] == "cuda":
        work *= 20
    repeats = 1 if quick else 3
    dt = 0.25
    rows, out, out_ros = [], {}, {}
    for n in sizes:
        state, prm = kernel_inputs(n)
        integ = CellIntegrator(prm, "mprk22")
        nsteps = max(2, round(work / n))
        first, _ = time_launches(integ, state, nsteps * dt, dt, 1)
        time_launches(integ, state, nsteps * dt, dt, 2)       # warm-up (the first launches after a compile are slow)
        times, _ = time_launches(integ, state, nsteps * dt, dt, repeats)
        t = median(times)
        rate = n * nsteps / t
        out[n] = rate
        rows.append(ctx.row(f"advance mprk22, {n:.0e} RVEs x {nsteps} substeps", n_rve=n, dt_day=dt,
                            n_substeps=nsteps, run_s=t, metric="RVE-substeps/s", value=rate, unit="1/s",
                            note=f"median of {repeats}; {1e9 / rate:.1f} ns per RVE-substep; fbm in (0.05, 0.95)",
                            ns_per_rve_substep=1e9 / rate, times_s=times, first_launch_s=first[0], scheme="mprk22"))
    span = 10.0 if quick else 30.0       # the first month of osteoporotic PTH: ~20 steps per RVE
    for n in sizes:
        state, prm = kernel_inputs(n)
        integ = CellIntegrator(prm, "ros4", rtol=1e-6)
        reps = repeats if n * span <= 3e6 else 1
        time_launches(integ, state[: min(n, 20000)], span, dt, 3)   # warm-up
        times, nstep = time_launches(integ, state, span, dt, reps)
        t = median(times)
        rate = nstep / t
        out_ros[n] = rate
        rows.append(ctx.row(f"advance_adaptive ros4 rtol 1e-6, {n:.0e} RVEs x {span:g} d", n_rve=n,
                            n_substeps=round(nstep / n), run_s=t, metric="RVE-steps/s", value=rate, unit="1/s",
                            note=f"median of {reps}; {1e9 / rate:.1f} ns per RVE-step (accepted + rejected), "
                                 f"{nstep / n:.1f} steps per RVE; fbm in (0.05, 0.95)",
                            ns_per_rve_step=1e9 / rate, times_s=times, scheme="ros4", rve_steps=nstep))
    return rows, {"rve_substeps_per_s": {str(k): v for k, v in out.items()},
                  "ros4_rve_steps_per_s": {str(k): v for k, v in out_ros.items()},
                  "ns_at_largest": {"mprk22": 1e9 / out[sizes[-1]], "ros4": 1e9 / out_ros[sizes[-1]]}}

"""``peak``: the machine's float64 peak (NumPy matmul, Taichi FMA/div/exp/log throughput kernels) and each
kernel's distance from it, using the operation counts of :data:`FLOPS_PER_SUBSTEP` (mprk22) and
:data:`FLOPS_PER_ROS4_STEP` (docs/benchmarks.md)."""

import time

import numpy as np
import taichi as ti

from ..common import Context, median, sync
from ..registry import benchmark_group

#: Operations per RVE-substep of the default scheme (mprk22) for an RVE with 0 < fbm < 1, counted by hand in
#: ``kernels/cells.py`` (docs/benchmarks.md gives the line-by-line count): two ``prod_dest`` evaluations
#: (each 42 mul, 25 add/sub, 11 div, 2 log, 1 exp, ``sources`` and the beta dome included) and the two
#: Patankar stages (30 mul, 30 add, 10 div). Comparisons, min/max and the finiteness checks are not counted.
FLOPS_PER_SUBSTEP = {"mul": 114, "add": 80, "div": 32, "log": 4, "exp": 2}
#: Operations per accepted step of the adaptive scheme (ros4) for an RVE with 0 < fbm < 1, counted by hand in
#: ``kernels/cells.py`` (docs/benchmarks.md): ``rhs_and_jacobian`` at the new state (``prod_dest_sources``
#: 42/25/11/2/1, ``net_rate`` 5 mul 5 add, ``jacobian`` 91 mul, 35 add, 12 div, 2 log, 1 exp with the second
#: ``sources`` call), two stage ``rhs`` (each 47/30/11/2/1), the 5×5 LU with partial pivoting (40 mul, 30 add,
#: 5 div), four triangular solves (100 mul, 80 add), the stage combinations (97 mul, 85 add, 2 div) and the
#: error norm and step control (13 mul, 23 add, 9 div/sqrt). Comparisons, selects and pivot swaps not counted.
FLOPS_PER_ROS4_STEP = {"mul": 482, "add": 343, "div": 61, "log": 8, "exp": 4}


@ti.kernel
def fma_kernel(a: ti.types.ndarray(dtype=ti.f64, ndim=1), b: ti.f64, c: ti.f64, iters: ti.i32):
    """8 independent chains ``x ← x·b + c`` per element (16 flops per iteration); result stored back."""
    for i in range(a.shape[0]):
        x0 = a[i]
        x1 = x0 + 1.0
        x2 = x0 + 2.0
        x3 = x0 + 3.0
        x4 = x0 + 4.0
        x5 = x0 + 5.0
        x6 = x0 + 6.0
        x7 = x0 + 7.0
        for _ in range(iters):
            x0 = x0 * b + c
            x1 = x1 * b + c
            x2 = x2 * b + c
            x3 = x3 * b + c
            x4 = x4 * b + c
            x5 = x5 * b + c
            x6 = x6 * b + c
            x7 = x7 * b + c
        a[i] = x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7


@ti.kernel
def op_kernel(a: ti.types.ndarray(dtype=ti.f64, ndim=1), c: ti.f64, iters: ti.i32, op: ti.template()):
    """8 independent chains of one operation per element: op 0 ``x ← c/(x + c)``, 1 ``x ← exp(−x)``,
    2 ``x ← log(x + c)`` (each with one add or negation)."""
    for i in range(a.shape[0]):
        x = ti.Vector([a[i] + 0.125 * k for k in ti.static(range(8))], dt=ti.f64)
        for _ in range(iters):
            for k in ti.static(range(8)):
                if ti.static(op == 0):
                    x[k] = c / (x[k] + c)
                elif ti.static(op == 1):
                    x[k] = ti.exp(-x[k])
                else:
                    x[k] = ti.log(x[k] + c)
        acc = 0.0
        for k in ti.static(range(8)):
            acc += x[k]
        a[i] = acc


def fma_numpy(a, b: float, c: float, iters: int) -> np.ndarray:
    """NumPy float64 twin of :func:`fma_kernel`."""
    xs = [np.asarray(a, dtype=np.float64) + k for k in range(8)]
    for _ in range(iters):
        xs = [x * b + c for x in xs]
    return sum(xs[1:], xs[0])


def op_numpy(a, c: float, iters: int, op: int) -> np.ndarray:
    """NumPy float64 twin of :func:`op_kernel`."""
    xs = [np.asarray(a, dtype=np.float64) + k * 0.125 for k in range(8)]
    for _ in range(iters):
        if op == 0:
            xs = [c / (x + c) for x in xs]
        elif op == 1:
            xs = [np.exp(-x) for x in xs]
        else:
            xs = [np.log(x + c) for x in xs]
    return sum(xs[1:], xs[0])


def time_micro(fn, n: int, iters: int, repeats: int) -> float:
    """Median wall of ``repeats`` calls ``fn(a, iters)`` on n elements, after one call that compiles."""
    a0 = np.linspace(0.1, 0.9, n)
    times = []
    for _ in range(repeats + 1):     # the first launch compiles
        a = a0.copy()
        sync()
        t0 = time.perf_counter()
        fn(a, iters)
        sync()
        times.append(time.perf_counter() - t0)
    return median(times[1:])


@benchmark_group("peak")
def peak(ctx: Context) -> tuple[list, dict]:
    """Machine peak (NumPy matmul, Taichi throughput kernels) and the cell kernel's distance from it (the
    ``kernel`` group's rate at its largest size, when it ran before in the same report)."""
    quick = ctx.quick
    kernel_ns = ctx.summary.get("kernel", {}).get("ns_at_largest")
    rows, out = [], {}
    nmat = 512 if quick else 2048
    A = np.random.default_rng(0).standard_normal((nmat, nmat))
    A @ A
    ts = []
    for _ in range(2 if quick else 5):
        t0 = time.perf_counter()
        A @ A
        ts.append(time.perf_counter() - t0)
    gflops_mm = 2 * nmat ** 3 / median(ts) / 1e9
    rows.append(ctx.row(f"NumPy float64 matmul {nmat}x{nmat} (BLAS, SIMD)", n_rve=None,
                        spacing_mm=None, dt_day=None, n_substeps=None, compile_s=0.0, run_s=median(ts),
                        metric="GFLOP/s", value=gflops_mm, unit="GFLOP/s",
                        note="host CPU, BLAS threads = all cores (the practical SIMD+FMA peak)"))
    n = 20000 if quick else 200000
    iters = 100 if quick else 1000
    reps = 1 if quick else 3
    t_fma = time_micro(lambda a, it: fma_kernel(a, 0.999999, 1e-7, it), n, iters, reps)
    ns_flop = t_fma / (n * iters * 16) * 1e9
    gflops_ti = 1.0 / ns_flop
    per_op = {"add": ns_flop, "mul": ns_flop}
    rows.append(ctx.row("Taichi scalar mul+add throughput (8 chains per element)", n_rve=n,
                        spacing_mm=None, dt_day=None, n_substeps=iters, compile_s=0.0, run_s=t_fma,
                        metric="GFLOP/s", value=gflops_ti, unit="GFLOP/s",
                        note=f"{ns_flop:.3f} ns per add or mul, all threads (no SIMD across elements)"))
    for op, name in ((0, "div"), (1, "exp"), (2, "log")):
        t = time_micro(lambda a, it, op=op: op_kernel(a, 2.0, it, op), n, iters // 4, reps)
        ns = t / (n * (iters // 4) * 8) * 1e9
        per_op[name] = ns
        rows.append(ctx.row(f"Taichi {name} throughput (8 chains per element)", n_rve=n,
                            spacing_mm=None, dt_day=None, n_substeps=iters // 4, compile_s=0.0, run_s=t,
                            metric=f"ns per {name}", value=ns, unit="ns",
                            note=f"{ns / ns_flop:.1f} add-equivalents; includes one add/neg per op"))
    out.update({"matmul_gflops": gflops_mm, "taichi_scalar_gflops": gflops_ti, "ns_per_op": per_op,
                "flops_per_substep": dict(FLOPS_PER_SUBSTEP), "flops_per_ros4_step": dict(FLOPS_PER_ROS4_STEP),
                "kernels": {}})
    for scheme, counts, unit in (("ros4", FLOPS_PER_ROS4_STEP, "RVE-step"), ("mprk22", FLOPS_PER_SUBSTEP, "RVE-substep")):
        flops = sum(counts.values())
        predicted = sum(counts[k] * per_op[k] for k in counts)
        weighted = sum(counts[k] * per_op[k] / ns_flop for k in counts)
        info = {"flops": flops, "weighted_add_equivalents": weighted, "predicted_ns": predicted, "unit": unit}
        measured = (kernel_ns or {}).get(scheme)
        if measured is not None:
            achieved = flops / measured
            info.update({"measured_ns": measured, "gflops": achieved, "fraction_of_matmul_peak": achieved / gflops_mm,
                         "fraction_of_scalar_peak": achieved / gflops_ti, "factor_vs_throughput_bound": measured / predicted})
            rows.append(ctx.row(f"{scheme} kernel vs the throughput bound (weighted op count)",
                                n_rve=None, spacing_mm=None, dt_day=None, n_substeps=None, compile_s=0.0,
                                run_s=measured * 1e-9, metric="measured / bound", value=measured / predicted, unit="x",
                                note=f"{flops} ops per {unit} ({weighted:.0f} add-equivalents): "
                                     f"bound {predicted:.1f} ns, "
                                     f"measured {measured:.1f} ns at 1e6 RVEs; {achieved:.2f} GFLOP/s = "
                                     f"{100 * achieved / gflops_mm:.1f} % of matmul, {100 * achieved / gflops_ti:.0f} % "
                                     "of scalar peak"))
        out["kernels"][scheme] = info
    return rows, out

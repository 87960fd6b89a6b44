"""``startup``: a study worker's start-up in a fresh process (imports, runtime, Taichi's front end for every kernel
from the warm offline cache, the section), timed from inside it by :mod:`taichi_bone.bench.probe`, and the front
end of each kernel."""
from __future__ import annotations

from ..common import Context
from ..probe import run_probed
from ..registry import benchmark_group

#: the phases that make a worker's start-up, before its first case
STARTUP_PHASES = ("import", "runtime", "frontend", "section")


def targets(s: dict, quick: bool) -> list:
    """A process that then runs a case starts in under 2 s."""
    return [{"target": "start-up of a process that then runs a case (imports, runtime, front end, section) < 2 s",
             "value": s["startup_s"], "unit": "s", "met": bool(s["startup_s"] < 2.0), "applies": not quick,
             "detail": ", ".join(f"{k} {s['phases'][k]:.2f} s" for k in STARTUP_PHASES)
                       + f"; process wall {s['process_wall_s']:.2f} s"}]


@benchmark_group("startup", targets=targets)
def startup(ctx: Context) -> tuple[list, dict]:
    """A study worker's start-up, second of two fresh processes (the first warms the offline cache; quick: one)."""
    spacing = 0.8
    probes = [run_probed(["--worker", str(spacing)], ctx.env) for _ in range(1 if ctx.quick else 2)]
    p = probes[-1]
    ph = p["phases"]
    start = sum(ph.get(k, 0.0) for k in STARTUP_PHASES)
    note = (", ".join(f"{k} {ph.get(k, 0.0):.2f} s" for k in STARTUP_PHASES)
            + f"; then a 10-day case {ph['first_case_s']:.2f} s (its kernels' front end included above); "
              f"interpreter start and exit {p['process_wall_s'] - p['in_process_s']:.2f} s; first process "
              f"{probes[0]['process_wall_s']:.2f} s")
    rows = [ctx.row("study worker start-up (fresh process, warm offline cache)", spacing_mm=spacing,
                    compile_s=ph.get("frontend", 0.0), run_s=start, metric="start-up", value=start, unit="s",
                    note=note, phases=ph, process_wall_s=p["process_wall_s"], in_process_s=p["in_process_s"])]
    for name, sec in sorted(p["frontend_per_kernel"].items(), key=lambda kv: -kv[1]):
        nodes, unrolled = p["ast_nodes_per_kernel"].get(name, [0, 0])
        rows.append(ctx.row(f"front end of kernel {name} (warm offline cache)", spacing_mm=spacing, compile_s=sec,
                            run_s=sec, metric="front end + cache load", value=max(sec, 1e-9), unit="s",
                            note=f"{100 * sec / max(ph.get('frontend', 0.0), 1e-300):.0f} % of the front end; "
                                 f"{nodes} AST nodes built ({1e6 * sec / max(nodes, 1):.0f} us each), "
                                 f"{100 * unrolled / max(nodes, 1):.0f} % of them in ti.static loops",
                            kernel=name, ast_nodes=nodes, ast_nodes_in_static_loops=unrolled))
    return rows, {"startup_s": start, "phases": ph, "process_wall_s": p["process_wall_s"],
                  "frontend_per_kernel": p["frontend_per_kernel"], "ast_nodes_per_kernel": p["ast_nodes_per_kernel"]}

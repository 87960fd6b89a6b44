"""The one loop: every benchmark group of the registry in turn, the report rewritten after each."""
from __future__ import annotations

import time
from pathlib import Path

from ..errors import BadInput
from . import registry
from .common import Context, git_commit, loadavg, machine_info, runtime_env
from .report import write_report


def parse_include(include) -> list[str]:
    """The groups to run, in registry order, from ``--only`` values (each may be comma-separated)."""
    known = registry.names()
    if not include:
        return list(known)
    wanted = [s.strip() for item in include for s in str(item).split(",") if s.strip()]
    bad = [s for s in wanted if s not in known]
    if bad:
        raise BadInput(f"unknown benchmark {bad[0]!r}; choose from {', '.join(known)} (e.g. --only kernel)")
    return [g for g in known if g in wanted]


def targets(summary: dict, quick: bool) -> list:
    """The target lines of every group that ran and declares targets, in registry order."""
    out = []
    for name, grp in registry.GROUPS.items():
        if grp.targets is not None and name in summary:
            out += grp.targets(summary[name], quick)
    return out


def run_all(quick: bool = False, out: Path | str = Path("results/bench"), include: list[str] | None = None) -> dict:
    """Run the benchmarks (Taichi must be initialised) and write ``out/bench.json`` and ``out/bench.txt``.

    The report is rewritten after every group (``meta["complete"]`` false until the last), so that a run killed
    by a time limit (a GPU machine's, say) keeps the groups it finished.

    Args:
        quick: a reduced version (seconds) for the tests.
        out: output folder.
        include: benchmark groups to run (default every registered group; items may be comma-separated).

    Returns:
        ``{"meta": {...}, "rows": [...], "summary": {...}, "targets": [...]}``.
    """
    groups = parse_include(include)
    ctx = Context(env=runtime_env(), commit=git_commit(), quick=bool(quick))
    meta = {"machine": machine_info(), "runtime": ctx.env, "commit": ctx.commit, "quick": bool(quick),
            "groups": groups, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "done": [], "complete": False,
            "group_s": {}}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    rows: list[dict] = []
    report = None
    for name in groups:
        ctx.group = name
        t0 = time.perf_counter()
        new_rows, ctx.summary[name] = registry.GROUPS[name].run(ctx)
        rows += new_rows
        meta["group_s"][name] = time.perf_counter() - t0
        meta["done"].append(name)
        meta["complete"] = len(meta["done"]) == len(groups)
        meta["total_s"] = time.perf_counter() - t_all
        meta["machine"]["loadavg_end"] = loadavg()
        report = {"meta": meta, "rows": rows, "summary": ctx.summary, "targets": targets(ctx.summary, quick)}
        write_report(out, report)
    return report

"""The one registry of benchmark groups: ``{name: BenchGroup}``, filled by :func:`benchmark_group`.

A group is one function ``run(ctx) -> (rows, summary)`` in its own module under ``taichi_bone/bench/groups/``;
adding a group is that module, the decorator and its import in ``groups/__init__.py`` (the import order is the
order in which :func:`taichi_bone.bench.loop.run_all` runs the groups).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from .common import Context


@dataclass(frozen=True)
class BenchGroup:
    """One benchmark group.

    Attributes:
        name: the name given to ``taichi-bone-bench --only``.
        run: ``run(ctx) -> (rows, summary)``: the rows (``ctx.row(...)``) and a summary dictionary that later
            groups and the targets may read (``ctx.summary[name]``).
        targets: ``targets(summary, quick) -> [target, ...]`` for the report (may be None).
        doc: one line for ``--help`` and the report.
    """

    name: str
    run: Callable[[Context], tuple[list, dict]]
    targets: Callable[[dict, bool], list] | None = None
    doc: str = field(default="")


GROUPS: dict[str, BenchGroup] = {}


def benchmark_group(name: str, targets: Callable[[dict, bool], list] | None = None):
    """Decorator registering ``run(ctx) -> (rows, summary)`` as the benchmark group ``name``.

    Args:
        name: group name (unique).
        targets: optional ``targets(summary, quick)`` giving the group's target lines of the report.
    """
    def register(fn):
        if name in GROUPS:
            raise ValueError(f"benchmark group {name!r} registered twice")
        doc = (fn.__doc__ or "").strip().splitlines()[0] if fn.__doc__ else ""
        GROUPS[name] = BenchGroup(name, fn, targets, doc)
        return fn
    return register


def names() -> tuple[str, ...]:
    """Every registered group name, in run order."""
    from . import groups  # noqa: F401  (registers the groups)
    return tuple(GROUPS)

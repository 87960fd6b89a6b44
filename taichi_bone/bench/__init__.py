"""The benchmark application of ``taichi-bone-bench``: a registry of benchmark groups, one loop, one report.

* :mod:`.registry`: ``GROUPS`` ``{name: BenchGroup}`` and the :func:`benchmark_group` decorator;
* :mod:`.loop`: :func:`run_all`, every group in turn, ``bench.json`` / ``bench.txt`` rewritten after each;
* :mod:`.report`: the report's JSON and text table;
* :mod:`.groups`: one module per group (``sim``, ``precision``, ``grid``, ``calibration``, ``kernel``,
  ``baselines``, ``peak``, ``startup``, ``e2e``), each calling the model through its public classes;
* :mod:`.probe`: the phase timings of one command-line run, from inside its process.

Every row records arch, precision, threads, grid / n_rve, substep, compile time separately from run time, and
the git commit; ``quick=True`` runs a reduced version in seconds (tests). docs/benchmarks.md explains the rows.
"""
from .loop import run_all
from .registry import GROUPS, benchmark_group, names
from .report import format_report

__all__ = ["GROUPS", "benchmark_group", "format_report", "names", "run_all"]

"""The Python API: a run or a calibration in a few lines, with results as objects.

Each function takes what ``taichi-bone run`` takes, in Python form: a scenario, the scan, the layered
configuration (a case file, then ``set`` overrides as ``{"section.key": value}``) or ready-made
:class:`~taichi_bone.params.ModelParams`, and returns an object that holds the results::

    import taichi_bone as tb
    result = tb.run("osteoporosis", years=10, spacing_mm=1.6)
    result.loss                           # fraction of the bone area lost at the end
    result.dataset                        # xarray.Dataset: every field and series per snapshot

Taichi is initialised for the caller on first use (CPU, float64) unless :func:`taichi_bone.init` was
called first with other settings; it is never left at Taichi's own float32 default.
"""
from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import stimulus
from .case import Case, resolve_case
from .config import configure, override_layers
from .errors import BadInput
from .params import ModelParams
from .treatments.registry import DRUGS
from .units import DAYS_PER_YEAR

__all__ = ["Case", "RunResult", "StudyResult", "calibrate", "configure", "resolve_case", "run", "run_study"]

#: what ``calibrate`` fits, and where the fitted value goes in the parameters
CALIBRATIONS = {"pth": ("hormones", "PTH_osteoporosis_pM"),
                **{f"kappa-{kind.name}": ("stimulus", kind.kappa_field) for kind in stimulus.COUPLED},
                **{name: ("drugs", drug.member_key) for name, drug in DRUGS.items() if drug.member_key}}


@dataclass
class RunResult:
    """What :func:`run` returns: the summary and every snapshot as an xarray Dataset.

    Attributes:
        summary: the run's ``summary.json`` content (loss figures, preset and caveat, timings).
        dataset: ``result.nc`` as ``xarray.open_dataset`` gives it, loaded into memory (dimensions ``time``,
            ``member``, ``y``, ``z``, each with its coordinate; docs/results.md).
        out: the folder with the result files, or ``None`` for a run kept in memory only.
    """

    summary: dict
    dataset: Any
    out: Path | None = None

    @property
    def loss(self) -> float | np.ndarray:
        """Fraction of the total bone area lost at the end (positive = loss); an array for an ensemble."""
        rel = -np.asarray(self.summary["relative_area_change_final"], dtype=np.float64)
        return float(rel[0]) if rel.size == 1 else rel

    @property
    def bone_area_mm2(self):
        """Total bone area per member and snapshot, an :class:`xarray.DataArray` ``(member, time)`` in mm²."""
        return self.dataset["bone_area_mm2"]

    @property
    def times_years(self) -> np.ndarray:
        """Snapshot times (years)."""
        from .results import time_days
        return time_days(self.dataset) / DAYS_PER_YEAR

    def __repr__(self) -> str:
        loss = np.atleast_1d(self.loss)
        where = f", out={str(self.out)!r}" if self.out is not None else ""
        return (f"RunResult(scenario={self.summary['scenario']!r}, presets={self.summary['presets']}, "
                f"members={loss.size}, loss={', '.join(f'{100 * v:.3f} %' for v in loss)}{where})")


def run(scenario=None, *, config=None, set=None, params=None, scan=None, years: float | None = None,  # noqa: A002
        spacing_mm: float | None = None, out=None, pictures: bool = False, progress: bool = False,
        fbm_cap: float | None = None, labels: Sequence[str] | None = None, resume: bool = False,
        overwrite: bool = False, **run_options) -> RunResult:
    """Run a scenario and return its results, as ``taichi-bone run`` does.

    Args:
        scenario: ``"baseline"``, ``"osteoporosis"``, ``"disuse"``, a scenario TOML file or a
            :class:`~taichi_bone.scenarios.Scenario`; default the configuration's ``run.scenario``.
        config: a TOML case file layered over the package defaults.
        set: overrides ``{"section.key": value}``, e.g. ``{"stimulus.kind": "tissue"}``.
        params: a :class:`~taichi_bone.params.ModelParams`, or a list of them for an ensemble run in the
            same kernel launches (instead of the configuration's parameters).
        scan: a bundled scan name, an image or fbm grid file, or a :class:`~taichi_bone.section.Section`.
        years: duration of baseline and osteoporosis (year).
        spacing_mm: model grid spacing (mm).
        out: folder for the result files (``result.nc``, ``series.csv``, ``summary.json``, ``config.toml``);
            ``None`` keeps the results in memory only.
        pictures: also draw the field pictures and GIF into ``out/fields``.
        progress: show a progress bar.
        fbm_cap: cap on the initial fbm (sensitivity run), as ``--fbm-cap``.
        labels: one label per ensemble member.
        resume: continue the interrupted run in ``out`` (refused when ``out`` holds another configuration's).
        overwrite: replace the result in ``out``; without it (or ``resume``) a folder holding a result is refused.
        run_options: other ``[run]`` keys (e.g. ``preset="consistent"``).

    Taichi runs on the backend already started (:func:`taichi_bone.init`), else on the configuration's
    ``run.arch`` and ``run.precision``; the result records what ran.

    Returns:
        A :class:`RunResult`.
    """
    import xarray as xr

    from . import runtime
    from .job import run_case
    if isinstance(scenario, (str, Path)) and str(scenario).endswith(".toml") and config is None:
        config, scenario = scenario, None   # a case file given as the scenario, as on the command line
    if pictures and out is None:
        raise BadInput("pictures=True needs an output folder: pass out='results/NAME'")
    layers = override_layers(set, {"duration_years": years, "spacing_mm": spacing_mm, "fbm_cap": fbm_cap,
                                   **run_options})
    case = resolve_case(config, layers, scenario=scenario, scan=scan, params=params, labels=labels)
    info = runtime.ensure(case.run.arch, case.run.precision)

    def _run(folder: Path) -> RunResult:
        summary = run_case(case, folder, progress=progress, dumps=pictures, runtime_info=info.to_dict(),
                           resume=resume, overwrite=overwrite)
        with xr.open_dataset(folder / "result.nc") as ds:   # the saved file's Dataset, as xarray opens it
            ds = ds.load()
        return RunResult(summary=summary, dataset=ds, out=None if out is None else folder)

    if out is not None:
        return _run(Path(out))
    with tempfile.TemporaryDirectory(prefix="taichi-bone-") as tmp:
        return _run(Path(tmp))


def calibrate(what: str = "pth", *, config=None, set=None, params: ModelParams | None = None, scan=None,  # noqa: A002
              spacing_mm: float | None = None, target: float | None = None, window_days: float | None = None,
              method: str = "auto", fbm_cap: float | None = None, case: Case | None = None):
    """Calibrate a deregulation as the paper does (§2.7) and return the fit with the fitted parameters.

    Args:
        what: ``"pth"`` (P_PTH^OP: 1 % loss in the first year without feedback), ``"kappa-micro"`` or
            ``"kappa-tissue"`` (κ: 1.8 % loss in 6 months of disuse), ``"denosumab"`` (the accessibility χ) or
            ``"zoledronate"`` (E_max): +3 % bone area against the untreated arm after 3 years of the drug;
            docs/treatments.md §8.
        config, set, scan, spacing_mm, fbm_cap: as for :func:`run`.
        params: the parameters to start from (default: the configuration's).
        target: the target loss (or, for a drug, gain) as a fraction (default 0.01, 0.018 or 0.03).
        window_days: the calibration window (default 365 or 182.5 days).
        method: ``"auto"``, ``"batched"`` or ``"sequential"`` (see ``taichi-bone calibrate --help``).
        case: a resolved :class:`~taichi_bone.case.Case` instead of ``config``, ``set``, ``scan``, ``spacing_mm``
            and ``fbm_cap`` (``params`` still replace its parameters).

    Returns:
        A :class:`~taichi_bone.calibration.CalibrationResult` whose ``params`` holds the parameters with the
        fitted value.
    """
    from . import calibration, runtime
    if what not in CALIBRATIONS:
        raise BadInput(f"unknown calibration {what!r}; choose one of {sorted(CALIBRATIONS)}")
    if case is None:
        case = resolve_case(config, override_layers(set, {"spacing_mm": spacing_mm, "fbm_cap": fbm_cap}),
                            scan=scan, params=params)
    else:
        given = [k for k, v in (("config", config), ("set", set), ("scan", scan), ("spacing_mm", spacing_mm),
                                ("fbm_cap", fbm_cap)) if v is not None]
        if given:
            raise BadInput(f"calibrate takes either a case or {', '.join(given)}, not both; build the case with "
                           "them (taichi_bone.resolve_case) or leave case out")
        if params is not None:
            case = case.replace(members=(params,))
    runtime.ensure(case.run.arch, case.run.precision)
    kw = {k: v for k, v in (("target_loss", target), ("window_days", window_days)) if v is not None}
    if what == "pth":
        r = calibration.calibrate_pth(case, method=method, **kw)
    elif what in DRUGS:
        if window_days is not None:
            raise BadInput(f"the {what} calibration has no window_days (it compares the arms after 3 years of "
                           "treatment); leave it out")
        r = calibration.calibrate_drug(case, what, method=method,
                                       **({"target_gain": target} if target is not None else {}))
    else:
        r = calibration.calibrate_kappa(case, kind=what.split("-", 1)[1], method=method, **kw)
    sec, key = CALIBRATIONS[what]
    r.params = case.params.with_values(**{sec: {key: r.fitted}})
    return r


@dataclass
class StudyResult:
    """What :func:`run_study` returns: the summary, the table of runs and the sensitivity indices.

    Attributes:
        summary: the study's ``summary.json`` content (counts, timings, files).
        runs: ``runs.nc`` as an :class:`xarray.Dataset` with one row per run (dimension ``run``): the sampled
            parameters and every output, loaded into memory.
        sensitivity: the rows of ``sensitivity.csv`` (output, parameter, indices with confidence intervals) for
            a SALib design, else ``None``.
        out: the study's result folder.
    """

    summary: dict
    runs: Any
    sensitivity: list[dict] | None
    out: Path

    def __repr__(self) -> str:
        s = self.summary
        return (f"StudyResult(runs={s['runs']}, finished={s['finished']}, failed={s['failed']}, "
                f"out={str(self.out)!r})")


def run_study(file, out, *, set=None, scheduler: str | None = None, workers: int | None = None,  # noqa: A002
          threads_per_worker: int | None = None, chunk: int | None = None, resume: bool = False,
          overwrite: bool = False, progress: bool = False) -> StudyResult:
    """Run a study of many runs on Dask, as ``taichi-bone study FILE.toml --out DIR`` does (docs/studies.md).

    Args:
        file: a study TOML file, or a bundled study's name (``"osteoporosis-gsa"``, ``"cohort"``, ``"freedom"``).
        out: the result folder (finished chunks are kept as they finish; ``resume=True`` continues).
        set: overrides of the study's base case ``{"section.key": value}``.
        scheduler: address of an existing Dask scheduler (``"tcp://host:8786"``); default a LocalCluster.
        workers: LocalCluster worker processes (0: run in this process, without Dask).
        threads_per_worker: Taichi CPU threads per worker (default 1).
        chunk: ensemble members per task (default the study file's).
        resume, overwrite: continue or replace the study already in ``out``.
        progress: show a progress bar over runs with the remaining time.

    Returns:
        A :class:`StudyResult`.
    """
    import csv

    import xarray as xr

    from .study import load_study, study_file
    from .study import run_study as run_loaded
    from .study.spec import bundled_studies
    path = study_file(file)
    if path is None:
        raise BadInput(f"no study file {str(file)!r}; give a study .toml file or a bundled study name "
                       f"({', '.join(bundled_studies())})")
    from . import runtime
    spec = load_study(path, layers=override_layers(set))
    # the tasks run where the caller's runtime runs (tb.init), else where the study file says
    rt = runtime.current() if runtime.is_initialised() else None
    arch, precision = (rt.arch, rt.precision) if rt is not None else (spec.base.run.arch, spec.base.run.precision)
    summary = run_loaded(spec, out, arch=arch, precision=precision, scheduler=scheduler, workers=workers,
                         threads_per_worker=threads_per_worker, chunk=chunk, resume=resume, overwrite=overwrite,
                         progress=progress)
    out = Path(out)
    with xr.open_dataset(out / "runs.nc") as ds:
        runs = ds.load()
    sens = None
    if (out / "sensitivity.csv").is_file():
        with open(out / "sensitivity.csv", newline="") as f:
            sens = list(csv.DictReader(f))
    return StudyResult(summary=summary, runs=runs, sensitivity=sens, out=out)

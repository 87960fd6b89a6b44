"""The study file: a run's case file plus what varies, the scans, the scenarios and the outputs.

A study file holds the same sections as a run's case file (``[run]``, ``[stimulus]``, ``[hormones]``, ...;
the *base case*) and four more (docs/studies.md gives every key):

* ``[study]``: ``name``, ``outputs`` (names in :data:`~taichi_bone.study.outputs.OUTPUTS`), ``times_years``,
  ``scans`` (list), ``scenarios`` (list), ``chunk`` (members per task), ``fields`` (run ids, or ``"all"``,
  whose fbm fields are written);
* ``[design]``: ``method``, ``N``, ``seed``, ``second_order``, ``num_levels`` (:mod:`.design`);
* ``[vary]``: ``"section.key" = { bounds = [lo, hi] }``, ``{ values = [...] }`` or ``{ levels = [...] }``;
  ``section.key`` is a model parameter, or ``scenario.NAME`` for a scenario setting of :data:`SCENARIO_FACTORS`
  (set on every study scenario).

Everything is checked here, before any run starts: keys (closest name suggested), bounds order and the
parameters' valid ranges (every run's parameter set is built), the sample size, every scan (loaded) and
every scenario.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import config
from ..errors import BadInput
from ..params import ModelParams
from ..scenarios import Scenario
from ..section import Section
from ..timeline import to_ticks
from ..units import DAYS_PER_YEAR
from .design import Design, parse_design
from .outputs import OUTPUTS, check_outputs

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

STUDY_SECTIONS = ("study", "design", "vary")
STUDY_KEYS = ("name", "outputs", "times_years", "scans", "scenarios", "chunk", "fields")
DEFAULT_OUTPUTS = ("area_change", "thirds", "envelopes", "neutral_axis", "cortex")


def _activity_rate(scenario: Scenario, v: float) -> dict:
    if not scenario.activity:
        raise BadInput(f"[vary] scenario.activity_rate_per_year needs scenario {scenario.name!r} to have an activity "
                       "schedule; give it activity = {start_day = ..., rate_per_year = ...}")
    return {"activity": {"start_day": scenario.activity[0], "rate_per_year": v}}


#: The scenario settings a study can vary (``[vary] "scenario.NAME"``): ``NAME -> (meaning, (Scenario, value) ->
#: the scenario keys it sets)``. A run's scenario is its study scenario with these set; runs batch only with equal
#: settings.
SCENARIO_FACTORS = {
    "apposition_mm_per_year": ("normal velocity of the periosteum (mm/year; docs/life-course.md)",
                               lambda scenario, v: {"apposition_mm_per_year": v}),
    "apposition_gain": ("gain k of the periosteal velocity on the periosteal SED (docs/life-course.md)",
                        lambda scenario, v: {"apposition_gain": v}),
    "activity_rate_per_year": ("rate of the activity decline (a fraction per year), from the scenario's own start",
                               _activity_rate),
}


def scenario_of(scenario: Scenario, values: dict) -> Scenario:
    """``scenario`` with the ``scenario.*`` entries of one run's varied ``values`` set (:data:`SCENARIO_FACTORS`);
    ``scenario`` itself when there are none."""
    keys: dict = {}
    for key, v in values.items():
        section, name = key.split(".")
        if section == "scenario":
            keys.update(SCENARIO_FACTORS[name][1](scenario, float(v)))
    return Scenario.from_dict({**scenario.to_dict(), **keys}) if keys else scenario


@dataclass(frozen=True)
class ScanEntry:
    """One section of a study: its label, where it came from (a JSON-able description) and the Section."""

    label: str
    source: dict
    section: Section


@dataclass(frozen=True)
class Run:
    """One run of a study: its id, scan and scenario index, design row, varied values and parameters, and the
    scenario it runs (the study's scenario with any varied ``scenario.*`` settings, :func:`scenario_of`)."""

    run_id: int
    scan: int
    scenario: int
    row: int
    values: dict
    params: ModelParams
    history: Scenario


@dataclass(frozen=True)
class Study:
    """A resolved study: everything needed to run it, checked.

    Attributes:
        name: label of the study.
        text: the study file's text (saved with the results).
        base: the resolved base case.
        design: what varies; X: its sample matrix (rows, D).
        scans, scenarios: the sections and histories (every run uses each combination).
        outputs: output names; times_years: output times (years, besides the end of each scenario).
        chunk: members per task (runs that share scan, scenario and numerics are batched).
        fields: run ids whose fbm fields are written.
        runs: every run, in run-id order (scan-major, then scenario, then design row).
    """

    name: str
    text: str
    base: config.ResolvedConfig
    design: Design
    X: np.ndarray
    scans: tuple
    scenarios: tuple
    outputs: tuple
    times_years: tuple
    chunk: int
    fields: tuple
    runs: tuple

    @property
    def fbm_cap(self) -> float | None:
        return None if self.base.run.fbm_cap >= 1.0 else self.base.run.fbm_cap

    def fingerprint(self) -> dict:
        """What determines the study's results (compared on resume): base case, design, scans, scenarios."""
        from .. import __version__
        from ..outdir import content_hash
        base = self.base.to_dict()
        for k in ("out", "resume", "dump_pictures", "threads"):   # how a run is executed, not what it computes
            base["run"].pop(k, None)
        return {"version": __version__, "base": base,
                "design": {"method": self.design.method, "N": self.design.N, "seed": self.design.seed,
                           "second_order": self.design.second_order, "num_levels": self.design.num_levels,
                           "factors": [repr(f) for f in self.design.factors]},
                "scans": {s.label: content_hash(s.section.fbm, s.section.spacing_mm) for s in self.scans},
                "scenarios": [s.to_dict() for s in self.scenarios], "outputs": list(self.outputs),
                "times_years": list(self.times_years), "fields": list(self.fields), "n_runs": len(self.runs)}


def _split(doc: dict) -> tuple[dict, dict]:
    base = {k: v for k, v in doc.items() if k not in STUDY_SECTIONS}
    study = {k: doc[k] for k in STUDY_SECTIONS if k in doc}
    return base, study


def _scan_entry(item, spacing_mm: float, where: str, folder: Path) -> ScanEntry:
    from .. import scan
    if isinstance(item, str):
        item = {"bundled": item} if item in scan.PRESETS else {"file": item}
    if not isinstance(item, dict):
        raise BadInput(f"{where} must be a bundled name, a file path or a table such as {{ generate = 'elderly', "
                       f"seed = 3 }}, got {item!r}")
    kinds = [k for k in ("bundled", "file", "grid", "generate") if k in item]
    if len(kinds) != 1:
        raise BadInput(f"{where} needs exactly one of bundled, file, grid or generate, got {sorted(item)}")
    kind = kinds[0]
    known = {"label", kind, "pixel_um", "rotation_deg", "mirror", "threshold", "seed", "spacing_mm"}
    extra = sorted(set(item) - known)
    if extra:
        raise BadInput(f"{where}: unknown entry {extra[0]!r}; use {', '.join(sorted(known))}")
    src = dict(item)
    try:
        if kind == "bundled":
            sec = scan.bundled_section(item["bundled"], spacing_mm=spacing_mm)
            label = item.get("label", item["bundled"])
        elif kind == "generate":
            seed = item.get("seed")
            sec = scan.generate(item["generate"], seed, float(item.get("pixel_um", 14.0)),
                                spacing_mm=spacing_mm, keep_grey=False).section
            label = item.get("label", f"{item['generate']}-seed{seed}")
        elif kind == "grid":
            sec = scan.load_fbm_grid(config.case_relative(item["grid"], folder), item.get("spacing_mm"))
            label = item.get("label", Path(item["grid"]).stem)
        else:
            path = Path(config.case_relative(item["file"], folder))
            if not path.is_file():
                raise BadInput(f"{where}: scan file {str(path)!r} does not exist; check the path")
            kw = {}
            if "pixel_um" in item:
                kw["pixel_um"] = float(item["pixel_um"])
            if "threshold" in item:
                kw["threshold"] = item["threshold"]
            if "rotation_deg" in item or "mirror" in item:
                kw["orientation"] = {"rotation_deg": float(item.get("rotation_deg", 0.0)),
                                     "mirror": bool(item.get("mirror", False))}
            sec = scan.load_section(path, spacing_mm=spacing_mm, **kw)
            label = item.get("label", path.stem)
    except BadInput as exc:
        raise BadInput(f"{where}: {exc}") from None
    except (OSError, ValueError) as exc:
        raise BadInput(f"{where}: cannot read the scan ({type(exc).__name__}: {exc}); check the file and its "
                       f"pixel_um") from None
    return ScanEntry(label=str(label), source=src, section=sec)


def _scenario_entry(item, base: config.ResolvedConfig, where: str) -> Scenario:
    if isinstance(item, dict):
        try:
            return Scenario.from_dict({"name": "custom", **item})
        except TypeError as exc:
            raise BadInput(f"{where}: {exc}") from None
    if not isinstance(item, str):
        raise BadInput(f"{where} must be a scenario name, a scenario file or a table, got {item!r}")
    return config.resolve_scenario(base, item)   # baseline and osteoporosis last the base case's duration_years


def _base_scenario(base: config.ResolvedConfig) -> Scenario:
    return config.resolve_scenario(base)


def _check_factor_ranges(design: Design, base_layers: list) -> None:
    """Every model factor's key exists (closest name suggested) and its range lies in the parameter's range."""
    for f in design.factors:
        if f.key.count(".") != 1:
            raise BadInput(f"[vary] key {f.key!r} must be section.key, e.g. \"stimulus.lambda_\"")
        section, name = f.key.split(".")
        if section == "scenario":
            if name not in SCENARIO_FACTORS:
                raise BadInput(f"[vary] {f.key}: a study varies the scenario settings {', '.join(SCENARIO_FACTORS)}; "
                               "use [study] scenarios for the others")
            continue    # checked on every study scenario with the sampled values
        if section == "run":
            raise BadInput(f"[vary] {f.key}: only model parameters and scenario settings vary; use [study] scans "
                           "for run settings")
        probes = list(f.values) if f.kind in ("values", "levels") else [v for v in (f.lo, f.hi) if math.isfinite(v)]
        for v in probes:
            try:
                config.resolve_layers([*base_layers, config.dotted_layer(f"[vary] {f.key}", {f.key: v})])
            except BadInput as exc:
                raise BadInput(f"[vary] {f.key} = {config.toml_value(v)}: {exc}") from None


def _bundled_folder() -> Path:
    from .. import assets
    return Path(assets.__file__).parent / "studies"


def bundled_studies() -> tuple[str, ...]:
    """The names of the bundled studies (``assets/studies/NAME.toml``: ``cohort``, ``freedom``, ...)."""
    return tuple(sorted(p.stem for p in _bundled_folder().glob("*.toml")))


def study_file(which) -> Path | None:
    """A study file by path, or a bundled study by name (:func:`bundled_studies`); None when neither."""
    p = Path(which)
    if p.is_file():
        return p
    bundled = _bundled_folder() / f"{which}.toml"
    return bundled if bundled.is_file() else None


def load_study(path=None, layers=(), *, text: str | None = None) -> Study:
    """Read, resolve and check a study file.

    Args:
        path: the study TOML file (or None with ``text``).
        layers: overrides of the base case, ``(origin, {section: {key: value}})`` pairs
            (:func:`taichi_bone.config.set_layer` makes one of a command-line ``--set``).
        text: the file's text instead of ``path``.

    Returns:
        The checked :class:`Study` with every run's parameter set built.

    Raises:
        BadInput: any problem of the file (one sentence naming it and the fix), before any run starts.
    """
    folder = Path.cwd() if path is None else Path(path).parent   # scan files are relative to the study file
    if text is None:
        p = Path(path)
        if not p.is_file():
            raise BadInput(f"study file {str(p)!r} does not exist; check the path")
        text = p.read_text(encoding="utf-8")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise BadInput(f"the study file is not valid TOML ({e}); fix the line it names") from None
    base_doc, sdoc = _split(doc)
    base_layers = [("the study file", base_doc), *layers]
    base = config.resolve_layers(base_layers)
    st = dict(sdoc.get("study", {}))
    extra = sorted(set(st) - set(STUDY_KEYS))
    if extra:
        hint = config.suggest(extra[0], STUDY_KEYS) or f"; valid keys: {', '.join(STUDY_KEYS)}"
        raise BadInput(f"unknown key {extra[0]!r} in [study]{hint}")
    design = parse_design(sdoc.get("design"), sdoc.get("vary"))
    _check_factor_ranges(design, base_layers)
    outputs = check_outputs(st.get("outputs", DEFAULT_OUTPUTS))
    chunk = st.get("chunk", 32)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise BadInput(f"study.chunk must be a positive integer (members per task), got {chunk!r}")

    spacing = base.run.spacing_mm
    scan_items = st.get("scans", [base.run.scan])
    if not isinstance(scan_items, list) or not scan_items:
        raise BadInput("study.scans must be a non-empty list of scans")
    scans = tuple(_scan_entry(item, spacing, f"study.scans[{i}]", folder) for i, item in enumerate(scan_items))
    labels = [s.label for s in scans]
    if len(set(labels)) != len(labels):
        raise BadInput(f"study.scans has repeated labels {labels}; give each a distinct label = '...'")
    scen_items = st.get("scenarios")
    if scen_items is None:
        scenarios = (_base_scenario(base),)
    else:
        if not isinstance(scen_items, list) or not scen_items:
            raise BadInput("study.scenarios must be a non-empty list of scenario names, files or tables")
        scenarios = tuple(_scenario_entry(item, base, f"study.scenarios[{i}]") for i, item in enumerate(scen_items))
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise BadInput(f"study.scenarios has repeated names {names}; give each table a distinct name")

    times = st.get("times_years", [])
    if not isinstance(times, list) or any(isinstance(t, bool) or not isinstance(t, (int, float)) for t in times):
        raise BadInput(f"study.times_years must be a list of numbers (years), got {times!r}")
    shortest = min(s.duration_days for s in scenarios)
    for t in times:    # at the resolution of the runs' event times
        if not (math.isfinite(t) and t > 0 and to_ticks(t * DAYS_PER_YEAR) <= to_ticks(shortest)):
            raise BadInput(f"study.times_years has {t:g}, outside (0, {shortest / DAYS_PER_YEAR:g}] years of the "
                           "shortest scenario; drop it (the end of every scenario is always recorded)")
    X = design.sample()
    rows = design.values(X)
    runs = []
    histories = [[_run_scenario(s, values) for values in rows] for s in scenarios]
    for si in range(len(scans)):
        for ci in range(len(scenarios)):
            for r, values in enumerate(rows):
                runs.append(Run(len(runs), si, ci, r, values, _params(base.params, values), histories[ci][r]))
    fields = st.get("fields", [])
    if fields == "all":
        fields = list(range(len(runs)))
    if not isinstance(fields, list) or any(not isinstance(i, int) or not 0 <= i < len(runs) for i in fields):
        raise BadInput(f"study.fields must be \"all\" or a list of run ids in 0..{len(runs) - 1}, got {fields!r}")
    grows = [r for r in fields if runs[r].history.apposition_mm_per_year > 0]
    if grows:   # each rate extends the grid by its own band, so the fields would not share the scan's grid
        raise BadInput(f"study.fields names run {grows[0]}, whose periosteum moves; its fbm field lies on a grid "
                       "grown for that run, so drop it from study.fields (its outputs are in runs.csv)")
    mineral_out = [n for n in outputs if OUTPUTS[n].needs == "mineral"]
    if mineral_out and any(r.history.apposition_mm_per_year > 0 for r in runs):
        raise BadInput(f"study output {mineral_out[0]!r} needs the mineral content, which does not follow a moving "
                       "periosteum; drop it or set the scenarios' apposition_mm_per_year = 0")
    return Study(name=str(st.get("name", "study")), text=text, base=base, design=design, X=X, scans=scans,
                 scenarios=scenarios, outputs=outputs, times_years=tuple(float(t) for t in times), chunk=chunk,
                 fields=tuple(sorted(set(fields))), runs=tuple(runs))


def _run_scenario(scenario: Scenario, values: dict) -> Scenario:
    """:func:`scenario_of` with the factor named in its message (a sampled value outside a scenario's range)."""
    try:
        return scenario_of(scenario, values)
    except BadInput as exc:
        raise BadInput(f"a sampled scenario setting is refused ({exc}); narrow the distribution in [vary]") from None


def _params(base: ModelParams, values: dict) -> ModelParams:
    """The base parameters with the varied values of one run (range checks of the dataclasses apply)."""
    from dataclasses import fields as dc_fields

    from ..params import SECTION_CLASSES
    by_section: dict = {}
    for key, v in values.items():
        s, k = key.split(".")
        if s == "scenario":
            continue
        f = next(f for f in dc_fields(SECTION_CLASSES[s]) if f.name == k)
        by_section.setdefault(s, {})[k] = config.coerce(s, f, v)   # 730 -> 730.0 for a float field
    try:
        return base.with_values(**by_section)
    except BadInput as exc:
        raise BadInput(f"a sampled value is outside its parameter's range ({exc}); narrow the distribution in "
                       "[vary]") from None

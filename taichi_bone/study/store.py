"""A study's result folder: one file per finished chunk (atomic rename), and the tables assembled from them.

Layout of ``DIR``:

* ``study.json``: the fingerprint of the inputs (compared on ``--resume``) and the run count; its presence
  marks the folder as holding a study (``taichi_bone.outdir.claim``);
* ``study.toml`` (the study file as given), ``base_config.toml`` (the resolved base case),
  ``samples.csv`` (the design's sample matrix, one row per design row) and ``problem.json`` (the SALib problem);
* ``chunks/*.json``: one per finished task, written to a temporary name and renamed, so a file is either
  complete or absent; a run that failed is recorded there with its error;
* ``runs.csv`` and ``runs.nc`` (xarray): one row per run, rebuilt from the chunks; ``failures.csv``;
  ``fields.nc`` when runs asked for fields; ``sensitivity.csv`` and figures (:mod:`.analyze`);
  ``summary.json`` (timings).
"""
from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path

import numpy as np

from ..outdir import write_error

MARKER = "study.json"
CHUNK_DIR = "chunks"
#: everything a study writes besides the marker (removed with it on --overwrite)
PRODUCTS = (CHUNK_DIR, "study.toml", "base_config.toml", "samples.csv", "problem.json", "runs.csv", "runs.nc",
            "failures.csv", "fields.nc", "sensitivity.csv", "sensitivity.png", "summary.json")


def _atomic_write(path: Path, data: bytes) -> Path:
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise write_error(path, e, "study results") from None
    return path


def write_text(path: Path, text: str) -> Path:
    """Write a text file atomically (a reader sees the old file or the new one, never half of it)."""
    return _atomic_write(Path(path), text.encode("utf-8"))


def write_chunk(out: Path, result: dict) -> Path:
    """Write one finished chunk: its fields (``.npz``, when any) and then its ``.json``, each atomically.

    Args:
        out: the study folder.
        result: what :func:`taichi_bone.study.execute.run_chunk` returned (``key``, ``run_ids``, ``rows``,
            ``errors``, ``fields``, timings).
    """
    d = Path(out) / CHUNK_DIR
    d.mkdir(exist_ok=True)
    fields = result.get("fields") or {}
    if fields:
        import io
        buf = io.BytesIO()
        np.savez(buf, times_day=np.asarray(result["field_times_day"]),
                 **{f"run{rid}": np.asarray(a) for rid, a in fields.items()})
        _atomic_write(d / f"{result['key']}-fields.npz", buf.getvalue())
    body = {k: v for k, v in result.items() if k not in ("fields", "field_times_day")}
    body["rows"] = {str(k): v for k, v in body["rows"].items()}
    body["errors"] = {str(k): v for k, v in body["errors"].items()}
    return _atomic_write(d / f"{result['key']}.json", json.dumps(body).encode("utf-8"))


def read_chunks(out: Path) -> tuple[dict, dict, list]:
    """Everything finished so far: ``(rows {run_id: row}, errors {run_id: message}, chunk bodies)``.

    A run that succeeded in any chunk counts as done (a failed run rerun by ``--resume`` and then finished
    loses its error); files that cannot be parsed are ignored, so their runs are run again.
    """
    rows: dict = {}
    errors: dict = {}
    bodies = []
    d = Path(out) / CHUNK_DIR
    for p in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            body = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        bodies.append(body)
        for k, v in body["rows"].items():
            rows[int(k)] = v
        for k, v in body["errors"].items():
            errors[int(k)] = v
    errors = {k: v for k, v in errors.items() if k not in rows}
    return rows, errors, bodies


def samples_csv(study) -> str:
    """The design's samples as CSV: each factor's value under its name (as in ``runs.csv``), and for a ``levels``
    or grid factor also the sample matrix's entry, its index u in [0, L) in SALib's layout, as ``NAME_index``."""
    factors = study.design.factors
    indexed = [f.key for f in factors if f.kind in ("levels", "values")]
    lines = [",".join(["row", *study.design.names, *(f"{k}_index" for k in indexed)])]
    for i, (x, vals) in enumerate(zip(study.X, study.design.values(study.X))):
        u = {f.key: float(v) for f, v in zip(factors, x)}
        lines.append(",".join([str(i), *(_csv_cell(_fmt(vals[k])) for k in study.design.names),
                               *(repr(u[k]) for k in indexed)]))
    return "\n".join(lines) + "\n"


def _fmt(v) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


def table(study, rows: dict, errors: dict) -> tuple[list[str], list[dict]]:
    """The run table: ``(columns, records)`` in run-id order (failed runs: outputs empty, error set)."""
    out_cols: list[str] = []
    for rid in sorted(rows):
        for c in rows[rid]:
            if c not in out_cols:
                out_cols.append(c)
    cols = ["run", "scan", "scenario", "row", *study.design.names, *out_cols, "error"]
    recs = []
    for r in study.runs:
        rec = {"run": r.run_id, "scan": study.scans[r.scan].label, "scenario": study.scenarios[r.scenario].name,
               "row": r.row, **r.values}
        rec.update(rows.get(r.run_id, {}))
        rec["error"] = errors.get(r.run_id, "" if r.run_id in rows else "not run")
        recs.append(rec)
    return cols, recs


def write_tables(out: Path, study, rows: dict, errors: dict) -> tuple[Path, Path]:
    """Write ``runs.csv``, ``runs.nc`` and ``failures.csv`` from the finished chunks; returns the two tables."""
    out = Path(out)
    cols, recs = table(study, rows, errors)
    lines = [",".join(cols)]
    for rec in recs:
        lines.append(",".join(_csv_cell(_fmt(rec.get(c, ""))) for c in cols))
    csv_path = write_text(out / "runs.csv", "\n".join(lines) + "\n")
    fail = ["run,scan,scenario,error"] + [f"{rec['run']},{_csv_cell(rec['scan'])},{_csv_cell(rec['scenario'])},"
                                          f"{_csv_cell(rec['error'])}" for rec in recs if rec["error"]]
    write_text(out / "failures.csv", "\n".join(fail) + "\n")
    nc_path = _write_netcdf(out / "runs.nc", study, cols, recs)
    return csv_path, nc_path


def _csv_cell(s: str) -> str:
    if any(c in s for c in ',"\n'):
        return '"' + s.replace('"', '""') + '"'
    return s


#: long names of the run table's own columns (the design's and the outputs' columns are named after them)
_COLUMN_NAMES = {"scan": "scan label", "scenario": "scenario name", "row": "row of the design's sample matrix",
                 "error": "why the run failed (empty: it finished)"}


def nc_name(column: str) -> str:
    """A run-table column as a CF variable name (letters, digits and underscores): ``stimulus.K_GPa`` ->
    ``stimulus_K_GPa``; the column's own name is kept in the variable's ``column`` attribute."""
    return re.sub(r"[^A-Za-z0-9_]", "_", column)


def _cf_attrs(study, title: str) -> dict:
    from ..results import ascii_text, history_entry
    return {"Conventions": "CF-1.8", "title": ascii_text(title), "history": history_entry("created"),
            "design": study.design.method, "study_toml": ascii_text(study.text)}


def _write_netcdf(path: Path, study, cols: list[str], recs: list[dict]) -> Path:
    import xarray as xr

    from ..results import ascii_text, guess_units
    from ..units import udunits
    data, encoding = {}, {}
    design = set(study.design.names)
    for c in cols:
        if c == "run":
            continue
        vals = [rec.get(c) for rec in recs]
        name = nc_name(c)
        attrs = {"column": c, "long_name": _COLUMN_NAMES.get(c) or (f"sampled value of {c}" if c in design else
                                                                    c.replace("_", " "))}
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) or v is None for v in vals) and \
                any(v is not None for v in vals):
            attrs["units"] = udunits(guess_units(c.rsplit(".", 1)[-1]))
            data[name] = ("run", np.array([np.nan if v is None else float(v) for v in vals]), attrs)
        else:   # text as netCDF char arrays, which every client (Octave's and MATLAB's too) reads
            data[name] = ("run", np.array([ascii_text("" if v is None else str(v)) for v in vals], dtype=object),
                          attrs)
            encoding[name] = {"dtype": "S1"}
    ds = xr.Dataset(data, coords={"run": ("run", np.array([rec["run"] for rec in recs], dtype=np.int32),
                                          {"long_name": "run id", "units": "1"})},
                    attrs=_cf_attrs(study, f"taichi-bone study {study.name}: one row per run"))
    return _save_dataset(ds, path, "the run table", encoding)


def _save_dataset(ds, path: Path, what: str, encoding: dict | None = None) -> Path:
    """Write an xarray Dataset as NetCDF to a temporary name and rename it (complete or absent)."""
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    try:
        ds.to_netcdf(tmp, encoding=encoding)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise write_error(path, e, what) from None
    return path


def write_fields(out: Path, study, bodies: list) -> Path | None:
    """Gather the fbm fields of the runs that asked for them into ``fields.nc`` (dims run, time, y, z)."""
    if not study.fields:
        return None
    import xarray as xr
    d = Path(out) / CHUNK_DIR
    per_run, times = {}, {}
    for body in bodies:
        p = d / f"{body['key']}-fields.npz"
        if not p.exists():
            continue
        with np.load(p) as z:
            for name in z.files:
                if name.startswith("run"):
                    per_run[int(name[3:])] = z[name]
                    times[int(name[3:])] = z["times_day"]
    if not per_run:
        return None
    from ..results import CALENDAR, TIME_UNITS
    data, coords, encoding = {}, {}, {}
    for rid in sorted(per_run):
        run = study.runs[rid]
        sec = study.scans[run.scan].section
        grid = np.stack([sec.scatter(f) for f in per_run[rid]])
        # sections and scenarios differ in shape and output times: dimensions per scan and per scenario
        t, y, z = f"time_scenario{run.scenario}", f"y_scan{run.scan}", f"z_scan{run.scan}"
        if t not in coords:
            coords[t] = (t, np.asarray(times[rid], dtype=np.float64),
                         {"standard_name": "time", "axis": "T", "calendar": CALENDAR, "units": TIME_UNITS,
                          "long_name": f"time since day 0 of scenario {study.scenarios[run.scenario].name}"})
            encoding[t] = {"_FillValue": None}
        if y not in coords:
            yy, zz = sec.coordinates_mm()
            label = study.scans[run.scan].label
            coords[y] = (y, yy[:, 0], {"units": "mm", "long_name": f"antero-posterior coordinate y of scan {label}"})
            coords[z] = (z, zz[0], {"units": "mm", "long_name": f"medio-lateral coordinate z of scan {label}"})
            encoding[y] = encoding[z] = {"_FillValue": None}
        data[f"fbm_run{rid}"] = ((t, y, z), grid,
                                 {"units": "1", "long_name": f"bone matrix volume fraction of run {rid}",
                                  "scan": study.scans[run.scan].label,
                                  "scenario": study.scenarios[run.scenario].name})
    # times are days: no decoding round trip, the values are written as they are with their CF units
    ds = xr.Dataset(data, coords=coords, attrs=_cf_attrs(study, f"taichi-bone study {study.name}: fbm fields"))
    return _save_dataset(ds, Path(out) / "fields.nc", "the fields", encoding)


def read_table(path) -> list[dict]:
    """Read ``runs.csv`` back (numbers as float, the rest as strings)."""
    with open(path, newline="") as fh:
        recs = []
        for rec in csv.DictReader(fh):
            out = {}
            for k, v in rec.items():
                try:
                    out[k] = float(v)
                except ValueError:
                    out[k] = v
            recs.append(out)
    return recs

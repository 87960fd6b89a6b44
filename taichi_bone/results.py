"""Results on disk: a NetCDF4 file written as each mechanics interval finishes, and a light reader.

The staggered scheme of the paper (§2.4, Fig. 2; docs/model.md §11) produces one snapshot per mechanics
interval. :class:`ResultWriter` appends it to the file and flushes it to the operating system at once (a killed
process loses nothing), and a background thread then waits for the disk (a power cut loses at most the intervals
still on their way), so an interrupted run keeps every finished interval and :meth:`ResultWriter.resume`
continues after the last one. A small CSV of the per-member series (bone area, loads, PTH, ...) grows next to the
file at the same time.

Layout (CF-1.8, checked by a CF checker, VTK's reader and xarray in the tests; docs/results.md):

* dimensions ``time`` (unlimited), ``member`` (K ensemble members), ``y`` (ny), ``z`` (nz), ``label_length``;
* coordinate variables ``time(time)`` (days since the scenario's day 0, written ``0001-01-01`` in the
  ``365_day`` calendar, so year N is the N-th simulated year), ``member(member)`` (index), ``y(y)`` and
  ``z(z)`` (mm, model frame: y antero-posterior, +y anterior; z medio-lateral, +z lateral; docs/model.md §1),
  and the auxiliary label coordinate ``member_label(member, label_length)``;
* snapshot grids ``(time, member, y, z)``, NaN outside the section (time first: VTK's reader, and so
  ParaView, takes only a leading time dimension as time): see :data:`FIELDS`;
* snapshot series ``(time, member)``: see :data:`SERIES`;
* static ``mask(y, z)`` int8, ``fbm_initial(y, z)`` and the per-member parameters ``param_<name>(member)``;
* global attributes: whatever the caller passes (``preset``, ``preset_note``, ``config_toml``,
  ``scenario_json``, ``params_json``, ``provenance_json``, ...; dicts are stored as JSON), plus
  ``Conventions = 'CF-1.8'``, :data:`LAYOUT`, the section geometry and the creation date. Every text attribute
  is ASCII (netCDF ``char``), which every client reads.

A snapshot counts as written once its time is: the writer stores the fields and the series first, syncs, then
stores the time and syncs again. A time still at netCDF's default fill marks a record a crash left behind, so
readers ignore it; a crash or a full disk mid-write costs at most the interval in flight.

Snapshot variables are stored uncompressed with HDF5's Fletcher-32 checksum, one chunk per member, time and
field: compression halved the file but cost more than the kernels at fine grids (``docs/benchmarks.md``),
and the checksums let a reader tell a file cut short by a crash (:class:`DamagedResult`) from a good one;
:func:`salvage` then copies the intact snapshots into a new file. ``nccopy -d 1 -s`` compresses a finished
file losslessly. Files written in the earlier layout (:data:`LAYOUT` 1: ``time_day``, ``y_mm``, ``z_mm``
and member-first grids) are read as they are; :func:`upgrade` rewrites one in this layout.

This module depends only on NumPy, netCDF4, :mod:`taichi_bone.section` and :mod:`taichi_bone.outdir` (the
bottom layer of the layering in docs/CONTRIBUTING.md).
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import datetime as _dt
import errno
import json
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import netCDF4
import numpy as np

from .errors import BadInput
from .fields import FIELDS, SERIES
from .outdir import write_error
from .section import Section
from .units import udunits

__all__ = ["FIELDS", "SERIES", "LAYOUT", "LastState", "Result", "ResultWriter", "DamagedResult", "ascii_text",
           "csv_path_for", "export_member", "guess_units", "open_result", "salvage", "time_days",
           "upgrade"]

#: Storage of the snapshot variables: uncompressed, checksummed (see the module docstring for why).
SNAPSHOT_STORAGE = {"zlib": False, "fletcher32": True}

#: the layout this module writes, stored as the global attribute ``taichi_bone_layout`` (1: the earlier layout,
#: which has no such attribute)
LAYOUT = 2
#: the time coordinate: days since the scenario's day 0, which is 1 January of year 1 in a calendar of 365-day
#: years (the package's year), so the simulated years are the calendar's years 1, 2, ...; year 0 would read more
#: plainly but UDUNITS, and so the NCAS CF checker, rejects it
TIME_UNITS, CALENDAR = "days since 0001-01-01 00:00:00", "365_day"
#: what a time not yet written reads as (netCDF's default fill: a coordinate variable has no _FillValue)
_TIME_FILL = float(netCDF4.default_fillvals["f8"])
#: the longest member label stored (longer ones are cut in the file; the labels_json attribute keeps them whole)
LABEL_LENGTH = 64

#: characters of the package's texts that have a plain ASCII spelling (text attributes are ASCII, see above)
_ASCII = {"§": "Sec. ", "µ": "u", "μ": "mu", "²": "2", "³": "3", "°": " deg", "–": "-", "—": "-", "‘": "'",
          "’": "'", "“": '"', "”": '"', "×": "x", "±": "+/-", "≤": "<=", "≥": ">=", "→": "->", "·": " ",
          "…": "...", "κ": "kappa", "λ": "lambda", "χ": "chi", "ψ": "psi", "Ψ": "Psi", "ε": "eps", "β": "beta",
          "Δ": "Delta"}

_SUFFIX_UNITS = (("_pM_per_day", "pM/day"), ("_per_pM", "1/pM"), ("_per_day", "1/day"), ("_per_m", "1/m"),
                 ("_pM", "pM"), ("_day", "day"), ("_GPa", "GPa"), ("_mm2", "mm2"), ("_mm", "mm"), ("_N", "N"),
                 ("_Nm", "N m"), ("_deg", "degree"), ("_years", "year"))


def guess_units(name: str) -> str:
    """Units from the name's suffix (``kappa_pM_per_day`` -> ``pM/day``); ``'1'`` when none matches."""
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    return {"kappa": "pM/day", "lambda": "1"}.get(name, "1")


def csv_path_for(path) -> Path:
    """The series CSV that goes with a result file: ``series.csv`` in the same folder (one run per folder)."""
    return Path(path).with_name("series.csv")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sync(ds, path: Path) -> None:
    """Flush the dataset to the operating system (the one place that does; tests make it fail)."""
    ds.sync()


@contextlib.contextmanager
def _chunks_written_through():
    """Files opened and variables defined inside have no HDF5 chunk cache. HDF5's default cache (up to 64 MB per
    variable) keeps every chunk written, so a writer's memory would grow with its file (docs/benchmarks.md); without
    it a snapshot grid's chunk goes straight to the file, and the small chunks of the times and series are read
    back and rewritten at each append."""
    saved = netCDF4.get_chunk_cache()
    netCDF4.set_chunk_cache(0, 0, 1.0)
    try:
        yield
    finally:
        netCDF4.set_chunk_cache(*saved)


def _room_for(folder: Path, nbytes: int) -> tuple[bool, int]:
    """``(room, free)``: whether ``folder``'s filesystem has ``nbytes`` free, and how many it has."""
    free = shutil.disk_usage(folder).free
    return free >= nbytes, free


def history_entry(action: str) -> str:
    """One line of a file's CF ``history``: the UTC time and what taichi-bone did (``"created"``)."""
    return f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')} {action} by taichi-bone"


def ascii_text(text: str) -> str:
    """``text`` in ASCII: the package's symbols spelled out (``§`` -> ``Sec.``), anything else ``\\x``-escaped.

    netCDF stores a non-ASCII text attribute as a ``string``, which Octave and MATLAB's ``ncinfo`` cannot read.
    """
    return "".join(_ASCII.get(c, c) for c in text).encode("ascii", "backslashreplace").decode("ascii")


def _attr_value(v: Any) -> Any:
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v, default=_json_default)     # ASCII: JSON escapes what is not
    if isinstance(v, bool):
        return int(v)
    if v is None:
        return ""
    if isinstance(v, str):
        return ascii_text(v)
    if isinstance(v, (int, float, np.integer, np.floating)):
        return v
    return ascii_text(str(v))


def _json_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def earlier_layout(path) -> BadInput:
    """The one sentence for resuming a file of the earlier results layout."""
    return BadInput(f"cannot resume: {str(path)!r} was written in the earlier results layout; "
                    f"`taichi-bone upgrade {path}` rewrites it in the current one (keeping the original), "
                    "then --resume continues it")


class ResultWriter:
    """Append one snapshot per mechanics interval to a NetCDF4 file (and its series CSV), flushing each time.

    Args:
        path: the ``.nc`` file to create (overwritten if present; use :meth:`resume` to continue one).
        section: the simulated :class:`~taichi_bone.section.Section` (grid, mask, coordinates, initial fbm).
        members: per-member parameters ``{name: (K,) array}`` (or ``{name: ((K,) array, units)}``), stored as
            ``(member,)`` variables; K is their common length.
        attrs: global attributes (dicts and lists are stored as JSON text).
        n_members: K when ``members`` is empty (default 1).
        labels: one label per member (default ``member0``, ``member1``, ...), the ``member_label`` coordinate.
        extra_fields, extra_series: more snapshot variables ``{name: (units, long_name)}``.
        write_csv: also grow the series CSV (:func:`csv_path_for`).
    """

    def __init__(self, path, section: Section, members: Mapping[str, Any] | None = None,
                 attrs: Mapping[str, Any] | None = None, *, n_members: int | None = None,
                 labels: Sequence[str] | None = None,
                 extra_fields: Mapping[str, tuple[str, str]] | None = None,
                 extra_series: Mapping[str, tuple[str, str]] | None = None, write_csv: bool = True,
                 _open: netCDF4.Dataset | None = None, _schema: tuple[dict, dict] | None = None):
        self.path = Path(path)
        self.section = section
        self._inside = np.flatnonzero(section.mask)   # once: Section.mask is a property over the whole grid
        self._scratch: np.ndarray | None = None        # (K, ny·nz), NaN outside the section: each field's grid
        self._disk: concurrent.futures.ThreadPoolExecutor | None = None
        self._on_disk: concurrent.futures.Future | None = None   # the background fsync in flight
        self.csv_path = csv_path_for(self.path) if write_csv else None
        if _open is not None:  # resume
            self._ds = _open
            self._read_schema()
            return
        members = dict(members or {})
        vals = {}
        for name, v in members.items():
            arr, units = (v if isinstance(v, tuple) and len(v) == 2 and isinstance(v[1], str) else (v, None))
            arr = np.atleast_1d(np.asarray(arr))
            if arr.ndim != 1:
                raise BadInput(f"member parameter {name!r} must be a (K,) array, got shape {arr.shape}")
            vals[name] = (arr, units or guess_units(name))
        sizes = {a.shape[0] for a, _ in vals.values()}
        if len(sizes) > 1:
            raise BadInput(f"member parameters have different lengths {sorted(sizes)}; give one value per member")
        k = sizes.pop() if sizes else (n_members or 1)
        if n_members is not None and n_members != k:
            raise BadInput(f"n_members = {n_members} but the member parameters have length {k}")
        if _schema is not None:   # upgrade: exactly the variables of the file it copies
            self.fields, self.series = _schema
        else:
            self.fields = {**FIELDS, **dict(extra_fields or {})}
            self.series = {**SERIES, **dict(extra_series or {})}
        self.n_members = int(k)
        labels = [f"member{m}" for m in range(k)] if labels is None else [str(lab) for lab in labels]
        if len(labels) != k:
            raise BadInput(f"{len(labels)} labels for {k} members; give one label per member")
        with _chunks_written_through():       # the file and its variables
            self._create(section, vals, dict(attrs or {}), labels)
        self._n = 0
        self._last_time = -math.inf

    def _create(self, section: Section, members: dict, attrs: dict, labels: list[str]) -> None:
        """Create the file with its schema, and the series CSV with its header."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            ds = netCDF4.Dataset(self.path, "w", format="NETCDF4")
        except OSError as e:
            raise write_error(self.path, e) from None
        ds.set_auto_mask(False)
        self._ds = ds
        try:
            self._define(ds, section, members, attrs, labels)
            ds.sync()
            if self.csv_path is not None:
                with open(self.csv_path, "w", newline="", encoding="utf-8") as f:
                    csv.writer(f).writerow(self._csv_header())
        except OSError as e:
            with contextlib.suppress(Exception):
                ds.close()
            raise write_error(self.path, e) from None
        except Exception:
            ds.close()
            raise

    # -- schema -----------------------------------------------------------------------------------------
    def _define(self, ds, section: Section, members: dict, attrs: dict, labels: list[str]) -> None:
        ny, nz = section.shape
        k = self.n_members
        ds.createDimension("time", None)
        ds.createDimension("member", k)
        ds.createDimension("y", ny)
        ds.createDimension("z", nz)
        ds.createDimension("label_length", LABEL_LENGTH)
        v = ds.createVariable("time", "f8", ("time",), fletcher32=True)
        v.units, v.calendar, v.standard_name, v.axis = TIME_UNITS, CALENDAR, "time", "T"
        v.long_name = "simulated time since the start of the scenario (day 0)"
        v = ds.createVariable("member", "i4", ("member",))
        v.long_name, v.units = "ensemble member index", "1"
        v[:] = np.arange(k, dtype=np.int32)
        v = ds.createVariable("member_label", "S1", ("member", "label_length"))
        v.long_name = "ensemble member label"
        v[:] = netCDF4.stringtochar(np.array([ascii_text(lab)[:LABEL_LENGTH] for lab in labels],
                                             dtype=f"S{LABEL_LENGTH}"))
        v._Encoding = "ascii"    # xarray decodes the characters into str labels
        y = section.y0_mm + section.spacing_mm * np.arange(ny)
        z = section.z0_mm + section.spacing_mm * np.arange(nz)
        # no CF axis: both lie in the section's plane, neither is vertical nor geographic (docs/results.md)
        for name, vals, ln in (("y", y, "antero-posterior coordinate y (+ anterior), model frame"),
                               ("z", z, "medio-lateral coordinate z (+ lateral), model frame")):
            v = ds.createVariable(name, "f8", (name,))
            v.units, v.long_name = "mm", ln
            v[:] = vals
        v = ds.createVariable("mask", "i1", ("y", "z"))
        v.long_name = "1 inside the sub-periosteal section, 0 outside"
        v.flag_values, v.flag_meanings = np.array([0, 1], dtype=np.int8), "outside inside"
        v[:] = section.mask.astype(np.int8)
        v = ds.createVariable("fbm_initial", "f8", ("y", "z"), fill_value=np.nan)
        v.units, v.long_name = "1", "initial bone matrix volume fraction (the input section)"
        v[:] = np.asarray(section.fbm, dtype=np.float64)
        for name, (arr, units) in members.items():
            dtype = "i8" if arr.dtype.kind in "iu" else "f8"
            v = ds.createVariable(f"param_{name}", dtype, ("member",))
            v.units, v.long_name = udunits(units), f"per-member parameter {name}"
            v.parameter_name, v.coordinates = name, "member_label"
            v[:] = arr.astype(np.float64 if dtype == "f8" else np.int64)
        for name, (units, ln) in self.fields.items():
            v = ds.createVariable(name, "f8", ("time", "member", "y", "z"), fill_value=np.nan,
                                  chunksizes=(1, 1, ny, nz), **SNAPSHOT_STORAGE)
            v.units, v.long_name, v.coordinates = udunits(units), ascii_text(ln), "member_label"
        for name, (units, ln) in self.series.items():
            v = ds.createVariable(name, "f8", ("time", "member"), fill_value=np.nan, chunksizes=(64, k),
                                  fletcher32=True)
            v.units, v.long_name, v.coordinates = udunits(units), ascii_text(ln), "member_label"
        ds.setncatts({str(a): _attr_value(b) for a, b in attrs.items()})
        ds.Conventions = "CF-1.8"
        ds.taichi_bone_layout = np.int32(LAYOUT)
        if "title" not in attrs:
            ds.title = "taichi-bone femur mid-shaft remodelling run (Lerebours et al. 2016)"
        ds.history = history_entry("created")
        ds.spacing_mm = float(section.spacing_mm)
        ds.y0_mm, ds.z0_mm = float(section.y0_mm), float(section.z0_mm)
        ds.section_meta_json = json.dumps(section.meta, default=_json_default)
        ds.field_names = " ".join(self.fields)
        ds.series_names = " ".join(self.series)

    def _read_schema(self) -> None:
        ds = self._ds
        self.fields = {n: (ds[n].units, ds[n].long_name) for n in ds.field_names.split()}
        self.series = {n: (ds[n].units, ds[n].long_name) for n in ds.series_names.split()}
        self.n_members = len(ds.dimensions["member"])
        t = _arr(ds["time"]).astype(np.float64)
        n = _n_complete(t)
        self._n = n
        self._last_time = float(t[n - 1]) if n else -math.inf
        if self.csv_path is not None:  # rebuild the CSV from the complete records (it may lag one append)
            with open(self.csv_path, "w", newline="", encoding="utf-8") as f:
                w = csv.writer(f)
                w.writerow(self._csv_header())
                data = {s: np.asarray(ds[s][:n, :], dtype=np.float64) for s in self.series}
                for i in range(n):
                    for m in range(self.n_members):
                        w.writerow(self._csv_row(t[i], m, {s: data[s][i, m] for s in self.series}))

    # -- writing ----------------------------------------------------------------------------------------
    @property
    def n_written(self) -> int:
        """Number of complete snapshots in the file."""
        return self._n

    @property
    def last_time_day(self) -> float | None:
        return None if self._n == 0 else self._last_time

    def _field_layout(self, name: str, shape: tuple) -> str:
        """How a snapshot field of ``shape`` is given: ``"grid"`` (K, ny, nz), ``"nodes"`` (K, n) node values, or
        ``"one grid"`` (ny, nz) for one member; anything else is refused."""
        k, (ny, nz), n = self.n_members, self.section.shape, self._inside.size
        if shape == (k, ny, nz):
            return "grid"
        if shape == (k, n) or (k == 1 and shape == (n,)):
            return "nodes"
        if k == 1 and shape == (ny, nz):
            return "one grid"
        raise BadInput(f"field {name!r} has shape {shape}; expected (K, n) = ({k}, {n}) node values or "
                       f"(K, ny, nz) = ({k}, {ny}, {nz}) grids")

    def _grid(self, name: str, a) -> np.ndarray:
        """``a`` on the (K, ny, nz) grid, to be written at once: node values are scattered into the writer's buffer,
        which the next call reuses (outside the section it stays NaN)."""
        a = np.asarray(a, dtype=np.float64)
        layout = self._field_layout(name, a.shape)
        if layout == "grid":
            return a
        if layout == "one grid":
            return a[None]
        k, (ny, nz) = self.n_members, self.section.shape
        if self._scratch is None:
            self._scratch = np.full((k, ny * nz), np.nan)
        out = self._scratch
        for m, values in enumerate(a.reshape(k, -1)):      # row-major over the mask, as Section.nodes()
            out[m, self._inside] = values                    # per member: a 1-D scatter is the faster one
        return out.reshape(k, ny, nz)

    def append(self, time_day: float, fields: Mapping[str, Any] | None = None,
               series: Mapping[str, Any] | None = None) -> int:
        """Write one snapshot, flush it to the operating system, and have the disk take it in the background.

        Args:
            time_day: simulated time of the snapshot (day), strictly after the previous one.
            fields: ``{name: (K, n) node values (row-major over the mask, as Section.nodes()) or (K, ny, nz)}``;
                names from :data:`FIELDS` (or ``extra_fields``); fields not given stay NaN.
            series: ``{name: (K,) values or a scalar}``; names from :data:`SERIES` (or ``extra_series``).

        Returns:
            The index of the snapshot written.
        """
        fields, series = dict(fields or {}), dict(series or {})
        t = float(time_day)
        if not math.isfinite(t) or t <= self._last_time:
            raise BadInput(f"snapshot time {time_day!r} day must be finite and after the last one "
                           f"({self._last_time} day)")
        for name in fields:
            if name not in self.fields:
                raise BadInput(f"unknown field {name!r}; known fields: {', '.join(self.fields)} "
                               "(declare others with extra_fields=)")
        for name in series:
            if name not in self.series:
                raise BadInput(f"unknown series {name!r}; known series: {', '.join(self.series)} "
                               "(declare others with extra_series=)")
        fields = {name: np.asarray(a, dtype=np.float64) for name, a in fields.items()}
        for name, a in fields.items():       # every value converted and every shape checked before any write
            self._field_layout(name, a.shape)
        vals = {}
        for name, a in series.items():
            a = np.broadcast_to(np.asarray(a, dtype=np.float64), (self.n_members,))
            vals[name] = a
        i, ds = self._n, self._ds
        if ds is None:
            raise BadInput(f"{self.path.name} is closed (an earlier write failed); reopen it with "
                           "ResultWriter.resume")
        need = 16 * (len(self.fields) * self.n_members * self.section.fbm.size + len(self.series) + 1) + (1 << 16)
        room, free = _room_for(self.path.parent, need)
        if not room:  # refuse before writing: a write cut short by a full disk could leave HDF5 half-updated
            self._fail(OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)}: {free / 1e6:.1f} MB free, the next "
                                             f"interval needs {need / 1e6:.1f} MB"))
        if i < len(ds.dimensions["time"]):  # overwriting an incomplete record left by a crash: clear it
            k, (ny, nz) = self.n_members, self.section.shape
            fields = {name: fields.get(name, np.full((k, ny, nz), np.nan)) for name in self.fields}
            for name in self.series:
                vals.setdefault(name, np.full(k, np.nan))
        try:
            for name, a in fields.items():
                ds[name][i, :, :, :] = self._grid(name, a)
            for name, a in vals.items():
                ds[name][i, :] = a
            ds.sync()             # the data on disk before the time that marks it complete
            ds["time"][i] = t
            _sync(ds, self.path)
            if self.csv_path is not None:
                with open(self.csv_path, "a", newline="", encoding="utf-8") as f:
                    w = csv.writer(f)
                    for m in range(self.n_members):
                        w.writerow(self._csv_row(t, m, {s: (vals[s][m] if s in vals else np.nan)
                                                        for s in self.series}))
            self._to_disk_in_background()
        except (OSError, RuntimeError) as e:  # netCDF4 reports HDF5 write failures as RuntimeError
            if isinstance(e, RuntimeError) and shutil.disk_usage(self.path.parent).free < need:
                e = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self._fail(e)
        self._n, self._last_time = i + 1, t
        return i

    def _fail(self, exc: Exception) -> None:
        """Close the file after a failed write and raise the one sentence: what failed, what is kept, what to do."""
        with contextlib.suppress(Exception):
            self._ds.close()
        self._ds = None
        with contextlib.suppress(Exception):
            self._stop_disk_thread()
        with contextlib.suppress(BadInput):   # what the file holds now (an interval whose time was stored counts)
            done = Result(self.path)
            self._n, self._last_time = done.n_times, float(done.times[-1]) if done.n_times else -math.inf
        kept = (f"the {self._n} intervals up to day {self._last_time:g} are kept and --resume continues from there"
                if self._n else "no interval was complete yet")
        if not isinstance(exc, OSError):
            exc = OSError(errno.EIO, str(exc))
        raise BadInput(f"{write_error(self.path, exc, 'the next interval')}; {kept}") from None

    def _csv_header(self) -> list[str]:
        return ["time_day", "member", *self.series]

    @staticmethod
    def _csv_row(t, m, values: dict) -> list:
        return [repr(float(t)), m, *(repr(float(v)) if np.isfinite(v) else "" for v in values.values())]

    def set_static(self, grids: Mapping[str, Any], units: Mapping[str, str] | None = None) -> None:
        """Store time-independent grids (e.g. ``fbm0``, ``psi0_micro_GPa``) as ``static_<name>`` variables.

        Args:
            grids: ``{name: (ny, nz) grid, (n,) node values, (K, ny, nz) or (K, n)}``; a 2-D (ny, nz) or 1-D
                input is stored on ``(y, z)``, a per-member input on ``(member, y, z)``.
            units: units per name (default: from the name's suffix, :func:`guess_units`).
        """
        ds, (ny, nz) = self._ds, self.section.shape
        n = int(self.section.mask.sum())
        for name, a in grids.items():
            a = np.asarray(a, dtype=np.float64)
            if a.shape == (ny, nz) or a.shape == (n,):
                g = a if a.shape == (ny, nz) else self.section.scatter(a)
                dims = ("y", "z")
            else:
                g, dims = self._grid(name, a), ("member", "y", "z")
            var = f"static_{name}"
            if var not in ds.variables:
                v = ds.createVariable(var, "f8", dims, fill_value=np.nan, zlib=True, complevel=4)
                v.units = udunits((units or {}).get(name, guess_units(name)))
                v.long_name, v.static_name = f"time-independent field {name}", name
                if "member" in dims:
                    v.coordinates = "member_label"
            elif ds[var].dimensions != dims:
                raise BadInput(f"static field {name!r} was stored on {ds[var].dimensions}, now given on {dims}")
            ds[var][...] = g
        ds.sync()
        _fsync(self.path)

    def set_attrs(self, **attrs) -> None:
        """Add or change global attributes (e.g. a final status) and sync."""
        self._ds.setncatts({k: _attr_value(v) for k, v in attrs.items()})
        self._ds.sync()

    # -- lifetime ---------------------------------------------------------------------------------------
    @classmethod
    def resume(cls, path, write_csv: bool = True) -> ResultWriter:
        """Reopen a result file to append after its last complete snapshot (incomplete ones are overwritten)."""
        p = Path(path)
        if not p.is_file():
            raise BadInput(f"cannot resume: {str(p)!r} does not exist; start a new run instead")
        try:
            with _chunks_written_through():
                ds = netCDF4.Dataset(p, "a")
            ds.set_auto_mask(False)
        except PermissionError as e:
            raise write_error(p, e) from None
        except OSError as e:
            raise _damage(p, e) or BadInput(f"cannot resume: {str(p)!r} is not a readable NetCDF4 result ({e})") \
                from None
        if "field_names" not in ds.ncattrs():
            ds.close()
            raise BadInput(f"cannot resume: {str(p)!r} is not a taichi-bone result file")
        if _layout(ds).version != LAYOUT:
            ds.close()
            raise earlier_layout(p)
        return cls(p, _section_from(ds), write_csv=write_csv, _open=ds)

    def _to_disk(self) -> None:
        """Wait until the file and its series CSV are on the disk."""
        _fsync(self.path)
        if self.csv_path is not None and self.csv_path.exists():
            _fsync(self.csv_path)

    def _to_disk_in_background(self) -> None:
        """Start :meth:`_to_disk` on the writer's thread unless it is still busy with an earlier interval (then the
        next interval, or :meth:`close`, asks again); a failed one raises here. The fsync releases the GIL, so the
        disk takes the file while the kernels run instead of holding them up (docs/benchmarks.md)."""
        done = self._on_disk
        if done is not None:
            if not done.done():
                return
            done.result()
        if self._disk is None:
            self._disk = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="taichi-bone-fsync")
        self._on_disk = self._disk.submit(self._to_disk)

    def _stop_disk_thread(self) -> None:
        """Wait for the background fsync in flight (its error, if any, is raised) and end the thread."""
        done, self._on_disk = self._on_disk, None
        pool, self._disk = self._disk, None
        try:
            if done is not None:
                done.result()
        finally:
            if pool is not None:
                pool.shutdown(wait=True)

    def close(self) -> None:
        """Close the file and wait until it is on the disk."""
        ds, self._ds = self._ds, None
        if ds is not None and ds.isopen():
            try:
                try:
                    ds.close()
                finally:
                    self._stop_disk_thread()
                self._to_disk()
            except (RuntimeError, OSError) as e:
                raise write_error(self.path, e if isinstance(e, OSError) else OSError(errno.EIO, str(e))) from None

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


class DamagedResult(BadInput):
    """A result file that cannot be read as written: cut short (a crash or a full disk while writing) or with a
    failed checksum. :func:`salvage` copies what is intact.

    Attributes:
        path: the file. size: its length (bytes). expected: the length its HDF5 superblock records (None when
            the file is not cut short).
    """

    def __init__(self, path, detail: str, expected: int | None = None):
        self.path, self.size, self.expected = Path(path), Path(path).stat().st_size, expected
        what = (f"is cut short ({self.size} of {expected} bytes, probably by a crash while it was written)"
                if expected else f"is damaged ({detail})")
        super().__init__(f"{str(self.path)!r} {what}; `taichi-bone view` shows its intact intervals and --resume "
                         "repairs it (the damaged file is kept beside it)")


def _stored_eof(path: Path) -> int | None:
    """The end-of-file address in the HDF5 superblock (bytes), or None for a file that is not HDF5."""
    with open(path, "rb") as f:
        head = f.read(64)
    if not head.startswith(_HDF5_SIGNATURE) or len(head) < 48:
        return None
    version = head[8]
    if version in (0, 1):   # superblock v0/v1: size of offsets at byte 13, then base, free-space, EOF addresses
        size, at = head[13], (40 if version == 0 else 44)
    else:                   # v2/v3: size of offsets at byte 9, then base, extension, EOF addresses
        size, at = head[9], 28
    if size != 8:
        return None
    return int.from_bytes(head[at:at + 8], "little")


def _damage(path: Path, exc: Exception) -> DamagedResult | None:
    """The :class:`DamagedResult` that explains a failed open or read of ``path`` (None: not a damaged HDF5 file)."""
    eof = _stored_eof(path)
    if eof is None:
        return None
    size = path.stat().st_size
    return DamagedResult(path, str(exc), expected=eof if eof > size else None)


def _intact_count(ds) -> int:
    """Leading snapshots whose time, fields and series all read back (checksums pass) with increasing times."""
    lay = _layout(ds)
    try:
        t = _arr(ds[lay.time]).astype(np.float64)
    except (RuntimeError, OSError):
        return 0
    names = ds.field_names.split() + ds.series_names.split()
    last = -math.inf
    for i in range(_n_complete(t)):
        if not t[i] > last:
            return i
        try:
            for name in names:
                ds[name][lay.at(i, slice(None))]
        except (RuntimeError, OSError, IndexError):
            return i
        last = t[i]
    return _n_complete(t)


def _copy(src, dest: Path, n: int, member: int | None = None, attrs: Mapping[str, Any] | None = None) -> None:
    """Write ``src`` with its first ``n`` time records (and only ``member``, when given) into a new file ``dest``:
    same schema, storage and attributes, ``attrs`` changed."""
    take = {"time": slice(0, n)}
    if member is not None:
        take["member"] = slice(member, member + 1)
    tmp = dest.with_name(dest.name + ".part")
    dst = netCDF4.Dataset(tmp, "w", format="NETCDF4")
    try:
        dst.set_auto_mask(False)
        for ds in (src, dst):       # the member labels' characters as stored, not decoded into strings
            ds.set_auto_chartostring(False)
        for name, dim in src.dimensions.items():
            dst.createDimension(name, None if dim.isunlimited() else (1 if name in take else len(dim)))
        for name, v in src.variables.items():
            f = v.filters() or {}
            chunks = v.chunking()
            if chunks not in ("contiguous", None):   # a chunk no larger than the member dimension it now has
                chunks = [min(c, 1) if d == "member" and member is not None else c
                          for c, d in zip(chunks, v.dimensions)]
            kw = {"zlib": bool(f.get("zlib")), "shuffle": bool(f.get("shuffle")),
                  "fletcher32": bool(f.get("fletcher32")), "complevel": int(f.get("complevel") or 4),
                  "chunksizes": None if chunks in ("contiguous", None) else chunks}
            var_attrs = {a: v.getncattr(a) for a in v.ncattrs()}
            w = dst.createVariable(name, v.dtype, v.dimensions, fill_value=var_attrs.pop("_FillValue", None), **kw)
            w.setncatts(var_attrs)
            if n or "time" not in v.dimensions:
                w[tuple(slice(0, n) if d == "time" else slice(None) for d in v.dimensions)] = \
                    v[tuple(take.get(d, slice(None)) for d in v.dimensions)]
        dst.setncatts({**{a: src.getncattr(a) for a in src.ncattrs()}, **dict(attrs or {})})
    finally:
        dst.close()
    os.replace(tmp, dest)


def salvage(path, dest) -> int:
    """Copy the intact snapshots of a damaged result file into a new file.

    A file cut short is first extended with zeros (on a scratch copy) to the length its superblock records, so
    that HDF5 opens it; snapshots are intact up to the first whose time, fields or series fail to read or whose
    checksum fails (the zeros never pass).

    Args:
        path: the damaged result file (left unchanged).
        dest: the new file (replaced atomically when the copy is complete).

    Returns:
        The number of intact snapshots in ``dest``.

    Raises:
        BadInput: nothing of the file can be read (its header or coordinates are lost).
    """
    path, dest = Path(path), Path(dest)
    scratch = dest.with_name(dest.name + ".scratch")
    shutil.copyfile(path, scratch)
    try:
        eof = _stored_eof(scratch) or 0
        if eof > scratch.stat().st_size:
            os.truncate(scratch, eof)
        try:
            ds = netCDF4.Dataset(scratch, "r")
        except OSError as e:
            raise BadInput(f"{str(path)!r} is damaged beyond repair ({e}); rerun with --overwrite") from None
        try:
            ds.set_auto_mask(False)
            n = _intact_count(ds)
            _copy(ds, dest, n)
        except (RuntimeError, OSError) as e:
            raise BadInput(f"{str(path)!r} is damaged beyond repair (its header or coordinates do not read: {e}); "
                           "rerun with --overwrite") from None
        finally:
            ds.close()
    finally:
        scratch.unlink(missing_ok=True)
    return n


def time_days(ds) -> np.ndarray:
    """The snapshot times of a result file opened with xarray (day since the scenario's day 0), whether xarray
    decoded them into dates (its default) or not."""
    t = np.asarray(ds["time"].values)
    if t.dtype.kind == "O":
        import cftime
        return np.asarray(cftime.date2num(list(t), TIME_UNITS, CALENDAR), dtype=np.float64)
    return t.astype(np.float64)


def export_member(path, member, dest) -> Path:
    """Write one ensemble member of a result file as a single-member result file (same layout and attributes),
    for readers that take one section per file.

    Args:
        path: the result file. member: the member's label or index. dest: the new file (not replaced).

    Returns:
        ``dest``.
    """
    path, dest = Path(path), Path(dest)
    if dest.exists():
        raise BadInput(f"{str(dest)!r} exists; choose another file or remove it first")
    res = Result(path)
    if res.layout != LAYOUT:
        raise BadInput(f"{str(path)!r} is in the earlier results layout; `taichi-bone upgrade {path}` first")
    labels = [str(lab) for lab in res.attrs.get("labels_json") or range(res.n_members)]
    key = str(member)
    if key in labels:
        m = labels.index(key)
    elif key.isdigit() and int(key) < res.n_members:
        m = int(key)
    else:
        raise BadInput(f"no member {member!r} in {path.name}; its members are {', '.join(labels)} "
                       f"(or an index 0-{res.n_members - 1})")
    with res._dataset() as ds:
        _copy(ds, dest, res.n_times, member=m, attrs={"labels_json": json.dumps([labels[m]])})
    return dest


#: global attributes the writer sets itself (not copied by :func:`upgrade`)
_WRITER_ATTRS = ("Conventions", "history", "spacing_mm", "y0_mm", "z0_mm", "section_meta_json", "field_names",
                 "series_names", "taichi_bone_layout")


def upgrade(path) -> Path:
    """Rewrite a result file of the earlier layout in the current one (:data:`LAYOUT`), in place.

    The original is kept beside it as ``<name>.layout1.nc``; every snapshot, parameter, static field and attribute
    is copied, the units in UDUNITS spelling. ``view``, the API and ``--resume`` then take the file as new.

    Returns:
        The path of the kept original.

    Raises:
        BadInput: the file is not a result, is damaged, or is in the current layout already.
    """
    path = Path(path)
    old = Result(path)
    if old.layout == LAYOUT:
        raise BadInput(f"{str(path)!r} is in the current results layout already; nothing to upgrade")
    kept = path.with_name(f"{path.stem}.layout{old.layout}{path.suffix}")
    if kept.exists():
        raise BadInput(f"{str(kept)!r} exists; move it away to upgrade {path.name} again")
    with old._dataset() as ds:
        members = {ds[v].parameter_name: (_arr(ds[v]), ds[v].units) for v in ds.variables if v.startswith("param_")}
        attrs = {a: ds.getncattr(a) for a in ds.ncattrs() if a not in _WRITER_ATTRS}
        schema = ({n: (ds[n].units, ds[n].long_name) for n in old.field_names},
                  {n: (ds[n].units, ds[n].long_name) for n in old.series_names})
        static = {ds[v].static_name: (_arr(ds[v]).astype(np.float64), ds[v].units)
                  for v in ds.variables if v.startswith("static_")}
        history = getattr(ds, "history", "")
    labels = old.attrs.get("labels_json") or None
    tmp = path.with_name(path.name + ".upgrade")
    writer = ResultWriter(tmp, old.section(), members, attrs, n_members=old.n_members, labels=labels,
                          write_csv=False, _schema=schema)   # the writer spells the units as UDUNITS does
    try:
        for i, t in enumerate(old.times):
            writer.append(float(t), {n: old.field(n, i) for n in old.field_names},
                          {n: old.series(n)[:, i] for n in old.series_names})
        for name, (a, units) in static.items():
            writer.set_static({name: a}, {name: units})
        writer.set_attrs(history=f"{history}\n{history_entry(f'upgraded to results layout {LAYOUT}')}")
    finally:
        writer.close()
    os.replace(path, kept)
    os.replace(tmp, path)
    return kept


def _n_complete(t: np.ndarray) -> int:
    """Snapshots 0..n-1 are complete: the leading run of times written (finite, and not the fill)."""
    bad = ~(np.isfinite(t) & (t < _TIME_FILL))
    return int(np.argmax(bad)) if bad.any() else int(t.size)


class _Layout(NamedTuple):
    """Where a file keeps its time and coordinates, and the order of a snapshot variable's first two axes."""

    version: int
    time: str
    y: str
    z: str
    member_first: bool

    def at(self, t, m) -> tuple:
        """The index of time ``t`` and member ``m`` in this layout's axis order."""
        return (m, t) if self.member_first else (t, m)

    def read(self, v, t, m) -> np.ndarray:
        """``v`` at time ``t`` and member ``m`` as float64, the member axis first when both are slices."""
        a = np.asarray(v[self.at(t, m)], dtype=np.float64)
        if not self.member_first and isinstance(t, slice) and isinstance(m, slice):
            a = np.swapaxes(a, 0, 1)
        return a


def _layout(ds) -> _Layout:
    if "taichi_bone_layout" in ds.ncattrs():
        return _Layout(int(ds.taichi_bone_layout), "time", "y", "z", False)
    return _Layout(1, "time_day", "y_mm", "z_mm", True)


def _section_from(ds) -> Section:
    fbm0 = _arr(ds["fbm_initial"]).astype(np.float64)
    meta = json.loads(getattr(ds, "section_meta_json", "{}") or "{}")
    return Section(fbm=fbm0, spacing_mm=float(ds.spacing_mm), y0_mm=float(ds.y0_mm), z0_mm=float(ds.z0_mm),
                   meta=meta)


def _arr(v) -> np.ndarray:
    a = v[...]
    if np.ma.isMaskedArray(a):
        a = a.filled(np.nan) if a.dtype.kind == "f" else a.data
    return np.asarray(a)


class LastState(NamedTuple):
    """The last complete snapshot of a result file."""

    time_day: float
    fields: dict


class Result:
    """Read access to a result file, as NumPy arrays. Only complete snapshots are visible.

    The file is opened only for the duration of each read, so a :class:`Result` never blocks a writer
    (resume in the same process, or the running simulation); :meth:`refresh` picks up snapshots written since.

    Attributes:
        path: the file. times: (nt,) snapshot times (day). y_mm (ny,), z_mm (nz,): model-frame coordinates.
        mask: (ny, nz) bool. attrs: global attributes (``*_json`` and ``provenance`` decoded).
        layout: the file's results layout (:data:`LAYOUT`, or 1 for a file written before it).
        members: per-member parameters ``{name: (K,) array}``. n_members: K.
        field_names, series_names, static_names: the stored variables.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise BadInput(f"result file {str(self.path)!r} does not exist; check the path")
        with self._dataset() as ds:
            if "field_names" not in ds.ncattrs():
                raise BadInput(f"{str(self.path)!r} is not a taichi-bone result file (no field_names attribute)")
            self._layout = _layout(ds)
            self.layout = self._layout.version
            self.y_mm, self.z_mm = _arr(ds[self._layout.y]), _arr(ds[self._layout.z])
            self.mask = _arr(ds["mask"]).astype(bool)
            self.n_members = len(ds.dimensions["member"])
            self.field_names = ds.field_names.split()
            self.series_names = ds.series_names.split()
            self.members = {ds[v].parameter_name: _arr(ds[v]) for v in ds.variables if v.startswith("param_")}
            self._section = _section_from(ds)
            self._read_changing(ds)

    @contextlib.contextmanager
    def _dataset(self):
        try:
            ds = netCDF4.Dataset(self.path, "r")
        except OSError as e:
            raise _damage(self.path, e) or BadInput(f"{str(self.path)!r} is not a readable NetCDF4 file ({e})") \
                from None
        try:
            ds.set_auto_mask(False)
            yield ds
        except RuntimeError as e:  # an HDF5 read error: a failed checksum or a lost chunk
            raise DamagedResult(self.path, str(e)) from None
        finally:
            ds.close()

    def _read_changing(self, ds) -> None:
        t = _arr(ds[self._layout.time]).astype(np.float64)
        self.n_times = _n_complete(t)
        self.times = t[: self.n_times]
        self.static_names = ["fbm_initial"] + [ds[v].static_name for v in ds.variables if v.startswith("static_")]
        self._units = {v: getattr(ds[v], "units", "") for v in ds.variables}
        self.attrs = {}
        for k in ds.ncattrs():
            val = ds.getncattr(k)
            if isinstance(val, str) and (k.endswith("_json") or k == "provenance"):
                try:
                    val = json.loads(val) if val else None
                except json.JSONDecodeError:
                    pass
            self.attrs[k] = val

    def refresh(self) -> int:
        """Re-read the snapshot count (a run may still be writing); returns the number of snapshots."""
        with self._dataset() as ds:
            self._read_changing(ds)
        return self.n_times

    def static(self, name: str) -> np.ndarray:
        """A time-independent grid: (ny, nz) or (K, ny, nz)."""
        self._check(name, self.static_names)
        with self._dataset() as ds:
            return _arr(ds[name if name == "fbm_initial" else f"static_{name}"]).astype(np.float64)

    def units(self, name: str) -> str:
        """The ``units`` attribute of a variable (``static_`` names without the prefix work too)."""
        return self._units.get(name, self._units.get(f"static_{name}", ""))

    def section(self) -> Section:
        """The initial section (grid, spacing, origin, meta) the run started from."""
        return self._section

    def _check(self, name: str, kind: list[str]) -> None:
        if name not in kind:
            raise BadInput(f"{name!r} is not in {self.path.name}; available: {', '.join(kind)}")

    def field(self, name: str, time_index: int | slice | None = None, member: int | None = None) -> np.ndarray:
        """A snapshot grid variable.

        Returns:
            ``(K, nt, ny, nz)`` by default; the member and/or time axis is dropped when an int is given.
            NaN outside the section and where the field was not written.
        """
        self._check(name, self.field_names)
        m = slice(None) if member is None else member
        with self._dataset() as ds:
            v = ds[name]
            if isinstance(time_index, (int, np.integer)):
                i = range(self.n_times)[time_index]  # IndexError past the complete snapshots
                return self._layout.read(v, i, m)
            a = self._layout.read(v, slice(0, self.n_times), m)
        if time_index is None:
            return a
        return a[time_index] if member is not None else a[:, time_index]

    def has_data(self, name: str) -> bool:
        """True when the field or series holds a finite value in the first complete snapshot."""
        if self.n_times == 0 or (name not in self.field_names and name not in self.series_names):
            return False
        if name in self.field_names:
            return bool(np.isfinite(self.field(name, 0)).any())
        return bool(np.isfinite(self.series(name)[:, 0]).any())

    def series(self, name: str, member: int | None = None) -> np.ndarray:
        """A snapshot series: ``(K, nt)``, or ``(nt,)`` for one member."""
        self._check(name, self.series_names)
        with self._dataset() as ds:
            a = self._layout.read(ds[name], slice(0, self.n_times), slice(None))
        return a if member is None else a[member]

    def last_state(self, as_nodes: bool = False) -> LastState:
        """The last complete snapshot, for a restart: ``time_day, fields = result.last_state()``.

        Args:
            as_nodes: give fields as (K, n) node arrays (row-major over the mask, as ``Section.nodes()``)
                instead of (K, ny, nz) grids.

        Returns:
            :class:`LastState` ``(time_day, fields)``; fields that hold no data are left out. The series of
            that snapshot are ``result.series(name)[:, -1]``.
        """
        if self.n_times == 0:
            raise BadInput(f"{self.path.name} holds no complete snapshot; start the run afresh")
        i = self.n_times - 1
        fields = {}
        for name in self.field_names:
            g = self.field(name, i)
            if np.isfinite(g).any():
                fields[name] = g[:, self.mask] if as_nodes else g
        return LastState(float(self.times[i]), fields)

    def close(self) -> None:
        """Nothing to release (the file is open only during reads); kept for the context-manager protocol."""

    def __enter__(self) -> Result:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_result(path) -> Result:
    """Open a result file for reading (see :class:`Result`)."""
    return Result(path)

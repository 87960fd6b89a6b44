"""Reading a results file through xarray: :func:`open_dataset` (the file's complete snapshots as an
``xarray.Dataset``, decoded as ``xarray.open_dataset`` decodes it), :class:`Result` (NumPy arrays from it, for the
viewer, resume and repair) and :func:`time_days`."""
from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import BadInput
from ..section import Section
from .layout import CALENDAR, TIME_UNITS, _n_complete, _section_from, reading


def time_days(ds) -> np.ndarray:
    """The snapshot times of a result file opened with xarray (day since the scenario's day 0), whether xarray
    decoded them into dates (its default) or not."""
    t = np.asarray(ds["time"].values)
    if t.dtype.kind == "O":
        import cftime
        return np.asarray(cftime.date2num(list(t), TIME_UNITS, CALENDAR), dtype=np.float64)
    return t.astype(np.float64)


def open_dataset(path, decode_times: bool = True):
    """A result file's complete snapshots as a lazy ``xarray.Dataset``, decoded as ``xarray.open_dataset`` does
    (with ``decode_times=False`` the times stay the stored days, exactly: dates resolve to 1 µs only).

    Two things xarray cannot do alone: a record a crash left in flight (its time still netCDF's fill, which xarray
    cannot decode as a date) is left out, and a file of the earlier layout (``time_day``, ``y_mm``, ``z_mm``,
    member-first grids) comes with this layout's coordinates and axis order ``(time, member, y, z)``.

    Close it (a ``with`` block) before the file is written again: an open dataset holds the file.

    Raises:
        BadInput: the file does not exist or is not a taichi-bone result. DamagedResult: it is cut short.
    """
    import xarray as xr
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"result file {str(path)!r} does not exist; check the path")
    with reading(path):
        raw = xr.open_dataset(path, engine="netcdf4", decode_times=False)
    if "field_names" not in raw.attrs:
        raw.close()
        raise BadInput(f"{str(path)!r} is not a taichi-bone result file (no field_names attribute)")
    if "taichi_bone_layout" not in raw.attrs:   # layout 1: its coordinates had other names
        raw = raw.assign_coords(time=raw["time_day"], y=raw["y_mm"], z=raw["z_mm"]).drop_vars(
            ["time_day", "y_mm", "z_mm"]).transpose("time", "member", ...)
    with reading(path):
        n = _n_complete(raw["time"].values.astype(np.float64))
    return xr.decode_cf(raw.isel(time=slice(0, n)), decode_times=decode_times)


class LastState(NamedTuple):
    """The last complete snapshot of a result file."""

    time_day: float
    fields: dict


def _decoded(attrs) -> dict:
    """Global attributes with the ``*_json`` ones and ``provenance`` decoded."""
    out = {}
    for k, val in attrs.items():
        if isinstance(val, str) and (k.endswith("_json") or k == "provenance"):
            with contextlib.suppress(json.JSONDecodeError):
                val = json.loads(val) if val else None
        out[k] = val
    return out


class Result:
    """A result file's complete snapshots as NumPy arrays, read from :func:`open_dataset`.

    The file is opened only for the duration of each read, so a :class:`Result` never blocks a writer
    (resume in the same process, or the running simulation); :meth:`refresh` picks up snapshots written since.

    Attributes:
        path: the file. times: (nt,) snapshot times (day). y_mm (ny,), z_mm (nz,): model-frame coordinates.
        mask: (ny, nz) bool. attrs: global attributes (``*_json`` and ``provenance`` decoded).
        layout: the file's results layout (:data:`LAYOUT`, or 1 for a file written before it).
        members: per-member parameters ``{name: (K,) array}``. n_members: K.
        field_names, series_names: the stored snapshot variables (the static ones, their units and the rest:
            :meth:`dataset`).
    """

    def __init__(self, path):
        self.path = Path(path)
        with self.dataset(decode_times=False) as ds:
            self.layout = int(ds.attrs.get("taichi_bone_layout", 1))
            self.y_mm, self.z_mm = ds["y"].values, ds["z"].values
            self.mask = ds["mask"].values.astype(bool)
            self.n_members = ds.sizes["member"]
            self.field_names = ds.attrs["field_names"].split()
            self.series_names = ds.attrs["series_names"].split()
            self.members = {v.attrs["parameter_name"]: v.values for k, v in ds.data_vars.items()
                            if k.startswith("param_")}
            self._section = _section_from(ds)
            self._read_changing(ds)

    @contextlib.contextmanager
    def dataset(self, decode_times: bool = True):
        """The file's :func:`open_dataset`, closed after the block; a failed read is a :class:`DamagedResult`.
        The reads of this class keep the stored times (``decode_times=False``)."""
        ds = open_dataset(self.path, decode_times)
        try:
            with reading(self.path):
                yield ds
        finally:
            ds.close()

    def _read_changing(self, ds) -> None:
        self.times = time_days(ds)
        self.n_times = self.times.size
        self.attrs = _decoded(ds.attrs)
        self._with_data = None

    def refresh(self) -> int:
        """Re-read the snapshot count (a run may still be writing); returns the number of snapshots."""
        with self.dataset(decode_times=False) as ds:
            self._read_changing(ds)
        return self.n_times

    def _check(self, name: str, kind: list[str]) -> None:
        if name not in kind:
            raise BadInput(f"{name!r} is not in {self.path.name}; available: {', '.join(kind)}")

    def section(self) -> Section:
        """The initial section (grid, spacing, origin, meta) the run started from."""
        return self._section

    def field(self, name: str, time_index: int | slice | None = None, member: int | None = None) -> np.ndarray:
        """A snapshot grid variable.

        Returns:
            ``(K, nt, ny, nz)`` by default; the member and/or time axis is dropped when an int is given.
            NaN outside the section and where the field was not written.
        """
        self._check(name, self.field_names)
        if isinstance(time_index, (int, np.integer)):
            range(self.n_times)[time_index]   # IndexError past the complete snapshots
        with self.dataset(decode_times=False) as ds:
            v = ds[name].isel(time=slice(None) if time_index is None else time_index,
                              member=slice(None) if member is None else member)
            return v.transpose(*[d for d in ("member", "time", "y", "z") if d in v.dims]).values.astype(np.float64)

    def series(self, name: str, member: int | None = None) -> np.ndarray:
        """A snapshot series: ``(K, nt)``, or ``(nt,)`` for one member."""
        self._check(name, self.series_names)
        with self.dataset(decode_times=False) as ds:
            a = ds[name].transpose("member", "time").values.astype(np.float64)
        return a if member is None else a[member]

    def has_data(self, name: str) -> bool:
        """True when the field or series holds a finite value in the first complete snapshot."""
        if self._with_data is None:    # every name in one read
            self._with_data = set()
            if self.n_times:
                with self.dataset(decode_times=False) as ds:
                    first = ds[self.field_names + self.series_names].isel(time=0)
                    self._with_data = {n for n in first.data_vars if np.isfinite(first[n].values).any()}
        return name in self._with_data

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
        fields = {}
        with self.dataset(decode_times=False) as ds:
            last = ds[self.field_names].isel(time=self.n_times - 1).transpose("member", "y", "z")
            for name in self.field_names:
                g = last[name].values.astype(np.float64)
                if np.isfinite(g).any():
                    fields[name] = g[:, self.mask] if as_nodes else g
        return LastState(float(self.times[-1]), fields)

    def close(self) -> None:
        """Nothing to release (the file is open only during reads); kept for the context-manager protocol."""

    def __enter__(self) -> Result:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_result(path) -> Result:
    """Open a result file for reading (see :class:`Result`)."""
    return Result(path)

"""The results file's layout, shared by its writer, reader and repair: names, units, CF attributes, how a
record counts as written, how a damaged file is recognised (docs/results.md)."""
from __future__ import annotations

import contextlib
import datetime as _dt
import json
from pathlib import Path
from typing import Any, NamedTuple

import netCDF4
import numpy as np

from ..errors import BadInput
from ..section import Section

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


@contextlib.contextmanager
def reading(path: Path):
    """Turn a failed open or read of the result file ``path`` into the one sentence: a :class:`DamagedResult`
    for a cut-short file or a failed checksum, else a file that is not NetCDF4."""
    try:
        yield
    except OSError as e:
        raise _damage(path, e) or BadInput(f"{str(path)!r} is not a readable NetCDF4 file ({e})") from None
    except RuntimeError as e:  # an HDF5 read error: a failed checksum or a lost chunk
        raise DamagedResult(path, str(e)) from None


def _n_complete(t: np.ndarray) -> int:
    """Snapshots 0..n-1 are complete: the leading run of times written (finite, and not the fill)."""
    bad = ~(np.isfinite(t) & (t < _TIME_FILL))
    return int(np.argmax(bad)) if bad.any() else int(t.size)


class _Layout(NamedTuple):
    """Where a file keeps its time, and the order of a snapshot variable's first two axes."""

    version: int
    time: str
    member_first: bool

    def at(self, t, m) -> tuple:
        """The index of time ``t`` and member ``m`` in this layout's axis order."""
        return (m, t) if self.member_first else (t, m)


def _layout(ds) -> _Layout:
    if "taichi_bone_layout" in ds.ncattrs():
        return _Layout(int(ds.taichi_bone_layout), "time", False)
    return _Layout(1, "time_day", True)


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

"""The package's on-disk cache: results that are slow to compute and never change for the same inputs and code.

Two kinds of entries live there: prepared sections (:mod:`taichi_bone.scan.cache`) and the App. B reference steady
state of the cell model (:func:`taichi_bone.cells.stored_old_model_steady_state`, whose root solve needs SciPy's
``optimize``, a slow import for a run's start-up; docs/benchmarks.md). An entry's key holds every input, the
package version and the source of the code that computes it, so only the exact inputs and code that made an entry
find it. Entries are written to a temporary file and renamed into place (atomic on one file
system); one that does not read back whole is deleted and recomputed; a failed write only costs the saving.

The folder is ``$TAICHI_BONE_CACHE_DIR`` when set, else the user cache folder (``$XDG_CACHE_HOME/taichi-bone``,
``~/.cache/taichi-bone``; ``%LOCALAPPDATA%\\taichi-bone`` on Windows, ``~/Library/Caches/taichi-bone`` on
macOS). ``TAICHI_BONE_CACHE_DIR=off`` disables it.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import BinaryIO

_SOURCE_FINGERPRINTS: dict[tuple[str, ...], str] = {}


def cache_dir() -> Path | None:
    """The cache folder, or None when caching is off."""
    env = os.environ.get("TAICHI_BONE_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    if sys.platform.startswith("win"):
        base = Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local"))
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "taichi-bone"


def source_fingerprint(files: Iterable[Path]) -> str:
    """SHA-256 of the names and bytes of source files (once per process): edited code never reads an old entry."""
    files = tuple(sorted(Path(f).resolve() for f in files))
    key = tuple(map(str, files))
    if key not in _SOURCE_FINGERPRINTS:
        h = hashlib.sha256()
        for f in files:
            h.update(f.name.encode())
            h.update(f.read_bytes())
        _SOURCE_FINGERPRINTS[key] = h.hexdigest()
    return _SOURCE_FINGERPRINTS[key]


def entry_key(parts: dict) -> str:
    """The key of an entry: SHA-256 of its inputs (JSON, sorted) and the package version."""
    from taichi_bone import __version__
    blob = json.dumps({**parts, "version": __version__}, sort_keys=True, default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()


def write_atomic(name: str, write: Callable[[BinaryIO], None]) -> Path | None:
    """Write the entry ``name`` of the cache folder with ``write(file)`` into a temporary file, then rename it into
    place; the entry's path, or None when caching is off or the write failed (it only costs the saving)."""
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name[:16]}.", suffix=".tmp")
    except OSError:
        return None
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, folder / name)
    except OSError:
        Path(tmp).unlink(missing_ok=True)
        return None
    return folder / name


def read_or_drop(name: str, read: Callable[[Path], object]):
    """``read(path)`` of the entry ``name``, or None when it is missing, caching is off, or it does not read back
    whole (then it is deleted)."""
    folder = cache_dir()
    if folder is None or not (folder / name).is_file():
        return None
    try:
        return read(folder / name)
    except Exception:  # noqa: BLE001 - any damage (truncation, bad JSON, an invalid value) means: recompute
        try:
            (folder / name).unlink()
        except OSError:
            pass
        return None


def json_entry(parts: dict, compute: Callable[[], dict]) -> dict:
    """``compute()`` (a dict of JSON values: floats come back bit for bit), from the cache when an entry with the
    same ``parts`` (inputs and code fingerprint, :func:`entry_key`) exists; else computed and stored."""
    name = f"{entry_key(parts)}.json"
    hit = read_or_drop(name, lambda p: json.loads(p.read_text(encoding="utf-8")))
    if isinstance(hit, dict):
        return hit
    value = compute()
    write_atomic(name, lambda fh: fh.write(json.dumps(value).encode("utf-8")))
    return value

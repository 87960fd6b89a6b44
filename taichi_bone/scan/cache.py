"""On-disk cache of prepared sections, so that a scan is not prepared again on every run (docs/scans.md §7.5).

An entry is keyed by the SHA-256 of the scan's bytes (every file of a DICOM folder), the
preparation options, the package version and the source of the scan pipeline itself, so an entry
can only be found by the exact inputs and code that made it. Entries are written to a temporary
file and renamed into place (atomic on one file system); an entry that cannot be read back whole
is deleted and recomputed.

The folder is ``$TAICHI_BONE_CACHE_DIR`` when set, else the user cache folder
(``$XDG_CACHE_HOME/taichi-bone``, ``~/.cache/taichi-bone``; ``%LOCALAPPDATA%\\taichi-bone`` on
Windows, ``~/Library/Caches/taichi-bone`` on macOS). ``TAICHI_BONE_CACHE_DIR=off`` disables it.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from taichi_bone.section import Section

#: Layout version of an entry; part of the key.
CACHE_FORMAT = 1
_PIPELINE_FINGERPRINT: str | None = None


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


def _pipeline_fingerprint() -> str:
    """SHA-256 of the scan pipeline's source files: an edited pipeline never reads an old entry."""
    global _PIPELINE_FINGERPRINT
    if _PIPELINE_FINGERPRINT is None:
        h = hashlib.sha256()
        here = Path(__file__).resolve().parent
        for f in sorted(here.glob("*.py")) + [here.parent / "section.py"]:
            h.update(f.name.encode())
            h.update(f.read_bytes())
        _PIPELINE_FINGERPRINT = h.hexdigest()
    return _PIPELINE_FINGERPRINT


def content_hash(path) -> str:
    """SHA-256 of a file's bytes, or of every file of a folder (names and bytes, sorted by name)."""
    p = Path(path)
    h = hashlib.sha256()
    files = sorted(f for f in p.iterdir() if f.is_file()) if p.is_dir() else [p]
    for f in files:
        if p.is_dir():
            h.update(f.name.encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def entry_key(path, options: dict) -> str:
    """The key of a prepared section: content hash + options + package version + pipeline source."""
    from taichi_bone import __version__
    blob = json.dumps({"content": content_hash(path), "options": options, "version": __version__,
                       "pipeline": _pipeline_fingerprint(), "format": CACHE_FORMAT}, sort_keys=True, default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()


def load(key: str) -> Section | None:
    """The cached Section of ``key``, or None (missing, caching off, or a damaged entry, which is deleted)."""
    folder = cache_dir()
    if folder is None:
        return None
    f = folder / f"{key}.npz"
    if not f.is_file():
        return None
    try:
        with np.load(f, allow_pickle=False) as z:
            sec = Section(fbm=np.array(z["fbm"]), spacing_mm=float(z["spacing_mm"]), y0_mm=float(z["y0_mm"]),
                          z0_mm=float(z["z0_mm"]), meta=json.loads(str(z["meta"])))
    except Exception:  # noqa: BLE001 - any damage (truncation, bad JSON, an invalid grid) means: recompute
        try:
            f.unlink()
        except OSError:
            pass
        return None
    return sec


def store(key: str, section: Section) -> Path | None:
    """Write ``section`` under ``key`` atomically; returns the entry's path (None when caching is off or fails)."""
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{key[:16]}.", suffix=".tmp")
    except OSError:
        return None            # a read-only or full disk only costs the saving, never the result
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, fbm=section.fbm, spacing_mm=section.spacing_mm, y0_mm=section.y0_mm, z0_mm=section.z0_mm,
                     meta=json.dumps(section.meta, default=float))
        os.replace(tmp, folder / f"{key}.npz")
    except OSError:
        Path(tmp).unlink(missing_ok=True)
        return None
    return folder / f"{key}.npz"


def cached_prepare(path, **options) -> tuple[Section, bool]:
    """``prepare(path, **options)``'s Section, from the cache when the same file was prepared the same way.

    Returns (Section, hit) where hit says whether it came from the cache.
    """
    p = Path(path)
    key = entry_key(p, {k: options[k] for k in sorted(options)}) if cache_dir() is not None and p.exists() else None
    sec = None if key is None else load(key)
    if sec is not None:
        return sec, True
    from taichi_bone.scan.pipeline import prepare  # the image-processing stack, only on a miss
    if key is None:
        return prepare(p, save_stages=False, **options)[0], False
    sec = prepare(p, save_stages=False, **options)[0]
    store(key, sec)
    return sec, False

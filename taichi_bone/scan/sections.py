"""The Section of a file without preparing it again: an fbm grid is read as it is, a scan goes through the on-disk
cache of prepared sections (:mod:`taichi_bone.scan.cache`) and only on a miss through :func:`~taichi_bone.scan.pipeline.prepare`,
so that a run on an already-prepared scan never imports the image-processing stack (SciPy's ndimage).
"""
from __future__ import annotations

import json
from pathlib import Path

from taichi_bone.errors import BadInput
from taichi_bone.scan.cache import cached_prepare
from taichi_bone.scan.loader import GRID_SUFFIXES, load_fbm_grid
from taichi_bone.section import Section


def load_section(path, spacing_mm: float | None = None, **prepare_kwargs) -> Section:
    """A Section from a scan (run through :func:`prepare`, cached on disk) or an fbm grid (.npy/.csv/.nc, or a
    folder written by ``prepare``); a folder without ``fbm.npy`` is read as a DICOM series."""
    p = Path(path)
    if (p.is_dir() and (p / "fbm.npy").is_file()) or p.suffix.lower() in GRID_SUFFIXES:
        return load_fbm_grid(p, spacing_mm)
    sec, _ = cached_prepare(p, spacing_mm=0.8 if spacing_mm is None else spacing_mm, **prepare_kwargs)
    return sec


def bundled_scan_path(preset: str = "young") -> Path:
    """Path of the bundled binarised scan ``assets/<preset>.png`` (14 µm, 1-bit)."""
    from taichi_bone.scan.presets import PRESETS
    if preset not in PRESETS:
        raise BadInput(f"no bundled scan {preset!r}; choose one of {', '.join(PRESETS)}")
    from taichi_bone import assets
    p = Path(assets.__file__).parent / f"{preset}.png"
    if not p.is_file():
        raise BadInput(f"the bundled scan {p} is missing; regenerate it with scripts/make_assets.py")
    return p


def bundled_sidecar(preset: str = "young") -> dict:
    return json.loads(bundled_scan_path(preset).with_suffix(".json").read_text())


_BUNDLED_CACHE: dict = {}


def bundled_section(preset: str = "young", spacing_mm: float = 0.8) -> Section:
    """The bundled scan prepared on the model grid (cached in memory per process and on disk; returns a copy)."""
    key = (preset, float(spacing_mm))
    if key not in _BUNDLED_CACHE:
        sec, _ = cached_prepare(bundled_scan_path(preset), spacing_mm=spacing_mm, threshold="binary")
        _BUNDLED_CACHE[key] = sec
    s = _BUNDLED_CACHE[key]
    return Section(fbm=s.fbm.copy(), spacing_mm=s.spacing_mm, y0_mm=s.y0_mm, z0_mm=s.z0_mm,
                   meta=json.loads(json.dumps(s.meta)))

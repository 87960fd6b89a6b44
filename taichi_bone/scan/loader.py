"""Reading scans and ready-made fbm grids (docs/model.md §12 step 1, docs/scans.md §7).

* Scan images: any grey image imageio reads (PNG, TIFF incl. 16-bit, BMP, ...); colour is
  converted to grey (ITU-R 601 luma), alpha dropped. The pixel size comes from the argument, else
  from the file: our PNG text chunk, PNG pHYs (metre unit), TIFF/BMP resolution tags.
* fbm grids: ``.npy`` / ``.csv`` (spacing from the argument or a ``section.json`` beside the file),
  NetCDF ``.nc`` (variable ``fbm``, coordinates ``y``/``z`` or attribute ``spacing_mm``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from taichi_bone.errors import BadInput
from taichi_bone.scan.pngio import read_png_metadata
from taichi_bone.section import Section

PIXEL_UM_LIMITS = (2.0, 100.0)
GRID_SUFFIXES = (".npy", ".csv", ".nc")
DEFAULT_SPACING_MM = 0.8



def _first_line(exc: Exception) -> str:
    """The first line of an exception message (library messages can span many lines of install hints)."""
    text = str(exc).strip()
    return text.splitlines()[0].rstrip(".") if text else type(exc).__name__

def check_pixel_um(pixel_um, origin: str, limits=PIXEL_UM_LIMITS, what: str = "a midshaft microradiograph") -> float:
    """Validate a pixel size (µm) against ``limits``; ``origin`` says where it came from, for the message."""
    try:
        h = float(pixel_um)
    except (TypeError, ValueError):
        raise BadInput(f"pixel size ({origin}) must be a number of µm, got {pixel_um!r}") from None
    lo, hi = limits
    if not (np.isfinite(h) and lo <= h <= hi):
        hint = " (probably a default dpi in the file)" if origin.startswith("file") else ""
        raise BadInput(f"pixel size {h:g} µm ({origin}){hint} is outside the plausible {lo:g}–{hi:g} µm for "
                       f"{what}; pass the true pixel size with pixel_um")
    return h


def _file_pixel_um(path: Path, png_meta: dict):
    if png_meta.get("pixel_um"):
        return png_meta["pixel_um"], "file metadata (PNG)"
    try:
        from PIL import Image
        with Image.open(path) as im:
            tags = getattr(im, "tag_v2", None)
            if tags is not None and 282 in tags:
                unit = int(tags.get(296, 2))
                xres = float(tags[282])
                if xres > 0 and unit in (2, 3):
                    return (25400.0 if unit == 2 else 10000.0) / xres, "file metadata (TIFF resolution)"
                return None, None
            dpi = im.info.get("dpi")
            if dpi and float(dpi[0]) > 0 and path.suffix.lower() != ".png":
                return 25400.0 / float(dpi[0]), "file metadata (dpi)"
    except Exception:  # noqa: BLE001 - metadata is optional; the pixels are read by imageio
        return None, None
    return None, None


def to_grey(arr: np.ndarray) -> np.ndarray:
    """2-D grey image from an imageio array: bool kept, colour → luma, alpha dropped; float64 otherwise."""
    a = np.asarray(arr)
    if a.size == 0:
        raise BadInput("the image is empty (0 pixels); give a real scan")
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        rgb = a[..., :3].astype(np.float64)
        a = rgb @ np.array([0.299, 0.587, 0.114])
    elif a.ndim == 3 and a.shape[-1] in (1, 2):
        a = a[..., 0]
    if a.ndim != 2:
        raise BadInput(f"the image has shape {a.shape}; give one 2-D grey (or colour) section, not a stack")
    if a.dtype == bool:
        return a
    if a.dtype.kind not in "uif":
        raise BadInput(f"the image has non-numeric pixels (dtype {a.dtype}); give a grey image")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise BadInput("the image contains NaN or infinite pixels; give a finite grey image")
    return a


def read_image_file(path):
    """Pixels and file pixel size of a PNG/TIFF/BMP read by imageio, without the plausibility check.

    Returns:
        (image (H, W) bool or float64, pixel_um or None, its source or None, our PNG text metadata dict).
    """
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"scan file {str(path)!r} does not exist; check the path")
    if path.stat().st_size == 0:
        raise BadInput(f"scan file {str(path)!r} is empty; give a real image file")
    import imageio.v3 as iio
    try:
        arr = iio.imread(path)
    except Exception as e:  # noqa: BLE001 - any reader error is a user-file problem
        raise BadInput(f"cannot read {str(path)!r} as an image ({type(e).__name__}: {_first_line(e)}); give a PNG, TIFF or BMP "
                       "file") from None
    img = to_grey(arr)
    try:
        png_meta = read_png_metadata(path)
    except OSError:
        png_meta = {"pixel_um": None, "text": {}}
    fh, src = _file_pixel_um(path, png_meta)
    return img, fh, src, png_meta.get("text", {})


def load_image(path, pixel_um: float | None = None):
    """Read a scan image.

    Returns:
        (image (H, W) bool or float64, pixel_um, info dict with 'source', 'pixel_source', 'file_meta').
    Raises BadInput for a missing/unreadable/empty file and a missing or implausible pixel size.
    """
    path = Path(path)
    img, fh, src, text = read_image_file(path)
    if pixel_um is not None:
        h, src = check_pixel_um(pixel_um, "argument"), "argument"
    else:
        if fh is None:
            raise BadInput(f"the pixel size of {path.name!r} is missing (no pixel-size metadata in the file); pass "
                           "pixel_um, e.g. 7 for the paper's microradiograph")
        h = check_pixel_um(fh, src)
    return img, h, {"source": str(path), "pixel_source": src, "file_meta": text}


# ---------------------------------------------------------------- fbm grids


def _sidecar(path: Path) -> dict:
    for cand in (path.with_suffix(".json"), path.parent / "section.json"):
        if cand.is_file():
            try:
                return json.loads(cand.read_text())
            except json.JSONDecodeError as e:
                raise BadInput(f"{cand} is not valid JSON ({e}); fix or remove it") from None
    return {}


def _resolve_spacing(arg, from_file, where: str) -> float:
    if arg is not None and from_file is not None and not np.isclose(float(arg), float(from_file), rtol=1e-9):
        raise BadInput(f"spacing_mm={arg} contradicts the grid's own spacing {from_file} mm ({where}); drop the "
                       "argument or resample the grid")
    sp = float(arg if arg is not None else (from_file if from_file is not None else DEFAULT_SPACING_MM))
    if not (np.isfinite(sp) and sp > 0):
        raise BadInput(f"grid spacing must be a positive number of mm, got {sp!r}")
    return sp


def load_fbm_grid(path, spacing_mm: float | None = None) -> Section:
    """Read a ready-made fbm grid (.npy, .csv, .nc) as a Section (NaN outside the section).

    The spacing comes from the file (NetCDF coordinates / attribute, or ``section.json`` /
    ``<stem>.json`` beside a .npy/.csv), else from ``spacing_mm``, else 0.8 mm (the paper's grid).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "fbm.npy"
    if not path.is_file():
        raise BadInput(f"fbm grid {str(path)!r} does not exist; check the path")
    suf = path.suffix.lower()
    y0 = z0 = None
    meta = {"source": str(path)}
    if suf == ".nc":
        fbm, file_sp, y0, z0, extra = _read_netcdf(path)
        meta.update(extra)
    else:
        side = _sidecar(path)
        file_sp = side.get("spacing_mm")
        if "origin_mm" in side:
            y0, z0 = side["origin_mm"]
        try:
            if suf == ".npy":
                fbm = np.load(path, allow_pickle=False)
            elif suf == ".csv":
                fbm = np.genfromtxt(path, delimiter=",", comments="#", dtype=np.float64)
            else:
                raise BadInput(f"unknown fbm grid format {suf!r}; use .npy, .csv or .nc (or a scan image)")
        except BadInput:
            raise
        except Exception as e:  # noqa: BLE001
            raise BadInput(f"cannot read the fbm grid {str(path)!r} ({type(e).__name__}: {_first_line(e)})") from None
        meta.update({k: v for k, v in side.items() if k not in ("spacing_mm", "origin_mm")})
    sp = _resolve_spacing(spacing_mm, file_sp, str(path))
    fbm = np.asarray(fbm, dtype=np.float64)
    if fbm.ndim != 2:
        raise BadInput(f"the fbm grid in {path.name!r} must be 2-D, got shape {fbm.shape}")
    if y0 is None:
        ny, nz = fbm.shape
        y0, z0 = -0.5 * (ny - 1) * sp, -0.5 * (nz - 1) * sp
        meta["origin"] = "grid centre (no origin in the file)"
    meta["spacing_mm"] = sp
    return Section(fbm=fbm, spacing_mm=sp, y0_mm=float(y0), z0_mm=float(z0), meta=meta)


def _read_netcdf(path: Path):
    try:
        import netCDF4
    except ImportError:  # pragma: no cover - netCDF4 is a dependency
        raise BadInput("reading .nc grids needs the netCDF4 package; install it or save the grid as .npy") from None
    try:
        ds = netCDF4.Dataset(path, "r")
    except OSError as e:
        raise BadInput(f"cannot read {str(path)!r} as NetCDF ({_first_line(e)})") from None
    with ds:
        if "fbm" in ds.variables:
            var = ds.variables["fbm"]
        else:
            cands = [v for v in ds.variables.values() if v.ndim == 2]
            if len(cands) != 1:
                raise BadInput(f"{path.name!r} has no 'fbm' variable (and not exactly one 2-D variable); name the "
                               "grid variable 'fbm'")
            var = cands[0]
        data = var[:]
        fbm = np.ma.filled(np.ma.asarray(data, dtype=np.float64), np.nan)
        sp = getattr(var, "spacing_mm", None) or getattr(ds, "spacing_mm", None)
        y0 = z0 = None
        dims = var.dimensions
        coords = [ds.variables[d][:] if d in ds.variables else None for d in dims]
        if all(c is not None and len(c) >= 2 for c in coords):
            cy, cz = (np.asarray(c, np.float64) for c in coords)
            units = [getattr(ds.variables[d], "units", "mm") for d in dims]
            scale = [1e3 if u.strip().lower() in ("m", "metre", "meter") else 1.0 for u in units]
            cy, cz = cy * scale[0], cz * scale[1]
            dy, dz = np.diff(cy), np.diff(cz)
            if not (np.allclose(dy, dy[0], rtol=1e-6) and np.allclose(dz, dz[0], rtol=1e-6)
                    and np.isclose(dy[0], dz[0], rtol=1e-6)):
                raise BadInput(f"the grid coordinates in {path.name!r} are not regular with equal spacing in y and z")
            sp_c = float(dy[0])
            if sp is not None and not np.isclose(float(sp), sp_c, rtol=1e-6):
                raise BadInput(f"{path.name!r}: spacing_mm attribute {sp} disagrees with the coordinates ({sp_c})")
            sp, y0, z0 = sp_c, float(cy[0]), float(cz[0])
    return fbm, (None if sp is None else float(sp)), y0, z0, {"format": "netcdf"}


def save_section(section: Section, out_dir) -> Path:
    """Write ``out_dir/fbm.npy`` and ``out_dir/section.json`` (spacing, origin, mask size, frame)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "fbm.npy", section.fbm)
    meta = {k: v for k, v in section.meta.items() if _jsonable(v)}
    meta.update({"spacing_mm": section.spacing_mm, "origin_mm": [section.y0_mm, section.z0_mm],
                 "shape": list(section.fbm.shape),
                 "axes": "fbm[i, j] at y = origin_mm[0] + i*spacing_mm (AP, +anterior), "
                         "z = origin_mm[1] + j*spacing_mm (ML, +lateral)"})
    (out / "section.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return out


def _jsonable(v) -> bool:
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False

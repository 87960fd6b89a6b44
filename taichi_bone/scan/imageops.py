"""Image operations of the scan → fbm pipeline (docs/model.md §12, P §2.5, docs/scans.md §4 steps 7–9, §7).

* Otsu threshold on a 256-bin histogram (docs/model.md §12 step 2).
* Sub-periosteal mask ``M``: largest bone component, morphological closing, hole filling (step 3).
* The 2 mm disk average restricted to ``M`` (step 4, P §2.5):
  ``fbm(p) = Σ_{q∈D(p)} B(q) M(q) / Σ_{q∈D(p)} M(q)``, by two FFT convolutions; the denominator
  is the periosteal exclusion and there is no endosteal exclusion.
* Cubic (Keys, Matlab ``interp2(..., 'cubic')``) sampling of the pixel field at the model nodes (step 5).

All functions work on plain arrays in the image layout (row index = image rows); lengths are in mm.
"""
from __future__ import annotations

import numpy as np
import scipy.fft as sfft
from scipy import ndimage

from taichi_bone import libm
from taichi_bone.errors import BadInput

FFT_WORKERS = 2


def otsu_threshold(values: np.ndarray, nbins: int = 256) -> float:
    """Otsu's threshold of a 1-D sample on a ``nbins`` histogram over its range.

    Returns ``t`` such that the upper class is ``values >= t`` (a histogram bin edge).
    Raises BadInput for an empty or constant sample.
    """
    v = np.asarray(values).ravel()
    if v.size == 0:
        raise BadInput("the image region to threshold is empty; check the image and the mask")
    lo, hi = float(v.min()), float(v.max())
    if not hi > lo:
        raise BadInput(f"the image is constant (all pixels = {lo:g}), so bone and background cannot be told "
                       "apart; give a real scan")
    hist, edges = np.histogram(v, bins=nbins, range=(lo, hi))
    p = hist.astype(np.float64) / v.size
    centres = 0.5 * (edges[:-1] + edges[1:])
    omega = np.cumsum(p)
    mu = np.cumsum(p * centres)
    mu_t = mu[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        sb = (mu_t * omega - mu) ** 2 / (omega * (1.0 - omega))
    sb[~np.isfinite(sb)] = -1.0
    sb[-1] = -1.0
    k = int(np.argmax(sb))
    return float(edges[k + 1])


def _fft_shape(shape, pad):
    return tuple(sfft.next_fast_len(int(s) + 2 * pad, real=True) for s in shape)


_KERNEL_CACHE: dict = {}


class DiskConvolver:
    """Convolution of images of one shape with a pixel disk of radius ``radius_px`` (FFT, 'same' size).

    Single-precision FFTs (3× faster than double): the disk sums of a 0/1 image are counts of at
    most ~10⁵, reproduced to ~10⁻² counts, which :meth:`count` rounds to the exact whole numbers.
    """

    def __init__(self, image_shape, radius_px: int):
        self.image_shape = tuple(image_shape)
        self.r = int(radius_px)
        self.fshape = _fft_shape(self.image_shape, self.r)
        key = (self.fshape, self.r)
        if key not in _KERNEL_CACHE:
            if len(_KERNEL_CACHE) > 8:
                _KERNEL_CACHE.clear()
            yy, xx = np.mgrid[-self.r:self.r + 1, -self.r:self.r + 1]
            kernel = (yy * yy + xx * xx <= self.r * self.r).astype(np.float32)
            _KERNEL_CACHE[key] = sfft.rfft2(kernel, self.fshape, workers=FFT_WORKERS)
        self._k = _KERNEL_CACHE[key]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """(H, W) float32: Σ over the disk centred at each pixel (zero outside the image)."""
        f = sfft.rfft2(np.asarray(image, dtype=np.float32), self.fshape, workers=FFT_WORKERS)
        f *= self._k
        out = sfft.irfft2(f, self.fshape, workers=FFT_WORKERS)
        h, w = self.image_shape
        return out[self.r:self.r + h, self.r:self.r + w]

    def count(self, image: np.ndarray) -> np.ndarray:
        """(H, W) float64: the number of True pixels of a boolean image in the disk at each pixel, exactly.

        The FFT leaves about 10⁻² counts of round-off, which depends on the CPU (NumPy multiplies the spectra
        with or without fused multiply-adds); rounding gives the whole counts on every machine.
        """
        if image.dtype != bool:
            raise TypeError("DiskConvolver.count counts the pixels of a boolean image; call the convolver itself")
        return np.rint(self(image)).astype(np.float64)


def mask_bbox(mask: np.ndarray, pad: int):
    """Slices of the bounding box of ``mask`` grown by ``pad`` px (clipped to the image)."""
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    h, w = mask.shape
    return (slice(max(rows[0] - pad, 0), min(rows[-1] + pad + 1, h)),
            slice(max(cols[0] - pad, 0), min(cols[-1] + pad + 1, w)))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Hole filling by labelling the complement (faster than iterated dilation on large images)."""
    lab, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy()
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    outside = np.isin(lab, border[border > 0])
    return ~outside


def largest_component(bone: np.ndarray, pixel_mm: float, min_area_mm2: float = 1.0,
                      similar_ratio: float = 0.5) -> np.ndarray:
    """The largest 8-connected bone component.

    Raises BadInput when there is no bone component of at least ``min_area_mm2``, or when the
    second largest component is at least ``similar_ratio`` times the largest (several bones).
    """
    lab, n = ndimage.label(bone, structure=np.ones((3, 3), bool))
    if n == 0:
        raise BadInput("no bone was found in the image (no pixel above the threshold); check the threshold "
                       "and the polarity (bone_bright)")
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    order = np.argsort(sizes)[::-1]
    big = sizes[order[0]]
    if big * pixel_mm ** 2 < min_area_mm2:
        raise BadInput(f"no bone component: the largest one covers only {big * pixel_mm ** 2:.3g} mm² "
                       f"(< {min_area_mm2} mm²); check the threshold, the polarity and the pixel size")
    if n > 1 and sizes[order[1]] >= similar_ratio * big:
        raise BadInput(f"the image holds several disjoint bones of similar size ({big} and {sizes[order[1]]} px); "
                       "crop the image to one section")
    return lab == order[0]


def periosteal_mask(bone: np.ndarray, pixel_mm: float, closing_mm: float = 0.4) -> np.ndarray:
    """Sub-periosteal mask ``M``: closing (disk of ``closing_mm``) + hole filling of the largest component.

    The closing seals periosteal breaks (pores cut by the periosteal surface); hole filling adds
    the marrow cavity and the pores (docs/model.md §12 step 3). The morphological operations are
    thresholded FFT disk convolutions, exact for a pixel disk. Raises BadInput when ``M`` touches
    the image border (a cropped section).
    """
    comp = largest_component(bone, pixel_mm)
    if comp[0].any() or comp[-1].any() or comp[:, 0].any() or comp[:, -1].any():
        raise BadInput("the bone touches the image border, so the section looks cropped (or the polarity is "
                       "inverted); give an image with background all around the section, or set bone_bright")
    rc = int(round(closing_mm / pixel_mm))
    if rc >= 1:
        pad = rc + 1
        cp = np.pad(comp, pad)
        conv = DiskConvolver(cp.shape, rc)
        dil = conv(cp) > 0.5
        filled = _fill_holes(dil)
        closed = ~(conv(~filled) > 0.5)
        m = (closed | cp)[pad:-pad, pad:-pad]
    else:
        m = comp
    m = _fill_holes(m)
    if m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any():
        raise BadInput("the sub-periosteal mask touches the image border (a cropped section?); give an image "
                       "with a margin of background around the bone")
    return m


def disk_radius_px(pixel_mm: float, radius_mm: float = 1.0) -> int:
    """Radius in pixels of the averaging disk: round(radius/h) (docs/scans.md §4 step 8)."""
    return int(round(radius_mm / pixel_mm))


def check_image_fits_disk(shape, pixel_mm: float, radius_mm: float = 1.0) -> None:
    r = disk_radius_px(pixel_mm, radius_mm)
    if min(shape) < 2 * r + 1:
        raise BadInput(f"the image ({shape[0]}×{shape[1]} px at {pixel_mm * 1e3:g} µm = "
                       f"{shape[0] * pixel_mm:.2f}×{shape[1] * pixel_mm:.2f} mm) is smaller than the "
                       f"{2 * radius_mm:g} mm averaging disk; give the whole section or check the pixel size")


def fbm_field(bone: np.ndarray, mask: np.ndarray, pixel_mm: float, radius_mm: float = 1.0) -> np.ndarray:
    """Pixel fbm map: bone fraction in a disk of ``radius_mm`` restricted to ``mask`` (P §2.5).

    Args:
        bone: (H, W) bool binarised image (True = bone matrix).
        mask: (H, W) bool sub-periosteal mask M.
        pixel_mm: pixel size (mm).
    Returns:
        (H, W) float64, ``num/den`` clipped to [0, 1] inside ``mask``, NaN outside, with
        ``num = (B∧M) ⊛ D`` and ``den = M ⊛ D`` (docs/model.md §12 step 4).
    """
    check_image_fits_disk(bone.shape, pixel_mm, radius_mm)
    if not mask.any():
        raise BadInput("the sub-periosteal mask is empty; check the threshold")
    r = disk_radius_px(pixel_mm, radius_mm)
    sl = mask_bbox(mask, r)          # outside the box the mask is 0: cropping changes no sum
    m = mask[sl]
    conv = DiskConvolver(m.shape, r)
    den = conv.count(m)[m]
    num = conv.count(bone[sl] & m)[m]
    out = np.full(bone.shape, np.nan)
    sub = np.full(m.shape, np.nan)
    sub[m] = np.clip(num / np.maximum(den, 0.5), 0.0, 1.0)
    out[sl] = sub
    return out


def fbm_at_points(bone: np.ndarray, mask: np.ndarray, pixel_mm: float, rows: np.ndarray, cols: np.ndarray,
                  radius_mm: float = 1.0) -> np.ndarray:
    """Node-only path: the two disk sums evaluated directly at (fractional) pixel positions.

    The disk holds the pixel centres within ``round(radius/h)`` px of the exact node position.
    Returns (n,) float64 in [0, 1] (NaN where the disk holds no mask pixel).
    """
    check_image_fits_disk(bone.shape, pixel_mm, radius_mm)
    r = disk_radius_px(pixel_mm, radius_mm)
    pad = r + 2
    bm = np.pad(bone & mask, pad).astype(np.float64)
    mm = np.pad(mask, pad).astype(np.float64)
    off = np.arange(-r - 1, r + 2)
    out = np.full(len(rows), np.nan)
    for k, (rr, cc) in enumerate(zip(np.asarray(rows, float), np.asarray(cols, float))):
        i0, j0 = int(np.floor(rr)), int(np.floor(cc))
        di = (i0 + off - rr)[:, None]
        dj = (j0 + off - cc)[None, :]
        disk = (di * di + dj * dj) <= r * r
        sl = (slice(i0 + pad - r - 1, i0 + pad + r + 2), slice(j0 + pad - r - 1, j0 + pad + r + 2))
        den = mm[sl][disk].sum()
        if den > 0:
            out[k] = min(max(bm[sl][disk].sum() / den, 0.0), 1.0)
    return out


def _keys(x: np.ndarray, a: float = -0.5) -> np.ndarray:
    """Keys (1981) cubic-convolution kernel, Matlab's 'cubic' interpolation."""
    x = np.abs(x)
    x3 = libm.power(x, 3.0)
    return np.where(x <= 1, (a + 2) * x3 - (a + 3) * x ** 2 + 1,
                    np.where(x < 2, a * x3 - 5 * a * x ** 2 + 8 * a * x - 4 * a, 0.0))


def sample_cubic(field: np.ndarray, inside: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bicubic (Keys) samples of a pixel field at fractional (row, col) positions (docs/model.md §12 step 5).

    Where the 4×4 stencil leaves ``inside`` (near the periosteum), the sample falls back to the
    bilinear weights of the inside pixels among the 2×2 neighbours, renormalised, and if none
    is inside to the nearest inside pixel of the stencil (docs/scans.md §4 step 9): a node inside
    the mask never gets NaN. Returns (n,) float64 clipped to [0, 1].
    """
    rows = np.asarray(rows, float)
    cols = np.asarray(cols, float)
    h, w = field.shape
    pad = 3
    f = np.pad(np.where(inside, field, 0.0), pad)
    ins = np.pad(inside, pad)
    i0 = np.floor(rows).astype(np.int64)
    j0 = np.floor(cols).astype(np.int64)
    ti, tj = rows - i0, cols - j0
    offs = np.arange(-1, 3)
    II = (i0[:, None] + offs[None, :] + pad)          # (n, 4)
    JJ = (j0[:, None] + offs[None, :] + pad)
    II = np.clip(II, 0, h + 2 * pad - 1)
    JJ = np.clip(JJ, 0, w + 2 * pad - 1)
    vals = f[II[:, :, None], JJ[:, None, :]]            # (n, 4, 4)
    inn = ins[II[:, :, None], JJ[:, None, :]]
    wi = _keys(ti[:, None] - offs[None, :])            # (n, 4)
    wj = _keys(tj[:, None] - offs[None, :])
    cubic = np.zeros(len(rows))
    for i in range(4):            # in an order written out here, not one of np.einsum's choosing
        for j in range(4):
            cubic += wi[:, i] * vals[:, i, j] * wj[:, j]
    out = cubic.copy()
    bad = ~inn.all(axis=(1, 2))
    if bad.any():
        b = np.nonzero(bad)[0]
        bw = np.stack([1 - ti[b], ti[b]], 1)[:, :, None] * np.stack([1 - tj[b], tj[b]], 1)[:, None, :]
        binn = inn[b][:, 1:3, 1:3]
        bw = np.where(binn, bw, 0.0)
        sw = bw.sum(axis=(1, 2))
        lin = (bw * vals[b][:, 1:3, 1:3]).sum(axis=(1, 2)) / np.where(sw > 0, sw, 1.0)
        d2 = (ti[b][:, None, None] - offs[None, :, None]) ** 2 + (tj[b][:, None, None] - offs[None, None, :]) ** 2
        d2 = np.where(inn[b], d2, np.inf).reshape(len(b), -1)
        kk = np.argmin(d2, axis=1)
        near = vals[b].reshape(len(b), -1)[np.arange(len(b)), kk]
        near = np.where(np.isfinite(d2[np.arange(len(b)), kk]), near, np.nan)
        out[b] = np.where(sw > 0, lin, near)
    return np.clip(out, 0.0, 1.0)

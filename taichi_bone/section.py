"""The model's cross-section: an fbm grid in the model frame, and its validation.

Model frame (docs/model.md §1, §8): x is the femur axis, **y the antero-posterior axis (+y
anterior)** and **z the medio-lateral axis (+z lateral)**. ``fbm[i, j]`` sits at
``y = y0_mm + i*spacing_mm`` and ``z = z0_mm + j*spacing_mm``. NaN marks nodes outside the
sub-periosteal domain; the marrow cavity is inside (fbm ≈ 0 there).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import BadInput


@dataclass(frozen=True)
class Section:
    """An fbm field on a regular grid of RVEs.

    Attributes:
        fbm: (ny, nz) float64, bone volume fraction in [0, 1]; NaN outside the section.
        spacing_mm: grid spacing Δy = Δz (mm); each node carries the area ΔA = spacing².
        y0_mm, z0_mm: model-frame coordinates of node [0, 0] (mm).
        meta: provenance (scan file, pipeline settings, anatomical frame, ...).
    """

    fbm: np.ndarray
    spacing_mm: float = 0.8
    y0_mm: float = 0.0
    z0_mm: float = 0.0
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        validate_fbm_grid(self.fbm, self.spacing_mm)

    @property
    def shape(self) -> tuple[int, int]:
        return self.fbm.shape

    @property
    def mask(self) -> np.ndarray:
        """(ny, nz) bool: nodes inside the section."""
        return np.isfinite(self.fbm)

    @property
    def area_element_mm2(self) -> float:
        return self.spacing_mm ** 2

    def coordinates_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """(ny, nz) arrays of the fixed model-frame coordinates ȳ, z̄ of every node (mm)."""
        ny, nz = self.fbm.shape
        y = self.y0_mm + self.spacing_mm * np.arange(ny)
        z = self.z0_mm + self.spacing_mm * np.arange(nz)
        return np.meshgrid(y, z, indexing="ij")

    def nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flattened (n,) arrays ``fbm, y_mm, z_mm`` of the nodes inside the section (row-major order)."""
        yy, zz = self.coordinates_mm()
        m = self.mask
        return self.fbm[m].astype(np.float64), yy[m], zz[m]

    def scatter(self, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Put (n,) node values back on the (ny, nz) grid (``fill`` outside)."""
        out = np.full(self.fbm.shape, fill, dtype=np.asarray(values).dtype if np.asarray(values).dtype.kind == "f"
                      else np.float64)
        out[self.mask] = values
        return out

    def with_fbm(self, fbm: np.ndarray) -> Section:
        return Section(fbm=fbm, spacing_mm=self.spacing_mm, y0_mm=self.y0_mm, z0_mm=self.z0_mm, meta=dict(self.meta))


def _seen_from_edge(outside: np.ndarray) -> np.ndarray:
    """The outside nodes joined to the grid's edge by a straight run of outside nodes along their row or column
    (all of them for most sections, which spares SciPy's import and labelling)."""
    def leading(m):
        return np.logical_and.accumulate(m, axis=1)
    return (leading(outside) | leading(outside[:, ::-1])[:, ::-1]
            | leading(outside.T).T | leading(outside.T[:, ::-1])[:, ::-1].T)


def validate_fbm_grid(fbm, spacing_mm: float) -> None:
    """Raise :class:`BadInput` with a clear message unless ``fbm`` is a valid section grid."""
    a = np.asarray(fbm)
    if a.ndim != 2:
        raise BadInput(f"the fbm grid must be a 2-D array (ny, nz), got {a.ndim}-D with shape {a.shape}; "
                       "pass one cross-section")
    if a.dtype.kind not in "fiu":
        raise BadInput(f"the fbm grid must be numeric, got dtype {a.dtype}")
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise BadInput(f"grid spacing must be a positive number of mm, got {spacing_mm!r}")
    inside = np.isfinite(a)
    if np.isinf(a).any():
        raise BadInput("the fbm grid contains infinite values; use NaN only to mark nodes outside the section")
    if not inside.any():
        raise BadInput("the fbm grid has no node inside the section (all NaN); check the input or the mask")
    outside = ~inside
    if not _seen_from_edge(outside)[outside].all():    # only then can a NaN node be enclosed: label them
        from scipy import ndimage
        labels, n = ndimage.label(outside)
        border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
        enclosed = np.setdiff1d(np.arange(1, n + 1), border)
        if enclosed.size:
            k = int(np.isin(labels, enclosed).sum())
            raise BadInput(f"the fbm grid has {k} NaN node(s) enclosed by the section; NaN marks only the outside "
                           "of the section: give fbm = 0 for pores and marrow")
    v = a[inside]
    if v.min() < 0.0 or v.max() > 1.0:
        raise BadInput(f"fbm must lie in [0, 1], found values in [{v.min():.4g}, {v.max():.4g}]; "
                       "a volume fraction in percent must be divided by 100")
    if not (v > 0).any():
        raise BadInput("the section contains no bone (fbm = 0 everywhere); check the scan threshold")


def disk_section(radius: int = 5, spacing_mm: float = 0.8, meta: dict | None = None) -> Section:
    """A small synthetic section for tests and examples: a disk of ``radius`` nodes centred on the origin,
    with fbm rising from 0.2 at the centre to 0.95 at the rim."""
    n = 2 * radius + 3
    i, j = np.mgrid[0:n, 0:n] - (n - 1) / 2
    r = np.hypot(i, j)
    fbm = np.where(r <= radius, np.clip(0.2 + 0.15 * r, 0, 0.95), np.nan)
    c = -(n - 1) / 2 * spacing_mm
    return Section(fbm=fbm, spacing_mm=spacing_mm, y0_mm=c, z0_mm=c, meta=dict(meta or {}))

"""Anatomical frame of a scan and the model node grid (docs/model.md §1, §12 step 6; docs/scans.md §2).

Three frames:

* **image plane** (u, v) in mm about an origin: u along the column index (right), v against the
  row index (up);
* **anatomical frame** of the generator (docs/scans.md §2): y_a mediolateral (+lateral), z_a
  anteroposterior (+anterior);
* **model frame** (docs/model.md §1, ``taichi_bone.section``): y antero-posterior (+anterior), z
  medio-lateral (+lateral). So ``y_model = z_a`` and ``z_model = y_a``.

An :class:`Orientation` maps the image plane to the anatomical frame: first an optional mirror
``u → −u``, then a counter-clockwise rotation by ``rotation_deg``:
``(y_a, z_a) = R(rotation) · diag(∓1, 1) · (u, v)``. The generator's images have rotation 0,
no mirror (anterior up, medial left).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from taichi_bone.errors import BadInput

_DIRS = {"up": (0.0, 1.0), "down": (0.0, -1.0), "right": (1.0, 0.0), "left": (-1.0, 0.0)}


def _unit(d, what: str) -> np.ndarray:
    if isinstance(d, str):
        if d.lower() not in _DIRS:
            raise BadInput(f"{what} direction {d!r} is not one of up, down, left, right (or an angle in degrees)")
        return np.array(_DIRS[d.lower()])
    try:
        a = np.deg2rad(float(d))
    except (TypeError, ValueError):
        raise BadInput(f"{what} direction must be up/down/left/right or an angle in degrees, got {d!r}") from None
    return np.array([np.cos(a), np.sin(a)])


@dataclass(frozen=True)
class Orientation:
    """Image plane → anatomical frame: mirror u → −u (if ``mirror``), then rotate CCW by ``rotation_deg``.

    Attributes:
        rotation_deg: counter-clockwise rotation (degrees) that brings the (mirrored) image to
            anterior-up, lateral-right.
        mirror: True when the image shows the section mirrored (lateral on the left after rotation).
        source: where it came from: 'default', 'given', 'file' or 'estimated'.
    """

    rotation_deg: float = 0.0
    mirror: bool = False
    source: str = "default"

    def matrix(self) -> np.ndarray:
        """(2, 2) T with (y_a, z_a) = T @ (u, v)."""
        a = np.deg2rad(self.rotation_deg)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        return rot @ np.diag([-1.0 if self.mirror else 1.0, 1.0])

    @classmethod
    def from_matrix(cls, t: np.ndarray, source: str) -> Orientation:
        mirror = bool(np.linalg.det(t) < 0)
        r = t @ np.diag([-1.0 if mirror else 1.0, 1.0])
        return cls(rotation_deg=float(np.rad2deg(np.arctan2(r[1, 0], r[0, 0]))), mirror=mirror, source=source)

    @classmethod
    def from_directions(cls, anterior="up", medial="left", source: str = "given") -> Orientation:
        """From the image direction of the anterior side and of the medial side."""
        a = _unit(anterior, "anterior")
        m = _unit(medial, "medial")
        if abs(float(a @ m)) > 0.1:
            raise BadInput(f"the anterior ({anterior!r}) and medial ({medial!r}) directions must be perpendicular")
        m = m - (a @ m) * a
        m /= np.linalg.norm(m)
        return cls.from_matrix(np.array([-m, a]), source)

    def directions(self) -> dict:
        """Image directions (angle CCW from the +column axis, degrees) of anterior and medial."""
        tinv = np.linalg.inv(self.matrix())
        ant = tinv @ np.array([0.0, 1.0])
        med = tinv @ np.array([-1.0, 0.0])
        return {"anterior_deg": float(np.rad2deg(np.arctan2(ant[1], ant[0]))),
                "medial_deg": float(np.rad2deg(np.arctan2(med[1], med[0])))}

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(self.directions())
        return d


def coerce_orientation(orientation, file_frame: dict | None = None):
    """Normalise the user's orientation argument.

    Accepts None (the file's frame if it has one, else 'auto'), 'auto' (estimated), 'file', an
    :class:`Orientation`, a (rotation_deg, mirror) pair, or a dict with ``rotation_deg``/``mirror``
    or ``anterior``/``medial``. Returns an Orientation or the string 'auto'.
    """
    if orientation is None:
        if file_frame and "rotation_deg" in file_frame:
            return Orientation(float(file_frame["rotation_deg"]), bool(file_frame.get("mirror", False)), "file")
        return "auto"
    if isinstance(orientation, Orientation):
        return orientation
    if isinstance(orientation, str):
        if orientation == "auto":
            return "auto"
        if orientation == "file":
            if not (file_frame and "rotation_deg" in file_frame):
                raise BadInput("orientation='file' but the scan carries no frame metadata; give rotation_deg and "
                               "mirror, or anterior and medial directions, or 'auto'")
            return Orientation(float(file_frame["rotation_deg"]), bool(file_frame.get("mirror", False)), "file")
        raise BadInput(f"orientation {orientation!r} not understood; use 'auto', 'file', (rotation_deg, mirror) "
                       "or {'anterior': 'up', 'medial': 'left'}")
    if isinstance(orientation, dict):
        if "anterior" in orientation or "medial" in orientation:
            return Orientation.from_directions(orientation.get("anterior", "up"), orientation.get("medial", "left"))
        if "rotation_deg" in orientation:
            return Orientation(float(orientation["rotation_deg"]), bool(orientation.get("mirror", False)), "given")
    if isinstance(orientation, (tuple, list)) and len(orientation) == 2:
        return Orientation(float(orientation[0]), bool(orientation[1]), "given")
    raise BadInput(f"orientation {orientation!r} not understood; use 'auto', (rotation_deg, mirror) or "
                   "{'anterior': 'up', 'medial': 'left'}")


def estimate_orientation(mask: np.ndarray, pixel_mm: float) -> tuple[Orientation, dict]:
    """Antero-posterior direction from the section's shape moments (docs/model.md §12 step 6).

    A femoral midshaft is nearly round (pilastric index ≈ 100–110), so its second-moment principal
    axes are ill-conditioned and can point anywhere. What marks the AP axis is the asymmetry: the
    linea aspera and the rounded-prism outline put a tail on the posterior side. So the posterior
    direction is the one that maximises the third central moment E[(x·d)³] of the mask (scanned
    over 720 directions); anterior is opposite. The medial side cannot be told from the outline:
    the image is assumed not mirrored (right femur seen from proximal). Returns the Orientation
    and diagnostics (normalised skewness along AP, principal-axis ratio, reliability flag).
    """
    rr, cc = np.nonzero(mask)
    step = max(1, rr.size // 400_000)
    u = cc[::step].astype(np.float64) * pixel_mm
    v = -rr[::step].astype(np.float64) * pixel_mm
    x = np.stack([u - u.mean(), v - v.mean()])
    cov = x @ x.T / x.shape[1]
    w = np.linalg.eigvalsh(cov)
    # third-moment tensor: E[(x·d)^3] = a cos^3 + 3b cos^2 sin + 3c cos sin^2 + d sin^3
    m30, m21 = np.mean(x[0] ** 3), np.mean(x[0] ** 2 * x[1])
    m12, m03 = np.mean(x[0] * x[1] ** 2), np.mean(x[1] ** 3)
    phi = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    c, s_ = np.cos(phi), np.sin(phi)
    m3 = m30 * c ** 3 + 3 * m21 * c ** 2 * s_ + 3 * m12 * c * s_ ** 2 + m03 * s_ ** 3
    k = int(np.argmax(m3))
    post = np.array([c[k], s_[k]])
    sd = np.sqrt(post @ cov @ post)
    skew = float(m3[k] / sd ** 3)
    ant = -post
    lat = np.array([ant[1], -ant[0]])  # no mirror: lateral is anterior rotated by -90°
    o = Orientation.from_matrix(np.array([lat, ant]), "estimated")
    diag = {"skewness_ap": skew, "principal_axis_ratio": float(np.sqrt(w[1] / w[0])),
            "reliable": bool(skew > 0.05), "medial_side": "assumed (image not mirrored)"}
    return o, diag


def model_to_pixel(y_mm, z_mm, origin_rc, pixel_mm: float, orientation: Orientation):
    """Fractional pixel (row, col) of model-frame points (y = AP +anterior, z = ML +lateral)."""
    ya, za = np.asarray(z_mm, float), np.asarray(y_mm, float)  # anatomical (lateral, anterior)
    tinv = np.linalg.inv(orientation.matrix())
    u = tinv[0, 0] * ya + tinv[0, 1] * za
    v = tinv[1, 0] * ya + tinv[1, 1] * za
    return origin_rc[0] - v / pixel_mm, origin_rc[1] + u / pixel_mm


def pixel_to_model(rows, cols, origin_rc, pixel_mm: float, orientation: Orientation):
    """Model-frame (y, z) in mm of (fractional) pixel positions."""
    u = (np.asarray(cols, float) - origin_rc[1]) * pixel_mm
    v = -(np.asarray(rows, float) - origin_rc[0]) * pixel_mm
    t = orientation.matrix()
    ya = t[0, 0] * u + t[0, 1] * v
    za = t[1, 0] * u + t[1, 1] * v
    return za, ya


def node_grid(mask: np.ndarray, pixel_mm: float, spacing_mm: float, origin_rc, orientation: Orientation):
    """Model nodes at integer multiples of ``spacing_mm`` about the origin, kept inside ``mask``.

    A node is inside when its nearest pixel is in the mask (docs/scans.md §2 "Grid"). Returns
    ``(y0_mm, z0_mm, inside (ny, nz) bool, rows (ny, nz), cols (ny, nz))`` cropped to the bounding
    box of the inside nodes.
    """
    h, w = mask.shape
    rr, cc = np.nonzero(mask)
    corners_r = np.array([rr.min(), rr.min(), rr.max(), rr.max()], float)
    corners_c = np.array([cc.min(), cc.max(), cc.min(), cc.max()], float)
    ym, zm = pixel_to_model(corners_r, corners_c, origin_rc, pixel_mm, orientation)
    ky = np.arange(int(np.floor(ym.min() / spacing_mm)) - 1, int(np.ceil(ym.max() / spacing_mm)) + 2)
    kz = np.arange(int(np.floor(zm.min() / spacing_mm)) - 1, int(np.ceil(zm.max() / spacing_mm)) + 2)
    yy, zz = np.meshgrid(ky * spacing_mm, kz * spacing_mm, indexing="ij")
    rows, cols = model_to_pixel(yy, zz, origin_rc, pixel_mm, orientation)
    ri, ci = np.rint(rows).astype(np.int64), np.rint(cols).astype(np.int64)
    ok = (ri >= 0) & (ri < h) & (ci >= 0) & (ci < w)
    inside = np.zeros(yy.shape, bool)
    inside[ok] = mask[ri[ok], ci[ok]]
    if not inside.any():
        raise BadInput(f"no node of the {spacing_mm} mm grid falls inside the section; use a finer spacing")
    iy = np.nonzero(inside.any(axis=1))[0]
    iz = np.nonzero(inside.any(axis=0))[0]
    sl = (slice(iy[0], iy[-1] + 1), slice(iz[0], iz[-1] + 1))
    return float(ky[iy[0]] * spacing_mm), float(kz[iz[0]] * spacing_mm), inside[sl], rows[sl], cols[sl]


def frame_meta(orientation: Orientation, origin_rc, pixel_mm: float, extra: dict | None = None) -> dict:
    """The ``frame`` entry of Section.meta."""
    d = {"y": "antero-posterior, +y anterior", "z": "medio-lateral, +z lateral",
         "origin_px": [float(origin_rc[0]), float(origin_rc[1])],
         "image_to_anatomy": "mirror u -> -u if mirror, then rotate CCW by rotation_deg; "
                             "(u, v) = (column, -row) direction; anatomy (y_a lateral, z_a anterior); "
                             "model y = z_a, z = y_a",
         **orientation.to_dict()}
    if extra:
        d.update(extra)
    return d

"""Seeded synthetic microradiograph of a human femur midshaft (docs/scans.md §4–§6).

Stands in for the paper's microradiograph (P §2.5, Fig. 5a; 21-year-old donor, 7 µm pixels),
which may not be shipped. Steps (docs/scans.md §4.1):

1. periosteal polar contour r_p(θ) (ellipse + random harmonics + trigonal term + linea aspera);
2. endosteal contour (offset ellipse + harmonics); ``M``, ``Med``, ``Cortex``;
3. normalised depth s = d_p/(d_p + d_e) and marrow depth d_m (EDTs on a fixed 25 µm lattice);
4. target porosity field P(s, θ) with the Thomas (2005) angular gains;
5. Poisson-disk canal sites in continuous mm, log-normal elliptical canals, resorption cavities,
   Volkmann channels, stamped vectorised by stencil size;
6. excess porosity from unit-variance Gaussian random fields on fixed lattices (blob / band regimes);
7. microradiograph emulation (osteon grey factor, PSF, detector noise) and Otsu binarisation;
8. fbm by the 2 mm disk average restricted to ``M`` and 9. cubic sampling on the model grid
   (shared with the loader: :mod:`taichi_bone.scan.imageops`).

Randomness (docs/scans.md §5): one ``SeedSequence(seed)`` with named child streams (contour, sites,
attributes, fields, noise); no global RNG, no Taichi RNG. Point processes and noise lattices do
not depend on the pixel size; only the detector noise does.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage, special
from scipy.spatial import cKDTree

from taichi_bone.errors import BadInput
from taichi_bone.scan import imageops
from taichi_bone.scan.frame import Orientation
from taichi_bone.scan.pngio import write_png_1bit
from taichi_bone.scan.presets import GENERATOR_VERSION, PIXEL_UM_RANGE, ScanParams, scan_preset
from taichi_bone.section import Section

#: Named child streams of the seed (docs/scans.md §5); the numbers are spawn keys and never change.
STREAMS = {"contour": 0, "sites": 1, "attributes": 2, "fields": 3, "noise": 4, "ct": 5}

LATTICE_MM = 0.025          # fixed lattice for the distance transforms (s, d_m), docs/scans.md §6.1
A_VK_MM2 = 1.9e-3           # expected Volkmann channel area (docs/scans.md §4 step 5)
RC_D_RANGE = (0.150, 0.300)  # resorption cavity diameter (mm)


def stream(seed: int, name: str, *sub: int) -> np.random.Generator:
    """The named child stream of ``seed`` (spawn key ``(STREAMS[name], *sub)``)."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(STREAMS[name], *sub))
    return np.random.Generator(np.random.PCG64(ss))


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _harmonic_ellipse(th, a, b, amp, phase):
    """r_ell(θ) = ab/√((b cos θ)² + (a sin θ)²) + Σ_k A_k cos(kθ + φ_k), k = 2, 3, ..."""
    r = a * b / np.sqrt((b * np.cos(th)) ** 2 + (a * np.sin(th)) ** 2)
    for i in range(len(amp)):
        r = r + amp[i] * np.cos((i + 2) * th + phase[i])
    return r


class Anatomy:
    """Analytic contours of one preset and seed (docs/scans.md §4 steps 1–2), in the generator frame (mm).

    y is mediolateral (+lateral), z anteroposterior (+anterior); with ``params.mirror`` the
    section is the other side (y → −y).
    """

    def __init__(self, params: ScanParams):
        self.p = params
        rng = stream(params.seed, "contour")
        k = np.arange(2, 6)
        self.amp = rng.normal(0.0, params.harmonic_std / np.sqrt(k))
        self.phase = rng.uniform(0.0, 2 * np.pi, k.size)
        ke = np.arange(2, 5)
        self.e_amp = rng.normal(0.0, params.endo_harmonic_std / np.sqrt(ke))
        self.e_phase = rng.uniform(0.0, 2 * np.pi, ke.size)
        th = np.linspace(-np.pi, np.pi, 8192, endpoint=False)
        rp = self.r_periosteal(th)
        re = self.r_endosteal(th)
        dth = 2 * np.pi / th.size
        if re.min() <= 0 or rp.min() <= 0:
            raise BadInput("the contour harmonics give a non-positive radius; lower the harmonic amplitudes")
        self.r_max = float(rp.max())
        # radial bands outside which the polar tests are decided by r alone (margin >> sampling error)
        self._p_band = (float(rp.min()) - 0.01, float(rp.max()) + 0.01)
        self._e_band = (float(re.min()) - 0.01, float(re.max()) + 0.01)
        self.area_m = float(0.5 * np.sum(rp ** 2) * dth)
        self.area_med = float(0.5 * np.sum(re ** 2) * dth)
        # endosteal contour must lie inside M (so Med = its inside)
        ye, ze = re * np.cos(th), re * np.sin(th) + params.endo_offset
        if not self.inside_m(ye if not params.mirror else -ye, ze).all():
            raise BadInput("the endosteal contour leaves the periosteal one; shrink a_m, b_m or the endosteal offset")

    def r_periosteal(self, th):
        """r_p(θ) (mm), θ = atan2(z, y) in the unmirrored frame (docs/scans.md §4 step 1)."""
        p = self.p
        r = _harmonic_ellipse(th, p.a_ml, p.b_ap, self.amp, self.phase)
        r = r + p.a3_tri * np.cos(3 * (th + np.pi / 2))
        r = r + p.h_la * np.exp(-0.5 * (_wrap(th + np.pi / 2) / p.sigma_la) ** 2)
        return r

    def r_endosteal(self, th):
        """Endosteal radius about the centre (0, offset) (docs/scans.md §4 step 2)."""
        return _harmonic_ellipse(th, self.p.a_m, self.p.b_m, self.e_amp, self.e_phase)

    def _unmirror(self, y):
        return -y if self.p.mirror else y

    @staticmethod
    def _polar_inside(y, z, rfun, band):
        r = np.hypot(y, z)
        out = r <= band[0]
        b = (r > band[0]) & (r <= band[1])
        if b.any():
            out[b] = r[b] <= rfun(np.arctan2(z[b], y[b]))
        return out

    def masks(self, y, z):
        """(M, Med) bool at points (y, z) (broadcastable arrays, mm)."""
        y, z = np.broadcast_arrays(self._unmirror(np.asarray(y, np.float64)), np.asarray(z, np.float64))
        m = self._polar_inside(y, z, self.r_periosteal, self._p_band)
        med = self._polar_inside(y, z - self.p.endo_offset, self.r_endosteal, self._e_band) & m
        return m, med

    def inside_m(self, y, z):
        y, z = np.broadcast_arrays(self._unmirror(np.asarray(y, np.float64)), np.asarray(z, np.float64))
        return self._polar_inside(y, z, self.r_periosteal, self._p_band)

    def inside_med(self, y, z):
        return self.masks(y, z)[1]

    def angle(self, y, z):
        """Polar angle θ = atan2(z, y) in the unmirrored frame (so +45° stays anterolateral)."""
        return np.arctan2(np.asarray(z, np.float64), self._unmirror(np.asarray(y, np.float64)))


class DepthLattice:
    """s and d_m on a fixed lattice (spacing LATTICE_MM) and their bilinear interpolation (§4 step 3)."""

    def __init__(self, anat: Anatomy):
        hl = LATTICE_MM
        self.k = int(np.ceil((anat.r_max + 0.2) / hl))
        c = (np.arange(2 * self.k + 1) - self.k) * hl
        y = c[None, :]
        z = -c[:, None]
        m, med = anat.masks(y, z)
        d_p = np.maximum(ndimage.distance_transform_edt(m) * hl - hl / 2, 0.0)
        d_e = np.maximum(ndimage.distance_transform_edt(~med) * hl - hl / 2, 0.0)
        d_m = np.maximum(ndimage.distance_transform_edt(med) * hl - hl / 2, 0.0)
        s = np.where(med, 1.0, np.where(m, d_p / np.maximum(d_p + d_e, 1e-12), 0.0))
        self.s = s.astype(np.float32)
        self.d_m = np.where(med, d_m, 0.0).astype(np.float32)

    def _coords(self, y, z):
        return np.stack([-np.asarray(z, np.float64) / LATTICE_MM + self.k, np.asarray(y, np.float64) / LATTICE_MM + self.k])

    def s_at(self, y, z):
        return ndimage.map_coordinates(self.s, self._coords(y, z), order=1, mode="nearest")

    def dm_at(self, y, z):
        return ndimage.map_coordinates(self.d_m, self._coords(y, z), order=1, mode="nearest")


def porosity_cortex(p: ScanParams, s, theta):
    """Target porosity in the cortex (docs/scans.md §4 step 4): P₀ + (P_base(s) − P₀)·A(θ)·smoothstep(s/0.05)."""
    p0 = p.knots_p[0]
    base = np.interp(s, p.knots_s, p.knots_p)
    def g(d):
        return np.exp(-0.5 * (_wrap(d) / 0.35) ** 2)
    gain = 1.0 + p.a_post * g(theta + np.pi / 2) + p.a_al * g(theta - np.pi / 4)
    return np.clip(p0 + (base - p0) * gain * _smoothstep(s / 0.05), 0.0, 0.95)


def porosity_medulla(p: ScanParams, d_m):
    """Medulla: P = 1 − (1 − P_end)(1 − smoothstep(d_m/w_m)) (docs/scans.md §4 step 4)."""
    return 1.0 - (1.0 - p.knots_p[-1]) * (1.0 - _smoothstep(d_m / p.w_m))


def rsa_in_order(points: np.ndarray, r_min: float) -> np.ndarray:
    """Random sequential adsorption: keep each point unless an earlier kept point lies within r_min.

    Exactly the serial rule, computed without a per-point Python loop: conflicts come from a
    k-d tree, then rounds decide every point whose earlier neighbours are all decided.
    Returns (n,) bool.
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, bool)
    pairs = cKDTree(points).query_pairs(r_min, output_type="ndarray")
    if pairs.size == 0:
        return np.ones(n, bool)
    a = np.minimum(pairs[:, 0], pairs[:, 1])   # earlier
    b = np.maximum(pairs[:, 0], pairs[:, 1])   # later
    state = np.zeros(n, np.int8)                # 0 undecided, 1 kept, -1 rejected
    while True:
        und = state == 0
        if not und.any():
            break
        blocking = np.bincount(b, weights=(state[a] != -1).astype(np.float64), minlength=n)
        newly_kept = und & (blocking == 0)
        state[newly_kept] = 1
        hit = np.zeros(n, bool)
        hit[b[state[a] == 1]] = True
        state[und & hit & (state == 0)] = -1
    return state == 1


@dataclass
class Sites:
    """Site table (continuous mm, generator frame). ``kind``: 0 canal, 1 resorption cavity."""

    y: np.ndarray
    z: np.ndarray
    s: np.ndarray
    theta: np.ndarray
    radius: np.ndarray      # canal equivalent radius r (mm)
    aspect: np.ndarray      # q
    angle: np.ndarray       # ellipse orientation (rad)
    kind: np.ndarray        # 0 canal, 1 cavity
    volkmann: np.ndarray    # bool
    n_candidates: int
    candidate_density: float
    extra: dict = field(default_factory=dict)


def draw_sites(p: ScanParams, anat: Anatomy, depth: DepthLattice) -> Sites:
    """Canal, cavity and Volkmann sites (docs/scans.md §4 step 5), independent of the pixel size."""
    rng = stream(p.seed, "sites")
    box = anat.r_max + 0.01
    n_draw = int(round(3 * (2 * box) ** 2 / p.r_min ** 2))
    pts = rng.uniform(-box, box, size=(n_draw, 2))
    y, z = pts[:, 0], pts[:, 1]
    pts = pts[rsa_in_order(pts, p.r_min)]          # RSA over the whole box, then keep the cortex:
    m, med = anat.masks(pts[:, 0], pts[:, 1])       # no excess candidate density at the contours
    pts = pts[m & ~med]
    n = len(pts)
    u_acc = rng.uniform(size=n)
    y, z = pts[:, 0], pts[:, 1]
    s = np.clip(depth.s_at(y, z).astype(np.float64), 0.0, 1.0)
    th = anat.angle(y, z)
    pc = np.minimum(porosity_cortex(p, s, th), p.p_cap)
    r_med = 0.5e-3 * (p.d_med_um[0] + (p.d_med_um[1] - p.d_med_um[0]) * s)
    er2 = r_med ** 2 * np.exp(2 * p.sigma_ln ** 2)
    d_lo, d_hi = RC_D_RANGE
    a_rc = 0.7 * np.pi * (d_lo ** 2 + d_lo * d_hi + d_hi ** 2) / 12.0   # 0.7·π·E[(D/2)²], D ~ U
    a_site = (1 - p.f_rc) * np.pi * er2 + p.f_rc * a_rc + p.f_vk * A_VK_MM2
    n_a = pc / a_site
    area_cx = anat.area_m - anat.area_med
    n_cand = n / area_cx
    acc = u_acc < np.minimum(1.0, n_a / n_cand)

    ra = stream(p.seed, "attributes")
    u_kind = ra.uniform(size=n)
    z_r = ra.standard_normal(n)
    z_q = ra.standard_normal(n)
    ang = ra.uniform(0.0, np.pi, n)
    rc_d = ra.uniform(d_lo, d_hi, n)
    rc_n = ra.integers(3, 7, n)
    rc_off = ra.standard_normal((n, 6, 2)) * (0.18 * rc_d)[:, None, None]
    rc_rf = ra.uniform(0.45, 0.75, (n, 6))
    vk_len = ra.uniform(0.060, 0.200, n)
    vk_w = ra.uniform(0.015, 0.025, n)
    vk_dir = th + ra.normal(0.0, 0.5, n)
    ost_u = ra.uniform(size=n)
    ost_dark = ra.uniform(0.0, 0.15, n)

    lo, hi = 0.5e-3 * np.asarray(p.d_clip_um)
    radius = np.clip(r_med * np.exp(p.sigma_ln * z_r), lo, hi)
    aspect = np.clip(1.3 * np.exp(0.25 * z_q), 1.0, 3.0)
    kind = (u_kind < p.f_rc).astype(np.int8)
    vk = (u_kind >= p.f_rc) & (u_kind < p.f_rc + p.f_vk)
    sel = np.nonzero(acc)[0]
    extra = {"rc_d": rc_d[sel], "rc_n": rc_n[sel], "rc_off": rc_off[sel], "rc_rf": rc_rf[sel],
             "vk_len": vk_len[sel], "vk_w": vk_w[sel], "vk_dir": vk_dir[sel],
             "osteon": ost_u[sel] < 0.35, "osteon_dark": ost_dark[sel], "index": sel}
    return Sites(y=y[sel], z=z[sel], s=s[sel], theta=th[sel], radius=radius[sel], aspect=aspect[sel],
                 angle=ang[sel], kind=kind[sel], volkmann=vk[sel], n_candidates=n,
                 candidate_density=float(n_cand), extra=extra)


# ---------------------------------------------------------------- vectorised stamping

_CHUNK = 3_000_000


def _pix(n, h, y, z):
    c = (n - 1) / 2.0
    return c - np.asarray(z) / h, c + np.asarray(y) / h   # fractional (row, col)


def stamp_ellipses(n: int, h: float, y, z, a, b, ang):
    """Pixels whose centres lie in the ellipses (centre y, z; semi-axes a, b along angle ang).

    Batched by stencil half-width: one vectorised test per (size, chunk), no per-site loop.
    Returns (flat pixel index, stamp index) int64 arrays.
    """
    y, z, a, b, ang = (np.asarray(v, np.float64) for v in (y, z, a, b, ang))
    rows, cols = _pix(n, h, y, z)
    half = np.ceil(np.maximum(a, b) / h).astype(np.int64) + 1
    out_i, out_k = [], []
    c = (n - 1) / 2.0
    for w in np.unique(half):
        idx = np.nonzero(half == w)[0]
        off = np.arange(-w, w + 1)
        per = (2 * w + 1) ** 2
        for start in range(0, idx.size, max(1, _CHUNK // per)):
            k = idx[start:start + max(1, _CHUNK // per)]
            i0 = np.rint(rows[k]).astype(np.int64)
            j0 = np.rint(cols[k]).astype(np.int64)
            ii = i0[:, None, None] + off[None, :, None]
            jj = j0[:, None, None] + off[None, None, :]
            dy = (jj - c) * h - y[k, None, None]
            dz = (c - ii) * h - z[k, None, None]
            ca, sa = np.cos(ang[k])[:, None, None], np.sin(ang[k])[:, None, None]
            u = (dy * ca + dz * sa) / a[k, None, None]
            v = (-dy * sa + dz * ca) / b[k, None, None]
            hit = (u * u + v * v <= 1.0) & (ii >= 0) & (ii < n) & (jj >= 0) & (jj < n)
            kk = np.broadcast_to(k[:, None, None], hit.shape)
            out_i.append((ii * n + jj)[hit])
            out_k.append(kk[hit])
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_i), np.concatenate(out_k)


def stamp_capsules(n: int, h: float, y0, z0, y1, z1, half_width):
    """Pixels within ``half_width`` of the segments (y0, z0)–(y1, z1) (Volkmann channels)."""
    y0, z0, y1, z1, hw = (np.asarray(v, np.float64) for v in (y0, z0, y1, z1, half_width))
    ym, zm = 0.5 * (y0 + y1), 0.5 * (z0 + z1)
    rows, cols = _pix(n, h, ym, zm)
    half = np.ceil((0.5 * np.hypot(y1 - y0, z1 - z0) + hw) / h).astype(np.int64) + 1
    out = []
    c = (n - 1) / 2.0
    ey, ez = y1 - y0, z1 - z0
    l2 = np.maximum(ey * ey + ez * ez, 1e-18)
    for w in np.unique(half):
        k = np.nonzero(half == w)[0]
        off = np.arange(-w, w + 1)
        i0 = np.rint(rows[k]).astype(np.int64)
        j0 = np.rint(cols[k]).astype(np.int64)
        ii = i0[:, None, None] + off[None, :, None]
        jj = j0[:, None, None] + off[None, None, :]
        py = (jj - c) * h - y0[k, None, None]
        pz = (c - ii) * h - z0[k, None, None]
        t = np.clip((py * ey[k, None, None] + pz * ez[k, None, None]) / l2[k, None, None], 0.0, 1.0)
        dy = py - t * ey[k, None, None]
        dz = pz - t * ez[k, None, None]
        hit = (dy * dy + dz * dz <= hw[k, None, None] ** 2) & (ii >= 0) & (ii < n) & (jj >= 0) & (jj < n)
        out.append((ii * n + jj)[hit])
    return np.concatenate(out) if out else np.zeros(0, np.int64)


# ---------------------------------------------------------------- random fields


def lattice_field(seed: int, index: int, sigma_mm: float, half_width_mm: float):
    """Unit-variance Gaussian-filtered white noise on the fixed lattice of spacing σ/4 (docs/scans.md §5).

    Returns (field (m, m) float64, spacing, K) with node (i, j) at y = (j − K)·Δ, z = (K − i)·Δ.
    """
    d = sigma_mm / 4.0
    k = int(np.ceil((half_width_mm + 4 * sigma_mm) / d))
    rng = stream(seed, "fields", index)
    white = rng.standard_normal((2 * k + 1, 2 * k + 1), dtype=np.float32)
    g = ndimage.gaussian_filter(white, sigma=4.0, mode="wrap").astype(np.float64)
    g -= g.mean()
    g /= g.std()
    return g, d, k


def sample_lattice(spline_coeffs: np.ndarray, d: float, k: int, y, z) -> np.ndarray:
    """Cubic B-spline interpolation of a prefiltered lattice field at points (y, z) (mm)."""
    coords = np.stack([k - np.asarray(z, np.float64) / d, k + np.asarray(y, np.float64) / d])
    return ndimage.map_coordinates(spline_coeffs, coords, order=3, prefilter=False, mode="nearest")


class NoiseFields:
    """G (two scales), G₂ and S of docs/scans.md §4 step 6, each evaluable anywhere in the FOV."""

    def __init__(self, p: ScanParams):
        hw = p.fov_mm / 2
        self._f = []
        specs = [(i, s) for i, s in enumerate(p.field_sigmas)]
        specs += [(len(p.field_sigmas), p.band_sigma), (len(p.field_sigmas) + 1, p.selector_sigma)]
        for idx, sig in specs:
            g, d, k = lattice_field(p.seed, idx, sig, hw)
            self._f.append((ndimage.spline_filter(g, order=3), d, k))
        self.weights = np.asarray(p.field_weights, float)
        self.ng = len(p.field_sigmas)

    def G(self, y, z):
        acc = sum(w * sample_lattice(*self._f[i], y, z) for i, w in enumerate(self.weights))
        return acc / np.sqrt(np.sum(self.weights ** 2))

    def G2(self, y, z):
        return sample_lattice(*self._f[self.ng], y, z)

    def S(self, y, z):
        return sample_lattice(*self._f[self.ng + 1], y, z)


# ---------------------------------------------------------------- result


@dataclass
class SyntheticScan:
    """Everything one generator run produces (docs/scans.md §4 step 10). Arrays in the image layout.

    Attributes:
        params: the ScanParams; pixel_um: pixel size (µm); n: image side (px).
        bone_true, bone, M, Med: (n, n) bool (true bone, binarised bone, masks).
        grey: (n, n) float32 emulated radiograph (None if not kept).
        s, P: (n, n) float32 depth and target porosity (0 outside their regions).
        fbm_pixels: (n, n) float64 fbm map (NaN outside the mask recovered from ``bone``, which differs
            from M by a few rim pixels where pores cut the periosteum). section: the model-grid Section.
        sites: the Sites table; threshold: Otsu level; meta: provenance.
    """

    params: ScanParams
    pixel_um: float
    n: int
    bone_true: np.ndarray
    bone: np.ndarray
    M: np.ndarray
    Med: np.ndarray
    grey: np.ndarray | None
    s: np.ndarray
    P: np.ndarray
    fbm_pixels: np.ndarray
    section: Section
    sites: Sites
    threshold: float
    anatomy: Anatomy
    meta: dict

    @property
    def pixel_mm(self) -> float:
        return self.pixel_um * 1e-3

    @property
    def cortex(self) -> np.ndarray:
        return self.M & ~self.Med

    def coords_mm(self):
        """1-D pixel-centre coordinates: (y of each column, z of each row), generator frame."""
        c = (self.n - 1) / 2.0
        ax = (np.arange(self.n) - c) * self.pixel_mm
        return ax, -ax

    def write_png(self, path) -> Path:
        """Write the binarised image as a 1-bit PNG with pHYs and the metadata text chunk."""
        return write_png_1bit(path, self.bone, self.pixel_um, text=png_text(self))

    def sidecar(self) -> dict:
        return {"preset": self.params.name, "seed": int(self.params.seed), "pixel_um": float(self.pixel_um),
                "generator": "taichi_bone.scan.generator", "generator_version": GENERATOR_VERSION,
                "size_px": [int(self.n), int(self.n)], "fov_mm": float(self.params.fov_mm),
                "otsu_threshold": float(self.threshold),
                "orientation": {"rotation_deg": 0.0, "mirror": bool(self.params.mirror),
                                "anterior": "up", "medial": "right" if self.params.mirror else "left",
                                "origin": "image_centre"}}


def png_text(scan: SyntheticScan) -> dict:
    """The JSON stored in the PNG's ``taichi_bone`` text chunk."""
    return {"generator": "taichi_bone.scan.generator", "generator_version": GENERATOR_VERSION,
            "preset": scan.params.name, "seed": int(scan.params.seed), "pixel_um": float(scan.pixel_um),
            "frame": {"y_image": "mediolateral, +lateral = +column", "z_image": "anteroposterior, "
                      "+anterior = -row (anterior at the top)", "origin": "image_centre",
                      "rotation_deg": 0.0, "mirror": bool(scan.params.mirror)}}


def _check_pixel(pixel_um) -> float:
    try:
        h = float(pixel_um)
    except (TypeError, ValueError):
        raise BadInput(f"pixel size must be a number of µm, got {pixel_um!r}") from None
    lo, hi = PIXEL_UM_RANGE
    if not (lo <= h <= hi):
        raise BadInput(f"generator pixel size {h:g} µm is outside {lo:g}–{hi:g} µm; use 7, 14 or 20 µm")
    return h


def generate(preset: str | ScanParams = "young", seed: int | None = None, pixel_um: float = 14.0,
             spacing_mm: float = 0.8, keep_grey: bool = True) -> SyntheticScan:
    """Generate one synthetic microradiograph and its fbm field (docs/scans.md §4).

    Args:
        preset: 'young', 'elderly' or a ScanParams.
        seed: overrides the preset's bundled seed (young 1, elderly 2).
        pixel_um: pixel size in µm (5–40; 7 is the paper's, 14 the bundled assets').
        spacing_mm: model grid spacing of the returned Section.
        keep_grey: keep the emulated grey radiograph (float32, n×n) in the result.
    """
    p = preset if isinstance(preset, ScanParams) else scan_preset(preset, seed)
    if isinstance(preset, ScanParams) and seed is not None:
        from dataclasses import replace
        p = replace(p, seed=seed)
    hum = _check_pixel(pixel_um)
    h = hum * 1e-3
    if spacing_mm < h:
        raise BadInput(f"grid spacing {spacing_mm} mm is finer than the {hum:g} µm pixels; use spacing >= pixel size")
    n = int(round(p.fov_mm / h))
    c = (n - 1) / 2.0
    ax = (np.arange(n) - c) * h
    anat = Anatomy(p)

    # steps 1–2: masks at the pixel centres (analytic contours)
    yy, zz = ax[None, :], -ax[:, None]
    M, Med = anat.masks(yy, zz)

    # step 3–4: depth and target porosity, evaluated on the pixels of M only
    depth = DepthLattice(anat)
    ri, ci = np.nonzero(M)
    py, pz = ax[ci], -ax[ri]
    s_m = depth.s_at(py, pz)
    dm_m = depth.dm_at(py, pz)
    in_med = Med[ri, ci]
    th_m = anat.angle(py, pz)
    P_m = np.where(in_med, porosity_medulla(p, dm_m), porosity_cortex(p, s_m, th_m)).astype(np.float32)
    del th_m

    # step 5: sites and stamps
    sites = draw_sites(p, anat, depth)
    bone = M.copy()
    flat = bone.ravel()
    canal = sites.kind == 0
    a_ax = sites.radius * np.sqrt(sites.aspect)
    b_ax = sites.radius / np.sqrt(sites.aspect)
    hits, _ = stamp_ellipses(n, h, sites.y[canal], sites.z[canal], a_ax[canal], b_ax[canal], sites.angle[canal])
    flat[hits] = False
    rc = np.nonzero(sites.kind == 1)[0]
    if rc.size:
        ex = sites.extra
        nd = ex["rc_n"][rc]
        use = np.arange(6)[None, :] < nd[:, None]
        cy = (sites.y[rc, None] + ex["rc_off"][rc, :, 0])[use]
        cz = (sites.z[rc, None] + ex["rc_off"][rc, :, 1])[use]
        rr = (0.5 * ex["rc_d"][rc, None] * ex["rc_rf"][rc])[use]
        hits, _ = stamp_ellipses(n, h, cy, cz, rr, rr, np.zeros_like(rr))
        flat[hits] = False
    vk = np.nonzero(sites.volkmann & canal)[0]
    if vk.size:
        ex = sites.extra
        d = ex["vk_dir"][vk]
        if p.mirror:
            d = np.pi - d
        y1 = sites.y[vk] + ex["vk_len"][vk] * np.cos(d)
        z1 = sites.z[vk] + ex["vk_len"][vk] * np.sin(d)
        flat[stamp_capsules(n, h, sites.y[vk], sites.z[vk], y1, z1, 0.5 * ex["vk_w"][vk])] = False

    # step 6: excess porosity from the random fields
    pc = np.minimum(P_m, p.p_cap)
    prf = np.clip((P_m - pc) / (1.0 - pc), 0.0, 1.0)
    need = (prf > 1e-4) & ~(in_med & (dm_m >= p.w_m))
    if need.any():
        fields = NoiseFields(p)
        qy, qz = py[need], pz[need]
        pr = prf[need].astype(np.float64)
        band = pr + 0.12 * fields.S(qy, qz) > 0.55
        G = fields.G(qy, qz)
        pore = ~band & (G > special.ndtri(1.0 - pr))
        if band.any():
            G2 = fields.G2(qy[band], qz[band])
            Pb = P_m[need][band].astype(np.float64)
            pore[band] = ~(np.abs(G2) < special.ndtri((2.0 - Pb) / 2.0))
        sel = np.nonzero(need)[0][pore]
        bone[ri[sel], ci[sel]] = False
    # clean-up: no bone deep in the marrow; drop small floating specks wholly in Med
    deep = in_med & (dm_m >= p.w_m)
    bone[ri[deep], ci[deep]] = False
    lab, nl = ndimage.label(bone, structure=np.ones((3, 3), bool))
    if nl:
        size = np.bincount(lab.ravel(), minlength=nl + 1)
        out_med = np.bincount(lab.ravel(), weights=(~Med).ravel().astype(np.float64), minlength=nl + 1)
        drop = (out_med == 0) & (size * h * h < 0.002)
        drop[0] = False
        bone[drop[lab]] = False
    del lab

    # step 7: microradiograph emulation
    factor = np.ones(n * n, np.float32)
    ost = np.nonzero(sites.extra["osteon"])[0]
    if ost.size:
        orad = np.clip(3.5 * sites.radius[ost], 0.060, 0.110)
        oi, ok = stamp_ellipses(n, h, sites.y[ost], sites.z[ost], orad, orad, np.zeros_like(orad))
        owner = np.full(n * n, np.iinfo(np.int64).max, np.int64)
        np.minimum.at(owner, oi, ost[ok])   # lowest site index wins: order-independent
        has = owner != np.iinfo(np.int64).max
        factor[has] = 1.0 - sites.extra["osteon_dark"][owner[has]].astype(np.float32)
        del owner
    grey = np.where(bone.ravel(), factor, np.float32(p.background_grey)).reshape(n, n)
    del factor
    sig_px = p.psf_fwhm_um / 2.355 / hum
    grey = ndimage.gaussian_filter(grey, sigma=sig_px, mode="nearest", truncate=4.0)
    grey += np.float32(p.noise_sigma) * stream(p.seed, "noise").standard_normal((n, n), dtype=np.float32)
    t = imageops.otsu_threshold(grey[M])
    binarised = (grey >= t) & M

    # steps 8–9: fbm and the model grid, read from the binarised image exactly as the loader reads a
    # scan (mask recovered by closing + hole filling), so that loading the PNG gives the same Section
    from taichi_bone.scan.pipeline import prepare
    section, stages = prepare(binarised, spacing_mm=spacing_mm, pixel_um=hum, threshold="binary",
                              orientation=Orientation(0.0, p.mirror, "file"), origin="image_centre",
                              section_width_mm=None)
    fbm_pix = stages.fbm_pixels
    section.meta.update({"source": f"synthetic:{p.name}:seed{p.seed}:{hum:g}um", "otsu_threshold": float(t),
                         "preset": p.name, "seed": int(p.seed), "generator_version": GENERATOR_VERSION})
    s_full = np.zeros((n, n), np.float32)
    s_full[ri, ci] = np.where(in_med, 1.0, s_m)
    P_full = np.zeros((n, n), np.float32)
    P_full[ri, ci] = P_m
    meta = {"seed": int(p.seed), "preset": p.name, "params": asdict(p), "generator_version": GENERATOR_VERSION,
            "pixel_um": hum, "fov_mm": p.fov_mm, "n": n, "otsu_threshold": float(t),
            "frame": "image: y mediolateral +lateral (columns), z anteroposterior +anterior (up); origin image centre",
            "candidate_density_per_mm2": sites.candidate_density, "n_sites": int(sites.y.size)}
    return SyntheticScan(params=p, pixel_um=hum, n=n, bone_true=bone, bone=binarised, M=M, Med=Med,
                         grey=grey if keep_grey else None, s=s_full, P=P_full, fbm_pixels=fbm_pix,
                         section=section, sites=sites, threshold=float(t), anatomy=anat, meta=meta)


def generate_scan(preset: str = "young", seed: int | None = None, pixel_um: float = 14.0,
                  out_path=None, sidecar: bool = True) -> SyntheticScan:
    """Generate a scan and, if ``out_path`` is given, write its 1-bit PNG (+ JSON sidecar ``.json``)."""
    scan = generate(preset, seed, pixel_um)
    if out_path is not None:
        out = Path(out_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        scan.write_png(out)
        if sidecar:
            out.with_suffix(".json").write_text(json.dumps(scan.sidecar(), indent=2, sort_keys=True) + "\n")
    return scan

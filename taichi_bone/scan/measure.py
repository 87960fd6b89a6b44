"""Measurements of a synthetic section for the docs/scans.md §8 validation checklist (definitions of §8.1).

All functions take a :class:`~taichi_bone.scan.generator.SyntheticScan` (image layout, generator
frame: y mediolateral +lateral, z anteroposterior +anterior) and return plain floats / dicts.
Lengths in mm, areas in mm², porosities as fractions.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage, stats


def crofton_perimeter(mask: np.ndarray, pixel_mm: float) -> float:
    """Crofton estimate with 4 directions: L = ½·(π/4)·Σ_d N_d·δ_d (docs/scans.md §8)."""
    m = mask.astype(np.int8)
    n0 = np.count_nonzero(np.diff(m, axis=1))
    n90 = np.count_nonzero(np.diff(m, axis=0))
    n45 = np.count_nonzero(m[1:, 1:] != m[:-1, :-1])
    n135 = np.count_nonzero(m[1:, :-1] != m[:-1, 1:])
    return 0.5 * (np.pi / 4) * ((n0 + n90) * pixel_mm + (n45 + n135) * pixel_mm / np.sqrt(2))


def geometry(scan) -> dict:
    """G1–G8, G10, G11: diameters, PI, perimeter, TA, MA, TSPP, sector cortical thicknesses."""
    h = scan.pixel_mm
    y, z = scan.coords_mm()
    M, Med = scan.M, scan.Med
    rows = np.nonzero(M.any(axis=1))[0]
    cols = np.nonzero(M.any(axis=0))[0]
    ap = (rows[-1] - rows[0] + 1) * h
    ml = (cols[-1] - cols[0] + 1) * h
    ta = M.sum() * h * h
    ma = Med.sum() * h * h
    tspp = 1.0 - (scan.bone & M).sum() * h * h / ta
    ri, ci = np.nonzero(scan.cortex)
    py, pz = y[ci], z[ri]
    r = np.hypot(py, pz)
    th = np.degrees(np.arctan2(pz, py))
    sec = np.clip(((th + 180.0) // 10).astype(int), 0, 35)
    rmax = np.full(36, -np.inf)
    rmin = np.full(36, np.inf)
    np.maximum.at(rmax, sec, r)
    np.minimum.at(rmin, sec, r)
    thick = rmax - rmin
    centres = -180.0 + 5.0 + 10.0 * np.arange(36)

    def mean_near(deg):
        d = np.abs((centres - deg + 180.0) % 360.0 - 180.0)
        return float(thick[d <= 20.0].mean())

    ant, post, med, lat = mean_near(90.0), mean_near(-90.0), mean_near(180.0), mean_near(0.0)
    if scan.params.mirror:
        med, lat = lat, med
    return {"AP_mm": ap, "ML_mm": ml, "PI": 100.0 * ap / ml, "perimeter_mm": crofton_perimeter(M, h),
            "TA_mm2": ta, "MA_mm2": ma, "TSPP": tspp, "CtTh_mean_mm": float(thick.mean()),
            "CtTh_anterior_mm": ant, "CtTh_posterior_mm": post, "CtTh_medial_mm": med, "CtTh_lateral_mm": lat}


def porosity(scan, bone: np.ndarray | None = None) -> dict:
    """P1–P5: cortical porosity whole, by thirds of s, ten s bins, octants; the target field means."""
    bone = scan.bone if bone is None else bone
    cx = scan.cortex
    s = scan.s[cx]
    pore = ~bone[cx]
    target = scan.P[cx]
    y, z = scan.coords_mm()
    ri, ci = np.nonzero(cx)
    th = scan.anatomy.angle(y[ci], z[ri])
    thirds = np.clip((s * 3).astype(int), 0, 2)
    bins = np.clip((s * 10).astype(int), 0, 9)
    octs = np.clip(((th + np.pi) // (np.pi / 4)).astype(int), 0, 7)
    third_p = np.bincount(thirds, pore, 3) / np.bincount(thirds, minlength=3)
    third_t = np.bincount(thirds, target, 3) / np.bincount(thirds, minlength=3)
    bin_p = np.bincount(bins, pore, 10) / np.maximum(np.bincount(bins, minlength=10), 1)
    oct_p = np.bincount(octs, pore, 8) / np.bincount(octs, minlength=8)
    rho = stats.spearmanr(np.arange(10), bin_p).statistic
    # octant k spans [-180 + 45k, -135 + 45k): posterior flanks -90 -> k = 1, 2; anterolateral flanks +45 -> k = 4, 5
    special = [1, 2, 4, 5]
    others = [0, 3, 6, 7]
    return {"whole": float(pore.mean()), "thirds": third_p.tolist(), "thirds_target": third_t.tolist(),
            "bins": bin_p.tolist(), "spearman": float(rho), "octants": oct_p.tolist(),
            "post_al_minus_others": float(oct_p[special].mean() - oct_p[others].mean()),
            "post_al_are_top4": set(np.argsort(oct_p)[-4:].tolist()) == set(special)}


def pores(scan, bone: np.ndarray | None = None, min_deq_um: float = 20.0, max_deq_um: float = 180.0) -> dict:
    """C1–C6: 4-connected pore components of Cortex ∧ ¬bone; canals are 20 ≤ d_eq < 180 µm."""
    bone = scan.bone if bone is None else bone
    h = scan.pixel_mm
    cx = scan.cortex
    lab, n = ndimage.label(cx & ~bone)
    cnt, l1, l2 = _component_shapes(lab, n)
    l2 = np.maximum(l2, 1e-12)
    area = cnt * h * h
    s_mean = np.bincount(lab.ravel(), np.where(cx, scan.s, 0).ravel().astype(np.float64), minlength=n + 1)[1:] / cnt
    deq_um = 2e3 * np.sqrt(area / np.pi)
    canal = (deq_um >= min_deq_um) & (deq_um < max_deq_um)
    cx_area = cx.sum() * h * h
    third = np.clip((s_mean * 3).astype(int), 0, 2)
    third_area = np.bincount(np.clip((scan.s[cx] * 3).astype(int), 0, 2), minlength=3) * h * h
    dens_third = np.bincount(third[canal], minlength=3) / third_area
    d = deq_um[canal]
    big = deq_um >= 360.0
    return {"n_canals": int(canal.sum()), "density_per_mm2": float(canal.sum() / cx_area),
            "density_thirds_per_mm2": dens_third.tolist(),
            "median_deq_um": float(np.median(d)), "p90_deq_um": float(np.percentile(d, 90)),
            "std_ln_deq": float(np.std(np.log(d))),
            "median_aspect": float(np.median(np.sqrt(l1 / l2)[canal])),
            "giant_area_share": float(area[big].sum() / area.sum()),
            "giant_mean_s": float((area[big] * s_mean[big]).sum() / max(area[big].sum(), 1e-12))}


def fbm_stats(scan) -> dict:
    """F1–F3: fbm at the model nodes that fall in Cortex (analytic contours at the node positions)."""
    f, ym, zm = scan.section.nodes()
    m, med = scan.anatomy.masks(zm, ym)   # model (y AP, z ML) -> generator (y = z_model, z = y_model)
    cort = m & ~med
    fc = f[cort]
    return {"n_nodes": int(f.size), "n_cortical": int(cort.sum()), "mean": float(fc.mean()),
            "p5": float(np.percentile(fc, 5)), "min": float(fc.min()), "n_above_0985": int((f > 0.985).sum()),
            "all_in_01": bool(np.all((f >= 0) & (f <= 1)))}


def checklist(scan, canals: bool = True) -> dict:
    """All docs/scans.md §8 measurements of one scan."""
    out = {"geometry": geometry(scan), "porosity": porosity(scan), "fbm": fbm_stats(scan)}
    if canals:
        out["pores"] = pores(scan)
    out["true_porosity"] = porosity(scan, scan.bone_true)["whole"]
    return out


# ---------------------------------------------------------------- images other than the generator's own
# (docs/scans.md §7 loader round trips, B1 and §5 seed stability); a pixel grid is given by its shape, its
# pixel size and the (row, col) position of the generator's origin.


def generator_origin_rc(n: int, factor: int = 1) -> tuple[float, float]:
    """(row, col) of the generator's origin in an ``n``-pixel generator image block-averaged by ``factor``.

    Block (i, j) of :func:`block_average` covers the generator pixels ``factor·i … factor·i + factor − 1``,
    so its centre sits at generator index ``factor·i + (factor − 1)/2``.
    """
    c = ((n - 1) / 2.0 - (factor - 1) / 2.0) / factor
    return c, c


def block_average(img: np.ndarray, factor: int) -> np.ndarray:
    """Mean over ``factor × factor`` pixel blocks (trailing rows/columns that do not fill a block are dropped).

    Emulates a coarser scan of the same object (docs/scans.md §6.2). Returns (H//factor, W//factor) float64.
    """
    k = int(factor)
    if k < 1:
        raise ValueError(f"block factor must be >= 1, got {factor!r}")
    rows, cols = img.shape[0] // k, img.shape[1] // k
    a = np.asarray(img[:rows * k, :cols * k], dtype=np.float64)
    return a.reshape(rows, k, cols, k).mean(axis=(1, 3))


def masks_on_grid(anatomy, shape, pixel_mm: float, origin_rc) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (M, Med) at the pixel centres of an image grid (generator frame, origin at ``origin_rc``)."""
    y = (np.arange(shape[1]) - origin_rc[1]) * pixel_mm
    z = (origin_rc[0] - np.arange(shape[0])) * pixel_mm
    return anatomy.masks(y[None, :], z[:, None])


def cortical_porosity(bone: np.ndarray, cortex: np.ndarray) -> float:
    """Whole-cortex porosity 1 − bone/pixels inside ``cortex`` (docs/scans.md §8), as a fraction."""
    return float(1.0 - np.count_nonzero(bone & cortex) / np.count_nonzero(cortex))


def section_fbm_stats(section, anatomy) -> dict:
    """F1–F3 of any Section (e.g. one loaded from a grey image) at its nodes in the analytic Cortex.

    The section's model frame (y AP, z ML) must share the generator's origin; the Cortex test is the
    analytic contour of ``anatomy`` at the node positions (as :func:`fbm_stats` does for the generator).
    """
    f, ym, zm = section.nodes()
    m, med = anatomy.masks(zm, ym)
    fc = f[m & ~med]
    return {"n_cortical": int(fc.size), "mean": float(fc.mean()), "p5": float(np.percentile(fc, 5)),
            "min": float(fc.min())}


# ---------------------------------------------------------------- C7: FEXHIP-like windows (§8.1)


def _component_shapes(lab: np.ndarray, n: int):
    """Pixel count and second-moment eigenvalues (λ₁ ≥ λ₂, px², pixel-box corrected) of labels 1..n."""
    idx = lab.ravel()
    rr, cc = np.indices(lab.shape)

    def w(a):
        return np.bincount(idx, a.ravel().astype(np.float64), minlength=n + 1)[1:]

    cnt = np.bincount(idx, minlength=n + 1)[1:].astype(np.float64)
    mr, mc = w(rr) / cnt, w(cc) / cnt
    vrr = w(rr * rr) / cnt - mr ** 2 + 1 / 12
    vcc = w(cc * cc) / cnt - mc ** 2 + 1 / 12
    vrc = w(rr * cc) / cnt - mr * mc
    tr, det = vrr + vcc, vrr * vcc - vrc ** 2
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    return cnt, tr / 2 + disc, np.maximum(tr / 2 - disc, 0.0)


def fexhip_windows(bone: np.ndarray, cortex: np.ndarray, pixel_mm: float, window_mm: float = 0.5,
                   bvtv_min: float = 0.88, min_deq_um: float = 10.0) -> dict:
    """FEXHIP-like window statistics (docs/scans.md §8, C7 of §8.2).

    The image is tiled from its top-left corner with square windows of ``round(window_mm/h)`` pixels.
    Windows lying wholly in ``cortex`` with BV/TV > ``bvtv_min`` are kept. In each, the interior canals
    are the 4-connected pore components (¬bone) with d_eq ≥ ``min_deq_um`` that do not touch the window
    edge. Per window: area fraction = pore pixels / window pixels (all pores, = 1 − BV/TV), canals/mm² =
    interior canals / window area, and (windows with at least one interior canal) the mean canal area
    and the mean major / minor axis (4√λ of the second central moments).

    Args:
        bone, cortex: (H, W) bool images (binarised bone, Cortex mask).
        pixel_mm: pixel size (mm).
    Returns:
        dict with the medians over windows ('area_fraction', 'canals_per_mm2', 'mean_canal_area_um2',
        'mean_major_um', 'mean_minor_um'), 'n_windows', 'n_windows_with_canals', 'window_mm' (the side
        actually used) and the per-window arrays under 'per_window'.
    """
    k = max(1, int(round(window_mm / pixel_mm)))
    rows, cols = bone.shape[0] // k, bone.shape[1] // k
    b = bone[:rows * k, :cols * k].reshape(rows, k, cols, k).swapaxes(1, 2)   # (rows, cols, k, k)
    c = cortex[:rows * k, :cols * k].reshape(rows, k, cols, k).swapaxes(1, 2)
    bvtv = b.mean(axis=(2, 3))
    keep = c.all(axis=(2, 3)) & (bvtv > bvtv_min)
    win_area_mm2 = (k * pixel_mm) ** 2
    px_um2 = (pixel_mm * 1e3) ** 2
    min_px = np.pi * (0.5 * min_deq_um) ** 2 / px_um2          # d_eq >= min_deq  <=>  area >= π(d/2)²
    edge = np.zeros((k, k), bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    frac, dens, mean_area, major, minor = [], [], [], [], []
    for i, j in zip(*np.nonzero(keep)):
        pore = ~b[i, j]
        frac.append(pore.mean())
        lab, n = ndimage.label(pore)
        if n == 0:
            dens.append(0.0)
            continue
        cnt, l1, l2 = _component_shapes(lab, n)
        touching = np.zeros(n + 1, bool)
        touching[lab[edge]] = True
        ok = ~touching[1:] & (cnt >= min_px - 1e-9)
        dens.append(ok.sum() / win_area_mm2)
        if ok.any():
            mean_area.append(cnt[ok].mean() * px_um2)
            major.append(np.mean(4.0 * np.sqrt(l1[ok])) * pixel_mm * 1e3)
            minor.append(np.mean(4.0 * np.sqrt(l2[ok])) * pixel_mm * 1e3)
    per = {"area_fraction": np.asarray(frac), "canals_per_mm2": np.asarray(dens),
           "mean_canal_area_um2": np.asarray(mean_area), "mean_major_um": np.asarray(major),
           "mean_minor_um": np.asarray(minor)}
    med = {key: (float(np.median(v)) if v.size else float("nan")) for key, v in per.items()}
    return {**med, "n_windows": int(keep.sum()), "n_windows_with_canals": len(mean_area),
            "window_mm": k * pixel_mm, "per_window": per}


# ---------------------------------------------------------------- §5 seed stability across resolutions


def boundary_pixels(mask: np.ndarray) -> np.ndarray:
    """Pixels whose 3×3 neighbourhood is not uniform (the mask's inner and outer edge pixels)."""
    st = np.ones((3, 3), bool)
    return ndimage.binary_dilation(mask, st) & ~ndimage.binary_erosion(mask, st, border_value=1)


def nearest_on_grid(fine: np.ndarray, fine_mm: float, coarse_shape, coarse_mm: float) -> np.ndarray:
    """Sample a centred fine image at the pixel centres of a centred coarse grid (nearest fine pixel)."""
    def ix(n_c, n_f):
        pos = (np.arange(n_c) - (n_c - 1) / 2.0) * coarse_mm / fine_mm + (n_f - 1) / 2.0
        return np.clip(np.rint(pos).astype(np.int64), 0, n_f - 1)
    return fine[np.ix_(ix(coarse_shape[0], fine.shape[0]), ix(coarse_shape[1], fine.shape[1]))]


def mask_agreement(fine: np.ndarray, fine_mm: float, coarse: np.ndarray, coarse_mm: float) -> dict:
    """Compare one mask generated at two pixel sizes (both centred on the generator origin).

    The fine mask is read at the coarse pixel centres (nearest fine pixel, at most h_fine/√2 away), so a
    pixelisation difference can only sit where the coarse mask's 3×3 neighbourhood changes.
    Returns counts of mismatching pixels, of those off the coarse mask's boundary, and the fractions.
    """
    f = nearest_on_grid(fine, fine_mm, coarse.shape, coarse_mm)
    bnd = boundary_pixels(coarse)
    mis = f != coarse
    n_mis = int(mis.sum())
    off = int((mis & ~bnd).sum())
    return {"n_mismatch": n_mis, "n_off_boundary": off, "n_boundary": int(bnd.sum()),
            "mismatch_fraction": n_mis / coarse.size, "mismatch_fraction_of_boundary": n_mis / max(int(bnd.sum()), 1),
            "off_boundary_fraction": off / max(n_mis, 1)}


def site_agreement(a, b) -> float:
    """Share of the sites of table ``a`` found with identical position and attributes in table ``b``."""
    keys = ("y", "z", "radius", "aspect", "angle", "kind", "volkmann")
    rows_a = set(zip(*(np.asarray(getattr(a, k)).tolist() for k in keys)))
    rows_b = set(zip(*(np.asarray(getattr(b, k)).tolist() for k in keys)))
    return len(rows_a & rows_b) / max(len(rows_a), 1)


# ---------------------------------------------------------------- two preparations of one section


def grid_difference(ref, other, where: np.ndarray | None = None) -> dict:
    """Node-by-node comparison of two Sections whose nodes sit at the same model coordinates (docs/scans.md §7.2).

    Args:
        ref, other: :class:`~taichi_bone.section.Section` on grids of equal spacing and phase.
        where: optional (ny, nz) bool on ``ref``'s grid: compare only these nodes.
    Returns:
        dict: ``mad`` (mean |other − ref| over the nodes inside both), ``mad_cortex`` (over those with
        ref fbm > 0.5), ``bias`` (mean other − ref), ``max_abs``, ``n_common``, ``only_ref``, ``only_other``.
    """
    sp = ref.spacing_mm
    shift = np.array([(ref.y0_mm - other.y0_mm) / sp, (ref.z0_mm - other.z0_mm) / sp])
    if not np.isclose(other.spacing_mm, sp) or np.abs(shift - np.rint(shift)).max() > 1e-6:
        raise ValueError("the two grids differ in spacing or phase; prepare both about the same origin")
    f, y, z = ref.nodes()
    if where is not None:
        keep = np.asarray(where, bool)[ref.mask]
        f, y, z = f[keep], y[keep], z[keep]
    i = np.rint((y - other.y0_mm) / sp).astype(np.int64)
    j = np.rint((z - other.z0_mm) / sp).astype(np.int64)
    ok = (i >= 0) & (i < other.shape[0]) & (j >= 0) & (j < other.shape[1])
    g = np.full(f.shape, np.nan)
    g[ok] = other.fbm[i[ok], j[ok]]
    both = np.isfinite(g)
    d = g[both] - f[both]
    cortex = f[both] > 0.5
    return {"mad": float(np.abs(d).mean()), "mad_cortex": float(np.abs(d[cortex]).mean()), "bias": float(d.mean()),
            "max_abs": float(np.abs(d).max()), "n_common": int(both.sum()), "only_ref": int((~both).sum()),
            "only_other": int(other.mask.sum() - both.sum())}

"""Measurements of a synthetic section for the SCAN_RECIPE §8 validation checklist (definitions of §8.1).

All functions take a :class:`~taichi_bone.scan.generator.SyntheticScan` (image layout, generator
frame: y mediolateral +lateral, z anteroposterior +anterior) and return plain floats / dicts.
Lengths in mm, areas in mm², porosities as fractions.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage, stats


def crofton_perimeter(mask: np.ndarray, pixel_mm: float) -> float:
    """Crofton estimate with 4 directions: L = ½·(π/4)·Σ_d N_d·δ_d (SCAN_RECIPE §8.1)."""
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
    idx = lab.ravel()
    area = np.bincount(idx, minlength=n + 1)[1:] * h * h
    rr, cc = np.indices(lab.shape)
    def w(a):
        return np.bincount(idx, a.ravel().astype(np.float64), minlength=n + 1)[1:]
    cnt = area / (h * h)
    mr, mc = w(rr) / cnt, w(cc) / cnt
    vrr = w(rr * rr) / cnt - mr ** 2 + 1 / 12
    vcc = w(cc * cc) / cnt - mc ** 2 + 1 / 12
    vrc = w(rr * cc) / cnt - mr * mc
    tr, det = vrr + vcc, vrr * vcc - vrc ** 2
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    l1, l2 = tr / 2 + disc, np.maximum(tr / 2 - disc, 1e-12)
    s_mean = w(np.where(cx, scan.s, 0)) / cnt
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
    """All SCAN_RECIPE §8.2 measurements of one scan."""
    out = {"geometry": geometry(scan), "porosity": porosity(scan), "fbm": fbm_stats(scan)}
    if canals:
        out["pores"] = pores(scan)
    out["true_porosity"] = porosity(scan, scan.bone_true)["whole"]
    return out

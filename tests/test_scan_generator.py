"""Synthetic microradiograph generator: docs/scans.md §8 checklist, randomness (§5), assets (§6.2)."""
import filecmp

import numpy as np
import pytest

from taichi_bone.errors import BadInput
from taichi_bone.scan import generator as gen
from taichi_bone.scan import measure
from taichi_bone.scan.pipeline import prepare
from taichi_bone.scan.presets import GENERATOR_VERSION, scan_preset
from taichi_bone.scan.sections import bundled_scan_path, bundled_sidecar


@pytest.fixture(scope="module")
def young20():
    return gen.generate("young", pixel_um=20.0, keep_grey=False)


@pytest.fixture(scope="module")
def elderly20():
    return gen.generate("elderly", pixel_um=20.0, keep_grey=False)


@pytest.fixture(scope="module")
def assets14(tmp_path_factory):
    d = tmp_path_factory.mktemp("assets")
    return {name: gen.generate_scan(name, scan_preset(name).seed, 14.0, d / f"{name}.png") for name in
            ("young", "elderly")}, d


# ------------------------------------------------------------------ §8.2 geometry (G1–G11), 20 µm


def test_geometry_young(young20):
    g = measure.geometry(young20)
    assert 27 <= g["AP_mm"] <= 31 and 25.5 <= g["ML_mm"] <= 28.5
    assert 100 <= g["PI"] <= 120
    assert 83 <= g["perimeter_mm"] <= 95
    assert 520 <= g["TA_mm2"] <= 650 and 150 <= g["MA_mm2"] <= 200
    assert 0.24 <= g["TSPP"] <= 0.32
    assert 5.5 <= g["CtTh_mean_mm"] <= 7.0
    med, lat = g["CtTh_medial_mm"], g["CtTh_lateral_mm"]
    assert g["CtTh_posterior_mm"] - max(med, lat) >= 1.5
    assert abs(med - lat) / (0.5 * (med + lat)) <= 0.10
    assert g["CtTh_anterior_mm"] < min(med, lat)


def test_geometry_elderly(young20, elderly20):
    g, y = measure.geometry(elderly20), measure.geometry(young20)
    assert 27.5 <= g["AP_mm"] <= 31.5 and 26.5 <= g["ML_mm"] <= 30
    assert 100 <= g["PI"] <= 120
    assert 85 <= g["perimeter_mm"] <= 97
    assert 1.03 <= g["TA_mm2"] / y["TA_mm2"] <= 1.15
    assert 1.7 <= g["MA_mm2"] / y["MA_mm2"] <= 3.0
    assert 0.45 <= g["TSPP"] <= 0.60
    assert 3.0 <= g["CtTh_mean_mm"] <= 5.0
    med, lat = g["CtTh_medial_mm"], g["CtTh_lateral_mm"]
    assert g["CtTh_posterior_mm"] - max(med, lat) >= 1.5
    assert abs(med - lat) / (0.5 * (med + lat)) <= 0.20
    assert g["CtTh_anterior_mm"] < min(med, lat)


def test_geometry_matches_analytic_contour(young20):
    """§8.3: rasterised TA, MA and perimeter match the analytic contour within 0.5 %."""
    a = young20.anatomy
    g = measure.geometry(young20)
    assert g["TA_mm2"] == pytest.approx(a.area_m, rel=5e-3)
    assert g["MA_mm2"] == pytest.approx(a.area_med, rel=5e-3)
    th = np.linspace(-np.pi, np.pi, 20000, endpoint=False)
    r = a.r_periosteal(th)
    dr = np.gradient(r, th)
    assert g["perimeter_mm"] == pytest.approx(np.sum(np.sqrt(r ** 2 + dr ** 2)) * (th[1] - th[0]), rel=1e-2)


# ------------------------------------------------------------------ porosity (P1–P5), 20 µm


def test_porosity_young(young20):
    p = measure.porosity(young20)
    assert 0.040 <= p["whole"] <= 0.060
    peri, mid, endo = p["thirds"]
    assert 0.025 <= peri <= 0.045 and 0.035 <= mid <= 0.055 and 0.055 <= endo <= 0.085
    assert peri < mid < endo
    assert np.max(np.abs(np.subtract(p["thirds"], p["thirds_target"]))) <= 0.005      # P3
    assert p["spearman"] >= 0.9                                                        # P4
    assert np.max(np.abs(np.subtract(p["octants"], p["whole"]))) <= 0.015              # P5


def test_porosity_elderly(elderly20):
    p = measure.porosity(elderly20)
    assert 0.15 <= p["whole"] <= 0.25
    peri, mid, endo = p["thirds"]
    assert 0.05 <= peri <= 0.08 and 0.10 <= mid <= 0.17 and 0.35 <= endo <= 0.50
    assert peri < mid < endo
    rel = np.abs(np.subtract(p["thirds"], p["thirds_target"])) / np.asarray(p["thirds_target"])
    assert rel.max() <= 0.15                                                           # P3
    assert p["spearman"] >= 0.9                                                        # P4
    assert p["post_al_minus_others"] >= 0.015                                          # P5


def test_elderly_target_field_has_the_thomas_pattern(elderly20):
    """The target porosity is highest in the posterior and anterolateral octants (Thomas 2005)."""
    s = elderly20
    y, z = s.coords_mm()
    ri, ci = np.nonzero(s.cortex)
    th = s.anatomy.angle(y[ci], z[ri])
    octs = np.clip(((th + np.pi) // (np.pi / 4)).astype(int), 0, 7)
    t = np.bincount(octs, s.P[s.cortex], 8) / np.bincount(octs, minlength=8)
    assert set(np.argsort(t)[-4:].tolist()) == {1, 2, 4, 5}


# ------------------------------------------------------------------ fbm (F1–F3, §8.3), 20 µm


def test_fbm_young(young20):
    f = measure.fbm_stats(young20)
    assert f["all_in_01"]
    assert 0.92 <= f["mean"] <= 0.96
    assert 0.75 <= f["p5"] <= 0.88
    assert 0.50 <= f["min"] <= 0.65


def test_fbm_elderly(elderly20):
    f = measure.fbm_stats(elderly20)
    assert 0.75 <= f["mean"] <= 0.85
    assert f["p5"] < 0.55 and f["min"] < 0.45


def test_fbm_deep_marrow_and_periosteal_exclusion(young20):
    s = young20
    fp = s.fbm_pixels
    y, z = s.coords_mm()
    # depth into Med from the analytic lattice
    ri, ci = np.nonzero(s.Med)
    dm = gen.DepthLattice(s.anatomy).dm_at(y[ci], z[ri])
    deep = dm > s.params.w_m + 1.0
    assert np.nanmax(fp[ri[deep], ci[deep]]) <= 1e-5
    # within 50 µm of the periosteum
    from scipy import ndimage
    dp = ndimage.distance_transform_edt(s.M) * s.pixel_mm
    rim = s.M & (dp <= 0.05) & np.isfinite(fp)
    assert np.mean(fp[rim]) >= 0.9
    # without the exclusion (den = whole disk) the rim would fall to about one half
    r = gen.imageops.disk_radius_px(s.pixel_mm)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    conv = gen.imageops.DiskConvolver(s.M.shape, r)
    naive = conv(s.bone)[rim] / np.count_nonzero(yy ** 2 + xx ** 2 <= r * r)
    assert np.mean(naive) < 0.65


def test_node_path_matches_field(young20):
    """§8.3: disk sums at the nodes equal the interpolated full field within 1e-3."""
    s = young20
    a, _ = prepare(s.bone, pixel_um=20.0, threshold="binary", orientation=(0.0, False), origin="image_centre",
                   section_width_mm=None)
    b, _ = prepare(s.bone, pixel_um=20.0, threshold="binary", orientation=(0.0, False), origin="image_centre",
                   section_width_mm=None, fbm_method="nodes")
    assert np.array_equal(a.mask, b.mask)
    assert np.nanmax(np.abs(a.fbm - b.fbm)) <= 1e-3
    assert np.array_equal(a.fbm, s.section.fbm, equal_nan=True)


# ------------------------------------------------------------------ randomness and resolution (§5)


@pytest.mark.slow
def test_same_seed_same_output_and_seeds_differ():
    a = gen.generate("young", pixel_um=40.0, keep_grey=True)
    b = gen.generate("young", pixel_um=40.0, keep_grey=True)
    c = gen.generate("young", seed=3, pixel_um=40.0, keep_grey=False)
    assert np.array_equal(a.grey, b.grey) and np.array_equal(a.bone, b.bone)
    assert np.array_equal(a.section.fbm, b.section.fbm, equal_nan=True)
    assert not np.array_equal(a.M, c.M)


def test_sites_and_contours_do_not_depend_on_pixel_size(young20):
    c = gen.generate("young", pixel_um=40.0, keep_grey=False)
    for k in ("y", "z", "radius", "aspect", "angle", "kind"):
        assert np.array_equal(getattr(c.sites, k), getattr(young20.sites, k)), k
    pa, pb = measure.porosity(young20), measure.porosity(c)
    assert np.max(np.abs(np.subtract(pa["thirds"], pb["thirds"]))) <= 0.005


def test_noise_fields_keep_unit_variance():
    f = gen.NoiseFields(scan_preset("elderly"))
    rng = np.random.default_rng(0)
    y, z = rng.uniform(-15, 15, (2, 40000))
    for name in ("G", "G2", "S"):
        v = getattr(f, name)(y, z)
        assert abs(np.std(v) - 1.0) < 0.06 and abs(np.mean(v)) < 0.1, name


def test_rsa_matches_the_serial_rule():
    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 2, (3000, 2))
    kept = gen.rsa_in_order(pts, 0.11)
    ref = np.zeros(len(pts), bool)
    acc = []
    for i, p in enumerate(pts):
        if all(np.hypot(*(p - q)) > 0.11 for q in acc):
            acc.append(p)
            ref[i] = True
    assert np.array_equal(kept, ref)


def test_vectorised_stamps_match_brute_force():
    n, h = 80, 0.014
    rng = np.random.default_rng(2)
    y, z = rng.uniform(-0.5, 0.5, (2, 12))
    a, b = rng.uniform(0.01, 0.12, (2, 12))
    ang = rng.uniform(0, np.pi, 12)
    idx, _ = gen.stamp_ellipses(n, h, y, z, a, b, ang)
    got = np.zeros(n * n, bool)
    got[idx] = True
    c = (n - 1) / 2
    py = (np.arange(n)[None, :] - c) * h
    pz = (c - np.arange(n)[:, None]) * h
    ref = np.zeros((n, n), bool)
    for k in range(12):
        dy, dz = py - y[k], pz - z[k]
        u = (dy * np.cos(ang[k]) + dz * np.sin(ang[k])) / a[k]
        v = (-dy * np.sin(ang[k]) + dz * np.cos(ang[k])) / b[k]
        ref |= u * u + v * v <= 1
    assert np.array_equal(got.reshape(n, n), ref)


@pytest.mark.parametrize("bad", [dict(a_m=14.0), dict(knots_s=(0.0, 0.6, 0.5, 0.85, 1.0)), dict(f_rc=1.5),
                                 dict(knots_p=(0.01, 0.03, 4.0, 0.06, 0.10)), dict(seed=-1)])
def test_bad_parameters(bad):
    with pytest.raises(BadInput):
        scan_preset("young", **bad)


@pytest.mark.parametrize("px", [3.0, 60.0])
def test_bad_pixel_size(px):
    with pytest.raises(BadInput, match="pixel size"):
        gen.generate("young", pixel_um=px)


def test_unknown_preset():
    with pytest.raises(BadInput, match="preset"):
        gen.generate("teenager")


# ------------------------------------------------------------------ assets (§6.2)


@pytest.mark.slow
def test_assets_regenerate_bit_for_bit(assets14):
    scans, d = assets14
    for name in scans:
        assert filecmp.cmp(d / f"{name}.png", bundled_scan_path(name), shallow=False), name
        side = bundled_sidecar(name)
        assert side["seed"] == scan_preset(name).seed and side["pixel_um"] == 14.0
        assert side["generator_version"] == GENERATOR_VERSION and side["orientation"]["rotation_deg"] == 0.0
        assert bundled_scan_path(name).stat().st_size < 150_000


@pytest.mark.slow
def test_loading_the_png_gives_the_generators_fbm(assets14):
    scans, d = assets14
    s = scans["young"]
    sec, st = prepare(d / "young.png")
    assert st.pixel_um == 14.0 and sec.meta["frame"]["source"] == "file"
    assert np.array_equal(st.bone, s.bone)
    assert np.array_equal(sec.fbm, s.section.fbm, equal_nan=True)
    assert (sec.y0_mm, sec.z0_mm) == (s.section.y0_mm, s.section.z0_mm)


@pytest.mark.slow
def test_canal_statistics_14um(assets14):
    """C1–C6 at 14 µm (docs/scans.md §8; canal statistics only at <= 14 µm)."""
    scans, _ = assets14
    y = measure.pores(scans["young"])
    assert 13.5 <= y["density_per_mm2"] <= 25
    assert 38 <= y["median_deq_um"] <= 48 and 65 <= y["p90_deq_um"] <= 95
    assert 0.35 <= y["std_ln_deq"] <= 0.60 and 1.2 <= y["median_aspect"] <= 1.6
    assert y["giant_area_share"] < 0.02
    e = measure.pores(scans["elderly"])
    assert 10 <= e["density_thirds_per_mm2"][1] <= 20
    assert 50 <= e["median_deq_um"] <= 65 and 100 <= e["p90_deq_um"] <= 150
    assert 0.35 <= e["std_ln_deq"] <= 0.60 and 1.2 <= e["median_aspect"] <= 1.6
    assert e["giant_area_share"] > 0.30 and e["giant_mean_s"] >= 0.7
    for s in scans.values():
        f = measure.fbm_stats(s)
        assert (0.92 <= f["mean"] <= 0.96) if s.params.name == "young" else (0.75 <= f["mean"] <= 0.85)


@pytest.mark.slow
@pytest.mark.parametrize("preset,seed", [("young", 3), ("young", 5), ("elderly", 4), ("elderly", 6)])
def test_more_seeds_meet_the_main_bands(preset, seed):
    s = gen.generate(preset, seed=seed, pixel_um=20.0, keep_grey=False)
    p, f = measure.porosity(s), measure.fbm_stats(s)
    lo, hi = (0.04, 0.06) if preset == "young" else (0.15, 0.25)
    assert lo <= p["whole"] <= hi
    assert p["thirds"][0] < p["thirds"][1] < p["thirds"][2]
    assert (0.92 <= f["mean"] <= 0.96) if preset == "young" else (0.75 <= f["mean"] <= 0.85)

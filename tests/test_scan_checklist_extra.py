"""docs/scans.md checks not covered by test_scan_generator.py: B1, the §7 grey round trip, C7, §5 seed stability.

* B1 (§8.2): Otsu − true cortical porosity, at native 14 µm and (slow) at 7 µm and 2×2-averaged 7 µm.
* §7: the noisy grey radiograph written as an 8-bit PNG / 16-bit TIFF with its pixel size, loaded by
  ``prepare`` (Otsu), recovers the F1 cortical mean fbm at 14 and 28 µm (slow: 7 µm too) and the
  cortical porosity at 28 µm within 0.5 points of the truth.
* C7 (§8.1 definition, §8.2 bands): FEXHIP-like 0.5 mm windows of the elderly preset at 14 µm.
* §5 / §8.3: the same seed at 14 µm and at 20 or 28 µm gives the same masks up to boundary
  pixels, the same site table, and porosity by thirds within 0.3 points.

Porosity differences are in percentage points (pts) throughout.
"""
import numpy as np
import pytest
from PIL import Image

from taichi_bone.scan import generator as gen
from taichi_bone.scan import measure
from taichi_bone.scan.pipeline import prepare

pytestmark = pytest.mark.slow   # the extra checklist: 14 um scans of both presets, seconds each

F1_BAND = {"young": (0.92, 0.96), "elderly": (0.75, 0.85)}


@pytest.fixture(scope="module")
def scans14():
    """Both presets (bundled seeds) generated natively at 14 µm, grey radiograph kept (~8 s)."""
    return {name: gen.generate(name, pixel_um=14.0, keep_grey=True) for name in ("young", "elderly")}


def write_grey(path, grey: np.ndarray, pixel_um: float, bits: int):
    """Quantise a float grey image to 8 or 16 bits and write it (PNG or TIFF by suffix) with its pixel size."""
    lo, hi = float(grey.min()), float(grey.max())
    top = 255 if bits == 8 else 65535
    q = np.rint((grey - lo) / (hi - lo) * top).astype(np.uint8 if bits == 8 else np.uint16)
    dpi = 25400.0 / pixel_um
    Image.fromarray(q).save(path, dpi=(dpi, dpi))     # PNG: pHYs (pixels per metre); TIFF: resolution tags
    return path


def load_grey(scan, path, factor: int, true_pixel_um: float):
    """``prepare`` (Otsu, pixel size from the file) a grey image of ``scan`` block-averaged by ``factor``.

    The model-frame origin is put on the generator's origin, so that nodes and pixels can be tested
    against the analytic contours. Returns (section, stages, loaded cortical porosity, analytic Cortex).
    """
    origin = measure.generator_origin_rc(scan.n, factor)
    sec, st = prepare(path, orientation=(0.0, scan.params.mirror), origin=origin)
    assert st.pixel_um == pytest.approx(true_pixel_um, rel=1e-4)      # read back from the file's metadata
    assert st.threshold is not None                                    # Otsu ran (not a binary image)
    m, med = measure.masks_on_grid(scan.anatomy, st.bone.shape, true_pixel_um * 1e-3, origin)
    cortex = m & ~med
    assert np.mean(st.mask == m) > 0.999                               # the loader's M is the analytic M
    return sec, st, measure.cortical_porosity(st.bone, cortex), cortex


# ------------------------------------------------------------------ helpers: known answers


def test_block_average_origin_matches_pixel_centres():
    """Block centres computed by block_average agree with generator_origin_rc (odd and even sizes)."""
    for n, k in ((2429, 2), (2429, 4), (1214, 2), (11, 3)):
        idx = np.arange(n, dtype=np.float64)
        centre = measure.block_average(np.broadcast_to(idx[:, None], (n, n)), k)[:, 0]   # generator row index
        c0 = measure.generator_origin_rc(n, k)[0]
        # block i sits at (i - c0) coarse pixels from the origin = (centre_i - (n-1)/2) fine pixels
        assert np.allclose((np.arange(centre.size) - c0) * k, centre - (n - 1) / 2.0)


def test_fexhip_windows_known_answer():
    """Circular pores of known size: interior ones counted, edge-touching and tiny ones dropped."""
    h, k = 0.01, 50                                     # 10 µm pixels, 0.5 mm windows of 50 px
    bone = np.ones((3 * k, 3 * k), bool)
    cortex = np.ones_like(bone)
    cortex[:k, :k] = False                              # window (0, 0) is not wholly in Cortex
    rr, cc = np.mgrid[:k, :k]
    disk = (rr - 24.5) ** 2 + (cc - 24.5) ** 2 <= 8.0 ** 2   # r = 8 px: d_eq ≈ 160 µm, ~200 px
    for i in range(3):
        for j in range(3):
            win = bone[i * k:(i + 1) * k, j * k:(j + 1) * k]
            win[disk] = False
    bone[k + 10, k + 10] = False                        # 1-px speck (d_eq 11 µm >= 10: counted) in window (1, 1)
    bone[2 * k, 2 * k + 20:2 * k + 24] = False          # a pore touching the edge of window (2, 2): not counted
    w = measure.fexhip_windows(bone, cortex, h, bvtv_min=0.5)
    area = disk.sum()
    assert w["n_windows"] == 8 and w["window_mm"] == pytest.approx(0.5)
    assert w["canals_per_mm2"] == pytest.approx(1 / 0.25)                       # median: one canal per window
    assert sorted(w["per_window"]["canals_per_mm2"])[-1] == pytest.approx(2 / 0.25)
    assert w["mean_canal_area_um2"] == pytest.approx(area * 100.0)
    assert w["area_fraction"] == pytest.approx(area / k ** 2)
    assert w["mean_major_um"] == pytest.approx(w["mean_minor_um"], rel=0.02)    # a disk: equal axes
    assert w["mean_major_um"] == pytest.approx(4 * np.sqrt(area / np.pi / 4) * 10.0, rel=0.02)   # 4√λ = 2r
    level = (k * k - area) / k ** 2                     # BV/TV of the six windows holding the disk only
    assert measure.fexhip_windows(bone, cortex, h, bvtv_min=level)["n_windows"] == 0       # BV/TV > min: strict
    assert measure.fexhip_windows(bone, cortex, h, bvtv_min=level - 1e-9)["n_windows"] == 6


# ------------------------------------------------------------------ B1 at native 14 µm


@pytest.mark.slow
@pytest.mark.parametrize("name", ["young", "elderly"])
def test_b1_otsu_minus_true_porosity_native_14um(scans14, name):
    """B1: Otsu − true cortical porosity at native 14 µm generation, band ±0.1 pts.

    Band used and why: docs/scans.md §8 gives B1 = [−0.5, 0] pts at 14 µm, but that band was
    measured on a grey image averaged 2×2 from 7 µm (§6.2): its −0.2 pts bias is partial volume of
    sub-pixel pore edges. Native generation stamps the pores at 14 µm, with a PSF (10 µm FWHM) below
    one pixel and noise far below the bone/background contrast, so there is no partial volume and
    §6.2 reports no systematic bias; the band of docs/scans.md §8 for images without it is the 7 µm one, ±0.1.
    ±0.1 is tighter than [−0.5, 0] on the negative side (a −0.3 bias would mean a broken
    binarisation) and allows a few threshold-edge pixels either way. Measured: 0.000 pts for both
    presets (the binarised and true images are identical in Cortex), so [−0.5, 0] holds too; the
    [−0.5, 0] band itself is asserted on the 2×2-averaged 7 µm image in the slow test below.
    """
    s = scans14[name]
    d = 100 * (measure.cortical_porosity(s.bone, s.cortex) - measure.cortical_porosity(s.bone_true, s.cortex))
    assert -0.1 <= d <= 0.1, d
    assert np.mean(s.bone[s.cortex] == s.bone_true[s.cortex]) >= 0.999


# ------------------------------------------------------------------ §7 loader round trip on the grey radiograph


@pytest.mark.parametrize("name", ["young", "elderly"])
def test_grey_png_round_trip_14um(scans14, name, tmp_path):
    """§7: 8-bit PNG (pHYs) of the 14 µm grey → prepare (Otsu) → F1 cortical mean fbm; B1-sized porosity error.

    Measured: fbm 0.9410 young, 0.7972 elderly (generator 0.9410 / 0.7972); porosity +0.001/+0.002 pts.
    """
    s = scans14[name]
    path = write_grey(tmp_path / f"{name}14.png", s.grey, 14.0, bits=8)
    sec, st, por, cortex = load_grey(s, path, 1, 14.0)
    f = measure.section_fbm_stats(sec, s.anatomy)
    lo, hi = F1_BAND[name]
    assert lo <= f["mean"] <= hi, f["mean"]
    assert abs(f["mean"] - measure.fbm_stats(s)["mean"]) <= 0.002
    assert abs(100 * (por - measure.cortical_porosity(s.bone_true, s.cortex))) <= 0.1


@pytest.mark.parametrize("name", ["young", "elderly"])
def test_grey_tiff_round_trip_28um(scans14, name, tmp_path):
    """§7: 16-bit TIFF of the 14 µm grey averaged 2×2 (28 µm) → F1 band; porosity within 0.5 pts of the truth.

    The truth is the 14 µm true image (identical to the generator's target realisation at that pixel size).
    Measured: fbm 0.942 young, 0.800 elderly; porosity −0.12 pts young, −0.23 pts elderly.
    """
    s = scans14[name]
    path = write_grey(tmp_path / f"{name}28.tif", measure.block_average(s.grey, 2), 28.0, bits=16)
    sec, st, por, _ = load_grey(s, path, 2, 28.0)
    f = measure.section_fbm_stats(sec, s.anatomy)
    lo, hi = F1_BAND[name]
    assert lo <= f["mean"] <= hi, f["mean"]
    d = 100 * (por - measure.cortical_porosity(s.bone_true, s.cortex))
    assert abs(d) <= 0.5, d


@pytest.mark.slow
def test_grey_round_trip_7um_and_b1_young(tmp_path):
    """§7 at 7, 14 and 28 µm from one 7 µm radiograph (young), and B1 at 7 µm and 2×2-averaged 14 µm (~25 s).

    * B1 native 7 µm: within ±0.1 pts (measured −0.001).
    * B1 14 µm, grey averaged 2×2 from 7 µm then Otsu (the 14 µm setting of docs/scans.md §8): in [−0.5, 0]
      (measured −0.16; docs/scans.md: −0.19 to −0.20).
    * F1 at 7 / 14 / 28 µm (measured 0.941 / 0.943 / 0.945).
    * Porosity at 28 µm (4×4-averaged grey) within 0.5 pts of the 7 µm truth (measured −0.41; docs/scans.md:
      4.14 % against 4.53 %).
    """
    s = gen.generate("young", pixel_um=7.0, keep_grey=True)
    truth = measure.cortical_porosity(s.bone_true, s.cortex)
    assert abs(100 * (measure.cortical_porosity(s.bone, s.cortex) - truth)) <= 0.1
    lo, hi = F1_BAND["young"]
    diffs = {}
    for factor, bits, suffix in ((1, 16, "tif"), (2, 8, "png"), (4, 16, "tif")):
        g = s.grey if factor == 1 else measure.block_average(s.grey, factor)
        path = write_grey(tmp_path / f"young{7 * factor}.{suffix}", g, 7.0 * factor, bits)
        sec, _, por, _ = load_grey(s, path, factor, 7.0 * factor)
        f = measure.section_fbm_stats(sec, s.anatomy)
        assert lo <= f["mean"] <= hi, (factor, f["mean"])
        diffs[7 * factor] = 100 * (por - truth)
    assert abs(diffs[7]) <= 0.1, diffs
    assert -0.5 <= diffs[14] <= 0.0, diffs
    assert abs(diffs[28]) <= 0.5, diffs


# ------------------------------------------------------------------ C7 FEXHIP-like windows


@pytest.mark.slow
def test_c7_fexhip_windows_elderly_14um(scans14):
    """C7 (elderly, 14 µm): medians over 0.5 mm windows wholly in Cortex with BV/TV > 0.88.

    Slow tier because docs/scans.md §8 puts canal statistics at 14 µm there (the test itself takes
    < 1 s once the shared 14 µm scans exist). Windows are 36 px = 0.504 mm. Measured (bundled seed 2):
    area fraction 5.4 %, 7.9 canals/mm², mean canal area 2,450 µm², axes 63.6 / 47.3 µm over 486
    windows (docs/scans.md at 7 µm: 5.4 %, 8.1 /mm², 2,575 µm², 64 / 47 µm).
    """
    s = scans14["elderly"]
    w = measure.fexhip_windows(s.bone, s.cortex, s.pixel_mm)
    assert w["n_windows"] >= 100 and w["n_windows_with_canals"] >= 0.5 * w["n_windows"]
    assert 0.04 <= w["area_fraction"] <= 0.12, w["area_fraction"]
    assert 6 <= w["canals_per_mm2"] <= 20, w["canals_per_mm2"]
    assert 1800 <= w["mean_canal_area_um2"] <= 3800, w["mean_canal_area_um2"]
    assert 55 <= w["mean_major_um"] <= 85, w["mean_major_um"]
    assert 38 <= w["mean_minor_um"] <= 58, w["mean_minor_um"]
    assert np.all(w["per_window"]["area_fraction"] < 0.12)          # BV/TV > 0.88 in every kept window


# ------------------------------------------------------------------ §5 seed stability across resolutions


@pytest.mark.parametrize("pixel_um", [20.0, 28.0])
@pytest.mark.parametrize("name", ["young", "elderly"])
def test_seed_stable_across_resolutions(scans14, name, pixel_um):
    """Same seed at 14 µm and at 20 / 28 µm (docs/scans.md §5 suggested acceptance).

    * Masks M, Med, Cortex: the 14 µm mask read at the coarse pixel centres differs from the coarse
      mask only on the coarse mask's boundary pixels (3×3 neighbourhood not uniform), and there on at
      most 10 % of them. Measured at 20 µm: 6.3–6.7 % of boundary pixels, none off the boundary;
      at 28 µm the pixel centres coincide and the masks are identical.
    * True bone: measured 7.1 % of boundary pixels differ at 20 µm (< 0.01 % at 28 µm); off the
      boundary only pores narrower than a coarse pixel differ: 104–127 px at 20 µm, 4–68 px at 28 µm
      (≤ 0.01 % of M), bounded here by 0.05 % of M.
    * Sites: 100 % identical (≥ 99 % required); the site table does not depend on the pixel size.
    * Porosity by thirds: measured max difference 0.03 pts (≤ 0.3 required).
    """
    s = scans14[name]
    c = gen.generate(name, pixel_um=pixel_um, keep_grey=False)
    for attr in ("M", "Med", "cortex"):
        a = measure.mask_agreement(getattr(s, attr), s.pixel_mm, getattr(c, attr), c.pixel_mm)
        assert a["n_off_boundary"] == 0, (attr, a)
        assert a["mismatch_fraction_of_boundary"] <= 0.10, (attr, a)
    a = measure.mask_agreement(s.bone_true, s.pixel_mm, c.bone_true, c.pixel_mm)
    assert a["mismatch_fraction_of_boundary"] <= 0.10, a
    assert a["n_off_boundary"] <= 5e-4 * c.M.sum(), a
    assert measure.site_agreement(s.sites, c.sites) >= 0.99
    d = np.abs(np.subtract(measure.porosity(s)["thirds"], measure.porosity(c)["thirds"])) * 100
    assert d.max() <= 0.3, d

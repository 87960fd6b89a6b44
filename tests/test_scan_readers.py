"""Scan readers (pydicom, tifffile, imageio) and the bad inputs of the scan routes (docs/scans.md §7)."""
import numpy as np
import pytest

from taichi_bone import cli
from taichi_bone.errors import BadInput
from taichi_bone.scan import readers
from taichi_bone.scan.density import References
from taichi_bone.scan.pipeline import prepare

H_UM = 40.0


def disk_grey(h_um=H_UM, radius_mm=10.0, inner_mm=5.0, size_mm=26.0):
    n = int(round(size_mm / (h_um * 1e-3)))
    c = (n - 1) / 2
    yy, xx = np.mgrid[:n, :n]
    r = np.hypot(yy - c, xx - c) * h_um * 1e-3
    return np.where((r <= radius_mm) & (r >= inner_mm), 50000, 3000).astype(np.uint16)


def ct_phantom(pixel_mm=0.5, n=240, centres=((120, 70), (120, 170)), scales=(1.0, 0.85)):
    """A CT slice in HU: soft tissue with annular 'femora' (cortex 1400 HU, marrow -50 HU)."""
    yy, xx = np.mgrid[:n, :n]
    img = np.full((n, n), 40.0)
    for (r0, c0), s in zip(centres, scales):
        r = np.hypot(yy - r0, xx - c0) * pixel_mm
        img[r <= 13.0 * s] = 1400.0
        img[r <= 7.0 * s] = -50.0
    return img


def write_ct(path, hu, pixel_mm=0.5, slope=1.0, intercept=-1024.0, pixels=True, rgb=False, frames=None):
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID, ds.Modality = CTImageStorage, meta.MediaStorageSOPInstanceUID, "CT"
    stack = np.asarray(hu if frames is None else frames)
    ds.Rows, ds.Columns = stack.shape[-2:]
    ds.PixelSpacing = [pixel_mm, pixel_mm]
    ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    stored = np.rint((stack - intercept) / slope).astype(np.uint16)
    if rgb:
        ds.SamplesPerPixel, ds.PhotometricInterpretation, ds.PlanarConfiguration = 3, "RGB", 0
        ds.BitsAllocated = ds.BitsStored = 8
        ds.HighBit = 7
        stored = np.repeat((stored >> 8).astype(np.uint8)[..., None], 3, axis=-1)
    else:
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    if frames is not None:
        ds.NumberOfFrames = stack.shape[0]
    if pixels:
        ds.PixelData = stored.tobytes()
    ds.save_as(path, enforce_file_format=True)
    return path


# ------------------------------------------------------------------ DICOM


def test_dicom_rescale_spacing_and_frames(tmp_path):
    hu = ct_phantom()
    a = readers.read_scan(write_ct(tmp_path / "a.dcm", hu))
    b = readers.read_scan(write_ct(tmp_path / "b.dcm", hu, slope=0.5, intercept=-2000.0))
    assert a.units == "HU" and a.pixel_um == pytest.approx(500.0) and "PixelSpacing" in a.pixel_source
    np.testing.assert_allclose(a.image, hu, atol=0.5)
    np.testing.assert_allclose(b.image, hu, atol=0.25)          # other stored values, the same HU
    assert a.patient["anterior_uv"] == pytest.approx((0.0, 1.0)) and a.patient["left_uv"] == pytest.approx((1.0, 0))
    frames = np.stack([hu, hu + 100.0, hu + 200.0])
    mf = write_ct(tmp_path / "mf.dcm", None, frames=frames)
    s = readers.read_scan(mf, slice_index=2)
    assert s.n_slices == 3 and s.slice_index == 2
    np.testing.assert_allclose(s.image, hu + 200.0, atol=0.5)
    with pytest.raises(BadInput, match="holds 3 slices; choose one with `taichi-bone prepare --slice`"):
        readers.read_scan(mf)
    with pytest.raises(BadInput, match="out of range"):
        readers.read_scan(mf, slice_index=3)


def test_dicom_series_folder_is_sorted_and_sliced(tmp_path):
    from pydicom import dcmread
    folder = tmp_path / "series"
    folder.mkdir()
    hu = ct_phantom()
    for k, z in enumerate((3.0, 1.0, 2.0)):                       # written out of order
        p = write_ct(folder / f"im{k}.dcm", hu + 10.0 * z)
        ds = dcmread(p)
        ds.ImagePositionPatient = [0.0, 0.0, z]
        ds.SeriesInstanceUID = "1.2.3"
        ds.save_as(p)
    (folder / "notes.txt").write_text("not DICOM")
    s = readers.read_scan(folder, slice_index=0)
    assert s.n_slices == 3 and s.series["positions_mm"] == [1.0, 2.0, 3.0]
    np.testing.assert_allclose(s.image, hu + 10.0, atol=0.5)
    with pytest.raises(BadInput, match="out of range for the 3 slice"):
        readers.read_scan(folder, slice_index=5)


# ------------------------------------------------------------------ TIFF


def test_tiff_stack_pixel_size_from_imagej_ome_and_tags(tmp_path):
    import tifffile
    g = disk_grey()
    stack = np.stack([g, g // 2, g // 3])
    ij = tmp_path / "ij.tif"
    tifffile.imwrite(ij, stack, imagej=True, resolution=(1 / 40.0, 1 / 40.0), metadata={"unit": "um", "axes": "ZYX"})
    s = readers.read_scan(ij, slice_index=1)
    assert s.pixel_um == pytest.approx(40.0) and "ImageJ" in s.pixel_source and s.n_slices == 3
    assert np.array_equal(s.image, (g // 2).astype(float))
    with pytest.raises(BadInput, match="choose one with `taichi-bone prepare --slice`"):
        readers.read_scan(ij)
    ome = tmp_path / "o.ome.tif"
    tifffile.imwrite(ome, stack, ome=True, metadata={"axes": "ZYX", "PhysicalSizeX": 0.04, "PhysicalSizeXUnit": "mm",
                                                     "PhysicalSizeY": 0.04, "PhysicalSizeYUnit": "mm"})
    s = readers.read_scan(ome, slice_index=0)
    assert s.pixel_um == pytest.approx(40.0) and "OME" in s.pixel_source
    tags = tmp_path / "t.tif"
    tifffile.imwrite(tags, g, resolution=(250.0, 250.0), resolutionunit="CENTIMETER")
    s = readers.read_scan(tags)
    assert s.pixel_um == pytest.approx(40.0) and "TIFF resolution" in s.pixel_source
    sec, st = prepare(ij, slice_index=0, section_width_mm=None)
    assert st.pixel_um == pytest.approx(40.0) and sec.meta["fbm_method"] == "field"
    none = tmp_path / "none.tif"
    tifffile.imwrite(none, g)
    with pytest.raises(BadInput, match="pixel size of 'none.tif' is missing"):
        prepare(none)
    sec2, _ = prepare(none, pixel_um=40.0, section_width_mm=None)            # --pixel-um supplies it
    np.testing.assert_array_equal(sec2.fbm, sec.fbm)


# ------------------------------------------------------------------ bad input, exit code 2


def _cli_error(argv, capsys) -> str:
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("taichi-bone: error:") and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    return err


def test_bad_scans_exit_2_with_one_sentence(tmp_path, capsys):
    out = str(tmp_path / "out")
    hu = ct_phantom()
    nopix = write_ct(tmp_path / "nopix.dcm", hu, pixels=False)
    assert "no pixel data" in _cli_error(["prepare", str(nopix), "--out", out], capsys)
    rgb = write_ct(tmp_path / "rgb.dcm", hu, rgb=True)
    assert "colour" in _cli_error(["prepare", str(rgb), "--out", out], capsys)
    mf = write_ct(tmp_path / "mf.dcm", None, frames=np.stack([hu, hu]))
    assert "out of range" in _cli_error(["prepare", str(mf), "--slice", "7", "--out", out], capsys)
    ok = write_ct(tmp_path / "ok.dcm", hu)
    err = _cli_error(["prepare", str(ok), "--hu-marrow", "1500", "--hu-bone", "-50", "--out", out], capsys)
    assert "wrong order" in err
    soft = write_ct(tmp_path / "soft.dcm", np.full((200, 200), 40.0) + np.linspace(0, 30, 200))
    assert "no bone" in _cli_error(["prepare", str(soft), "--out", out], capsys)
    equal = write_ct(tmp_path / "equal.dcm", ct_phantom(scales=(1.0, 1.0)))
    err = _cli_error(["prepare", str(equal), "--out", out], capsys)
    assert "nearly equal size" in err and "--side" in err
    with pytest.raises(BadInput, match="stack"):                                # a 3-D array where a slice is expected
        prepare(np.zeros((4, 200, 200)), pixel_um=500.0)
    with pytest.raises(BadInput, match="wrong order"):
        References(marrow=1500.0, bone=-50.0)
    with pytest.raises(BadInput, match="wrong order"):
        References(calibration=(0.8, 0.0), bone_mgha=100.0, marrow_mgha=200.0)


def test_side_and_point_choose_the_femur(tmp_path):
    hu = ct_phantom(scales=(1.0, 1.0))                 # equal bones: image left is the patient's right
    path = write_ct(tmp_path / "two.dcm", hu)
    right, _ = prepare(path, side="right", save_stages=False)
    left, _ = prepare(path, side="left", save_stages=False)
    by_point, _ = prepare(path, point=(120, 170), save_stages=False)
    assert right.meta["frame"]["origin_px"][1] == pytest.approx(70, abs=1)
    assert left.meta["frame"]["origin_px"][1] == pytest.approx(170, abs=1)
    assert by_point.meta["frame"]["origin_px"] == pytest.approx(left.meta["frame"]["origin_px"])
    # each femur's medial side faces the other one: the two frames are mirror images
    assert right.meta["frame"]["mirror"] != left.meta["frame"]["mirror"]
    with pytest.raises(BadInput, match="not inside any bone"):
        prepare(path, point=(5, 5))
    default, _ = prepare(write_ct(tmp_path / "unequal.dcm", ct_phantom()), save_stages=False)
    assert "largest of 2 bones" in default.meta["selection"]["how"]

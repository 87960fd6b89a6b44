"""Result files: schema, interruption safety and resume (taichi_bone.results)."""
import csv
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from taichi_bone import results
from taichi_bone.errors import BadInput
from taichi_bone.section import Section
from taichi_bone.section import disk_section as _disk
from taichi_bone.units import udunits

xr = pytest.importorskip("xarray")


def disk_section(radius=5, spacing=0.8) -> Section:
    return _disk(radius, spacing, meta={"kind": "test disk"})


def snapshot(sec, k, t):
    fbm, y, _ = sec.nodes()
    n = fbm.size
    base = np.tile(fbm, (k, 1)) * (1 - 1e-4 * t) - 1e-3 * np.arange(k)[:, None]
    fields = {"fbm": base, "OCa_pM": np.full((k, n), 1e-4 + t * 1e-7), "mu": -0.5 * np.ones((k, n)),
              "eps_xx": np.tile(1e-4 * (y - 0.3), (k, 1)), "chi_per_day": np.full((k, n), 1.4e-4)}
    series = {"bone_area_mm2": base.sum(axis=1) * sec.area_element_mm2, "load_factor": 1.0,
              "PTH_pM": np.array([2.907, 2.954][:k]), "y_nc_mm": 0.1 * np.ones(k)}
    return fields, series


def read_csv(path):
    with open(results.csv_path_for(path), encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


ATTRS = {"preset": "paper", "preset_note": "s_f = 100", "config_toml": "[run]\npreset = \"paper\"\n",
         "scenario_json": {"name": "osteoporosis"}, "provenance": {"version": "0.1.0"}, "arch": "cpu",
         "precision": "f64"}


def write_run(path, sec, times, k=2, close=True):
    w = results.ResultWriter(path, sec, members={"PTH_pM": np.array([2.907, 2.954][:k]),
                                                 "dt_mech_day": np.full(k, 730.0)}, attrs=ATTRS)
    for t in times:
        w.append(t, *snapshot(sec, k, t))
    if close:
        w.close()
    return w


def test_three_intervals_open_with_xarray(tmp_path):
    sec = disk_section()
    path = tmp_path / "results.nc"
    write_run(path, sec, [0.0, 730.0, 1460.0])
    expected_centre = sec.scatter(snapshot(sec, 2, 730.0)[0]["fbm"][1])[sec.shape[0] // 2, sec.shape[1] // 2]
    with xr.open_dataset(path) as ds:
        assert dict(ds.sizes) == {"member": 2, "time": 3, "y": sec.shape[0], "z": sec.shape[1]}  # labels decoded
        for name in results.FIELDS:
            assert ds[name].dims == ("time", "member", "y", "z")
            assert ds[name].dtype == np.float64
            assert ds[name].attrs["units"] == udunits(results.FIELDS[name][0]) and ds[name].attrs["long_name"]
        for name in results.SERIES:
            assert ds[name].dims == ("time", "member")
            assert ds[name].attrs["units"] == udunits(results.SERIES[name][0])
        assert ds["fbm"].attrs["units"] == "1" and ds["OCa_pM"].attrs["units"] == "pmol/L"
        assert ds["chi_per_day"].attrs["units"] == "1/day" and ds["bone_area_mm2"].attrs["units"] == "mm2"
        # every dimension has its coordinate: dates whose year is the simulated year, mm, member labels
        assert set(ds.indexes) == {"time", "member", "y", "z"}
        np.testing.assert_array_equal(results.time_days(ds), [0.0, 730.0, 1460.0])
        assert [t.year for t in ds.indexes["time"]] == [1, 3, 5]        # the 1st, 3rd and 5th simulated years
        assert ds["time"].encoding["units"] == results.TIME_UNITS
        assert ds["time"].encoding["calendar"] == results.CALENDAR
        assert ds["member_label"].values.tolist() == ["member0", "member1"]
        assert ds["y"].attrs["units"] == "mm" and "axis" not in ds["z"].attrs
        at = ds["fbm"].sel(time="0003").sel(y=0.0, z=0.0, method="nearest").sel(member=1)
        assert at.shape == (1,) and float(at[0]) == expected_centre
        assert ds["mask"].dtype == np.int8 and ds["mask"].dims == ("y", "z")
        assert int(ds["mask"].sum()) == int(sec.mask.sum())
        np.testing.assert_allclose(ds["y"].values, sec.coordinates_mm()[0][:, 0])
        np.testing.assert_array_equal(ds["param_PTH_pM"].values, [2.907, 2.954])
        assert ds["param_PTH_pM"].attrs["units"] == "pmol/L"
        assert ds.attrs["Conventions"] == "CF-1.8" and ds.attrs["preset"] == "paper"
        assert ds.attrs["taichi_bone_layout"] == results.LAYOUT
        assert "osteoporosis" in ds.attrs["scenario_json"]
        fbm = ds["fbm"].values
        assert np.isnan(fbm[:, :, ~sec.mask]).all() and np.isfinite(fbm[:, :, sec.mask]).all()
        expected = sec.scatter(snapshot(sec, 2, 730.0)[0]["fbm"][1])
        np.testing.assert_array_equal(fbm[1, 1], expected)
        assert np.isnan(ds["psi_tissue_GPa"].values).all()  # never written: NaN fill
    with results.open_result(path) as r:
        np.testing.assert_array_equal(r.times, [0.0, 730.0, 1460.0])
        assert r.field("fbm").shape == (2, 3) + sec.shape
        assert r.field("fbm", -1, member=0).shape == sec.shape
        assert r.series("bone_area_mm2").shape == (2, 3)
        assert r.attrs["provenance"] == {"version": "0.1.0"}
        assert r.members["PTH_pM"].tolist() == [2.907, 2.954]
        assert r.has_data("fbm") and not r.has_data("psi_micro_GPa")
        s = r.section()
        np.testing.assert_array_equal(s.fbm, sec.fbm)
        assert s.spacing_mm == sec.spacing_mm and s.meta == sec.meta
    rows = read_csv(path)
    assert len(rows) == 6 and rows[0]["time_day"] == "0.0" and rows[1]["member"] == "1"
    assert float(rows[5]["PTH_pM"]) == 2.954 and rows[0]["eps1"] == ""


def test_interrupted_run_is_readable_from_another_handle(tmp_path):
    sec = disk_section()
    path = tmp_path / "run.nc"
    w = write_run(path, sec, [0.0, 730.0], close=False)
    try:
        with xr.open_dataset(path) as ds:  # the writer still holds the file open
            assert ds.sizes["time"] == 2
            np.testing.assert_array_equal(results.time_days(ds), [0.0, 730.0])
        r = results.open_result(path)
        assert r.n_times == 2 and np.isfinite(r.field("fbm", 1)[:, sec.mask]).all()
        w.append(1460.0, *snapshot(sec, 2, 1460.0))  # a reader never blocks the writer
        assert r.refresh() == 3 and r.times[-1] == 1460.0
    finally:
        w.close()


def test_killed_process_leaves_a_readable_file(tmp_path):
    """A process that dies without closing (os._exit) keeps the synced intervals."""
    path = tmp_path / "killed.nc"
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(tmp_path)!r})
        import numpy as np
        from taichi_bone import results
        from test_results_helper import disk_section, snapshot
        sec = disk_section()
        w = results.ResultWriter({str(path)!r}, sec, n_members=1)
        for t in (0.0, 730.0):
            w.append(t, *snapshot(sec, 1, t))
        os._exit(0)
    """)
    helper = tmp_path / "test_results_helper.py"
    with open(__file__, encoding="utf-8") as f:
        src = f.read()
    helper.write_text(src[: src.index("ATTRS =")], encoding="utf-8")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120, cwd=tmp_path)
    with xr.open_dataset(path) as ds:
        np.testing.assert_array_equal(results.time_days(ds), [0.0, 730.0])
        assert np.isfinite(ds["fbm"].values[1, 0][disk_section().mask]).all()
    rows = read_csv(path)
    assert [r["time_day"] for r in rows] == ["0.0", "730.0"]


def test_resume_continues_after_the_last_interval(tmp_path):
    sec = disk_section()
    path = tmp_path / "results.nc"
    write_run(path, sec, [0.0, 730.0])
    with results.open_result(path) as r:
        t_last, fields = r.last_state(as_nodes=True)
        grids = r.last_state().fields
        last_pth = r.series("PTH_pM")[:, -1]
    assert t_last == 730.0
    np.testing.assert_array_equal(fields["fbm"], snapshot(sec, 2, 730.0)[0]["fbm"])
    assert grids["fbm"].shape == (2,) + sec.shape
    assert "psi_micro_GPa" not in fields
    np.testing.assert_array_equal(last_pth, [2.907, 2.954])
    reader = results.open_result(path)  # still referenced while the same process resumes the file
    with results.ResultWriter.resume(path) as w:
        assert w.n_written == 2 and w.last_time_day == 730.0 and w.n_members == 2
        with pytest.raises(BadInput, match="after the last"):
            w.append(730.0, *snapshot(sec, 2, 730.0))
        w.append(1460.0, *snapshot(sec, 2, 1460.0))
    with results.open_result(path) as r:
        np.testing.assert_array_equal(r.times, [0.0, 730.0, 1460.0])
        np.testing.assert_array_equal(r.field("fbm", 2, member=1)[sec.mask], snapshot(sec, 2, 1460.0)[0]["fbm"][1])
        assert r.attrs["preset"] == "paper"
    assert reader.refresh() == 3
    rows = read_csv(path)
    assert [r["time_day"] for r in rows] == ["0.0", "0.0", "730.0", "730.0", "1460.0", "1460.0"]


def test_incomplete_trailing_record_is_ignored_and_overwritten(tmp_path):
    import netCDF4
    sec = disk_section()
    path = tmp_path / "results.nc"
    write_run(path, sec, [0.0, 730.0])
    with netCDF4.Dataset(path, "a") as ds:  # simulate a crash after the fields, before their time
        ds["fbm"][2, :, :, :] = 0.5
        ds["psi_micro_GPa"][2, :, :, :] = 7.0
    with results.open_result(path) as r:
        assert r.n_times == 2 and r.last_state().time_day == 730.0
    with results.ResultWriter.resume(path) as w:
        assert w.n_written == 2
        w.append(1000.0, *snapshot(sec, 2, 1000.0))
    with results.open_result(path) as r:
        assert r.times.tolist() == [0.0, 730.0, 1000.0]
        np.testing.assert_array_equal(r.field("fbm", 2)[:, sec.mask], snapshot(sec, 2, 1000.0)[0]["fbm"])
        assert np.isnan(r.field("psi_micro_GPa", 2)).all()  # the stale partial record is cleared


def test_static_fields(tmp_path):
    sec = disk_section()
    with results.ResultWriter(tmp_path / "r.nc", sec, n_members=2) as w:
        fbm0 = sec.nodes()[0]
        w.set_static({"fbm0": sec.scatter(fbm0), "psi0_micro_GPa": np.tile(fbm0 * 1e-6, (2, 1))})
        w.append(0.0, {"fbm": np.tile(fbm0, (2, 1))})
    with xr.open_dataset(tmp_path / "r.nc") as ds:
        assert ds["static_psi0_micro_GPa"].dims == ("member", "y", "z")
        assert ds["static_psi0_micro_GPa"].attrs["units"] == "GPa"
    with results.open_result(tmp_path / "r.nc") as r:
        with r.dataset() as ds:
            assert {v for v in ds.data_vars if v.startswith("static_")} == {"static_fbm0", "static_psi0_micro_GPa"}
            np.testing.assert_array_equal(ds["static_fbm0"].values, sec.fbm)
            np.testing.assert_array_equal(ds["static_psi0_micro_GPa"].values[1][sec.mask], fbm0 * 1e-6)


def test_bad_input(tmp_path):
    sec = disk_section()
    with results.ResultWriter(tmp_path / "r.nc", sec, n_members=2) as w:
        with pytest.raises(BadInput, match="unknown field 'fbn'"):
            w.append(0.0, {"fbn": np.zeros((2, 3))})
        with pytest.raises(BadInput, match="shape"):
            w.append(0.0, {"fbm": np.zeros((2, 3))})
    with pytest.raises(BadInput, match="does not exist"):
        results.open_result(tmp_path / "missing.nc")
    with pytest.raises(BadInput, match="different lengths"):
        results.ResultWriter(tmp_path / "q.nc", sec, members={"a": [1, 2], "b": [1, 2, 3]})


def test_each_interval_goes_to_the_disk_in_the_background_and_its_failure_is_reported(tmp_path, monkeypatch):
    """An appended interval is fsynced by the writer's thread; an interval appended while that fsync is still
    running asks for none of its own (the next one, or close, covers it); close waits for the thread and fsyncs
    once more; a failed fsync stops the writer at its next append with the one sentence."""
    import concurrent.futures
    import errno
    import os
    import threading
    synced, release = [], threading.Event()

    def fsync(path):
        synced.append((threading.current_thread().name, path.name))
        if path.name == "r.nc" and not release.is_set():
            release.wait(timeout=60)                  # the disk is slow: the first interval's fsync is in flight

    monkeypatch.setattr(results.writer, "_fsync", fsync)
    sec = disk_section()
    w = results.ResultWriter(tmp_path / "r.nc", sec, n_members=2)
    w.append(0.0, *snapshot(sec, 2, 0.0))
    w.append(365.0, *snapshot(sec, 2, 365.0))         # while the fsync of the first is in flight: coalesced
    release.set()
    concurrent.futures.wait([w._on_disk])
    w.append(730.0, *snapshot(sec, 2, 730.0))
    concurrent.futures.wait([w._on_disk])
    w.close()
    main = threading.current_thread().name
    background = [p for name, p in synced if name != main]
    assert background == ["r.nc", "series.csv"] * 2 and all(n.startswith("taichi-bone-fsync") for n, _ in synced[:-2])
    assert synced[-2:] == [(main, "r.nc"), (main, "series.csv")]
    assert not any(t.name.startswith("taichi-bone-fsync") for t in threading.enumerate())   # ended at close

    def failing(path):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(results.writer, "_fsync", failing)
    w = results.ResultWriter(tmp_path / "q.nc", sec, n_members=2)
    w.append(0.0, *snapshot(sec, 2, 0.0))
    concurrent.futures.wait([w._on_disk])
    with pytest.raises(BadInput, match=r"Input/output error.*the 2 intervals up to day 365 are kept"):
        w.append(365.0, *snapshot(sec, 2, 365.0))
    with results.open_result(tmp_path / "q.nc") as r:
        assert r.times.tolist() == [0.0, 365.0]


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/statm"), reason="reads /proc/self/statm")
def test_the_writer_keeps_no_written_chunks_in_memory(tmp_path):
    """HDF5's default chunk cache kept every written chunk (the whole file) in memory; the writer's stays flat."""
    def resident_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * __import__("os").sysconf("SC_PAGE_SIZE") / 1e6

    sec = disk_section(radius=110)
    fbm = sec.nodes()[0]
    fields = {name: np.tile(fbm, (1, 1)) for name in results.FIELDS}          # 13 fields of 380 kB each
    w = results.ResultWriter(tmp_path / "big.nc", sec, n_members=1)
    w.append(0.0, fields)
    before = resident_mb()
    for t in range(1, 25):                                                     # 120 MB of chunks
        w.append(float(t), fields)
    grown = resident_mb() - before
    w.close()
    assert grown < 30, f"the writer's memory grew by {grown:.0f} MB over 24 intervals"
    w = results.ResultWriter.resume(tmp_path / "big.nc")                      # and when it continues a file
    before = resident_mb()
    for t in range(25, 49):
        w.append(float(t), fields)
    grown = resident_mb() - before
    w.close()
    assert grown < 30, f"the resumed writer's memory grew by {grown:.0f} MB over 24 intervals"
    with results.open_result(tmp_path / "big.nc") as r:
        np.testing.assert_array_equal(r.field("h_day", 48)[0][sec.mask], fbm)


def test_export_writes_one_member_as_a_result_file(tmp_path):
    sec = disk_section()
    path = tmp_path / "ens.nc"
    write_run(path, sec, [0.0, 730.0])
    one = results.export_member(path, "1", tmp_path / "one.nc")
    a, b = results.open_result(path), results.open_result(one)
    assert b.n_members == 1 and b.layout == results.LAYOUT
    np.testing.assert_array_equal(b.field("fbm", member=0), a.field("fbm", member=1))
    np.testing.assert_array_equal(b.series("PTH_pM", member=0), a.series("PTH_pM", member=1))
    with pytest.raises(BadInput, match="exists"):
        results.export_member(path, "1", one)
    with pytest.raises(BadInput, match="no member 'seven'"):
        results.export_member(path, "seven", tmp_path / "x.nc")


def test_units_are_written_as_udunits_spells_them():
    assert udunits("pM") == "pmol/L" and udunits("pM/day") == "pmol/L/day" and udunits("1/pM") == "L/pmol"
    assert udunits("GPa") == "GPa" and udunits("mm2") == "mm2"


def test_text_attributes_are_ascii(tmp_path):
    """Octave and MATLAB cannot read netCDF string attributes, which non-ASCII text becomes."""
    import netCDF4
    sec = disk_section()
    path = tmp_path / "r.nc"
    w = results.ResultWriter(path, sec, attrs={"preset_note": "s_f = 100 (docs/model.md §10.3), κ in pM/day"},
                             labels=["µCT"])
    w.close()
    with netCDF4.Dataset(path) as ds:
        assert ds.preset_note == "s_f = 100 (docs/model.md Sec. 10.3), kappa in pM/day"
        assert all(isinstance(ds.getncattr(a), str) and ds.getncattr(a).isascii()
                   for a in ds.ncattrs() if isinstance(ds.getncattr(a), str))
    assert results.ascii_text("é") == "\\xe9"


def test_the_reader_gives_the_stored_times_exactly(tmp_path):
    # xarray's dates resolve to 1 µs only: read back through them, 243.333333333 days came back 2.3e-12 off
    times = [0.0, 243.333333333, 486.666666666, 1.000000001e3]
    write_run(tmp_path / "r.nc", disk_section(), times)
    r = results.open_result(tmp_path / "r.nc")
    assert r.times.tolist() == times and r.last_state().time_day == times[-1]

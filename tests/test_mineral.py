"""Mineralisation (taichi_bone.mineral): the mean-field content against the age queue, closed forms, densities."""
import numpy as np
import pytest

from taichi_bone import mineral as M
from taichi_bone.case import Case
from taichi_bone.section import Section

LAW = M.LAW


def _drive(nu_before, nu_after, days, bin_day=1.0):
    """RVEs at fbm 1 under steady turnover nu_before (n,), stepped to nu_after (formation = resorption) at t = 0:
    the mean-field content and the queue's, (steps, 2, n)."""
    q = M.AgeQueue(np.ones(len(nu_before)), bin_day)
    q.fill_steady(nu_before)
    m = M.steady_content(*M.rates(q.fbm, nu_before * q.fbm, nu_before * q.fbm))
    out = [(m, q.mean_content)]
    for _ in range(int(days / bin_day)):
        nu, rho = M.rates(q.fbm, nu_after, nu_after)
        m = M.advance_content(m, nu, rho, bin_day)
        q.step(nu_after, nu_after)
        out.append((m, q.mean_content))
    return np.array(out)


def test_steady_content_matches_the_age_queue():
    # exact up to the queue's bins: the error falls about linearly with the bin width
    nu = np.array([1e-4, 1e-3, 1e-2])                    # consistent-preset to paper-preset turnover per bone volume
    m = M.steady_content(*M.rates(1.0, nu, nu))
    errs = []
    for bin_day in (1.0, 0.25):
        q = M.AgeQueue(np.ones(3), bin_day)
        q.fill_steady(nu)
        errs.append(np.abs(m - q.mean_content) / q.mean_content)
    assert np.all(errs[0] < [1e-4, 5e-4, 3e-3])
    # at high turnover the bins dominate and shrink with them; at low turnover what is left (1e-5) is the queue's
    # 1000-day length, its last bin taken at v_max
    assert errs[1][2] < errs[0][2] / 3 and np.all(errs[1] < [3e-5, 1e-4, 1e-3])


def test_mean_field_follows_the_queue_through_a_turnover_step():
    # the young bone (< 22 days) is taken in quasi-steady state with the current rates: after a step the error
    # peaks about when the queue's young bone has caught up, then decays back to the steady one
    nu0, nu1 = np.array([1e-4, 1e-3, 1e-2]), np.array([3e-4, 3e-3, 5e-3])
    tol = np.array([1e-3, 8e-3, 3e-2])
    run = _drive(nu0, nu1, 1500)
    rel = np.abs(run[:, 0] - run[:, 1]) / run[:, 1]
    assert np.all(rel.max(axis=0) < tol)
    assert np.all(rel[-1] < tol / 5)
    assert np.all(np.abs(run[-1, 1] - run[0, 1]) > 5 * tol * run[0, 1])        # the content did move


def test_zero_turnover_follows_the_law():
    # no formation and no resorption: the mean content relaxes exactly as the secondary phase of eq. law
    m0, t = 0.2, 365.0
    m = M.advance_content(np.array([m0]), 0.0, 0.0, t)
    assert m[0] == pytest.approx(LAW.max_content - (LAW.max_content - m0) * np.exp(-LAW.rate_per_day * t), rel=1e-14)
    # and one cohort in the queue carries the law itself, age by age
    q = M.AgeQueue([0.0])
    q.step(1.0, 0.0)
    for day in range(1, 400):
        q.step(0.0, 0.0)
        if day in (5, 16, 30, 399):
            assert q.mean_content[0] == pytest.approx(M.content_at_age(day + 0.5), rel=1e-12)


def test_law_and_young_bone_term_closed_forms():
    a = np.array([0.0, 12.0, 17.0, 22.0, 22.0 + 1 / LAW.rate_per_day])
    v = M.content_at_age(a)
    assert v[:2].tolist() == [0.0, 0.0] and v[2] == pytest.approx(LAW.primary_content / 2)
    assert v[3] == pytest.approx(LAW.primary_content)
    assert v[4] == pytest.approx(LAW.max_content - (LAW.max_content - LAW.primary_content) / np.e)
    # c(rho) by quadrature of the young-bone profile, across the series switch
    for rho in (0.0, 1e-6, 2e-5, 1e-3, 0.05):
        s = np.linspace(0, LAW.primary_day, 20001)
        surv = np.exp(-rho * s)
        wp = np.trapezoid(surv, s)
        wm = np.trapezoid(surv * LAW.primary_content * s / LAW.primary_day, s)
        c = LAW.primary_content / LAW.primary_day * wp - LAW.rate_per_day * (
            LAW.max_content * (LAW.lag_day + wp) - wm)
        assert M.young_bone_term(rho) == pytest.approx(c, rel=1e-8, abs=1e-12)


def test_advance_is_exact_for_frozen_rates_and_stays_bounded():
    nu, rho = np.array([0.0, 3e-4, 0.02, 50.0]), np.array([0.0, 3e-4, 0.02, 1e3])
    m0 = np.array([0.44, 0.1, 0.3, 0.4])
    one = M.advance_content(m0, nu, rho, 200.0)
    two = M.advance_content(M.advance_content(m0, nu, rho, 80.0), nu, rho, 120.0)
    np.testing.assert_allclose(one, two, rtol=1e-12, atol=1e-15)
    assert np.all((one >= 0) & (one <= LAW.max_content))
    np.testing.assert_allclose(M.advance_content(m0, nu, rho, 1e5)[:3], M.steady_content(nu, rho)[:3], rtol=1e-12)


def _annulus(r_in_mm=6.0, r_out_mm=12.0, spacing_mm=0.25):
    n = int(2 * r_out_mm / spacing_mm) + 5
    c = (n - 1) / 2
    i, j = np.mgrid[0:n, 0:n]
    r = np.hypot(i - c, j - c) * spacing_mm
    fbm = np.where(r <= r_out_mm, np.where(r >= r_in_mm, 1.0, 0.0), np.nan)
    return Section(fbm=fbm, spacing_mm=spacing_mm, y0_mm=-c * spacing_mm, z0_mm=-c * spacing_mm)


def test_densities_of_a_uniform_annulus():
    sec = _annulus()
    fbm, _, _ = sec.nodes()
    m = np.full((1, fbm.size), 0.4)
    tmd = M.tissue_mineral_density_mg_cm3(0.4)
    assert tmd == pytest.approx(1000 * LAW.mineral_density_g_cm3 * 0.4)
    assert M.ash_fraction(LAW.max_content) == pytest.approx(
        3.2 * 0.442 / (3.2 * 0.442 + 1.1 * 3 / 7))
    cortex = fbm >= 0.5
    vbmd = M.section_vbmd_mg_cm3(fbm[None], m, cortex)
    assert vbmd[0] == pytest.approx(tmd, rel=1e-12)                 # fully dense cortex: vBMD = TMD
    half = M.section_vbmd_mg_cm3(0.5 * fbm[None], m, cortex)
    assert half[0] == pytest.approx(tmd / 2, rel=1e-12)
    # aBMD of an annulus seen along y: mineral per unit length pi (R^2 - r^2) TMD over the width 2 R
    abmd = M.areal_bmd_g_cm2(sec, fbm[None], m, axis="y")[0]
    exact = np.pi * (1.2 ** 2 - 0.6 ** 2) * tmd / (2 * 1.2) / 1000
    assert abmd == pytest.approx(exact, rel=0.02)                  # the staircase of the grid
    assert M.areal_bmd_g_cm2(sec, fbm[None], m, axis="z")[0] == pytest.approx(abmd, rel=1e-12)   # symmetry


def test_cortical_thirds_of_an_annulus_split_its_width():
    sec = _annulus(spacing_mm=0.2)
    fbm, y, z = sec.nodes()
    thirds = M.cortical_thirds(M.cortical_depth(sec, fbm))
    r = np.hypot(y, z)
    assert sum(t.sum() for t in thirds.values()) == (fbm >= 0.5).sum()       # every cortex node once
    # the thirds are rings: periosteal outside, endocortical inside, boundaries at 10 and 8 mm (within a node)
    assert r[thirds["periosteal"]].min() > 10 - 0.45 and r[thirds["middle"]].max() < 10 + 0.45
    assert r[thirds["endocortical"]].max() < 8 + 0.45 and r[thirds["middle"]].min() > 8 - 0.45


def test_bad_projection_axis_is_refused():
    sec = _annulus(spacing_mm=1.0)
    fbm, _, _ = sec.nodes()
    with pytest.raises(M.BadInput, match="projection axis"):
        M.areal_bmd_g_cm2(sec, fbm[None], fbm[None], axis="x")


# ------------------------------------------------------------------------------------------------- in a run
@pytest.fixture(scope="module")
def small_runs():
    from taichi_bone.params import preset
    from taichi_bone.scenarios import osteoporosis
    from taichi_bone.section import disk_section
    from taichi_bone.simulation import Simulation

    sec = disk_section(radius=6, spacing_mm=1.0)
    scen = osteoporosis(2.0)
    plain = Simulation(Case(sec, [preset("paper")], scen)).run(keep_fields=True)
    sim = Simulation(Case(sec, [preset("paper"), preset("consistent")], scen, mineral=True))
    rec = sim.run(keep_fields=True)
    return sec, scen, plain, sim, rec


def test_the_tracer_leaves_the_cells_alone_and_starts_steady(small_runs):
    sec, scen, plain, sim, rec = small_runs
    for a, b in zip(plain.snapshots, rec.snapshots):
        assert set(a.fields) < set(b.fields)
        for name in a.fields:
            np.testing.assert_array_equal(a.fields[name][0], b.fields[name][0])
    s0 = rec.snapshots[0]
    nu, rho = sim._mineral_rates(np.stack(_states(s0)))
    np.testing.assert_array_equal(s0.fields["mineral_content"], M.steady_content(nu, rho))
    # paper preset: s_f = 100 renews the bone every few months, so its content stays far below the consistent one's
    cortex = s0.fields["fbm"][0] > 0.9
    assert s0.fields["mineral_content"][0][cortex].max() < 0.3 < s0.fields["mineral_content"][1][cortex].min()
    # osteoporosis: vBMD falls; TMD and fbm give it, and the thirds add up to the cortex's bone area
    last = rec.snapshots[-1]
    assert np.all(last.series["vBMD_section_mg_cm3"] < s0.series["vBMD_section_mg_cm3"])
    tmd = M.tissue_mineral_density_mg_cm3(last.fields["mineral_content"])
    np.testing.assert_allclose(last.fields["vBMD_mg_cm3"], last.fields["fbm"] * tmd, rtol=1e-15)
    thirds = sum(last.series[f"bone_area_{t}_third_mm2"] for t in ("periosteal", "middle", "endocortical"))
    cortex0 = sim.fbm0 >= 0.5
    np.testing.assert_allclose(thirds, last.fields["fbm"][:, cortex0].sum(axis=1) * sec.area_element_mm2, rtol=1e-12)


def _states(snap):
    from taichi_bone.simulation import STATE_NAMES
    return [np.stack([snap.fields[n][k] for n in STATE_NAMES], axis=-1) for k in range(snap.fields["fbm"].shape[0])]


def test_a_healthy_run_keeps_its_steady_content():
    from taichi_bone.params import preset
    from taichi_bone.scenarios import baseline
    from taichi_bone.section import disk_section
    from taichi_bone.simulation import Simulation

    rec = Simulation(Case(disk_section(radius=4), [preset("consistent")], baseline(2.0), mineral=True)).run(keep_fields=True)
    m0, m1 = rec.snapshots[0].fields["mineral_content"], rec.snapshots[-1].fields["mineral_content"]
    np.testing.assert_allclose(m1, m0, rtol=1e-6)


def test_resume_restores_the_content_bit_for_bit(small_runs):
    from taichi_bone.params import preset
    from taichi_bone.simulation import Simulation

    sec, scen, _, _, rec = small_runs
    i = 1
    sim = Simulation(Case(sec, [preset("paper"), preset("consistent")], scen, mineral=True))
    sim.restore(rec.snapshots[i].time_day, rec.snapshots[i].fields)
    again = sim.run(keep_fields=True, start_day=rec.snapshots[i].time_day)
    np.testing.assert_array_equal(again.snapshots[-1].fields["mineral_content"],
                                  rec.snapshots[-1].fields["mineral_content"])
    plain = Simulation(Case(sec, [preset("paper")], scen, mineral=True))
    with pytest.raises(M.BadInput, match="no mineral content"):
        plain.restore(0.0, {k: v[:1] for k, v in rec.snapshots[0].fields.items() if k != "mineral_content"})


@pytest.mark.slow   # an end-to-end run with its pictures: about 15 s
def test_a_mineral_run_writes_its_series_summary_and_figure(tmp_path):
    from PIL import Image

    from taichi_bone import cli, plots
    from taichi_bone.results import open_result

    out = tmp_path / "run"
    assert cli.main(["run", "osteoporosis", "--years", "2", "--spacing-mm", "3.2", "--quiet", "--out", str(out),
                     "--set", "run.mineral=true"]) == 0
    res = open_result(out / "result.nc")
    t, s = plots.bmd_series_from_result(out / "result.nc")
    v = res.series("vBMD_section_mg_cm3", 0)
    np.testing.assert_array_equal(s["vBMD_section_mg_cm3"], v)
    summary = __import__("json").loads((out / "summary.json").read_text())
    assert summary["relative_vBMD_change_final"][0] == pytest.approx(v[-1] / v[0] - 1, rel=1e-12) and v[-1] < v[0]
    png = Image.open(out / "fields" / "bmd.png")
    assert "cortical third" in png.info["Description"]
    # drawn by a picture process from the run's snapshots: the same pixels as drawn here from the file
    again = plots.bmd(t, s, tmp_path / "again.png")
    np.testing.assert_array_equal(np.asarray(png), np.asarray(Image.open(again)))
    with pytest.raises(M.BadInput, match="mineral = true"):
        plots.bmd_series_from_result(_plain_result(tmp_path))


def _plain_result(tmp_path):
    from taichi_bone import cli
    out = tmp_path / "plain"
    assert cli.main(["run", "osteoporosis", "--years", "1", "--spacing-mm", "3.2", "--quiet", "--no-dumps",
                     "--out", str(out)]) == 0
    return out / "result.nc"


# ------------------------------------------------------------------------------------------------- stiffness coupling
def test_a_scaled_matrix_is_the_matrix_of_scaled_parameters():
    from dataclasses import fields as dc_fields
    from dataclasses import replace

    from taichi_bone import micromechanics as mm
    from taichi_bone.params import MicromechanicsParams

    p = MicromechanicsParams()
    f = np.array([0.3, 0.7, 0.95, 1.0])
    s = np.array([0.6, 0.9, 1.0, 1.3])
    got = mm.tabulate(f, p, matrix_scale=s)
    for i in range(f.size):
        # the independent reference: every matrix constant times s, its Hill tensor by quadrature again
        ps = replace(p, **{fl.name: getattr(p, fl.name) * s[i] for fl in dc_fields(p)
                           if fl.name.startswith(("c1", "c2", "c3", "mandel"))})
        ref = mm.tabulate(f[i:i + 1], ps)
        for key in ("C1111_GPa", "C1122_GPa", "W_micro_GPa"):
            assert got[key][i] == pytest.approx(ref[key][0], rel=1e-12), key
    plain = mm.tabulate(f, p)
    ones = mm.tabulate(f, p, matrix_scale=np.ones(4))
    for key in plain:
        np.testing.assert_array_equal(ones[key], plain[key])
    assert M.matrix_stiffness_scale(0.3, 0.3) == 1.0 and M.matrix_stiffness_scale(0.2, 0.0) == 1.0
    assert M.matrix_stiffness_scale(0.0, 0.4) == M.MIN_STIFFNESS_SCALE
    a, a0 = M.ash_fraction(0.35), M.ash_fraction(0.4)
    assert M.matrix_stiffness_scale(0.35, 0.4) == pytest.approx((a / a0) ** LAW.modulus_ash_exponent, rel=1e-15)


def test_the_stiffness_coupling_acts_only_through_a_change_of_mineral():
    from taichi_bone.params import preset
    from taichi_bone.scenarios import baseline, osteoporosis
    from taichi_bone.section import disk_section
    from taichi_bone.simulation import Simulation

    sec = disk_section(radius=6, spacing_mm=1.0)
    with pytest.raises(M.BadInput, match="mineral = true"):
        Simulation(Case(sec, [preset("paper")], baseline(1.0), mineral_stiffness=True))
    # healthy: the content stays at its start, the factor at 1, so the run is the uncoupled one (NumPy beam)
    runs = [Simulation(Case(sec, [preset("paper")], baseline(4.0), mineral=True, mineral_stiffness=c)).run()
            for c in (False, True)]
    np.testing.assert_allclose(runs[1].bone_area_mm2, runs[0].bone_area_mm2, rtol=1e-10)
    # osteoporosis under `paper`: faster turnover lowers the content, the softer matrix carries more strain energy,
    # so the mechanical feedback forms more bone than without the coupling
    op = [Simulation(Case(sec, [preset("paper")], osteoporosis(4.0), mineral=True, mineral_stiffness=c)).run()
          for c in (False, True)]
    loss = [1 - r.bone_area_mm2[0, -1] / r.bone_area_mm2[0, 0] for r in op]
    assert 0 < loss[1] < loss[0]


def test_the_mineral_content_with_a_moving_periosteum_is_refused_before_any_run():
    """The tracer's cortex and thirds are the initial grid's, so a case with both is one sentence, not wrong BMD."""
    from taichi_bone.errors import BadInput
    from taichi_bone.params import preset
    from taichi_bone.scenarios import life_course
    sec = Section(np.full((5, 5), 0.8), spacing_mm=0.8)
    with pytest.raises(BadInput, match="moving periosteum"):
        Case(sec, preset("paper"), life_course(), mineral=True)
    assert Case(sec, preset("paper"), life_course()).mineral is False

"""Treatments: schedules, the drugs' PK against SciPy, the PD slots in the cell model (kernel vs NumPy twin, the
neutral values bit for bit), scenarios with treatments (docs/treatments.md)."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from taichi_bone import cells, params, scenarios, treatments
from taichi_bone.case import Case
from taichi_bone.errors import BadInput
from taichi_bone.kernels import cells as kc
from taichi_bone.treatments import Treatment
from taichi_bone.treatments import denosumab as den
from taichi_bone.treatments import zoledronate as zol

PAPER = params.preset("paper")


# ------------------------------------------------------------------------------------------- schedules
def test_dose_days_are_first_plus_i_intervals_exactly():
    tr = Treatment("denosumab", 60.0, 182.5, first_dose_day=3650.0, doses=20)
    days = tr.dose_days()
    assert len(days) == 20 and days[0] == 3650.0 and days[-1] == 3650.0 + 19 * 182.5 == 7117.5
    assert all(d == 3650.0 + i * 182.5 for i, d in enumerate(days))
    # stop_day excludes a dose on that day, includes one just before it
    assert Treatment("zoledronate", 5, 365, first_dose_day=10, stop_day=10 + 3 * 365).dose_days() == (10, 375, 740)
    assert Treatment("zoledronate", 5, 365, first_dose_day=10, stop_day=10 + 3 * 365 + 1e-6).n_doses == 4
    # 0.1-day intervals do not drift as repeated addition would (0.1·i is computed, not accumulated)
    d = Treatment("denosumab", 1, 1.1, doses=1000).dose_days()
    assert d[999] == 999 * 1.1 and sum([1.1] * 999) != 999 * 1.1


@pytest.mark.parametrize("kw, words", [
    ({"dose_mg": -1.0}, "negative"),
    ({"drug": "denosumb"}, "did you mean 'denosumab'"),
    ({"interval_days": 0.5}, "shorter than a day"),
    ({"body_weight_kg": 0.0}, "must be positive"),
    ({"doses": None}, "either doses"),
    ({"first_dose_day": -3.0}, "before the scenario"),
])
def test_bad_treatments_are_one_sentence(kw, words):
    base = {"drug": "denosumab", "dose_mg": 60.0, "interval_days": 182.5, "doses": 2}
    with pytest.raises(BadInput, match=words) as e:
        Treatment(**{**base, **kw})
    assert e.value.args[0].count(". ") == 0 and "\n" not in e.value.args[0]


def test_a_dose_outside_the_scenario_is_rejected():
    with pytest.raises(BadInput, match="outside the scenario"):
        Treatment("denosumab", 60, 182.5, first_dose_day=300, doses=3).check_within(500.0)
    with pytest.raises(BadInput, match="unknown treatment key 'dose'; did you mean 'doses'"):
        Treatment.from_dict({"drug": "denosumab", "dose_mg": 60, "interval_days": 182.5, "dose": 2})


# ------------------------------------------------------------------------------------------- PK
def _denosumab_reference(dose_days, dose_mg, bw, t_end, at):
    """Independent solve at times ``at``: depot and serum as two ODE states (DOP853, tight tolerances), each dose a
    jump of the depot."""
    Vc = den.V_C_ML_PER_KG * bw

    def f(t, y):
        A, C = y
        return [-den.K_A_PER_DAY * A,
                den.K_A_PER_DAY * den.F_BIOAVAILABILITY * A / Vc
                - den.V_MAX_NG_PER_KG_DAY / den.V_C_ML_PER_KG * C / (den.K_M_NG_PER_ML + C) - den.K_EL_PER_DAY * C]
    out = np.zeros(at.size)
    y = [0.0, 0.0]
    edges = list(dose_days) + [t_end]
    for a, b in zip(edges[:-1], edges[1:]):
        y = [y[0] + dose_mg * 1e6, y[1]]
        s = solve_ivp(f, (a, b), y, method="DOP853", rtol=1e-11, atol=1e-9, dense_output=True)
        sel = (at >= a) & (at <= b)
        out[sel] = s.sol(at[sel])[1]
        y = s.y[:, -1]
    return out


@pytest.mark.parametrize("bw", [60.0, 80.0])
def test_denosumab_serum_matches_an_independent_solve_ivp(bw):
    tr = Treatment("denosumab", 60.0, 182.5, first_dose_day=100.0, doses=2, body_weight_kg=bw)
    end = 100.0 + 2 * 182.5
    c = treatments.course([tr], end)
    t = np.linspace(100.0, end, 2000)
    ref = _denosumab_reference(tr.dose_days(), 60.0, bw, end, t)
    mine = np.array([c.serum_at("denosumab", x) for x in t[::10]])
    cmax = ref.max()
    assert np.max(np.abs(mine - ref[::10])) < 5e-3 * cmax          # 0.5 % of Cmax, linear interpolation included
    on_grid = _denosumab_reference(tr.dose_days(), 60.0, bw, end, c.grid_day)
    assert np.max(np.abs(c.serum_ng_per_mL["denosumab"] - on_grid)) < 1e-5 * cmax   # the RK4 nodes themselves


def test_denosumab_single_dose_reproduces_the_published_profile():
    """Martínez-Reina & Pivonka 2019 PK, 60 mg, 60 kg: Cmax ≈ 10 080 ng/mL near day 15.8, about 48 ng/mL at 6 months."""
    grid = np.arange(0.0, 182.5 + 1e-9, 0.05)
    c = den.serum_ng_per_mL([0.0], 60.0, 60.0, grid)
    i = int(np.argmax(c))
    assert c[i] == pytest.approx(10080, rel=0.01) and grid[i] == pytest.approx(15.8, abs=0.2)
    assert c[-1] == pytest.approx(48.0, abs=2.0)
    # depot form vs the published restart from C = 0 at each dose: the carried-over trough is < 1 % of Cmax
    two = den.serum_ng_per_mL([0.0, 182.5], 60.0, 60.0, np.r_[grid, 182.5 + grid[1:]])
    assert two[grid.size - 1 + i] - c[i] < 0.01 * c[i]
    # the heavier patient has the lower exposure (V_c scales with body weight)
    assert den.serum_ng_per_mL([0.0], 60.0, 80.0, grid).max() < c[i]


def test_zoledronate_closed_form_matches_solve_ivp():
    days = [0.0, 365.0, 730.0]
    k, kr, fu = zol.K_PLASMA_PER_DAY, zol.K_RELEASE_PER_DAY, zol.F_URINE

    def f(t, y):
        return [-k * y[0], (1 - fu) * k * y[0] - kr * y[1]]
    y = [0.0, 0.0]
    for a, b in zip(days, days[1:] + [1500.0]):
        y = [y[0] + 5.0, y[1]]
        s = solve_ivp(f, (a, b), y, method="LSODA", rtol=1e-11, atol=1e-12, dense_output=True)
        tt = np.linspace(a + 0.01, b - 0.01, 50)
        np.testing.assert_allclose(zol.bone_bound_mg(days, 5.0, tt), s.sol(tt)[1], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(zol.serum_ng_per_mL(days, 5.0, 60.0, tt), s.sol(tt)[0] / zol.V_PLASMA_L * 1e3,
                                   rtol=1e-6, atol=1e-6)
        y = s.y[:, -1]
    # mass balance: what left the plasma went to bone (1 − f_u) and urine (f_u); a day later the plasma is empty
    assert zol.bone_bound_mg([0.0], 5.0, np.array([1.0]))[0] == pytest.approx(5.0 * (1 - fu), rel=1e-3)


def test_knot_values_are_interval_means_and_neutral_outside():
    tr = Treatment("zoledronate", 5.0, 365.0, first_dose_day=50.0, doses=1)
    c = treatments.course([tr], 600.0)
    assert c.slots_at(49.0) == {"rankl_sink": 0.0, "oca_apoptosis_factor": 1.0}
    k = 3
    a, b = c.knots_day[k], c.knots_day[k + 1]
    fine = np.linspace(a, b, 2001)
    B = zol.bone_bound_mg([50.0], 5.0, fine)
    for member in (PAPER, PAPER.with_values(drugs={"zoledronate_max_effect": 0.37})):
        exact = zol.oca_apoptosis_factor(B, member.drugs.zoledronate_max_effect).mean()
        assert c.slots_at(0.5 * (a + b), member)["oca_apoptosis_factor"] == pytest.approx(exact, rel=1e-6)
    # E_max = 0 is no effect at all
    assert c.slots_at(0.5 * (a + b), PAPER.with_values(drugs={"zoledronate_max_effect": 0.0})) == c.slots_at(49.0)
    assert np.all(np.diff(c.knots_day) <= treatments.get("zoledronate").knot_days + 1e-9)


def test_the_denosumab_sink_is_continuous_piecewise_linear_and_keeps_its_integral():
    tr = Treatment("denosumab", 60.0, 182.5, first_dose_day=50.0, doses=3)
    c = treatments.course([tr], 700.0)
    drug = treatments.get("denosumab")
    assert c.slots_at(49.0)["rankl_sink"] == 0.0 and c.rates_at(49.0)["rankl_sink"] == 0.0
    t = np.linspace(50.0, 700.0, 26001)
    k = np.searchsorted(c.knots_day, t + 1e-9, side="right") - 1
    s = PAPER.drugs.denosumab_accessibility * (c.effects["denosumab"][k] + c.rates["denosumab"][k] * (t - c.knots_day[k]))
    assert s[::1000] == pytest.approx([c.slots_at(x)["rankl_sink"] for x in t[::1000]], rel=1e-12)
    exact = den.rankl_sink(np.interp(t, c.grid_day, c.serum_ng_per_mL["denosumab"]), PAPER.drugs.denosumab_accessibility)
    assert s.min() >= 0.0                                                   # no undershoot at a dose
    # continuous across every knot, linear in between (the rate is the slope)
    for b in c.knots_day[1:]:
        assert c.slots_at(b - 1e-7)["rankl_sink"] == pytest.approx(c.slots_at(b)["rankl_sink"], rel=1e-6, abs=1e-9)
    a, b = c.knots_day[4], c.knots_day[5]
    assert (c.slots_at(b - 1e-9)["rankl_sink"] - c.slots_at(a)["rankl_sink"]) / (b - a) == pytest.approx(
        c.rates_at(a)["rankl_sink"], rel=1e-6)
    # the L2 projection keeps the integral (chords through the curve would overestimate the convex decline)
    assert np.trapezoid(s, t) == pytest.approx(np.trapezoid(exact, t), rel=1e-4)
    assert np.max(np.abs(s - exact) / (1.0 + exact)) < 3 * drug.knot_change
    assert np.all(np.diff(c.knots_day) <= drug.knot_days + 1e-9) and c.knots_day.size < 700 / 2.0 / 4


# ------------------------------------------------------------------------------------------- PD in the cells
def _rows_with_drug(sink, factor):
    rows = np.stack([cells.pack_parameters(PAPER, 2.954, 18.0, 0.5), cells.pack_parameters(PAPER, 3.5, 1e4, 2.0)])
    rows[:, cells.I.rankl_sink] = sink
    rows[:, cells.I.oca_apoptosis_factor] = factor
    return rows


def test_rankl_sink_is_one_more_competitor_in_the_binding_balance():
    y = cells.steady_state(np.array([0.3, 0.9]), PAPER)
    free = _rows_with_drug(0.0, 1.0)[:1]
    s = 42.0
    dmab = _rows_with_drug(s, 1.0)[:1]
    L0, L1 = cells.signalling(y, 0.2, free)["RANKL"], cells.signalling(y, 0.2, dmab)["RANKL"]
    sig = cells.signalling(y, 0.2, free)
    B0 = 1 + free[0, cells.I.k_RANK_RANKL] * sig["RANK"] + free[0, cells.I.k_OPG_RANKL] * sig["OPG"]
    np.testing.assert_allclose(L1 / L0, B0 / (B0 + s), rtol=1e-14)
    # the zoledronate slot multiplies the OCa apoptosis and nothing else
    P0, D0 = cells.production_destruction(y, 0.2, free)
    P2, D2 = cells.production_destruction(y, 0.2, _rows_with_drug(0.0, 1.75)[:1])
    np.testing.assert_array_equal(P0, P2)
    np.testing.assert_allclose(D2[:, 1], 1.75 * D0[:, 1], rtol=1e-15)
    np.testing.assert_array_equal(np.delete(D0, 1, axis=1), np.delete(D2, 1, axis=1))


def test_neutral_slots_leave_every_equation_bit_for_bit():
    rng = np.random.default_rng(5)
    rows = _rows_with_drug(0.0, 1.0)
    y = cells.steady_state(rng.uniform(0.01, 0.99, 50), rows[0]) * rng.uniform(0.5, 2.0, (50, 5))
    y[:, 4] = rng.uniform(0.01, 0.99, 50)
    assert rows[0, cells.I.rankl_sink] == 0.0 and rows[0, cells.I.oca_apoptosis_factor] == 1.0
    # the same algebra written without the slots
    p = rows[0]
    sig = cells.signalling(y, 0.3, p)
    ref = (p[cells.I.beta_RANKL] * y[:, 2] + sig["beta_mech"]) / (
        (1.0 + p[cells.I.k_RANK_RANKL] * sig["RANK"] + p[cells.I.k_OPG_RANKL] * sig["OPG"])
        * cells._rankl_bracket(p[cells.I.PTH], p))
    np.testing.assert_array_equal(sig["RANKL"], ref)


@pytest.mark.parametrize("sink, factor", [(0.0, 1.0), (37.5, 1.0), (3.0, 1.6), (270.0, 2.0)])
def test_kernel_equals_numpy_twin_with_a_drug(sink, factor):
    rng = np.random.default_rng(17)
    prm = _rows_with_drug(sink, factor)
    prm[1, cells.I.rankl_sink] *= 0.5
    n = 200
    f = rng.uniform(0.0, 1.0, n)
    y = cells.steady_state(f, prm[0]) * rng.uniform(0.2, 5.0, (n, 5))
    y[:, 4] = f
    mu = rng.uniform(-1.0, 3.0, n)
    member = rng.integers(0, 2, n).astype(np.int32)
    P, D, Q = np.zeros((n, 5)), np.zeros((n, 5)), np.zeros((n, 3))
    kc.prod_dest_kernel(y, mu, member, prm, P, D, Q)
    Pn, Dn = cells.production_destruction(y, mu, prm[member])
    np.testing.assert_allclose(P, Pn, rtol=1e-12, atol=0)
    np.testing.assert_allclose(D, Dn, rtol=1e-12, atol=0)
    J = np.zeros((n, 5, 5))
    kc.jacobian_kernel(y, mu, member, prm, J)
    Jn = cells.jacobian(y, mu, prm[member])
    scale = np.abs(Jn).max(axis=(1, 2), keepdims=True)
    assert np.max(np.abs(J - Jn) / scale) < 1e-12


def test_jacobian_with_a_drug_matches_central_differences():
    rows = _rows_with_drug(50.0, 1.5)[0]
    rng = np.random.default_rng(2)
    f = rng.uniform(0.05, 0.95, 6)
    y = cells.steady_state(f, rows) * rng.uniform(0.7, 1.3, (6, 5))
    y[:, 4] = f
    J = cells.jacobian(y, 0.4, rows)
    Jn = np.zeros_like(J)
    for j in range(4):
        h = 1e-6 * np.abs(y[:, j])
        yp, ym = y.copy(), y.copy()
        yp[:, j] += h
        ym[:, j] -= h
        Jn[:, :, j] = (cells.rhs(yp, 0.4, rows) - cells.rhs(ym, 0.4, rows)) / (2 * h[:, None])
    scale = np.abs(Jn).max(axis=(1, 2), keepdims=True)
    assert np.max(np.abs(J[:, :, :4] - Jn[:, :, :4]) / scale) < 1e-6
    assert math.isfinite(scale.min())


# ------------------------------------------------------------------------------------------- scenarios and runs
def _scenario(drug="denosumab", dose=60.0, years=3.0, first=365.0, doses=4, interval=182.5):
    from taichi_bone.scenarios import Scenario
    return Scenario("t", years * 365.0, PTH_pM=((0.0, "osteoporosis"),),
                    treatments=(Treatment(drug, dose, interval, first_dose_day=first, doses=doses),))


@pytest.fixture(scope="module")
def tiny():
    from taichi_bone import scan
    return scan.bundled_section("young", spacing_mm=3.2)      # 52 RVEs


def _run(section, scen, knot_scale=1.0):
    from taichi_bone.simulation import Simulation
    sim = Simulation(Case(section, [PAPER], scen))
    if knot_scale != 1.0:
        sim.course = treatments.course(scen.treatments, scen.duration_days, knot_scale=knot_scale)
    return sim, sim.run(keep_fields=True)


def test_built_in_treatment_scenarios():
    from taichi_bone import scenarios
    d, s, z = (scenarios.builtin(n) for n in ("denosumab", "denosumab-stop", "zoledronate"))
    assert d.duration_days == 20 * 365 and d.treatments[0].dose_days()[-1] == 3650 + 19 * 182.5
    assert s.duration_days == 18 * 365 and s.treatments[0].n_doses == 6
    assert z.duration_days == 18 * 365 and z.treatments[0].dose_days() == (3650.0, 4015.0, 4380.0)
    assert all(sc.pth_at(t, PAPER) == PAPER.hormones.PTH_osteoporosis_pM for sc in (d, s, z) for t in (0, 5000))
    for sc in (d, s, z):
        assert scenarios.Scenario.from_dict(sc.to_dict()) == sc
    assert "treatments" not in scenarios.osteoporosis().to_dict()     # untreated scenarios are written as before


def test_scenario_file_with_treatments_and_its_bad_input(tmp_path, capsys):
    from taichi_bone import cli, scenarios
    good = ('[scenario]\nname = "dmab"\nduration_days = 1000\nPTH_pM = [[0, "osteoporosis"]]\n'
            '[[scenario.treatments]]\ndrug = "denosumab"\ndose_mg = 60\ninterval_days = 182.5\n'
            'first_dose_day = 100\ndoses = 3\nbody_weight_kg = 70\n')
    path = tmp_path / "s.toml"
    path.write_text(good)
    assert scenarios.load_scenario(str(path)).treatments == (Treatment("denosumab", 60, 182.5, 100, 3,
                                                                       body_weight_kg=70),)
    for bad, worse, words in (("dose_mg = 60", "dose_mg = -60", "negative"),
                              ('"denosumab"', '"denosumabb"', "did you mean 'denosumab'"),
                              ("interval_days = 182.5", "interval_days = 0.25", "shorter than a day"),
                              ("doses = 3", "doses = 9", "outside the scenario"),
                              ("body_weight_kg = 70", "body_weight_kg = 0", "must be positive")):
        path.write_text(good.replace(bad, worse))
        capsys.readouterr()
        assert cli.main(["config", "--config", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("taichi-bone: error: ") and err.count("\n") == 1 and words in err, err


@pytest.fixture(scope="module")
def placebo(tiny):
    from taichi_bone import scenarios
    return _run(tiny, scenarios.osteoporosis(2.0))[1]


def test_zero_dose_is_bit_for_bit_the_untreated_run(tiny, placebo):
    sim, zero = _run(tiny, _scenario(dose=0.0, years=2.0, doses=2))
    assert sim.knot_times().size == 0
    np.testing.assert_array_equal(zero.bone_area_mm2, placebo.bone_area_mm2)
    for a, b in zip(placebo.snapshots, zero.snapshots):
        for name, v in a.fields.items():
            np.testing.assert_array_equal(b.fields[name], v)
    assert "RANKL_pM" not in placebo.snapshots[0].fields and "RANKL_pM" in zero.snapshots[0].fields


def _knots_converged(section, scen):
    sim, rec = _run(section, scen)
    _, fine = _run(section, scen, knot_scale=0.5)
    rel = np.abs(rec.bone_area_mm2 - fine.bone_area_mm2).max() / rec.bone_area_mm2[0, 0]
    assert rel < 1e-4, f"halving the knot spacing moves the bone area by {rel:.2e} of it"
    return sim, rec


def test_pk_knot_spacing_is_converged_and_the_drug_outputs_are_written(tiny):
    sim, rec = _knots_converged(tiny, _scenario(years=1.5, first=100.0, doses=2))
    last = rec.snapshots[-1]
    assert last.series["denosumab_serum_ng_per_mL"][0] == pytest.approx(sim.course.serum_at("denosumab", 1.5 * 365))
    rows = sim.packed_rows()
    assert rows[0, cells.I.rankl_sink] > 0.0
    expect = cells.signalling(sim.state[0], sim.mu[0], rows[0])["RANKL"]
    np.testing.assert_array_equal(last.fields["RANKL_pM"][0], expect)



@pytest.mark.parametrize("scheme", ["ros4", "mprk22"])
def test_per_span_rows_in_one_launch_equal_one_launch_per_knot(scheme):
    """The drugs' slots travel per span in one launch: bit for bit the launches of one span each."""
    from taichi_bone.integrators import CellIntegrator
    rng = np.random.default_rng(3)
    n, S = 40, 5
    y0 = cells.steady_state(rng.uniform(0.05, 0.95, n), PAPER)
    mu, member = rng.uniform(-0.5, 0.5, n), rng.integers(0, 2, n).astype(np.int32)
    rows = np.stack([_rows_with_drug(s, f) for s, f in zip((0.0, 80.0, 150.0, 20.0, 0.0), (1, 1, 1.4, 1, 1))])
    spans = np.array([3.0, 2.0, 2.0, 0.5, 40.0])
    one = CellIntegrator(rows[0], scheme)
    merged = one.advance_segments(y0, mu, member, spans, 0.25, hstep=np.full(n, 0.25), segment_params=rows)
    y, h = y0, np.full(n, 0.25)
    for s in range(S):
        y = CellIntegrator(rows[s], scheme).advance_segments(y, mu, member, spans[s:s + 1], 0.25, hstep=h)[-1]
        np.testing.assert_array_equal(merged[s], y)
    assert not np.array_equal(merged[-1], one.advance_segments(y0, mu, member, spans, 0.25)[-1])   # rows matter
    with pytest.raises(BadInput, match="segment_params"):
        one.advance_segments(y0, mu, member, spans, 0.25, segment_params=rows[:2])


def test_knots_are_spans_of_the_mechanics_launch_not_launches(tiny, monkeypatch):
    """A treated run launches once per mechanics interval, and equals, bit for bit, the run with a launch per knot."""
    from taichi_bone.simulation import Simulation
    scen = _scenario(years=1.5, first=100.0, doses=2)
    sim = Simulation(Case(tiny, [PAPER], scen))
    calls = []
    launch = sim._advance_to
    monkeypatch.setattr(sim, "_advance_to", lambda w: calls.append(len(w)) or launch(w))
    rec = sim.run(keep_fields=True)
    assert sim.knot_times().size > 2 * len(sim.mechanics_times(0)) and len(calls) <= len(sim.mechanics_times(0)) + 1
    per_knot = Simulation(Case(tiny, [PAPER], scen))
    monkeypatch.setattr(per_knot, "_max_spans", lambda: 1)      # every launch one span: each knot ends a launch
    ref = per_knot.run(keep_fields=True)
    np.testing.assert_array_equal(rec.bone_area_mm2, ref.bone_area_mm2)
    np.testing.assert_array_equal(sim.state, per_knot.state)
    np.testing.assert_array_equal(sim.hstep, per_knot.hstep)
    assert rec.rve_steps == ref.rve_steps

def _ramp_case():
    rng = np.random.default_rng(3)
    row = cells.pack_parameters(PAPER, 3.5, PAPER.stimulus.kappa_pM_per_day, PAPER.stimulus.lambda_)
    prm = np.stack([row, row])
    prm[0, cells.I.rankl_sink], prm[1, cells.I.rankl_sink] = 50.0, 3.0
    n = 40
    f = rng.uniform(0.05, 0.95, n)
    y = cells.steady_state(f, row)
    y[:, 4] = f
    return prm, np.array([-1.5, 0.4]), y, rng.uniform(-0.5, 1.0, n), rng.integers(0, 2, n).astype(np.int32)


def _ramped(prm, rates, y, mu, member, rtol):
    from taichi_bone.integrators import CellIntegrator
    return CellIntegrator(prm, "ros4", rtol=rtol).advance_segments(
        y, mu, member, [30.0], 0.25, hstep=np.full(y.shape[0], 0.25), segment_params=prm[None],
        segment_rates=rates[None])[0]


def test_a_ramping_sink_kernel_equals_its_twin_and_converges():
    """The adaptive kernel with the sink growing linearly through a span: as its NumPy twin (1e-10, as the
    whole-span twin test), and at rtol 1e-6 within 1e-5 of itself at 1e-10; ∂f/∂s against a difference."""
    from taichi_bone.integrators import CellIntegrator, advance_numpy
    prm, rates, y, mu, member = _ramp_case()
    out = _ramped(prm, rates, y, mu, member, 1e-6)
    twin = advance_numpy(y, mu, member, prm, 30.0, 0.25, "ros4", 1e-6, sink_rate=rates)
    np.testing.assert_allclose(out, twin, rtol=1e-10, atol=1e-300)
    tight = _ramped(prm, rates, y, mu, member, 1e-10)
    assert np.max(np.abs(out - tight) / np.abs(tight)) < 1e-5
    assert np.max(np.abs(out - CellIntegrator(prm, "ros4").advance(y, mu, member, 30.0, 0.25)) / np.abs(out)) > 0.1
    r = prm[member]
    d = 1e-5
    up, dn = r.copy(), r.copy()
    up[:, cells.I.rankl_sink] += d
    dn[:, cells.I.rankl_sink] -= d
    fd = (cells.rhs_clipped(y, mu, up) - cells.rhs_clipped(y, mu, dn)) / (2 * d)
    assert np.max(np.abs(cells.rhs_sink_derivative(y, mu, r) - fd)) < 1e-7 * np.max(np.abs(fd))
    with pytest.raises(BadInput, match="segment_rates"):
        CellIntegrator(prm, "ros4").advance_segments(y, mu, member, [30.0], 0.25, segment_rates=rates[None])


@pytest.mark.slow
def test_a_ramping_sink_kernel_solves_the_non_autonomous_equations():
    """Against Radau on the equations with the sink moving in time: the stages' times and ∂f/∂t terms are right
    (without them the method is of first order in the moving sink)."""
    prm, rates, y, mu, member = _ramp_case()
    out = _ramped(prm, rates, y, mu, member, 1e-6)
    for i in (0, 20):
        def at(t, i=i):
            r = prm[member[i]].copy()
            r[cells.I.rankl_sink] += rates[member[i]] * t
            return r[None]
        m = mu[i:i + 1]
        ref = solve_ivp(lambda t, u, m=m, at=at: cells.rhs_clipped(u[None], m, at(t))[0], (0.0, 30.0), y[i],
                        method="Radau", rtol=1e-11, atol=1e-20,
                        jac=lambda t, u, m=m, at=at: cells.jacobian(u[None], m, at(t))[0]).y[:, -1]
        assert np.max(np.abs(out[i] - ref) / np.abs(ref)) < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("drug, dose, interval, doses", [("denosumab", 60.0, 182.5, 6), ("zoledronate", 5.0, 365, 3)])
def test_pk_knot_spacing_is_converged_over_three_years_at_1p6_mm(drug, dose, interval, doses):
    from taichi_bone import scan
    _knots_converged(scan.bundled_section("young", spacing_mm=1.6),
                     _scenario(drug, dose, years=4.0, interval=interval, doses=doses))


@pytest.mark.parametrize("drug, dose, interval", [("denosumab", 60.0, 182.5), ("zoledronate", 5.0, 365.0)])
def test_the_treated_arm_gains_against_placebo_from_the_first_year(tiny, placebo, drug, dose, interval):
    _, treated = _run(tiny, _scenario(drug, dose, years=2.0, interval=interval, doses=2 if interval < 200 else 1))
    gain = treated.bone_area_mm2[0] - placebo.bone_area_mm2[0]
    assert gain[1] == 0.0                                   # day 365: the first dose is given then
    assert np.all(gain[2:] > 0) and np.all(np.diff(gain[1:]) > 0)


def test_a_treated_run_writes_its_drug_outputs_to_the_results_file(tiny, tmp_path):
    from taichi_bone import results
    from taichi_bone.job import run_case
    from taichi_bone.scenarios import Scenario
    from taichi_bone.units import udunits
    scen = Scenario("t", 365.0, PTH_pM=((0.0, "osteoporosis"),), output_every_days=30.0,
                    treatments=(Treatment("denosumab", 60.0, 182.5, first_dose_day=100.0, doses=1),))
    summary = run_case(Case(tiny, PAPER, scen), tmp_path / "run", progress=False, dumps=False)
    from taichi_bone.simulation import instability_bands
    lo, hi = [b for b in instability_bands(PAPER) if b[0] > 0.5][0]
    with results.open_result(tmp_path / "run" / "result.nc") as r:
        f = np.stack([r.field("fbm", i)[0][tiny.mask] for i in range(len(r.times))])
        inside = (f > lo) & (f <= hi)
        entered = int((inside.any(axis=0) & ~inside[0]).sum())
        assert summary["n_rve_entered_unstable_high"] == [entered] and entered > 0   # the peer χ pushes RVEs there
        serum = r.series("denosumab_serum_ng_per_mL")[0]
        course = treatments.course(scen.treatments, scen.duration_days)
        np.testing.assert_allclose(serum, [course.serum_at("denosumab", t) for t in r.times], rtol=1e-12)
        assert serum[0] == 0.0 and serum.max() > 1000.0
        rankl = r.field("RANKL_pM", -1)[0][tiny.mask]
        assert np.all(np.isfinite(rankl)) and np.all(rankl >= 0)
        assert "zoledronate_serum_ng_per_mL" not in r.series_names
    import netCDF4
    with netCDF4.Dataset(tmp_path / "run" / "result.nc") as ds:
        assert ds["RANKL_pM"].units == udunits("pM") == "pmol/L"
        assert ds["denosumab_serum_ng_per_mL"].units == "ng/mL"


def test_each_member_takes_its_own_accessibility(tiny):
    from taichi_bone.simulation import Simulation
    # the consistent preset: in the paper preset one dose is followed by an osteoclast overshoot once the drug
    # wears off, so its bone area a year later is not monotone in χ (docs/treatments.md §7)
    members = [params.preset("consistent").with_values(drugs={"denosumab_accessibility": chi})
               for chi in (0.0, 0.006, 0.012)]
    sim = Simulation(Case(tiny, members, _scenario(years=0.25, first=20.0, doses=1)))
    sim.t_day = 40.0
    rows = sim.packed_rows()
    s = rows[:, cells.I.rankl_sink]
    assert s[0] == 0.0 and s[2] == pytest.approx(2 * s[1], rel=1e-15) and s[1] > 1.0
    assert s[2] == pytest.approx(sim.course.slots_at(40.0, members[2])["rankl_sink"], rel=1e-15)
    sim.t_day = 0.0
    area = sim.run().bone_area_mm2[:, -1]
    assert area[0] < area[1] < area[2]


def test_each_member_takes_its_own_zoledronate_max_effect(tiny):
    from taichi_bone.simulation import Simulation
    members = [PAPER.with_values(drugs={"zoledronate_max_effect": e}) for e in (0.0, 0.02, 0.04)]
    sim = Simulation(Case(tiny, members, _scenario("zoledronate", 5.0, years=0.5, first=20.0, doses=1,
                                                   interval=365.0)))
    sim.t_day = 60.0
    f = sim.packed_rows()[:, cells.I.oca_apoptosis_factor]
    # the factor's distance from 1 is proportional to E_max, and E_max = 0 is no drug
    assert f[0] == 1.0 and f[2] - 1.0 == pytest.approx(2 * (f[1] - 1.0), rel=1e-12) and f[1] > 1.0
    sim.t_day = 0.0
    area = sim.run().bone_area_mm2[:, -1]
    assert area[0] < area[1] < area[2]


@pytest.mark.parametrize("drug, dose, interval", [("zoledronate", 5.0, 365.0), ("denosumab", 60.0, 182.5)])
def test_two_courses_of_a_drug_are_one_course_with_their_doses(drug, dose, interval):
    # the bone-bound zoledronate and denosumab's saturable elimination depend on all doses together
    one = treatments.course([Treatment(drug, dose, interval, first_dose_day=50.0, doses=4)], 2000.0)
    two = treatments.course([Treatment(drug, dose, interval, first_dose_day=50.0, doses=2),
                             Treatment(drug, dose, interval, first_dose_day=50.0 + 2 * interval, doses=2)], 2000.0)
    np.testing.assert_array_equal(one.knots_day, two.knots_day)
    np.testing.assert_allclose(two.serum_ng_per_mL[drug], one.serum_ng_per_mL[drug], rtol=1e-12, atol=0)
    for t in (60.0, 50.0 + 2.5 * interval, 1900.0):
        assert two.slots_at(t) == pytest.approx(one.slots_at(t), rel=1e-12)
    with pytest.raises(BadInput, match="same body_weight_kg"):
        treatments.course([Treatment(drug, dose, interval, first_dose_day=50.0, doses=1),
                           Treatment(drug, dose, interval, first_dose_day=900.0, doses=1, body_weight_kg=70.0)],
                          2000.0)


@pytest.mark.slow
@pytest.mark.parametrize("drug, key, above", [("denosumab", "denosumab_accessibility", 0.012),
                                              ("zoledronate", "zoledronate_max_effect", 1.0)])
def test_a_drug_fit_reaches_its_target(tiny, drug, key, above):
    from taichi_bone import calibration
    r = calibration.calibrate_drug(Case(tiny, PAPER, scenarios.baseline()), drug, target_gain=0.03,
                                   years_before=1.0, years_on=1)
    # the published χ and the assumed E_max both over-respond in the paper preset
    assert r.quantity == key and 0 < r.fitted < above
    assert abs(r.achieved - 0.03) < 1e-4
    # an unreachable target is one sentence, not a SciPy error
    with pytest.raises(BadInput, match="not bracketed"):
        calibration.calibrate_drug(Case(tiny, params.preset("consistent"), scenarios.baseline()), "denosumab",
                                   target_gain=0.5, years_before=1.0, years_on=1)


def test_the_accessibility_fit_refuses_bad_targets():
    from taichi_bone import calibration
    with pytest.raises(BadInput, match="fraction in"):
        calibration.calibrate_drug(None, "denosumab", target_gain=3.0)
    with pytest.raises(BadInput, match="whole number of years"):
        calibration.calibrate_drug(None, "denosumab", years_on=2.5)
    with pytest.raises(BadInput, match="no calibration for drug"):
        calibration.calibrate_drug(None, "teriparatide")


@pytest.mark.slow
def test_the_heavier_patient_gains_less(tiny):
    """Body weight is a PK covariate: at 80 kg the exposure, and so the gain, is lower than at 60 kg (the
    direction Martínez-Reina et al. 2022 report)."""
    from taichi_bone import scenarios
    from taichi_bone.scenarios import Scenario
    _, placebo = _run(tiny, scenarios.osteoporosis(2.0))
    gains = []
    for bw in (60.0, 80.0):
        scen = Scenario("t", 2 * 365.0, PTH_pM=((0.0, "osteoporosis"),),
                        treatments=(Treatment("denosumab", 60.0, 182.5, first_dose_day=365.0, doses=2,
                                              body_weight_kg=bw),))
        gains.append(_run(tiny, scen)[1].bone_area_mm2[0, -1] / placebo.bone_area_mm2[0, -1] - 1)
    assert 0 < gains[1] < gains[0]


@pytest.mark.slow
def test_the_pictures_and_the_viewer_show_a_treated_run(tmp_path, monkeypatch):
    """A treated run's pictures hold fields/treatment.png: the drug's serum curve, the bone area and BMD against
    time and the map of the change of fbm; the viewer adds the drug's curve with the slider's time marked."""
    from PIL import Image

    from taichi_bone import cli, maps, plots, results, viewer
    scen = tmp_path / "dmab.toml"
    scen.write_text('[scenario]\nname = "dmab"\nduration_days = 240\nPTH_pM = [[0, "osteoporosis"]]\n'
                    'output_every_days = 80\n[[scenario.treatments]]\ndrug = "denosumab"\ndose_mg = 60\n'
                    'interval_days = 182.5\nfirst_dose_day = 20\ndoses = 2\n')
    from taichi_bone import fielddump
    monkeypatch.setattr(fielddump, "DEFAULT_FIELDS", ("fbm",))      # the run's other pictures are tested elsewhere
    figures, save = [], plots.save_figure
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, caption="": figures.append(fig) or
                        save(fig, path, caption))
    out = tmp_path / "run"
    assert cli.main(["run", str(scen), "--spacing-mm", "3.2", "--quiet", "--out", str(out),
                     "--set", "run.mineral=true"]) == 0
    png = out / "fields" / "treatment.png"
    assert "serum concentration of denosumab" in Image.open(png).info["Description"]
    # a picture process drew it from the snapshots the run kept: the same pixels as drawn here from the file
    again = plots.treatment_from_result(out / "result.nc", tmp_path / "again.png", "dmab (young, preset paper)")
    np.testing.assert_array_equal(np.asarray(Image.open(png)), np.asarray(Image.open(again)))
    res = results.open_result(out / "result.nc")
    serum = res.series("denosumab_serum_ng_per_mL", 0)
    assert serum[0] == 0.0 and serum.max() > 1000.0
    assert len(figures) == 1            # the redraw above: the run drew its own in a picture process
    drug, bone, change = figures[0].axes[:3]
    pk = treatments.course(scenarios.load_scenario(str(scen)).treatments, 240.0)
    np.testing.assert_array_equal(drug.lines[0].get_ydata(), pk.serum_ng_per_mL["denosumab"])   # the saw-tooth
    np.testing.assert_array_equal(drug.lines[1].get_ydata(), serum)                             # the snapshots
    area = res.series("bone_area_mm2", 0)
    np.testing.assert_allclose(bone.lines[0].get_ydata(), 100 * (area / area[0] - 1), rtol=1e-12)
    assert {ln.get_label() for ln in bone.lines} >= {"bone area", "vBMD (QCT-like)", "aBMD (DXA-like)"}
    fbm = [res.field("fbm", i, member=0) for i in (0, res.n_times - 1)]
    shown = np.ma.filled(change.images[0].get_array(), np.nan)
    np.testing.assert_array_equal(shown[np.isfinite(shown)], (fbm[1] - fbm[0])[np.isfinite(fbm[0])])
    # the viewer: the serum curve and the slider's time
    v = viewer.build_viewer(res, maps.new_figure(figsize=(12, 6.5), layout=None))
    np.testing.assert_array_equal(v["drug"].lines[0].get_ydata(), serum)
    v["slider"].set_val(2)
    assert v["drug"].lines[-1].get_xdata()[0] == res.times[2] / 365.0
    assert "RANKL_pM" in v["fields"] and "fbm_change" in v["fields"]
    # an untreated result has no treatment figure
    plain = tmp_path / "plain.nc"
    from taichi_bone.section import disk_section
    sec = disk_section(4, 1.0)
    with results.ResultWriter(plain, sec, n_members=1) as w:
        w.append(0.0, {"fbm": sec.nodes()[0][None]}, {"bone_area_mm2": np.ones(1)})
    with pytest.raises(BadInput, match="not a treated run"):
        plots.treatment_series_from_result(plain)


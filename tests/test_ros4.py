"""The adaptive Rosenbrock scheme ros4: Jacobian, linear algebra, accuracy against Radau, robustness at the
bounds, exact steady states (docs/model.md §11; Hairer & Wanner 1996, §IV.7)."""
import numpy as np
import pytest

from taichi_bone import cells, integrators, params, reference
from taichi_bone.errors import BadInput, UnstableStep
from taichi_bone.integrators import CellIntegrator, advance_numpy
from taichi_bone.kernels import cells as K
from taichi_bone.kernels import schemes as KS

PAPER = params.preset("paper")
CONSISTENT = params.preset("consistent")
YEAR = 365.0

ROWS = [cells.pack_parameters(PAPER, 2.954, 18.0, 0.5),
        cells.pack_parameters(CONSISTENT, 8.24, 1.07e4, 0.5),
        cells.pack_parameters(PAPER.with_values(bone={"dome": "power"}), 2.907, 18.0, 2.0)]


def _perturbed_states(prm, n=6, seed=0):
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.03, 0.97, n)
    return cells.steady_state(f, prm) * rng.uniform(0.7, 1.3, (n, 5)) * [1, 1, 1, 1, 0] + np.c_[np.zeros((n, 4)), f]


@pytest.mark.parametrize("row", range(len(ROWS)))
@pytest.mark.parametrize("mu", [-0.8, 0.0, 0.6])
def test_jacobian_matches_central_differences(row, mu):
    prm = ROWS[row]
    y = _perturbed_states(prm, seed=row)
    J = cells.jacobian(y, mu, prm)
    Jn = np.zeros_like(J)
    for j in range(5):
        h = 1e-6 * np.abs(y[:, j])
        yp, ym = y.copy(), y.copy()
        yp[:, j] += h
        ym[:, j] -= h
        Jn[:, :, j] = (cells.rhs(yp, mu, prm) - cells.rhs(ym, mu, prm)) / (2 * h[:, None])
    scale = np.abs(Jn).max(axis=(1, 2), keepdims=True)
    assert np.max(np.abs(J - Jn) / scale) < 1e-6


def test_kernel_jacobian_and_lu_solve_match_numpy():
    prm = np.stack(ROWS)
    ys, mus, mem = [], [], []
    for k, row in enumerate(ROWS):
        y = _perturbed_states(row, seed=10 + k)
        ys.append(y)
        mus.append(np.linspace(-0.8, 0.6, len(y)))
        mem.append(np.full(len(y), k, dtype=np.int32))
    y, mu, mem = np.concatenate(ys), np.concatenate(mus), np.concatenate(mem)
    Jk = np.zeros((len(y), 5, 5))
    K.jacobian_kernel(y, mu, mem, prm, Jk)
    Jn = cells.jacobian(y, mu, prm[mem])
    scale = np.abs(Jn).max(axis=(1, 2), keepdims=True)
    assert np.max(np.abs(Jk - Jn) / scale) < 1e-10
    # the in-kernel LU with partial pivoting solves general (also pivot-needing) systems
    rng = np.random.default_rng(3)
    G = rng.normal(size=(64, 5, 5))
    G[:8] = np.eye(5)[rng.permutation(5)]               # pure permutations: every pivot is off the diagonal
    G[8:16] = -Jn[:8] + np.eye(5) / (365.0 * KS.ROS_GAMMA)   # the matrices ros4 solves with a 1-year step
    b = rng.normal(size=(64, 5))
    x = np.zeros((64, 5))
    KS.lu5_kernel(G, b, x)
    ref = np.linalg.solve(G, b[..., None])[..., 0]
    assert np.max(np.abs(x - ref) / (np.abs(ref).max(axis=1, keepdims=True))) < 1e-10


CASES = {
    "paper PTH 5 y": (cells.pack_parameters(PAPER, PAPER.hormones.PTH_osteoporosis_pM, 0.0, 0.0), 0.0, 5 * YEAR),
    "paper disuse 6 mo": (cells.pack_parameters(PAPER, None, 18.0, 0.5), -0.96, 182.5),
    "consistent disuse 6 mo": (cells.pack_parameters(CONSISTENT, None, CONSISTENT.stimulus.kappa_micro_pM_per_day,
                                                     0.5), -0.96, 182.5),
}


@pytest.mark.parametrize("case", list(CASES))
def test_error_follows_the_tolerance(case):
    prm, mu, span = CASES[case]
    y0 = cells.steady_state(0.9, prm)
    dref = reference.reference_final(y0, prm, span, mu)[4] - y0[4]
    errs, steps = [], []
    for rtol in (1e-4, 1e-6, 1e-8):
        integ = CellIntegrator(prm, "ros4", rtol=rtol)
        y = integ.advance(y0[None], mu, 0, span, 0.25)
        errs.append(abs(y[0, 4] - y0[4] - dref) / abs(dref))
        steps.append(int(integ.last_steps[0, 0]))
    assert errs[0] < 1e-3 and errs[1] < 1e-5 and errs[2] < 1e-7, errs
    assert errs[2] < errs[1] < errs[0]
    # fourth order: 100x tighter tolerance costs about 100^(1/4) ≈ 3x the steps; < 1/4 of mprk22's substeps
    assert 1.5 < steps[1] / steps[0] < 6 and steps[1] < 0.25 * span / 0.25, steps


def test_default_scheme_is_ros4_and_more_accurate_than_mprk22():
    assert PAPER.numerics.scheme == "ros4" and PAPER.numerics.rtol == 1e-6
    prm, mu, span = CASES["paper PTH 5 y"]
    y0 = cells.steady_state(np.array([0.3, 0.9]), prm)
    ref = np.array([reference.reference_final(y, prm, span, mu) for y in y0])
    e_ros = np.abs(CellIntegrator(prm).advance(y0, mu, 0, span, 0.25)[:, 4] - ref[:, 4])
    e_mprk = np.abs(CellIntegrator(prm, "mprk22").advance(y0, mu, 0, span, 0.25)[:, 4] - ref[:, 4])
    assert np.all(e_ros < 0.01 * e_mprk), (e_ros, e_mprk)


def test_steady_states_in_the_unstable_bands_stay_exact():
    """Round-off must not seed the paper preset's unstable bands (fbm > 0.9805 and 0 < fbm < 1e-3)."""
    prm = cells.pack_parameters(PAPER)
    f0 = np.r_[np.linspace(0.9805, 0.999, 20), np.geomspace(1e-5, 9e-4, 10), 0.0, 1.0]
    y0 = cells.steady_state(f0, prm)
    ev = np.linalg.eigvals(cells.jacobian(y0[:20], 0.0, prm)).real.max(axis=1)
    assert np.all(ev[1:] > 0)                              # genuinely unstable fixed points
    integ = CellIntegrator(prm, "ros4")
    y = integ.advance(y0, 0.0, 0, 40 * YEAR, 0.25)
    assert np.array_equal(y, y0)
    assert integ.last_steps[:, 0].max() <= 12              # the step grows to the whole span


def test_bone_free_rve_with_leftover_cells_finishes():
    """fbm reaches 0 in the low band and formation may restart: the clipped dynamics must not stall."""
    prm = cells.pack_parameters(PAPER, PAPER.hormones.PTH_osteoporosis_pM, 20.0, 0.5)
    y0 = cells.steady_state(np.array([3e-4, 6e-4, 1e-3]), prm)
    integ = CellIntegrator(prm, "ros4")
    y = integ.advance(y0, 0.0, 0, YEAR, 0.25)
    assert np.all(y[:, 4] == 0.0) and np.all(y[:, 0] > 0)    # bone gone, osteoclast precursors left
    for mu in (0.03, -0.03, 0.0):
        z = integ.advance(y, mu, 0, 235.0, 0.25)
        assert np.all(np.isfinite(z)) and np.all(z[:, :4] >= 0) and np.all((z[:, 4] >= 0) & (z[:, 4] <= 1))
    zn = advance_numpy(y, 0.03, 0, prm, 235.0, 0.25, "ros4")
    np.testing.assert_allclose(zn, integ.advance(y, 0.03, 0, 235.0, 0.25), rtol=1e-6, atol=1e-15)


def test_bad_tolerance_and_exhausted_budget(monkeypatch):
    prm = ROWS[0]
    with pytest.raises(BadInput, match="rtol"):
        CellIntegrator(prm, "ros4", rtol=0.5)
    with pytest.raises(BadInput, match="rtol"):
        advance_numpy(cells.steady_state(np.array([0.5]), prm), 0.0, 0, prm, 1.0, 0.25, "ros4", rtol=-1.0)
    monkeypatch.setattr(integrators, "MAX_ADAPTIVE_STEPS", 3)
    y0 = cells.steady_state(np.array([0.5, 0.9]), prm)
    with pytest.raises(UnstableStep, match=r"ros4.*step budget \(3\)"):
        CellIntegrator(prm, "ros4").advance(y0, -0.5, 0, YEAR, 0.25)
    with pytest.raises(UnstableStep, match="step budget"):
        advance_numpy(y0, -0.5, 0, prm, YEAR, 0.25, "ros4")


def test_step_size_carries_over_between_launches():
    prm, mu, _ = CASES["paper PTH 5 y"]
    y0 = cells.steady_state(np.array([0.3, 0.6, 0.9]), prm)
    integ = CellIntegrator(prm, "ros4")
    fresh = 0
    y = y0.copy()
    for _ in range(4):
        y = integ.advance(y, mu, 0, YEAR, 0.25)
        fresh += int(integ.last_steps[:, 0].sum())
    h = np.full(3, 0.25)
    carried = 0
    z = y0.copy()
    for _ in range(4):
        z = integ.advance(z, mu, 0, YEAR, 0.25, hstep=h)
        carried += int(integ.last_steps[:, 0].sum())
    assert np.all(h > 1.0) and carried < fresh           # the reached step is kept: no ramp-up from 0.25 d
    np.testing.assert_allclose(z[:, 4], y[:, 4], rtol=1e-6)   # the same solution within the tolerance
    with pytest.raises(BadInput, match="hstep"):
        integ.advance(y0, mu, 0, YEAR, 0.25, hstep=np.zeros(3))


@pytest.mark.parametrize("scheme", ["ros4", "mprk22"])
def test_one_launch_through_several_output_times_equals_one_launch_each(scheme):
    """advance_segments (one launch per mechanics interval, states at every output time) is bit for bit the
    sequence of advance calls with the step size carried, including a zero-length span."""
    prm, mu, _ = CASES["paper disuse 6 mo"]
    y0 = cells.steady_state(np.array([0.002, 0.3, 0.6, 0.9, 0.99]), prm)
    spans = [30.0, 0.0, 91.3125, 365.25]
    integ = CellIntegrator(prm, scheme)
    h = np.full(5, 0.25)
    out = integ.advance_segments(y0, mu, 0, spans, 0.25, hstep=h)
    seg_steps = integ.last_segment_steps.copy()
    assert out.shape == (4, 5, 5) and integ.last_hsteps.shape == (4, 5)
    hs = np.full(5, 0.25)
    y = y0.copy()
    for s, span in enumerate(spans):
        y = integ.advance(y, mu, 0, span, 0.25, hstep=hs)
        assert np.array_equal(out[s], y), s
        assert np.array_equal(seg_steps[s], integ.last_steps), s
    assert np.array_equal(h, hs)
    assert seg_steps[1].sum() == 0                       # the empty span takes no step

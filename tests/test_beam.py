"""Tests of the generalised beam theory (docs/model.md §8) on the Taichi kernels and on its NumPy twin."""
import json

import numpy as np
import pytest

from taichi_bone import beam
from taichi_bone import micromechanics as mm
from taichi_bone.errors import BadInput
from taichi_bone.params import LoadParams, MicromechanicsParams, preset
from taichi_bone.section import Section

MICRO = MicromechanicsParams()
LOADS = LoadParams()
H = 0.8                      # grid spacing, mm
DA = H * H                   # area element, mm²
GPA_MM2_TO_N = 1e3           # 1 GPa · 1 mm² = 1e3 N


def _c1111(f):
    return float(mm.tabulate(np.array([f]), MICRO)["C1111_GPa"][0])


def _rectangle(ny, nz, y0=0.0, z0=0.0):
    yy, zz = np.meshgrid(y0 + H * np.arange(ny), z0 + H * np.arange(nz), indexing="ij")
    return yy.ravel(), zz.ravel()


def _annulus(R, r):
    g = H * np.arange(-int(R / H) - 1, int(R / H) + 2)
    yy, zz = np.meshgrid(g, g, indexing="ij")
    rr = np.hypot(yy, zz)
    m = (rr <= R) & (rr >= r)
    return yy[m], zz[m]


def _ellipse_section(a=14.5, b=13.5, inner=0.6, f_cortex=0.93, f_marrow=0.03, seed=None):
    """Synthetic test section (docs/model.md §8): ellipse with semi-axes a (y) × b (z), an elliptical marrow
    cavity ``inner``·(a, b) with fbm f_marrow, a cortex of fbm f_cortex; optional random fbm noise."""
    g = H * np.arange(-20, 21)
    yy, zz = np.meshgrid(g, g, indexing="ij")
    inside = (yy / a) ** 2 + (zz / b) ** 2 <= 1.0
    marrow = (yy / (inner * a)) ** 2 + (zz / (inner * b)) ** 2 < 1.0
    f = np.where(marrow, f_marrow, f_cortex)
    if seed is not None:
        f = np.clip(f + np.random.default_rng(seed).normal(0.0, 0.05, f.shape), 0.0, 1.0)
    return f[inside], yy[inside], zz[inside]


def _resultants(sol, y, z):
    """N = ∫σ dA, M_y = ∫zσ dA, M_z = −∫yσ dA about the NC (N, N·m), from the solution's stress field."""
    s = sol.sigma_xx_GPa * 1e9 * DA * 1e-6
    yc, zc = (y - sol.y_nc_mm) * 1e-3, (z - sol.z_nc_mm) * 1e-3
    return s.sum(), (zc * s).sum(), -(yc * s).sum()


# ----------------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("solver", [beam.solve_beam, beam.solve_beam_numpy])
def test_homogeneous_rectangle_closed_form(solver):
    ny, nz, y0, z0 = 21, 13, -3.0, 5.0
    y, z = _rectangle(ny, nz, y0, z0)
    f = np.full(y.size, 0.8)
    sol = solver(f, y, z, DA, MICRO, LOADS)
    E = _c1111(0.8) * 1e9                               # Pa
    h, dA = H * 1e-3, DA * 1e-6                         # m, m²
    assert sol.EA_N == pytest.approx(E * ny * nz * dA, rel=1e-13)
    assert sol.y_nc_mm == pytest.approx(y0 + H * (ny - 1) / 2, rel=1e-13)
    assert sol.z_nc_mm == pytest.approx(z0 + H * (nz - 1) / 2, rel=1e-13)
    # discrete second moments: Σ_i (i − (n−1)/2)² h² = h² n (n² − 1)/12
    assert sol.H_yy_Nm2 == pytest.approx(E * dA * nz * h * h * ny * (ny ** 2 - 1) / 12, rel=1e-12)
    assert sol.H_zz_Nm2 == pytest.approx(E * dA * ny * h * h * nz * (nz ** 2 - 1) / 12, rel=1e-12)
    assert abs(sol.H_yz_Nm2) < 1e-12 * sol.H_yy_Nm2
    assert sol.eps1 == pytest.approx(LOADS.axial_force_N / sol.EA_N, rel=1e-15)
    assert sol.kappa2_per_m == pytest.approx(LOADS.bending_moment_Nm / sol.H_zz_Nm2, rel=1e-10)
    assert abs(sol.kappa3_per_m) < 1e-10 * abs(sol.kappa2_per_m)
    np.testing.assert_allclose(sol.C1111_GPa, _c1111(0.8), rtol=1e-14)


def test_homogeneous_annulus_closed_form():
    R, r = 15.0, 9.0
    y, z = _annulus(R, r)
    f = np.full(y.size, 0.95)
    sol = beam.solve_beam(f, y, z, DA, MICRO, LOADS)
    E = _c1111(0.95) * 1e9
    dA = DA * 1e-6
    ym, zm = y * 1e-3, z * 1e-3
    assert sol.EA_N == pytest.approx(E * y.size * dA, rel=1e-13)
    assert abs(sol.y_nc_mm) < 1e-12 and abs(sol.z_nc_mm) < 1e-12       # symmetric about the origin
    assert sol.H_yy_Nm2 == pytest.approx(E * dA * (ym ** 2).sum(), rel=1e-12)
    assert sol.H_zz_Nm2 == pytest.approx(E * dA * (zm ** 2).sum(), rel=1e-12)
    assert sol.H_yy_Nm2 == pytest.approx(sol.H_zz_Nm2, rel=1e-12)     # 90° symmetry of the grid annulus
    assert abs(sol.H_yz_Nm2) < 1e-12 * sol.H_yy_Nm2
    # the discretised annulus approximates the continuous one: I = π (R⁴ − r⁴)/4, A = π (R² − r²)
    assert sol.EA_N == pytest.approx(E * np.pi * (R * R - r * r) * 1e-6, rel=0.02)
    assert sol.H_yy_Nm2 == pytest.approx(E * np.pi * (R ** 4 - r ** 4) / 4 * 1e-12, rel=0.03)


def test_off_centre_normal_force_centre():
    # two rectangles of different fbm side by side along y: NC from the modulus-weighted centroids
    ny, nz = 10, 8
    y1, z1 = _rectangle(ny, nz, 2.0, -1.0)
    y2, z2 = _rectangle(ny, nz, 2.0 + ny * H, -1.0)
    y, z = np.concatenate([y1, y2]), np.concatenate([z1, z2])
    f = np.concatenate([np.full(y1.size, 1.0), np.full(y2.size, 0.3)])
    sol = beam.solve_beam(f, y, z, DA, MICRO, LOADS)
    E1, E2 = _c1111(1.0), _c1111(0.3)
    yc1, yc2 = y1.mean(), y2.mean()
    assert sol.y_nc_mm == pytest.approx((E1 * yc1 + E2 * yc2) / (E1 + E2), rel=1e-12)
    assert sol.z_nc_mm == pytest.approx(z1.mean(), rel=1e-12)
    assert sol.y_nc_mm < 0.5 * (yc1 + yc2)                              # pulled towards the stiffer part
    # translating the section translates the NC and leaves the section constants unchanged
    moved = beam.solve_beam(f, y + 7.3, z - 4.1, DA, MICRO, LOADS)
    assert moved.y_nc_mm == pytest.approx(sol.y_nc_mm + 7.3, rel=1e-12)
    assert moved.z_nc_mm == pytest.approx(sol.z_nc_mm - 4.1, rel=1e-12)
    for k in ("EA_N", "H_yy_Nm2", "H_zz_Nm2", "eps1", "kappa2_per_m"):
        assert getattr(moved, k) == pytest.approx(getattr(sol, k), rel=1e-10), k
    np.testing.assert_allclose(moved.eps_xx, sol.eps_xx, rtol=1e-9, atol=1e-18)


# ----------------------------------------------------------------------------------- invariants


@pytest.mark.parametrize("angle", [0.0, 30.0, 90.0, 137.0, -60.0])
def test_resultants_reproduce_loads(angle):
    f, y, z = _ellipse_section(seed=3)
    loads = LoadParams(axial_force_N=-700.0, bending_moment_Nm=50.0, bending_angle_deg=angle)
    sol = beam.solve_beam(f, y, z, DA, MICRO, loads, load_factor=0.7)
    th = np.deg2rad(angle)
    assert (sol.N_N, sol.M_y_Nm, sol.M_z_Nm) == pytest.approx((-490.0, 35 * np.cos(th), 35 * np.sin(th)),
                                                               rel=1e-15, abs=1e-13)
    N, My, Mz = _resultants(sol, y, z)
    assert abs(N - sol.N_N) <= 1e-10 * abs(sol.N_N)
    assert abs(My - sol.M_y_Nm) <= 1e-10 * 35.0
    assert abs(Mz - sol.M_z_Nm) <= 1e-10 * 35.0
    # the noisy section is not symmetric: both curvatures and the cross moment matter
    assert abs(sol.H_yz_Nm2) > 1e-6 * sol.H_yy_Nm2


def test_physiological_sign_convention():
    f, y, z = _ellipse_section()
    sol = beam.solve_beam(f, y, z, DA, MICRO, LOADS)
    assert sol.eps1 < 0 and sol.kappa2_per_m > 0
    lateral, medial = z > 10.0, z < -10.0
    assert np.all(sol.eps_xx[lateral] > 0) and np.all(sol.eps_xx[medial] < 0)   # +z lateral in tension
    np.testing.assert_allclose(sol.psi_tissue_GPa, 0.5 * sol.C1111_GPa * sol.eps_xx ** 2, rtol=1e-14)
    np.testing.assert_allclose(sol.psi_micro_GPa, sol.W_micro_GPa * sol.eps_xx ** 2, rtol=1e-14)


def test_neutral_axis_rotates_with_bending_direction():
    y, z = _annulus(14.0, 8.0)
    f = np.full(y.size, 0.9)
    for angle in (0.0, 25.0, 90.0, 160.0):
        loads = LoadParams(bending_angle_deg=angle)
        sol = beam.solve_beam(f, y, z, DA, MICRO, loads)
        point, d = sol.neutral_axis()
        th = np.deg2rad(angle)
        # for a section with H_yy = H_zz and H_yz = 0 the neutral axis runs along m̂
        assert abs(d[0] * np.sin(th) - d[1] * np.cos(th)) < 1e-12
        assert np.hypot(*d) == pytest.approx(1.0, rel=1e-14)
        # the point lies on ε_xx = 0 and is offset from the NC perpendicular to m̂ (axial compression)
        yc, zc = (point - [sol.y_nc_mm, sol.z_nc_mm]) * 1e-3
        assert abs(sol.eps1 - sol.kappa3_per_m * yc + sol.kappa2_per_m * zc) < 1e-15
        assert abs(yc * np.cos(th) + zc * np.sin(th)) < 1e-12


def test_neutral_axis_general_section_and_no_bending():
    f, y, z = _ellipse_section(seed=5)
    sol = beam.solve_beam(f, y, z, DA, MICRO, LoadParams(bending_angle_deg=20.0))
    point, d = sol.neutral_axis()
    for s in (-30.0, 0.0, 30.0):   # every point of the returned line has ε_xx = 0
        q = (point + s * d - [sol.y_nc_mm, sol.z_nc_mm]) * 1e-3
        assert abs(sol.eps1 - sol.kappa3_per_m * q[0] + sol.kappa2_per_m * q[1]) < 1e-15
    axial = beam.solve_beam(f, y, z, DA, MICRO, LoadParams(bending_moment_Nm=0.0))
    assert axial.neutral_axis() is None
    np.testing.assert_allclose(axial.eps_xx, axial.eps1, rtol=1e-15)


def test_load_factor_scales_strain_and_energy():
    f, y, z = _ellipse_section(seed=7)
    full = beam.solve_beam(f, y, z, DA, MICRO, LOADS)
    micro_g = beam.solve_beam(f, y, z, DA, MICRO, LOADS, load_factor=0.2)
    np.testing.assert_allclose(micro_g.eps_xx, 0.2 * full.eps_xx, rtol=1e-13)
    np.testing.assert_allclose(micro_g.psi_micro_GPa, 0.04 * full.psi_micro_GPa, rtol=1e-12)
    assert micro_g.EA_N == full.EA_N


# ----------------------------------------------------------------------------------- kernels vs twin


def test_kernel_matches_numpy_twin_on_random_fields():
    rng = np.random.default_rng(11)
    for _trial in range(3):
        n = int(rng.integers(300, 2000))
        y = rng.uniform(-20.0, 25.0, n)
        z = rng.uniform(-15.0, 18.0, n)
        f = rng.uniform(0.0, 1.0, n)
        loads = LoadParams(axial_force_N=rng.uniform(-1000, 500), bending_moment_Nm=rng.uniform(0, 80),
                           bending_angle_deg=rng.uniform(-180, 180))
        a = beam.solve_beam(f, y, z, rng.uniform(0.1, 1.0), MICRO, loads, load_factor=rng.uniform(0.1, 1.0))
        area = a.EA_N / (a.C1111_GPa.sum() * 1e3)
        b = beam.solve_beam_numpy(f, y, z, area, MICRO, loads, load_factor=a.N_N / loads.axial_force_N)
        for k, v in a.to_json_dict().items():
            assert v == pytest.approx(b.to_json_dict()[k], rel=1e-12, abs=1e-12 * abs(a.y_nc_mm) + 1e-300), k
        for k in ("C1111_GPa", "W_micro_GPa", "eps_xx", "sigma_xx_GPa", "psi_tissue_GPa", "psi_micro_GPa"):
            x, w = getattr(a, k), getattr(b, k)
            np.testing.assert_allclose(x, w, rtol=1e-12, atol=1e-12 * np.abs(w).max(), err_msg=k)


def test_batch_equals_members_and_twin():
    rng = np.random.default_rng(2)
    f0, y, z = _ellipse_section(seed=1)
    F = np.clip(f0[None, :] + rng.normal(0, 0.02, (4, f0.size)), 0, 1)
    lf = np.array([1.0, 0.2, 0.5, 1.0])
    batch = beam.solve_beam_batch(F, y, z, DA, MICRO, LOADS, load_factor=lf)
    twin = beam.solve_beam_numpy(F, y, z, DA, MICRO, LOADS, load_factor=lf)
    assert len(batch) == 4 and batch.psi_micro_GPa.shape == (4, f0.size)
    for k in range(4):
        one = beam.solve_beam(F[k], y, z, DA, MICRO, LOADS, load_factor=lf[k])
        m = batch.member(k)
        assert m.to_json_dict() == one.to_json_dict()                       # bitwise: same chunking
        assert m.psi_micro_GPa.tobytes() == one.psi_micro_GPa.tobytes()
        np.testing.assert_allclose(twin.psi_micro_GPa[k], m.psi_micro_GPa, rtol=1e-11,
                                   atol=1e-12 * m.psi_micro_GPa.max())


# ----------------------------------------------------------------------------------- reproducibility


def test_reductions_bitwise_reproducible():
    rng = np.random.default_rng(4)
    n = 20_000                                               # many chunks
    y, z, f = rng.uniform(-15, 15, n), rng.uniform(-15, 15, n), rng.uniform(0, 1, n)
    ref = beam.solve_beam(f, y, z, DA, MICRO, LOADS)
    for _ in range(4):
        again = beam.solve_beam(f, y, z, DA, MICRO, LOADS)
        assert again.to_json_dict() == ref.to_json_dict()
        assert again.psi_tissue_GPa.tobytes() == ref.psi_tissue_GPa.tobytes()


def _on_cuda() -> bool:
    from taichi_bone import runtime
    return runtime.current().arch == "cuda"


def test_reduction_order_is_fixed_chunks():
    """The kernel sums each fixed chunk serially, then the chunks serially: emulate that order in Python."""
    from taichi_bone import runtime
    from taichi_bone.kernels import mechanics as km

    if runtime.current().arch != "cpu":
        pytest.skip("bitwise emulation assumes no FMA contraction (CPU backend)")
    rng = np.random.default_rng(9)
    n = 3 * km.CHUNK + 17
    E = rng.uniform(2e9, 3e10, (1, n))
    y, z = rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n)
    origin = np.array([[0.001, -0.002]])
    out = np.empty((1, km.N_MOMENTS))
    km.section_moments(E, np.stack([y, z]), origin, 6.4e-7, np.empty((1, km.n_chunks(n), km.N_MOMENTS)), out)
    total = [0.0] * km.N_MOMENTS
    for c in range(km.n_chunks(n)):
        s = [0.0] * km.N_MOMENTS
        for i in range(c * km.CHUNK, min((c + 1) * km.CHUNK, n)):
            e, yy, zz = float(E[0, i]), float(y[i]) - 0.001, float(z[i]) + 0.002
            for q, v in enumerate((e, e * yy, e * zz, e * yy * yy, e * zz * zz, e * yy * zz)):
                s[q] += v
        total = [t + v for t, v in zip(total, s)]
    assert out[0].tolist() == [t * 6.4e-7 for t in total]


# ----------------------------------------------------------------------------------- the synthetic section


def test_synthetic_section_matches_the_documented_values():
    """docs/model.md §8 quotes EA = 1.113e7 N, ε₁ = −6.29e-5, κ₂ = 0.0764 /m, ε_xx ∈ [−1.07, 0.95]e-3,
    max Ψ_tissue = 1.49e-5 GPa and max Ψ_micro = 1.54e-5 GPa for an ellipse of semi-axes 14.5 × 13.5 mm,
    cortex fbm 0.93, 0.8 mm grid (960 nodes). The endosteal contour is not given; here it is an ellipse
    at 0.6 of the periosteal one with marrow fbm 0.03 (953 nodes), so the tolerance is loose (10 %)."""
    f, y, z = _ellipse_section()
    sol = beam.solve_beam(f, y, z, DA, MICRO, LOADS)
    assert 900 < f.size < 1000
    assert sol.EA_N == pytest.approx(1.113e7, rel=0.10)
    assert sol.eps1 == pytest.approx(-6.29e-5, rel=0.10)
    assert sol.kappa2_per_m == pytest.approx(0.0764, rel=0.10)
    assert abs(sol.kappa3_per_m) < 1e-12
    assert sol.eps_xx.min() == pytest.approx(-1.07e-3, rel=0.10)
    assert sol.eps_xx.max() == pytest.approx(0.95e-3, rel=0.10)
    assert sol.psi_tissue_GPa.max() == pytest.approx(1.49e-5, rel=0.10)
    assert sol.psi_micro_GPa.max() == pytest.approx(1.54e-5, rel=0.10)


def test_solve_section_and_json():
    f, y, z = _ellipse_section(seed=2)
    g = H * np.arange(-20, 21)
    yy, zz = np.meshgrid(g, g, indexing="ij")
    grid = np.full(yy.shape, np.nan)
    inside = (yy / 14.5) ** 2 + (zz / 13.5) ** 2 <= 1.0
    grid[inside] = f
    section = Section(fbm=grid, spacing_mm=H, y0_mm=g[0], z0_mm=g[0])
    params = preset("paper")
    sol = beam.solve_section(section, params, load_factor=0.2)
    ref = beam.solve_beam(f, y, z, DA, params.micro, params.loads, load_factor=0.2)
    for k, v in sol.to_json_dict().items():   # Section coordinates y0 + i·h round differently from h·(i − 20)
        assert v == pytest.approx(ref.to_json_dict()[k], rel=1e-12, abs=1e-15), k
    d = json.loads(json.dumps(sol.to_json_dict()))
    assert set(d) == {"EA_N", "y_nc_mm", "z_nc_mm", "H_yy_Nm2", "H_zz_Nm2", "H_yz_Nm2", "eps1", "kappa2_per_m",
                      "kappa3_per_m", "N_N", "M_y_Nm", "M_z_Nm"}
    assert section.scatter(sol.psi_micro_GPa).shape == grid.shape


# ----------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("solver", [beam.solve_beam, beam.solve_beam_numpy])
def test_bad_inputs_raise(solver):
    y, z = _rectangle(5, 4)
    f = np.full(y.size, 0.5)

    def call(f=f, y=y, z=z, area=DA, **kw):
        return solver(f, y, z, area, MICRO, LOADS, **kw)

    bad = f.copy()
    bad[3] = np.nan
    cases = [
        {"f": bad},                                          # NaN node value
        {"y": np.where(np.arange(y.size) == 2, np.nan, y)},  # NaN coordinate
        {"f": f * 100},                                      # fbm in percent
        {"f": f - 0.7},                                      # fbm < 0
        {"f": f[:0], "y": y[:0], "z": z[:0]},                # empty section
        {"f": f[:-1]},                                       # mismatched lengths
        {"y": y.reshape(4, 5)},                              # non-1-D coordinates
        {"area": 0.0},
        {"area": np.nan},
        {"f": f[:1], "y": y[:1], "z": z[:1]},                # one node: no bending stiffness
        {"f": f[:5], "y": np.arange(5.0), "z": 2 * np.arange(5.0)},  # nodes on one line
        {"f": np.array(["a"] * y.size)},
        {"load_factor": np.nan},
    ]
    if solver is beam.solve_beam:
        cases.append({"f": f.reshape(4, 5)})                 # 2-D fbm to the single-section solver
    for case in cases:
        with pytest.raises(BadInput):
            call(**case)
    with pytest.raises(BadInput):
        beam.solve_beam_batch(np.full((2, y.size), 0.5), y, z, DA, MICRO, LOADS, load_factor=[1.0, 0.2, 0.3])
    # a valid call passes
    assert call().EA_N > 0


def test_beam_solver_reuses_buffers_without_aliasing_its_results():
    """BeamSolver keeps its kernel buffers between solves: every result owns its arrays, and a repeated solve gives
    the first result bit for bit."""
    f0, y, z = _ellipse_section(seed=3)
    solver = beam.BeamSolver(y, z, DA, MICRO, LOADS)
    a = solver.solve(f0[None, :], 1.0)
    a_psi, a_N = a.psi_micro_GPa.copy(), a.N_N.copy()
    b = solver.solve(np.clip(f0 * 0.9, 0, 1)[None, :], 0.2)
    c = solver.solve(f0[None, :], 1.0)
    assert a.psi_micro_GPa.tobytes() == a_psi.tobytes() and a.N_N.tobytes() == a_N.tobytes()   # not overwritten
    assert b.N_N[0] == pytest.approx(0.2 * a.N_N[0], rel=1e-15)
    assert c.member(0).to_json_dict() == a.member(0).to_json_dict()
    assert c.psi_micro_GPa.tobytes() == a.psi_micro_GPa.tobytes()
    one = beam.solve_beam(f0, y, z, DA, MICRO, LOADS)
    assert one.to_json_dict() == a.member(0).to_json_dict()
    with pytest.raises(BadInput, match="fbm must lie in"):
        solver.solve(np.full((1, y.size), 1.5))
    with pytest.raises(BadInput, match="same number of nodes"):
        solver.solve(np.full((1, y.size + 1), 0.5))
    with pytest.raises(BadInput, match="takes 1 fbm"):
        solver.solve(np.full((2, y.size), 0.5))

"""Tests of the Mori-Tanaka micromechanics (docs/model.md §7) and of its Taichi kernel twin."""
import dataclasses

import numpy as np
import pytest

from taichi_bone import micromechanics as mm
from taichi_bone.params import MicromechanicsParams

P0 = MicromechanicsParams()

# docs/model.md §7 table: fbm -> C1111, C1122, C1133, (A2211, A3311), C1111 with the printed shear order,
# Ψ_micro/Ψ_tissue
SPEC_TABLE = [
    (0.00, 2.3000, 2.3000, 2.3000, -0.21439, -0.21348, 2.3000, None),
    (0.05, 3.4286, 2.4564, 2.4511, -0.21065, -0.20938, 3.4358, 6.432),
    (0.30, 9.1938, 3.4287, 3.3858, -0.18729, -0.18410, 9.2393, 2.449),
    (0.60, 16.5516, 5.2833, 5.1456, -0.14226, -0.13699, 16.6403, 1.425),
    (0.90, 25.0173, 8.8946, 8.4927, -0.05297, -0.04911, 25.0864, 1.054),
    (0.95, 26.6531, 9.8572, 9.3685, -0.02883, -0.02647, 26.6956, None),
    (1.00, 28.4000, 11.0000, 10.4000, 0.0, 0.0, 28.4000, 1.000),
]


def _iso(E, nu):
    return mm.isotropic_stiffness(E / (3 * (1 - 2 * nu)), E / (2 * (1 + nu)))


def test_mandel_round_trip():
    c = mm.bone_matrix_stiffness(P0)
    np.testing.assert_array_equal(mm.tensor_to_mandel(mm.mandel_to_tensor(c)), c)
    t = mm.mandel_to_tensor(c)
    assert t[1, 2, 1, 2] == pytest.approx(9.3 / 2)      # Mandel shear entry = 2 C_2323
    assert t[0, 1, 0, 1] == pytest.approx(12.9 / 2)


@pytest.mark.parametrize("nu", [0.0, 0.2, 0.3, 0.45])
def test_hill_isotropic_equals_closed_form_eshelby(nu):
    c = _iso(7.0, nu)
    S = mm.hill_tensor_cylinder(c, 64) @ c
    np.testing.assert_allclose(S, mm.eshelby_cylinder_isotropic(nu), rtol=0, atol=1e-12)


def test_hill_tensor_values_and_structure():
    P = mm.hill_tensor(P0)
    # docs/model.md §7, recommended c_bm (1/GPa)
    expect = {(1, 1): 0.04369, (2, 2): 0.04833, (1, 2): -0.02046, (3, 3): 0.06651, (4, 4): 0.04223, (5, 5): 0.03987}
    for (i, j), v in expect.items():
        assert P[i, j] == pytest.approx(v, abs=6e-6)
    assert np.all(P[0] == 0.0) and np.all(P[:, 0] == 0.0)
    np.testing.assert_allclose(P, P.T, atol=1e-16)
    # block diagonal: normal block + diagonal shear
    off = P.copy()
    off[:3, :3] = 0.0
    off[[3, 4, 5], [3, 4, 5]] = 0.0
    assert np.abs(off).max() < 1e-15
    # spectral accuracy of the uniform rule
    c = mm.bone_matrix_stiffness(P0)
    np.testing.assert_allclose(mm.hill_tensor_cylinder(c, 50), mm.hill_tensor_cylinder(c, 2000), atol=1e-15)


def test_hill_tensor_cached_and_read_only():
    assert mm.hill_tensor(P0) is mm.hill_tensor(MicromechanicsParams())
    with pytest.raises(ValueError):
        mm.hill_tensor(P0)[1, 1] = 0.0
    other = dataclasses.replace(P0, c2222_GPa=25.0)
    assert not np.array_equal(mm.hill_tensor(other), mm.hill_tensor(P0))


def test_limits_and_concentration_identity():
    f = np.linspace(0.0, 1.0, 41)
    C, A_bm, A_vas = mm.mori_tanaka(f, P0)
    assert C.shape == A_bm.shape == A_vas.shape == (41, 6, 6)
    np.testing.assert_allclose(C[-1], mm.bone_matrix_stiffness(P0), rtol=0, atol=1e-13)
    np.testing.assert_allclose(C[0], mm.water_stiffness(P0), rtol=0, atol=1e-13)
    ident = f[:, None, None] * A_bm + (1 - f)[:, None, None] * A_vas
    np.testing.assert_allclose(ident, np.broadcast_to(np.eye(6), ident.shape), rtol=0, atol=1e-14)
    np.testing.assert_allclose(C, np.swapaxes(C, -1, -2), rtol=0, atol=1e-13)
    # axial strain is transmitted unchanged by cylinders along x
    np.testing.assert_allclose(A_bm[:, 0, 0], 1.0, atol=1e-14)
    # stiffness grows with fbm
    assert np.all(np.diff(C[:, 0, 0]) > 0)


def test_vectorised_shapes():
    f = np.array([[0.1, 0.5, 0.9], [0.2, 0.3, 0.4]])
    C, _, _ = mm.mori_tanaka(f, P0)
    assert C.shape == (2, 3, 6, 6)
    C11, _, _ = mm.mori_tanaka(0.5, P0)
    assert C11.shape == (6, 6) and C11[0, 0] == pytest.approx(C[0, 1, 0, 0], rel=1e-15)
    tab = mm.tabulate(f, P0)
    assert set(tab) == {"C1111_GPa", "C1122_GPa", "C1133_GPa", "W_micro_GPa"}
    assert all(v.shape == (2, 3) for v in tab.values())
    np.testing.assert_allclose(mm.W_micro(f, P0), tab["W_micro_GPa"], rtol=1e-15)


def test_documented_table_reproduced():
    f = np.array([row[0] for row in SPEC_TABLE])
    tab = mm.tabulate(f, P0)
    _, A_bm, _ = mm.mori_tanaka(f, P0)
    for i, (fb, c11, c12, c13, a2, a3, _, ratio) in enumerate(SPEC_TABLE):
        assert tab["C1111_GPa"][i] == pytest.approx(c11, rel=1e-4), fb
        assert tab["C1122_GPa"][i] == pytest.approx(c12, rel=1e-4), fb
        assert tab["C1133_GPa"][i] == pytest.approx(c13, rel=1e-4), fb
        assert A_bm[i, 0, 0] == pytest.approx(1.0, rel=1e-12)
        # A is quoted to 5 decimals: 1e-4 relative, or half a unit of the last printed digit (small entries)
        assert A_bm[i, 1, 0] == pytest.approx(a2, rel=1e-4, abs=5e-6), fb
        assert A_bm[i, 2, 0] == pytest.approx(a3, rel=1e-4, abs=5e-6), fb
        assert np.abs(A_bm[i, 3:, 0]).max() < 1e-14   # shear entries vanish (to round-off)
        if ratio is not None:   # Ψ_micro/Ψ_tissue = W ε² / (½ C1111 ε²), quoted to 3 decimals
            assert 2 * tab["W_micro_GPa"][i] / tab["C1111_GPa"][i] == pytest.approx(ratio, abs=6e-4), fb


def test_printed_shear_order_variant():
    p = dataclasses.replace(P0, mandel_shear_23_GPa=12.9, mandel_shear_12_GPa=9.3)
    f = np.array([row[0] for row in SPEC_TABLE])
    c11 = mm.tabulate(f, p)["C1111_GPa"]
    np.testing.assert_allclose(c11, [row[6] for row in SPEC_TABLE], rtol=1e-4)


def test_homogenise_kernel_matches_numpy():
    from taichi_bone.kernels import mechanics as km

    rng = np.random.default_rng(1)
    f = rng.uniform(0.0, 1.0, size=(3, 700))
    f[0, :4] = [0.0, 1.0, 1e-12, 1 - 1e-12]
    out = np.empty((4,) + f.shape)
    for p in (P0, dataclasses.replace(P0, c3333_GPa=21.0, mandel_shear_23_GPa=7.0, bulk_water_GPa=2.0)):
        km.homogenise(f, mm.normal_blocks(p), out)
        tab = mm.tabulate(f, p)
        for q, key in enumerate(("C1111_GPa", "C1122_GPa", "C1133_GPa", "W_micro_GPa")):
            np.testing.assert_allclose(out[q], tab[key], rtol=1e-12, atol=0, err_msg=key)

"""Turnover dome χ_BV(fbm): coefficients computed from the constraints (docs/model.md §5.1, §5.2, §5.4, §14.1)."""
import numpy as np
import pytest

from taichi_bone import turnover
from taichi_bone.errors import BadInput
from taichi_bone.params import BoneParams


def test_beta_dome_coefficients_match_spec():
    A, a, b = turnover.beta_dome_coefficients(BoneParams())
    assert A == pytest.approx(2.027012e-4, rel=2e-6)
    assert a == pytest.approx(0.172389, rel=2e-6)
    assert b == pytest.approx(0.320151, rel=2e-6)


def test_beta_dome_satisfies_constraints():
    bone = BoneParams()
    assert turnover.chi_BV(0.20, bone) == pytest.approx(1.43e-4, rel=1e-12)
    assert turnover.chi_BV(0.95, bone) == pytest.approx(0.77e-4, rel=1e-12)
    assert turnover.chi_BV(0.0, bone) == 0.0 and turnover.chi_BV(1.0, bone) == 0.0
    f = np.linspace(1e-6, 1 - 1e-6, 200001)
    chi = turnover.chi_BV(f, bone)
    assert np.all(chi > 0)
    assert f[np.argmax(chi)] == pytest.approx(0.35, abs=1e-5)
    assert chi.max() == pytest.approx(1.4735e-4, rel=1e-4)
    assert np.count_nonzero(np.diff(np.sign(np.diff(chi)))) == 1  # unimodal


def test_beta_dome_table_of_spec():
    f = [0.01, 0.05, 0.10, 0.20, 0.30, 0.35, 0.50, 0.60, 0.70, 0.80, 0.90, 0.95, 0.98, 0.99]
    expect = [0.913, 1.190, 1.318, 1.430, 1.469, 1.474, 1.441, 1.384, 1.296, 1.165, 0.952, 0.770, 0.577, 0.463]
    np.testing.assert_allclose(turnover.chi_BV(np.array(f)) * 1e4, expect, atol=6e-4)


def test_coefficients_follow_the_constraints():
    """Moving a constraint moves the coefficients: they are computed, not typed in."""
    bone = BoneParams(fbm_peak=0.4)
    _A, a, b = turnover.beta_dome_coefficients(bone)
    assert a / (a + b) == pytest.approx(0.4, rel=1e-12)
    assert turnover.chi_BV(0.95, bone) == pytest.approx(0.77e-4, rel=1e-12)


def test_power_dome():
    bone = BoneParams(dome="power")
    chi_max, q = turnover.power_dome_coefficients(bone)
    assert chi_max == pytest.approx(1.552184e-4, rel=1e-6)
    assert q == pytest.approx(8.562036, rel=1e-6)
    assert turnover.chi_BV(0.20, bone) == pytest.approx(1.43e-4, rel=1e-12)
    assert turnover.chi_BV(0.95, bone) == pytest.approx(0.77e-4, rel=1e-12)
    assert turnover.chi_BV(0.35, bone) == pytest.approx(chi_max, rel=1e-14)
    h = 1e-6
    slope0 = turnover.chi_BV(h, bone) / h
    slope1 = -turnover.chi_BV(1 - h, bone) / h
    assert slope0 == pytest.approx(1.33e-3, rel=3e-3)
    assert slope1 == pytest.approx(-2.04e-3, rel=3e-3)
    assert turnover.dome_coefficients(bone).code == 1


def test_bad_constraints_raise():
    with pytest.raises(BadInput, match="fbm_peak"):
        turnover.beta_dome_coefficients(BoneParams(fbm_peak=0.1))

"""Geometric feedback: the turnover dome χ_BV(fbm) (paper §2.3, Fig. 4a; docs/model.md §5.1, §5.2, §5.4).

The paper gives χ_BV only as a figure, with the constraints χ(0) = χ(1) = 0, χ(0.20) = 1.43e-4 /day,
χ(0.95) = 0.77e-4 /day (Parfitt) and a maximum at fbm = 0.35. Two domes satisfy them:

* ``beta`` (recommended, docs/model.md §5.2): ``χ(f) = A f^a (1 − f)^b``; the constraints fix A, a, b uniquely.
* ``power`` (docs/model.md §5.4): a C² piecewise "power dome", cubic below the peak and ``1 − x^q`` above it;
  unstable with the ``paper`` preset near fbm = 0.95 (docs/model.md §5.4, §11).

The coefficients are **computed** from :class:`~taichi_bone.params.BoneParams` (the constraint points), never
typed in; the values of docs/model.md §5.2 (A = 2.027012e-4, a = 0.172389, b = 0.320151) are test targets only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import libm
from .errors import BadInput
from .params import BoneParams

DOME_KINDS = ("beta", "power")  # the integer code of a dome is its index here (used by the kernels)


@dataclass(frozen=True)
class DomeCoefficients:
    """Coefficients of one turnover dome; all derived from :class:`BoneParams`.

    Attributes:
        kind: ``"beta"`` or ``"power"``.
        A_per_day, a, b: beta dome ``A f^a (1−f)^b`` (zero for the power dome).
        chi_max_per_day, q, f_peak: power dome (zero ``chi_max``/``q`` for the beta dome; ``f_peak`` always set).
    """

    kind: str
    A_per_day: float
    a: float
    b: float
    chi_max_per_day: float
    q: float
    f_peak: float

    @property
    def code(self) -> int:
        """Integer code of the dome kind (index in :data:`DOME_KINDS`)."""
        return DOME_KINDS.index(self.kind)


def _check_points(bone: BoneParams) -> tuple[float, float, float, float, float]:
    f1, c1 = bone.fbm_trabecular, bone.chi_trabecular_per_day
    f2, c2 = bone.fbm_cortical, bone.chi_cortical_per_day
    fp = bone.fbm_peak
    if not (f1 < fp < f2 < 1.0):
        raise BadInput(f"turnover constraints need fbm_trabecular < fbm_peak < fbm_cortical < 1 "
                       f"(got {f1}, {fp}, {f2}); reorder the BoneParams constraint points.")
    return f1, c1, f2, c2, fp


def beta_dome_coefficients(bone: BoneParams) -> tuple[float, float, float]:
    """A, a, b of the beta dome through the two Parfitt points with its maximum at ``fbm_peak`` (docs/model.md §5.2).

    The maximum of ``f^a (1−f)^b`` is at ``a/(a+b) = f_p``, so ``b = a (1−f_p)/f_p``; the ratio
    ``χ(f1)/χ(f2)`` then fixes ``a``, and ``χ(f1)`` fixes ``A``.

    Returns:
        ``(A [1/day], a [-], b [-])``.
    """
    f1, c1, f2, c2, fp = _check_points(bone)
    r = (1.0 - fp) / fp
    a = math.log(c1 / c2) / (math.log(f1 / f2) + r * math.log((1.0 - f1) / (1.0 - f2)))
    if not (a > 0.0):
        raise BadInput(f"the beta turnover dome has no positive exponent for these constraints (a = {a:.4g}); "
                       "choose chi_trabecular/chi_cortical consistent with a dome peaking at fbm_peak.")
    b = a * r
    A = c1 / (f1 ** a * (1.0 - f1) ** b)
    return A, a, b


def power_dome_coefficients(bone: BoneParams) -> tuple[float, float]:
    """χ_max and q of the piecewise power dome (docs/model.md §5.4).

    ``χ = χ_max [1 − (1 − f/f_p)^3]`` for ``f ≤ f_p`` and ``χ_max [1 − ((f − f_p)/(1 − f_p))^q]`` above;
    χ(f1) fixes χ_max (f1 < f_p) and χ(f2) fixes q (f2 > f_p).

    Returns:
        ``(χ_max [1/day], q [-])``.
    """
    f1, c1, f2, c2, fp = _check_points(bone)
    chi_max = c1 / (1.0 - (1.0 - f1 / fp) ** 3)
    if not (c2 < chi_max):
        raise BadInput(f"the power dome needs chi_cortical < chi_max = {chi_max:.4g} /day; "
                       "lower chi_cortical_per_day or raise chi_trabecular_per_day.")
    q = math.log(1.0 - c2 / chi_max) / math.log((f2 - fp) / (1.0 - fp))
    return chi_max, q


def dome_coefficients(bone: BoneParams) -> DomeCoefficients:
    """The coefficients of the dome selected by ``bone.dome``."""
    if bone.dome == "beta":
        A, a, b = beta_dome_coefficients(bone)
        return DomeCoefficients("beta", A, a, b, 0.0, 0.0, bone.fbm_peak)
    chi_max, q = power_dome_coefficients(bone)
    return DomeCoefficients("power", 0.0, 0.0, 0.0, chi_max, q, bone.fbm_peak)


def chi_dome(fbm, code, A, a, b, chi_max, q, f_peak) -> np.ndarray:
    """χ_BV(fbm) [1/day] from raw dome coefficients; every argument broadcasts (NumPy twin of the kernels'
    ``chi_dome``). fbm is clipped to [0, 1] and χ(0) = χ(1) = 0.

    Args:
        fbm: bone volume fraction, any shape.
        code: dome code (0 beta, 1 power; :data:`DOME_KINDS`).
        A, a, b: beta-dome coefficients; chi_max, q, f_peak: power-dome coefficients.
    """
    f = np.clip(np.asarray(fbm, dtype=np.float64), 0.0, 1.0)
    f, code, A, a, b, chi_max, q, f_peak = np.broadcast_arrays(f, code, A, a, b, chi_max, q, f_peak)
    inside = (f > 0.0) & (f < 1.0)
    chi = np.zeros(f.shape)
    # each dome is evaluated only where it applies (the C library's scalar functions cost per element)
    beta, rise = inside & (code == 0), inside & (code != 0) & (f <= f_peak)
    fall = inside & (code != 0) & (f > f_peak)
    fb = f[beta]
    # docs/model.md §5.2: χ = A f^a (1−f)^b, evaluated as exp(a ln f + b ln(1−f))
    chi[beta] = A[beta] * libm.exp(a[beta] * libm.log(fb) + b[beta] * libm.log1p(-fb))
    # docs/model.md §5.4: cubic rise to the peak, 1 − x^q fall to 1
    chi[rise] = chi_max[rise] * (1.0 - libm.power(1.0 - f[rise] / f_peak[rise], 3.0))
    chi[fall] = chi_max[fall] * (1.0 - libm.power((f[fall] - f_peak[fall]) / (1.0 - f_peak[fall]), q[fall]))
    return chi


def chi_from_coefficients(fbm, c: DomeCoefficients) -> np.ndarray:
    """χ_BV(fbm) [1/day] for given coefficients (see :func:`chi_dome`)."""
    return chi_dome(fbm, c.code, c.A_per_day, c.a, c.b, c.chi_max_per_day, c.q, c.f_peak)


def chi_BV(fbm, bone: BoneParams | None = None) -> np.ndarray:
    """The turnover rate χ_BV(fbm) [1/day] of the dome selected by ``bone.dome`` (docs/model.md §5).

    Args:
        fbm: bone volume fraction in [0, 1] (clipped), any shape.
        bone: bone parameters (default: ``BoneParams()``).

    Returns:
        χ_BV with the shape of ``fbm``.
    """
    return chi_from_coefficients(fbm, dome_coefficients(bone if bone is not None else BoneParams()))

"""Parameters of the synthetic femur-midshaft microradiograph (docs/scans.md §4.0).

One frozen dataclass holds every number of the preset table of docs/scans.md §4.0; the two bundled presets
``young`` (21 y, the paper's input, P §2.5) and ``elderly`` (≈ 89 y, cf. P Fig. 5d) are named
values of it. Lengths are in mm unless the field name says ``um`` (µm).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from taichi_bone.errors import BadInput

GENERATOR_VERSION = "1.0"

#: Allowed pixel sizes for generation (µm), docs/scans.md §6.2.
PIXEL_UM_RANGE = (5.0, 40.0)


@dataclass(frozen=True)
class ScanParams:
    """All parameters of one synthetic section (docs/scans.md §4.0, §4.1).

    Attributes are named after the symbols of docs/scans.md §4.0; ``*_um`` fields are in µm, all other lengths
    in mm and all porosities / fractions dimensionless in [0, 1].
    """

    name: str = "young"
    seed: int = 1
    fov_mm: float = 34.0
    a_ml: float = 13.5                      # periosteal semi-axis along y (mediolateral)
    b_ap: float = 13.0                      # periosteal semi-axis along z (anteroposterior)
    harmonic_std: float = 0.25              # A_k ~ N(0, (harmonic_std/sqrt k)^2), k = 2..5
    a3_tri: float = 0.35                    # fixed trigonal term
    h_la: float = 2.5                       # linea aspera height
    sigma_la: float = 0.17                  # linea aspera angular width (rad)
    a_m: float = 7.5                        # endosteal semi-axis along y
    b_m: float = 7.0                        # endosteal semi-axis along z
    endo_offset: float = 0.5                # endosteal centre offset towards +z (anterior)
    endo_harmonic_std: float = 0.35         # B_k ~ N(0, (endo_harmonic_std/sqrt k)^2), k = 2..4
    knots_s: tuple = (0.0, 0.03, 0.5, 0.85, 1.0)
    knots_p: tuple = (0.01, 0.03, 0.04, 0.06, 0.10)
    a_post: float = 0.15
    a_al: float = 0.10
    w_m: float = 0.4                        # marrow margin
    d_med_um: tuple = (36.0, 48.0)          # canal median diameter at s = 0 and s = 1
    sigma_ln: float = 0.45                  # log-normal spread of the canal radius
    d_clip_um: tuple = (12.0, 160.0)
    p_cap: float = 0.11
    r_min: float = 0.11                     # Poisson-disk site spacing
    f_vk: float = 0.02
    f_rc: float = 0.02
    field_sigmas: tuple = (0.06, 0.18)      # scales of G
    field_weights: tuple = (0.6, 0.4)
    band_sigma: float = 0.18                # scale of G2
    selector_sigma: float = 0.3             # scale of S
    psf_fwhm_um: float = 10.0
    noise_sigma: float = 0.06
    background_grey: float = 0.08
    mirror: bool = False                    # True: the other side (y -> -y), docs/scans.md §2

    def __post_init__(self):
        def need(cond, msg):
            if not cond:
                raise BadInput(msg)

        need(isinstance(self.seed, (int, np.integer)) and self.seed >= 0,
             f"seed must be a non-negative integer, got {self.seed!r}")
        for nm in ("fov_mm", "a_ml", "b_ap", "a_m", "b_m", "w_m", "r_min", "sigma_la", "sigma_ln"):
            v = getattr(self, nm)
            need(np.isfinite(v) and v > 0, f"scan parameter {nm} must be positive, got {v!r}")
        need(self.a_m < self.a_ml and self.b_m < self.b_ap,
             f"endosteal semi-axes ({self.a_m}, {self.b_m}) must be smaller than the periosteal ones "
             f"({self.a_ml}, {self.b_ap}); shrink a_m / b_m")
        need(max(self.a_ml, self.b_ap + self.h_la) + 0.5 < self.fov_mm / 2,
             f"the section (semi-axes {self.a_ml}, {self.b_ap} mm plus a {self.h_la} mm ridge) does not fit the "
             f"{self.fov_mm} mm field of view; enlarge fov_mm")
        s, p = np.asarray(self.knots_s, float), np.asarray(self.knots_p, float)
        need(s.shape == p.shape and s.size >= 2, "porosity knots need matching s and P lists of length >= 2")
        need(s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) > 0),
             f"porosity knots must be strictly increasing in s from 0 to 1, got {tuple(s)}; sort them")
        for nm in ("a_post", "a_al", "p_cap", "f_vk", "f_rc", "noise_sigma", "background_grey"):
            v = getattr(self, nm)
            need(0.0 <= v <= 1.0, f"scan parameter {nm} is a fraction and must lie in [0, 1], got {v!r}")
        need(np.all((p >= 0) & (p <= 1)), f"porosity knot values must lie in [0, 1], got {tuple(p)}; "
             "give fractions, not percent")
        need(self.f_vk + self.f_rc <= 1.0, "f_vk + f_rc must not exceed 1")
        lo, hi = self.d_clip_um
        need(0 < lo < hi, f"canal diameter clip must be 0 < low < high, got {self.d_clip_um}")
        need(all(lo <= d <= hi for d in self.d_med_um),
             f"canal median diameters {self.d_med_um} must lie inside the clip range {self.d_clip_um}")
        need(len(self.field_sigmas) == len(self.field_weights) and all(v > 0 for v in self.field_sigmas),
             "field_sigmas and field_weights must have equal length and positive scales")


_PRESETS = {
    "young": ScanParams(),
    "elderly": ScanParams(
        name="elderly", seed=2, a_ml=14.0, b_ap=13.6, h_la=2.0, a_m=10.2, b_m=9.8, endo_offset=0.3,
        endo_harmonic_std=0.6, knots_s=(0.0, 0.03, 0.35, 0.55, 0.8, 1.0),
        knots_p=(0.02, 0.05, 0.08, 0.14, 0.35, 0.60), a_post=0.45, a_al=0.30, w_m=2.0,
        d_med_um=(45.0, 80.0), sigma_ln=0.55, f_rc=0.06),
}

PRESETS = tuple(_PRESETS)


def scan_preset(name: str, seed: int | None = None, **overrides) -> ScanParams:
    """The named preset (``'young'`` or ``'elderly'``), optionally with another seed or fields."""
    if name not in _PRESETS:
        raise BadInput(f"unknown scan preset {name!r}; choose one of {', '.join(PRESETS)}")
    p = _PRESETS[name]
    if seed is not None:
        overrides["seed"] = seed
    return replace(p, **overrides) if overrides else p


"""Model parameters as frozen dataclasses, one per sub-model, and the two named presets.

Every field carries its unit in its name, and in its metadata the paper symbol, the source tag of
docs/model.md (``[P]`` paper, ``[E]`` earlier paper, ``[D]`` derived, ``[A]`` assumption, ``[I]``
inferred) and an admissible range. ``__post_init__`` checks the range and raises a ``BadInput``
(a ``ValueError``) that names the field and the fix.

Presets (docs/model.md §0 item 2, §10.2) are named values of these dataclasses, not if-branches:

* ``paper`` (default): s_f = 100, an *inferred implementation convention* that reproduces the
  paper's calibrations, with the published P_PTH^OP = 2.954 pM, κ = 18/19 pM/day, λ = 0.5.
* ``consistent``: s_f = 1, the fbm equation exactly as printed. P_PTH^OP and κ must be
  recalibrated by the software on the geometry simulated; the values here are only the
  indicative ones of docs/model.md §10.2 (synthetic section).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from . import schemes, stimulus
from .errors import BadInput


def param(default: Any, unit: str, symbol: str, source: str, lo: float | None = None,
          hi: float | None = None, *, lo_open: bool = False, choices: tuple | None = None,
          doc: str = ""):
    """A dataclass field with unit, paper symbol, source and range in its metadata."""
    return field(default=default, metadata=dict(unit=unit, symbol=symbol, source=source, lo=lo, hi=hi,
                                                lo_open=lo_open, choices=choices, doc=doc))


class _Checked:
    """Range checks from field metadata, shared by all parameter dataclasses."""

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            md = f.metadata
            if not md:
                continue
            where = f"{type(self).__name__}.{f.name}"
            if md.get("choices") is not None:
                if v not in md["choices"]:
                    raise BadInput(f"{where} = {v!r} is not one of {list(md['choices'])}; choose one of them.")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            if not math.isfinite(v):
                raise BadInput(f"{where} = {v!r} is not finite; give a finite number ({md['unit']}).")
            lo, hi = md.get("lo"), md.get("hi")
            if lo is not None and (v < lo or (md.get("lo_open") and v == lo)):
                rel = ">" if md.get("lo_open") else ">="
                raise BadInput(f"{where} = {v!r} is out of range; it must be {rel} {lo} {md['unit']}.")
            if hi is not None and v > hi:
                raise BadInput(f"{where} = {v!r} is out of range; it must be <= {hi} {md['unit']}.")


POS = dict(lo=0.0, lo_open=True)   # strictly positive
NONNEG = dict(lo=0.0)


@dataclass(frozen=True)
class CellParams(_Checked):
    """Bone cell population model and signalling (paper Table 1, App. A-B; docs/model.md §2-§3, §13)."""

    D_OCu_per_day: float = param(0.42, "1/day", "D_OCu", "[P] Pivonka 2013", **POS)
    D_OCp_per_day: float = param(2.1, "1/day", "D_OCp", "[P] Buenzli 2012", **POS)
    D_OBu_per_day: float = param(0.7, "1/day", "D_OBu", "[P]", **POS)
    D_OBp_per_day: float = param(0.166, "1/day", "D_OBp", "[P]", **POS)
    P_OBp_per_day: float = param(3.5e-3, "1/day", "P_OBp", "[P] baseline proliferation", **NONNEG)
    A_OCa_per_day: float = param(5.65, "1/day", "A_OCa", "[P]", **POS)
    A_OBa_per_day: float = param(0.211, "1/day", "A_OBa", "[P]", **POS)
    k_OCa_TGFb_pM: float = param(5.63e-4, "pM", "k_OCa^TGFβ", "[P]", **POS)
    k_OBu_TGFb_pM: float = param(5.63e-4, "pM", "k_OBu^TGFβ", "[P] (same row as k_OCa)", **POS)
    k_OBp_TGFb_pM: float = param(1.89e-3, "pM", "k_OBp^TGFβ", "[P]", **POS)
    k_OB_act_PTH_pM: float = param(150.0, "pM", "k_OB,act^PTH", "[P]", **POS)
    k_OB_rep_PTH_pM: float = param(0.222, "pM", "k_OB,rep^PTH", "[P]", **POS)
    k_OCp_RANKL_pM: float = param(16.65, "pM", "k_OCp^RANKL", "[P]", **POS)
    k_OCu_RANKL_pM: float = param(16.65, "pM", "k_OCu^RANKL", "[A] = k_OCp (App. B writes k_OC)", **POS)
    k_OCu_MCSF_pM: float = param(1e-3, "pM", "k_OCu^MCSF", "[P] Pivonka 2013", **POS)
    MCSF_pM: float = param(1e-3, "pM", "MCSF", "[A/X] irrelevant after calibration", **NONNEG)
    N_OCp_RANK: float = param(1e4, "-", "N_OCp^RANK", "[P] RANK per OCp", **NONNEG)
    N_OBp_RANKL: float = param(2.7e6, "-", "N_OBp^RANKL", "[E] Pivonka 2008 / Buenzli 2012", **POS)
    k_OPG_RANKL_per_pM: float = param(1e-3, "1/pM", "k_OPG^RANKL", "[P]", **NONNEG)
    k_RANK_RANKL_per_pM: float = param(0.034, "1/pM", "k_RANK^RANKL", "[P]", **NONNEG)
    D_OPG_per_day: float = param(0.35, "1/day", "D_OPG", "[P]", **POS)
    beta_OBa_OPG_per_day: float = param(1.63e8, "1/day", "β_OBa^OPG", "[P]", **NONNEG)
    OPG_sat_pM: float = param(2e8, "pM", "OPG_sat", "[P]", **POS)
    P_OPG_pM_per_day: float = param(0.0, "pM/day", "P_OPG", "[A] external dosing, zero", **NONNEG)
    D_RANKL_per_day: float = param(10.0, "1/day", "D_RANKL", "[P] (10.13 in Pivonka 2008)", **POS)
    beta_OBp_RANKL_per_day: float = param(1.68e5, "1/day", "β_OBp^RANKL", "[P]", **POS)
    D_TGFb_per_day: float = param(2.0, "1/day", "D_TGFβ", "[P]", **POS)
    n_TGFb_bone_pM: float = param(1e-2, "pM", "n_TGFβ^bone", "[P]", **NONNEG)
    P_TGFb_ext_pM_per_day: float = param(0.0, "pM/day", "P_TGFβ^ext", "[A] external dosing, zero", **NONNEG)


@dataclass(frozen=True)
class BoneParams(_Checked):
    """Bone volume fraction evolution, turnover dome and the Appendix B recalibration
    (paper eqs. (fbm), (turnover), §2.3, App. B; docs/model.md §4-§6)."""

    kres_um3_per_day: float = param(9.43e3, "µm³/(cell·day)", "k_res", "[P] Buenzli 2014a", **POS)
    kform_um3_per_day: float = param(150.0, "µm³/(cell·day)", "k_form", "[P] Buenzli 2014a", **POS)
    s_f: float = param(100.0, "-", "s_f", "[I] paper preset 100 (inferred convention); [P] literal 1", **POS,
                       doc="factor on the fbm equation, docs/model.md §10.3")
    dome: str = param("beta", "-", "χ_BV", "[D] docs/model.md §5.2 / §5.4", choices=("beta", "power"))
    chi_trabecular_per_day: float = param(1.43e-4, "1/day", "χ_BV(0.20)", "[P] Parfitt", **POS)
    fbm_trabecular: float = param(0.20, "-", "fbm at trabecular turnover", "[P]", lo=0.0, hi=1.0, lo_open=True)
    chi_cortical_per_day: float = param(0.77e-4, "1/day", "χ_BV(0.95)", "[P] Parfitt", **POS)
    fbm_cortical: float = param(0.95, "-", "fbm at cortical turnover", "[P]", lo=0.0, hi=1.0, lo_open=True)
    fbm_peak: float = param(0.35, "-", "argmax χ_BV", "[P] §2.3", lo=0.0, hi=1.0, lo_open=True)
    fbm_calibration: float = param(0.90, "-", "f_cal", "[P] App. B", lo=0.0, hi=1.0, lo_open=True)
    OBu_old_pM: float = param(1e-3, "pM", "OBu (old model)", "[A] Pivonka 2008 convention", **POS)
    OCp_old_pM: float = param(1e-3, "pM", "OCp (old model)", "[A] Pivonka 2008 convention", **POS)
    kres_old: float = param(200.0, "1/(pM·day)", "k_res (old model)", "[E] Pivonka 2008", **POS)
    kform_old: float = param(40.0, "1/(pM·day)", "k_form (old model)", "[E] Pivonka 2008", **POS)


@dataclass(frozen=True)
class MicromechanicsParams(_Checked):
    """Bone matrix and vascular pore stiffness, Mori-Tanaka homogenisation (paper §2.1, Table 1;
    docs/model.md §7). Index 1 = x (femur and pore axis), 2 = y, 3 = z; Kelvin-Mandel notation."""

    c1111_GPa: float = param(28.4, "GPa", "c_bm,1111", "[P] Table 1", **POS)
    c1122_GPa: float = param(11.0, "GPa", "c_bm,1122", "[P] Table 1", **NONNEG)
    c1133_GPa: float = param(10.4, "GPa", "c_bm,1133", "[P] Table 1", **NONNEG)
    c2222_GPa: float = param(20.8, "GPa", "c_bm,2222", "[P] Table 1", **POS)
    c2233_GPa: float = param(10.3, "GPa", "c_bm,2233", "[P] Table 1", **NONNEG)
    c3333_GPa: float = param(18.5, "GPa", "c_bm,3333", "[P] Table 1", **POS)
    mandel_shear_23_GPa: float = param(9.3, "GPa", "2·c_bm,2323", "[D] relabelled shear order", **POS)
    mandel_shear_13_GPa: float = param(11.5, "GPa", "2·c_bm,1313", "[D]", **POS)
    mandel_shear_12_GPa: float = param(12.9, "GPa", "2·c_bm,1212", "[D]", **POS)
    bulk_water_GPa: float = param(2.3, "GPa", "k_w", "[P]", **POS)
    shear_water_GPa: float = param(0.0, "GPa", "μ_w", "[P]", **NONNEG)
    hill_quadrature_points: int = param(64, "-", "N (uniform rule in φ)", "[D] spectrally accurate", lo=8, hi=4096)


@dataclass(frozen=True)
class LoadParams(_Checked):
    """Loads at the mid-shaft (paper §2.6; docs/model.md §8). The bending moment acts along m̂, the
    unit vector at ``bending_angle_deg`` from +y (antero-posterior) towards +z (lateral)."""

    axial_force_N: float = param(-700.0, "N", "N_x", "[P] compression")
    bending_moment_Nm: float = param(50.0, "N·m", "M", "[P]")
    bending_angle_deg: float = param(0.0, "deg", "angle of m̂ from +y (AP)", "[A] m̂ along AP, lateral in tension",
                                     lo=-360.0, hi=360.0)


@dataclass(frozen=True)
class StimulusParams(_Checked):
    """Mechanical stimulus and its coupling to the cells (paper eqs. (mech-stimulus), (kappa_eq),
    (proliferation_eq); docs/model.md §9)."""

    kind: str = param("micro", "-", "Ψ", "[P] bone-matrix (micro) or tissue SED", choices=stimulus.NAMES,
                      doc="; ".join(f"{k.name}: {k.summary}" for k in stimulus.KINDS.values()))
    K_GPa: float = param(1e-6, "GPa", "K", "[P]", **POS)
    kappa_micro_pM_per_day: float = param(18.0, "pM/day", "κ (micro SED)", "[P] paper preset", **NONNEG)
    kappa_tissue_pM_per_day: float = param(19.0, "pM/day", "κ (tissue SED)", "[P] paper preset", **NONNEG)
    lambda_: float = param(0.5, "-", "λ", "[P]", **NONNEG)

    @property
    def kappa_pM_per_day(self) -> float:
        """κ of the selected stimulus (0 for a kind without mechanical feedback, ``none``)."""
        field_name = stimulus.KINDS[self.kind].kappa_field
        return 0.0 if field_name is None else getattr(self, field_name)


@dataclass(frozen=True)
class HormoneParams(_Checked):
    """PTH levels (paper eq. (pth); docs/model.md §2, §10)."""

    PTH_normal_pM: float = param(2.907, "pM", "P_PTH", "[P] = 250/86", **POS)
    PTH_osteoporosis_pM: float = param(2.954, "pM", "P_PTH^OP", "[P] paper preset; consistent: recalibrate", **POS)


#: χ_den fitted by ``taichi-bone calibrate denosumab`` on the bundled young section at 0.8 mm, paper preset, micro
#: stimulus (docs/treatments.md §8): the published trabecular 0.012 is 275 times it and gains about five times the
#: fit's +3 % in this cortex
DENOSUMAB_ACCESSIBILITY_FITTED = 4.376e-5
#: the published site-specific accessibility χ_den (Martínez-Reina & Pivonka 2019, fitted there for trabecular
#: bone): the consistent preset keeps it, since no χ reaches the fit's target there
DENOSUMAB_ACCESSIBILITY_PUBLISHED = 0.012
#: zoledronate's E_max, the largest relative increase of osteoclast apoptosis, fitted by ``taichi-bone calibrate
#: zoledronate`` on the bundled young section at 0.8 mm, micro stimulus (docs/treatments.md §8: +3 % bone area against
#: the untreated arm after three yearly infusions), in the paper and the consistent preset
ZOLEDRONATE_MAX_EFFECT_FITTED = {"paper": 0.02490, "consistent": 2.898}


@dataclass(frozen=True)
class DrugParams(_Checked):
    """The drugs' pharmacodynamic constants that depend on the site and the model, not on the prescription
    (docs/treatments.md §2; the PK constants are the drug modules' in ``taichi_bone/treatments/``)."""

    denosumab_accessibility: float = param(DENOSUMAB_ACCESSIBILITY_FITTED, "-", "χ_den",
                                           "[F] taichi-bone calibrate denosumab (+3 % in 3 years; micro); "
                                           f"consistent: {DENOSUMAB_ACCESSIBILITY_PUBLISHED:g} [X] Martínez-Reina "
                                           "& Pivonka 2019", **NONNEG)
    zoledronate_max_effect: float = param(ZOLEDRONATE_MAX_EFFECT_FITTED["paper"], "-", "E_max",
                                          "[F] taichi-bone calibrate zoledronate (+3 % in 3 years; micro); "
                                          f"consistent: {ZOLEDRONATE_MAX_EFFECT_FITTED['consistent']:g} [F]",
                                          **NONNEG)


@dataclass(frozen=True)
class NumericsParams(_Checked):
    """Time integration (docs/model.md §11)."""

    scheme: str = param("ros4", "-", "integrator", "[D] docs/model.md §11 (ros4: this package)",
                        choices=schemes.NAMES,
                        doc="; ".join(f"{s.name}: {s.summary}" for s in schemes.SCHEMES.values()))
    dt_day: float = param(0.25, "day", "Δt (cells)", "[D] fixed substep (ros4: first trial step of each "
                          "interval)", lo=1e-4, hi=5.0)
    rtol: float = param(1e-6, "-", "rtol (cells)", "[D] relative tolerance of ros4 (other schemes ignore it)",
                        lo=1e-12, hi=1e-2)
    dt_mech_day: float = param(730.0, "day", "Δt (mechanics)", "[P] App. B", lo=1.0, hi=36500.0)
    positivity_floor: float = param(1e-30, "-", "Patankar division guard", "[A] docs/model.md §11", **POS)


@dataclass(frozen=True)
class ModelParams:
    """All parameters of one run. Build with :func:`preset` and change with :func:`dataclasses.replace`
    or :meth:`with_values`."""

    preset: str = "paper"
    cells: CellParams = field(default_factory=CellParams)
    bone: BoneParams = field(default_factory=BoneParams)
    micro: MicromechanicsParams = field(default_factory=MicromechanicsParams)
    loads: LoadParams = field(default_factory=LoadParams)
    stimulus: StimulusParams = field(default_factory=StimulusParams)
    hormones: HormoneParams = field(default_factory=HormoneParams)
    drugs: DrugParams = field(default_factory=DrugParams)
    numerics: NumericsParams = field(default_factory=NumericsParams)

    SECTIONS = ("cells", "bone", "micro", "loads", "stimulus", "hormones", "drugs", "numerics")

    def with_values(self, **sections: dict) -> ModelParams:
        """Return a copy with some fields changed, e.g. ``p.with_values(bone={'s_f': 1.0})``."""
        changes = {}
        for name, values in sections.items():
            if name not in self.SECTIONS:
                raise BadInput(f"unknown parameter section {name!r}; valid sections: {list(self.SECTIONS)}")
            changes[name] = replace(getattr(self, name), **values)
        return replace(self, **changes)

    def to_dict(self) -> dict:
        out = {"preset": self.preset}
        for name in self.SECTIONS:
            out[name] = dataclasses.asdict(getattr(self, name))
        return out

    @classmethod
    def from_dict(cls, d: dict) -> ModelParams:
        base = preset(d.get("preset", "paper"))
        return base.with_values(**{k: v for k, v in d.items() if k != "preset"})


SECTION_CLASSES = {"cells": CellParams, "bone": BoneParams, "micro": MicromechanicsParams, "loads": LoadParams,
                   "stimulus": StimulusParams, "hormones": HormoneParams, "drugs": DrugParams,
                   "numerics": NumericsParams}

PRESETS: dict[str, ModelParams] = {
    # s_f = 100 is an inferred implementation convention (docs/model.md §10.3): results say so.
    "paper": ModelParams(preset="paper"),
    # The literal, dimensionally consistent fbm equation; deregulations are only indicative here and are
    # recalibrated by taichi_bone.calibration on the geometry being simulated (docs/model.md §10.2).
    "consistent": ModelParams(
        preset="consistent",
        bone=BoneParams(s_f=1.0),
        stimulus=StimulusParams(kappa_micro_pM_per_day=1.07e4, kappa_tissue_pM_per_day=1.53e4),
        hormones=HormoneParams(PTH_osteoporosis_pM=8.24),
        drugs=DrugParams(denosumab_accessibility=DENOSUMAB_ACCESSIBILITY_PUBLISHED,
                         zoledronate_max_effect=ZOLEDRONATE_MAX_EFFECT_FITTED["consistent"]),
    ),
}

PRESET_NOTES = {
    "paper": "s_f = 100 on the fbm equation: an inferred implementation convention (docs/model.md §10.3) that "
             "reproduces the published calibrations; not stated in the paper.",
    "consistent": "s_f = 1, the fbm equation as printed; PTH and kappa must be recalibrated on the simulated "
                  "geometry (taichi-bone calibrate).",
}


def preset(name: str = "paper") -> ModelParams:
    """The named parameter preset (``paper`` or ``consistent``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise BadInput(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None

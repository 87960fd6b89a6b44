"""Denosumab: subcutaneous depot, one-compartment serum PK with linear and target-mediated (Michaelis-Menten)
elimination, and a RANKL sink in the RANKL binding balance (Martínez-Reina & Pivonka 2019, Bone 125:87,
doi:10.1016/j.bone.2019.04.022; docs/treatments.md §2).

PK, C the serum concentration [ng/mL], A the amount in the subcutaneous depot [ng], each dose D_i at t_i:

    dA/dt = −k_a·A + Σ_i D_i·δ(t − t_i)                                   (depot, first-order absorption)
    dC/dt = k_a·F·A/V_c − (V_max/V_c)·C/(K_m + C) − k_el·C               (eq. PK of Martínez-Reina & Pivonka 2019)

with V_c and V_max proportional to body weight. The published model restarts the solution from C = 0 at each
dose; the depot form carries the remaining drug over between doses (with 60 mg every 182.5 days the two differ by
< 0.5 % of Cmax, the trough being about 46 ng/mL). PD: denosumab binds free RANKL as one more competitor,

    RANKL = RANKL_eff/(1 + K_OPG·OPG + K_RANK·RANK + χ·K_den·C_den)       (eq. RANKL, same paper)

so its action on the cell model is the packed slot ``rankl_sink`` = χ·K_den·C_den [-] (C_den in pM).
"""
from __future__ import annotations

import math

import numpy as np

from ..params import DENOSUMAB_ACCESSIBILITY_PUBLISHED

#: absorption rate k_a [1/day] (Martínez-Reina & Pivonka 2019)
K_A_PER_DAY = 0.17
#: central volume per body weight V_c [mL/kg] (same)
V_C_ML_PER_KG = 77.9
#: bioavailability F [-] (same; population PK gives 0.61 for the Xgeva label, Gibiansky et al. 2012)
F_BIOAVAILABILITY = 1.0
#: maximum target-mediated elimination rate per body weight V_max [ng/(kg·day)] (same)
V_MAX_NG_PER_KG_DAY = 2672.0
#: Michaelis-Menten constant K_m [ng/mL] (same)
K_M_NG_PER_ML = 411.0
#: linear elimination rate k_el [1/day] (same)
K_EL_PER_DAY = 0.0115
#: molar mass [g/mol] (same: 149 kDa), C[pM] = C[ng/mL]·1e6/M
MOLAR_MASS_G_PER_MOL = 149e3
#: association constant of RANKL-denosumab K_den [1/pM] (same)
K_DEN_PER_PM = 0.333
#: RK4 step of the host PK solve [day]: the fastest PK rate is k_a = 0.17/day, so 0.25 day leaves a local error
#: of (0.17·0.25)⁴/120 ≈ 3e-8 relative per step
PK_STEP_DAYS = 0.25


def _dCdt(C: float, A_ng: float, Vc_mL: float) -> float:
    # eq. PK: absorption from the depot, target-mediated (Michaelis-Menten) and linear elimination
    return (K_A_PER_DAY * F_BIOAVAILABILITY * A_ng / Vc_mL
            - V_MAX_NG_PER_KG_DAY / V_C_ML_PER_KG * C / (K_M_NG_PER_ML + C) - K_EL_PER_DAY * C)


def serum_ng_per_mL(dose_days, dose_mg, body_weight_kg: float, grid_day: np.ndarray) -> np.ndarray:
    """Serum concentration C [ng/mL] on ``grid_day`` (sorted, every dose day on it, steps ≤ :data:`PK_STEP_DAYS`),
    by classical RK4 with the depot solved exactly (A decays as exp(−k_a·t) between doses). 0 before the first dose.

    Args:
        dose_days: the dose days [day], sorted.
        dose_mg: dose of each administration [mg], one amount or one per dose.
        body_weight_kg: body weight [kg] (V_c = 77.9 mL/kg·BW; V_max/V_c does not depend on it).
        grid_day: ``(G,)`` times [day].

    Returns:
        ``(G,)`` C [ng/mL].
    """
    g = np.asarray(grid_day, dtype=np.float64)
    out = np.zeros(g.size)
    Vc = V_C_ML_PER_KG * body_weight_kg
    doses = np.asarray(dose_days, dtype=np.float64)
    D = (np.broadcast_to(np.asarray(dose_mg, dtype=np.float64), doses.shape) * 1e6).tolist()   # mg -> ng
    doses = doses.tolist()
    j = 0
    C = A = 0.0
    started = False
    times = g.tolist()          # Python floats: NumPy scalars would make every operation below ~5 times slower
    for i, t in enumerate(times):
        if started:
            h = t - times[i - 1]
            e2 = math.exp(-K_A_PER_DAY * 0.5 * h)
            A2, A1 = A * e2, A * e2 * e2
            k1 = _dCdt(C, A, Vc)
            k2 = _dCdt(C + 0.5 * h * k1, A2, Vc)
            k3 = _dCdt(C + 0.5 * h * k2, A2, Vc)
            k4 = _dCdt(C + h * k3, A1, Vc)
            C += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            A = A1
        while j < len(doses) and doses[j] <= t + 1e-9:
            A += D[j]                                   # a dose enters the depot (right-continuous)
            j += 1
            started = True
        out[i] = C
    return out


def rankl_sink(C_ng_per_mL: np.ndarray, chi: float = DENOSUMAB_ACCESSIBILITY_PUBLISHED) -> np.ndarray:
    """The PD slot ``rankl_sink`` = χ·K_den·C_den [-], C_den = C·1e6/M in pM (eq. RANKL); χ is the member's
    ``drugs.denosumab_accessibility`` (default here the published value)."""
    return chi * K_DEN_PER_PM * np.asarray(C_ng_per_mL) * 1e6 / MOLAR_MASS_G_PER_MOL

"""Zoledronate (zoledronic acid, intravenous): systemic plasma disposition with uptake into a skeletal depot, and
osteoclast apoptosis raised by the drug bound to bone (docs/treatments.md §3).

Built systemic first, the simplest PK/PD that carries what the clinic sees (one yearly infusion acting for years):

    dA_p/dt = −k·A_p,  A_p(t_i⁺) = A_p(t_i⁻) + D_i         (plasma amount [mg]; the 15-min infusion as a bolus)
    dB/dt   = (1 − f_u)·k·A_p − k_rel·B                    (amount bound to bone [mg])
    A_OCa  -> A_OCa·(1 + E_max·B/(EC50 + B))               (PD: more osteoclast apoptosis)

with k from the early plasma half-life t½α = 0.24 h and the plasma volume V = CL/k from the total clearance
CL = 5.04 L/h; f_u = 0.39 is the fraction of the dose in the urine within 24 h (zoledronic acid label: triphasic
decline with t½α 0.24 h, t½β 1.87 h, t½γ 146 h; 39 ± 16 % of the dose in the urine in 24 h, the rest bound to bone;
total clearance 5.04 ± 2.5 L/h). The later plasma phases (β, γ) are the slow release from bone at very low
concentrations and are left out of the serum curve. Release from bone, k_rel, and EC50 are assumptions [A]; E_max is
the member's ``drugs.zoledronate_max_effect``, fitted by ``taichi-bone calibrate zoledronate`` (docs/treatments.md
§3, §8). The equations are linear, so the solution is the closed
form below, summed over doses; the PK does not depend on the bone state.
"""
from __future__ import annotations

import math

import numpy as np

from ..units import DAYS_PER_YEAR

#: early plasma half-life t½α [h] (zoledronic acid label)
T_HALF_ALPHA_H = 0.24
#: total plasma clearance CL [L/h] (same)
CL_L_PER_H = 5.04
#: fraction of the dose excreted in the urine within 24 h f_u [-] (same); the rest goes to bone
F_URINE = 0.39
#: plasma elimination rate k [1/day] = ln 2/t½α
K_PLASMA_PER_DAY = math.log(2.0) / T_HALF_ALPHA_H * 24.0
#: plasma volume V = CL/k [L]
V_PLASMA_L = CL_L_PER_H * 24.0 / K_PLASMA_PER_DAY
#: release rate from bone k_rel [1/day]: a skeletal half-life of 10 years [A]
K_RELEASE_PER_DAY = math.log(2.0) / (10.0 * DAYS_PER_YEAR)
#: bone-bound amount of half effect EC50 [mg] [A]
EC50_MG = 1.0


def _since(dose_days, dose_mg, grid_day):
    # the time since each dose (doses, G), whether it was given, and each dose's amount (doses, 1)
    days = np.asarray(dose_days, dtype=np.float64)
    D = np.broadcast_to(np.asarray(dose_mg, dtype=np.float64), days.shape)[:, None]
    tau = np.asarray(grid_day, dtype=np.float64)[None, :] - days[:, None]
    return tau, tau >= -1e-9, D


def serum_ng_per_mL(dose_days, dose_mg, body_weight_kg: float, grid_day: np.ndarray) -> np.ndarray:
    """Plasma concentration [ng/mL] on ``grid_day``: Σ_i (D_i/V)·exp(−k(t − t_i)) (closed form; ``dose_mg`` one
    amount or one per dose; ``body_weight_kg`` is not a covariate of this PK). Returns ``(G,)``."""
    tau, on, D = _since(dose_days, dose_mg, grid_day)
    with np.errstate(over="ignore"):
        a = np.where(on, np.exp(-K_PLASMA_PER_DAY * np.maximum(tau, 0.0)), 0.0)
    return (D / V_PLASMA_L * 1e3 * a).sum(axis=0)      # mg/L = µg/mL -> ng/mL


def bone_bound_mg(dose_days, dose_mg, grid_day: np.ndarray) -> np.ndarray:
    """Amount bound to bone B [mg] on ``grid_day``: Σ_i (1 − f_u)·D_i·k/(k − k_rel)·(e^(−k_rel τ) − e^(−k τ)),
    τ = t − t_i ≥ 0 (closed form of dB/dt above; ``dose_mg`` one amount or one per dose). Returns ``(G,)``."""
    tau, on, D = _since(dose_days, dose_mg, grid_day)
    t = np.maximum(tau, 0.0)
    k, kr = K_PLASMA_PER_DAY, K_RELEASE_PER_DAY
    b = np.where(on, np.exp(-kr * t) - np.exp(-k * t), 0.0)
    return (1.0 - F_URINE) * k / (k - kr) * (D * b).sum(axis=0)


def oca_apoptosis_factor(B_mg: np.ndarray, e_max: float) -> np.ndarray:
    """The PD slot ``oca_apoptosis_factor`` = 1 + E_max·B/(EC50 + B) [-] (1: no drug). The registry takes it at
    ``e_max`` = 1, and each member's ``drugs.zoledronate_max_effect`` scales its distance from 1
    (:meth:`~taichi_bone.treatments.Course.slots_at`), which is the same thing."""
    B = np.asarray(B_mg, dtype=np.float64)
    return 1.0 + e_max * B / (EC50_MG + B)

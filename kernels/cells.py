"""Taichi kernels of the bone cell population model with geometric feedback (paper §2.2-2.4, App. A-B;
MODEL_SPEC §2-§5, §11). NumPy twin: :mod:`taichi_bone.cells` (equations) and
:func:`taichi_bone.integrators.advance_numpy` (schemes).

One launch of :func:`advance` moves every RVE through ``nsteps`` fixed substeps of size ``dt`` (μ frozen
per RVE, MODEL_SPEC §9, §11). The loop over RVEs is parallel; the substep loop runs inside each RVE with the
state and the per-RVE constants in registers. Each RVE reads its packed parameter row
``params[member[i], :]`` once (layout: ``taichi_bone.cells.PACK_FIELDS``).

Schemes (``scheme``, a compile-time constant; codes in :data:`SCHEME_CODES`):

* 0 ``mprk22`` (default): second-order Patankar-type two-stage scheme of MODEL_SPEC §11, production explicit,
  destruction weighted by ``y_new/y_stage`` (positive, unconditionally stable for the loss terms);
* 1 ``rk4``: classical explicit RK4 (cross-check);
* 2 ``si_euler``: first-order semi-implicit (linearly implicit) Euler, for comparison only.

After every substep fbm is clipped to [0, 1] and the cells to ≥ 0; OCu/OBu are evaluated in-kernel from
the closed form (MODEL_SPEC §5.3) at the clipped fbm. A substep that produces a non-finite state, or (RK4) a
cell density negative beyond round-off or a local loss rate beyond RK4's real stability limit, stops that RVE
at its last good state and sets ``flags[i] = 8·substep + reason`` (reason bits :data:`FLAG_NONFINITE`,
:data:`FLAG_NEGATIVE`, :data:`FLAG_STIFF`).
"""
import taichi as ti
from taichi_bone.kernels.stimulus import beta_rankl_mech, p_obp_mech

from taichi_bone import cells as C

SCHEME_CODES = {"mprk22": 0, "rk4": 1, "si_euler": 2}
FLAG_NONFINITE = 1
FLAG_NEGATIVE = 2
FLAG_STIFF = 4
#: |R(z)| <= 1 on the negative real axis for z >= -2.785 (classical RK4; MODEL_SPEC §11: 2.78/7.75 = 0.36 day)
RK4_REAL_STABILITY = 2.785
#: an RK4 cell density below -RK4_NEG_REL·(old value) - RK4_NEG_ABS is an overshoot, not round-off
RK4_NEG_REL = 1e-6
RK4_NEG_ABS = 1e-20

vec5 = ti.types.vector(5, ti.f64)

#: per-RVE constants, computed once per launch from the packed row and μ (kept in registers)
Consts = ti.types.struct(
    cT0=ti.f64, cT1=ti.f64,                      # TGFβ = cT0 + cT1·OCa                        (§2, App. B)
    g=ti.f64, gn=ti.f64,                         # OPG production per OBa at current / normal PTH (§2)
    POPG=ti.f64, iOPGsat=ti.f64, DOPG=ti.f64,
    kOPG=ti.f64, cR=ti.f64,                      # k_OPG^RANKL, k_RANK^RANKL·N_OCp^RANK
    cL1=ti.f64, cL0=ti.f64, cL1n=ti.f64,         # RANKL numerator terms over the bracket        (§2)
    kOCp=ti.f64, kOCu=ti.f64, DOCp=ti.f64, iDOCp=ti.f64, AOCa=ti.f64, kOCa=ti.f64,
    kOBu=ti.f64, DOBp=ti.f64, kOBp=ti.f64, AOBa=ti.f64,
    cOBp=ti.f64, DkOBp=ti.f64,                   # A_OBa/(D_OBp·k_OBp^TGFβ), D_OBp·k_OBp^TGFβ
    POBp0=ti.f64, POBp=ti.f64,                   # baseline P_OBp (closed form), P_OBp(μ)        (§9)
    ikres=ti.f64, ikform=ti.f64, sfkres=ti.f64, sfkform=ti.f64,
    dcode=ti.f64, dA=ti.f64, da=ti.f64, db=ti.f64, dchimax=ti.f64, dq=ti.f64, dfp=ti.f64, idfp=ti.f64,
    i1mdfp=ti.f64, floor=ti.f64,
)


@ti.func
def pi_act(x):
    """Activator function π_act(x) = x/(1+x) (MODEL_SPEC §1)."""
    return x / (1.0 + x)


@ti.func
def pi_rep(x):
    """Repressor function π_rep(x) = 1/(1+x) (MODEL_SPEC §1)."""
    return 1.0 / (1.0 + x)


@ti.func
def load_consts(params: ti.template(), m, mu):
    """Per-RVE constants from packed row ``m`` and stimulus μ (MODEL_SPEC §2, §9)."""
    PTH = params[m, C.I_PTH]
    PTHn = params[m, C.I_PTH_NORMAL]
    bR = params[m, C.I_BETA_RANKL]
    bracket_c = params[m, C.I_D_RANKL] + bR / (params[m, C.I_N_RANKL] * pi_act(PTH / params[m, C.I_K_ACT_PTH]))
    bracket_n = params[m, C.I_D_RANKL] + bR / (params[m, C.I_N_RANKL] * pi_act(PTHn / params[m, C.I_K_ACT_PTH]))
    opg_per_oba = params[m, C.I_BETA_OPG] / params[m, C.I_GAMMA]
    sf = params[m, C.I_SF]
    kres = params[m, C.I_KRES]
    kform = params[m, C.I_KFORM]
    return Consts(
        cT0=params[m, C.I_P_TGFB_EXT] / params[m, C.I_D_TGFB],
        cT1=params[m, C.I_N_TGFB] * kres / (params[m, C.I_DELTA] * params[m, C.I_D_TGFB]),
        g=opg_per_oba * pi_rep(PTH / params[m, C.I_K_REP_PTH]),
        gn=opg_per_oba * pi_rep(PTHn / params[m, C.I_K_REP_PTH]),
        POPG=params[m, C.I_P_OPG], iOPGsat=1.0 / params[m, C.I_OPG_SAT], DOPG=params[m, C.I_D_OPG],
        kOPG=params[m, C.I_K_OPG_RANKL], cR=params[m, C.I_K_RANK_RANKL] * params[m, C.I_N_RANK],
        cL1=bR / bracket_c, cL0=beta_rankl_mech(mu, params[m, C.I_KAPPA]) / bracket_c, cL1n=bR / bracket_n,
        kOCp=params[m, C.I_K_OCP_RANKL], kOCu=params[m, C.I_K_OCU_RANKL], DOCp=params[m, C.I_D_OCP],
        iDOCp=1.0 / params[m, C.I_D_OCP], AOCa=params[m, C.I_A_OCA], kOCa=params[m, C.I_K_OCA_TGFB],
        kOBu=params[m, C.I_K_OBU_TGFB], DOBp=params[m, C.I_D_OBP], kOBp=params[m, C.I_K_OBP_TGFB],
        AOBa=params[m, C.I_A_OBA],
        cOBp=params[m, C.I_A_OBA] / (params[m, C.I_D_OBP] * params[m, C.I_K_OBP_TGFB]),
        DkOBp=params[m, C.I_D_OBP] * params[m, C.I_K_OBP_TGFB],
        POBp0=params[m, C.I_P_OBP], POBp=p_obp_mech(mu, params[m, C.I_P_OBP], params[m, C.I_LAMBDA]),
        ikres=1.0 / kres, ikform=1.0 / kform, sfkres=sf * kres, sfkform=sf * kform,
        dcode=params[m, C.I_DOME_CODE], dA=params[m, C.I_DOME_A], da=params[m, C.I_DOME_AEXP],
        db=params[m, C.I_DOME_BEXP], dchimax=params[m, C.I_DOME_CHI_MAX], dq=params[m, C.I_DOME_Q],
        dfp=params[m, C.I_DOME_F_PEAK], idfp=1.0 / params[m, C.I_DOME_F_PEAK],
        i1mdfp=1.0 / (1.0 - params[m, C.I_DOME_F_PEAK]), floor=params[m, C.I_FLOOR],
    )


@ti.func
def chi_dome(f, c):
    """χ_BV(f) [1/day] for f in [0, 1] (MODEL_SPEC §5.2 beta dome, §5.4 power dome); 0 at f = 0 and 1."""
    chi = 0.0
    if f > 0.0 and f < 1.0:
        if c.dcode == 0.0:
            chi = c.dA * ti.exp(c.da * ti.log(f) + c.db * ti.log(1.0 - f))  # A f^a (1-f)^b
        elif f <= c.dfp:
            u = 1.0 - f * c.idfp
            chi = c.dchimax * (1.0 - u * u * u)
        else:
            x = (f - c.dfp) * c.i1mdfp
            chi = c.dchimax * (1.0 - ti.exp(c.dq * ti.log(x)))
    return chi


@ti.func
def sources(f, c):
    """Closed-form calibrated sources (MODEL_SPEC §5.3) at fbm f (clipped):
    Q_OC = D_OCu·π_act(MCSF/k)·OCu(f), Q_OB = D_OBu·OBu(f) [pM/day].

    Same algebra as ``taichi_bone.cells.closed_form_steady_state`` rearranged to four divisions:
    with ``T_q = A_OCa π_act(TGFβ*/k) OCa*/D_OCp``, ``N = A_L − T_q k_OCp k_RANK N^RANK`` and
    ``M = B_L + k_RANK N^RANK T_q`` one has ``RANKL* = N/M`` and ``Q_OC = D_OCp T_q (1 + k_OCu M/N)``;
    ``OBp* = A_OBa OBa* (k_OBp + TGFβ*)/(D_OBp k_OBp)`` and
    ``Q_OB = (D_OBp k_OBp − P_OBp (k_OBp + TGFβ*)) OBp* (TGFβ* + k_OBu)/((k_OBp + TGFβ*) TGFβ*)``.
    """
    chi = chi_dome(f, c)
    q_oc = 0.0
    q_ob = 0.0
    if chi > 0.0:
        OCa = chi * c.ikres
        OBa = chi * c.ikform
        T = c.cT0 + c.cT1 * OCa
        kT = c.kOBp + T
        OBp = c.cOBp * OBa * kT
        q_ob = (c.DkOBp - c.POBp0 * kT) * c.cOBp * OBa * (T + c.kOBu) / T
        x = c.gn * OBa
        OPG = (c.POPG + x) / (x * c.iOPGsat + c.DOPG)
        A_L = c.cL1n * OBp
        B_L = 1.0 + c.kOPG * OPG
        flux = c.AOCa * T / (T + c.kOCa) * OCa            # D_OCp·T_q
        Tq = flux * c.iDOCp
        N = A_L - Tq * c.kOCp * c.cR
        M = B_L + c.cR * Tq
        q_oc = flux * (1.0 + c.kOCu * M / N)
    return q_oc, q_ob


@ti.func
def prod_dest(y, c):
    """Production P ≥ 0 and destruction D ≥ 0 of [OCp, OCa, OBp, OBa, fbm] (MODEL_SPEC §2-§4, §11)."""
    OCp = y[0]
    OCa = y[1]
    OBp = y[2]
    OBa = y[3]
    T = c.cT0 + c.cT1 * OCa                                   # TGFβ with δ (App. B)
    x = c.g * OBa                                             # β_OPG·(OBa/γ)·π_rep(PTH/k)
    OPG = (c.POPG + x) / (x * c.iOPGsat + c.DOPG)
    L = (c.cL1 * OBp + c.cL0) / (1.0 + c.cR * OCp + c.kOPG * OPG)   # RANKL, β_mech in the numerator
    q_oc, q_ob = sources(ti.min(ti.max(y[4], 0.0), 1.0), c)
    d_ocp = c.DOCp * L / (L + c.kOCp) * OCp
    d_obp = c.DOBp * c.kOBp / (c.kOBp + T) * OBp
    P = vec5(q_oc * L / (L + c.kOCu),                         # eq. dOCpdt
             d_ocp,                                           # eq. dOCadt
             q_ob * T / (T + c.kOBu) + c.POBp * OBp,          # eq. dOBpdt (proliferation = production)
             d_obp,                                           # eq. dOBadt
             c.sfkform * OBa)                                 # eq. fbm with s_f (§4)
    D = vec5(d_ocp,
             c.AOCa * T / (T + c.kOCa) * OCa,
             d_obp,
             c.AOBa * OBa,
             c.sfkres * OCa)
    return P, D


@ti.func
def patankar(num, dloss, w, floor):
    """``num / (1 + dloss/w')`` = ``num·w'/(w' + dloss)`` with ``w' = max(w, floor)``, element-wise
    (the Patankar weight of MODEL_SPEC §11)."""
    out = vec5(0.0)
    for j in ti.static(range(5)):
        wj = ti.max(w[j], floor)
        out[j] = num[j] * wj / (wj + dloss[j])
    return out


@ti.func
def finite(y):
    """True when every component of the state vector is finite."""
    ok = True
    for j in ti.static(range(5)):
        if ti.math.isnan(y[j]) or ti.math.isinf(y[j]):
            ok = False
    return ok


@ti.func
def clip_state(y):
    """Clip fbm to [0, 1] and the cells to >= 0 after a substep (MODEL_SPEC §4)."""
    out = y
    for j in ti.static(range(4)):
        out[j] = ti.max(y[j], 0.0)
    out[4] = ti.min(ti.max(y[4], 0.0), 1.0)
    return out


@ti.func
def substep(y, c, dt, scheme: ti.template()):
    """One substep of the chosen scheme; returns (new state before clipping, reason bits)."""
    reason = 0
    ynew = y
    if ti.static(scheme == 0):      # MPRK22 (MODEL_SPEC §11)
        P0, D0 = prod_dest(y, c)
        y1 = patankar(y + dt * P0, dt * D0, y, c.floor)
        P1, D1 = prod_dest(y1, c)
        ynew = patankar(y + 0.5 * dt * (P0 + P1), 0.5 * dt * (D0 + D1), y1, c.floor)
    elif ti.static(scheme == 1):    # classical RK4
        P0, D0 = prod_dest(y, c)
        rate = 0.0
        for j in ti.static(range(4)):
            rate = ti.max(rate, D0[j] / ti.max(y[j], c.floor))
        if rate * dt > RK4_REAL_STABILITY:
            reason |= FLAG_STIFF
        k1 = P0 - D0
        P2, D2 = prod_dest(y + 0.5 * dt * k1, c)
        k2 = P2 - D2
        P3, D3 = prod_dest(y + 0.5 * dt * k2, c)
        k3 = P3 - D3
        P4, D4 = prod_dest(y + dt * k3, c)
        k4 = P4 - D4
        ynew = y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        for j in ti.static(range(4)):
            if ynew[j] < -RK4_NEG_REL * y[j] - RK4_NEG_ABS:
                reason |= FLAG_NEGATIVE
    else:                           # linearly implicit Euler
        P0, D0 = prod_dest(y, c)
        ynew = patankar(y + dt * P0, dt * D0, y, c.floor)
    if not finite(ynew):
        reason |= FLAG_NONFINITE
    return ynew, reason


@ti.kernel
def advance(state: ti.types.ndarray(dtype=ti.f64, ndim=2), mu: ti.types.ndarray(dtype=ti.f64, ndim=1),
            member: ti.types.ndarray(dtype=ti.i32, ndim=1), params: ti.types.ndarray(dtype=ti.f64, ndim=2),
            nsteps: ti.i32, dt: ti.f64, scheme: ti.template(), flags: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """Advance every RVE through ``nsteps`` substeps of ``dt`` days, in place.

    Args:
        state: (n, 5) [OCp, OCa, OBp, OBa, fbm], pM and fraction; updated in place.
        mu: (n,) mechanical stimulus, frozen during the launch.
        member: (n,) int32 ensemble member (row of ``params``) of each RVE.
        params: (K, P) packed parameters (``taichi_bone.cells.pack_parameters``).
        nsteps: number of substeps; dt: substep [day].
        scheme: 0 mprk22, 1 rk4, 2 si_euler (compile-time constant).
        flags: (n,) int32 output; 0 if every substep was fine, else ``8·substep + reason``.
    """
    # Small blocks balance the threads on small sections: each RVE costs thousands of substeps, so the
    # scheduling overhead of many blocks is nil, while Taichi's default blocks left one of two threads idle
    # for part of a launch with ~700-900 RVEs (measured 93 -> 65 ns per RVE-substep on 707 RVEs; 45 at 1e4+).
    ti.loop_config(block_dim=16)
    for i in range(state.shape[0]):
        c = load_consts(params, member[i], mu[i])
        y = vec5(0.0)
        for j in ti.static(range(5)):
            y[j] = state[i, j]
        flag = 0
        for k in range(nsteps):
            ynew, reason = substep(y, c, dt, scheme)
            if reason != 0:
                flag = 8 * k + reason
                break
            y = clip_state(ynew)
        for j in ti.static(range(5)):
            state[i, j] = y[j]
        flags[i] = flag


@ti.kernel
def prod_dest_kernel(state: ti.types.ndarray(dtype=ti.f64, ndim=2), mu: ti.types.ndarray(dtype=ti.f64, ndim=1),
                     member: ti.types.ndarray(dtype=ti.i32, ndim=1), params: ti.types.ndarray(dtype=ti.f64, ndim=2),
                     P_out: ti.types.ndarray(dtype=ti.f64, ndim=2), D_out: ti.types.ndarray(dtype=ti.f64, ndim=2),
                     Q_out: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    """Test kernel: production P, destruction D (n, 5) and sources [Q_OC, Q_OB, χ] (n, 3) at given states."""
    for i in range(state.shape[0]):
        c = load_consts(params, member[i], mu[i])
        y = vec5(0.0)
        for j in ti.static(range(5)):
            y[j] = state[i, j]
        P, D = prod_dest(y, c)
        f = ti.min(ti.max(y[4], 0.0), 1.0)
        q_oc, q_ob = sources(f, c)
        for j in ti.static(range(5)):
            P_out[i, j] = P[j]
            D_out[i, j] = D[j]
        Q_out[i, 0] = q_oc
        Q_out[i, 1] = q_ob
        Q_out[i, 2] = chi_dome(f, c)

"""Taichi kernels of the bone cell population model with geometric feedback (paper §2.2-2.4, App. A-B;
MODEL_SPEC §2-§5, §11). NumPy twin: :mod:`taichi_bone.cells` (equations) and
:func:`taichi_bone.integrators.advance_numpy` (schemes).

One launch of :func:`advance` moves every RVE through ``nsteps`` fixed substeps of size ``dt`` (μ frozen
per RVE, MODEL_SPEC §9, §11). The loop over RVEs is parallel; the substep loop runs inside each RVE with the
state and the per-RVE constants in registers. Each RVE reads its packed parameter row
``params[member[i], :]`` once (layout: ``taichi_bone.cells.PACK_FIELDS``).

Schemes (``scheme``, a compile-time constant; codes in :data:`SCHEME_CODES`):

* 0 ``mprk22``: second-order Patankar-type two-stage scheme of MODEL_SPEC §11, production explicit,
  destruction weighted by ``y_new/y_stage`` (positive, unconditionally stable for the loss terms);
* 1 ``rk4``: classical explicit RK4 (cross-check);
* 2 ``si_euler``: first-order semi-implicit (linearly implicit) Euler, for comparison only.

The adaptive scheme ``ros4`` (the default of ``NumericsParams``) has its own kernel, :func:`advance_adaptive`: the L-stable fourth-order
Rosenbrock method with an embedded third-order error estimate (Hairer & Wanner 1996, §IV.7; coefficients
``ROS_*``), with the analytic Jacobian :func:`jacobian` (the fbm column of the closed-form sources by a
one-sided difference) and per-RVE step-size control, so an RVE takes large steps where its state changes slowly.

After every substep fbm is clipped to [0, 1] and the cells to ≥ 0; OCu/OBu are evaluated in-kernel from
the closed form (MODEL_SPEC §5.3) at the clipped fbm. A substep that produces a non-finite state, or (RK4) a
cell density negative beyond round-off or a local loss rate beyond RK4's real stability limit, stops that RVE
at its last good state and sets ``flags[i] = 8·substep + reason`` (reason bits :data:`FLAG_NONFINITE`,
:data:`FLAG_NEGATIVE`, :data:`FLAG_STIFF`).
"""
import taichi as ti
from taichi_bone.kernels.stimulus import beta_rankl_mech, p_obp_mech

from taichi_bone import cells as C

SCHEME_CODES = {"mprk22": 0, "rk4": 1, "si_euler": 2, "ros4": 3}
#: schemes with per-RVE step-size control (kernel :func:`advance_adaptive`)
ADAPTIVE_SCHEMES = ("ros4",)
FLAG_NONFINITE = 1
FLAG_NEGATIVE = 2
FLAG_STIFF = 4
#: |R(z)| <= 1 on the negative real axis for z >= -2.785 (classical RK4; MODEL_SPEC §11: 2.78/7.75 = 0.36 day)
RK4_REAL_STABILITY = 2.785
#: an RK4 cell density below -RK4_NEG_REL·(old value) - RK4_NEG_ABS is an overshoot, not round-off
RK4_NEG_REL = 1e-6
RK4_NEG_ABS = 1e-20

vec5 = ti.types.vector(5, ti.f64)
mat5 = ti.types.matrix(5, 5, ti.f64)

#: ROS4, the L-stable Rosenbrock method of order 4 with an L-stable embedded method of order 3 (Hairer &
#: Wanner 1996, Solving ODEs II, §IV.7, the L-stable parameter set of their code ROS4), in the form without Jacobian-vector products:
#: (I/(hγ) − J) K_i = f(y + Σ_j a_ij K_j) + Σ_j (c_ij/h) K_j,  y⁺ = y + Σ m_i K_i,  err = Σ e_i K_i.
#: Stage 4 reuses stage 3's f (a_4j = a_3j).
ROS_GAMMA = 0.57282
ROS_A21, ROS_A31, ROS_A32 = 2.0, 1.867943637803922, 0.2344449711399156
ROS_C21, ROS_C31, ROS_C32 = -7.137615036412310, 2.580708087951457, 0.6515950076447975
ROS_C41, ROS_C42, ROS_C43 = -2.137148994382534, -0.3214669691237626, -0.6949742501781779
ROS_M = (2.255570073418735, 0.2870493262186792, 0.4353179431840180, 1.093502252409163)
ROS_E = (-0.2815431932141155, -0.07276199124938920, -0.1082196201495311, -1.093502252409163)
#: GPU threads per block of the RVE loops on CUDA. (On the CPU ``ti.loop_config(block_dim=...)`` has no effect in
#: Taichi 1.7.4: see :data:`CPU_MIN_CHUNK`.)
CUDA_BLOCK_DIM = 128
#: Taichi 1.7.4 runs a parallel range-for on the CPU as one contiguous chunk of iterations per thread, each chunk at
#: least this long (compile pass ``make_cpu_multithreading_loop``: ``chunk = max(ceil(n/threads), 512)``, whatever
#: the block_dim). A plain RVE loop therefore ran a section of <= 512 RVEs on one thread and gave the two threads
#: 512 and 365 RVEs of the 877-RVE 0.8 mm section, and contiguous halves of any section do unequal work (the
#: endosteal RVEs take more steps). :func:`rve_loop` deals the RVEs out round-robin instead.
CPU_MIN_CHUNK = 512


def rve_loop(n: int) -> tuple[int, int]:
    """``(n_iter, stride)`` of an RVE kernel's parallel loop over ``n`` RVEs (see :func:`rve_index`).

    On a CPU pool of T > 1 threads: ``stride = T`` and ``n_iter = T·max(ceil(n/T), CPU_MIN_CHUNK)``, so that each
    thread's chunk is exactly ``n_iter/T`` iterations and thread t takes the RVEs t, t+T, t+2T, ... (neighbouring
    RVEs do similar work, so the threads get equal shares; iterations past the last RVE do nothing). Elsewhere
    ``(n, 1)``: the plain loop. Every RVE is computed exactly as in the plain loop, so results do not depend on it.
    """
    from taichi_bone import runtime
    threads = runtime.current().cpu_threads if runtime.is_initialised() and runtime.current().arch == "cpu" else 1
    if threads <= 1 or n <= 1:
        return int(n), 1
    return threads * max(-(-int(n) // threads), CPU_MIN_CHUNK), threads


@ti.func
def rve_index(it, n_iter, stride):
    """The RVE of iteration ``it`` of a loop planned by :func:`rve_loop` (``>= n`` for the padding iterations)."""
    per = n_iter // stride
    return (it % per) * stride + it // per


#: step-size controller: h_new = h·clip(SAFETY·err^(-1/4), FAC_MIN, FAC_MAX) (Hairer & Wanner §IV.8)
ROS_SAFETY = 0.9
ROS_FAC_MIN = 0.2
ROS_FAC_MAX = 6.0
#: relative step of the one-sided difference for ∂(Q_OC, Q_OB)/∂fbm in the Jacobian (shared with the NumPy twin)
JAC_FBM_REL_STEP = C.JAC_FBM_REL_STEP
#: |P − D| at or below this multiple of max(P, D) (16 units of round-off) counts as an exact balance in the
#: adaptive scheme (see ``net_rate``): a relative rate below 4e-15 per day changes a state by < 6e-11 in 40 years
ROUNDOFF_CANCEL = C.ROUNDOFF_CANCEL
#: absolute tolerance per component: rtol·atol_rel·max(|y at the start of the launch|, ROS_SCALE_FLOOR) with
#: floors 1e-9 pM for the cells and 1e-3 for fbm (an RVE that starts a launch at fbm = 0 may form bone again)
ROS_SCALE_FLOOR = (1e-9, 1e-9, 1e-9, 1e-9, 1e-3)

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
def load_rve(state: ti.template(), mu: ti.template(), member: ti.template(), params: ti.template(), i):
    """The constants (:func:`load_consts`) and the state vector of RVE ``i``."""
    c = load_consts(params, member[i], mu[i])
    y = vec5(0.0)
    for j in ti.static(range(5)):
        y[j] = state[i, j]
    return c, y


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
def prod_dest_sources(y, c):
    """Production P ≥ 0 and destruction D ≥ 0 of [OCp, OCa, OBp, OBa, fbm] (MODEL_SPEC §2-§4, §11), and the
    sources Q_OC, Q_OB at the clipped fbm."""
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
    return P, D, q_oc, q_ob


@ti.func
def prod_dest(y, c):
    """Production P ≥ 0 and destruction D ≥ 0 of [OCp, OCa, OBp, OBa, fbm] (MODEL_SPEC §2-§4, §11)."""
    P, D, _, _ = prod_dest_sources(y, c)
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
            nsteps: ti.i32, dt: ti.f64, scheme: ti.template(), flags: ti.types.ndarray(dtype=ti.i32, ndim=1),
            n_iter: ti.i32, stride: ti.i32):
    """Advance every RVE through ``nsteps`` substeps of ``dt`` days, in place.

    Args:
        state: (n, 5) [OCp, OCa, OBp, OBa, fbm], pM and fraction; updated in place.
        mu: (n,) mechanical stimulus, frozen during the launch.
        member: (n,) int32 ensemble member (row of ``params``) of each RVE.
        params: (K, P) packed parameters (``taichi_bone.cells.pack_parameters``).
        nsteps: number of substeps; dt: substep [day].
        scheme: 0 mprk22, 1 rk4, 2 si_euler (compile-time constant).
        flags: (n,) int32 output; 0 if every substep was fine, else ``8·substep + reason``.
        n_iter, stride: the loop plan :func:`rve_loop` ``(n)``.
    """
    ti.loop_config(block_dim=CUDA_BLOCK_DIM)
    for it in range(n_iter):                    # RVEs dealt out round-robin over the CPU threads (rve_loop)
        i = rve_index(it, n_iter, stride)
        if i < state.shape[0]:
            c, y = load_rve(state, mu, member, params, i)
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
        c, y = load_rve(state, mu, member, params, i)
        P, D = prod_dest(y, c)
        f = ti.min(ti.max(y[4], 0.0), 1.0)
        q_oc, q_ob = sources(f, c)
        for j in ti.static(range(5)):
            P_out[i, j] = P[j]
            D_out[i, j] = D[j]
        Q_out[i, 0] = q_oc
        Q_out[i, 1] = q_ob
        Q_out[i, 2] = chi_dome(f, c)


# --------------------------------------------------------------------------------------------------
# Adaptive Rosenbrock scheme (ros4)
# --------------------------------------------------------------------------------------------------
@ti.func
def jacobian(y, c, q_oc, q_ob):
    """∂(P − D)/∂y (5×5) of :func:`prod_dest` at state y (MODEL_SPEC §2-§4): analytic in the four cell
    columns; the fbm column (through the closed-form sources Q_OC, Q_OB of §5.3) by a one-sided difference.
    ``q_oc, q_ob``: the sources at the clipped fbm of y (from :func:`prod_dest_sources`). Row and column of
    fbm are 0 where fbm is pinned to a bound (:func:`fbm_pinned`)."""
    OCp = y[0]
    OCa = y[1]
    OBp = y[2]
    OBa = y[3]
    T = c.cT0 + c.cT1 * OCa
    x = c.g * OBa
    iw = 1.0 / (x * c.iOPGsat + c.DOPG)
    OPG = (c.POPG + x) * iw
    dOPG = c.g * (c.DOPG - c.POPG * c.iOPGsat) * iw * iw                 # dOPG/dOBa
    iDen = 1.0 / (1.0 + c.cR * OCp + c.kOPG * OPG)
    L = (c.cL1 * OBp + c.cL0) * iDen
    L_ocp = -L * c.cR * iDen                                            # ∂RANKL/∂OCp
    L_obp = c.cL1 * iDen                                                # ∂RANKL/∂OBp
    L_oba = -L * c.kOPG * dOPG * iDen                                   # ∂RANKL/∂OBa
    f = ti.min(ti.max(y[4], 0.0), 1.0)
    hf = JAC_FBM_REL_STEP * ti.max(f, 1e-6)
    fp = f + hf
    if fp > 1.0:
        fp = f - hf
    q_oc2, q_ob2 = sources(fp, c)
    ihf = 1.0 / (fp - f)
    i_u = 1.0 / (L + c.kOCu)
    i_p = 1.0 / (L + c.kOCp)
    i_a = 1.0 / (T + c.kOCa)
    i_b = 1.0 / (T + c.kOBu)
    i_r = 1.0 / (c.kOBp + T)
    a = L * i_u                                                         # π_act(RANKL/k_OCu)
    b = L * i_p                                                         # π_act(RANKL/k_OCp)
    r = c.kOBp * i_r                                                    # π_rep(TGFβ/k_OBp)
    dF0 = q_oc * c.kOCu * i_u * i_u - c.DOCp * c.kOCp * i_p * i_p * OCp   # ∂F_OCp/∂RANKL
    dF1 = c.DOCp * c.kOCp * i_p * i_p * OCp                             # ∂F_OCa/∂RANKL
    dr = -c.kOBp * i_r * i_r                                            # ∂π_rep/∂TGFβ
    J = mat5(0.0)
    J[0, 0] = dF0 * L_ocp - c.DOCp * b                                   # row OCp: eq. dOCpdt
    J[0, 2] = dF0 * L_obp
    J[0, 3] = dF0 * L_oba
    J[0, 4] = (q_oc2 - q_oc) * ihf * a
    J[1, 0] = dF1 * L_ocp + c.DOCp * b                                   # row OCa: eq. dOCadt
    J[1, 1] = -c.AOCa * (T * i_a + c.kOCa * i_a * i_a * c.cT1 * OCa)
    J[1, 2] = dF1 * L_obp
    J[1, 3] = dF1 * L_oba
    J[2, 1] = (q_ob * c.kOBu * i_b * i_b - c.DOBp * dr * OBp) * c.cT1    # row OBp: eq. dOBpdt
    J[2, 2] = c.POBp - c.DOBp * r
    J[2, 4] = (q_ob2 - q_ob) * ihf * T * i_b
    J[3, 1] = c.DOBp * dr * OBp * c.cT1                                  # row OBa: eq. dOBadt
    J[3, 2] = c.DOBp * r
    J[3, 3] = -c.AOBa
    J[4, 1] = -c.sfkres                                                  # row fbm: eq. fbm with s_f (§4)
    J[4, 3] = c.sfkform
    if fbm_pinned(y, c):                     # fbm held on its bound: no fbm row or column (see rhs)
        for j in ti.static(range(5)):
            J[4, j] = 0.0
            J[j, 4] = 0.0
    return J


@ti.func
def lu5(G):
    """LU factorisation of a 5×5 matrix with partial pivoting (rows swapped in full, LAPACK style).
    Returns (LU with unit-lower multipliers below the diagonal, pivot rows, reciprocal diagonal)."""
    A = G
    piv = ti.Vector([0, 0, 0, 0, 0], ti.i32)
    idiag = vec5(0.0)
    for k in ti.static(range(5)):
        p = k
        best = ti.abs(A[k, k])
        for r in ti.static(range(k + 1, 5)):
            bigger = ti.abs(A[r, k]) > best
            best = ti.select(bigger, ti.abs(A[r, k]), best)
            p = ti.select(bigger, r, p)
        piv[k] = p
        for r in ti.static(range(k + 1, 5)):          # swap rows k and p with selects (no branches to compile)
            sw = p == r
            for j in ti.static(range(5)):
                a_k = A[k, j]
                A[k, j] = ti.select(sw, A[r, j], a_k)
                A[r, j] = ti.select(sw, a_k, A[r, j])
        idiag[k] = 1.0 / A[k, k]
        for r in ti.static(range(k + 1, 5)):
            m = A[r, k] * idiag[k]
            A[r, k] = m
            for j in ti.static(range(k + 1, 5)):
                A[r, j] -= m * A[k, j]
    return A, piv, idiag


@ti.func
def lu5_solve(A, piv, idiag, b):
    """Solve (the factorised matrix of :func:`lu5`)·x = b."""
    x = b
    for k in ti.static(range(5)):          # all row swaps first (the multipliers were swapped with the rows)
        for r in ti.static(range(k + 1, 5)):
            sw = piv[k] == r
            x_k = x[k]
            x[k] = ti.select(sw, x[r], x_k)
            x[r] = ti.select(sw, x_k, x[r])
    for k in ti.static(range(5)):
        for r in ti.static(range(k + 1, 5)):
            x[r] -= A[r, k] * x[k]
    for k in ti.static(range(4, -1, -1)):
        for j in ti.static(range(k + 1, 5)):
            x[k] -= A[k, j] * x[j]
        x[k] *= idiag[k]
    return x


@ti.func
def fbm_pinned(y, c):
    """True when fbm sits on a bound and its rate points outwards (fbm ≤ 0 with resorption winning, or
    fbm ≥ 1 with formation winning): the clipped dynamics then keep fbm on the bound."""
    rate = c.sfkform * y[3] - c.sfkres * y[1]
    return (y[4] <= 0.0 and rate < 0.0) or (y[4] >= 1.0 and rate > 0.0)


@ti.func
def net_rate(P, D, y, c):
    """P − D of the clipped dynamics: 0 for a pinned fbm (:func:`fbm_pinned`), and 0 in a component whose
    production and destruction cancel to round-off (|P − D| ≤ ROUNDOFF_CANCEL·max(P, D)), so that an exact
    steady state stays exact (as in the Patankar schemes) instead of seeding the paper preset's unstable bands
    with round-off."""
    F = P - D
    for j in ti.static(range(5)):
        if ti.abs(F[j]) <= ROUNDOFF_CANCEL * ti.max(P[j], D[j]):
            F[j] = 0.0
    if fbm_pinned(y, c):
        F[4] = 0.0
    return F


@ti.func
def rhs(y, c):
    """d y/dt (MODEL_SPEC §2-§4) as the adaptive scheme sees it (:func:`net_rate`)."""
    P, D = prod_dest(y, c)
    return net_rate(P, D, y, c)


@ti.func
def rhs_and_jacobian(y, c):
    """:func:`rhs` and :func:`jacobian` at y, sharing the sources."""
    P, D, q_oc, q_ob = prod_dest_sources(y, c)
    return net_rate(P, D, y, c), jacobian(y, c, q_oc, q_ob)


@ti.func
def ros4_step(y, fy, J, c, h):
    """One ROS4 step of size h from y (f(y) = fy, Jacobian J): (y⁺, error estimate)."""
    ig = 1.0 / (h * ROS_GAMMA)
    ih = 1.0 / h
    G = -J
    for j in ti.static(range(5)):
        G[j, j] += ig
    A, piv, idiag = lu5(G)
    k1 = vec5(0.0)
    k2 = vec5(0.0)
    k3 = vec5(0.0)
    k4 = vec5(0.0)
    F = fy
    # the four stages in one runtime loop, so that rhs and the solve are inlined once each (compile time)
    for i in range(4):
        if i == 1 or i == 2:          # stage 4 reuses stage 3's f (a_4j = a_3j)
            F = rhs(y + ti.select(i == 1, ROS_A21, ROS_A31) * k1 + ti.select(i == 1, 0.0, ROS_A32) * k2, c)
        c1 = ti.select(i == 1, ROS_C21, ti.select(i == 2, ROS_C31, ti.select(i == 3, ROS_C41, 0.0)))
        c2 = ti.select(i == 2, ROS_C32, ti.select(i == 3, ROS_C42, 0.0))
        c3 = ti.select(i == 3, ROS_C43, 0.0)
        x = lu5_solve(A, piv, idiag, F + ih * (c1 * k1 + c2 * k2 + c3 * k3))
        if i == 0:
            k1 = x
        elif i == 1:
            k2 = x
        elif i == 2:
            k3 = x
        else:
            k4 = x
    ynew = y + ROS_M[0] * k1 + ROS_M[1] * k2 + ROS_M[2] * k3 + ROS_M[3] * k4
    err = ROS_E[0] * k1 + ROS_E[1] * k2 + ROS_E[2] * k3 + ROS_E[3] * k4
    return ynew, err


@ti.func
def ros4_segment(y, c, span, h, rtol, atol_rel, max_steps):
    """Advance one RVE by ``span`` days from y with first trial step ``min(h, span)``: the step-size control of
    :func:`advance_adaptive`. Returns ``(y, h, accepted, rejected, flag)``, h being the next proposal."""
    atol = vec5(0.0)
    for j in ti.static(range(5)):
        atol[j] = rtol * atol_rel * ti.max(ti.abs(y[j]), ROS_SCALE_FLOOR[j])
    fy = vec5(0.0)
    J = mat5(0.0)
    fresh = True              # f and J are evaluated at the top of the loop only (one inlined copy)
    t = ti.cast(0.0, ti.f64)
    h = ti.min(h, span)
    nacc = 0
    nrej = 0
    flag = 0
    while span - t > 1e-12 * span:
        if fresh:
            fy, J = rhs_and_jacobian(y, c)
            fresh = False
        last = h >= (span - t) * (1.0 - 1e-9)
        hh = h
        if last:
            hh = span - t
        ynew, err = ros4_step(y, fy, J, c, hh)
        # error of the clipped solution: where both the 4th- and the 3rd-order state cross a bound (fbm
        # below 0 or above 1 in the instability bands) the clipped states agree and the step is exact
        yc = clip_state(ynew)
        dc = yc - clip_state(ynew - err)
        en = ti.cast(0.0, ti.f64)
        bad = not finite(ynew)
        for j in ti.static(range(5)):
            sc = atol[j] + rtol * ti.max(ti.abs(y[j]), ti.abs(yc[j]))
            en += (dc[j] / sc) ** 2
            if ti.static(j < 4):
                if ynew[j] < -sc:
                    bad = True
        en = ti.sqrt(en / 5.0)
        if ti.math.isnan(en) or ti.math.isinf(en):
            bad = True
        fac = ti.cast(ROS_FAC_MAX, ti.f64)
        if en > 0.0 and not bad:
            fac = ti.min(ROS_FAC_MAX, ti.max(ROS_FAC_MIN, ROS_SAFETY / ti.sqrt(ti.sqrt(en))))
        if not bad and en <= 1.0:
            y = yc
            t = span if last else t + hh
            nacc += 1
            fresh = True
            h = ti.max(h, hh * fac) if last else hh * fac
        else:
            nrej += 1
            h = hh * (ROS_FAC_MIN if bad else ti.min(fac, 1.0))
            if nacc + nrej >= max_steps or h < 1e-12 * span:
                flag = 8 * nacc + (FLAG_NONFINITE if bad else FLAG_STIFF)
                break
        if nacc + nrej >= max_steps and span - t > 1e-12 * span:
            flag = 8 * nacc + FLAG_STIFF
            break
    return y, h, nacc, nrej, flag


@ti.kernel
def advance_adaptive(state: ti.types.ndarray(dtype=ti.f64, ndim=2), mu: ti.types.ndarray(dtype=ti.f64, ndim=1),
                     member: ti.types.ndarray(dtype=ti.i32, ndim=1),
                     params: ti.types.ndarray(dtype=ti.f64, ndim=2), spans: ti.types.ndarray(dtype=ti.f64, ndim=1),
                     hstep: ti.types.ndarray(dtype=ti.f64, ndim=1), rtol: ti.f64, atol_rel: ti.f64,
                     max_steps: ti.i32, out: ti.types.ndarray(dtype=ti.f64, ndim=3),
                     hout: ti.types.ndarray(dtype=ti.f64, ndim=2), flags: ti.types.ndarray(dtype=ti.i32, ndim=2),
                     steps: ti.types.ndarray(dtype=ti.i32, ndim=3), n_iter: ti.i32, stride: ti.i32):
    """Advance every RVE through consecutive segments of ``spans[s]`` days with the adaptive ROS4 scheme,
    writing the state at the end of every segment (one launch for all the output times of a mechanics interval).

    In each segment each RVE starts with step ``min(h, span)`` and controls its own step size: a step is accepted
    when the RMS over the five components of ``e_j / (atol_j + rtol·max(|y_j|, |y⁺_j|))`` is ≤ 1, where ``e`` is
    the difference of the clipped 4th- and 3rd-order states (so a bound that both cross costs no step size) and
    ``atol_j = rtol·atol_rel·max(|y_j(segment start)|, ROS_SCALE_FLOOR[j])``; a step whose state is non-finite or
    has a cell density below ``−(atol_j + rtol·|y_j|)`` is rejected. After each accepted step fbm is clipped to
    [0, 1] and the cells to ≥ 0 (as the fixed-substep schemes). The step size ``h`` is part of the integrator's
    state: each segment starts from the last proposal of the previous one (not cut to its end), and ``hout``
    returns it, so that a launch of S segments gives bit for bit the result of S launches of one segment.

    Args:
        state: (n, 5) [OCp, OCa, OBp, OBa, fbm] at the start (read only; ``out[0]`` may alias it).
        mu, member, params: as :func:`advance`.
        spans: (S,) segment lengths [day]; hstep: (n,) first trial step of each RVE [day].
        rtol, atol_rel: tolerances (see above).
        max_steps: step budget (accepted + rejected) per RVE and segment.
        out: (S, n, 5) written: the state at the end of every segment.
        hout: (S, n) written: each RVE's step proposal at the end of every segment.
        flags: (S, n) int32 written: 0, or ``8·accepted + reason`` (FLAG_STIFF: the step budget ran out or the
            step fell below 1e-12·span; FLAG_NONFINITE: the last trial state was non-finite); an RVE that failed
            stops there (its later segments keep the state it reached, with no steps).
        steps: (S, n, 2) int32 written: accepted and rejected steps of each RVE in every segment.
        n_iter, stride: the loop plan :func:`rve_loop` ``(n)``.
    """
    ti.loop_config(block_dim=CUDA_BLOCK_DIM)
    for it in range(n_iter):                    # RVEs dealt out round-robin over the CPU threads (rve_loop)
        i = rve_index(it, n_iter, stride)
        if i < state.shape[0]:
            c, y = load_rve(state, mu, member, params, i)
            h = hstep[i]
            failed = False
            for s in range(spans.shape[0]):
                nacc = 0
                nrej = 0
                flag = 0
                if not failed and spans[s] > 0.0:
                    y, h, nacc, nrej, flag = ros4_segment(y, c, spans[s], h, rtol, atol_rel, max_steps)
                    failed = flag != 0
                for j in ti.static(range(5)):
                    out[s, i, j] = y[j]
                hout[s, i] = h
                flags[s, i] = flag
                steps[s, i, 0] = nacc
                steps[s, i, 1] = nrej


@ti.kernel
def jacobian_kernel(state: ti.types.ndarray(dtype=ti.f64, ndim=2), mu: ti.types.ndarray(dtype=ti.f64, ndim=1),
                    member: ti.types.ndarray(dtype=ti.i32, ndim=1), params: ti.types.ndarray(dtype=ti.f64, ndim=2),
                    J_out: ti.types.ndarray(dtype=ti.f64, ndim=3)):
    """Test kernel: the Jacobian (n, 5, 5) of :func:`jacobian` at given states."""
    for i in range(state.shape[0]):
        c, y = load_rve(state, mu, member, params, i)
        q_oc, q_ob = sources(ti.min(ti.max(y[4], 0.0), 1.0), c)
        J = jacobian(y, c, q_oc, q_ob)
        for r, s in ti.static(ti.ndrange(5, 5)):
            J_out[i, r, s] = J[r, s]


@ti.kernel
def lu5_kernel(G: ti.types.ndarray(dtype=ti.f64, ndim=3), b: ti.types.ndarray(dtype=ti.f64, ndim=2),
               x_out: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    """Test kernel: solve G[i]·x = b[i] with :func:`lu5` and :func:`lu5_solve`."""
    for i in range(G.shape[0]):
        M = mat5(0.0)
        v = vec5(0.0)
        for r, s in ti.static(ti.ndrange(5, 5)):
            M[r, s] = G[i, r, s]
        for r in ti.static(range(5)):
            v[r] = b[i, r]
        A, piv, idiag = lu5(M)
        x = lu5_solve(A, piv, idiag, v)
        for r in ti.static(range(5)):
            x_out[i, r] = x[r]

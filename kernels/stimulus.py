"""Taichi versions of the mechanical stimulus and its coupling (paper eqs. (mech-stimulus),
(kappa_eq), (proliferation_eq); docs/model.md §9). NumPy twins: :mod:`taichi_bone.stimulus`.

The ``ti.func`` helpers are used inside the cell kernels (:mod:`taichi_bone.kernels.cells`);
:func:`mu_kernel` evaluates μ over a whole array of RVEs.
"""
import taichi as ti


@ti.func
def beta_rankl_mech(mu, kappa):
    """β_RANKL^mech [pM/day] = −κ μ if μ ≤ 0, else 0 (eq. kappa_eq)."""
    out = 0.0
    if mu <= 0.0:
        out = -kappa * mu
    return out


@ti.func
def p_obp_mech(mu, P_OBp, lam):
    """P_OBp(μ) [1/day] = P (1 + min(λ μ, 1)) if μ > 0, else P (eq. proliferation_eq)."""
    out = P_OBp
    if mu > 0.0:
        out = P_OBp * (1.0 + ti.min(lam * mu, 1.0))
    return out


@ti.kernel
def mu_kernel(psi: ti.types.ndarray(dtype=ti.f64, ndim=1), psi0: ti.types.ndarray(dtype=ti.f64, ndim=1),
              K: ti.f64, mu: ti.types.ndarray(dtype=ti.f64, ndim=1)):
    """μ = (Ψ − Ψ₀)/(Ψ₀ + K) for every RVE (eq. mech-stimulus). Shapes (n,); K in GPa."""
    for i in range(psi.shape[0]):
        mu[i] = (psi[i] - psi0[i]) / (psi0[i] + K)


@ti.kernel
def coupling_kernel(mu: ti.types.ndarray(dtype=ti.f64, ndim=1), kappa: ti.f64, P_OBp: ti.f64, lam: ti.f64,
                    beta_mech: ti.types.ndarray(dtype=ti.f64, ndim=1),
                    p_obp: ti.types.ndarray(dtype=ti.f64, ndim=1)):
    """β_RANKL^mech(μ) and P_OBp(μ) for every RVE (test and diagnostic kernel). Shapes (n,)."""
    for i in range(mu.shape[0]):
        beta_mech[i] = beta_rankl_mech(mu[i], kappa)
        p_obp[i] = p_obp_mech(mu[i], P_OBp, lam)


def mu_taichi(psi_GPa, psi0_GPa, K_GPa: float = 1e-6):
    """Host wrapper of :func:`mu_kernel`: μ for 1-D float64 arrays (Taichi initialised by the caller)."""
    import numpy as np

    psi = np.ascontiguousarray(psi_GPa, dtype=np.float64).ravel()
    psi0 = np.ascontiguousarray(psi0_GPa, dtype=np.float64).ravel()
    out = np.empty_like(psi)
    mu_kernel(psi, psi0, float(K_GPa), out)
    return out

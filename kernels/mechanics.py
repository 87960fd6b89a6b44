"""Taichi kernels of the mechanical chain: per-node Mori-Tanaka homogenisation (MODEL_SPEC §7; paper §2.1,
eqs. cmacro, micro-sed), deterministic section integrals of generalised beam theory and the strain and
strain-energy field (MODEL_SPEC §8; paper App. C, eqs. Bernoulli, macro-sed, micro-sed).

NumPy twins: :func:`taichi_bone.micromechanics.mori_tanaka` (homogenisation) and
:func:`taichi_bone.beam.solve_beam_numpy` (reductions, strain and SED field).

Batch axis: every per-node array has shape (K, n), for K ensemble members (parameter sets) sharing one
node list; node coordinates are (n,) and shared. A single section is K = 1.

All arrays are float64 NumPy arrays (or ``ti.ndarray``); the kernels compile once for any (K, n).

Reductions are bitwise reproducible run to run and for any thread count: the nodes are cut into
fixed-size chunks of :data:`CHUNK` nodes; each (member, chunk) pair is summed serially in f64 by one
thread, then each member's chunk sums are added serially in chunk order. No atomics.
"""
import taichi as ti

#: Nodes per reduction chunk (fixed, so that the summation order never depends on the machine).
CHUNK = 256
#: Number of section moments returned by :func:`section_moments`.
N_MOMENTS = 6

mat3 = ti.types.matrix(3, 3, ti.f64)
vec3 = ti.types.vector(3, ti.f64)


def n_chunks(n: int) -> int:
    """Number of reduction chunks for n nodes (the size of axis 1 of the ``partial`` buffer)."""
    return max(1, (int(n) + CHUNK - 1) // CHUNK)


@ti.func
def _load_block(blocks: ti.template(), b: ti.i32) -> mat3:
    m = mat3(0.0)
    for i, j in ti.static(ti.ndrange(3, 3)):
        m[i, j] = blocks[b, i, j]
    return m


@ti.kernel
def homogenise(fbm: ti.types.ndarray(dtype=ti.f64, ndim=2),
               blocks: ti.types.ndarray(dtype=ti.f64, ndim=3),
               out: ti.types.ndarray(dtype=ti.f64, ndim=3)):
    """Mori-Tanaka tissue stiffness and bone-matrix SED coefficient per node (MODEL_SPEC §7).

    Args:
        fbm: (K, n) bone volume fraction in [0, 1].
        blocks: (3, 3, 3) constant normal 3x3 blocks ``[c_bm, c_vas, P]`` (GPa, GPa, 1/GPa), from
            :func:`taichi_bone.micromechanics.normal_blocks`.
        out: (4, K, n) written: ``out[0] = C1111``, ``out[1] = C1122``, ``out[2] = C1133`` (GPa; the first
            Mandel column of C_tissue, = the first row by symmetry) and ``out[3] = W`` (GPa), with
            ``Ψ_micro = W ε_xx²``.
    """
    for k, i in ti.ndrange(fbm.shape[0], fbm.shape[1]):
        c_bm = _load_block(blocks, 0)
        c_vas = _load_block(blocks, 1)
        P = _load_block(blocks, 2)
        I3 = ti.Matrix.identity(ti.f64, 3)
        f = fbm[k, i]
        fv = 1.0 - f
        A_inf = (I3 + P @ (c_vas - c_bm)).inverse()      # A_vas^∞ = [I + P:(c_vas − c_bm)]⁻¹
        A_bm = (fv * A_inf + f * I3).inverse()            # A_bm = [f_vas A_vas^∞ + f_bm I]⁻¹
        a = vec3(A_bm[0, 0], A_bm[1, 0], A_bm[2, 0])       # ε_bm = A_bm[:, 1] ε_xx (uniaxial strain)
        ca = c_bm @ a
        col = f * ca + fv * (c_vas @ (A_inf @ a))          # C[:, 1] = f_bm c_bm A_bm e1 + f_vas c_vas A_vas e1
        out[0, k, i] = col[0]
        out[1, k, i] = col[1]
        out[2, k, i] = col[2]
        out[3, k, i] = 0.5 * a.dot(ca)                     # W = ½ aᵀ c_bm a   [P eq. micro-sed]


@ti.kernel
def section_moments(E: ti.types.ndarray(dtype=ti.f64, ndim=2),
                    y: ti.types.ndarray(dtype=ti.f64, ndim=1),
                    z: ti.types.ndarray(dtype=ti.f64, ndim=1),
                    origin: ti.types.ndarray(dtype=ti.f64, ndim=2),
                    dA: ti.f64,
                    partial: ti.types.ndarray(dtype=ti.f64, ndim=3),
                    out: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    """Modulus-weighted section moments about a per-member origin (MODEL_SPEC §8 steps 1-2).

    With ``y' = y − origin[k, 0]`` and ``z' = z − origin[k, 1]``, writes
    ``out[k] = ΔA·(Σ E, Σ E y', Σ E z', Σ E y'², Σ E z'², Σ E y' z')``, i.e. EA, the first moments and
    H_yy, H_zz, H_yz (in N, N·m, N·m² when E is in Pa and lengths in m).

    Args:
        E: (K, n) modulus C1111 per node (Pa).
        y, z: (n,) node coordinates (m).
        origin: (K, 2) reference point (m): zeros for the first pass, the normal-force centre for the second.
        dA: area element (m²).
        partial: (K, n_chunks(n), 6) scratch buffer for the chunk sums.
        out: (K, 6) written.
    """
    n = E.shape[1]
    for k, c in ti.ndrange(E.shape[0], partial.shape[1]):
        s = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dt=ti.f64)
        y0 = origin[k, 0]
        z0 = origin[k, 1]
        for i in range(c * CHUNK, ti.min((c + 1) * CHUNK, n)):   # serial within the chunk
            e = E[k, i]
            yy = y[i] - y0
            zz = z[i] - z0
            s += ti.Vector([e, e * yy, e * zz, e * yy * yy, e * zz * zz, e * yy * zz], dt=ti.f64)
        for q in ti.static(range(N_MOMENTS)):
            partial[k, c, q] = s[q]
    for k in range(E.shape[0]):
        t = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dt=ti.f64)
        for c in range(partial.shape[1]):                           # serial over chunks, in order
            for q in ti.static(range(N_MOMENTS)):
                t[q] += partial[k, c, q]
        for q in ti.static(range(N_MOMENTS)):
            out[k, q] = t[q] * dA


@ti.kernel
def strain_energy(C1111: ti.types.ndarray(dtype=ti.f64, ndim=2),
                  W: ti.types.ndarray(dtype=ti.f64, ndim=2),
                  y: ti.types.ndarray(dtype=ti.f64, ndim=1),
                  z: ti.types.ndarray(dtype=ti.f64, ndim=1),
                  sol: ti.types.ndarray(dtype=ti.f64, ndim=2),
                  out: ti.types.ndarray(dtype=ti.f64, ndim=3)):
    """Tissue strain, stress and strain energy densities per node (MODEL_SPEC §8 step 4, §7).

    Args:
        C1111: (K, n) tissue modulus (GPa).
        W: (K, n) bone-matrix SED coefficient (GPa).
        y, z: (n,) fixed node coordinates (m).
        sol: (K, 5) per member ``(ε₁, κ₂ [1/m], κ₃ [1/m], y_NC [m], z_NC [m])``.
        out: (4, K, n) written: ``ε_xx``, ``σ_xx`` (GPa), ``Ψ_tissue`` (GPa), ``Ψ_micro`` (GPa).
    """
    for k, i in ti.ndrange(C1111.shape[0], C1111.shape[1]):
        yy = y[i] - sol[k, 3]
        zz = z[i] - sol[k, 4]
        eps = sol[k, 0] - sol[k, 2] * yy + sol[k, 1] * zz     # [P eq. Bernoulli]
        c = C1111[k, i]
        out[0, k, i] = eps
        out[1, k, i] = c * eps                                 # σ_xx = C1111 ε_xx
        out[2, k, i] = 0.5 * c * eps * eps                     # Ψ_tissue = ½ C1111 ε_xx²   [P eq. macro-sed]
        out[3, k, i] = W[k, i] * eps * eps                     # Ψ_micro = W ε_xx²          [P eq. micro-sed]

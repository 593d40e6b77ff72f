"""The numba kernels of the compiled EKF step: prediction, linearised measurement, Joseph posterior.

* :func:`ekf_predict_kernel`: state and variational equations by the RK4 of
  :func:`hil.estimation.orbit_kernels.rk4_stm`, Φ and Γ assembled, ``P̄ = Φ P Φᵀ + Γ Q Γᵀ``,
  ``C = P Φᵀ``, Cholesky.
* :func:`ekf_measurement_kernel`: ``h``, ``H`` (analytic field gradient, ring current,
  :func:`ring_current_terms`, :func:`measurement_jacobian`), ``H P̄ Hᵀ`` and ``P̄ Hᵀ``.
* :func:`ekf_posterior_kernel`: ``x̂ = x̄ + K ν`` and the Joseph form, symmetrised and factored.

``lay`` is the process layout tuple of :mod:`hil.estimation.compiled_ukf`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from hil.estimation.compiled_common import gain_step, mat_mul, minus_product, ring_basis, symmetrise_factor
from hil.estimation.orbit_kernels import rk4_stm
from hil.geomag.igrf import field_gradient_at_point
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = [
    "add_product",
    "ekf_measurement_kernel",
    "ekf_posterior_kernel",
    "ekf_predict_kernel",
    "mat3_mul",
    "measurement_jacobian",
    "ring_current_terms",
]


@njit(cache=True, inline="always")
def mat3_mul(A, B, out):  # pragma: no cover - compiled
    """``out = A B`` (3, 3), each entry A[i, 0] B[0, j] + A[i, 1] B[1, j] + A[i, 2] B[2, j]."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True, inline="always")
def add_product(T, A, B):  # pragma: no cover - compiled
    """``T += A Bᵀ`` entry by entry (each product sum Σ_k A[i, k] B[j, k] formed first, from 0.0); ``T``."""
    for i in range(T.shape[0]):
        for j in range(T.shape[1]):
            s = 0.0
            for k in range(A.shape[1]):
                s += A[i, k] * B[j, k]
            T[i, j] = T[i, j] + s
    return T


@njit(cache=True)
def ekf_predict_kernel(x, P, Qw, lay, phi_ext, gam_ext, nsub, h, j_st, ms_all, suns_all, moons_all, grav, hp,
                       fp, ip, x1, P1, C, L1):  # pragma: no cover - compiled
    """``x̄ = F(x, 0)``; Φ, Γ by the variational RK4; ``C = P Φᵀ``; ``P̄ = Φ C + Γ Q Γᵀ`` (symmetrised),
    its Cholesky factor.  The stage geometry is row ``j_st`` of ``ms_all``, ``suns_all``, ``moons_all``
    (:meth:`hil.estimation.compiled_stages.StageArrays.get_block`)."""
    nd, has_b, i_bias, n_bias, _, j_wbias, i_ext, n_ext, j_wext, _, _ = lay
    n = x.shape[0]
    q = Qw.shape[0]
    qd = 3 + (1 if has_b else 0)
    y1, z = rk4_stm(x, nd, has_b, nsub, h, ms_all[j_st], suns_all[j_st], moons_all[j_st], grav, hp, fp, ip)
    Phi = np.zeros((n, n))
    for i in range(n):
        Phi[i, i] = 1.0
    G = np.zeros((n, q))
    for i in range(n):
        x1[i] = x[i]
    for i in range(nd):
        x1[i] = y1[i]
        for j in range(nd):
            Phi[i, j] = z[i, j]
        for j in range(qd):
            G[i, j] = z[i, nd + j]
    for i in range(n_bias):
        G[i_bias + i, j_wbias + i] = 1.0
    for i in range(n_ext):
        x1[i_ext + i] = phi_ext * x[i_ext + i]
        Phi[i_ext + i, i_ext + i] = phi_ext
        G[i_ext + i, j_wext + i] = gam_ext
    mat_mul(P, Phi, True, C)
    GQ = np.empty((n, q))
    mat_mul(G, Qw, False, GQ)
    Pp = np.empty((n, n))
    mat_mul(Phi, C, False, Pp)
    return symmetrise_factor(add_product(Pp, GQ, G), P1, L1)


@njit(cache=True, inline="always")
def ring_current_terms(x, ri, M, Cm, i_ext, axis, qi, u, dudr, ec):  # pragma: no cover - compiled
    """The ring current e (state ``i_ext``) at the ITRF point ``ri`` (m): ``ec`` = C E (3,) nT per nT,
    ``u`` += e C E, ``dudr`` += e C (∂E/∂r) M (:func:`hil.geomag.external.ring_current_gradient_itrf`)."""
    qe = x[i_ext]
    ev = np.empty(3)
    ring_basis(ri[0], ri[1], ri[2], axis[0], axis[1], axis[2], qi, ev)
    for i in range(3):
        ec[i] = Cm[i, 0] * ev[0] + Cm[i, 1] * ev[1] + Cm[i, 2] * ev[2]
        u[i] += qe * ec[i]
    rn = math.sqrt(ri[0] * ri[0] + ri[1] * ri[1] + ri[2] * ri[2])
    dr = axis[0] * ri[0] + axis[1] * ri[1] + axis[2] * ri[2]
    k3 = qi * IGRF_REFERENCE_RADIUS_M ** 3
    ge = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            g = (3.0 * (ri[i] * axis[j] + (dr if i == j else 0.0) + axis[i] * ri[j]) / rn ** 5
                 - 15.0 * dr * ri[i] * ri[j] / rn ** 7)
            ge[i, j] = k3 * g
    gm2 = np.empty((3, 3))
    mat3_mul(ge, M, gm2)
    cgm = np.empty((3, 3))
    mat3_mul(Cm, gm2, cgm)
    for i in range(3):
        for j in range(3):
            dudr[i, j] += qe * cgm[i, j]


@njit(cache=True, inline="always")
def measurement_jacobian(u, dudr, ec, vector, i_bias, n_bias, i_ext, y, H):  # pragma: no cover - compiled
    """``y`` = u (vector) or |u| and its ``H`` (m, n) from u (3,) nT, ∂u/∂r ``dudr`` (3, 3) nT/m and, with
    a ring-current state at ``i_ext`` (≥ 0), ∂u/∂e = ``ec``; the first ``n_bias`` biases from
    ``i_bias`` enter u with unit weight."""
    m = y.shape[0]
    for a in range(m):
        for j in range(H.shape[1]):
            H[a, j] = 0.0
    if vector:
        for a in range(3):
            y[a] = u[a]
            for j in range(3):
                H[a, j] = dudr[a, j]
        for i in range(n_bias):
            H[i, i_bias + i] = 1.0
        if i_ext >= 0:
            for a in range(3):
                H[a, i_ext] = ec[a]
        return
    norm = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    y[0] = norm
    uh = np.empty(3)
    for i in range(3):
        uh[i] = u[i] / norm
    for j in range(3):
        H[0, j] = uh[0] * dudr[0, j] + uh[1] * dudr[1, j] + uh[2] * dudr[2, j]
    for i in range(n_bias):
        H[0, i_bias + i] = uh[i]
    if i_ext >= 0:
        H[0, i_ext] = uh[0] * ec[0] + uh[1] * ec[1] + uh[2] * ec[2]


@njit(cache=True)
def ekf_measurement_kernel(x, P, M, Cm, cb, cg, nmax, i_bias, n_bias_obs, i_ext, axis, qi, vector, y, H, Pyy,
                           PHt):  # pragma: no cover - compiled
    """h(x) ``y (m,)``, ``H (m, n)`` (module docstring of field_measurement), ``H P Hᵀ``, ``P Hᵀ``; u contains
    the first ``n_bias_obs`` biases from ``i_bias``."""
    ri = np.empty(3)
    for i in range(3):
        ri[i] = M[i, 0] * x[0] + M[i, 1] * x[1] + M[i, 2] * x[2]
    work = np.empty((2, nmax + 3, nmax + 3))
    bi = np.empty(3)
    G = np.empty((3, 3))
    field_gradient_at_point(ri[0], ri[1], ri[2], cb, cg, nmax, work, bi, G)
    u = np.empty(3)
    for i in range(3):
        u[i] = Cm[i, 0] * bi[0] + Cm[i, 1] * bi[1] + Cm[i, 2] * bi[2]
        if i < n_bias_obs:
            u[i] += x[i_bias + i]
    # dudr = C G M
    GM = np.empty((3, 3))
    mat3_mul(G, M, GM)
    dudr = np.empty((3, 3))
    mat3_mul(Cm, GM, dudr)
    ec = np.zeros(3)
    if i_ext >= 0:
        ring_current_terms(x, ri, M, Cm, i_ext, axis, qi, u, dudr, ec)
    measurement_jacobian(u, dudr, ec, vector, i_bias, n_bias_obs, i_ext, y, H)
    mat_mul(P, H, True, PHt)
    mat_mul(H, PHt, False, Pyy)


@njit(cache=True)
def ekf_posterior_kernel(x, P, K, S, Pyy, H, nu, x1, P1, L1):  # pragma: no cover - compiled
    """``x̂ = x̄ + K ν``; Joseph form ``(I − K H) P̄ (I − K H)ᵀ + K R_eff Kᵀ``, ``R_eff = S − H P̄ Hᵀ``."""
    n = x.shape[0]
    m = nu.shape[0]
    gain_step(x, K, nu, x1)
    A = np.empty((n, n))
    minus_product(np.eye(n), K, H, False, A)
    AP = np.empty((n, n))
    mat_mul(A, P, False, AP)
    R_eff = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            R_eff[a, b] = S[a, b] - Pyy[a, b]
    KR = np.empty((n, m))
    mat_mul(K, R_eff, False, KR)
    Pp = np.empty((n, n))
    mat_mul(AP, A, True, Pp)
    return symmetrise_factor(add_product(Pp, KR, K), P1, L1)

"""The numba kernels of the compiled EKF step: prediction, linearised measurement, Joseph posterior.

* :func:`ekf_predict_kernel`: state and variational equations by the RK4 of
  :func:`hil.estimation.orbit_kernels.rk4_stm`, Φ and Γ assembled, ``P̄ = Φ P Φᵀ + Γ Q Γᵀ``,
  ``C = P Φᵀ``, Cholesky.
* :func:`ekf_measurement_kernel`: ``h``, ``H`` (analytic field gradient, ring current,
  :func:`ring_current_terms`, :func:`measurement_jacobian`), ``H P̄ Hᵀ`` and ``P̄ Hᵀ``.
* :func:`ekf_corrected_measurement_kernel`: the same with the field-model corrections and rotation of a
  :class:`~hil.estimation.field_measurement.CorrectionTables` (:func:`correction_terms`): their unit
  fields are the columns of H, and their gradient, as in the reference, is the central difference of
  their sum over ±1 m.
* :func:`ekf_posterior_kernel`: ``x̂ = x̄ + K ν`` and the Joseph form, symmetrised and factored.

``lay`` is the process layout tuple of :mod:`hil.estimation.compiled_ukf`.
"""

from __future__ import annotations

import math

import numpy as np

from hil._jit import njit
from hil.estimation.compiled_common import gain_step, mat_mul, minus_product, ring_basis, symmetrise_factor
from hil.estimation.compiled_ukf import solid_harmonics
from hil.estimation.field_measurement import CORRECTION_GRADIENT_STEP_M
from hil.estimation.orbit_kernels import rk4_stm
from hil.geomag.igrf import field_gradient_at_point
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = [
    "add_product",
    "add_rotated",
    "correction_terms",
    "ekf_corrected_measurement_kernel",
    "ekf_measurement_kernel",
    "ekf_posterior_kernel",
    "ekf_predict_kernel",
    "field_terms",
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
def add_rotated(dudr, Cm, X, M, scale):  # pragma: no cover - compiled
    """``dudr`` += scale · C X M (3, 3): an ITRF gradient ``X`` [nT/m] taken to the body frame (C) and
    to J2000 positions (M)."""
    XM = np.empty((3, 3))
    mat3_mul(X, M, XM)
    CXM = np.empty((3, 3))
    mat3_mul(Cm, XM, CXM)
    for i in range(3):
        for j in range(3):
            dudr[i, j] += scale * CXM[i, j]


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
    add_rotated(dudr, Cm, ge, M, qe)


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


@njit(cache=True, inline="always")
def field_terms(x, M, Cm, cb, cg, nmax, i_bias, n_bias_obs, ri, u, dudr):  # pragma: no cover - compiled
    """The model field at the state: ``ri`` (3,) = M r (ITRF, m), ``u`` (3,) = C B(ri) + b (body frame, nT;
    the first ``n_bias_obs`` biases from ``i_bias``) and ``dudr`` (3, 3) = C G M (nT/m), G the analytic
    field gradient of the synthesis ``cb``, ``cg``."""
    for i in range(3):
        ri[i] = M[i, 0] * x[0] + M[i, 1] * x[1] + M[i, 2] * x[2]
    work = np.empty((2, nmax + 3, nmax + 3))
    bi = np.empty(3)
    G = np.empty((3, 3))
    field_gradient_at_point(ri[0], ri[1], ri[2], cb, cg, nmax, work, bi, G)
    for i in range(3):
        u[i] = Cm[i, 0] * bi[0] + Cm[i, 1] * bi[1] + Cm[i, 2] * bi[2]
        if i < n_bias_obs:
            u[i] += x[i_bias + i]
    GM = np.empty((3, 3))
    mat3_mul(G, M, GM)
    mat3_mul(Cm, GM, dudr)


@njit(cache=True)
def ekf_measurement_kernel(x, P, M, Cm, cb, cg, nmax, i_bias, n_bias_obs, i_ext, axis, qi, vector, y, H, Pyy,
                           PHt):  # pragma: no cover - compiled
    """h(x) ``y (m,)``, ``H (m, n)`` (module docstring of field_measurement), ``H P Hᵀ``, ``P Hᵀ``; u contains
    the first ``n_bias_obs`` biases from ``i_bias``."""
    ri = np.empty(3)
    u = np.empty(3)
    dudr = np.empty((3, 3))
    field_terms(x, M, Cm, cb, cg, nmax, i_bias, n_bias_obs, ri, u, dudr)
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



@njit(cache=True, inline="always")
def correction_terms(x, ri, nmax, i_corr, n_corr, ent_idx, ent_v, cb_rot, i_rot, Cm, u, dudr, M,
                     basis_c):  # pragma: no cover - compiled
    """The field-model corrections at the ITRF point ``ri`` (m): ``basis_c`` (K, 3) = C B_k, the body-frame
    field of a unit of each correction (the ``n_corr`` coefficients from state ``i_corr``, then the
    rotation ψ at ``i_rot`` per µrad when ``i_rot`` ≥ 0); ``u`` += Σ_k c_k C B_k; ``dudr`` += C D M, D the
    central difference over ±:data:`CORRECTION_GRADIENT_STEP_M` of Σ_k c_k B_k along each ITRF axis.
    ``ent_idx`` (5, E) = (k, j, i, n, m) and ``ent_v`` (E,) are the tables' sparse unit-coefficient
    entries, ``cb_rot`` the rotation's synthesis."""
    npt = 7  # ri, then ri + h e_j and ri − h e_j for j = 0, 1, 2
    h = CORRECTION_GRADIENT_STEP_M
    pts = np.empty((3, npt))
    for p in range(npt):
        for i in range(3):
            pts[i, p] = ri[i]
    for j in range(3):
        pts[j, 1 + 2 * j] = ri[j] + h
        pts[j, 2 + 2 * j] = ri[j] - h
    V = np.empty((nmax + 2, nmax + 2, npt))
    W = np.empty((nmax + 2, nmax + 2, npt))
    solid_harmonics(pts, nmax, V, W)
    K = basis_c.shape[0]
    basis = np.zeros((K, 3, npt))
    for e in range(ent_v.shape[0]):
        k = ent_idx[0, e]
        ii = ent_idx[2, e]
        nn = ent_idx[3, e]
        mm = ent_idx[4, e]
        v = ent_v[e]
        if ent_idx[1, e] == 0:
            for p in range(npt):
                basis[k, ii, p] += v * V[nn, mm, p]
        else:
            for p in range(npt):
                basis[k, ii, p] += v * W[nn, mm, p]
    c = np.empty(K)
    for k in range(n_corr):
        c[k] = x[i_corr + k]
    if i_rot >= 0:
        c[n_corr] = x[i_rot]
        for ii in range(3):
            for nn in range(nmax + 2):
                for mm in range(nn + 1):
                    r0 = cb_rot[ii, 0, nn, mm]
                    r1 = cb_rot[ii, 1, nn, mm]
                    for p in range(npt):
                        basis[n_corr, ii, p] += r0 * V[nn, mm, p] + r1 * W[nn, mm, p]
    for k in range(K):
        for i in range(3):
            basis_c[k, i] = Cm[i, 0] * basis[k, 0, 0] + Cm[i, 1] * basis[k, 1, 0] + Cm[i, 2] * basis[k, 2, 0]
    for i in range(3):
        s = 0.0
        for k in range(K):
            s += c[k] * basis_c[k, i]
        u[i] += s
    D = np.empty((3, 3))
    for j in range(3):
        for i in range(3):
            bp = 0.0
            bm = 0.0
            for k in range(K):
                bp += c[k] * basis[k, i, 1 + 2 * j]
                bm += c[k] * basis[k, i, 2 + 2 * j]
            D[i, j] = (bp - bm) / (2.0 * h)
    add_rotated(dudr, Cm, D, M, 1.0)


@njit(cache=True)
def ekf_corrected_measurement_kernel(x, P, M, Cm, cb, cg, nmax, i_bias, n_bias_obs, i_ext, axis, qi, vector,
                                     i_corr, n_corr, ent_idx, ent_v, cb_rot, i_rot, y, H, Pyy,
                                     PHt):  # pragma: no cover - compiled
    """:func:`ekf_measurement_kernel` with the field-model corrections (:func:`correction_terms`):
    u = C (B + Σ_k c_k B_k) + b [+ e C E], H gains the columns ∂h/∂c_k (C B_k, projected on u/|u| for
    |B|) and the corrections' gradient in its position columns, as
    :meth:`hil.estimation.field_measurement.FieldMeasurementModel.predict_with_jacobian`."""
    ri = np.empty(3)
    u = np.empty(3)
    dudr = np.empty((3, 3))
    field_terms(x, M, Cm, cb, cg, nmax, i_bias, n_bias_obs, ri, u, dudr)
    K = n_corr + (1 if i_rot >= 0 else 0)
    basis_c = np.empty((K, 3))
    correction_terms(x, ri, nmax, i_corr, n_corr, ent_idx, ent_v, cb_rot, i_rot, Cm, u, dudr, M, basis_c)
    ec = np.zeros(3)
    if i_ext >= 0:
        ring_current_terms(x, ri, M, Cm, i_ext, axis, qi, u, dudr, ec)
    measurement_jacobian(u, dudr, ec, vector, i_bias, n_bias_obs, i_ext, y, H)
    norm = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    uh = np.empty(3)
    for i in range(3):
        uh[i] = u[i] / norm
    for k in range(K):
        col = i_corr + k if k < n_corr else i_rot
        if vector:
            for a in range(3):
                H[a, col] = basis_c[k, a]
        else:
            H[0, col] = basis_c[k, 0] * uh[0] + basis_c[k, 1] * uh[1] + basis_c[k, 2] * uh[2]
    mat_mul(P, H, True, PHt)
    mat_mul(H, PHt, False, Pyy)

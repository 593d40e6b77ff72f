"""The numba kernels of the compiled UKF step: prediction, measurement moments, posterior.

* :func:`ukf_predict_kernel`: the augmented sigma points ``[x; w]`` (eqs. 7–8), the RSW process noise
  and its Cholesky factor when the model uses it (:func:`rsw_noise_sqrt`), RK4 of all points
  (:func:`propagate_points`, the forces of :mod:`hil.estimation.compiled_forces`), the bias /
  ring-current / consider rows, the weighted mean, covariance and smoother cross-covariance, and the
  Cholesky factor of P̄.  Points whose dynamic part ``[r, v, B*]`` and dynamic noise
  ``[w_acc, w_bstar]`` equal the centre point's bit for bit (those that move only a bias, the ring
  current, a consider parameter or their noise: the Cholesky factor is lower triangular and these
  states come after the dynamic ones) are not integrated again (:func:`unique_dynamic_points`): RK4 of
  the same input gives the same bits, so this is exact.
* :func:`ukf_update_kernel`: redrawn sigma points, |B| (or B) of the IGRF synthesis plus the field-model
  corrections (:func:`add_corrections_points`), bias and ring current at every point
  (:func:`measurement_points`), ``ŷ, P_yy, P_xy`` (eqs. 9–11).
* :func:`ukf_posterior_kernel`: ``x̂ = x̄ + K ν``, ``P̂`` (eq. 15, or the Schmidt form with consider
  states), symmetrised and factored.

The process layout ``lay`` is the tuple ``(nd, has_b, i_bias, n_bias, j_wb, j_wbias, i_ext, n_ext,
j_wext, i_cons, n_cons)``: the size of the dynamic part, whether it has B*, then the first index and
count of the bias, ring-current and consider states with the first indices of their noise (``j_*``).
"""

from __future__ import annotations

import math

import numpy as np

from hil._jit import njit
from hil.estimation.compiled_common import (
    body_from_itrf_kernel,
    chol_cross_cov,
    chol_cross_cov_wide,
    cholesky_lower,
    deviations,
    gain_step,
    mat_mul,
    minus_product,
    ring_basis,
    rsw_rows,
    symmetrise_factor,
    weighted_mean,
    weighted_mean_wide,
    weighted_outer,
    weighted_outer_wide,
)
from hil.estimation.compiled_forces import rk4_points
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = [
    "STATUS_NOT_PD",
    "STATUS_OK",
    "STATUS_Q_SINGULAR",
    "STEP_NONFINITE",
    "STEP_NOT_PD",
    "STEP_OK",
    "STEP_S_NOT_PD",
    "draw_points",
    "field_points",
    "rsw_noise_sqrt",
    "solid_harmonics",
    "ukf_posterior_kernel",
    "ukf_predict_kernel",
    "ukf_scalar_update_kernel",
    "ukf_update_kernel",
]

#: Status of :func:`ukf_predict_kernel`: done; P̄ not positive definite (the reference repair decides);
#: the RSW noise covariance singular (the reference prediction decides).
STATUS_OK, STATUS_NOT_PD, STATUS_Q_SINGULAR = 0, 1, 2

#: Status of :func:`ukf_scalar_update_kernel`: posterior done; posterior not positive definite (the
#: reference repair decides); ŷ, P_yy or P_xy not finite; S not positive.
STEP_OK, STEP_NOT_PD, STEP_NONFINITE, STEP_S_NOT_PD = 0, 1, 2, 3


@njit(cache=True)
def rsw_noise_sqrt(x, sq_base, rsw_var, sq):  # pragma: no cover - compiled
    """Cholesky factor ``sq`` (q, q) of Q with its acceleration block ``Mᵀ diag(rsw_var) M`` (J2000),
    M the RSW matrix of x's r, v (rows R, S, W); the other blocks are the diagonal ``sq_base``.
    False if that block is singular (an axis with σ = 0: the reference's eigen-decomposition decides)."""
    M = np.empty((3, 3))
    rsw_rows(x[0], x[1], x[2], x[3], x[4], x[5], M)
    Qa = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += M[k, i] * rsw_var[k] * M[k, j]
            Qa[i, j] = s
    La = np.zeros((3, 3))
    if not cholesky_lower(Qa, La):
        return False
    q = sq.shape[0]
    for i in range(q):
        for j in range(q):
            sq[i, j] = sq_base[i, j]
    for i in range(3):
        for j in range(3):
            sq[i, j] = La[i, j]
    return True


@njit(cache=True, inline="always")
def draw_points(x, chol, gamma, off, lower_only, X):  # pragma: no cover - compiled
    """Sigma points of (x (n,), chol (n, n)) into ``X`` (N, n): every row x, then rows 1 + j and
    ``off`` + 1 + j the points x ± γ chol[:, j] (``lower_only``: only its lower-triangle entries added)."""
    n = x.shape[0]
    for p in range(X.shape[0]):
        for i in range(n):
            X[p, i] = x[i]
    for j in range(n):
        for i in range(j if lower_only else 0, n):
            d = gamma * chol[i, j]
            X[1 + j, i] = x[i] + d
            X[off + 1 + j, i] = x[i] - d


@njit(cache=True, inline="always")
def unique_dynamic_points(chi_x, chi_w, nd, qd, src):  # pragma: no cover - compiled
    """How many points need their own RK4: ``src[p]`` = the column of point p among them, −1 for a point
    whose first ``nd`` states and ``qd`` noises equal the centre's (it takes column 0, the centre's)."""
    n_u = 0
    for p in range(chi_x.shape[0]):
        same = p > 0
        if same:
            for i in range(nd):
                if chi_x[p, i] != chi_x[0, i]:
                    same = False
                    break
        if same:
            for i in range(qd):
                if chi_w[p, i] != 0.0:
                    same = False
                    break
        if same:
            src[p] = -1
        else:
            src[p] = n_u
            n_u += 1
    return n_u


@njit(cache=True, inline="always")
def propagate_points(chi_x, chi_w, lay, phi_ext, gam_ext, nsub, h, ms, suns, moons, grav, hp, fp, ip,
                     X1):  # pragma: no cover - compiled
    """``X1`` (N, n): the points ``chi_x`` (N, n) with their noise ``chi_w`` (N, q) moved over the
    prediction: RK4 of the dynamic part (each distinct one once), bias random walk, ring-current
    Gauss–Markov step (φ, γ = ``phi_ext``, ``gam_ext``), consider states carried."""
    nd, has_b, i_bias, n_bias, j_wb, j_wbias, i_ext, n_ext, j_wext, i_cons, n_cons = lay
    N = chi_x.shape[0]
    src = np.empty(N, dtype=np.int64)
    n_u = unique_dynamic_points(chi_x, chi_w, nd, 3 + (1 if has_b else 0), src)
    Yu = np.empty((nd, n_u))
    Wu = np.empty((3, n_u))
    Wbu = np.zeros(n_u)
    for p in range(N):
        k = src[p]
        if k >= 0:
            for i in range(nd):
                Yu[i, k] = chi_x[p, i]
            for i in range(3):
                Wu[i, k] = chi_w[p, i]
            if has_b:
                Wbu[k] = chi_w[p, j_wb]
    rk4_points(Yu, Wu, Wbu, has_b, nsub, h, ms, suns, moons, grav, hp, fp, ip)
    for p in range(N):
        k = src[p] if src[p] >= 0 else 0
        for i in range(nd):
            X1[p, i] = Yu[i, k]
        for i in range(n_bias):
            X1[p, i_bias + i] = chi_x[p, i_bias + i] + chi_w[p, j_wbias + i]
        for i in range(n_ext):
            X1[p, i_ext + i] = phi_ext * chi_x[p, i_ext + i] + gam_ext * chi_w[p, j_wext + i]
        for i in range(n_cons):
            X1[p, i_cons + i] = chi_x[p, i_cons + i]


@njit(cache=True)
def ukf_predict_kernel(x, chol, sq_in, use_rsw, rsw_var, gamma, wm0, wc0, w, lay, phi_ext, gam_ext, nsub, h,
                       j_st, ms_all, suns_all, moons_all, grav, hp, fp, ip, X1, x1, P1, want_c, C, L1,
                       sq):  # pragma: no cover - compiled
    """One UKF prediction (module docstring).  Outputs: propagated points ``X1`` (N, n), mean ``x1``,
    symmetrised ``P1``, cross-covariance ``C`` (only with ``want_c``: the smoother's input; else ``C``
    is not written), ``L1`` (Cholesky of P1), ``sq`` (the noise root used).
    The stage geometry is row ``j_st`` of ``ms_all``, ``suns_all``, ``moons_all``
    (:meth:`hil.estimation.compiled_stages.StageArrays.get_block`).

    Returns a status: :data:`STATUS_OK`, :data:`STATUS_NOT_PD` (P1 needs the reference repair) or
    :data:`STATUS_Q_SINGULAR`.
    """
    n = x.shape[0]
    q = sq_in.shape[0]
    if use_rsw:
        if not rsw_noise_sqrt(x, sq_in, rsw_var, sq):
            return STATUS_Q_SINGULAR
    else:
        for i in range(q):
            for j in range(q):
                sq[i, j] = sq_in[i, j]
    L = n + q
    N = 2 * L + 1
    chi_x = np.empty((N, n))
    chi_w = np.zeros((N, q))
    draw_points(x, chol, gamma, L, False, chi_x)
    for j in range(q):
        for i in range(q):
            d = gamma * sq[i, j]
            chi_w[n + 1 + j, i] = d
            chi_w[L + n + 1 + j, i] = -d
    propagate_points(chi_x, chi_w, lay, phi_ext, gam_ext, nsub, h, ms_all[j_st], suns_all[j_st],
                     moons_all[j_st], grav, hp, fp, ip, X1)
    # moments, eqs. (7)–(8); C = Σ W^(c) (χ^x − x)(χ₁ − x̄)ᵀ = (w γ) chol (D₊ − D₋)
    weighted_mean_wide(X1, wm0, w, x1)
    D = np.empty((N, n))
    deviations(X1, x1, D)
    Pr = np.empty((n, n))
    weighted_outer_wide(D, wc0, w, Pr, True)
    if want_c:
        chol_cross_cov_wide(chol, D, L, w * gamma, C)
    return STATUS_OK if symmetrise_factor(Pr, P1, L1) else STATUS_NOT_PD


@njit(cache=True, inline="always")
def solid_harmonics(ri, nmax, V, W):  # pragma: no cover - compiled
    """The solid harmonics ``V``, ``W`` (≥ nmax+2, ≥ nmax+2, N) of degrees 0 … nmax+1 at N ITRF points
    ``ri`` (3, N) m: the recursion of :func:`hil.geomag.igrf.field_at_point` (same operations, same
    order), the points innermost."""
    N = ri.shape[1]
    ndeg = nmax + 1
    X = np.empty(N)
    Y = np.empty(N)
    Z = np.empty(N)
    inv_r2 = np.empty(N)
    for p in range(N):
        X[p] = ri[0, p] / IGRF_REFERENCE_RADIUS_M
        Y[p] = ri[1, p] / IGRF_REFERENCE_RADIUS_M
        Z[p] = ri[2, p] / IGRF_REFERENCE_RADIUS_M
        inv_r2[p] = 1.0 / (X[p] * X[p] + Y[p] * Y[p] + Z[p] * Z[p])
        V[0, 0, p] = math.sqrt(inv_r2[p])
        W[0, 0, p] = 0.0
    for m in range(ndeg + 1):
        if m > 0:
            for p in range(N):
                k = (2.0 * m - 1.0) * inv_r2[p]
                vp = V[m - 1, m - 1, p]
                wp = W[m - 1, m - 1, p]
                V[m, m, p] = k * (X[p] * vp - Y[p] * wp)
                W[m, m, p] = k * (X[p] * wp + Y[p] * vp)
        if m + 1 <= ndeg:
            for p in range(N):
                k = (2.0 * m + 1.0) * Z[p] * inv_r2[p]
                V[m + 1, m, p] = k * V[m, m, p]
                W[m + 1, m, p] = k * W[m, m, p]
        for n in range(m + 2, ndeg + 1):
            for p in range(N):
                k1 = (2.0 * n - 1.0) * Z[p] * inv_r2[p] / (n - m)
                k2 = (n + m - 1.0) * inv_r2[p] / (n - m)
                V[n, m, p] = k1 * V[n - 1, m, p] - k2 * V[n - 2, m, p]
                W[n, m, p] = k1 * W[n - 1, m, p] - k2 * W[n - 2, m, p]


@njit(cache=True)
def field_points(ri, cb, nmax, V, W, B):  # pragma: no cover - compiled
    """B (3, N) nT, ITRF, of the IGRF synthesis ``cb`` at N ITRF points ``ri`` (3, N) m: the solid
    harmonics (:func:`solid_harmonics`) and the contraction of :func:`hil.geomag.igrf.field_at_point`
    (same operations, same order), the points innermost.  Scratch ``V``, ``W`` (≥ nmax+2, ≥ nmax+2, N)."""
    N = ri.shape[1]
    ndeg = nmax + 1
    solid_harmonics(ri, nmax, V, W)
    for i in range(3):
        for p in range(N):
            B[i, p] = 0.0
        for n in range(ndeg + 1):
            for m in range(n + 1):
                c0 = cb[i, 0, n, m]
                c1 = cb[i, 1, n, m]
                for p in range(N):
                    B[i, p] += c0 * V[n, m, p] + c1 * W[n, m, p]


@njit(cache=True, inline="always")
def add_corrections_points(Xs, V, W, src, i_corr, ent, cb_rot, i_rot, nmax, B):  # pragma: no cover - compiled
    """``B`` (3, N) += Σ_k c_k B_k + ψ B_ψ at the N points ``Xs`` (N, n), point p's solid harmonics
    those of column ``src[p]`` of ``V``, ``W``: the corrections c of each point from state index
    ``i_corr`` with the sparse entries ``ent`` = (k, j, i, n, m, v) of a
    :class:`~hil.estimation.field_measurement.CorrectionTables`, then ψ (state ``i_rot``, −1: none)
    times the rotation's synthesis ``cb_rot``, which runs once per column of ``V``, ``W`` (the same sums
    in the same order for every point of a column, so the bits are those of a synthesis per point)."""
    ent_k, ent_j, ent_i, ent_n, ent_m, ent_v = ent
    N = Xs.shape[0]
    for e in range(ent_k.shape[0]):  # the unit-coefficient fields, entry by entry (sparse)
        col = i_corr + ent_k[e]
        ii = ent_i[e]
        nn = ent_n[e]
        mm = ent_m[e]
        v = ent_v[e]
        if ent_j[e] == 0:
            for p in range(N):
                B[ii, p] += Xs[p, col] * v * V[nn, mm, src[p]]
        else:
            for p in range(N):
                B[ii, p] += Xs[p, col] * v * W[nn, mm, src[p]]
    if i_rot >= 0:  # ψ times the rotation's field, synthesised once per distinct position (column)
        n_u = V.shape[2]
        Ru = np.empty(n_u)
        for ii in range(3):
            for k in range(n_u):
                Ru[k] = 0.0
            for nn in range(nmax + 2):
                for mm in range(nn + 1):
                    r0 = cb_rot[ii, 0, nn, mm]
                    r1 = cb_rot[ii, 1, nn, mm]
                    for k in range(n_u):
                        Ru[k] += r0 * V[nn, mm, k] + r1 * W[nn, mm, k]
            for p in range(N):
                B[ii, p] += Xs[p, i_rot] * Ru[src[p]]


@njit(cache=True, inline="always")
def measurement_points(Xs, ru, src, B, Cm, i_bias, n_bias_obs, i_ext, axis, qi, vector,
                       Y):  # pragma: no cover - compiled
    """h at N points ``Xs`` (N, n) into ``Y`` (N, m), nT: u = C B + b [+ e C E(r_ITRF)] (body frame) and
    |u| (or u when ``vector``), with ``B`` (3, N) the field at the points' ITRF positions, column
    ``src[p]`` of ``ru`` (3, N_u) m, ``Cm`` body ← ITRF, the first ``n_bias_obs`` biases from ``i_bias``
    and the ring current at ``i_ext`` (−1: none) along ``axis`` with induction ``qi`` (its unit field
    E once per position)."""
    u = np.empty(3)
    has_ext = i_ext >= 0
    E = np.empty((3, ru.shape[1] if has_ext else 0))
    if has_ext:
        ev = np.empty(3)
        for k in range(ru.shape[1]):
            ring_basis(ru[0, k], ru[1, k], ru[2, k], axis[0], axis[1], axis[2], qi, ev)
            for i in range(3):
                E[i, k] = ev[i]
    for p in range(Xs.shape[0]):
        for i in range(3):
            bb = Xs[p, i_bias + i] if i < n_bias_obs else 0.0
            u[i] = Cm[i, 0] * B[0, p] + Cm[i, 1] * B[1, p] + Cm[i, 2] * B[2, p] + bb
        if has_ext:
            e_amp = Xs[p, i_ext]
            k = src[p]
            for i in range(3):
                u[i] += e_amp * E[0, k] * Cm[i, 0] + e_amp * E[1, k] * Cm[i, 1] + e_amp * E[2, k] * Cm[i, 2]
        if vector:
            for i in range(3):
                Y[p, i] = u[i]
        else:
            Y[p, 0] = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


@njit(cache=True, inline="always")
def unique_positions(Xs, src):  # pragma: no cover - compiled
    """How many of the points ``Xs`` (N, n) need their own field synthesis: ``src[p]`` = the column of
    point p's position ``Xs[p, :3]`` among them; a point whose position equals the centre's bit for bit
    (one drawn along a column of the Cholesky factor beyond the position's: it is lower triangular)
    takes column 0, the centre's."""
    n_u = 0
    for p in range(Xs.shape[0]):
        if p > 0 and Xs[p, 0] == Xs[0, 0] and Xs[p, 1] == Xs[0, 1] and Xs[p, 2] == Xs[0, 2]:
            src[p] = 0
        else:
            src[p] = n_u
            n_u += 1
    return n_u


@njit(cache=True, inline="always")
def update_moments(x, chol, gamma, wm0, wc0, w, M, Cm, cb, nmax, i_bias, n_bias_obs, i_ext, axis, qi,
                   vector, i_corr, ent, cb_rot, i_rot, y_pred, Pyy, Pxy):  # pragma: no cover - compiled
    """The body of :func:`ukf_update_kernel`.  The IGRF synthesis and the ring current's unit field run
    once per distinct position (:func:`unique_positions`): the same input gives the same bits, so this is
    exact."""
    n = x.shape[0]
    N = 2 * n + 1
    m = y_pred.shape[0]
    Xs = np.empty((N, n))
    draw_points(x, chol, gamma, n, True, Xs)
    src = np.empty(N, dtype=np.int64)
    n_u = unique_positions(Xs, src)
    ru = np.empty((3, n_u))
    for p in range(N):
        k = src[p]
        if p == 0 or k > 0:
            for i in range(3):
                ru[i, k] = M[i, 0] * Xs[p, 0] + M[i, 1] * Xs[p, 1] + M[i, 2] * Xs[p, 2]
    V = np.empty((nmax + 2, nmax + 2, n_u))
    W = np.empty((nmax + 2, nmax + 2, n_u))
    Bu = np.empty((3, n_u))
    field_points(ru, cb, nmax, V, W, Bu)
    B = np.empty((3, N))
    for i in range(3):
        for p in range(N):
            B[i, p] = Bu[i, src[p]]
    add_corrections_points(Xs, V, W, src, i_corr, ent, cb_rot, i_rot, nmax, B)
    Y = np.empty((N, m))
    measurement_points(Xs, ru, src, B, Cm, i_bias, n_bias_obs, i_ext, axis, qi, vector, Y)
    weighted_mean(Y, wm0, w, y_pred)
    DY = np.empty((N, m))
    deviations(Y, y_pred, DY)
    weighted_outer(DY, wc0, w, Pyy, False)
    chol_cross_cov(chol, DY, n, w * gamma, Pxy)


@njit(cache=True)
def ukf_update_kernel(x, chol, gamma, wm0, wc0, w, M, Cm, cb, nmax, i_bias, n_bias_obs, i_ext, axis, qi,
                      vector, i_corr, ent, cb_rot, i_rot, y_pred, Pyy, Pxy):  # pragma: no cover - compiled
    """Redrawn sigma points (2n + 1) of (x, chol), h at each, ``ŷ (m,)``, ``P_yy (m, m)``, ``P_xy (n, m)``.

    h = |u| (or u), u = C (B_ITRF(M r) [+ Σ_k c_k B_k + ψ B_ψ]) + b [+ e C E(M r)], as
    :meth:`hil.estimation.field_measurement.FieldMeasurementModel.predict`; the corrections c start at
    state index ``i_corr`` and are the entries ``ent`` of a
    :class:`~hil.estimation.field_measurement.CorrectionTables` (none when they are empty), ψ is at
    ``i_rot`` (−1: none)."""
    update_moments(x, chol, gamma, wm0, wc0, w, M, Cm, cb, nmax, i_bias, n_bias_obs, i_ext, axis, qi, vector,
                   i_corr, ent, cb_rot, i_rot, y_pred, Pyy, Pxy)


@njit(cache=True, inline="always")
def all_finite(a):  # pragma: no cover - compiled
    """True when every entry of ``a`` (any shape) is finite."""
    for v in a.flat:
        if not math.isfinite(v):
            return False
    return True


@njit(cache=True, inline="always")
def posterior(x, P, K, S, Pxy, nu, schmidt, x1, P1, L1):  # pragma: no cover - compiled
    """The body of :func:`ukf_posterior_kernel`."""
    n = x.shape[0]
    m = nu.shape[0]
    gain_step(x, K, nu, x1)
    Pp = np.empty((n, n))
    minus_product(P, K, Pxy, True, Pp)
    if schmidt:
        KS = np.empty((n, m))
        mat_mul(K, S, False, KS)
        PK = np.empty((n, n))
        mat_mul(Pxy, K, True, PK)
        KSK = np.empty((n, n))
        mat_mul(KS, K, True, KSK)
        for i in range(n):
            for j in range(n):
                Pp[i, j] = Pp[i, j] - PK[i, j] + KSK[i, j]
    return symmetrise_factor(Pp, P1, L1)


@njit(cache=True)
def ukf_scalar_update_kernel(x, P, chol, gamma, wm0, wc0, w, M, A, has_att, cb, nmax, i_bias, n_bias_obs,
                             i_ext, axis, qi, i_corr, ent_idx, ent_v, cb_rot, i_rot, y, r, scale, p_uw,
                             schmidt, i_cons, n_cons, Pyy, Pxy, y_pred, nu, S_nom, S, K, x1, P1, L1,
                             out):  # pragma: no cover - compiled
    """A whole scalar (m = 1) measurement update up to the gate: the moments of :func:`ukf_update_kernel`
    (h = |u|), then what :meth:`hil.estimation.gated_filter.GatedFilter._finish_update` computes from
    them in the same operations, and the posterior of the gain as if the gate accepts.

    ``A`` (3, 3) the attitude body ← J2000 (``has_att``; else I₃, C = A then) gives C = A Mᵀ
    (:func:`~hil.estimation.compiled_common.body_from_itrf_kernel`); the correction entries come packed,
    ``ent_idx`` (5, E) = (k, j, i, n, m) and ``ent_v`` (E,).  ``y`` nT the measurement, ``r`` nT² its
    noise variance; underweighting ``S = scale ((1 + p_uw)
    P_yy + r)`` when ``scale`` ≠ 1 or ``p_uw`` ≠ 0 (else ``S = S_nom = P_yy + r``: pass the same array
    for both); with consider states (``schmidt``) the states ``i_cons`` … ``i_cons + n_cons − 1`` get no
    gain and the posterior covariance is the any-gain form.  Outputs: ``Pyy``, ``Pxy``, ``y_pred``,
    ``ν`` (1,), ``S_nom``, ``S`` (1, 1), ``K`` = P_xy / S (n, 1), the posterior ``x1``, ``P1`` and its
    factor ``L1``, and ``out`` = (NIS, nominal NIS, S).

    Returns :data:`STEP_OK`, :data:`STEP_NOT_PD` (the posterior needs the reference repair),
    :data:`STEP_NONFINITE` (ŷ, P_yy or P_xy not finite) or :data:`STEP_S_NOT_PD`; with the last two
    nothing after the moments is computed.
    """
    Cm = np.empty((3, 3))
    if has_att:
        body_from_itrf_kernel(A, M, Cm)
    else:
        for i in range(3):
            for j in range(3):
                Cm[i, j] = A[i, j]
    ent = (ent_idx[0], ent_idx[1], ent_idx[2], ent_idx[3], ent_idx[4], ent_v)
    update_moments(x, chol, gamma, wm0, wc0, w, M, Cm, cb, nmax, i_bias, n_bias_obs, i_ext, axis, qi, False,
                   i_corr, ent, cb_rot, i_rot, y_pred, Pyy, Pxy)
    if not (all_finite(y_pred) and all_finite(Pyy) and all_finite(Pxy)):
        return STEP_NONFINITE
    nu0 = y - y_pred[0]
    nu[0] = nu0
    weighted = scale != 1.0 or p_uw != 0.0
    s_nom = Pyy[0, 0] + r
    S_nom[0, 0] = s_nom
    s = scale * ((1.0 + p_uw) * Pyy[0, 0] + r) if weighted else s_nom
    S[0, 0] = s
    if not s > 0.0:
        return STEP_S_NOT_PD
    nis = nu0 * nu0 / s
    out[0] = nis
    out[1] = nu0 * nu0 / s_nom if weighted else nis
    out[2] = s
    n = x.shape[0]
    for i in range(n):
        K[i, 0] = 0.0 if i_cons <= i < i_cons + n_cons else Pxy[i, 0] / s
    return STEP_OK if posterior(x, P, K, S, Pxy, nu, schmidt, x1, P1, L1) else STEP_NOT_PD


@njit(cache=True)
def ukf_posterior_kernel(x, P, K, S, Pxy, nu, schmidt, x1, P1, L1):  # pragma: no cover - compiled
    """``x̂ = x̄ + K ν``; ``P̂ = P̄ − K P_xyᵀ`` (eq. 15) or, with consider rows (``schmidt``), the any-gain
    form ``P̄ − K P_xyᵀ − P_xy Kᵀ + K S Kᵀ``; symmetrised into ``P1`` and factored into ``L1``."""
    return posterior(x, P, K, S, Pxy, nu, schmidt, x1, P1, L1)

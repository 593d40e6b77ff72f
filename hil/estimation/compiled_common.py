"""Small numba kernels the compiled filter steps share: Cholesky, products, sigma-point sums.

Every kernel writes into a given output array and fixes the order of its floating-point operations
(the sums run over the last index named, from 0 up, starting at 0.0), so a kernel that calls them
gives the same bits wherever it is called from.  Used by :mod:`hil.estimation.compiled_ukf`,
:mod:`hil.estimation.compiled_ekf` and :mod:`hil.estimation.compiled`.
"""

from __future__ import annotations

import math

from hil._jit import njit
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = [
    "all_finite_pair",
    "body_from_itrf_kernel",
    "chol_cross_cov",
    "chol_cross_cov_wide",
    "cholesky_lower",
    "deviations",
    "gain_step",
    "mat_mul",
    "minus_product",
    "ring_basis",
    "rsw_rows",
    "symmetrise_factor",
    "symmetrise_into",
    "weighted_mean",
    "weighted_mean_wide",
    "weighted_outer",
    "weighted_outer_wide",
]


@njit(cache=True)
def cholesky_lower(A, Lo):  # pragma: no cover - compiled
    """Lower Cholesky factor of the symmetric ``A`` (n, n) into ``Lo``; False if not positive definite
    (also for NaN: every pivot is tested with ``> 0``)."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= Lo[j, k] * Lo[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        Lo[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= Lo[i, k] * Lo[j, k]
            Lo[i, j] = t / d
        for i in range(j):
            Lo[i, j] = 0.0
    return True


@njit(cache=True)
def all_finite_pair(a, b):  # pragma: no cover - compiled
    """True when every entry of both arrays (any shapes) is finite.  Compiled code keeps the GIL, where
    ``np.isfinite`` on a covariance lets it go and a service's other threads then hold up the caller."""
    for v in a.flat:
        if not math.isfinite(v):
            return False
    for v in b.flat:
        if not math.isfinite(v):
            return False
    return True


@njit(cache=True)
def symmetrise_into(A, out):  # pragma: no cover - compiled
    """``out = (A + Aᵀ)/2`` as :func:`hil.estimation.sigma_points.symmetrise`."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (A[i, j] + A[j, i])


@njit(cache=True, inline="always")
def mat_mul(A, B, bt, out):  # pragma: no cover - compiled
    """``out = A B`` (``bt``: ``A Bᵀ``): out[i, j] = Σ_k A[i, k] B[k, j] (B[j, k])."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            s = 0.0
            if bt:
                for k in range(A.shape[1]):
                    s += A[i, k] * B[j, k]
            else:
                for k in range(A.shape[1]):
                    s += A[i, k] * B[k, j]
            out[i, j] = s


@njit(cache=True, inline="always")
def minus_product(B, X, Y, bt, out):  # pragma: no cover - compiled
    """``out = B − X Y`` (``bt``: ``B − X Yᵀ``), each product entry :func:`mat_mul`'s sum."""
    mat_mul(X, Y, bt, out)
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = B[i, j] - out[i, j]


@njit(cache=True, inline="always")
def symmetrise_factor(A, out, Lo):  # pragma: no cover - compiled
    """``out = (A + Aᵀ)/2`` (:func:`symmetrise_into`) and its lower Cholesky factor into ``Lo``; False if
    that is not positive definite (:func:`cholesky_lower`)."""
    symmetrise_into(A, out)
    return cholesky_lower(out, Lo)


@njit(cache=True)
def body_from_itrf_kernel(A, M, C):  # pragma: no cover - compiled
    """``C = A Mᵀ`` (3, 3): body ← ITRF from the attitude A (body ← J2000) and M (J2000 → ITRF)."""
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * M[j, 0] + A[i, 1] * M[j, 1] + A[i, 2] * M[j, 2]


@njit(cache=True, inline="always")
def gain_step(x, K, nu, x1):  # pragma: no cover - compiled
    """``x1 = x + K ν``: the posterior mean of a gain K (n, m) and an innovation ν (m,)."""
    for i in range(x.shape[0]):
        s = 0.0
        for k in range(nu.shape[0]):
            s += K[i, k] * nu[k]
        x1[i] = x[i] + s


@njit(cache=True, inline="always")
def weighted_mean(X, wm0, w, out):  # pragma: no cover - compiled
    """``out = W₀ X[0] + Σ_{p≥1} w X[p]``: the unscented mean of the points X (N, k), eqs. (8), (9)."""
    for i in range(X.shape[1]):
        s = wm0 * X[0, i]
        for p in range(1, X.shape[0]):
            s += w * X[p, i]
        out[i] = s


@njit(cache=True, inline="always")
def deviations(X, mean, D):  # pragma: no cover - compiled
    """``D = X − mean`` row by row (N, k)."""
    for p in range(X.shape[0]):
        for i in range(X.shape[1]):
            D[p, i] = X[p, i] - mean[i]


@njit(cache=True, inline="always")
def weighted_outer(D, wc0, w, out, mirror):  # pragma: no cover - compiled
    """``out = W₀ᶜ D[0] D[0]ᵀ + Σ_{p≥1} w D[p] D[p]ᵀ`` (k, k) from deviations D (N, k).

    ``mirror``: evaluate the upper triangle and copy it to the lower one (a symmetric result);
    otherwise every entry is summed in its own order."""
    k = D.shape[1]
    for a in range(k):
        for b in range(a if mirror else 0, k):
            s = wc0 * D[0, a] * D[0, b]
            for p in range(1, D.shape[0]):
                s += w * D[p, a] * D[p, b]
            out[a, b] = s
            if mirror:
                out[b, a] = s


@njit(cache=True, inline="always")
def chol_cross_cov(chol, D, off, wg, out):  # pragma: no cover - compiled
    """``out = (w γ) chol (D₊ − D₋)`` (n, k): the cross-covariance Σ W (χ − x)(Y − ȳ)ᵀ of points drawn as
    x ± γ chol[:, j] (rows 1 + j and ``off`` + 1 + j of the deviations D), chol lower triangular."""
    n = chol.shape[0]
    for i in range(n):
        for j in range(out.shape[1]):
            s = 0.0
            for k in range(i + 1):
                s += chol[i, k] * (D[1 + k, j] - D[off + 1 + k, j])
            out[i, j] = wg * s


@njit(cache=True, inline="always")
def weighted_mean_wide(X, wm0, w, out):  # pragma: no cover - compiled
    """``out = W₀ X[0] + Σ_{p≥1} w X[p]``: the unscented mean of the points X (N, k), eqs. (8), (9),
    for many columns k: the k sums side by side, the points outermost (each sum over p from 0 up, as
    :func:`weighted_mean`, so the same bits)."""
    k = X.shape[1]
    for i in range(k):
        out[i] = wm0 * X[0, i]
    for p in range(1, X.shape[0]):
        for i in range(k):
            out[i] += w * X[p, i]


@njit(cache=True, inline="always")
def weighted_outer_wide(D, wc0, w, out, mirror):  # pragma: no cover - compiled
    """``out = W₀ᶜ D[0] D[0]ᵀ + Σ_{p≥1} w D[p] D[p]ᵀ`` (k, k) from deviations D (N, k).

    ``mirror``: evaluate the upper triangle and copy it to the lower one (a symmetric result);
    otherwise every entry is summed in its own order.  :func:`weighted_outer` for many columns k: eight
    entries of a row are summed side by side, independent sums, each over p from 0 up as
    there, so the same bits."""
    k = D.shape[1]
    N = D.shape[0]
    for a in range(k):
        b = a if mirror else 0
        while b + 8 <= k:
            da = wc0 * D[0, a]
            s0 = da * D[0, b]
            s1 = da * D[0, b + 1]
            s2 = da * D[0, b + 2]
            s3 = da * D[0, b + 3]
            s4 = da * D[0, b + 4]
            s5 = da * D[0, b + 5]
            s6 = da * D[0, b + 6]
            s7 = da * D[0, b + 7]
            for p in range(1, N):
                da = w * D[p, a]
                s0 += da * D[p, b]
                s1 += da * D[p, b + 1]
                s2 += da * D[p, b + 2]
                s3 += da * D[p, b + 3]
                s4 += da * D[p, b + 4]
                s5 += da * D[p, b + 5]
                s6 += da * D[p, b + 6]
                s7 += da * D[p, b + 7]
            out[a, b] = s0
            out[a, b + 1] = s1
            out[a, b + 2] = s2
            out[a, b + 3] = s3
            out[a, b + 4] = s4
            out[a, b + 5] = s5
            out[a, b + 6] = s6
            out[a, b + 7] = s7
            b += 8
        while b < k:
            s0 = wc0 * D[0, a] * D[0, b]
            for p in range(1, N):
                s0 += w * D[p, a] * D[p, b]
            out[a, b] = s0
            b += 1
        if mirror:
            for c in range(a + 1, k):
                out[c, a] = out[a, c]


@njit(cache=True, inline="always")
def chol_cross_cov_wide(chol, D, off, wg, out):  # pragma: no cover - compiled
    """``out = (w γ) chol (D₊ − D₋)`` (n, k): the cross-covariance Σ W (χ − x)(Y − ȳ)ᵀ of points drawn as
    x ± γ chol[:, j] (rows 1 + j and ``off`` + 1 + j of the deviations D), chol lower triangular.
    :func:`chol_cross_cov` for many columns k: the entries of a row side by side (each sum over the
    columns of chol from 0 up, so the same bits)."""
    n = chol.shape[0]
    m = out.shape[1]
    for i in range(n):
        row = out[i]
        for j in range(m):
            row[j] = 0.0
        for k in range(i + 1):
            c = chol[i, k]
            dp = D[1 + k]
            dm = D[off + 1 + k]
            for j in range(m):
                row[j] += c * (dp[j] - dm[j])
        for j in range(m):
            row[j] = wg * row[j]


@njit(cache=True, inline="always")
def ring_basis(rx, ry, rz, ax, ay, az, qi, e):  # pragma: no cover - compiled
    """:func:`hil.geomag.external.ring_current_basis_itrf` at one ITRF point (m) into ``e`` (3,), nT."""
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    hx, hy, hz = rx / rn, ry / rn, rz / rn
    cs = hx * ax + hy * ay + hz * az
    f = qi * (IGRF_REFERENCE_RADIUS_M / rn) ** 3
    e[0] = -ax + f * (3.0 * cs * hx - ax)
    e[1] = -ay + f * (3.0 * cs * hy - ay)
    e[2] = -az + f * (3.0 * cs * hz - az)


@njit(cache=True, inline="always")
def rsw_rows(rx, ry, rz, vx, vy, vz, M):  # pragma: no cover - compiled
    """The RSW rows of (r, v) into ``M`` (3, 3): R = r/|r|, W = (r × v)/|r × v|, S = W × R (radial,
    along-track, cross-track, as :func:`hil.physics.orbits.rsw_matrix`)."""
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    ux, uy, uz = rx / rn, ry / rn, rz / rn
    wx, wy, wz = ry * vz - rz * vy, rz * vx - rx * vz, rx * vy - ry * vx
    wn = math.sqrt(wx * wx + wy * wy + wz * wz)
    wx, wy, wz = wx / wn, wy / wn, wz / wn
    M[0, 0], M[0, 1], M[0, 2] = ux, uy, uz
    M[1, 0], M[1, 1], M[1, 2] = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
    M[2, 0], M[2, 1], M[2, 2] = wx, wy, wz

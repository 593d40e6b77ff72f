"""Estimate − truth at one state, compiled: the RSW error, its 3σ bounds and the NEES.

:func:`state_error_terms` is the arithmetic of :func:`hil.io.truth.state_error` in one kernel call
(the comparison runs once per published state, so a handful of small numpy calls per state would
cost more than the filter's own step):

* δr = r̂ − r, δv = v̂ − v (J2000, m and m/s);
* the truth's RSW rows M = [r/|r|; w × r/|r|; w], w = (r × v)/|r × v| (radial, along-track,
  cross-track, as :func:`hil.physics.orbits.rsw_matrix`), δr_RSW = M δr and the variances
  diag(M P_rr Mᵀ);
* NEES_pos = δrᵀ P_rr⁻¹ δr and, when P holds at least six states (r, v first in every layout,
  :mod:`hil.estimation.state_layout`), NEES = [δr; δv]ᵀ P₆⁻¹ [δr; δv], each by Gaussian elimination
  with partial pivoting (the solve of LAPACK's ``gesv``, in its own rounding); NaN for a singular
  block.
"""

from __future__ import annotations

import math

import numpy as np

from hil._jit import njit
from hil.estimation.compiled_common import rsw_rows

__all__ = ["N_TERMS", "quadratic_form_solve", "state_error_terms"]

#: Length of :func:`state_error_terms`' output.
N_TERMS = 10


@njit(cache=True)
def quadratic_form_solve(A, d, k):  # pragma: no cover - compiled
    """dᵀ A⁻¹ d over the leading ``k`` × ``k`` block of ``A`` and the first ``k`` entries of ``d``, by
    Gaussian elimination with partial pivoting; NaN if a pivot is exactly zero (a singular block)."""
    T = np.empty((k, k))
    z = np.empty(k)
    for i in range(k):
        z[i] = d[i]
        for j in range(k):
            T[i, j] = A[i, j]
    for c in range(k):
        p = c
        big = abs(T[c, c])
        for i in range(c + 1, k):
            if abs(T[i, c]) > big:
                big = abs(T[i, c])
                p = i
        if big == 0.0 or not math.isfinite(big):
            return math.nan
        if p != c:
            for j in range(k):
                T[c, j], T[p, j] = T[p, j], T[c, j]
            z[c], z[p] = z[p], z[c]
        for i in range(c + 1, k):
            f = T[i, c] / T[c, c]
            for j in range(c + 1, k):
                T[i, j] -= f * T[c, j]
            z[i] -= f * z[c]
    for i in range(k - 1, -1, -1):
        s = z[i]
        for j in range(i + 1, k):
            s -= T[i, j] * z[j]
        z[i] = s / T[i, i]
    q = 0.0
    for i in range(k):
        q += d[i] * z[i]
    return q


@njit(cache=True)
def state_error_terms(r_hat, v_hat, r, v, P, out):  # pragma: no cover - compiled
    """The error of the estimate (``r_hat``, ``v_hat``) against the truth (``r``, ``v``), (3,) each, J2000,
    m and m/s, with the filter's covariance ``P`` (n, n), n ≥ 3 (module docstring).

    ``out`` (:data:`N_TERMS`,) receives |δr| [m], δr_RSW (3,) [m], diag(M P_rr Mᵀ) (3,) [m²],
    NEES_pos, NEES (NaN when n < 6) and |δv| [m/s].
    """
    dr = np.empty(6)
    for i in range(3):
        dr[i] = r_hat[i] - r[i]
        dr[3 + i] = v_hat[i] - v[i]
    M = np.empty((3, 3))
    rsw_rows(r[0], r[1], r[2], v[0], v[1], v[2], M)
    out[0] = math.sqrt(dr[0] * dr[0] + dr[1] * dr[1] + dr[2] * dr[2])
    for i in range(3):
        out[1 + i] = M[i, 0] * dr[0] + M[i, 1] * dr[1] + M[i, 2] * dr[2]
        s = 0.0
        for j in range(3):
            for k in range(3):
                s += M[i, j] * P[j, k] * M[i, k]
        out[4 + i] = s
    out[7] = quadratic_form_solve(P, dr, 3)
    out[8] = quadratic_form_solve(P, dr, 6) if P.shape[0] >= 6 else math.nan
    out[9] = math.sqrt(dr[3] * dr[3] + dr[4] * dr[4] + dr[5] * dr[5])

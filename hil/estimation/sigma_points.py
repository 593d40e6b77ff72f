"""Scaled unscented transform: weights, sigma points, weighted moments, covariance repair.

The paper (Roh, Park & Choi 2007, §II.C) uses the scaled unscented transform of Julier (2002) /
Wan & van der Merwe (2000) on an L-dimensional (augmented) state:

* scaling ``λ = α² (L + κ) − L`` and spread ``γ = √(L + λ) = α √(L + κ)``;
* ``2L + 1`` sigma points ``χ₀ = μ``, ``χ_{±j} = μ ± γ s_j`` where ``s_j`` is column ``j`` of a square
  root ``S`` of the covariance (``S Sᵀ = P``; here the lower Cholesky factor);
* weights, eqs. (12)–(13)::

      W₀^(m) = λ / (L + λ)                 W_i^(m) = 1 / (2 (L + λ)),  i = 1 … 2L
      W₀^(c) = λ / (L + λ) + 1 − α² + β    W_i^(c) = W_i^(m)

* moments, eqs. (7)–(11): ``ȳ = Σ W^(m) γ_i``, ``P_y = Σ W^(c) (γ_i − ȳ)(γ_i − ȳ)ᵀ``,
  ``P_xy = Σ W^(c) (χ_i − x̄)(γ_i − ȳ)ᵀ``.

What is exact (derived in ``tests/test_unscented.py``, for any α, β and L + λ > 0):
the mean and covariance of a linear map; the mean ``tr(AP) + μᵀAμ`` of a quadratic form and its
cross-covariance ``2PAμ`` with a Gaussian x. The variance of a quadratic form is exact for a Gaussian
only in special cases (e.g. L = 1, α = 1, κ = 2, β = 0): in general the UT gives
``4μᵀAPAμ + γ² Σ_j B_jj² + (β − α²)(tr B)²`` with ``B = SᵀAS``, against ``4μᵀAPAμ + 2 tr(B²)``.

**Negative centre weight.** The paper's κ = 3 − L with α = 1 gives λ = 3 − L < 0 for L > 3, hence
``W₀^(m) < 0`` (and ``W₀^(c) < 0`` for L > 5 with β = 2). A covariance summed with such weights is
still positive semi-definite for *every* function iff ``α²κ + βL ≥ 0`` (proof in
``tests/test_unscented.py``: the weighted mean fixes Σ W d_i = −W₀^(m) d₀, and Cauchy–Schwarz bounds
the variance below by ``d₀² (α²κ + βL)/L``). The paper's α = 1, β = 2, κ = 3 − L gives 3 + L > 0, so
there definiteness is lost only to rounding or rank deficiency; with β < (L − 3)/L (e.g. β = 0) it
can be lost for real. Policy (used by the filters):

1. every covariance is symmetrised, ``P ← (P + Pᵀ)/2`` (silently: that is rounding, not a repair);
2. a Cholesky factorisation is attempted; it both checks positive definiteness and provides the
   square root the next sigma-point draw needs (so the check is free);
3. if it fails, :func:`repair_covariance` works *in correlation space*
   (``C = D⁻¹ P D⁻¹``, ``D = diag(√P_ii)``: independent of the states' units — km², (m/s)², B* and
   nT² differ by 10¹⁵, and a floor relative to λ_max would swamp the small-variance states) and
   replaces each eigenvalue λ of C by ``max(|λ|, floor)``; the UKF's predict first tries dropping
   the negative centre term (see :mod:`hil.estimation.ukf`);
4. every repair returns a :class:`RepairRecord`, which the filters put in their step results.

All functions take arrays of sigma points ``(N, L)`` at once; nothing loops over points.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf as _dpotrf

from hil.errors import ConfigError, EstimationError

FloatArray = NDArray[np.float64]

__all__ = [
    "CORRELATION_EIGENVALUE_FLOOR",
    "KAPPA_3_MINUS_L",
    "RepairRecord",
    "UnscentedWeights",
    "augmented_sigma_points",
    "matrix_sqrt_psd",
    "resolve_kappa",
    "correlation_min_eigenvalue",
    "repair_covariance",
    "robust_cholesky",
    "try_cholesky",
    "sigma_points",
    "symmetrise",
    "unscented_transform",
    "unscented_weights",
    "weighted_covariance",
]

#: The paper's choice of the secondary scaling parameter, κ = 3 − L (Julier's rule for a Gaussian).
KAPPA_3_MINUS_L = "3-L"

#: Smallest eigenvalue allowed in the correlation matrix after a repair (condition number ≲ 1e10,
#: so the Cholesky factorisation that follows always succeeds in double precision).
CORRELATION_EIGENVALUE_FLOOR = 1e-10


def resolve_kappa(kappa: float | str, L: int) -> float:
    """Return the numeric κ for dimension ``L``.

    ``kappa`` is a number or the string ``"3-L"`` (spaces and case ignored), which means ``3 − L``
    for whatever dimension the sigma points are drawn in.

    >>> resolve_kappa("3-L", 13), resolve_kappa(0, 13)
    (-10.0, 0.0)
    """
    if isinstance(kappa, str):
        if kappa.replace(" ", "").upper() == "3-L":
            return 3.0 - L
        raise ConfigError(f"kappa must be a number or '3-L', got {kappa!r}", key="kappa")
    k = float(kappa)
    if not math.isfinite(k):
        raise ConfigError(f"kappa must be finite, got {kappa!r}", key="kappa")
    return k


@dataclass(frozen=True, slots=True)
class UnscentedWeights:
    """Weights of the scaled unscented transform for dimension ``L`` (eqs. 12–13).

    ``wm``, ``wc``: ``(2L + 1,)``; ``gamma = √(L + λ)``; ``w`` = the common non-centre weight
    ``1 / (2(L + λ))``; ``wm0``, ``wc0``: the centre weights ``wm[0]``, ``wc[0]`` as floats. Order of
    points: centre, the L "+" points, the L "−" points.
    """

    L: int
    alpha: float
    beta: float
    kappa: float
    lam: float
    gamma: float
    w: float
    wm: FloatArray
    wc: FloatArray
    wm0: float
    wc0: float

    @property
    def n_points(self) -> int:
        """Number of sigma points, 2L + 1."""
        return 2 * self.L + 1

    @property
    def centre_negative(self) -> bool:
        """True when either centre weight is negative (covariances may lose definiteness)."""
        return bool(self.wm[0] < 0.0 or self.wc[0] < 0.0)


def unscented_weights(L: int, alpha: float = 1.0, beta: float = 2.0,
                      kappa: float | str = KAPPA_3_MINUS_L) -> UnscentedWeights:
    """Weights (eqs. 12–13) for an ``L``-dimensional sigma-point set.

    Requires ``L + λ = α²(L + κ) > 0`` (otherwise the spread γ is not real): raises
    :class:`~hil.errors.ConfigError`. Paper defaults: α = 1, β = 2, κ = 3 − L.
    """
    if L < 1:
        raise ConfigError(f"sigma-point dimension must be ≥ 1, got {L}", key="L")
    a = float(alpha)
    b = float(beta)
    if not (math.isfinite(a) and a > 0.0):
        raise ConfigError(f"alpha must be a positive number, got {alpha!r}", key="alpha")
    if not math.isfinite(b):
        raise ConfigError(f"beta must be finite, got {beta!r}", key="beta")
    k = resolve_kappa(kappa, L)
    c = a * a * (L + k)  # L + λ
    if not c > 0.0:
        raise ConfigError(f"alpha²·(L + kappa) must be > 0 (L={L}, alpha={a}, kappa={k}): "
                          "choose kappa > −L", key="kappa")
    lam = c - L
    w = 0.5 / c
    wm = np.full(2 * L + 1, w)
    wc = wm.copy()
    wm[0] = lam / c
    wc[0] = lam / c + 1.0 - a * a + b
    wm.setflags(write=False)
    wc.setflags(write=False)
    return UnscentedWeights(L=L, alpha=a, beta=b, kappa=k, lam=lam, gamma=math.sqrt(c), w=w, wm=wm, wc=wc,
                            wm0=float(wm[0]), wc0=float(wc[0]))


def _cholesky(P: FloatArray) -> FloatArray:
    """Lower Cholesky factor (raises ``numpy.linalg.LinAlgError`` if P is not positive definite).

    LAPACK ``dpotrf`` directly (≈ 1 µs for 8×8 against ≈ 3.5 µs through ``numpy.linalg.cholesky``);
    it reads the lower triangle only and does not detect NaN (callers check the result's last
    diagonal element, into which any NaN/inf of P propagates).
    """
    c, info = _dpotrf(P, lower=1, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix is not positive definite (dpotrf info={info})")
    return cast(FloatArray, c)


def sigma_points(mean: FloatArray, sqrt_cov: FloatArray, gamma: float) -> FloatArray:
    """Sigma points ``(2L + 1, L)``: ``[μ, μ + γ s_1 … μ + γ s_L, μ − γ s_1 … μ − γ s_L]``.

    ``mean`` ``(L,)``; ``sqrt_cov`` ``(L, L)`` any square root with ``S Sᵀ = P`` (columns ``s_j``).
    """
    L = mean.shape[0]
    out = np.empty((2 * L + 1, L))
    out[:] = mean
    d = gamma * sqrt_cov.T
    out[1:L + 1] += d
    out[L + 1:] -= d
    return out


def augmented_sigma_points(x: FloatArray, sqrt_P: FloatArray, sqrt_Q: FloatArray,
                           gamma: float) -> tuple[FloatArray, FloatArray]:
    """Sigma points of the augmented state ``xᵃ = [x; w]``, ``Pᵃ = blkdiag(P, Q)``, split in parts.

    ``x`` ``(n,)``, ``sqrt_P`` ``(n, n)``, ``sqrt_Q`` ``(q, q)``; L = n + q. Returns
    ``chi_x`` ``(2L + 1, n)`` and ``chi_w`` ``(2L + 1, q)`` (the noise mean is zero). Because the
    square root of a block-diagonal matrix is block-diagonal, points 1…n and L+1…L+n move only x,
    points n+1…L and L+n+1…2L move only w.
    """
    n = x.shape[0]
    q = sqrt_Q.shape[0]
    L = n + q
    chi_x = np.empty((2 * L + 1, n))
    chi_x[:] = x
    dx = gamma * sqrt_P.T
    chi_x[1:n + 1] += dx
    chi_x[L + 1:L + n + 1] -= dx
    chi_w = np.zeros((2 * L + 1, q))
    dw = gamma * sqrt_Q.T
    chi_w[n + 1:L + 1] = dw
    chi_w[L + n + 1:] = -dw
    return chi_x, chi_w


def weighted_covariance(dy: FloatArray, wc: FloatArray, dz: FloatArray | None = None) -> FloatArray:
    """``Σ_i wc_i dy_i dz_iᵀ`` for deviations ``dy`` ``(N, a)``, ``dz`` ``(N, b)`` (default dy) → ``(a, b)``.
    """
    return (dy.T * wc) @ (dy if dz is None else dz)


def symmetrise(P: FloatArray) -> FloatArray:
    """``(P + Pᵀ)/2`` (a new array)."""
    return 0.5 * (P + P.T)


def matrix_sqrt_psd(Q: FloatArray) -> FloatArray:
    """A square root ``S`` with ``S Sᵀ = Q`` of a symmetric positive *semi*-definite matrix.

    Diagonal Q (the usual process noise): ``diag(√Q_ii)``. Otherwise Cholesky, and for a singular Q
    (a noise input switched off) ``V diag(√max(w, 0))`` from its eigen-decomposition. Raises
    :class:`~hil.errors.EstimationError` for negative variances or non-finite entries.
    """
    Q = np.asarray(Q, dtype=float)
    d = np.diagonal(Q)
    if not np.all(np.isfinite(Q)):
        raise EstimationError("process noise covariance has non-finite entries")
    if np.count_nonzero(Q - np.diag(d)) == 0:
        if np.any(d < 0.0):
            raise EstimationError(f"process noise covariance has negative variances: {d}")
        return np.diag(np.sqrt(d))
    try:
        return _cholesky(Q)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(symmetrise(Q))
        if w.min() < -1e-12 * max(abs(w.max()), 1e-300):
            raise EstimationError(f"process noise covariance is not positive semi-definite "
                                  f"(eigenvalues {w})") from None
        return V * np.sqrt(np.clip(w, 0.0, None))


@dataclass(frozen=True, slots=True)
class RepairRecord:
    """What a covariance repair did (docs/guide/service.md: loss of positive definiteness is repaired and
    flagged).

    ``stage``: where (``"predict"``, ``"update"``, ``"set_state"``, …); ``kind``:
    ``"eigenvalue"`` (correlation-space eigenvalue repair), ``"eigenvalue+nonpositive_variance"``,
    or ``"negative_centre_term_dropped"`` (UKF predict, see :mod:`hil.estimation.ukf`);
    ``min_eigenvalue``: smallest eigenvalue of the correlation matrix before repair (dimensionless);
    ``n_clipped``: eigenvalues changed (negative or below the floor); ``max_rel_variance_change``: largest
    ``|ΔP_ii| / P_ii`` the repair caused; ``n_nonpositive_variances``: diagonal entries ≤ 0 that were
    replaced (their row and column decorrelated).
    """

    stage: str
    kind: str
    min_eigenvalue: float
    n_clipped: int
    max_rel_variance_change: float
    n_nonpositive_variances: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return {"stage": self.stage, "kind": self.kind, "min_eigenvalue": self.min_eigenvalue,
                "n_clipped": self.n_clipped, "max_rel_variance_change": self.max_rel_variance_change,
                "n_nonpositive_variances": self.n_nonpositive_variances}


def try_cholesky(P: FloatArray, stage: str = "") -> tuple[FloatArray, FloatArray | None]:
    """Symmetrise ``P`` and attempt its lower Cholesky factor: ``(P_sym, L or None)``.

    Raises :class:`~hil.errors.EstimationError` if P has non-finite entries (NaN/inf propagate into
    the last diagonal element of the factor, so that one element is what is checked).
    """
    Ps = symmetrise(P)
    try:
        Lc = _cholesky(Ps)
    except np.linalg.LinAlgError:
        if not np.all(np.isfinite(Ps)):
            raise EstimationError(f"covariance ({stage or 'unknown stage'}) has non-finite entries; "
                                  "cannot repair: check the model functions for NaN/inf") from None
        return Ps, None
    if not math.isfinite(Lc[-1, -1]):
        raise EstimationError(f"covariance ({stage or 'unknown stage'}) has non-finite entries; "
                              "cannot repair: check the model functions for NaN/inf")
    return Ps, Lc


def correlation_min_eigenvalue(P: FloatArray) -> float:
    """Smallest eigenvalue of the correlation matrix of ``P`` (NaN if a variance is ≤ 0)."""
    d = np.diagonal(P)
    if not np.all(d > 0.0):
        return math.nan
    s = np.sqrt(d)
    return float(np.linalg.eigvalsh(P / np.outer(s, s))[0])


def repair_covariance(P: FloatArray, stage: str = "", eig_floor: float = CORRELATION_EIGENVALUE_FLOOR,
                      fallback_variances: FloatArray | None = None
                      ) -> tuple[FloatArray, FloatArray, RepairRecord]:
    """Make a symmetric, finite, not positive definite ``P`` ``(n, n)`` positive definite.

    1. Non-positive variances ``P_ii ≤ 0`` are replaced by ``fallback_variances[i]`` (the filters
       pass the variance before the step, i.e. "this step told us nothing") or, without one, by
       ``1e-12 ×`` the smallest positive variance; their correlations are removed.
    2. In correlation space ``C = D⁻¹ P D⁻¹`` (``D = diag √P_ii``, so the repair does not depend on
       the states' units), each eigenvalue λ is replaced by ``max(|λ|, eig_floor)``: a negative
       eigenvalue keeps its magnitude (conservative — clipping it to ~0 would declare that direction
       perfectly known, which is how a filter's covariance collapses), a tiny one is raised to the
       floor. Then ``P = D C D``.

    Returns ``(P_repaired, L_lower, record)``; raises :class:`~hil.errors.EstimationError` if even
    that fails.
    """
    Ps = symmetrise(P)
    d0 = np.diagonal(Ps).copy()
    bad = ~(d0 > 0.0)
    n_bad = int(np.count_nonzero(bad))
    if n_bad:
        if fallback_variances is not None and np.all(np.asarray(fallback_variances)[bad] > 0.0):
            repl = np.asarray(fallback_variances, dtype=float)[bad]
        else:
            pos = d0[~bad]
            repl = np.full(n_bad, float(pos.min()) * 1e-12 if pos.size else 1.0)
        Ps = Ps.copy()
        Ps[bad, :] = 0.0
        Ps[:, bad] = 0.0
        Ps[bad, bad] = repl
    s = np.sqrt(np.diagonal(Ps))
    ss = np.outer(s, s)
    w, V = np.linalg.eigh(Ps / ss)
    floor_e = eig_floor
    for _ in range(4):
        wr = np.maximum(np.abs(w), floor_e)
        Pr = symmetrise((V * wr) @ V.T * ss)
        try:
            Lc = _cholesky(Pr)
        except np.linalg.LinAlgError:
            floor_e *= 100.0
            continue
        d1 = np.diagonal(Pr)
        ok = ~bad
        rel = float(np.max(np.abs(d1[ok] - d0[ok]) / d0[ok])) if np.any(ok) else 0.0
        rec = RepairRecord(stage=stage, kind="eigenvalue" + ("+nonpositive_variance" if n_bad else ""),
                           min_eigenvalue=float(w.min()), n_clipped=int(np.count_nonzero(w < floor_e)),
                           max_rel_variance_change=rel, n_nonpositive_variances=n_bad)
        return Pr, Lc, rec
    raise EstimationError(f"covariance ({stage or 'unknown stage'}) could not be repaired "
                          f"(correlation eigenvalues {w})")


def robust_cholesky(P: FloatArray, stage: str = "", eig_floor: float = CORRELATION_EIGENVALUE_FLOOR,
                    fallback_variances: FloatArray | None = None
                    ) -> tuple[FloatArray, FloatArray, RepairRecord | None]:
    """Symmetrise ``P`` ``(n, n)`` and factor it; repair it first if it is not positive definite.

    Returns ``(P_sym_or_repaired, L_lower, repair)`` with ``L Lᵀ = P``; ``repair`` is None when the
    Cholesky factorisation of the symmetrised input succeeded (P only symmetrised), else the record
    of :func:`repair_covariance`. Raises :class:`~hil.errors.EstimationError` for non-finite P.
    """
    Ps, Lc = try_cholesky(P, stage)
    if Lc is not None:
        return Ps, Lc, None
    return repair_covariance(Ps, stage, eig_floor, fallback_variances)


def unscented_transform(f: Callable[[FloatArray], FloatArray], mean: FloatArray, cov: FloatArray,
                        weights: UnscentedWeights, repair: bool = False
                        ) -> tuple[FloatArray, FloatArray, FloatArray, RepairRecord | None]:
    """Push ``N(mean, cov)`` through ``f`` with the scaled UT (eqs. 7–11 without noise terms).

    ``f`` maps sigma points ``(2L + 1, L)`` to ``(2L + 1, m)`` in one call. Returns
    ``(y_mean (m,), P_y (m, m), P_xy (L, m), repair)``; ``P_y`` is only symmetrised unless
    ``repair=True``, in which case it goes through :func:`robust_cholesky` (``repair`` = its record).

    >>> import numpy as np
    >>> w = unscented_weights(2, 1.0, 2.0, "3-L")
    >>> m, P, C, _ = unscented_transform(lambda X: X @ np.array([[2.0], [1.0]]), np.zeros(2), np.eye(2), w)
    >>> round(float(P[0, 0]), 12)  # = M P Mᵀ = 2² + 1² exactly, up to rounding
    5.0
    """
    mean = np.asarray(mean, dtype=float)
    L = mean.shape[0]
    if weights.L != L:
        raise ValueError(f"weights are for L={weights.L}, mean has L={L}")
    S = _cholesky(symmetrise(np.asarray(cov, dtype=float)))
    chi = sigma_points(mean, S, weights.gamma)
    Y = np.asarray(f(chi), dtype=float)
    if Y.ndim == 1:
        Y = Y[:, None]
    y = weights.wm @ Y
    dY = Y - y
    Py = symmetrise(weighted_covariance(dY, weights.wc))
    # χ_i − μ is ±γ s_j exactly; the centre term vanishes.
    Pxy = weights.w * weights.gamma * (S @ (dY[1:L + 1] - dY[L + 1:]))
    rec = None
    if repair:
        Py, _, rec = robust_cholesky(Py, stage="unscented_transform")
    return y, Py, Pxy, rec

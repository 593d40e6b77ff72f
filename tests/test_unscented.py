"""The scaled unscented transform: what it gets exactly right, and the covariance repair.

Derivations (z = S⁻¹(x − μ) ~ N(0, I), S the lower Cholesky factor of P, sigma points z = 0, ±γ e_j,
γ² = L + λ = α²(L + κ), non-centre weight W = 1/(2γ²), W₀^(m) = λ/γ², W₀^(c) = W₀^(m) + 1 − α² + β):

* linear map y = Mx + b: every deviation is M(χ − μ) = ±γ M s_j, so ȳ = Mμ + b and
  P_y = 2W γ² Σ_j M s_j s_jᵀ Mᵀ = M P Mᵀ exactly, for any α, β, κ (β multiplies a zero deviation);
* quadratic form y = xᵀAx = c + 2bᵀz + zᵀBz (c = μᵀAμ, b = SᵀAμ, B = SᵀAS):
  ȳ = c + tr B = μᵀAμ + tr(AP) exactly, for any α, β, κ;
  P_xy = Σ W (±γ s_j)(±2γ b_j) = 2 S b = 2PAμ exactly (Gaussian third moments vanish);
  Cov(y₁, y₂) = 4 b₁ᵀb₂ + γ² Σ_j B₁,jj B₂,jj + (β − α²) tr B₁ tr B₂, whereas for a Gaussian
  Cov(y₁, y₂) = 4 b₁ᵀb₂ + 2 tr(B₁B₂). So the variance is exact when L = 1 and α²κ + β = 2
  (κ = 3 − L = 2 needs β = 0; β = 2 needs κ = 0), and for diagonal B in L dimensions when β = α² and
  γ² = 2 — never for a general B, because the UT has no mixed fourth moments E[z_i² z_j²].
* positive semi-definiteness: with Σ W^(m) d_i = 0 for the deviations d_i of any projection,
  Cauchy–Schwarz gives Σ_{i≥1} W d_i² ≥ (W₀^(m) d₀)² γ²/L, hence
  Var ≥ d₀² (W₀^(c) + (W₀^(m))² γ²/L) = d₀² (α²κ + βL)/L. The UT covariance of *any* function is PSD
  iff α²κ + βL ≥ 0 — true for the paper's α = 1, β = 2, κ = 3 − L (= 3 + L), false for β = 0,
  κ = 3 − L, L > 3, where a function with equal non-centre deviations gives a negative variance.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.errors import ConfigError, EstimationError
from hil.estimation.gating import GateConfig
from hil.estimation.sigma_points import (
    CORRELATION_EIGENVALUE_FLOOR,
    augmented_sigma_points,
    matrix_sqrt_psd,
    resolve_kappa,
    robust_cholesky,
    sigma_points,
    unscented_transform,
    unscented_weights,
    weighted_covariance,
)
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter

EPS = np.finfo(float).eps
# (alpha, beta, kappa): paper default (negative centre weight for L > 3), positive weights,
# a tiny alpha (large cancelling weights), beta = 0 with 3 − L (negative W0^(c)), a kappa > 0.
PARAMS = [(1.0, 2.0, "3-L"), (1.0, 2.0, 0.0), (1e-3, 2.0, 0.0), (1.0, 0.0, "3-L"), (0.5, 2.0, 1.0)]
DIMS = [1, 3, 8, 13]


def _random_gaussian(rng: np.random.Generator, L: int) -> tuple[np.ndarray, np.ndarray]:
    mu = rng.normal(size=L)
    A = rng.normal(size=(L, L))
    return mu, A @ A.T + 0.1 * np.eye(L)


def _rounding_tol(weights, scale: float) -> float:
    """Rounding bound of a weighted sum: a few ε per term times Σ|w| times the magnitude summed."""
    return 64 * EPS * float(np.abs(weights.wc).sum() + np.abs(weights.wm).sum()) * scale


# ------------------------------------------------------------------------------------------- weights
@pytest.mark.parametrize("L", DIMS)
@pytest.mark.parametrize("alpha,beta,kappa", PARAMS)
def test_weights_eqs_12_13(L: int, alpha: float, beta: float, kappa: float | str) -> None:
    w = unscented_weights(L, alpha, beta, kappa)
    k = 3.0 - L if kappa == "3-L" else float(kappa)
    c = alpha**2 * (L + k)  # L + λ, formed without the cancellation of (α²(L+κ) − L) + L
    lam = c - L
    assert w.kappa == k and w.lam == pytest.approx(lam, abs=1e-12)
    assert w.wm.shape == w.wc.shape == (2 * L + 1,)
    assert w.wm.sum() == pytest.approx(1.0, abs=1e-9)
    assert w.wm[0] == pytest.approx(lam / c, rel=1e-12)
    assert w.wc[0] == pytest.approx(lam / c + 1 - alpha**2 + beta, rel=1e-12)
    np.testing.assert_allclose(w.wm[1:], 1.0 / (2 * c), rtol=1e-12)
    np.testing.assert_array_equal(w.wc[1:], w.wm[1:])
    assert w.gamma**2 == pytest.approx(c, rel=1e-12)


def test_paper_kappa_gives_negative_centre_weight() -> None:
    for L, wm0 in ((9, -6 / 3), (11, -8 / 3), (13, -10 / 3)):
        w = unscented_weights(L, 1.0, 2.0, "3-L")
        assert w.lam == 3 - L and w.wm[0] == pytest.approx(wm0) and w.centre_negative
    w0 = unscented_weights(13, 1.0, 2.0, 0.0)  # the acquisition override: all weights ≥ 0
    assert w0.wm[0] == 0.0 and w0.wc[0] == 2.0 and not w0.centre_negative


def test_kappa_strings_and_invalid_parameters() -> None:
    assert resolve_kappa(" 3 - l ", 11) == -8.0
    with pytest.raises(ConfigError) as e:
        resolve_kappa("3-n", 5)
    assert e.value.key == "kappa"
    with pytest.raises(ConfigError):
        unscented_weights(5, 1.0, 2.0, -5.0)  # L + κ = 0: no spread
    with pytest.raises(ConfigError):
        unscented_weights(5, 0.0, 2.0, 0.0)


# ------------------------------------------------------------------------------------- sigma points
@pytest.mark.parametrize("alpha,beta,kappa", PARAMS)
def test_sigma_point_shapes_and_moments(alpha: float, beta: float, kappa: float | str) -> None:
    rng = np.random.default_rng(1)
    L = 8
    mu, P = _random_gaussian(rng, L)
    w = unscented_weights(L, alpha, beta, kappa)
    X = sigma_points(mu, np.linalg.cholesky(P), w.gamma)
    assert X.shape == (2 * L + 1, L)
    np.testing.assert_array_equal(X[0], mu)
    scale = float(np.abs(X).max())
    np.testing.assert_allclose(w.wm @ X, mu, rtol=0, atol=_rounding_tol(w, scale))
    np.testing.assert_allclose(weighted_covariance(X - mu, w.wc), P, rtol=0,
                               atol=_rounding_tol(w, scale**2))


def test_augmented_sigma_points_structure() -> None:
    rng = np.random.default_rng(2)
    n, q = 8, 5
    x, P = _random_gaussian(rng, n)
    _, Q = _random_gaussian(rng, q)
    w = unscented_weights(n + q, 1.0, 2.0, "3-L")
    cx, cw = augmented_sigma_points(x, np.linalg.cholesky(P), np.linalg.cholesky(Q), w.gamma)
    assert cx.shape == (27, n) and cw.shape == (27, q)
    full = sigma_points(np.r_[x, np.zeros(q)],
                        np.block([[np.linalg.cholesky(P), np.zeros((n, q))],
                                  [np.zeros((q, n)), np.linalg.cholesky(Q)]]), w.gamma)
    np.testing.assert_allclose(np.hstack([cx, cw]), full, rtol=0, atol=1e-13 * np.abs(full).max())


def test_matrix_sqrt_psd_diagonal_full_and_singular() -> None:
    rng = np.random.default_rng(3)
    _, Q = _random_gaussian(rng, 4)
    for M in (np.diag([1e-10, 4.0, 0.0]), Q, np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])):
        S = matrix_sqrt_psd(M)
        np.testing.assert_allclose(S @ S.T, M, rtol=0, atol=1e-12 * np.abs(M).max())
    with pytest.raises(EstimationError):
        matrix_sqrt_psd(np.diag([1.0, -1.0]))


# ------------------------------------------------------------------------------- exact moments
@pytest.mark.parametrize("L", DIMS)
@pytest.mark.parametrize("alpha,beta,kappa", PARAMS)
def test_linear_map_mean_and_covariance_exact(L: int, alpha: float, beta: float, kappa: float | str) -> None:
    rng = np.random.default_rng(10 + L)
    mu, P = _random_gaussian(rng, L)
    M = rng.normal(size=(3, L))
    b = rng.normal(size=3)
    w = unscented_weights(L, alpha, beta, kappa)
    y, Py, Pxy, _ = unscented_transform(lambda X: X @ M.T + b, mu, P, w)
    scale = float(np.abs(M).sum(axis=1).max() * (np.abs(mu).max() + w.gamma * np.sqrt(np.diag(P).max())))
    np.testing.assert_allclose(y, M @ mu + b, rtol=0, atol=_rounding_tol(w, scale))
    np.testing.assert_allclose(Py, M @ P @ M.T, rtol=0, atol=_rounding_tol(w, scale**2))
    np.testing.assert_allclose(Pxy, P @ M.T, rtol=0, atol=_rounding_tol(w, scale**2))


def _quadratic_case(L: int, seed: int):
    rng = np.random.default_rng(seed)
    mu, P = _random_gaussian(rng, L)
    As = []
    for _ in range(2):
        A = rng.normal(size=(L, L))
        As.append(A + A.T)
    f = lambda X: np.stack([np.einsum("ni,ij,nj->n", X, A, X) for A in As], axis=1)  # noqa: E731
    return mu, P, As, f


@pytest.mark.parametrize("L", DIMS)
@pytest.mark.parametrize("alpha,beta,kappa", PARAMS)
def test_quadratic_mean_and_cross_covariance_exact(L: int, alpha: float, beta: float,
                                                   kappa: float | str) -> None:
    mu, P, As, f = _quadratic_case(L, 20 + L)
    w = unscented_weights(L, alpha, beta, kappa)
    y, Py, Pxy, _ = unscented_transform(f, mu, P, w)
    X = sigma_points(mu, np.linalg.cholesky(P), w.gamma)
    scale = float(np.abs(f(X)).max())
    for k, A in enumerate(As):
        assert abs(y[k] - (np.trace(A @ P) + mu @ A @ mu)) <= _rounding_tol(w, scale)
        np.testing.assert_allclose(Pxy[:, k], 2 * P @ A @ mu, rtol=0,
                                   atol=_rounding_tol(w, scale * float(np.abs(X - mu).max())))


@pytest.mark.parametrize("L", DIMS)
@pytest.mark.parametrize("alpha,beta,kappa", PARAMS)
def test_quadratic_covariance_matches_derived_formula(L: int, alpha: float, beta: float,
                                                      kappa: float | str) -> None:
    mu, P, As, f = _quadratic_case(L, 30 + L)
    w = unscented_weights(L, alpha, beta, kappa)
    _, Py, _, _ = unscented_transform(f, mu, P, w)
    S = np.linalg.cholesky(P)
    bs = [S.T @ A @ mu for A in As]
    Bs = [S.T @ A @ S for A in As]
    g2 = w.gamma**2
    expected = np.array([[4 * bs[i] @ bs[j] + g2 * np.diagonal(Bs[i]) @ np.diagonal(Bs[j])
                          + (w.beta - w.alpha**2) * np.trace(Bs[i]) * np.trace(Bs[j])
                          for j in range(2)] for i in range(2)])
    X = sigma_points(mu, S, w.gamma)
    Y = f(X)
    dev = float(np.abs(Y - (w.wm @ Y)).max())  # deviations from the mean, the terms of eq. (10)
    # the weighted mean carries ε·Σ|w|·|Y| of rounding, which enters the covariance times the deviations
    np.testing.assert_allclose(Py, expected, rtol=0,
                               atol=_rounding_tol(w, dev * (dev + float(np.abs(Y).max()))))


def _gaussian_quadratic_cov(mu: np.ndarray, P: np.ndarray, A: np.ndarray) -> float:
    return float(2 * np.trace(A @ P @ A @ P) + 4 * mu @ A @ P @ A @ mu)


@pytest.mark.parametrize("alpha,beta,kappa", [(1.0, 0.0, "3-L"), (1.0, 2.0, 0.0), (0.5, 1.0, 4.0)])
def test_quadratic_variance_exact_for_gaussian_in_1d_when_alpha2_kappa_plus_beta_is_2(
        alpha: float, beta: float, kappa: float | str) -> None:
    mu, P, A = np.array([0.7]), np.array([[2.5]]), np.array([[1.3]])
    w = unscented_weights(1, alpha, beta, kappa)
    assert w.alpha**2 * w.kappa + w.beta == pytest.approx(2.0)
    _, Py, _, _ = unscented_transform(lambda X: np.einsum("ni,ij,nj->n", X, A, X), mu, P, w)
    assert Py[0, 0] == pytest.approx(_gaussian_quadratic_cov(mu, P, A), rel=1e-12)


def test_paper_parameters_overstate_quadratic_variance_in_1d_by_2B2() -> None:
    """α = 1, β = 2, κ = 3 − L = 2: the UT variance is (α²κ + β − 2) B² = 2B² too large."""
    mu, P, A = np.array([0.7]), np.array([[2.5]]), np.array([[1.3]])
    w = unscented_weights(1, 1.0, 2.0, "3-L")
    _, Py, _, _ = unscented_transform(lambda X: np.einsum("ni,ij,nj->n", X, A, X), mu, P, w)
    B = float(A[0, 0] * P[0, 0])
    assert Py[0, 0] - _gaussian_quadratic_cov(mu, P, A) == pytest.approx(2 * B**2, rel=1e-10)


def test_quadratic_variance_exact_for_diagonal_B_only() -> None:
    L = 4
    w = unscented_weights(L, 1.0, 1.0, 2.0 - L)  # β = α², γ² = 2
    rng = np.random.default_rng(5)
    mu = rng.normal(size=L)
    P = np.diag(rng.uniform(0.5, 2.0, size=L))
    Ad = np.diag(rng.normal(size=L))  # B = SᵀAS diagonal
    f = lambda A: (lambda X: np.einsum("ni,ij,nj->n", X, A, X))  # noqa: E731
    _, Py, _, _ = unscented_transform(f(Ad), mu, P, w)
    assert Py[0, 0] == pytest.approx(_gaussian_quadratic_cov(mu, P, Ad), rel=1e-12)
    Ag = rng.normal(size=(L, L))
    Ag = Ag + Ag.T  # off-diagonal B: the mixed fourth moments are missing
    _, Py, _, _ = unscented_transform(f(Ag), mu, P, w)
    true = _gaussian_quadratic_cov(mu, P, Ag)
    S = np.sqrt(P)
    B = S @ Ag @ S
    missing = 2 * (np.sum(B**2) - np.sum(np.diagonal(B) ** 2))  # 2 Σ_{j≠k} B_jk²
    assert true - Py[0, 0] == pytest.approx(missing, rel=1e-10) and missing > 0.1 * true


# -------------------------------------------------------------------------- definiteness & repair
@pytest.mark.parametrize("alpha,beta,kappa", PARAMS)
def test_ut_covariance_psd_for_any_function_iff_alpha2_kappa_plus_beta_L_nonnegative(
        alpha: float, beta: float, kappa: float | str) -> None:
    L = 13
    w = unscented_weights(L, alpha, beta, kappa)
    bound = (w.alpha**2 * w.kappa + w.beta * L) / L  # Var ≥ d0² · bound
    # The extremal function: centre value 1, every other point 0 (equal non-centre deviations).
    Y = np.zeros((2 * L + 1, 1))
    Y[0, 0] = 1.0
    d = Y - w.wm @ Y
    var = float(weighted_covariance(d, w.wc)[0, 0])
    assert var == pytest.approx(d[0, 0] ** 2 * bound, rel=1e-9, abs=1e-12)
    rng = np.random.default_rng(7)
    Yr = rng.normal(size=(2 * L + 1, 6))
    ev = np.linalg.eigvalsh(weighted_covariance(Yr - w.wm @ Yr, w.wc))
    if bound >= 0:
        assert ev.min() >= -_rounding_tol(w, float(np.abs(Yr).max()) ** 2)
    else:
        assert var < 0


def test_robust_cholesky_repairs_flags_and_is_unit_invariant() -> None:
    rng = np.random.default_rng(8)
    n = 6
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    C = V @ np.diag([-0.05, 0.3, 0.7, 1.0, 1.5, 2.55]) @ V.T  # indefinite (inertia survives scaling)
    c = np.sqrt(np.diagonal(C))
    C = C / np.outer(c, c)  # a unit-diagonal "correlation" matrix with one negative eigenvalue
    ev = np.linalg.eigvalsh(C)
    assert ev[0] < 0 < ev[1]
    D = np.diag([3e4, 3e4, 30.0, 30.0, 1e-3, 5.0])  # m, m, m/s, m/s, B*, nT: mixed units
    M = D @ C @ D
    P, Lc, rep = robust_cholesky(M, stage="test")
    assert rep is not None and rep.stage == "test" and rep.kind == "eigenvalue"
    assert rep.n_clipped == 1 and rep.min_eigenvalue == pytest.approx(ev[0], rel=1e-9)
    np.testing.assert_allclose(Lc @ Lc.T, P, rtol=0, atol=1e-12 * np.abs(P).max())
    # in the input's correlation scaling the negative eigenvalue kept its magnitude, the rest unchanged
    s0 = np.sqrt(np.diagonal(M))
    np.testing.assert_allclose(np.linalg.eigvalsh(P / np.outer(s0, s0)), np.sort(np.abs(ev)), rtol=1e-9)
    evc, Vc = np.linalg.eigh(C)
    Mt = D @ ((Vc * np.r_[-1e-13, evc[1:]]) @ Vc.T) @ D  # a rounding-level failure
    Pt, _, rt = robust_cholesky(Mt)
    assert rt is not None and rt.n_clipped == 1
    st = np.sqrt(np.diagonal(Mt))
    assert np.linalg.eigvalsh(Pt / np.outer(st, st)).min() == pytest.approx(CORRELATION_EIGENVALUE_FLOOR,
                                                                              rel=1e-3)
    P1, _, _ = robust_cholesky(C)
    np.testing.assert_allclose(P, D @ P1 @ D, rtol=1e-10)  # the same repair in any units
    # a positive definite input is only symmetrised, and not flagged
    Q = M + np.diag(np.diagonal(D) ** 2 * 0.2)
    Q[0, 1] += 1e-9
    Pq, _, rq = robust_cholesky(Q)
    assert rq is None
    np.testing.assert_array_equal(Pq, 0.5 * (Q + Q.T))


def test_robust_cholesky_nonpositive_variance_and_nonfinite() -> None:
    M = np.array([[4.0, 1.0, 0.5], [1.0, -1.0, 0.2], [0.5, 0.2, 2.0]])
    P, _, rep = robust_cholesky(M, stage="x", fallback_variances=np.array([5.0, 3.0, 2.5]))
    assert rep is not None and rep.n_nonpositive_variances == 1 and "nonpositive_variance" in rep.kind
    assert np.all(np.linalg.eigvalsh(P) > 0) and P[1, 0] == 0.0 and P[1, 1] == pytest.approx(3.0)
    M[0, 0] = np.nan
    with pytest.raises(EstimationError):
        robust_cholesky(M)


class _BumpModel:
    """x₁ = x + [w; 0] + c·e₁·exp(−(|x − x₀|² + |w|²)/σ²): the centre point alone moves in e₁.

    With σ ≪ γ every non-centre point sees exp(−3/σ²) ≈ 0, so the e₁ deviations are the extremal
    pattern of the PSD lemma and the UT variance is 1 + c²·d₀²·(α²κ + βL)/L·… < 0 for β = 0, κ = 3 − L.
    """

    def __init__(self, x0: np.ndarray, c: float, sigma: float) -> None:
        self.x0, self.c, self.sigma = x0, c, sigma

    def propagate(self, x, w, t0_s, t1_s):
        r2 = np.sum((x - self.x0) ** 2, axis=1) + np.sum(w**2, axis=1)
        out = x.copy()
        out[:, : w.shape[1]] += w
        out[:, 0] += self.c * np.exp(-r2 / self.sigma**2)
        return out

    def process_noise_cov(self, t0_s, t1_s, x=None):
        return np.eye(5)

    def predict(self, x, t_s):
        return x[:, :1]

    def measurement_noise_cov(self, t_s):
        return np.eye(1)


@pytest.mark.parametrize("beta,expect_repair", [(0.0, True), (2.0, False)])
def test_ukf_predict_negative_centre_weight_repaired_and_flagged(beta: float, expect_repair: bool) -> None:
    n = 8
    x0 = np.zeros(n)
    model = _BumpModel(x0, c=1.0, sigma=0.1)
    ukf = UnscentedKalmanFilter(model, model, FilterState(0.0, x0, np.eye(n)), beta=beta, kappa="3-L",
                                gate=GateConfig(enabled=False))
    w = ukf.weights(13)
    assert w.centre_negative
    rec = ukf.predict(10.0)
    assert rec is not None
    assert (len(rec.repairs) == 1) is expect_repair
    if expect_repair:
        r0 = rec.repairs[0]
        assert r0.stage == "predict" and r0.kind == "negative_centre_term_dropped"
        # the raw e₁ variance was 2 + d₀²·(α²κ + βL)/L < 0; dropping W₀^(c) d₀d₀ᵀ leaves Σ W d_i²
        w13 = ukf.weights(13)
        d0 = 1.0 * (1.0 - w13.wm[0])
        assert ukf.P[0, 0] == pytest.approx(2.0 + w13.w * 26 * (w13.wm[0]) ** 2, rel=1e-9)  # x₁, w₁: 1 each
        assert 2.0 + d0**2 * (w13.alpha**2 * w13.kappa + w13.beta * 13) / 13 < 0
    assert np.linalg.eigvalsh(ukf.P).min() > 0
    np.linalg.cholesky(ukf.P)
    r = ukf.update([0.1], 10.0)
    assert r.accepted and np.linalg.eigvalsh(ukf.P).min() > 0

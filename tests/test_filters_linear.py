"""UKF, EKF and the unscented RTS smoother on a linear-Gaussian problem, against textbook formulas.

Constant-velocity motion in 2-D, x = [p_x, p_y, v_x, v_y] (m, m/s), a piecewise-constant acceleration
w (m/s², q = 2) held over each step (x₁ = F x + G w, G = [dt²/2 I; dt I]) and position measurements
(m = 2, or p_x only, m = 1). On a linear model the unscented transform is exact (mean and covariance
of a linear map, tests/test_unscented.py), so the UKF with augmented noise — for any α, β, κ,
including the negative centre weight of κ = 3 − L — must reproduce the Kalman filter up to rounding;
so must the EKF (Γ Q Γᵀ = G Q Gᵀ), and the URTS smoother must reproduce the RTS smoother. 1e-9
relative is many orders above the rounding (≈ 1e-13 here) and far below any modelling difference.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import chi2

from hil.errors import DataError, EstimationError
from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.gating import REASON_NIS, REASON_NONFINITE_MEASUREMENT, REASON_WARMUP, GateConfig
from hil.estimation.smoother import UnscentedRTSSmoother
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter

SIGMA_A_M_S2 = 0.05
SIGMA_POS_M = 5.0
RTOL = 1e-9


def _F(dt: float) -> np.ndarray:
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    return F


def _G(dt: float) -> np.ndarray:
    return np.vstack([0.5 * dt**2 * np.eye(2), dt * np.eye(2)])


class ConstantVelocity:
    """Process model for both filters (UKF: propagate; EKF: propagate_with_stm)."""

    def propagate(self, x, w, t0_s, t1_s):
        dt = t1_s - t0_s
        return x @ _F(dt).T + w @ _G(dt).T

    def propagate_with_stm(self, x, t0_s, t1_s):
        dt = t1_s - t0_s
        return _F(dt) @ x, _F(dt), _G(dt)

    def process_noise_cov(self, t0_s, t1_s, x=None):
        return SIGMA_A_M_S2**2 * np.eye(2)


class Position:
    def __init__(self, H: np.ndarray) -> None:
        self.H = H
        self.R = SIGMA_POS_M**2 * np.eye(H.shape[0])

    def predict(self, x, t_s):
        return x @ self.H.T

    def predict_with_jacobian(self, x, t_s):
        return self.H @ x, self.H

    def measurement_noise_cov(self, t_s):
        return self.R


H_XY = np.hstack([np.eye(2), np.zeros((2, 2))])
H_X = np.array([[1.0, 0.0, 0.0, 0.0]])
X0_TRUE = np.array([1000.0, -500.0, 7.0, 3.0])
P0 = np.diag([100.0**2, 100.0**2, 5.0**2, 5.0**2])


def _scenario(n_steps: int, H: np.ndarray, seed: int = 4):
    """Truth simulated with the filter's own model; irregular sampling (5, 10, 20 s)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.choice([5.0, 10.0, 20.0], size=n_steps))
    x = X0_TRUE.copy()
    ys = []
    t_prev = 0.0
    for tk in t:
        x = _F(tk - t_prev) @ x + _G(tk - t_prev) @ rng.normal(0.0, SIGMA_A_M_S2, 2)
        ys.append(H @ x + rng.normal(0.0, SIGMA_POS_M, H.shape[0]))
        t_prev = tk
    x0 = X0_TRUE + rng.multivariate_normal(np.zeros(4), P0)
    return t, np.array(ys), x0


def _kalman(x0, P0_, t, ys, H, scale=1.0, p=0.0, skip=()):
    """Textbook KF (with the same underweighting formula), keeping what RTS needs."""
    R = SIGMA_POS_M**2 * np.eye(H.shape[0])
    Q = SIGMA_A_M_S2**2 * np.eye(2)
    x, P, t_prev = x0, P0_, 0.0
    out = []
    for k, (tk, y) in enumerate(zip(t, ys, strict=True)):
        F, G = _F(tk - t_prev), _G(tk - t_prev)
        xp, Pp = F @ x, F @ P @ F.T + G @ Q @ G.T
        rec = {"F": F, "x0": x, "P0": P, "xp": xp, "Pp": Pp}
        S = scale * ((1 + p) * H @ Pp @ H.T + R)
        nu = y - H @ xp
        if k in skip:
            x, P = xp, Pp
        else:
            K = np.linalg.solve(S, H @ Pp).T
            x, P = xp + K @ nu, Pp - K @ S @ K.T
        rec.update(x=x, P=P, nu=nu, S=S, nis=float(nu @ np.linalg.solve(S, nu)))
        out.append(rec)
        t_prev = tk
    return out


def _rts(ref):
    xs, Ps = [ref[-1]["x"]], [ref[-1]["P"]]
    for k in range(len(ref) - 1, -1, -1):
        r = ref[k]
        G = r["P0"] @ r["F"].T @ np.linalg.inv(r["Pp"])
        xs.insert(0, r["x0"] + G @ (xs[0] - r["xp"]))
        Ps.insert(0, r["P0"] + G @ (Ps[0] - r["Pp"]) @ G.T)
    return np.array(xs), np.array(Ps)


def _close(actual, desired) -> None:
    desired = np.asarray(desired)
    np.testing.assert_allclose(actual, desired, rtol=RTOL, atol=RTOL * float(np.abs(desired).max()))


def _make(kind: str, H: np.ndarray, x0, **kw):
    st = FilterState(0.0, x0, P0)
    if kind == "ekf":
        kw = {k: v for k, v in kw.items() if k not in ("alpha", "beta", "kappa", "sigma_update")}
        return ExtendedKalmanFilter(ConstantVelocity(), Position(H), st, **kw)
    return UnscentedKalmanFilter(ConstantVelocity(), Position(H), st, **kw)


UKF_CASES = [
    dict(kappa="3-L"),  # paper: L = 6 → W₀^(m) = −1 in predict, L = 4 → −1/3 in the redrawn update
    dict(kappa="3-L", sigma_update="reuse"),
    dict(kappa=0.0),
    dict(alpha=0.3, beta=2.0, kappa=1.0),
    dict(alpha=1.0, beta=0.0, kappa="3-L"),
]


@pytest.mark.parametrize("H", [H_XY, H_X], ids=["m2", "m1"])
@pytest.mark.parametrize("kw", UKF_CASES + [dict(kind="ekf")],
                         ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
def test_filters_equal_kalman_filter(kw: dict, H: np.ndarray) -> None:
    kw = dict(kw)
    kind = kw.pop("kind", "ukf")
    t, ys, x0 = _scenario(40, H)
    ref = _kalman(x0, P0, t, ys, H)
    f = _make(kind, H, x0, gate=GateConfig(enabled=False), **kw)
    for tk, y, r in zip(t, ys, ref, strict=True):
        res = f.step(y, tk)
        assert res.accepted and not res.repairs
        assert res.sigma_points == {"ukf": "reused" if kw.get("sigma_update") == "reuse" else "redrawn",
                                    "ekf": "linearised"}[kind]
        _close(res.innovation, r["nu"])
        _close(res.S, r["S"])
        assert res.nis == pytest.approx(r["nis"], rel=RTOL)
        _close(f.x, r["x"])
        _close(f.P, r["P"])


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_underweighting_matches_formula(kind: str) -> None:
    t, ys, x0 = _scenario(25, H_XY)
    ref = _kalman(x0, P0, t, ys, H_XY, scale=2.0, p=0.5)
    nominal = _kalman(x0, P0, t, ys, H_XY)
    f = _make(kind, H_XY, x0, gate=GateConfig(enabled=False), innovation_scale=2.0, underweight_p=0.5)
    for tk, y, r in zip(t, ys, ref, strict=True):
        res = f.step(y, tk)
        _close(res.S, r["S"])
        assert res.nis_nominal > res.nis
        _close(f.x, r["x"])
        _close(f.P, r["P"])
    assert np.linalg.eigvalsh(f.P - nominal[-1]["P"]).min() > 0  # underweighting is conservative


def test_kappa_switch_at_runtime_still_kalman() -> None:
    t, ys, x0 = _scenario(20, H_XY)
    ref = _kalman(x0, P0, t, ys, H_XY)
    f = _make("ukf", H_XY, x0, kappa=0.0, gate=GateConfig(enabled=False))
    assert f.weights(6).wm[0] == 0.0
    for k, (tk, y) in enumerate(zip(t, ys, strict=True)):
        if k == 10:
            f.set_scaling(kappa="3-L")  # leave acquisition mode
            assert f.weights(6).wm[0] == pytest.approx(-1.0)
        f.step(y, tk)
    _close(f.x, ref[-1]["x"])
    _close(f.P, ref[-1]["P"])


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_gate_rejects_outlier_and_prediction_stands(kind: str) -> None:
    t, ys, x0 = _scenario(20, H_XY)
    f = _make(kind, H_XY, x0, gate=GateConfig(probability=0.9999, warmup_updates=5))
    for tk, y in zip(t[:12], ys[:12], strict=True):
        assert f.step(y, tk).accepted
    f.predict(t[12])
    x_pred, P_pred = f.x.copy(), f.P.copy()
    res = f.update(ys[12] + np.array([50.0 * SIGMA_POS_M, 0.0]), t[12])
    assert not res.accepted and res.reason == REASON_NIS and res.K is None
    assert res.threshold == pytest.approx(chi2.ppf(0.9999, 2), rel=1e-9) and res.nis > res.threshold
    np.testing.assert_array_equal(f.x, x_pred)
    np.testing.assert_array_equal(f.P, P_pred)
    st = f.state
    assert (st.n_updates, st.n_rejected, st.n_consecutive_rejected) == (13, 1, 1)
    good = f.step(ys[13], t[13])
    assert good.accepted and good.reason == "accepted" and f.state.n_consecutive_rejected == 0
    # the rejected sample leaves the filter where a filter that never saw it would be
    ref = _kalman(x0, P0, t[:14], ys[:14], H_XY, skip=(12,))
    _close(f.x, ref[-1]["x"])
    _close(f.P, ref[-1]["P"])


def test_warmup_accepts_and_invalid_samples_are_recorded() -> None:
    t, ys, x0 = _scenario(5, H_XY)
    f = _make("ukf", H_XY, x0, gate=GateConfig(warmup_updates=1))
    res = f.step(ys[0] + 1e4, t[0])
    assert res.accepted and res.reason == REASON_WARMUP and np.isnan(res.threshold)
    f.predict(t[1])
    x_pred = f.x.copy()
    bad = f.update(np.array([np.nan, 1.0]), t[1])
    assert not bad.accepted and bad.reason == REASON_NONFINITE_MEASUREMENT
    np.testing.assert_array_equal(f.x, x_pred)
    assert f.state.n_updates == 1 and f.state.n_rejected == 1  # invalid data is not a gated update
    fixed = _make("ekf", H_XY, x0, gate=GateConfig(threshold=1e-6)).step(ys[0], t[0])
    assert not fixed.accepted and fixed.threshold == 1e-6


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_smoother_equals_rts(kind: str) -> None:
    t, ys, x0 = _scenario(30, H_XY)
    ref = _kalman(x0, P0, t, ys, H_XY)
    xs_ref, Ps_ref = _rts(ref)
    f = _make(kind, H_XY, x0, gate=GateConfig(enabled=False), record_history=True)
    for tk, y in zip(t, ys, strict=True):
        f.step(y, tk)
    track = UnscentedRTSSmoother().smooth(f.history())
    assert track.x.shape == (31, 4) and track.P.shape == (31, 4, 4)
    np.testing.assert_array_equal(track.t_s, np.r_[0.0, t])
    for k in range(31):
        _close(track.x[k], xs_ref[k])
        _close(track.P[k], Ps_ref[k])
    assert np.trace(track.P[0]) < np.trace(P0)  # smoothing informs the start


def test_nis_mean_within_chi2_interval() -> None:
    n = 1500
    t, ys, x0 = _scenario(n, H_XY, seed=11)
    f = _make("ukf", H_XY, x0, gate=GateConfig(enabled=False))
    nis = np.array([f.step(y, tk).nis for tk, y in zip(t, ys, strict=True)])
    lo, hi = chi2.ppf([0.025, 0.975], 2 * n) / n  # n·mean(NIS) ~ χ²(2n) for a consistent filter
    assert lo < nis.mean() < hi


def test_state_serialises_and_resumes_identically() -> None:
    t, ys, x0 = _scenario(20, H_XY)
    a = _make("ukf", H_XY, x0, gate=GateConfig(warmup_updates=3))
    for tk, y in zip(t[:10], ys[:10], strict=True):
        a.step(y, tk)
    blob = json.dumps(a.state.to_dict())
    b = _make("ukf", H_XY, x0, gate=GateConfig(warmup_updates=3))
    b.set_state(FilterState.from_dict(json.loads(blob)))
    for tk, y in zip(t[10:], ys[10:], strict=True):
        ra, rb = a.step(y, tk), b.step(y, tk)
        assert ra.nis == rb.nis
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    assert a.state.to_dict() == b.state.to_dict()
    with pytest.raises(DataError):
        FilterState.from_dict({**a.state.to_dict(), "extra": 1})
    with pytest.raises(DataError):
        FilterState(0.0, np.zeros(3), np.eye(4))


def test_contract_violations_raise() -> None:
    t, ys, x0 = _scenario(3, H_XY)
    f = _make("ukf", H_XY, x0)
    f.step(ys[0], t[0])
    with pytest.raises(EstimationError):
        f.predict(t[0] - 1.0)  # backwards
    with pytest.raises(EstimationError):
        f.update(ys[1], t[1])  # not predicted to t[1]
    assert f.predict(t[0]) is None  # zero step: nothing to do

    class Bad(ConstantVelocity):
        def propagate(self, x, w, t0_s, t1_s):
            return x[:-1]

    g = UnscentedKalmanFilter(Bad(), Position(H_XY), FilterState(0.0, x0, P0))
    with pytest.raises(EstimationError):
        g.predict(1.0)


def test_state_constraint_is_applied_and_flagged() -> None:
    t, ys, x0 = _scenario(3, H_XY)

    def clamp(x):
        return np.r_[x[:2], np.clip(x[2:], -1.0, 1.0)]

    f = _make("ukf", H_XY, x0, state_constraint=clamp, gate=GateConfig(enabled=False))
    res = f.step(ys[0], t[0])
    assert res.constrained and np.all(np.abs(f.x[2:]) <= 1.0)


class _RandomWalk:
    """x_{k+1} = x_k + w_k, w ~ N(0, q) per step (unit steps, arbitrary units)."""

    def __init__(self, q: float) -> None:
        self.q = q

    def propagate(self, x, w, t0_s, t1_s):
        return x + w

    def process_noise_cov(self, t0_s, t1_s, x=None):
        return np.array([[self.q]])


class _Drift(ConstantVelocity):
    """Constant velocity in 1-D, no process noise at all: perfect dynamics."""

    def propagate(self, x, w, t0_s, t1_s):
        return x @ np.array([[1.0, t1_s - t0_s], [0.0, 1.0]]).T

    def process_noise_cov(self, t0_s, t1_s, x=None):
        return np.zeros((1, 1))


@pytest.mark.parametrize("q_over_r", [1e-4, 1e-2, 1.0])
def test_smoother_gain_with_process_noise_is_at_most_root_two(q_over_r: float) -> None:
    """In a steady state with process noise the smoother cannot halve the filter's σ.

    Scalar random walk, r = 1: the filter's posterior P solves P² + qP − qr = 0, the smoother gain is
    C = P / (P + q), and the RTS recursion's fixed point is P_s = P / (1 + C) ≥ P / 2 (C < 1).  So the
    σ ratio is 1/√(1 + C) ≥ 1/√2 ≈ 0.71 however small q is; it only tends to 1/√2 as q/r → 0.  (What
    ``hil paper``'s smoother row measures: σ ratio 0.68 on Table 2 at 600 km, a 6-state orbit whose
    observability varies around the revolution, with process noise for the gravity Case E leaves out.)
    """
    q, r, n = q_over_r, 1.0, 3000
    rng = np.random.default_rng(7)
    ys = np.cumsum(rng.normal(0.0, np.sqrt(q), n)) + rng.normal(0.0, 1.0, n)
    meas = Position(np.array([[1.0]]))
    meas.R = np.array([[r]])
    f = UnscentedKalmanFilter(_RandomWalk(q), meas, FilterState(0.0, np.zeros(1), np.array([[100.0]])),
                              gate=GateConfig(enabled=False), kappa=0.0, record_history=True)
    for k, y in enumerate(ys, 1):
        f.step(np.array([y]), float(k))
    hist = f.history()
    track = UnscentedRTSSmoother().smooth(hist)
    p_ss = (-q + np.sqrt(q * q + 4.0 * q * r)) / 2.0
    c = p_ss / (p_ss + q)
    mid = n // 2
    p_filter = float(hist.final.P[0, 0])  # the steady state, reached long before the end
    assert p_filter == pytest.approx(p_ss, rel=1e-9)
    ratio = float(np.sqrt(track.P[mid, 0, 0] / p_filter))
    assert ratio == pytest.approx(1.0 / np.sqrt(1.0 + c), rel=1e-9)
    assert ratio > 1.0 / np.sqrt(2.0)


def test_smoother_halves_the_filter_only_without_process_noise() -> None:
    """With perfect dynamics the filter is never in a steady state and the smoother gains more.

    A 1-D drift p(t) = p0 + v t, unit noise every unit of time over T = 480 (think 48 h at 6 min), no
    process noise.  The filter at t has fitted a line to [0, t] and sits at its end (variance ≈ 4 / N_t),
    the smoother has fitted all of [0, T] (≈ (1 + 12 (t − T/2)² / T²) / N_T).  Over the window 200–480
    (20–48 h) their σ ratio averages √(t (1 + 12 (t − T/2)² / T²) / (4 T)) ≈ 0.57: even perfect
    dynamics leave a drift-dominated error above the 0.5 the issue asks of the orbit smoother, and with
    process noise the ratio is ≥ 1/√2 (test above).
    """
    n = 480
    t = np.arange(1.0, n + 1.0)
    rng = np.random.default_rng(3)
    ys = 10.0 + 0.05 * t + rng.normal(0.0, 1.0, n)
    meas = Position(np.array([[1.0, 0.0]]))
    meas.R = np.eye(1)
    f = UnscentedKalmanFilter(_Drift(), meas, FilterState(0.0, np.zeros(2), np.diag([1e8, 1e4])),
                              gate=GateConfig(enabled=False), kappa=0.0, record_history=True)
    sig_f = []
    for tk, y in zip(t, ys, strict=True):
        f.step(np.array([y]), float(tk))
        sig_f.append(np.sqrt(f.P[0, 0]))
    track = UnscentedRTSSmoother().smooth(f.history())
    sig_s = np.sqrt(track.P[1:, 0, 0])
    # the same from least squares (a nearly diffuse prior): var p̂(s) = h(s)ᵀ (XᵀX)⁻¹ h(s)
    X = np.stack([np.ones(n), t], axis=1)
    ls_s = np.sqrt(np.einsum("ni,ij,nj->n", X, np.linalg.inv(X.T @ X), X))
    ls_f = np.array([np.sqrt(X[k] @ np.linalg.inv(X[:k + 1].T @ X[:k + 1]) @ X[k]) for k in range(10, n)])
    np.testing.assert_allclose(sig_s, ls_s, rtol=1e-4)
    np.testing.assert_allclose(sig_f[10:], ls_f, rtol=1e-4)
    w = t >= 200.0
    ratio = float(np.mean(sig_s[w] / np.asarray(sig_f)[w]))
    tc = np.linspace(200.0, 480.0, 2801)
    continuum = float(np.mean(np.sqrt(tc * (1.0 + 12.0 * (tc - n / 2) ** 2 / n**2) / (4.0 * n))))
    assert ratio == pytest.approx(continuum, rel=0.02)  # N = 480 samples: O(1/N) from the continuum
    assert 0.5 < ratio < 0.6

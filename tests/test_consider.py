"""Consider parameters on the field model (docs/guide/scenarios.md): the unit-coefficient basis, the Schmidt
update of the
UKF and EKF on a linear problem, the scalar field model with corrections, and the pipeline's switch-on.

A Schmidt ("consider") Kalman filter carries parameters c in the state with their covariance, but gives them
zero gain: for a linear model with the optimal gain restricted to the estimated states x it is, exactly,

    K_x = P_xy S⁻¹,  x⁺ = x + K_x ν,  P_xx⁺ = P_xx − K_x S K_xᵀ,  P_xc⁺ = P_xc − K_x P_cyᵀ,  P_cc⁺ = P_cc.

On a linear model the unscented transform is exact, so the UKF with ``consider`` set must reproduce these
equations to rounding (1e-9 relative, as in tests/test_filters_linear.py), and so must the EKF.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.setup import CONSIDER_OFF_SIGMA_NT, build_filter
from hil.estimation.state_layout import StateLayout
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter
from hil.geomag.igrf import field_itrf_nT
from hil.geomag.low_degree import (
    COEFFICIENT_LABELS,
    n_coefficients,
    unit_coefficient_fields_itrf_nT,
)
from hil.scenario import parse_scenario

RTOL = 1e-9


# ------------------------------------------------------------------------------------------- basis


def _points(n: int = 40, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    return u * rng.uniform(6.5e6, 9.0e6, (n, 1))


@pytest.mark.parametrize("k", range(15))
def test_unit_coefficient_field_equals_the_general_synthesis(k: int) -> None:
    """Each closed-form basis field = hil.geomag.igrf synthesis with that one coefficient at 1 nT."""
    r = _points()
    lab = COEFFICIENT_LABELS[k]
    g, h = np.zeros((4, 4)), np.zeros((4, 4))
    (g if lab[0] == "g" else h)[int(lab[1]), int(lab[2])] = 1.0
    ref = field_itrf_nT(r, g, h, 3)
    got = unit_coefficient_fields_itrf_nT(r, 3)[:, k]
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    # single point in, (K, 3) out; a lower degree is the first coefficients of a higher one
    np.testing.assert_array_equal(unit_coefficient_fields_itrf_nT(r[0], 3)[k], got[0])
    for lower in (1, 2):
        if k < n_coefficients(lower):
            np.testing.assert_array_equal(unit_coefficient_fields_itrf_nT(r, lower)[:, k], got)


def test_basis_sizes_and_bad_degree() -> None:
    assert (n_coefficients(1), n_coefficients(2), n_coefficients(3)) == (3, 8, 15)
    assert unit_coefficient_fields_itrf_nT(_points(5), 1).shape == (5, 3, 3)
    with pytest.raises(ConfigError):
        n_coefficients(7)


# ------------------------------------------------------------------- Schmidt update, linear problem
# x = [p, v, c]: 1-D constant velocity, c a constant offset of the measurement y = p + c + η.


class _Lin:
    """Linear process (c constant, acceleration noise on v) and measurement y = p + c."""

    dt = 10.0
    q_acc = 0.02
    r = 4.0

    def F(self) -> np.ndarray:
        return np.array([[1.0, self.dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])

    def G(self) -> np.ndarray:
        return np.array([[0.5 * self.dt**2], [self.dt], [0.0]])

    # UKF process / measurement contract
    def propagate(self, x: np.ndarray, w: np.ndarray, t0: float, t1: float) -> np.ndarray:
        return x @ self.F().T + w @ self.G().T

    def process_noise_cov(self, t0: float, t1: float, x: np.ndarray | None = None) -> np.ndarray:
        return np.array([[self.q_acc**2]])

    def predict(self, x: np.ndarray, t: float) -> np.ndarray:
        return (x[..., 0] + x[..., 2])[..., None]

    def measurement_noise_cov(self, t: float) -> np.ndarray:
        return np.array([[self.r]])

    # EKF extras
    def propagate_with_stm(self, x: np.ndarray, t0: float, t1: float) -> tuple[np.ndarray, ...]:
        return self.F() @ x, self.F(), self.G()

    def predict_with_jacobian(self, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        return np.array([x[0] + x[2]]), np.array([[1.0, 0.0, 1.0]])


def _schmidt_reference(x: np.ndarray, P: np.ndarray, ys: np.ndarray, m: _Lin) -> list[tuple[np.ndarray, ...]]:
    out = []
    F, G, H = m.F(), m.G(), np.array([[1.0, 0.0, 1.0]])
    Q = np.array([[m.q_acc**2]])
    for y in ys:
        x = F @ x
        P = F @ P @ F.T + G @ Q @ G.T
        S = H @ P @ H.T + m.r
        Pxy = P @ H.T
        K = Pxy / S
        K[2] = 0.0
        x = x + (K * (y - H @ x)).ravel()
        P = P - K @ Pxy.T - Pxy @ K.T + K @ S @ K.T
        out.append((x.copy(), P.copy()))
    return out


def _data(n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    x0 = np.array([100.0, -2.0, 0.0])
    P0 = np.diag([50.0**2, 1.0**2, 3.0**2])
    ys = 3.0 + np.arange(1, n + 1) * 10.0 * -2.0 + 100.0 + rng.normal(0, 2.0, n)  # true offset c = 3
    return x0, P0, ys


@pytest.mark.parametrize("kind", ["ukf-3-L", "ukf-kappa0", "ekf"])
def test_schmidt_update_matches_the_textbook_consider_filter(kind: str) -> None:
    m = _Lin()
    x0, P0, ys = _data()
    ref = _schmidt_reference(x0, P0, ys, m)
    st = FilterState(0.0, x0, P0)
    if kind == "ekf":
        f: UnscentedKalmanFilter | ExtendedKalmanFilter = ExtendedKalmanFilter(m, m, st)  # type: ignore[arg-type]
    else:
        f = UnscentedKalmanFilter(m, m, st, kappa="3-L" if kind == "ukf-3-L" else 0.0)
    f.consider = slice(2, 3)
    for k, y in enumerate(ys):
        res = f.step([y], (k + 1) * m.dt)
        assert res.accepted
        xr, Pr = ref[k]
        np.testing.assert_allclose(f.x, xr, rtol=RTOL, atol=1e-9)
        np.testing.assert_allclose(f.P, Pr, rtol=RTOL, atol=1e-9 * np.abs(Pr).max())
        assert f.x[2] == 0.0 and f.P[2, 2] == pytest.approx(P0[2, 2], rel=1e-12)  # never updated
    # the consider filter is less confident about p than one that ignores c (and just as wrong about it)
    g = UnscentedKalmanFilter(m, m, FilterState(0.0, x0, P0 * np.diag([1.0, 1.0, 1e-18])), kappa=0.0)
    for k, y in enumerate(ys):
        g.step([y], (k + 1) * m.dt)
    assert f.P[0, 0] > 1.5 * g.P[0, 0]


# ------------------------------------------------------------------------- field model, pipeline
SCEN = """
name = "consider-test"
epoch = "2000-01-01T12:00:00Z"
duration_h = 1.0
sample_interval_s = 30.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
[filter]
field_model = "IGRF8"
initial_position_error_km = [30.0, 30.0, 30.0]
kappa = 0.0
acquisition.enabled = false
field_error.degree = 2
field_error.sigma_nT = 3.0
field_error.correction = "consider"
field_error.rotation = false
"""


def test_scalar_model_adds_the_corrections_of_the_gauss_coefficients() -> None:
    """h(x with c = δ e_k) = |B| of the filter's own coefficients with coefficient k raised by δ (the field is
    linear in them), and ∂h/∂c_k = B̂·B_k; with c = 0 the model and its r-Jacobian are the plain model's."""
    b = build_filter(parse_scenario(SCEN))
    lay = b.layout
    assert lay.n == 15 and lay.consider == slice(7, 15) and b.filter.consider == lay.consider
    assert lay.state_labels[7:] == tuple(f"consider_d{c}_nT" for c in COEFFICIENT_LABELS[:8])
    assert np.allclose(np.diag(b.P0)[7:], 9.0)
    t_s = 600.0
    x = b.x0.copy()
    M, _ = b.measurement.prepared_field(t_s)
    dy = float(b.env_cache.lookup(np.array([t_s])).decimal_year[0])
    g0, h0 = b.igrf.coefficients(dy)
    r_itrf = M @ x[lay.r]
    y, H = b.measurement.predict_with_jacobian(x, t_s)
    assert y[0] == pytest.approx(float(np.linalg.norm(field_itrf_nT(r_itrf, g0, h0))), rel=1e-12)
    for k, lab in enumerate(COEFFICIENT_LABELS[:8]):
        xk = x.copy()
        xk[7 + k] = 5.0
        g, h = g0.copy(), h0.copy()
        (g if lab[0] == "g" else h)[int(lab[1]), int(lab[2])] += 5.0
        want = float(np.linalg.norm(field_itrf_nT(r_itrf, g, h)))
        assert float(b.measurement.predict(xk, t_s)[0]) == pytest.approx(want, rel=1e-12)
        bh = field_itrf_nT(r_itrf, g0, h0)
        bh = bh / np.linalg.norm(bh)
        assert H[0, 7 + k] == pytest.approx(float(bh @ unit_coefficient_fields_itrf_nT(r_itrf, 2)[k]),
                                            rel=1e-12)
    plain = build_filter(parse_scenario(SCEN.replace("field_error.degree = 2",
                                                     "field_error.degree = 0")))
    yp, Hp = plain.measurement.predict_with_jacobian(x[:7], t_s)
    assert y[0] == pytest.approx(yp[0], rel=1e-13)
    np.testing.assert_allclose(H[0, :7], Hp[0], rtol=1e-12, atol=1e-18)
    # sigma points together: the batch is the per-point map
    xs = np.tile(x, (5, 1))
    xs[:, 7:] = np.random.default_rng(0).normal(0.0, 3.0, (5, 8))
    batch = b.measurement.predict(xs, t_s)[:, 0]
    one = [float(b.measurement.predict(xi, t_s)[0]) for xi in xs]
    np.testing.assert_allclose(batch, one, rtol=1e-14)


def test_bad_consider_settings() -> None:
    with pytest.raises(ConfigError, match=r"filter\.field_error\.degree = 7"):
        parse_scenario(SCEN.replace("= 2", "= 7", 1))
    with pytest.raises(ConfigError):
        StateLayout(True, 0, 5)


@pytest.mark.parametrize("measurement", ["scalar_bias", "vector"])
def test_attitude_models_rotate_the_corrections_into_the_body_frame(measurement: str) -> None:
    """u = A Mᵀ (B + Σ c_k B_k)(M r) + b for the bias and vector models; ∂u/∂c by central differences
    (u is linear in c, so they are exact to rounding)."""
    from hil.physics.attitude import quat_to_matrix

    text = SCEN + f'estimate_bias = "x"\nmeasurement = "{measurement}"\n'
    b = build_filter(parse_scenario(text))
    lay = b.layout
    assert lay.consider == slice(8, 16)
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    mdl = b.measurement.for_sample(q)
    t_s = 900.0
    x = b.x0.copy()
    x[lay.bias] = 12.0
    x[lay.consider] = np.linspace(-4.0, 4.0, 8)
    M, _ = b.measurement.prepared_field(t_s)
    dy = float(b.env_cache.lookup(np.array([t_s])).decimal_year[0])
    g, h = b.igrf.coefficients(dy)
    g, h = g.copy(), h.copy()
    for k, lab in enumerate(COEFFICIENT_LABELS[:8]):
        (g if lab[0] == "g" else h)[int(lab[1]), int(lab[2])] += x[lay.consider][k]
    u = quat_to_matrix(q) @ M.T @ field_itrf_nT(M @ x[lay.r], g, h) + np.array([12.0, 0.0, 0.0])
    want = u if measurement == "vector" else np.array([np.linalg.norm(u)])
    got = mdl.predict(x, t_s)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    y, H = mdl.predict_with_jacobian(x, t_s)
    np.testing.assert_allclose(y, want, rtol=1e-12)
    for k in range(8):
        d = np.zeros(lay.n)
        d[8 + k] = 0.5
        fd = (mdl.predict(x + d, t_s) - mdl.predict(x - d, t_s)) / 1.0
        np.testing.assert_allclose(H[:, 8 + k], fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("degree", [4, 6])
def test_higher_degree_basis_is_the_general_synthesis(degree: int) -> None:
    """Above degree 3 the basis is the general synthesis per unit coefficient; its first 15 columns are
    the closed form's."""
    r = _points(12)
    got = unit_coefficient_fields_itrf_nT(r, degree)
    assert got.shape == (12, n_coefficients(degree), 3)
    np.testing.assert_allclose(got[:, :15], unit_coefficient_fields_itrf_nT(r, 3), rtol=0,
                               atol=1e-12 * np.abs(got[:, :15]).max())
    for k in range(15, n_coefficients(degree)):
        lab = COEFFICIENT_LABELS[k]
        g, h = np.zeros((degree + 1, degree + 1)), np.zeros((degree + 1, degree + 1))
        (g if lab[0] == "g" else h)[int(lab[1]), int(lab[2:])] = 1.0
        ref = field_itrf_nT(r, g, h, degree)
        np.testing.assert_allclose(got[:, k], ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_the_field_rotation_state_rotates_the_degrees_above_the_corrections() -> None:
    """Derived default: corrections of degrees 1–4 and ψ (µrad); h(x with ψ) = |B| of the filter's
    coefficients with degrees 5–13 rotated east by ψ (to first order in ψ), ∂h/∂ψ its derivative, and the
    filter updates them (no consider slice)."""
    text = SCEN.replace('field_error.correction = "consider"\nfield_error.rotation = false\n', "")
    text = text.replace("field_error.degree = 2\nfield_error.sigma_nT = 3.0\n", "")
    b = build_filter(parse_scenario(text))
    lay = b.layout
    assert (lay.n_consider, lay.n_rotation) == (24, 1) and b.filter.consider is None
    i_psi = lay.consider.stop - 1
    t_s = 1200.0
    x = b.x0.copy()
    M, _ = b.measurement.prepared_field(t_s)
    dy = float(b.env_cache.lookup(np.array([t_s])).decimal_year[0])
    g, h = b.igrf.coefficients(dy)
    m = np.arange(g.shape[1])[None, :]
    hi = (np.arange(g.shape[0]) >= 5)[:, None]

    def rotated(psi_rad: float) -> float:
        gr = np.where(hi, g * np.cos(m * psi_rad) - h * np.sin(m * psi_rad), g)
        hr = np.where(hi, h * np.cos(m * psi_rad) + g * np.sin(m * psi_rad), h)
        return float(np.linalg.norm(field_itrf_nT(M @ x[lay.r], gr, hr)))

    def model(psi_urad: float) -> float:
        xr = x.copy()
        xr[i_psi] = psi_urad
        return float(b.measurement.predict(xr, t_s)[0])

    # central differences over ±100 µrad: the exact rotation's third-order term is ~(13 ψ)² ≈ 2e-6 of it
    want = (rotated(100e-6) - rotated(-100e-6)) / 2.0
    got = (model(100.0) - model(-100.0)) / 2.0
    assert abs(want) > 1e-3 and got == pytest.approx(want, rel=1e-5)
    _, H = b.measurement.predict_with_jacobian(x, t_s)
    d = np.zeros(lay.n)
    d[i_psi] = 1.0
    fd = float(b.measurement.predict(x + d, t_s)[0] - b.measurement.predict(x - d, t_s)[0]) / 2.0
    assert H[0, i_psi] == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("measurement", ["scalar", "vector"])
def test_compiled_correction_terms_are_the_basis_fields(measurement: str) -> None:
    """The models' compiled correction terms (sparse unit-coefficient entries and the rotation's synthesis,
    ``CorrectionTables``) give the u of the explicit basis ``correction_basis_itrf_nT``, for many states."""
    text = SCEN.replace('field_error.correction = "consider"\nfield_error.rotation = false\n', "")
    text = text.replace("field_error.degree = 2\nfield_error.sigma_nT = 3.0\n", "")
    text += 'estimate_bias = "xyz"\n'
    if measurement == "vector":
        text += 'measurement = "vector"\n'
    b = build_filter(parse_scenario(text))
    lay = b.layout
    mdl = b.measurement.for_sample(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    # the derived corrections: degrees 1–4 (scalar) or 1–6 (vector), and the rotation
    assert mdl._ctab is not None and lay.n_field == (25 if measurement == "scalar" else 49)
    rng = np.random.default_rng(3)
    xs = np.tile(b.x0, (40, 1))
    xs[:, lay.r] += rng.normal(0.0, 3e5, (40, 3))
    xs[:, lay.bias] = rng.normal(0.0, 50.0, (40, 3))
    xs[:, lay.consider] = rng.normal(0.0, 20.0, (40, lay.n_field))
    t_s = 700.0
    got = mdl.predict(xs, t_s)
    M, _ = mdl.prepared_field(t_s)
    C = mdl.attitude_matrix @ M.T
    u = np.array([C @ field_itrf_nT(M @ xi[lay.r], *b.igrf.coefficients(
        float(b.env_cache.lookup(np.array([t_s])).decimal_year[0]))) for xi in xs])
    u += np.einsum("nk,nki->ni", xs[:, lay.consider], mdl.correction_basis_itrf_nT(xs[:, lay.r] @ M.T)) @ C.T
    u += xs[:, lay.bias]
    want = u if measurement == "vector" else np.linalg.norm(u, axis=1, keepdims=True)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)  # nT: rounding of sums of ~3e4 nT


def test_pipeline_switches_the_consider_block_on_after_start_h(tmp_path: Path) -> None:
    """Off (σ 1e-6 nT) until consider_field_start_h, then σ_c² I with no correlation; the switch survives a
    snapshot/restore; the consider means stay 0 throughout (zero gain)."""
    gen = pytest.importorskip("firmware_sim.generate")
    from hil.io.frames_source import iter_frames
    from hil.pipeline import Pipeline, Sink

    text = SCEN + "field_error.start_h = 0.5\n"
    (tmp_path / "sc.toml").write_text(text)
    gen.generate(tmp_path / "sc.toml", tmp_path / "rec", quiet=True)
    frames = list(iter_frames(tmp_path / "rec" / "frames.log"))
    sc = parse_scenario(text)
    b = build_filter(sc)
    assert np.allclose(np.diag(b.P0)[7:], CONSIDER_OFF_SIGMA_NT**2)
    states: list = []

    class Keep(Sink):
        def __init__(self, into: list) -> None:
            self.into = into

        def on_state(self, rec: object) -> None:  # type: ignore[override]
            self.into.append(rec)

    p = Pipeline(b, sc, [Keep(states)], rx_is_mission_time=True)
    p.run(frames[: 5 * 50], close=False)  # 50 samples = 25 min < 0.5 h
    assert p.counters["consider_switched_on"] == 0
    snap = p.snapshot()
    assert snap["consider_pending"] is True
    p.run(frames[5 * 50:])
    assert p.counters["consider_switched_on"] == 1
    on = [s for s in states if s.t_s >= 1800.0]
    P_first = on[0].P
    assert np.all(np.diag(P_first)[7:] > 8.0)  # σ_c² = 9 nT², barely touched by one update
    # restore from the snapshot taken before the switch: the switch happens again, same final state
    b2 = build_filter(sc)
    p2 = Pipeline(b2, sc, [], rx_is_mission_time=True)
    p2.restore(snap)
    p2.run(frames[5 * 50:])
    assert p2.counters["consider_switched_on"] == 1
    np.testing.assert_array_equal(b2.filter.x, b.filter.x)
    # zero gain: the consider means never move; before the switch their σ stays the "off" value
    for st in states:
        assert np.all(st.x[7:] == 0.0)
    for st in states[:50]:
        np.testing.assert_allclose(np.diag(st.P)[7:], CONSIDER_OFF_SIGMA_NT**2, rtol=1e-9)

"""The ring-current state: its field (hil.geomag.external) against the Gauss-coefficient synthesis, its
analytic gradient, its Gauss–Markov dynamics in the process model, and its columns in the measurement
models (UKF prediction and EKF Jacobian), wired from the scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.estimation.setup import build_filter
from hil.estimation.state_layout import StateLayout
from hil.geomag import IGRFModel
from hil.geomag.external import dipole_axis_itrf, ring_current_basis_itrf, ring_current_gradient_itrf
from hil.geomag.low_degree import unit_coefficient_fields_itrf_nT
from hil.scenario import parse_scenario

RNG = np.random.default_rng(2024)


def _points(n: int, r_m: float = 6.8e6) -> np.ndarray:
    u = RNG.standard_normal((n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True) * r_m


def test_dipole_axis_of_igrf_1980_is_the_known_geomagnetic_pole() -> None:
    g, h = IGRFModel("IGRF3").coefficients(1980.09)
    d = dipole_axis_itrf(g, h)
    lat, lon = math.degrees(math.asin(d[2])), math.degrees(math.atan2(d[1], d[0]))
    assert lat == pytest.approx(78.8, abs=0.1) and lon == pytest.approx(-70.8, abs=0.2)  # 78.8° N, 70.8° W


def test_basis_is_a_uniform_field_plus_an_internal_dipole_along_the_axis() -> None:
    g, h = IGRFModel("IGRF3").coefficients(1980.09)
    d = dipole_axis_itrf(g, h)
    r = _points(50, 6.9e6)
    q = 0.27
    e = ring_current_basis_itrf(r, d, q)
    # induced part = the internal degree-1 field of (g10, g11, h11) = Q (d_z, d_x, d_y) (low_degree's
    # closed form, itself checked against the general synthesis in tests/test_consider.py)
    induced = np.einsum("k,nki->ni", q * np.array([d[2], d[0], d[1]]), unit_coefficient_fields_itrf_nT(r, 1))
    np.testing.assert_allclose(e, -d + induced, atol=1e-12)
    # without induction it is exactly −d̂ everywhere; a (3,) point gives (3,)
    np.testing.assert_allclose(ring_current_basis_itrf(r, d, 0.0), np.broadcast_to(-d, r.shape))
    assert ring_current_basis_itrf(r[0], d, q).shape == (3,)
    # at the geomagnetic pole the induced part is along +d̂: 2Q(a/r)³ — it weakens the southward
    # disturbance there, and strengthens it (−Q (a/r)³) on the dipole equator (Langel & Estes 1985)
    a = 6371.2e3
    assert float(ring_current_basis_itrf(7e6 * d, d, q) @ d) == pytest.approx(-1 + 2 * q * (a / 7e6) ** 3)


def test_gradient_matches_central_differences() -> None:
    d = dipole_axis_itrf(*IGRFModel("IGRF9").coefficients(2000.0))
    for r in _points(5):
        G = ring_current_gradient_itrf(r, d, 0.3)
        num = np.empty((3, 3))
        for j in range(3):
            dr = np.zeros(3)
            dr[j] = 10.0
            e_p, e_m = ring_current_basis_itrf(r + dr, d, 0.3), ring_current_basis_itrf(r - dr, d, 0.3)
            num[:, j] = (e_p - e_m) / 20.0
        np.testing.assert_allclose(G, num, rtol=1e-6, atol=1e-16)
        assert np.abs(G).max() < 1e-6  # ~3Q/r per nT: tiny beside the main field's ~1e-2 nT/m


def test_layout_places_the_state_after_the_biases() -> None:
    lay = StateLayout(has_bstar=True, n_bias=1, n_consider=3, n_external=1)
    assert (lay.n, lay.q, lay.L) == (12, 6, 18)
    assert lay.external == slice(8, 9) and lay.consider == slice(9, 12) and lay.w_external == slice(5, 6)
    assert lay.state_labels[8] == "ring_current_q_nT" and lay.noise_labels[5] == "w_ring_current_nT"
    with pytest.raises(ConfigError):
        StateLayout(has_bstar=True, n_external=2)


_SCEN = """
name = "rc"
epoch = "1980-02-02T00:00:00Z"
duration_h = 1.0
sample_interval_s = 12.0
[orbit]
perigee_altitude_km = 400.0
inclination_deg = 96.8
[filter]
field_model = "IGRF3"
{extra}
"""


def test_scenario_builds_the_state_and_rejects_bad_values() -> None:
    b0 = build_filter(parse_scenario(_SCEN.format(extra="")))
    b = build_filter(parse_scenario(_SCEN.format(
        extra="external_field.estimate = true\nexternal_field.sigma_nT = 15.0\nexternal_field.tau_h = 3.0")))
    lay = b.layout
    assert lay.n == b0.layout.n + 1 and lay.q == b0.layout.q + 1
    assert b.P0[lay.external, lay.external][0, 0] == pytest.approx(15.0**2) and b.x0[lay.external][0] == 0.0
    assert parse_scenario(_SCEN.format(extra="external_field.estimate = true")).filter.L == b0.layout.L + 2
    for bad, key in (("external_field.sigma_nT = 0.0", "filter.external_field.sigma_nT"),
                     ("external_field.tau_h = -1.0", "filter.external_field.tau_h"),
                     ("external_field.induction = 3.0", "filter.external_field.induction"),
                     ("external_field.estimate = 1", "filter.external_field.estimate")):
        with pytest.raises(ConfigError) as e:
            parse_scenario(_SCEN.format(extra=bad))
        assert e.value.key == key


def _bundle() -> object:
    return build_filter(parse_scenario(_SCEN.format(
        extra="external_field.estimate = true\nexternal_field.sigma_nT = 20.0\nexternal_field.tau_h = 6.0")))


def test_process_model_is_an_exact_gauss_markov_step() -> None:
    b = _bundle()
    lay, proc = b.layout, b.process  # type: ignore[attr-defined]
    x0 = np.array(b.x0)  # type: ignore[attr-defined]
    x0[lay.external] = 30.0
    w = np.zeros(lay.q)
    dt = 1800.0
    phi = math.exp(-dt / (6 * 3600.0))
    x1 = proc.propagate(x0, w, 0.0, dt)
    assert x1[lay.external][0] == pytest.approx(30.0 * phi, rel=1e-14)
    w[lay.w_external] = 1.0
    x1w = proc.propagate(x0, w, 0.0, dt)
    assert x1w[lay.external][0] - x1[lay.external][0] == pytest.approx(math.sqrt(1 - phi**2), rel=1e-14)
    np.testing.assert_array_equal(x1w[lay.rv], x1[lay.rv])  # the field state does not move the orbit
    # EKF view: same mean, Φ and Γ, and a stationary variance σ² stays σ²
    x1e, Phi, Gamma = proc.propagate_with_stm(x0, 0.0, dt)
    assert x1e[lay.external][0] == pytest.approx(x1[lay.external][0], rel=1e-14)
    i, j = lay.external_start, lay.w_external.start
    Q = proc.process_noise_cov(0.0, dt, x0)  # the derived noise is per RSW axis: it needs the mean state
    var = Phi[i, i] ** 2 * 20.0**2 + Gamma[i, j] ** 2 * Q[j, j]
    assert var == pytest.approx(20.0**2, rel=1e-12)


@pytest.mark.parametrize("kind", ["scalar", "vector"])
def test_measurement_adds_the_ring_current_and_its_jacobian_columns(kind: str) -> None:
    extra = "external_field.estimate = true"
    if kind == "vector":
        extra += '\nmeasurement = "vector"'
    b = build_filter(parse_scenario(_SCEN.format(extra=extra)))
    lay, meas = b.layout, b.measurement
    if kind == "vector":
        meas = meas.for_sample(np.array([0.3, -0.5, 0.7, 0.4]) / np.linalg.norm([0.3, -0.5, 0.7, 0.4]))
    x = np.array(b.x0)
    t = 600.0
    y0 = meas.predict(x, t)
    x[lay.external] = 40.0
    y1 = meas.predict(x, t)
    M, _ = meas.prepared_field(t)
    r_itrf = M @ x[lay.r]
    B = IGRFModel("IGRF3").field_itrf_nT(r_itrf, 1980.0874 + t / 3.15576e7)
    E = ring_current_basis_itrf(r_itrf, meas._ext_axis, 0.27)
    if kind == "scalar":
        assert y1[0] - y0[0] == pytest.approx(np.linalg.norm(B + 40 * E) - np.linalg.norm(B), abs=0.05)
    else:
        C = meas._c_matrix(M)
        np.testing.assert_allclose(y1 - y0, 40 * C @ E, atol=1e-6)
    # EKF Jacobian: the ring-current column and the position columns against central differences of the
    # UKF's predict (the same model), with e ≠ 0 so the ∂E/∂r term is exercised
    y, H = meas.predict_with_jacobian(x, t)
    np.testing.assert_allclose(y, y1, rtol=1e-12)
    for k, step in [(lay.external_start, 1.0), (0, 5.0), (1, 5.0), (2, 5.0)]:
        dx = np.zeros(lay.n)
        dx[k] = step
        num = (meas.predict(x + dx, t) - meas.predict(x - dx, t)) / (2 * step)
        np.testing.assert_allclose(H[:, k], num, rtol=1e-5, atol=1e-9)


def test_missing_axis_is_a_config_error() -> None:
    from hil.estimation.field_measurement import ScalarFieldModel

    b = _bundle()
    with pytest.raises(ConfigError) as e:
        ScalarFieldModel(b.igrf, b.env_cache, b.layout, 30.0)  # type: ignore[attr-defined]
    assert e.value.key == "filter.external_field.estimate"

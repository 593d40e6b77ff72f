"""The magnetometer model (firmware_sim.sensor) and the truth field pieces (firmware_sim.fields).

Statistical tolerances are set from the sampling distributions (≥ 5σ, so a correct model fails
with probability < 1e-6), never from what the code printed.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.special import lpmv

from firmware_sim.fields import (
    INDUCTION_RATIO,
    crustal_coefficients,
    crustal_field_itrf_nT,
    dipole_axis_itrf,
    draw_jumps,
    external_field_itrf_nT,
    jumps_body_nT,
    lowes_spectrum_nT2,
    orbital_fluctuation_body_nT,
    rng_for,
)
from firmware_sim.sensor import bus_quaternion, nominal_attitude, simulate_sensor, to_mag_samples
from hil.can.codec import (
    MagSample,
    RejectReason,
    SampleAssembler,
    Status,
    encode_stream,
)
from hil.geomag import IGRFModel
from hil.geomag.igrf import field_spherical_nT
from hil.physics.attitude import quat_to_matrix
from hil.physics.orbits import kepler_to_cartesian
from hil.scenario import SensorSpec

GM = 3.986004415e14
A_IGRF_M = 6371.2e3


def _orbit(n: int = 2000, dt_s: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
    """A two-body circular polar-ish orbit sampled at dt (positions m, velocities m/s, J2000)."""
    a = 6.8e6
    nmean = math.sqrt(GM / a**3)
    u = nmean * dt_s * np.arange(n)
    r0, v0 = kepler_to_cartesian(a, 0.0, math.radians(96.8), math.radians(45.0), 0.0, 0.0, GM)
    p, q = r0 / np.linalg.norm(r0), v0 / np.linalg.norm(v0)
    r = a * (np.cos(u)[:, None] * p + np.sin(u)[:, None] * q)
    v = a * nmean * (-np.sin(u)[:, None] * p + np.cos(u)[:, None] * q)
    return r, v


def _spec(**kw: object) -> SensorSpec:
    base = dict(noise_nT=0.0, bias_nT=(0.0, 0.0, 0.0), attitude="inertial", attitude_noise_deg=0.0, seed=7,
                quantisation_nT=0.0, saturation_nT=65000.0)
    base.update(kw)
    return SensorSpec(**base)  # type: ignore[arg-type]


def _field_j2000(n: int) -> np.ndarray:
    """A smoothly turning 40 µT field (J2000), (n, 3)."""
    th = np.linspace(0.0, 6.0, n)
    return np.stack([3e4 * np.cos(th), 2e4 * np.sin(th), -2.5e4 + 0 * th], axis=1)


# ------------------------------------------------------------------------------------------------ sensor


def test_white_noise_statistics_and_determinism() -> None:
    n = 20000
    b = _field_j2000(n)
    r, v = _orbit(n)
    out = simulate_sensor(_spec(noise_nT=20.0), b, r, v)
    e = out.b_body_nT - b  # inertial attitude, no bias, no quantisation
    # mean of N draws: σ/√N = 0.14 nT; 5σ bound
    assert np.all(np.abs(e.mean(axis=0)) < 5 * 20.0 / math.sqrt(n))
    # sample σ: relative standard error 1/√(2N) = 0.5 %; 5σ bound
    np.testing.assert_allclose(e.std(axis=0, ddof=1), 20.0, rtol=5 / math.sqrt(2 * n))
    c = np.corrcoef(e.T)
    assert np.abs(c[np.triu_indices(3, 1)]).max() < 5 / math.sqrt(n)  # independent axes
    again = simulate_sensor(_spec(noise_nT=20.0), b, r, v)
    np.testing.assert_array_equal(again.b_body_nT, out.b_body_nT)  # seeded: identical
    other = simulate_sensor(_spec(noise_nT=20.0, seed=8), b, r, v)
    assert not np.array_equal(other.b_body_nT, out.b_body_nT)
    # the attitude-noise stream is separate: switching it on leaves the white noise unchanged
    with_att = simulate_sensor(_spec(noise_nT=20.0, attitude_noise_deg=0.1), b, r, v)
    np.testing.assert_allclose(with_att.b_body_nT - with_att.b_true_body_nT, e, atol=1e-9)


def test_bias_appears_in_the_body_frame() -> None:
    n = 4000
    bias = np.array([50.0, -20.0, 10.0])
    b = _field_j2000(n)
    r, v = _orbit(n)
    out = simulate_sensor(_spec(noise_nT=1.0, bias_nT=tuple(bias), attitude="nadir"), b, r, v)
    a_nom = nominal_attitude("nadir", r, v)
    e_body = out.b_body_nT - np.einsum("kij,kj->ki", a_nom, b)
    np.testing.assert_allclose(e_body.mean(axis=0), bias, atol=5 * 1.0 / math.sqrt(n))
    assert np.all(e_body.std(axis=0) < 1.1)  # constant in the body frame (only the 1 nT noise)
    # seen from J2000 the bias turns with the spacecraft: not constant there
    e_j2000 = np.einsum("kji,kj->ki", a_nom, out.b_body_nT) - b
    assert np.linalg.norm(e_j2000.std(axis=0)) > 30.0


def test_nadir_attitude_matches_the_quaternion_on_the_bus() -> None:
    n = 400
    r, v = _orbit(n)
    b = _field_j2000(n)
    out = simulate_sensor(_spec(attitude="nadir"), b, r, v)
    samples = to_mag_samples(3.2e8 + 12.0 * np.arange(n), out)
    asm = SampleAssembler()
    got = [e for f in encode_stream(samples) for e in asm.push(f.arbitration_id, f.data, timestamp=f.t_s)]
    assert len(got) == n and all(isinstance(s, MagSample) for s in got)
    q = np.array([s.q_body_from_j2000 for s in got])  # type: ignore[union-attr]
    a = quat_to_matrix(q)  # the project's one definition of the bus quaternion's matrix
    rh = r / np.linalg.norm(r, axis=1, keepdims=True)
    hh = np.cross(r, v)
    hh /= np.linalg.norm(hh, axis=1, keepdims=True)
    tol = 4 * 2.0**-22 * 4  # quaternion LSB 2^-22, four components, products of two
    np.testing.assert_allclose(np.einsum("kij,kj->ki", a, -rh), np.tile([0, 0, 1.0], (n, 1)), atol=tol)
    np.testing.assert_allclose(np.einsum("kij,kj->ki", a, -hh), np.tile([0, 1.0, 0], (n, 1)), atol=tol)
    vh = v / np.linalg.norm(v, axis=1, keepdims=True)
    assert np.all(np.einsum("kij,kj->ki", a, vh)[:, 0] > 0.999)  # body x ≈ along the velocity
    # and the decoded field is A(q_bus) b_J2000 within the quantisation of q (1e-6 · 45 µT) and of b
    bb = np.array([s.b_body_nT for s in got])  # type: ignore[union-attr]
    np.testing.assert_allclose(bb, np.einsum("kij,kj->ki", a, b), atol=0.1)
    a_nom = nominal_attitude("nadir", r, v)
    np.testing.assert_allclose(quat_to_matrix(bus_quaternion(a_nom)), a_nom, atol=1e-12)


def test_attitude_noise_changes_the_true_attitude_not_the_bus_quaternion_nor_the_magnitude() -> None:
    n = 20000
    sigma_deg = 0.5
    r, v = _orbit(n)
    b = _field_j2000(n)
    clean = simulate_sensor(_spec(attitude="nadir"), b, r, v)
    noisy = simulate_sensor(_spec(attitude="nadir", attitude_noise_deg=sigma_deg), b, r, v)
    np.testing.assert_array_equal(noisy.q_body_from_j2000, clean.q_body_from_j2000)  # knowledge = nominal
    np.testing.assert_allclose(np.linalg.norm(noisy.b_body_nT, axis=1), np.linalg.norm(b, axis=1), rtol=1e-12)
    # rotation angle between true and nominal: |δθ|² ~ σ² χ²(3), mean 3σ², sd √6 σ²
    a_nom = nominal_attitude("nadir", r, v)
    rel = np.einsum("kij,klj->kil", noisy.a_true, a_nom)
    ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    s2 = math.radians(sigma_deg) ** 2
    assert abs(np.mean(ang**2) / (3 * s2) - 1.0) < 5 * math.sqrt(6) / (3 * math.sqrt(n))


def test_quantisation_step() -> None:
    n = 20000
    r, v = _orbit(n)
    b = _field_j2000(n) + 0.123
    out = simulate_sensor(_spec(noise_nT=3.0, quantisation_nT=0.5), b, r, v)
    k = out.b_body_nT / 0.5
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)  # on the 0.5 nT grid
    fine = simulate_sensor(_spec(noise_nT=3.0, quantisation_nT=0.0), b, r, v)
    err = out.b_body_nT - fine.b_body_nT
    assert np.abs(err).max() <= 0.25 + 1e-9
    # uniform rounding error: σ = Δ/√12 = 0.144 nT (relative s.e. of σ of a uniform ≈ 0.9/√N)
    np.testing.assert_allclose(err.std(axis=0), 0.5 / math.sqrt(12), rtol=5 * 0.9 / math.sqrt(n))
    # on the bus (0.01 nT LSB) the 0.5 nT grid survives exactly
    samples = to_mag_samples(3.2e8 + 12.0 * np.arange(50), dataclasses.replace(
        out, b_body_nT=out.b_body_nT[:50], q_body_from_j2000=out.q_body_from_j2000[:50],
        status=out.status[:50]))
    asm = SampleAssembler()
    dec = [e for f in encode_stream(samples) for e in asm.push(f.arbitration_id, f.data, timestamp=f.t_s)]
    bb = np.array([s.b_body_nT for s in dec])  # type: ignore[union-attr]
    np.testing.assert_allclose(bb, out.b_body_nT[:50], atol=1e-9)


def test_saturation_clamps_and_flags() -> None:
    n = 10
    r, v = _orbit(n)
    b = np.tile([70000.0, -1000.0, 2000.0], (n, 1))
    b[5:, 0] = 30000.0
    out = simulate_sensor(_spec(saturation_nT=65000.0), b, r, v)
    assert np.all(out.b_body_nT[:5, 0] == 65000.0)
    assert np.all(out.status[:5] == int(Status.SENSOR_SATURATED)) and np.all(out.status[5:] == 0)
    neg = simulate_sensor(_spec(saturation_nT=65000.0), -b, r, v)
    assert np.all(neg.b_body_nT[:5, 0] == -65000.0) and np.all(neg.status[:5] != 0)
    asm = SampleAssembler()
    ev = [e for f in encode_stream(to_mag_samples(3.2e8 + 12.0 * np.arange(n), out))
          for e in asm.push(f.arbitration_id, f.data, timestamp=f.t_s)]
    assert asm.counts[RejectReason.SATURATED] == 5
    assert sum(isinstance(e, MagSample) for e in ev) == 5


# ------------------------------------------------------------------------------------------------ fields


def test_crustal_synthesis_at_degree_45_matches_an_independent_legendre_sum() -> None:
    g, h = crustal_coefficients(rng_for(1, "crustal"))
    assert g.shape == (46, 46) and np.all(g[:14] == 0.0) and np.all(h[:, 0] == 0.0)
    rng = np.random.default_rng(0)
    r = A_IGRF_M + rng.uniform(300e3, 600e3, 25)
    th = rng.uniform(0.05, math.pi - 0.05, 25)
    ph = rng.uniform(-math.pi, math.pi, 25)
    br, _, bp = field_spherical_nT(r, th, ph, g, h, 45)
    want_r = np.zeros(25)
    want_p = np.zeros(25)
    for n in range(14, 46):
        for m in range(n + 1):
            schmidt = 1.0 if m == 0 else math.sqrt(2 * math.factorial(n - m) / math.factorial(n + m))
            p = lpmv(m, n, np.cos(th)) * (-1) ** m * schmidt  # scipy has the Condon–Shortley phase
            ar = (A_IGRF_M / r) ** (n + 2)
            want_r += (n + 1) * ar * (g[n, m] * np.cos(m * ph) + h[n, m] * np.sin(m * ph)) * p
            want_p += ar * m * (g[n, m] * np.sin(m * ph) - h[n, m] * np.cos(m * ph)) * p / np.sin(th)
    scale = np.abs(want_r).max()
    np.testing.assert_allclose(br, want_r, atol=1e-12 * scale * 1e2)
    np.testing.assert_allclose(bp, want_p, atol=1e-12 * scale * 1e2)


def test_crustal_spectrum_is_flat_and_attenuates_with_altitude() -> None:
    spectra = np.array([lowes_spectrum_nT2(*crustal_coefficients(rng_for(s, "crustal"))) for s in range(40)])
    mean = spectra.mean(axis=0)
    n = np.arange(46)
    # E[R_n] = 1 nT² for 14 ≤ n ≤ 45; R_n/1 ~ χ²(2n+1)/(2n+1): s.e. of a 40-seed mean √(2/(2n+1)/40)
    se = np.sqrt(2.0 / (2 * n[14:] + 1) / 40)
    assert np.all(np.abs(mean[14:] - 1.0) < 5 * se)
    assert np.all(mean[:14] == 0.0)
    g, h = crustal_coefficients(rng_for(1, "crustal"))
    at_orbit = lowes_spectrum_nT2(g, h, A_IGRF_M + 450e3)
    assert at_orbit[45] / at_orbit[14] < 0.05  # (a/r)^(2·31) ≈ 0.016 × the draw's ratio


def test_crustal_rms_scaling_and_field_of_a_sample_arc() -> None:
    rng = np.random.default_rng(3)
    u = rng.normal(size=(3000, 3))
    r = (A_IGRF_M + 450e3) * u / np.linalg.norm(u, axis=1, keepdims=True)
    g, h = crustal_coefficients(rng_for(2, "crustal"))
    bc = crustal_field_itrf_nT(r, g, h)
    assert bc.shape == (3000, 3)
    # the field is curl-free: no systematic part along any axis, RMS of a few nT per unit spectrum
    assert 0.05 < np.sqrt(np.mean(bc**2)) < 5.0


def test_external_field_is_along_the_dipole_axis_with_induction() -> None:
    g, h = IGRFModel("IGRF14").coefficients(1980.09)
    d = dipole_axis_itrf(g, h)
    lat = math.degrees(math.asin(d[2]))
    assert 78.0 < lat < 80.0  # boreal geomagnetic pole of 1980: 78.8° N
    lon = math.degrees(math.atan2(d[1], d[0]))
    assert -72.0 < lon < -69.0  # 70.8° W
    q = np.array([10.0, 10.0])
    # r far away: only the uniform part, −q d̂
    far = external_field_itrf_nT(1e12 * np.array([[1.0, 0, 0], [0, 1.0, 0]]), q, d)
    np.testing.assert_allclose(far, -10.0 * np.tile(d, (2, 1)), atol=1e-12)
    # on the geomagnetic equator the induced part adds (horizontal enhanced), on the axis it subtracts
    r_m = 7.0e6
    e = np.cross(d, [0.0, 0.0, 1.0])
    e /= np.linalg.norm(e)
    f = (A_IGRF_M / r_m) ** 3
    b_eq, b_pole = external_field_itrf_nT(np.array([r_m * e, r_m * d]), q, d)
    np.testing.assert_allclose(b_eq, -10.0 * (1 + INDUCTION_RATIO * f) * d, atol=1e-9)
    np.testing.assert_allclose(b_pole, -10.0 * (1 - 2 * INDUCTION_RATIO * f) * d, atol=1e-9)


def test_jumps_are_poisson_steps_on_one_axis() -> None:
    counts = [len(draw_jumps(86400.0, 4.0, 50.0, rng_for(s, "jumps"))) for s in range(400)]
    # Poisson(4): mean 4, s.e. √(4/400) = 0.1
    assert abs(np.mean(counts) - 4.0) < 0.5 and abs(np.var(counts) - 4.0) < 1.5
    jumps = draw_jumps(2 * 86400.0, 6.0, 50.0, rng_for(5, "jumps"))
    assert len(jumps) > 0
    t = np.arange(0.0, 2 * 86400.0, 12.0)
    jb = jumps_body_nT(t, jumps)
    for j in jumps:
        assert 120.0 <= j.duration_s <= 1800.0 and j.axis in (0, 1, 2)
        on = (t >= j.t_start_s) & (t < j.t_start_s + j.duration_s)
        others = [k for k in range(3) if k != j.axis]
        others_on = [(t >= o.t_start_s) & (t < o.t_start_s + o.duration_s) for o in jumps if o is not j]
        solo = on & ~np.any(others_on, axis=0) if others_on else on
        if solo.any():
            np.testing.assert_allclose(jb[solo, j.axis], j.size_nT)
            assert np.all(jb[solo][:, others] == 0.0)
    assert draw_jumps(86400.0, 0.0, 50.0, rng_for(5, "jumps")) == ()


def test_orbital_fluctuation_has_the_orbital_period() -> None:
    period = 5633.0
    t = np.arange(0.0, 3 * period, 12.0)
    f = orbital_fluctuation_body_nT(t, 15.0, period, rng_for(1, "orbital"))
    assert np.abs(f).max() <= 15.0 + 1e-12
    np.testing.assert_allclose(f.std(axis=0), 15.0 / math.sqrt(2), rtol=0.01)  # 3 whole periods
    shifted = orbital_fluctuation_body_nT(t + period, 15.0, period, rng_for(1, "orbital"))
    np.testing.assert_allclose(shifted, f, atol=1e-9)


def test_external_walk_is_the_gauss_markov_recursion_on_uniform_and_irregular_times() -> None:
    """The external field's random part is x₀ = σ ξ₀, x_k = φ x_{k−1} + σ √(1 − φ²) ξ_k with
    φ = e^{−Δt/τ}: checked term by term against the draws (same generator state), on a uniform grid
    and on an irregular one, to the rounding of the recursion itself."""
    from firmware_sim.fields import (
        EXTERNAL_WALK_SIGMA_FRACTION,
        EXTERNAL_WALK_TAU_FRACTION,
        external_amplitude_nT,
    )

    amp, period = 20.0, 5400.0
    sigma, tau = EXTERNAL_WALK_SIGMA_FRACTION * amp, EXTERNAL_WALK_TAU_FRACTION * period
    for t in (np.arange(2000) * 12.0, np.cumsum(np.random.default_rng(3).uniform(5.0, 60.0, 2000))):
        q = external_amplitude_nT(t, amp, period, np.random.default_rng(11))
        rng = np.random.default_rng(11)
        phase = rng.uniform(0.0, 2.0 * math.pi)
        xi = rng.standard_normal(t.shape[0])
        x = q - 0.5 * amp * (1.0 - np.cos(2.0 * math.pi * t / period + phase))
        phi = np.exp(-np.diff(t) / tau)
        assert abs(x[0] - sigma * xi[0]) <= 1e-11 * amp
        np.testing.assert_allclose(x[1:], phi * x[:-1] + sigma * np.sqrt(1.0 - phi**2) * xi[1:],
                                   rtol=0.0, atol=1e-11 * amp)

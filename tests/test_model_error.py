"""The field model's error model (hil.geomag.model_error) and how the filter flies it (hil.estimation.setup).

The model is fitted on the spread of the IGRF generations; these tests check it against what it was not
fitted to (the |B| differences at orbit radius between a generation and the newest one, and a Monte
Carlo of random coefficients through the general synthesis), and that the filter's defaults follow it.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.estimation.setup import CONSIDER_FALLBACK_SIGMA_NT, build_filter, field_error
from hil.geomag.igrf import field_itrf_nT
from hil.geomag.model_error import (
    NMAX,
    POPULATION,
    carried_degrees,
    coefficient_sigma_nT,
    correlation_time_s,
    degree_error_table,
    equivalent_white_sigma_nT,
    fit_rotation_rad,
    forecast_rotation_rad,
    interpolation_shape,
    magnitude_sigma_nT,
    main_field_is_definitive,
    newest_main_field_epoch,
    omission_sigma_nT,
    rotation_derivative,
    rotation_sigma_rad,
)
from hil.geomag.shc import load_generation
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M
from hil.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[1]
TABLE2 = ROOT / "scenarios" / "paper" / "table2-600km.toml"


def _sphere(n: int = 3000, seed: int = 5) -> np.ndarray:
    u = np.random.default_rng(seed).standard_normal((n, 3))
    return u / np.linalg.norm(u, axis=1)[:, None]


def _sphere_rms_model(s: np.ndarray, radius_m: float) -> float:
    """The model's |B| error σ averaged over orbits of all inclinations (uniform on the sphere)."""
    inc = np.degrees(np.arccos(1.0 - 2.0 * np.linspace(0.005, 0.995, 60)))
    return math.sqrt(float(np.mean([magnitude_sigma_nT(s, radius_m, float(i)) ** 2 for i in inc])))


def test_table_is_positive_and_falls_with_degree() -> None:
    t = degree_error_table()
    for key in ("sigma_mf_nT", "sigma_sv_nT_yr", "sigma_interp_nT"):
        v = t[key]
        assert v.shape == (NMAX + 1,) and v[0] == 0.0 and np.all(np.isfinite(v)) and np.all(v[1:] >= 0.0)
    # the secular variation error is largest at low degree (the core field's SV spectrum)
    sv = t["sigma_sv_nT_yr"]
    assert sv[1] > sv[4] > sv[8] > sv[13] > 0.0


def test_definitive_and_provisional_generations() -> None:
    assert newest_main_field_epoch("IGRF8") == 2000.0 and not main_field_is_definitive("IGRF8")
    assert newest_main_field_epoch("IGRF9") == 2000.0 and main_field_is_definitive("IGRF9")
    t = degree_error_table()
    # inside IGRF9's definitive span only the interpolation error is left: ä s (5 − s)/2, whose RMS over
    # the interval is the table's σ_interp; zero at the model epochs
    np.testing.assert_allclose(coefficient_sigma_nT("IGRF9", 1998.5),
                               t["sigma_interp_nT"] * 3.5 * 1.5 / (25.0 / math.sqrt(30.0)))
    # (its DGRF 1995 stops at degree 10: degrees 11–13 are missing whole there)
    np.testing.assert_allclose(coefficient_sigma_nT("IGRF9", 1995.0), omission_sigma_nT("IGRF9", 1995.0),
                               atol=1e-12)
    assert np.all(omission_sigma_nT("IGRF9", 1995.0)[:11] == 0.0)
    shape = np.array([interpolation_shape(1995.0 + s) for s in np.linspace(0.0, 5.0, 50001)])
    assert math.sqrt(float(np.mean(shape**2))) == pytest.approx(1.0, rel=1e-3)
    # just after a definitive epoch: the secular-variation error alone, σ_SV Δt
    np.testing.assert_allclose(coefficient_sigma_nT("IGRF9", 2000.01), t["sigma_sv_nT_yr"] * 0.01, rtol=1e-9)
    # after the epoch the error grows with the secular-variation error
    s0, s2, s4 = (coefficient_sigma_nT("IGRF8", y) for y in (2000.0, 2002.0, 2004.0))
    assert np.all(s0[1:] <= s2[1:]) and np.all(s2[1:] <= s4[1:]) and s4[1] > 2.0 * s0[1]


def test_degrees_a_model_leaves_out_are_missing_whole() -> None:
    """IGRF8 (like IGRF3–7) stops at degree 10: its error in degrees 11–13 is the field of those degrees,
    not a forecast error.  The fit uses a degree only where both the generation and the reference carry
    it (the DGRFs before 2000 stop at degree 10 too, so those rows say nothing about degrees 11–13)."""
    g8, h8 = load_generation("IGRF8").coefficients(2002.0)
    g9, h9 = load_generation("IGRF9").coefficients(2002.0)
    assert carried_degrees(g8, h8)[1:].tolist() == [True] * 10 + [False] * 3
    assert carried_degrees(g9, h9)[1:].all()
    np.testing.assert_array_equal(omission_sigma_nT("IGRF9", 2002.0), 0.0)
    om = omission_sigma_nT("IGRF8", 2002.0)
    assert np.all(om[:11] == 0.0) and np.all(om[11:] > 0.0)
    # against the degrees' actual RMS coefficient in the truth of the realistic regime, IGRF10 (the
    # model's value is the mean over other generations and epochs: the spectrum changes by a few % a decade)
    s8 = coefficient_sigma_nT("IGRF8", 2002.0)
    g10, h10 = load_generation("IGRF10").coefficients(2002.0)
    for n in (11, 12, 13):
        actual = math.sqrt(float(np.mean(np.concatenate([g10[n, : n + 1] - g8[n, : n + 1],
                                                          h10[n, 1 : n + 1] - h8[n, 1 : n + 1]]) ** 2)))
        assert s8[n] == pytest.approx(actual, rel=0.2), (n, s8[n], actual)
        # IGRF9 carries degrees 11-13: its error there is a forecast error only
        assert s8[n] > 3.0 * coefficient_sigma_nT("IGRF9", 2002.0)[n]


@pytest.mark.parametrize(("filt", "year"), [("IGRF10", 2006.0), ("IGRF10", 2009.0), ("IGRF8", 2002.0),
                                            ("IGRF8", 2003.9), ("IGRF13", 2022.0)])
def test_predicted_magnitude_error_matches_the_generations(filt: str, year: float) -> None:
    """Model σ of |B| against the RMS |B| difference of ``filt`` and the newest generation at 400 km: the
    same size (within a factor 1.6; one generation is one draw of a statistic, not its mean)."""
    r = _sphere() * (IGRF_REFERENCE_RADIUS_M + 400e3)
    b1 = field_itrf_nT(r, *load_generation(filt).coefficients(year))
    b2 = field_itrf_nT(r, *load_generation("IGRF14").coefficients(year))
    actual = float(np.sqrt(np.mean((np.linalg.norm(b1, axis=1) - np.linalg.norm(b2, axis=1)) ** 2)))
    model = _sphere_rms_model(coefficient_sigma_nT(filt, year), IGRF_REFERENCE_RADIUS_M + 400e3)
    assert 1.0 / 1.6 < model / actual < 1.6, (model, actual)


def test_magnitude_sigma_matches_a_monte_carlo_of_the_synthesis() -> None:
    """Random coefficients of σ_n (degrees 3–13) added to IGRF13 at 2020 through the general synthesis: the
    RMS change of |B| on a circular polar orbit at 700 km is what :func:`magnitude_sigma_nT` says (the
    dipole inclination approximation: within 20 %)."""
    s = coefficient_sigma_nT("IGRF13", 2022.0)
    g0, h0 = load_generation("IGRF13").coefficients(2020.0)
    rad = IGRF_REFERENCE_RADIUS_M + 700e3
    u = np.linspace(0.0, 2.0 * math.pi, 181)[:-1]
    rng = np.random.default_rng(11)
    diffs = []
    for node in np.linspace(0.0, 2.0 * math.pi, 6, endpoint=False):
        r = rad * np.stack([np.cos(u) * math.cos(node), np.cos(u) * math.sin(node), np.sin(u)], axis=1)
        b0 = np.linalg.norm(field_itrf_nT(r, g0, h0), axis=1)
        for _ in range(20):
            dg, dh = np.zeros_like(g0), np.zeros_like(h0)
            for n in range(3, NMAX + 1):
                dg[n, : n + 1] = rng.normal(0.0, s[n], n + 1)
                dh[n, 1 : n + 1] = rng.normal(0.0, s[n], n)
            diffs.append(np.linalg.norm(field_itrf_nT(r, g0 + dg, h0 + dh), axis=1) - b0)
    mc = float(np.sqrt(np.mean(np.square(diffs))))
    model = magnitude_sigma_nT(s, rad, 90.0, range(3, NMAX + 1))
    assert 0.8 < model / mc < 1.25, (model, mc)


def test_component_variance_is_a_third_of_the_lowes_power() -> None:
    """vector=True: the mean square of one Cartesian component of random coefficients of σ_n over the
    sphere, through the general synthesis, is (n + 1)(2n + 1) σ_n² (a/r)^{2n+4} / 3 (Lowes–Mauersberger;
    400 draws × 200 points: the Monte Carlo is good to a few %, held to 10 %)."""
    s = np.zeros(NMAX + 1)
    s[4], s[7] = 3.0, 1.0
    rad = IGRF_REFERENCE_RADIUS_M + 500e3
    rng = np.random.default_rng(3)
    pts = rng.standard_normal((200, 3))
    pts *= rad / np.linalg.norm(pts, axis=1)[:, None]
    sq = []
    for _ in range(400):
        g, h = np.zeros((NMAX + 1, NMAX + 1)), np.zeros((NMAX + 1, NMAX + 1))
        for n in (4, 7):
            g[n, : n + 1] = rng.normal(0.0, s[n], n + 1)
            h[n, 1 : n + 1] = rng.normal(0.0, s[n], n)
        sq.append(np.mean(field_itrf_nT(pts, g, h) ** 2))
    model = magnitude_sigma_nT(s, rad, 60.0, vector=True)
    assert model**2 == pytest.approx(float(np.mean(sq)), rel=0.1)
    ratio = IGRF_REFERENCE_RADIUS_M / rad
    want = sum((n + 1) * (2 * n + 1) * s[n] ** 2 * ratio ** (2 * n + 4) / 3.0 for n in (4, 7))
    assert model**2 == pytest.approx(want, rel=1e-12)


def test_attitude_noise_of_the_vector_measurement() -> None:
    """Small rotations δθ ~ N(0, σ² I₃) of a field vector: per-component variance (2/3)|B|² σ²; |B|² of the
    dipole averaged over a circular orbit is B₀² (a/r)⁶ (1 + 1.5 sin² i) (through the synthesis)."""
    from hil.estimation.setup import attitude_sigma_nT

    g, h = np.zeros((2, 2)), np.zeros((2, 2))
    g[1, 0] = -29000.0
    rad, inc, sig_deg = 7.0e6, 40.0, 0.05
    u = np.linspace(0.0, 2.0 * math.pi, 721)[:-1]
    ci = math.cos(math.radians(inc))
    si = math.sin(math.radians(inc))
    r = rad * np.stack([np.cos(u), np.sin(u) * ci, np.sin(u) * si], axis=1)
    b = field_itrf_nT(r, g, h)
    rng = np.random.default_rng(8)
    th = rng.normal(0.0, math.radians(sig_deg), (b.shape[0], 3))
    err = np.cross(th, b)  # first order: R(δθ) B − B
    want = math.sqrt(float(np.mean(err**2)))
    got = attitude_sigma_nT((g, h), rad, inc, sig_deg)
    assert got == pytest.approx(want, rel=0.05)  # 2160 samples
    b_sq = float(np.mean(np.sum(b**2, axis=1)))
    assert got == pytest.approx(math.sqrt(2.0 / 3.0 * b_sq) * math.radians(sig_deg), rel=1e-6)


def _scenario(**filter_keys: object) -> object:
    d = tomllib.loads(TABLE2.read_text(encoding="utf-8"))
    d["epoch"] = "2002-06-01T00:00:00Z"
    d["filter"] = {"type": "ukf", "dynamics": "E", "field_model": "IGRF8", "estimate_bias": "none",
                   "initial_position_error_km": [100.0, 0.0, 0.0], "measurement_noise_nT": 10.0,
                   **filter_keys}
    return parse_scenario(d, source="test")


def test_the_filter_flies_the_error_model_by_default() -> None:
    """Derived: corrections to the Gauss coefficients of degrees 1–4, estimated, and the rotation of the
    degrees above, each with the error model's σ; the |B| error of degrees 5–13 as white noise."""
    sc = _scenario()
    f = sc.filter  # type: ignore[attr-defined]
    assert f.field_model_error_on and f.n_consider == 25
    assert f.resolved_field_correction == "estimate" and f.resolved_field_rotation
    b = build_filter(sc)  # type: ignore[arg-type]
    assert b.filter.consider is None  # estimated: the filter updates them
    assert b.layout.state_labels[-1] == "field_rotation_urad"
    fe = b.field_error
    assert fe is not None
    year = float(np.asarray(b.epoch.decimal_year_utc))
    s = coefficient_sigma_nT("IGRF8", year)
    g, h = load_generation("IGRF8").coefficients(year)
    a = sc.orbit.semi_major_axis_m  # type: ignore[attr-defined]
    period = 2.0 * math.pi * math.sqrt(a**3 / 3.986004415e14)
    rot_urad = rotation_sigma_rad(g, h, s, 5) * 1e6
    want = [s[1]] * 3 + [s[2]] * 5 + [s[3]] * 7 + [s[4]] * 9 + [rot_urad]
    np.testing.assert_allclose(fe.consider_sigma_nT, want, rtol=1e-6)
    sample = magnitude_sigma_nT(s, a, 98.3, range(5, NMAX + 1))
    assert fe.residual_sample_nT == pytest.approx(sample, rel=1e-6) and sample > 1.0
    # the equivalent white noise of an error correlated over minutes, sampled every 30 s, is larger
    white = equivalent_white_sigma_nT(s, a, 98.3, range(5, NMAX + 1), period, 30.0)
    assert fe.residual_nT == pytest.approx(white, rel=1e-6) and 2.0 * sample < white < 10.0 * sample
    assert fe.inflation_nT2 == pytest.approx(white**2 - sample**2)
    assert b.measurement.sigma_nT == pytest.approx(math.hypot(10.0, fe.residual_nT))
    assert fe.consider_magnitude_nT > 0.0


def test_rotation_derivative_and_sigma() -> None:
    """The derivative is that of the exactly rotated coefficients; a field rotated by ψ about z is the
    unrotated field, rotated, at the position rotated back (what makes it a node shift of the orbit);
    for the dipole alone σ_ψ = σ₁ / √(g11² + h11²)."""
    g, h = load_generation("IGRF8").coefficients(2002.0)
    psi = 1e-4
    m = np.arange(g.shape[1])[None, :]
    gr = g * np.cos(m * psi) - h * np.sin(m * psi)
    hr = h * np.cos(m * psi) + g * np.sin(m * psi)
    dg, dh = rotation_derivative(g, h, 1)
    np.testing.assert_allclose((gr - g) / psi, dg, rtol=0, atol=1e-4 * np.abs(dg).max())
    np.testing.assert_allclose((hr - h) / psi, dh, rtol=0, atol=1e-4 * np.abs(dh).max())
    rng = np.random.default_rng(2)
    r = rng.standard_normal((20, 3))
    r *= 7.0e6 / np.linalg.norm(r, axis=1)[:, None]
    c, s_ = math.cos(psi), math.sin(psi)
    rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    want = field_itrf_nT(r @ rz, g, h) @ rz.T  # R(ψ) B(R(−ψ) r): rows r @ Rz = (Rzᵀ r)ᵀ
    np.testing.assert_allclose(field_itrf_nT(r, gr, hr), want, rtol=1e-10)
    dg3, dh3 = rotation_derivative(g, h, 4)
    assert not dg3[:4].any() and not dh3[:4].any() and np.array_equal(dg3[4:], dg[4:])
    sig = np.zeros(NMAX + 1)
    sig[1] = 5.0
    assert rotation_sigma_rad(g, h, sig, 1) == pytest.approx(5.0 / math.hypot(g[1, 1], h[1, 1]), rel=1e-12)
    assert rotation_sigma_rad(g, h, np.zeros(NMAX + 1), 1) == 0.0


def test_a_rotation_is_fitted_back_and_the_forecasts_lie_east_of_the_field() -> None:
    """A field rotated by a known ψ (plus noise of σ far below its signal) gives ψ back within its σ_ψ,
    and σ_ψ is :func:`rotation_sigma_rad`'s.  The generations' forecasts three years on (degrees 1–10,
    against IGRF14) all lie east of the field: the westward drift under-predicted in every one."""
    g, h = load_generation("IGRF8").coefficients(2002.0)
    psi = 2e-4
    m = np.arange(g.shape[1])[None, :]
    gr = g * np.cos(m * psi) - h * np.sin(m * psi)
    hr = h * np.cos(m * psi) + g * np.sin(m * psi)
    sig = np.zeros(NMAX + 1)
    sig[1:11] = 0.5
    rng = np.random.default_rng(5)
    noisy_g = gr + np.where(np.arange(NMAX + 1)[:, None] >= 1, 0.5 * rng.standard_normal(g.shape), 0.0)
    fit, s_fit = fit_rotation_rad(noisy_g, hr, g, h, sig, 1, 10)
    assert s_fit == pytest.approx(rotation_sigma_rad(g[:11, :11], h[:11, :11], sig[:11], 1), rel=1e-12)
    assert abs(fit - psi) < 4.0 * s_fit + 1e-3 * psi  # the noise, and the second order of the rotation
    assert fit_rotation_rad(g, h, g, h, sig)[0] == 0.0
    for name in POPULATION:
        p3, s3 = forecast_rotation_rad(name, 3.0)
        assert p3 > 0.0 and s3 > 0.0, name


def test_equivalent_white_noise_is_the_variance_of_a_correlated_mean() -> None:
    """An AR(1) sequence of correlation ρ = exp(−Δt/τ): the mean of N samples has the variance of N white
    samples of σ² (1 + ρ)/(1 − ρ) (N ≫ τ/Δt); the helper's factor for one degree is that."""
    s = np.zeros(NMAX + 1)
    s[3] = 2.0
    rad, period, dt = 7.0e6, 5800.0, 20.0
    one = magnitude_sigma_nT(s, rad, 60.0)
    tau = float(correlation_time_s(3, period))
    rho = math.exp(-dt / tau)
    rng = np.random.default_rng(1)
    n, reps = 3000, 3000
    e = np.empty((reps, n))
    e[:, 0] = rng.standard_normal(reps)
    for k in range(1, n):
        e[:, k] = rho * e[:, k - 1] + math.sqrt(1.0 - rho**2) * rng.standard_normal(reps)
    var_of_mean = float(np.var(e.mean(axis=1)))
    white = equivalent_white_sigma_nT(s, rad, 60.0, range(3, 4), period, dt) / one
    # finite-N correction 2ρ/(N(1 − ρ)²) is below 1 %; the sampling error of the variance ±2.6 %
    assert white**2 / n == pytest.approx(var_of_mean, rel=0.1)


def test_explicit_keys_win_and_off_means_none() -> None:
    off = build_filter(_scenario(field_model_error="off"))  # type: ignore[arg-type]
    assert off.layout.n_consider == 0 and off.measurement.sigma_nT == 10.0
    assert off.field_error is not None and off.field_error.residual_nT == 0.0
    paper = _scenario(tuning="paper").filter  # type: ignore[attr-defined]
    assert not paper.field_model_error_on and paper.n_consider == 0
    set_ = _scenario(consider_field_degree=1, consider_field_sigma_nT=4.0, field_error_residual_nT=2.0,
                     field_rotation=False)
    fe = field_error(set_.filter, 2002.4, 7.0e6, 98.0)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(fe.consider_sigma_nT, [4.0, 4.0, 4.0])
    assert set_.filter.resolved_field_correction == "estimate"  # type: ignore[attr-defined]
    assert _scenario(field_correction="consider").filter.resolved_field_correction == "consider"  # type: ignore[attr-defined]
    assert fe.residual_nT == 2.0
    # consider parameters without the error model keep the documented constant σ
    fe2 = field_error(_scenario(field_model_error="off", consider_field_degree=2).filter,  # type: ignore[attr-defined]
                      2002.4, 7.0e6, 98.0)
    np.testing.assert_array_equal(fe2.consider_sigma_nT, np.full(8, CONSIDER_FALLBACK_SIGMA_NT))
    assert fe2.residual_nT == 0.0

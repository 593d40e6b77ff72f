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
    coefficient_sigma_nT,
    correlation_time_s,
    degree_error_table,
    equivalent_white_sigma_nT,
    magnitude_sigma_nT,
    main_field_is_definitive,
    newest_main_field_epoch,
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
    # inside IGRF9's definitive span only the interpolation error is left
    np.testing.assert_allclose(coefficient_sigma_nT("IGRF9", 1998.5), t["sigma_interp_nT"])
    # after the epoch the error grows with the secular-variation error
    s0, s2, s4 = (coefficient_sigma_nT("IGRF8", y) for y in (2000.0, 2002.0, 2004.0))
    assert np.all(s0[1:] <= s2[1:]) and np.all(s2[1:] <= s4[1:]) and s4[1] > 2.0 * s0[1]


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


def _scenario(**filter_keys: object) -> object:
    d = tomllib.loads(TABLE2.read_text(encoding="utf-8"))
    d["epoch"] = "2002-06-01T00:00:00Z"
    d["filter"] = {"type": "ukf", "dynamics": "E", "field_model": "IGRF8", "estimate_bias": "none",
                   "initial_position_error_km": [100.0, 0.0, 0.0], "measurement_noise_nT": 10.0,
                   **filter_keys}
    return parse_scenario(d, source="test")


def test_the_filter_flies_the_error_model_by_default() -> None:
    sc = _scenario()
    f = sc.filter  # type: ignore[attr-defined]
    assert f.field_model_error_on and f.n_consider == 8
    b = build_filter(sc)  # type: ignore[arg-type]
    fe = b.field_error
    assert fe is not None
    s = coefficient_sigma_nT("IGRF8", float(np.asarray(b.epoch.decimal_year_utc)))
    np.testing.assert_allclose(fe.consider_sigma_nT, [s[1]] * 3 + [s[2]] * 5, rtol=1e-6)
    a = sc.orbit.semi_major_axis_m  # type: ignore[attr-defined]
    sample = magnitude_sigma_nT(s, a, 98.3, range(3, NMAX + 1))
    assert fe.residual_sample_nT == pytest.approx(sample, rel=1e-6) and sample > 5.0
    # the equivalent white noise of an error correlated over minutes, sampled every 30 s, is larger
    period = 2.0 * math.pi * math.sqrt(a**3 / 3.986004415e14)
    white = equivalent_white_sigma_nT(s, a, 98.3, range(3, NMAX + 1), period, 30.0)
    assert fe.residual_nT == pytest.approx(white, rel=1e-6) and 2.0 * sample < white < 10.0 * sample
    assert fe.inflation_nT2 == pytest.approx(white**2 - sample**2)
    assert b.measurement.sigma_nT == pytest.approx(math.hypot(10.0, fe.residual_nT))
    assert fe.consider_magnitude_nT > 0.0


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
    set_ = _scenario(consider_field_degree=1, consider_field_sigma_nT=4.0, field_error_residual_nT=2.0)
    fe = field_error(set_.filter, 2002.4, 7.0e6, 98.0)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(fe.consider_sigma_nT, [4.0, 4.0, 4.0])
    assert fe.residual_nT == 2.0
    # consider parameters without the error model keep the documented constant σ
    fe2 = field_error(_scenario(field_model_error="off", consider_field_degree=2).filter,  # type: ignore[attr-defined]
                      2002.4, 7.0e6, 98.0)
    np.testing.assert_array_equal(fe2.consider_sigma_nT, np.full(8, CONSIDER_FALLBACK_SIGMA_NT))
    assert fe2.residual_nT == 0.0

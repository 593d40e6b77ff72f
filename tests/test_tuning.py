"""The derived tuning (hil.estimation.tuning): values from the filter's own models, presets, precedence."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.estimation.setup import build_filter
from hil.estimation.tuning import (
    PAPER_TUNING,
    REFERENCE_INTERVAL_S,
    omitted_gravity_rms_m_s2,
    resolve_filter_spec,
    revolution_mean_along_track_rms_m_s2,
)
from hil.physics.constants import WGS84_A_M
from hil.physics.gravity import acceleration_itrf_m_s2, load_gravity_field
from hil.scenario import parse_scenario

MINIMAL = """
name = "t"
epoch = "2000-01-01T12:00:00Z"
duration_h = 2.0
sample_interval_s = 30.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
[spacecraft]
cd = 2.2
area_to_mass_m2_kg = 0.01
[filter]
initial_position_error_km = [300.0, -400.0, 0.0]
initial_velocity_error_m_s = [0.0, 0.0, 0.0]
"""


def scenario(**filter_keys: object) -> object:
    d = tomllib.loads(MINIMAL)
    d["filter"].update(filter_keys)
    return parse_scenario(d)


@pytest.mark.parametrize("alt_km", [400.0, 1000.0])
def test_degree_variance_formula_matches_the_sampled_field(alt_km: float) -> None:
    """The analytic RMS of the dropped terms against the field itself, sampled on the sphere."""
    r = WGS84_A_M + alt_km * 1e3
    axis, radial, horiz = omitted_gravity_rms_m_s2(r, 4, 4)
    rng = np.random.default_rng(4)
    u = rng.standard_normal((3000, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    g = load_gravity_field("JGM3")
    d = acceleration_itrf_m_s2(u * r, g) - acceleration_itrf_m_s2(u * r, g, 4, 4)
    rad = np.einsum("ij,ij->i", d, u)
    # 3000 points: the sampling error of an RMS is ≈ 1/√(2·3000) ≈ 1.3 %; 4 % is three of those
    assert axis == pytest.approx(float(np.sqrt(np.mean(d**2))), rel=0.04)
    assert radial == pytest.approx(float(np.sqrt(np.mean(rad**2))), rel=0.04)
    assert 3 * axis**2 == pytest.approx(radial**2 + 2 * horiz**2, rel=1e-12)
    # the dropped terms fall off with height; 4×4 drops nothing of a 4×4 field
    assert omitted_gravity_rms_m_s2(r + 500e3, 4, 4)[0] < axis
    assert omitted_gravity_rms_m_s2(r, 70, 70) == (0.0, 0.0, 0.0)


def test_derived_values_follow_the_models_and_the_orbit() -> None:
    s = scenario()
    f = resolve_filter_spec(s)
    dr = math.hypot(300.0, 400.0)
    assert f.sigma_position_km == pytest.approx(dr)
    n = math.sqrt(load_gravity_field("JGM3").gm_m3_s2 / s.orbit.semi_major_axis_m**3)
    assert f.sigma_velocity_m_s == pytest.approx(n * dr * 1e3)  # a position error's own velocity error
    assert f.bstar0 == pytest.approx(2.2 * 0.01) and f.sigma_bstar == pytest.approx(0.3 * 0.022)
    r_p = s.orbit.semi_major_axis_m
    axis = omitted_gravity_rms_m_s2(r_p, 4, 4)[0]
    along = revolution_mean_along_track_rms_m_s2(round(r_p, -3), 98.3, 4, 4)
    assert f.process_noise_acc_rsw_m_s2 == pytest.approx((2 * axis, along, axis))
    assert along < axis / 10.0  # the revolution mean cancels most of the along-track part
    assert (f.kappa, f.gate_nis, f.acquisition, f.acquisition_method, f.lock_monitor) == (
        0.0, 25.0, True, "batch", True)
    # per interval, at constant PSD: 4× the interval → half the σ
    f4 = resolve_filter_spec(parse_scenario({**s.to_dict(), "sample_interval_s": 4 * REFERENCE_INTERVAL_S}))
    assert np.allclose(np.array(f4.process_noise_acc_rsw_m_s2) * 2.0, f.process_noise_acc_rsw_m_s2)
    # the perigee sets it: a lower perigee, more omitted gravity
    low = resolve_filter_spec(parse_scenario({**s.to_dict(), "orbit": {**s.to_dict()["orbit"],
                                                                      "perigee_altitude_km": 400.0}}))
    assert low.process_noise_acc_rsw_m_s2[2] > f.process_noise_acc_rsw_m_s2[2]


def test_explicit_keys_win_and_the_paper_preset_is_literal() -> None:
    f = resolve_filter_spec(scenario(sigma_position_km=5.0, kappa="3-L", process_noise_acc_m_s2=2e-5))
    assert (f.sigma_position_km, f.kappa) == (5.0, "3-L")
    assert f.process_noise_acc_m_s2 == 2e-5 and f.process_noise_acc_rsw_m_s2 is None  # isotropic, as set
    p = resolve_filter_spec(scenario(tuning="paper"))
    for k, v in PAPER_TUNING.items():
        assert getattr(p, k) == v, k
    assert p.process_noise_acc_rsw_m_s2 is None
    b = build_filter(scenario(tuning="paper"))
    assert np.allclose(np.sqrt(np.diag(b.P0))[:7], [30e3] * 3 + [30.0] * 3 + [0.001])


def test_p0_floor_and_bad_values_name_their_key() -> None:
    f = resolve_filter_spec(scenario(initial_position_error_km=[0.0, 0.0, 0.0]))
    assert f.sigma_position_km == 1.0 and f.sigma_velocity_m_s == 1.0
    for key, bad in (("tuning", "fast"), ("lock_nis_max", 0.5), ("acquisition_method", "guess"),
                     ("acquisition_arc_h", 0.0), ("sigma_position_km", -1.0)):
        with pytest.raises(ConfigError) as e:
            scenario(**{key: bad})
        assert e.value.key == f"filter.{key}"

"""A short, honest end-to-end smoke run of the orbit UKF and EKF built by ``build_filter``.

Truth (made here from hil.physics with *other* models than the filter's, docs/design.md in miniature):
EGM96 20×20 gravity + analytic Sun/Moon, no drag, IERS EOP (the filter: JGM3 4×4 + Harris–Priester
drag with estimated B*, no third bodies, the paper's constant EOP); field IGRF10 (the filter: IGRF9),
20 nT white noise on |B|, 600 km, i = 98.3°, 30 s samples, 6 h; initial error 30 km per axis
(52 km RSS), P₀ = (30 km)², (30 m/s)².  Time tags go through POSIX UTC and
``FilterBundle.t_s_from_unix`` as a received sample's would.

Bounds (a smoke test, not the accuracy table): the paper reduces 500 km to < 5 km in the first 5 h
(§III.A); from 52 km both filters must be < 10 km at every sample of the last hour and < 5 km on
average over it, and the mean NIS over the last 3 h (360 scalar innovations, χ²₁ mean 1 with a
standard error 0.07 if consistent) must lie in [0.5, 2] — the field-model and dynamics errors are
small next to 20 nT, so a sane filter is near 1.  No sample may be rejected by the gate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.estimation.setup import build_filter
from hil.geomag.igrf import IGRFModel
from hil.physics.forces import Environment, ForceModel, acceleration_j2000_m_s2
from hil.physics.frames import j2000_to_itrf_matrix
from hil.physics.gravity import load_gravity_field
from hil.physics.integrators import dop853_propagate
from hil.physics.orbits import kepler_to_cartesian
from hil.physics.time import IERSEOP, Timescale
from hil.scenario import Scenario, parse_scenario

DURATION_H = 6.0
INTERVAL_S = 30.0


def _scenario(kind: str) -> Scenario:
    return parse_scenario(f"""
name = "smoke-{kind}"
epoch = "2000-01-01T12:00:00Z"
duration_h = {DURATION_H}
sample_interval_s = {INTERVAL_S}
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
[filter]
type = "{kind}"
dynamics = "E"
field_model = "IGRF9"
initial_position_error_km = [30.0, 30.0, 30.0]
measurement_noise_nT = 20.0
""")


@pytest.fixture(scope="module")
def truth() -> dict[str, np.ndarray]:
    sc = _scenario("ukf")
    ts = Timescale(IERSEOP.from_astropy_iers_data())
    epoch = ts.from_iso(sc.epoch_utc)
    egm = load_gravity_field("EGM96")
    force = ForceModel(name="smoke-truth", gravity=egm, degree=20, order=20, third_body="analytic")
    env = Environment(epoch)
    o = sc.orbit
    r0, v0 = kepler_to_cartesian(o.semi_major_axis_m, 0.0, math.radians(o.inclination_deg), 0.0, 0.0, 0.0,
                                 egm.gm_m3_s2)
    t = np.arange(0.0, sc.duration_s + 0.5, INTERVAL_S)

    def f(ts_: float, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:], acceleration_j2000_m_s2(force, env.at(ts_), x[:3], x[3:])])

    y = dop853_propagate(f, 0.0, np.concatenate([r0, v0]), t, rtol=1e-11, atol=1e-6)
    times = epoch.plus_seconds(t)
    r_itrf = np.einsum("kij,kj->ki", j2000_to_itrf_matrix(times), y[:, :3])
    dyear = np.asarray(times.decimal_year_utc)
    igrf10 = IGRFModel("IGRF10", 13)
    b = np.array([np.linalg.norm(igrf10.field_itrf_nT(r_itrf[k], float(dyear[k]))) for k in range(t.size)])
    rng = np.random.default_rng(2000)
    return {"t": t, "r": y[:, :3], "y": b + rng.normal(0.0, 20.0, size=b.shape),
            "unix": np.asarray(times.unix_utc)}


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_filter_converges_from_30_km(kind: str, truth: dict[str, np.ndarray]) -> None:
    bundle = build_filter(_scenario(kind))
    t_s = bundle.t_s_from_unix(truth["unix"])
    np.testing.assert_allclose(t_s, truth["t"], atol=1e-6)  # same TT scale: TAI−UTC = 32 s in 2000
    filt = bundle.filter
    assert np.linalg.norm(filt.x[:3] - truth["r"][0]) == pytest.approx(30e3 * math.sqrt(3), rel=1e-3)
    err, nis = [], []
    for k in range(t_s.size):
        res = filt.step([truth["y"][k]], float(t_s[k]))
        assert res.accepted, (k, res.reason, res.nis)
        err.append(np.linalg.norm(filt.x[:3] - truth["r"][k]))
        nis.append(res.nis)
    e_km = np.array(err) / 1e3
    last_hour = e_km[-int(3600 / INTERVAL_S):]
    assert last_hour.max() < 10.0 and last_hour.mean() < 5.0, (last_hour.mean(), last_hour.max())
    nis_tail = float(np.mean(nis[-int(3 * 3600 / INTERVAL_S):]))
    assert 0.5 < nis_tail < 2.0, nis_tail
    assert filt.state.n_rejected == 0
    assert 0.0 <= filt.x[6] <= 1.0  # B* (Case E) kept inside bstar_bounds

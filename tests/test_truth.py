"""The truth orbit (firmware_sim.truth): initial state, the gridded environment, brahe, progress.

The brahe comparison (done criterion): the MAGSAT-like truth over its first orbit against brahe's
NumericalOrbitPropagator started from the same state with *gravity only* (our EGM96 70×70 written
to a .gfc for brahe, brahe's full IAU-2006 rotation under zero static EOP, as in
tests/test_integrators.py).  What separates the two is then (a) drag, Sun/Moon and SRP, which only
our truth has, and (b) the frame/EOP conventions (FK5 J2000 + IERS EOP here, GCRF + zero EOP in
brahe).  (b) is measured by running our truth with gravity only: it must agree with brahe to < 1 m
(the field orientations differ by |UT1−UTC| ω ≲ 7e-5 rad and the 23 mas frame bias: centimetres
over one orbit).  Then the full truth must stay within 1 km of brahe, and the difference must be
what the extra forces do (full − gravity-only, to < 1 m).  Measured here: 0.08 m gravity-only,
83 m full (drag at a 351 km perigee at solar maximum dominates).
"""

from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path
from typing import Any

import brahe
import numpy as np
import pytest
from _gfc import write_gfc

from firmware_sim.truth import (
    GridEnvironment,
    initial_state_j2000,
    propagate_truth,
    sample_times_s,
    truth_models,
    truth_timescale,
)
from hil.physics.forces import Environment
from hil.physics.orbits import cartesian_to_kepler
from hil.scenario import Scenario, load_scenario

bh: Any = brahe
ROOT = Path(__file__).resolve().parents[1]
MAGSAT = ROOT / "scenarios" / "magsat-1980-02-02.toml"


@pytest.fixture(scope="module")
def magsat() -> Scenario:
    return load_scenario(MAGSAT)




def test_sample_times_include_both_ends() -> None:
    t = sample_times_s(48 * 3600.0, 12.0)
    assert t.shape == (14401,) and t[0] == 0.0 and t[-1] == 48 * 3600.0
    np.testing.assert_array_equal(np.diff(t), 12.0)
    assert sample_times_s(100.0, 30.0).tolist() == [0.0, 30.0, 60.0, 90.0]


def test_initial_state_reproduces_the_scenario_elements(magsat: Scenario) -> None:
    gm = truth_models(magsat).gravity.gm_m3_s2
    assert gm == pytest.approx(3.986004415e14, rel=1e-12)  # EGM96's GM
    r, v = initial_state_j2000(magsat, gm)
    el = cartesian_to_kepler(r, v, gm)
    o = magsat.orbit
    assert el["a_m"] == pytest.approx(o.semi_major_axis_m, rel=1e-12)
    assert el["e"] == pytest.approx(0.0165872, abs=1e-7)  # (578 − 351) / (2 · 6378.137 + 929)
    assert math.degrees(el["i_rad"]) == pytest.approx(96.8, abs=1e-9)
    assert math.degrees(el["raan_rad"]) == pytest.approx(45.0, abs=1e-9)
    # perigee at the ascending node (ω = ν = 0): r = a (1 − e) on the node line, z = 0
    assert np.linalg.norm(r) / 1e3 == pytest.approx(6378.137 + 351.0, abs=1e-6)
    assert r[2] == pytest.approx(0.0, abs=1e-6)


def test_grid_environment_matches_the_environment(magsat: Scenario) -> None:
    """Interpolation errors far below anything the orbit can feel (module docstring of truth.py)."""
    epoch = truth_timescale().from_iso(magsat.epoch_utc)
    env = Environment(epoch, third_body="de421")
    grid = GridEnvironment(env, 0.0, 4 * 3600.0)
    for t in (0.0, 17.3, 1234.567, 7199.99, 14399.0):
        exact, interp = env.at(t), grid.at(t)
        assert np.abs(exact.m_j2000_to_itrf - interp.m_j2000_to_itrf).max() < 1e-12
        assert np.linalg.norm(exact.sun_j2000_m - interp.sun_j2000_m) < 10.0  # of 1.5e11 m
        assert np.linalg.norm(exact.moon_j2000_m - interp.moon_j2000_m) < 1.0  # of 3.8e8 m
        assert exact.utc == interp.utc


def test_truth_uses_iers_eop(magsat: Scenario) -> None:
    ts = truth_timescale()
    dut1, xp, yp = ts.from_iso(magsat.epoch_utc).eop
    # IERS C04 on 1980-02-02: UT1−UTC ≈ −0.2 s … +0.5 s and polar motion of tenths of an arcsecond,
    # i.e. not the paper's 2000 constants (0.355491 s, 0.04328″, 0.37783″)
    assert abs(float(dut1) - 0.355491) > 1e-3
    assert 0.0 < abs(float(xp)) < 0.5 and 0.0 < abs(float(yp)) < 0.5


def test_first_orbit_within_1_km_of_brahe_gravity_only(magsat: Scenario, tmp_path: Path) -> None:
    fm = truth_models(magsat)
    r0, v0 = initial_state_j2000(magsat, fm.gravity.gm_m3_s2)
    x0 = np.concatenate([r0, v0])
    period_s = 2 * math.pi * math.sqrt(magsat.orbit.semi_major_axis_m**3 / fm.gravity.gm_m3_s2)
    t = np.linspace(0.0, period_s, 13)

    bh.set_global_eop_provider_from_static_provider(bh.StaticEOPProvider.from_zero())
    epoch = bh.Epoch.from_datetime(1980, 2, 2, 0, 0, 0.0, 0.0, bh.TimeSystem.UTC)
    model = bh.GravityModelType.from_file(str(write_gfc(fm.gravity, tmp_path / "egm96.gfc")))
    force = bh.ForceModelConfig(gravity=bh.GravityConfiguration(degree=70, order=70, model_type=model),
                                frame_transform=bh.FrameTransformationModel.FULL_EARTH_ROTATION)
    prop = bh.NumericalOrbitPropagator(epoch, x0, bh.NumericalPropagationConfig.high_precision(), force, None)
    xb = [x0]
    for tk in t[1:]:
        prop.propagate_to(epoch + float(tk))
        xb.append(np.asarray(prop.current_state()))
    r_brahe = np.array(xb)[:, :3]

    full = propagate_truth(magsat, t)
    gravity_only = dataclasses.replace(fm, drag="none", third_body="none", srp="none")
    grav = propagate_truth(magsat, t, model=gravity_only)
    d_full = np.linalg.norm(full.r_j2000_m - r_brahe, axis=1)
    d_grav = np.linalg.norm(grav.r_j2000_m - r_brahe, axis=1)
    d_forces = np.linalg.norm(full.r_j2000_m - grav.r_j2000_m, axis=1)
    assert d_full.max() < 1000.0, d_full
    assert d_grav.max() < 1.0, d_grav  # same gravity, different frame conventions: centimetres
    np.testing.assert_allclose(d_full, d_forces, atol=1.0)  # the rest is drag, Sun/Moon, SRP
    assert d_forces.max() > 10.0  # ... and they are on (drag at 351 km, solar max: tens of metres)
    # drag takes energy out: the full truth ends lower in specific energy than gravity only
    gm = fm.gravity.gm_m3_s2

    def energy(r: np.ndarray, v: np.ndarray) -> float:
        return float(0.5 * v @ v - gm / np.linalg.norm(r))

    assert energy(full.r_j2000_m[-1], full.v_j2000_m_s[-1]) < energy(grav.r_j2000_m[-1], grav.v_j2000_m_s[-1])


def test_progress_lines_and_quiet(magsat: Scenario) -> None:
    short = dataclasses.replace(magsat, duration_h=0.2)
    buf = io.StringIO()
    arc = propagate_truth(short, quiet=False, stream=buf)
    assert "truth: 100.0%" in buf.getvalue()
    assert arc.r_j2000_m.shape == (61, 3) and arc.n_rhs > 0
    buf2 = io.StringIO()
    propagate_truth(short, quiet=True, stream=buf2)
    assert buf2.getvalue() == ""


def test_truth_rows_inside_a_leap_second_are_skipped(tmp_path: Path) -> None:
    """1998-12-31T23:59:60Z exists in UTC but not in POSIX time: the row is left out, the rest is read."""
    from hil.io.truth import TruthTable
    from hil.truth_csv import TRUTH_CSV_HEADER

    rows = [TRUTH_CSV_HEADER, "1998-12-31T23:59:30.000Z,7000000,0,0,0,7500,0",
            "1998-12-31T23:59:60.000Z,7000000,7500,0,0,7500,0",
            "1999-01-01T00:00:30.000Z,7000000,450000,0,0,7500,0"]
    (tmp_path / "truth.csv").write_text("\n".join(rows) + "\n")
    t = TruthTable.from_csv(tmp_path / "truth.csv")
    assert len(t) == 2 and t.t_ms[1] - t.t_ms[0] == 60_000  # POSIX: the leap second does not count

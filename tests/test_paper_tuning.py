"""Where the process noise of the Table 2–4 scenario files comes from.

Case E models gravity with JGM3 to degree and order 4; the truth flies EGM96 70×70 (SPEC §2).  The files set
σ_w (``process_noise_acc_m_s2``, one σ per axis) to the per-axis RMS of the acceleration the filter leaves
out, EGM96 70×70 − JGM3 4×4, over a sphere at the row's altitude.  This test recomputes that number from the
vendored coefficients and holds every file to it, so the choice stays traceable (the paper's own 1e-5 is
what ``hil paper`` runs beside them).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.physics.constants import WGS84_A_M
from hil.physics.gravity import acceleration_itrf_m_s2, load_gravity_field
from hil.scenario import load_scenario

SCEN = Path(__file__).resolve().parents[1] / "scenarios" / "paper"


def unmodelled_gravity_rms_m_s2(altitude_km: float, n_points: int = 4000, seed: int = 0) -> float:
    """Per-axis RMS of EGM96 70×70 − JGM3 4×4 (ITRF, m/s²) over points spread uniformly on the sphere of
    radius a_WGS84 + h.  4000 points: the sampling error of the RMS is ≈ 1 %."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n_points, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    r = u * (WGS84_A_M + altitude_km * 1e3)
    d = (acceleration_itrf_m_s2(r, load_gravity_field("EGM96"), 70, 70)
         - acceleration_itrf_m_s2(r, load_gravity_field("JGM3"), 4, 4))
    return float(np.sqrt(np.mean(d ** 2)))


ROWS = ([f"table2-{a}km" for a in (400, 600, 800, 1000, 1500)] + [f"table3-i{i}" for i in (0, 30, 60, 90)]
        + [f"table4-{n}" for n in ("noise10", "noise50", "noise100", "bias50-est", "bias50-noest")])


@pytest.mark.parametrize("rid", ROWS)
def test_process_noise_is_the_rms_of_the_unmodelled_gravity(rid: str) -> None:
    sc = load_scenario(SCEN / f"{rid}.toml")
    want = unmodelled_gravity_rms_m_s2(sc.orbit.perigee_altitude_km)
    # the files carry two significant digits; 3 % covers the rounding and the 1 % sampling error
    assert sc.filter.process_noise_acc_m_s2 == pytest.approx(want, rel=0.03), (rid, want)


def test_unmodelled_gravity_shrinks_with_altitude_and_dwarfs_the_papers_sigma() -> None:
    """High-degree terms fall off like (R/r)^(n+2): the RMS must fall with height, and at every Table 2
    altitude it is larger than the paper's σ_w = 1e-5 m/s² (which is why the paper's value made P smug)."""
    alts = (400.0, 600.0, 800.0, 1000.0, 1500.0)
    rms = [unmodelled_gravity_rms_m_s2(a, n_points=1500) for a in alts]
    assert all(a > b for a, b in zip(rms, rms[1:], strict=False))
    assert min(rms) > 1e-5

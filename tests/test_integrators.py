"""Integrators: RK4 order, DOP853 accuracy and failure, and a 6 h 20×20 JGM3 orbit against brahe.

The brahe comparison isolates *our spherical harmonics + our integrator* against *brahe's spherical
harmonics + brahe's integrator*, everything else made identical:
- the same coefficients, GM and R (our parsed JGM3 written to a .gfc file and loaded into brahe; brahe's
  packaged JGM3 has another C̄20),
- the same frames: brahe propagates in GCRF and rotates to ITRF with its full IAU 2006/2000A model
  (``FrameTransformationModel.FULL_EARTH_ROTATION``) under a zero static EOP provider; our force
  function calls that same ``brahe.rotation_eci_to_ecef(epoch + t)`` and applies Mᵀ a_ITRF(M r),
- gravity only (no drag, SRP, third bodies, relativity, tides), same initial GCRF state and epoch.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import brahe
import numpy as np
import pytest
from _gfc import write_gfc

from hil.errors import EstimationError
from hil.physics.gravity import acceleration_itrf_m_s2, load_gravity_field
from hil.physics.integrators import dop853_propagate, rk4_propagate, rk4_step

#: brahe's stubs declare enum members as methods and lack Epoch + float; use it untyped.
bh: Any = brahe

GM_M3_S2 = 3.986004415e14
A_M = 7.0e6
ECC = 0.1
PERIOD_S = 2.0 * math.pi * math.sqrt(A_M**3 / GM_M3_S2)


def two_body(_t_s: float, x: np.ndarray) -> np.ndarray:
    """ẋ for x = [r m, v m/s], (6,) or (N, 6)."""
    r = x[..., :3]
    rn = np.linalg.norm(r, axis=-1, keepdims=True)
    return np.concatenate([x[..., 3:], -GM_M3_S2 * r / rn**3], axis=-1)


def kepler_state(t_s: float | np.ndarray, m0_rad: float = 0.0) -> np.ndarray:
    """Analytic two-body state in the orbital plane rotated by fixed angles: (6,) or (K, 6)."""
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    n = 2.0 * math.pi / PERIOD_S
    mean = m0_rad + n * t
    ecc_anom = mean.copy()
    for _ in range(30):
        ecc_anom -= (ecc_anom - ECC * np.sin(ecc_anom) - mean) / (1.0 - ECC * np.cos(ecc_anom))
    b = A_M * math.sqrt(1.0 - ECC**2)
    edot = n / (1.0 - ECC * np.cos(ecc_anom))
    p = np.stack([A_M * (np.cos(ecc_anom) - ECC), b * np.sin(ecc_anom), 0 * t], axis=-1)
    v = np.stack([-A_M * np.sin(ecc_anom) * edot, b * np.cos(ecc_anom) * edot, 0 * t], axis=-1)
    inc, raan = math.radians(51.6), math.radians(40.0)
    rot = (np.array([[math.cos(raan), -math.sin(raan), 0], [math.sin(raan), math.cos(raan), 0], [0, 0, 1]])
           @ np.array([[1, 0, 0], [0, math.cos(inc), -math.sin(inc)], [0, math.sin(inc), math.cos(inc)]]))
    x = np.concatenate([p @ rot.T, v @ rot.T], axis=-1)
    return x[0] if np.ndim(t_s) == 0 else x


def energy(x: np.ndarray) -> np.ndarray:
    return np.asarray(0.5 * np.sum(x[..., 3:] ** 2, axis=-1) - GM_M3_S2 / np.linalg.norm(x[..., :3], axis=-1))


def test_rk4_step_on_linear_ode_matches_taylor_to_fourth_order() -> None:
    # ẋ = λx: one RK4 step is exactly the 4th-order Taylor polynomial of exp(λh).
    lam, h = -0.7, 0.3
    x1 = rk4_step(lambda _t, x: lam * x, 0.0, np.array([1.0, 2.0]), h)
    z = lam * h
    np.testing.assert_allclose(x1, np.array([1.0, 2.0]) * (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24),
                               rtol=4e-16)


def test_rk4_converges_with_order_four_on_kepler_orbit() -> None:
    """One period of an e = 0.1 orbit; error against the analytic solution for 400, 800, 1600 steps
    (errors ~7 cm … 0.3 mm: asymptotic, yet far above rounding, ~1e-6 m)."""
    x0 = kepler_state(0.0)
    truth = kepler_state(PERIOD_S)
    errs = [np.linalg.norm(rk4_propagate(two_body, 0.0, x0, PERIOD_S, PERIOD_S / n)[:3] - truth[:3])
            for n in (400, 800, 1600)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    # global error C h⁴ (1 + O(h)): ratio 2⁴ = 16 up to the next-order term (a 3rd-order method gives 8)
    assert all(15.0 < q < 17.5 for q in ratios), (errs, ratios)


def test_rk4_is_vectorised_over_states() -> None:
    x0 = np.stack([kepler_state(0.0, m0) for m0 in (0.0, 1.0, 2.5)])
    batch = rk4_propagate(two_body, 0.0, x0, 1000.0, 30.0)
    assert batch.shape == (3, 6)
    for k in range(3):
        single = rk4_propagate(two_body, 0.0, x0[k], 1000.0, 30.0)
        assert single.shape == (6,)
        np.testing.assert_allclose(batch[k], single, rtol=1e-14, atol=1e-9)
    np.testing.assert_array_equal(rk4_propagate(two_body, 5.0, x0, 5.0, 30.0), x0)
    back = rk4_propagate(two_body, 1000.0, batch, 0.0, 30.0)
    np.testing.assert_allclose(back[:, :3], x0[:, :3], atol=1e-3)  # RK4 at 30 s: mm-level
    with pytest.raises(ValueError):
        rk4_propagate(two_body, 0.0, x0, 10.0, 0.0)


def test_dop853_conserves_energy_and_follows_kepler() -> None:
    """Ten periods.  rtol 1e-12 per step over ~10³ steps bounds the relative energy error by ~1e-9 and
    the position error by ~1e-9 · a · 2π · 10 orbits ≈ 0.5 m (along-track growth); both asserted."""
    t = np.linspace(0.0, 10.0 * PERIOD_S, 41)
    x = dop853_propagate(two_body, 0.0, kepler_state(0.0), t)
    assert x.shape == (41, 6)
    e0 = energy(kepler_state(0.0))
    assert np.abs(energy(x) / e0 - 1.0).max() < 1e-9
    assert np.linalg.norm(x[:, :3] - kepler_state(t)[:, :3], axis=1).max() < 0.5


def test_dop853_failure_raises_estimation_error() -> None:
    def blows_up(t_s: float, x: np.ndarray) -> np.ndarray:
        return two_body(t_s, x) if t_s < 100.0 else np.full(6, np.nan)

    with pytest.raises(EstimationError, match="DOP853"):
        dop853_propagate(blows_up, 0.0, kepler_state(0.0), np.array([50.0, 500.0]))
    with pytest.raises(ValueError):
        dop853_propagate(two_body, 0.0, kepler_state(0.0), np.array([500.0, 50.0]))




def test_20x20_jgm3_six_hours_agrees_with_brahe(tmp_path: Path) -> None:
    """Acceptance criterion: ≤ 20 m after 6 h.  Both sides integrate to ~1e-12 relative, so the
    physics bound is far tighter (mm); we also assert 1 cm to catch a subtly wrong harmonic term (a
    4×4 field instead of 20×20 gives kilometres)."""
    jgm3 = load_gravity_field("JGM3")
    gfc = write_gfc(jgm3, tmp_path / "jgm3.gfc")
    # brahe's global EOP: zero static values (offline, and nothing but the rotation model remains)
    bh.set_global_eop_provider_from_static_provider(bh.StaticEOPProvider.from_zero())
    epoch = bh.Epoch.from_datetime(2024, 1, 1, 0, 0, 0.0, 0.0, bh.TimeSystem.UTC)
    x0 = np.asarray(bh.state_koe_to_eci(np.array([bh.R_EARTH + 500e3, 0.001, 97.4, 15.0, 30.0, 45.0]),
                                        bh.AngleFormat.DEGREES))
    model = bh.GravityModelType.from_file(str(gfc))
    force = bh.ForceModelConfig(gravity=bh.GravityConfiguration(degree=20, order=20, model_type=model),
                                frame_transform=bh.FrameTransformationModel.FULL_EARTH_ROTATION)
    prop = bh.NumericalOrbitPropagator(epoch, x0, bh.NumericalPropagationConfig.high_precision(), force, None)
    t_end_s = 6 * 3600.0
    prop.propagate_to(epoch + t_end_s)
    x_brahe = np.asarray(prop.current_state())

    def gravity_only(degree: int, order: int) -> Any:
        def f(t_s: float, x: np.ndarray) -> np.ndarray:
            m_gcrf_to_itrf = np.asarray(bh.rotation_eci_to_ecef(epoch + t_s))
            a = m_gcrf_to_itrf.T @ acceleration_itrf_m_s2(m_gcrf_to_itrf @ x[:3], jgm3, degree, order)
            return np.concatenate([x[3:], a])
        return f

    x_ours = dop853_propagate(gravity_only(20, 20), 0.0, x0, np.array([t_end_s]), rtol=1e-13, atol=1e-7)[-1]
    dr_m = float(np.linalg.norm(x_ours[:3] - x_brahe[:3]))
    assert dr_m <= 20.0
    assert dr_m <= 0.01, dr_m
    # the comparison is sensitive: 4×4 instead of 20×20 is kilometres away
    x_44 = dop853_propagate(gravity_only(4, 4), 0.0, x0, np.array([t_end_s]))[-1]
    assert np.linalg.norm(x_44[:3] - x_brahe[:3]) > 100.0

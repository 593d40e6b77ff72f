"""The filter's tuning, derived from its own models and the orbit when the scenario does not set it.

A scenario's ``[filter]`` may give only ``type``, ``dynamics``, ``field_model``, ``estimate_bias``, the
initial error and ``measurement_noise_nT``.  Every tuning key it leaves out is filled here by
:func:`resolve_filter_spec`, from one of two presets (``filter.tuning``):

``"derived"`` (the default) — values that follow from the models:

* **Process noise per RSW axis** (``process_noise_acc_rsw_m_s2``): what the filter's dynamics leave out.
  The filter flies the JGM3 field truncated to its case's degree and order; the terms it drops are in the
  same file, so their size at the orbit is known without looking at any truth model.  With fully
  normalised coefficients the mean square over a sphere of radius r of the acceleration of degree n is
  ``(GM/r²)² (R/r)^{2n} σ_n² (n+1)(2n+1)``, σ_n² = Σ_m (C̄²+S̄²) over the dropped terms; of that
  ``(n+1)²`` is radial and ``n(n+1)`` horizontal (:func:`omitted_gravity_rms_m_s2`).  The noise is then
  ``[2 σ_axis, σ_S, σ_axis]``: cross-track the per-axis RMS; along-track σ_S, the RMS of the along-track
  part *averaged over each revolution* (:func:`revolution_mean_along_track_rms_m_s2`; the semi-major axis,
  hence the along-track drift, integrates a_S, and what changes within a revolution cancels); radial
  twice the per-axis RMS, because the eccentricity integrates the coherent once-per-revolution part that a
  white sequence of the RMS size under-represents.  These are per prediction interval (the acceleration
  is held constant over it, :mod:`hil.estimation.orbit_process`) and were established at a 30 s interval;
  at another interval Δt they are scaled by √(30 s / Δt) so that the power spectral density σ²Δt — the
  rate at which the covariance grows — does not depend on the cadence.  The orbit's perigee altitude is
  used (the larger omission of an eccentric orbit).
* **P₀** from the initial error: σ_pos per axis = |δr| (so the error is inside 1σ along its own
  direction), at least 1 km; σ_vel = max(|δv|, n|δr|, 1 m/s), n the mean motion (a position error of an
  orbit comes with a velocity error of that size).
* **B***: B*₀ = C_D·A/m of ``[spacecraft]``, σ_B* = 0.3 B*₀ (the scatter of Harris–Priester against
  observed densities).
* **κ = 0** (positive sigma-point weights; the paper's 3 − L gives a negative centre weight).
* **Acquisition** by batch least squares (:mod:`hil.estimation.batch`) over the first two revolutions,
  handed over to the UKF; the **lock monitor** on (:mod:`hil.estimation.lock`); the innovation gate
  (NIS 25) armed only while tracking.
* **The field model's error** (``field_model_error``, :attr:`~hil.scenario.FilterSpec.field_model_error_on`):
  estimated corrections to the Gauss coefficients of degrees 1–4, a state for the rotation of the
  degrees above and their equivalent white noise, sized by the field model's error model at the epoch
  (:mod:`hil.geomag.model_error`; built by :func:`hil.estimation.setup.field_error`,
  docs/field-model-error.md).

``"paper"`` — the literal tuning of the paper (§III): P₀ 30 km / 30 m/s / 0.001, B*₀ 0.04, isotropic
σ_w = 1e-5 m/s², κ = 3 − L, the gate at NIS 25 always, no acquisition mode (``acquisition = true``
then means the UKF's own acquisition mode, ``acquisition_method = "ukf"``), no lock monitor, no
field-model error.

Keys the scenario sets always win.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.physics.constants import OMEGA_EARTH_RAD_S, WGS84_A_M
from hil.physics.gravity import acceleration_itrf_m_s2, load_gravity_field
from hil.physics.orbits import rsw_matrix

__all__ = ["PAPER_TUNING", "REFERENCE_INTERVAL_S", "derived_tuning", "omitted_gravity_rms_m_s2",
           "orbit_period_s", "resolve_filter_spec", "revolution_mean_along_track_rms_m_s2"]

FloatArray = NDArray[np.float64]

#: The sample interval at which the per-interval process noise of the derived preset was established, s.
REFERENCE_INTERVAL_S = 30.0
#: The gravity file whose dropped terms are the filter's unmodelled acceleration.
_FILTER_GRAVITY = "JGM3"

#: The paper's literal values (``filter.tuning = "paper"``): the project's defaults before derivation.
PAPER_TUNING: dict[str, Any] = {
    "sigma_position_km": 30.0, "sigma_velocity_m_s": 30.0, "sigma_bstar": 0.001, "bstar0": 0.04,
    "process_noise_acc_m_s2": 1e-5, "kappa": "3-L", "gate_nis": 25.0, "acquisition": False,
    "acquisition_method": "ukf", "lock_monitor": False,
}


def omitted_gravity_rms_m_s2(radius_m: float, degree: int, order: int, model: str = _FILTER_GRAVITY
                             ) -> tuple[float, float, float]:
    """RMS over the sphere of radius ``radius_m`` of the gravitational acceleration of the terms of
    ``model`` that a truncation to ``degree`` × ``order`` drops, m/s²: ``(per axis, radial, per
    horizontal axis)`` (module docstring for the degree-variance formula)."""
    g = load_gravity_field(model)
    ratio = g.radius_m / radius_m
    scale = (g.gm_m3_s2 / radius_m**2) ** 2
    total = radial = 0.0
    for n in range(2, g.max_degree + 1):
        m = np.arange(n + 1)
        dropped = ~((n <= degree) & (m <= order))
        s2 = float(np.sum((g.c[n, : n + 1] ** 2 + g.s[n, : n + 1] ** 2)[dropped]))
        f = scale * ratio ** (2 * n) * s2
        total += (n + 1) * (2 * n + 1) * f
        radial += (n + 1) ** 2 * f
    return math.sqrt(total / 3.0), math.sqrt(radial), math.sqrt((total - radial) / 2.0)


@functools.lru_cache(maxsize=256)
def revolution_mean_along_track_rms_m_s2(radius_m: float, inclination_deg: float, degree: int, order: int,
                                         model: str = _FILTER_GRAVITY, days: float = 3.0,
                                         dt_s: float = 30.0) -> float:
    """RMS over revolutions of the along-track component of the dropped gravity (``model`` minus its
    ``degree`` × ``order`` truncation), averaged over each revolution, m/s², on the circular orbit of
    ``radius_m`` and ``inclination_deg`` (node on the Greenwich meridian at t = 0, the Earth turning
    under it), sampled every ``dt_s`` for ``days``.  Cached (arguments are rounded by the caller)."""
    g = load_gravity_field(model)
    n_mot = math.sqrt(g.gm_m3_s2 / radius_m**3)
    per_rev = max(int(round(2.0 * math.pi / n_mot / dt_s)), 1)
    t = np.arange(int(days * 86400.0 / dt_s)) * dt_s
    inc, u = math.radians(inclination_deg), n_mot * t
    r = radius_m * np.stack([np.cos(u), np.sin(u) * math.cos(inc), np.sin(u) * math.sin(inc)], axis=1)
    v = radius_m * n_mot * np.stack([-np.sin(u), np.cos(u) * math.cos(inc), np.cos(u) * math.sin(inc)],
                                    axis=1)
    th = OMEGA_EARTH_RAD_S * t
    c, s = np.cos(th), np.sin(th)
    r_itrf = np.stack([c * r[:, 0] + s * r[:, 1], -s * r[:, 0] + c * r[:, 1], r[:, 2]], axis=1)
    d = acceleration_itrf_m_s2(r_itrf, g) - acceleration_itrf_m_s2(r_itrf, g, degree, order)
    d_j2000 = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    along = np.einsum("nj,nj->n", rsw_matrix(r, v)[:, 1, :], d_j2000)
    n_rev = max(along.size // per_rev, 1)
    means = along[: n_rev * per_rev].reshape(n_rev, -1).mean(axis=1)
    return float(np.sqrt(np.mean(means**2)))


def orbit_period_s(semi_major_axis_m: float, gm_m3_s2: float | None = None) -> float:
    """Keplerian period 2π √(a³/GM), s (GM of the filter's gravity file by default)."""
    gm = load_gravity_field(_FILTER_GRAVITY).gm_m3_s2 if gm_m3_s2 is None else gm_m3_s2
    return 2.0 * math.pi * math.sqrt(semi_major_axis_m**3 / gm)


def derived_tuning(scenario: Any) -> dict[str, Any]:
    """The ``"derived"`` preset's value of every derivable ``[filter]`` key for ``scenario`` (module
    docstring).  Pure: reads the orbit, the spacecraft, the cadence and ``[filter]``'s model keys."""
    f = scenario.filter
    o = scenario.orbit
    deg, order = f.resolved_gravity_degree, f.resolved_gravity_order
    r_p = o.semi_major_axis_m * (1.0 - o.eccentricity_value)
    r_p = max(r_p, WGS84_A_M + 100e3)
    axis, _radial, _horiz = omitted_gravity_rms_m_s2(r_p, deg, order)
    along = revolution_mean_along_track_rms_m_s2(round(r_p, -3), round(float(o.inclination_deg), 1), deg,
                                                 order)
    scale = math.sqrt(REFERENCE_INTERVAL_S / float(scenario.sample_interval_s))
    gm = load_gravity_field(_FILTER_GRAVITY).gm_m3_s2
    n_mot = math.sqrt(gm / o.semi_major_axis_m**3)
    dr_m = float(np.linalg.norm(f.initial_position_error_km)) * 1e3
    dv = float(np.linalg.norm(f.initial_velocity_error_m_s))
    sc = scenario.spacecraft
    bstar0 = sc.cd * sc.area_to_mass_m2_kg
    out: dict[str, Any] = {
        "sigma_position_km": max(dr_m, 1e3) / 1e3,
        "sigma_velocity_m_s": max(dv, n_mot * dr_m, 1.0),
        "bstar0": bstar0,
        "sigma_bstar": max(0.3 * bstar0, 1e-4),
        "kappa": 0.0,
        "gate_nis": 25.0,
        "acquisition": True,
        "acquisition_method": "batch",
        "lock_monitor": True,
    }
    if f.process_noise_acc_m_s2 is None:  # an explicit isotropic σ_w keeps the isotropic form
        out["process_noise_acc_rsw_m_s2"] = (2.0 * axis * scale, along * scale, axis * scale)
    return out


def resolve_filter_spec(scenario: Any) -> Any:
    """``scenario.filter`` with every unset tuning key filled from its preset (``filter.tuning``).

    Returns a :class:`~hil.scenario.FilterSpec` (validated again by its constructor) in which no tuning
    key is ``None``; the keys the scenario set are untouched.
    """
    f = scenario.filter
    preset = dict(PAPER_TUNING) if f.tuning == "paper" else derived_tuning(scenario)
    fill = {k: v for k, v in preset.items() if getattr(f, k, None) is None}
    if f.process_noise_acc_m_s2 is None and "process_noise_acc_m_s2" not in fill:
        fill["process_noise_acc_m_s2"] = 0.0  # unused: the RSW form (set or derived) replaces it
    return replace(f, **fill)

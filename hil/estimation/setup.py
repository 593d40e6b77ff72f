"""Build the orbit filter of a scenario: time context, models, initial state, UKF or EKF.

:func:`build_filter` reads only what the filter may know (docs/design.md, docs/guide/scenarios.md): the
epoch, ``[orbit]`` (the
*nominal* elements), ``[spacecraft]`` (C_D, A/m, C_R: the nominal spacecraft properties the filter's
force model uses) and ``[filter]``.  It never reads ``[truth]`` or ``[sensor]``.

Choices made here (each documented where it is made):

* **Time context** — ``filter.eop = "paper"``: :data:`hil.physics.time.PAPER_EOP_2000` (UT1−UTC =
  0.355491 s, TAI−UTC = 32 s, x_p = 0.04328″, y_p = 0.37783″, the paper's constants, right near
  2000-01-01).  ``"iers"``: the IERS EOP 20 C04 values (``astropy-iers-data``) *at the epoch*, held
  constant over the arc as the paper holds its EOP constant, with leap seconds from ERFA's table (so
  POSIX time tags map to the right TT across a leap second; UT1−UTC is then constant across it too,
  i.e. UT1 steps by 1 s there — only arcs that cross a leap second see it).
* **Time origin** — the filter's ``t_s`` is TT seconds since the scenario epoch on this timescale; a
  sample's POSIX UTC time tag maps to it by ``timescale.from_unix_utc(t).seconds_since(epoch)``
  (:meth:`FilterBundle.t_s_from_unix`).
* **Forces** — :func:`hil.physics.forces.paper_case` with the case's (or the overridden) gravity
  truncation, ``cd``, ``area_to_mass_m2_kg``, ``cr`` of ``[spacecraft]``.  Case A's fixed B* is
  ``filter.case_a_bstar_m2_kg`` = ``bstar0 · (1 + case_a_bstar_error)`` (the scenario's documented
  rule), set on the force model after ``paper_case``.
* **Initial state** — ``kepler_to_cartesian`` of ``[orbit]`` with the filter gravity model's GM
  (JGM3), plus ``initial_position_error_km`` (km → m) and ``initial_velocity_error_m_s`` (J2000);
  B*₀ = ``bstar0``; biases 0.  P₀ = diag(σ_pos² I₃, σ_vel² I₃, σ_B*², σ_bias² I, σ_c² I).
* **Gate** — ``GateConfig(threshold=gate_nis, warmup_updates=gate_warmup_updates)``; ``gate_nis =
  inf`` disables the gate.  ``step_window`` > 0 adds a
  :class:`~hil.estimation.gating.StepDetector` (``step_threshold_sigma``, ``step_release_sigma``,
  ``step_max_hold``) behind it; the pipeline arms it only outside acquisition.
* **Ring current** (``estimate_external_field``) — one state e (nT), mean 0, P₀ = σ_e²
  (``external_field_sigma_nT``), Gauss–Markov with τ = ``external_field_tau_h``; its field is the
  external axial dipole plus the induced part Q = ``external_field_induction`` along the dipole axis of
  the filter's own field model at the epoch (:mod:`hil.geomag.external`).
* **Consider parameters** (``consider_field_degree`` 1 or 2) — corrections to the filter field's
  degree-1(–2) Gauss coefficients, appended to the state with mean 0 and P₀ = σ_c² I
  (``consider_field_sigma_nT``; σ = 1e-6 nT until the pipeline switches them on after
  ``consider_field_start_h`` and the end of acquisition), constant, and never updated
  (``filter.consider``: a Schmidt filter);
  the measurement models add their field (:mod:`hil.estimation.field_measurement`).  They widen the
  covariance by what a field-model error of that size can do to the orbit (docs/guide/scenarios.md).
* **State constraint** — the posterior mean's B* is clipped to ``bstar_bounds`` (the force already
  clips B* per sigma point, :mod:`hil.estimation.orbit_process`).

Acquisition mode (``filter.acquisition*``: κ while acquiring, underweighting, the exit rule) is the
pipeline's business: the filter returned here starts with the scenario's α, β, κ and no
underweighting; :attr:`FilterBundle.acquisition_kappa` etc. are passed through for it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import ConfigError
from hil.estimation.compiled import IMPLEMENTATIONS, CompiledEKF, CompiledUKF
from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.field_measurement import (
    FieldMeasurementModel,
    ScalarBiasFieldModel,
    ScalarFieldModel,
    VectorFieldModel,
)
from hil.estimation.gating import GateConfig, StepConfig, StepDetector
from hil.estimation.orbit_process import EnvironmentCache, OrbitProcessModel
from hil.estimation.state_layout import StateLayout
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter
from hil.geomag.external import dipole_axis_itrf
from hil.geomag.igrf import IGRFModel
from hil.geomag.model_error import rotation_derivative
from hil.geomag.shc import load_generation
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M
from hil.physics.forces import Environment, ForceModel, paper_case
from hil.physics.orbits import kepler_to_cartesian
from hil.physics.time import IERSEOP, PAPER_EOP_2000, ConstantEOP, Time, Timescale
from hil.scenario import FilterSpec, Scenario

__all__ = ["CONSIDER_FALLBACK_SIGMA_NT", "CONSIDER_OFF_SIGMA_NT", "FieldError", "FilterBundle",
           "attitude_sigma_nT", "bstar_clamp", "build_filter", "consider_initial_sigma_nT", "field_error",
           "filter_timescale"]

FloatArray = NDArray[np.float64]


#: σ of the consider parameters before they are switched on (``consider_field_start_h`` > 0), nT: small
#: enough to have no effect, large enough for P to stay positive definite.
CONSIDER_OFF_SIGMA_NT = 1e-6


#: a-priori σ of the consider parameters when neither the scenario nor the field error model gives one, nT.
CONSIDER_FALLBACK_SIGMA_NT = 3.0


@dataclass(frozen=True)
class FieldError:
    """What the filter assumes about its own field model's error (:mod:`hil.geomag.model_error`).

    ``consider_sigma_nT`` (n_consider,): a-priori σ of each consider parameter, nT; ``residual_nT``: 1σ
    added in quadrature to the sensor noise for the degrees left out of the consider parameters, as the
    equivalent white noise of their along-track correlated error
    (:func:`~hil.geomag.model_error.equivalent_white_sigma_nT`), nT; ``residual_sample_nT``: the same
    error's 1σ in one sample (what a consistency test of single innovations must expect), nT;
    ``consider_magnitude_nT``: 1σ of |B| from the consider parameters' degrees (what a filter without
    them, such as the acquisition batch, must add to its noise), nT."""

    consider_sigma_nT: FloatArray
    residual_nT: float
    residual_sample_nT: float
    consider_magnitude_nT: float

    @property
    def inflation_nT2(self) -> float:
        """What the equivalent white noise adds to the one-sample variance, nT² (≥ 0)."""
        return max(self.residual_nT**2 - self.residual_sample_nT**2, 0.0)


def field_error(f: FilterSpec, decimal_year: float, radius_m: float, inclination_deg: float,
                period_s: float = 5400.0, sample_interval_s: float = 30.0) -> FieldError:
    """The field error the filter flies with (``field_model_error``, ``consider_field_*``,
    ``field_error_residual_nT``; explicit keys win): σ per consider parameter and the |B| residual of
    the other degrees at a circular orbit of ``radius_m``, ``inclination_deg`` and ``period_s``, sampled
    every ``sample_interval_s``.  An explicit ``field_error_residual_nT`` is taken as the white noise
    to add (no correlation factor)."""
    from hil.geomag.model_error import (
        NMAX,
        coefficient_sigma_nT,
        equivalent_white_sigma_nT,
        magnitude_sigma_nT,
        rotation_sigma_rad,
    )

    deg = f.resolved_consider_degree
    on = f.field_model_error_on
    s = coefficient_sigma_nT(f.field_model, decimal_year) if on else np.zeros(NMAX + 1)
    per_degree = np.array(s)
    if f.consider_field_sigma_nT is not None:
        per_degree[1 : deg + 1] = f.consider_field_sigma_nT
    elif not on:
        per_degree[1 : deg + 1] = CONSIDER_FALLBACK_SIGMA_NT
    consider = np.concatenate([np.full(2 * n + 1, per_degree[n]) for n in range(1, deg + 1)]) if deg \
        else np.zeros(0)
    rest = range(deg + 1, NMAX + 1)
    if f.field_error_residual_nT is not None:
        resid = sample = float(f.field_error_residual_nT)
    elif on:
        vec = f.resolved_measurement == "vector"
        sample = magnitude_sigma_nT(s, radius_m, inclination_deg, rest, vector=vec)
        resid = equivalent_white_sigma_nT(s, radius_m, inclination_deg, rest, period_s, sample_interval_s,
                                          vector=vec)
    else:
        resid = sample = 0.0
    low = magnitude_sigma_nT(per_degree, radius_m, inclination_deg, range(1, deg + 1)) if deg else 0.0
    if f.resolved_field_rotation:  # σ of the field rotation the degrees above ``deg`` hold, µrad
        g, h = load_generation(f.field_model).coefficients(decimal_year)
        s_rot = rotation_sigma_rad(g, h, s if on else np.full(NMAX + 1, CONSIDER_FALLBACK_SIGMA_NT), deg + 1)
        consider = np.append(consider, max(s_rot * 1e6, CONSIDER_OFF_SIGMA_NT))
    return FieldError(consider, resid, sample, low)


def attitude_sigma_nT(gh: tuple[FloatArray, FloatArray], radius_m: float, inclination_deg: float,
                      attitude_noise_deg: float) -> float:
    """1σ per component of the vector measurement's error from an attitude knowledge error of
    ``attitude_noise_deg`` (1σ per axis), nT: a rotation δθ ~ N(0, σ² I₃) moves B by δθ × B, of variance
    (2/3) |B|² σ² per component, with |B|² the dipole's mean over a circular orbit of ``radius_m`` and
    ``inclination_deg``, B₀² (a/r)⁶ (1 + 1.5 sin² i) (B₀ from the filter model's degree 1, ``gh``)."""
    g, h = gh
    b0_sq = float(g[1, 0] ** 2 + g[1, 1] ** 2 + h[1, 1] ** 2)
    ratio = IGRF_REFERENCE_RADIUS_M / float(radius_m)
    b_sq = b0_sq * ratio**6 * (1.0 + 1.5 * math.sin(math.radians(inclination_deg)) ** 2)
    return math.sqrt(2.0 / 3.0 * b_sq) * math.radians(float(attitude_noise_deg))


def consider_initial_sigma_nT(f: FilterSpec, fe: FieldError) -> FloatArray:
    """P₀ σ of the consider parameters (n_consider,): the field error's if they are on from the start
    (:attr:`~hil.scenario.FilterSpec.consider_on_at_start`), else :data:`CONSIDER_OFF_SIGMA_NT` (the
    pipeline switches them on, :mod:`hil.pipeline`)."""
    if f.consider_on_at_start:
        return np.asarray(fe.consider_sigma_nT, dtype=np.float64)
    return np.full(f.n_consider, CONSIDER_OFF_SIGMA_NT)


def filter_timescale(eop: str, epoch_utc: str) -> Timescale:
    """The filter's time context: ``"paper"`` → PAPER_EOP_2000; ``"iers"`` → IERS values at the epoch."""
    if eop == "paper":
        return Timescale(PAPER_EOP_2000)
    if eop == "iers":
        table = IERSEOP.from_astropy_iers_data()
        mjd = float(np.asarray(Timescale(table).from_iso(epoch_utc).mjd_utc))
        dut1, xp, yp = table.at(mjd)
        return Timescale(ConstantEOP(float(dut1), float(xp), float(yp), tai_minus_utc_s=None))
    raise ConfigError(f"filter.eop = {eop!r}: allowed paper, iers", key="filter.eop")


def bstar_clamp(layout: StateLayout, bounds: tuple[float, float]) -> Callable[[FloatArray], FloatArray]:
    """State constraint ``f(x (n,)) -> (n,)`` clipping B* to ``bounds`` (identity without B*)."""
    i = layout.bstar
    lo, hi = float(bounds[0]), float(bounds[1])

    def constrain(x: FloatArray) -> FloatArray:
        if i is None or lo <= x[i] <= hi:
            return x
        y = np.array(x, dtype=float)
        y[i] = min(max(y[i], lo), hi)
        return y

    return constrain


@dataclass
class FilterBundle:
    """Everything :func:`build_filter` made.

    Attributes: ``scenario``; ``timescale`` and ``epoch`` (the filter's, t_s = 0 there);
    ``environment`` (analytic ephemerides) and ``env_cache`` (shared by the models); ``force``;
    ``igrf``; ``layout``; ``process``; ``measurement`` (bind the attitude per sample with
    ``measurement.for_sample(q)``); ``x0`` (n,), ``P0`` (n, n); ``filter`` (UKF or EKF, at t_s = 0);
    ``acquisition*``: the scenario's acquisition settings for the pipeline.
    """

    scenario: Scenario
    timescale: Timescale
    epoch: Time
    environment: Environment
    env_cache: EnvironmentCache
    force: ForceModel
    igrf: IGRFModel
    layout: StateLayout
    process: OrbitProcessModel
    measurement: FieldMeasurementModel
    x0: FloatArray
    P0: FloatArray
    filter: UnscentedKalmanFilter | ExtendedKalmanFilter
    acquisition: bool = False
    acquisition_kappa: float = 0.0
    acquisition_underweight: float = 1.0
    field_error: FieldError | None = None

    @property
    def t0_s(self) -> float:
        """Filter time of the initial state (the epoch): 0.0 s."""
        return 0.0

    def t_s_from_unix(self, t_unix_utc_s: ArrayLike) -> FloatArray:
        """Filter time (TT s since the epoch) of POSIX UTC tags: ``from_unix_utc(t).seconds_since(epoch)``."""
        t = self.timescale.from_unix_utc(t_unix_utc_s)
        return np.asarray(t.seconds_since(self.epoch), dtype=np.float64)

    def unix_from_t_s(self, t_s: ArrayLike) -> FloatArray:
        """Inverse of :meth:`t_s_from_unix` (POSIX UTC seconds)."""
        t = self.epoch.plus_seconds(np.asarray(t_s, dtype=np.float64))
        return np.asarray(t.unix_utc, dtype=np.float64)


def build_filter(scenario: Scenario, *, field_nmax: int | None = None,
                 implementation: str = "compiled") -> FilterBundle:
    """Construct the scenario's filter (module docstring for every choice).

    ``field_nmax``: degree of the filter's IGRF synthesis (default: the file's degree, 13; epochs whose
    model stops at degree 10 hold zeros above it).  ``implementation``: ``"compiled"`` (default: the
    step in numba kernels, :mod:`hil.estimation.compiled`) or ``"reference"`` (the numpy filters of
    :mod:`hil.estimation.ukf` and :mod:`hil.estimation.ekf`, which define the result).
    """
    from hil.estimation.tuning import resolve_filter_spec

    f = resolve_filter_spec(scenario)
    scenario = replace(scenario, filter=f)
    sc = scenario.spacecraft
    ts = filter_timescale(f.eop, scenario.epoch_utc)
    epoch = ts.from_iso(scenario.epoch_utc)
    env = Environment(epoch, third_body="analytic", orientation="interpolated")
    cache = EnvironmentCache(env)
    force = paper_case(f.dynamics, cd=sc.cd, area_to_mass_m2_kg=sc.area_to_mass_m2_kg, cr=sc.cr,
                       case_a_bstar_error=f.case_a_bstar_error, degree=f.resolved_gravity_degree,
                       order=f.resolved_gravity_order)
    if force.fixed_bstar_m2_kg is not None:
        force = replace(force, fixed_bstar_m2_kg=f.case_a_bstar_m2_kg)
    layout = StateLayout.for_filter(f.dynamics, f.estimate_bias, f.resolved_consider_degree,
                                    f.estimate_external_field, f.resolved_field_rotation)
    process = OrbitProcessModel(force, cache, layout, step_s=f.integrator_step_s,
                                sigma_acc_m_s2=f.process_noise_acc_m_s2,
                                sigma_acc_rsw_m_s2=f.process_noise_acc_rsw_m_s2,
                                sigma_bstar_rate=f.process_noise_bstar, sigma_bias_nT=f.process_noise_bias_nT,
                                bstar_bounds=f.bstar_bounds, external_sigma_nT=f.external_field_sigma_nT,
                                external_tau_s=f.external_field_tau_h * 3600.0)
    nmax = load_generation(f.field_model).nmax if field_nmax is None else field_nmax
    igrf = IGRFModel(f.field_model, nmax=nmax)
    measurement, fe = _measurement_model(scenario, igrf, cache, layout, epoch, force.gravity.gm_m3_s2)
    x0, P0 = _initial_state(scenario, layout, force.gravity.gm_m3_s2, fe)
    if implementation not in IMPLEMENTATIONS:
        raise ConfigError(f"filter implementation {implementation!r}: allowed {', '.join(IMPLEMENTATIONS)}")
    filt = _make_filter(f, process, measurement, layout, x0, P0, implementation == "compiled")
    return FilterBundle(scenario, ts, epoch, env, cache, force, igrf, layout, process, measurement, x0, P0,
                        filt, f.acquisition_on, f.acquisition_kappa, f.acquisition_underweight, fe)

def _measurement_model(scenario: Scenario, igrf: IGRFModel, cache: EnvironmentCache, layout: StateLayout,
                       epoch: Time, gm_m3_s2: float) -> tuple[FieldMeasurementModel, FieldError]:
    """The scenario's measurement model and the field model's error budget at its orbit.

    The measurement σ adds the sensor noise, the field error's residual (degrees the state leaves out)
    and, for the vector measurement, the attitude knowledge error, in quadrature."""
    from hil.estimation.tuning import orbit_period_s

    f: Any = scenario.filter
    kind = f.resolved_measurement
    meas_cls: type[FieldMeasurementModel] = {"scalar": ScalarFieldModel, "scalar_bias": ScalarBiasFieldModel,
                                             "vector": VectorFieldModel}[kind]
    axis = None
    if layout.n_external:  # the filter's own model's dipole axis at the epoch (hil.geomag.external)
        axis = dipole_axis_itrf(*igrf.coefficients(float(np.asarray(epoch.decimal_year_utc))))
    o = scenario.orbit
    year = float(np.asarray(epoch.decimal_year_utc))
    period = orbit_period_s(o.semi_major_axis_m, gm_m3_s2)
    fe = field_error(f, year, o.semi_major_axis_m, float(o.inclination_deg), period,
                     float(scenario.sample_interval_s))
    sigma_meas = math.hypot(f.measurement_noise_nT, fe.residual_nT)
    if kind == "vector":  # the attitude knowledge error turns the field by δθ: |B| δθ across it
        sigma_meas = math.hypot(sigma_meas, attitude_sigma_nT(igrf.coefficients(year), o.semi_major_axis_m,
                                                              float(o.inclination_deg),
                                                              scenario.sensor.attitude_noise_deg))
    rot = None
    if layout.n_rotation:  # the rotation of the degrees above the coefficient corrections, per µrad
        dg, dh = rotation_derivative(*igrf.coefficients(year), n_min=f.resolved_consider_degree + 1)
        rot = (dg * 1e-6, dh * 1e-6)
    measurement = meas_cls(igrf, cache, layout, sigma_meas, epoch=epoch, external_axis_itrf=axis,
                           external_induction=f.external_field_induction, rotation_coefficients=rot)
    return measurement, fe


def _initial_state(scenario: Scenario, layout: StateLayout, gm_m3_s2: float,
                   fe: FieldError) -> tuple[FloatArray, FloatArray]:
    """x0 (the orbit's J2000 state plus the initial error, B*₀, zeros) and the diagonal P0, from the
    scenario's resolved filter spec (every tuning key set)."""
    f: Any = scenario.filter
    o = scenario.orbit
    r0, v0 = kepler_to_cartesian(o.semi_major_axis_m, o.eccentricity_value, math.radians(o.inclination_deg),
                                 math.radians(o.raan_deg), math.radians(o.arg_perigee_deg),
                                 math.radians(o.true_anomaly_deg), gm_m3_s2)
    x0 = np.zeros(layout.n)
    x0[layout.r] = r0 + np.asarray(f.initial_position_error_km) * 1e3
    x0[layout.v] = v0 + np.asarray(f.initial_velocity_error_m_s)
    if layout.bstar is not None:
        x0[layout.bstar] = f.bstar0
    var = np.concatenate([np.full(3, (f.sigma_position_km * 1e3) ** 2), np.full(3, f.sigma_velocity_m_s**2),
                          np.full(int(layout.has_bstar), f.sigma_bstar**2),
                          np.full(layout.n_bias, f.sigma_bias_nT**2),
                          np.full(layout.n_external, f.external_field_sigma_nT**2),
                          consider_initial_sigma_nT(f, fe) ** 2])
    return x0, np.diag(var)


def _make_filter(f: Any, process: OrbitProcessModel, measurement: FieldMeasurementModel, layout: StateLayout,
                 x0: FloatArray, P0: FloatArray,
                 compiled: bool) -> UnscentedKalmanFilter | ExtendedKalmanFilter:
    """The UKF or EKF (compiled or reference) with its gate, B* clamp, consider set and step detector;
    ``f`` the resolved filter spec (every tuning key set)."""
    gate = (GateConfig(enabled=False, warmup_updates=f.gate_warmup_updates) if math.isinf(f.gate_nis)
            else GateConfig(threshold=f.gate_nis, warmup_updates=f.gate_warmup_updates))
    state = FilterState(0.0, x0, P0)
    constraint = bstar_clamp(layout, f.bstar_bounds)
    filt: UnscentedKalmanFilter | ExtendedKalmanFilter
    if f.type == "ukf":
        ukf_cls = CompiledUKF if compiled else UnscentedKalmanFilter
        filt = ukf_cls(process, measurement, state, alpha=f.alpha, beta=f.beta, kappa=f.kappa, gate=gate,
                       state_constraint=constraint)
    else:
        ekf_cls = CompiledEKF if compiled else ExtendedKalmanFilter
        filt = ekf_cls(process, measurement, state, gate=gate, state_constraint=constraint)
    if layout.n_field and f.resolved_field_correction == "consider":
        filt.consider = layout.consider
    if f.step_window:
        filt.step_detector = StepDetector(StepConfig(
            window=f.step_window, threshold_sigma=f.step_threshold_sigma, release_sigma=f.step_release_sigma,
            max_hold=f.step_max_hold))
    return filt


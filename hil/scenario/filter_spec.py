"""``[filter]``: the estimator's model and tuning (:class:`FilterSpec`), and the size of its state.

The keys that belong together sit in sub-tables of ``[filter]`` (:data:`FILTER_SUBTABLES`):
``[filter.acquisition]``, ``[filter.lock]``, ``[filter.field_error]``, ``[filter.external_field]`` and
``[filter.step_detector]``; the attribute names of :class:`FilterSpec` are the same whatever the
table (``acquisition_arc_h`` is ``arc_h`` in ``[filter.acquisition]``).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from hil.errors import ConfigError
from hil.scenario.constants import (
    DEFAULT_GRAVITY_BY_CASE,
    DERIVED_CORRECTION_DEGREE,
    DERIVED_CORRECTION_DEGREE_VECTOR,
    DYNAMICS_CASES,
    FIELD_MODELS,
    GRAVITY_MODELS,
    KAPPA_3_MINUS_L,
    N_BIAS,
)
from hil.scenario.schema import boolean, choice, dotted_key, integer, kappa, number, show, validate, vector

__all__ = ["FilterSpec", "FILTER_SUBTABLES", "state_dimensions"]

#: The sub-tables of ``[filter]``, in the order the writer puts them, and what each holds.
FILTER_SUBTABLES: dict[str, str] = {
    "acquisition": "Acquisition mode, for a large initial error (docs/guide/scenarios.md#acquisition-mode): "
                   "a batch fit handed over to the UKF, or the UKF's own mode.",
    "lock": "The windowed NIS lock monitor (hil.estimation.lock): declares loss of lock and re-acquires.",
    "field_error": "The field model's own error (hil.geomag.model_error, docs/field-model-error.md): "
                   "corrections to the filter field's Gauss coefficients, the field rotation, and the "
                   "|B| error of the degrees above them.",
    "external_field": "The ring-current state e, nT: an external axial dipole plus its induced part "
                      "(hil.geomag.external), first-order Gauss–Markov.",
    "step_detector": "The persistent-step detector (hil.estimation.gating): rejects the samples of a jump "
                     "that the per-sample NIS gate lets through; never armed during acquisition.",
}

_ACQ, _LOCK, _FE, _EXT, _STEP = FILTER_SUBTABLES


def state_dimensions(*, has_bstar: bool, n_bias: int, n_external: int, n_field: int) -> tuple[int, int]:
    """``(n, q)`` of the filter: the state ``n = 6 (r, v) + [B*] + n_bias + n_external + n_field`` and
    the process noise ``q = 3 (accelerations) + [B*] + n_bias + n_external`` (``n_field``: the
    field-model corrections and the rotation, which carry no noise; hil.estimation.state_layout)."""
    common = int(has_bstar) + n_bias + n_external
    return 6 + common + n_field, 3 + common


@dataclasses.dataclass(frozen=True, kw_only=True)
class FilterSpec:
    """``[filter]`` (read by ``hil``): the estimator's model and tuning.

    The paper's keys and the tuning keys that the preset ``tuning`` fills when they are unset
    (hil.estimation.tuning; ``tuning = "paper"`` gives the paper's values).  The keys that belong
    together sit in sub-tables (``FILTER_SUBTABLES``); the attributes of this class keep their flat
    names (``acquisition_arc_h`` is ``arc_h`` in ``[filter.acquisition]``).

    Every key, its default, range and meaning: docs/reference/scenario.md, generated from the
    declarations below.
    """

    TABLE: ClassVar[str] = "filter"
    SUBTABLES: ClassVar[dict[str, str]] = FILTER_SUBTABLES

    type: str = choice("ukf", "the filter", ("ukf", "ekf"))
    dynamics: str = choice("E", "the dynamic model, paper Table 1", DYNAMICS_CASES)
    field_model: str = choice("IGRF9", "the filter's field model: IGRF9 paper regime, IGRF8 realistic",
                              FIELD_MODELS)
    estimate_bias: str = choice("none", "body-frame magnetometer bias states", tuple(N_BIAS))
    initial_position_error_km: tuple[float, float, float] = vector(
        (300.0, 300.0, 300.0), "initial estimate − truth, J2000", unit="km", length=3, lo=-1e5, hi=1e5)
    initial_velocity_error_m_s: tuple[float, float, float] = vector(
        (0.0, 0.0, 0.0), "initial estimate − truth, J2000", unit="m/s", length=3, lo=-1e5, hi=1e5)
    tuning: str = choice("derived", "the preset that fills every tuning key left unset: derived (from the "
                         "models and the orbit, hil.estimation.tuning) or paper (the paper's literal values)",
                         ("derived", "paper"))
    sigma_position_km: float | None = number(
        None, "P0 1σ per axis; derived: ‖δr‖ (≥ 1 km); paper: 30", unit="km", lo=0.0, hi=1e5, lo_open=True,
        derived=True)
    sigma_velocity_m_s: float | None = number(
        None, "P0 1σ per axis; derived: max(‖δv‖, n‖δr‖, 1 m/s); paper: 30", unit="m/s", lo=0.0, hi=1e5,
        lo_open=True, derived=True)
    sigma_bstar: float | None = number(None, "P0 1σ of B*; derived: 0.3·B*₀; paper: 0.001", unit="m²/kg",
                                       lo=0.0, hi=10.0, lo_open=True, derived=True)
    bstar0: float | None = number(
        None, "initial B*, inside bstar_bounds; derived: cd·A/m of [spacecraft]; paper: 0.04", unit="m²/kg",
        lo=0.0, hi=10.0, derived=True)
    process_noise_acc_m_s2: float | None = number(
        None, "σ_w1–3, isotropic (setting it selects the isotropic form); paper: 1e-5", unit="m/s²",
        lo=0.0, hi=1.0, derived=True)
    process_noise_bstar: float = number(1e-5, "σ_w4, as in the paper", unit="m²/(kg·s)", lo=0.0, hi=1.0)
    process_noise_bias_nT: float = number(0.1, "bias random walk 1σ", unit="nT", lo=0.0, hi=1e4)
    measurement_noise_nT: float = number(20.0, "σ_η", unit="nT", lo=0.0, hi=1e5, lo_open=True)
    alpha: float = number(1.0, "unscented transform α", lo=0.0, hi=10.0, lo_open=True)
    beta: float = number(2.0, "unscented transform β", lo=0.0, hi=10.0)
    kappa: float | str | None = kappa(
        None, "unscented transform κ; L + κ > 0; derived: 0 (positive weights); paper: \"3-L\"",
        spelled=KAPPA_3_MINUS_L, derived=True)
    sigma_bias_nT: float = number(50.0, "P0 1σ of each bias state", unit="nT", lo=0.0, hi=1e5, lo_open=True)
    process_noise_acc_rsw_m_s2: tuple[float, float, float] | None = vector(
        None, "[σ_R, σ_S, σ_W]: the acceleration noise per axis of the RSW frame (radial, along-track, "
        "cross-track) of the mean state at the start of each prediction; when set it replaces the "
        "isotropic process_noise_acc_m_s2; derived from the gravity the filter's truncation drops "
        "(docs/robust-defaults.md)", unit="m/s²", length=3, lo=0.0, hi=1.0, derived=True)
    gate_nis: float | None = number(
        None, "reject when NIS = νᵀS⁻¹ν exceeds this; inf = no gate; 25 = a 5σ scalar innovation "
        "(false-reject p ≈ 5.7e-7; 1.6e-5 for the 3-D vector)", lo=0.0, lo_open=True, allow_inf=True,
        derived=True)
    gate_warmup_updates: int = integer(10, "the first N updates are never gated", lo=0, hi=10**9)
    acquisition: bool | None = boolean(None, "start in acquisition mode (large initial error); derived: "
                                       "true; paper: false", derived=True, sub=_ACQ, toml="enabled")
    acquisition_method: str | None = choice(
        None, "batch (batch least squares handed over to the UKF, hil.estimation.batch) or ukf (the "
        "UKF's own acquisition mode); derived: batch; paper: ukf", ("batch", "ukf"), derived=True, sub=_ACQ,
        toml="method")
    acquisition_arc_h: float | None = number(None, "the batch arc; derived: two revolutions", unit="h",
                                             lo=0.05, hi=48.0, derived=True, sub=_ACQ, toml="arc_h")
    acquisition_chi2_max: float = number(2.0, "the χ²/dof the batch fit must reach", lo=1.0, hi=1e6,
                                         sub=_ACQ, toml="chi2_max")
    lock_monitor: bool | None = boolean(None, "run the lock monitor; derived: true; paper: false",
                                        derived=True, sub=_LOCK, toml="monitor")
    lock_window_h: float | None = number(None, "its window; derived: one revolution", unit="h", lo=0.05,
                                         hi=100.0, derived=True, sub=_LOCK, toml="window_h")
    lock_nis_max: float = number(2.0, "loss when the window's mean NIS/dof exceeds this", lo=1.0, hi=1e6,
                                 sub=_LOCK, toml="nis_max")
    acquisition_kappa: float = number(0.0, "κ while acquiring (0: positive weights); L + κ > 0",
                                      lo=-1e6, hi=1e6, sub=_ACQ, toml="kappa")
    acquisition_underweight: float = number(
        1.0, "factor f on the sigma-point part of the innovation covariance, S = f·P_yy + R; 1 = off",
        lo=1.0, hi=1e6, sub=_ACQ, toml="underweight")
    acquisition_exit_sigma_km: float = number(
        5.0, "leave when the RSS position 1σ (√trace P_rr) stays below this …", unit="km", lo=0.0, hi=1e5,
        lo_open=True, sub=_ACQ, toml="exit_sigma_km")
    acquisition_exit_updates: int = integer(30, "… for this many consecutive updates …", lo=1, hi=10**9,
                                            sub=_ACQ, toml="exit_updates")
    acquisition_min_h: float = number(0.0, "… and not before this elapsed time", unit="h", lo=0.0, hi=1e4,
                                      sub=_ACQ, toml="min_h")
    bstar_bounds: tuple[float, float] = vector((0.0, 1.0), "[lo, hi] clamp on the B* estimate (D, E), "
                                               "lo < hi", unit="m²/kg", length=2, lo=0.0, hi=10.0)
    eop: str = choice("paper", "paper: constant UT1−UTC 0.355491 s, x_p 0.04328″, y_p 0.37783″ (right "
                      "near 2000-01-01); iers: daily values from astropy-iers-data", ("paper", "iers"))
    measurement: str | None = choice(None, "the measurement model; derived: scalar when estimate_bias = "
                                     "none, else scalar_bias", ("scalar", "scalar_bias", "vector"),
                                     derived=True)
    integrator_step_s: float = number(6.0, "filter integrator step", unit="s", lo=0.0, hi=600.0,
                                      lo_open=True)
    gravity_degree: int | None = integer(None, "filter gravity degree; derived from the case: A 20, B 2, "
                                         "C 4, D 2, E 4", lo=0, hi=GRAVITY_MODELS["JGM3"], derived=True)
    gravity_order: int | None = integer(None, "filter gravity order, ≤ degree; derived from the case: "
                                        "A 20, B 0, C 4, D 0, E 4", lo=0, hi=GRAVITY_MODELS["JGM3"],
                                        derived=True)
    case_a_bstar_error: float = number(0.2, "Case A: fixed B* = bstar0 · (1 + this) (the paper's \"20 % "
                                       "wrong\"; bstar0 is then the nominal value)", lo=-1.0, hi=10.0,
                                       lo_open=True)
    field_model_error: str | None = choice(
        None, "derived flies the field model's error model (σ per degree from the spread of the IGRF "
        "generations, growing with the time since the model's epoch) as estimated corrections to degrees "
        "1–4, the rotation of the degrees above and their |B| error in the measurement noise; off flies "
        "none; unset: derived, or off with tuning = \"paper\"", ("derived", "off"), derived=True, sub=_FE,
        toml="model")
    consider_field_degree: int | None = integer(
        None, "corrections to the Gauss coefficients of degrees 1..D (D (D + 2) states), 0 = off; "
        "derived: with the error model 4 (scalar) or 6 (vector measurement), else 0", lo=0, hi=6,
        derived=True, sub=_FE, toml="degree")
    field_correction: str | None = choice(
        None, "how they are flown: estimate (updated) or consider (Schmidt, zero gain); derived: "
        "estimate with the error model, else consider", ("consider", "estimate"), derived=True, sub=_FE,
        toml="correction")
    field_rotation: bool | None = boolean(
        None, "a state ψ (µrad): the rotation about the ITRF z axis of the degrees above the corrections; "
        "derived: on with the error model", derived=True, sub=_FE, toml="rotation")
    consider_field_sigma_nT: float | None = number(
        None, "the corrections' a-priori 1σ; derived: the error model's σ per degree (3.0 without it)",
        unit="nT", lo=0.0, hi=1e4, lo_open=True, derived=True, sub=_FE, toml="sigma_nT")
    field_error_residual_nT: float | None = number(
        None, "1σ of |B| added in quadrature to the measurement noise for the degrees the corrections "
        "leave out; derived: the error model's degrees above the corrections at the orbit (0 without it)",
        unit="nT", lo=0.0, hi=1e4, derived=True, sub=_FE, toml="residual_nT")
    consider_field_start_h: float = number(
        0.0, "switch the corrections on this long after the start, and not before acquisition ends; until "
        "then their σ is 1e-6 nT (no effect)", unit="h", lo=0.0, hi=1e4, sub=_FE, toml="start_h")
    estimate_external_field: bool = boolean(False, "estimate the ring-current state", sub=_EXT,
                                            toml="estimate")
    external_field_sigma_nT: float = number(20.0, "its stationary 1σ and P0 1σ", unit="nT", lo=0.0, hi=1e4,
                                            lo_open=True, sub=_EXT, toml="sigma_nT")
    external_field_tau_h: float = number(6.0, "its correlation time", unit="h", lo=0.0, hi=1e4,
                                         lo_open=True, sub=_EXT, toml="tau_h")
    external_field_induction: float = number(0.27, "induced/external ratio Q (Langel & Estes 1985)",
                                             lo=0.0, hi=2.0, sub=_EXT, toml="induction")
    step_window: int = integer(0, "window N of whitened innovations; 0 = off", lo=0, hi=10000, sub=_STEP,
                               toml="window")
    step_threshold_sigma: float = number(4.5, "alarm when |Σ z| / √N exceeds this", lo=0.0, hi=100.0,
                                         lo_open=True, sub=_STEP, toml="threshold_sigma")
    step_release_sigma: float = number(2.0, "release below this (< threshold_sigma) …", lo=0.0, hi=100.0,
                                       sub=_STEP, toml="release_sigma")
    step_max_hold: int = integer(150, "… or after this many held samples", lo=1, hi=10**9, sub=_STEP,
                                 toml="max_hold")

    def __post_init__(self) -> None:
        validate(self)
        self._check_related_keys()

    def _key(self, name: str) -> str:
        """The dotted TOML key of attribute ``name`` (``filter.acquisition.kappa``)."""
        return dotted_key(self.TABLE, self.__dataclass_fields__[name])

    def _check_related_keys(self) -> None:
        """The rules that tie keys together (each key's own range is checked by :func:`validate`)."""
        thr, rel = self.step_threshold_sigma, self.step_release_sigma
        if not rel < thr:
            key = self._key("step_release_sigma")
            raise ConfigError(f"{key} = {show(rel)}: must be below threshold_sigma ({show(thr)})", key=key)
        for name in ("kappa", "acquisition_kappa"):
            k = getattr(self, name)
            if k is not None and not isinstance(k, str) and self.L + k <= 0.0:
                raise ConfigError(f"{self._key(name)} = {show(k)}: L + kappa must be > 0 (L = {self.L})",
                                  key=self._key(name))
        lo, hi = self.bstar_bounds
        if not lo < hi:
            raise ConfigError(f"filter.bstar_bounds = {show([lo, hi])}: need lower < upper",
                              key="filter.bstar_bounds")
        b0 = self.bstar0
        if self.has_bstar and b0 is not None and not lo <= b0 <= hi:
            raise ConfigError(f"filter.bstar0 = {show(b0)}: must lie inside bstar_bounds [{lo:g}, {hi:g}]",
                              key="filter.bstar0")
        meas, bias = self.measurement, self.estimate_bias
        if meas == "scalar" and bias != "none":
            raise ConfigError(f"filter.measurement = 'scalar': estimate_bias = {bias!r} needs 'scalar_bias' "
                              "or 'vector'", key="filter.measurement")
        if meas == "scalar_bias" and bias == "none":
            raise ConfigError("filter.measurement = 'scalar_bias': needs estimate_bias = 'x' or 'xyz' "
                              "(or use 'scalar')", key="filter.measurement")
        if self.resolved_gravity_order > self.resolved_gravity_degree:
            raise ConfigError(
                f"filter.gravity_order = {self.resolved_gravity_order}: must be ≤ gravity_degree = "
                f"{self.resolved_gravity_degree}",
                key="filter.gravity_order",
            )

    # ---- derived quantities ---------------------------------------------------------------------
    @property
    def has_bstar(self) -> bool:
        """True for Cases D and E, whose state carries B*."""
        return self.dynamics in ("D", "E")

    @property
    def n_bias(self) -> int:
        """Number of bias states: 0 (none), 1 (x), 3 (xyz)."""
        return N_BIAS[self.estimate_bias]

    @property
    def consider_on_at_start(self) -> bool:
        """Consider parameters with their a-priori σ from t = 0 (else the pipeline switches them on after
        ``consider_field_start_h`` and the end of acquisition); False when there are none."""
        return self.n_consider > 0 and self.consider_field_start_h == 0.0 and not self.acquisition_on

    @property
    def acquisition_on(self) -> bool:
        """Whether the filter starts in acquisition mode: ``acquisition``, or when unset the preset's
        (on for ``tuning = "derived"``, off for ``"paper"``)."""
        return bool(self.acquisition) if self.acquisition is not None else self.tuning == "derived"

    @property
    def lock_monitor_on(self) -> bool:
        """Whether the lock monitor runs: ``lock_monitor``, or when unset the preset's (as above)."""
        return bool(self.lock_monitor) if self.lock_monitor is not None else self.tuning == "derived"

    @property
    def field_model_error_on(self) -> bool:
        """Whether the field model's error model is flown: ``field_model_error``, or when unset the
        preset's (on for ``tuning = "derived"``, off for ``"paper"``)."""
        if self.field_model_error is not None:
            return self.field_model_error == "derived"
        return self.tuning == "derived"

    @property
    def resolved_consider_degree(self) -> int:
        """``consider_field_degree``, or when unset, with the field error model,
        :data:`DERIVED_CORRECTION_DEGREE` (scalar) or :data:`DERIVED_CORRECTION_DEGREE_VECTOR` (vector
        measurement), and 0 without."""
        if self.consider_field_degree is not None:
            return int(self.consider_field_degree)
        if not self.field_model_error_on:
            return 0
        return DERIVED_CORRECTION_DEGREE_VECTOR if self.measurement == "vector" else DERIVED_CORRECTION_DEGREE

    @property
    def resolved_field_correction(self) -> str:
        """``field_correction``, or when unset ``"estimate"`` with the field error model and
        ``"consider"`` without (the explicit consider parameters of a filter that flies no error model)."""
        if self.field_correction is not None:
            return self.field_correction
        return "estimate" if self.field_model_error_on else "consider"

    @property
    def n_consider(self) -> int:
        """Number of field-model correction states: D (D + 2) for the degrees 1..D, plus 1 for the field
        rotation."""
        d = self.resolved_consider_degree
        return d * (d + 2) + int(self.resolved_field_rotation)

    @property
    def resolved_field_rotation(self) -> bool:
        """``field_rotation``, or when unset on with the field error model and off without."""
        if self.field_rotation is not None:
            return bool(self.field_rotation)
        return self.field_model_error_on

    @property
    def n_external(self) -> int:
        """Number of ring-current states: 0 or 1."""
        return int(bool(self.estimate_external_field))

    @property
    def state_dim(self) -> int:
        """n = 6 (r, v) + 1 (B*, Cases D–E) + n_bias + n_external + n_consider (:func:`state_dimensions`)."""
        return self._dimensions[0]

    @property
    def process_noise_dim(self) -> int:
        """q = 3 (accelerations) + 1 (B*, Cases D–E) + n_bias + n_external (:func:`state_dimensions`)."""
        return self._dimensions[1]

    @property
    def _dimensions(self) -> tuple[int, int]:
        return state_dimensions(has_bstar=self.has_bstar, n_bias=self.n_bias, n_external=self.n_external,
                                n_field=self.n_consider)

    @property
    def augmented_dim(self) -> int:
        """L = n + q (process noise augmented, measurement noise additive)."""
        return sum(self._dimensions)

    @property
    def L(self) -> int:  # the paper's symbol
        """The paper's L = n + q: 9 (A–C), 11 (D–E), 13 (E + x bias); 17 for E + xyz (no paper row)."""
        return self.augmented_dim

    @property
    def resolved_kappa(self) -> float:
        """κ as a number: 3 − L for ``"3-L"``; unset, the preset's (0 derived, 3 − L paper)."""
        if self.kappa is None:  # the preset's: 0 derived, 3 − L paper (hil.estimation.tuning)
            return 0.0 if self.tuning == "derived" else 3.0 - self.L
        if isinstance(self.kappa, str):
            return 3.0 - self.L
        return float(self.kappa)

    @property
    def resolved_measurement(self) -> str:
        """``measurement``, or its default: scalar without bias states, scalar_bias with them."""
        if self.measurement is not None:
            return self.measurement
        return "scalar" if self.estimate_bias == "none" else "scalar_bias"

    @property
    def measurement_dim(self) -> int:
        """1 for the scalar measurements, 3 for the vector one."""
        return 3 if self.resolved_measurement == "vector" else 1

    @property
    def resolved_gravity_degree(self) -> int:
        """Filter gravity degree: the override, else the case's (A 20, B 2, C 4, D 2, E 4)."""
        if self.gravity_degree is not None:
            return self.gravity_degree
        return DEFAULT_GRAVITY_BY_CASE[self.dynamics][0]

    @property
    def resolved_gravity_order(self) -> int:
        """Filter gravity order: the override, else the case's (A 20, B 0, C 4, D 0, E 4), ≤ degree."""
        if self.gravity_order is not None:
            return self.gravity_order
        return min(DEFAULT_GRAVITY_BY_CASE[self.dynamics][1], self.resolved_gravity_degree)

    @property
    def case_a_bstar_m2_kg(self) -> float:
        """The fixed (wrong) B* of Case A: bstar0 · (1 + case_a_bstar_error), m²/kg (bstar0 resolved)."""
        if self.bstar0 is None:
            raise ValueError("filter.bstar0 is not resolved (hil.estimation.tuning.resolve_filter_spec)")
        return self.bstar0 * (1.0 + self.case_a_bstar_error)

"""The scenario's tables as frozen dataclasses: :class:`Scenario` and its ``[orbit]``, ``[spacecraft]``,
``[truth]`` and ``[sensor]`` (``[filter]`` is :class:`~hil.scenario.filter_spec.FilterSpec`).

Each field is one key, declared with :mod:`hil.scenario.schema` (type, default, range, unit, doc);
``__post_init__`` validates the declarations and then the rules that tie keys together, so
``dataclasses.replace`` checks too.  Every key, its default and its range:
docs/reference/scenario.md (generated from these declarations).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
from typing import Any, ClassVar

from hil.errors import ConfigError
from hil.physics.constants import WGS84_A_M
from hil.scenario.constants import (
    EARTH_RADIUS_KM,
    ECCENTRICITY_TOLERANCE,
    FIELD_MODELS,
    GRAVITY_MODELS,
    MAX_APOGEE_ALTITUDE_KM,
    MIN_PERIGEE_ALTITUDE_KM,
)
from hil.scenario.filter_spec import FilterSpec
from hil.scenario.schema import (
    REQUIRED,
    boolean,
    check_integer,
    choice,
    epoch_key,
    integer,
    name_key,
    number,
    show,
    table,
    validate,
    vector,
)

__all__ = ["OrbitSpec", "SpacecraftSpec", "TruthSpec", "SensorSpec", "Scenario"]

_R_LO = EARTH_RADIUS_KM + MIN_PERIGEE_ALTITUDE_KM
_R_HI = EARTH_RADIUS_KM + MAX_APOGEE_ALTITUDE_KM


@dataclasses.dataclass(frozen=True, kw_only=True)
class OrbitSpec:
    """``[orbit]``: osculating Keplerian elements in J2000 at the scenario epoch.

    Size: exactly one of ``perigee_altitude_km`` or ``semi_major_axis_km``; shape: ``eccentricity``
    and/or ``apogee_altitude_km``, which must agree within ``ECCENTRICITY_TOLERANCE`` (1e-5, ~0.07 km
    in apogee) when both are given; neither → circular.  Altitudes are above a spherical Earth of
    radius WGS-84 a = 6378.137 km; the perigee must be ≥ 100 km, the apogee ≤ 100 000 km.
    """

    TABLE: ClassVar[str] = "orbit"

    perigee_altitude_km: float | None = number(
        None, "perigee altitude above the sphere r = 6378.137 km (or semi_major_axis_km)", unit="km",
        lo=MIN_PERIGEE_ALTITUDE_KM, hi=MAX_APOGEE_ALTITUDE_KM)
    semi_major_axis_km: float | None = number(
        None, "semi-major axis (exactly one of it and perigee_altitude_km)", unit="km", lo=_R_LO, hi=_R_HI)
    apogee_altitude_km: float | None = number(
        None, "apogee altitude: derives e = (r_a − r_p)/(r_a + r_p) (or r_a/a − 1)", unit="km",
        lo=MIN_PERIGEE_ALTITUDE_KM, hi=MAX_APOGEE_ALTITUDE_KM)
    eccentricity: float | None = number(
        None, "must agree with the apogee if both are given; derived: from the apogee, else 0",
        lo=0.0, hi=1.0, hi_open=True, derived=True)
    inclination_deg: float = number(REQUIRED, "inclination", unit="deg", lo=0.0, hi=180.0)
    raan_deg: float = number(0.0, "right ascension of the ascending node", unit="deg", lo=-360.0, hi=360.0)
    arg_perigee_deg: float = number(0.0, "argument of perigee", unit="deg", lo=-360.0, hi=360.0)
    true_anomaly_deg: float = number(0.0, "true anomaly at the epoch", unit="deg", lo=-360.0, hi=360.0)

    def __post_init__(self) -> None:
        validate(self)
        hp, a = self.perigee_altitude_km, self.semi_major_axis_km
        if (hp is None) == (a is None):
            which = "both given" if hp is not None else "neither given"
            key = "orbit.semi_major_axis_km" if hp is not None else "orbit.perigee_altitude_km"
            raise ConfigError(
                f"orbit: give exactly one of perigee_altitude_km, semi_major_axis_km ({which})", key=key
            )
        if self.apogee_altitude_km is not None:
            self._check_apogee(self.apogee_altitude_km)
        h_perigee = self.semi_major_axis_m * (1.0 - self.eccentricity_value) / 1000.0 - EARTH_RADIUS_KM
        h_apogee = self.semi_major_axis_m * (1.0 + self.eccentricity_value) / 1000.0 - EARTH_RADIUS_KM
        if h_perigee < MIN_PERIGEE_ALTITUDE_KM - 1e-9:
            key = "orbit.eccentricity" if self.eccentricity is not None else "orbit.semi_major_axis_km"
            raise ConfigError(f"orbit: perigee altitude {h_perigee:.3f} km is below "
                              f"{MIN_PERIGEE_ALTITUDE_KM:g} km", key=key)
        if h_apogee > MAX_APOGEE_ALTITUDE_KM + 1e-9:
            raise ConfigError(
                f"orbit: apogee altitude {h_apogee:.3f} km is above {MAX_APOGEE_ALTITUDE_KM:g} km",
                key="orbit.eccentricity",
            )

    def _check_apogee(self, ha: float) -> None:
        """The apogee against the perigee or the semi-major axis, and against ``eccentricity``."""
        hp, a, e = self.perigee_altitude_km, self.semi_major_axis_km, self.eccentricity
        r_a = EARTH_RADIUS_KM + ha
        if hp is not None:
            r_p = EARTH_RADIUS_KM + hp
            if r_a < r_p:
                raise ConfigError(
                    f"orbit.apogee_altitude_km = {show(ha)}: must be ≥ perigee_altitude_km = {show(hp)}",
                    key="orbit.apogee_altitude_km",
                )
            e_derived = (r_a - r_p) / (r_a + r_p)
        else:
            assert a is not None
            e_derived = r_a / a - 1.0
            if not 0.0 <= e_derived < 1.0:
                raise ConfigError(f"orbit.apogee_altitude_km = {show(ha)}: apogee radius must lie in "
                                  f"[a, 2a) for semi_major_axis_km = {show(a)}",
                                  key="orbit.apogee_altitude_km")
        if e is not None and abs(e - e_derived) > ECCENTRICITY_TOLERANCE:
            raise ConfigError(
                f"orbit.eccentricity = {show(e)}: inconsistent with apogee_altitude_km (implies "
                f"{e_derived:.7f}; tolerance {ECCENTRICITY_TOLERANCE:g}); give one",
                key="orbit.eccentricity",
            )

    @property
    def eccentricity_value(self) -> float:
        """Eccentricity: as given, else derived from the apogee, else 0."""
        if self.apogee_altitude_km is not None:
            r_a = EARTH_RADIUS_KM + self.apogee_altitude_km
            if self.perigee_altitude_km is not None:
                r_p = EARTH_RADIUS_KM + self.perigee_altitude_km
                return (r_a - r_p) / (r_a + r_p)
            assert self.semi_major_axis_km is not None
            return r_a / self.semi_major_axis_km - 1.0
        return 0.0 if self.eccentricity is None else self.eccentricity

    @property
    def semi_major_axis_m(self) -> float:
        """Semi-major axis, m: as given, else r_p / (1 − e) with r_p = 6378.137 km + perigee altitude."""
        if self.semi_major_axis_km is not None:
            return self.semi_major_axis_km * 1000.0
        assert self.perigee_altitude_km is not None
        return (EARTH_RADIUS_KM + self.perigee_altitude_km) * 1000.0 / (1.0 - self.eccentricity_value)

    @property
    def perigee_altitude_m(self) -> float:
        """a (1 − e) − 6378137 m."""
        return self.semi_major_axis_m * (1.0 - self.eccentricity_value) - WGS84_A_M

    @property
    def apogee_altitude_m(self) -> float:
        """a (1 + e) − 6378137 m."""
        return self.semi_major_axis_m * (1.0 + self.eccentricity_value) - WGS84_A_M


@dataclasses.dataclass(frozen=True, kw_only=True)
class SpacecraftSpec:
    """``[spacecraft]`` (truth side): drag and SRP properties.

    The defaults are the paper's HPOP values.  The true B* = cd · area_to_mass_m2_kg
    (``bstar_m2_kg``; 0.04 m²/kg for the defaults).
    """

    TABLE: ClassVar[str] = "spacecraft"

    cd: float = number(2.0, "drag coefficient C_D", lo=0.0, hi=10.0, lo_open=True)
    area_to_mass_m2_kg: float = number(0.02, "area-to-mass ratio A/m", unit="m²/kg", lo=0.0, hi=10.0)
    cr: float = number(1.0, "SRP reflectivity coefficient C_R", lo=0.0, hi=3.0)

    def __post_init__(self) -> None:
        validate(self)

    @property
    def bstar_m2_kg(self) -> float:
        """Inverse ballistic coefficient of the truth, B* = C_d A/m, m²/kg."""
        return self.cd * self.area_to_mass_m2_kg


@dataclasses.dataclass(frozen=True, kw_only=True)
class TruthSpec:
    """``[truth]`` (read by ``firmware_sim`` only): the models that make the truth (docs/design.md).

    The amplitudes of the unmodelled fields (crustal, external, orbital fluctuation, jumps) are
    parameters of the truth model that ``firmware_sim`` owns; this reader checks only their range.
    """

    TABLE: ClassVar[str] = "truth"

    field_model: str = choice("IGRF10", "field-model generation file; the epoch picks the model",
                              FIELD_MODELS)
    gravity_model: str = choice("EGM96", "gravity coefficients (JGM3 only for zero-model-error tests)",
                                tuple(GRAVITY_MODELS))
    gravity_degree: int = integer(70, "degree of the gravity field (order = degree), at most the model's",
                                  lo=0, hi=max(GRAVITY_MODELS.values()))
    atmosphere: str = choice("NRLMSIS", "NRLMSIS: pymsis with the observed F10.7/Ap", ("NRLMSIS", "none"))
    third_body: str = choice("DE421", "DE421: Sun and Moon", ("DE421", "none"))
    srp: str = choice("shadow", "shadow: solar radiation pressure with the cylindrical/conical Earth shadow",
                      ("shadow", "none"))
    crustal_field: bool = boolean(False, "add a crustal anomaly field")
    crustal_amplitude_nT: float = number(5.0, "its RMS scalar amplitude at the orbit", unit="nT",
                                         lo=0.0, hi=1e5)
    external_field: bool = boolean(False, "add an external (magnetospheric) field")
    external_amplitude_nT: float = number(20.0, "its amplitude", unit="nT", lo=0.0, hi=1e5)
    external_period_h: float = number(24.0, "its period", unit="h", lo=0.0, hi=1e4, lo_open=True)
    jumps_per_day: float = number(0.0, "mean rate of measurement jumps (Poisson); 0 = off", unit="1/day",
                                  lo=0.0, hi=1e5)
    jump_size_nT: float = number(50.0, "1σ size of a jump", unit="nT", lo=0.0, hi=1e5)
    orbital_fluctuation_nT: float = number(
        0.0, "amplitude of a once-per-orbit fluctuation (polar-pass currents), per body axis; 0 = off",
        unit="nT", lo=0.0, hi=1e5)
    rtol: float = number(1e-12, "relative tolerance of the truth integrator", lo=0.0, hi=1e-3, lo_open=True)

    def __post_init__(self) -> None:
        validate(self)
        hi = GRAVITY_MODELS[self.gravity_model]
        check_integer(self.gravity_degree, "truth.gravity_degree", lo=0, hi=hi)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SensorSpec:
    """``[sensor]`` (truth side): the magnetometer and the attitude that carries it."""

    TABLE: ClassVar[str] = "sensor"

    noise_nT: float = number(20.0, "white noise, 1σ per axis", unit="nT", lo=0.0, hi=1e5)
    bias_nT: tuple[float, float, float] = vector((0.0, 0.0, 0.0), "constant bias, body frame", unit="nT",
                                                 length=3, lo=-1e5, hi=1e5)
    attitude: str = choice("nadir", "nadir, or inertial (body = J2000)", ("nadir", "inertial"))
    attitude_noise_deg: float = number(0.0, "attitude knowledge error, 1σ per axis", unit="deg",
                                       lo=0.0, hi=180.0)
    seed: int = integer(1, "random seed", lo=0, hi=2**63 - 1)
    quantisation_nT: float = number(0.01, "sensor LSB; 0 = none", unit="nT", lo=0.0, hi=1e4)
    saturation_nT: float = number(65000.0, "per-axis range ±; beyond it a sample is saturated", unit="nT",
                                  lo=0.0, hi=1e7, lo_open=True)

    def __post_init__(self) -> None:
        validate(self)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Scenario:
    """One scenario file.  ``epoch_utc`` is the TOML key ``epoch`` (ISO 8601 string ending in Z).

    Required: ``name``, ``epoch``, ``duration_h``, ``sample_interval_s``, ``[orbit]``; the other
    tables default to their dataclass defaults.
    """

    TABLE: ClassVar[str] = ""

    name: str = name_key("the scenario's name: the zenoh key segment `hil/<name>/...`")
    epoch_utc: str = epoch_key("the epoch, UTC", toml="epoch")
    duration_h: float = number(REQUIRED, "arc length", unit="h", lo=0.0, hi=1440.0, lo_open=True)
    sample_interval_s: float = number(REQUIRED, "sample cadence, not longer than the arc", unit="s",
                                      lo=0.0, hi=86400.0, lo_open=True)
    orbit: OrbitSpec = table(OrbitSpec, "the orbit", required=True)
    spacecraft: SpacecraftSpec = table(SpacecraftSpec, "the spacecraft")
    truth: TruthSpec = table(TruthSpec, "the truth models")
    sensor: SensorSpec = table(SensorSpec, "the magnetometer")
    filter: FilterSpec = table(FilterSpec, "the filter")

    def __post_init__(self) -> None:
        validate(self)
        dt = self.sample_interval_s
        if dt > self.duration_h * 3600.0:
            raise ConfigError(f"sample_interval_s = {show(dt)}: longer than the arc (duration_h = "
                              f"{self.duration_h:g})", key="sample_interval_s")

    @property
    def epoch_datetime(self) -> _dt.datetime:
        """The epoch as an aware UTC ``datetime``."""
        return _dt.datetime.fromisoformat(self.epoch_utc)

    @property
    def duration_s(self) -> float:
        """Arc length, s."""
        return self.duration_h * 3600.0

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict of the stored values, one dict per table, every key in its flat spelling
        (the field name, ``epoch`` for ``epoch_utc``; sub-table keys of ``[filter]`` too), lists for
        vectors, ``None`` omitted: the form programmatic overrides edit (``d["filter"]["acquisition"]``).

        ``parse_scenario(s.to_dict()) == s``.
        """
        from hil.scenario.toml_writer import flat_dict

        return flat_dict(self)

    def to_toml(self) -> str:
        """Canonical TOML text: top-level keys, then [orbit], [spacecraft], [truth], [sensor], [filter]
        and its sub-tables, in declaration order, every stored value written (``None`` = unset or
        derived default omitted).

        ``parse_scenario(s.to_toml()) == s``.
        """
        from hil.scenario.toml_writer import toml_text

        return toml_text(self)

"""The scenario file (TOML): the one contract every command reads (docs/guide/scenarios.md).

A scenario says *what happens* (orbit, spacecraft, truth models, sensor) and *what the filter
assumes* (dynamics case, field model, tuning).  ``firmware_sim`` reads the first half to make the
truth and the frames, ``hil`` reads ``[filter]`` (and the epoch, the cadence and the name); the
filter never looks at ``[truth]`` or ``[sensor]``.

    >>> s = parse_scenario('''
    ... name = "demo"
    ... epoch = "2000-01-01T12:00:00Z"
    ... duration_h = 48.0
    ... sample_interval_s = 30.0
    ... [orbit]
    ... perigee_altitude_km = 600.0
    ... inclination_deg = 98.3
    ... ''')
    >>> s.filter.dynamics, s.filter.L, s.filter.resolved_kappa
    ('E', 11, -8.0)
    >>> parse_scenario(s.to_toml()) == s
    True

Rules
-----
* Unknown keys, at any level, are an error naming the dotted key (``filter.dynamic``) and the
  allowed keys; a wrong type, a value out of range or not among the allowed values names the key
  and what is allowed; a missing required key is named.  Everything raises
  :class:`hil.errors.ConfigError` (``.key`` = dotted key), which the CLIs map to exit code 2.
* Missing optional keys take the defaults below.  Integers are accepted where a float is expected
  (``duration_h = 48``), never the reverse; booleans are never numbers.  NaN is never accepted,
  ±inf only where said.
* Optional keys whose default is *derived* (``orbit.eccentricity``, ``filter.measurement``,
  ``filter.gravity_degree``/``gravity_order``) are stored as ``None`` and resolved by properties
  (``eccentricity_value``, ``resolved_measurement``, ...), so ``dataclasses.replace(f, dynamics="B")``
  re-derives them.  Every dataclass validates itself in ``__post_init__``, so ``replace`` checks too.

Keys (required ones marked **req**; units in the names)
-------------------------------------------------------
Top level: **name** (1–64 chars ``[A-Za-z0-9_.-]``, first alphanumeric: it becomes the zenoh key
segment ``hil/<name>/...``), **epoch** (UTC, ``YYYY-MM-DDTHH:MM:SS[.ffffff]Z`` string or a TOML
offset date-time at +00:00; years 1900–2100; field ``Scenario.epoch_utc``), **duration_h**
(0, 1440], **sample_interval_s** (0, 86400] and not longer than the arc, **[orbit]**.

``[orbit]`` — osculating Keplerian elements in J2000 at the epoch.  Size: exactly one of
``perigee_altitude_km`` or ``semi_major_axis_km``; shape: ``eccentricity`` [0, 1) and/or
``apogee_altitude_km``; when both are given they must agree within ``ECCENTRICITY_TOLERANCE``
(1e-5, i.e. ~0.07 km in apogee); neither → circular.  Altitudes are above a *spherical* Earth of
radius WGS-84 a = 6378.137 km (``r = a_WGS84 + h``); the perigee must be ≥ 100 km, the apogee
≤ 100 000 km.  **inclination_deg** [0, 180]; ``raan_deg``, ``arg_perigee_deg``,
``true_anomaly_deg`` in [−360, 360], default 0.

``[truth]`` is read by ``firmware_sim`` only.  The amplitudes of the unmodelled fields
(crustal, external, orbital fluctuation, jumps) are parameters of the truth model that
``firmware_sim`` owns; this reader checks only that they are finite and non-negative.

``[filter]`` — ``L = n + q`` with ``n = 6 + [B*] + n_bias`` states and ``q = 3 + [B*] + n_bias``
process noises (``[B*]`` = 1 for Cases D, E): 9 (A–C), 11 (D–E), 13 (E + x bias) as in the paper;
E + xyz bias gives 17 (10 + 7; the paper has no such row).  ``kappa = "3-L"`` is the paper's
choice (centre weight negative for L > 3); ``L + kappa > 0`` is required.

See the dataclass docstrings for every key, its default and its range.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import difflib
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

from hil.errors import ConfigError
from hil.physics.constants import WGS84_A_M

__all__ = [
    "Scenario",
    "OrbitSpec",
    "SpacecraftSpec",
    "TruthSpec",
    "SensorSpec",
    "FilterSpec",
    "load_scenario",
    "parse_scenario",
    "FIELD_MODELS",
    "DYNAMICS_CASES",
    "DEFAULT_GRAVITY_BY_CASE",
    "EARTH_RADIUS_KM",
    "ECCENTRICITY_TOLERANCE",
]

#: Spherical Earth radius under the altitudes of ``[orbit]``, km (WGS-84 equatorial radius a).
EARTH_RADIUS_KM = WGS84_A_M / 1000.0
#: Largest disagreement allowed between ``eccentricity`` and the one implied by ``apogee_altitude_km``.
ECCENTRICITY_TOLERANCE = 1e-5
#: Lowest perigee altitude accepted, km (below it the arc decays and Harris–Priester has no table).
MIN_PERIGEE_ALTITUDE_KM = 100.0
#: Highest apogee altitude accepted, km.
MAX_APOGEE_ALTITUDE_KM = 100000.0
#: Field-model *generation files* vendored in ``hil/data/igrf`` (``<name>.shc``); the epoch picks the
#: model (DGRF/IGRF + secular variation) inside the file.
FIELD_MODELS: tuple[str, ...] = ("IGRF3", "IGRF4", "IGRF8", "IGRF9", "IGRF10", "IGRF13", "IGRF14")
#: Gravity-coefficient files vendored in ``hil/data/gravity`` and their maximum degree.
GRAVITY_MODELS: dict[str, int] = {"EGM96": 70, "JGM3": 70}
#: The paper's dynamic models (Table 1).
DYNAMICS_CASES: tuple[str, ...] = ("A", "B", "C", "D", "E")
#: Degree of the Gauss-coefficient corrections the filter estimates when it flies the field error model
#: (``consider_field_degree`` unset; docs/field-model-error.md).
DERIVED_CORRECTION_DEGREE = 4
#: Filter gravity field (degree, order) per case (paper Table 1): A 20×20, B 2×0, C 4×4, D 2×0, E 4×4.
DEFAULT_GRAVITY_BY_CASE: dict[str, tuple[int, int]] = {
    "A": (20, 20),
    "B": (2, 0),
    "C": (4, 4),
    "D": (2, 0),
    "E": (4, 4),
}
_N_BIAS = {"none": 0, "x": 1, "xyz": 3}
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")
_EPOCH_RE = re.compile(r"[0-9]{4}-[0-9]{2}-[0-9]{2}T[0-9]{2}:[0-9]{2}:[0-9]{2}(\.[0-9]{1,6})?Z")
_KAPPA_3_MINUS_L = "3-L"


# --------------------------------------------------------------------------------------------------
# value checks: each takes the raw value and the dotted key, returns the normalised value or raises
# --------------------------------------------------------------------------------------------------


def _show(value: Any) -> str:
    """A short ``repr`` for messages (long values are cut)."""
    try:
        text = repr(value)
    except Exception:  # a hostile __repr__ must not escape
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 60 else text[:57] + "..."


def _fmt(x: float) -> str:
    return f"{x:g}"


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    left = "(" if (lo_open or lo is None) else "["
    right = ")" if (hi_open or hi is None) else "]"
    return f"{left}{'-inf' if lo is None else _fmt(lo)}, {'inf' if hi is None else _fmt(hi)}{right}"


def _number(
    value: Any,
    key: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    allow_inf: bool = False,
) -> float:
    """A float (ints accepted, bools not) inside ``lo..hi``; NaN never, ±inf only if ``allow_inf``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} = {_show(value)}: expected a number", key=key)
    try:
        x = float(value)
    except OverflowError:
        raise ConfigError(f"{key} = {_show(value)}: out of range {_range_text(lo, hi, lo_open, hi_open)}",
                          key=key) from None
    if math.isnan(x):
        raise ConfigError(f"{key} = nan: expected a number, not NaN", key=key)
    ok = math.isfinite(x) or allow_inf
    if lo is not None and (x < lo or (lo_open and x == lo)):
        ok = False
    if hi is not None and (x > hi or (hi_open and x == hi)):
        ok = False
    if not ok:
        rng = _range_text(lo, hi, lo_open, hi_open)
        raise ConfigError(f"{key} = {_show(value)}: must be in {rng}" + ("" if allow_inf else ", finite"),
                          key=key)
    return x


def _integer(value: Any, key: str, *, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key} = {_show(value)}: expected an integer", key=key)
    if not lo <= value <= hi:
        raise ConfigError(f"{key} = {_show(value)}: must be an integer in [{lo}, {hi}]", key=key)
    return int(value)


def _boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{key} = {_show(value)}: expected true or false", key=key)
    return value


def _choice(value: Any, key: str, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(f"{key} = {_show(value)}: allowed {', '.join(allowed)}", key=key)
    return value


def _vector(value: Any, key: str, n: int, **bounds: Any) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(f"{key} = {_show(value)}: expected a list of {n} numbers", key=key)
    return tuple(_number(v, f"{key}[{i}]", **bounds) for i, v in enumerate(value))


class _Check:
    """Validates and normalises the fields of a frozen dataclass in place (``__post_init__``)."""

    def __init__(self, obj: Any, table: str) -> None:
        self.obj = obj
        self.table = table

    def key(self, name: str) -> str:
        return f"{self.table}.{name}" if self.table else name

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self.obj, name, value)

    def number(self, name: str, **bounds: Any) -> float:
        x = _number(getattr(self.obj, name), self.key(name), **bounds)
        self._set(name, x)
        return x

    def opt_number(self, name: str, **bounds: Any) -> float | None:
        if getattr(self.obj, name) is None:
            return None
        return self.number(name, **bounds)

    def integer(self, name: str, *, lo: int, hi: int) -> int:
        n = _integer(getattr(self.obj, name), self.key(name), lo=lo, hi=hi)
        self._set(name, n)
        return n

    def opt_integer(self, name: str, *, lo: int, hi: int) -> int | None:
        if getattr(self.obj, name) is None:
            return None
        return self.integer(name, lo=lo, hi=hi)

    def boolean(self, name: str) -> bool:
        return _boolean(getattr(self.obj, name), self.key(name))

    def opt_boolean(self, name: str) -> bool | None:
        if getattr(self.obj, name) is None:
            return None
        return self.boolean(name)

    def choice(self, name: str, allowed: tuple[str, ...]) -> str:
        return _choice(getattr(self.obj, name), self.key(name), allowed)

    def opt_choice(self, name: str, allowed: tuple[str, ...]) -> str | None:
        if getattr(self.obj, name) is None:
            return None
        return self.choice(name, allowed)

    def vector(self, name: str, n: int, **bounds: Any) -> tuple[float, ...]:
        v = _vector(getattr(self.obj, name), self.key(name), n, **bounds)
        self._set(name, v)
        return v

    def opt_vector(self, name: str, n: int, **bounds: Any) -> tuple[float, ...] | None:
        if getattr(self.obj, name) is None:
            return None
        return self.vector(name, n, **bounds)


def _toml_name(f: dataclasses.Field[Any]) -> str:
    return str(f.metadata.get("toml", f.name))


# --------------------------------------------------------------------------------------------------
# the tables
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class OrbitSpec:
    """``[orbit]``: osculating Keplerian elements in J2000 at the scenario epoch.

    ============================ ========= ====================================================
    key                          default   meaning
    ============================ ========= ====================================================
    ``perigee_altitude_km``      —         perigee altitude above the sphere r = 6378.137 km
    ``semi_major_axis_km``       —         semi-major axis (exactly one of the two above)
    ``apogee_altitude_km``       None      derives e = (r_a − r_p)/(r_a + r_p) (or r_a/a − 1)
    ``eccentricity``             None → 0  [0, 1); must agree with the apogee if both are given
    ``inclination_deg``          required  [0, 180]
    ``raan_deg``                 0.0       right ascension of the ascending node, [−360, 360]
    ``arg_perigee_deg``          0.0       argument of perigee, [−360, 360]
    ``true_anomaly_deg``         0.0       true anomaly at the epoch, [−360, 360]
    ============================ ========= ====================================================
    """

    _TABLE: ClassVar[str] = "orbit"

    perigee_altitude_km: float | None = None
    semi_major_axis_km: float | None = None
    apogee_altitude_km: float | None = None
    eccentricity: float | None = None
    inclination_deg: float
    raan_deg: float = 0.0
    arg_perigee_deg: float = 0.0
    true_anomaly_deg: float = 0.0

    def __post_init__(self) -> None:
        c = _Check(self, self._TABLE)
        hp = c.opt_number("perigee_altitude_km", lo=MIN_PERIGEE_ALTITUDE_KM, hi=MAX_APOGEE_ALTITUDE_KM)
        a = c.opt_number("semi_major_axis_km", lo=EARTH_RADIUS_KM + MIN_PERIGEE_ALTITUDE_KM,
                         hi=EARTH_RADIUS_KM + MAX_APOGEE_ALTITUDE_KM)
        ha = c.opt_number("apogee_altitude_km", lo=MIN_PERIGEE_ALTITUDE_KM, hi=MAX_APOGEE_ALTITUDE_KM)
        e = c.opt_number("eccentricity", lo=0.0, hi=1.0, hi_open=True)
        c.number("inclination_deg", lo=0.0, hi=180.0)
        for name in ("raan_deg", "arg_perigee_deg", "true_anomaly_deg"):
            c.number(name, lo=-360.0, hi=360.0)
        if (hp is None) == (a is None):
            which = "both given" if hp is not None else "neither given"
            key = "orbit.semi_major_axis_km" if hp is not None else "orbit.perigee_altitude_km"
            raise ConfigError(
                f"orbit: give exactly one of perigee_altitude_km, semi_major_axis_km ({which})", key=key
            )
        if ha is not None:
            r_a = EARTH_RADIUS_KM + ha
            if hp is not None:
                r_p = EARTH_RADIUS_KM + hp
                if r_a < r_p:
                    raise ConfigError(
                        f"orbit.apogee_altitude_km = {_show(ha)}: must be ≥ perigee_altitude_km "
                        f"= {_show(hp)}",
                        key="orbit.apogee_altitude_km",
                    )
                e_derived = (r_a - r_p) / (r_a + r_p)
            else:
                assert a is not None
                e_derived = r_a / a - 1.0
                if not 0.0 <= e_derived < 1.0:
                    raise ConfigError(f"orbit.apogee_altitude_km = {_show(ha)}: apogee radius must lie in "
                                      f"[a, 2a) for semi_major_axis_km = {_show(a)}",
                                      key="orbit.apogee_altitude_km")
            if e is not None and abs(e - e_derived) > ECCENTRICITY_TOLERANCE:
                raise ConfigError(
                    f"orbit.eccentricity = {_show(e)}: inconsistent with apogee_altitude_km (implies "
                    f"{e_derived:.7f}; tolerance {ECCENTRICITY_TOLERANCE:g}); give one",
                    key="orbit.eccentricity",
                )
        h_perigee = self.semi_major_axis_m * (1.0 - self.eccentricity_value) / 1000.0 - EARTH_RADIUS_KM
        h_apogee = self.semi_major_axis_m * (1.0 + self.eccentricity_value) / 1000.0 - EARTH_RADIUS_KM
        if h_perigee < MIN_PERIGEE_ALTITUDE_KM - 1e-9:
            key = "orbit.eccentricity" if e is not None else "orbit.semi_major_axis_km"
            raise ConfigError(f"orbit: perigee altitude {h_perigee:.3f} km is below "
                              f"{MIN_PERIGEE_ALTITUDE_KM:g} km", key=key)
        if h_apogee > MAX_APOGEE_ALTITUDE_KM + 1e-9:
            raise ConfigError(
                f"orbit: apogee altitude {h_apogee:.3f} km is above {MAX_APOGEE_ALTITUDE_KM:g} km",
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

    ========================== =========== =======================================================
    key                        default     allowed / meaning
    ========================== =========== =======================================================
    ``cd``                     2.0         drag coefficient C_D, (0, 10]
    ``area_to_mass_m2_kg``     0.02        area-to-mass ratio A/m, m²/kg, [0, 10]
    ``cr``                     1.0         SRP reflectivity coefficient C_R, [0, 3]
    ========================== =========== =======================================================
    """

    _TABLE: ClassVar[str] = "spacecraft"

    cd: float = 2.0
    area_to_mass_m2_kg: float = 0.02
    cr: float = 1.0

    def __post_init__(self) -> None:
        c = _Check(self, self._TABLE)
        c.number("cd", lo=0.0, hi=10.0, lo_open=True)
        c.number("area_to_mass_m2_kg", lo=0.0, hi=10.0)
        c.number("cr", lo=0.0, hi=3.0)

    @property
    def bstar_m2_kg(self) -> float:
        """Inverse ballistic coefficient of the truth, B* = C_d A/m, m²/kg."""
        return self.cd * self.area_to_mass_m2_kg


@dataclasses.dataclass(frozen=True, kw_only=True)
class TruthSpec:
    """``[truth]`` (read by ``firmware_sim`` only): the models that make the truth (docs/design.md).

    ========================== =========== =======================================================
    key                        default     allowed / meaning
    ========================== =========== =======================================================
    ``field_model``            "IGRF10"    ``FIELD_MODELS``; generation file, the epoch picks the model
    ``gravity_model``          "EGM96"     EGM96 | JGM3 (JGM3 only for zero-model-error tests)
    ``gravity_degree``         70          [0, 70]; order = degree
    ``atmosphere``             "NRLMSIS"   NRLMSIS (pymsis, observed F10.7/Ap) | none
    ``third_body``             "DE421"     DE421 (Sun + Moon) | none
    ``srp``                    "shadow"    shadow (cylindrical/conical Earth shadow) | none
    ``crustal_field``          false       add a crustal anomaly field
    ``crustal_amplitude_nT``   5.0         its RMS scalar amplitude at the orbit, nT, ≥ 0
    ``external_field``         false       add an external (magnetospheric) field
    ``external_amplitude_nT``  20.0        its amplitude, nT, ≥ 0
    ``external_period_h``      24.0        its period, h, (0, 1e4]
    ``jumps_per_day``          0.0         mean rate of measurement jumps (Poisson), ≥ 0; 0 = off
    ``jump_size_nT``           50.0        1σ size of a jump, nT, ≥ 0
    ``orbital_fluctuation_nT`` 0.0         amplitude of a once-per-orbit fluctuation (polar-pass
                                           currents), nT, ≥ 0; 0 = off
    ``rtol``                   1e-12       relative tolerance of the truth integrator, (0, 1e-3]
    ========================== =========== =======================================================
    """

    _TABLE: ClassVar[str] = "truth"

    field_model: str = "IGRF10"
    gravity_model: str = "EGM96"
    gravity_degree: int = 70
    atmosphere: str = "NRLMSIS"
    third_body: str = "DE421"
    srp: str = "shadow"
    crustal_field: bool = False
    crustal_amplitude_nT: float = 5.0
    external_field: bool = False
    external_amplitude_nT: float = 20.0
    external_period_h: float = 24.0
    jumps_per_day: float = 0.0
    jump_size_nT: float = 50.0
    orbital_fluctuation_nT: float = 0.0
    rtol: float = 1e-12

    def __post_init__(self) -> None:
        c = _Check(self, self._TABLE)
        c.choice("field_model", FIELD_MODELS)
        gm = c.choice("gravity_model", tuple(GRAVITY_MODELS))
        c.integer("gravity_degree", lo=0, hi=GRAVITY_MODELS[gm])
        c.choice("atmosphere", ("NRLMSIS", "none"))
        c.choice("third_body", ("DE421", "none"))
        c.choice("srp", ("shadow", "none"))
        c.boolean("crustal_field")
        c.number("crustal_amplitude_nT", lo=0.0, hi=1e5)
        c.boolean("external_field")
        c.number("external_amplitude_nT", lo=0.0, hi=1e5)
        c.number("external_period_h", lo=0.0, hi=1e4, lo_open=True)
        c.number("jumps_per_day", lo=0.0, hi=1e5)
        c.number("jump_size_nT", lo=0.0, hi=1e5)
        c.number("orbital_fluctuation_nT", lo=0.0, hi=1e5)
        c.number("rtol", lo=0.0, hi=1e-3, lo_open=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SensorSpec:
    """``[sensor]`` (truth side): the magnetometer and the attitude that carries it.

    ====================== ================ =====================================================
    key                    default          allowed / meaning
    ====================== ================ =====================================================
    ``noise_nT``           20.0             white noise, 1σ per axis, nT, [0, 1e5]
    ``bias_nT``            [0, 0, 0]        constant bias, body frame, nT, each in [−1e5, 1e5]
    ``attitude``           "nadir"          nadir | inertial (body = J2000)
    ``attitude_noise_deg`` 0.0              attitude knowledge error, 1σ per axis, deg, [0, 180]
    ``seed``               1                random seed, integer in [0, 2⁶³ − 1]
    ``quantisation_nT``    0.01             sensor LSB, nT, [0, 1e4]; 0 = none
    ``saturation_nT``      65000.0          per-axis range ±, nT, (0, 1e7]; beyond → saturated
    ====================== ================ =====================================================
    """

    _TABLE: ClassVar[str] = "sensor"

    noise_nT: float = 20.0
    bias_nT: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude: str = "nadir"
    attitude_noise_deg: float = 0.0
    seed: int = 1
    quantisation_nT: float = 0.01
    saturation_nT: float = 65000.0

    def __post_init__(self) -> None:
        c = _Check(self, self._TABLE)
        c.number("noise_nT", lo=0.0, hi=1e5)
        c.vector("bias_nT", 3, lo=-1e5, hi=1e5)
        c.choice("attitude", ("nadir", "inertial"))
        c.number("attitude_noise_deg", lo=0.0, hi=180.0)
        c.integer("seed", lo=0, hi=2**63 - 1)
        c.number("quantisation_nT", lo=0.0, hi=1e4)
        c.number("saturation_nT", lo=0.0, hi=1e7, lo_open=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class FilterSpec:
    """``[filter]`` (read by ``hil``): the estimator's model and tuning.

    The paper's keys (docs/guide/scenarios.md; the paper's values are the ``tuning = "paper"`` preset):

    ================================ ============== ==============================================
    key                              default        allowed / meaning
    ================================ ============== ==============================================
    ``type``                         "ukf"          ukf | ekf
    ``dynamics``                     "E"            A | B | C | D | E (paper Table 1)
    ``field_model``                  "IGRF9"        ``FIELD_MODELS``; IGRF9 paper regime, IGRF8 realistic
    ``estimate_bias``                "none"         none | x | xyz (body-frame bias states)
    ``tuning``                       "derived"      the preset that fills every tuning key left
                                                    unset: derived (from the models and the orbit,
                                                    hil.estimation.tuning) | paper (the paper's
                                                    literal values)
    ``initial_position_error_km``    [300]*3        initial estimate − truth, J2000, km, |·| ≤ 1e5
    ``initial_velocity_error_m_s``   [0]*3          initial estimate − truth, J2000, m/s, |·| ≤ 1e5
    ``sigma_position_km``            derived        P0 1σ per axis, km, (0, 1e5]; derived: ‖δr‖
                                                    (≥ 1 km); paper: 30
    ``sigma_velocity_m_s``           derived        P0 1σ per axis, m/s, (0, 1e5]; derived:
                                                    max(‖δv‖, n‖δr‖, 1 m/s); paper: 30
    ``sigma_bstar``                  derived        P0 1σ of B*, m²/kg, (0, 10]; derived: 0.3·B*₀;
                                                    paper: 0.001
    ``bstar0``                       derived        initial B*, m²/kg, inside ``bstar_bounds``;
                                                    derived: cd·A/m of ``[spacecraft]``; paper: 0.04
    ``process_noise_acc_m_s2``       derived        σ_w1–3, m/s², [0, 1] (isotropic; setting it
                                                    selects the isotropic form); paper: 1e-5
    ``process_noise_bstar``          1e-5           σ_w4, m²/(kg·s) as in the paper, [0, 1]
    ``process_noise_bias_nT``        0.1            bias random walk 1σ, nT, [0, 1e4]
    ``measurement_noise_nT``         20.0           σ_η, nT, (0, 1e5]
    ``alpha``                        1.0            (0, 10]
    ``beta``                         2.0            [0, 10]
    ``kappa``                        derived        a number or "3-L"; L + κ > 0; derived: 0
                                                    (positive weights); paper: "3-L"
    ================================ ============== ==============================================

    Extra keys (this project):

    ================================ ============== ==============================================
    ``sigma_bias_nT``                50.0           P0 1σ of each bias state, nT, (0, 1e5]
    ``process_noise_acc_rsw_m_s2``   derived        [σ_R, σ_S, σ_W] m/s², each [0, 1]: the acceleration
                                                    noise per axis of the RSW frame (radial,
                                                    along-track, cross-track) of the mean state at
                                                    the start of each prediction; when set it
                                                    replaces the isotropic ``process_noise_acc_m_s2``;
                                                    derived from the gravity the filter's truncation
                                                    drops (docs/robust-defaults.md)
    ``gate_nis``                     derived        reject when NIS = νᵀS⁻¹ν exceeds this, (0, inf];
                                                    inf = no gate.  25 = a 5σ scalar innovation
                                                    (false-reject p ≈ 5.7e-7; 1.6e-5 for 3-D vector)
    ``gate_warmup_updates``          10             first N updates are never gated, [0, 1e9]
    ``acquisition``                  derived        start in acquisition mode (large initial error);
                                                    derived: true; paper: false
    ``acquisition_method``           derived        batch (batch least squares handed over to the
                                                    UKF, hil.estimation.batch) | ukf (the UKF's own
                                                    acquisition mode)
    ``acquisition_arc_h``            derived        the batch arc, h (derived: two revolutions)
    ``acquisition_chi2_max``         2.0            the χ²/dof the batch fit must reach
    ``lock_monitor``                 derived        windowed NIS lock monitor (hil.estimation.lock):
                                                    declares loss and re-acquires
    ``lock_window_h``                derived        its window, h (derived: one revolution)
    ``lock_nis_max``                 2.0            loss when the window's mean NIS/dof exceeds this
    ``acquisition_kappa``            0.0            κ while acquiring (0: positive weights); L+κ > 0
    ``acquisition_underweight``      1.0            factor f ≥ 1 on the sigma-point part of the
                                                    innovation covariance, S = f·P_yy + R; 1 = off
    ``acquisition_exit_sigma_km``    5.0            leave when the RSS position 1σ
                                                    (√trace P_rr) stays below this, km, (0, 1e5] …
    ``acquisition_exit_updates``     30             … for this many consecutive updates, [1, 1e9] …
    ``acquisition_min_h``            0.0            … and not before this elapsed time, h, [0, 1e4]
    ``bstar_bounds``                 [0.0, 1.0]     [lo, hi] m²/kg clamp on the B* estimate (D, E)
    ``eop``                          "paper"        paper: constant UT1−UTC 0.355491 s, x_p
                                                    0.04328″, y_p 0.37783″ (right near 2000-01-01);
                                                    iers: daily values from astropy-iers-data
    ``measurement``                  derived        scalar | scalar_bias | vector; default scalar when
                                                    estimate_bias = none, else scalar_bias
    ``integrator_step_s``            6.0            filter integrator step, s, (0, 600]
    ``gravity_degree``               from case      [0, 70]; A 20, B 2, C 4, D 2, E 4
    ``gravity_order``                from case      [0, degree]; A 20, B 0, C 4, D 0, E 4
    ``case_a_bstar_error``           0.2            Case A: fixed B* = bstar0 · (1 + this), (−1, 10]
                                                    (the paper's "20 % wrong"; bstar0 is then the
                                                    nominal value)
    ``field_model_error``            "derived"      the field model's own error (hil.geomag.model_error:
                                                    σ per degree from the spread of the IGRF
                                                    generations, growing with time since the
                                                    model's epoch): derived = estimated corrections
                                                    to degrees 1–4 with those σ, the rotation of
                                                    the degrees above, and their |B| error in the
                                                    measurement noise; off = none
                                                    (tuning = "paper": off)
    ``consider_field_degree``        derived        corrections to the filter field's Gauss
                                                    coefficients of degrees 1..D (D (D + 2) states),
                                                    0 = off, [0, 6]; derived: 4 with the field
                                                    error model, else 0
    ``field_correction``             derived        how they are flown: "estimate" (updated) or
                                                    "consider" (Schmidt, zero gain); derived:
                                                    estimate with the field error model, else
                                                    consider
    ``field_rotation``               derived        a state ψ (µrad): the rotation about the ITRF z
                                                    axis of the degrees above the corrections;
                                                    derived: on with the field error model
    ``consider_field_sigma_nT``      derived        the corrections' a-priori 1σ, nT, (0, 1e4];
                                                    derived: the error model's σ per degree (3.0
                                                    without it)
    ``field_error_residual_nT``      derived        1σ of |B| added in quadrature to the measurement
                                                    noise for the degrees the corrections leave
                                                    out, nT, [0, 1e4]; derived: the error model's
                                                    degrees above consider_field_degree at the
                                                    orbit (0 without it)
    ``consider_field_start_h``       0.0            switch them on this long after the start, h, and
                                                    not before acquisition ends; until then their σ
                                                    is 1e-6 nT (no effect), [0, 1e4]
    ``estimate_external_field``      false          ring-current state e (nT): external axial dipole +
                                                    induced part (hil.geomag.external), Gauss–Markov
    ``external_field_sigma_nT``      20.0           its stationary 1σ and P0 1σ, nT, (0, 1e4]
    ``external_field_tau_h``         6.0            its correlation time, h, (0, 1e4]
    ``external_field_induction``     0.27           induced/external ratio Q (Langel & Estes 1985),
                                                    [0, 2]
    ``step_window``                  0              persistent-step detector (hil.estimation.gating):
                                                    window N of whitened innovations; 0 = off,
                                                    [0, 10000]; never armed during acquisition
    ``step_threshold_sigma``         4.5            alarm when |Σ z| / √N exceeds this, (0, 100]
    ``step_release_sigma``           2.0            release below this, [0, threshold)
    ``step_max_hold``                150            … or after this many held samples, [1, 1e9]
    ================================ ============== ==============================================
    """

    _TABLE: ClassVar[str] = "filter"

    type: str = "ukf"
    dynamics: str = "E"
    field_model: str = "IGRF9"
    estimate_bias: str = "none"
    initial_position_error_km: tuple[float, float, float] = (300.0, 300.0, 300.0)
    initial_velocity_error_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tuning: str = "derived"
    sigma_position_km: float | None = None
    sigma_velocity_m_s: float | None = None
    sigma_bstar: float | None = None
    bstar0: float | None = None
    process_noise_acc_m_s2: float | None = None
    process_noise_bstar: float = 1e-5
    process_noise_bias_nT: float = 0.1
    measurement_noise_nT: float = 20.0
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float | str | None = None
    sigma_bias_nT: float = 50.0
    process_noise_acc_rsw_m_s2: tuple[float, float, float] | None = None
    gate_nis: float | None = None
    gate_warmup_updates: int = 10
    acquisition: bool | None = None
    acquisition_method: str | None = None
    acquisition_arc_h: float | None = None
    acquisition_chi2_max: float = 2.0
    lock_monitor: bool | None = None
    lock_window_h: float | None = None
    lock_nis_max: float = 2.0
    acquisition_kappa: float = 0.0
    acquisition_underweight: float = 1.0
    acquisition_exit_sigma_km: float = 5.0
    acquisition_exit_updates: int = 30
    acquisition_min_h: float = 0.0
    bstar_bounds: tuple[float, float] = (0.0, 1.0)
    eop: str = "paper"
    measurement: str | None = None
    integrator_step_s: float = 6.0
    gravity_degree: int | None = None
    gravity_order: int | None = None
    case_a_bstar_error: float = 0.2
    field_model_error: str | None = None
    consider_field_degree: int | None = None
    field_correction: str | None = None
    field_rotation: bool | None = None
    consider_field_sigma_nT: float | None = None
    field_error_residual_nT: float | None = None
    consider_field_start_h: float = 0.0
    estimate_external_field: bool = False
    external_field_sigma_nT: float = 20.0
    external_field_tau_h: float = 6.0
    external_field_induction: float = 0.27
    step_window: int = 0
    step_threshold_sigma: float = 4.5
    step_release_sigma: float = 2.0
    step_max_hold: int = 150

    def __post_init__(self) -> None:
        c = _Check(self, self._TABLE)
        c.choice("type", ("ukf", "ekf"))
        c.choice("dynamics", DYNAMICS_CASES)
        c.choice("field_model", FIELD_MODELS)
        bias = c.choice("estimate_bias", tuple(_N_BIAS))
        c.opt_choice("field_model_error", ("derived", "off"))
        c.opt_integer("consider_field_degree", lo=0, hi=6)
        c.opt_choice("field_correction", ("consider", "estimate"))
        c.opt_boolean("field_rotation")
        c.opt_number("consider_field_sigma_nT", lo=0.0, hi=1e4, lo_open=True)
        c.opt_number("field_error_residual_nT", lo=0.0, hi=1e4)
        c.number("consider_field_start_h", lo=0.0, hi=1e4)
        c.boolean("estimate_external_field")
        c.number("external_field_sigma_nT", lo=0.0, hi=1e4, lo_open=True)
        c.number("external_field_tau_h", lo=0.0, hi=1e4, lo_open=True)
        c.number("external_field_induction", lo=0.0, hi=2.0)
        c.integer("step_window", lo=0, hi=10000)
        thr = c.number("step_threshold_sigma", lo=0.0, hi=100.0, lo_open=True)
        rel = c.number("step_release_sigma", lo=0.0, hi=100.0)
        if not rel < thr:
            raise ConfigError(f"filter.step_release_sigma = {_show(rel)}: must be below step_threshold_sigma "
                              f"({_show(thr)})", key="filter.step_release_sigma")
        c.integer("step_max_hold", lo=1, hi=10**9)
        c.vector("initial_position_error_km", 3, lo=-1e5, hi=1e5)
        c.vector("initial_velocity_error_m_s", 3, lo=-1e5, hi=1e5)
        c.choice("tuning", ("derived", "paper"))
        c.opt_number("sigma_position_km", lo=0.0, hi=1e5, lo_open=True)
        c.opt_number("sigma_velocity_m_s", lo=0.0, hi=1e5, lo_open=True)
        c.opt_number("sigma_bstar", lo=0.0, hi=10.0, lo_open=True)
        b0 = c.opt_number("bstar0", lo=0.0, hi=10.0)
        c.opt_number("process_noise_acc_m_s2", lo=0.0, hi=1.0)
        c.number("process_noise_bstar", lo=0.0, hi=1.0)
        c.number("process_noise_bias_nT", lo=0.0, hi=1e4)
        c.number("measurement_noise_nT", lo=0.0, hi=1e5, lo_open=True)
        c.number("alpha", lo=0.0, hi=10.0, lo_open=True)
        c.number("beta", lo=0.0, hi=10.0)
        if self.kappa is None:
            pass
        elif isinstance(self.kappa, str):
            if self.kappa != _KAPPA_3_MINUS_L:
                raise ConfigError(f"filter.kappa = {_show(self.kappa)}: allowed a number or '3-L'",
                                  key="filter.kappa")
        else:
            kappa = _number(self.kappa, "filter.kappa", lo=-1e6, hi=1e6)
            object.__setattr__(self, "kappa", kappa)
            if self.L + kappa <= 0.0:
                raise ConfigError(f"filter.kappa = {_show(kappa)}: L + kappa must be > 0 (L = {self.L})",
                                  key="filter.kappa")
        c.number("sigma_bias_nT", lo=0.0, hi=1e5, lo_open=True)
        c.opt_vector("process_noise_acc_rsw_m_s2", 3, lo=0.0, hi=1.0)
        c.opt_number("gate_nis", lo=0.0, lo_open=True, allow_inf=True)
        c.integer("gate_warmup_updates", lo=0, hi=10**9)
        if self.acquisition is not None:
            c.boolean("acquisition")
        c.opt_choice("acquisition_method", ("batch", "ukf"))
        c.opt_number("acquisition_arc_h", lo=0.05, hi=48.0)
        c.number("acquisition_chi2_max", lo=1.0, hi=1e6)
        if self.lock_monitor is not None:
            c.boolean("lock_monitor")
        c.opt_number("lock_window_h", lo=0.05, hi=100.0)
        c.number("lock_nis_max", lo=1.0, hi=1e6)
        ak = c.number("acquisition_kappa", lo=-1e6, hi=1e6)
        if self.L + ak <= 0.0:
            raise ConfigError(f"filter.acquisition_kappa = {_show(ak)}: L + kappa must be > 0 (L = {self.L})",
                              key="filter.acquisition_kappa")
        c.number("acquisition_underweight", lo=1.0, hi=1e6)
        c.number("acquisition_exit_sigma_km", lo=0.0, hi=1e5, lo_open=True)
        c.integer("acquisition_exit_updates", lo=1, hi=10**9)
        c.number("acquisition_min_h", lo=0.0, hi=1e4)
        lo, hi = c.vector("bstar_bounds", 2, lo=0.0, hi=10.0)
        if not lo < hi:
            raise ConfigError(f"filter.bstar_bounds = {_show([lo, hi])}: need lower < upper",
                              key="filter.bstar_bounds")
        if self.has_bstar and b0 is not None and not lo <= b0 <= hi:
            raise ConfigError(f"filter.bstar0 = {_show(b0)}: must lie inside bstar_bounds [{lo:g}, {hi:g}]",
                              key="filter.bstar0")
        c.choice("eop", ("paper", "iers"))
        meas = c.opt_choice("measurement", ("scalar", "scalar_bias", "vector"))
        if meas == "scalar" and bias != "none":
            raise ConfigError(f"filter.measurement = 'scalar': estimate_bias = {bias!r} needs 'scalar_bias' "
                              "or 'vector'", key="filter.measurement")
        if meas == "scalar_bias" and bias == "none":
            raise ConfigError("filter.measurement = 'scalar_bias': needs estimate_bias = 'x' or 'xyz' "
                              "(or use 'scalar')", key="filter.measurement")
        c.number("integrator_step_s", lo=0.0, hi=600.0, lo_open=True)
        c.opt_integer("gravity_degree", lo=0, hi=GRAVITY_MODELS["JGM3"])
        c.opt_integer("gravity_order", lo=0, hi=GRAVITY_MODELS["JGM3"])
        if self.resolved_gravity_order > self.resolved_gravity_degree:
            raise ConfigError(
                f"filter.gravity_order = {self.resolved_gravity_order}: must be ≤ gravity_degree = "
                f"{self.resolved_gravity_degree}",
                key="filter.gravity_order",
            )
        c.number("case_a_bstar_error", lo=-1.0, hi=10.0, lo_open=True)

    # ---- derived quantities ---------------------------------------------------------------------
    @property
    def has_bstar(self) -> bool:
        """True for Cases D and E, whose state carries B*."""
        return self.dynamics in ("D", "E")

    @property
    def n_bias(self) -> int:
        """Number of bias states: 0 (none), 1 (x), 3 (xyz)."""
        return _N_BIAS[self.estimate_bias]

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
        """``consider_field_degree``, or when unset :data:`DERIVED_CORRECTION_DEGREE` with the field error
        model and 0 without."""
        if self.consider_field_degree is not None:
            return int(self.consider_field_degree)
        return DERIVED_CORRECTION_DEGREE if self.field_model_error_on else 0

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
        """n = 6 (r, v) + 1 (B*, Cases D–E) + n_bias + n_external + n_consider."""
        return 6 + int(self.has_bstar) + self.n_bias + self.n_external + self.n_consider

    @property
    def process_noise_dim(self) -> int:
        """q = 3 (accelerations) + 1 (B*, Cases D–E) + n_bias + n_external."""
        return 3 + int(self.has_bstar) + self.n_bias + self.n_external

    @property
    def augmented_dim(self) -> int:
        """L = n + q (process noise augmented, measurement noise additive)."""
        return self.state_dim + self.process_noise_dim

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


@dataclasses.dataclass(frozen=True, kw_only=True)
class Scenario:
    """One scenario file.  ``epoch_utc`` is the TOML key ``epoch`` (ISO 8601 string ending in Z).

    Required: ``name``, ``epoch``, ``duration_h``, ``sample_interval_s``, ``[orbit]``; the other
    tables default to their dataclass defaults.

    ========================== =========== =======================================================
    key                        default     allowed / meaning
    ========================== =========== =======================================================
    ``name``                   required    1–64 characters ``[A-Za-z0-9_.-]`` (the zenoh
                                           ``<spacecraft>`` segment)
    ``epoch``                  required    UTC, ``YYYY-MM-DDTHH:MM:SS[.ffffff]Z``
    ``duration_h``             required    arc length, h, (0, 1440]
    ``sample_interval_s``      required    sample cadence, s, (0, 86400]
    ========================== =========== =======================================================
    """

    _TABLE: ClassVar[str] = ""

    name: str
    epoch_utc: str = dataclasses.field(metadata={"toml": "epoch"})
    duration_h: float
    sample_interval_s: float
    orbit: OrbitSpec
    spacecraft: SpacecraftSpec = dataclasses.field(default_factory=SpacecraftSpec)
    truth: TruthSpec = dataclasses.field(default_factory=TruthSpec)
    sensor: SensorSpec = dataclasses.field(default_factory=SensorSpec)
    filter: FilterSpec = dataclasses.field(default_factory=FilterSpec)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_RE.fullmatch(self.name):
            raise ConfigError(f"name = {_show(self.name)}: 1–64 characters of A–Z a–z 0–9 _ . -, "
                              "starting with a letter or digit", key="name")
        object.__setattr__(self, "epoch_utc", _epoch(self.epoch_utc))
        c = _Check(self, self._TABLE)
        c.number("duration_h", lo=0.0, hi=1440.0, lo_open=True)
        dt = c.number("sample_interval_s", lo=0.0, hi=86400.0, lo_open=True)
        if dt > self.duration_h * 3600.0:
            raise ConfigError(f"sample_interval_s = {_show(dt)}: longer than the arc (duration_h = "
                              f"{self.duration_h:g})", key="sample_interval_s")
        for f in dataclasses.fields(self):
            if f.name in _TABLE_CLASSES and not isinstance(getattr(self, f.name), _TABLE_CLASSES[f.name]):
                raise ConfigError(f"{f.name}: expected a {_TABLE_CLASSES[f.name].__name__}", key=f.name)

    @property
    def epoch_datetime(self) -> _dt.datetime:
        """The epoch as an aware UTC ``datetime``."""
        return _dt.datetime.fromisoformat(self.epoch_utc)

    @property
    def duration_s(self) -> float:
        """Arc length, s."""
        return self.duration_h * 3600.0

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict with the TOML key names (``epoch``), lists for vectors, ``None`` omitted.

        ``parse_scenario(s.to_dict()) == s``.
        """
        return _to_dict(self)

    def to_toml(self) -> str:
        """Canonical TOML text: top-level keys, then [orbit], [spacecraft], [truth], [sensor], [filter]
        in field order, every stored value written (``None`` = derived default omitted).

        ``parse_scenario(s.to_toml()) == s``.
        """
        d = self.to_dict()
        lines = ["# magnav-hil scenario (canonical dump of hil.scenario.Scenario)"]
        tables: list[tuple[str, dict[str, Any]]] = []
        for k, v in d.items():
            if isinstance(v, dict):
                tables.append((k, v))
            else:
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for tname, table in tables:
            lines.append("")
            lines.append(f"[{_toml_key(tname)}]")
            for k, v in table.items():
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        return "\n".join(lines) + "\n"


_TABLE_CLASSES: dict[str, type] = {
    "orbit": OrbitSpec,
    "spacecraft": SpacecraftSpec,
    "truth": TruthSpec,
    "sensor": SensorSpec,
    "filter": FilterSpec,
}


def _epoch(value: Any) -> str:
    """Check the epoch and return it as an ISO string ending in ``Z``."""
    if isinstance(value, _dt.datetime):
        off = value.utcoffset()
        if off is None or off != _dt.timedelta(0):
            raise ConfigError(f"epoch = {_show(value)}: must be UTC (end in Z)", key="epoch")
        frac = f".{value.microsecond:06d}" if value.microsecond else ""
        value = value.strftime("%Y-%m-%dT%H:%M:%S") + frac + "Z"
    if not isinstance(value, str) or not _EPOCH_RE.fullmatch(value):
        raise ConfigError(f"epoch = {_show(value)}: expected UTC 'YYYY-MM-DDTHH:MM:SS[.ffffff]Z'",
                          key="epoch")
    try:
        t = _dt.datetime.fromisoformat(value)
    except ValueError as exc:
        raise ConfigError(f"epoch = {_show(value)}: not a valid date-time ({exc}; leap second 60 is not "
                          "accepted)", key="epoch") from None
    if not 1900 <= t.year <= 2100:
        raise ConfigError(f"epoch = {_show(value)}: year must be in [1900, 2100]", key="epoch")
    return value


# --------------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------------


def _build(cls: type, table: Any, prefix: str) -> Any:
    """Check a table's keys (unknown first, then missing) and construct ``cls`` (which validates)."""
    where = prefix or "the top level"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix} = {_show(table)}: expected a table [{prefix}]", key=prefix or None)
    names = {_toml_name(f): f for f in dataclasses.fields(cls)}
    allowed = sorted(names)
    for k in table:
        if not isinstance(k, str):
            raise ConfigError(f"{where}: key {_show(k)} is not a string", key=prefix or None)
        if k not in names:
            dotted = f"{prefix}.{k}" if prefix else k
            close = difflib.get_close_matches(k, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{dotted}: unknown key{hint}; allowed: {', '.join(allowed)}", key=dotted)
    for tname, f in names.items():
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required and tname not in table:
            dotted = f"{prefix}.{tname}" if prefix else tname
            raise ConfigError(f"{dotted}: missing required key", key=dotted)
    kwargs: dict[str, Any] = {}
    for tname, value in table.items():
        f = names[tname]
        dotted = f"{prefix}.{tname}" if prefix else tname
        if f.name in _TABLE_CLASSES and not prefix:
            kwargs[f.name] = _build(_TABLE_CLASSES[f.name], value, dotted)
        else:
            if isinstance(value, Mapping):
                raise ConfigError(f"{dotted}: expected a value, not a table", key=dotted)
            kwargs[f.name] = value
    return cls(**kwargs)


def parse_scenario(text_or_dict: str | bytes | Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Parse TOML text (or an already parsed mapping) into a validated :class:`Scenario`.

    Every failure is a :class:`ConfigError` whose message starts with ``source`` and names the
    dotted key; TOML syntax errors carry tomllib's line and column.
    """
    if isinstance(text_or_dict, bytes):
        try:
            text_or_dict = text_or_dict.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{source}: not UTF-8 text ({exc})") from None
    if isinstance(text_or_dict, str):
        try:
            data: Any = tomllib.loads(text_or_dict)
        except tomllib.TOMLDecodeError as exc:
            where = ""
            if "(at end of document)" in str(exc):  # tomllib gives no line there: add the last one
                where = f" (line {text_or_dict.count(chr(10)) + 1})"
            raise ConfigError(f"{source}: TOML syntax error: {exc}{where}") from None
        except RecursionError:
            raise ConfigError(f"{source}: TOML syntax error: nesting too deep") from None
    elif isinstance(text_or_dict, Mapping):
        data = text_or_dict
    else:
        raise ConfigError(f"{source}: expected TOML text or a mapping, got {type(text_or_dict).__name__}")
    try:
        scenario: Scenario = _build(Scenario, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}", key=exc.key) from None
    except RecursionError:
        raise ConfigError(f"{source}: value nesting too deep") from None
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Read and parse a scenario file; an unreadable file is a :class:`ConfigError` too."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read scenario file ({exc.strerror or exc})") from None
    return parse_scenario(raw, source=str(p))


# --------------------------------------------------------------------------------------------------
# writing (a small TOML writer for the value types a Scenario holds)
# --------------------------------------------------------------------------------------------------


def _to_dict(obj: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v):
            out[_toml_name(f)] = _to_dict(v)
        elif isinstance(v, tuple):
            out[_toml_name(f)] = list(v)
        else:
            out[_toml_name(f)] = v
    return out


_BARE_KEY_RE = re.compile(r"[A-Za-z0-9_\-]+")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY_RE.fullmatch(k) else _toml_string(k)


def _toml_string(s: str) -> str:
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            raise ValueError("NaN has no place in a scenario")  # unreachable: validation rejects NaN
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest round-tripping form; valid TOML (1e-05, 600.0, 1e+16)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")

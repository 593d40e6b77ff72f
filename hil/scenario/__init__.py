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
    ... [filter.acquisition]
    ... method = "batch"
    ... ''')
    >>> s.filter.dynamics, s.filter.acquisition_method, s.filter.L, s.filter.resolved_kappa
    ('E', 'batch', 36, 0.0)
    >>> parse_scenario(s.to_toml()) == s
    True

The package:

* :mod:`~hil.scenario.schema`: how a key is declared (type, default or derived, range or choices,
  unit, doc, table and sub-table), checked and named;
* :mod:`~hil.scenario.specs` and :mod:`~hil.scenario.filter_spec`: the tables as frozen dataclasses,
  one declared field per key (the reference page docs/reference/scenario.md is generated from them);
* :mod:`~hil.scenario.parse`: reading TOML text or a mapping; :mod:`~hil.scenario.toml_writer`:
  writing it back.

Rules
-----
* Unknown keys, at any level, are an error naming the dotted key (``filter.dynamic``) and the
  allowed keys; a wrong type, a value out of range or not among the allowed values names the key
  and what is allowed; a missing required key is named.  Everything raises
  :class:`hil.errors.ConfigError` (``.key`` = dotted key), which the CLIs map to exit code 2.
* Missing optional keys take their declared defaults.  Integers are accepted where a float is
  expected (``duration_h = 48``), never the reverse; booleans are never numbers.  NaN is never
  accepted, ±inf only where said.
* Optional keys whose default is *derived* (``orbit.eccentricity``, ``filter.measurement``,
  ``filter.gravity_degree``/``gravity_order``, the tuning keys) are stored as ``None`` and resolved
  by properties (``eccentricity_value``, ``resolved_measurement``, ...) or the tuning preset, so
  ``dataclasses.replace(f, dynamics="B")`` re-derives them.  Every dataclass validates itself in
  ``__post_init__``, so ``replace`` checks too.
* The keys of a ``[filter]`` sub-table keep their attribute names on :class:`FilterSpec`
  (``[filter.acquisition] arc_h`` is ``FilterSpec.acquisition_arc_h``); their flat spelling in
  ``[filter]`` is still read, with a :class:`DeprecationWarning` (:mod:`~hil.scenario.parse`).
"""

from __future__ import annotations

from hil.scenario.constants import (
    DEFAULT_GRAVITY_BY_CASE,
    DERIVED_CORRECTION_DEGREE,
    DERIVED_CORRECTION_DEGREE_VECTOR,
    DYNAMICS_CASES,
    EARTH_RADIUS_KM,
    ECCENTRICITY_TOLERANCE,
    FIELD_MODELS,
    GRAVITY_MODELS,
    MAX_APOGEE_ALTITUDE_KM,
    MIN_PERIGEE_ALTITUDE_KM,
)
from hil.scenario.filter_spec import FILTER_SUBTABLES, FilterSpec, state_dimensions
from hil.scenario.parse import load_scenario, parse_scenario
from hil.scenario.specs import OrbitSpec, Scenario, SensorSpec, SpacecraftSpec, TruthSpec

__all__ = [
    "Scenario",
    "OrbitSpec",
    "SpacecraftSpec",
    "TruthSpec",
    "SensorSpec",
    "FilterSpec",
    "load_scenario",
    "parse_scenario",
    "state_dimensions",
    "FIELD_MODELS",
    "FILTER_SUBTABLES",
    "DYNAMICS_CASES",
    "DEFAULT_GRAVITY_BY_CASE",
    "DERIVED_CORRECTION_DEGREE",
    "DERIVED_CORRECTION_DEGREE_VECTOR",
    "EARTH_RADIUS_KM",
    "ECCENTRICITY_TOLERANCE",
    "GRAVITY_MODELS",
    "MAX_APOGEE_ALTITUDE_KM",
    "MIN_PERIGEE_ALTITUDE_KM",
]

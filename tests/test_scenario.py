"""The scenario reader (hil.scenario): examples, defaults, derived sizes, errors, round trip, fuzzing."""

from __future__ import annotations

import dataclasses
import math
import tomllib
import warnings
from pathlib import Path
from typing import Any

import erfa
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.data import data_path
from hil.errors import ConfigError
from hil.scenario import (
    EARTH_RADIUS_KM,
    FIELD_MODELS,
    FilterSpec,
    OrbitSpec,
    Scenario,
    SensorSpec,
    load_scenario,
    parse_scenario,
)

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
TABLE2 = SCENARIOS / "table2-600km-caseE.toml"
MAGSAT = SCENARIOS / "magsat-1980-02-02.toml"

MINIMAL = """
name = "m"
epoch = "2000-01-01T12:00:00Z"
duration_h = 48.0
sample_interval_s = 30.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
"""


def minimal(**tables: dict[str, Any]) -> dict[str, Any]:
    """The minimal document as a dict, with tables merged in."""
    d: dict[str, Any] = tomllib.loads(MINIMAL)
    for name, content in tables.items():
        d.setdefault(name, {}).update(content)
    return d


def with_value(table: str, key: str, value: Any) -> dict[str, Any]:
    """The minimal document with ``key = value`` in ``table`` (dotted: ``filter.acquisition``; "": top)."""
    d = minimal()
    target = d
    for part in filter(None, table.split(".")):
        target = target.setdefault(part, {})
    target[key] = value
    return d


def config_error(doc: Any) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_scenario(doc, source="test.toml")
    assert str(info.value).startswith("test.toml: ")
    return info.value


# ------------------------------------------------------------------------------------------------
# the example files
# ------------------------------------------------------------------------------------------------


def test_table2_example_is_the_spec_example() -> None:
    s = load_scenario(TABLE2)
    assert s.name == "table2-600km-caseE"
    assert s.epoch_utc == "2000-01-01T12:00:00Z"
    assert (s.duration_h, s.sample_interval_s) == (48.0, 30.0)
    assert s.orbit.perigee_altitude_km == 600.0 and s.orbit.eccentricity == 0.0
    assert s.orbit.semi_major_axis_m == pytest.approx(6978137.0, abs=1e-6)
    assert s.orbit.inclination_deg == 98.3
    assert s.spacecraft.bstar_m2_kg == pytest.approx(0.04)  # = the filter's bstar0, as in the paper
    assert s.truth.field_model == "IGRF10"
    assert s.sensor.bias_nT == (0.0, 0.0, 0.0) and s.sensor.attitude == "nadir" and s.sensor.seed == 1
    f = s.filter
    assert (f.type, f.dynamics, f.field_model, f.estimate_bias) == ("ukf", "E", "IGRF9", "none")
    assert f.initial_position_error_km == (300.0, 300.0, 300.0)
    assert (f.alpha, f.beta, f.kappa) == (1.0, 2.0, "3-L")
    # 7 states + 4 process-noise inputs, and the field error model's 24 degree-1–4 corrections and rotation
    assert (f.L, f.resolved_kappa, f.n_consider) == (36, -33.0, 25)
    # the vector measurement: corrections to degree 6 (48) and the rotation; an explicit degree wins
    fv = dataclasses.replace(f, measurement="vector")
    assert (fv.resolved_consider_degree, fv.n_consider) == (6, 49)
    assert dataclasses.replace(fv, consider_field_degree=3).n_consider == 16
    assert dataclasses.replace(fv, field_model_error="off").resolved_consider_degree == 0


def test_magsat_example() -> None:
    s = load_scenario(MAGSAT)
    o = s.orbit
    assert s.epoch_utc == "1980-02-02T00:00:00Z" and s.sample_interval_s == 12.0 and s.duration_h >= 36.0
    r_p, r_a = EARTH_RADIUS_KM + 351.0, EARTH_RADIUS_KM + 578.0
    assert o.eccentricity_value == pytest.approx((r_a - r_p) / (r_a + r_p), rel=1e-12)
    assert o.eccentricity_value == pytest.approx(0.017, abs=0.001)
    assert o.perigee_altitude_m == pytest.approx(351e3, abs=1e-6)
    assert o.apogee_altitude_m == pytest.approx(578e3, abs=1e-6)
    assert o.inclination_deg == 96.8
    # dawn–dusk: the orbit plane is near the terminator, i.e. its normal near the Sun line.
    pvh, _ = erfa.epv00(2444271.5, 0.0)  # 1980-02-02T00 (TDB ≈ UTC + 51 s: irrelevant here)
    sun = -np.asarray(pvh["p"])
    sun /= np.linalg.norm(sun)
    i, raan = np.radians(o.inclination_deg), np.radians(o.raan_deg)
    normal = np.array([np.sin(i) * np.sin(raan), -np.sin(i) * np.cos(raan), np.cos(i)])
    assert np.degrees(np.arccos(abs(normal @ sun))) < 15.0
    t, f = s.truth, s.filter
    assert (t.field_model, t.crustal_field, t.external_field) == ("IGRF14", True, True)
    assert t.jumps_per_day > 0.0
    assert (f.field_model, f.estimate_bias, f.acquisition) == ("IGRF3", "none", True)
    assert math.hypot(*f.initial_position_error_km) == pytest.approx(1000.0, rel=0.01)
    assert math.hypot(*f.initial_velocity_error_m_s) == pytest.approx(1000.0, rel=0.01)
    assert f.L + f.acquisition_kappa > 0 and f.acquisition_kappa >= 0.0  # positive weights while acquiring


def test_rsw_process_noise_round_trips_and_defaults_to_isotropic() -> None:
    assert parse_scenario(minimal()).filter.process_noise_acc_rsw_m_s2 is None
    s = parse_scenario(minimal(filter={"process_noise_acc_rsw_m_s2": [1e-4, 2e-6, 5e-5]}))
    assert s.filter.process_noise_acc_rsw_m_s2 == (1e-4, 2e-6, 5e-5)
    assert parse_scenario(s.to_toml()) == s and "process_noise_acc_rsw_m_s2 = [" in s.to_toml()
    assert "process_noise_acc_rsw_m_s2" not in parse_scenario(minimal()).to_toml()
    exc = config_error(minimal(filter={"process_noise_acc_rsw_m_s2": [1e-5, -1e-6, 1e-5]}))
    assert exc.key == "filter.process_noise_acc_rsw_m_s2[1]" and "must be in [0, 1]" in str(exc)


@pytest.mark.parametrize("path", [TABLE2, MAGSAT], ids=["table2", "magsat"])
def test_round_trip(path: Path) -> None:
    s = load_scenario(path)
    text = s.to_toml()
    assert parse_scenario(text) == s
    assert parse_scenario(s.to_dict()) == s
    assert parse_scenario(text).to_toml() == text  # canonical: a fixed point


def test_field_models_are_vendored() -> None:
    for name in FIELD_MODELS:
        assert data_path("igrf", f"{name}.shc").is_file()


# ------------------------------------------------------------------------------------------------
# defaults and derived quantities
# ------------------------------------------------------------------------------------------------


def test_defaults() -> None:
    s = parse_scenario(MINIMAL)
    assert s.spacecraft.cd == 2.0 and s.spacecraft.area_to_mass_m2_kg == 0.02 and s.spacecraft.cr == 1.0
    assert s.orbit.eccentricity is None and s.orbit.eccentricity_value == 0.0
    assert (s.orbit.raan_deg, s.orbit.arg_perigee_deg, s.orbit.true_anomaly_deg) == (0.0, 0.0, 0.0)
    t = s.truth
    assert (t.field_model, t.gravity_model, t.gravity_degree) == ("IGRF10", "EGM96", 70)
    assert (t.atmosphere, t.third_body, t.srp, t.rtol) == ("NRLMSIS", "DE421", "shadow", 1e-12)
    assert not t.crustal_field and not t.external_field and t.jumps_per_day == 0.0
    assert s.sensor == SensorSpec()
    assert (s.sensor.noise_nT, s.sensor.quantisation_nT, s.sensor.saturation_nT) == (20.0, 0.01, 65000.0)
    f = s.filter
    assert f == FilterSpec()
    # tuning keys are unset: hil.estimation.tuning derives them (tests/test_tuning.py)
    assert f.tuning == "derived"
    assert (f.process_noise_acc_m_s2, f.process_noise_acc_rsw_m_s2, f.kappa, f.gate_nis) == (None,) * 4
    assert (f.sigma_position_km, f.sigma_velocity_m_s, f.sigma_bstar, f.bstar0) == (None,) * 4
    assert (f.process_noise_bstar, f.process_noise_bias_nT) == (1e-5, 0.1)
    assert (f.integrator_step_s, f.eop, f.acquisition, f.lock_monitor) == (6.0, "paper", None, None)
    assert f.acquisition_on and f.lock_monitor_on and f.acquisition_method is None
    assert f.acquisition_underweight == 1.0 and f.case_a_bstar_error == 0.2
    assert f.resolved_measurement == "scalar" and f.measurement_dim == 1
    # the paper's preset: the literal tuning (hil.estimation.tuning.PAPER_TUNING)
    from hil.estimation.tuning import resolve_filter_spec

    p = resolve_filter_spec(parse_scenario({**tomllib.loads(MINIMAL), "filter": {"tuning": "paper"}}))
    assert (p.process_noise_acc_m_s2, p.process_noise_acc_rsw_m_s2) == (1e-5, None)
    assert (p.kappa, p.gate_nis) == ("3-L", 25.0)
    assert (p.sigma_position_km, p.sigma_velocity_m_s, p.sigma_bstar, p.bstar0) == (30.0, 30.0, 0.001, 0.04)
    assert not p.acquisition_on and not p.lock_monitor_on
    assert p.case_a_bstar_m2_kg == pytest.approx(0.048)


@pytest.mark.parametrize(
    ("dynamics", "bias", "n", "q", "L"),
    [
        ("A", "none", 6, 3, 9),
        ("B", "none", 6, 3, 9),
        ("C", "none", 6, 3, 9),
        ("D", "none", 7, 4, 11),
        ("E", "none", 7, 4, 11),
        ("E", "x", 8, 5, 13),
        # E + three-axis bias: the paper has no such row; n + q = (7 + 3) + (4 + 3).
        ("E", "xyz", 10, 7, 17),
        ("B", "x", 7, 4, 11),
    ],
)
def test_dimensions_per_case(dynamics: str, bias: str, n: int, q: int, L: int) -> None:
    f = FilterSpec(dynamics=dynamics, estimate_bias=bias, tuning="paper")
    assert (f.state_dim, f.process_noise_dim, f.L, f.augmented_dim) == (n, q, L, L)
    assert f.n_bias == {"none": 0, "x": 1, "xyz": 3}[bias]
    assert f.resolved_kappa == 3.0 - L
    assert FilterSpec(dynamics=dynamics, estimate_bias=bias).resolved_kappa == 0.0
    assert f.resolved_measurement == ("scalar" if bias == "none" else "scalar_bias")


@pytest.mark.parametrize(
    ("dynamics", "degree", "order"), [("A", 20, 20), ("B", 2, 0), ("C", 4, 4), ("D", 2, 0), ("E", 4, 4)]
)
def test_gravity_per_case(dynamics: str, degree: int, order: int) -> None:
    f = FilterSpec(dynamics=dynamics)
    assert (f.resolved_gravity_degree, f.resolved_gravity_order) == (degree, order)
    g = FilterSpec(dynamics=dynamics, gravity_degree=8, gravity_order=3)
    assert (g.resolved_gravity_degree, g.resolved_gravity_order) == (8, 3)


def test_replace_rederives_and_revalidates() -> None:
    e = FilterSpec()
    b = dataclasses.replace(e, dynamics="B")
    assert (b.resolved_gravity_degree, b.resolved_gravity_order, b.L) == (2, 0, 9 + 25)
    with pytest.raises(ConfigError, match=r"filter\.dynamics = 'F': allowed A, B, C, D, E"):
        dataclasses.replace(e, dynamics="F")


def test_numeric_kappa_and_int_to_float() -> None:
    s = parse_scenario(minimal(filter={"kappa": 0}, orbit={"inclination_deg": 98}))
    assert s.filter.kappa == 0.0 and isinstance(s.filter.kappa, float) and s.filter.resolved_kappa == 0.0
    assert isinstance(s.orbit.inclination_deg, float)


def test_orbit_size_and_shape_variants() -> None:
    a_km = EARTH_RADIUS_KM + 700.0
    o = OrbitSpec(semi_major_axis_km=a_km, eccentricity=0.01, inclination_deg=50.0)
    assert o.semi_major_axis_m == pytest.approx(a_km * 1e3)
    assert o.perigee_altitude_m == pytest.approx((a_km * 0.99 - EARTH_RADIUS_KM) * 1e3)
    o2 = OrbitSpec(semi_major_axis_km=a_km, apogee_altitude_km=800.0, inclination_deg=50.0)
    assert o2.eccentricity_value == pytest.approx((EARTH_RADIUS_KM + 800.0) / a_km - 1.0)
    assert o2.apogee_altitude_m == pytest.approx(800e3)
    # consistent eccentricity and apogee are accepted
    e = o2.eccentricity_value
    OrbitSpec(semi_major_axis_km=a_km, apogee_altitude_km=800.0, eccentricity=e + 5e-6, inclination_deg=50.0)


def test_epoch_as_toml_datetime() -> None:
    text = MINIMAL.replace('epoch = "2000-01-01T12:00:00Z"', "epoch = 2000-01-01T12:00:00.5Z")
    s = parse_scenario(text)
    assert s.epoch_utc == "2000-01-01T12:00:00.500000Z"
    assert s.epoch_datetime.utcoffset() is not None and s.epoch_datetime.microsecond == 500000


def test_gate_inf_round_trips() -> None:
    s = parse_scenario(minimal(filter={"gate_nis": math.inf}))
    assert parse_scenario(s.to_toml()) == s and "gate_nis = inf" in s.to_toml()


# ------------------------------------------------------------------------------------------------
# the sub-tables of [filter] and the flat spellings
# ------------------------------------------------------------------------------------------------

SUBTABLES = MINIMAL + """
[filter]
dynamics = "D"

[filter.acquisition]
enabled = true
method = "ukf"
arc_h = 3.0
underweight = 2.0

[filter.lock]
monitor = false

[filter.field_error]
model = "off"
degree = 2
correction = "consider"

[filter.external_field]
estimate = true
tau_h = 3.0

[filter.step_detector]
window = 12
max_hold = 40
"""

#: The same filter in the flat spellings (attribute names).
FLAT = {"dynamics": "D", "acquisition": True, "acquisition_method": "ukf", "acquisition_arc_h": 3.0,
        "acquisition_underweight": 2.0, "lock_monitor": False, "field_model_error": "off",
        "consider_field_degree": 2, "field_correction": "consider", "estimate_external_field": True,
        "external_field_tau_h": 3.0, "step_window": 12, "step_max_hold": 40}


def test_subtables_are_the_attributes() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = parse_scenario(SUBTABLES)
        assert parse_scenario(minimal(filter=FLAT)) == s  # a mapping: either spelling, no warning
    assert s.filter == FilterSpec(**FLAT)
    bodies = (("acquisition", 'enabled = true\nmethod = "ukf"\narc_h = 3.0\nunderweight = 2.0'),
              ("lock", "monitor = false"),
              ("field_error", 'model = "off"\ndegree = 2\ncorrection = "consider"'),
              ("external_field", "estimate = true\ntau_h = 3.0"),
              ("step_detector", "window = 12\nmax_hold = 40"))
    dotted = MINIMAL + '[filter]\ndynamics = "D"\n' + "".join(
        f"{sub}.{line}\n" for sub, body in bodies for line in body.splitlines())
    assert parse_scenario(dotted) == s  # dotted keys in [filter] are the same table


def test_writer_uses_the_subtables_and_to_dict_the_flat_spellings() -> None:
    s = parse_scenario(SUBTABLES)
    text = s.to_toml()
    for sub in ("acquisition", "lock", "field_error", "external_field", "step_detector"):
        assert f"\n[filter.{sub}]\n" in text
    assert "\narc_h = 3.0\n" in text and "acquisition_arc_h" not in text and "step_window" not in text
    assert text.index("\n[filter]\n") < text.index("\n[filter.acquisition]\n")
    d = s.to_dict()["filter"]
    assert d["acquisition_arc_h"] == 3.0 and d["acquisition"] is True and "arc_h" not in d
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse_scenario(text) == s and parse_scenario(s.to_dict()) == s


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("acquisition_arc_h = 3.0", r"filter\.acquisition_arc_h is deprecated: write arc_h in "
                                    r"\[filter\.acquisition\] \(or acquisition\.arc_h in \[filter\]\)"),
        ("acquisition = false", r"filter\.acquisition = true\|false is deprecated: write enabled in "
                                r"\[filter\.acquisition\]"),
        ("step_window = 10", r"filter\.step_window is deprecated: write window in \[filter\.step_detector\]"),
        ("consider_field_degree = 2", r"filter\.consider_field_degree is deprecated: write degree in "
                                      r"\[filter\.field_error\]"),
        ("estimate_external_field = true", r"filter\.estimate_external_field is deprecated: write estimate "
                                           r"in \[filter\.external_field\]"),
        ("lock_nis_max = 3.0", r"filter\.lock_nis_max is deprecated: write nis_max in \[filter\.lock\]"),
    ],
)
def test_flat_spelling_in_a_file_is_deprecated(tmp_path: Path, line: str, message: str) -> None:
    text = MINIMAL + "[filter]\n" + line + "\n"
    with pytest.warns(DeprecationWarning, match="^test.toml: " + message) as record:
        s = parse_scenario(text, source="test.toml")
    assert len(record) == 1
    name = line.split(" = ")[0]
    assert getattr(s.filter, name) == tomllib.loads(line)[name]
    p = tmp_path / "flat.toml"
    p.write_text(text, encoding="utf-8")
    with pytest.warns(DeprecationWarning, match=message):
        assert load_scenario(p) == s


def test_the_command_line_shows_the_deprecation_once_per_file(tmp_path: Path) -> None:
    """Python hides DeprecationWarning outside __main__: the CLIs show the scenario's own, as a line."""
    import io

    from hil.errors import show_scenario_deprecations

    p = tmp_path / "flat.toml"
    p.write_text(MINIMAL + "[filter]\nacquisition_arc_h = 3.0\n", encoding="utf-8")
    err = io.StringIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # as outside __main__: hidden unless the CLI says otherwise
        show_scenario_deprecations("hil", stream=err)
        show_scenario_deprecations("hil", stream=err)  # idempotent
        load_scenario(p)
        load_scenario(p)
        warnings.warn("another library's deprecation", DeprecationWarning, stacklevel=1)
    lines = err.getvalue().splitlines()
    assert lines == [f"hil: warning: {p}: filter.acquisition_arc_h is deprecated: write arc_h in "
                     "[filter.acquisition] (or acquisition.arc_h in [filter])"]


def test_a_key_given_both_ways_is_an_error() -> None:
    exc = config_error(MINIMAL + "[filter]\nacquisition_arc_h = 2.0\n[filter.acquisition]\narc_h = 3.0\n")
    assert exc.key == "filter.acquisition_arc_h"
    assert "given twice, as filter.acquisition_arc_h and as filter.acquisition.arc_h" in str(exc)
    assert config_error(minimal(filter={"step_window": 3, "step_detector": {"window": 4}})).key == \
        "filter.step_window"


def test_subtable_errors_name_the_dotted_key() -> None:
    exc = config_error(MINIMAL + "[filter.acquisition]\narc = 3.0\n")
    assert exc.key == "filter.acquisition.arc"
    assert "filter.acquisition.arc: unknown key (did you mean 'arc_h'?); allowed: arc_h, chi2_max, " \
        in str(exc)
    exc = config_error(minimal(filter={"lock": 3}))
    assert exc.key == "filter.lock" and "filter.lock = 3: expected a table [filter.lock]" in str(exc)
    exc = config_error(minimal(filter={"acquisition": {"arc_h": {"x": 1}}}))
    assert exc.key == "filter.acquisition.arc_h" and "expected a value, not a table" in str(exc)
    with pytest.raises(ConfigError, match=r"filter\.acquisition\.arc_h = 0\.0: must be in \[0\.05, 48\]"):
        FilterSpec(acquisition_arc_h=0.0)


def test_an_error_names_the_key_as_the_table_spells_it() -> None:
    exc = config_error(minimal(filter={"acquisition_arc_h": 0.0}))
    assert exc.key == "filter.acquisition_arc_h"
    assert "test.toml: filter.acquisition_arc_h = 0.0: must be in [0.05, 48]" in str(exc)
    exc = config_error(minimal(filter={"acquisition": {"arc_h": 0.0}}))
    assert exc.key == "filter.acquisition.arc_h" and "filter.acquisition.arc_h = 0.0" in str(exc)
    exc = config_error(minimal(filter={"acquisition": "yes"}))
    assert exc.key == "filter.acquisition"
    assert "filter.acquisition = 'yes': expected true or false" in str(exc)
    exc = config_error(MINIMAL + "[filter]\nacquisition_kappa = -36.0\n")
    assert exc.key == "filter.acquisition_kappa" and "L + kappa must be > 0 (L = 36)" in str(exc)


@pytest.mark.parametrize(("dynamics", "bias", "external", "degree", "rotation"),
                         [("A", "none", False, 0, False), ("E", "xyz", True, 4, True),
                          ("D", "x", False, 2, True)])
def test_state_dimensions_are_the_layout(dynamics: str, bias: str, external: bool, degree: int,
                                         rotation: bool) -> None:
    from hil.estimation.state_layout import StateLayout

    f = FilterSpec(dynamics=dynamics, estimate_bias=bias, estimate_external_field=external,
                   consider_field_degree=degree, field_rotation=rotation)
    lay = StateLayout.for_filter(dynamics, bias, degree, external, rotation)
    assert (f.state_dim, f.process_noise_dim, f.L) == (lay.n, lay.q, lay.L)
    assert lay.n == len(lay.state_labels) and lay.q == len(lay.noise_labels)


# ------------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------------


def test_unknown_key_top_level() -> None:
    exc = config_error(minimal() | {"duration": 3.0})
    assert exc.key == "duration"
    assert "duration: unknown key" in str(exc) and "allowed:" in str(exc) and "duration_h" in str(exc)


@pytest.mark.parametrize("table", ["orbit", "spacecraft", "truth", "sensor", "filter"])
def test_unknown_key_nested(table: str) -> None:
    exc = config_error(minimal(**{table: {"dynamic": "E"}}))
    assert exc.key == f"{table}.dynamic"
    assert f"{table}.dynamic: unknown key" in str(exc)


def test_unknown_key_message_lists_allowed_and_suggests() -> None:
    exc = config_error(MINIMAL + "[filter]\ndynamic = 'E'\n")
    msg = str(exc)
    assert "filter.dynamic: unknown key (did you mean 'dynamics'?); allowed: acquisition, " in msg
    assert "alpha, beta, " in msg


def test_unknown_subtable() -> None:
    exc = config_error(MINIMAL + "[filter.extra]\nx = 1\n")
    assert exc.key == "filter.extra"


def test_unknown_table() -> None:
    assert config_error(MINIMAL + "[filters]\n").key == "filters"


@pytest.mark.parametrize(
    ("table", "key", "value", "allowed"),
    [
        ("filter", "dynamics", "F", "allowed A, B, C, D, E"),
        ("filter", "type", "pf", "allowed ukf, ekf"),
        ("filter", "estimate_bias", "xy", "allowed none, x, xyz"),
        ("filter", "eop", "bulletin", "allowed paper, iers"),
        ("filter", "field_model", "IGRF99", "allowed IGRF3, IGRF4, IGRF8, IGRF9, IGRF10, IGRF13, IGRF14"),
        ("filter", "kappa", "3-l", "allowed a number or '3-L'"),
        ("sensor", "attitude", "sun", "allowed nadir, inertial"),
        ("truth", "atmosphere", "jacchia", "allowed NRLMSIS, none"),
    ],
)
def test_bad_enum_names_allowed_values(table: str, key: str, value: str, allowed: str) -> None:
    exc = config_error(minimal(**{table: {key: value}}))
    assert exc.key == f"{table}.{key}"
    assert f"{table}.{key} = {value!r}: {allowed}" in str(exc)


@pytest.mark.parametrize(
    ("table", "key", "value", "expect"),
    [
        ("", "duration_h", "48", "expected a number"),
        ("", "duration_h", True, "expected a number"),
        ("", "name", 3, "name = 3"),
        ("orbit", "inclination_deg", [98.3], "expected a number"),
        ("sensor", "seed", 1.0, "expected an integer"),
        ("sensor", "seed", True, "expected an integer"),
        ("sensor", "bias_nT", [1.0, 2.0], "expected a list of 3 numbers"),
        ("sensor", "bias_nT", [1.0, "a", 2.0], "sensor.bias_nT[1]"),
        ("filter", "acquisition", 1, "expected true or false"),
        ("filter.acquisition", "enabled", 1, "expected true or false"),
        ("filter.field_error", "model", "on", "allowed derived, off"),
        ("filter.external_field", "sigma_nT", [1.0], "expected a number"),
        ("filter", "dynamics", 5, "allowed A, B, C, D, E"),
        ("filter", "kappa", {"a": 1}, "expected a value, not a table"),
        ("filter", "process_noise_acc_rsw_m_s2", 1e-5, "expected a list of 3 numbers"),
        ("filter", "process_noise_acc_rsw_m_s2", [1e-5, 1e-6], "expected a list of 3 numbers"),
    ],
)
def test_wrong_type(table: str, key: str, value: Any, expect: str) -> None:
    exc = config_error(with_value(table, key, value))
    assert exc.key is not None and exc.key.startswith(f"{table}.{key}" if table else key)
    assert expect in str(exc)


@pytest.mark.parametrize(
    ("table", "key", "value", "expect"),
    [
        ("", "duration_h", -1.0, "must be in (0, 1440]"),
        ("", "sample_interval_s", 0.0, "must be in (0, 86400]"),
        ("orbit", "inclination_deg", 181.0, "must be in [0, 180]"),
        ("orbit", "perigee_altitude_km", 50.0, "must be in [100, 100000]"),
        ("orbit", "eccentricity", 1.0, "must be in [0, 1)"),
        ("sensor", "noise_nT", math.nan, "not NaN"),
        ("sensor", "noise_nT", math.inf, "finite"),
        ("sensor", "seed", -1, "integer in [0, 9223372036854775807]"),
        ("filter", "measurement_noise_nT", 0.0, "must be in (0, 100000]"),
        ("filter", "kappa", -36.0, "L + kappa must be > 0 (L = 36)"),
        ("filter", "gate_nis", 0.0, "must be in (0, inf)"),
        ("filter.acquisition", "underweight", 0.5, "must be in [1, 1e+06]"),
        ("filter.acquisition", "arc_h", 0.0, "must be in [0.05, 48], finite"),
        ("filter.step_detector", "window", -1, "integer in [0, 10000]"),
        ("filter", "gravity_degree", 71, "integer in [0, 70]"),
        ("truth", "gravity_degree", 10**30, "integer in [0, 70]"),
        ("truth", "crustal_amplitude_nT", 10**400, "out of range"),
    ],
)
def test_out_of_range(table: str, key: str, value: Any, expect: str) -> None:
    exc = config_error(with_value(table, key, value))
    assert exc.key == (f"{table}.{key}" if table else key)
    assert expect in str(exc)


@pytest.mark.parametrize("key", ["name", "epoch", "duration_h", "sample_interval_s", "orbit"])
def test_missing_required_top_level(key: str) -> None:
    doc = minimal()
    del doc[key]
    exc = config_error(doc)
    assert exc.key == key and f"{key}: missing required key" in str(exc)


def test_missing_required_nested() -> None:
    doc = minimal()
    del doc["orbit"]["inclination_deg"]
    exc = config_error(doc)
    assert exc.key == "orbit.inclination_deg" and "missing required key" in str(exc)


def test_orbit_size_exactly_one() -> None:
    exc = config_error(minimal(orbit={"semi_major_axis_km": 7000.0}))
    assert "exactly one of perigee_altitude_km, semi_major_axis_km (both given)" in str(exc)
    assert exc.key == "orbit.semi_major_axis_km"
    doc = minimal()
    del doc["orbit"]["perigee_altitude_km"]
    assert "(neither given)" in str(config_error(doc))


def test_orbit_shape_errors() -> None:
    exc = config_error(minimal(orbit={"apogee_altitude_km": 700.0, "eccentricity": 0.02}))
    assert exc.key == "orbit.eccentricity" and "inconsistent with apogee_altitude_km" in str(exc)
    assert config_error(minimal(orbit={"apogee_altitude_km": 500.0})).key == "orbit.apogee_altitude_km"
    # perigee below 100 km from semi-major axis and eccentricity
    doc = minimal(orbit={"semi_major_axis_km": 7000.0, "eccentricity": 0.1})
    del doc["orbit"]["perigee_altitude_km"]
    assert "perigee altitude" in str(config_error(doc))


@pytest.mark.parametrize(
    ("filter_table", "key"),
    [
        ({"measurement": "scalar", "estimate_bias": "x"}, "filter.measurement"),
        ({"measurement": "scalar_bias"}, "filter.measurement"),
        ({"gravity_degree": 4, "gravity_order": 5}, "filter.gravity_order"),
        ({"dynamics": "B", "gravity_order": 3}, "filter.gravity_order"),
        ({"bstar_bounds": [0.1, 0.01]}, "filter.bstar_bounds"),
        ({"bstar0": 2.0}, "filter.bstar0"),
        ({"acquisition": {"kappa": -36.0}}, "filter.acquisition.kappa"),
        ({"step_detector": {"window": 10, "release_sigma": 5.0}}, "filter.step_detector.release_sigma"),
    ],
)
def test_cross_key_errors(filter_table: dict[str, Any], key: str) -> None:
    assert config_error(minimal(filter=filter_table)).key == key


def test_bstar0_outside_bounds_is_fine_without_bstar_state() -> None:
    assert parse_scenario(minimal(filter={"dynamics": "C", "bstar0": 2.0})).filter.bstar0 == 2.0


@pytest.mark.parametrize(
    "epoch",
    ["2000-01-01T12:00:00", "2000-01-01T12:00:00+01:00", "2000-01-01", "2000-02-30T00:00:00Z",
     "2016-12-31T23:59:60Z", "1850-01-01T00:00:00Z", "２000-01-01T12:00:00Z", "2000-01-01T12:00:00Z\n"],
)
def test_bad_epoch(epoch: str) -> None:
    assert config_error(minimal() | {"epoch": epoch}).key == "epoch"


@pytest.mark.parametrize("name", ["", "a/b", "hil*", " x", "x\n", "a" * 65, "-x"])
def test_bad_name(name: str) -> None:
    assert config_error(minimal() | {"name": name}).key == "name"


def test_sample_interval_longer_than_arc() -> None:
    exc = config_error(minimal() | {"duration_h": 0.001, "sample_interval_s": 30.0})
    assert exc.key == "sample_interval_s"


def test_table_given_as_value() -> None:
    assert config_error(minimal() | {"orbit": 3}).key == "orbit"


@pytest.mark.parametrize(
    "text",
    ["name = ", "[orbit\n", 'name = "a"\nname = "b"\n', "epoch = 2000-13-01T00:00:00Z", "x = [1, 2"],
)
def test_toml_syntax_error(text: str) -> None:
    exc = config_error(text)
    assert "TOML syntax error" in str(exc) and "line" in str(exc)


def test_load_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read scenario file"):
        load_scenario(tmp_path / "nope.toml")


def test_load_not_utf8(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_bytes(b"name = \"\xff\"\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_scenario(p)


def test_parse_rejects_other_types() -> None:
    with pytest.raises(ConfigError):
        parse_scenario(42)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------
# property-based: nothing but ConfigError escapes
# ------------------------------------------------------------------------------------------------

_KNOWN_KEYS = sorted(
    {f.metadata.get("toml", f.name) for f in dataclasses.fields(Scenario)}
    | {f.name for cls in (OrbitSpec, FilterSpec, SensorSpec) for f in dataclasses.fields(cls)}
    | {"cd", "cr", "field_model", "rtol", "3-L", "acquisition", "lock", "field_error", "external_field",
       "step_detector", "enabled", "arc_h", "window", "estimate", "model"}
)
_keys = st.one_of(st.sampled_from(_KNOWN_KEYS), st.text(max_size=12))
_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(["3-L", "E", "ukf", "none", "xyz", "IGRF9", "2000-01-01T12:00:00Z", "vector", "iers"]),
    st.datetimes(),
)
_values = st.recursive(
    _scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(_keys, inner, max_size=4)),
    max_leaves=12,
)
_FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _parse_or_config_error(doc: Any) -> None:
    try:
        s = parse_scenario(doc)
    except ConfigError:
        return
    # whatever parses must round-trip
    assert parse_scenario(s.to_toml()) == s


@_FUZZ
@given(st.dictionaries(_keys, _values, max_size=8))
def test_fuzz_random_documents(doc: dict[str, Any]) -> None:
    _parse_or_config_error(doc)


@_FUZZ
@given(st.sampled_from(["", "orbit", "spacecraft", "truth", "sensor", "filter", "filter.acquisition",
                        "filter.step_detector"]), _keys, _values, st.sampled_from([TABLE2, MAGSAT]))
def test_fuzz_one_key_of_an_example(table: str, key: str, value: Any, path: Path) -> None:
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    target = doc
    for part in filter(None, table.split(".")):
        target = target.setdefault(part, {})
    target[key] = value
    _parse_or_config_error(doc)


@_FUZZ
@given(st.text(max_size=300))
def test_fuzz_arbitrary_text(text: str) -> None:
    _parse_or_config_error(text)


@_FUZZ
@given(st.lists(st.sampled_from(MINIMAL.splitlines(keepends=True) + ["[filter]\n", "kappa = 0\n", "x = \n",
                                                                     "[orbit]\n", "eccentricity = 0.5\n"]),
                max_size=12))
def test_fuzz_shuffled_lines(lines: list[str]) -> None:
    _parse_or_config_error("".join(lines))

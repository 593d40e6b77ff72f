"""The fixed numbers and catalogues the scenario keys are declared against.

Altitudes are above a *spherical* Earth of radius WGS-84 a (``r = a_WGS84 + h``), in km; the model and
case names are the files vendored in ``hil/data`` and the paper's Table 1.
"""

from __future__ import annotations

from hil.physics.constants import WGS84_A_M

__all__ = [
    "DEFAULT_GRAVITY_BY_CASE",
    "DERIVED_CORRECTION_DEGREE",
    "DERIVED_CORRECTION_DEGREE_VECTOR",
    "DYNAMICS_CASES",
    "EARTH_RADIUS_KM",
    "ECCENTRICITY_TOLERANCE",
    "FIELD_MODELS",
    "GRAVITY_MODELS",
    "KAPPA_3_MINUS_L",
    "MAX_APOGEE_ALTITUDE_KM",
    "MIN_PERIGEE_ALTITUDE_KM",
    "N_BIAS",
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
#: (``filter.field_error.degree`` unset; docs/field-model-error.md): with a scalar magnetometer.
DERIVED_CORRECTION_DEGREE = 4
#: The same with the vector measurement, whose three components per sample pin down more coefficients.
DERIVED_CORRECTION_DEGREE_VECTOR = 6
#: Filter gravity field (degree, order) per case (paper Table 1): A 20×20, B 2×0, C 4×4, D 2×0, E 4×4.
DEFAULT_GRAVITY_BY_CASE: dict[str, tuple[int, int]] = {
    "A": (20, 20),
    "B": (2, 0),
    "C": (4, 4),
    "D": (2, 0),
    "E": (4, 4),
}
#: Number of magnetometer-bias states per ``filter.estimate_bias``.
N_BIAS: dict[str, int] = {"none": 0, "x": 1, "xyz": 3}
#: The paper's κ, written as this string: κ = 3 − L.
KAPPA_3_MINUS_L = "3-L"

"""Force models as composable sets: the five dynamic models of the paper (Table 1) and the truth.

A :class:`ForceModel` says *which* accelerations act (gravity field and truncation, drag with which
atmosphere, third bodies from which ephemeris, SRP with or without shadow); an
:class:`Environment` supplies the time-dependent geometry they need on the mission time axis
(J2000→ITRF rotation, Sun and Moon positions, UTC for NRLMSIS); :func:`acceleration_j2000_m_s2`
evaluates the sum for N states in one call (N = 2L+1 sigma points, or 1 for the truth)::

    r̈ = a_geo(n×m) + a_drag + a_SRP + a_sun + a_moon          (paper eq. 2, w added by the filter)

Paper Table 1 (filter side, JGM3, Harris–Priester, analytical Sun/Moon, constant SRP):

====  ===========  =========================================================
case  state        accelerations
====  ===========  =========================================================
A     r, v         JGM3 20×20 + drag (B* fixed, 20 % wrong) + SRP + Sun/Moon
B     r, v         J2 (2×0)
C     r, v         4×4
D     r, v, B*     2×0 + drag
E     r, v, B*     4×4 + drag   (the default)
====  ===========  =========================================================

Truth (docs/design.md): EGM96 70×70, NRLMSIS with observed F10.7/Ap, DE421 Sun/Moon, SRP with a conical
Earth shadow.  The truth and the filter share these *functions* but never a model: the coefficient
files, degrees, atmosphere and ephemeris differ.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.physics.atmosphere import harris_priester_density_kg_m3
from hil.physics.constants import GM_MOON_M3_S2, GM_SUN_M3_S2
from hil.physics.drag import drag_acceleration_m_s2
from hil.physics.ephemeris import (
    DE421Ephemeris,
    moon_position_j2000_m,
    sun_position_j2000_m,
    third_body_acceleration_m_s2,
)
from hil.physics.frames import geodetic_from_itrf, j2000_to_itrf_matrix
from hil.physics.gravity import GravityField, acceleration_itrf_m_s2, load_gravity_field
from hil.physics.srp import srp_acceleration_m_s2
from hil.physics.time import Time

__all__ = [
    "ForceModel",
    "EnvState",
    "Environment",
    "paper_case",
    "truth_force_model",
    "acceleration_j2000_m_s2",
    "CASE_GRAVITY",
]

FloatArray = NDArray[np.float64]
DragKind = Literal["none", "harris_priester", "nrlmsis"]
ThirdBodyKind = Literal["none", "analytic", "de421"]
OrientationKind = Literal["exact", "interpolated"]
SrpKind = Literal["none", "constant", "cylindrical", "conical"]

#: Gravity truncation (degree, order) of the paper's dynamic models (Table 1).
CASE_GRAVITY: dict[str, tuple[int, int]] = {"A": (20, 20), "B": (2, 0), "C": (4, 4), "D": (2, 0), "E": (4, 4)}
#: Cases whose state carries B* (paper: D and E).
CASES_WITH_BSTAR = frozenset({"D", "E"})


@dataclass(frozen=True)
class ForceModel:
    """Which accelerations act, and with which models.

    Attributes:
        name: label (e.g. ``"E"`` or ``"truth"``).
        gravity: the spherical-harmonic field; truncated at ``degree`` × ``order``.
        drag: ``"none"``, ``"harris_priester"`` (filter) or ``"nrlmsis"`` (truth).
        third_body: ``"none"``, ``"analytic"`` (M&G series, filter) or ``"de421"`` (truth).
        srp: ``"none"``, ``"constant"`` (no shadow: the paper's Case A), ``"cylindrical"`` or
            ``"conical"`` (truth).
        cr, area_to_mass_m2_kg: SRP coefficient C_R and A/m (m²/kg).
        fixed_bstar_m2_kg: B* = C_D·A/m used when the state carries none (Case A, the truth); ``None``
            when B* is a state variable.
        hp_cos_exponent, hp_lag_deg: Harris–Priester n and bulge lag.
    """

    name: str
    gravity: GravityField
    degree: int
    order: int
    drag: DragKind = "none"
    third_body: ThirdBodyKind = "none"
    srp: SrpKind = "none"
    cr: float = 1.0
    area_to_mass_m2_kg: float = 0.02
    fixed_bstar_m2_kg: float | None = None
    hp_cos_exponent: float = 4.0
    hp_lag_deg: float = 30.0

    @property
    def bstar_in_state(self) -> bool:
        """True when B* is read from the state (drag on and no fixed B*)."""
        return self.drag != "none" and self.fixed_bstar_m2_kg is None

    @property
    def needs_sun(self) -> bool:
        return self.third_body != "none" or self.srp != "none" or self.drag == "harris_priester"


def paper_case(case: str, *, cd: float = 2.0, area_to_mass_m2_kg: float = 0.02, cr: float = 1.0,
               case_a_bstar_error: float = 0.2, gravity: str = "JGM3",
               degree: int | None = None, order: int | None = None,
               hp_cos_exponent: float = 4.0) -> ForceModel:
    """The filter's force model of the paper's Table 1 (``case`` in A–E).

    Case A drags with a fixed B* = C_D·A/m·(1 + ``case_a_bstar_error``) (the paper: "20 % error
    added to the value of the true model"); D and E estimate B* (read from the state).
    ``degree``/``order`` override the case's truncation.
    """
    case = case.upper()
    if case not in CASE_GRAVITY:
        raise ValueError(f"dynamic model {case!r}: allowed A, B, C, D, E")
    n, m = CASE_GRAVITY[case]
    n = n if degree is None else degree
    m = m if order is None else order
    field_ = load_gravity_field(gravity)
    base = ForceModel(name=case, gravity=field_, degree=n, order=m, cr=cr,
                      area_to_mass_m2_kg=area_to_mass_m2_kg, hp_cos_exponent=hp_cos_exponent)
    if case == "A":
        return replace(base, drag="harris_priester", third_body="analytic", srp="constant",
                       fixed_bstar_m2_kg=cd * area_to_mass_m2_kg * (1.0 + case_a_bstar_error))
    if case in CASES_WITH_BSTAR:
        return replace(base, drag="harris_priester")
    return base


def truth_force_model(*, cd: float, area_to_mass_m2_kg: float, cr: float, gravity: str = "EGM96",
                      degree: int = 70, atmosphere: str = "nrlmsis", third_body: str = "de421",
                      srp: str = "conical") -> ForceModel:
    """The truth's force model (docs/design.md): EGM96 70×70, NRLMSIS, DE421, SRP with conical shadow."""
    drag: DragKind = "nrlmsis" if atmosphere.lower() == "nrlmsis" else "none"
    tb: ThirdBodyKind = "de421" if third_body.lower() == "de421" else "none"
    sr: SrpKind = {"shadow": "conical", "conical": "conical", "cylindrical": "cylindrical"}.get(
        srp.lower(), "none")  # type: ignore[assignment]
    return ForceModel(name="truth", gravity=load_gravity_field(gravity), degree=degree, order=degree,
                      drag=drag, third_body=tb, srp=sr, cr=cr, area_to_mass_m2_kg=area_to_mass_m2_kg,
                      fixed_bstar_m2_kg=cd * area_to_mass_m2_kg)


@dataclass(frozen=True)
class EnvState:
    """Geometry at one or more instants (leading shape ``T`` or none for a single instant).

    Attributes:
        t_s: seconds since the environment's epoch.
        m_j2000_to_itrf: (…, 3, 3) rotation, r_itrf = M r_j2000.
        sun_j2000_m, moon_j2000_m: (…, 3) geocentric positions in J2000, m (zeros when not needed).
        utc: (…) ``datetime64[ms]`` UTC instants (for NRLMSIS).
    """

    t_s: FloatArray
    m_j2000_to_itrf: FloatArray
    sun_j2000_m: FloatArray
    moon_j2000_m: FloatArray
    utc: NDArray[np.datetime64]

    def __getitem__(self, k: int) -> EnvState:
        return EnvState(self.t_s[k], self.m_j2000_to_itrf[k], self.sun_j2000_m[k], self.moon_j2000_m[k],
                        self.utc[k])


@dataclass
class Environment:
    """Earth orientation and Sun/Moon positions on a mission time axis (seconds since ``epoch``).

    ``third_body`` picks the ephemeris: ``"analytic"`` (filter) or ``"de421"`` (truth);
    ``orientation`` the J2000 → ITRF matrix: ``"exact"`` (truth) or ``"interpolated"`` (filter:
    precession–nutation and the equation of the equinoxes interpolated between hourly nodes,
    :func:`hil.physics.frames.interpolated_orientation`).  The EOP
    values are those of ``epoch``'s :class:`~hil.physics.time.Timescale` (the paper's constants for
    the filter, the IERS tables for the truth).  :meth:`at` is vectorised over times: the filter asks
    for all its RK4 stage times of a run in one call.
    """

    epoch: Time
    third_body: ThirdBodyKind = "analytic"
    orientation: OrientationKind = "exact"
    _de421: DE421Ephemeris | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.orientation not in ("exact", "interpolated"):
            raise ValueError("Environment: orientation must be 'exact' or 'interpolated', "
                             f"got {self.orientation!r}")
        if self.third_body == "de421" and self._de421 is None:
            self._de421 = DE421Ephemeris()

    def at(self, t_s: ArrayLike) -> EnvState:
        """Geometry at ``t_s`` seconds (SI, on TT) after the epoch; scalar or (T,) input."""
        t = np.asarray(t_s, dtype=np.float64)
        return self.at_time(t, self.epoch.plus_seconds(t))

    def at_time(self, t_s: ArrayLike, time: Time) -> EnvState:
        """:meth:`at` with the epochs ``time`` = ``epoch.plus_seconds(t_s)`` already built (a caller
        that needs other scales of the same epochs then computes them once)."""
        t = np.asarray(t_s, dtype=np.float64)
        m, sun, moon = self.geometry(time)
        utc = (np.datetime64("1970-01-01T00:00:00", "ms")
               + np.round(np.asarray(time.unix_utc) * 1e3).astype("int64").astype("timedelta64[ms]"))
        return EnvState(t, np.asarray(m), np.asarray(sun), np.asarray(moon), np.asarray(utc))

    def geometry(self, time: Time) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(M (…, 3, 3), r_sun (…, 3), r_moon (…, 3))`` at the epochs ``time``: the J2000 → ITRF
        rotation and the geocentric J2000 Sun and Moon positions, m, of :meth:`at_time` without its UTC
        instants."""
        m = j2000_to_itrf_matrix(time, interpolated=self.orientation == "interpolated")
        if self.third_body == "de421":
            assert self._de421 is not None
            sun, moon = self._de421.sun_moon_j2000_m(time.tdb_jd)
        else:
            sun = sun_position_j2000_m(time.tt_jd)
            moon = moon_position_j2000_m(time.tt_jd)
        return np.asarray(m), np.asarray(sun), np.asarray(moon)


def acceleration_j2000_m_s2(model: ForceModel, env: EnvState, r_j2000_m: ArrayLike, v_j2000_m_s: ArrayLike,
                            bstar_m2_kg: ArrayLike | None = None, msis: object | None = None) -> FloatArray:
    """Total acceleration (m/s², J2000) of N states at the single instant of ``env``.

    Args:
        model: the force set.
        env: geometry at one instant (``Environment.at(t)`` with scalar t).
        r_j2000_m, v_j2000_m_s: (N, 3) or (3,) positions (m) and velocities (m/s), J2000.
        bstar_m2_kg: (N,) B* per state when ``model.bstar_in_state``; ignored otherwise.
        msis: a :class:`hil.physics.msis.MsisPointEvaluator` for ``drag="nrlmsis"`` (single state).

    Returns:
        Acceleration, same shape as ``r_j2000_m``.
    """
    r = np.asarray(r_j2000_m, dtype=np.float64)
    v = np.asarray(v_j2000_m_s, dtype=np.float64)
    single = r.ndim == 1
    r2 = r.reshape(-1, 3)
    v2 = v.reshape(-1, 3)
    m = env.m_j2000_to_itrf
    r_itrf = r2 @ m.T
    acc = acceleration_itrf_m_s2(r_itrf, model.gravity, model.degree, model.order) @ m
    if model.drag != "none":
        if model.bstar_in_state:
            if bstar_m2_kg is None:
                raise ValueError(f"force model {model.name} needs B* from the state")
            bstar = np.asarray(bstar_m2_kg, dtype=np.float64).reshape(-1)
        else:
            bstar = np.asarray([model.fixed_bstar_m2_kg], dtype=np.float64)
        lat, lon, h = geodetic_from_itrf(r_itrf)
        if model.drag == "harris_priester":
            rho = harris_priester_density_kg_m3(r2, h, env.sun_j2000_m, lag_deg=model.hp_lag_deg,
                                                cos_exponent=model.hp_cos_exponent)
        else:
            if msis is None:
                from hil.physics.msis import MsisPointEvaluator

                msis = MsisPointEvaluator()
            # NRLMSIS is the truth's atmosphere: one state per call (the truth integrates one orbit).
            ev = msis
            rho = np.array([ev.density_kg_m3(env.utc, float(np.degrees(la)),  # type: ignore[attr-defined]
                                             float(np.degrees(lo)), float(hh) / 1e3)
                            for la, lo, hh in zip(lat, lon, h, strict=True)])
        acc = acc + drag_acceleration_m_s2(r2, v2, rho, bstar)
    if model.third_body != "none":
        acc = acc + third_body_acceleration_m_s2(r2, env.sun_j2000_m, GM_SUN_M3_S2)
        acc = acc + third_body_acceleration_m_s2(r2, env.moon_j2000_m, GM_MOON_M3_S2)
    if model.srp != "none":
        shadow = "none" if model.srp == "constant" else model.srp
        acc = acc + srp_acceleration_m_s2(r2, env.sun_j2000_m, model.cr, model.area_to_mass_m2_kg, shadow)
    return acc[0] if single else acc

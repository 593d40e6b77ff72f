"""Sun and Moon ephemerides and the third-body acceleration.

Two ephemerides, one per side of the honest simulation (docs/design.md):

* **Filter side** — the analytical low-precision series of Montenbruck & Gill, *Satellite Orbits*
  (2000), §3.3.2, eqs. (3.43)–(3.49): the Sun from its mean anomaly (Keplerian ellipse with the
  equation of centre), the Moon from its mean arguments and the main periodic terms of its
  longitude, latitude and distance.  The longitudes are referred to the mean ecliptic and equinox of
  J2000 and turned into EME2000 by one rotation about x by the J2000 obliquity ε = 23.43929111°:

      r_EME2000 = R_x(−ε) · r (cos λ cos β, sin λ cos β, sin β).

  *The 1.3972° per century term.* General precession in longitude is 1.3972°/cy.  For the Moon the
  mean longitude L0 = 218.31617° + 481267.88088° T is of date, and M&G subtract 1.3972° T to refer it
  to the J2000 equinox.  For the Sun, Ω + ω = 282.9400° is held constant and the rate of M
  (35999.049°/cy, the anomalistic rate) already makes λ a J2000 longitude to 0.32°/cy; adding
  +1.3972° T would give the longitude of date.  Both choices were measured against DE421
  (tests/test_ephemeris.py): without the term for the Sun and with it for the Moon, the directions
  agree to ≤ 0.1° over 1980–2010.

  Time argument: T = (JD_TT − 2451545.0)/36525.  The series do not distinguish TT from TDB
  (|TDB − TT| < 1.7 ms, i.e. < 2 m of lunar motion), nor do they include aberration or light time:
  they are geometric geocentric positions.

* **Truth side** — JPL DE421 through :mod:`jplephem` and the ``de421`` package (offline, JD
  2414992.5–2524624.5).  DE421's Moon is geocentric; its Sun is barycentric, so the geocentric Sun is
  Sun − (EMB − Moon/(1 + EMRAT)).  DE421 is aligned with the ICRF; the frame bias to EME2000 (about
  23 mas, IERS 2003 values via ``erfa.bi00``) is applied, so the output is EME2000 proper.  The time
  argument is TDB; passing TT for it (the project's convention) errs by < 1.7 ms, i.e. < 2 m for
  the Moon and < 60 m for the Sun's geocentric position — negligible for third-body forces.

* :func:`third_body_acceleration_m_s2` — the point-mass perturbation with the indirect term, written
  with Battin's f(q) so that the difference of two nearly equal vectors is never formed.

All positions are metres, geocentric, EME2000 (≈ J2000 mean equator and equinox).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from hil._jit import njit
from hil.errors import DataError
from hil.physics.constants import ARCSEC_RAD, J2000_JD, JULIAN_CENTURY_D, OBLIQUITY_J2000_RAD
from hil.physics.force_kernels import battin_third_body

__all__ = [
    "DE421Ephemeris",
    "chebyshev_position_kernel",
    "moon_kernel",
    "moon_position_j2000_m",
    "sun_kernel",
    "sun_position_j2000_m",
    "third_body_acceleration_m_s2",
    "third_body_kernel",
]

FloatArray = npt.NDArray[np.float64]

#: General precession in longitude, degrees per Julian century (M&G 3.3.2).
PRECESSION_DEG_PER_CENTURY = 1.3972

_CE = math.cos(OBLIQUITY_J2000_RAD)
_SE = math.sin(OBLIQUITY_J2000_RAD)
_AS = ARCSEC_RAD


@njit(cache=True)
def _ecliptic_to_eme2000(lon: float, lat: float, dist: float, out: FloatArray) -> None:
    """Spherical ecliptic-of-J2000 → EME2000 Cartesian (R_x(−ε)), written into ``out`` (3,)."""
    cb = math.cos(lat)
    x = dist * math.cos(lon) * cb
    y = dist * math.sin(lon) * cb
    z = dist * math.sin(lat)
    out[0] = x
    out[1] = _CE * y - _SE * z
    out[2] = _SE * y + _CE * z


@njit(cache=True)
def sun_kernel(t_cy: FloatArray) -> FloatArray:
    """Numba kernel of :func:`sun_position_j2000_m`: T (Julian centuries TT from J2000) (K,) → (K, 3) m."""
    out = np.empty((t_cy.shape[0], 3))
    for k in range(t_cy.shape[0]):
        m = math.radians(357.5256 + 35999.049 * t_cy[k])
        lon = math.radians(282.9400) + m + (6892.0 * math.sin(m) + 72.0 * math.sin(2.0 * m)) * _AS
        dist = 149.619e9 - 2.499e9 * math.cos(m) - 0.021e9 * math.cos(2.0 * m)
        _ecliptic_to_eme2000(lon, 0.0, dist, out[k])
    return out


@njit(cache=True)
def moon_kernel(t_cy: FloatArray) -> FloatArray:
    """Numba kernel of :func:`moon_position_j2000_m`: T (Julian centuries TT from J2000) (K,) → (K, 3) m."""
    out = np.empty((t_cy.shape[0], 3))
    s = math.sin
    c = math.cos
    for k in range(t_cy.shape[0]):
        t = t_cy[k]
        l0 = math.radians(218.31617 + (481267.88088 - PRECESSION_DEG_PER_CENTURY) * t)
        l = math.radians(134.96292 + 477198.86753 * t)
        lp = math.radians(357.52543 + 35999.04944 * t)
        f = math.radians(93.27283 + 483202.01873 * t)
        d = math.radians(297.85027 + 445267.11135 * t)
        dlon = (
            22640.0 * s(l) + 769.0 * s(2 * l) - 4586.0 * s(l - 2 * d) + 2370.0 * s(2 * d)
            - 668.0 * s(lp) - 412.0 * s(2 * f) - 212.0 * s(2 * l - 2 * d) - 206.0 * s(l + lp - 2 * d)
            + 192.0 * s(l + 2 * d) - 165.0 * s(lp - 2 * d) + 148.0 * s(l - lp) - 125.0 * s(d)
            - 110.0 * s(l + lp) - 55.0 * s(2 * f - 2 * d)
        )
        lon = l0 + dlon * _AS
        arg = f + (dlon + 412.0 * s(2 * f) + 541.0 * s(lp)) * _AS
        h = f - 2 * d
        lat = (
            18520.0 * s(arg) - 526.0 * s(h) + 44.0 * s(l + h) - 31.0 * s(-l + h) - 25.0 * s(-2 * l + f)
            - 23.0 * s(lp + h) + 21.0 * s(-l + f) + 11.0 * s(-lp + h)
        ) * _AS
        dist_km = (
            385000.0 - 20905.0 * c(l) - 3699.0 * c(2 * d - l) - 2956.0 * c(2 * d) - 570.0 * c(2 * l)
            + 246.0 * c(2 * l - 2 * d) - 205.0 * c(lp - 2 * d) - 171.0 * c(l + 2 * d)
            - 152.0 * c(l + lp - 2 * d)
        )
        _ecliptic_to_eme2000(lon, lat, dist_km * 1e3, out[k])
    return out


def _centuries(jd_tt: npt.ArrayLike) -> tuple[FloatArray, bool]:
    jd = np.asarray(jd_tt, dtype=np.float64)
    return np.ascontiguousarray(np.atleast_1d((jd - J2000_JD) / JULIAN_CENTURY_D)).ravel(), jd.ndim == 0


def _series_position(kernel: Any, jd_tt: npt.ArrayLike) -> FloatArray:
    """An analytical series ``kernel`` (Julian centuries TT (T,) → (T, 3) m) at ``jd_tt``: (3,) for a
    scalar, else (T, 3)."""
    t, scalar = _centuries(jd_tt)
    r = kernel(t)
    return r[0] if scalar else r


def sun_position_j2000_m(jd_tt: npt.ArrayLike) -> FloatArray:
    """Geocentric Sun, analytical low-precision series (M&G eqs. 3.43–3.45), EME2000, metres.

    With T = (JD_TT − 2451545)/36525:

        M = 357.5256° + 35999.049° T                      (mean anomaly)
        λ = Ω + ω + M + 6892″ sin M + 72″ sin 2M,  Ω + ω = 282.9400°   (J2000 ecliptic longitude)
        r = (149.619 − 2.499 cos M − 0.021 cos 2M) · 10⁹ m,   β = 0

    then rotated by the J2000 obliquity.  Measured against DE421 over 1980–2010: direction ≤ 0.070°
    (mostly the 0.32°/cy drift of the fixed perigee, so it grows away from 2000), distance ≤ 1e-4.

    Args:
        jd_tt: Julian date(s), TT, scalar or shape (T,).

    Returns:
        (3,) for a scalar ``jd_tt``, else (T, 3).
    """
    return _series_position(sun_kernel, jd_tt)


def moon_position_j2000_m(jd_tt: npt.ArrayLike) -> FloatArray:
    """Geocentric Moon, analytical low-precision series (M&G eqs. 3.46–3.49), EME2000, metres.

    Mean arguments (degrees, T in Julian centuries TT from J2000):

        L0 = 218.31617 + 481267.88088 T − 1.3972 T    (mean longitude, referred to J2000)
        l  = 134.96292 + 477198.86753 T               (Moon's mean anomaly)
        l' = 357.52543 +  35999.04944 T               (Sun's mean anomaly)
        F  =  93.27283 + 483202.01873 T               (argument of latitude)
        D  = 297.85027 + 445267.11135 T               (elongation from the Sun)

    Longitude (arcsec terms):

        λ = L0 + 22640 sin l + 769 sin 2l − 4586 sin(l − 2D) + 2370 sin 2D − 668 sin l'
               − 412 sin 2F − 212 sin(2l − 2D) − 206 sin(l + l' − 2D) + 192 sin(l + 2D)
               − 165 sin(l' − 2D) + 148 sin(l − l') − 125 sin D − 110 sin(l + l') − 55 sin(2F − 2D)

    Latitude:

        β = 18520 sin(F + λ − L0 + 412 sin 2F + 541 sin l') − 526 sin(F − 2D) + 44 sin(l + F − 2D)
            − 31 sin(−l + F − 2D) − 25 sin(−2l + F) − 23 sin(l' + F − 2D) + 21 sin(−l + F)
            + 11 sin(−l' + F − 2D)

    Distance (km):

        r = 385000 − 20905 cos l − 3699 cos(2D − l) − 2956 cos 2D − 570 cos 2l + 246 cos(2l − 2D)
            − 205 cos(l' − 2D) − 171 cos(l + 2D) − 152 cos(l + l' − 2D)

    Measured against DE421 over 1980–2010 (0.1-day sampling): direction ≤ 0.094°, distance ≤ 490 km.

    Args:
        jd_tt: Julian date(s), TT, scalar or shape (T,).

    Returns:
        (3,) for a scalar ``jd_tt``, else (T, 3).
    """
    return _series_position(moon_kernel, jd_tt)


@njit(cache=True)
def chebyshev_position_kernel(jd: FloatArray, coef: FloatArray, jd_first: float,
                              jd_last: float) -> FloatArray:
    """Evaluate a JPL Chebyshev series (sets, 3, ncoef) spanning [jd_first, jd_last] at jd (T,) → (T, 3).

    Same arithmetic as ``jplephem.ephem.Ephemeris.position`` (equal-length records; the last instant
    belongs to the last record), without its per-call Python overhead.
    """
    n_sets = coef.shape[0]
    n_coef = coef.shape[2]
    span = (jd_last - jd_first) / n_sets
    out = np.empty((jd.shape[0], 3))
    t = np.empty(n_coef)
    for k in range(jd.shape[0]):
        x = jd[k] - jd_first
        idx = int(math.floor(x / span))
        if idx >= n_sets:
            idx = n_sets - 1
        elif idx < 0:
            idx = 0
        tau = 2.0 * (x - idx * span) / span - 1.0
        t[0] = 1.0
        t[1] = tau
        for i in range(2, n_coef):
            t[i] = 2.0 * tau * t[i - 1] - t[i - 2]
        for ax in range(3):
            acc = 0.0
            for i in range(n_coef):
                acc += coef[idx, ax, i] * t[i]
            out[k, ax] = acc
    return out


class DE421Ephemeris:
    """JPL DE421 geocentric Sun and Moon in EME2000 (truth side), metres.

    Loads the ``de421`` package through ``jplephem.ephem.Ephemeris`` (works offline; the package
    ships the Chebyshev coefficients as ``.npy`` files) and evaluates the series with the numba
    :func:`chebyshev_position_kernel` (same numbers as jplephem to < 0.1 mm; ~17 µs for one epoch
    instead of ~85 µs).  One instance holds the loaded series (read-only after the first call for
    each body); build it once and share it.

    Example::

        eph = DE421Ephemeris()
        sun_m, moon_m = eph.sun_moon_j2000_m(np.array([2451545.0, 2451546.0]))   # (2, 3) each
    """

    def __init__(self) -> None:
        try:
            import de421
            from jplephem.ephem import Ephemeris
        except ImportError as exc:  # pragma: no cover - dependency declared in pyproject
            raise DataError("DE421 needs the packages 'jplephem' and 'de421' (pip install de421)") from exc
        self._eph: Any = Ephemeris(de421)
        self.jd_first: float = float(self._eph.jalpha)
        self.jd_last: float = float(self._eph.jomega)
        self.emrat: float = float(self._eph.EMRAT)
        self._bias = _frame_bias_icrs_to_j2000()
        self._coef: dict[str, FloatArray] = {}

    def _positions_km(self, name: str, jd: FloatArray) -> FloatArray:
        """Position of a DE421 body (km, ICRF, (T, 3)) from its Chebyshev series (numba)."""
        coef = self._coef.get(name)
        if coef is None:
            coef = np.ascontiguousarray(self._eph.load(name), dtype=np.float64)
            coef.setflags(write=False)
            self._coef[name] = coef
        return chebyshev_position_kernel(jd, coef, self.jd_first, self.jd_last)

    def sun_moon_j2000_m(self, jd_tdb: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Geocentric Sun and Moon at ``jd_tdb``.

        Earth = EMB − Moon/(1 + EMRAT); Sun_geo = Sun_bary − Earth; Moon is geocentric in DE421.

        Args:
            jd_tdb: Julian date(s), TDB (TT may be passed: < 2 m error for the Moon), scalar or (T,).

        Returns:
            (sun_m, moon_m): each (3,) for a scalar input, else (T, 3), EME2000 metres.

        Raises:
            DataError: a date outside DE421's span.
        """
        jd = np.asarray(jd_tdb, dtype=np.float64)
        scalar = jd.ndim == 0
        jd1 = np.ascontiguousarray(np.atleast_1d(jd).ravel())
        if np.any(jd1 < self.jd_first) or np.any(jd1 > self.jd_last) or not np.all(np.isfinite(jd1)):
            raise DataError(f"DE421 covers JD {self.jd_first} … {self.jd_last}; "
                            f"got {jd1.min()} … {jd1.max()}")
        moon = self._positions_km("moon", jd1)
        emb = self._positions_km("earthmoon", jd1)
        sun = self._positions_km("sun", jd1)
        earth = emb - moon / (1.0 + self.emrat)
        sun_geo = ((sun - earth) @ self._bias.T) * 1e3
        moon_geo = (moon @ self._bias.T) * 1e3
        if scalar:
            return sun_geo[0], moon_geo[0]
        return sun_geo, moon_geo

    def sun_j2000_m(self, jd_tdb: npt.ArrayLike) -> FloatArray:
        """Geocentric Sun only; see :meth:`sun_moon_j2000_m`."""
        return self.sun_moon_j2000_m(jd_tdb)[0]

    def moon_j2000_m(self, jd_tdb: npt.ArrayLike) -> FloatArray:
        """Geocentric Moon only; see :meth:`sun_moon_j2000_m`."""
        return self.sun_moon_j2000_m(jd_tdb)[1]


def _frame_bias_icrs_to_j2000() -> FloatArray:
    """Frame-bias matrix B with r_EME2000 = B · r_ICRS (IERS 2003: dψ_b, dε_b, dα0)."""
    import erfa

    dpsibi, depsbi, dra0 = erfa.bi00()
    eps0 = OBLIQUITY_J2000_RAD
    # B = R1(-depsbi) · R2(dpsibi sin eps0) · R3(dra0)   (IERS Conventions 2003, eq. 5.31 form)
    return _rx(-depsbi) @ _ry(dpsibi * math.sin(eps0)) @ _rz(dra0)


def _rx(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def _ry(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _rz(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


@njit(cache=True)
def third_body_kernel(r_sat_m: FloatArray, r_body_m: FloatArray, gm_m3_s2: float) -> FloatArray:
    """Numba kernel of :func:`third_body_acceleration_m_s2`: r_sat (N, 3), r_body (3,) → (N, 3)
    (the point equation :func:`hil.physics.force_kernels.battin_third_body`)."""
    n = r_sat_m.shape[0]
    out = np.empty((n, 3))
    sx, sy, sz = r_body_m[0], r_body_m[1], r_body_m[2]
    ss = sx * sx + sy * sy + sz * sz
    for k in range(n):
        ax, ay, az = battin_third_body(r_sat_m[k, 0], r_sat_m[k, 1], r_sat_m[k, 2], sx, sy, sz, ss, gm_m3_s2,
                                       False)[:3]
        out[k, 0] = ax
        out[k, 1] = ay
        out[k, 2] = az
    return out


def third_body_acceleration_m_s2(r_sat_m: npt.ArrayLike, r_body_m: npt.ArrayLike,
                                 gm_m3_s2: float) -> FloatArray:
    """Perturbing acceleration of a point mass on a geocentric satellite, m/s².

    Direct minus indirect term (M&G eq. 3.37), s = r_body, d = s − r:

        a = GM (d/|d|³ − s/|s|³)

    evaluated without cancellation as (Battin, *An Introduction to the Mathematics and Methods of
    Astrodynamics*, §8.4):

        q = r·(r − 2s)/(s·s),   f(q) = q (3 + 3q + q²)/(1 + (1 + q)^{3/2}) = (1 + q)^{3/2} − 1,
        a = −GM/|d|³ (r + f(q) s).

    For a satellite offset x along ŝ with x ≪ |s| this tends to the tidal 2GM x/|s|³ ŝ.

    Args:
        r_sat_m: geocentric satellite position(s), (3,) or (N, 3), metres, any inertial frame.
        r_body_m: geocentric body position (3,), metres, the same frame.
        gm_m3_s2: gravitational parameter of the body, m³/s².

    Returns:
        Acceleration, the shape of ``r_sat_m``, m/s².
    """
    r = np.asarray(r_sat_m, dtype=np.float64)
    s = np.ascontiguousarray(r_body_m, dtype=np.float64).reshape(3)
    out = third_body_kernel(np.ascontiguousarray(r.reshape(-1, 3)), s, float(gm_m3_s2))
    return out.reshape(r.shape)

"""J2000 (EME2000) ↔ ITRF by IAU-1976/1980 precession–nutation, GAST and polar motion; WGS-84.

Frames
------
* **J2000** (EME2000): mean equator and equinox of J2000.0 with IAU-1976 precession, i.e. the
  FK5 J2000 frame of Montenbruck & Gill, *Satellite Orbits* (2000) §5.2–5.3.  No frame bias is
  applied: J2000 here is *not* the GCRS/ICRF (they differ by the ~23 mas frame bias).
* **TOD**: true equator and equinox of date.
* **PEF** (pseudo-Earth-fixed, = TIRS of this model): rotates with the Earth about the CIP.
* **ITRF**: Earth-fixed, the PEF corrected for polar motion.

The chain (M&G eq. 5.2-5.3, ERFA/SOFA routines)::

    r_ITRF = W · R3(GAST) · N · P · r_J2000        (U = W R3(GAST) N P)

* ``N P`` = ``erfa.pnm80(TT)`` — IAU-1976 precession × IAU-1980 nutation (the routine takes
  TDB; TT is used, the ≤ 1.7 ms difference moves the pole by < 1e-12 rad);
* ``GAST`` = ``erfa.gst94(UT1)`` — GMST (IAU 1982) + equation of the equinoxes (IAU 1994);
* ``W`` = ``erfa.pom00(xp, yp, s'=0)`` — polar motion (TIRS→ITRS), arcsec → rad.

The slow parts, ``N P`` and the equation of the equinoxes, can instead be interpolated
(:func:`interpolated_orientation`): evaluated exactly on a grid of TT every
:data:`ORIENTATION_NODE_S` seconds from J2000 and interpolated by 4-point Lagrange, as Orekit
interpolates its precession–nutation between cached nodes.  GMST and polar motion stay exact.
The estimator's environment flies that form (its dynamics evaluate the frame at every RK4 stage
time); the truth the exact one.

Shapes: every ``time`` may be an array :class:`~hil.physics.time.Time` of shape ``S``; matrices
come back as ``S + (3, 3)``, so thousands of epochs are one call (no Python loop over times).
Vectors: ``(3,)`` or ``(..., 3)``; see :func:`rotate` for the broadcasting rule.
"""

from __future__ import annotations

import erfa
import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.physics.constants import ARCSEC_RAD, DAY_S, J2000_JD, OMEGA_EARTH_RAD_S, WGS84_A_M, WGS84_F
from hil.physics.time import Time

__all__ = [
    "ORIENTATION_NODE_S",
    "interpolated_orientation",
    "precession_nutation_matrix",
    "gast_rad",
    "earth_rotation_matrix",
    "polar_motion_matrix",
    "j2000_to_itrf_matrix",
    "itrf_to_j2000_matrix",
    "rotate",
    "transpose",
    "j2000_to_itrf_state",
    "itrf_to_j2000_state",
    "geodetic_from_itrf",
    "itrf_from_geodetic",
    "spherical_from_itrf",
]

FloatArray = NDArray[np.float64]

#: WGS-84 first eccentricity squared, e² = f (2 − f).
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
#: WGS-84 polar radius, m (b = a (1 − f)).
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
#: Number of Bowring iterations in :func:`geodetic_from_itrf` (3 give < 1 µm for |h| < 50 000 km).
_BOWRING_ITERATIONS = 4


def transpose(m: ArrayLike) -> FloatArray:
    """Swap the last two axes of a stack of matrices ``(..., 3, 3)`` (the inverse of a rotation)."""
    return np.swapaxes(np.asarray(m, dtype=np.float64), -1, -2)


def rotate(m: ArrayLike, r: ArrayLike) -> FloatArray:
    """Apply rotation matrices to vectors: ``out[..., i] = Σ_j m[..., i, j] r[..., j]``.

    The leading axes broadcast numpy-style:

    * ``(3,3)`` with ``(3,)`` → ``(3,)``;
    * ``(3,3)`` with ``(N,3)`` → ``(N,3)`` (one epoch, many vectors, e.g. sigma points);
    * ``(T,3,3)`` with ``(T,3)`` → ``(T,3)`` (one vector per epoch);
    * ``(T,3,3)`` with ``(3,)`` → ``(T,3)`` (one vector at every epoch);
    * ``(T,3,3)`` with ``(T,N,3)``: pass ``m[:, None]`` → ``(T,N,3)``.
    """
    mm = np.asarray(m, dtype=np.float64)
    rr = np.asarray(r, dtype=np.float64)
    return np.asarray(np.matmul(mm, rr[..., None])[..., 0])


def _rotation_z(angle_rad: FloatArray) -> FloatArray:
    """R3(θ): rotation of the coordinate axes by θ about z, ``(..., 3, 3)``.

    R3(θ) = [[cos θ, sin θ, 0], [−sin θ, cos θ, 0], [0, 0, 1]]  (M&G eq. A.3 convention).
    """
    c = np.cos(angle_rad)
    s = np.sin(angle_rad)
    out = np.zeros(np.shape(angle_rad) + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = s
    out[..., 1, 0] = -s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def precession_nutation_matrix(time: Time) -> FloatArray:
    """NP: J2000 (mean of J2000, FK5) → true of date, IAU-1976/1980, ``shape + (3,3)``.

    ``r_TOD = N(t) P(t) r_J2000`` via ``erfa.pnm80`` (TT used for TDB).
    """
    t1, t2 = time.tt_jd_parts
    return np.asarray(erfa.pnm80(t1, t2))


def gast_rad(time: Time) -> FloatArray:
    """Greenwich apparent sidereal time, rad in [0, 2π), IAU-1982 GMST + IAU-1994 equinox eq.

    ``GAST = GMST82(UT1) + Δψ cos ε + 0.00264″ sin Ω + 0.000063″ sin 2Ω`` (``erfa.gst94``).
    """
    u1, u2 = time.ut1_jd_parts
    return np.asarray(erfa.gst94(u1, u2))


def earth_rotation_matrix(time: Time) -> FloatArray:
    """R3(GAST): true of date → PEF (pseudo-Earth-fixed), ``shape + (3,3)``."""
    return _rotation_z(gast_rad(time))


def polar_motion_matrix(time: Time) -> FloatArray:
    """W: PEF → ITRF, ``erfa.pom00(xp, yp, s'=0)`` with the timescale's EOP, ``shape + (3,3)``.

    W ≈ [[1, 0, xp], [0, 1, −yp], [−xp, yp, 1]] for small xp, yp (rad).
    """
    _, xp_as, yp_as = time.eop
    return np.asarray(erfa.pom00(xp_as * ARCSEC_RAD, yp_as * ARCSEC_RAD, 0.0))


#: Node spacing [s, TT] of :func:`interpolated_orientation`.  Its 4-point Lagrange interpolation
#: departs from the exact ``N P`` and GAST by < 2e-14 rad (0.1 µm at 7000 km) over 1980–2030: the
#: shortest nutation terms of size (13.7 d, 0.23″) give a truncation error ~(3/128) h⁴ ω⁴ A ≈ 1e-16 rad,
#: and the rest is the rounding of the matrices' elements (tests/test_frames.py).
ORIENTATION_NODE_S = 3600.0


def _lagrange4(u: FloatArray) -> FloatArray:
    """Weights (K, 4) of the nodes at −1, 0, 1, 2 for the fractions ``u`` (K,) in [0, 1)."""
    return np.stack([-u * (u - 1.0) * (u - 2.0) / 6.0, (u + 1.0) * (u - 1.0) * (u - 2.0) / 2.0,
                     -(u + 1.0) * u * (u - 2.0) / 2.0, (u + 1.0) * u * (u - 1.0) / 6.0], axis=-1)


def interpolated_orientation(time: Time, node_s: float = ORIENTATION_NODE_S) -> tuple[FloatArray, FloatArray]:
    """``(N P, GAST)``, ``shape + (3, 3)`` and ``shape`` rad in [0, 2π), with N P and the equation
    of the equinoxes interpolated (module docstring).

    The nodes are the TT epochs J2000 + k·``node_s``; at each, ``erfa.pnm80(TT)`` and
    ``erfa.eqeq94(UT1)`` (the argument ``erfa.gst94`` gives it).  A time between nodes k and k + 1
    takes the 4-point Lagrange interpolant of nodes k − 1 … k + 2 elementwise; GAST is then
    ``erfa.gmst82(UT1)`` plus the interpolated equation, so only the slow terms are interpolated.
    The nodes depend on the time alone, never on which times were asked before.
    """
    shape = time.shape
    s = np.asarray(time.tt_seconds_since_j2000, dtype=np.float64).reshape(-1)
    k0 = np.floor(s / node_s)
    ks = k0[:, None] + np.arange(-1.0, 3.0)[None, :]
    nodes_k, inv = np.unique(ks, return_inverse=True)
    nodes = time.ts.tt_jd(J2000_JD, nodes_k * (node_s / DAY_S))
    np_nodes = np.asarray(erfa.pnm80(*nodes.tt_jd_parts)).reshape(-1, 3, 3)
    ee_nodes = np.asarray(erfa.eqeq94(*nodes.ut1_jd_parts), dtype=np.float64).reshape(-1)
    w = _lagrange4(s / node_s - k0)
    idx = inv.reshape(ks.shape)
    np_ = np.einsum("kj,kjab->kab", w, np_nodes[idx])
    ee = np.einsum("kj,kj->k", w, ee_nodes[idx])
    u1, u2 = time.ut1_jd_parts
    gast = np.asarray(erfa.anp(np.asarray(erfa.gmst82(u1, u2)).reshape(-1) + ee))
    return np_.reshape(shape + (3, 3)), gast.reshape(shape)


def _matrices(time: Time) -> tuple[FloatArray, FloatArray, FloatArray]:
    return polar_motion_matrix(time), earth_rotation_matrix(time), precession_nutation_matrix(time)


def j2000_to_itrf_matrix(time: Time, *, interpolated: bool = False) -> FloatArray:
    """U = W · R3(GAST) · N · P: J2000 → ITRF, ``shape + (3,3)``; ``r_itrf = U r_j2000``.

    ``interpolated``: N P and the equation of the equinoxes from :func:`interpolated_orientation`.
    """
    if interpolated:
        np_, gast = interpolated_orientation(time)
        return np.asarray(polar_motion_matrix(time) @ _rotation_z(gast) @ np_)
    w, r3, np_ = _matrices(time)
    return np.asarray(w @ r3 @ np_)


def itrf_to_j2000_matrix(time: Time) -> FloatArray:
    """Uᵀ: ITRF → J2000, ``shape + (3,3)``."""
    return transpose(j2000_to_itrf_matrix(time))


def _omega_cross(r: FloatArray) -> FloatArray:
    """ω × r for ω = (0, 0, OMEGA_EARTH_RAD_S), ``(..., 3)``."""
    out = np.empty_like(r)
    out[..., 0] = -OMEGA_EARTH_RAD_S * r[..., 1]
    out[..., 1] = OMEGA_EARTH_RAD_S * r[..., 0]
    out[..., 2] = 0.0
    return out


def j2000_to_itrf_state(
    time: Time, r_j2000_m: ArrayLike, v_j2000_m_s: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Position and velocity J2000 → ITRF.

    In the PEF: ``r_pef = R3 NP r``, ``v_pef = R3 NP v − ω × r_pef``; then ``x_itrf = W x_pef``
    (Montenbruck & Gill §5.3; ω = OMEGA_EARTH_RAD_S about the CIP).  Neglected: the rates of
    precession, nutation and polar motion and the 8.5e-12 rad/s between the true GAST rate and
    the nominal ω, together ~1e-4 m/s at 7000 km.

    Shapes as :func:`rotate` with the matrices of ``time``: e.g. ``time`` scalar with
    ``(N,3)`` vectors, or ``time`` of shape ``(T,)`` with ``(T,3)``.  Units m, m/s.
    """
    w, r3, np_ = _matrices(time)
    c2p = r3 @ np_
    r_pef = rotate(c2p, r_j2000_m)
    v_pef = rotate(c2p, v_j2000_m_s) - _omega_cross(r_pef)
    return rotate(w, r_pef), rotate(w, v_pef)


def itrf_to_j2000_state(
    time: Time, r_itrf_m: ArrayLike, v_itrf_m_s: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Inverse of :func:`j2000_to_itrf_state`: ``v = (R3 NP)ᵀ (Wᵀ v_itrf + ω × Wᵀ r_itrf)``."""
    w, r3, np_ = _matrices(time)
    p2c = transpose(r3 @ np_)
    wt = transpose(w)
    r_pef = rotate(wt, r_itrf_m)
    v_pef = rotate(wt, v_itrf_m_s)
    return rotate(p2c, r_pef), rotate(p2c, v_pef + _omega_cross(r_pef))


def geodetic_from_itrf(r_itrf_m: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """WGS-84 geodetic latitude, longitude (rad) and ellipsoidal height (m) of ITRF points.

    Bowring's iteration on the reduced latitude β (Bowring 1976; M&G §5.5)::

        tan φ = (z + e'² b sin³β) / (p − e² a cos³β),   tan β = (1 − f) tan φ,

    then ``h = p cos φ + z sin φ − a √(1 − e² sin²φ)`` (stable at the poles and the equator).
    Four iterations reach < 1 µm from the ground to beyond GEO.  ``r_itrf_m``: ``(3,)`` or
    ``(..., 3)``; outputs shaped ``(...)``.  Longitude in (−π, π].
    """
    r = np.asarray(r_itrf_m, dtype=np.float64)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    a, b, e2 = WGS84_A_M, WGS84_B_M, WGS84_E2
    ep2 = e2 / (1.0 - e2)
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    beta = np.arctan2(z, (1.0 - WGS84_F) * p)
    lat = beta
    for _ in range(_BOWRING_ITERATIONS):  # fixed count: vectorised over all points
        sb, cb = np.sin(beta), np.cos(beta)
        lat = np.arctan2(z + ep2 * b * sb**3, p - e2 * a * cb**3)
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
    sl = np.sin(lat)
    h = p * np.cos(lat) + z * sl - a * np.sqrt(1.0 - e2 * sl * sl)
    return np.asarray(lat), np.asarray(lon), np.asarray(h)


def itrf_from_geodetic(lat_rad: ArrayLike, lon_rad: ArrayLike, height_m: ArrayLike) -> FloatArray:
    """ITRF Cartesian position (m) of WGS-84 geodetic coordinates, ``(..., 3)`` (broadcast).

    ``N = a / √(1 − e² sin²φ)``; ``r = ((N+h) cos φ cos λ, (N+h) cos φ sin λ, ((1−e²)N + h) sin φ)``.
    """
    lat = np.asarray(lat_rad, dtype=np.float64)
    lon = np.asarray(lon_rad, dtype=np.float64)
    h = np.asarray(height_m, dtype=np.float64)
    sl = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    cl = np.cos(lat)
    return np.stack(
        np.broadcast_arrays(
            (n + h) * cl * np.cos(lon), (n + h) * cl * np.sin(lon), ((1.0 - WGS84_E2) * n + h) * sl
        ),
        axis=-1,
    )


def spherical_from_itrf(r_itrf_m: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Geocentric spherical coordinates ``(r [m], colatitude θ [rad], east longitude λ [rad])``.

    θ = atan2(√(x²+y²), z) ∈ [0, π], λ = atan2(y, x) ∈ (−π, π]; the coordinates of the IGRF
    spherical-harmonic synthesis.  ``(3,)`` or ``(..., 3)`` in, ``(...)`` out.
    """
    r = np.asarray(r_itrf_m, dtype=np.float64)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    p = np.hypot(x, y)
    return np.asarray(np.hypot(p, z)), np.asarray(np.arctan2(p, z)), np.asarray(np.arctan2(y, x))

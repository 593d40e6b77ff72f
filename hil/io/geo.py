"""Earth-fixed views of J2000 positions for the viewers: sub-satellite points and the J2000→ITRF rotation.

For display only (ground tracks, Foxglove frame transforms): the rotation is the chain of
:mod:`hil.physics.frames`, ``U = R3(GAST) · N · P``, with zero UT1−UTC and polar motion, which places a
point within ~0.4 km of the full IERS-corrected position (|UT1−UTC| < 0.9 s at 465 m/s); the estimate
itself never goes through here.  So that a per-sample call stays cheap (the MCAP sink makes one per
state), ``N · P`` is taken at the nearest whole hour (it moves by < 0.01″ in 30 min: < 0.4 m at
7000 km) and cached; GAST is exact at every time.  Arrays are vectorised over samples:
``t_unix_utc_s`` ``(N,)``, positions ``(N, 3)`` m.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["j2000_to_itrf_matrices", "subsatellite_points"]

FloatArray = NDArray[np.float64]


@lru_cache(maxsize=1)
def _timescale() -> Any:
    from hil.physics.time import ConstantEOP, Timescale

    return Timescale(ConstantEOP(0.0, 0.0, 0.0, tai_minus_utc_s=None))


@lru_cache(maxsize=256)
def _np_at_hour(hour: float) -> FloatArray:
    from hil.physics.frames import precession_nutation_matrix

    m = np.asarray(precession_nutation_matrix(_timescale().from_unix_utc(np.array([hour * 3600.0]))))
    return m.reshape(3, 3)


def j2000_to_itrf_matrices(t_unix_utc_s: ArrayLike) -> FloatArray:
    """J2000 → ITRF rotation at each time, ``(N, 3, 3)`` (``r_itrf = U @ r_j2000``; module docstring)."""
    import erfa

    t = np.atleast_1d(np.asarray(t_unix_utc_s, dtype=np.float64))
    hours = np.round(t / 3600.0)
    uniq, inv = np.unique(hours, return_inverse=True)
    np_ = np.stack([_np_at_hour(float(h)) for h in uniq])[inv.reshape(-1)]
    gast = np.asarray(erfa.gst94(2440587.5, t / 86400.0))  # UT1 = UTC
    c, s = np.cos(gast), np.sin(gast)
    r3 = np.zeros(t.shape + (3, 3))
    r3[..., 0, 0] = c
    r3[..., 0, 1] = s
    r3[..., 1, 0] = -s
    r3[..., 1, 1] = c
    r3[..., 2, 2] = 1.0
    return np.asarray(r3 @ np_)


def subsatellite_points(t_unix_utc_s: ArrayLike, r_j2000_m: ArrayLike) -> tuple[FloatArray, FloatArray,
                                                                                 FloatArray]:
    """WGS-84 geodetic latitude and longitude (deg, longitude in (−180, 180]) and height (m) below each
    J2000 position at its time."""
    from hil.physics.frames import geodetic_from_itrf

    r = np.asarray(r_j2000_m, dtype=np.float64).reshape(-1, 3)
    u = j2000_to_itrf_matrices(t_unix_utc_s)
    lat, lon, h = geodetic_from_itrf(np.einsum("kij,kj->ki", u, r))
    return np.degrees(lat), np.degrees(lon), np.asarray(h)

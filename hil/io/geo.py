"""Earth-fixed views of J2000 positions for the viewers: sub-satellite points and the J2000→ITRF rotation.

For display only (ground tracks, Foxglove frame transforms): the rotation is
:func:`hil.physics.frames.j2000_to_itrf_matrix` with zero UT1−UTC and polar motion
(:class:`~hil.physics.time.ConstantEOP`), which places a point within ~0.4 km of the full
IERS-corrected position (|UT1−UTC| < 0.9 s at 465 m/s); the estimate itself never goes through here.
Arrays are vectorised over samples: ``t_unix_utc_s`` ``(N,)``, positions ``(N, 3)`` m.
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


def j2000_to_itrf_matrices(t_unix_utc_s: ArrayLike) -> FloatArray:
    """J2000 → ITRF rotation at each time, ``(N, 3, 3)`` (``r_itrf = U @ r_j2000``)."""
    from hil.physics.frames import j2000_to_itrf_matrix

    t = np.atleast_1d(np.asarray(t_unix_utc_s, dtype=np.float64))
    return np.asarray(j2000_to_itrf_matrix(_timescale().from_unix_utc(t))).reshape(-1, 3, 3)


def subsatellite_points(t_unix_utc_s: ArrayLike, r_j2000_m: ArrayLike) -> tuple[FloatArray, FloatArray,
                                                                                 FloatArray]:
    """WGS-84 geodetic latitude and longitude (deg, longitude in (−180, 180]) and height (m) below each
    J2000 position at its time."""
    from hil.physics.frames import geodetic_from_itrf

    r = np.asarray(r_j2000_m, dtype=np.float64).reshape(-1, 3)
    u = j2000_to_itrf_matrices(t_unix_utc_s)
    lat, lon, h = geodetic_from_itrf(np.einsum("kij,kj->ki", u, r))
    return np.degrees(lat), np.degrees(lon), np.asarray(h)

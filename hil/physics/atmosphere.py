"""Modified Harris–Priester atmosphere (filter side), Montenbruck & Gill, *Satellite Orbits*, §3.5.2.

The table (``hil/data/atmosphere/harris_priester_montenbruck_gill.csv``, M&G Table 3.8, mean solar
activity) gives at nodes h_i (100–1000 km) the minimum density ρ_m (night-side antapex) and the
maximum density ρ_M (apex of the diurnal bulge).  Between nodes both are interpolated exponentially
with the scale heights of the node pair (M&G eqs. 3.99–3.100):

    H_m,i = (h_i − h_{i+1}) / ln(ρ_m(h_{i+1}) / ρ_m(h_i)),   ρ_m(h) = ρ_m(h_i) exp((h_i − h)/H_m,i)

(the same for ρ_M), so the density is continuous at every node and decreases monotonically with h.
The diurnal bulge has its apex at the Sun's declination δ⊙ and at the right ascension α⊙ + λ_lag
(λ_lag ≈ 30°: the density peaks about two hours after local noon):

    e_b = (cos δ⊙ cos(α⊙ + λ_lag), cos δ⊙ sin(α⊙ + λ_lag), sin δ⊙)

and with ψ the angle between the satellite position and e_b (M&G eqs. 3.101–3.103):

    cos^n(ψ/2) = ((1 + e_r · e_b)/2)^{n/2},   ρ = ρ_m + (ρ_M − ρ_m) cos^n(ψ/2).

The exponent n is 2 for low-inclination orbits and 6 for polar ones (M&G); 4 is Orekit's default.

**Frame.** M&G use the true-of-date frame for r and the Sun.  Passing J2000 (EME2000) vectors for
both, as the filter does, turns the bulge by the precession since 2000 (≈ 0.014°/yr): a fraction of
the bulge's own modelling error, and exactly self-consistent when both vectors use the same frame.

**Out of range (a choice).** M&G's reference implementation returns 0 outside 100–1000 km.  Here both ends
are *extrapolated exponentially with the scale height of the last (first) table interval*:

- above 1000 km (H ≈ 131 km for ρ_m, 151 km for ρ_M) the density keeps decaying smoothly instead of
  dropping to 0 — the paper's Table 2 runs orbits at 1000 and 1500 km, and a UKF whose sigma points
  straddle 1000 km must not see a step (a jump to zero drag would make B* unobservable on one side
  and discontinuous in the other).  At 1500 km this gives ρ_m ≈ 2.8e-17, ρ_M ≈ 6.6e-16 kg/m³, the
  order of empirical models for mean activity;
- below 100 km the density is *held at its 100 km value* (≈ 5e-7 kg/m³).  No real orbit of this
  filter flies there; only a far-flung sigma point does (acquisition from a 1000 km error puts points
  thousands of km off), and an exponential extrapolation to sea level (≈ 1.6 kg/m³) gave such a
  point ~1e5 m/s² of drag and blew up the whole sigma-point set.

Hot path: :func:`harris_priester_kernel` is a numba kernel with all table arrays passed as
arguments, callable from other ``@njit`` code, over the point equations of
:mod:`hil.physics.force_kernels` (which the filter's kernels call too); :func:`harris_priester_density_kg_m3`
is the numpy front door.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import numpy.typing as npt

from hil._jit import njit
from hil.errors import DataError
from hil.physics.force_kernels import (
    bulge_apex_xyz,
    harris_priester_blend,
    harris_priester_bounds,
    harris_priester_cos2,
)

__all__ = [
    "HarrisPriesterTable",
    "bulge_apex_unit",
    "harris_priester_density_kg_m3",
    "harris_priester_kernel",
    "load_harris_priester_table",
]

FloatArray = npt.NDArray[np.float64]

#: Default lag of the bulge apex behind the Sun's right ascension, degrees (M&G, Orekit).
DEFAULT_LAG_DEG = 30.0
#: Default cosine exponent n (Orekit's; M&G: 2 low-inclination … 6 polar).
DEFAULT_COS_EXPONENT = 4


@dataclass(frozen=True)
class HarrisPriesterTable:
    """The Harris–Priester nodes and their per-interval inverse scale heights.

    Attributes:
        h_m: node heights, (K,), metres, strictly increasing.
        ln_rho_min: ln ρ_m at the nodes, (K,), ρ in kg/m³.
        ln_rho_max: ln ρ_M at the nodes, (K,).
        inv_scale_min_per_m: 1/H_m of interval i (nodes i, i+1), (K−1,), 1/m.
        inv_scale_max_per_m: 1/H_M of interval i, (K−1,), 1/m.
    """

    h_m: FloatArray
    ln_rho_min: FloatArray
    ln_rho_max: FloatArray
    inv_scale_min_per_m: FloatArray
    inv_scale_max_per_m: FloatArray

    @classmethod
    def from_nodes(cls, h_km: npt.ArrayLike, rho_min_kg_m3: npt.ArrayLike,
                   rho_max_kg_m3: npt.ArrayLike) -> HarrisPriesterTable:
        """Build from node heights (km) and densities (kg/m³); checks order and positivity."""
        h = np.asarray(h_km, dtype=np.float64) * 1e3
        lo = np.log(np.asarray(rho_min_kg_m3, dtype=np.float64))
        hi = np.log(np.asarray(rho_max_kg_m3, dtype=np.float64))
        if h.ndim != 1 or h.size < 2 or lo.shape != h.shape or hi.shape != h.shape:
            raise DataError("Harris–Priester table needs ≥ 2 nodes with h, rho_min, rho_max each")
        if not np.all(np.diff(h) > 0) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise DataError("Harris–Priester table: heights must increase and densities be positive")
        dh = np.diff(h)
        for arr, name in ((lo, "rho_min"), (hi, "rho_max")):
            inv = -np.diff(arr) / dh
            if not np.all(inv > 0):
                raise DataError(f"Harris–Priester table: {name} must decrease with height")
        for arr in (h, lo, hi):
            arr.setflags(write=False)
        inv_lo = -np.diff(lo) / dh
        inv_hi = -np.diff(hi) / dh
        inv_lo.setflags(write=False)
        inv_hi.setflags(write=False)
        return cls(h, lo, hi, inv_lo, inv_hi)


@lru_cache(maxsize=4)
def load_harris_priester_table(path: str | None = None) -> HarrisPriesterTable:
    """Read the vendored M&G table (or a CSV of the same layout) once; cached by path (read-only).

    CSV columns: ``altitude_km,rho_min_kg_m3,rho_max_kg_m3``; ``#`` lines are comments.
    """
    if path is None:
        from hil.data import data_path

        p = data_path("atmosphere", "harris_priester_montenbruck_gill.csv")
    else:
        p = Path(path)
    try:
        lines = [ln.strip() for ln in p.read_text().splitlines()]
    except OSError as exc:
        raise DataError(f"cannot read Harris–Priester table {p}: {exc}") from exc
    rows = [ln for ln in lines if ln and not ln.startswith("#")]
    if not rows or rows[0].replace(" ", "") != "altitude_km,rho_min_kg_m3,rho_max_kg_m3":
        raise DataError(f"{p}: expected the header altitude_km,rho_min_kg_m3,rho_max_kg_m3")
    try:
        vals = np.array([[float(x) for x in ln.split(",")] for ln in rows[1:]], dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"{p}: malformed row: {exc}") from exc
    if vals.ndim != 2 or vals.shape[1] != 3:
        raise DataError(f"{p}: every row needs 3 values")
    return HarrisPriesterTable.from_nodes(vals[:, 0], vals[:, 1], vals[:, 2])


def bulge_apex_unit(sun_unit: npt.ArrayLike, lag_deg: float = DEFAULT_LAG_DEG) -> FloatArray:
    """Unit vector of the bulge apex: the Sun direction turned by +λ_lag about the z axis.

    A rotation about z keeps the declination and adds λ_lag to the right ascension, which is exactly
    e_b = (cos δ cos(α + λ), cos δ sin(α + λ), sin δ).

    Args:
        sun_unit: Sun direction(s) (need not be normalised), (3,) or (N, 3), inertial (J2000/of date).
        lag_deg: λ_lag, degrees.

    Returns:
        (3,) or (N, 3) unit vectors.
    """
    s = np.asarray(sun_unit, dtype=np.float64)
    s = s / np.linalg.norm(s, axis=-1, keepdims=True)
    c, sn = math.cos(math.radians(lag_deg)), math.sin(math.radians(lag_deg))
    x = c * s[..., 0] - sn * s[..., 1]
    y = sn * s[..., 0] + c * s[..., 1]
    return np.stack((x, y, s[..., 2]), axis=-1)


@njit(cache=True)
def harris_priester_kernel(r_m: FloatArray, height_m: FloatArray, sun_m: FloatArray, cos_lag: float,
                           sin_lag: float, h_nodes_m: FloatArray, ln_rho_min: FloatArray,
                           ln_rho_max: FloatArray, inv_h_min: FloatArray, inv_h_max: FloatArray,
                           cos_exponent: float) -> FloatArray:
    """Numba kernel: densities (N,) kg/m³ from r (N, 3), height (N,) m, Sun (M, 3) with M = 1 or N.

    The Sun vectors need not be unit; the apex is the Sun direction turned by the lag about z
    (``cos_lag``, ``sin_lag`` of λ_lag).  Table arrays as in :class:`HarrisPriesterTable`.  See the
    module docstring for the equations and the extrapolation outside the table.
    """
    n = r_m.shape[0]
    m_sun = sun_m.shape[0]
    half_n = 0.5 * cos_exponent
    out = np.empty(n)
    ex = ey = ez = 0.0
    for k in range(n):
        if k == 0 or m_sun > 1:
            j = k if m_sun > 1 else 0
            ex, ey, ez = bulge_apex_xyz(sun_m[j, 0], sun_m[j, 1], sun_m[j, 2], cos_lag, sin_lag)
        h = height_m[k]
        if h < h_nodes_m[0]:
            h = h_nodes_m[0]
        _, rho_lo, rho_hi = harris_priester_bounds(h, h_nodes_m, ln_rho_min, ln_rho_max, inv_h_min, inv_h_max)
        _, _, c2 = harris_priester_cos2(r_m[k, 0], r_m[k, 1], r_m[k, 2], ex, ey, ez)
        out[k] = harris_priester_blend(rho_lo, rho_hi, c2**half_n)
    return out


def harris_priester_density_kg_m3(
    r_m: npt.ArrayLike,
    height_m: npt.ArrayLike,
    sun_unit: npt.ArrayLike,
    lag_deg: float = DEFAULT_LAG_DEG,
    cos_exponent: float = DEFAULT_COS_EXPONENT,
    table: HarrisPriesterTable | None = None,
) -> FloatArray:
    """Modified Harris–Priester density, kg/m³.

    Args:
        r_m: satellite position(s), (3,) or (N, 3), metres, inertial (J2000 or of date — the same
            frame as ``sun_unit``; only the direction is used).
        height_m: height(s) above the reference ellipsoid, scalar or (N,), metres (geodetic height;
            M&G use it; a spherical height differs by ≤ 21 km and is *not* a good substitute).
        sun_unit: Sun direction or position, (3,) or (N, 3) (normalised here), same frame as ``r_m``.
        lag_deg: λ_lag of the bulge apex east of the Sun, degrees (30° default).
        cos_exponent: n in cos^n(ψ/2): 2 (low inclination) … 6 (polar); default 4.
        table: nodes; default the vendored M&G table (:func:`load_harris_priester_table`).

    Returns:
        Density, scalar-shaped () for a (3,) ``r_m``, else (N,).

    Example::

        rho = harris_priester_density_kg_m3(r_j2000_m, h_m, sun_position_j2000_m(jd_tt))
    """
    tab = load_harris_priester_table() if table is None else table
    r = np.asarray(r_m, dtype=np.float64)
    single = r.ndim == 1
    r2 = np.ascontiguousarray(r.reshape(-1, 3))
    h = np.ascontiguousarray(np.broadcast_to(np.asarray(height_m, dtype=np.float64), (r2.shape[0],)))
    sun = np.ascontiguousarray(np.asarray(sun_unit, dtype=np.float64).reshape(-1, 3))
    if sun.shape[0] not in (1, r2.shape[0]):
        raise ValueError(f"sun_unit must be (3,) or ({r2.shape[0]}, 3); got {np.shape(sun_unit)}")
    lag = math.radians(lag_deg)
    rho = harris_priester_kernel(r2, h, sun, math.cos(lag), math.sin(lag), tab.h_m, tab.ln_rho_min,
                                 tab.ln_rho_max, tab.inv_scale_min_per_m, tab.inv_scale_max_per_m,
                                 float(cos_exponent))
    return rho.reshape(()) if single else rho

"""Cannonball solar radiation pressure and the Earth's shadow (Montenbruck & Gill §3.4).

Acceleration (M&G eq. 3.75, cannonball: the surface always faces the Sun):

    a_SRP = ν · P⊙ · C_R · (A/m) · (AU/|r − r⊙|)² · (r − r⊙)/|r − r⊙|

with P⊙ = 4.56e-6 N/m² at 1 AU, C_R the radiation-pressure coefficient (1 = absorbing, 2 = mirror
at normal incidence), A/m in m²/kg and ν ∈ [0, 1] the fraction of the solar disk seen.

Shadow models (``shadow=``):

* ``"none"`` — ν = 1 always: the filter's constant SRP of Case A (paper: "constant solar radiation
  pressure");
* ``"cylindrical"`` — ν = 0 when the satellite is behind the Earth (r·ŝ < 0) inside the cylinder of
  radius R⊕ along the Sun line, else 1 (M&G eq. 3.79);
* ``"conical"`` — umbra, penumbra and (formally) annular phases from the apparent radii of the Sun
  and the Earth seen from the satellite (M&G §3.4.2, eqs. 3.80–3.85)::

      a = asin(R⊙/|r⊙ − r|),  b = asin(R⊕/|r|),  c = acos(−r·(r⊙ − r)/(|r| |r⊙ − r|))
      c ≥ a + b  → ν = 1;    c ≤ b − a → ν = 0 (umbra);    c ≤ a − b → ν = 1 − b²/a² (annular)
      otherwise  x = (c² + a² − b²)/(2c),  y = √(a² − x²),
                 A = a² acos(x/a) + b² acos((c − x)/b) − c y,   ν = 1 − A/(π a²).

  ν is continuous at every boundary.  The Earth is a sphere of radius WGS-84 a (6378.137 km); its
  flattening (≤ 21 km) and the atmosphere's refraction are ignored — the truth's shadow model.

Frames: any inertial frame, geocentric; metres.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from hil._jit import njit
from hil.physics.constants import AU_M, SOLAR_PRESSURE_1AU_N_M2, SUN_RADIUS_M, WGS84_A_M

__all__ = [
    "SHADOW_MODELS",
    "shadow_function",
    "shadow_kernel",
    "srp_acceleration_m_s2",
    "srp_kernel",
]

FloatArray = npt.NDArray[np.float64]

#: Shadow model names and their kernel codes.
SHADOW_MODELS = {"none": 0, "cylindrical": 1, "conical": 2}

#: Radius of the shadowing Earth, m.
EARTH_SHADOW_RADIUS_M = WGS84_A_M


@njit(cache=True)
def _nu_one(rx: float, ry: float, rz: float, sx: float, sy: float, sz: float, model: int,
            r_earth: float, r_sun: float) -> float:
    if model == 0:
        return 1.0
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    if rn <= r_earth:
        return 0.0
    if model == 1:
        sn = math.sqrt(sx * sx + sy * sy + sz * sz)
        proj = (rx * sx + ry * sy + rz * sz) / sn
        if proj >= 0.0:
            return 1.0
        perp2 = rn * rn - proj * proj
        return 0.0 if perp2 < r_earth * r_earth else 1.0
    dx, dy, dz = sx - rx, sy - ry, sz - rz
    dn = math.sqrt(dx * dx + dy * dy + dz * dz)
    a = math.asin(min(r_sun / dn, 1.0))
    b = math.asin(min(r_earth / rn, 1.0))
    cc = -(rx * dx + ry * dy + rz * dz) / (rn * dn)
    c = math.acos(max(-1.0, min(1.0, cc)))
    if c >= a + b:
        return 1.0
    if c <= b - a:
        return 0.0
    if c <= a - b:
        return 1.0 - (b * b) / (a * a)
    x = (c * c + a * a - b * b) / (2.0 * c)
    y = math.sqrt(max(a * a - x * x, 0.0))
    area = (a * a * math.acos(max(-1.0, min(1.0, x / a)))
            + b * b * math.acos(max(-1.0, min(1.0, (c - x) / b))) - c * y)
    nu = 1.0 - area / (math.pi * a * a)
    return max(0.0, min(1.0, nu))


@njit(cache=True)
def shadow_kernel(r_sat_m: FloatArray, r_sun_m: FloatArray, model: int, r_earth_m: float,
                  r_sun_radius_m: float) -> FloatArray:
    """Numba kernel of :func:`shadow_function`: r (N, 3), Sun (3,), model code → ν (N,)."""
    n = r_sat_m.shape[0]
    out = np.empty(n)
    for k in range(n):
        out[k] = _nu_one(r_sat_m[k, 0], r_sat_m[k, 1], r_sat_m[k, 2], r_sun_m[0], r_sun_m[1], r_sun_m[2],
                         model, r_earth_m, r_sun_radius_m)
    return out


@njit(cache=True)
def srp_kernel(r_sat_m: FloatArray, r_sun_m: FloatArray, cr: float, area_to_mass_m2_kg: float,
               model: int, p_1au_n_m2: float, au_m: float, r_earth_m: float,
               r_sun_radius_m: float) -> FloatArray:
    """Numba kernel of :func:`srp_acceleration_m_s2`: r (N, 3), Sun (3,) → (N, 3) m/s²."""
    n = r_sat_m.shape[0]
    out = np.empty((n, 3))
    sx, sy, sz = r_sun_m[0], r_sun_m[1], r_sun_m[2]
    for k in range(n):
        rx, ry, rz = r_sat_m[k, 0], r_sat_m[k, 1], r_sat_m[k, 2]
        ex, ey, ez = rx - sx, ry - sy, rz - sz
        d2 = ex * ex + ey * ey + ez * ez
        d = math.sqrt(d2)
        nu = _nu_one(rx, ry, rz, sx, sy, sz, model, r_earth_m, r_sun_radius_m)
        c = nu * p_1au_n_m2 * cr * area_to_mass_m2_kg * (au_m * au_m / d2) / d
        out[k, 0] = c * ex
        out[k, 1] = c * ey
        out[k, 2] = c * ez
    return out


def _model_code(shadow: str) -> int:
    try:
        return SHADOW_MODELS[shadow]
    except KeyError:
        raise ValueError(f"shadow must be one of {sorted(SHADOW_MODELS)}; got {shadow!r}") from None


def shadow_function(r_sat_m: npt.ArrayLike, r_sun_m: npt.ArrayLike, shadow: str = "conical") -> FloatArray:
    """Fraction ν ∈ [0, 1] of the solar disk visible from the satellite.

    Args:
        r_sat_m: geocentric satellite position(s), (3,) or (N, 3), metres.
        r_sun_m: geocentric Sun position (3,), metres, same frame.
        shadow: "none" | "cylindrical" | "conical" (see the module docstring).

    Returns:
        ν, shape () for a (3,) input, else (N,).
    """
    r = np.asarray(r_sat_m, dtype=np.float64)
    nu = shadow_kernel(np.ascontiguousarray(r.reshape(-1, 3)),
                       np.ascontiguousarray(r_sun_m, dtype=np.float64).reshape(3),
                       _model_code(shadow), EARTH_SHADOW_RADIUS_M, SUN_RADIUS_M)
    return nu.reshape(()) if r.ndim == 1 else nu


def srp_acceleration_m_s2(r_sat_m: npt.ArrayLike, r_sun_m: npt.ArrayLike, cr: float,
                          area_to_mass_m2_kg: float, shadow: str = "none") -> FloatArray:
    """Cannonball SRP acceleration, m/s², pointing away from the Sun.

    Args:
        r_sat_m: geocentric satellite position(s), (3,) or (N, 3), metres, inertial (J2000).
        r_sun_m: geocentric Sun position (3,), metres, same frame.
        cr: radiation-pressure coefficient C_R (1.0 in the paper's scenarios).
        area_to_mass_m2_kg: A/m, m²/kg.
        shadow: "none" (filter, Case A) | "cylindrical" | "conical" (truth).

    Returns:
        Acceleration, the shape of ``r_sat_m``.  At 1 AU in full sunlight |a| = P⊙ C_R A/m.
    """
    r = np.asarray(r_sat_m, dtype=np.float64)
    out = srp_kernel(np.ascontiguousarray(r.reshape(-1, 3)),
                     np.ascontiguousarray(r_sun_m, dtype=np.float64).reshape(3), float(cr),
                     float(area_to_mass_m2_kg), _model_code(shadow), SOLAR_PRESSURE_1AU_N_M2, AU_M,
                     EARTH_SHADOW_RADIUS_M, SUN_RADIUS_M)
    return out.reshape(r.shape)

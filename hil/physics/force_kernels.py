"""The point equations of the force models: one state, one body, scalars in and out, numba-compiled.

Each equation is written once here and called by every kernel that evaluates it: the physics front
doors (:func:`hil.physics.atmosphere.harris_priester_kernel`, :func:`hil.physics.drag.drag_kernel`,
:func:`hil.physics.ephemeris.third_body_kernel`, used by :func:`hil.physics.forces.acceleration_j2000_m_s2`
for the truth and the filter's numpy side) and the filter's compiled dynamics
(:mod:`hil.estimation.orbit_kernels`, :mod:`hil.estimation.compiled_forces`).  The functions hold no
model: the table, the lag and exponent of the bulge, the B*, the gravitational parameters, the body
positions and the SRP constant are arguments, so the truth and the filter pass their own.

Equations (Montenbruck & Gill, *Satellite Orbits*, 2000):

* Harris–Priester (§3.5.2, :mod:`hil.physics.atmosphere`): the bulge apex ê_b
  (:func:`bulge_apex_xyz`), the table interval and its two exponentials ρ_m, ρ_M
  (:func:`harris_priester_bounds`), cos²(ψ/2) = (1 + r̂·ê_b)/2 (:func:`harris_priester_cos2`) and
  ρ = ρ_m + (ρ_M − ρ_m) cos^n(ψ/2) (:func:`harris_priester_blend`);
* drag in a co-rotating atmosphere (§3.5.1, :mod:`hil.physics.drag`), a = −½ B* ρ |w| w,
  w = v − ω × r (:func:`corotating_drag`);
* a third body in Battin's form (§3.2, :mod:`hil.physics.ephemeris`), a = −GM/|d|³ (r + f(q) s)
  (:func:`battin_third_body`);
* cannonball SRP without shadow (§3.4), a = k e/|e|³, e = r − r⊙ (:func:`cannonball_srp`).

Where two kernels evaluate a power in different but equivalent ways (the vectorised filter kernels
write x^{3/2} as x√x and c² as c·c), the function takes the choice as an argument, so that each kernel
keeps its own rounding.  Frames: any one inertial frame for all vectors of a call (J2000 in this
package), geocentric, metres and seconds.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from hil._jit import njit

__all__ = [
    "battin_third_body",
    "bulge_apex_xyz",
    "cannonball_srp",
    "corotating_drag",
    "harris_priester_blend",
    "harris_priester_bounds",
    "harris_priester_cos2",
]

FloatArray = npt.NDArray[np.float64]


@njit(cache=True, inline="always")
def bulge_apex_xyz(sx: float, sy: float, sz: float, cos_lag: float,
                   sin_lag: float) -> tuple[float, float, float]:
    """Unit vector ê_b of the diurnal bulge's apex: the Sun direction turned by λ_lag about z.

    Args:
        sx, sy, sz: Sun position (or direction, any length > 0), m, inertial.
        cos_lag, sin_lag: cosine and sine of the lag λ_lag of the apex east of the Sun.

    Returns:
        (ex, ey, ez), the same frame, unit length.
    """
    sn = math.sqrt(sx * sx + sy * sy + sz * sz)
    ex = (cos_lag * sx - sin_lag * sy) / sn
    ey = (sin_lag * sx + cos_lag * sy) / sn
    ez = sz / sn
    return ex, ey, ez


@njit(cache=True, inline="always")
def harris_priester_bounds(h_m: float, h_nodes_m: FloatArray, ln_rho_min: FloatArray, ln_rho_max: FloatArray,
                           inv_h_min: FloatArray, inv_h_max: FloatArray) -> tuple[int, float, float]:
    """Table interval i of a height and the night-side and apex densities ρ_m, ρ_M there, kg/m³.

    i is the node below h (``searchsorted(h_nodes_m, h, side="right") − 1`` by binary search), clipped
    to the first and last interval, so above the table both extrapolate with the last interval's scale
    height; ``ρ = exp(ln ρ(h_i) − (h − h_i)/H_i)`` for each.  Holding the density below the first node
    is the caller's (it passes h clipped there).

    Args:
        h_m: geodetic height, m.
        h_nodes_m, ln_rho_min, ln_rho_max, inv_h_min, inv_h_max: the table
            (:class:`hil.physics.atmosphere.HarrisPriesterTable`: node heights m, ln ρ of kg/m³,
            inverse scale heights 1/m).

    Returns:
        (i, ρ_m, ρ_M).
    """
    n_tab = h_nodes_m.shape[0]
    lo = 0
    hi = n_tab
    while lo < hi:
        mid = (lo + hi) >> 1
        if h_nodes_m[mid] <= h_m:
            lo = mid + 1
        else:
            hi = mid
    i = lo - 1
    if i < 0:
        i = 0
    elif i > n_tab - 2:
        i = n_tab - 2
    dh = h_m - h_nodes_m[i]
    rho_lo = math.exp(ln_rho_min[i] - dh * inv_h_min[i])
    rho_hi = math.exp(ln_rho_max[i] - dh * inv_h_max[i])
    return i, rho_lo, rho_hi


@njit(cache=True, inline="always")
def harris_priester_cos2(rx: float, ry: float, rz: float, ex: float, ey: float,
                         ez: float) -> tuple[float, float, float]:
    """cos²(ψ/2) = (1 + r̂·ê_b)/2 (clipped at 0), ψ the angle between r and the bulge apex ê_b.

    Args:
        rx, ry, rz: position, m, the frame of ê_b.
        ex, ey, ez: unit bulge apex (:func:`bulge_apex_xyz`).

    Returns:
        (|r| m, r̂·ê_b, cos²(ψ/2)).
    """
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    cosang = (rx * ex + ry * ey + rz * ez) / rn
    c2 = 0.5 * (1.0 + cosang)
    if c2 < 0.0:
        c2 = 0.0
    return rn, cosang, c2


@njit(cache=True, inline="always")
def harris_priester_blend(rho_lo: float, rho_hi: float, cpow: float) -> float:
    """ρ = ρ_m + (ρ_M − ρ_m) cos^n(ψ/2), kg/m³, from ρ_m, ρ_M (kg/m³) and ``cpow`` = cos^n(ψ/2)."""
    return rho_lo + (rho_hi - rho_lo) * cpow


@njit(cache=True, inline="always")
def corotating_drag(rx: float, ry: float, vx: float, vy: float, vz: float, rho: float, bstar: float,
                    omega: float) -> tuple[float, float, float, float, float, float, float]:
    """Drag a = −½ B* ρ |w| w of an atmosphere rotating at ω about z, w = v − ω × r.

    Args:
        rx, ry: position x, y, m (z does not enter ω × r), inertial.
        vx, vy, vz: inertial velocity, m/s.
        rho: density, kg/m³.
        bstar: B* = C_D A/m, m²/kg.
        omega: rotation rate of the atmosphere about z, rad/s.

    Returns:
        (ax, ay, az) m/s², (wx, wy, wz) m/s, |w| m/s.
    """
    wx = vx + omega * ry
    wy = vy - omega * rx
    wz = vz
    speed = math.sqrt(wx * wx + wy * wy + wz * wz)
    c = -0.5 * bstar * rho * speed
    return c * wx, c * wy, c * wz, wx, wy, wz, speed


@njit(cache=True, inline="always")
def battin_third_body(rx: float, ry: float, rz: float, sx: float, sy: float, sz: float, ss: float,
                      gm: float, sqrt_power: bool) -> tuple[float, float, float, float, float, float, float,
                                                            float]:
    """Perturbation of a point mass on a geocentric satellite, Battin's form (no cancellation).

    q = r·(r − 2s)/(s·s), f(q) = q (3 + 3q + q²)/(1 + (1 + q)^{3/2}), a = −GM/|d|³ (r + f(q) s),
    d = s − r (:func:`hil.physics.ephemeris.third_body_acceleration_m_s2`).

    Args:
        rx, ry, rz: satellite position, m.
        sx, sy, sz: body position, m, the same frame.
        ss: s·s, m².
        gm: the body's gravitational parameter, m³/s².
        sqrt_power: (1 + q)^{3/2} as (1 + q)·√(1 + q) instead of a power (rounding-level difference).

    Returns:
        (ax, ay, az) m/s², −GM/|d|³ (1/s²), (dx, dy, dz) m and |d| m.
    """
    dx, dy, dz = sx - rx, sy - ry, sz - rz
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    q = (rx * (rx - 2.0 * sx) + ry * (ry - 2.0 * sy) + rz * (rz - 2.0 * sz)) / ss
    q1 = 1.0 + q
    p32 = q1 * math.sqrt(q1) if sqrt_power else q1**1.5
    fq = q * (3.0 + 3.0 * q + q * q) / (1.0 + p32)
    cc = -gm / (d * d * d)
    return cc * (rx + fq * sx), cc * (ry + fq * sy), cc * (rz + fq * sz), cc, dx, dy, dz, d


@njit(cache=True, inline="always")
def cannonball_srp(rx: float, ry: float, rz: float, sx: float, sy: float, sz: float,
                   k: float) -> tuple[float, float, float, float, float, float, float, float]:
    """Cannonball SRP in full sunlight, a = k e/|e|³, e = r − r⊙.

    Args:
        rx, ry, rz: satellite position, m.
        sx, sy, sz: Sun position, m, the same frame.
        k: P⊙ C_R (A/m) AU², m³/s² (P⊙ at 1 AU in N/m², A/m in m²/kg, AU in m).

    Returns:
        (ax, ay, az) m/s², (ex, ey, ez) m, |e| m and k/|e|³ (1/s²).
    """
    ex, ey, ez = rx - sx, ry - sy, rz - sz
    d2 = ex * ex + ey * ey + ez * ez
    d = math.sqrt(d2)
    cs = k / d2 / d
    return cs * ex, cs * ey, cs * ez, ex, ey, ez, d, cs

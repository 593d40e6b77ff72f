"""Atmospheric drag with a co-rotating atmosphere (Montenbruck & Gill, *Satellite Orbits*, §3.5.1).

    v_rel = v − ω⊕ × r,   ω⊕ = (0, 0, ω_E)
    a_drag = −½ B* ρ |v_rel| v_rel,   B* = C_D A / m   [m²/kg]

**B* convention.** B* here is the paper's "inverse ballistic coefficient", C_D·A/m in m²/kg (e.g.
2.0 × 0.02 = 0.04 m²/kg, the ``bstar0`` of the scenarios).  It is *not* the SGP4/TLE B* (1/Earth
radii, which includes ρ0/2); the ½ is written out in the acceleration.

**Frame.** r and v are J2000 (EME2000).  The atmosphere co-rotates about the true rotation axis of
date; using the J2000 z axis instead tilts ω⊕ by the precession since 2000 (≈ 0.014°/yr, i.e.
≤ 0.4° by 2030; ≈ 0.35° for 1980), which changes |ω⊕ × r| ≈ 0.5 km/s by ≤ 3.5 m/s across-track, a
~0.05 % effect on |v_rel| and far below the density model's own error.  ω_E is the nominal mean rate
``OMEGA_EARTH_RAD_S`` (polar motion and LOD variations are negligible here).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from hil._jit import njit
from hil.physics.constants import OMEGA_EARTH_RAD_S
from hil.physics.force_kernels import corotating_drag

__all__ = ["drag_acceleration_m_s2", "drag_kernel", "relative_wind_m_s"]

FloatArray = npt.NDArray[np.float64]


def relative_wind_m_s(r_j2000_m: npt.ArrayLike, v_j2000_m_s: npt.ArrayLike,
                      omega_rad_s: float = OMEGA_EARTH_RAD_S) -> FloatArray:
    """Velocity relative to the co-rotating atmosphere, v − ω × r with ω = (0, 0, ω_E), m/s.

    (ω × r = (−ω r_y, ω r_x, 0).)  Shapes (3,) or (N, 3), J2000.
    """
    r = np.asarray(r_j2000_m, dtype=np.float64)
    v = np.asarray(v_j2000_m_s, dtype=np.float64)
    out = np.array(v, dtype=np.float64, copy=True)
    out[..., 0] += omega_rad_s * r[..., 1]
    out[..., 1] -= omega_rad_s * r[..., 0]
    return out


@njit(cache=True)
def drag_kernel(r_m: FloatArray, v_m_s: FloatArray, rho_kg_m3: FloatArray, bstar_m2_kg: FloatArray,
                omega_rad_s: float) -> FloatArray:
    """Numba kernel of :func:`drag_acceleration_m_s2`: r, v (N, 3), ρ (N,), B* (M,) M = 1 or N → (N, 3)
    (the point equation :func:`hil.physics.force_kernels.corotating_drag`)."""
    n = r_m.shape[0]
    mb = bstar_m2_kg.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        b = bstar_m2_kg[k] if mb > 1 else bstar_m2_kg[0]
        ax, ay, az, _, _, _, _ = corotating_drag(r_m[k, 0], r_m[k, 1], v_m_s[k, 0], v_m_s[k, 1], v_m_s[k, 2],
                                                 rho_kg_m3[k], b, omega_rad_s)
        out[k, 0] = ax
        out[k, 1] = ay
        out[k, 2] = az
    return out


def drag_acceleration_m_s2(r_j2000_m: npt.ArrayLike, v_j2000_m_s: npt.ArrayLike,
                           density_kg_m3: npt.ArrayLike, bstar_m2_kg: npt.ArrayLike,
                           omega_rad_s: float = OMEGA_EARTH_RAD_S) -> FloatArray:
    """Drag acceleration a = −½ B* ρ |v_rel| v_rel, m/s², J2000.

    Args:
        r_j2000_m: position(s), (3,) or (N, 3), metres, J2000.
        v_j2000_m_s: inertial velocity(ies), same shape, m/s, J2000.
        density_kg_m3: ρ, scalar or (N,), kg/m³ (Harris–Priester for the filter, NRLMSIS for the truth).
        bstar_m2_kg: B* = C_D·A/m, scalar or (N,), m²/kg (one per sigma point when estimated).
        omega_rad_s: Earth rotation rate about J2000 z, rad/s.

    Returns:
        Acceleration, the shape of ``r_j2000_m``.
    """
    r = np.asarray(r_j2000_m, dtype=np.float64)
    r2 = np.ascontiguousarray(r.reshape(-1, 3))
    n = r2.shape[0]
    v2 = np.ascontiguousarray(np.asarray(v_j2000_m_s, dtype=np.float64).reshape(-1, 3))
    if v2.shape != r2.shape:
        raise ValueError(f"r and v shapes differ: {r.shape} vs {np.shape(v_j2000_m_s)}")
    rho = np.ascontiguousarray(np.broadcast_to(np.asarray(density_kg_m3, dtype=np.float64), (n,)))
    b = np.ascontiguousarray(np.asarray(bstar_m2_kg, dtype=np.float64).reshape(-1))
    if b.shape[0] not in (1, n):
        raise ValueError(f"bstar_m2_kg must be scalar or ({n},); got {np.shape(bstar_m2_kg)}")
    return drag_kernel(r2, v2, rho, b, float(omega_rad_s)).reshape(r.shape)

"""The magnetospheric ring current as one number: an external axial dipole and its induced part.

The ring current's field near the Earth is, to first order, uniform and along the geomagnetic dipole
axis — the external Gauss coefficient q₁⁰ in dipole (SM) coordinates, the quantity behind the Dst
index (Langel & Estes 1985; the "RC" term of the CHAOS and POMME models).  A southward disturbance
of amplitude q nT (q > 0 when Dst < 0) also induces currents in the conducting Earth whose field is an
internal dipole Q·q along the same axis, Q ≈ 0.27–0.3 for periods of hours to days (Langel & Estes
1985: 0.27; Olsen et al. 2005).  With d̂ the unit vector to the boreal geomagnetic pole,
d̂ = −(g₁¹, h₁¹, g₁⁰)/|·| of the main-field model, and a its reference radius (IGRF 6371.2 km)::

    B_rc(r) = q · E(r),     E(r) = −d̂ + Q (a/r)³ (3 (d̂·r̂) r̂ − d̂)            (nT per nT of q, ITRF)

The gradient, for the EKF (analytic; no differences)::

    ∂E_i/∂r_j = Q a³ [3 (d_j r_i + (d·r) δ_ij + d_i r_j) / r⁵ − 15 (d·r) r_i r_j / r⁷]

The axial dipole is approximate in two ways a user should know: the dipole axis is the model's at one
epoch (it moves 0.05°/yr), and the real ring current is asymmetric (local-time dependent) in storms.
The filter's ``estimate_external_field`` state is this q, a first-order Gauss–Markov process
(:mod:`hil.estimation.state_layout`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import ConfigError
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = ["DEFAULT_INDUCTION_RATIO", "dipole_axis_itrf", "ring_current_basis_itrf",
           "ring_current_gradient_itrf"]

FloatArray = NDArray[np.float64]

#: Q of Langel & Estes (1985) for the Dst-scale ring current.
DEFAULT_INDUCTION_RATIO = 0.27

_A_M = IGRF_REFERENCE_RADIUS_M


def dipole_axis_itrf(g: ArrayLike, h: ArrayLike) -> FloatArray:
    """Unit vector to the boreal geomagnetic pole, ITRF: d̂ = −(g₁¹, h₁¹, g₁⁰)/|·|, from Schmidt Gauss
    coefficient arrays ``g``, ``h`` indexed ``[n, m]`` (nT) → (3,).

    >>> d = dipole_axis_itrf([[0, 0], [-29442.0, -1501.0]], [[0, 0], [0, 4797.0]])  # g10 g11 h11 of IGRF 2005
    >>> bool(d[2] > 0.97), round(float(np.degrees(np.arcsin(d[2]))), 1)   # latitude of the pole
    (True, 80.3)
    """
    ga, ha = np.asarray(g, dtype=np.float64), np.asarray(h, dtype=np.float64)
    v = -np.array([ga[1, 1], ha[1, 1], ga[1, 0]])
    norm = float(np.linalg.norm(v))
    if not norm > 0.0:
        raise ConfigError("dipole axis: the degree-1 Gauss coefficients are all zero")
    return np.asarray(v / norm)


def ring_current_basis_itrf(r_itrf_m: ArrayLike, axis_itrf: ArrayLike,
                            induction_ratio: float = DEFAULT_INDUCTION_RATIO) -> FloatArray:
    """E(r) of the module docstring: the field of q = 1 nT at ``r_itrf_m`` (N, 3) m → (N, 3) nT, ITRF.

    A (3,) position gives (3,).  ``axis_itrf`` (3,) unit vector; ``induction_ratio`` Q ≥ 0.
    """
    r = np.asarray(r_itrf_m, dtype=np.float64)
    single = r.ndim == 1
    r2 = r.reshape(-1, 3)
    d = np.asarray(axis_itrf, dtype=np.float64).reshape(1, 3)
    rn = np.sqrt(np.einsum("ni,ni->n", r2, r2))[:, None]
    rh = r2 / rn
    cos = np.einsum("ni,ni->n", rh, np.broadcast_to(d, r2.shape))[:, None]
    e = -d + induction_ratio * (_A_M / rn) ** 3 * (3.0 * cos * rh - d)
    return np.asarray(e[0] if single else e)


def ring_current_gradient_itrf(r_itrf_m: ArrayLike, axis_itrf: ArrayLike,
                               induction_ratio: float = DEFAULT_INDUCTION_RATIO) -> FloatArray:
    """∂E/∂r (3, 3), nT/m per nT of q, at one position (3,) m (module docstring)."""
    r = np.asarray(r_itrf_m, dtype=np.float64).reshape(3)
    d = np.asarray(axis_itrf, dtype=np.float64).reshape(3)
    rn = float(np.linalg.norm(r))
    dr = float(d @ r)
    g = (3.0 * (np.outer(r, d) + dr * np.eye(3) + np.outer(d, r)) / rn**5
         - 15.0 * dr * np.outer(r, r) / rn**7)
    return np.asarray(induction_ratio * _A_M**3 * g)

"""The field of single low-degree Gauss coefficients, in closed form (degrees 1 and 2).

A main-field model is linear in its Gauss coefficients, so a small correction δg, δh to the degree-1
and degree-2 terms adds the field ``ΔB(r) = Σ_k c_k · B_k(r)``, where ``B_k`` is the field of a *unit*
(1 nT) coefficient ``k``.  The filter's consider parameters (:mod:`hil.estimation.field_measurement`,
``consider_field_degree``) are such corrections, and every sigma point needs ``B_k`` at its own position,
so this module gives the basis for N points in one array expression.

With the reference radius ``a`` (IGRF: 6371.2 km) and Schmidt semi-normalised harmonics, the potential
of degree n is ``V_n = a (a/r)^{n+1} Σ_m [g cos mφ + h sin mφ] P_n^m(cos θ)``; as a solid harmonic,
``r^n P_n^m(cos θ) {cos, sin}(mφ)`` is a homogeneous polynomial p(x, y, z) of degree n, so

    V = a^{n+2} p / r^{2n+1},     B = −∇V = −a^{n+2} [∇p / r^{2n+1} − (2n+1) p r⃗ / r^{2n+3}]

with (Schmidt: P₁⁰ = cos θ, P₁¹ = sin θ, P₂⁰ = (3cos²θ − 1)/2, P₂¹ = √3 cos θ sin θ, P₂² = (√3/2) sin²θ)::

    g10: z        g11: x         h11: y
    g20: (3z² − r²)/2      g21: √3 xz      h21: √3 yz      g22: (√3/2)(x² − y²)      h22: √3 xy

The tests compare every basis field with the general synthesis of :func:`hil.geomag.igrf.field_itrf_nT`
fed a single unit coefficient.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import ConfigError
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = ["COEFFICIENT_LABELS", "n_coefficients", "unit_coefficient_fields_itrf_nT"]

#: Coefficient order of the basis (and of the consider states): degree 1, then degree 2.
COEFFICIENT_LABELS: tuple[str, ...] = ("g10", "g11", "h11", "g20", "g21", "h21", "g22", "h22")

_S3 = math.sqrt(3.0)


def n_coefficients(degree: int) -> int:
    """Number of Gauss coefficients of degrees 1..``degree``: 3 (degree 1) or 8 (degree 2)."""
    if degree not in (1, 2):
        raise ConfigError(f"low-degree basis: degree must be 1 or 2, got {degree!r}",
                          key="filter.consider_field_degree")
    return degree * (degree + 2)


def unit_coefficient_fields_itrf_nT(r_itrf_m: ArrayLike, degree: int = 2,
                                    radius_m: float = IGRF_REFERENCE_RADIUS_M) -> NDArray[np.float64]:
    """Field (nT, ITRF axes) of each unit Gauss coefficient of degrees 1..``degree`` at ITRF positions.

    Parameters
    ----------
    r_itrf_m : (3,) or (N, 3)
        Geocentric ITRF positions, m.
    degree : 1 or 2
        Highest degree: 3 or 8 coefficients, in :data:`COEFFICIENT_LABELS` order.
    radius_m : float
        Reference radius of the model, m (IGRF: 6371.2 km).

    Returns
    -------
    (K, 3) or (N, K, 3) float64: ``B_k`` for a coefficient of 1 nT, so a correction vector c (K,) nT adds
    ``c @ B`` (3,) nT at a point.
    """
    k = n_coefficients(degree)
    r = np.asarray(r_itrf_m, dtype=np.float64)
    single = r.ndim == 1
    r2 = r.reshape(1, 3) if single else r
    x, y, z = r2[:, 0], r2[:, 1], r2[:, 2]
    rr = np.sqrt(x * x + y * y + z * z)
    a = float(radius_m)
    out = np.empty((r2.shape[0], k, 3))
    zero = np.zeros_like(x)
    # degree 1: p = z, x, y (gradients are unit vectors); V = a³ p / r³
    c1 = a**3 / rr**3
    for j, (p, grad) in enumerate(((z, (zero, zero, np.ones_like(x))), (x, (np.ones_like(x), zero, zero)),
                                   (y, (zero, np.ones_like(x), zero)))):
        _minus_grad(out[:, j], c1, grad, p, 3.0, r2, rr)
    if degree == 2:
        c2 = a**4 / rr**5
        polys = (
            (0.5 * (3.0 * z * z - rr * rr), (-x, -y, 2.0 * z)),
            (_S3 * x * z, (_S3 * z, zero, _S3 * x)),
            (_S3 * y * z, (zero, _S3 * z, _S3 * y)),
            (0.5 * _S3 * (x * x - y * y), (_S3 * x, -_S3 * y, zero)),
            (_S3 * x * y, (_S3 * y, _S3 * x, zero)),
        )
        for j, (p, grad) in enumerate(polys, start=3):
            _minus_grad(out[:, j], c2, grad, p, 5.0, r2, rr)
    return out[0] if single else out


def _minus_grad(dst: NDArray[np.float64], c: NDArray[np.float64], grad: tuple[NDArray[np.float64], ...],
                p: NDArray[np.float64], two_n_plus_1: float, r: NDArray[np.float64],
                rr: NDArray[np.float64]) -> None:
    """dst (N, 3) = −∇(c · p) for V = c p with c = a^{n+2}/r^{2n+1}: −c [∇p − (2n+1) p r⃗ / r²]."""
    f = two_n_plus_1 * p / (rr * rr)
    for i in range(3):
        dst[:, i] = -c * (grad[i] - f * r[:, i])

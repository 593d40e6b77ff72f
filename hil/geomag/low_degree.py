"""The field of single low-degree Gauss coefficients, in closed form (degrees 1 to 3).

A main-field model is linear in its Gauss coefficients, so a small correction δg, δh to the terms of
degrees 1..3 adds the field ``ΔB(r) = Σ_k c_k · B_k(r)``, where ``B_k`` is the field of a *unit*
(1 nT) coefficient ``k``.  The filter's consider parameters (:mod:`hil.estimation.field_measurement`,
``consider_field_degree``) are such corrections, and every sigma point needs ``B_k`` at its own position,
so this module gives the basis for N points in one array expression.

With the reference radius ``a`` (IGRF: 6371.2 km) and Schmidt semi-normalised harmonics, the potential
of degree n is ``V_n = a (a/r)^{n+1} Σ_m [g cos mφ + h sin mφ] P_n^m(cos θ)``; as a solid harmonic,
``r^n P_n^m(cos θ) {cos, sin}(mφ)`` is a homogeneous polynomial p(x, y, z) of degree n, so

    V = a^{n+2} p / r^{2n+1},     B = −∇V = −a^{n+2} [∇p / r^{2n+1} − (2n+1) p r⃗ / r^{2n+3}]

with (Schmidt: P₁⁰ = cos θ, P₁¹ = sin θ, P₂⁰ = (3cos²θ − 1)/2, P₂¹ = √3 cos θ sin θ, P₂² = (√3/2) sin²θ,
P₃⁰ = (5cos³θ − 3cos θ)/2, P₃¹ = √(3/8) sin θ (5cos²θ − 1), P₃² = (√15/2) cos θ sin²θ, P₃³ = √(5/8) sin³θ)::

    g10: z        g11: x         h11: y
    g20: (3z² − r²)/2      g21: √3 xz      h21: √3 yz      g22: (√3/2)(x² − y²)      h22: √3 xy
    g30: z³ − (3/2) z (x² + y²)      g31: √(3/8) x (4z² − x² − y²)      h31: √(3/8) y (4z² − x² − y²)
    g32: (√15/2) z (x² − y²)      h32: √15 xyz      g33: √(5/8)(x³ − 3xy²)      h33: √(5/8)(3x²y − y³)

The tests compare every basis field with the general synthesis of :func:`hil.geomag.igrf.field_itrf_nT`
fed a single unit coefficient.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil._jit import njit
from hil.errors import ConfigError
from hil.geomag.igrf import contract, prepare_field, solid_harmonics
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = ["COEFFICIENT_LABELS", "MAX_DEGREE", "coefficient_index", "coefficient_labels", "n_coefficients",
           "unit_coefficient_entries", "unit_coefficient_fields_itrf_nT"]

#: Highest degree of the basis (degrees 1–3 in closed form, above by the general synthesis).
MAX_DEGREE = 6
#: Highest degree of the closed form.
_CLOSED_FORM_DEGREE = 3


def coefficient_index(degree: int) -> tuple[tuple[int, int, bool], ...]:
    """``(n, m, is_h)`` of the coefficients of degrees 1..``degree`` in basis order: per degree n, g_n0,
    then g_nm, h_nm for m = 1..n."""
    out: list[tuple[int, int, bool]] = []
    for n in range(1, int(degree) + 1):
        out.append((n, 0, False))
        for m in range(1, n + 1):
            out += [(n, m, False), (n, m, True)]
    return tuple(out)


def coefficient_labels(degree: int) -> tuple[str, ...]:
    """Names of the coefficients of degrees 1..``degree`` in basis order (``"g10", "g11", "h11", "g20",
    …``; :func:`coefficient_index`)."""
    return tuple(f"{'h' if is_h else 'g'}{n}{m}" for n, m, is_h in coefficient_index(degree))


#: Coefficient order of the basis (and of the correction states) to :data:`MAX_DEGREE`.
COEFFICIENT_LABELS: tuple[str, ...] = coefficient_labels(MAX_DEGREE)

_S3 = math.sqrt(3.0)
_S38 = math.sqrt(3.0 / 8.0)
_S15 = math.sqrt(15.0)
_S58 = math.sqrt(5.0 / 8.0)


def n_coefficients(degree: int) -> int:
    """Number of Gauss coefficients of degrees 1..``degree``: degree (degree + 2), 3 for degree 1 to 48
    for :data:`MAX_DEGREE`."""
    if not isinstance(degree, int | np.integer) or not 1 <= degree <= MAX_DEGREE:
        raise ConfigError(f"low-degree basis: degree must be 1 to {MAX_DEGREE}, got {degree!r}",
                          key="filter.field_error.degree")
    return degree * (degree + 2)


def unit_coefficient_fields_itrf_nT(r_itrf_m: ArrayLike, degree: int = 2,
                                    radius_m: float = IGRF_REFERENCE_RADIUS_M) -> NDArray[np.float64]:
    """Field (nT, ITRF axes) of each unit Gauss coefficient of degrees 1..``degree`` at ITRF positions.

    Parameters
    ----------
    r_itrf_m : (3,) or (N, 3)
        Geocentric ITRF positions, m.
    degree : 1 … MAX_DEGREE
        Highest degree: degree (degree + 2) coefficients, in :data:`COEFFICIENT_LABELS` order (above
        degree 3 every coefficient by the general synthesis of :mod:`hil.geomag.igrf`).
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
    if degree > _CLOSED_FORM_DEGREE:
        if float(radius_m) != IGRF_REFERENCE_RADIUS_M:
            raise ConfigError("low-degree basis: above degree 3 only the IGRF reference radius")
        out = np.empty((r2.shape[0], k, 3))
        _unit_fields(np.ascontiguousarray(r2), _unit_prepared(int(degree)), int(degree), out)
        return out[0] if single else out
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
    if degree >= 2:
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
    if degree >= 3:
        c3 = a**5 / rr**7
        xx, yy, zz = x * x, y * y, z * z
        q = 4.0 * zz - xx - yy
        polys3 = (
            (z * zz - 1.5 * z * (xx + yy), (-3.0 * x * z, -3.0 * y * z, 3.0 * zz - 1.5 * (xx + yy))),
            (_S38 * x * q, (_S38 * (4.0 * zz - 3.0 * xx - yy), -2.0 * _S38 * x * y, 8.0 * _S38 * x * z)),
            (_S38 * y * q, (-2.0 * _S38 * x * y, _S38 * (4.0 * zz - xx - 3.0 * yy), 8.0 * _S38 * y * z)),
            (0.5 * _S15 * z * (xx - yy), (_S15 * x * z, -_S15 * y * z, 0.5 * _S15 * (xx - yy))),
            (_S15 * x * y * z, (_S15 * y * z, _S15 * x * z, _S15 * x * y)),
            (_S58 * (x * xx - 3.0 * x * yy), (3.0 * _S58 * (xx - yy), -6.0 * _S58 * x * y, zero)),
            (_S58 * (3.0 * xx * y - y * yy), (6.0 * _S58 * x * y, 3.0 * _S58 * (xx - yy), zero)),
        )
        for j, (p, grad) in enumerate(polys3, start=8):
            _minus_grad(out[:, j], c3, grad, p, 7.0, r2, rr)
    return out[0] if single else out


@functools.lru_cache(maxsize=4)
def _unit_prepared(degree: int) -> NDArray[np.float64]:
    """(K, 3, 2, degree + 2, degree + 2): :func:`hil.geomag.igrf.prepare_field` of each unit coefficient."""
    index = coefficient_index(degree)
    out = np.empty((len(index), 3, 2, degree + 2, degree + 2))
    for j, (n, m, is_h) in enumerate(index):
        g = np.zeros((degree + 1, degree + 1))
        h = np.zeros((degree + 1, degree + 1))
        (h if is_h else g)[n, m] = 1.0
        out[j] = prepare_field(g, h, degree)
    out.setflags(write=False)
    return out


def unit_coefficient_entries(degree: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64],
                                                  NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """The synthesis coefficients (:func:`hil.geomag.igrf.prepare_field`) of the unit Gauss coefficients of
    degrees 1..``degree`` as their nonzero entries ``(k, j, i, n, m, v)``: coefficient ``k`` (basis order)
    adds ``v · {V, W}[j][n, m]`` to the ITRF component ``i`` of its field, V, W the solid harmonics of
    :func:`hil.geomag.igrf.solid_harmonics`.  A unit coefficient of degree n touches only a handful of the
    harmonics of degree n + 1, so this is the cheap form for many points."""
    cbs = _unit_prepared(int(degree))
    k, i, j, n, m = np.nonzero(cbs)
    as_int = [np.ascontiguousarray(a, dtype=np.int64) for a in (k, j, i, n, m)]
    return as_int[0], as_int[1], as_int[2], as_int[3], as_int[4], np.ascontiguousarray(cbs[k, i, j, n, m])


@njit(cache=True)
def _unit_fields(r, cbs, degree, out):  # pragma: no cover - compiled
    """out (N, K, 3) = the field of each unit coefficient (prepared ``cbs``) at the N ITRF points ``r``."""
    work = np.empty((2, degree + 2, degree + 2))
    for p in range(r.shape[0]):
        solid_harmonics(r[p, 0], r[p, 1], r[p, 2], degree + 1, work)
        for k in range(cbs.shape[0]):
            for i in range(3):
                out[p, k, i] = contract(cbs[k, i], work, degree + 1)


def _minus_grad(dst: NDArray[np.float64], c: NDArray[np.float64], grad: tuple[NDArray[np.float64], ...],
                p: NDArray[np.float64], two_n_plus_1: float, r: NDArray[np.float64],
                rr: NDArray[np.float64]) -> None:
    """dst (N, 3) = −∇(c · p) for V = c p with c = a^{n+2}/r^{2n+1}: −c [∇p − (2n+1) p r⃗ / r²]."""
    f = two_n_plus_1 * p / (rr * rr)
    for i in range(3):
        dst[:, i] = -c * (grad[i] - f * r[:, i])

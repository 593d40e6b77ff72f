"""IGRF synthesis: the field vector and its analytic gradient, geocentric, in ITRF Cartesian axes.

The potential of the internal field (reference radius a = 6371.2 km, Schmidt semi-normalised Gauss
coefficients g_n^m, h_n^m in nT; geocentric r, colatitude θ, east longitude φ)::

    V(r) = a Σ_{n=1}^{N} (a/r)^{n+1} Σ_{m=0}^{n} (g_n^m cos mφ + h_n^m sin mφ) P̃_n^m(cos θ),
    B = −∇V,      ∂B_i/∂r_j = −∂²V/∂r_i∂r_j  (symmetric and traceless: the field is curl- and
                                                 divergence-free outside the sources).

How it is computed (Cunningham's Cartesian recursion, as for gravity in Montenbruck & Gill,
*Satellite Orbits*, 2000, §3.2.4-3.2.5).  With X = x/a, Y = y/a, Z = z/a, ρ² = X² + Y² + Z² and the
*unnormalised* Legendre functions P_n^m (no Condon-Shortley phase), the solid harmonics

    V_nm = ρ^−(n+1) P_n^m(cos θ) cos mφ,    W_nm = ρ^−(n+1) P_n^m(cos θ) sin mφ

follow from V_00 = 1/ρ, W_00 = 0 by

    V_mm = (2m−1) (X V_{m−1,m−1} − Y W_{m−1,m−1}) / ρ²,   W_mm = (2m−1) (X W_{m−1,m−1} + Y V_{m−1,m−1}) / ρ²,
    V_nm = [(2n−1) Z V_{n−1,m} − (n+m−1) V_{n−2,m}] / ((n−m) ρ²)     (same for W),

which uses only X, Y, Z and ρ: nothing is divided by sin θ, so the poles are ordinary points.
The potential is V/a = Σ c_nm V_nm + s_nm W_nm with c = S_nm g, s = S_nm h, S_n0 = 1,
S_nm = sqrt(2 (n−m)!/(n+m)!) (Schmidt → unnormalised).  Derivatives of solid harmonics are solid
harmonics one degree up (M&G eq. 3.33 applied to a single term; f = (n−m+2)(n−m+1))::

    ∂V_n0/∂X = −V_{n+1,1},   ∂V_n0/∂Y = −W_{n+1,1},   ∂V_nm/∂Z = −(n−m+1) V_{n+1,m},
    m>0: ∂V_nm/∂X = ½[−V_{n+1,m+1} + f V_{n+1,m−1}],  ∂V_nm/∂Y = ½[−W_{n+1,m+1} − f W_{n+1,m−1}],
         ∂W_nm/∂X = ½[−W_{n+1,m+1} + f W_{n+1,m−1}],  ∂W_nm/∂Y = ½[ V_{n+1,m+1} + f V_{n+1,m−1}],
         ∂W_nm/∂Z = −(n−m+1) W_{n+1,m}.

These act on the *coefficients*, not on the point: :func:`prepare_synthesis` applies them once per
coefficient set to get the coefficients of B_x, B_y, B_z (degree N+1) and of the six distinct
second derivatives (degree N+2).  Per point the kernel then runs one recursion to degree N+2 and
nine dot products — the gradient is exact (analytic), not a finite difference.

Components and signs.  ITRF Cartesian functions return B in the ITRF axes (nT).
:func:`field_spherical_nT` returns (B_r, B_θ, B_φ) = (radial *outward*, *south* (increasing θ),
*east*), the convention of ppigrf's ``igrf_gc``.  The paper's eq. (4) writes the magnitude with
down/east/north components (X, Y, Z of geomagnetism: north = −B_θ, east = B_φ, down = −B_r); the
magnitude is the same.

Numba kernels (``@njit(cache=True)``, coefficients as arguments):

* :func:`prepare_synthesis` ``(g, h, nmax) -> (cb, cg)`` — once per coefficient set (per epoch);
  :func:`prepare_field` ``-> cb`` when no gradient is needed;
* :func:`field_at_point` / :func:`field_gradient_at_point` — one position, caller-owned output and
  work buffers (``work = np.empty((2, nmax + 3, nmax + 3))``), for a fused filter kernel;
* ``_field_points`` / ``_field_gradient_points`` — loops over N points inside compiled code.

Example::

    >>> import numpy as np
    >>> from hil.geomag.igrf import IGRFModel
    >>> b = IGRFModel("IGRF13").field_itrf_nT(np.array([6371.2e3, 0.0, 0.0]), 2000.0)
    >>> bool(25e3 < np.linalg.norm(b) < 35e3)
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil._jit import njit
from hil.geomag.shc import DEFAULT_MAX_EXTRAPOLATION_YR, SHCModel, load_generation
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = [
    "field_spherical_nT",
    "field_itrf_nT",
    "field_and_gradient_itrf",
    "magnitude_and_gradient_itrf",
    "prepare_synthesis",
    "prepare_field",
    "prepare_field_many",
    "field_at_point",
    "field_gradient_at_point",
    "solid_harmonics",
    "contract",
    "IGRFModel",
]

#: Reference radius a of the expansion, m (a compile-time constant of the kernels).
_A_M = IGRF_REFERENCE_RADIUS_M


# --------------------------------------------------------------------------------------------------
# Compiled kernels
# --------------------------------------------------------------------------------------------------
@njit(cache=True)
def _derive(c, s, nin, axis, oc, os):  # pragma: no cover - compiled
    """Coefficients (oc, os) of ∂/∂X_axis of Σ_{n≤nin} c V + s W, expressed to degree nin+1.

    ``oc``/``os`` are overwritten (zeroed up to nin+1).  s[n, 0] is ignored (W_n0 ≡ 0).
    """
    for n in range(nin + 2):
        for m in range(n + 1):
            oc[n, m] = 0.0
            os[n, m] = 0.0
    for n in range(nin + 1):
        for m in range(n + 1):
            cv = c[n, m]
            sw = s[n, m] if m > 0 else 0.0
            if cv == 0.0 and sw == 0.0:
                continue
            if axis == 2:
                k = -(n - m + 1.0)
                oc[n + 1, m] += k * cv
                os[n + 1, m] += k * sw
            elif m == 0:
                if axis == 0:
                    oc[n + 1, 1] -= cv
                else:
                    os[n + 1, 1] -= cv
            else:
                f = (n - m + 2.0) * (n - m + 1.0)
                if axis == 0:
                    oc[n + 1, m + 1] -= 0.5 * cv
                    oc[n + 1, m - 1] += 0.5 * f * cv
                    os[n + 1, m + 1] -= 0.5 * sw
                    os[n + 1, m - 1] += 0.5 * f * sw
                else:
                    os[n + 1, m + 1] -= 0.5 * cv
                    os[n + 1, m - 1] -= 0.5 * f * cv
                    oc[n + 1, m + 1] += 0.5 * sw
                    oc[n + 1, m - 1] += 0.5 * f * sw


@njit(cache=True)
def _unnormalised(g, h, nmax):  # pragma: no cover - compiled
    """c = S g, s = S h on the unnormalised basis V_nm, W_nm; S_n0 = 1, S_nm = sqrt(2 (n−m)!/(n+m)!)."""
    n1 = nmax + 1
    c = np.zeros((n1, n1))
    s = np.zeros((n1, n1))
    for n in range(1, n1):
        c[n, 0] = g[n, 0]
        fact = 1.0  # (n−m)!/(n+m)! built up as m grows
        for m in range(1, n + 1):
            fact /= (n + m) * (n - m + 1.0)
            sn = math.sqrt(2.0 * fact)
            c[n, m] = g[n, m] * sn
            s[n, m] = h[n, m] * sn
    return c, s


@njit(cache=True)
def prepare_field(g, h, nmax):  # pragma: no cover - compiled
    """Field coefficients only: ``cb`` (3, 2, nmax+2, nmax+2) as in :func:`prepare_synthesis`."""
    c, s = _unnormalised(g, h, nmax)
    cb = np.zeros((3, 2, nmax + 2, nmax + 2))
    tmpc = np.zeros((nmax + 2, nmax + 2))
    tmps = np.zeros((nmax + 2, nmax + 2))
    for i in range(3):
        _derive(c, s, nmax, i, tmpc, tmps)
        for n in range(nmax + 2):
            for m in range(n + 1):
                cb[i, 0, n, m] = -tmpc[n, m]
                cb[i, 1, n, m] = -tmps[n, m]
    return cb


@njit(cache=True)
def prepare_field_many(g_all, h_all, nmax):  # pragma: no cover - compiled
    """:func:`prepare_field` of J coefficient sets ``g_all``, ``h_all`` (J, ≥nmax+1, ≥nmax+1) in one call:
    ``cb`` (J, 3, 2, nmax+2, nmax+2), row j that of set j (the same operations)."""
    J = g_all.shape[0]
    out = np.empty((J, 3, 2, nmax + 2, nmax + 2))
    for j in range(J):
        out[j] = prepare_field(g_all[j], h_all[j], nmax)
    return out


@njit(cache=True)
def prepare_synthesis(g, h, nmax):  # pragma: no cover - compiled
    """Field and gradient coefficients from Schmidt Gauss coefficients (compiled, once per epoch).

    Parameters
    ----------
    g, h : (≥nmax+1, ≥nmax+1) float64
        Schmidt semi-normalised Gauss coefficients, nT; ``g[n, m]``.
    nmax : int
        Degree of the synthesis.

    Returns
    -------
    cb : (3, 2, nmax+2, nmax+2)
        ``cb[i, 0]``, ``cb[i, 1]``: coefficients on V_nm, W_nm of B_i (nT), i = x, y, z (ITRF axes).
    cg : (6, 2, nmax+3, nmax+3)
        Coefficients of a·∂B_i/∂r_j (nT) for (i, j) = xx, xy, xz, yy, yz, zz.
    """
    c, s = _unnormalised(g, h, nmax)
    cb = prepare_field(g, h, nmax)
    cg = np.zeros((6, 2, nmax + 3, nmax + 3))
    tmpc = np.zeros((nmax + 2, nmax + 2))
    tmps = np.zeros((nmax + 2, nmax + 2))
    outc = np.zeros((nmax + 3, nmax + 3))
    outs = np.zeros((nmax + 3, nmax + 3))
    for i in range(3):
        _derive(c, s, nmax, i, tmpc, tmps)
        for j in range(i, 3):
            p = (0, 1, 2, -1, 3, 4, -1, -1, 5)[3 * i + j]
            _derive(tmpc, tmps, nmax + 1, j, outc, outs)
            for n in range(nmax + 3):
                for m in range(n + 1):
                    cg[p, 0, n, m] = -outc[n, m]
                    cg[p, 1, n, m] = -outs[n, m]
    return cb, cg


@njit(cache=True)
def solid_harmonics(x_m, y_m, z_m, ndeg, work):  # pragma: no cover - compiled
    """V_nm, W_nm (unnormalised, dimensionless) to degree ``ndeg`` into work[0], work[1]."""
    X = x_m / _A_M
    Y = y_m / _A_M
    Z = z_m / _A_M
    inv_r2 = 1.0 / (X * X + Y * Y + Z * Z)
    V = work[0]
    W = work[1]
    V[0, 0] = math.sqrt(inv_r2)
    W[0, 0] = 0.0
    for m in range(ndeg + 1):
        if m > 0:
            k = (2.0 * m - 1.0) * inv_r2
            vp = V[m - 1, m - 1]
            wp = W[m - 1, m - 1]
            V[m, m] = k * (X * vp - Y * wp)
            W[m, m] = k * (X * wp + Y * vp)
        if m + 1 <= ndeg:
            k = (2.0 * m + 1.0) * Z * inv_r2
            V[m + 1, m] = k * V[m, m]
            W[m + 1, m] = k * W[m, m]
        for n in range(m + 2, ndeg + 1):
            k1 = (2.0 * n - 1.0) * Z * inv_r2 / (n - m)
            k2 = (n + m - 1.0) * inv_r2 / (n - m)
            V[n, m] = k1 * V[n - 1, m] - k2 * V[n - 2, m]
            W[n, m] = k1 * W[n - 1, m] - k2 * W[n - 2, m]


@njit(cache=True)
def contract(coef, work, ndeg):  # pragma: no cover - compiled
    """Σ_nm coef[0, n, m] V_nm + coef[1, n, m] W_nm to degree ``ndeg`` (``work``: :func:`solid_harmonics`)."""
    V = work[0]
    W = work[1]
    acc = 0.0
    for n in range(ndeg + 1):
        for m in range(n + 1):
            acc += coef[0, n, m] * V[n, m] + coef[1, n, m] * W[n, m]
    return acc


@njit(cache=True)
def field_at_point(x_m, y_m, z_m, cb, nmax, work, b_out):  # pragma: no cover - compiled
    """B (nT, ITRF axes) at one ITRF position (m) into ``b_out`` (3,); ``cb`` from prepare_synthesis.

    ``work`` is a caller-owned (2, ≥nmax+2, ≥nmax+2) float64 buffer.
    """
    solid_harmonics(x_m, y_m, z_m, nmax + 1, work)
    for i in range(3):
        b_out[i] = contract(cb[i], work, nmax + 1)


@njit(cache=True)
def field_gradient_at_point(x_m, y_m, z_m, cb, cg, nmax, work, b_out, grad_out):  # pragma: no cover
    """B (nT) into ``b_out`` (3,) and ∂B_i/∂r_j (nT/m) into ``grad_out`` (3, 3) at one ITRF position.

    ``work`` is a caller-owned (2, ≥nmax+3, ≥nmax+3) float64 buffer; ``cb``, ``cg`` from
    :func:`prepare_synthesis`.  ``grad_out`` is symmetric (curl-free field).
    """
    solid_harmonics(x_m, y_m, z_m, nmax + 2, work)
    V = work[0]
    W = work[1]
    bx = by = bz = 0.0
    for n in range(nmax + 2):
        for m in range(n + 1):
            v = V[n, m]
            w = W[n, m]
            bx += cb[0, 0, n, m] * v + cb[0, 1, n, m] * w
            by += cb[1, 0, n, m] * v + cb[1, 1, n, m] * w
            bz += cb[2, 0, n, m] * v + cb[2, 1, n, m] * w
    b_out[0] = bx
    b_out[1] = by
    b_out[2] = bz
    gxx = gxy = gxz = gyy = gyz = gzz = 0.0
    for n in range(nmax + 3):
        for m in range(n + 1):
            v = V[n, m]
            w = W[n, m]
            gxx += cg[0, 0, n, m] * v + cg[0, 1, n, m] * w
            gxy += cg[1, 0, n, m] * v + cg[1, 1, n, m] * w
            gxz += cg[2, 0, n, m] * v + cg[2, 1, n, m] * w
            gyy += cg[3, 0, n, m] * v + cg[3, 1, n, m] * w
            gyz += cg[4, 0, n, m] * v + cg[4, 1, n, m] * w
            gzz += cg[5, 0, n, m] * v + cg[5, 1, n, m] * w
    inv_a = 1.0 / _A_M
    grad_out[0, 0] = gxx * inv_a
    grad_out[0, 1] = grad_out[1, 0] = gxy * inv_a
    grad_out[0, 2] = grad_out[2, 0] = gxz * inv_a
    grad_out[1, 1] = gyy * inv_a
    grad_out[1, 2] = grad_out[2, 1] = gyz * inv_a
    grad_out[2, 2] = gzz * inv_a


@njit(cache=True)
def _field_points(r, cb, nmax, out):  # pragma: no cover - compiled
    work = np.empty((2, nmax + 2, nmax + 2))
    for k in range(r.shape[0]):
        field_at_point(r[k, 0], r[k, 1], r[k, 2], cb, nmax, work, out[k])


@njit(cache=True)
def _field_gradient_points(r, cb, cg, nmax, b, grad):  # pragma: no cover - compiled
    work = np.empty((2, nmax + 3, nmax + 3))
    for k in range(r.shape[0]):
        field_gradient_at_point(r[k, 0], r[k, 1], r[k, 2], cb, cg, nmax, work, b[k], grad[k])


# --------------------------------------------------------------------------------------------------
# Python front door
# --------------------------------------------------------------------------------------------------
def _check_coeffs(g: ArrayLike, h: ArrayLike, nmax: int | None) -> tuple[NDArray, NDArray, int]:
    ga = np.ascontiguousarray(g, dtype=np.float64)
    ha = np.ascontiguousarray(h, dtype=np.float64)
    if ga.ndim != 2 or ga.shape != ha.shape or ga.shape[0] != ga.shape[1]:
        raise ValueError(f"g and h must both be (N+1, N+1) arrays, got {ga.shape} and {ha.shape}")
    nfile = ga.shape[0] - 1
    n = nfile if nmax is None else int(nmax)
    if not 1 <= n <= nfile:
        raise ValueError(f"nmax must be in 1..{nfile} for these coefficients, got {nmax}")
    return ga, ha, n


def _points(r_itrf_m: ArrayLike) -> tuple[NDArray[np.float64], bool]:
    r = np.asarray(r_itrf_m, dtype=np.float64)
    if r.shape[-1:] != (3,) or r.ndim > 2:
        raise ValueError(f"positions must be (3,) or (N, 3) in metres, got shape {r.shape}")
    single = r.ndim == 1
    r2 = np.ascontiguousarray(r.reshape(-1, 3))
    rr = np.einsum("ij,ij->i", r2, r2)
    if not np.all(rr > (1.0e3) ** 2):
        raise ValueError("positions must be finite and farther than 1 km from the geocentre (metres, ITRF)")
    return r2, single


def field_itrf_nT(
    r_itrf_m: ArrayLike, g: ArrayLike, h: ArrayLike, nmax: int | None = None
) -> NDArray[np.float64]:
    """Main-field vector B (nT) in ITRF Cartesian axes at ITRF positions (m).

    Parameters
    ----------
    r_itrf_m : (3,) or (N, 3)
        Geocentric ITRF positions, metres.
    g, h : (M+1, M+1)
        Schmidt semi-normalised Gauss coefficients at one epoch, nT (e.g. ``SHCModel.coefficients``).
    nmax : int, optional
        Degree of the synthesis, 1 ≤ nmax ≤ M (default M).

    Returns
    -------
    (3,) or (N, 3) float64, nT — same leading shape as the input.
    """
    ga, ha, n = _check_coeffs(g, h, nmax)
    r, single = _points(r_itrf_m)
    cb = prepare_field(ga, ha, n)
    out = np.empty((r.shape[0], 3))
    _field_points(r, cb, n, out)
    return out[0] if single else out


def field_and_gradient_itrf(
    r_itrf_m: ArrayLike, g: ArrayLike, h: ArrayLike, nmax: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Field B (nT) and its analytic gradient ∂B_i/∂r_j (nT/m), ITRF axes, at ITRF positions (m).

    ``dB_dr[k, i, j] = ∂B_i/∂r_j`` at point k; it is −(Hessian of the potential), symmetric and
    traceless.  Shapes: (3,) → ((3,), (3, 3)); (N, 3) → ((N, 3), (N, 3, 3)).  See
    :func:`field_itrf_nT` for the arguments.
    """
    ga, ha, n = _check_coeffs(g, h, nmax)
    r, single = _points(r_itrf_m)
    cb, cg = prepare_synthesis(ga, ha, n)
    b = np.empty((r.shape[0], 3))
    grad = np.empty((r.shape[0], 3, 3))
    _field_gradient_points(r, cb, cg, n, b, grad)
    if single:
        return b[0], grad[0]
    return b, grad


def magnitude_and_gradient_itrf(
    r_itrf_m: ArrayLike, g: ArrayLike, h: ArrayLike, nmax: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Scalar field |B| (nT) and d|B|/dr (nT/m, ITRF axes) at ITRF positions (m).

    d|B|/dr_j = Σ_i B_i ∂B_i/∂r_j / |B|  — the measurement Jacobian of the paper's eq. (4) with
    respect to the ITRF position.  Shapes: (3,) → ((), (3,)); (N, 3) → ((N,), (N, 3)).
    """
    b, grad = field_and_gradient_itrf(r_itrf_m, g, h, nmax)
    mag = np.linalg.norm(b, axis=-1)
    dmag = np.einsum("...i,...ij->...j", b, grad) / mag[..., None]
    return mag, dmag


def field_spherical_nT(
    r_m: ArrayLike,
    colat_rad: ArrayLike,
    elon_rad: ArrayLike,
    g: ArrayLike,
    h: ArrayLike,
    nmax: int | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(B_r, B_θ, B_φ) in nT at geocentric spherical coordinates (ppigrf ``igrf_gc`` convention).

    B_r radial outward, B_θ toward increasing colatitude (south), B_φ east.  Down/north/east
    (the paper's eq. (4), geomagnetic Z, X, Y) are −B_r, −B_θ, B_φ.  Inputs broadcast; r in metres,
    angles in radians.  At θ = 0 or π the components refer to the local axes of the given φ.

    Computed in Cartesian form and rotated:  e_r = (sθ cφ, sθ sφ, cθ), e_θ = (cθ cφ, cθ sφ, −sθ),
    e_φ = (−sφ, cφ, 0).
    """
    r, th, ph = np.broadcast_arrays(
        np.asarray(r_m, dtype=np.float64),
        np.asarray(colat_rad, dtype=np.float64),
        np.asarray(elon_rad, dtype=np.float64),
    )
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    pos = np.stack([r * st * cp, r * st * sp, r * ct], axis=-1).reshape(-1, 3)
    b = field_itrf_nT(pos, g, h, nmax).reshape(r.shape + (3,))
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    b_r = st * cp * bx + st * sp * by + ct * bz
    b_t = ct * cp * bx + ct * sp * by - st * bz
    b_p = -sp * bx + cp * by
    return b_r, b_t, b_p


@dataclass(frozen=True)
class IGRFModel:
    """One IGRF generation at a chosen degree: the filter's or the truth's field model.

    ``IGRFModel("IGRF9", nmax=13)`` evaluates the generation's own time rule
    (:meth:`SHCModel.coefficients`: interpolation between epochs, SV extrapolation after the last)
    and the synthesis above.  All methods take one decimal year (see :func:`hil.geomag.shc.decimal_year`)
    and positions (3,) or (N, 3) in ITRF metres.
    """

    generation: str = "IGRF13"
    nmax: int = 13
    max_extrapolation_yr: float = DEFAULT_MAX_EXTRAPOLATION_YR
    shc: SHCModel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        model = load_generation(self.generation)
        if not 1 <= self.nmax <= model.nmax:
            from hil.errors import ConfigError

            raise ConfigError(f"{self.generation}: nmax must be in 1..{model.nmax}, got {self.nmax}")
        object.__setattr__(self, "shc", model)

    def coefficients(self, decimal_year: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(g, h), each (nmax+1, nmax+1), nT, at ``decimal_year``."""
        g, h = self.shc.coefficients(float(decimal_year), self.max_extrapolation_yr)
        k = self.nmax + 1
        return np.ascontiguousarray(g[:k, :k]), np.ascontiguousarray(h[:k, :k])

    def prepared(self, decimal_year: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(cb, cg) of :func:`prepare_synthesis` at ``decimal_year``, for the per-point kernels."""
        g, h = self.coefficients(decimal_year)
        cb, cg = prepare_synthesis(g, h, self.nmax)
        return cb, cg

    def field_itrf_nT(self, r_itrf_m: ArrayLike, decimal_year: float) -> NDArray[np.float64]:
        """B (nT, ITRF axes), shape like ``r_itrf_m``."""
        g, h = self.coefficients(decimal_year)
        return field_itrf_nT(r_itrf_m, g, h, self.nmax)

    def field_and_gradient_itrf(
        self, r_itrf_m: ArrayLike, decimal_year: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(B nT, ∂B_i/∂r_j nT/m) in ITRF axes; see :func:`field_and_gradient_itrf`."""
        g, h = self.coefficients(decimal_year)
        return field_and_gradient_itrf(r_itrf_m, g, h, self.nmax)

    def magnitude_and_gradient_itrf(
        self, r_itrf_m: ArrayLike, decimal_year: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(|B| nT, d|B|/dr nT/m); see :func:`magnitude_and_gradient_itrf`."""
        g, h = self.coefficients(decimal_year)
        return magnitude_and_gradient_itrf(r_itrf_m, g, h, self.nmax)

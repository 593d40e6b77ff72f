"""Earth gravity field: fully normalised spherical harmonics, acceleration and its gradient.

The potential in the Earth-fixed frame (ITRF) is (Montenbruck & Gill 2000, eq. 3.13/3.31)

    U(r) = GM/R · Σ_{n=0..N} Σ_{m=0..min(n,M)} [ C̄_nm V̄_nm(r) + S̄_nm W̄_nm(r) ],

with the fully normalised solid harmonics V̄_nm + i W̄_nm = (R/r)^{n+1} P̄_nm(sin φ) e^{i m λ}
(geodesy convention, no Condon–Shortley phase) and C̄_00 = 1 (the central term is included).
V̄, W̄ follow Cunningham's Cartesian recursion, normalised (no division by cos φ, hence regular at the
poles and stable to degree 70 and beyond):

    V̄_00 = R/r,                     W̄_00 = 0,
    V̄_mm = √(k(2m+1)/(2m)) (x̃ V̄_{m-1,m-1} − ỹ W̄_{m-1,m-1}),   k = 2 for m = 1 else 1,
    W̄_mm = √(k(2m+1)/(2m)) (x̃ W̄_{m-1,m-1} + ỹ V̄_{m-1,m-1}),
    V̄_nm = a_nm z̃ V̄_{n-1,m} − b_nm ρ² V̄_{n-2,m}            (same for W̄),
    a_nm = √((2n−1)(2n+1)/((n−m)(n+m))),  b_nm = √((2n+1)(n+m−1)(n−m−1)/((2n−3)(n+m)(n−m))),

where x̃ = xR/r², ỹ = yR/r², z̃ = zR/r², ρ = R/r.

Derivatives.  Cunningham's identities (M&G eq. 3.33, and §7.2.1 for the second partials) say that a
Cartesian derivative of a degree-n harmonic is a combination of degree-(n+1) harmonics, in units of R:

    ∂V_n0/∂x = −V_{n+1,1},  ∂V_n0/∂y = −W_{n+1,1},  ∂V_nm/∂z = −(n−m+1) V_{n+1,m},
    ∂V_nm/∂x = ½(−V_{n+1,m+1} + (n−m+2)(n−m+1) V_{n+1,m−1})          (m ≥ 1),
    ∂V_nm/∂y = ½(−W_{n+1,m+1} − (n−m+2)(n−m+1) W_{n+1,m−1}),
    ∂W_nm/∂x = ½(−W_{n+1,m+1} + (n−m+2)(n−m+1) W_{n+1,m−1}),
    ∂W_nm/∂y = ½( V_{n+1,m+1} + (n−m+2)(n−m+1) V_{n+1,m−1}).

So the acceleration a = ∇U and the gradient ∂a_i/∂r_j are themselves harmonic series whose coefficients
are linear maps of (C̄, S̄).  This module applies those maps once per call (operator ``D_x, D_y, D_z`` in
the normalised basis, where each term picks up the ratio N_nm/N_{n+1,k} of normalisation factors, all of
order n, never factorials) and then evaluates, per point, one V̄/W̄ table up to degree N+1 (acceleration)
or N+2 (gradient) and 3 (or 3 + 6) dot products:

    a_i   = GM/R² Σ (A^i_nm V̄_nm + B^i_nm W̄_nm),           (A^i, B^i) = D_i(C̄, S̄)
    ∂a_i/∂r_j = GM/R³ Σ (A^ij_nm V̄_nm + B^ij_nm W̄_nm),    (A^ij, B^ij) = D_j D_i(C̄, S̄).

The gradient is analytic (exact up to rounding) for any degree and order, and its trace vanishes
(Laplace) — a property the tests check.

Numba layout, for a fused filter kernel to reuse: :func:`derivative_coefficients` (once per model and
truncation, coefficients as arguments; the front doors keep them) → per point
:func:`acceleration_point` / :func:`acceleration_gradient_point` (with caller-supplied scratch ``v, w``
and output buffers), and the outer batch kernels loop over the N points inside numba.  Recursion tables
come from :func:`recursion_tables` (pure function of the degree).

Frames: everything here is in the Earth-fixed frame of the coefficients (ITRF).  Rotating an inertial
(J2000) position in and the acceleration back out is the caller's business;
:func:`acceleration_j2000_m_s2` does it for a given rotation matrix.

Reference: O. Montenbruck, E. Gill, *Satellite Orbits*, Springer 2000, §3.2.4–3.2.5 and §7.2.1.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from hil._jit import njit
from hil.data import data_path
from hil.errors import ConfigError, DataError

__all__ = [
    "GravityField",
    "read_cof",
    "load_gravity_field",
    "acceleration_itrf_m_s2",
    "acceleration_and_gradient_itrf",
    "acceleration_j2000_m_s2",
    "recursion_tables",
    "derivative_coefficients",
    "acceleration_point",
    "acceleration_gradient_point",
]

#: Vendored coefficient files by model name (GMAT .cof, fully normalised, 70×70).
GRAVITY_FILES = {"JGM3": "JGM3.cof", "EGM96": "EGM96low.cof"}

_FLOAT_RE = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eEdD][-+]?\d+)?")
_RECOEF_RE = re.compile(r"^RECOEF\s+(\d+)\s+(\d+)(.*)$")


@dataclass(frozen=True, eq=False)
class GravityField:
    """A fully normalised spherical-harmonic gravity model (read-only arrays).

    Attributes:
        name: model name, e.g. ``"JGM3"``.
        gm_m3_s2: GM of the model, m³/s².
        radius_m: reference radius R of the expansion, m.
        c, s: (max_degree+1, max_degree+1) fully normalised C̄_nm, S̄_nm, index ``[n, m]``; C̄_00 = 1,
            degree-1 terms zero (origin at the centre of mass), S̄_n0 = 0, zero above the diagonal.
        max_degree: highest degree (= highest order) held.
    """

    name: str
    gm_m3_s2: float
    radius_m: float
    c: NDArray[np.float64] = dc_field(repr=False)
    s: NDArray[np.float64] = dc_field(repr=False)
    max_degree: int

    def truncated(self, degree: int, order: int) -> GravityField:
        """A copy holding only terms n ≤ degree, m ≤ order (e.g. ``truncated(4, 4)``; 2×0 is J2 only)."""
        _check_degree_order(self, degree, order)
        c = np.zeros((degree + 1, degree + 1))
        s = np.zeros((degree + 1, degree + 1))
        c[:, : order + 1] = self.c[: degree + 1, : order + 1]
        s[:, : order + 1] = self.s[: degree + 1, : order + 1]
        c.setflags(write=False)
        s.setflags(write=False)
        return GravityField(f"{self.name}_{degree}x{order}", self.gm_m3_s2, self.radius_m, c, s, degree)


def read_cof(path: str | Path, name: str | None = None) -> GravityField:
    """Read a GMAT ``.cof`` gravity file (fully normalised coefficients).

    Format: ``POTFIELD nmax mmax type GM R flag`` then lines ``RECOEF n m Cnm [Snm]`` in fixed columns
    (numbers may touch, e.g. ``2.4e-06-1.4e-06``), ``C``/``COMMENT`` lines ignored, ``END`` closes.

    Raises:
        DataError: missing file, no ``POTFIELD`` line, a malformed or out-of-range ``RECOEF`` line.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise DataError(f"cannot read gravity file {p}: {exc}") from exc
    nmax = -1
    gm = radius = 0.0
    c = s = np.zeros((0, 0))
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.startswith("POTFIELD"):
            fields = line.split()
            try:
                nmax, gm, radius = int(fields[1]), float(fields[4]), float(fields[5])
            except (IndexError, ValueError) as exc:
                raise DataError(f"{p}:{lineno}: malformed POTFIELD line {line!r}") from exc
            c = np.zeros((nmax + 1, nmax + 1))
            s = np.zeros((nmax + 1, nmax + 1))
            c[0, 0] = 1.0
        elif line.startswith("RECOEF"):
            match = _RECOEF_RE.match(line)
            if nmax < 0 or match is None:
                raise DataError(f"{p}:{lineno}: RECOEF before POTFIELD or malformed: {line!r}")
            n, m = int(match[1]), int(match[2])
            vals = [float(v.replace("D", "e").replace("d", "e")) for v in _FLOAT_RE.findall(match[3])]
            if not (0 <= m <= n <= nmax) or not 1 <= len(vals) <= 2:
                raise DataError(f"{p}:{lineno}: bad degree/order or values in {line!r} (nmax {nmax})")
            c[n, m] = vals[0]
            s[n, m] = vals[1] if len(vals) == 2 and m > 0 else 0.0
    if nmax < 0:
        raise DataError(f"{p}: no POTFIELD line; not a GMAT .cof gravity file")
    if not (gm > 0.0 and radius > 0.0):
        raise DataError(f"{p}: GM and R must be positive, got {gm} and {radius}")
    c.setflags(write=False)
    s.setflags(write=False)
    return GravityField(name or p.stem, gm, radius, c, s, nmax)


def load_gravity_field(name: str) -> GravityField:
    """The vendored model ``"JGM3"`` or ``"EGM96"`` (70×70), read once per name and cached read-only.

    Raises:
        ConfigError: unknown name (key ``gravity``).
    """
    key = name.upper()
    if key not in GRAVITY_FILES:
        raise ConfigError(f"unknown gravity model {name!r}; choose one of {sorted(GRAVITY_FILES)}",
                          key="gravity")
    return _load_vendored(key)


@functools.lru_cache(maxsize=len(GRAVITY_FILES))
def _load_vendored(key: str) -> GravityField:
    """Read-only cache of the vendored files, keyed by upper-case model name."""
    return read_cof(data_path("gravity", GRAVITY_FILES[key]), name=key)


# ----------------------------------------------------------------------------------------------
# numba kernels
# ----------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def recursion_tables(nmax: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Normalised Cunningham recursion factors up to degree ``nmax`` (read-only, cached per nmax).

    Returns ``(a, b, sect)``: a[n, m], b[n, m] the column factors a_nm, b_nm of the module docstring
    (zero where unused) and sect[m] = √(k(2m+1)/(2m)) for the sectoral step (sect[0] unused).
    """
    a = np.zeros((nmax + 1, nmax + 1))
    b = np.zeros((nmax + 1, nmax + 1))
    sect = np.zeros(nmax + 1)
    for m in range(1, nmax + 1):
        sect[m] = math.sqrt((2.0 if m == 1 else 1.0) * (2 * m + 1) / (2 * m))
    for m in range(nmax + 1):
        for n in range(m + 1, nmax + 1):
            a[n, m] = math.sqrt((2 * n - 1) * (2 * n + 1) / ((n - m) * (n + m)))
            if n >= m + 2:
                b[n, m] = math.sqrt((2 * n + 1) * (n + m - 1) * (n - m - 1)
                                    / ((2 * n - 3) * (n + m) * (n - m)))
    for arr in (a, b, sect):
        arr.setflags(write=False)
    return a, b, sect


@njit(cache=True)
def _vw_point(r: NDArray[np.float64], radius: float, nmax: int, mmax: int, ta: NDArray[np.float64],
              tb: NDArray[np.float64], tsect: NDArray[np.float64], v: NDArray[np.float64],
              w: NDArray[np.float64]) -> None:
    """Fill v[n, m], w[n, m] (n ≤ nmax, m ≤ min(n, mmax)) with V̄_nm, W̄_nm at r (m, ITRF)."""
    r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    rho = radius / math.sqrt(r2)
    xt = r[0] * radius / r2
    yt = r[1] * radius / r2
    zt = r[2] * radius / r2
    rho2 = rho * rho
    mtop = min(mmax, nmax)
    for m in range(mtop + 1):
        if m == 0:
            vmm = rho
            wmm = 0.0
        else:
            vp = v[m - 1, m - 1]
            wp = w[m - 1, m - 1]
            vmm = tsect[m] * (xt * vp - yt * wp)
            wmm = tsect[m] * (xt * wp + yt * vp)
        v[m, m] = vmm
        w[m, m] = wmm
        if m + 1 <= nmax:
            v[m + 1, m] = ta[m + 1, m] * zt * vmm
            w[m + 1, m] = ta[m + 1, m] * zt * wmm
        for n in range(m + 2, nmax + 1):
            v[n, m] = ta[n, m] * zt * v[n - 1, m] - tb[n, m] * rho2 * v[n - 2, m]
            w[n, m] = ta[n, m] * zt * w[n - 1, m] - tb[n, m] * rho2 * w[n - 2, m]


@njit(cache=True)
def _norm_ratio(n: int, m: int, k: int) -> float:
    """N_nm / N_{n+1,k} for k ∈ {m−1, m, m+1}, N_nm² = (2−δ_m0)(2n+1)(n−m)!/(n+m)!."""
    dn = 1.0 if m == 0 else 2.0
    dk = 1.0 if k == 0 else 2.0
    q = dn / dk * (2.0 * n + 1.0) / (2.0 * n + 3.0)
    if k == m + 1:
        q *= (n + m + 1.0) * (n + m + 2.0)
    elif k == m:
        q *= (n + m + 1.0) / (n - m + 1.0)
    else:
        q /= (n - m + 1.0) * (n - m + 2.0)
    return math.sqrt(q)


@njit(cache=True)
def _apply_d(axis: int, a_in: NDArray[np.float64], b_in: NDArray[np.float64], nin: int, mmax_in: int,
             a_out: NDArray[np.float64], b_out: NDArray[np.float64]) -> None:
    """Normalised coefficients of ∂/∂(x, y, z)[axis] of Σ (A V̄ + B W̄) (degree nin) → degree nin+1.

    The result, in units of 1/R, is accumulated into a_out, b_out (which must be zero on entry) for
    n ≤ nin+1, m ≤ mmax_in+1.  B[n, 0] is ignored (W̄_n0 ≡ 0) and left zero on output.
    """
    for n in range(nin + 1):
        for m in range(min(n, mmax_in) + 1):
            a = a_in[n, m]
            b = b_in[n, m] if m > 0 else 0.0
            if a == 0.0 and b == 0.0:
                continue
            if axis == 2:
                f = -(n - m + 1.0) * _norm_ratio(n, m, m)
                a_out[n + 1, m] += f * a
                b_out[n + 1, m] += f * b
            elif m == 0:
                f = -_norm_ratio(n, 0, 1)
                if axis == 0:
                    a_out[n + 1, 1] += f * a
                else:
                    b_out[n + 1, 1] += f * a
            else:
                fu = -0.5 * _norm_ratio(n, m, m + 1)
                fd = 0.5 * (n - m + 2.0) * (n - m + 1.0) * _norm_ratio(n, m, m - 1)
                if axis == 0:
                    a_out[n + 1, m + 1] += fu * a
                    b_out[n + 1, m + 1] += fu * b
                    a_out[n + 1, m - 1] += fd * a
                    b_out[n + 1, m - 1] += fd * b
                else:
                    b_out[n + 1, m + 1] += fu * a
                    a_out[n + 1, m + 1] -= fu * b
                    b_out[n + 1, m - 1] -= fd * a
                    a_out[n + 1, m - 1] += fd * b
    for n in range(nin + 2):
        b_out[n, 0] = 0.0


@njit(cache=True)
def derivative_coefficients(c: NDArray[np.float64], s: NDArray[np.float64], degree: int, order: int,
                            with_gradient: bool) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Harmonic coefficients of the acceleration (and of its gradient), once per (model, degree, order).

    Args:
        c, s: fully normalised C̄, S̄ (index [n, m]), at least (degree+1, degree+1).
        degree, order: truncation n ≤ degree, m ≤ order.
        with_gradient: also build the second-derivative sets.

    Returns:
        g1 (3, 2, degree+2, degree+2): [i, 0] = A^i, [i, 1] = B^i for a_i (i = x, y, z), units 1/R;
        g2 (6, 2, degree+3, degree+3): sets for ∂a_i/∂r_j in the order xx, xy, xz, yy, yz, zz, units
        1/R² ((1, 2, 3, 3) zeros when ``with_gradient`` is False).
    """
    cs = np.zeros((2, degree + 1, degree + 1))
    for n in range(degree + 1):
        for m in range(min(n, order) + 1):
            cs[0, n, m] = c[n, m]
            cs[1, n, m] = s[n, m]
    g1 = np.zeros((3, 2, degree + 2, degree + 2))
    for i in range(3):
        _apply_d(i, cs[0], cs[1], degree, order, g1[i, 0], g1[i, 1])
    if not with_gradient:
        return g1, np.zeros((1, 2, 3, 3))
    g2 = np.zeros((6, 2, degree + 3, degree + 3))
    k = 0
    for i in range(3):
        for j in range(i, 3):
            _apply_d(j, g1[i, 0], g1[i, 1], degree + 1, order + 1, g2[k, 0], g2[k, 1])
            k += 1
    return g1, g2


@njit(cache=True)
def _dot(g: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64], nmax: int,
         mmax: int) -> float:
    acc = 0.0
    for n in range(nmax + 1):
        for m in range(min(n, mmax) + 1):
            acc += g[0, n, m] * v[n, m] + g[1, n, m] * w[n, m]
    return acc


@njit(cache=True)
def acceleration_point(r: NDArray[np.float64], gm: float, radius: float, g1: NDArray[np.float64],
                       degree: int, order: int, ta: NDArray[np.float64], tb: NDArray[np.float64],
                       tsect: NDArray[np.float64], v: NDArray[np.float64], w: NDArray[np.float64],
                       out: NDArray[np.float64]) -> None:
    """Acceleration (m/s², ITRF) at one point r (3,) m → ``out`` (3,).  Inner kernel for fused callers.

    ``g1`` from :func:`derivative_coefficients`; ``ta, tb, tsect`` from :func:`recursion_tables` (nmax ≥
    degree+1); scratch ``v, w`` at least (degree+2, degree+2).
    """
    _vw_point(r, radius, degree + 1, order + 1, ta, tb, tsect, v, w)
    scale = gm / (radius * radius)
    for i in range(3):
        out[i] = scale * _dot(g1[i], v, w, degree + 1, order + 1)


@njit(cache=True)
def acceleration_gradient_point(r: NDArray[np.float64], gm: float, radius: float, g1: NDArray[np.float64],
                                g2: NDArray[np.float64], degree: int, order: int, ta: NDArray[np.float64],
                                tb: NDArray[np.float64], tsect: NDArray[np.float64], v: NDArray[np.float64],
                                w: NDArray[np.float64], out_a: NDArray[np.float64],
                                out_g: NDArray[np.float64]) -> None:
    """Acceleration (3,) m/s² and gradient ∂a_i/∂r_j (3, 3) 1/s² at one point (ITRF) into the outputs.

    ``g1, g2`` from :func:`derivative_coefficients(..., with_gradient=True)`; tables with nmax ≥
    degree+2; scratch ``v, w`` at least (degree+3, degree+3).
    """
    _vw_point(r, radius, degree + 2, order + 2, ta, tb, tsect, v, w)
    s1 = gm / (radius * radius)
    s2 = s1 / radius
    for i in range(3):
        out_a[i] = s1 * _dot(g1[i], v, w, degree + 1, order + 1)
    k = 0
    for i in range(3):
        for j in range(i, 3):
            val = s2 * _dot(g2[k], v, w, degree + 2, order + 2)
            out_g[i, j] = val
            out_g[j, i] = val
            k += 1


@njit(cache=True)
def _acceleration_batch(r: NDArray[np.float64], gm: float, radius: float, g1: NDArray[np.float64],
                        degree: int, order: int, ta: NDArray[np.float64],
                        tb: NDArray[np.float64], tsect: NDArray[np.float64]) -> NDArray[np.float64]:
    v = np.zeros((degree + 2, degree + 2))
    w = np.zeros((degree + 2, degree + 2))
    out = np.empty((r.shape[0], 3))
    for k in range(r.shape[0]):
        acceleration_point(r[k], gm, radius, g1, degree, order, ta, tb, tsect, v, w, out[k])
    return out


@njit(cache=True)
def _acceleration_gradient_batch(r: NDArray[np.float64], gm: float, radius: float, g1: NDArray[np.float64],
                                 g2: NDArray[np.float64], degree: int, order: int, ta: NDArray[np.float64],
                                 tb: NDArray[np.float64], tsect: NDArray[np.float64]
                                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    v = np.zeros((degree + 3, degree + 3))
    w = np.zeros((degree + 3, degree + 3))
    out_a = np.empty((r.shape[0], 3))
    out_g = np.empty((r.shape[0], 3, 3))
    for k in range(r.shape[0]):
        acceleration_gradient_point(r[k], gm, radius, g1, g2, degree, order, ta, tb, tsect, v, w,
                                    out_a[k], out_g[k])
    return out_a, out_g


# ----------------------------------------------------------------------------------------------
# public vectorised front door
# ----------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _derivative_sets(field: GravityField, degree: int, order: int, with_gradient: bool
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`derivative_coefficients` of ``field`` (read-only), built once per truncation: a call of
    the front doors below then costs the series at its points alone (at 70×70 the sets cost about ten
    times one point's acceleration)."""
    g1, g2 = derivative_coefficients(field.c, field.s, degree, order, with_gradient)
    g1.setflags(write=False)
    g2.setflags(write=False)
    return g1, g2


def _check_degree_order(field: GravityField, degree: int, order: int) -> None:
    if not (0 <= order <= degree <= field.max_degree):
        raise ConfigError(f"gravity degree/order {degree}×{order} not in 0 ≤ order ≤ degree ≤ "
                          f"{field.max_degree} for model {field.name}", key="gravity")


def _as_points(r_m: NDArray[np.float64] | list[float]) -> tuple[NDArray[np.float64], bool]:
    r = np.ascontiguousarray(r_m, dtype=np.float64)
    if r.shape == (3,):
        return r.reshape(1, 3), True
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"position must have shape (3,) or (N, 3), got {r.shape}")
    return r, False


def acceleration_itrf_m_s2(r_itrf_m: NDArray[np.float64], field: GravityField, degree: int | None = None,
                           order: int | None = None) -> NDArray[np.float64]:
    """Gravitational acceleration in ITRF, m/s², central term included, of N points in one call.

    a = ∇U with U the series of the module docstring, truncated to n ≤ degree, m ≤ order (defaults:
    the whole model).  ``degree=0`` is the point mass −GM r/|r|³; ``(2, 0)`` is J2 only.

    Args:
        r_itrf_m: (3,) or (N, 3) positions in the Earth-fixed frame of the model (ITRF), m.
        field: the model (e.g. ``load_gravity_field("JGM3")``).
        degree, order: truncation.

    Returns:
        Same shape as ``r_itrf_m``: acceleration in ITRF, m/s².

    Example:
        >>> jgm3 = load_gravity_field("JGM3")
        >>> acceleration_itrf_m_s2([7.0e6, 0.0, 0.0], jgm3, 4, 4)   # m/s², ITRF
        array([-8.14571096e+00,  1.84142753e-05,  6.13979265e-05])
    """
    degree = field.max_degree if degree is None else int(degree)
    order = degree if order is None else int(order)
    _check_degree_order(field, degree, order)
    r, single = _as_points(r_itrf_m)
    ta, tb, tsect = recursion_tables(max(field.max_degree + 2, degree + 2))
    g1, _ = _derivative_sets(field, degree, order, False)
    a = _acceleration_batch(r, field.gm_m3_s2, field.radius_m, g1, degree, order, ta, tb, tsect)
    return a[0] if single else a


def acceleration_and_gradient_itrf(r_itrf_m: NDArray[np.float64], field: GravityField,
                                   degree: int | None = None, order: int | None = None
                                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Acceleration (m/s²) and its analytic gradient ∂a_i/∂r_j (1/s²) in ITRF, for N points.

    The gradient is the Hessian of U (symmetric, trace zero outside the masses), computed from the
    second-derivative harmonic series (module docstring), for any degree and order — not finite
    differences.  For an inertial frame with r_ITRF = M r_J2000: ∂a_J2000/∂r_J2000 = Mᵀ G M.

    Args:
        r_itrf_m: (3,) or (N, 3) positions, m, ITRF.
        field, degree, order: as in :func:`acceleration_itrf_m_s2`.

    Returns:
        ``(a, dadr)``: (N, 3) and (N, 3, 3) (or (3,) and (3, 3) for a single point), dadr[k, i, j] =
        ∂a_i/∂r_j.
    """
    degree = field.max_degree if degree is None else int(degree)
    order = degree if order is None else int(order)
    _check_degree_order(field, degree, order)
    r, single = _as_points(r_itrf_m)
    ta, tb, tsect = recursion_tables(max(field.max_degree + 2, degree + 2))
    g1, g2 = _derivative_sets(field, degree, order, True)
    a, g = _acceleration_gradient_batch(r, field.gm_m3_s2, field.radius_m, g1, g2, degree, order,
                                        ta, tb, tsect)
    return (a[0], g[0]) if single else (a, g)


def acceleration_j2000_m_s2(r_j2000_m: NDArray[np.float64], m_j2000_to_itrf: NDArray[np.float64],
                            field: GravityField, degree: int | None = None,
                            order: int | None = None) -> NDArray[np.float64]:
    """Gravitational acceleration in J2000, m/s²: a_J2000 = Mᵀ a_ITRF(M r_J2000).

    Args:
        r_j2000_m: (3,) or (N, 3) inertial positions, m.
        m_j2000_to_itrf: (3, 3) rotation J2000 → ITRF at the epoch of all points, or (N, 3, 3) one per
            point (precession, nutation, sidereal time, polar motion: the caller's frame model).
        field, degree, order: as in :func:`acceleration_itrf_m_s2`.

    Returns:
        Same shape as ``r_j2000_m``.
    """
    r = np.asarray(r_j2000_m, dtype=np.float64)
    mat = np.asarray(m_j2000_to_itrf, dtype=np.float64)
    if mat.ndim == 2:
        r_itrf = r @ mat.T
        return acceleration_itrf_m_s2(r_itrf, field, degree, order) @ mat
    r_itrf = np.einsum("kij,kj->ki", mat, r)
    a_itrf = acceleration_itrf_m_s2(r_itrf, field, degree, order)
    return np.einsum("kji,kj->ki", mat, a_itrf)

"""The orbit filter's forces and RK4 over many states at once, the states innermost (numba kernels).

:func:`rk4_points` integrates N dynamic states ``[r; v; (B*)]`` (columns) with the integrator of
:func:`hil.estimation.orbit_kernels.rk4_batch`; :func:`accel_points` is the acceleration of
:func:`hil.estimation.orbit_kernels.accel_point` (without gradient) as the sum of the force terms
:func:`gravity_points`, :func:`drag_points`, :func:`third_body_points` and :func:`srp_points`, each a
loop over the points of the same point equations (:mod:`hil.physics.force_kernels`), so that the
arithmetic runs on vectors of points.  Same operations in the same order, except three
rounding-level choices of the vectorised form: the geodetic height by Bowring's two iterations with
the sines and cosines of the atan2 angles taken algebraically (x/√(x² + y²),
:func:`bowring_height`), the third-body factor (1 + q)^1.5 as (1 + q)√(1 + q) and, for the
Harris–Priester exponent n = 4, cos^n(ψ/2) as c·c of c = cos²(ψ/2).

Arguments after the stage geometry: ``grav``, ``hp``, ``fp``, ``ip`` of
:mod:`hil.estimation.orbit_kernels` (the filter's own models).
"""

from __future__ import annotations

import math

import numpy as np

from hil._jit import njit
from hil.estimation.orbit_kernels import (
    BOWRING_ITERATIONS,
    F_BFIXED,
    F_BHI,
    F_BLO,
    F_COSEXP,
    F_COSLAG,
    F_GM,
    F_OMEGA,
    F_RADIUS,
    F_SINLAG,
    F_SRPK,
    I_BSTATE,
    I_DEG,
    I_DRAG,
    I_ORD,
    I_SRP,
    I_THIRD,
    drag_bstar,
    third_body_geometry,
)
from hil.physics import force_kernels as fk
from hil.physics.constants import WGS84_A_M, WGS84_F
from hil.physics.frames import WGS84_B_M, WGS84_E2

__all__ = [
    "accel_points",
    "bowring_height",
    "drag_points",
    "gravity_points",
    "rk4_points",
    "solid_harmonics_points",
    "srp_points",
    "third_body_points",
]


@njit(cache=True, inline="always")
def solid_harmonics_points(ri, radius, deg, order, ta, tb, tsect, vv, ww, tmp):  # pragma: no cover - compiled
    """Cunningham's V, W (``vv``, ``ww`` (deg+1, deg+1, N)) of :mod:`hil.physics.gravity` at N ITRF points
    ``ri`` (3, N) m, to degree ``deg`` and order ``order`` (the acceleration's, one above the field's),
    points innermost; ``tmp`` (≥ 5, N) scratch."""
    N = ri.shape[1]
    rho = tmp[0]
    xt = tmp[1]
    yt = tmp[2]
    zt = tmp[3]
    rho2 = tmp[4]
    for p in range(N):
        r2 = ri[0, p] * ri[0, p] + ri[1, p] * ri[1, p] + ri[2, p] * ri[2, p]
        rho[p] = radius / math.sqrt(r2)
        xt[p] = ri[0, p] * radius / r2
        yt[p] = ri[1, p] * radius / r2
        zt[p] = ri[2, p] * radius / r2
        rho2[p] = rho[p] * rho[p]
    mtop = min(order, deg)
    for m in range(mtop + 1):
        if m == 0:
            for p in range(N):
                vv[0, 0, p] = rho[p]
                ww[0, 0, p] = 0.0
        else:
            ts = tsect[m]
            for p in range(N):
                vp = vv[m - 1, m - 1, p]
                wp = ww[m - 1, m - 1, p]
                vv[m, m, p] = ts * (xt[p] * vp - yt[p] * wp)
                ww[m, m, p] = ts * (xt[p] * wp + yt[p] * vp)
        if m + 1 <= deg:
            t1 = ta[m + 1, m]
            for p in range(N):
                vv[m + 1, m, p] = t1 * zt[p] * vv[m, m, p]
                ww[m + 1, m, p] = t1 * zt[p] * ww[m, m, p]
        for n in range(m + 2, deg + 1):
            a_ = ta[n, m]
            b_ = tb[n, m]
            for p in range(N):
                vv[n, m, p] = a_ * zt[p] * vv[n - 1, m, p] - b_ * rho2[p] * vv[n - 2, m, p]
                ww[n, m, p] = a_ * zt[p] * ww[n - 1, m, p] - b_ * rho2[p] * ww[n - 2, m, p]


@njit(cache=True, inline="always")
def gravity_points(R, mk, grav, fp, ip, vv, ww, ri, tmp, A):  # pragma: no cover - compiled
    """Gravity ``A`` (3, N) m/s², J2000 (set, not added), of N positions ``R`` (3, N) m, J2000; ``ri``
    (3, N) receives the ITRF positions M R.  Scratch ``vv``, ``ww`` (deg+2, deg+2, N), ``tmp`` (8, N)."""
    g1, _, ta, tb, tsect = grav
    N = R.shape[1]
    deg = ip[I_DEG] + 1
    order = ip[I_ORD] + 1
    radius = fp[F_RADIUS]
    scale = fp[F_GM] / (radius * radius)
    for i in range(3):
        for p in range(N):
            ri[i, p] = mk[i, 0] * R[0, p] + mk[i, 1] * R[1, p] + mk[i, 2] * R[2, p]
    solid_harmonics_points(ri, radius, deg, order, ta, tb, tsect, vv, ww, tmp)
    ai = tmp[5:8]
    for i in range(3):
        for p in range(N):
            ai[i, p] = 0.0
        for n in range(deg + 1):
            for m in range(min(n, order) + 1):
                c0 = g1[i, 0, n, m]
                c1 = g1[i, 1, n, m]
                for p in range(N):
                    ai[i, p] += c0 * vv[n, m, p] + c1 * ww[n, m, p]
        for p in range(N):
            ai[i, p] = scale * ai[i, p]
    for i in range(3):
        for p in range(N):
            A[i, p] = mk[0, i] * ai[0, p] + mk[1, i] * ai[1, p] + mk[2, i] * ai[2, p]


@njit(cache=True, inline="always")
def bowring_height(x: float, y: float, z: float) -> float:  # pragma: no cover - compiled
    """WGS-84 geodetic height (m) of one ITRF point (m): Bowring's iterations of
    :func:`hil.estimation.orbit_kernels.geodetic_point` in arithmetic only (the sines and cosines of the
    angles as ratios), so that a loop over points vectorises."""
    a_e = WGS84_A_M
    b_e = WGS84_B_M
    e2 = WGS84_E2
    ep2 = e2 / (1.0 - e2)
    omf = 1.0 - WGS84_F
    pp = math.sqrt(x * x + y * y)
    u0 = omf * pp
    d0 = math.sqrt(z * z + u0 * u0)
    sb = z / d0
    cb = u0 / d0
    sl = 0.0
    cl = 1.0
    for _ in range(BOWRING_ITERATIONS):
        num = z + ep2 * b_e * sb * sb * sb
        den = pp - e2 * a_e * cb * cb * cb
        dd = math.sqrt(num * num + den * den)
        sl = num / dd
        cl = den / dd
        u1 = omf * sl
        d1 = math.sqrt(u1 * u1 + cl * cl)
        sb = u1 / d1
        cb = cl / d1
    return pp * cl + z * sl - a_e * math.sqrt(1.0 - e2 * sl * sl)


@njit(cache=True, inline="always")
def drag_points(R, V, Bs, ri, sunk, hp, fp, ip, tmp, A):  # pragma: no cover - compiled
    """Harris–Priester drag (co-rotating atmosphere) added to ``A`` (3, N) m/s², J2000, for positions
    ``R``, velocities ``V`` (3, N) J2000 and B* ``Bs`` (N,) m²/kg; ``ri`` (3, N) the ITRF positions (m),
    ``sunk`` (3,) m the Sun; ``tmp`` (≥ 2, N) scratch."""
    N = R.shape[1]
    hp_h, hp_lmin, hp_lmax, hp_imin, hp_imax = hp
    ex, ey, ez = fk.bulge_apex_xyz(sunk[0], sunk[1], sunk[2], fp[F_COSLAG], fp[F_SINLAG])
    half_n = 0.5 * fp[F_COSEXP]
    om = fp[F_OMEGA]
    h0 = hp_h[0]
    bstate = ip[I_BSTATE] != 0
    blo, bhi, bfixed = fp[F_BLO], fp[F_BHI], fp[F_BFIXED]
    hgt = tmp[0]
    dens = tmp[1]
    for p in range(N):  # geodetic height, held at the table's bottom: arithmetic only, vectorised
        hv = bowring_height(ri[0, p], ri[1, p], ri[2, p])
        hgt[p] = hv if hv >= h0 else h0
    for p in range(N):  # table interval and the exponentials
        _, rho_lo, rho_hi = fk.harris_priester_bounds(hgt[p], hp_h, hp_lmin, hp_lmax, hp_imin, hp_imax)
        hgt[p] = rho_lo
        dens[p] = rho_hi
    for p in range(N):
        rx, ry, rz = R[0, p], R[1, p], R[2, p]
        _, _, c2 = fk.harris_priester_cos2(rx, ry, rz, ex, ey, ez)
        cpow = c2 * c2 if half_n == 2.0 else c2**half_n
        rho_p = fk.harris_priester_blend(hgt[p], dens[p], cpow)
        b, _ = drag_bstar(Bs[p], bstate, blo, bhi, bfixed)
        ax, ay, az, _, _, _, _ = fk.corotating_drag(rx, ry, V[0, p], V[1, p], V[2, p], rho_p, b, om)
        A[0, p] += ax
        A[1, p] += ay
        A[2, p] += az


@njit(cache=True, inline="always")
def third_body_points(R, sunk, moonk, fp, A):  # pragma: no cover - compiled
    """Sun and Moon (Battin's form) added to ``A`` (3, N) m/s², J2000, for positions ``R`` (3, N) m."""
    N = R.shape[1]
    for body in range(2):
        sx, sy, sz, ss, gmb = third_body_geometry(body, sunk, moonk, fp)
        for p in range(N):
            ax, ay, az = fk.battin_third_body(R[0, p], R[1, p], R[2, p], sx, sy, sz, ss, gmb, True)[:3]
            A[0, p] += ax
            A[1, p] += ay
            A[2, p] += az


@njit(cache=True, inline="always")
def srp_points(R, sunk, fp, A):  # pragma: no cover - compiled
    """Cannonball SRP without shadow added to ``A`` (3, N) m/s², J2000, for positions ``R`` (3, N) m."""
    for p in range(R.shape[1]):
        ax, ay, az = fk.cannonball_srp(R[0, p], R[1, p], R[2, p], sunk[0], sunk[1], sunk[2], fp[F_SRPK])[:3]
        A[0, p] += ax
        A[1, p] += ay
        A[2, p] += az


@njit(cache=True)
def accel_points(R, V, Bs, mk, sunk, moonk, grav, hp, fp, ip, vv, ww, ri, tmp,
                 A):  # pragma: no cover - compiled
    """Acceleration ``A`` (3, N) m/s², J2000, of N states (``R``, ``V`` (3, N), B* ``Bs`` (N,)) at one stage
    (``mk`` (3, 3) J2000 → ITRF, ``sunk``, ``moonk`` (3,) m).  Scratch: ``vv``, ``ww`` (deg+2, deg+2, N),
    ``ri`` (3, N), ``tmp`` (8, N)."""
    gravity_points(R, mk, grav, fp, ip, vv, ww, ri, tmp, A)
    if ip[I_DRAG] != 0:
        drag_points(R, V, Bs, ri, sunk, hp, fp, ip, tmp, A)
    if ip[I_THIRD] != 0:
        third_body_points(R, sunk, moonk, fp, A)
    if ip[I_SRP] != 0:
        srp_points(R, sunk, fp, A)


@njit(cache=True)
def rk4_points(Y, Wacc, Wb, has_b, nsub, h, ms, suns, moons, grav, hp, fp, ip):  # pragma: no cover - compiled
    """RK4 of N dynamic states ``Y`` (nd, N) = [r; v; (B*)] in place, with constant noise ``Wacc`` (3, N)
    m/s² and B* rates ``Wb`` (N,), over ``nsub`` steps of ``h`` s (stage geometry ``ms, suns, moons``
    at t₀ + k h/2): the integrator of :func:`hil.estimation.orbit_kernels.rk4_batch`, points innermost."""
    nd = Y.shape[0]
    N = Y.shape[1]
    deg = ip[I_DEG] + 1
    vv = np.zeros((deg + 1, deg + 1, N))
    ww = np.zeros((deg + 1, deg + 1, N))
    ri = np.empty((3, N))
    tmp = np.empty((8, N))
    Yt = np.empty((nd, N))
    Ks = np.empty((4, nd, N))
    A = np.empty((3, N))
    for s in range(nsub):
        st = 2 * s
        for k in range(4):
            if k == 0:
                for i in range(nd):
                    for p in range(N):
                        Yt[i, p] = Y[i, p]
                sti = st
            else:
                f = 0.5 * h if k < 3 else h
                Kp = Ks[k - 1]
                for i in range(nd):
                    for p in range(N):
                        Yt[i, p] = Y[i, p] + f * Kp[i, p]
                sti = st + 1 if k < 3 else st + 2
            accel_points(Yt[0:3], Yt[3:6], Yt[6] if has_b else Yt[0], ms[sti], suns[sti], moons[sti], grav,
                         hp, fp, ip, vv, ww, ri, tmp, A)
            Kk = Ks[k]
            for i in range(3):
                for p in range(N):
                    Kk[i, p] = Yt[3 + i, p]
                    Kk[3 + i, p] = A[i, p] + Wacc[i, p]
            if has_b:
                for p in range(N):
                    Kk[6, p] = Wb[p]
        h6 = h / 6.0
        for i in range(nd):
            for p in range(N):
                Y[i, p] = Y[i, p] + h6 * (Ks[0, i, p] + 2.0 * Ks[1, i, p] + 2.0 * Ks[2, i, p] + Ks[3, i, p])

"""The numba kernels of the orbit process model: forces at one state, RK4, variational equations.

:class:`~hil.estimation.orbit_process.OrbitProcessModel` (whose docstring gives the equations) calls
:func:`rk4_batch` for the states, :func:`rk4_stm` for the state with its STM and
:func:`deriv_and_jacobian` for tests; the compiled EKF (:mod:`hil.estimation.compiled_ekf`) calls
:func:`rk4_stm` too.  The acceleration at one state and one stage (:func:`accel_point`) is the sum of
the force terms, each with its analytic gradient: gravity (:mod:`hil.physics.gravity`'s point
kernels, :func:`rotated_gradient`), drag (:func:`drag_state`, :func:`drag_gradient`), third bodies and
SRP (:func:`add_point_mass_term`); their point equations are those of :mod:`hil.physics.force_kernels`
(the physics kernels call the same ones).  The terms take and return scalars where they can, and a
gradient is a function of its own, called only when asked for: numba inlines these functions, and
every array argument of an inlined function costs reference counting in the per-state loop.

Kernel arguments after the stage geometry (``ms`` (K, 3, 3) J2000→ITRF, ``suns``, ``moons`` (K, 3) m
at the stage times), built by the model from its own force model:

* ``grav = (g1, g2, ta, tb, tsect)``: the gravity field's acceleration (and gradient) coefficients
  (:func:`hil.physics.gravity.derivative_coefficients`) and recursion tables
  (:func:`hil.physics.gravity.recursion_tables`);
* ``hp = (h_m, ln_rho_min, ln_rho_max, inv_h_min, inv_h_max)``: the Harris–Priester table
  (:class:`hil.physics.atmosphere.HarrisPriesterTable`);
* ``fp`` (:data:`NF`,) float parameters at the indices ``F_*`` and ``ip`` (:data:`NI`,) integer ones
  at ``I_*`` (degree and order, which terms act, whether B* is a state).
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numpy.typing import NDArray

from hil._jit import njit
from hil.physics.constants import (
    AU_M,
    GM_MOON_M3_S2,
    GM_SUN_M3_S2,
    OMEGA_EARTH_RAD_S,
    SOLAR_PRESSURE_1AU_N_M2,
    WGS84_A_M,
    WGS84_F,
)
from hil.physics.force_kernels import (
    battin_third_body,
    bulge_apex_xyz,
    cannonball_srp,
    corotating_drag,
    harris_priester_blend,
    harris_priester_bounds,
    harris_priester_cos2,
)
from hil.physics.forces import ForceModel
from hil.physics.frames import WGS84_B_M, WGS84_E2
from hil.physics.gravity import acceleration_gradient_point, acceleration_point

__all__ = [
    "BOWRING_ITERATIONS",
    "NF",
    "NI",
    "accel_point",
    "drag_bstar",
    "DragState",
    "deriv_and_jacobian",
    "kernel_parameters",
    "rk4_batch",
    "rk4_stm",
    "third_body_geometry",
]

#: Bowring iterations of the kernels' geodetic height (see :func:`geodetic_point`).
BOWRING_ITERATIONS = 2

#: Indices of the float parameter vector ``fp``: GM (m³/s²) and radius (m) of the gravity field, the
#: Earth's rotation rate (rad/s), cos and sin of the bulge lag, the Harris–Priester cosine exponent n,
#: GM of the Sun and the Moon (m³/s²), the SRP constant P⊙ C_R (A/m) AU² (m³/s²), the fixed B* and the
#: B* bounds (m²/kg).
F_GM, F_RADIUS, F_OMEGA, F_COSLAG, F_SINLAG, F_COSEXP, F_GMSUN, F_GMMOON, F_SRPK = range(9)
F_BFIXED, F_BLO, F_BHI = 9, 10, 11
#: Length of ``fp``.
NF = 12
#: Indices of the integer parameter vector ``ip``: gravity degree and order, drag, third bodies, SRP
#: (0/1 each) and B* read from the state (0/1).
I_DEG, I_ORD, I_DRAG, I_THIRD, I_SRP, I_BSTATE = range(6)
#: Length of ``ip``.
NI = 6


def kernel_parameters(force: ForceModel, bstar_lo: float,
                      bstar_hi: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The kernels' ``(fp, ip)`` (module docstring) of a filter force model with the B* bounds in m²/kg."""
    grav = force.gravity
    lag = math.radians(force.hp_lag_deg)
    fp = np.zeros(NF)
    fp[F_GM] = grav.gm_m3_s2
    fp[F_RADIUS] = grav.radius_m
    fp[F_OMEGA] = OMEGA_EARTH_RAD_S
    fp[F_COSLAG] = math.cos(lag)
    fp[F_SINLAG] = math.sin(lag)
    fp[F_COSEXP] = float(force.hp_cos_exponent)
    fp[F_GMSUN] = GM_SUN_M3_S2
    fp[F_GMMOON] = GM_MOON_M3_S2
    fp[F_SRPK] = SOLAR_PRESSURE_1AU_N_M2 * force.cr * force.area_to_mass_m2_kg * AU_M * AU_M
    fp[F_BFIXED] = 0.0 if force.fixed_bstar_m2_kg is None else float(force.fixed_bstar_m2_kg)
    fp[F_BLO] = bstar_lo
    fp[F_BHI] = bstar_hi
    ip = np.zeros(NI, dtype=np.int64)
    ip[I_DEG] = int(force.degree)
    ip[I_ORD] = int(force.order)
    ip[I_DRAG] = int(force.drag == "harris_priester")
    ip[I_THIRD] = int(force.third_body != "none")
    ip[I_SRP] = int(force.srp == "constant")
    ip[I_BSTATE] = int(force.bstar_in_state)
    return fp, ip


@njit(cache=True, inline="always")
def geodetic_point(x: float, y: float, z: float) -> tuple[float, float, float]:
    """WGS-84 (lat, lon, h) of one ITRF point: Bowring's iteration of ``frames.geodetic_from_itrf``.

    Two iterations instead of four: from the ground to GEO the latitude then agrees with four to
    < 1e-15 rad and h to < 2e-9 m (rounding), at half the cost of the hottest part of the drag term.
    """
    a = WGS84_A_M
    b = WGS84_B_M
    e2 = WGS84_E2
    ep2 = e2 / (1.0 - e2)
    p = math.hypot(x, y)
    lon = math.atan2(y, x)
    beta = math.atan2(z, (1.0 - WGS84_F) * p)
    lat = beta
    for _ in range(BOWRING_ITERATIONS):
        sb = math.sin(beta)
        cb = math.cos(beta)
        lat = math.atan2(z + ep2 * b * sb**3, p - e2 * a * cb**3)
        beta = math.atan2((1.0 - WGS84_F) * math.sin(lat), math.cos(lat))
    sl = math.sin(lat)
    h = p * math.cos(lat) + z * sl - a * math.sqrt(1.0 - e2 * sl * sl)
    return lat, lon, h


@njit(cache=True, inline="always")
def rotated_gradient(gi, mk, gr_out, gv_out, gb_out):  # pragma: no cover - compiled
    """Gravity's ∂a/∂r in J2000, ``gr_out`` = Mᵀ G M (3, 3) 1/s², from G = ``gi`` (ITRF) and M = ``mk``;
    zeros in ``gv_out`` (3, 3) and ``gb_out`` (3,) (the other terms add to them)."""
    gm_ = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            gm_[i, j] = gi[i, 0] * mk[0, j] + gi[i, 1] * mk[1, j] + gi[i, 2] * mk[2, j]
    for i in range(3):
        for j in range(3):
            gr_out[i, j] = mk[0, i] * gm_[0, j] + mk[1, i] * gm_[1, j] + mk[2, i] * gm_[2, j]
            gv_out[i, j] = 0.0
        gb_out[i] = 0.0


@njit(cache=True, inline="always")
def drag_bstar(bstar: float, in_state: bool, lo: float, hi: float,
               fixed: float) -> tuple[float, float]:  # pragma: no cover - compiled
    """``(B*, ∂B*_used/∂B*)`` m²/kg: the state's ``bstar`` clipped to ``[lo, hi]`` (derivative 0 when
    clipped) when ``in_state``, else the ``fixed`` B* (derivative 0)."""
    if not in_state:
        return fixed, 0.0
    if bstar < lo:
        return lo, 0.0
    if bstar > hi:
        return hi, 0.0
    return bstar, 1.0


#: What one evaluation of the drag term (:func:`drag_state`) gives its gradient (:func:`drag_gradient`):
#: the acceleration (m/s², J2000), geodetic latitude and longitude (rad), 1.0 inside the table or 0.0
#: with the height held at its bottom, the table interval, ρ_m, ρ_M (kg/m³), cos^n(ψ/2), cos²(ψ/2),
#: r̂·ê_b, |r| (m), ρ (kg/m³), the relative wind w (m/s) and |w|.
DragState = namedtuple("DragState", ["ax", "ay", "az", "lat", "lon", "dh_on", "idx", "rho_lo", "rho_hi",
                                     "cpow", "c2", "cosang", "rn", "rho", "wx", "wy", "wz", "speed"])


@njit(cache=True, inline="always")
def drag_state(rx, ry, rz, vx, vy, vz, xi, yi, zi, ex, ey, ez, b, hp, fp):  # pragma: no cover - compiled
    """Harris–Priester drag of a co-rotating atmosphere at one state: a :data:`DragState`.

    (rx, ry, rz), (vx, vy, vz) the J2000 position (m) and velocity (m/s), (xi, yi, zi) the ITRF position
    (m), (ex, ey, ez) the bulge apex (:func:`~hil.physics.force_kernels.bulge_apex_xyz`), ``b`` the B*
    used (m²/kg); ``hp`` the table, ``fp`` the float parameters (module docstring).
    """
    lat, lon, h = geodetic_point(xi, yi, zi)
    hc = h
    dh_on = 1.0
    if hc < hp[0][0]:
        # Below the table (100 km): hold the 100 km density.  Only a far-flung sigma point gets
        # here (e.g. during acquisition from 1000 km); extrapolating to sea level (~1.6 kg/m³)
        # would give it drag of ~1e5 m/s² and blow the whole sigma-point set up.
        hc = hp[0][0]
        dh_on = 0.0
    idx, rho_lo, rho_hi = harris_priester_bounds(hc, hp[0], hp[1], hp[2], hp[3], hp[4])
    rn, cosang, c2 = harris_priester_cos2(rx, ry, rz, ex, ey, ez)
    cpow = c2 ** (0.5 * fp[F_COSEXP])
    rho = harris_priester_blend(rho_lo, rho_hi, cpow)
    ax, ay, az, wx, wy, wz, speed = corotating_drag(rx, ry, vx, vy, vz, rho, b, fp[F_OMEGA])
    return DragState(ax, ay, az, lat, lon, dh_on, idx, rho_lo, rho_hi, cpow, c2, cosang, rn, rho, wx, wy, wz,
                     speed)


@njit(cache=True, inline="always")
def drag_gradient(ds, rx, ry, rz, ex, ey, ez, b, dflag, mk, hp, fp, drho, gr_out, gv_out,
                  gb_out):  # pragma: no cover - compiled
    """The drag term's ∂a/∂r, ∂a/∂v (3, 3) added to ``gr_out``, ``gv_out`` and its ∂a/∂B* (3,) set in
    ``gb_out``, from its :data:`DragState` ``ds`` at the J2000 position (rx, ry, rz) m with the bulge
    apex (ex, ey, ez), the B* used ``b`` with ``dflag`` = ∂B*_used/∂B* (:func:`drag_bstar`) and
    M = ``mk``; ``drho`` (3,) scratch for ∂ρ/∂r (J2000)."""
    half_n = 0.5 * fp[F_COSEXP]
    om = fp[F_OMEGA]
    rho, speed, rn, c2 = ds.rho, ds.speed, ds.rn, ds.c2
    drho_dh = ds.dh_on * (-ds.rho_lo * hp[3][ds.idx] * (1.0 - ds.cpow) - ds.rho_hi * hp[4][ds.idx] * ds.cpow)
    cl = math.cos(ds.lat)
    nx, ny, nz = cl * math.cos(ds.lon), cl * math.sin(ds.lon), math.sin(ds.lat)
    dcp = 0.0
    if c2 > 0.0:
        dcp = half_n * c2 ** (half_n - 1.0) * (ds.rho_hi - ds.rho_lo)
    ev = (ex, ey, ez)
    uv = (rx / rn, ry / rn, rz / rn)
    for j in range(3):
        dhdr = nx * mk[0, j] + ny * mk[1, j] + nz * mk[2, j]
        dcdr = 0.5 * (ev[j] - ds.cosang * uv[j]) / rn
        drho[j] = drho_dh * dhdr + dcp * dcdr
    wv = (ds.wx, ds.wy, ds.wz)
    f = -0.5 * b * rho
    for i in range(3):
        for j in range(3):
            gv_out[i, j] += f * (wv[i] * wv[j] / speed + (speed if i == j else 0.0))
    # ∂a/∂r = (∂a/∂v)(∂w/∂r) + (−½ B* |w| w)(∂ρ/∂r)ᵀ, ∂w/∂r = [[0, ω, 0], [−ω, 0, 0], [0, 0, 0]]
    for i in range(3):
        dv0 = f * (wv[i] * wv[0] / speed + (speed if i == 0 else 0.0))
        dv1 = f * (wv[i] * wv[1] / speed + (speed if i == 1 else 0.0))
        gr_out[i, 0] += -om * dv1
        gr_out[i, 1] += om * dv0
        for j in range(3):
            gr_out[i, j] += -0.5 * b * speed * wv[i] * drho[j]
        gb_out[i] = dflag * (-0.5 * rho * speed * wv[i])


@njit(cache=True, inline="always")
def add_point_mass_term(ax, ay, az, c, ux, uy, uz, d, want_grad, a_out, gr_out):  # pragma: no cover
    """``a_out`` (3,) += (ax, ay, az) m/s²; with ``want_grad`` ``gr_out`` (3, 3) += c (I − 3 û ûᵀ),
    û = (ux, uy, uz)/d: the gradient of an inverse-square acceleration along u, |u| = d (third bodies:
    c = −GM/|d|³, u = d; SRP: c = k/|e|³, u = e)."""
    a_out[0] += ax
    a_out[1] += ay
    a_out[2] += az
    if want_grad:
        u = (ux / d, uy / d, uz / d)
        for i in range(3):
            for j in range(3):
                gr_out[i, j] += c * ((1.0 if i == j else 0.0) - 3.0 * u[i] * u[j])


@njit(cache=True, inline="always")
def third_body_geometry(body, sunk, moonk, fp):  # pragma: no cover - compiled
    """``(sx, sy, sz, s·s, GM)`` (m, m², m³/s²) of body 0 (the Sun, ``sunk``) or 1 (the Moon, ``moonk``)."""
    s = sunk if body == 0 else moonk
    gmb = fp[F_GMSUN] if body == 0 else fp[F_GMMOON]
    sx, sy, sz = s[0], s[1], s[2]
    ss = sx * sx + sy * sy + sz * sz
    return sx, sy, sz, ss, gmb


@njit(cache=True, inline="always")
def accel_point(r, v, bstar, mk, sunk, moonk, grav, hp, fp, ip, vbuf, wbuf, want_grad, tmp3, a_out, gr_out,
                gv_out, gb_out):  # pragma: no cover - compiled
    """Acceleration (3,) m/s² in J2000 at one state and one stage; with ``want_grad`` also
    ∂a/∂r (3, 3), ∂a/∂v (3, 3) and ∂a/∂B* (3,) (the module docstring of
    :mod:`hil.estimation.orbit_process` for the equations).

    The terms: gravity (:func:`hil.physics.gravity.acceleration_point`, with the gradient
    :func:`hil.physics.gravity.acceleration_gradient_point` and :func:`rotated_gradient`), drag
    (:func:`drag_state`, :func:`drag_gradient`), Sun and Moon
    (:func:`~hil.physics.force_kernels.battin_third_body`) and SRP
    (:func:`~hil.physics.force_kernels.cannonball_srp`), the last two with :func:`add_point_mass_term`.
    ``bstar`` is the state's B* (clipped here) or ignored when ip[I_BSTATE] == 0 (fixed B*).
    ``mk`` (3, 3), ``sunk``, ``moonk`` (3,) the stage geometry; ``vbuf``, ``wbuf`` (deg+3, deg+3) and
    ``tmp3`` (≥ 4, 3) scratch; outputs overwritten.
    """
    ri = tmp3[0]
    ai = tmp3[1]
    for i in range(3):
        ri[i] = mk[i, 0] * r[0] + mk[i, 1] * r[1] + mk[i, 2] * r[2]
    if want_grad:
        gi = np.empty((3, 3))
        acceleration_gradient_point(ri, fp[F_GM], fp[F_RADIUS], grav[0], grav[1], ip[I_DEG], ip[I_ORD],
                                    grav[2], grav[3], grav[4], vbuf, wbuf, ai, gi)
        rotated_gradient(gi, mk, gr_out, gv_out, gb_out)
    else:
        acceleration_point(ri, fp[F_GM], fp[F_RADIUS], grav[0], ip[I_DEG], ip[I_ORD], grav[2], grav[3],
                           grav[4], vbuf, wbuf, ai)
    for i in range(3):
        a_out[i] = mk[0, i] * ai[0] + mk[1, i] * ai[1] + mk[2, i] * ai[2]
    if ip[I_DRAG] != 0:
        b, dflag = drag_bstar(bstar, ip[I_BSTATE] != 0, fp[F_BLO], fp[F_BHI], fp[F_BFIXED])
        ex, ey, ez = bulge_apex_xyz(sunk[0], sunk[1], sunk[2], fp[F_COSLAG], fp[F_SINLAG])
        ds = drag_state(r[0], r[1], r[2], v[0], v[1], v[2], ri[0], ri[1], ri[2], ex, ey, ez, b, hp, fp)
        a_out[0] += ds.ax
        a_out[1] += ds.ay
        a_out[2] += ds.az
        if want_grad:
            drag_gradient(ds, r[0], r[1], r[2], ex, ey, ez, b, dflag, mk, hp, fp, tmp3[2], gr_out, gv_out,
                          gb_out)
    if ip[I_THIRD] != 0:
        for body in range(2):
            sx, sy, sz, ss, gmb = third_body_geometry(body, sunk, moonk, fp)
            ax, ay, az, cc, dx, dy, dz, d = battin_third_body(r[0], r[1], r[2], sx, sy, sz, ss, gmb, False)
            add_point_mass_term(ax, ay, az, cc, dx, dy, dz, d, want_grad, a_out, gr_out)
    if ip[I_SRP] != 0:
        ax, ay, az, ex2, ey2, ez2, d, cs = cannonball_srp(r[0], r[1], r[2], sunk[0], sunk[1], sunk[2],
                                                         fp[F_SRPK])
        add_point_mass_term(ax, ay, az, cs, ex2, ey2, ez2, d, want_grad, a_out, gr_out)


@njit(cache=True, inline="always")
def deriv(y, wacc, wbd, st, ms, suns, moons, grav, hp, fp, ip, vbuf, wbuf, has_b, tmp3, a,
          dy):  # pragma: no cover - compiled
    """ẏ of the dynamic state y = [r, v, (B*)] at stage index ``st`` with constant noise (w_acc, w_bstar)."""
    accel_point(y[0:3], y[3:6], y[6] if has_b else 0.0, ms[st], suns[st], moons[st], grav, hp, fp, ip, vbuf,
                wbuf, False, tmp3, a, tmp3, tmp3, a)
    for i in range(3):
        dy[i] = y[3 + i]
        dy[3 + i] = a[i] + wacc[i]
    if has_b:
        dy[6] = wbd


@njit(cache=True)
def rk4_batch(x, w, nd, has_b, i_bias, n_bias, j_wb, j_wbias, nsub, h, ms, suns, moons, grav, hp, fp,
              ip):  # pragma: no cover - compiled
    """RK4 of every row of ``x`` (N, n) with its noise ``w`` (N, q) over ``nsub`` steps of ``h`` s.

    ``ms, suns, moons`` hold the geometry at the 2·nsub + 1 stage times t₀ + k h/2.
    """
    N = x.shape[0]
    out = np.empty_like(x)
    deg = ip[I_DEG]
    vbuf = np.zeros((deg + 3, deg + 3))
    wbuf = np.zeros((deg + 3, deg + 3))
    tmp3 = np.zeros((4, 3))
    a = np.zeros(3)
    y = np.empty(nd)
    yt = np.empty(nd)
    ks = np.empty((4, nd))
    wacc = np.empty(3)
    for p in range(N):
        for i in range(nd):
            y[i] = x[p, i]
        for i in range(3):
            wacc[i] = w[p, i]
        wbd = w[p, j_wb] if has_b else 0.0
        for s in range(nsub):
            st = 2 * s
            for k in range(4):  # one call site: deriv is inlined once
                if k == 0:
                    yt[:] = y
                    sti = st
                else:
                    f = 0.5 * h if k < 3 else h
                    for i in range(nd):
                        yt[i] = y[i] + f * ks[k - 1, i]
                    sti = st + 1 if k < 3 else st + 2
                deriv(yt, wacc, wbd, sti, ms, suns, moons, grav, hp, fp, ip, vbuf, wbuf, has_b, tmp3, a,
                      ks[k])
            for i in range(nd):
                y[i] = y[i] + (h / 6.0) * (ks[0, i] + 2.0 * ks[1, i] + 2.0 * ks[2, i] + ks[3, i])
        for i in range(nd):
            out[p, i] = y[i]
        for i in range(n_bias):
            out[p, i_bias + i] = x[p, i_bias + i] + w[p, j_wbias + i]
    return out


@njit(cache=True)
def deriv_var(y, z, st, ms, suns, moons, grav, hp, fp, ip, vbuf, wbuf, has_b, tmp3, a, gr, gv, gb, dy,
              dz):  # pragma: no cover - compiled
    """ẏ (w = 0) and Ż = A Z + [0 | B] for Z = [Φ | S] (nd, nd + qd) at stage index ``st``."""
    nd = y.shape[0]
    accel_point(y[0:3], y[3:6], y[6] if has_b else 0.0, ms[st], suns[st], moons[st], grav, hp, fp, ip, vbuf,
                wbuf, True, tmp3, a, gr, gv, gb)
    for i in range(3):
        dy[i] = y[3 + i]
        dy[3 + i] = a[i]
    if has_b:
        dy[6] = 0.0
    ncol = z.shape[1]
    for c in range(ncol):
        for i in range(3):
            dz[i, c] = z[3 + i, c]
            acc = 0.0
            for j in range(3):
                acc += gr[i, j] * z[j, c] + gv[i, j] * z[3 + j, c]
            if has_b:
                acc += gb[i] * z[6, c]
            dz[3 + i, c] = acc
        if has_b:
            dz[6, c] = 0.0
    # B = ∂f/∂w: columns nd … nd+2 are w_acc (I in the v̇ rows), column nd+3 is w_bstar (Ḃ* row)
    for i in range(3):
        dz[3 + i, nd + i] += 1.0
    if has_b:
        dz[6, nd + 3] += 1.0


@njit(cache=True, inline="always")
def variational_scratch(deg):  # pragma: no cover - compiled
    """Scratch of :func:`deriv_var` for gravity degree ``deg``: ``(vbuf, wbuf, tmp3, a, gr, gv, gb)``."""
    return (np.zeros((deg + 3, deg + 3)), np.zeros((deg + 3, deg + 3)), np.zeros((4, 3)), np.zeros(3),
            np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3))


@njit(cache=True)
def rk4_stm(x0, nd, has_b, nsub, h, ms, suns, moons, grav, hp, fp, ip):  # pragma: no cover - compiled
    """RK4 of the dynamic state y (nd,) with its variational equations; returns (y₁, Z₁ = [Φ | S])."""
    qd = 3 + (1 if has_b else 0)
    vbuf, wbuf, tmp3, a, gr, gv, gb = variational_scratch(ip[I_DEG])
    y = x0[:nd].copy()
    z = np.zeros((nd, nd + qd))
    for i in range(nd):
        z[i, i] = 1.0
    ky = np.empty((4, nd))
    kz = np.empty((4, nd, nd + qd))
    yt = np.empty(nd)
    zt = np.empty((nd, nd + qd))
    for s in range(nsub):
        st = 2 * s
        for k in range(4):
            if k == 0:
                yt[:] = y
                zt[:, :] = z
                sti = st
            else:
                f = 0.5 * h if k < 3 else h
                for i in range(nd):
                    yt[i] = y[i] + f * ky[k - 1, i]
                for i in range(nd):
                    for c in range(nd + qd):
                        zt[i, c] = z[i, c] + f * kz[k - 1, i, c]
                sti = st + 1 if k < 3 else st + 2
            deriv_var(yt, zt, sti, ms, suns, moons, grav, hp, fp, ip, vbuf, wbuf, has_b, tmp3, a, gr, gv, gb,
                      ky[k], kz[k])
        for i in range(nd):
            y[i] = y[i] + (h / 6.0) * (ky[0, i] + 2.0 * ky[1, i] + 2.0 * ky[2, i] + ky[3, i])
            for c in range(nd + qd):
                z[i, c] = z[i, c] + (h / 6.0) * (kz[0, i, c] + 2.0 * kz[1, i, c] + 2.0 * kz[2, i, c]
                                                 + kz[3, i, c])
    return y, z


@njit(cache=True)
def deriv_and_jacobian(x, nd, has_b, ms, suns, moons, grav, hp, fp, ip):  # pragma: no cover - compiled
    """f(y) (nd,) and A = ∂f/∂y (nd, nd) at stage 0 of ``ms`` (w = 0); for tests and diagnostics."""
    vbuf, wbuf, tmp3, a, gr, gv, gb = variational_scratch(ip[I_DEG])
    y = x[:nd].copy()
    z = np.zeros((nd, nd + 3 + (1 if has_b else 0)))
    for i in range(nd):
        z[i, i] = 1.0
    dy = np.empty(nd)
    dz = np.empty_like(z)
    deriv_var(y, z, 0, ms, suns, moons, grav, hp, fp, ip, vbuf, wbuf, has_b, tmp3, a, gr, gv, gb, dy, dz)
    return dy, dz[:, :nd].copy()

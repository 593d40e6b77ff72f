"""The orbit filters' step compiled end to end: UKF and EKF with the interfaces of the numpy reference.

:class:`CompiledUKF` and :class:`CompiledEKF` are drop-in subclasses of
:class:`~hil.estimation.ukf.UnscentedKalmanFilter` and :class:`~hil.estimation.ekf.ExtendedKalmanFilter`
(same constructor, state, gate, step detector, consider states, underweighting, scaling, history).
What changes is *how* a step is computed when the models are the orbit filter's own
(:class:`~hil.estimation.orbit_process.OrbitProcessModel` and a
:class:`~hil.estimation.field_measurement.FieldMeasurementModel`): each part of the step is one numba
kernel call on arrays, with no per-step small-array numpy work between them.

* **UKF predict** (:func:`_ukf_predict_kernel`): the augmented sigma points ``[x; w]`` (eqs. 7–8),
  the RSW process noise and its Cholesky factor when the model uses it, RK4 of all points (the
  kernels of :mod:`hil.estimation.orbit_process`), the bias / ring-current / consider rows, the
  weighted mean, covariance and smoother cross-covariance, and the Cholesky factor of P̄.  Points
  whose dynamic part ``[r, v, B*]`` and dynamic noise ``[w_acc, w_bstar]`` equal the centre point's
  bit for bit (those that move only a bias, the ring current, a consider parameter or their noise:
  the Cholesky factor is lower triangular and these states come after the dynamic ones) are not
  integrated again: RK4 of the same input gives the same bits, so this is exact.
* **UKF update** (:func:`_ukf_update_kernel`): redrawn sigma points, |B| (or B) of the IGRF
  synthesis plus the field-model corrections (the sparse unit-coefficient entries and the rotation's
  synthesis of :class:`~hil.estimation.field_measurement.CorrectionTables`, contracted with the same
  solid harmonics), bias and ring current at every point, ``ŷ, P_yy, P_xy`` (eqs. 9–11).
* **EKF predict** (:func:`_ekf_predict_kernel`): state and variational equations by the same RK4,
  Φ and Γ assembled, ``P̄ = Φ P Φᵀ + Γ Q Γᵀ``, ``C = P Φᵀ``, Cholesky.  **EKF update**
  (:func:`_ekf_measurement_kernel`): ``h``, ``H`` (analytic field gradient, ring current),
  ``H P̄ Hᵀ`` and ``P̄ Hᵀ``.
* **Posterior** (:func:`_ukf_posterior_kernel`, :func:`_ekf_posterior_kernel`): ``x̂ = x̄ + K ν``,
  ``P̂`` (eq. 15, the Schmidt form with consider states, or the EKF's Joseph form), symmetrised and
  factored.

The per-prediction geometry (J2000→ITRF matrices, Sun, Moon at the RK4 stage times) is held in
arrays by cadence (:class:`StageArrays`): on a miss the stage times of the next ``ahead``
predictions at the same interval are looked up in one call of the shared
:class:`~hil.estimation.orbit_process.EnvironmentCache`, whose values depend on the time alone, so
they are exactly the reference's.  The per-sample rotation and IGRF synthesis coefficients come from
the measurement model's own per-sample cache (vectorised ahead by cadence).

Everything the compiled kernels cannot decide is left to the reference code, which stays the
definition: a covariance that is not positive definite (the reference repair from the kernel's
matrix), a singular RSW noise covariance, the EKF's measurement with field-model corrections (its
Jacobian differences the numpy basis), a correction degree above the field model's, the
``sigma_update = "reuse"`` variant, and any model that is not
one of the orbit filter's own (e.g. a test's random walk).  The compiled path then gives the
reference's result for that step.  Differences otherwise are rounding: sums in a different order
(``tests/test_compiled_filter.py`` checks ≤ 1e-9 relative against the reference on a recording).

Select with :func:`hil.estimation.setup.build_filter` (``implementation = "compiled"``, the default,
or ``"reference"``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.field_measurement import CorrectionTables, FieldMeasurementModel
from hil.estimation.orbit_process import (
    _BOWRING_ITERATIONS,
    _F_BFIXED,
    _F_BHI,
    _F_BLO,
    _F_COSEXP,
    _F_COSLAG,
    _F_GM,
    _F_GMMOON,
    _F_GMSUN,
    _F_OMEGA,
    _F_RADIUS,
    _F_SINLAG,
    _F_SRPK,
    _I_BSTATE,
    _I_DEG,
    _I_DRAG,
    _I_ORD,
    _I_SRP,
    _I_THIRD,
    EnvironmentCache,
    OrbitProcessModel,
    _rk4_stm,
    rk4_substeps,
)
from hil.estimation.sigma_points import RepairRecord, robust_cholesky, try_cholesky
from hil.estimation.ukf import FilterState, PredictRecord, UnscentedKalmanFilter
from hil.geomag.igrf import field_gradient_at_point
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M, WGS84_A_M, WGS84_F
from hil.physics.frames import WGS84_B_M, WGS84_E2

__all__ = ["IMPLEMENTATIONS", "CompiledEKF", "CompiledUKF", "StageArrays"]

FloatArray = NDArray[np.float64]

#: Names accepted by :func:`hil.estimation.setup.build_filter` ``implementation``.
IMPLEMENTATIONS = ("compiled", "reference")

#: Kernel status codes.
_OK, _NOT_PD, _Q_SINGULAR = 0, 1, 2


# --------------------------------------------------------------------------------------------------
# small compiled linear algebra
# --------------------------------------------------------------------------------------------------


@njit(cache=True)
def _cholesky_lower(A, Lo):  # pragma: no cover - compiled
    """Lower Cholesky factor of the symmetric ``A`` (n, n) into ``Lo``; False if not positive definite
    (also for NaN: every pivot is tested with ``> 0``)."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= Lo[j, k] * Lo[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        Lo[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= Lo[i, k] * Lo[j, k]
            Lo[i, j] = t / d
        for i in range(j):
            Lo[i, j] = 0.0
    return True


@njit(cache=True)
def _symmetrise_into(A, out):  # pragma: no cover - compiled
    """``out = (A + Aᵀ)/2`` as :func:`hil.estimation.sigma_points.symmetrise`."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (A[i, j] + A[j, i])


# --------------------------------------------------------------------------------------------------
# UKF predict
# --------------------------------------------------------------------------------------------------


@njit(cache=True)
def _accel_points(R, V, Bs, mk, sunk, moonk, g1, ta, tb, tsect, hp_h, hp_lmin, hp_lmax, hp_imin, hp_imax, fp,
                  ip, vv, ww, ri, tmp, A):  # pragma: no cover - compiled
    """Acceleration ``A`` (3, N) m/s², J2000, of N states (``R``, ``V`` (3, N), B* ``Bs`` (N,)) at one stage.

    The forces of :func:`hil.estimation.orbit_process._accel_point` (without gradient), the points in
    the innermost loop so that the arithmetic runs on vectors of points.  Same operations in the same
    order, except the geodetic latitude of the drag term: Bowring's two iterations with the sines and
    cosines of the atan2 angles taken algebraically (x/√(x² + y²)), and the third-body factor
    (1 + q)^1.5 as (1 + q)√(1 + q) — rounding-level differences.  Scratch: ``vv``, ``ww``
    (deg+2, deg+2, N), ``ri`` (3, N), ``tmp`` (8, N).
    """
    N = R.shape[1]
    deg = ip[_I_DEG] + 1
    order = ip[_I_ORD] + 1
    radius = fp[_F_RADIUS]
    scale = fp[_F_GM] / (radius * radius)
    for i in range(3):
        for p in range(N):
            ri[i, p] = mk[i, 0] * R[0, p] + mk[i, 1] * R[1, p] + mk[i, 2] * R[2, p]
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
    # ---- drag (Harris–Priester, co-rotating atmosphere)
    if ip[_I_DRAG] != 0:
        sx, sy, sz = sunk[0], sunk[1], sunk[2]
        sn = math.sqrt(sx * sx + sy * sy + sz * sz)
        ex = (fp[_F_COSLAG] * sx - fp[_F_SINLAG] * sy) / sn
        ey = (fp[_F_SINLAG] * sx + fp[_F_COSLAG] * sy) / sn
        ez = sz / sn
        half_n = 0.5 * fp[_F_COSEXP]
        om = fp[_F_OMEGA]
        a_e = WGS84_A_M
        b_e = WGS84_B_M
        e2 = WGS84_E2
        ep2 = e2 / (1.0 - e2)
        omf = 1.0 - WGS84_F
        k_last = hp_h.shape[0] - 2
        h0 = hp_h[0]
        bstate = ip[_I_BSTATE] != 0
        hgt = tmp[0]
        dens = tmp[1]
        # geodetic height: arithmetic only, vectorised over the points
        for p in range(N):
            x, y, z = ri[0, p], ri[1, p], ri[2, p]
            pp = math.sqrt(x * x + y * y)
            u0 = omf * pp
            d0 = math.sqrt(z * z + u0 * u0)
            sb = z / d0
            cb = u0 / d0
            sl = 0.0
            cl = 1.0
            for _ in range(_BOWRING_ITERATIONS):
                num = z + ep2 * b_e * sb * sb * sb
                den = pp - e2 * a_e * cb * cb * cb
                dd = math.sqrt(num * num + den * den)
                sl = num / dd
                cl = den / dd
                u1 = omf * sl
                d1 = math.sqrt(u1 * u1 + cl * cl)
                sb = u1 / d1
                cb = cl / d1
            hv = pp * cl + z * sl - a_e * math.sqrt(1.0 - e2 * sl * sl)
            hgt[p] = hv if hv >= h0 else h0
        # table interval (binary search, as searchsorted(side="right") − 1, clipped) and the exponentials
        n_tab = hp_h.shape[0]
        for p in range(N):
            hv = hgt[p]
            lo = 0
            hi = n_tab
            while lo < hi:
                mid = (lo + hi) >> 1
                if hp_h[mid] <= hv:
                    lo = mid + 1
                else:
                    hi = mid
            idx = lo - 1
            if idx < 0:
                idx = 0
            elif idx > k_last:
                idx = k_last
            dh = hv - hp_h[idx]
            rho_lo = math.exp(hp_lmin[idx] - dh * hp_imin[idx])
            rho_hi = math.exp(hp_lmax[idx] - dh * hp_imax[idx])
            hgt[p] = rho_lo
            dens[p] = rho_hi
        for p in range(N):
            rho_lo = hgt[p]
            rho_hi = dens[p]
            rx, ry, rz = R[0, p], R[1, p], R[2, p]
            rn = math.sqrt(rx * rx + ry * ry + rz * rz)
            c2 = 0.5 * (1.0 + (rx * ex + ry * ey + rz * ez) / rn)
            if c2 < 0.0:
                c2 = 0.0
            cpow = c2 * c2 if half_n == 2.0 else c2**half_n
            rho_p = rho_lo + (rho_hi - rho_lo) * cpow
            if bstate:
                b = Bs[p]
                if b < fp[_F_BLO]:
                    b = fp[_F_BLO]
                elif b > fp[_F_BHI]:
                    b = fp[_F_BHI]
            else:
                b = fp[_F_BFIXED]
            wx = V[0, p] + om * ry
            wy = V[1, p] - om * rx
            wz = V[2, p]
            speed = math.sqrt(wx * wx + wy * wy + wz * wz)
            c = -0.5 * b * rho_p * speed
            A[0, p] += c * wx
            A[1, p] += c * wy
            A[2, p] += c * wz
    # ---- third bodies (Battin's form)
    if ip[_I_THIRD] != 0:
        for body in range(2):
            s = sunk if body == 0 else moonk
            gmb = fp[_F_GMSUN] if body == 0 else fp[_F_GMMOON]
            sx, sy, sz = s[0], s[1], s[2]
            ss = sx * sx + sy * sy + sz * sz
            for p in range(N):
                rx, ry, rz = R[0, p], R[1, p], R[2, p]
                dx, dy, dz = sx - rx, sy - ry, sz - rz
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                q = (rx * (rx - 2.0 * sx) + ry * (ry - 2.0 * sy) + rz * (rz - 2.0 * sz)) / ss
                q1 = 1.0 + q
                fq = q * (3.0 + 3.0 * q + q * q) / (1.0 + q1 * math.sqrt(q1))
                cc = -gmb / (d * d * d)
                A[0, p] += cc * (rx + fq * sx)
                A[1, p] += cc * (ry + fq * sy)
                A[2, p] += cc * (rz + fq * sz)
    # ---- SRP, cannonball, no shadow
    if ip[_I_SRP] != 0:
        for p in range(N):
            ex2, ey2, ez2 = R[0, p] - sunk[0], R[1, p] - sunk[1], R[2, p] - sunk[2]
            d2 = ex2 * ex2 + ey2 * ey2 + ez2 * ez2
            d = math.sqrt(d2)
            cs = fp[_F_SRPK] / d2 / d
            A[0, p] += cs * ex2
            A[1, p] += cs * ey2
            A[2, p] += cs * ez2


@njit(cache=True)
def _rk4_points(Y, Wacc, Wb, has_b, nsub, h, ms, suns, moons, g1, ta, tb, tsect, hp_h, hp_lmin, hp_lmax,
                hp_imin, hp_imax, fp, ip):  # pragma: no cover - compiled
    """RK4 of N dynamic states ``Y`` (nd, N) = [r; v; (B*)] in place, with constant noise ``Wacc`` (3, N)
    m/s² and B* rates ``Wb`` (N,), over ``nsub`` steps of ``h`` (stage geometry ``ms, suns, moons``
    at t₀ + k h/2): the integrator of :func:`hil.estimation.orbit_process._rk4_batch`, points innermost."""
    nd = Y.shape[0]
    N = Y.shape[1]
    deg = ip[_I_DEG] + 1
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
            _accel_points(Yt[0:3], Yt[3:6], Yt[6] if has_b else Yt[0], ms[sti], suns[sti], moons[sti], g1, ta,
                          tb, tsect, hp_h, hp_lmin, hp_lmax, hp_imin, hp_imax, fp, ip, vv, ww, ri, tmp, A)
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



@njit(cache=True)
def _rsw_noise_sqrt(x, sq_base, rsw_var, sq):  # pragma: no cover - compiled
    """Cholesky factor ``sq`` (q, q) of Q with its acceleration block ``Mᵀ diag(rsw_var) M`` (J2000),
    M the RSW matrix of x's r, v (rows R, S, W); the other blocks are the diagonal ``sq_base``.
    False if that block is singular (an axis with σ = 0: the reference's eigen-decomposition decides)."""
    rx, ry, rz = x[0], x[1], x[2]
    vx, vy, vz = x[3], x[4], x[5]
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    ux, uy, uz = rx / rn, ry / rn, rz / rn
    wx, wy, wz = ry * vz - rz * vy, rz * vx - rx * vz, rx * vy - ry * vx
    wn = math.sqrt(wx * wx + wy * wy + wz * wz)
    wx, wy, wz = wx / wn, wy / wn, wz / wn
    M = np.empty((3, 3))
    M[0, 0], M[0, 1], M[0, 2] = ux, uy, uz
    M[1, 0], M[1, 1], M[1, 2] = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
    M[2, 0], M[2, 1], M[2, 2] = wx, wy, wz
    Qa = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += M[k, i] * rsw_var[k] * M[k, j]
            Qa[i, j] = s
    La = np.zeros((3, 3))
    if not _cholesky_lower(Qa, La):
        return False
    q = sq.shape[0]
    for i in range(q):
        for j in range(q):
            sq[i, j] = sq_base[i, j]
    for i in range(3):
        for j in range(3):
            sq[i, j] = La[i, j]
    return True


@njit(cache=True)
def _ukf_predict_kernel(x, chol, sq_in, use_rsw, rsw_var, gamma, wm0, wc0, w, nd, has_b, i_bias, n_bias,
                        j_wb, j_wbias, i_ext, n_ext, j_wext, phi_ext, gam_ext, i_cons, n_cons, nsub, h, ms,
                        suns, moons, g1, g2, ta, tb, tsect, hp_h, hp_lmin, hp_lmax, hp_imin, hp_imax, fp, ip,
                        X1, x1, P1, C, L1, sq):  # pragma: no cover - compiled
    """One UKF prediction (module docstring).  Outputs: propagated points ``X1`` (N, n), mean ``x1``,
    symmetrised ``P1``, cross-covariance ``C``, ``L1`` (Cholesky of P1), ``sq`` (the noise root used).

    Returns a status: ``_OK``, ``_NOT_PD`` (P1 needs the reference repair) or ``_Q_SINGULAR``.
    """
    n = x.shape[0]
    q = sq_in.shape[0]
    if use_rsw:
        if not _rsw_noise_sqrt(x, sq_in, rsw_var, sq):
            return _Q_SINGULAR
    else:
        for i in range(q):
            for j in range(q):
                sq[i, j] = sq_in[i, j]
    L = n + q
    N = 2 * L + 1
    qd = 3 + (1 if has_b else 0)
    chi_x = np.empty((N, n))
    chi_w = np.zeros((N, q))
    for p in range(N):
        for i in range(n):
            chi_x[p, i] = x[i]
    for j in range(n):
        for i in range(n):
            d = gamma * chol[i, j]
            chi_x[1 + j, i] = x[i] + d
            chi_x[L + 1 + j, i] = x[i] - d
    for j in range(q):
        for i in range(q):
            d = gamma * sq[i, j]
            chi_w[n + 1 + j, i] = d
            chi_w[L + n + 1 + j, i] = -d
    # points whose dynamic input equals the centre's: integrate once (exact, see module docstring)
    src = np.empty(N, dtype=np.int64)
    n_u = 0
    for p in range(N):
        same = p > 0
        if same:
            for i in range(nd):
                if chi_x[p, i] != chi_x[0, i]:
                    same = False
                    break
        if same:
            for i in range(qd):
                if chi_w[p, i] != 0.0:
                    same = False
                    break
        if same:
            src[p] = -1
        else:
            src[p] = n_u
            n_u += 1
    Yu = np.empty((nd, n_u))
    Wu = np.empty((3, n_u))
    Wbu = np.zeros(n_u)
    for p in range(N):
        k = src[p]
        if k >= 0:
            for i in range(nd):
                Yu[i, k] = chi_x[p, i]
            for i in range(3):
                Wu[i, k] = chi_w[p, i]
            if has_b:
                Wbu[k] = chi_w[p, j_wb]
    _rk4_points(Yu, Wu, Wbu, has_b, nsub, h, ms, suns, moons, g1, ta, tb, tsect, hp_h, hp_lmin, hp_lmax,
                hp_imin, hp_imax, fp, ip)
    for p in range(N):
        k = src[p] if src[p] >= 0 else 0
        for i in range(nd):
            X1[p, i] = Yu[i, k]
        for i in range(n_bias):
            X1[p, i_bias + i] = chi_x[p, i_bias + i] + chi_w[p, j_wbias + i]
        for i in range(n_ext):
            X1[p, i_ext + i] = phi_ext * chi_x[p, i_ext + i] + gam_ext * chi_w[p, j_wext + i]
        for i in range(n_cons):
            X1[p, i_cons + i] = chi_x[p, i_cons + i]
    # moments, eqs. (7)–(8)
    for i in range(n):
        s = wm0 * X1[0, i]
        for p in range(1, N):
            s += w * X1[p, i]
        x1[i] = s
    D = np.empty((N, n))
    for p in range(N):
        for i in range(n):
            D[p, i] = X1[p, i] - x1[i]
    Pr = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            s = wc0 * D[0, i] * D[0, j]
            for p in range(1, N):
                s += w * D[p, i] * D[p, j]
            Pr[i, j] = s
            Pr[j, i] = s
    _symmetrise_into(Pr, P1)
    # C = Σ W^(c) (χ^x − x)(χ₁ − x̄)ᵀ = (w γ) chol (D₊ − D₋)
    wg = w * gamma
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(i + 1):  # chol is lower triangular
                s += chol[i, k] * (D[1 + k, j] - D[L + 1 + k, j])
            C[i, j] = wg * s
    if not _cholesky_lower(P1, L1):
        return _NOT_PD
    return _OK


# --------------------------------------------------------------------------------------------------
# measurement kernels
# --------------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _ring_basis(rx, ry, rz, ax, ay, az, qi, e):  # pragma: no cover - compiled
    """:func:`hil.geomag.external.ring_current_basis_itrf` at one ITRF point (m) into ``e`` (3,), nT."""
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    hx, hy, hz = rx / rn, ry / rn, rz / rn
    cs = hx * ax + hy * ay + hz * az
    f = qi * (IGRF_REFERENCE_RADIUS_M / rn) ** 3
    e[0] = -ax + f * (3.0 * cs * hx - ax)
    e[1] = -ay + f * (3.0 * cs * hy - ay)
    e[2] = -az + f * (3.0 * cs * hz - az)


@njit(cache=True)
def _field_points(ri, cb, nmax, V, W, B):  # pragma: no cover - compiled
    """B (3, N) nT, ITRF, of the IGRF synthesis ``cb`` at N ITRF points ``ri`` (3, N) m: the solid
    harmonics and contraction of :func:`hil.geomag.igrf.field_at_point` (same operations, same order),
    the points innermost.  Scratch ``V``, ``W`` (≥ nmax+2, ≥ nmax+2, N)."""
    N = ri.shape[1]
    ndeg = nmax + 1
    X = np.empty(N)
    Y = np.empty(N)
    Z = np.empty(N)
    inv_r2 = np.empty(N)
    for p in range(N):
        X[p] = ri[0, p] / IGRF_REFERENCE_RADIUS_M
        Y[p] = ri[1, p] / IGRF_REFERENCE_RADIUS_M
        Z[p] = ri[2, p] / IGRF_REFERENCE_RADIUS_M
        inv_r2[p] = 1.0 / (X[p] * X[p] + Y[p] * Y[p] + Z[p] * Z[p])
        V[0, 0, p] = math.sqrt(inv_r2[p])
        W[0, 0, p] = 0.0
    for m in range(ndeg + 1):
        if m > 0:
            for p in range(N):
                k = (2.0 * m - 1.0) * inv_r2[p]
                vp = V[m - 1, m - 1, p]
                wp = W[m - 1, m - 1, p]
                V[m, m, p] = k * (X[p] * vp - Y[p] * wp)
                W[m, m, p] = k * (X[p] * wp + Y[p] * vp)
        if m + 1 <= ndeg:
            for p in range(N):
                k = (2.0 * m + 1.0) * Z[p] * inv_r2[p]
                V[m + 1, m, p] = k * V[m, m, p]
                W[m + 1, m, p] = k * W[m, m, p]
        for n in range(m + 2, ndeg + 1):
            for p in range(N):
                k1 = (2.0 * n - 1.0) * Z[p] * inv_r2[p] / (n - m)
                k2 = (n + m - 1.0) * inv_r2[p] / (n - m)
                V[n, m, p] = k1 * V[n - 1, m, p] - k2 * V[n - 2, m, p]
                W[n, m, p] = k1 * W[n - 1, m, p] - k2 * W[n - 2, m, p]
    for i in range(3):
        for p in range(N):
            B[i, p] = 0.0
        for n in range(ndeg + 1):
            for m in range(n + 1):
                c0 = cb[i, 0, n, m]
                c1 = cb[i, 1, n, m]
                for p in range(N):
                    B[i, p] += c0 * V[n, m, p] + c1 * W[n, m, p]


@njit(cache=True)
def _ukf_update_kernel(x, chol, gamma, wm0, wc0, w, M, Cm, cb, nmax, i_bias, n_bias_obs, i_ext, axis, qi,
                       vector, i_corr, ent_k, ent_j, ent_i, ent_n, ent_m, ent_v, cb_rot, i_rot,
                       y_pred, Pyy, Pxy):  # pragma: no cover - compiled
    """Redrawn sigma points (2n + 1) of (x, chol), h at each, ``ŷ (m,)``, ``P_yy (m, m)``, ``P_xy (n, m)``.

    h = |u| (or u), u = C (B_ITRF(M r) [+ Σ_k c_k B_k + ψ B_ψ]) + b [+ e C E(M r)], as
    :meth:`hil.estimation.field_measurement.FieldMeasurementModel.predict`; the corrections c start at
    state index ``i_corr`` and are the entries of a
    :class:`~hil.estimation.field_measurement.CorrectionTables` (none when ``ent_k`` is empty), ψ is at
    ``i_rot`` (−1: none)."""
    n = x.shape[0]
    N = 2 * n + 1
    m = y_pred.shape[0]
    Xs = np.empty((N, n))
    for p in range(N):
        for i in range(n):
            Xs[p, i] = x[i]
    for j in range(n):
        for i in range(j, n):
            d = gamma * chol[i, j]
            Xs[1 + j, i] = x[i] + d
            Xs[n + 1 + j, i] = x[i] - d
    ri = np.empty((3, N))
    for i in range(3):
        for p in range(N):
            ri[i, p] = M[i, 0] * Xs[p, 0] + M[i, 1] * Xs[p, 1] + M[i, 2] * Xs[p, 2]
    V = np.empty((nmax + 2, nmax + 2, N))
    W = np.empty((nmax + 2, nmax + 2, N))
    B = np.empty((3, N))
    _field_points(ri, cb, nmax, V, W, B)
    for e in range(ent_k.shape[0]):  # the unit-coefficient fields, entry by entry (sparse)
        col = i_corr + ent_k[e]
        ii = ent_i[e]
        nn = ent_n[e]
        mm = ent_m[e]
        v = ent_v[e]
        if ent_j[e] == 0:
            for p in range(N):
                B[ii, p] += Xs[p, col] * v * V[nn, mm, p]
        else:
            for p in range(N):
                B[ii, p] += Xs[p, col] * v * W[nn, mm, p]
    if i_rot >= 0:  # ψ times the rotation's field
        Rp = np.empty(N)
        for ii in range(3):
            for p in range(N):
                Rp[p] = 0.0
            for nn in range(nmax + 2):
                for mm in range(nn + 1):
                    r0 = cb_rot[ii, 0, nn, mm]
                    r1 = cb_rot[ii, 1, nn, mm]
                    for p in range(N):
                        Rp[p] += r0 * V[nn, mm, p] + r1 * W[nn, mm, p]
            for p in range(N):
                B[ii, p] += Xs[p, i_rot] * Rp[p]
    Y = np.empty((N, m))
    u = np.empty(3)
    ev = np.empty(3)
    has_ext = i_ext >= 0
    for p in range(N):
        for i in range(3):
            bb = Xs[p, i_bias + i] if i < n_bias_obs else 0.0
            u[i] = Cm[i, 0] * B[0, p] + Cm[i, 1] * B[1, p] + Cm[i, 2] * B[2, p] + bb
        if has_ext:
            e_amp = Xs[p, i_ext]
            _ring_basis(ri[0, p], ri[1, p], ri[2, p], axis[0], axis[1], axis[2], qi, ev)
            for i in range(3):
                u[i] += e_amp * ev[0] * Cm[i, 0] + e_amp * ev[1] * Cm[i, 1] + e_amp * ev[2] * Cm[i, 2]
        if vector:
            for i in range(3):
                Y[p, i] = u[i]
        else:
            Y[p, 0] = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    for k in range(m):
        s = wm0 * Y[0, k]
        for p in range(1, N):
            s += w * Y[p, k]
        y_pred[k] = s
    DY = np.empty((N, m))
    for p in range(N):
        for k in range(m):
            DY[p, k] = Y[p, k] - y_pred[k]
    for a in range(m):
        for b in range(m):
            s = wc0 * DY[0, a] * DY[0, b]
            for p in range(1, N):
                s += w * DY[p, a] * DY[p, b]
            Pyy[a, b] = s
    wg = w * gamma
    for i in range(n):
        for k in range(m):
            s = 0.0
            for j in range(i + 1):
                s += chol[i, j] * (DY[1 + j, k] - DY[n + 1 + j, k])
            Pxy[i, k] = wg * s


@njit(cache=True)
def _ekf_measurement_kernel(x, P, M, Cm, cb, cg, nmax, i_bias, n_bias_obs, n_bias_h, i_ext, axis, qi, vector,
                            y, H, Pyy, PHt):  # pragma: no cover - compiled
    """h(x) ``y (m,)``, ``H (m, n)`` (module docstring of field_measurement), ``H P Hᵀ``, ``P Hᵀ``."""
    n = x.shape[0]
    m = y.shape[0]
    ri = np.empty(3)
    for i in range(3):
        ri[i] = M[i, 0] * x[0] + M[i, 1] * x[1] + M[i, 2] * x[2]
    work = np.empty((2, nmax + 3, nmax + 3))
    bi = np.empty(3)
    G = np.empty((3, 3))
    field_gradient_at_point(ri[0], ri[1], ri[2], cb, cg, nmax, work, bi, G)
    u = np.empty(3)
    for i in range(3):
        u[i] = Cm[i, 0] * bi[0] + Cm[i, 1] * bi[1] + Cm[i, 2] * bi[2]
        if i < n_bias_obs:
            u[i] += x[i_bias + i]
    # dudr = C G M
    GM = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            GM[i, j] = G[i, 0] * M[0, j] + G[i, 1] * M[1, j] + G[i, 2] * M[2, j]
    dudr = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            dudr[i, j] = Cm[i, 0] * GM[0, j] + Cm[i, 1] * GM[1, j] + Cm[i, 2] * GM[2, j]
    ec = np.zeros(3)
    if i_ext >= 0:
        qe = x[i_ext]
        ev = np.empty(3)
        _ring_basis(ri[0], ri[1], ri[2], axis[0], axis[1], axis[2], qi, ev)
        for i in range(3):
            ec[i] = Cm[i, 0] * ev[0] + Cm[i, 1] * ev[1] + Cm[i, 2] * ev[2]
            u[i] += qe * ec[i]
        # ∂E/∂r (hil.geomag.external.ring_current_gradient_itrf), then e C (∂E/∂r) M
        rn = math.sqrt(ri[0] * ri[0] + ri[1] * ri[1] + ri[2] * ri[2])
        dr = axis[0] * ri[0] + axis[1] * ri[1] + axis[2] * ri[2]
        k3 = qi * IGRF_REFERENCE_RADIUS_M ** 3
        ge = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                g = (3.0 * (ri[i] * axis[j] + (dr if i == j else 0.0) + axis[i] * ri[j]) / rn ** 5
                     - 15.0 * dr * ri[i] * ri[j] / rn ** 7)
                ge[i, j] = k3 * g
        gm2 = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                gm2[i, j] = ge[i, 0] * M[0, j] + ge[i, 1] * M[1, j] + ge[i, 2] * M[2, j]
        for i in range(3):
            for j in range(3):
                dudr[i, j] += qe * (Cm[i, 0] * gm2[0, j] + Cm[i, 1] * gm2[1, j] + Cm[i, 2] * gm2[2, j])
    for a in range(m):
        for j in range(n):
            H[a, j] = 0.0
    if vector:
        for a in range(3):
            y[a] = u[a]
            for j in range(3):
                H[a, j] = dudr[a, j]
        for i in range(n_bias_h):
            H[i, i_bias + i] = 1.0
        if i_ext >= 0:
            for a in range(3):
                H[a, i_ext] = ec[a]
    else:
        norm = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        y[0] = norm
        uh = np.empty(3)
        for i in range(3):
            uh[i] = u[i] / norm
        for j in range(3):
            H[0, j] = uh[0] * dudr[0, j] + uh[1] * dudr[1, j] + uh[2] * dudr[2, j]
        for i in range(n_bias_h):
            H[0, i_bias + i] = uh[i]
        if i_ext >= 0:
            H[0, i_ext] = uh[0] * ec[0] + uh[1] * ec[1] + uh[2] * ec[2]
    for i in range(n):
        for a in range(m):
            s = 0.0
            for j in range(n):
                s += P[i, j] * H[a, j]
            PHt[i, a] = s
    for a in range(m):
        for b in range(m):
            s = 0.0
            for j in range(n):
                s += H[a, j] * PHt[j, b]
            Pyy[a, b] = s


# --------------------------------------------------------------------------------------------------
# posterior kernels
# --------------------------------------------------------------------------------------------------


@njit(cache=True)
def _ukf_posterior_kernel(x, P, K, S, Pxy, nu, schmidt, x1, P1, L1):  # pragma: no cover - compiled
    """``x̂ = x̄ + K ν``; ``P̂ = P̄ − K P_xyᵀ`` (eq. 15) or, with consider rows (``schmidt``), the any-gain
    form ``P̄ − K P_xyᵀ − P_xy Kᵀ + K S Kᵀ``; symmetrised into ``P1`` and factored into ``L1``."""
    n = x.shape[0]
    m = nu.shape[0]
    for i in range(n):
        s = 0.0
        for k in range(m):
            s += K[i, k] * nu[k]
        x1[i] = x[i] + s
    Pp = np.empty((n, n))
    if schmidt:
        KS = np.empty((n, m))
        for i in range(n):
            for b in range(m):
                s = 0.0
                for a in range(m):
                    s += K[i, a] * S[a, b]
                KS[i, b] = s
    else:
        KS = np.empty((0, m))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(m):
                s += K[i, k] * Pxy[j, k]
            v = P[i, j] - s
            if schmidt:
                s2 = 0.0
                s3 = 0.0
                for k in range(m):
                    s2 += Pxy[i, k] * K[j, k]
                    s3 += KS[i, k] * K[j, k]
                v = v - s2 + s3
            Pp[i, j] = v
    _symmetrise_into(Pp, P1)
    return _cholesky_lower(P1, L1)


@njit(cache=True)
def _ekf_posterior_kernel(x, P, K, S, Pyy, H, nu, x1, P1, L1):  # pragma: no cover - compiled
    """``x̂ = x̄ + K ν``; Joseph form ``(I − K H) P̄ (I − K H)ᵀ + K R_eff Kᵀ``, ``R_eff = S − H P̄ Hᵀ``."""
    n = x.shape[0]
    m = nu.shape[0]
    for i in range(n):
        s = 0.0
        for k in range(m):
            s += K[i, k] * nu[k]
        x1[i] = x[i] + s
    A = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(m):
                s += K[i, k] * H[k, j]
            A[i, j] = (1.0 if i == j else 0.0) - s
    AP = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += A[i, k] * P[k, j]
            AP[i, j] = s
    KR = np.empty((n, m))
    for i in range(n):
        for b in range(m):
            s = 0.0
            for a in range(m):
                s += K[i, a] * (S[a, b] - Pyy[a, b])
            KR[i, b] = s
    Pp = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += AP[i, k] * A[j, k]
            s2 = 0.0
            for k in range(m):
                s2 += KR[i, k] * K[j, k]
            Pp[i, j] = s + s2
    _symmetrise_into(Pp, P1)
    return _cholesky_lower(P1, L1)


# --------------------------------------------------------------------------------------------------
# EKF predict
# --------------------------------------------------------------------------------------------------


@njit(cache=True)
def _ekf_predict_kernel(x, P, Qw, nd, has_b, i_bias, n_bias, j_wbias, i_ext, n_ext, j_wext, phi_ext,
                        gam_ext, nsub, h, ms, suns, moons, g1, g2, ta, tb, tsect, hp_h, hp_lmin, hp_lmax,
                        hp_imin, hp_imax, fp, ip, x1, P1, C, L1):  # pragma: no cover - compiled
    """``x̄ = F(x, 0)``; Φ, Γ by the variational RK4; ``C = P Φᵀ``; ``P̄ = Φ C + Γ Q Γᵀ`` (symmetrised),
    its Cholesky factor."""
    n = x.shape[0]
    q = Qw.shape[0]
    qd = 3 + (1 if has_b else 0)
    y1, z = _rk4_stm(x, nd, has_b, nsub, h, ms, suns, moons, g1, g2, ta, tb, tsect, hp_h, hp_lmin, hp_lmax,
                     hp_imin, hp_imax, fp, ip)
    Phi = np.zeros((n, n))
    for i in range(n):
        Phi[i, i] = 1.0
    G = np.zeros((n, q))
    for i in range(n):
        x1[i] = x[i]
    for i in range(nd):
        x1[i] = y1[i]
        for j in range(nd):
            Phi[i, j] = z[i, j]
        for j in range(qd):
            G[i, j] = z[i, nd + j]
    for i in range(n_bias):
        G[i_bias + i, j_wbias + i] = 1.0
    for i in range(n_ext):
        x1[i_ext + i] = phi_ext * x[i_ext + i]
        Phi[i_ext + i, i_ext + i] = phi_ext
        G[i_ext + i, j_wext + i] = gam_ext
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += P[i, k] * Phi[j, k]
            C[i, j] = s
    GQ = np.empty((n, q))
    for i in range(n):
        for j in range(q):
            s = 0.0
            for k in range(q):
                s += G[i, k] * Qw[k, j]
            GQ[i, j] = s
    Pp = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += Phi[i, k] * C[k, j]
            s2 = 0.0
            for k in range(q):
                s2 += GQ[i, k] * G[j, k]
            Pp[i, j] = s + s2
    _symmetrise_into(Pp, P1)
    return _cholesky_lower(P1, L1)


# --------------------------------------------------------------------------------------------------
# per-prediction geometry by cadence
# --------------------------------------------------------------------------------------------------


#: Stage times a :class:`StageArrays` miss evaluates at most: the ``ahead`` predictions of a cadence up to
#: 2 min at 6 s steps; a long one-off interval (a hand-over from the acquisition fit, a gap) looks ahead by
#: fewer predictions, down to itself alone.
_STAGE_TIMES_AHEAD = 4096


class StageArrays:
    """Geometry at the RK4 stage times of predictions, in arrays, computed ``ahead`` predictions at a time.

    ``get(t0_s, t1_s)`` → ``(nsub, h, ms (K, 3, 3), suns (K, 3), moons (K, 3))`` with K = 2·nsub + 1
    the stage times ``t₀ + k h/2`` (:meth:`OrbitProcessModel.stage_environment`).  Keyed by the µs keys
    of ``(t₀, t₁)`` and nsub (an interval a rounding longer than a multiple of the step gets one sub-step
    more, so the same key with another nsub is another entry); a miss looks up the stage times of
    ``(t₀ + j Δt, t₁ + j Δt)``, j < ``ahead``, Δt = t₁ − t₀, with this nsub in one
    :meth:`EnvironmentCache.lookup` that evaluates only the stage times not cached yet (the values depend
    on the time alone, so they are the reference's); j stops earlier when the stage times would exceed
    :data:`_STAGE_TIMES_AHEAD`.  At most ``4·ahead`` predictions are kept, the oldest dropped first.
    """

    def __init__(self, process: OrbitProcessModel, ahead: int = 100) -> None:
        self.process = process
        self.ahead = max(1, int(ahead))
        self._d: dict[tuple[int, int, int], tuple[FloatArray, FloatArray, FloatArray]] = {}

    def get(self, t0_s: float, t1_s: float) -> tuple[int, float, FloatArray, FloatArray, FloatArray]:
        nsub, h = rk4_substeps(t0_s, t1_s, self.process.step_s)
        key = (EnvironmentCache.key(t0_s), EnvironmentCache.key(t1_s), nsub)
        hit = self._d.get(key)
        if hit is None:
            self._fill(t0_s, t1_s, nsub, h)
            hit = self._d[key]
        return nsub, h, hit[0], hit[1], hit[2]

    def _fill(self, t0: float, t1: float, nsub: int, h: float) -> None:
        span = t1 - t0
        K = 2 * nsub + 1
        ahead = max(1, min(self.ahead, _STAGE_TIMES_AHEAD // K))
        j = np.arange(ahead, dtype=np.float64)
        t0s = t0 + span * j
        t0s[0] = t0
        t1s = t0s + span
        t1s[0] = t1
        stages = t0s[:, None] + (0.5 * h) * np.arange(K, dtype=np.float64)[None, :]
        stages[:, -1] = t1s
        se = self.process.env_cache.lookup(stages.reshape(-1), fresh=False)
        ms = se.m_j2000_to_itrf.reshape(ahead, K, 3, 3)
        suns = se.sun_j2000_m.reshape(ahead, K, 3)
        moons = se.moon_j2000_m.reshape(ahead, K, 3)
        for i, (a, b) in enumerate(zip(t0s.tolist(), t1s.tolist(), strict=True)):
            self._d[(EnvironmentCache.key(a), EnvironmentCache.key(b), nsub)] = (
                np.ascontiguousarray(ms[i]), np.ascontiguousarray(suns[i]), np.ascontiguousarray(moons[i]))
        d = self._d
        while len(d) > 4 * self.ahead:  # the oldest first (insertion order)
            del d[next(iter(d))]


def _process_args(proc: OrbitProcessModel) -> tuple[Any, ...]:
    """The kernel arguments of the process model after the stage geometry (gravity, HP table, parameters)."""
    return (proc._g1, proc._g2, proc._ta, proc._tb, proc._ts, *proc._hp, proc._fp, proc._ip)


def _measurement_inputs(model: FieldMeasurementModel, t_s: float, gradient: bool) -> tuple[Any, ...] | None:
    """``(M, A, cb, cg, i_bias, n_bias_obs, i_ext, axis, q, vector, corrections)`` for the kernels (A the
    attitude body ← J2000, None without one; ``corrections`` the model's
    :class:`~hil.estimation.field_measurement.CorrectionTables` or None), or None when the model needs
    the reference (field-model corrections without compiled tables or with a Jacobian, no attitude
    bound where one is needed)."""
    tab = model._ctab
    if model._corrections and (tab is None or gradient):
        return None
    lay = model.layout
    if gradient:
        M, cb, cg = model.prepared(t_s)
    else:
        M, cb = model.prepared_field(t_s)
        cg = None
    if model._uses_attitude:
        A = model.attitude_matrix
        if A is None:
            return None
    else:
        A = None
    n_obs = lay.n_bias if (model._uses_bias or (model._vector and lay.n_bias > 0)) else 0
    axis = model._ext_axis
    i_ext = lay.external_start if axis is not None else -1
    return (M, A, cb, cg, lay.bias_start, n_obs, i_ext, _NO_AXIS if axis is None else axis, model._ext_q,
            bool(model._vector), tab)


#: Empty correction tables by model degree (the kernels' arguments when a model has no corrections).
_NO_CORRECTIONS: dict[int, CorrectionTables] = {}

_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def _body_from_itrf(A: FloatArray | None, M: FloatArray) -> FloatArray:
    """C = A Mᵀ (body ← ITRF) by :func:`_c_matrix_kernel`, or I₃ without an attitude."""
    if A is None:
        return _EYE3
    C = np.empty((3, 3))
    _c_matrix_kernel(A, M, C)
    return C


@njit(cache=True)
def _c_matrix_kernel(A, M, C):  # pragma: no cover - compiled
    """``C = A Mᵀ`` (3, 3)."""
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * M[j, 0] + A[i, 1] * M[j, 1] + A[i, 2] * M[j, 2]
_NO_AXIS = np.zeros(3)
_NO_AXIS.setflags(write=False)


class _CompiledProcess:
    """What the compiled predictions read from an :class:`OrbitProcessModel`, gathered once."""

    def __init__(self, proc: OrbitProcessModel) -> None:
        lay = proc.layout
        self.proc = proc
        self.stages = StageArrays(proc)
        self.args = _process_args(proc)
        self.nd = proc._nd
        self.has_b = lay.has_bstar
        self.i_bias, self.n_bias = lay.bias_start, lay.n_bias
        self.j_wb = lay.w_bstar if lay.w_bstar is not None else 0
        self.j_wbias = lay.w_bias_start
        self.i_ext, self.n_ext = lay.external_start, lay.n_external
        self.j_wext = lay.w_external.start
        self.i_cons, self.n_cons = lay.consider_start, lay.n_field
        self.rsw = proc.sigma_acc_rsw_m_s2 is not None
        self.rsw_var = (np.square(np.array(proc.sigma_acc_rsw_m_s2, dtype=np.float64)) if self.rsw
                        else np.zeros(3))
        self.sq_base = np.diag(np.sqrt(np.diagonal(proc._Q)))

    def external(self, t0: float, t1: float) -> tuple[float, float]:
        return self.proc.external_transition(t0, t1) if self.n_ext else (0.0, 0.0)


# --------------------------------------------------------------------------------------------------
# the filters
# --------------------------------------------------------------------------------------------------


def _kernel_factor(P: FloatArray, chol: FloatArray) -> FloatArray:
    """The compiled Cholesky factor of ``P`` when it succeeds, else ``chol`` (the reference's).

    A compiled filter's factor is then a function of P alone, whether P came from a step or from
    ``set_state`` (a resumed filter continues bit-identically)."""
    Lo = np.empty_like(chol)
    return Lo if _cholesky_lower(P, Lo) else chol


class CompiledUKF(UnscentedKalmanFilter):
    """:class:`~hil.estimation.ukf.UnscentedKalmanFilter` with the step in numba kernels (module docstring).

    Same constructor and behaviour; with other models than the orbit filter's own, or for what the
    kernels leave to the reference (module docstring), the reference methods run.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._cp = _CompiledProcess(self.process) if type(self.process) is OrbitProcessModel else None

    def set_state(self, state: FilterState) -> RepairRecord | None:
        rep = super().set_state(state)
        self._chol = _kernel_factor(self._P, self._chol)
        return rep

    # -------------------------------------------------------------- predict
    def predict(self, t1_s: float) -> PredictRecord | None:
        cp = self._cp
        if cp is None:
            return super().predict(t1_s)
        dt = self._check_predict_time(t1_s)
        if dt == 0.0:
            return None
        t0, t1 = self._t, float(t1_s)
        x = self._x
        n = x.shape[0]
        sq_in = cp.sq_base if cp.rsw else self._sqrt_q(np.asarray(self.process.process_noise_cov(t0, t1, x)))
        q = sq_in.shape[0]
        L = n + q
        wts = self.weights(L)
        nsub, h, ms, suns, moons = cp.stages.get(t0, t1)
        phi, gam = cp.external(t0, t1)
        X1 = np.empty((2 * L + 1, n))
        x1 = np.empty(n)
        P1 = np.empty((n, n))
        C = np.empty((n, n))
        chol = np.empty((n, n))
        sq = np.empty((q, q))
        args = (x, self._chol, sq_in, cp.rsw, cp.rsw_var, wts.gamma, float(wts.wm[0]), float(wts.wc[0]),
                wts.w, cp.nd, cp.has_b, cp.i_bias, cp.n_bias, cp.j_wb, cp.j_wbias, cp.i_ext, cp.n_ext,
                cp.j_wext, phi, gam, cp.i_cons, cp.n_cons, nsub, h, ms, suns, moons, *cp.args, X1, x1, P1, C,
                chol, sq)
        status = _ukf_predict_kernel(*args)
        if status == _Q_SINGULAR:
            return super().predict(t1_s)
        rep = None
        if status == _NOT_PD:  # the reference's checks and repair, from the kernel's P̄
            P1, chol_ref = try_cholesky(P1, "predict")
            if chol_ref is None:
                P1, chol, rep = self._repair_predicted(P1, X1[0] - x1, wts)
            else:
                chol = chol_ref
        rec = self._set_predicted(t1, x1, P1, chol, C, rep)
        self._pending = (X1, wts) if (self.sigma_update == "reuse" and rep is None) else None
        return rec

    # --------------------------------------------------------------- update
    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        inputs = (_measurement_inputs(model, t_s, False)
                  if self._pending is None and isinstance(model, FieldMeasurementModel) and model.m == m
                  else None)
        if inputs is None:
            return super()._measurement_moments(model, t_s, m)
        M, A, cb, _, i_bias, n_obs, i_ext, axis, qi, vector, tab = inputs
        if tab is None:
            tab = _NO_CORRECTIONS.get(model.igrf.nmax)
            if tab is None:
                tab = _NO_CORRECTIONS[model.igrf.nmax] = CorrectionTables(0, 0, None, model.igrf.nmax)
        Cm = _body_from_itrf(A, M)
        x = self._x
        n = x.shape[0]
        wts = self.weights(n)
        y_pred = np.empty(m)
        Pyy = np.empty((m, m))
        Pxy = np.empty((n, m))
        args = (x, self._chol, wts.gamma, float(wts.wm[0]), float(wts.wc[0]), wts.w, M, Cm, cb,
                model.igrf.nmax, i_bias, n_obs, i_ext, axis, qi, vector, tab.start, *tab.entries(),
                tab.cb_rot, tab.i_rot, y_pred, Pyy, Pxy)
        _ukf_update_kernel(*args)
        return y_pred, Pyy, Pxy, None, "redrawn"

    def _posterior(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray, H: FloatArray | None,
                   nu: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, RepairRecord | None]:
        n = self._x.shape[0]
        x1 = np.empty(n)
        P1 = np.empty((n, n))
        chol = np.empty((n, n))
        ok = _ukf_posterior_kernel(self._x, self._P, np.ascontiguousarray(K), S, Pxy, nu,
                                   self.consider is not None, x1, P1, chol)
        if ok:
            return x1, P1, chol, None
        P1, chol, rep = robust_cholesky(P1, "update", fallback_variances=np.diagonal(self._P))
        return x1, P1, chol, rep


class CompiledEKF(ExtendedKalmanFilter):
    """:class:`~hil.estimation.ekf.ExtendedKalmanFilter` with the step in numba kernels (module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._cp = _CompiledProcess(self.process) if type(self.process) is OrbitProcessModel else None

    def set_state(self, state: FilterState) -> RepairRecord | None:
        rep = super().set_state(state)
        self._chol = _kernel_factor(self._P, self._chol)
        return rep

    def predict(self, t1_s: float) -> PredictRecord | None:
        cp = self._cp
        if cp is None:
            return super().predict(t1_s)
        dt = self._check_predict_time(t1_s)
        if dt == 0.0:
            return None
        t0, t1 = self._t, float(t1_s)
        x = self._x
        n = x.shape[0]
        Q = np.asarray(self.process.process_noise_cov(t0, t1, x), dtype=float)
        nsub, h, ms, suns, moons = cp.stages.get(t0, t1)
        phi, gam = cp.external(t0, t1)
        x1 = np.empty(n)
        P1 = np.empty((n, n))
        C = np.empty((n, n))
        chol = np.empty((n, n))
        args = (x, self._P, Q, cp.nd, cp.has_b, cp.i_bias, cp.n_bias, cp.j_wbias, cp.i_ext, cp.n_ext,
                cp.j_wext, phi, gam, nsub, h, ms, suns, moons, *cp.args, x1, P1, C, chol)
        ok = _ekf_predict_kernel(*args)
        rep = None
        if not ok:
            P1, chol, rep = robust_cholesky(P1, "predict", fallback_variances=np.diagonal(self._P))
        return self._set_predicted(t1, x1, P1, chol, C, rep)

    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        inputs = (_measurement_inputs(model, t_s, True)
                  if isinstance(model, FieldMeasurementModel) and model.m == m else None)
        if inputs is None:
            return super()._measurement_moments(model, t_s, m)
        M, A, cb, cg, i_bias, n_obs, i_ext, axis, qi, vector, _ = inputs
        Cm = _body_from_itrf(A, M)
        n = self._x.shape[0]
        n_h = model.layout.n_bias if (model._uses_bias or vector) else 0
        y = np.empty(m)
        H = np.empty((m, n))
        Pyy = np.empty((m, m))
        PHt = np.empty((n, m))
        _ekf_measurement_kernel(self._x, self._P, M, Cm, cb, cg, model.igrf.nmax, i_bias, n_obs, n_h, i_ext,
                                axis, qi, vector, y, H, Pyy, PHt)
        return y, Pyy, PHt, H, "linearised"

    def _posterior(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray, H: FloatArray | None,
                   nu: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, RepairRecord | None]:
        if H is None or self.consider is not None:
            return super()._posterior(K, S, Pxy, Pyy, H, nu)
        n = self._x.shape[0]
        x1 = np.empty(n)
        P1 = np.empty((n, n))
        chol = np.empty((n, n))
        ok = _ekf_posterior_kernel(self._x, self._P, np.ascontiguousarray(K), S, Pyy, H, nu, x1, P1, chol)
        if ok:
            return x1, P1, chol, None
        P1, chol, rep = robust_cholesky(P1, "update", fallback_variances=np.diagonal(self._P))
        return x1, P1, chol, rep


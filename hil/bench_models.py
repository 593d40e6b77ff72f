"""Orbit and field models in pure numpy, one state per call: a FilterPy user's version of the filter's.

``hil bench`` runs FilterPy's ``UnscentedKalmanFilter`` twice: with the filter's own compiled models
called on one sigma point at a time, and with these — what a user of FilterPy writes after a
textbook, with ``fx(x, dt)`` and ``hx(x)`` taking one state.  They compute the filter's models
(:mod:`hil.estimation.orbit_process`, :mod:`hil.estimation.field_measurement`) with the same
formulas, so the two FilterPy runs give the same estimate up to rounding (``hil bench`` reports the
difference):

* gravity n×m (J2000 → ITRF by the environment's rotation at each RK4 stage): Cunningham's V/W
  recursion (Montenbruck & Gill 2000, §3.2.5) filled in Python loops, contracted with the model's
  acceleration coefficients in numpy;
* drag: WGS-84 geodetic height by Bowring's iteration, the Harris–Priester table (``np.searchsorted``,
  ``np.exp``), co-rotating atmosphere, the state's B* clipped to the model's bounds;
* RK4 in equal sub-steps ≤ the model's step, the noise held constant over the interval;
* field: IGRF solid harmonics to degree nmax + 1 in Python loops contracted with the synthesis
  coefficients of the sample's epoch, rotated to the body frame, plus bias and the ring-current
  term; the magnitude.

Third bodies and SRP (Case A only) are not included: the benchmark case is E.

The recursions repeat those of the filter's models (:mod:`hil.geomag.igrf`,
:mod:`hil.estimation.orbit_process`) on purpose: the peer is an independent, plain-Python
implementation, so the FilterPy pass with these models measures a FilterPy user's code and checks
ours against it, rather than calling our kernels.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.estimation.orbit_process import rk4_substeps
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M, OMEGA_EARTH_RAD_S, WGS84_A_M, WGS84_F
from hil.physics.frames import WGS84_B_M, WGS84_E2

__all__ = ["NumpyOrbitModels"]

FloatArray = NDArray[np.float64]


class NumpyOrbitModels:
    """``fx`` and ``hx`` of a :class:`~hil.estimation.setup.FilterBundle`'s case, pure numpy, one state."""

    def __init__(self, bundle: Any) -> None:
        proc = bundle.process
        if proc.force.third_body != "none" or proc.force.srp != "none":
            raise ValueError("the numpy models cover Cases B–E (no third bodies, no SRP)")
        lay = bundle.layout
        self.lay = lay
        self.proc = proc
        self.meas = bundle.measurement
        self.deg, self.order = int(proc.force.degree), int(proc.force.order)
        self.g1 = np.asarray(proc._g1)
        self.ta, self.tb, self.tsect = (np.asarray(a) for a in (proc._ta, proc._tb, proc._ts))
        grav = proc.force.gravity
        self.gm, self.radius = float(grav.gm_m3_s2), float(grav.radius_m)
        self.hp_h, self.hp_lmin, self.hp_lmax, self.hp_imin, self.hp_imax = (np.asarray(a) for a in proc._hp)
        lag = math.radians(proc.force.hp_lag_deg)
        self.coslag, self.sinlag = math.cos(lag), math.sin(lag)
        self.half_n = 0.5 * float(proc.force.hp_cos_exponent)
        self.drag = proc.force.drag == "harris_priester"
        self.blo, self.bhi = proc.bstar_bounds
        self.fixed_b = 0.0 if proc.force.fixed_bstar_m2_kg is None else float(proc.force.fixed_bstar_m2_kg)

    # ------------------------------------------------------------------ dynamics
    def _gravity_itrf(self, r: FloatArray) -> FloatArray:
        nmax, mmax = self.deg + 1, self.order + 1
        R = self.radius
        r2 = float(r @ r)
        rho = R / math.sqrt(r2)
        xt, yt, zt = r * R / r2
        V = np.zeros((nmax + 1, nmax + 1))
        W = np.zeros((nmax + 1, nmax + 1))
        for m in range(min(mmax, nmax) + 1):
            if m == 0:
                V[0, 0] = rho
            else:
                V[m, m] = self.tsect[m] * (xt * V[m - 1, m - 1] - yt * W[m - 1, m - 1])
                W[m, m] = self.tsect[m] * (xt * W[m - 1, m - 1] + yt * V[m - 1, m - 1])
            if m + 1 <= nmax:
                V[m + 1, m] = self.ta[m + 1, m] * zt * V[m, m]
                W[m + 1, m] = self.ta[m + 1, m] * zt * W[m, m]
            for n in range(m + 2, nmax + 1):
                V[n, m] = self.ta[n, m] * zt * V[n - 1, m] - self.tb[n, m] * rho * rho * V[n - 2, m]
                W[n, m] = self.ta[n, m] * zt * W[n - 1, m] - self.tb[n, m] * rho * rho * W[n - 2, m]
        g = self.g1[:, :, : nmax + 1, : nmax + 1]
        return self.gm / (R * R) * np.sum(g[:, 0] * V + g[:, 1] * W, axis=(1, 2))

    def _density(self, r_itrf: FloatArray, r: FloatArray, sun: FloatArray) -> float:
        x, y, z = r_itrf
        a, b, e2 = WGS84_A_M, WGS84_B_M, WGS84_E2
        ep2 = e2 / (1.0 - e2)
        p = math.hypot(x, y)
        beta = math.atan2(z, (1.0 - WGS84_F) * p)
        lat = beta
        for _ in range(2):
            lat = math.atan2(z + ep2 * b * math.sin(beta) ** 3, p - e2 * a * math.cos(beta) ** 3)
            beta = math.atan2((1.0 - WGS84_F) * math.sin(lat), math.cos(lat))
        h = p * math.cos(lat) + z * math.sin(lat) - a * math.sqrt(1.0 - e2 * math.sin(lat) ** 2)
        h = max(h, float(self.hp_h[0]))
        i = int(np.clip(np.searchsorted(self.hp_h, h, side="right") - 1, 0, self.hp_h.shape[0] - 2))
        dh = h - self.hp_h[i]
        rho_lo = np.exp(self.hp_lmin[i] - dh * self.hp_imin[i])
        rho_hi = np.exp(self.hp_lmax[i] - dh * self.hp_imax[i])
        s = sun / np.linalg.norm(sun)
        e_b = np.array([self.coslag * s[0] - self.sinlag * s[1], self.sinlag * s[0] + self.coslag * s[1],
                        s[2]])
        c2 = max(0.5 * (1.0 + float(r @ e_b) / np.linalg.norm(r)), 0.0)
        return float(rho_lo + (rho_hi - rho_lo) * c2**self.half_n)

    def _deriv(self, y: FloatArray, w: FloatArray, m: FloatArray, sun: FloatArray) -> FloatArray:
        r, v = y[0:3], y[3:6]
        r_itrf = m @ r
        acc = m.T @ self._gravity_itrf(r_itrf)
        if self.drag:
            bstar = float(np.clip(y[6], self.blo, self.bhi)) if self.lay.has_bstar else self.fixed_b
            vrel = v - np.cross([0.0, 0.0, OMEGA_EARTH_RAD_S], r)
            acc = acc - 0.5 * bstar * self._density(r_itrf, r, sun) * np.linalg.norm(vrel) * vrel
        out = np.zeros_like(y)
        out[0:3] = v
        out[3:6] = acc + w[0:3]
        if self.lay.has_bstar:
            out[6] = w[3]
        return out

    def fx(self, xa: FloatArray, dt: float, t0_s: float, t1_s: float) -> FloatArray:
        """One augmented sigma point ``[x; w]`` (n + q,) from ``t0_s`` to ``t1_s`` → ``[x₁; 0]``."""
        lay = self.lay
        n = lay.n
        x, w = xa[:n], xa[n:]
        nsub, h = rk4_substeps(t0_s, t1_s, self.proc.step_s)
        times = t0_s + 0.5 * h * np.arange(2 * nsub + 1)
        times[-1] = t1_s
        env = self.proc.env_cache.lookup(times)
        nd = 6 + int(lay.has_bstar)
        y = x[:nd].copy()
        for s in range(nsub):
            k = 2 * s
            k1 = self._deriv(y, w, env.m_j2000_to_itrf[k], env.sun_j2000_m[k])
            k2 = self._deriv(y + 0.5 * h * k1, w, env.m_j2000_to_itrf[k + 1], env.sun_j2000_m[k + 1])
            k3 = self._deriv(y + 0.5 * h * k2, w, env.m_j2000_to_itrf[k + 1], env.sun_j2000_m[k + 1])
            k4 = self._deriv(y + h * k3, w, env.m_j2000_to_itrf[k + 2], env.sun_j2000_m[k + 2])
            y = y + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out = np.zeros_like(xa)
        out[:nd] = y
        out[lay.bias] = x[lay.bias] + w[lay.w_bias]
        if lay.n_external:
            phi, gam = self.proc.external_transition(t0_s, t1_s)
            out[lay.external] = phi * x[lay.external] + gam * w[lay.w_external]
        return out

    # ------------------------------------------------------------------ field
    def _field_itrf(self, r: FloatArray, cb: FloatArray) -> FloatArray:
        nmax = self.meas.igrf.nmax + 1
        X, Y, Z = r / IGRF_REFERENCE_RADIUS_M
        inv_r2 = 1.0 / (X * X + Y * Y + Z * Z)
        V = np.zeros((nmax + 1, nmax + 1))
        W = np.zeros((nmax + 1, nmax + 1))
        V[0, 0] = math.sqrt(inv_r2)
        for m in range(nmax + 1):
            if m > 0:
                k = (2.0 * m - 1.0) * inv_r2
                V[m, m] = k * (X * V[m - 1, m - 1] - Y * W[m - 1, m - 1])
                W[m, m] = k * (X * W[m - 1, m - 1] + Y * V[m - 1, m - 1])
            if m + 1 <= nmax:
                k = (2.0 * m + 1.0) * Z * inv_r2
                V[m + 1, m] = k * V[m, m]
                W[m + 1, m] = k * W[m, m]
            for n in range(m + 2, nmax + 1):
                k1 = (2.0 * n - 1.0) * Z * inv_r2 / (n - m)
                k2 = (n + m - 1.0) * inv_r2 / (n - m)
                V[n, m] = k1 * V[n - 1, m] - k2 * V[n - 2, m]
                W[n, m] = k1 * W[n - 1, m] - k2 * W[n - 2, m]
        c = cb[:, :, : nmax + 1, : nmax + 1]
        return np.sum(c[:, 0] * V + c[:, 1] * W, axis=(1, 2))

    def hx(self, xa: FloatArray, A: FloatArray | None, t_s: float) -> FloatArray:
        """|B| (1,) nT at one augmented sigma point; ``A`` body ← J2000 (None: scalar model)."""
        lay, meas = self.lay, self.meas
        x = xa[: lay.n]
        M, cb = meas.prepared_field(t_s)
        C = np.eye(3) if A is None else A @ M.T
        r_itrf = M @ x[0:3]
        u = C @ self._field_itrf(r_itrf, cb)
        if meas._uses_bias:
            u[: lay.n_bias] += x[lay.bias]
        if meas._ext_axis is not None:
            d = meas._ext_axis
            rn = np.linalg.norm(r_itrf)
            rh = r_itrf / rn
            e = -d + meas._ext_q * (IGRF_REFERENCE_RADIUS_M / rn) ** 3 * (3.0 * float(rh @ d) * rh - d)
            u = u + x[lay.external][0] * (C @ e)
        return np.array([np.linalg.norm(u)])

"""The orbit process model of the filters: paper eqs. (1)–(3) with RK4, its STM, and the noise model.

Dynamics (J2000, state and noise layout of :mod:`hil.estimation.state_layout`)::

    ṙ = v
    v̇ = a_geo(n×m, JGM3) + a_drag(HP, B*) [+ a_SRP + a_sun/moon, Case A] + w_acc        (eq. 2)
    Ḃ* = w_bstar                                                                    (eq. 3)
    b₁ = b₀ + w_bias                                                        (bias random walk)
    e₁ = φ e₀ + √(1 − φ²) w_ext,  φ = exp(−Δt/τ)          (ring current, first-order Gauss–Markov)

evaluated by one fused numba kernel per call for *all* sigma points (N = 2L + 1): classical RK4 in
``ceil(|t₁ − t₀| / step_s)`` equal sub-steps (the rule of :func:`hil.physics.integrators.rk4_propagate`).
The accelerations are those of :func:`hil.physics.forces.acceleration_j2000_m_s2` for the same
:class:`~hil.physics.forces.ForceModel` (the same kernels: Cunningham gravity of
:mod:`hil.physics.gravity`, WGS-84 geodetic height by Bowring's iteration, the modified
Harris–Priester density, co-rotating drag, Battin's third-body form, cannonball SRP without shadow);
``tests/test_orbit_models.py`` checks the two agree to rounding.

Noise model — the discrete interpretation (one draw per prediction ``t₀ → t₁``, Δt = t₁ − t₀):

* ``w_acc`` (m/s², J2000) is a **constant acceleration over [t₀, t₁]** added to the force sum, with
  covariance σ_acc² I₃ per interval (a piecewise-constant white sequence, not a continuous white noise:
  its effect is ≈ ½Δt² w on r and Δt w on v, so the effective strength follows the sampling interval,
  as in the paper's tuning at fixed 10–40 s intervals).  With ``sigma_acc_rsw_m_s2 = (σ_R, σ_S, σ_W)``
  its covariance is instead diagonal in the RSW frame of the mean state x̄ at t₀ (radial, along-track,
  cross-track; :func:`hil.physics.orbits.rsw_matrix`): ``Mᵀ diag(σ_R², σ_S², σ_W²) M`` in J2000, so a
  filter can say that the unmodelled acceleration differs per axis of the orbit (the along-track one,
  which drives the semi-major axis, is much smaller after averaging over a revolution than the radial
  and cross-track ones: ``tests/test_paper_tuning.py``).  Isotropic σ gives the same Q in either form;
* ``w_bstar`` (m²/(kg·s)) is a **constant B* rate** over the interval: B*(τ) = B*₀ + w_bstar (τ − t₀),
  B*₁ = B*₀ + w_bstar Δt, variance σ_Ḃ*² Δt² per interval (paper: σ_w4 = 0.04 m²/kg per orbital period,
  ≈ 1e-5 m²/(kg·s));
* ``w_bias`` (nT, body frame) is the **bias increment per prediction**, variance σ_bias² (paper: 0.1 nT);
* ``w_ext`` (nT) drives the ring-current amplitude e (:mod:`hil.geomag.external`), variance σ_e²: the
  exact discretisation of a first-order Gauss–Markov process of stationary σ_e and correlation time τ
  (``external_sigma_nT``, ``external_tau_s``), so e stays N(0, σ_e²) over any sampling.

:meth:`OrbitProcessModel.process_noise_cov` is therefore ``diag(σ_acc² I₃, σ_Ḃ*², σ_bias² I, σ_e²)``
(its first block rotated as above in the RSW form) independent of Δt, and the EKF's ``Γ Q Γᵀ`` uses
the Γ = ∂x₁/∂w of *this* w, so UKF and EKF share one tuning.  (A gap in the data gives one draw for the
whole gap: the acceleration noise then acts over the longer Δt, the bias walk gets a single increment.)

B* bounds: the B* *state* is never altered here; the force evaluation uses ``clip(B*, lo, hi)``
(``bstar_bounds``), so a sigma point with a negative B* feels no "anti-drag", and ∂a/∂B* = 0 outside
the bounds.  Keeping the posterior mean inside the bounds is the filter's ``state_constraint``
(:func:`hil.estimation.setup.build_filter`).

STM for the EKF (:meth:`OrbitProcessModel.propagate_with_stm`): the variational equations
``Ż = A Z + [0 | B]``, ``Z = [Φ | S]``, ``Z(t₀) = [I | 0]``, with A = ∂f/∂x and B = ∂f/∂w, are
integrated by the *same* RK4 stages alongside the state, A evaluated at each stage's state.  For an
explicit Runge–Kutta method this is exactly the derivative of the discrete RK4 map (internal
differentiation: discretisation and differentiation commute), so Φ and Γ are the Jacobians of
:meth:`propagate` itself, not of the continuous flow, up to rounding.  A is analytic:

* gravity: ∂a/∂r = Mᵀ G M, G the harmonic-series gradient of
  :func:`hil.physics.gravity.acceleration_gradient_point` (M = J2000→ITRF at the stage time);
* drag, a = −½ B* ρ |w| w with w = v − ω×r:
  ∂a/∂v = −½ B* ρ (|w| I + w wᵀ/|w|),  ∂a/∂r = (∂a/∂v)(−[ω×]) − ½ B* |w| w (∂ρ/∂r)ᵀ,
  ∂a/∂B* = −½ ρ |w| w (0 when B* is clipped);
* Harris–Priester, ρ = ρ_m(h) + (ρ_M(h) − ρ_m(h)) c^{n/2}, c = ½(1 + r̂·ê_b): within a table interval
  ρ_m, ρ_M are exponentials, so dρ_m/dh = −ρ_m/H_m,i and dρ_M/dh = −ρ_M/H_M,i *exactly* (the kernel
  differentiated, one-sided at a node); ∂h/∂r_ITRF is the ellipsoid's unit normal
  (cos φ cos λ, cos φ sin λ, sin φ) at the geodetic latitude (h is the distance along it), rotated by
  M; ∂c/∂r = ½ (ê_b − (r̂·ê_b) r̂)/|r|;
* third bodies: ∂a/∂r = −GM (I − 3 d̂ d̂ᵀ)/|d|³, d = r_body − r; SRP: P C_R (A/m) AU² (I − 3 ê êᵀ)/|e|³,
  e = r − r_sun;
* B = ∂f/∂w: I₃ in the v̇ rows for w_acc, 1 in the Ḃ* row for w_bstar; the bias rows of Φ and Γ are I.

Environment cache (:class:`EnvironmentCache`): the J2000→ITRF matrix and Sun/Moon at a stage time
are the same for every sigma point; a scalar :meth:`Environment.at` costs ~100 µs, a vectorised one
~4 µs per time.  On a miss the cache evaluates the requested stage times *and* the same pattern
shifted by 1 … K−1 further intervals (the filter's next predictions at a regular cadence) in one
vectorised call, and keeps the values keyed by the time in integer microseconds.  Values are exactly
those of :meth:`Environment.at`; a wrong guess only costs the unused evaluations.

References: Montenbruck & Gill, *Satellite Orbits* (2000) §3.2–3.5, §7.2 (variational equations);
Hairer, Nørsett & Wanner (1993) §II.1; Roh, Park & Choi (2007) §II.A.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from hil.errors import ConfigError, EstimationError
from hil.estimation.state_layout import StateLayout
from hil.physics.atmosphere import load_harris_priester_table
from hil.physics.constants import (
    AU_M,
    GM_MOON_M3_S2,
    GM_SUN_M3_S2,
    OMEGA_EARTH_RAD_S,
    SOLAR_PRESSURE_1AU_N_M2,
    WGS84_A_M,
    WGS84_F,
)
from hil.physics.forces import Environment, ForceModel
from hil.physics.frames import WGS84_B_M, WGS84_E2
from hil.physics.gravity import (
    acceleration_gradient_point,
    acceleration_point,
    derivative_coefficients,
    recursion_tables,
)
from hil.physics.orbits import rsw_matrix
from hil.physics.time import Time

__all__ = [
    "DEFAULT_STEP_S",
    "EnvironmentCache",
    "OrbitProcessModel",
    "StageEnvironment",
    "rk4_substeps",
]

FloatArray = NDArray[np.float64]

#: Default RK4 step of the filter, s (scenario ``filter.integrator_step_s``).
DEFAULT_STEP_S = 6.0
#: Bowring iterations of the kernel's geodetic height (see :func:`_geodetic_point`).
_BOWRING_ITERATIONS = 2
#: Key resolution of the environment cache: times are keyed in integer microseconds.
_KEY_PER_S = 1e6

# float parameter vector of the kernels
_F_GM, _F_RADIUS, _F_OMEGA, _F_COSLAG, _F_SINLAG, _F_COSEXP, _F_GMSUN, _F_GMMOON, _F_SRPK = range(9)
_F_BFIXED, _F_BLO, _F_BHI = 9, 10, 11
_NF = 12
# integer parameter vector
_I_DEG, _I_ORD, _I_DRAG, _I_THIRD, _I_SRP, _I_BSTATE = range(6)
_NI = 6


def rk4_substeps(t0_s: float, t1_s: float, step_s: float) -> tuple[int, float]:
    """``(n_sub, h)``: ``ceil(|t₁ − t₀| / step_s)`` equal sub-steps h = (t₁ − t₀)/n_sub; (0, 0.0) if equal.

    The rule of :func:`hil.physics.integrators.rk4_propagate` (with its 1e-12 guard, so 12 s at 6 s is 2).
    """
    span = float(t1_s) - float(t0_s)
    if span == 0.0:
        return 0, 0.0
    n = max(1, math.ceil(abs(span) / step_s - 1e-12))
    return n, span / n


# --------------------------------------------------------------------------------------------------
# environment cache
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StageEnvironment:
    """Geometry at K instants: ``m_j2000_to_itrf`` (K, 3, 3), ``sun_j2000_m``/``moon_j2000_m`` (K, 3) m,
    ``decimal_year`` (K,) UTC decimal year (the IGRF time argument)."""

    m_j2000_to_itrf: FloatArray
    sun_j2000_m: FloatArray
    moon_j2000_m: FloatArray
    decimal_year: FloatArray


class EnvironmentCache:
    """Exact :meth:`Environment.at` values at requested times, computed in vectorised chunks.

    ``lookup(t_s, period_s)``: the geometry at ``t_s`` (K,) seconds after the environment's epoch.
    Missing times are computed together with ``t_s + j·period_s`` for j = 1 … ``chunk_intervals`` − 1
    (the same pattern one, two, … intervals later), in one call of ``Environment.at`` on the array.
    Entries are keyed by ``round(t · 1e6)`` (µs); the oldest chunks are dropped beyond
    ``max_entries``.  One cache can serve the process and the measurement models of one filter
    (they then share the stage time that is also the sample time).  State is per instance only.
    """

    def __init__(self, env: Environment, chunk_intervals: int = 100, max_entries: int = 50_000) -> None:
        if chunk_intervals < 1 or max_entries < 1:
            raise ConfigError("EnvironmentCache: chunk_intervals and max_entries must be ≥ 1")
        self.env = env
        self.chunk_intervals = int(chunk_intervals)
        self.max_entries = int(max_entries)
        self._index: dict[int, tuple[int, int]] = {}
        self._chunks: dict[int, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        self._order: deque[tuple[int, list[int]]] = deque()
        self._next_id = 0
        self.n_evaluated = 0  #: times evaluated so far (for diagnostics)

    @property
    def epoch(self) -> Time:
        """The environment's epoch (:class:`~hil.physics.time.Time`)."""
        return self.env.epoch

    @staticmethod
    def key(t_s: float) -> int:
        """Integer-microsecond key of a time."""
        return int(round(float(t_s) * _KEY_PER_S))

    @staticmethod
    def keys(t_s: FloatArray) -> NDArray[np.int64]:
        """:meth:`key` of every time of a (K,) array (``rint`` rounds half to even, as ``round``)."""
        return np.rint(np.asarray(t_s, dtype=np.float64) * _KEY_PER_S).astype(np.int64)

    def _compute(self, required: FloatArray, extra: FloatArray, *, fresh: bool = True) -> None:
        """Evaluate the absent ones of ``extra`` and the times of ``required``: all of them into the new
        chunk (``fresh``, so that a lookup of ``required`` finds them in one chunk) or only the absent
        ones.  The chunk's rows follow the first occurrence of each key, ``required`` first."""
        kr = self.keys(required)
        allk = np.concatenate([kr, self.keys(extra)]) if extra.shape[0] else kr
        _, first = np.unique(allk, return_index=True)
        first.sort()
        index = self._index
        n_req = kr.shape[0] if fresh else 0
        ks = [k for i, k in zip(first.tolist(), allk[first].tolist(), strict=True)
              if i < n_req or k not in index]
        if not ks:
            return
        # Evaluate at the key's own time (not the first caller's float): the geometry then depends on
        # the time alone, never on the history of requests, so a resumed run is bit-identical.
        tt = np.array(ks, dtype=np.float64) / _KEY_PER_S
        st = self.env.at(tt)
        dy = np.asarray(self.env.epoch.plus_seconds(tt).decimal_year_utc, dtype=np.float64).reshape(-1)
        cid = self._next_id
        self._next_id += 1
        m = np.ascontiguousarray(np.asarray(st.m_j2000_to_itrf).reshape(-1, 3, 3))
        sun = np.ascontiguousarray(np.asarray(st.sun_j2000_m).reshape(-1, 3))
        moon = np.ascontiguousarray(np.asarray(st.moon_j2000_m).reshape(-1, 3))
        self._chunks[cid] = (m, sun, moon, dy)
        for row, k in enumerate(ks):
            index[k] = (cid, row)
        self._order.append((cid, ks))
        self.n_evaluated += len(ks)
        while len(index) > self.max_entries and len(self._order) > 1:
            old, old_keys = self._order.popleft()
            for k in old_keys:
                if index.get(k, (-1, -1))[0] == old:
                    del index[k]
            del self._chunks[old]

    def lookup(self, t_s: ArrayLike, period_s: float | None = None, *,
               fresh: bool = True) -> StageEnvironment:
        """Geometry at the times ``t_s`` (scalar or (K,)); see the class docstring for ``period_s``.

        ``fresh``: on a miss evaluate every requested time again into one new chunk (then the fast path
        below serves the next lookups of the same times); ``False``: evaluate only the absent times (for
        requests that overlap earlier ones a lot, e.g. the RK4 stage times of successive predictions).
        Fast path (every time cached in one chunk): one fancy-indexed copy per array instead of a Python
        loop; the values are the same copies either way.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64)).reshape(-1)
        tl = t.tolist()
        if not all(map(math.isfinite, tl)):
            raise EstimationError(f"environment requested at non-finite times {t!r}")
        index = self._index
        keys = [int(round(x * _KEY_PER_S)) for x in tl]  # = self.key(x), inlined
        try:
            locs = [index[k] for k in keys]
        except KeyError:
            n_shift = min(self.chunk_intervals, max(1, self.max_entries // (2 * t.shape[0])))
            if period_s is not None and period_s != 0.0 and n_shift > 1:
                shifts = np.arange(1, n_shift, dtype=np.float64) * float(period_s)
                self._compute(t, (t[None, :] + shifts[:, None]).reshape(-1), fresh=fresh)
            else:
                self._compute(t, t[:0], fresh=fresh)
            try:
                locs = [index[k] for k in keys]
            except KeyError:  # not fresh: a cached time's chunk was dropped to make room for the new one
                self._compute(t, t[:0])
                locs = [index[k] for k in keys]
        cid0 = locs[0][0] if locs else -1
        if locs and all(loc[0] == cid0 for loc in locs):
            cm, cs, cmo, cd = self._chunks[cid0]
            rows = [loc[1] for loc in locs]
            return StageEnvironment(cm[rows], cs[rows], cmo[rows], cd[rows])
        K = t.shape[0]
        m = np.empty((K, 3, 3))
        sun = np.empty((K, 3))
        moon = np.empty((K, 3))
        dy = np.empty(K)
        cids = np.fromiter((loc[0] for loc in locs), dtype=np.int64, count=K)
        rows_all = np.fromiter((loc[1] for loc in locs), dtype=np.int64, count=K)
        for cid in np.unique(cids).tolist():
            sel = np.flatnonzero(cids == cid)
            r = rows_all[sel]
            cm, cs, cmo, cd = self._chunks[cid]
            m[sel] = cm[r]
            sun[sel] = cs[r]
            moon[sel] = cmo[r]
            dy[sel] = cd[r]
        return StageEnvironment(m, sun, moon, dy)


# --------------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _geodetic_point(x: float, y: float, z: float) -> tuple[float, float, float]:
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
    for _ in range(_BOWRING_ITERATIONS):
        sb = math.sin(beta)
        cb = math.cos(beta)
        lat = math.atan2(z + ep2 * b * sb**3, p - e2 * a * cb**3)
        beta = math.atan2((1.0 - WGS84_F) * math.sin(lat), math.cos(lat))
    sl = math.sin(lat)
    h = p * math.cos(lat) + z * sl - a * math.sqrt(1.0 - e2 * sl * sl)
    return lat, lon, h


@njit(cache=True, inline="always")
def _accel_point(r, v, bstar, mk, sunk, moonk, g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h, hp_lmin, hp_lmax,
                 hp_imin, hp_imax, fp, ip, want_grad, tmp3, a_out, gr_out, gv_out,
                 gb_out):  # pragma: no cover
    """Acceleration (3,) m/s² in J2000 at one state and one stage; with ``want_grad`` also
    ∂a/∂r (3, 3), ∂a/∂v (3, 3) and ∂a/∂B* (3,) (see the module docstring for the equations).

    ``bstar`` is the state's B* (clipped here) or ignored when ip[_I_BSTATE] == 0 (fixed B*).
    ``tmp3`` (≥ 4, 3) scratch; outputs overwritten.
    """
    deg = ip[_I_DEG]
    order = ip[_I_ORD]
    # ---- gravity in ITRF, rotated
    ri = tmp3[0]
    ai = tmp3[1]
    for i in range(3):
        ri[i] = mk[i, 0] * r[0] + mk[i, 1] * r[1] + mk[i, 2] * r[2]
    if want_grad:
        gi = np.empty((3, 3))
        acceleration_gradient_point(ri, fp[_F_GM], fp[_F_RADIUS], g1, g2, deg, order, ta, tb, tsect, vbuf,
                                    wbuf, ai, gi)
        # gr = Mᵀ G M
        gm_ = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                gm_[i, j] = gi[i, 0] * mk[0, j] + gi[i, 1] * mk[1, j] + gi[i, 2] * mk[2, j]
        for i in range(3):
            for j in range(3):
                gr_out[i, j] = mk[0, i] * gm_[0, j] + mk[1, i] * gm_[1, j] + mk[2, i] * gm_[2, j]
                gv_out[i, j] = 0.0
            gb_out[i] = 0.0
    else:
        acceleration_point(ri, fp[_F_GM], fp[_F_RADIUS], g1, deg, order, ta, tb, tsect, vbuf, wbuf, ai)
    for i in range(3):
        a_out[i] = mk[0, i] * ai[0] + mk[1, i] * ai[1] + mk[2, i] * ai[2]
    # ---- drag (Harris–Priester, co-rotating atmosphere)
    if ip[_I_DRAG] != 0:
        dflag = 1.0
        if ip[_I_BSTATE] != 0:
            b = bstar
            if b < fp[_F_BLO]:
                b = fp[_F_BLO]
                dflag = 0.0
            elif b > fp[_F_BHI]:
                b = fp[_F_BHI]
                dflag = 0.0
        else:
            b = fp[_F_BFIXED]
            dflag = 0.0
        lat, lon, h = _geodetic_point(ri[0], ri[1], ri[2])
        sx, sy, sz = sunk[0], sunk[1], sunk[2]
        sn = math.sqrt(sx * sx + sy * sy + sz * sz)
        ex = (fp[_F_COSLAG] * sx - fp[_F_SINLAG] * sy) / sn
        ey = (fp[_F_SINLAG] * sx + fp[_F_COSLAG] * sy) / sn
        ez = sz / sn
        hc = h
        dh_on = 1.0
        if hc < hp_h[0]:
            # Below the table (100 km): hold the 100 km density.  Only a far-flung sigma point gets
            # here (e.g. during acquisition from 1000 km); extrapolating to sea level (~1.6 kg/m³)
            # would give it drag of ~1e5 m/s² and blow the whole sigma-point set up.
            hc = hp_h[0]
            dh_on = 0.0
        k_last = hp_h.shape[0] - 2
        idx = int(np.searchsorted(hp_h, hc, side="right")) - 1
        if idx < 0:
            idx = 0
        elif idx > k_last:
            idx = k_last
        dh = hc - hp_h[idx]
        rho_lo = math.exp(hp_lmin[idx] - dh * hp_imin[idx])
        rho_hi = math.exp(hp_lmax[idx] - dh * hp_imax[idx])
        rx, ry, rz = r[0], r[1], r[2]
        rn = math.sqrt(rx * rx + ry * ry + rz * rz)
        cosang = (rx * ex + ry * ey + rz * ez) / rn
        c2 = 0.5 * (1.0 + cosang)
        c_on = 1.0
        if c2 < 0.0:
            c2 = 0.0
            c_on = 0.0
        half_n = 0.5 * fp[_F_COSEXP]
        cpow = c2**half_n
        rho = rho_lo + (rho_hi - rho_lo) * cpow
        om = fp[_F_OMEGA]
        wx = v[0] + om * r[1]
        wy = v[1] - om * r[0]
        wz = v[2]
        speed = math.sqrt(wx * wx + wy * wy + wz * wz)
        c = -0.5 * b * rho * speed
        a_out[0] += c * wx
        a_out[1] += c * wy
        a_out[2] += c * wz
        if want_grad:
            # ∂ρ/∂r (J2000)
            drho_dh = dh_on * (-rho_lo * hp_imin[idx] * (1.0 - cpow) - rho_hi * hp_imax[idx] * cpow)
            cl = math.cos(lat)
            nx, ny, nz = cl * math.cos(lon), cl * math.sin(lon), math.sin(lat)
            dcp = 0.0
            if c2 > 0.0:
                dcp = c_on * half_n * c2 ** (half_n - 1.0) * (rho_hi - rho_lo)
            drho = tmp3[2]
            ux, uy, uz = rx / rn, ry / rn, rz / rn
            ev = (ex, ey, ez)
            uv = (ux, uy, uz)
            for j in range(3):
                dhdr = nx * mk[0, j] + ny * mk[1, j] + nz * mk[2, j]
                dcdr = 0.5 * (ev[j] - cosang * uv[j]) / rn
                drho[j] = drho_dh * dhdr + dcp * dcdr
            wv = (wx, wy, wz)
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
    # ---- third bodies (Battin's form, as hil.physics.ephemeris.third_body_kernel)
    if ip[_I_THIRD] != 0:
        for body in range(2):
            s = sunk if body == 0 else moonk
            gmb = fp[_F_GMSUN] if body == 0 else fp[_F_GMMOON]
            sx, sy, sz = s[0], s[1], s[2]
            ss = sx * sx + sy * sy + sz * sz
            rx, ry, rz = r[0], r[1], r[2]
            dx, dy, dz = sx - rx, sy - ry, sz - rz
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            q = (rx * (rx - 2.0 * sx) + ry * (ry - 2.0 * sy) + rz * (rz - 2.0 * sz)) / ss
            fq = q * (3.0 + 3.0 * q + q * q) / (1.0 + (1.0 + q) ** 1.5)
            cc = -gmb / (d * d * d)
            a_out[0] += cc * (rx + fq * sx)
            a_out[1] += cc * (ry + fq * sy)
            a_out[2] += cc * (rz + fq * sz)
            if want_grad:
                dv = (dx / d, dy / d, dz / d)
                for i in range(3):
                    for j in range(3):
                        gr_out[i, j] += cc * ((1.0 if i == j else 0.0) - 3.0 * dv[i] * dv[j])
    # ---- SRP, cannonball, no shadow (Case A's constant SRP)
    if ip[_I_SRP] != 0:
        ex2, ey2, ez2 = r[0] - sunk[0], r[1] - sunk[1], r[2] - sunk[2]
        d2 = ex2 * ex2 + ey2 * ey2 + ez2 * ez2
        d = math.sqrt(d2)
        cs = fp[_F_SRPK] / d2 / d
        a_out[0] += cs * ex2
        a_out[1] += cs * ey2
        a_out[2] += cs * ez2
        if want_grad:
            ev2 = (ex2 / d, ey2 / d, ez2 / d)
            for i in range(3):
                for j in range(3):
                    gr_out[i, j] += cs * ((1.0 if i == j else 0.0) - 3.0 * ev2[i] * ev2[j])


@njit(cache=True, inline="always")
def _deriv(y, wacc, wbd, st, ms, suns, moons, g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h, hp_lmin, hp_lmax,
           hp_imin, hp_imax, fp, ip, has_b, tmp3, a, dy):  # pragma: no cover
    """ẏ of the dynamic state y = [r, v, (B*)] at stage index ``st`` with constant noise (w_acc, w_bstar)."""
    bst = y[6] if has_b else 0.0
    _accel_point(y[0:3], y[3:6], bst, ms[st], suns[st], moons[st], g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h,
                 hp_lmin, hp_lmax, hp_imin, hp_imax, fp, ip, False, tmp3, a, tmp3, tmp3, a)
    for i in range(3):
        dy[i] = y[3 + i]
        dy[3 + i] = a[i] + wacc[i]
    if has_b:
        dy[6] = wbd


@njit(cache=True)
def _rk4_batch(x, w, nd, has_b, i_bias, n_bias, j_wb, j_wbias, nsub, h, ms, suns, moons, g1, g2, ta, tb,
               tsect, hp_h, hp_lmin, hp_lmax, hp_imin, hp_imax, fp, ip):  # pragma: no cover
    """RK4 of every row of ``x`` (N, n) with its noise ``w`` (N, q) over ``nsub`` steps of ``h``.

    ``ms, suns, moons`` hold the geometry at the 2·nsub + 1 stage times t₀ + k h/2.
    """
    N = x.shape[0]
    out = np.empty_like(x)
    deg = ip[_I_DEG]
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
            for k in range(4):  # one call site: _deriv is inlined once
                if k == 0:
                    yt[:] = y
                    sti = st
                else:
                    f = 0.5 * h if k < 3 else h
                    for i in range(nd):
                        yt[i] = y[i] + f * ks[k - 1, i]
                    sti = st + 1 if k < 3 else st + 2
                _deriv(yt, wacc, wbd, sti, ms, suns, moons, g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h, hp_lmin,
                       hp_lmax, hp_imin, hp_imax, fp, ip, has_b, tmp3, a, ks[k])
            for i in range(nd):
                y[i] = y[i] + (h / 6.0) * (ks[0, i] + 2.0 * ks[1, i] + 2.0 * ks[2, i] + ks[3, i])
        for i in range(nd):
            out[p, i] = y[i]
        for i in range(n_bias):
            out[p, i_bias + i] = x[p, i_bias + i] + w[p, j_wbias + i]
    return out


@njit(cache=True)
def _deriv_var(y, z, st, ms, suns, moons, g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h, hp_lmin, hp_lmax, hp_imin,
               hp_imax, fp, ip, has_b, tmp3, a, gr, gv, gb, dy, dz):  # pragma: no cover
    """ẏ (w = 0) and Ż = A Z + [0 | B] for Z = [Φ | S] (nd, nd + qd) at stage index ``st``."""
    nd = y.shape[0]
    bst = y[6] if has_b else 0.0
    _accel_point(y[0:3], y[3:6], bst, ms[st], suns[st], moons[st], g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h,
                 hp_lmin, hp_lmax, hp_imin, hp_imax, fp, ip, True, tmp3, a, gr, gv, gb)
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


@njit(cache=True)
def _rk4_stm(x0, nd, has_b, nsub, h, ms, suns, moons, g1, g2, ta, tb, tsect, hp_h, hp_lmin, hp_lmax, hp_imin,
             hp_imax, fp, ip):  # pragma: no cover
    """RK4 of the dynamic state y (nd,) with its variational equations; returns (y₁, Z₁ = [Φ | S])."""
    qd = 3 + (1 if has_b else 0)
    deg = ip[_I_DEG]
    vbuf = np.zeros((deg + 3, deg + 3))
    wbuf = np.zeros((deg + 3, deg + 3))
    tmp3 = np.zeros((4, 3))
    a = np.zeros(3)
    gr = np.zeros((3, 3))
    gv = np.zeros((3, 3))
    gb = np.zeros(3)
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
            _deriv_var(yt, zt, sti, ms, suns, moons, g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h, hp_lmin,
                       hp_lmax, hp_imin, hp_imax, fp, ip, has_b, tmp3, a, gr, gv, gb, ky[k], kz[k])
        for i in range(nd):
            y[i] = y[i] + (h / 6.0) * (ky[0, i] + 2.0 * ky[1, i] + 2.0 * ky[2, i] + ky[3, i])
            for c in range(nd + qd):
                z[i, c] = z[i, c] + (h / 6.0) * (kz[0, i, c] + 2.0 * kz[1, i, c] + 2.0 * kz[2, i, c]
                                                 + kz[3, i, c])
    return y, z


@njit(cache=True)
def _deriv_and_jacobian(x, nd, has_b, ms, suns, moons, g1, g2, ta, tb, tsect, hp_h, hp_lmin, hp_lmax, hp_imin,
                        hp_imax, fp, ip):  # pragma: no cover
    """f(y) (nd,) and A = ∂f/∂y (nd, nd) at stage 0 of ``ms`` (w = 0); for tests and diagnostics."""
    deg = ip[_I_DEG]
    vbuf = np.zeros((deg + 3, deg + 3))
    wbuf = np.zeros((deg + 3, deg + 3))
    tmp3 = np.zeros((4, 3))
    a = np.zeros(3)
    gr = np.zeros((3, 3))
    gv = np.zeros((3, 3))
    gb = np.zeros(3)
    y = x[:nd].copy()
    z = np.zeros((nd, nd + 3 + (1 if has_b else 0)))
    for i in range(nd):
        z[i, i] = 1.0
    dy = np.empty(nd)
    dz = np.empty_like(z)
    _deriv_var(y, z, 0, ms, suns, moons, g1, g2, ta, tb, tsect, vbuf, wbuf, hp_h, hp_lmin, hp_lmax, hp_imin,
               hp_imax, fp, ip, has_b, tmp3, a, gr, gv, gb, dy, dz)
    return dy, dz[:, :nd].copy()


# --------------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------------


class OrbitProcessModel:
    """Process model of the orbit filters (UKF and EKF contracts; module docstring for the equations).

    Parameters
    ----------
    force:
        The filter's :class:`~hil.physics.forces.ForceModel` (``hil.physics.forces.paper_case``); drag
        ``"none"``/``"harris_priester"``, SRP ``"none"``/``"constant"`` (no shadow), third bodies any
        (positions come from the environment).  ``force.bstar_in_state`` must match ``layout.has_bstar``.
    env:
        The filter's :class:`~hil.physics.forces.Environment` (analytic ephemerides, the filter's EOP)
        or an :class:`EnvironmentCache` around it (to share with the measurement model).
    layout:
        :class:`~hil.estimation.state_layout.StateLayout`.
    step_s:
        Largest RK4 step, s (scenario ``filter.integrator_step_s``, default 6 s).
    sigma_acc_m_s2, sigma_bstar_rate, sigma_bias_nT:
        1σ of w_acc (m/s², per J2000 axis), of the B* rate (m²/(kg·s)) and of the bias increment per
        prediction (nT).
    sigma_acc_rsw_m_s2:
        ``(σ_R, σ_S, σ_W)`` m/s²: w_acc per axis of the mean state's RSW frame instead (replaces
        ``sigma_acc_m_s2``); ``None`` (default) = isotropic.
    bstar_bounds:
        ``(lo, hi)`` m²/kg: B* used by the force is ``clip(B*, lo, hi)``.
    """

    def __init__(self, force: ForceModel, env: Environment | EnvironmentCache, layout: StateLayout, *,
                 step_s: float = DEFAULT_STEP_S, sigma_acc_m_s2: float = 1e-5, sigma_bstar_rate: float = 1e-5,
                 sigma_bias_nT: float = 0.1, bstar_bounds: tuple[float, float] = (0.0, 1.0),
                 external_sigma_nT: float = 20.0, external_tau_s: float = 6.0 * 3600.0,
                 sigma_acc_rsw_m_s2: Sequence[float] | None = None) -> None:
        if not (step_s > 0.0 and math.isfinite(step_s)):
            raise ConfigError(f"integrator step must be positive and finite, got {step_s!r}",
                              key="filter.integrator_step_s")
        if force.drag not in ("none", "harris_priester"):
            raise ConfigError(f"filter force model {force.name}: drag {force.drag!r} is not a filter model "
                              "(use 'none' or 'harris_priester')")
        if force.srp not in ("none", "constant"):
            raise ConfigError(f"filter force model {force.name}: SRP {force.srp!r} is not a filter model "
                              "(use 'none' or 'constant')")
        if force.bstar_in_state != layout.has_bstar:
            raise ConfigError(f"force model {force.name} {'reads' if force.bstar_in_state else 'has no'} B* "
                              f"from the state but the layout has_bstar={layout.has_bstar}",
                              key="filter.dynamics")
        lo, hi = (float(bstar_bounds[0]), float(bstar_bounds[1]))
        if not lo < hi:
            raise ConfigError(f"bstar_bounds must satisfy lo < hi, got {bstar_bounds!r}",
                              key="filter.bstar_bounds")
        for name, val in (("sigma_acc_m_s2", sigma_acc_m_s2), ("sigma_bstar_rate", sigma_bstar_rate),
                          ("sigma_bias_nT", sigma_bias_nT), ("external_sigma_nT", external_sigma_nT)):
            if not (val >= 0.0 and math.isfinite(val)):
                raise ConfigError(f"{name} must be ≥ 0 and finite, got {val!r}")
        rsw = None if sigma_acc_rsw_m_s2 is None else np.array(sigma_acc_rsw_m_s2, dtype=np.float64)
        if rsw is not None and not (rsw.shape == (3,) and np.all(rsw >= 0.0) and np.all(np.isfinite(rsw))):
            raise ConfigError(f"sigma_acc_rsw_m_s2 must be 3 values ≥ 0 and finite, got "
                              f"{sigma_acc_rsw_m_s2!r}", key="filter.process_noise_acc_rsw_m_s2")
        if not (external_tau_s > 0.0 and math.isfinite(external_tau_s)):
            raise ConfigError(f"external_tau_s must be positive and finite, got {external_tau_s!r}",
                              key="filter.external_field_tau_h")
        self.external_sigma_nT = float(external_sigma_nT)
        self.external_tau_s = float(external_tau_s)
        self.force = force
        self.env_cache = env if isinstance(env, EnvironmentCache) else EnvironmentCache(env)
        self.layout = layout
        self.step_s = float(step_s)
        self.sigma_acc_m_s2 = float(sigma_acc_m_s2)
        self.sigma_acc_rsw_m_s2 = None if rsw is None else tuple(float(v) for v in rsw)
        self.sigma_bstar_rate = float(sigma_bstar_rate)
        self.sigma_bias_nT = float(sigma_bias_nT)
        self.bstar_bounds = (lo, hi)
        deg, order = int(force.degree), int(force.order)
        grav = force.gravity
        if not (0 <= order <= deg <= grav.max_degree):
            raise ConfigError(f"gravity {deg}×{order} outside model {grav.name} (max {grav.max_degree})")
        self._g1, self._g2 = derivative_coefficients(grav.c, grav.s, deg, order, True)
        self._ta, self._tb, self._ts = recursion_tables(max(deg + 2, 2))
        tab = load_harris_priester_table()
        self._hp = (tab.h_m, tab.ln_rho_min, tab.ln_rho_max, tab.inv_scale_min_per_m, tab.inv_scale_max_per_m)
        lag = math.radians(force.hp_lag_deg)
        fp = np.zeros(_NF)
        fp[_F_GM] = grav.gm_m3_s2
        fp[_F_RADIUS] = grav.radius_m
        fp[_F_OMEGA] = OMEGA_EARTH_RAD_S
        fp[_F_COSLAG] = math.cos(lag)
        fp[_F_SINLAG] = math.sin(lag)
        fp[_F_COSEXP] = float(force.hp_cos_exponent)
        fp[_F_GMSUN] = GM_SUN_M3_S2
        fp[_F_GMMOON] = GM_MOON_M3_S2
        fp[_F_SRPK] = SOLAR_PRESSURE_1AU_N_M2 * force.cr * force.area_to_mass_m2_kg * AU_M * AU_M
        fp[_F_BFIXED] = 0.0 if force.fixed_bstar_m2_kg is None else float(force.fixed_bstar_m2_kg)
        fp[_F_BLO] = lo
        fp[_F_BHI] = hi
        ip = np.zeros(_NI, dtype=np.int64)
        ip[_I_DEG] = deg
        ip[_I_ORD] = order
        ip[_I_DRAG] = int(force.drag == "harris_priester")
        ip[_I_THIRD] = int(force.third_body != "none")
        ip[_I_SRP] = int(force.srp == "constant")
        ip[_I_BSTATE] = int(force.bstar_in_state)
        self._fp = fp
        self._ip = ip
        self._nd = 6 + int(layout.has_bstar)
        q = np.concatenate([np.full(3, self.sigma_acc_m_s2**2),
                            np.full(int(layout.has_bstar), self.sigma_bstar_rate**2),
                            np.full(layout.n_bias, self.sigma_bias_nT**2),
                            np.full(layout.n_external, self.external_sigma_nT**2)])
        self._Q = np.diag(q)
        self._Q.setflags(write=False)

    # ------------------------------------------------------------------ helpers
    @property
    def env(self) -> Environment:
        """The underlying :class:`~hil.physics.forces.Environment`."""
        return self.env_cache.env

    def stage_environment(self, t0_s: float, t1_s: float) -> tuple[int, float, StageEnvironment]:
        """``(n_sub, h, geometry at the 2·n_sub + 1 stage times t₀ + k h/2)`` of a prediction."""
        nsub, h = rk4_substeps(t0_s, t1_s, self.step_s)
        times = float(t0_s) + 0.5 * h * np.arange(2 * nsub + 1, dtype=np.float64)
        if nsub > 0:
            times[-1] = float(t1_s)
        return nsub, h, self.env_cache.lookup(times, period_s=float(t1_s) - float(t0_s))

    def _kernel_args(self, se: StageEnvironment) -> tuple[object, ...]:
        return (se.m_j2000_to_itrf, se.sun_j2000_m, se.moon_j2000_m, self._g1, self._g2, self._ta, self._tb,
                self._ts, *self._hp, self._fp, self._ip)

    def _check_x(self, x: FloatArray, ndim: int) -> None:
        n = self.layout.n
        if x.shape[-1] != n or x.ndim != ndim:
            raise EstimationError(f"state has shape {x.shape}, expected {'(N, ' if ndim == 2 else '('}{n})")

    # ------------------------------------------------------------------ contract
    def process_noise_cov(self, t0_s: float, t1_s: float, x: ArrayLike | None = None) -> FloatArray:
        """``Q = diag(σ_acc² I₃, σ_Ḃ*², σ_bias² I, σ_e²)`` (q, q) of the w of :meth:`propagate` (any Δt).

        ``x`` (n,) is the mean state at ``t0_s``; only the RSW form (``sigma_acc_rsw_m_s2``) reads it:
        the acceleration block is then ``Mᵀ diag(σ_R², σ_S², σ_W²) M``, M = RSW matrix of x's r, v.
        See the module docstring for the discrete meaning of each w.  Read-only; without the RSW form
        the same array every call (the UKF caches its square root on it).
        """
        if self.sigma_acc_rsw_m_s2 is None:
            return self._Q
        if x is None:
            raise EstimationError("process noise in the RSW frame needs the mean state x at t0")
        xa = np.asarray(x, dtype=np.float64)
        self._check_x(xa, 1)
        M = rsw_matrix(xa[0:3], xa[3:6])
        Q = self._Q.copy()
        Q[0:3, 0:3] = (M.T * np.square(self.sigma_acc_rsw_m_s2)) @ M
        Q.setflags(write=False)
        return Q

    def propagate(self, x: ArrayLike, w: ArrayLike, t0_s: float, t1_s: float) -> FloatArray:
        """All states at once: ``x`` (N, n) with noise ``w`` (N, q) from ``t0_s`` to ``t1_s`` → (N, n).

        RK4 in equal sub-steps ≤ ``step_s``; w_acc constant over the interval, B* with constant rate
        w_bstar, biases b + w_bias, consider parameters unchanged (module docstring).  A (n,) state with
        (q,) noise gives (n,).
        """
        xa = np.ascontiguousarray(x, dtype=np.float64)
        wa = np.ascontiguousarray(w, dtype=np.float64)
        single = xa.ndim == 1
        if single:
            xa = xa.reshape(1, -1)
            wa = wa.reshape(1, -1)
        self._check_x(xa, 2)
        lay = self.layout
        if wa.shape != (xa.shape[0], lay.q):
            raise EstimationError(f"noise has shape {wa.shape}, expected ({xa.shape[0]}, {lay.q})")
        nsub, h, se = self.stage_environment(t0_s, t1_s)
        out = _rk4_batch(xa, wa, self._nd, lay.has_bstar, lay.bias_start, lay.n_bias,
                         lay.w_bstar if lay.w_bstar is not None else 0, lay.w_bias_start, nsub, h,
                         *self._kernel_args(se))
        if lay.n_external:  # ring current: e₁ = φ e₀ + √(1 − φ²) w_ext (exact Gauss–Markov step)
            phi, gam = self.external_transition(t0_s, t1_s)
            out[:, lay.external] = phi * xa[:, lay.external] + gam * wa[:, lay.w_external]
        if lay.n_field:  # field corrections are constants: carried through unchanged
            out[:, lay.consider] = xa[:, lay.consider]
        return out[0] if single else out

    def external_transition(self, t0_s: float, t1_s: float) -> tuple[float, float]:
        """``(φ, √(1 − φ²))`` of the ring-current state over ``t0_s → t1_s``, φ = exp(−|Δt|/τ)."""
        phi = math.exp(-abs(float(t1_s) - float(t0_s)) / self.external_tau_s)
        return phi, math.sqrt(max(1.0 - phi * phi, 0.0))

    def propagate_with_stm(self, x: ArrayLike, t0_s: float, t1_s: float
                           ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(x₁ (n,), Φ = ∂x₁/∂x₀ (n, n), Γ = ∂x₁/∂w (n, q))`` at w = 0, for the EKF.

        The variational equations ride on the same RK4 stages as the state (module docstring), so
        ``x₁`` equals :meth:`propagate` with w = 0 and Φ, Γ are that map's Jacobians.
        """
        xa = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
        self._check_x(xa, 1)
        lay = self.layout
        nd = self._nd
        qd = 3 + int(lay.has_bstar)
        nsub, h, se = self.stage_environment(t0_s, t1_s)
        y1, z = _rk4_stm(xa, nd, lay.has_bstar, nsub, h, *self._kernel_args(se))
        x1 = xa.copy()
        x1[:nd] = y1
        Phi = np.eye(lay.n)
        Phi[:nd, :nd] = z[:, :nd]
        Gamma = np.zeros((lay.n, lay.q))
        Gamma[:nd, :qd] = z[:, nd:]
        Gamma[lay.bias, lay.w_bias] = np.eye(lay.n_bias)
        if lay.n_external:
            phi, gam = self.external_transition(t0_s, t1_s)
            x1[lay.external] = phi * xa[lay.external]
            Phi[lay.external, lay.external] = phi
            Gamma[lay.external, lay.w_external] = gam
        return x1, Phi, Gamma

    # ------------------------------------------------------------------ diagnostics / tests
    def derivative_and_jacobian(self, x: ArrayLike, t_s: float) -> tuple[FloatArray, FloatArray]:
        """``(f (nd,), A = ∂f/∂y (nd, nd))`` of the dynamic part y = [r, v, (B*)] at ``t_s`` with w = 0."""
        xa = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
        self._check_x(xa, 1)
        se = self.env_cache.lookup(np.array([float(t_s)]))
        return _deriv_and_jacobian(xa, self._nd, self.layout.has_bstar, *self._kernel_args(se))

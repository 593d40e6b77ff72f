"""The orbit process model of the filters: paper eqs. (1)–(3) with RK4, its STM, and the noise model.

Dynamics (J2000, state and noise layout of :mod:`hil.estimation.state_layout`)::

    ṙ = v
    v̇ = a_geo(n×m, JGM3) + a_drag(HP, B*) [+ a_SRP + a_sun/moon, Case A] + w_acc        (eq. 2)
    Ḃ* = w_bstar                                                                    (eq. 3)
    b₁ = b₀ + w_bias                                                        (bias random walk)
    e₁ = φ e₀ + √(1 − φ²) w_ext,  φ = exp(−Δt/τ)          (ring current, first-order Gauss–Markov)

evaluated by one fused numba kernel per call for *all* sigma points (N = 2L + 1,
:mod:`hil.estimation.orbit_kernels`): classical RK4 in ``ceil(|t₁ − t₀| / step_s)`` equal sub-steps
(the rule of :func:`hil.physics.integrators.rk4_propagate`).  The accelerations are those of
:func:`hil.physics.forces.acceleration_j2000_m_s2` for the same :class:`~hil.physics.forces.ForceModel`
(the same equations: Cunningham gravity of :mod:`hil.physics.gravity`, WGS-84 geodetic height by
Bowring's iteration, and the point equations of :mod:`hil.physics.force_kernels` — the modified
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

import contextlib
import math
import threading
from collections import OrderedDict, deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import ConfigError, EstimationError
from hil.estimation.orbit_kernels import deriv_and_jacobian, kernel_parameters, rk4_batch, rk4_stm
from hil.estimation.state_layout import StateLayout
from hil.physics.atmosphere import load_harris_priester_table
from hil.physics.forces import Environment, ForceModel
from hil.physics.gravity import derivative_coefficients, recursion_tables
from hil.physics.integrators import STEP_COUNT_TOLERANCE
from hil.physics.orbits import rsw_matrix
from hil.physics.time import Time

__all__ = [
    "DEFAULT_STEP_S",
    "EnvironmentCache",
    "GeometryMemo",
    "OrbitProcessModel",
    "StageEnvironment",
    "geometry_memo",
    "rk4_substeps",
]

FloatArray = NDArray[np.float64]

#: Default RK4 step of the filter, s (scenario ``filter.integrator_step_s``).
DEFAULT_STEP_S = 6.0
#: Key resolution of the environment cache: times are keyed in integer microseconds.
_KEY_PER_S = 1e6
#: Bytes of evaluated geometry a :func:`geometry_memo` block keeps at most.
GEOMETRY_MEMO_BYTES = 256 * 2**20


def rk4_substeps(t0_s: float, t1_s: float, step_s: float) -> tuple[int, float]:
    """``(n_sub, h)``: ``ceil(|t₁ − t₀| / step_s)`` equal sub-steps h = (t₁ − t₀)/n_sub; (0, 0.0) if equal.

    The rule of :func:`hil.physics.integrators.rk4_propagate`: a span within
    :data:`~hil.physics.integrators.STEP_COUNT_TOLERANCE` of a step of a whole number of steps counts as
    that number, so 12 s at 6 s is 2 also when the difference of two times since the epoch carries their
    rounding (about 1e-11 s two days in).
    """
    span = float(t1_s) - float(t0_s)
    if span == 0.0:
        return 0, 0.0
    n = max(1, math.ceil(abs(span) / step_s - STEP_COUNT_TOLERANCE))
    return n, span / n


# --------------------------------------------------------------------------------------------------
# environment cache
# --------------------------------------------------------------------------------------------------


Geometry = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


class GeometryMemo:
    """Evaluated chunks of :class:`EnvironmentCache`, kept for the caches that share the memo (least
    recently used dropped beyond ``max_bytes``; :func:`geometry_memo` gives one to a block).

    A chunk is keyed by its environment (the epoch, the timescale's Earth orientation, the ephemeris and
    the orientation model) and the exact µs keys it holds, in order.  The geometry depends on those
    alone, so a hit returns the very values an evaluation would: the runs of one campaign job on one
    recording (``hil paper``, ``hil sweep``) evaluate it once.  The arrays are read-only.  Thread-safe.
    """

    def __init__(self, max_bytes: int = GEOMETRY_MEMO_BYTES) -> None:
        self.max_bytes = int(max_bytes)
        self._d: OrderedDict[tuple[object, bytes], Geometry] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0  #: lookups served (for diagnostics)
        self.misses = 0

    @staticmethod
    def signature(env: Environment) -> tuple[object, ...]:
        """What an environment's geometry depends on besides the time (the timescale is made from its
        Earth orientation alone: a frozen value compares by value, any other by identity)."""
        ep = env.epoch
        return (type(ep.ts).__name__, ep.ts.eop, float(np.asarray(ep.tt_jd1).reshape(-1)[0]),
                float(np.asarray(ep.tt_jd2).reshape(-1)[0]), env.third_body, env.orientation)

    def get(self, key: tuple[object, bytes]) -> Geometry | None:
        with self._lock:
            hit = self._d.get(key)
            if hit is None:
                self.misses += 1
                return None
            self._d.move_to_end(key)
            self.hits += 1
            return hit

    def put(self, key: tuple[object, bytes], value: Geometry) -> None:
        size = sum(a.nbytes for a in value)
        if size > self.max_bytes:
            return
        for a in value:
            a.setflags(write=False)
        with self._lock:
            old = self._d.pop(key, None)
            if old is not None:
                self._bytes -= sum(a.nbytes for a in old)
            self._d[key] = value
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, dropped = self._d.popitem(last=False)
                self._bytes -= sum(a.nbytes for a in dropped)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()
            self._bytes = 0


_ACTIVE_MEMO: list[GeometryMemo | None] = [None]


@contextlib.contextmanager
def geometry_memo(max_bytes: int = GEOMETRY_MEMO_BYTES) -> Iterator[GeometryMemo]:
    """A fresh :class:`GeometryMemo` for the :class:`EnvironmentCache` objects made inside the block
    (those made outside use none): for the runs of one campaign job on one recording, dropped with
    the block, so that no process keeps geometry beyond the runs that share it."""
    memo = GeometryMemo(max_bytes)
    prev = _ACTIVE_MEMO[0]
    _ACTIVE_MEMO[0] = memo
    try:
        yield memo
    finally:
        _ACTIVE_MEMO[0] = prev
        memo.clear()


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
    (they then share the stage time that is also the sample time).  The index is per instance; an
    evaluated chunk is also kept in ``memo`` (default: that of the enclosing :func:`geometry_memo`
    block, else none), where another cache of the same environment asking for the same keys finds it.
    """

    def __init__(self, env: Environment, chunk_intervals: int = 100, max_entries: int = 50_000,
                 memo: GeometryMemo | None | Literal["active"] = "active") -> None:
        if chunk_intervals < 1 or max_entries < 1:
            raise ConfigError("EnvironmentCache: chunk_intervals and max_entries must be ≥ 1")
        self.env = env
        self.chunk_intervals = int(chunk_intervals)
        self.max_entries = int(max_entries)
        self._index: dict[int, tuple[int, int]] = {}
        self._chunks: dict[int, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        self._order: deque[tuple[int, list[int]]] = deque()
        self._next_id = 0
        self.n_evaluated = 0  #: times this cache evaluated so far (not those the memo held; diagnostics)
        self.memo = _ACTIVE_MEMO[0] if memo == "active" else memo
        self._signature = GeometryMemo.signature(env) if self.memo is not None else ()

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
        memo = self.memo
        if memo is None:
            got = self._evaluate(ks)
        else:
            mkey = (self._signature, np.array(ks, dtype=np.int64).tobytes())
            hit = memo.get(mkey)
            if hit is None:
                hit = self._evaluate(ks)
                memo.put(mkey, hit)
            got = hit
        cid = self._next_id
        self._next_id += 1
        self._chunks[cid] = got
        for row, k in enumerate(ks):
            index[k] = (cid, row)
        self._order.append((cid, ks))
        while len(index) > self.max_entries and len(self._order) > 1:
            old, old_keys = self._order.popleft()
            for k in old_keys:
                if index.get(k, (-1, -1))[0] == old:
                    del index[k]
            del self._chunks[old]

    def _evaluate(self, ks: list[int]) -> Geometry:
        """``(M (K, 3, 3), sun (K, 3), moon (K, 3), decimal year (K,))`` at the keys ``ks`` (µs)."""
        tt = np.array(ks, dtype=np.float64) / _KEY_PER_S
        time = self.env.epoch.plus_seconds(tt)
        m_all, sun_all, moon_all = self.env.geometry(time)
        self.n_evaluated += len(ks)
        dy = np.array(time.decimal_year_utc, dtype=np.float64).reshape(-1)
        return (np.ascontiguousarray(m_all.reshape(-1, 3, 3)), np.ascontiguousarray(sun_all.reshape(-1, 3)),
                np.ascontiguousarray(moon_all.reshape(-1, 3)), dy)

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
# the model
# --------------------------------------------------------------------------------------------------


def _check_force(force: ForceModel, layout: StateLayout) -> None:
    """Raise :class:`~hil.errors.ConfigError` unless ``force`` is a filter model that fits ``layout``."""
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
    deg, order = int(force.degree), int(force.order)
    grav = force.gravity
    if not (0 <= order <= deg <= grav.max_degree):
        raise ConfigError(f"gravity {deg}×{order} outside model {grav.name} (max {grav.max_degree})")


def _checked_noise(sigma_acc_m_s2: float, sigma_bstar_rate: float, sigma_bias_nT: float,
                   external_sigma_nT: float, external_tau_s: float,
                   sigma_acc_rsw_m_s2: Sequence[float] | None) -> FloatArray | None:
    """Raise :class:`~hil.errors.ConfigError` for a negative or non-finite noise setting; the RSW σ (3,)
    m/s² as an array (None without)."""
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
                          key="filter.external_field.tau_h")
    return rsw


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
        _check_force(force, layout)
        lo, hi = (float(bstar_bounds[0]), float(bstar_bounds[1]))
        if not lo < hi:
            raise ConfigError(f"bstar_bounds must satisfy lo < hi, got {bstar_bounds!r}",
                              key="filter.bstar_bounds")
        rsw = _checked_noise(sigma_acc_m_s2, sigma_bstar_rate, sigma_bias_nT, external_sigma_nT,
                             external_tau_s, sigma_acc_rsw_m_s2)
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
        self._g1, self._g2 = derivative_coefficients(grav.c, grav.s, deg, order, True)
        self._ta, self._tb, self._ts = recursion_tables(max(deg + 2, 2))
        tab = load_harris_priester_table()
        self._hp = (tab.h_m, tab.ln_rho_min, tab.ln_rho_max, tab.inv_scale_min_per_m, tab.inv_scale_max_per_m)
        self._fp, self._ip = kernel_parameters(force, lo, hi)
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

    @property
    def force_args(self) -> tuple[object, ...]:
        """The kernel arguments of this model's forces, ``(grav, hp, fp, ip)``
        (:mod:`hil.estimation.orbit_kernels`): the filter's own gravity field, table and parameters."""
        return ((self._g1, self._g2, self._ta, self._tb, self._ts), self._hp, self._fp, self._ip)

    @property
    def n_dynamic(self) -> int:
        """Size of the dynamic part of the state, [r, v] or [r, v, B*]."""
        return self._nd

    @property
    def base_noise_cov(self) -> FloatArray:
        """``diag(σ_acc² I₃, σ_Ḃ*², σ_bias² I, σ_e²)`` (q, q), read-only: :meth:`process_noise_cov`
        without the RSW form."""
        return self._Q

    def _kernel_args(self, se: StageEnvironment) -> tuple[object, ...]:
        return (se.m_j2000_to_itrf, se.sun_j2000_m, se.moon_j2000_m, *self.force_args)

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
        out = rk4_batch(xa, wa, self._nd, lay.has_bstar, lay.bias_start, lay.n_bias,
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
        y1, z = rk4_stm(xa, nd, lay.has_bstar, nsub, h, *self._kernel_args(se))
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
        return deriv_and_jacobian(xa, self._nd, self.layout.has_bstar, *self._kernel_args(se))

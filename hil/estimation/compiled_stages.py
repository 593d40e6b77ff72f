"""What the compiled predictions read from the process model: stage geometry by cadence, model arrays.

:class:`StageArrays` holds the per-prediction geometry (J2000→ITRF matrices, Sun, Moon at the RK4
stage times) in arrays by cadence: on a miss the stage times of the next ``ahead`` predictions at the
same interval are looked up in one call of the shared
:class:`~hil.estimation.orbit_process.EnvironmentCache`, whose values depend on the time alone, so
they are exactly the reference's.  :class:`CompiledProcess` gathers once what the kernels of
:mod:`hil.estimation.compiled_ukf` and :mod:`hil.estimation.compiled_ekf` need of an
:class:`~hil.estimation.orbit_process.OrbitProcessModel` (its own force arrays, the layout tuple, the
noise) and gives a prediction's kernel arguments.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.estimation.orbit_process import EnvironmentCache, OrbitProcessModel, rk4_substeps

__all__ = ["FILL_GROWTH_MAX", "STAGE_TIMES_AHEAD", "CompiledProcess", "StageArrays"]

FloatArray = NDArray[np.float64]

#: A fill that continues a regular cadence holds at most this many times ``ahead`` predictions.
FILL_GROWTH_MAX = 4

#: Stage times a :class:`StageArrays` miss evaluates at most: the ``ahead`` predictions of a cadence up to
#: 2 min at 6 s steps; a long one-off interval (a hand-over from the acquisition fit, a gap) looks ahead by
#: fewer predictions, down to itself alone.
STAGE_TIMES_AHEAD = 4096


class StageArrays:
    """Geometry at the RK4 stage times of predictions, in arrays, computed many predictions at a time.

    ``get(t0_s, t1_s)`` → ``(nsub, h, ms (K, 3, 3), suns (K, 3), moons (K, 3))`` with K = 2·nsub + 1
    the stage times ``t₀ + k h/2`` (:meth:`OrbitProcessModel.stage_environment`).  Keyed by the µs keys
    of ``(t₀, t₁)`` and nsub (an interval a rounding longer than a multiple of the step gets one sub-step
    more, so the same key with another nsub is another entry); a miss looks up the stage times of
    ``(t₀ + j Δt, t₁ + j Δt)``, j < J, Δt = t₁ − t₀, with this nsub in one :meth:`EnvironmentCache.lookup`
    (the values depend on the time alone, so they are the reference's).  J is ``ahead``, doubled for
    each miss that continues the previous fill's cadence (the prediction right after its last one), up
    to :data:`FILL_GROWTH_MAX` · ``ahead`` and at most :data:`STAGE_TIMES_AHEAD` stage times: each
    lookup has a fixed cost that a regular cadence then shares among more predictions.  At most
    ``4·ahead`` predictions are kept besides those of the last fill, the oldest dropped first.
    """

    def __init__(self, process: OrbitProcessModel, ahead: int = 100) -> None:
        self.process = process
        self.ahead = max(1, int(ahead))
        #: (µs key of t₀, of t₁, nsub) → (the block of a fill: ms, suns, moons by prediction; the row)
        self._d: dict[tuple[int, int, int], tuple[tuple[FloatArray, FloatArray, FloatArray], int]] = {}
        #: The key of the prediction after the last fill's last one, and that fill's J.
        self._next: tuple[int, int, int] | None = None
        self._last_j = 0
        self._span = 0.0  # the last span, s, and its rk4_substeps (a zero span has none)
        self._sub = (0, 0.0)

    def get(self, t0_s: float, t1_s: float) -> tuple[int, float, FloatArray, FloatArray, FloatArray]:
        nsub, h, (ms, suns, moons), j = self.get_block(t0_s, t1_s)
        return nsub, h, ms[j], suns[j], moons[j]

    def get_block(self, t0_s: float, t1_s: float
                  ) -> tuple[int, float, tuple[FloatArray, FloatArray, FloatArray], int]:
        """``(nsub, h, (ms, suns, moons), j)``: :meth:`get`'s geometry as row ``j`` of the arrays
        ``ms`` (J, K, 3, 3), ``suns``, ``moons`` (J, K, 3) of the fill that holds it (C-contiguous, so
        every row is)."""
        nsub, h, key = self._key(t0_s, t1_s)
        hit = self._d.get(key)
        if hit is None:
            self._fill(t0_s, t1_s, nsub, h)
            hit = self._d[key]
        return nsub, h, hit[0], hit[1]

    def prefetch(self, t0_s: float, t1_s: float) -> bool:
        """Fill the block that holds the prediction ``t₀ → t₁`` (s) now, if no fill holds it yet: what
        :meth:`get_block` would do on its miss, ahead of it (the same fill, so the same values).  True
        when it filled."""
        nsub, h, key = self._key(t0_s, t1_s)
        if key in self._d:
            return False
        self._fill(t0_s, t1_s, nsub, h)
        return True

    def _key(self, t0_s: float, t1_s: float) -> tuple[int, float, tuple[int, int, int]]:
        """``(nsub, h, key)`` of the prediction ``t₀ → t₁`` (s)."""
        span = float(t1_s) - float(t0_s)
        if span != self._span:  # rk4_substeps depends on the span alone
            self._span = span
            self._sub = rk4_substeps(t0_s, t1_s, self.process.step_s)
        nsub, h = self._sub
        return nsub, h, (EnvironmentCache.key(t0_s), EnvironmentCache.key(t1_s), nsub)

    def _fill(self, t0: float, t1: float, nsub: int, h: float) -> None:
        span = t1 - t0
        K = 2 * nsub + 1
        key = (EnvironmentCache.key(t0), EnvironmentCache.key(t1), nsub)
        want = min(2 * self._last_j, FILL_GROWTH_MAX * self.ahead) if key == self._next else self.ahead
        ahead = max(1, min(want, STAGE_TIMES_AHEAD // K))
        j = np.arange(ahead, dtype=np.float64)
        t0s = t0 + span * j
        t0s[0] = t0
        t1s = t0s + span
        t1s[0] = t1
        stages = (t0s[:, None] + (0.5 * h) * np.arange(K, dtype=np.float64)[None, :]).reshape(-1)
        stages[K - 1::K] = t1s
        # each distinct µs key once (a prediction's end is the next one's start): the geometry depends on
        # the key alone (EnvironmentCache), so the rows are the same whichever of its times is looked up
        _, first, inv = np.unique(EnvironmentCache.keys(stages), return_index=True, return_inverse=True)
        se = self.process.env_cache.lookup(stages[first])
        block = (np.ascontiguousarray(se.m_j2000_to_itrf[inv].reshape(ahead, K, 3, 3)),
                 np.ascontiguousarray(se.sun_j2000_m[inv].reshape(ahead, K, 3)),
                 np.ascontiguousarray(se.moon_j2000_m[inv].reshape(ahead, K, 3)))
        d = self._d
        k0s = EnvironmentCache.keys(t0s).tolist()
        k1s = EnvironmentCache.keys(t1s).tolist()
        for i, (a, b) in enumerate(zip(k0s, k1s, strict=True)):
            d[(a, b, nsub)] = (block, i)
        t0n = t0 + span * float(ahead)  # the next prediction at this cadence, as the rows' times
        self._next = (EnvironmentCache.key(t0n), EnvironmentCache.key(t0n + span), nsub)
        self._last_j = ahead
        while len(d) > 4 * self.ahead + ahead:  # the oldest first (insertion order)
            del d[next(iter(d))]


class CompiledProcess:
    """What the compiled predictions read from an :class:`OrbitProcessModel`, gathered once.

    ``layout`` is the kernels' process layout tuple (:mod:`hil.estimation.compiled_ukf`); ``rsw``,
    ``rsw_var`` (3,) m²/s⁴ the RSW acceleration noise; ``sq_base`` (q, q) the square root of the diagonal
    :attr:`OrbitProcessModel.base_noise_cov`.
    """

    def __init__(self, proc: OrbitProcessModel) -> None:
        lay = proc.layout
        self.proc = proc
        self.stages = StageArrays(proc)
        self.layout = (proc.n_dynamic, lay.has_bstar, lay.bias_start, lay.n_bias,
                       lay.w_bstar if lay.w_bstar is not None else 0, lay.w_bias_start, lay.external_start,
                       lay.n_external, lay.w_external.start, lay.consider_start, lay.n_field)
        self.n_ext = lay.n_external
        self.rsw = proc.sigma_acc_rsw_m_s2 is not None
        self.rsw_var = (np.square(np.array(proc.sigma_acc_rsw_m_s2, dtype=np.float64)) if self.rsw
                        else np.zeros(3))
        self.sq_base = np.diag(np.sqrt(np.diagonal(proc.base_noise_cov)))
        self._ext_span = math.nan  # the last span, s, and its ring-current transition (φ, γ)
        self._ext = (0.0, 0.0)

    def kernel_args(self, t0_s: float, t1_s: float) -> tuple[Any, ...]:
        """``(layout, φ, γ, nsub, h, j, ms, suns, moons, grav, hp, fp, ip)`` of the prediction t₀ → t₁ (s):
        the arguments the prediction kernels take after their state and noise; the stage geometry is row
        ``j`` of ``ms``, ``suns``, ``moons`` (:meth:`StageArrays.get_block`)."""
        nsub, h, (ms, suns, moons), j = self.stages.get_block(t0_s, t1_s)
        phi, gam = 0.0, 0.0
        if self.n_ext:
            span = float(t1_s) - float(t0_s)
            if span != self._ext_span:  # the transition depends on the span alone
                self._ext_span = span
                self._ext = self.proc.external_transition(t0_s, t1_s)
            phi, gam = self._ext
        return (self.layout, phi, gam, nsub, h, j, ms, suns, moons, *self.proc.force_args)

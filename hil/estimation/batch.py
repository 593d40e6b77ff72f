"""Batch least-squares orbit determination over a buffered arc: the acquisition that hands over to the UKF.

A sequential filter started far from the truth (hundreds of km, hundreds of m/s) linearises — or, for the
UKF, spreads its sigma points — around a wrong orbit; with a scalar |B| it can then settle on a nearby
wrong orbit with a small covariance.  A batch fit does not have that failure: it re-linearises the whole
arc around each iterate, and its residuals say at the end whether the fit explains the data.

:func:`batch_fit` solves, for the state ``x(t₀)`` at the arc's epoch (position, velocity and, where the
filter has them, the magnetometer biases; B* and every other state held at their prior),

    min  Σₖ (yₖ − h(φ(t₀→tₖ; x), tₖ))² / σ_η²  +  (x − x̄)ᵀ P̄⁻¹ (x − x̄)

with Levenberg–Marquardt, where φ is the filter's own process model without noise and h its measurement
model (so the hand-over is exactly to the filter's models).  The Jacobian is by forward differences, and
every start and every difference column is evaluated *together*, never in a Python loop over states:
with the orbit filter's own models by one compiled kernel over the whole arc
(:mod:`hil.estimation.compiled_batch`: the state-independent environment at the sample times gathered
once per fit and shared by every iteration and arc stage), otherwise by the reference, one compiled RK4
call of the process model per sample
(:meth:`~hil.estimation.orbit_process.OrbitProcessModel.propagate`) and the measurement model's
``predict``.  The two agree to rounding.

The arc is lengthened in stages (:data:`ARC_FRACTIONS` of the arc): a short arc's cost is nearly quadratic
even from a large error, and each stage starts from the previous solution, so the long arc — which fixes
the period and the plane — is entered near its minimum.  Several starting points (the prior mean and the
prior mean displaced by ±``start_sigma`` along and across the track) are solved side by side and the one
with the smallest cost wins; its normalised cost ``χ²/dof`` is the consistency measure the caller tests.

The result's covariance is the Gauss–Newton one, ``(JᵀWJ + P̄⁻¹)⁻¹``, of the parameters, at ``t₀``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.estimation.compiled_batch import BatchArrays
from hil.physics.orbits import rsw_matrix

__all__ = ["ARC_FRACTIONS", "MAX_SAMPLES", "BatchSample", "BatchSolution", "batch_fit", "thinned"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Arc stages, as fractions of the buffered arc: each stage fits the samples up to that fraction.
ARC_FRACTIONS: tuple[float, ...] = (0.15, 0.35, 0.65, 1.0)
#: Samples a fit uses at most.  Every sample of a default arc is used: two revolutions at the top of the
#: LEO envelope (1500 km perigee, e 0.02: 3.98 h) at the finest cadence (10 s) are 1435 samples, twice
#: that once a rejected arc has grown (:data:`hil.estimation.acquisition.ARC_GROWTH`).  The samples are
#: weighted with the noise of the cadence they were taken at (the sensor's, and the field error's
#: equivalent white noise at that cadence), so an arc thinned by a factor k would hand over a covariance
#: k times the one its information supports.  Longer arcs (a scenario's ``arc_h``) are thinned evenly to
#: this many: the cost is proportional to the samples.
MAX_SAMPLES = 3000
#: Forward-difference steps: position m, velocity m/s, bias nT.
_STEP_R_M, _STEP_V_M_S, _STEP_BIAS_NT = 20.0, 0.02, 0.5
#: Difference step of the consider parameters (Gauss-coefficient corrections), nT.
_STEP_CONSIDER_NT = 1.0


@dataclass(frozen=True, slots=True)
class BatchSample:
    """One buffered measurement: filter time ``t_s`` (s), ``y`` (m,) (nT), the bound measurement
    ``model`` (its ``predict(X (N, n), t_s) -> (N, m)``) and the noise variance ``r_nT2`` (nT²)."""

    t_s: float
    y: FloatArray
    model: Any
    r_nT2: float


@dataclass(frozen=True, slots=True)
class BatchSolution:
    """The winning fit: ``x0`` (n,) and ``P0`` (n, n) at ``t0_s``; ``chi2_dof`` = the data part of the
    cost over (number of residuals − parameters); ``rms_residual_nT``; ``n_samples`` used;
    ``iterations`` (all stages); ``start`` index of the winning starting point; ``costs`` per start."""

    t0_s: float
    x0: FloatArray
    P0: FloatArray
    chi2_dof: float
    rms_residual_nT: float
    n_samples: int
    iterations: int
    start: int
    costs: tuple[float, ...]


def _parameter_index(layout: Any) -> NDArray[np.int64]:
    idx = list(range(6))
    b = layout.bias
    idx.extend(range(b.start, b.stop))
    return np.asarray(idx, dtype=np.int64)


def _steps(layout: Any) -> FloatArray:
    n_b = layout.bias.stop - layout.bias.start
    return np.asarray([_STEP_R_M] * 3 + [_STEP_V_M_S] * 3 + [_STEP_BIAS_NT] * n_b, dtype=np.float64)


def _residuals(process: Any, t0_s: float, X0: FloatArray, samples: Sequence[BatchSample],
               arrays: BatchArrays | None = None) -> FloatArray:
    """Whitened residuals (N, K·m) of every state of ``X0`` (N, n) over ``samples``; non-finite → 1e6.

    With ``arrays`` (the :class:`~hil.estimation.compiled_batch.BatchArrays` of an arc whose first K
    samples are ``samples``) by its compiled kernel; otherwise the reference: sample by sample, one
    propagation of all states and one measurement prediction each."""
    if arrays is not None:
        return arrays.residuals(X0, len(samples))
    n_states = X0.shape[0]
    w = np.zeros((n_states, process.layout.q))
    X = X0
    t = t0_s
    out = []
    for s in samples:
        if s.t_s > t:
            X = process.propagate(X, w, t, s.t_s)
            t = s.t_s
        yp = np.asarray(s.model.predict(X, s.t_s), dtype=np.float64).reshape(n_states, -1)
        out.append((s.y[None, :] - yp) / math.sqrt(s.r_nT2))
    res = np.concatenate(out, axis=1)
    res[~np.isfinite(res)] = 1e6
    return res


def _consider_covariance(process: Any, layout: Any, samples: Sequence[BatchSample], t0_s: float, x0: Any,
                         pidx: NDArray[np.int64], r0: FloatArray, J: FloatArray, A_inv: FloatArray,
                         sigma_c: FloatArray, P0: FloatArray, covariance_scale: float = 1.0,
                         arrays: BatchArrays | None = None) -> None:
    """Fill ``P0``'s fitted and consider blocks with the consider covariance at the solution ``x0``, whose
    whitened residuals ``r0``, their derivatives ``J`` by the fitted parameters and ``A_inv`` the fit
    already holds (:func:`batch_fit`); only the consider columns J_c are differenced here (by the
    compiled ``arrays`` of ``samples`` when given)."""
    c = layout.consider
    cidx = np.arange(c.start, c.stop)
    X = np.repeat(x0[None, :], cidx.size, axis=0)
    X[np.arange(cidx.size), cidx] += _STEP_CONSIDER_NT
    Jc = (_residuals(process, t0_s, X, samples, arrays) - r0[None, :]) / _STEP_CONSIDER_NT
    S = -A_inv @ (J @ Jc.T)
    Pcc = np.diag(sigma_c**2)
    P0[np.ix_(pidx, pidx)] = A_inv * covariance_scale + S @ Pcc @ S.T
    P0[np.ix_(pidx, cidx)] = S @ Pcc
    P0[np.ix_(cidx, pidx)] = (S @ Pcc).T
    P0[np.ix_(cidx, cidx)] = Pcc


def batch_fit(process: Any, layout: Any, samples: Sequence[BatchSample], t0_s: float, x_prior: FloatArray,
              P_prior: FloatArray, *, start_sigma_m: float = 0.0, max_iter: int = 12,
              max_samples: int = MAX_SAMPLES, consider_sigma_nT: FloatArray | None = None,
              covariance_scale: float = 1.0, compiled: bool = True,
              arrays: BatchArrays | None = None) -> BatchSolution:
    """Fit ``x(t0_s)`` to ``samples`` (sorted by time, all ≥ ``t0_s``); see the module docstring.

    ``x_prior`` (n,), ``P_prior`` (n, n): the a-priori state at ``t0_s`` and its covariance (its
    position/velocity/bias block regularises the fit; every other state is held at ``x_prior``).
    ``start_sigma_m``: displacement of the extra starting points along and across the track (0: one
    start).  ``max_samples``: the arc is thinned evenly to at most this many samples (:data:`MAX_SAMPLES`).
    ``consider_sigma_nT`` (n_consider,): a-priori σ of the layout's consider parameters (held at
    ``x_prior``); the solution's covariance then carries their effect, the consider covariance
    ``P_pp = A⁻¹ + S P_cc Sᵀ``, ``P_pc = S P_cc`` with ``S = −A⁻¹ J J_cᵀ`` the sensitivity of the fit to
    them (J, J_c: the whitened residuals' derivatives by the fitted and the consider parameters).
    ``covariance_scale``: factor on the data part A⁻¹ of the covariance (the samples' noise taken as
    larger for the covariance than for the fit and its χ²: correlated errors).
    ``compiled``: the residuals by the compiled kernel of :mod:`hil.estimation.compiled_batch` where it
    applies (the same to rounding); False: the per-sample reference everywhere.  ``arrays``: the
    :class:`~hil.estimation.compiled_batch.BatchArrays` of an earlier fit of the same samples (of
    :func:`thinned` ``samples``, from ``t0_s``), used instead of building them again when they serve.
    """
    if not samples:
        raise ValueError("batch_fit needs at least one sample")
    samples = thinned(samples, max_samples)
    pidx = _parameter_index(layout)
    p = pidx.size
    steps = _steps(layout)
    x_prior = np.asarray(x_prior, dtype=np.float64)
    Pp = np.asarray(P_prior, dtype=np.float64)[np.ix_(pidx, pidx)]
    Pp_inv = np.asarray(np.linalg.inv(Pp), dtype=np.float64)
    xs = _starting_points(x_prior, start_sigma_m)
    n_start = len(xs)
    m_total = 0
    iterations = 0
    times = np.array([s.t_s for s in samples])
    span = max(times[-1] - t0_s, 1e-9)
    if not compiled:
        arrays = None
    elif arrays is None or not arrays.serves(process, samples, t0_s):
        arrays = BatchArrays.build(process, samples, t0_s)
    lm = _Levenberg(xs, Pp_inv, x_prior[pidx], np.sqrt(np.diag(Pp)), steps)
    for frac in ARC_FRACTIONS:
        in_arc = times - t0_s <= frac * span + 1e-9
        arc = [s for s, inside in zip(samples, in_arc.tolist(), strict=True) if inside]
        if len(arc) < 3:
            continue
        # the compiled arrays serve an arc that is a prefix of the samples (sorted samples: every stage)
        arc_arrays = arrays if bool(in_arc[:len(arc)].all()) else None
        xs = lm.new_arc()
        for _ in range(max_iter):
            iterations += 1
            # every start and every difference column in one batch: (n_start·(1+p), n)
            X = np.repeat(xs, 1 + p, axis=0)
            for k in range(n_start):
                X[k * (1 + p) + 1 + np.arange(p), pidx] += steps
            res = _residuals(process, t0_s, X, arc, arc_arrays)
            m_total = res.shape[1]
            done = True
            for k in range(n_start):
                block = res[k * (1 + p): (k + 1) * (1 + p)]
                if not lm.step(k, block, xs, pidx):
                    done = False
            if done:
                break
    return _solution(process, layout, samples, t0_s, x_prior, P_prior, Pp_inv, pidx, lm, m_total, iterations,
                     consider_sigma_nT, covariance_scale, arrays)


def thinned(samples: Sequence[BatchSample], max_samples: int = MAX_SAMPLES) -> Sequence[BatchSample]:
    """``samples`` thinned evenly to at most ``max_samples`` (the first and the last kept), or themselves."""
    if len(samples) <= max_samples:
        return samples
    keep = np.unique(np.linspace(0, len(samples) - 1, max_samples).round().astype(int))
    return [samples[i] for i in keep]


def _starting_points(x_prior: FloatArray, start_sigma_m: float) -> FloatArray:
    """The prior, then ± ``start_sigma_m`` along and across the track (RSW S and W axes): (1 or 5, n)."""
    starts = [x_prior.copy()]
    if start_sigma_m > 0.0:
        M = rsw_matrix(x_prior[0:3], x_prior[3:6])
        for axis in (1, 2):
            for sign in (1.0, -1.0):
                x = x_prior.copy()
                x[0:3] += sign * start_sigma_m * M[axis]
                starts.append(x)
    return np.array(starts)


class _Levenberg:
    """Levenberg–Marquardt iterates of every start: the best iterate, its cost, normal matrix A,
    gradient g, residuals and ∂r/∂p, and the damping λ (per start)."""

    def __init__(self, xs: FloatArray, Pp_inv: FloatArray, p_prior: FloatArray, sig_p: FloatArray,
                 steps: FloatArray) -> None:
        n_start, p = xs.shape[0], steps.size
        self.Pp_inv, self.p_prior, self.sig_p, self.steps = Pp_inv, p_prior, sig_p, steps
        self.best_x = xs.copy()
        self.best_cost = np.full(n_start, np.inf)
        self.A_best = np.zeros((n_start, p, p))
        self.g_best = np.zeros((n_start, p))
        self.r_best: list[FloatArray | None] = [None] * n_start   # residuals and ∂r/∂p at each best iterate
        self.J_best: list[FloatArray | None] = [None] * n_start
        self.lam = np.full(n_start, 1e-3)

    def new_arc(self) -> FloatArray:
        """Restart the damping for a longer arc (costs are not comparable with the previous stage's);
        returns the iterates to evaluate next (the best ones)."""
        self.lam = np.full(self.best_cost.size, 1e-3)
        self.best_cost[:] = np.inf
        return self.best_x.copy()

    def step(self, k: int, block: FloatArray, xs: FloatArray, pidx: IntArray) -> bool:
        """Take start ``k``'s residuals at ``xs[k]`` and its difference columns (``block``, (1+p, m)),
        accept or reject the iterate, and put the next one in ``xs[k]``; True when it has converged."""
        Pp_inv, steps = self.Pp_inv, self.steps
        r0 = block[0]
        dp = xs[k, pidx] - self.p_prior
        c = float(r0 @ r0 + dp @ Pp_inv @ dp)
        done = True
        if c < self.best_cost[k]:       # accept: linearise here, relax the damping
            rel = (self.best_cost[k] - c) / max(c, 1.0)
            self.best_cost[k], self.best_x[k] = c, xs[k]
            # ∂r/∂p (p, m) by forward differences
            J = (block[1:] - r0[None, :]) / steps[:, None]
            self.A_best[k] = J @ J.T + Pp_inv
            self.r_best[k], self.J_best[k] = r0, J
            self.g_best[k] = -(J @ r0) - Pp_inv @ dp
            self.lam[k] = max(self.lam[k] / 5.0, 1e-7)
            if rel > 1e-4:
                done = False
        else:                           # reject: back to the best iterate, damp harder
            self.lam[k] = min(self.lam[k] * 10.0, 1e7)
            if self.lam[k] < 1e7:
                done = False
        A = self.A_best[k] + self.lam[k] * np.diag(np.diag(self.A_best[k]))
        try:
            delta = np.linalg.solve(A, self.g_best[k])
        except np.linalg.LinAlgError:
            delta = np.zeros(steps.size)
        xs[k] = self.best_x[k]
        xs[k, pidx] += delta
        if np.any(np.abs(delta) > 1e-4 * self.sig_p + 0.01 * steps):
            done = False
        return done


def _solution(process: Any, layout: Any, samples: Sequence[BatchSample], t0_s: float, x_prior: FloatArray,
              P_prior: FloatArray, Pp_inv: FloatArray, pidx: IntArray, lm: _Levenberg, m_total: int,
              iterations: int, consider_sigma_nT: FloatArray | None,
              covariance_scale: float, arrays: BatchArrays | None = None) -> BatchSolution:
    """The best start's fit: state, covariance (with the consider parameters' effect), χ²/dof, RMS."""
    cost = lm.best_cost
    p = pidx.size
    best = int(np.argmin(cost))
    if not math.isfinite(float(cost[best])) or not np.any(lm.A_best[best]):
        # no stage had three samples, or no iterate was ever accepted: no fit (rejected by its χ²)
        return BatchSolution(float(t0_s), x_prior.copy(), np.array(P_prior, dtype=np.float64), math.inf,
                             math.inf, len(samples), iterations, best, tuple(float(c) for c in cost))
    x0 = lm.best_x[best].copy()
    m = max(m_total, 1)
    data_chi2 = cost[best] - float((x0[pidx] - x_prior[pidx]) @ Pp_inv @ (x0[pidx] - x_prior[pidx]))
    chi2_dof = max(data_chi2, 0.0) / max(m - p, 1)
    rms = math.sqrt(max(data_chi2, 0.0) / m * float(np.mean([s.r_nT2 for s in samples])))
    P0 = np.array(P_prior, dtype=np.float64)
    P0[pidx, :] = 0.0
    P0[:, pidx] = 0.0
    A_inv = np.linalg.inv(lm.A_best[best])
    P0[np.ix_(pidx, pidx)] = A_inv * covariance_scale
    nc = int(getattr(layout, "n_field", 0))
    r_at, J_at = lm.r_best[best], lm.J_best[best]
    if consider_sigma_nT is not None and nc and r_at is not None and J_at is not None:
        _consider_covariance(process, layout, samples, t0_s, x0, pidx, r_at, J_at, A_inv,
                             np.asarray(consider_sigma_nT, dtype=np.float64), P0, covariance_scale, arrays)
    return BatchSolution(float(t0_s), x0, P0, float(chi2_dof), float(rms), len(samples), iterations, best,
                         tuple(float(c) for c in cost))

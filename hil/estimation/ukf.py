"""Unscented Kalman filter with augmented process noise (paper §II.C, eqs. 5–16), gated and repairable.

Design (the layer knows nothing of orbits; models are passed in):

* State of a filter: :class:`FilterState` ``(t_s, x (n,), P (n, n))`` plus update counters,
  serialisable to a dict of lists so a service can resume from it.
* Process model (duck-typed, :class:`ProcessModel`): ``propagate(x (N, n), w (N, q), t0_s, t1_s)
  -> (N, n)`` moves *all* sigma points in one call, with ``w`` the process-noise part of the augmented
  sigma points (held over the interval as the model defines it), and ``process_noise_cov(t0_s, t1_s, x)
  -> Q (q, q)``, the covariance of that w for this interval (``x`` the mean at ``t0_s``).
* Measurement model (:class:`MeasurementModel`): ``predict(x (N, n), t_s) -> (N, m)`` and
  ``measurement_noise_cov(t_s) -> R (m, m)``. Measurement noise is additive (not augmented).

One step:

``predict(t1_s)`` — augmented state ``xᵃ = [x; 0]``, ``Pᵃ = blkdiag(P, Q)``, L = n + q, 2L + 1 sigma
points (weights for L); propagated in one call, eqs. (7)–(8) give ``x̄, P̄``. From the *same* points
the smoother's cross-covariance ``C = Σ W^(c) (χ^x − x)(χ₁ − x̄)ᵀ`` (state part of the augmented
points) is formed and kept in the :class:`PredictRecord`.

``update(y, t_s)`` — by default (``sigma_update="redraw"``) sigma points are **drawn afresh** from
``(x̄, P̄)`` in n dimensions (weights for L = n, κ = "3-L" meaning 3 − n). Reasons: the update then
depends on the filter state only (a resumed filter gives bit-identical results), a repaired P̄ or
several predictions between updates never leave stale points, and the measurement model runs on
2n + 1 instead of 2(n + q) + 1 points. The paper's variant — measuring the propagated augmented points
themselves — is ``sigma_update="reuse"``; it falls back to redrawing (and says so in the result)
whenever the propagated points no longer represent the state. Eqs. (9)–(11) give ``ŷ, P_yy, P_xy``;
then ``S = P_yy + R`` (eq. 10), the NIS gate (:mod:`hil.estimation.gating`), and when accepted
``K = P_xy S⁻¹`` (a solve, never an inverse), ``x̂ = x̄ + Kν``, ``P̂ = P̄ − K S Kᵀ`` (eqs. 14–16).
A rejected sample changes nothing but the counters: the prediction stands.

Positive definiteness: every P̄ and P̂ is symmetrised and Cholesky-factored (the factor is what the
next sigma-point draw needs, so the check costs nothing extra). With the paper's α = 1, β = 2,
κ = 3 − L the sigma-point covariances are positive semi-definite in exact arithmetic despite the
negative centre weight (α²κ + βL ≥ 0, see :mod:`hil.estimation.sigma_points`), and so is
``P̄ − P_xy S⁻¹ P_xyᵀ`` (a Schur complement of the joint sigma-point covariance plus R); failures are
then rounding. When the factorisation fails anyway: in predict, first the negative centre term is
dropped (``P̄ − W₀^(c) d₀d₀ᵀ``, conservative, kind ``"negative_centre_term_dropped"``), then — and
in update — the correlation-space eigenvalue repair
(:func:`hil.estimation.sigma_points.repair_covariance`). Each
:class:`~hil.estimation.sigma_points.RepairRecord` goes into the step's result (``repairs``).
Note that positive definiteness is not consistency: a negative centre weight can make P̄ too *small*
(the covariance collapse docs/guide/scenarios.md describes for acquisition); that is what
``set_scaling(kappa=0)``
and underweighting are for.

Acquisition knobs (the rule for when to use them is orbit-specific and belongs to the caller):

* ``set_scaling(kappa=0.0)`` — positive weights (α = 1, κ = 0 → W₀^(m) = 0, W₀^(c) = β); switch back
  with ``set_scaling(kappa="3-L")``. Changes take effect at the next predict/update.
* measurement underweighting: ``S = s · ((1 + p) P_yy + R)`` with ``innovation_scale`` s ≥ 1
  (inflate the whole innovation covariance) and ``underweight_p`` p ≥ 0 (Lear's underweighting as
  analysed by Zanetti et al. 2009, "Underweighting nonlinear measurements", JGCD 33(5)). The same S is
  used for the gain, the covariance update ``P̂ = P̄ − K S Kᵀ = P̄ − P_xy S⁻¹ P_xyᵀ`` and the gate;
  the result also carries ``S_nominal = P_yy + R`` and ``nis_nominal``.
* ``state_constraint`` — optional ``f(x (n,)) -> (n,)`` applied to each posterior mean (e.g. bounds
  on B*); the result says when it changed the mean.

References: Julier & Uhlmann (2004) Proc. IEEE 92(3); Wan & van der Merwe (2000);
Roh, Park & Choi (2007) JSR 44(1) eqs. (5)–(16).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from hil.errors import EstimationError
from hil.estimation.filter_records import (
    FilterHistory,
    FilterState,
    MeasurementModel,
    PredictRecord,
    ProcessModel,
    UpdateResult,
)
from hil.estimation.gated_filter import UPDATE_TIME_TOLERANCE_S, GatedFilter
from hil.estimation.gating import GateConfig
from hil.estimation.sigma_points import (
    KAPPA_3_MINUS_L,
    RepairRecord,
    UnscentedWeights,
    augmented_sigma_points,
    correlation_min_eigenvalue,
    matrix_sqrt_psd,
    repair_covariance,
    sigma_points,
    try_cholesky,
    unscented_weights,
)

FloatArray = NDArray[np.float64]

__all__ = [
    "UPDATE_TIME_TOLERANCE_S",
    "FilterHistory",
    "FilterState",
    "MeasurementModel",
    "PredictRecord",
    "ProcessModel",
    "UnscentedKalmanFilter",
    "UpdateResult",
]


class UnscentedKalmanFilter(GatedFilter):
    """UKF with augmented process noise, scaled UT (α, β, κ), NIS gate and covariance repair.

    Parameters
    ----------
    process, measurement:
        Models per :class:`ProcessModel` / :class:`MeasurementModel`.
    state:
        Initial :class:`FilterState`.
    alpha, beta, kappa:
        Scaled-UT parameters; paper: 1, 2, ``"3-L"`` (κ = 3 − L for each sigma-point set's own L:
        n + q in predict, n in a redrawn update).
    sigma_update:
        ``"redraw"`` (default, see module docstring) or ``"reuse"`` (paper: measure the propagated
        augmented points).
    gate:
        :class:`~hil.estimation.gating.GateConfig` (default: χ² 0.9999, no warm-up).
    innovation_scale, underweight_p:
        Measurement underweighting, ``S = s((1 + p) P_yy + R)``; defaults off (1, 0).
    record_history:
        Keep a :class:`PredictRecord` per predict for :class:`~hil.estimation.smoother.UnscentedRTSSmoother`.
    state_constraint:
        Optional ``f(x (n,)) -> (n,)`` applied to posterior means.

    Examples
    --------
    A random walk observed directly::

        class RW:
            def propagate(self, x, w, t0, t1): return x + w
            def process_noise_cov(self, t0, t1, x): return np.eye(1) * (t1 - t0)
            def predict(self, x, t): return x
            def measurement_noise_cov(self, t): return np.eye(1)
        f = UnscentedKalmanFilter(RW(), RW(), FilterState(0.0, [0.0], [[1.0]]))
        r = f.step([0.3], 1.0)      # r.accepted, r.nis, r.K ...
    """

    _SIGMA_LABEL = "redrawn"

    def __init__(self, process: ProcessModel, measurement: MeasurementModel, state: FilterState, *,
                 alpha: float = 1.0, beta: float = 2.0, kappa: float | str = KAPPA_3_MINUS_L,
                 sigma_update: Literal["redraw", "reuse"] = "redraw", gate: GateConfig | None = None,
                 innovation_scale: float = 1.0, underweight_p: float = 0.0, record_history: bool = False,
                 state_constraint: Callable[[FloatArray], FloatArray] | None = None) -> None:
        if sigma_update not in ("redraw", "reuse"):
            raise EstimationError(f"sigma_update must be 'redraw' or 'reuse', got {sigma_update!r}")
        self.process = process
        self.sigma_update = sigma_update
        self._alpha = float(alpha)
        self._beta = float(beta)
        self._kappa: float | str = kappa
        self._wcache: dict[int, UnscentedWeights] = {}
        self._pending: tuple[FloatArray, UnscentedWeights] | None = None
        self._q_key = b""
        self._q_sqrt: FloatArray = np.zeros((0, 0))
        unscented_weights(len(np.asarray(state.x).reshape(-1)), alpha, beta, kappa)  # validate early
        super().__init__(measurement, state, gate=gate, innovation_scale=innovation_scale,
                         underweight_p=underweight_p, record_history=record_history,
                         state_constraint=state_constraint)

    # -------------------------------------------------------------- scaling
    @property
    def alpha(self) -> float:
        """Primary scaling α."""
        return self._alpha

    @property
    def beta(self) -> float:
        """Prior-distribution parameter β (2 for a Gaussian)."""
        return self._beta

    @property
    def kappa(self) -> float | str:
        """Secondary scaling κ as given (a number or ``"3-L"``)."""
        return self._kappa

    def set_scaling(self, alpha: float | None = None, beta: float | None = None,
                    kappa: float | str | None = None) -> None:
        """Change α, β and/or κ at run time (e.g. κ = 0 during acquisition, ``"3-L"`` after).

        Validated for the current state dimension; effective from the next predict/update.
        """
        a = self._alpha if alpha is None else float(alpha)
        b = self._beta if beta is None else float(beta)
        k = self._kappa if kappa is None else kappa
        unscented_weights(self._x.shape[0], a, b, k)
        self._alpha, self._beta, self._kappa = a, b, k
        self._wcache.clear()
        self._pending = None

    def weights(self, L: int) -> UnscentedWeights:
        """The (cached) weights for an L-dimensional sigma-point set with the current α, β, κ."""
        w = self._wcache.get(L)
        if w is None:
            w = unscented_weights(L, self._alpha, self._beta, self._kappa)
            self._wcache[L] = w
        return w

    def _on_new_state(self) -> None:
        self._pending = None

    # -------------------------------------------------------------- predict
    def predict(self, t1_s: float) -> PredictRecord | None:
        """Propagate to ``t1_s`` (eqs. 7–8 with augmented noise). None when ``t1_s`` is the state epoch.

        Raises :class:`~hil.errors.EstimationError` for a backwards step, a model output of the wrong
        shape or non-finite propagated points.
        """
        dt = self._check_predict_time(t1_s)
        if dt == 0.0:
            return None
        t0, t1 = self._t, float(t1_s)
        x = self._x
        n = x.shape[0]
        Sq = self._sqrt_q(np.asarray(self.process.process_noise_cov(t0, t1, x), dtype=float))
        q = Sq.shape[0]
        L = n + q
        wts = self.weights(L)
        chi_x, chi_w = augmented_sigma_points(x, self._chol, Sq, wts.gamma)
        X1 = np.asarray(self.process.propagate(chi_x, chi_w, t0, t1), dtype=float)
        if X1.shape != (2 * L + 1, n):
            raise EstimationError(f"process model returned shape {X1.shape}, expected {(2 * L + 1, n)}")
        x1 = wts.wm @ X1
        D = X1 - x1
        P1 = (D.T * wts.wc) @ D
        # C = Σ W^(c) (χ^x − x)(χ₁ − x̄)ᵀ: only points 1…n (+γ s_j) and L+1…L+n (−γ s_j) have χ^x ≠ x.
        C = (wts.w * wts.gamma) * (self._chol @ (D[1:n + 1] - D[L + 1:L + n + 1]))
        return self._conclude_predict(t1, X1, x1, P1, None, C, wts)

    def _conclude_predict(self, t1: float, X1: FloatArray, x1: FloatArray, P1: FloatArray,
                          chol: FloatArray | None, C: FloatArray | None, wts: UnscentedWeights
                          ) -> PredictRecord:
        """Set the prediction ``(x̄, P̄)`` at ``t1`` from the propagated points ``X1`` (2L + 1, n).

        ``chol``: P̄'s Cholesky factor, or None to have :func:`~hil.estimation.sigma_points.try_cholesky`
        check P̄ and, failing that, :meth:`_repair_predicted` repair it.  Keeps the points for a
        ``"reuse"`` update.
        """
        rep = None
        if chol is None:
            P1, chol = try_cholesky(P1, "predict")
            if chol is None:
                P1, chol, rep = self._repair_predicted(P1, X1[0] - x1, wts)
        rec = self._set_predicted(t1, x1, P1, chol, C, rep)
        self._pending = (X1, wts) if (self.sigma_update == "reuse" and rep is None) else None
        return rec

    def _sqrt_q(self, Q: FloatArray) -> FloatArray:
        """Square root of Q, cached on Q's bytes (models usually return the same Q every step)."""
        key = Q.tobytes() + bytes(Q.shape)
        if self._q_key != key:
            self._q_sqrt = matrix_sqrt_psd(Q)
            self._q_key = key
        return self._q_sqrt

    def _repair_predicted(self, P1: FloatArray, d0: FloatArray, wts: UnscentedWeights
                          ) -> tuple[FloatArray, FloatArray, RepairRecord]:
        """P̄ not positive definite: drop a negative centre term, else the generic eigenvalue repair.

        With ``W₀^(c) < 0`` the centre point's term ``W₀^(c) d₀ d₀ᵀ`` (``d₀ = χ₁,₀ − x̄``) is the only
        negative one; ``P̄ − W₀^(c) d₀ d₀ᵀ = Σ_{i≥1} W d_i d_iᵀ`` is positive semi-definite and larger
        than P̄ (conservative), and it keeps the sigma points' information. If that is still not
        positive definite (or W₀^(c) ≥ 0: rounding), :func:`repair_covariance` follows, with the
        previous variances as fallback for non-positive ones.
        """
        min_eig = correlation_min_eigenvalue(P1)
        if wts.wc[0] < 0.0:
            Pc, chol = try_cholesky(P1 - wts.wc[0] * np.outer(d0, d0), "predict")
            if chol is not None:
                d_old, d_new = np.diagonal(P1), np.diagonal(Pc)
                ok = d_old > 0.0
                rel = float(np.max(np.abs(d_new[ok] - d_old[ok]) / d_old[ok])) if np.any(ok) else math.inf
                return Pc, chol, RepairRecord("predict", "negative_centre_term_dropped", min_eig, 0, rel,
                                              int(np.count_nonzero(~ok)))
            P1 = Pc
        return repair_covariance(P1, "predict", fallback_variances=np.diagonal(self._P))

    # --------------------------------------------------------------- update
    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        x = self._x
        if self._pending is not None:
            X, wts = self._pending
            label = "reused"
            DX = X - x
        else:
            n = x.shape[0]
            wts = self.weights(n)
            X = sigma_points(x, self._chol, wts.gamma)
            label = "redrawn"
            DX = None
        Y = np.asarray(model.predict(X, t_s), dtype=float)
        N = X.shape[0]
        if Y.shape != (N, m):
            if Y.shape == (N,) and m == 1:
                Y = Y[:, None]
            else:
                raise EstimationError(f"measurement model returned shape {Y.shape}, expected {(N, m)}")
        y_pred = wts.wm @ Y
        DY = Y - y_pred
        Pyy = (DY.T * wts.wc) @ DY
        if DX is None:
            n = x.shape[0]
            Pxy = (wts.w * wts.gamma) * (self._chol @ (DY[1:n + 1] - DY[n + 1:]))
        else:
            Pxy = (DX.T * wts.wc) @ DY
        return y_pred, Pyy, Pxy, None, label

    def _posterior_cov(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray,
                       H: FloatArray | None) -> FloatArray:
        # eq. (15): P̄ − K S Kᵀ = P̄ − K P_xyᵀ (K S = P_xy).
        return self._P - K @ Pxy.T

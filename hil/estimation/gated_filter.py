"""The machinery the UKF and the EKF share: state, counters, gate, underweighting, history, update.

:class:`GatedFilter` holds the state ``(t, x, P)`` with its Cholesky factor, runs a measurement update
from the moments its subclass computes (``S``, the NIS gate of :mod:`hil.estimation.gating`, the
step detector, the gain by a solve, the posterior and its repair, the state constraint) and records
predictions for the smoothers.  :class:`~hil.estimation.ukf.UnscentedKalmanFilter` and
:class:`~hil.estimation.ekf.ExtendedKalmanFilter` implement the prediction and the measurement moments.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_solve

from hil.errors import EstimationError
from hil.estimation.filter_records import FilterHistory, FilterState, PredictRecord, UpdateResult, readonly
from hil.estimation.gating import (
    REASON_NONFINITE_MEASUREMENT,
    REASON_NONFINITE_PREDICTION,
    REASON_S_NOT_PD,
    REASON_STEP,
    GateConfig,
    GateDecision,
    InnovationGate,
    StepDetector,
)
from hil.estimation.sigma_points import RepairRecord, robust_cholesky

FloatArray = NDArray[np.float64]

__all__ = ["UPDATE_TIME_TOLERANCE_S", "GatedFilter"]

#: An update at ``t_s`` must match the state epoch to within this (else: predict first).
UPDATE_TIME_TOLERANCE_S = 1e-6


def _at_least(name: str, value: float, lo: float) -> float:
    """``value`` as a float when it is finite and ≥ ``lo``, else :class:`~hil.errors.EstimationError`."""
    v = float(value)
    if not (math.isfinite(v) and v >= lo):
        raise EstimationError(f"{name} must be ≥ {lo:g}, got {value!r}")
    return v


class GatedFilter(abc.ABC):
    """Shared machinery of the UKF and the EKF: state, counters, gate, underweighting, history.

    Subclasses implement ``predict`` and ``_measurement_moments`` and ``_posterior_cov``.
    Internal arrays are never modified in place (new arrays each step, stored read-only), so records
    can hold references instead of copies.
    """

    _SIGMA_LABEL = ""

    def __init__(self, measurement: Any, state: FilterState, *, gate: GateConfig | None,
                 innovation_scale: float, underweight_p: float, record_history: bool,
                 state_constraint: Callable[[FloatArray], FloatArray] | None) -> None:
        self.measurement = measurement
        self._gate = InnovationGate(gate if gate is not None else GateConfig())
        self._scale = 1.0
        self._p = 0.0
        self.innovation_scale = innovation_scale
        self.underweight_p = underweight_p
        self.record_history = bool(record_history)
        self.state_constraint = state_constraint
        #: Consider states (a slice of x, or None): a Schmidt filter's zero-gain rows, see _finish_update.
        self.consider: slice | None = None
        #: Persistent-step detector (hil.estimation.gating.StepDetector) or None; see _finish_update.
        self.step_detector: StepDetector | None = None
        self._steps: list[PredictRecord] = []
        self._t = 0.0
        self._x: FloatArray = np.zeros(0)
        self._P: FloatArray = np.zeros((0, 0))
        self._chol: FloatArray = np.zeros((0, 0))
        self._n_updates = 0
        self._n_rejected = 0
        self._n_consec = 0
        self.set_state(state)

    # ----------------------------------------------------------------- state
    @property
    def state(self) -> FilterState:
        """A snapshot of the current state (copies; resume with ``set_state`` or a new filter)."""
        return FilterState(self._t, self._x, self._P, self._n_updates, self._n_rejected, self._n_consec,
                           None if self.step_detector is None else self.step_detector.to_dict())

    def set_state(self, state: FilterState) -> RepairRecord | None:
        """Replace the state (e.g. resume). Returns the repair record if P had to be repaired."""
        P, Lc, rep = robust_cholesky(np.array(state.P, dtype=float), stage="set_state")
        self._t = float(state.t_s)
        self._x = readonly(np.array(state.x, dtype=float))
        self._P = readonly(P)
        self._chol = Lc
        self._n_updates = int(state.n_updates)
        self._n_rejected = int(state.n_rejected)
        self._n_consec = int(state.n_consecutive_rejected)
        if self.step_detector is not None:
            self.step_detector.load(state.step_detector)
        self._on_new_state()
        return rep

    def _on_new_state(self) -> None:  # noqa: B027 - an optional hook, a no-op unless overridden
        """Hook: invalidate anything derived from the previous state."""

    @property
    def t_s(self) -> float:
        """Epoch of the current state, s."""
        return self._t

    @property
    def x(self) -> FloatArray:
        """Current mean ``(n,)`` (read-only view)."""
        return self._x

    @property
    def P(self) -> FloatArray:
        """Current covariance ``(n, n)`` (read-only view)."""
        return self._P

    @property
    def n_updates(self) -> int:
        """Updates processed so far (as in :attr:`state`, without building a snapshot)."""
        return self._n_updates

    @property
    def n_rejected(self) -> int:
        """Rejections so far, any reason (as in :attr:`state`)."""
        return self._n_rejected

    # ------------------------------------------------------- gate & weighting
    @property
    def gate(self) -> GateConfig:
        """The gate settings (assign a new :class:`GateConfig` to change them)."""
        return self._gate.config

    @gate.setter
    def gate(self, config: GateConfig) -> None:
        self._gate = InnovationGate(config)

    @property
    def innovation_scale(self) -> float:
        """Factor s ≥ 1 on the innovation covariance, ``S = s((1 + p) P_yy + R)``; 1 = off."""
        return self._scale

    @innovation_scale.setter
    def innovation_scale(self, value: float) -> None:
        self._scale = _at_least("innovation_scale", value, 1.0)

    @property
    def underweight_p(self) -> float:
        """Underweighting p ≥ 0: ``S = s((1 + p) P_yy + R)`` (Lear/Zanetti); 0 = off."""
        return self._p

    @underweight_p.setter
    def underweight_p(self, value: float) -> None:
        self._p = _at_least("underweight_p", value, 0.0)

    # ---------------------------------------------------------------- history
    def history(self) -> FilterHistory:
        """The predictions recorded so far (``record_history=True``) and the current state."""
        return FilterHistory(tuple(self._steps), self.state)

    def clear_history(self) -> None:
        """Forget recorded predictions (e.g. after smoothing a window)."""
        self._steps.clear()

    # --------------------------------------------------------------- helpers
    def _check_predict_time(self, t1_s: float) -> float:
        dt = float(t1_s) - self._t
        if not math.isfinite(dt) or dt < 0.0:
            raise EstimationError(f"cannot predict from t={self._t!r} s to t={t1_s!r} s (backwards or "
                                  "non-finite); out-of-order samples must be rejected before the filter")
        return dt

    def _set_predicted(self, t1: float, x1: FloatArray, P1: FloatArray, chol: FloatArray,
                       C: FloatArray | None, rep: RepairRecord | None) -> PredictRecord:
        if self.consider is not None:  # constants: keep their means exact (the UT mean rounds at 1e-24)
            x1 = np.array(x1, dtype=float)
            x1[self.consider] = self._x[self.consider]
        rec = PredictRecord(self._t, t1, self._x, self._P, readonly(x1), readonly(P1),
                            None if C is None else readonly(C),
                            () if rep is None else (rep,))
        if self.record_history:
            self._steps.append(rec)
        self._t = t1
        self._x = rec.x1
        self._P = rec.P1
        self._chol = chol
        return rec

    @abc.abstractmethod
    def predict(self, t1_s: float) -> PredictRecord | None:
        """Propagate the state to ``t1_s`` (s since the epoch); None when it is already there."""

    def step(self, y: ArrayLike, t_s: float, model: Any = None, R: ArrayLike | None = None) -> UpdateResult:
        """``predict(t_s)`` then ``update(y, t_s, model, R)``."""
        self.predict(t_s)
        return self.update(y, t_s, model, R)

    def update(self, y: ArrayLike, t_s: float, model: Any = None, R: ArrayLike | None = None) -> UpdateResult:
        """Measurement update at the state epoch ``t_s`` (call :meth:`predict` first).

        ``y`` ``(m,)`` (or a scalar); ``model`` overrides the filter's measurement model for this
        sample; ``R`` ``(m, m)`` overrides ``model.measurement_noise_cov(t_s)``.
        """
        if abs(float(t_s) - self._t) > UPDATE_TIME_TOLERANCE_S:
            raise EstimationError(f"update at t={t_s!r} s but the state is at t={self._t!r} s: "
                                  "call predict(t) first (or use step)")
        mdl = self.measurement if model is None else model
        yv = (y if type(y) is np.ndarray and y.dtype == np.float64 and y.ndim == 1
              else np.asarray(y, dtype=float).reshape(-1))
        m = yv.shape[0]
        Rm = np.asarray(mdl.measurement_noise_cov(t_s) if R is None else R, dtype=float)
        if Rm.shape != (m, m):
            Rm = Rm.reshape(m, m)
        if not math.isfinite(sum(yv.tolist())):  # the sum: NaN/inf anywhere propagates into it
            return self._reject_early(REASON_NONFINITE_MEASUREMENT, m, yv, None)
        return self._update_checked(yv, Rm, mdl, float(t_s), m)

    def _update_checked(self, y: FloatArray, R: FloatArray, model: Any, t_s: float, m: int) -> UpdateResult:
        """The update of a checked measurement ``y`` (m,) with noise ``R`` (m, m): the moments, then
        :meth:`_finish_update`."""
        y_pred, Pyy, Pxy, H, label = self._measurement_moments(model, t_s, m)
        return self._finish_update(y, y_pred, Pyy, Pxy, R, H, label)

    @abc.abstractmethod
    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        """Predicted measurement, its covariance, the state–measurement cross-covariance, the
        Jacobian (None for the UKF) and a label of how they were computed."""

    @abc.abstractmethod
    def _posterior_cov(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray,
                       H: FloatArray | None) -> FloatArray:
        """The posterior covariance for gain ``K``."""

    def _posterior(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray, H: FloatArray | None,
                   nu: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, RepairRecord | None]:
        """Posterior ``(x̂ (n,), P̂ (n, n), its lower Cholesky factor, repair)`` of an accepted update
        (before the state constraint); ``K`` (n, m) already has the consider rows zeroed."""
        x1 = self._x + K @ nu
        if self.consider is None:
            P_post = self._posterior_cov(K, S, Pxy, Pyy, H)
        else:
            # any gain: P − K P_xyᵀ − P_xy Kᵀ + K S Kᵀ.  With the consider rows of K zeroed this leaves
            # P_cc unchanged, gives P_xc − K_x P_cyᵀ, and P_xx − P_xy,x S⁻¹ P_xy,xᵀ as without them.
            KS = K @ S
            P_post = self._P - K @ Pxy.T - Pxy @ K.T + KS @ K.T
        P1, chol, rep = robust_cholesky(P_post, stage="update", fallback_variances=np.diagonal(self._P))
        return x1, P1, chol, rep

    def _reject_early(self, reason: str, m: int, y: FloatArray, y_pred: FloatArray | None,
                      S: FloatArray | None = None, S_nom: FloatArray | None = None,
                      label: str = "") -> UpdateResult:
        self._n_rejected += 1
        self._n_consec += 1
        nan_m = np.full(m, math.nan)
        nan_mm = np.full((m, m), math.nan)
        yp = nan_m if y_pred is None else y_pred
        return UpdateResult(self._t, False, reason, math.nan, math.nan, m, y - yp, yp,
                            nan_mm if S is None else S, nan_mm if S_nom is None else S_nom, math.nan,
                            None, (), label or self._SIGMA_LABEL)

    def _finish_update(self, y: FloatArray, y_pred: FloatArray, Pyy: FloatArray, Pxy: FloatArray,
                       R: FloatArray, H: FloatArray | None, label: str) -> UpdateResult:
        m = y.shape[0]
        # NaN/inf anywhere propagates into the sum: one scalar test instead of three array scans
        if not math.isfinite(float(y_pred.sum() + Pyy.sum() + Pxy.sum())):
            return self._reject_early(REASON_NONFINITE_PREDICTION, m, y, y_pred, label=label)
        nu = y - y_pred
        S_nom = Pyy + R
        weighted = self._scale != 1.0 or self._p != 0.0
        S = self._scale * ((1.0 + self._p) * Pyy + R) if weighted else S_nom
        if m == 1:
            s = float(S[0, 0])
            if not s > 0.0:
                return self._reject_early(REASON_S_NOT_PD, m, y, y_pred, S, S_nom, label)
            nis = float(nu[0] * nu[0] / s)
            nis_nom = float(nu[0] * nu[0] / S_nom[0, 0]) if weighted else nis
            cho = None
        else:
            try:
                cho = np.linalg.cholesky(S)
            except np.linalg.LinAlgError:
                return self._reject_early(REASON_S_NOT_PD, m, y, y_pred, S, S_nom, label)
            z = np.linalg.solve(cho, nu)
            nis = float(z @ z)
            if weighted:
                try:
                    zn = np.linalg.solve(np.linalg.cholesky(S_nom), nu)
                    nis_nom = float(zn @ zn)
                except np.linalg.LinAlgError:
                    nis_nom = math.nan
            else:
                nis_nom = nis
        dec, reason = self._gate_decision(nis, m, nu, s if cho is None else cho)
        if reason is not None:
            return UpdateResult(self._t, False, reason, nis, dec.threshold, m, nu, y_pred, S, S_nom,
                                nis_nom, None, (), label)
        # K = P_xy S⁻¹ (eq. 16) by a solve: S Kᵀ = P_xyᵀ.
        K = Pxy / s if cho is None else cho_solve((cho, True), Pxy.T, check_finite=False).T
        if self.consider is not None:  # Schmidt: the consider parameters get no gain
            K = K.copy()
            K[self.consider] = 0.0
        x1, P1, chol, rep = self._posterior(K, S, Pxy, Pyy, H, nu)
        constrained = self._commit(x1, P1, chol)
        return UpdateResult(self._t, True, dec.reason, nis, dec.threshold, m, nu, y_pred, S, S_nom, nis_nom,
                            K, () if rep is None else (rep,), label, constrained)

    def _gate_decision(self, nis: float, m: int, nu: FloatArray, s_or_cho: Any
                       ) -> tuple[GateDecision, str | None]:
        """The gate's decision on an update of NIS ``nis`` and the step detector's on its innovation
        ``nu`` (m,) whitened by ``s_or_cho`` (S as a float when m = 1, else the lower Cholesky factor of
        S), with the counters: ``(decision, None)`` when accepted, else ``(decision, the rejection's
        reason)``."""
        dec = self._gate.decide(nis, m, self._n_updates)
        warm = self._n_updates >= self._gate.config.warmup_updates
        self._n_updates += 1
        accepted, reason = dec.accepted, dec.reason
        if accepted and self.step_detector is not None and warm:
            z = (nu / math.sqrt(s_or_cho) if isinstance(s_or_cho, float)
                 else np.linalg.solve(s_or_cho, nu))  # whitened: L⁻¹ν
            if self.step_detector.observe(z):
                accepted, reason = False, REASON_STEP
        if not accepted:
            self._n_rejected += 1
            self._n_consec += 1
            return dec, reason
        self._n_consec = 0
        return dec, None

    def _commit(self, x1: FloatArray, P1: FloatArray, chol: FloatArray) -> bool:
        """Make the posterior ``(x̂, P̂, its factor)`` of an accepted update the state, ``x̂`` through the
        state constraint; True when that changed it."""
        constrained = False
        if self.state_constraint is not None:
            xc = np.asarray(self.state_constraint(x1), dtype=float)
            constrained = xc is not x1 and not np.array_equal(xc, x1)  # identity: unchanged, no compare
            x1 = xc
        self._x = readonly(x1)
        self._P = readonly(P1)
        self._chol = chol
        self._on_new_state()
        return constrained

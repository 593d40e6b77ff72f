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
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_solve

from hil.errors import DataError, EstimationError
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
from hil.estimation.sigma_points import (
    KAPPA_3_MINUS_L,
    RepairRecord,
    UnscentedWeights,
    augmented_sigma_points,
    correlation_min_eigenvalue,
    matrix_sqrt_psd,
    repair_covariance,
    robust_cholesky,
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

#: An update at ``t_s`` must match the state epoch to within this (else: predict first).
UPDATE_TIME_TOLERANCE_S = 1e-6

_STATE_KEYS = ("t_s", "x", "P", "n_updates", "n_rejected", "n_consecutive_rejected", "step_detector")


class ProcessModel(Protocol):
    """What the UKF needs from a dynamics model (eq. 5, x_{k+1} = F(x_k, w_k, t_k))."""

    def propagate(self, x: FloatArray, w: FloatArray, t0_s: float, t1_s: float) -> FloatArray:
        """All sigma points at once: ``x`` ``(N, n)``, ``w`` ``(N, q)`` → ``(N, n)`` at ``t1_s``."""
        ...

    def process_noise_cov(self, t0_s: float, t1_s: float, x: FloatArray) -> FloatArray:
        """Covariance ``Q`` ``(q, q)`` of the ``w`` fed to :meth:`propagate` over ``[t0_s, t1_s]``;
        ``x`` ``(n,)`` is the mean at ``t0_s`` (for a noise defined in a frame that moves with it)."""
        ...


class MeasurementModel(Protocol):
    """What the UKF needs from a measurement model (eq. 6, y = h(x, t) + η)."""

    def predict(self, x: FloatArray, t_s: float) -> FloatArray:
        """``h`` at all sigma points: ``x`` ``(N, n)`` → ``(N, m)`` (``(N,)`` accepted for m = 1)."""
        ...

    def measurement_noise_cov(self, t_s: float) -> FloatArray:
        """Additive measurement noise covariance ``R`` ``(m, m)`` (a scalar is fine for m = 1)."""
        ...


def _readonly(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class FilterState:
    """Everything a filter needs to resume: epoch, mean, covariance and the gate's counters.

    ``t_s``: epoch in seconds on the caller's time scale (the filter only takes differences);
    ``x`` ``(n,)``; ``P`` ``(n, n)``; ``n_updates``: updates processed (accepted + rejected by the
    gate; drives the warm-up); ``n_rejected``: rejections for any reason;
    ``n_consecutive_rejected``: rejections since the last accepted update; ``step_detector``: the
    :class:`~hil.estimation.gating.StepDetector` state (its ``to_dict``; None without one). Arrays are
    copied and made read-only on construction.
    """

    t_s: float
    x: FloatArray
    P: FloatArray
    n_updates: int = 0
    n_rejected: int = 0
    n_consecutive_rejected: int = 0
    step_detector: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        x = np.array(self.x, dtype=float).reshape(-1)
        P = np.array(self.P, dtype=float)
        n = x.shape[0]
        if P.shape != (n, n):
            raise DataError(f"filter state: P has shape {P.shape}, expected ({n}, {n}) for x of size {n}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P)) and math.isfinite(self.t_s)):
            raise DataError("filter state has non-finite t_s, x or P")
        object.__setattr__(self, "t_s", float(self.t_s))
        object.__setattr__(self, "x", _readonly(x))
        object.__setattr__(self, "P", _readonly(P))

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.x.shape[0])

    def to_dict(self) -> dict[str, Any]:
        """Dict of plain floats/lists/ints (JSON/msgpack-safe; floats round-trip exactly)."""
        d = {"t_s": self.t_s, "x": self.x.tolist(), "P": self.P.tolist(), "n_updates": self.n_updates,
             "n_rejected": self.n_rejected, "n_consecutive_rejected": self.n_consecutive_rejected}
        if self.step_detector is not None:
            d["step_detector"] = self.step_detector
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FilterState:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise :class:`~hil.errors.DataError`."""
        unknown = sorted(set(d) - set(_STATE_KEYS))
        if unknown:
            raise DataError(f"filter state: unknown keys {unknown}; allowed: {list(_STATE_KEYS)}")
        missing = [k for k in ("t_s", "x", "P") if k not in d]
        if missing:
            raise DataError(f"filter state: missing keys {missing}")
        return cls(t_s=float(d["t_s"]), x=np.asarray(d["x"], dtype=float), P=np.asarray(d["P"], dtype=float),
                   n_updates=int(d.get("n_updates", 0)), n_rejected=int(d.get("n_rejected", 0)),
                   n_consecutive_rejected=int(d.get("n_consecutive_rejected", 0)),
                   step_detector=d.get("step_detector"))


@dataclass(frozen=True, slots=True)
class PredictRecord:
    """One prediction ``t0_s → t1_s``: what the RTS smoothers need (Särkkä 2008, eq. 10–11).

    ``x0, P0``: the filter's (posterior) state at ``t0_s``; ``x1, P1``: the prediction at ``t1_s``;
    ``C`` ``(n, n)``: cross-covariance ``Cov(x(t0), x(t1))`` — UKF: ``Σ W^(c) (χ^x − x0)(χ₁ − x1)ᵀ``
    from the same sigma points; EKF: ``P0 Φᵀ``. ``repairs``: covariance repairs made on ``P1``.
    """

    t0_s: float
    t1_s: float
    x0: FloatArray
    P0: FloatArray
    x1: FloatArray
    P1: FloatArray
    C: FloatArray
    repairs: tuple[RepairRecord, ...] = ()


@dataclass(frozen=True, slots=True)
class FilterHistory:
    """Contiguous predictions (``steps[k].t1_s == steps[k+1].t0_s``) and the state after the last one."""

    steps: tuple[PredictRecord, ...]
    final: FilterState


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """Record of one measurement update (for ``/estimate/residual``; docs/guide/service.md).

    ``accepted``/``reason``/``nis``/``threshold``/``dof``: the gate's decision
    (:mod:`hil.estimation.gating`); ``innovation`` ν = y − ŷ ``(m,)``; ``y_pred`` ŷ ``(m,)``;
    ``S`` the innovation covariance used (gain, NIS, gate) ``(m, m)``; ``S_nominal`` = P_yy + R and
    ``nis_nominal`` with it (differ from S, nis only under underweighting); ``K`` the gain ``(n, m)``
    (None when rejected); ``repairs``: covariance repairs in this update; ``sigma_points``:
    ``"redrawn"``, ``"reused"`` (UKF) or ``"linearised"`` (EKF); ``constrained``: the state
    constraint changed the posterior mean. Arrays are NaN-filled when the data never reached the model.
    """

    t_s: float
    accepted: bool
    reason: str
    nis: float
    threshold: float
    dof: int
    innovation: FloatArray
    y_pred: FloatArray
    S: FloatArray
    S_nominal: FloatArray
    nis_nominal: float
    K: FloatArray | None
    repairs: tuple[RepairRecord, ...]
    sigma_points: str
    constrained: bool = False

    @property
    def decision(self) -> GateDecision:
        """The gate decision part of this record."""
        return GateDecision(self.accepted, self.reason, self.nis, self.threshold, self.dof)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (NaN stays float NaN; the JSON writer decides how to encode it)."""
        return {"t_s": self.t_s, "accepted": self.accepted, "reason": self.reason, "nis": self.nis,
                "threshold": self.threshold, "dof": self.dof, "innovation": self.innovation.tolist(),
                "y_pred": self.y_pred.tolist(), "S": self.S.tolist(), "S_nominal": self.S_nominal.tolist(),
                "nis_nominal": self.nis_nominal, "K": None if self.K is None else self.K.tolist(),
                "repairs": [r.to_dict() for r in self.repairs], "sigma_points": self.sigma_points,
                "constrained": self.constrained}


class _GatedFilter:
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
        self._x = _readonly(np.array(state.x, dtype=float))
        self._P = _readonly(P)
        self._chol = Lc
        self._n_updates = int(state.n_updates)
        self._n_rejected = int(state.n_rejected)
        self._n_consec = int(state.n_consecutive_rejected)
        if self.step_detector is not None:
            self.step_detector.load(state.step_detector)
        self._on_new_state()
        return rep

    def _on_new_state(self) -> None:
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
        v = float(value)
        if not (math.isfinite(v) and v >= 1.0):
            raise EstimationError(f"innovation_scale must be ≥ 1, got {value!r}")
        self._scale = v

    @property
    def underweight_p(self) -> float:
        """Underweighting p ≥ 0: ``S = s((1 + p) P_yy + R)`` (Lear/Zanetti); 0 = off."""
        return self._p

    @underweight_p.setter
    def underweight_p(self, value: float) -> None:
        v = float(value)
        if not (math.isfinite(v) and v >= 0.0):
            raise EstimationError(f"underweight_p must be ≥ 0, got {value!r}")
        self._p = v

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
                       C: FloatArray, rep: RepairRecord | None) -> PredictRecord:
        if self.consider is not None:  # constants: keep their means exact (the UT mean rounds at 1e-24)
            x1 = np.array(x1, dtype=float)
            x1[self.consider] = self._x[self.consider]
        rec = PredictRecord(self._t, t1, self._x, self._P, _readonly(x1), _readonly(P1), _readonly(C),
                            () if rep is None else (rep,))
        if self.record_history:
            self._steps.append(rec)
        self._t = t1
        self._x = rec.x1
        self._P = rec.P1
        self._chol = chol
        return rec

    def predict(self, t1_s: float) -> PredictRecord | None:  # pragma: no cover - abstract
        raise NotImplementedError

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
        yv = np.asarray(y, dtype=float).reshape(-1)
        m = yv.shape[0]
        Rm = np.asarray(mdl.measurement_noise_cov(t_s) if R is None else R, dtype=float).reshape(m, m)
        if not math.isfinite(float(yv.sum())):
            return self._reject_early(REASON_NONFINITE_MEASUREMENT, m, yv, None)
        y_pred, Pyy, Pxy, H, label = self._measurement_moments(mdl, float(t_s), m)
        return self._finish_update(yv, y_pred, Pyy, Pxy, Rm, H, label)

    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        raise NotImplementedError  # pragma: no cover

    def _posterior_cov(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray,
                       H: FloatArray | None) -> FloatArray:
        raise NotImplementedError  # pragma: no cover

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
        dec = self._gate.decide(nis, m, self._n_updates)
        warm = self._n_updates >= self._gate.config.warmup_updates
        self._n_updates += 1
        accepted, reason = dec.accepted, dec.reason
        if accepted and self.step_detector is not None and warm:
            z = nu / math.sqrt(s) if cho is None else np.linalg.solve(cho, nu)  # whitened: L⁻¹ν
            if self.step_detector.observe(z):
                accepted, reason = False, REASON_STEP
        if not accepted:
            self._n_rejected += 1
            self._n_consec += 1
            return UpdateResult(self._t, False, reason, nis, dec.threshold, m, nu, y_pred, S, S_nom,
                                nis_nom, None, (), label)
        self._n_consec = 0
        # K = P_xy S⁻¹ (eq. 16) by a solve: S Kᵀ = P_xyᵀ.
        K = Pxy / s if cho is None else cho_solve((cho, True), Pxy.T, check_finite=False).T
        if self.consider is not None:  # Schmidt: the consider parameters get no gain
            K = K.copy()
            K[self.consider] = 0.0
        x1, P1, chol, rep = self._posterior(K, S, Pxy, Pyy, H, nu)
        constrained = False
        if self.state_constraint is not None:
            xc = np.asarray(self.state_constraint(x1), dtype=float)
            constrained = xc is not x1 and not np.array_equal(xc, x1)  # identity: unchanged, no compare
            x1 = xc
        self._x = _readonly(x1)
        self._P = _readonly(P1)
        self._chol = chol
        self._on_new_state()
        return UpdateResult(self._t, True, dec.reason, nis, dec.threshold, m, nu, y_pred, S, S_nom, nis_nom,
                            K, () if rep is None else (rep,), label, constrained)


class UnscentedKalmanFilter(_GatedFilter):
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
        P1, chol = try_cholesky(P1, "predict")
        rep = None
        if chol is None:
            P1, chol, rep = self._repair_predicted(P1, D[0], wts)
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

"""The filters' model contracts and records: state, prediction, history, update result.

:class:`ProcessModel` and :class:`MeasurementModel` are what
:class:`~hil.estimation.ukf.UnscentedKalmanFilter` needs of its models; :class:`FilterState` is
everything a filter needs to resume (serialisable to a dict of lists), :class:`PredictRecord` one
prediction as the smoothers need it, :class:`FilterHistory` a run of them, :class:`UpdateResult` one
measurement update (the gate's decision, innovation, gain, repairs).
Arrays in records are read-only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from hil.errors import DataError
from hil.estimation.gating import GateDecision
from hil.estimation.sigma_points import RepairRecord

FloatArray = NDArray[np.float64]

__all__ = [
    "FilterHistory",
    "FilterState",
    "MeasurementModel",
    "PredictRecord",
    "ProcessModel",
    "UpdateResult",
    "readonly",
]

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


def readonly(a: FloatArray) -> FloatArray:
    """``a`` itself, made read-only."""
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
        object.__setattr__(self, "x", readonly(x))
        object.__setattr__(self, "P", readonly(P))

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
    from the same sigma points; EKF: ``P0 Φᵀ``; None where the compiled UKF does not record its history
    (it is computed for the smoother only). ``repairs``: covariance repairs made on ``P1``.
    """

    t0_s: float
    t1_s: float
    x0: FloatArray
    P0: FloatArray
    x1: FloatArray
    P1: FloatArray
    C: FloatArray | None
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

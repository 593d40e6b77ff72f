"""Extended Kalman filter with the UKF's interfaces, gate, underweighting and records (paper Table 5).

Model contract (in addition to the UKF's, so one model object can serve both filters):

* process: ``propagate_with_stm(x (n,), t0_s, t1_s) -> (x1 (n,), Phi (n, n), Gamma (n, q))`` with
  ``x1 = F(x, 0)``, ``Phi = ∂F/∂x`` and ``Gamma = ∂F/∂w`` at ``w = 0`` — the *same* ``w`` (and the
  same ``process_noise_cov(t0_s, t1_s, x) -> Q (q, q)``) the UKF augments with. The EKF forms the
  discrete process noise itself, ``Q_d = Γ Q Γᵀ``, so UKF and EKF share one tuning and agree exactly
  on a linear model. (A model whose w is continuous white noise can return a Γ with
  ``Γ Q Γᵀ ≈ ∫ Φ G Q_c Gᵀ Φᵀ dt``, e.g. a Cholesky factor of that integral with ``Q = I``.)
* measurement: ``predict_with_jacobian(x (n,), t_s) -> (y (m,), H (m, n))`` and
  ``measurement_noise_cov(t_s) -> R (m, m)``.

Equations: ``x̄ = F(x̂, 0)``, ``P̄ = Φ P Φᵀ + Γ Q Γᵀ``; ``S = H P̄ Hᵀ + R`` (or underweighted
``S = s((1 + p) H P̄ Hᵀ + R)``), ``K = P̄ Hᵀ S⁻¹`` (solve), ``x̂ = x̄ + K ν`` and the Joseph form

    P̂ = (I − K H) P̄ (I − K H)ᵀ + K R_eff Kᵀ,   R_eff = S − H P̄ Hᵀ,

which is ``R`` without underweighting; with it, ``R_eff`` makes the Joseph form equal
``P̄ − K S Kᵀ`` (the UKF's eq. 15 and Lear's underweighted update) while keeping its symmetric,
positive-semidefinite structure. The smoother cross-covariance is ``C = P Φᵀ``, so
:class:`~hil.estimation.smoother.UnscentedRTSSmoother` on an EKF history is the classical RTS smoother.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from hil.errors import EstimationError
from hil.estimation.filter_records import FilterHistory, FilterState, PredictRecord, UpdateResult
from hil.estimation.gated_filter import GatedFilter
from hil.estimation.gating import GateConfig
from hil.estimation.sigma_points import robust_cholesky

FloatArray = NDArray[np.float64]

__all__ = [
    "ExtendedKalmanFilter",
    "FilterHistory",
    "FilterState",
    "LinearisedMeasurementModel",
    "LinearisedProcessModel",
    "PredictRecord",
    "UpdateResult",
]


class LinearisedProcessModel(Protocol):
    """Dynamics with a state-transition matrix and noise-input matrix (see module docstring)."""

    def propagate_with_stm(self, x: FloatArray, t0_s: float, t1_s: float
                           ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(x1 (n,), Phi (n, n), Gamma (n, q))`` at ``w = 0``."""
        ...

    def process_noise_cov(self, t0_s: float, t1_s: float, x: FloatArray) -> FloatArray:
        """``Q`` ``(q, q)`` of the w that Gamma maps; ``x`` ``(n,)`` is the mean at ``t0_s``."""
        ...


class LinearisedMeasurementModel(Protocol):
    """Measurement with its Jacobian."""

    def predict_with_jacobian(self, x: FloatArray, t_s: float) -> tuple[FloatArray, FloatArray]:
        """``(y (m,), H (m, n))``."""
        ...

    def measurement_noise_cov(self, t_s: float) -> FloatArray:
        """``R`` ``(m, m)``."""
        ...


class ExtendedKalmanFilter(GatedFilter):
    """EKF: same state, gate, underweighting, history and result records as the UKF.

    Parameters as :class:`~hil.estimation.ukf.UnscentedKalmanFilter` minus the sigma-point ones.
    """

    _SIGMA_LABEL = "linearised"

    def __init__(self, process: LinearisedProcessModel, measurement: LinearisedMeasurementModel,
                 state: FilterState, *, gate: GateConfig | None = None, innovation_scale: float = 1.0,
                 underweight_p: float = 0.0, record_history: bool = False,
                 state_constraint: Callable[[FloatArray], FloatArray] | None = None) -> None:
        self.process = process
        super().__init__(measurement, state, gate=gate, innovation_scale=innovation_scale,
                         underweight_p=underweight_p, record_history=record_history,
                         state_constraint=state_constraint)

    def predict(self, t1_s: float) -> PredictRecord | None:
        """Propagate mean and covariance to ``t1_s``; None when ``t1_s`` is the state epoch."""
        dt = self._check_predict_time(t1_s)
        if dt == 0.0:
            return None
        t0, t1 = self._t, float(t1_s)
        n = self._x.shape[0]
        x1, Phi, Gamma = self.process.propagate_with_stm(self._x, t0, t1)
        x1 = np.array(x1, dtype=float).reshape(n)
        Phi = np.asarray(Phi, dtype=float)
        Gamma = np.asarray(Gamma, dtype=float)
        Q = np.asarray(self.process.process_noise_cov(t0, t1, self._x), dtype=float)
        if Phi.shape != (n, n) or Gamma.shape != (n, Q.shape[0]):
            raise EstimationError(f"propagate_with_stm returned Phi {Phi.shape}, Gamma {Gamma.shape}; "
                                  f"expected ({n}, {n}) and ({n}, {Q.shape[0]})")
        C = self._P @ Phi.T
        P1 = Phi @ C + Gamma @ Q @ Gamma.T
        P1, chol, rep = robust_cholesky(P1, stage="predict", fallback_variances=np.diagonal(self._P))
        return self._set_predicted(t1, x1, P1, chol, C, rep)

    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        n = self._x.shape[0]
        y_pred, H = model.predict_with_jacobian(self._x, t_s)
        y_pred = np.asarray(y_pred, dtype=float).reshape(m)
        H = np.asarray(H, dtype=float).reshape(m, n)
        PHt = self._P @ H.T
        return y_pred, H @ PHt, PHt, H, "linearised"

    def _posterior_cov(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray,
                       H: FloatArray | None) -> FloatArray:
        assert H is not None
        A = np.eye(K.shape[0]) - K @ H
        R_eff = S - Pyy
        return A @ self._P @ A.T + K @ R_eff @ K.T

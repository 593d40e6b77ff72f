"""Unscented Rauch–Tung–Striebel smoother (Särkkä 2008) on a recorded filter history.

Särkkä, S. (2008), "Unscented Rauch–Tung–Striebel smoother", IEEE Trans. Automatic Control 53(3),
845–849. For each recorded prediction ``t_k → t_{k+1}`` the filter kept (see
:class:`~hil.estimation.ukf.PredictRecord`) the posterior ``(m_k, P_k)``, the prediction
``(m⁻_{k+1}, P⁻_{k+1})`` and, from the *same* sigma points, the cross-covariance

    C_{k+1} = Σ_i W_i^(c) (χ^x_{k,i} − m_k)(χ⁻_{k+1,i} − m⁻_{k+1})ᵀ

(state part of the augmented sigma points; with additive/augmented process noise the noise points
have ``χ^x = m_k`` and contribute nothing). Backwards from the last filtered state:

    G_k   = C_{k+1} (P⁻_{k+1})⁻¹                    (a Cholesky solve, not an inverse)
    m^s_k = m_k + G_k (m^s_{k+1} − m⁻_{k+1})
    P^s_k = P_k + G_k (P^s_{k+1} − P⁻_{k+1}) G_kᵀ

On a linear-Gaussian model this is the RTS smoother exactly; on an EKF history (``C = P Φᵀ``) it is
the classical extended RTS smoother. Rejected samples simply leave ``m_{k+1} = m⁻_{k+1}``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve

from hil.errors import EstimationError
from hil.estimation.sigma_points import robust_cholesky, symmetrise
from hil.estimation.ukf import FilterHistory

FloatArray = NDArray[np.float64]

__all__ = ["SmoothedTrack", "UnscentedRTSSmoother"]

#: Tolerance on the contiguity of recorded steps (t1 of one = t0 of the next), s.
_TIME_TOL_S = 1e-6


@dataclass(frozen=True, slots=True)
class SmoothedTrack:
    """Smoothed estimates at every recorded epoch.

    ``t_s`` ``(K+1,)``, ``x`` ``(K+1, n)``, ``P`` ``(K+1, n, n)``.

    Index 0 is the start of the first recorded prediction; index K is the filter's final state
    (where smoothed = filtered).
    """

    t_s: FloatArray
    x: FloatArray
    P: FloatArray


class UnscentedRTSSmoother:
    """Fixed-interval smoother over a :class:`~hil.estimation.ukf.FilterHistory`.

    Usage::

        ukf = UnscentedKalmanFilter(..., record_history=True)
        for y, t in samples: ukf.step(y, t)
        track = UnscentedRTSSmoother().smooth(ukf.history())
    """

    def smooth(self, history: FilterHistory) -> SmoothedTrack:
        """Run the backward recursion. Raises :class:`~hil.errors.EstimationError` if not contiguous."""
        steps = history.steps
        K = len(steps)
        final = history.final
        n = final.n
        t = np.empty(K + 1)
        xs = np.empty((K + 1, n))
        Ps = np.empty((K + 1, n, n))
        t[K] = final.t_s
        xs[K] = final.x
        Ps[K] = final.P
        if K == 0:
            return SmoothedTrack(t, xs, Ps)
        if abs(steps[-1].t1_s - final.t_s) > _TIME_TOL_S:
            raise EstimationError(f"history: last step ends at {steps[-1].t1_s} s but the final state is at "
                                  f"{final.t_s} s (was record_history switched off?)")
        for k in range(K - 1, -1, -1):
            st = steps[k]
            if k + 1 < K and abs(steps[k + 1].t0_s - st.t1_s) > _TIME_TOL_S:
                raise EstimationError(f"history: gap between step {k} (ends {st.t1_s} s) and step {k + 1} "
                                      f"(starts {steps[k + 1].t0_s} s)")
            try:
                cf = cho_factor(st.P1, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                _, Lc, _ = robust_cholesky(st.P1, stage="smoother")
                cf = (Lc, True)
            if st.C is None:
                raise EstimationError(f"history: step {k} has no cross-covariance (it was not recorded: "
                                      "record_history must be on while the filter runs)")
            Gt = cho_solve(cf, st.C.T, check_finite=False)  # Gᵀ = P⁻⁻¹ Cᵀ
            G = Gt.T
            t[k] = st.t0_s
            xs[k] = st.x0 + G @ (xs[k + 1] - st.x1)
            Ps[k] = symmetrise(st.P0 + G @ (Ps[k + 1] - st.P1) @ Gt)
        return SmoothedTrack(t, xs, Ps)

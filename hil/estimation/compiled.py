"""The orbit filters' step compiled end to end: UKF and EKF with the interfaces of the numpy reference.

:class:`CompiledUKF` and :class:`CompiledEKF` are drop-in subclasses of
:class:`~hil.estimation.ukf.UnscentedKalmanFilter` and :class:`~hil.estimation.ekf.ExtendedKalmanFilter`
(same constructor, state, gate, step detector, consider states, underweighting, scaling, history).
What changes is *how* a step is computed when the models are the orbit filter's own
(:class:`~hil.estimation.orbit_process.OrbitProcessModel` and a
:class:`~hil.estimation.field_measurement.FieldMeasurementModel`): each part of the step is one numba
kernel call on arrays, with no per-step small-array numpy work between them.

* **UKF predict** (:func:`~hil.estimation.compiled_ukf.ukf_predict_kernel`): the augmented sigma points
  ``[x; w]`` (eqs. 7–8), RK4 of all points (the forces of :mod:`hil.estimation.compiled_forces`), the
  weighted mean, covariance and smoother cross-covariance, and the Cholesky factor of P̄
  (:mod:`hil.estimation.compiled_ukf` for the details, among them the exact reuse of the centre
  point's integration).
* **UKF update** (:func:`~hil.estimation.compiled_ukf.ukf_update_kernel`): redrawn sigma points, |B|
  (or B) of the IGRF synthesis (once per distinct position) plus the field-model corrections (the
  sparse unit-coefficient entries and the rotation's synthesis of
  :class:`~hil.estimation.field_measurement.CorrectionTables`, contracted with the same solid
  harmonics), bias and ring current at every point, ``ŷ, P_yy, P_xy`` (eqs. 9–11).  A scalar
  measurement runs the whole update up to the gate in one call
  (:func:`~hil.estimation.compiled_ukf.ukf_scalar_update_kernel`: the moments, ν, S, the NIS, the gain
  and the posterior as if accepted); the gate, the step detector and the state constraint then decide
  in Python as for the reference.
* **EKF predict** (:func:`~hil.estimation.compiled_ekf.ekf_predict_kernel`): state and variational
  equations by the same RK4, Φ and Γ assembled, ``P̄ = Φ P Φᵀ + Γ Q Γᵀ``, ``C = P Φᵀ``, Cholesky.
  **EKF update** (:func:`~hil.estimation.compiled_ekf.ekf_measurement_kernel`): ``h``, ``H`` (analytic
  field gradient, ring current), ``H P̄ Hᵀ`` and ``P̄ Hᵀ``; with field-model corrections
  (:func:`~hil.estimation.compiled_ekf.ekf_corrected_measurement_kernel`) their unit fields are the
  columns of H and, as in the reference, the central difference of their sum over ±1 m enters its
  position columns.
* **Posterior** (:func:`~hil.estimation.compiled_ukf.ukf_posterior_kernel`,
  :func:`~hil.estimation.compiled_ekf.ekf_posterior_kernel`): ``x̂ = x̄ + K ν``, ``P̂`` (eq. 15, the
  Schmidt form with consider states, or the EKF's Joseph form), symmetrised and factored.

The per-prediction geometry (J2000→ITRF matrices, Sun, Moon at the RK4 stage times) is held in
arrays by cadence (:class:`~hil.estimation.compiled_stages.StageArrays`): on a miss the stage times of
the next ``ahead`` predictions at the same interval are looked up in one call of the shared
:class:`~hil.estimation.orbit_process.EnvironmentCache`, whose values depend on the time alone, so
they are exactly the reference's.  The per-sample rotation and IGRF synthesis coefficients come from
the measurement model's own per-sample cache (vectorised ahead by cadence), handed to the kernels by
:meth:`~hil.estimation.field_measurement.FieldMeasurementModel.kernel_inputs`.

Everything the compiled kernels cannot decide is left to the reference code, which stays the
definition: a covariance that is not positive definite (the reference repair from the kernel's
matrix), a singular RSW noise covariance, a correction degree above the field model's, the
``sigma_update = "reuse"`` variant, and any model that is not one of the orbit filter's own (e.g. a
test's random walk).  The compiled path then gives the reference's result for that step.
Differences otherwise are rounding: sums in a different order (``tests/test_compiled_filter.py`` checks
≤ 1e-9 relative against the reference on a recording).

Select with :func:`hil.estimation.setup.build_filter` (``implementation = "compiled"``, the default,
or ``"reference"``).
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.estimation import compiled_ukf
from hil.estimation.compiled_common import body_from_itrf_kernel, cholesky_lower
from hil.estimation.compiled_ekf import (
    ekf_corrected_measurement_kernel,
    ekf_measurement_kernel,
    ekf_posterior_kernel,
    ekf_predict_kernel,
)
from hil.estimation.compiled_stages import CompiledProcess, StageArrays
from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.field_measurement import CorrectionTables, FieldMeasurementModel
from hil.estimation.gated_filter import GatedFilter
from hil.estimation.gating import REASON_NONFINITE_PREDICTION, REASON_S_NOT_PD
from hil.estimation.orbit_process import OrbitProcessModel
from hil.estimation.sigma_points import RepairRecord, robust_cholesky
from hil.estimation.ukf import FilterState, PredictRecord, UnscentedKalmanFilter, UpdateResult

__all__ = ["IMPLEMENTATIONS", "CompiledEKF", "CompiledUKF", "StageArrays"]

FloatArray = NDArray[np.float64]

#: Names accepted by :func:`hil.estimation.setup.build_filter` ``implementation``.
IMPLEMENTATIONS = ("compiled", "reference")

_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def _body_from_itrf(A: FloatArray | None, M: FloatArray) -> FloatArray:
    """C = A Mᵀ (body ← ITRF) by :func:`~hil.estimation.compiled_common.body_from_itrf_kernel`, or I₃
    without an attitude."""
    if A is None:
        return _EYE3
    C = np.empty((3, 3))
    body_from_itrf_kernel(A, M, C)
    return C


def _kernel_factor(P: FloatArray, chol: FloatArray) -> FloatArray:
    """The compiled Cholesky factor of ``P`` when it succeeds, else ``chol`` (the reference's).

    A compiled filter's factor is then a function of P alone, whether P came from a step or from
    ``set_state`` (a resumed filter continues bit-identically)."""
    Lo = np.empty_like(chol)
    return Lo if cholesky_lower(P, Lo) else chol


def _step_outputs(n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Empty ``(x (n,), P (n, n), C (n, n), chol (n, n))`` for a kernel to fill."""
    return np.empty(n), np.empty((n, n)), np.empty((n, n)), np.empty((n, n))


def _posterior_outputs(n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Empty ``(x (n,), P (n, n), chol (n, n))`` for a posterior kernel to fill."""
    return np.empty(n), np.empty((n, n)), np.empty((n, n))


class _CompiledSteps(GatedFilter):
    """What both compiled filters add to their reference class: the process model's arrays, the
    compiled Cholesky factor of a state that is set, the reference prediction for other process models,
    a posterior's repair."""

    process: Any

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        #: The model's correction tables (None: none) and degree, with their kernel arguments.
        self._tables: tuple[CorrectionTables | None, int, tuple[Any, ...]] | None = None
        super().__init__(*args, **kwargs)
        self._cp = CompiledProcess(self.process) if type(self.process) is OrbitProcessModel else None

    def _kernel_tables(self, tab: CorrectionTables | None, nmax: int
                       ) -> tuple[int, NDArray[np.int64], FloatArray, FloatArray, int]:
        """``(first state, (k, j, i, n, m) (5, E), v (E,), cb_rot, ψ state)`` of ``tab`` (no corrections:
        None), the kernels' arguments for it, kept while the model's tables stay the same."""
        tabs = self._tables
        if tabs is None or tabs[0] is not tab or tabs[1] != nmax:
            t = CorrectionTables.empty(nmax) if tab is None else tab
            k, j, i, nn, mm, v = t.entries()
            packed = (t.start, np.ascontiguousarray(np.stack((k, j, i, nn, mm)), dtype=np.int64),
                      np.ascontiguousarray(v, dtype=np.float64), t.cb_rot, t.i_rot)
            tabs = self._tables = (tab, nmax, packed)
        return tabs[2]

    def set_state(self, state: FilterState) -> RepairRecord | None:
        rep = super().set_state(state)
        self._chol = _kernel_factor(self._P, self._chol)
        return rep

    def predict(self, t1_s: float) -> PredictRecord | None:
        cp = self._cp
        if cp is None:  # super(): the reference filter's predict, next in the MRO after this mixin
            return super().predict(t1_s)  # type: ignore[safe-super]
        if self._check_predict_time(t1_s) == 0.0:
            return None
        return self._predict_compiled(cp, self._t, float(t1_s))

    def prefetch(self, t1_s: float) -> bool:
        """Fill the time-keyed caches that the step to ``t1_s`` (s: a prediction from the present state,
        then an update) reads, ahead of it: the stage geometry (:meth:`StageArrays.prefetch`) and the
        field model's preparation (:meth:`FieldMeasurementModel.prefetch`).  Their values depend on the
        time alone, so the step gives the same bits whether or not this ran first.  True when it did
        work; for a service's idle moments (:mod:`hil.serve`)."""
        t1 = float(t1_s)
        if not t1 > self._t:
            return False
        did = False
        cp = self._cp
        if cp is not None:
            did = cp.stages.prefetch(self._t, t1)
        if isinstance(self.measurement, FieldMeasurementModel):
            did = self.measurement.prefetch(t1) or did
        return did

    @abc.abstractmethod
    def _predict_compiled(self, cp: CompiledProcess, t0: float, t1: float) -> PredictRecord | None:
        """The prediction ``t0 → t1`` (s) by the kernels (the filter's class implements it)."""

    def _kernel_posterior(self, ok: bool, x1: FloatArray, P1: FloatArray, chol: FloatArray
                          ) -> tuple[FloatArray, FloatArray, FloatArray, RepairRecord | None]:
        """A posterior kernel's result, with the reference repair of ``P1`` when it was not factored."""
        if ok:
            return x1, P1, chol, None
        P1, chol, rep = robust_cholesky(P1, "update", fallback_variances=np.diagonal(self._P))
        return x1, P1, chol, rep


class CompiledUKF(_CompiledSteps, UnscentedKalmanFilter):
    """:class:`~hil.estimation.ukf.UnscentedKalmanFilter` with the step in numba kernels (module docstring).

    Same constructor and behaviour; with other models than the orbit filter's own, or for what the
    kernels leave to the reference (module docstring), the reference methods run.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        #: Scratch of the scalar update kernel: P_xy (n, 1), P_yy (1, 1), (NIS, nominal NIS, S) (3,).
        self._scratch: tuple[FloatArray, FloatArray, FloatArray] | None = None
        #: Scratch of the prediction kernel with redrawn updates: the propagated points, the noise root.
        self._predict_scratch: tuple[FloatArray, FloatArray] | None = None
        super().__init__(*args, **kwargs)

    # -------------------------------------------------------------- predict
    def _predict_compiled(self, cp: CompiledProcess, t0: float, t1: float) -> PredictRecord | None:
        x = self._x
        n = x.shape[0]
        sq_in = cp.sq_base  # the model's Q is its diagonal base_noise_cov, or the RSW form the kernel builds
        q = sq_in.shape[0]
        L = n + q
        wts = self.weights(L)
        if self.sigma_update == "reuse":  # the points stay with the prediction (_pending)
            X1, sq = np.empty((2 * L + 1, n)), np.empty((q, q))
        else:
            scr = self._predict_scratch
            if scr is None or scr[0].shape != (2 * L + 1, n) or scr[1].shape != (q, q):
                scr = self._predict_scratch = (np.empty((2 * L + 1, n)), np.empty((q, q)))
            X1, sq = scr
        x1, P1, C, chol = _step_outputs(n)
        want_c = self.record_history  # the cross-covariance is the smoother's input only
        args = (x, self._chol, sq_in, cp.rsw, cp.rsw_var, wts.gamma, wts.wm0, wts.wc0,
                wts.w, *cp.kernel_args(t0, t1), X1, x1, P1, want_c, C, chol, sq)
        status = compiled_ukf.ukf_predict_kernel(*args)
        Ck = C if want_c else None
        if status == compiled_ukf.STATUS_Q_SINGULAR:
            return UnscentedKalmanFilter.predict(self, t1)
        if status == compiled_ukf.STATUS_NOT_PD:  # the reference's checks and repair, from the kernel's P̄
            return self._conclude_predict(t1, X1, x1, P1, None, Ck, wts)
        return self._conclude_predict(t1, X1, x1, P1, chol, Ck, wts)

    # --------------------------------------------------------------- update
    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        inputs = (model.kernel_inputs(t_s, False)
                  if self._pending is None and isinstance(model, FieldMeasurementModel) and model.m == m
                  else None)
        if inputs is None:
            return super()._measurement_moments(model, t_s, m)
        M, A, cb, _, i_bias, n_obs, i_ext, axis, qi, vector, tab = inputs
        if tab is None:
            tab = CorrectionTables.empty(model.igrf.nmax)
        x = self._x
        n = x.shape[0]
        wts = self.weights(n)
        y_pred = np.empty(m)
        Pyy = np.empty((m, m))
        Pxy = np.empty((n, m))
        compiled_ukf.ukf_update_kernel(x, self._chol, wts.gamma, wts.wm0, wts.wc0, wts.w, M,
                                       _body_from_itrf(A, M), cb, model.igrf.nmax, i_bias, n_obs, i_ext, axis,
                                       qi, vector, tab.start, tab.entries(), tab.cb_rot, tab.i_rot, y_pred,
                                       Pyy, Pxy)
        return y_pred, Pyy, Pxy, None, "redrawn"

    def _update_checked(self, y: FloatArray, R: FloatArray, model: Any, t_s: float, m: int) -> UpdateResult:
        """A scalar measurement of the orbit filter's own model: one kernel call up to the gate
        (:func:`~hil.estimation.compiled_ukf.ukf_scalar_update_kernel`), then the gate, the step detector and
        the state as :meth:`~hil.estimation.gated_filter.GatedFilter._finish_update` does them; else that."""
        cons = self.consider
        inputs = (model.kernel_inputs(t_s, False)
                  if (m == 1 and self._pending is None and isinstance(model, FieldMeasurementModel)
                      and model.m == 1 and (cons is None or cons.step in (None, 1)))
                  else None)
        if inputs is None or inputs[9]:
            return super()._update_checked(y, R, model, t_s, m)
        M, A, cb, _, i_bias, n_obs, i_ext, axis, qi, _, tab = inputs
        nmax = model.igrf.nmax
        i_corr, ent_idx, ent_v, cb_rot, i_rot = self._kernel_tables(tab, nmax)
        x = self._x
        n = x.shape[0]
        scr = self._scratch
        if scr is None or scr[0].shape[0] != n:
            scr = self._scratch = (np.empty((n, 1)), np.empty((1, 1)), np.empty(3))
        Pxy, Pyy, out = scr
        i_cons = n_cons = 0
        if cons is not None:
            i_cons, stop, _ = cons.indices(n)
            n_cons = max(0, stop - i_cons)
        wts = self.weights(n)
        weighted = self._scale != 1.0 or self._p != 0.0
        y_pred = np.empty(1)
        nu = np.empty(1)
        S_nom = np.empty((1, 1))
        S = np.empty((1, 1)) if weighted else S_nom
        K = np.empty((n, 1))
        x1, P1, chol = _posterior_outputs(n)
        status = compiled_ukf.ukf_scalar_update_kernel(
            x, self._P, self._chol, wts.gamma, wts.wm0, wts.wc0, wts.w, M, _EYE3 if A is None else A,
            A is not None, cb, nmax, i_bias, n_obs, i_ext, axis, qi, i_corr, ent_idx, ent_v, cb_rot, i_rot,
            float(y[0]), float(R[0, 0]), self._scale, self._p, cons is not None, i_cons, n_cons, Pyy, Pxy,
            y_pred, nu, S_nom, S, K, x1, P1, chol, out)
        if status == compiled_ukf.STEP_NONFINITE:
            return self._reject_early(REASON_NONFINITE_PREDICTION, 1, y, y_pred, label="redrawn")
        if status == compiled_ukf.STEP_S_NOT_PD:
            return self._reject_early(REASON_S_NOT_PD, 1, y, y_pred, S, S_nom, "redrawn")
        nis, nis_nom, s = out.tolist()
        dec, reason = self._gate_decision(nis, 1, nu, s)
        if reason is not None:
            return UpdateResult(self._t, False, reason, nis, dec.threshold, 1, nu, y_pred, S, S_nom, nis_nom,
                                None, (), "redrawn")
        rep = None
        if status == compiled_ukf.STEP_NOT_PD:
            x1, P1, chol, rep = self._kernel_posterior(False, x1, P1, chol)
        constrained = self._commit(x1, P1, chol)
        return UpdateResult(self._t, True, dec.reason, nis, dec.threshold, 1, nu, y_pred, S, S_nom, nis_nom,
                            K, () if rep is None else (rep,), "redrawn", constrained)

    def _posterior(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray, H: FloatArray | None,
                   nu: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, RepairRecord | None]:
        x1, P1, chol = _posterior_outputs(self._x.shape[0])
        ok = compiled_ukf.ukf_posterior_kernel(self._x, self._P, np.ascontiguousarray(K), S, Pxy, nu,
                                               self.consider is not None, x1, P1, chol)
        return self._kernel_posterior(ok, x1, P1, chol)


class CompiledEKF(_CompiledSteps, ExtendedKalmanFilter):
    """:class:`~hil.estimation.ekf.ExtendedKalmanFilter` with the step in numba kernels (module docstring)."""

    def _predict_compiled(self, cp: CompiledProcess, t0: float, t1: float) -> PredictRecord | None:
        x = self._x
        Q = np.asarray(self.process.process_noise_cov(t0, t1, x), dtype=float)
        x1, P1, C, chol = _step_outputs(x.shape[0])
        args = (x, self._P, Q, *cp.kernel_args(t0, t1), x1, P1, C, chol)
        ok = ekf_predict_kernel(*args)
        rep = None
        if not ok:
            P1, chol, rep = robust_cholesky(P1, "predict", fallback_variances=np.diagonal(self._P))
        return self._set_predicted(t1, x1, P1, chol, C, rep)

    def _measurement_moments(self, model: Any, t_s: float, m: int
                             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None, str]:
        inputs = (model.kernel_inputs(t_s, True)
                  if isinstance(model, FieldMeasurementModel) and model.m == m else None)
        if inputs is None:
            return super()._measurement_moments(model, t_s, m)
        M, A, cb, cg, i_bias, n_obs, i_ext, axis, qi, vector, tab = inputs
        n = self._x.shape[0]
        nmax = model.igrf.nmax
        y = np.empty(m)
        H = np.empty((m, n))
        Pyy = np.empty((m, m))
        PHt = np.empty((n, m))
        Cm = _body_from_itrf(A, M)
        if tab is None:
            ekf_measurement_kernel(self._x, self._P, M, Cm, cb, cg, nmax, i_bias, n_obs, i_ext, axis, qi,
                                   vector, y, H, Pyy, PHt)
        else:
            i_corr, ent_idx, ent_v, cb_rot, i_rot = self._kernel_tables(tab, nmax)
            ekf_corrected_measurement_kernel(self._x, self._P, M, Cm, cb, cg, nmax, i_bias, n_obs, i_ext,
                                             axis, qi, vector, i_corr, tab.n_coef, ent_idx, ent_v, cb_rot,
                                             i_rot, y, H, Pyy, PHt)
        return y, Pyy, PHt, H, "linearised"

    def _posterior(self, K: FloatArray, S: FloatArray, Pxy: FloatArray, Pyy: FloatArray, H: FloatArray | None,
                   nu: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, RepairRecord | None]:
        if H is None or self.consider is not None:
            return super()._posterior(K, S, Pxy, Pyy, H, nu)
        x1, P1, chol = _posterior_outputs(self._x.shape[0])
        ok = ekf_posterior_kernel(self._x, self._P, np.ascontiguousarray(K), S, Pyy, H, nu, x1, P1, chol)
        return self._kernel_posterior(ok, x1, P1, chol)

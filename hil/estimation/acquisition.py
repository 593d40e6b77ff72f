"""The mode machine of the orbit filter: acquisition, tracking, loss and re-acquisition.

:class:`ModeController` owns what :mod:`hil.estimation.lock` describes: the mode, the buffer of samples
of the acquisition arc, the batch fit and the hand-over, the lock monitor and the re-inflation after a
loss.  The pipeline calls :meth:`ModeController.after_update` once per sample that reached the filter and
publishes the mode it returns with the state.  Everything here is deterministic and lives in
:meth:`ModeController.to_dict` (the service's resume snapshot).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.errors import EstimationError
from hil.estimation.batch import BatchSample, BatchSolution, batch_fit, thinned
from hil.estimation.compiled_batch import BatchArrays
from hil.estimation.gating import REASON_STEP, GateConfig
from hil.estimation.lock import LockMonitor, physically_possible
from hil.estimation.ukf import FilterState

__all__ = ["HANDOVER_INFLATION", "REACQUIRE_SIGMA_M", "ModeController", "ModeEvent"]

FloatArray = NDArray[np.float64]

#: Variance factor on the batch covariance at the hand-over (the fit has no process noise).
HANDOVER_INFLATION = 4.0
#: Position σ of the re-acquisition prior, m (the supported initial-error envelope); velocity n·σ.
REACQUIRE_SIGMA_M = 1.0e6
#: A prior σ_pos from which a failed single-start fit is repeated from several starting points, m.
MULTI_START_MIN_SIGMA_M = 50e3
#: The arc may grow to this multiple of ``acquisition_arc_h`` before it restarts …
ARC_GROWTH = 2.0
#: … in steps of this fraction of ``acquisition_arc_h``: a rejected fit is tried again only after the arc
#: has grown by that much (a fit per sample would cost one batch solution per sample).
ARC_STAGE = 0.25


@dataclass(frozen=True, slots=True)
class ModeEvent:
    """A change of mode: ``kind`` (``handover``, ``batch_rejected``, ``acquisition_exit``, ``lost``,
    ``impossible_state``, ``arc_restart``), at filter time ``t_s``, with a short ``detail``."""

    kind: str
    t_s: float
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "t_s": self.t_s, "detail": self.detail}


class ModeController:
    """See the module docstring.  ``bundle``: :class:`~hil.estimation.setup.FilterBundle`;
    ``fs``: its resolved :class:`~hil.scenario.FilterSpec`; ``period_s``: the nominal orbital period;
    ``sample_interval_s``: the nominal cadence."""

    def __init__(self, bundle: Any, fs: Any, period_s: float, sample_interval_s: float) -> None:
        self.bundle = bundle
        self.fs = fs
        f = bundle.filter
        self.filter = f
        self.layout = bundle.layout
        self.method = fs.acquisition_method if fs.acquisition_on else "none"
        #: the last batch handover carried the consider parameters' covariance (they are on)
        self.consider_in_handover = False
        self.period_s = float(period_s)
        dt = max(float(sample_interval_s), 1e-3)
        self.monitor: LockMonitor | None = None
        if fs.lock_monitor_on:
            win_h = fs.lock_window_h if fs.lock_window_h is not None else self.period_s / 3600.0
            self.monitor = LockMonitor(window=int(round(win_h * 3600.0 / dt)), nis_max=fs.lock_nis_max)
        arc_h = fs.acquisition_arc_h if fs.acquisition_arc_h is not None else 2.0 * self.period_s / 3600.0
        self.arc_s = arc_h * 3600.0
        self._gate = f.gate
        self.mode = "acquiring" if fs.acquisition_on else "tracking"
        self.handed_over = False
        self.n_below = 0
        self.t_start_s = float(f.t_s)
        self.arc_start: FilterState = f.state
        self.next_try_s = -math.inf  # filter time of the next batch attempt after a rejected one
        self.buffer: list[tuple[float, list[float], list[float] | None, float]] = []
        self.events: list[ModeEvent] = []
        self.last_batch: BatchSolution | None = None
        n_mot = 2.0 * math.pi / self.period_s
        P0 = np.array(getattr(bundle, "P0", f.P), dtype=np.float64)
        rs, vs = self.layout.r, self.layout.v
        self._reacquire_var = (max(REACQUIRE_SIGMA_M, math.sqrt(float(P0[0, 0]))) ** 2,
                               max(n_mot * REACQUIRE_SIGMA_M, math.sqrt(float(P0[3, 3]))) ** 2)
        self._rs, self._vs = rs, vs
        force = getattr(getattr(bundle, "process", None), "force", None)  # an orbit filter's process model
        gm = None if force is None else float(force.gravity.gm_m3_s2)
        self._a_nominal_m = (None if gm is None
                             else (gm * (self.period_s / (2.0 * math.pi)) ** 2) ** (1.0 / 3.0))
        if self._a_nominal_m is not None and not physically_possible(np.asarray(f.x), np.asarray(f.P), rs):
            lifted = self._lifted(f.state)
            if lifted is not None:  # e.g. an initial error that puts the estimate below the surface
                f.set_state(lifted)
                self.arc_start = f.state
                self.events.append(ModeEvent("impossible_state", float(f.t_s),
                                             "initial state not physically possible: moved radially to "
                                             f"the nominal orbit radius {self._a_nominal_m / 1e3:.0f} km"))
        self._good: tuple[float, FloatArray, FloatArray] = (float(f.t_s), np.asarray(f.x), np.asarray(f.P))
        self.apply()

    # ------------------------------------------------------------------ state
    @property
    def acquiring(self) -> bool:
        """True in ``acquiring`` and ``reacquiring`` (and for the one ``lost`` record before it)."""
        return self.mode != "tracking"

    def apply(self) -> None:
        """Put the mode's settings on the filter: κ, underweighting, the gate, the step detector."""
        f, fs = self.filter, self.fs
        acq = self.acquiring
        if f.step_detector is not None:
            f.step_detector.armed = not acq
        if hasattr(f, "set_scaling"):
            f.set_scaling(kappa=fs.acquisition_kappa if acq else fs.kappa)
        f.underweight_p = (fs.acquisition_underweight - 1.0) if acq else 0.0
        if self.monitor is not None:  # with a monitor the gate is for outliers while tracking only
            f.gate = self._gate if not acq else GateConfig(enabled=False,
                                                            warmup_updates=self._gate.warmup_updates)

    # ---------------------------------------------------------------- per step
    def after_update(self, t_s: float, y: FloatArray, q: FloatArray | None, res: Any,
                     sigma_pos_m: float) -> tuple[str, ModeEvent | None]:
        """Book one update; returns the mode of this sample's state record and the event, if any.

        ``y`` (m,) the measurement, ``q`` the attitude it was bound to (None: none), ``res`` the
        filter's update result, ``sigma_pos_m`` = √trace P_rr after it.
        """
        f = self.filter
        if not physically_possible(f.x, f.P, self._rs):
            return "lost", self._lose(t_s, "impossible_state", "state not finite or |r| outside [R⊕, 10 R⊕]",
                                      impossible=True)
        self._good = (float(t_s), f.x, f.P)  # read-only arrays, never modified in place: no copy
        if self.monitor is not None and res.reason != REASON_STEP:
            self.monitor.add(self._monitor_nis(res), int(res.dof))
        if self.mode == "tracking":
            if self.monitor is not None and self.monitor.lost:
                return "lost", self._lose(t_s, "lost", f"window mean NIS/dof {self.monitor.mean:.2f} > "
                                                       f"{self.monitor.nis_max:g}")
            return "tracking", None
        event: ModeEvent | None = None
        if self.method == "batch" and not self.handed_over:
            self.buffer.append((float(t_s), [float(v) for v in y],
                                None if q is None else [float(v) for v in q], self._r_nT2()))
            if t_s - self.arc_start.t_s >= self.arc_s and t_s >= self.next_try_s:
                event = self._try_batch(t_s)
                sigma_pos_m = math.sqrt(max(float(np.trace(np.asarray(f.P)[self._rs, self._rs])), 0.0))
        mode = self.mode
        if self.method != "batch" or self.handed_over:
            if sigma_pos_m < self.fs.acquisition_exit_sigma_km * 1000.0:
                self.n_below += 1
            else:
                self.n_below = 0
            elapsed_h = (t_s - self.t_start_s) / 3600.0
            consistent = self.monitor is None or self.monitor.consistent
            if (self.n_below >= self.fs.acquisition_exit_updates and elapsed_h >= self.fs.acquisition_min_h
                    and consistent):
                self.mode = "tracking"
                self.apply()
                detail = (f"σ_pos {sigma_pos_m / 1000.0:.3f} km" + ("" if self.monitor is None else
                          f", NIS/dof {self.monitor.recent_mean(self.monitor.exit_window):.2f}"))
                event = ModeEvent("acquisition_exit", float(t_s), detail)
                self.events.append(event)
        return mode, event

    def _r_nT2(self) -> float:
        """The batch's noise variance, nT²: the measurement model's (sensor noise and the field error
        the consider parameters leave out) plus the part the consider parameters carry, which the batch
        does not model (:class:`hil.estimation.setup.FieldError`)."""
        s = float(self.bundle.measurement.sigma_nT)
        fe = self.bundle.field_error
        if fe is None:
            return s * s
        return s * s - fe.inflation_nT2 + fe.consider_magnitude_nT**2

    def _batch_covariance_scale(self) -> float:
        """The white-noise part of the batch covariance is scaled from the one-sample variance of its
        fit to the filter's equivalent white noise (:class:`hil.estimation.setup.FieldError`)."""
        fe = self.bundle.field_error
        r = self._r_nT2()
        return 1.0 if fe is None or r <= 0.0 else (r + fe.inflation_nT2) / r

    def _monitor_nis(self, res: Any) -> float:
        """The NIS the lock monitor tests: with the one-sample variance of the field error, not its
        equivalent white noise (a consistency test of single innovations)."""
        fe = self.bundle.field_error
        nis = float(res.nis_nominal)
        if fe is None or fe.inflation_nT2 <= 0.0 or not math.isfinite(nis):
            return nis
        nu = np.asarray(res.innovation, dtype=np.float64).reshape(-1)
        S = np.asarray(res.S_nominal, dtype=np.float64).reshape(nu.size, nu.size)
        if nu.size == 1:  # the scalar measurements: no solve in the filter step
            return float(nu[0] * nu[0] / (S[0, 0] - fe.inflation_nT2))
        S = S - fe.inflation_nT2 * np.eye(nu.size)
        try:
            return float(nu @ np.linalg.solve(S, nu))
        except np.linalg.LinAlgError:
            return nis

    # ---------------------------------------------------------------- batch
    def _samples(self) -> list[BatchSample]:
        meas = self.bundle.measurement
        out = []
        for t, y, q, r2 in self.buffer:
            model = meas.for_sample(None if q is None else np.asarray(q))
            out.append(BatchSample(t, np.asarray(y, dtype=np.float64), model, r2))
        return out

    def _consider_sigma(self) -> Any:
        """The consider parameters' σ for the batch (their effect then travels in the handed-over
        covariance), or None: no consider parameters, or ``consider_field_start_h`` defers them."""
        fe = self.bundle.field_error
        if not self.layout.n_field or fe is None or self.fs.consider_field_start_h > 0.0:
            return None
        return np.asarray(fe.consider_sigma_nT, dtype=np.float64)

    def _try_batch(self, t_now: float) -> ModeEvent:
        st = self.arc_start
        samples = self._samples()
        sigma0 = math.sqrt(float(np.asarray(st.P)[0, 0]))
        cons = self._consider_sigma()
        scale = self._batch_covariance_scale()
        process = self.bundle.process
        arrays = BatchArrays.build(process, thinned(samples), st.t_s)  # the arc's environment, once
        sol = batch_fit(process, self.layout, samples, st.t_s, np.asarray(st.x), np.asarray(st.P),
                        consider_sigma_nT=cons, covariance_scale=scale, arrays=arrays)
        if sol.chi2_dof > self.fs.acquisition_chi2_max and sigma0 >= MULTI_START_MIN_SIGMA_M:
            # the prior's basin did not explain the data: start also from ± σ/2 along and across the track
            sol = batch_fit(process, self.layout, samples, st.t_s, np.asarray(st.x), np.asarray(st.P),
                            start_sigma_m=0.5 * sigma0, consider_sigma_nT=cons, covariance_scale=scale,
                            arrays=arrays)
        self.last_batch = sol
        if sol.chi2_dof <= self.fs.acquisition_chi2_max:
            self._handover(sol, [s.t_s for s in samples])
            sig_km = math.sqrt(float(np.trace(sol.P0[:3, :3]))) / 1e3
            ev = ModeEvent("handover", float(t_now), f"batch χ²/dof {sol.chi2_dof:.2f} over {sol.n_samples} "
                                                      f"samples, σ_pos {sig_km:.2f} km")
        elif t_now - st.t_s >= ARC_GROWTH * self.arc_s:
            f = self.filter
            self.arc_start = self._inflated(f.state)
            self.filter.set_state(self.arc_start)
            self.buffer = []
            self.next_try_s = -math.inf
            ev = ModeEvent("arc_restart", float(t_now), f"batch χ²/dof {sol.chi2_dof:.2f} > "
                                                         f"{self.fs.acquisition_chi2_max:g}; arc restarted")
        else:
            self.next_try_s = float(t_now) + ARC_STAGE * self.arc_s
            ev = ModeEvent("batch_rejected", float(t_now), f"batch χ²/dof {sol.chi2_dof:.2f} > "
                                                            f"{self.fs.acquisition_chi2_max:g}; arc extended")
        self.events.append(ev)
        return ev

    def _handover(self, sol: BatchSolution, sample_times_s: list[float]) -> None:
        """Restart the filter from the fit: its state and covariance at the arc's start, propagated by the
        filter's own prediction (dynamics and process noise) to the present, interval by interval at the
        buffered sample times (the cadence the filter's noise and caches are made for).  The fit already
        holds the information of every buffered sample, so they are not filtered again."""
        f = self.filter
        now = f.state
        P = np.array(sol.P0, dtype=np.float64)
        k = np.arange(6)
        P[np.ix_(k, k)] *= HANDOVER_INFLATION
        f.set_state(FilterState(sol.t0_s, sol.x0, P, now.n_updates, now.n_rejected, 0, now.step_detector))
        for t in [*sample_times_s, now.t_s]:
            if t > f.t_s:
                f.predict(t)
        self.handed_over = True
        self.apply()
        if self.monitor is not None:
            self.monitor.reset()
        self.buffer = []
        self.n_below = 0
        self.consider_in_handover = self._consider_sigma() is not None

    # ---------------------------------------------------------------- loss
    def _inflated(self, st: FilterState) -> FilterState:
        """``st`` with its position/velocity covariance replaced by the re-acquisition prior."""
        P = np.array(st.P, dtype=np.float64)
        P[0:6, :] = 0.0
        P[:, 0:6] = 0.0
        vr, vv = self._reacquire_var
        P[0:3, 0:3] = np.eye(3) * vr
        P[3:6, 3:6] = np.eye(3) * vv
        return FilterState(st.t_s, st.x, P, st.n_updates, st.n_rejected, 0, st.step_detector)

    def _lifted(self, st: FilterState) -> FilterState | None:
        """``st`` with its position moved radially to the nominal orbit radius and its velocity turned
        perpendicular to it at the circular speed there (a possible orbit near the impossible one), its
        covariance kept; None when the position has no direction (not finite or zero) or P is not finite."""
        a = self._a_nominal_m
        if a is None:
            return None
        P = np.asarray(st.P)
        x = np.array(st.x, dtype=np.float64)
        r, v = x[self._rs], x[self._vs]
        rn = float(np.linalg.norm(r))
        if not (math.isfinite(rn) and rn > 0.0 and np.isfinite(v).all() and np.isfinite(P).all()):
            return None
        u = r / rn
        vt = v - float(v @ u) * u
        if float(np.linalg.norm(vt)) < 1e-9 * max(float(np.linalg.norm(v)), 1.0):
            vt = np.cross(u, np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0]))
        x[self._rs] = u * a
        x[self._vs] = vt / float(np.linalg.norm(vt)) * (2.0 * math.pi * a / self.period_s)
        return FilterState(st.t_s, x, P, st.n_updates, st.n_rejected, 0, st.step_detector)

    def _coast(self, t_s: float, st: FilterState) -> FilterState | None:
        """The last possible state's mean propagated to ``t_s`` without process noise (its covariance kept);
        if that orbit is not possible at ``t_s`` (it decayed into the Earth), the propagated state
        :meth:`_lifted`, and if the propagation gives no finite state, the last possible state lifted and
        then propagated.  None when none of these is possible."""
        t_good, x_good, P_good = self._good
        if not t_s > t_good:
            return None

        def state(t: float, x: FloatArray) -> FilterState:
            return FilterState(float(t), x, P_good, st.n_updates, st.n_rejected, 0, st.step_detector)

        x = self._propagated(state(t_good, np.asarray(x_good)), t_s)
        if x is None:
            base = self._lifted(state(t_good, np.asarray(x_good)))
            x = None if base is None else self._propagated(base, t_s)
            out = None if x is None else state(t_s, x)
        elif physically_possible(x, P_good, self._rs):
            return state(t_s, x)
        else:
            out = self._lifted(state(t_s, x))
        if out is None or not physically_possible(np.asarray(out.x), P_good, self._rs):
            return None
        return out

    def _propagated(self, st: FilterState, t_s: float) -> FloatArray | None:
        """``st``'s mean propagated to ``t_s`` without process noise, or None if not finite."""
        try:
            x = self.bundle.process.propagate(np.asarray(st.x)[None, :], np.zeros((1, self.layout.q)),
                                              st.t_s, float(t_s))[0]
        except (EstimationError, ArithmeticError, ValueError):
            return None
        return x if np.isfinite(x).all() else None

    def _lose(self, t_s: float, kind: str, detail: str, impossible: bool = False) -> ModeEvent:
        f = self.filter
        st = f.state
        if impossible and self.acquiring and self.method == "batch" and not self.handed_over:
            # already collecting an arc: the UKF (spread over the whole prior) left the possible states;
            # its samples stay in the arc, and the filter goes on from the last possible state coasted to
            # the present, re-inflated, so that the next prediction is one interval again
            coast = self._coast(t_s, st)
            if coast is not None:
                new = self._inflated(coast)
                f.set_state(new)
                self._good = (new.t_s, new.x, new.P)
                self.apply()
                ev = ModeEvent(kind, float(t_s), detail + "; the arc goes on")
                self.events.append(ev)
                return ev
        if impossible:  # restart from the last possible state (propagated no further) rather than garbage
            t_good, x_good, P_good = self._good
            st = FilterState(t_good, x_good, P_good, st.n_updates, st.n_rejected, 0, st.step_detector)
        new = self._inflated(st)
        f.set_state(new)
        self.arc_start = new
        self.buffer = []
        self.next_try_s = -math.inf
        self.handed_over = False
        self.n_below = 0
        self.t_start_s = float(t_s)
        if self.monitor is not None:
            self.monitor.reset()
        self.mode = "reacquiring"
        self.apply()
        ev = ModeEvent(kind, float(t_s), detail)
        self.events.append(ev)
        return ev

    # ---------------------------------------------------------------- resume
    def to_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "handed_over": self.handed_over, "n_below": self.n_below,
                "t_start_s": self.t_start_s, "arc_start": self.arc_start.to_dict(), "buffer": self.buffer,
                "next_try_s": self.next_try_s if math.isfinite(self.next_try_s) else None,
                "consider_in_handover": self.consider_in_handover,
                "events": [e.to_dict() for e in self.events],
                "monitor": None if self.monitor is None else self.monitor.to_dict()}

    def load(self, d: dict[str, Any]) -> None:
        self.mode = str(d["mode"])
        self.handed_over = bool(d["handed_over"])
        self.n_below = int(d["n_below"])
        self.t_start_s = float(d["t_start_s"])
        self.arc_start = FilterState.from_dict(d["arc_start"])
        self.consider_in_handover = bool(d.get("consider_in_handover", False))
        nxt = d.get("next_try_s")
        self.next_try_s = -math.inf if nxt is None else float(nxt)
        self.buffer = [(float(t), [float(v) for v in y], None if q is None else [float(v) for v in q],
                        float(r)) for t, y, q, r in d["buffer"]]
        self.events = [ModeEvent(str(e["kind"]), float(e["t_s"]), str(e["detail"])) for e in d["events"]]
        if self.monitor is not None:
            self.monitor.load(d.get("monitor"))
        self.apply()

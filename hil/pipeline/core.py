"""The pipeline engine: :class:`Pipeline` takes CAN frames (or decoded samples), checks them, steps the
filter, runs the mode machine and hands the records to its sinks (:mod:`hil.pipeline` describes the
data flow, the checks, acquisition, consider parameters, time and resume).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.can.codec import FRAMES_PER_SAMPLE, FrameBatch, MagSample, Reject, SampleAssembler, decode_groups
from hil.errors import DataError, EstimationError, TransportError
from hil.estimation.acquisition import ModeController, ModeEvent
from hil.estimation.tuning import orbit_period_s, resolve_filter_spec
from hil.physics.time import cadence_tags
from hil.pipeline import records
from hil.pipeline.latency import LatencyTotal, latency_stats
from hil.pipeline.records import AcquisitionTransition, HealthRecord, RejectRecord, RunSummary, StateRecord
from hil.pipeline.sink import Sink
from hil.pipeline.snapshot import SNAPSHOT_FORMAT
from hil.pipeline.validation import (
    ATTITUDE_INVALID_BIT,
    count_flags,
    counter_gap,
    reject_reason,
    time_tag_ms,
)
from hil.scenario import Scenario

if TYPE_CHECKING:
    from hil.estimation.setup import FilterBundle

__all__ = ["Pipeline"]

#: Time tags whose filter times are converted together on a miss (see :meth:`Pipeline.filter_time`).
_FILTER_TIME_AHEAD = 100
#: Mode events carried by each health record (the latest ones).
_MODE_EVENTS_KEEP = 8


class Pipeline:
    """Frames (or samples) in, filter steps out to sinks (:mod:`hil.pipeline` describes the rules).

    Parameters
    ----------
    bundle:
        From :func:`hil.estimation.setup.build_filter`: ``.filter`` (UKF or EKF of
        :mod:`hil.estimation`), ``.layout`` (:class:`~hil.estimation.state_layout.StateLayout`),
        ``.measurement`` (``for_sample(q_body_from_j2000)`` → a bound model), ``.timescale``,
        ``.epoch`` (:class:`~hil.physics.time.Time`).
    scenario:
        The scenario (``[filter]`` acquisition settings, κ, the measurement kind, the name).
    sinks:
        Listeners, called in order.
    health_every:
        Emit a health record every this many samples that reached the filter (and at close).
    assembler_timeout_s:
        The codec's incomplete-sample timeout on the receive clock (None: only the next counter or
        the end of the stream closes a sample).
    rx_is_mission_time:
        True when ``t_rx`` is already mission time (a ``frames.log``); :mod:`hil.pipeline`, Time.
    clock_ns:
        Monotonic clock for the latency (default :func:`time.perf_counter_ns`).
    """

    def __init__(self, bundle: FilterBundle, scenario: Scenario, sinks: Iterable[Sink] = (), *,
                 health_every: int = 500, assembler_timeout_s: float | None = 1.0,
                 rx_is_mission_time: bool = False,
                 clock_ns: Callable[[], int] = time.perf_counter_ns) -> None:
        if health_every < 1:
            raise ValueError(f"health_every must be ≥ 1, got {health_every}")
        self.bundle = bundle
        # the bundle's scenario carries the resolved tuning (hil.estimation.tuning); same file otherwise
        if getattr(bundle, "scenario", None) is not None:
            scenario = bundle.scenario
        elif scenario.filter.kappa is None or scenario.filter.gate_nis is None:
            scenario = replace(scenario, filter=resolve_filter_spec(scenario))
        self.scenario = scenario
        self.filter = bundle.filter
        self.layout = bundle.layout
        self.measurement = bundle.measurement
        self.timescale = bundle.timescale
        self.epoch = bundle.epoch
        self.sinks: list[Sink] = list(sinks)
        self.health_every = int(health_every)
        self.rx_is_mission_time = bool(rx_is_mission_time)
        self._clock = clock_ns
        self.assembler = SampleAssembler(timeout_s=assembler_timeout_s)
        fs = scenario.filter
        self.measurement_kind = fs.resolved_measurement
        self.measurement_dim = int(getattr(self.measurement, "m", fs.measurement_dim))
        self._needs_attitude = self.measurement_kind != "scalar"
        self._labels: tuple[str, ...] = tuple(getattr(self.layout, "state_labels", ()))
        r, v = self.layout.r, self.layout.v
        self._r, self._v = r, v
        self._bstar: int | None = getattr(self.layout, "bstar", None)
        self._bias: slice = getattr(self.layout, "bias", slice(0, 0))
        self._epoch_utc = scenario.epoch_utc
        self._epoch_unix = float(self.epoch.unix_utc)
        # counters (deterministic; all in the snapshot)
        self.counters: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter()
        self.gate_rejects: Counter[str] = Counter()
        self.repairs: Counter[str] = Counter()
        self.flagged: Counter[str] = Counter()
        self.sink_errors = 0
        # modes: acquisition, tracking, loss, re-acquisition (hil.estimation.acquisition)
        self.modes = ModeController(bundle, fs, orbit_period_s(scenario.orbit.semi_major_axis_m),
                                    scenario.sample_interval_s)
        self.mode_counts: Counter[str] = Counter()
        self._t_start_s = float(self.filter.t_s)
        self.transitions: list[AcquisitionTransition] = []
        # consider parameters (filter.consider_field_*): on from the start, or switched on later
        self._consider_pending = fs.n_consider > 0 and not fs.consider_on_at_start
        # time / continuity
        self._last_t_ms: int | None = None
        self._last_counter: int | None = None
        self._resumed_counter_check = False
        self._tag_unix: float | None = None
        self._restored_t_unix: float | None = None  # the last time tag of a restored snapshot
        self._tag_rx = 0.0
        self._last_rx = 0.0
        self._since_health = 0
        self._missing_before_restore = 0
        self._lat_window: list[int] = []
        self._lat_all = LatencyTotal()
        self._pending_t_mono: int | None = None
        self._ft_cache: dict[float, float] = {}
        self._ft_last: float | None = None
        self._ft_prev: float | None = None
        self.last_state: StateRecord | None = None
        self._closed = False
        self._wall0 = time.monotonic()
        self._apply_mode()

    # ------------------------------------------------------------------ mode
    @property
    def acquiring(self) -> bool:
        """True while the filter acquires or re-acquires (:mod:`hil.estimation.lock`)."""
        return self.modes.acquiring

    @property
    def mode(self) -> str:
        """The filter's mode: acquiring, tracking, lost or reacquiring."""
        return self.modes.mode

    def _apply_mode(self) -> None:
        """Set κ, underweighting, the gate and the step detector for the current mode on the filter."""
        self.modes.apply()

    # --------------------------------------------------------------- dispatch
    def _emit(self, hook: str, rec: Any) -> None:
        for s in self.sinks:
            try:
                getattr(s, hook)(rec)
            except TransportError:
                self.sink_errors += 1

    def add_sink(self, sink: Sink) -> None:
        """Attach another listener (e.g. zenoh once its session is up)."""
        self.sinks.append(sink)

    # ------------------------------------------------------------------ input
    def _mission_time(self, t_rx: float) -> float:
        if self.rx_is_mission_time or self._tag_unix is None:
            return t_rx
        return self._tag_unix + max(0.0, t_rx - self._tag_rx)

    def on_frame(self, t_rx: float, arbitration_id: int, data: bytes | bytearray | memoryview,
                 dlc: int | None = None, *, t_mono_ns: int | None = None) -> list[StateRecord | RejectRecord]:
        """Feed one frame (receive time ``t_rx`` s, 11-bit ID, data bytes).

        ``t_mono_ns``: monotonic receipt time for the latency (default: now).  Returns the records
        of the samples this frame completed (states and rejects), usually ``[]``.
        """
        t0 = self._clock() if t_mono_ns is None else t_mono_ns
        b = bytes(data)
        return self._after_frame(t_rx, arbitration_id, b, len(b) if dlc is None else dlc, t0,
                                 self.assembler.push(arbitration_id, b, dlc, t_rx))

    def on_can_message(self, msg: Any, *, t_mono_ns: int | None = None) -> list[StateRecord | RejectRecord]:
        """Feed a ``can.Message``: error/remote frames → ``error_frame``, extended IDs → ``unknown_id``."""
        t0 = self._clock() if t_mono_ns is None else t_mono_ns
        t_rx = float(msg.timestamp or 0.0)
        data = bytes(msg.data or b"")
        return self._after_frame(t_rx, int(msg.arbitration_id), data, int(msg.dlc), t0,
                                 self.assembler.push_message(msg))

    def _count_frame(self, t_rx: float, fid: int, data: bytes, dlc: int) -> None:
        """One frame received: its receive time kept, counted, and its record to the sinks."""
        self._last_rx = t_rx
        idx = self.counters["frames"]
        self.counters["frames"] += 1
        self._emit("on_frame", records.FrameRecord(idx, t_rx, self._mission_time(t_rx), fid, data, dlc))

    def _after_frame(self, t_rx: float, fid: int, data: bytes, dlc: int, t0: int,
                     events: list[MagSample | Reject]) -> list[StateRecord | RejectRecord]:
        self._count_frame(t_rx, fid, data, dlc)
        out: list[StateRecord | RejectRecord] = []
        for ev in events:
            if isinstance(ev, MagSample):
                out.append(self._on_decoded(ev, t_rx, t0))
            else:
                out.append(self._decoder_reject(ev))
        return out

    def poll(self, now_rx: float) -> list[RejectRecord]:
        """Let the assembler time out an open sample (call when the bus is quiet)."""
        return [self._decoder_reject(ev) for ev in self.assembler.poll(now_rx) if isinstance(ev, Reject)]

    def _decoder_reject(self, ev: Reject) -> RejectRecord:
        reason = str(ev.reason)
        t_m = ev.t_unix_utc_s if ev.t_unix_utc_s is not None else self._mission_time(ev.timestamp)
        rec = RejectRecord(reason, ev.detail, "decoder", ev.timestamp, t_m, ev.arbitration_id, ev.counter,
                           ev.t_unix_utc_s)
        self.rejects[reason] += 1
        self._emit("on_reject", rec)
        return rec

    def _pipeline_reject(self, reason: str, detail: str, sample: MagSample, t_rx: float,
                         source: str = "pipeline") -> RejectRecord:
        rec = RejectRecord(reason, detail, source, t_rx, sample.t_unix_utc_s, None, sample.counter,
                           sample.t_unix_utc_s)
        self.rejects[reason] += 1
        self._emit("on_reject", rec)
        return rec

    def _on_decoded(self, sample: MagSample, t_rx: float, t0: int) -> StateRecord | RejectRecord:
        self._tag_unix = sample.t_unix_utc_s
        self._tag_rx = t_rx
        return self.step(sample, t_rx=t_rx, t_mono_ns=t0)

    # ------------------------------------------------------------------- core
    def filter_time(self, t_unix_utc_s: float) -> float:
        """TT seconds since the scenario epoch of a POSIX UTC time tag.

        ``timescale.from_unix_utc(t).seconds_since(epoch)``, converted ahead: on a miss the next
        ``_FILTER_TIME_AHEAD`` tags of the current cadence (``(t_ms + j·Δ_ms) / 1000``, the codec's
        own ms → s rule) go through one vectorised conversion; the conversion is elementwise, so a
        cached value has the same bits as a scalar one, and a tag off the cadence is simply a miss.
        """
        t = float(t_unix_utc_s)
        cache = self._ft_cache
        hit = cache.get(t)
        last, self._ft_last = self._ft_last, t
        self._ft_prev = last
        if hit is not None:
            return hit
        return self._convert_ahead(t, last)

    def _convert_ahead(self, t: float, last: float | None) -> float:
        """:meth:`filter_time`'s miss: the tags of the cadence from ``t`` converted into the cache."""
        tags = cadence_tags(t, last, _FILTER_TIME_AHEAD)
        ft = np.asarray(self.timescale.from_unix_utc(np.array(tags)).seconds_since(self.epoch),
                        dtype=np.float64).tolist()
        cache = self._ft_cache
        cache.clear()
        cache.update(zip(tags, ft, strict=True))
        return float(ft[0])

    def prefetch(self) -> bool:
        """Prepare the filter for the sample expected next, the last time tag plus the last tag interval
        (the scenario's after the first sample): the time conversion of :meth:`filter_time` and the caches
        the filter's step reads that depend on time alone
        (``filter.prefetch``, :meth:`hil.estimation.compiled.CompiledUKF.prefetch`), filled now rather
        than when the sample comes.  The records are the same bits with or without it; a service calls it
        when nothing waits to be processed (:mod:`hil.serve`).  True when it did work."""
        pf = getattr(self.filter, "prefetch", None)
        if pf is None or self._ft_last is None:
            return False
        prev = self._ft_prev  # after the first sample, the scenario's interval is the guess
        if prev is None:
            prev = self._ft_last - round(float(self.scenario.sample_interval_s) * 1000.0) / 1000.0
        tags = cadence_tags(self._ft_last, prev, 2)
        if len(tags) != 2:
            return False
        t_next = self._ft_cache.get(tags[1])
        converted = t_next is None
        if t_next is None:  # the conversion filter_time would make on that tag's miss, made now
            t_next = self._convert_ahead(tags[1], self._ft_last)
        return bool(pf(t_next)) or converted

    def step(self, sample: MagSample, *, t_rx: float | None = None,
             t_mono_ns: int | None = None) -> StateRecord | RejectRecord:
        """The core step for one decoded sample (also usable without frames, e.g. an MCAP replay)."""
        t0 = self._clock() if t_mono_ns is None else t_mono_ns
        rx = sample.t_unix_utc_s if t_rx is None else t_rx
        t_s = self.filter_time(sample.t_unix_utc_s) if math.isfinite(sample.t_unix_utc_s) else math.nan
        idx = self.counters["samples_decoded"]
        self.counters["samples_decoded"] += 1
        self._emit("on_sample", records.SampleRecord(idx, sample, t_s, rx))
        # validation (hil.pipeline.validation: what is checked here and what in the codec)
        why = reject_reason(sample, t_s, needs_attitude=self._needs_attitude,
                            measurement_kind=self.measurement_kind, last_t_ms=self._last_t_ms,
                            filter_t_s=self.filter.t_s)
        if why is not None:
            return self._pipeline_reject(why[0], why[1], sample, rx)
        count_flags(int(sample.status), self.flagged)
        if self._resumed_counter_check:
            self._check_counter_across_resume(sample, rx)
        return self._filter_step(sample, t_s, rx, t0)

    def _check_counter_across_resume(self, sample: MagSample, rx: float) -> None:
        """The first sample after a restore: a counter jump from the snapshot's last one is a
        ``counter_gap`` reject record (the sample itself goes on to the filter)."""
        self._resumed_counter_check = False
        if self._last_counter is not None and counter_gap(self._last_counter, sample.counter):
            rej = RejectRecord("counter_gap", f"across resume: counter {self._last_counter} -> "
                               f"{sample.counter}", "pipeline", rx, sample.t_unix_utc_s, None,
                               sample.counter, sample.t_unix_utc_s)
            self.rejects["counter_gap"] += 1
            self._emit("on_reject", rej)

    def _filter_step(self, sample: MagSample, t_s: float, rx: float, t0: int) -> StateRecord | RejectRecord:
        """Predict to ``t_s`` and update with a sample that passed validation; records to the sinks."""
        f = self.filter
        if self._consider_pending:
            self._maybe_switch_consider_on(t_s)
        try:
            prec = f.predict(t_s)
        except EstimationError as exc:
            return self._pipeline_reject("predict_failed", str(exc), sample, rx, source="filter")
        p_repairs: tuple[Any, ...] = tuple(prec.repairs) if prec is not None else ()
        b = sample.b_body_nT
        if self.measurement_dim == 1:
            y = np.array([math.sqrt(float(b @ b))])
        else:
            y = np.array(b, dtype=np.float64)
        att_invalid = bool(int(sample.status) & ATTITUDE_INVALID_BIT)
        q = None if att_invalid else sample.q_body_from_j2000
        model = self.measurement.for_sample(q)  # a scalar model needs no q
        res = f.update(y, t_s, model=model)
        self._last_t_ms = time_tag_ms(sample)
        self._last_counter = sample.counter
        self._count_update(res, p_repairs)
        was_acq, mode_before = self.acquiring, self.mode
        self._emit("on_residual", records.ResidualRecord(sample.t_unix_utc_s, t_s, sample.counter, y, res,
                                                         p_repairs, was_acq, f.underweight_p,
                                                         f.innovation_scale, mode_before))
        P_rr = f.P[self._r, self._r]
        sigma = math.sqrt(max(float(P_rr[0, 0] + P_rr[1, 1] + P_rr[2, 2]), 0.0))
        mode, event = self.modes.after_update(t_s, y, q, res, sigma)
        self.mode_counts[mode] += 1
        state = self._state_record(sample, t_s, mode != "tracking", mode)
        transition = self._count_mode_event(event, state)
        lat = self._clock() - t0
        self._lat_window.append(lat)
        self._lat_all.add(lat)
        self._emit("on_state", state)
        self.last_state = state
        self._since_health += 1
        self._health_after_step(event, transition)
        return state

    def _count_update(self, res: Any, p_repairs: tuple[Any, ...]) -> None:
        """Count a filter update: processed, accepted or gated out (by reason), repairs, constraints."""
        self.counters["samples_processed"] += 1
        if res.accepted:
            self.counters["updates_accepted"] += 1
        else:
            self.gate_rejects[res.reason] += 1
            self.counters["updates_rejected"] += 1
        for rp in p_repairs + tuple(res.repairs):
            self.repairs[f"{rp.stage}:{rp.kind}"] += 1
        if res.constrained:
            self.counters["state_constrained"] += 1

    def _count_mode_event(self, event: ModeEvent | None, state: StateRecord) -> AcquisitionTransition | None:
        """Count a mode change; the end of acquisition is also kept as an :class:`AcquisitionTransition`."""
        if event is None:
            return None
        self.counters[f"mode_{event.kind}"] += 1
        if event.kind != "acquisition_exit":
            return None
        transition = AcquisitionTransition(state.t_unix_utc_s, state.t_s, state.n_updates,
                                           state.sigma_pos_m / 1000.0, self.scenario.filter.resolved_kappa)
        self.transitions.append(transition)
        return transition

    def _health_after_step(self, event: ModeEvent | None, transition: AcquisitionTransition | None) -> None:
        """A health record at the end of acquisition, at a loss, an impossible state or a hand-over, and
        every ``health_every`` samples."""
        if transition is not None:
            self.emit_health("acquisition_exit")
        elif event is not None and event.kind in ("lost", "impossible_state", "handover"):
            self.emit_health(event.kind)
        elif self._since_health >= self.health_every:
            self.emit_health("periodic")

    def _state_record(self, sample: MagSample, t_s: float, acq: bool, mode: str) -> StateRecord:
        f = self.filter
        # The filters' x and P are read-only and never modified in place (hil.estimation.ukf), so the
        # record can hold them (and views of them) without copying; anything writable is copied.
        x, P = f.x, f.P
        if x.flags.writeable or x.dtype != np.float64:
            x = np.array(x, dtype=np.float64)
        if P.flags.writeable or P.dtype != np.float64:
            P = np.array(P, dtype=np.float64)
        r, v = self._r, self._v
        P_rr = P[r, r]
        sig = math.sqrt(max(float(P_rr[0, 0] + P_rr[1, 1] + P_rr[2, 2]), 0.0))
        return StateRecord(sample.t_unix_utc_s, t_s, self._epoch_utc, sample.counter, x, P, self._labels,
                           x[r], x[v], None if self._bstar is None else float(x[self._bstar]), x[self._bias],
                           P_rr, P[v, v], sig, acq, int(f.n_updates), int(f.n_rejected), mode)

    def _maybe_switch_consider_on(self, t_s: float) -> None:
        """Give the consider parameters their a-priori covariance (diag σ_c², the field error model's or
        ``consider_field_sigma_nT``, uncorrelated with the rest) once
        acquisition is over and ``consider_field_start_h`` has elapsed (docs/guide/scenarios.md: after the
        first orbits
        converge).  Their mean is 0 and stays 0 (zero gain), so this only widens P."""
        from hil.estimation.setup import CONSIDER_FALLBACK_SIGMA_NT
        from hil.estimation.ukf import FilterState

        fs = self.scenario.filter
        if self.modes.consider_in_handover:  # the batch handed them over with their correlations
            self._consider_pending = False
            self.counters["consider_switched_on"] += 1
            return
        if self.acquiring or (t_s - self._t_start_s) / 3600.0 < fs.consider_field_start_h:
            return
        f = self.filter
        c = self.layout.consider
        P = np.array(f.P, dtype=np.float64)
        P[c, :] = 0.0
        P[:, c] = 0.0
        k = np.arange(c.start, c.stop)
        fe = self.bundle.field_error
        sig = (np.asarray(fe.consider_sigma_nT) if fe is not None
               else np.full(k.size, fs.consider_field_sigma_nT or CONSIDER_FALLBACK_SIGMA_NT))
        P[k, k] = sig ** 2
        st = f.state
        f.set_state(FilterState(st.t_s, st.x, P, st.n_updates, st.n_rejected, st.n_consecutive_rejected))
        self._consider_pending = False
        self.counters["consider_switched_on"] += 1

    # ----------------------------------------------------------------- health
    def health(self, event: str = "periodic") -> HealthRecord:
        """The current health record (does not emit it)."""
        t = self.last_state.t_unix_utc_s if self.last_state is not None else (
            self._tag_unix if self._tag_unix is not None else self._last_rx)
        counters = dict(self.counters)
        counters["missing_samples"] = self.assembler.n_missing_samples + self._missing_before_restore
        counters["rejects_total"] = sum(self.rejects.values())
        return HealthRecord(t, event, counters, dict(self.rejects), dict(self.gate_rejects),
                            dict(self.repairs), dict(self.flagged), self.acquiring, tuple(self.transitions),
                            latency_stats(self._lat_window), self._lat_all.stats(),
                            self.sink_errors, time.monotonic() - self._wall0, self.mode,
                            dict(self.mode_counts),
                            tuple(e.to_dict() for e in self.modes.events[-_MODE_EVENTS_KEEP:]))

    def emit_health(self, event: str) -> None:
        """Emit a health record now (:meth:`health` with this ``event``) and start a new latency
        window, as the pipeline's own periodic records do."""
        rec = self.health(event)
        self._lat_window = []
        self._since_health = 0
        self._emit("on_health", rec)

    # ------------------------------------------------------------------- runs
    def _wants(self, hook: str) -> bool:
        """Whether any sink does something with ``hook`` (not :class:`Sink`'s no-op)."""
        base = getattr(Sink, hook)
        return any(getattr(getattr(s, hook, None), "__func__", None) is not base for s in self.sinks)

    def on_frame_batch(self, batch: FrameBatch, *, t_mono_ns: Any = None,
                       after: Callable[[list[StateRecord | RejectRecord]], None] | None = None,
                       keep: bool = True) -> list[StateRecord | RejectRecord]:
        """Feed a :class:`~hil.can.codec.FrameBatch` (frames in arrival order): the same records,
        counters and sink calls, in the same order, as :meth:`on_frame` frame by frame.

        The well-formed sample groups are decoded at once (:func:`~hil.can.codec.decode_groups`);
        a group the assembler takes whole (:meth:`~hil.can.codec.SampleAssembler.take_group`)
        skips the per-frame path, every other frame goes through :meth:`on_frame`.
        ``t_mono_ns``: a sequence of the frames' monotonic receipt times [ns] for the latency
        (None: the clock when a frame is handled).  ``after``: called with the records of each frame
        that completed samples, right after that frame (before the next one is taken), as a caller
        feeding :meth:`on_frame` would act on its result.  Returns the records of the samples
        completed (``keep=False``: none are kept, for a long batch whose records only the sinks
        need).
        """
        asm = self.assembler
        groups = decode_groups(batch, asm.timeout_s)
        starts = groups.start.tolist()
        t_list = batch.t_s.tolist()
        ids = batch.arbitration_id.tolist()
        dlcs = batch.dlc.tolist()
        data = batch.data
        frames_wanted = self._wants("on_frame")
        counters = self.counters
        out: list[StateRecord | RejectRecord] = []
        n = len(t_list)
        i = 0
        j = 0
        n_groups = len(starts)
        while i < n:
            while j < n_groups and starts[j] < i:
                j += 1
            sample = asm.take_group(groups, j, batch) if j < n_groups and starts[j] == i else None
            if sample is None:
                r = self.on_frame(t_list[i], ids[i], data[i], dlcs[i],
                                  t_mono_ns=None if t_mono_ns is None else t_mono_ns[i])
                if r:
                    if keep:
                        out.extend(r)
                    if after is not None:
                        after(r)
                i += 1
                continue
            last = i + FRAMES_PER_SAMPLE - 1
            if frames_wanted:
                for k in range(i, last + 1):
                    self._count_frame(t_list[k], ids[k], data[k], dlcs[k])
            else:
                self._last_rx = t_list[last]
                counters["frames"] += FRAMES_PER_SAMPLE
            t0 = self._clock() if t_mono_ns is None else t_mono_ns[last]
            rec = self._on_decoded(sample, t_list[last], t0)
            if keep:
                out.append(rec)
            if after is not None:
                after([rec])
            i = last + 1
        return out

    def run(self, events: Iterable[tuple[float, int, bytes]] | FrameBatch, *,
            close: bool = True) -> RunSummary:
        """Feed ``(t_rx, arbitration_id, data)`` events (e.g. :func:`hil.io.frames_source.iter_frames`),
        then :meth:`close` (unless ``close=False``); returns a :class:`RunSummary`.

        A :class:`~hil.can.codec.FrameBatch`, or events that give one (``frame_batch()``, as
        :class:`hil.io.frames_source.FrameLog` does for a regular log), go through
        :meth:`on_frame_batch`: the same records and counters, with the complete samples decoded
        together."""
        w0 = time.perf_counter()
        batch = events if isinstance(events, FrameBatch) else None
        if batch is None and callable(getattr(events, "frame_batch", None)):
            batch = events.frame_batch()  # type: ignore[union-attr]
        if batch is not None:
            self.on_frame_batch(batch, keep=False)
        else:
            on_frame = self.on_frame
            for t_rx, fid, data in events:  # type: ignore[union-attr]
                on_frame(t_rx, fid, data)
        if close:
            self.close()
        return RunSummary(dict(self.counters), dict(self.rejects), dict(self.gate_rejects),
                          tuple(self.transitions), self.last_state, time.perf_counter() - w0,
                          self._lat_all.stats())

    def close(self) -> None:
        """End of stream: an open sample becomes ``incomplete_sample``; final health; sinks closed.

        Idempotent.
        """
        if self._closed:
            return
        self._closed = True
        for ev in self.assembler.close(self._last_rx):
            if isinstance(ev, Reject):
                self._decoder_reject(ev)
        self.emit_health("close")
        for s in self.sinks:
            try:
                s.close()
            except TransportError:
                self.sink_errors += 1

    # ----------------------------------------------------------------- resume
    def snapshot(self) -> dict[str, Any]:
        """A JSON-safe dict from which :meth:`restore` continues this run (:mod:`hil.pipeline`, Resume)."""
        return {
            "format": SNAPSHOT_FORMAT,
            "scenario": self.scenario.name,
            "filter_type": type(self.filter).__name__,
            "filter": self.filter.state.to_dict(),
            "acquisition": {"active": self.acquiring, "t_start_s": self._t_start_s,
                            "transitions": [t.to_dict() for t in self.transitions]},
            "modes": self.modes.to_dict(),
            "mode_counts": dict(self.mode_counts),
            "consider_pending": self._consider_pending,
            "counters": dict(self.counters),
            "rejects": dict(self.rejects),
            "gate_rejects": dict(self.gate_rejects),
            "repairs": dict(self.repairs),
            "flagged": dict(self.flagged),
            "missing_samples": self.assembler.n_missing_samples + self._missing_before_restore,
            "last_t_ms": self._last_t_ms,
            "last_counter": self._last_counter,
            "last_t_unix_utc_s": (self._restored_t_unix if self.last_state is None
                                  else self.last_state.t_unix_utc_s),
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from a :meth:`snapshot` (same scenario, same filter type); raises
        :class:`~hil.errors.DataError` for a snapshot of another format, scenario or filter.  A
        covariance that is not positive definite is repaired by the filter's ``set_state`` and
        counted in ``repairs`` (``"set_state:<kind>"``, docs/guide/service.md), so the next health record
        shows it."""
        from hil.estimation.ukf import FilterState

        if snap.get("format") != SNAPSHOT_FORMAT:
            raise DataError(f"pipeline snapshot: format {snap.get('format')!r}, expected {SNAPSHOT_FORMAT!r}")
        if snap.get("scenario") != self.scenario.name:
            raise DataError(f"pipeline snapshot is of scenario {snap.get('scenario')!r}, "
                            f"not {self.scenario.name!r}")
        if snap.get("filter_type") != type(self.filter).__name__:
            raise DataError(f"pipeline snapshot holds a {snap.get('filter_type')} state, the filter is a "
                            f"{type(self.filter).__name__}")
        rep = self.filter.set_state(FilterState.from_dict(snap["filter"]))
        acq = snap["acquisition"]
        self.modes.load(snap["modes"])
        self.mode_counts = Counter({k: int(v) for k, v in snap.get("mode_counts", {}).items()})
        self._t_start_s = float(acq["t_start_s"])
        self.transitions = [
            AcquisitionTransition(float(d["t_unix_utc_s"]), float(d["t_s"]), int(d["n_updates"]),
                                  float(d["sigma_pos_km"]), d["kappa_after"])
            for d in acq["transitions"]]
        self._consider_pending = bool(snap.get("consider_pending", self._consider_pending))
        self.counters = Counter({k: int(v) for k, v in snap["counters"].items()})
        self.rejects = Counter({k: int(v) for k, v in snap["rejects"].items()})
        self.gate_rejects = Counter({k: int(v) for k, v in snap["gate_rejects"].items()})
        self.repairs = Counter({k: int(v) for k, v in snap["repairs"].items()})
        if rep is not None:  # a snapshot whose covariance is not positive definite: repaired, flagged
            self.repairs[f"{rep.stage}:{rep.kind}"] += 1
        self.flagged = Counter({k: int(v) for k, v in snap["flagged"].items()})
        self._missing_before_restore = int(snap.get("missing_samples", 0)) - self.assembler.n_missing_samples
        self._last_t_ms = None if snap["last_t_ms"] is None else int(snap["last_t_ms"])
        self._last_counter = None if snap["last_counter"] is None else int(snap["last_counter"])
        self._resumed_counter_check = self._last_counter is not None
        if snap.get("last_t_unix_utc_s") is not None:
            self._tag_unix = float(snap["last_t_unix_utc_s"])
        t_last = snap.get("last_t_unix_utc_s")
        self._restored_t_unix = None if t_last is None else float(t_last)
        self._apply_mode()

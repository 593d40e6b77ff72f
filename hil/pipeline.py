"""The one estimation pipeline: CAN frames in → decoded samples → filter steps → records to sinks.

``hil estimate`` (a ``frames.log`` offline) and ``hil serve`` (a live bus) drive the *same*
:class:`Pipeline` object (docs/design.md, layer rule 4), so offline and live estimates are identical for the
same
frames.  The data flow of one frame::

    on_frame(t_rx, id, data) ─▶ SampleAssembler (hil.can.codec: DLC, ID, CRC, counters,
         │                       NaN/saturation codes, quaternion norm, time-tag order)
         │                       └─ Reject ─▶ sinks.on_reject
         ▼  MagSample
    step(sample) ─▶ validation (STATUS flags, attitude needed?, filter epoch) ─▶ on_reject
         │        ─▶ t_s = TT seconds since the scenario epoch
         │        ─▶ filter.predict(t_s); filter.update(y, t_s, model=measurement.for_sample(q))
         │        ─▶ acquisition mode bookkeeping (docs/guide/scenarios.md)
         ▼
    sinks.on_sample, on_residual, on_state   (+ on_health every N samples, at a mode change, at close)

Sinks are listeners (:class:`Sink`: every hook a no-op by default); MCAP, Rerun, the truth
comparison, zenoh and the progress bar are sinks.  The pipeline never sees the truth.

Where each check lives (one place each)
---------------------------------------
* Frame and sample integrity, NaN / saturated codes, STATUS bit 0, time tags equal to or earlier
  than the last accepted one: the codec's :class:`~hil.can.codec.SampleAssembler`
  (reason codes :class:`~hil.can.codec.RejectReason`).
* STATUS flags that make a sample useless for the filter, an attitude the measurement model needs
  but the sample lacks: here, reasons :data:`STATUS_REJECTS` and ``"attitude_invalid"``.
* Time order against the *filter*: the assembler's memory is not part of a snapshot, so after
  :meth:`Pipeline.restore` a replayed old sample would pass it; the pipeline then rejects a time tag
  at or before the last one it processed with the assembler's own codes (``time_duplicate``,
  ``time_out_of_order``), and a sample before the filter's initial epoch as ``before_epoch``.
  In an uninterrupted run this guard never fires (the assembler caught it first).
* Outliers and jumps: the filter's NIS gate, and with ``filter.step_window`` its step detector
  for jumps that persist (``step_detected``; armed only outside acquisition) — a residual with
  ``accepted = False``, counted in ``gate_rejects``, never an input reject.

Acquisition mode (docs/guide/scenarios.md, scenario ``[filter] acquisition*``)
------------------------------------------------------------------------------
While acquiring: κ = ``acquisition_kappa`` (UKF ``set_scaling``), and underweighting
``S = f·P_yy + R`` with f = ``acquisition_underweight`` (the core's ``underweight_p = f − 1``).
Exit rule, checked after every update that reached the filter: the RSS position 1σ
``√trace(P_rr)`` below ``acquisition_exit_sigma_km`` for ``acquisition_exit_updates`` consecutive
updates *and* at least ``acquisition_min_h`` after the filter's initial epoch; then κ returns to the
scenario's ``kappa`` and underweighting is switched off.  The transition is an
:class:`AcquisitionTransition` kept in :attr:`Pipeline.transitions`, carried by a health record
(``event = "acquisition_exit"``) emitted at once.

Consider parameters (``[filter] consider_field_*``, :mod:`hil.estimation.state_layout`): when they are
not on from the start, the first sample after acquisition has ended *and* ``consider_field_start_h``
has elapsed gets them switched on before its predict: their block of P becomes σ_c² I with no
correlation to the rest (counter ``consider_switched_on``; kept in the snapshot).

Time
----
A sample's time tag ``t_unix_utc_s`` (POSIX UTC, from the payload) is the mission time of every
record; the filter runs on ``t_s = timescale.from_unix_utc(t).seconds_since(epoch)`` (TT SI seconds
since the scenario epoch, the bundle's time origin).  ``t_rx`` (receive time) is kept but never
used for the estimate.  Frames and frame-level rejects, which have no time tag of their own, get a
mission time from ``t_rx``: as is when ``rx_is_mission_time`` (a ``frames.log`` whose timestamps
*are* mission time), else the last time tag plus the receive time elapsed since it arrived.

Resume
------
:meth:`Pipeline.snapshot` is a JSON-safe dict (filter state, counters, acquisition state, last time
tag and counter; :func:`save_snapshot` writes it atomically, :func:`load_snapshot` reads it back);
:meth:`Pipeline.restore` on a fresh pipeline of the same scenario continues where the snapshot was
taken.  When the split falls between two samples the pipeline itself continues bit-identically (a
half-received sample is lost; its frames are then counted as ``incomplete_sample``); whether the
filter does depends on its models holding no history-dependent caches (tests/test_pipeline.py:
bit-identical with a stateless model; tests/test_estimate_review.py: build_filter's UKF agrees to
< 1 mm).  A counter jump across the resume is recorded as ``counter_gap``.

Typical use (what ``hil estimate`` does; ``hil serve`` the same with a bus and ``on_can_message``)::

    bundle = build_filter(scenario)
    mcap, rrd = McapSink("run.mcap"), RerunSink("run.rrd")
    sinks = [mcap, rrd, TruthSink(TruthTable.from_csv("truth.csv"), [mcap, rrd])]
    summary = Pipeline(bundle, scenario, sinks, rx_is_mission_time=True).run(iter_frames("frames.log"))
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.can.codec import MagSample, Reject, SampleAssembler, Status
from hil.errors import DataError, EstimationError, TransportError
from hil.estimation.acquisition import ModeController
from hil.estimation.tuning import orbit_period_s, resolve_filter_spec
from hil.physics.time import cadence_tags
from hil.scenario import Scenario

FloatArray = NDArray[np.float64]

__all__ = [
    "SNAPSHOT_FORMAT",
    "STATUS_REJECTS",
    "STATUS_FLAGGED",
    "AcquisitionTransition",
    "ErrorRecord",
    "FrameRecord",
    "HealthRecord",
    "Pipeline",
    "RejectRecord",
    "ResidualRecord",
    "SampleRecord",
    "Sink",
    "StateRecord",
    "TruthRecord",
    "RunSummary",
    "load_snapshot",
    "save_snapshot",
]

#: ``format`` of :meth:`Pipeline.snapshot` dicts.
SNAPSHOT_FORMAT = "magnav-hil-pipeline-snapshot/2"
#: STATUS bits that make a sample unusable (pipeline reject with this reason).
STATUS_REJECTS: tuple[tuple[Status, str], ...] = (
    (Status.SENSOR_FAULT, "sensor_fault"),
    (Status.TIME_NOT_SYNCED, "time_not_synced"),
    (Status.CALIBRATION_INVALID, "calibration_invalid"),
)
#: STATUS bits that leave the sample usable but are counted in health (``flagged``).
STATUS_FLAGGED: tuple[tuple[Status, str], ...] = (
    (Status.ATTITUDE_DEGRADED, "attitude_degraded"),
    (Status.TEMPERATURE_OUT_OF_RANGE, "temperature_out_of_range"),
)
_RESERVED_STATUS_MASK = 0xFF80
# plain-int masks for the per-sample fast path (IntFlag arithmetic costs ~2 µs per operation)
_REJECT_STATUS_MASK = sum(int(bit) for bit, _ in STATUS_REJECTS)
_FLAGGED_STATUS_MASK = sum(int(bit) for bit, _ in STATUS_FLAGGED)
_ATTITUDE_INVALID_BIT = int(Status.ATTITUDE_INVALID)
_LATENCY_WINDOW = 4096
#: Whole-run latency: n, mean and max over every sample; p50/p99 over the latest this many samples
#: (a fixed ring buffer, so a service that runs for weeks keeps constant memory: ~9 days at 12 s).
_LATENCY_TOTAL_KEEP = 65536
#: Time tags whose filter times are converted together on a miss (see :meth:`Pipeline.filter_time`).
_FILTER_TIME_AHEAD = 100


# --------------------------------------------------------------------------------------------
# records (what sinks receive)
# --------------------------------------------------------------------------------------------


#: Mode events carried by each health record (the latest ones).
_MODE_EVENTS_KEEP = 8


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """One raw CAN frame as received: ``t_rx`` [s] receive time, ``t_mission`` [POSIX s] its
    mission time (see module docstring), ID, data bytes, DLC, running index from 0."""

    index: int
    t_rx: float
    t_mission: float
    arbitration_id: int
    data: bytes
    dlc: int


@dataclass(frozen=True, slots=True)
class SampleRecord:
    """A sample the decoder accepted: the :class:`~hil.can.codec.MagSample`, its filter time
    ``t_s`` (TT s since the epoch), the receive time of its last frame and a running index."""

    index: int
    sample: MagSample
    t_s: float
    t_rx: float


@dataclass(frozen=True, slots=True)
class RejectRecord:
    """An input the filter did not use, and why.

    ``source``: ``"decoder"`` (codec :class:`~hil.can.codec.RejectReason`), ``"pipeline"``
    (STATUS flags, attitude, time order against the filter), ``"filter"`` (prediction failed).
    ``t_mission``: the sample's time tag when known, else the mission time of the frame.
    """

    reason: str
    detail: str
    source: str
    t_rx: float
    t_mission: float
    arbitration_id: int | None = None
    counter: int | None = None
    t_unix_utc_s: float | None = None


@dataclass(frozen=True, slots=True)
class ResidualRecord:
    """One filter update: the measurement ``measured`` ``(m,)``, the filter's
    :class:`~hil.estimation.ukf.UpdateResult` (innovation, ŷ, S, NIS, gate decision, repairs), the
    repairs of the prediction before it, and the mode it ran in."""

    t_unix_utc_s: float
    t_s: float
    counter: int
    measured: FloatArray
    result: Any  # hil.estimation.ukf.UpdateResult
    predict_repairs: tuple[Any, ...]
    acquisition: bool
    underweight_p: float
    innovation_scale: float
    mode: str = "tracking"


@dataclass(frozen=True, slots=True)
class StateRecord:
    """The filter state after a sample: J2000 ``r_j2000_m`` (3,), ``v_j2000_m_s`` (3,), ``bstar_m2_kg``
    (None without B*), ``bias_nT`` (n_bias,) body frame, the full ``x`` (n,) and ``P`` (n, n) in
    :attr:`labels` order, ``sigma_pos_m = √trace(P_rr)``."""

    t_unix_utc_s: float
    t_s: float
    epoch_utc: str
    counter: int
    x: FloatArray
    P: FloatArray
    labels: tuple[str, ...]
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray
    bstar_m2_kg: float | None
    bias_nT: FloatArray
    P_rr_m2: FloatArray
    P_vv_m2_s2: FloatArray
    sigma_pos_m: float
    acquisition: bool
    n_updates: int
    n_rejected: int
    mode: str = "tracking"


@dataclass(frozen=True, slots=True)
class TruthRecord:
    """The truth state at a sample time (from ``truth.csv``; output-side only)."""

    t_unix_utc_s: float
    t_s: float
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray
    interpolated: bool


@dataclass(frozen=True, slots=True)
class ErrorRecord:
    """Estimate − truth at a sample time.

    ``rss_km`` = |r̂ − r|; ``rsw_km`` (3,) radial/along/cross components in the *truth's* RSW frame
    (:func:`hil.physics.orbits.to_rsw`); ``sigma3_rsw_km`` (3,) = 3·√diag(M P_rr Mᵀ) with M the
    same rotation; ``nees_pos`` = δrᵀ P_rr⁻¹ δr (χ²₃ if consistent); ``nees`` over (r, v) (χ²₆);
    ``vel_rss_m_s`` = |v̂ − v|.
    """

    t_unix_utc_s: float
    t_s: float
    rss_km: float
    rsw_km: FloatArray
    sigma3_rsw_km: FloatArray
    nees_pos: float
    nees: float
    vel_rss_m_s: float
    acquisition: bool
    mode: str = "tracking"


@dataclass(frozen=True, slots=True)
class AcquisitionTransition:
    """The filter left acquisition mode after this sample."""

    t_unix_utc_s: float
    t_s: float
    n_updates: int
    sigma_pos_km: float
    kappa_after: float | str

    def to_dict(self) -> dict[str, Any]:
        return {"t_unix_utc_s": self.t_unix_utc_s, "t_s": self.t_s, "n_updates": self.n_updates,
                "sigma_pos_km": self.sigma_pos_km, "kappa_after": self.kappa_after}


@dataclass(frozen=True, slots=True)
class HealthRecord:
    """Counters and latency; ``event`` says why it was emitted: ``periodic``, ``acquisition_exit``,
    ``close``.  ``latency_ms``: statistics (n, mean, p50, p99, max) of the processing latency —
    monotonic time from the receipt of a sample's completing frame to its state record — over the
    samples since the previous health record; ``latency_total_ms`` over the whole run (n, mean,
    max exact; p50/p99 over the latest ``_LATENCY_TOTAL_KEEP`` samples: constant memory)."""

    t_unix_utc_s: float
    event: str
    counters: dict[str, int]
    rejects: dict[str, int]
    gate_rejects: dict[str, int]
    repairs: dict[str, int]
    flagged: dict[str, int]
    acquisition: bool
    transitions: tuple[AcquisitionTransition, ...]
    latency_ms: dict[str, float]
    latency_total_ms: dict[str, float]
    sink_errors: int
    wall_elapsed_s: float
    mode: str = "tracking"
    mode_counts: dict[str, int] = field(default_factory=dict)
    mode_events: tuple[dict[str, Any], ...] = ()


class Sink:
    """A listener of the pipeline; override what you need (all hooks are no-ops).

    A sink raising :class:`~hil.errors.TransportError` is counted (``sink_errors`` in health) and
    the pipeline goes on; any other exception is a bug and propagates.
    """

    def on_frame(self, rec: FrameRecord) -> None:
        """A raw frame (every frame, good or bad)."""

    def on_sample(self, rec: SampleRecord) -> None:
        """A sample the decoder accepted (before the pipeline's own checks)."""

    def on_reject(self, rec: RejectRecord) -> None:
        """A frame or sample that will not reach the filter."""

    def on_residual(self, rec: ResidualRecord) -> None:
        """A filter update (accepted or gated out)."""

    def on_state(self, rec: StateRecord) -> None:
        """The state after a sample reached the filter."""

    def on_truth(self, rec: TruthRecord) -> None:
        """The truth at a state's time (emitted by :class:`hil.io.truth.TruthSink`)."""

    def on_error(self, rec: ErrorRecord) -> None:
        """Estimate − truth (emitted by :class:`hil.io.truth.TruthSink`)."""

    def on_health(self, rec: HealthRecord) -> None:
        """Counters and latency."""

    def close(self) -> None:
        """End of the run: finish files."""


@dataclass
class RunSummary:
    """What :meth:`Pipeline.run` returns: final counters and the last state (None if no sample)."""

    counters: dict[str, int]
    rejects: dict[str, int]
    gate_rejects: dict[str, int]
    transitions: tuple[AcquisitionTransition, ...]
    last_state: StateRecord | None
    wall_time_s: float
    latency_total_ms: dict[str, float] = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        n = self.counters.get("samples_processed", 0)
        return n / self.wall_time_s if self.wall_time_s > 0 else math.nan


def _latency_stats(values_ns: Sequence[int]) -> dict[str, float]:
    if not values_ns:
        return {"n": 0, "mean": math.nan, "p50": math.nan, "p99": math.nan, "max": math.nan}
    a = np.asarray(values_ns, dtype=np.float64) * 1e-6
    p50, p99 = np.percentile(a, [50.0, 99.0])
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(p50), "p99": float(p99),
            "max": float(a.max())}


class _LatencyTotal:
    """Whole-run latency statistics in constant memory: exact n, mean and max; p50/p99 over the
    latest ``_LATENCY_TOTAL_KEEP`` values (a ring buffer of ns)."""

    __slots__ = ("ring", "n", "sum_ns", "max_ns")

    def __init__(self) -> None:
        self.ring = np.zeros(_LATENCY_TOTAL_KEEP, dtype=np.int64)
        self.n = 0
        self.sum_ns = 0
        self.max_ns = 0

    def add(self, lat_ns: int) -> None:
        self.ring[self.n % _LATENCY_TOTAL_KEEP] = lat_ns
        self.n += 1
        self.sum_ns += lat_ns
        if lat_ns > self.max_ns:
            self.max_ns = lat_ns

    def stats(self) -> dict[str, float]:
        if self.n == 0:
            return _latency_stats(())
        kept = self.ring[:min(self.n, _LATENCY_TOTAL_KEEP)].astype(np.float64) * 1e-6
        p50, p99 = np.percentile(kept, [50.0, 99.0])
        return {"n": self.n, "mean": self.sum_ns / self.n * 1e-6, "p50": float(p50), "p99": float(p99),
                "max": self.max_ns * 1e-6}


# --------------------------------------------------------------------------------------------
# the pipeline
# --------------------------------------------------------------------------------------------


class Pipeline:
    """Frames (or samples) in, filter steps out to sinks.  See the module docstring.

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
        True when ``t_rx`` is already mission time (a ``frames.log``); see module docstring.
    clock_ns:
        Monotonic clock for the latency (default :func:`time.perf_counter_ns`).
    """

    def __init__(self, bundle: Any, scenario: Scenario, sinks: Iterable[Sink] = (), *,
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
        self._lat_all = _LatencyTotal()
        self._pending_t_mono: int | None = None
        self._ft_cache: dict[float, float] = {}
        self._ft_last: float | None = None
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

    def _after_frame(self, t_rx: float, fid: int, data: bytes, dlc: int, t0: int,
                     events: list[MagSample | Reject]) -> list[StateRecord | RejectRecord]:
        self._last_rx = t_rx
        idx = self.counters["frames"]
        self.counters["frames"] += 1
        self._emit("on_frame", FrameRecord(idx, t_rx, self._mission_time(t_rx), fid, data, dlc))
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
        if hit is not None:
            return hit
        tags = cadence_tags(t, last, _FILTER_TIME_AHEAD)
        ft = np.asarray(self.timescale.from_unix_utc(np.array(tags)).seconds_since(self.epoch),
                        dtype=np.float64).tolist()
        cache.clear()
        cache.update(zip(tags, ft, strict=True))
        return float(ft[0])

    def step(self, sample: MagSample, *, t_rx: float | None = None,
             t_mono_ns: int | None = None) -> StateRecord | RejectRecord:
        """The core step for one decoded sample (also usable without frames, e.g. an MCAP replay)."""
        t0 = self._clock() if t_mono_ns is None else t_mono_ns
        rx = sample.t_unix_utc_s if t_rx is None else t_rx
        t_s = self.filter_time(sample.t_unix_utc_s) if math.isfinite(sample.t_unix_utc_s) else math.nan
        idx = self.counters["samples_decoded"]
        self.counters["samples_decoded"] += 1
        self._emit("on_sample", SampleRecord(idx, sample, t_s, rx))
        # --- validation (module docstring: what is checked here and what in the codec)
        if not math.isfinite(t_s):
            return self._pipeline_reject("nan_value", "no time tag", sample, rx)
        st = int(sample.status)
        if st & _REJECT_STATUS_MASK:
            for bit, reason in STATUS_REJECTS:
                if st & bit:
                    return self._pipeline_reject(reason, f"STATUS 0x{st:04X}: {bit.name}", sample, rx)
        att_invalid = bool(st & _ATTITUDE_INVALID_BIT)
        if att_invalid and self._needs_attitude:
            return self._pipeline_reject("attitude_invalid", f"measurement {self.measurement_kind!r} needs "
                                         "the attitude; STATUS ATTITUDE_INVALID", sample, rx)
        b = sample.b_body_nT
        q = sample.q_body_from_j2000
        if not math.isfinite(float(b.sum())) or (not att_invalid and not math.isfinite(float(q.sum()))):
            return self._pipeline_reject("nan_value", "non-finite field or attitude", sample, rx)
        t_ms = round(sample.t_unix_utc_s * 1000.0)
        if self._last_t_ms is not None and t_ms <= self._last_t_ms:
            reason = "time_duplicate" if t_ms == self._last_t_ms else "time_out_of_order"
            return self._pipeline_reject(reason, f"time tag {t_ms} ms ≤ last processed {self._last_t_ms} ms",
                                         sample, rx)
        if t_s < self.filter.t_s - 1e-9:
            return self._pipeline_reject("before_epoch", f"t = {t_s:.3f} s before the filter epoch "
                                         f"{self.filter.t_s:.3f} s", sample, rx)
        if st & _FLAGGED_STATUS_MASK:
            for bit, name in STATUS_FLAGGED:
                if st & bit:
                    self.flagged[name] += 1
        if st & _RESERVED_STATUS_MASK:
            self.flagged["reserved_status_bits"] += 1
        if self._resumed_counter_check:
            self._resumed_counter_check = False
            if self._last_counter is not None:
                d = (sample.counter - self._last_counter) & 0xFF
                if d != 1:
                    rej = RejectRecord("counter_gap", f"across resume: counter {self._last_counter} -> "
                                       f"{sample.counter}", "pipeline", rx, sample.t_unix_utc_s, None,
                                       sample.counter, sample.t_unix_utc_s)
                    self.rejects["counter_gap"] += 1
                    self._emit("on_reject", rej)
        # --- filter
        f = self.filter
        if self._consider_pending:
            self._maybe_switch_consider_on(t_s)
        try:
            prec = f.predict(t_s)
        except EstimationError as exc:
            return self._pipeline_reject("predict_failed", str(exc), sample, rx, source="filter")
        p_repairs: tuple[Any, ...] = tuple(prec.repairs) if prec is not None else ()
        if self.measurement_dim == 1:
            y = np.array([math.sqrt(float(b @ b))])
        else:
            y = np.array(b, dtype=np.float64)
        model = self.measurement.for_sample(None if att_invalid else q)  # a scalar model needs no q
        res = f.update(y, t_s, model=model)
        self._last_t_ms = t_ms
        self._last_counter = sample.counter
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
        was_acq, mode_before = self.acquiring, self.mode
        self._emit("on_residual", ResidualRecord(sample.t_unix_utc_s, t_s, sample.counter, y, res, p_repairs,
                                                 was_acq, f.underweight_p, f.innovation_scale, mode_before))
        P_rr = f.P[self._r, self._r]
        sigma = math.sqrt(max(float(P_rr[0, 0] + P_rr[1, 1] + P_rr[2, 2]), 0.0))
        mode, event = self.modes.after_update(t_s, y, None if att_invalid else q, res, sigma)
        self.mode_counts[mode] += 1
        state = self._state_record(sample, t_s, mode != "tracking", mode)
        transition = None
        if event is not None:
            self.counters[f"mode_{event.kind}"] += 1
            if event.kind == "acquisition_exit":
                transition = AcquisitionTransition(state.t_unix_utc_s, state.t_s, state.n_updates,
                                                   state.sigma_pos_m / 1000.0,
                                                   self.scenario.filter.resolved_kappa)
                self.transitions.append(transition)
        lat = self._clock() - t0
        self._lat_window.append(lat)
        self._lat_all.add(lat)
        self._emit("on_state", state)
        self.last_state = state
        self._since_health += 1
        if transition is not None:
            self._emit_health("acquisition_exit")
        elif event is not None and event.kind in ("lost", "impossible_state", "handover"):
            self._emit_health(event.kind)
        elif self._since_health >= self.health_every:
            self._emit_health("periodic")
        return state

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
                            _latency_stats(self._lat_window), self._lat_all.stats(),
                            self.sink_errors, time.monotonic() - self._wall0, self.mode,
                            dict(self.mode_counts),
                            tuple(e.to_dict() for e in self.modes.events[-_MODE_EVENTS_KEEP:]))

    def _emit_health(self, event: str) -> None:
        rec = self.health(event)
        self._lat_window = []
        self._since_health = 0
        self._emit("on_health", rec)

    # ------------------------------------------------------------------- runs
    def run(self, events: Iterable[tuple[float, int, bytes]], *, close: bool = True) -> RunSummary:
        """Feed ``(t_rx, arbitration_id, data)`` events (e.g. :func:`hil.io.frames_source.iter_frames`),
        then :meth:`close` (unless ``close=False``); returns a :class:`RunSummary`."""
        w0 = time.perf_counter()
        on_frame = self.on_frame
        for t_rx, fid, data in events:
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
        self._emit_health("close")
        for s in self.sinks:
            try:
                s.close()
            except TransportError:
                self.sink_errors += 1

    # ----------------------------------------------------------------- resume
    def snapshot(self) -> dict[str, Any]:
        """A JSON-safe dict from which :meth:`restore` continues this run (module docstring)."""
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


def save_snapshot(path: str | Path, snap: dict[str, Any]) -> None:
    """Write a :meth:`Pipeline.snapshot` as JSON atomically (temporary file, fsync, rename), so a kill
    at any moment leaves either the previous or the new snapshot.  Floats round-trip exactly."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(snap, fh, allow_nan=False, separators=(",", ":"))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except (OSError, ValueError) as exc:
        raise TransportError(f"cannot write the pipeline snapshot {p}: {exc}") from None


def load_snapshot(path: str | Path) -> dict[str, Any]:
    """Read a snapshot written by :func:`save_snapshot` (:class:`~hil.errors.DataError` if unreadable)."""
    p = Path(path)
    try:
        with open(p, encoding="utf-8") as fh:
            snap = json.load(fh)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read the pipeline snapshot {p}: {exc}") from None
    if not isinstance(snap, dict) or snap.get("format") != SNAPSHOT_FORMAT:
        raise DataError(f"{p}: not a pipeline snapshot ({SNAPSHOT_FORMAT})")
    return snap

"""The one estimation pipeline: CAN frames in → decoded samples → filter steps → records to sinks.

``hil estimate`` (a ``frames.log`` offline) and ``hil serve`` (a live bus) drive the *same*
:class:`Pipeline` object (docs/design.md, layer rule 4), so offline and live estimates are identical
for the same frames.  The data flow of one frame::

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
  but the sample lacks: :mod:`hil.pipeline.validation`, reasons :data:`STATUS_REJECTS` and
  ``"attitude_invalid"``.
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

Modules
-------
* :mod:`hil.pipeline.records`: the records sinks receive, and :class:`RunSummary`;
* :mod:`hil.pipeline.sink`: :class:`Sink` and :class:`RecordCollector`;
* :mod:`hil.pipeline.validation`: the pipeline's checks of a decoded sample;
* :mod:`hil.pipeline.core`: :class:`Pipeline` (the step, modes, consider parameters, health, snapshot);
* :mod:`hil.pipeline.latency`, :mod:`hil.pipeline.snapshot`: latency statistics, snapshot files.

Every public name is importable from :mod:`hil.pipeline` itself.  :class:`Pipeline` (which loads the
filter's kernels) is imported on first use, so a module that only needs a sink or the records
(``hil watch``'s zenoh side, for one) stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hil.pipeline.latency import LATENCY_TOTAL_KEEP
from hil.pipeline.records import (
    AcquisitionTransition,
    ErrorRecord,
    FrameRecord,
    HealthRecord,
    RejectRecord,
    ResidualRecord,
    RunSummary,
    SampleRecord,
    StateRecord,
    TruthRecord,
)
from hil.pipeline.sink import RECORD_KINDS, RecordCollector, Sink
from hil.pipeline.snapshot import SNAPSHOT_FORMAT, load_snapshot, save_snapshot
from hil.pipeline.validation import STATUS_FLAGGED, STATUS_REJECTS

if TYPE_CHECKING:
    from hil.pipeline.core import Pipeline

__all__ = [
    "LATENCY_TOTAL_KEEP",
    "RECORD_KINDS",
    "SNAPSHOT_FORMAT",
    "STATUS_REJECTS",
    "STATUS_FLAGGED",
    "AcquisitionTransition",
    "ErrorRecord",
    "FrameRecord",
    "HealthRecord",
    "Pipeline",
    "RecordCollector",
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


def __getattr__(name: str) -> Any:
    """:class:`Pipeline`, imported from :mod:`hil.pipeline.core` on first use."""
    if name == "Pipeline":
        from hil.pipeline.core import Pipeline

        return Pipeline
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

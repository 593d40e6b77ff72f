"""``hil serve``: the estimator service — a live CAN bus in, zenoh, MCAP and Rerun out.

    hil serve [--interface I] [--channel C] [--can-config F] [--can-filter ID:MASK] [--bitrate B]
              [--scenario F] [--truth F] [--spacecraft S] [--mcap F] [--rrd F] [--rerun-connect URL]
              [--zenoh-listen E] [--zenoh-connect E] [--zenoh-config F] [--no-zenoh]
              [--resume RUN.mcap] [--snapshot-every N] [--idle-exit S] [--rx-queue-max N] [--quiet]

Data flow (one process, one asyncio event loop; a thread only for a bus without a descriptor)::

    can.Bus ─ drained per loop pass ─▶ CanSource (hil.io.can_source) ─▶ [ResumeGate] ─▶ Pipeline.on_frame
        │                                                                       (the codec validates
        │                                                                        and assembles samples)
        ▼
    Pipeline (hil.pipeline, the object ``hil estimate`` drives offline) ─▶ sinks, in this order:
        McapSink (+ /estimate/snapshot) · RerunSink · TruthSink (--truth) · ZenohSink · status line

Because ``hil estimate`` and ``hil serve`` drive the *same* :class:`~hil.pipeline.Pipeline` with the
same :func:`~hil.estimation.setup.build_filter`, the same frames give bit-identical estimates offline
and live (docs/design.md, layer rule 4; tests/test_serve_e2e.py checks it).  The filter runs on the samples'
time
tags, never on the receive clock.

Start-up order, so that "ready" means ready: scenario → filter → **warm-up** (a throw-away filter of
the same scenario takes two steps, so numba's kernels are compiled or loaded from cache *before*
any frame can arrive: a compile while frames arrive would hold the first samples back by up to a
minute, and pile up a backlog of that length) →
MCAP / Rerun files → CAN bus and its reader on the loop → zenoh session, publishers, queryable and the
liveliness token ``hil/<spacecraft>/alive`` → the line ``hil serve: ready ...`` on stderr.

Defaults (decided here, documented in the README):

* ``--scenario``: the shipped recording's ``recordings/magsat-1980-02-02/scenario.toml`` (the one
  ``hil demo`` and ``docker compose`` replay), resolved next to the ``hil`` package; its name is
  printed at start.  Anything else needs ``--scenario`` (with ``--resume``: the scenario recorded
  in the snapshot).
* ``--mcap`` / ``--rrd``: ``runs/serve-<UTC time>/run.mcap`` and ``run.rrd``; with ``--resume RUN.mcap``:
  ``RUN.resumed.mcap`` and ``RUN.resumed.rrd`` beside it.
* zenoh: peer on ``tcp/127.0.0.1:7447`` with multicast scouting off (:func:`hil.io.zenoh_io.zenoh_config`);
  ``--no-zenoh`` runs without it.  ``<spacecraft>`` = the scenario's name unless ``--spacecraft``.
* bus: socketcan ``vcan0`` when it is up, else udp_multicast on python-can's default group
  (:func:`hil.io.can_source.can_bus_config`; a ``--can-config`` INI file can set e.g. ``port``).

Idle moments: whenever the loop has processed every frame that came (the receive queue is empty), it
first lets the zenoh publisher thread put the states just recorded, then takes a checkpoint left due at
the last sample boundary, fills the filter's time-keyed caches for the sample expected next
(:meth:`Pipeline.prefetch`: the time conversion, the RK4 stage geometry of the next ~100 predictions,
the field model's coefficients; the same bits as when filled on demand, tests/test_prefetch.py) and
writes the MCAP records held behind queued Foxglove positions.  So no sample that has come waits
behind work that comes in blocks.  A bus that keeps the queue full leaves no idle moment; that work is
then done where it falls due, as ``hil estimate`` does it.

Health: the pipeline's ``/health`` record every 500 samples, plus one (event ``interval``) every
:data:`HEALTH_INTERVAL_S` of wall time while frames arrive, so a zenoh watcher sees fresh counters at
any cadence.  Its counters include the receive queue (:class:`~hil.io.can_source.CanSource`):
``rx_backlog`` (frames waiting for the filter when the last frame was taken), ``rx_backlog_max``,
``rx_backlog_limit`` (its bound, ``--rx-queue-max``) and ``rx_dropped`` (frames the full queue
dropped) — a replay that outruns the filter shows up there first.  Overload costs frames, never
memory or the service: beyond the bound new frames are dropped and counted, the samples they
belonged to become rejects (``incomplete_sample``, ``counter_gap``), and once the sender slows
down every sample is processed again (tests/test_serve_overload.py).

Stopping: SIGINT or SIGTERM (asyncio signal handlers) → the frames already queued are processed →
a last snapshot → :meth:`Pipeline.close` (an open sample becomes ``incomplete_sample``, a final
``/health`` record, the MCAP summary written, the ``.rrd`` flushed, the zenoh token withdrawn) →
exit 0.  ``--idle-exit S`` also stops, the same way, once the bus is idle (for tests and ``hil demo``):
no frame was *received* for S seconds — the time since the receive path last read a frame from
the bus (:attr:`~hil.io.can_source.CanSource.t_last_rx_monotonic`), not since the filter last took
one — and no frame waits in the receive queue, on two housekeeping passes (every
:data:`HOUSEKEEPING_S`) in a row (:func:`~hil.serve.service.idle_exit_due`).  Idle counting starts
with the first frame.  So a filter step or a stalled machine longer than S is not idleness: the
service works off what arrived meanwhile and stops S seconds after the sender went quiet, with every
frame received processed.  A failing bus is exit 1, after the files were finished.

Bad input (docs/guide/service.md) is the pipeline's and the codec's business: counted (``/health`` rejects),
recorded with its reason (``/mag/reject``), never a crash, never a silent filter update.  The zenoh
sink never raises and publishes with congestion control DROP, so a zenoh peer that appears,
disappears or stalls never stops estimating or recording; MCAP is the record of truth.

Crash safety and resume (docs/guide/service.md)
-----------------------------------------------
The MCAP is flushed only at *checkpoints*, and every checkpoint first writes the pipeline's
:meth:`~hil.pipeline.Pipeline.snapshot` as a message on ``/estimate/snapshot`` (schema
:data:`SNAPSHOT_SCHEMA`) and then closes the chunk.  A checkpoint is taken right after a sample's state
was recorded (so between two samples, the point where :meth:`Pipeline.restore` continues
bit-identically; the one after the first sample at once, a later one at the loop's next idle moment, or
at the next sample boundary if the loop was busy until then) once ``--snapshot-every`` samples (default
:data:`DEFAULT_SNAPSHOT_EVERY`) or :data:`FLUSH_INTERVAL_S` of wall time have passed since the last one,
and right after the first sample; besides, at the start (before the ready line, so a kill at any later
moment leaves a file ``--resume`` continues: one killed before its first sample starts over from the
scenario's initial state), once the bus has been quiet for :data:`FLUSH_INTERVAL_S`, after
:data:`JUNK_FLUSH_INTERVAL_S` when only bad frames arrive, and at the end.  Every snapshot carries the
time of the filter state it holds (the last processed time tag, also while a resumed run is still
skipping; the scenario epoch before the first sample) as ``time_utc`` and as its log time. So a SIGKILL
leaves a file whose readable part (its completed chunks, :func:`hil.io.mcap_sink.read_mcap`) ends with a
snapshot taken after the last sample it holds: the old file and the resumed run's new file together hold
every record once.  (Only a chunk the mcap writer closes on its own, above 32 MiB, or a checkpoint while
the bus carries nothing but bad frames can break this; the resumed run then repeats a few records, never
a filter step.)  A checkpoint while samples flow hands its chunk to the MCAP writer's thread, which
compresses and writes it a few ms later (:meth:`hil.io.mcap_sink.McapSink.flush` with ``wait=False``); a
kill within those ms leaves the file ending at the checkpoint before, which is as good a place to resume
from.

``hil serve --resume RUN.mcap`` reads the last snapshot of RUN.mcap (finished or torn), restores the
pipeline from it and writes a new MCAP.  The front end can then replay the recording again from
the start (or with ``--start-offset``): a :class:`ResumeGate` assembles the incoming frames with
its own codec assembler and drops, silently, every sample whose time tag is at or before the
snapshot's last one — counted as ``resumed_skip`` (samples) and ``resumed_skip_frames`` in the
pipeline's counters for this run, and as ``resumed_skip_total`` / ``resumed_skip_frames_total``
over the run and all its earlier resumes, not as rejects — until the first later sample opens the
gate; from then on
frames go straight to the pipeline.  The resumed filter therefore takes exactly the steps the
uninterrupted run would have taken after the snapshot, and its final estimate is bit-identical
(tests/test_serve_resume.py).

Example::

    hil serve --scenario recordings/magsat-1980-02-02/scenario.toml \\
              --truth recordings/magsat-1980-02-02/truth.csv --mcap run.mcap --rrd run.rrd &
    firmware-sim play recordings/magsat-1980-02-02/frames.log --speed 600
    hil watch                     # another terminal: one line per state
    kill -INT %1                  # MCAP and RRD finished, exit 0
"""

from hil.serve.cli import default_scenario_path, main, options_from_args, register, run
from hil.serve.outputs import Outputs, build_outputs
from hil.serve.resume import (
    RESUME_GATE_MAX_PENDING,
    SNAPSHOT_SCHEMA,
    SNAPSHOT_SCHEMA_NAME,
    SNAPSHOT_TOPIC,
    ResumeGate,
    SnapshotRecorder,
    iso_utc_or_none,
    last_snapshot,
    restore_pipeline,
    resumed_path,
)
from hil.serve.service import (
    ASSEMBLER_TIMEOUT_S,
    DEFAULT_SNAPSHOT_EVERY,
    FLUSH_INTERVAL_S,
    HEALTH_INTERVAL_S,
    HOUSEKEEPING_S,
    JUNK_FLUSH_INTERVAL_S,
    MCAP_CHUNK_BYTES,
    RX_BUFFER_BYTES,
    ServeOptions,
    ServeResult,
    Service,
    enlarge_rx_buffer,
    idle_exit_due,
    serve,
    warm_up,
)

__all__ = [
    "ASSEMBLER_TIMEOUT_S", "DEFAULT_SNAPSHOT_EVERY", "FLUSH_INTERVAL_S", "HEALTH_INTERVAL_S",
    "HOUSEKEEPING_S", "JUNK_FLUSH_INTERVAL_S", "MCAP_CHUNK_BYTES", "RESUME_GATE_MAX_PENDING",
    "RX_BUFFER_BYTES", "SNAPSHOT_SCHEMA", "SNAPSHOT_SCHEMA_NAME", "SNAPSHOT_TOPIC", "Outputs", "ResumeGate",
    "ServeOptions", "ServeResult", "Service", "SnapshotRecorder", "build_outputs", "default_scenario_path",
    "enlarge_rx_buffer", "idle_exit_due", "iso_utc_or_none", "last_snapshot", "main", "options_from_args",
    "register", "restore_pipeline", "resumed_path", "run", "serve", "warm_up"
]

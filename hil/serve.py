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
exit 0.  ``--idle-exit S`` also stops once S seconds passed without a frame after the first one
(for tests and ``hil demo``).  A failing bus is exit 1, after the files were finished.

Bad input (docs/guide/service.md) is the pipeline's and the codec's business: counted (``/health`` rejects),
recorded with its reason (``/mag/reject``), never a crash, never a silent filter update.  The zenoh
sink never raises and publishes with congestion control DROP, so a zenoh peer that appears,
disappears or stalls never stops estimating or recording; MCAP is the record of truth.

Crash safety and resume (docs/guide/service.md)
-----------------------------------------------
The MCAP is flushed only at *checkpoints*, and every checkpoint first writes the pipeline's
:meth:`~hil.pipeline.Pipeline.snapshot` as a message on ``/estimate/snapshot`` (schema
:data:`SNAPSHOT_SCHEMA`) and then closes the chunk.  A checkpoint is taken right after a sample's
state was recorded (so between two samples, the point where :meth:`Pipeline.restore` continues
bit-identically) once ``--snapshot-every`` samples (default :data:`DEFAULT_SNAPSHOT_EVERY`) or
:data:`FLUSH_INTERVAL_S` of wall time have passed since the last one, and right after the first
sample; besides, at the start (before the ready line, so a kill at any later moment leaves a file
``--resume`` continues: one killed before its first sample starts over from the scenario's initial
state), once the bus has been quiet for :data:`FLUSH_INTERVAL_S`, after
:data:`JUNK_FLUSH_INTERVAL_S` when only bad frames arrive, and at the end.  Every snapshot carries
the time of the filter state it holds (the last processed time tag, also while a resumed run is
still skipping; the scenario epoch before the first sample) as ``time_utc`` and as its log time.
So a SIGKILL leaves a file whose readable part (its completed chunks,
:func:`hil.io.mcap_sink.read_mcap`) ends with a snapshot taken after the last sample it
holds: the old file and the resumed run's new file together hold every record once.  (Only a chunk
the mcap writer closes on its own, above 32 MiB, or a checkpoint while the bus carries nothing but
bad frames can break this; the resumed run then repeats a few records, never a filter step.)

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

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import signal
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from hil.errors import ConfigError, DataError, EstimationError

__all__ = [
    "DEFAULT_SNAPSHOT_EVERY", "FLUSH_INTERVAL_S", "SNAPSHOT_SCHEMA", "SNAPSHOT_SCHEMA_NAME", "SNAPSHOT_TOPIC",
    "ResumeGate", "ServeOptions", "ServeResult", "Service", "SnapshotRecorder", "default_scenario_path",
    "enlarge_rx_buffer", "last_snapshot", "options_from_args", "register", "resumed_path", "run", "serve",
    "warm_up",
]

log = logging.getLogger(__name__)

#: MCAP topic of the pipeline snapshots (crash-safe resume points).
SNAPSHOT_TOPIC = "/estimate/snapshot"
SNAPSHOT_SCHEMA_NAME = "magnav_hil.PipelineSnapshot"
#: Default ``--snapshot-every``: a checkpoint at least every this many processed samples.
DEFAULT_SNAPSHOT_EVERY = 500
#: A checkpoint at least this often [s] of wall time while samples arrive (or after the bus went quiet).
FLUSH_INTERVAL_S = 2.0
#: A checkpoint also after this long [s] without one while frames arrive but no sample completes.
JUNK_FLUSH_INTERVAL_S = 10.0
#: Period of the housekeeping task [s]: idle exit, assembler time-out, interval checkpoints, status.
HOUSEKEEPING_S = 0.1
#: A ``/health`` record (event ``interval``) at least this often [s] while frames arrive, besides the
#: pipeline's own every 500 samples (which at a 12 s cadence would be 100 min apart).
HEALTH_INTERVAL_S = 5.0
#: The chunk size of the service's MCAP [bytes]: large, so chunks close at checkpoints, not by size.
MCAP_CHUNK_BYTES = 32 << 20
#: The codec assembler's incomplete-sample time-out on the receive clock [s] (the pipeline's default).
ASSEMBLER_TIMEOUT_S = 1.0
#: Frames the resume gate holds at most while it waits for a sample to decide.
RESUME_GATE_MAX_PENDING = 10_000
#: Receive buffer asked for on the bus socket [bytes] (the kernel caps it at net.core.rmem_max and
#: doubles it for bookkeeping).  The default (~208 KiB, ~200 small datagrams or ~400 CAN frames) is
#: 0.1 s at 2,000 frames/s: a chunk compression, a Rerun batch or a busy machine can stall longer.
RX_BUFFER_BYTES = 8 << 20

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
         "required": ["sec", "nsec"], "additionalProperties": False}
#: JSON schema of ``/estimate/snapshot`` messages.
SNAPSHOT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "PipelineSnapshot",
    "description": "A resume point of hil serve: hil.pipeline.Pipeline.snapshot() after the last sample "
                   "recorded before it (filter state x, P and counters, acquisition state, last time tag and "
                   "counter). `hil serve --resume RUN.mcap` continues from the last one in the file.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "time_utc": {"type": ["string", "null"],
                     "description": "time of the filter state it holds, ISO-8601 UTC: the last processed "
                                    "time tag (the scenario epoch before the first sample)"},
        "reason": {"type": "string", "enum": ["start", "samples", "interval", "close"]},
        "samples_processed": {"type": "integer", "minimum": 0},
        "frames": {"type": "integer", "minimum": 0},
        "scenario_path": {"type": ["string", "null"]},
        "truth_path": {"type": ["string", "null"]},
        "spacecraft": {"type": "string"},
        "recording_id": {"type": ["string", "null"], "description": "Rerun recording id of the run"},
        "snapshot": {"type": "object", "description": "hil.pipeline.Pipeline.snapshot()",
                     "properties": {"format": {"type": "string"}}, "required": ["format"]},
    },
    "required": ["timestamp", "time_utc", "reason", "samples_processed", "frames", "scenario_path",
                 "truth_path", "spacecraft", "recording_id", "snapshot"],
    "additionalProperties": False,
}


# ------------------------------------------------------------------------------------ helpers


def default_scenario_path() -> Path:
    """``<repository>/recordings/magsat-1980-02-02/scenario.toml`` (the shipped recording's scenario)."""
    return Path(__file__).resolve().parent.parent / "recordings" / "magsat-1980-02-02" / "scenario.toml"


def resumed_path(path: Path, suffix: str) -> Path:
    """``RUN.mcap`` → ``RUN.resumed<suffix>`` (the default outputs of ``--resume RUN.mcap``)."""
    return path.with_name(path.stem + ".resumed" + suffix)


def _utc_stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def _iso(t_unix_s: float | None) -> str | None:
    if t_unix_s is None or not math.isfinite(t_unix_s):
        return None
    ms = round(t_unix_s * 1000.0)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ms // 1000)) + f".{ms % 1000:03d}Z"


def warm_up(scenario: Any) -> float:
    """Compile (or load from numba's cache) the filter's kernels before the service says ready.

    Builds a throw-away filter of ``scenario`` (:func:`~hil.estimation.setup.build_filter`; the
    service's own filter stays untouched, so its results do not depend on the warm-up) and runs two
    predict/update steps with a made-up measurement (|B| = 30,000 nT, identity attitude).  Returns
    the wall time [s]: about 0.05 s with a warm numba cache.
    """
    import numpy as np

    from hil.estimation.setup import build_filter

    t0 = time.perf_counter()
    b = build_filter(scenario)
    f = b.filter
    m = int(getattr(b.measurement, "m", 1))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    dt = float(scenario.sample_interval_s)
    for k in (1, 2):
        try:
            f.predict(k * dt)
            f.update(np.full(m, 30_000.0 / math.sqrt(m)), k * dt, model=b.measurement.for_sample(q))
        except EstimationError:  # the made-up numbers may upset the filter: compiling was the point
            break
    return time.perf_counter() - t0


def last_snapshot(mcap_path: str | Path) -> dict[str, Any]:
    """The last ``/estimate/snapshot`` message of an MCAP (finished or left torn by a SIGKILL).

    Raises :class:`~hil.errors.ConfigError` when the file does not exist and
    :class:`~hil.errors.DataError` when it holds no snapshot.
    """
    from hil.io.mcap_sink import read_mcap

    p = Path(mcap_path)
    if not p.is_file():
        raise ConfigError(f"--resume {p}: no such MCAP file", key="resume")
    fresh = "Nothing can be resumed from it: start hil serve without --resume and replay the recording " \
            "from the start."
    if p.stat().st_size == 0:
        raise DataError(f"--resume {p}: the file holds no {SNAPSHOT_TOPIC} message: it is empty (0 bytes), "
                        f"so the run that wrote it was stopped before its first checkpoint. {fresh}")
    res = read_mcap(p, topics={SNAPSHOT_TOPIC})
    msgs = res.topics.get(SNAPSHOT_TOPIC, [])
    if not msgs:
        command = _mcap_command(p)
        state = "finished" if res.finished else "torn (its writer was killed)"
        if command == "hil serve":
            why = f"a {state} file of hil serve that was stopped before its first checkpoint"
        elif command is not None:
            why = f"a {state} file written by {command}, which records no snapshots; only hil serve's " \
                  "files can be resumed"
        else:
            why = f"a {state} MCAP without magnav-hil metadata, not written by hil serve"
        raise DataError(f"--resume {p}: the file holds no {SNAPSHOT_TOPIC} message: it is {why}. {fresh}")
    return msgs[-1]


def _mcap_command(path: Path) -> str | None:
    """The ``command`` of an MCAP's ``magnav-hil`` metadata record (also of a torn file), or None."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as fh:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Metadata) and rec.name == "magnav-hil":
                    return rec.metadata.get("command")
    except Exception:  # noqa: BLE001 - the torn end of a killed writer's file, or not an MCAP at all
        return None
    return None


def enlarge_rx_buffer(bus: Any, n_bytes: int = RX_BUFFER_BYTES) -> int | None:
    """Ask for an ``n_bytes`` kernel receive buffer on a python-can bus's socket; the size granted
    [bytes] (``getsockopt``), or None when the bus has no socket we know (e.g. ``virtual``).

    Socketcan buses expose ``bus.socket``; udp_multicast keeps its socket at ``bus._multicast._socket``
    (python-can 4.x).  Frames wait there only until the loop next comes round:
    :class:`~hil.io.can_source.CanSource` then drains the socket into its own queue, and its consumer
    yields every 16 frames, so the buffer bounds one pass of the loop (a filter step, a checkpoint),
    not a backlog.
    """
    import socket as _socket

    sock = getattr(bus, "socket", None)
    if not isinstance(sock, _socket.socket):
        sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(sock, _socket.socket):
        return None
    try:
        sock.setsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF, int(n_bytes))
        return int(sock.getsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF))
    except OSError:
        return None


class SnapshotRecorder:
    """Checkpoints into an :class:`~hil.io.mcap_sink.McapSink`: a snapshot message, then a flush.

    Registers the ``/estimate/snapshot`` channel on the sink's writer (the sink knows only the
    topics of :mod:`hil.io.schemas`).  :meth:`checkpoint` is called by :class:`Service` at sample
    boundaries (module docstring).  A snapshot that is not finite JSON (a diverged filter) is not
    written (counted in :attr:`n_unwritable`); the flush happens anyway.
    """

    def __init__(self, mcap: Any, *, extra: dict[str, Any]) -> None:
        self.mcap = mcap
        self.extra = dict(extra)
        sid = mcap._w.register_schema(name=SNAPSHOT_SCHEMA_NAME, encoding="jsonschema",
                                      data=json.dumps(SNAPSHOT_SCHEMA, ensure_ascii=False).encode())
        mcap._channels[SNAPSHOT_TOPIC] = mcap._w.register_channel(topic=SNAPSHOT_TOPIC,
                                                                   message_encoding="json", schema_id=sid)
        mcap.counts[SNAPSHOT_TOPIC] = 0
        self.n_written = 0
        self.n_unwritable = 0
        self.t_last = time.monotonic()
        self.n_messages_at_last = 0

    def messages_since(self) -> int:
        """Messages written to the MCAP since the last checkpoint."""
        return int(sum(self.mcap.counts.values())) - self.n_messages_at_last

    def checkpoint(self, pipe: Any, reason: str) -> None:
        """Write ``pipe.snapshot()`` on ``/estimate/snapshot`` and flush the MCAP (close the chunk)."""
        from hil.io.schemas import time_ns, timestamp

        snap = pipe.snapshot()
        t = snap.get("last_t_unix_utc_s")
        if not isinstance(t, (int, float)) and snap.get("last_t_ms") is None:
            t = float(pipe.epoch.unix_utc)  # nothing processed yet: the filter's state is the epoch's
        t_f = float(t) if isinstance(t, (int, float)) and math.isfinite(t) else 0.0
        msg = {"timestamp": timestamp(t_f), "time_utc": _iso(t if isinstance(t, (int, float)) else None),
               "reason": reason, "samples_processed": int(pipe.counters.get("samples_processed", 0)),
               "frames": int(pipe.counters.get("frames", 0)), **self.extra, "snapshot": snap}
        try:
            json.dumps(snap, allow_nan=False)
        except (ValueError, TypeError):
            self.n_unwritable += 1
        else:
            self.mcap.write(SNAPSHOT_TOPIC, time_ns(t_f), msg)
            self.n_written += 1
        self.mcap.flush()
        self.t_last = time.monotonic()
        self.n_messages_at_last = int(sum(self.mcap.counts.values()))


class ResumeGate:
    """Drops the frames of samples a resumed pipeline has already processed (module docstring).

    ``last_t_ms``: the snapshot's last processed time tag [POSIX ms].  :meth:`push` takes every
    received frame (a :class:`~hil.io.can_source.RxFrame`) and returns the frames to feed to the
    pipeline now, in order: ``[]`` while frames are held or dropped; once the first sample later
    than ``last_t_ms`` completes, the frames held since the last dropped sample (that sample's own
    frames and any stray frames before it) and from then on every frame as it comes (:attr:`open`).
    A held sample that fails to decode stays held until a later sample decides: dropped with the
    next already-done sample, passed on (and rejected by the pipeline's own codec) with the first
    new one.  At most ``max_pending`` frames are held (older ones are dropped and counted).
    """

    def __init__(self, last_t_ms: int, max_pending: int = RESUME_GATE_MAX_PENDING) -> None:
        from hil.can.codec import SampleAssembler

        self.last_t_ms = int(last_t_ms)
        self.max_pending = int(max_pending)
        self._asm = SampleAssembler(timeout_s=None)
        self._pending: list[Any] = []
        self.open = False
        self.n_skipped_samples = 0
        self.n_skipped_frames = 0

    def push(self, frame: Any) -> list[Any]:
        if self.open:
            return [frame]
        from hil.can.codec import MagSample

        self._pending.append(frame)
        if frame.is_special and frame.message is not None:
            events = self._asm.push_message(frame.message)
        else:
            events = self._asm.push(frame.arbitration_id, frame.data, frame.dlc, frame.t_rx)
        for ev in events:
            if not isinstance(ev, MagSample):
                continue
            if round(ev.t_unix_utc_s * 1000.0) <= self.last_t_ms:
                self.n_skipped_samples += 1
                self.n_skipped_frames += len(self._pending)
                self._pending = []
            else:
                self.open = True
                out, self._pending = self._pending, []
                return out
        if len(self._pending) > self.max_pending:
            n = len(self._pending) - self.max_pending
            self.n_skipped_frames += n
            del self._pending[:n]
        return []

    def flush(self) -> list[Any]:
        """At the end of the stream: the frames still held (a stream that ended undecided)."""
        out, self._pending = self._pending, []
        return out


# ------------------------------------------------------------------------------------ options


@dataclass
class ServeOptions:
    """What ``hil serve`` runs with (the command line resolves into this; see :func:`options_from_args`).

    ``bus``: a :class:`~hil.io.can_source.CanBusConfig`; ``zenoh``: a ``zenoh.Config`` or None (no zenoh);
    paths are None for "no such output"; ``resume``: an MCAP to resume from; ``idle_exit_s``: stop
    after that many seconds without frames (once one arrived), None = never.
    """

    bus: Any
    scenario_path: Path
    mcap_path: Path | None
    rrd_path: Path | None = None
    truth_path: Path | None = None
    spacecraft: str | None = None
    zenoh: Any = None
    rerun_connect: str | None = None
    resume: Path | None = None
    snapshot_every: int = DEFAULT_SNAPSHOT_EVERY
    idle_exit_s: float | None = None
    quiet: bool = False
    rx_queue_max: int | None = None
    recording_id: str | None = None
    resume_snapshot: dict[str, Any] | None = field(default=None, repr=False)


@dataclass
class ServeResult:
    """What a service run did (also printed as its summary)."""

    scenario: str
    spacecraft: str
    counters: dict[str, int]
    rejects: dict[str, int]
    gate_rejects: dict[str, int]
    frames_received: int
    stop_reason: str
    wall_time_s: float
    warm_up_s: float
    mcap_path: Path | None
    rrd_path: Path | None
    snapshots: int
    last_state: Any = None
    latency_ms: dict[str, float] = field(default_factory=dict)
    zenoh: dict[str, Any] = field(default_factory=dict)
    resumed_from: Path | None = None
    #: the receive queue (:meth:`hil.io.can_source.CanSource.stats`): ``backlog_max``, ``n_dropped``
    receive: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------------------------ service


class Service:
    """One run of the service (module docstring); :meth:`run` is the coroutine, :func:`serve` the wrapper.

    Construction does nothing; :meth:`run` sets everything up in the order of the module
    docstring, processes frames until stopped (:meth:`stop`, a signal, ``idle_exit_s``, the bus
    failing) and finishes every output.
    """

    def __init__(self, opts: ServeOptions, *, stderr: TextIO | None = None) -> None:
        self.opts = opts
        self.err = stderr if stderr is not None else sys.stderr
        self.pipe: Any = None
        self.source: Any = None
        self.zenoh_sink: Any = None
        self.recorder: SnapshotRecorder | None = None
        self.gate: ResumeGate | None = None
        self.stop_reason = ""
        self.n_rx = 0
        self._since_checkpoint = 0
        self._first_state_checkpointed = False
        self._t_last_frame = 0.0
        self._stopping = False
        self._warm_s = 0.0
        self._skip_base = (0, 0)
        self._t_status = 0.0
        self.rx_buffer_bytes: int | None = None
        self._t_health = time.monotonic()
        self._frames_at_health = 0

    # -- messages ------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        if not self.opts.quiet:
            self.err.write(f"hil serve: {text}\n")
            self.err.flush()

    # -- stopping ------------------------------------------------------------------------------
    def stop(self, reason: str) -> None:
        """End the run: the frames already queued are processed, then everything is finished."""
        if self._stopping:
            return
        self._stopping = True
        self.stop_reason = reason
        if self.source is not None:
            self.source.close()

    # -- set-up --------------------------------------------------------------------------------
    def _setup(self) -> None:
        from hil.estimation.setup import build_filter
        from hil.io.mcap_sink import McapSink
        from hil.io.zenoh_io import check_spacecraft
        from hil.pipeline import Pipeline, Sink
        from hil.scenario import load_scenario

        o = self.opts
        if not o.scenario_path.is_file():
            raise ConfigError(f"scenario file {o.scenario_path} not found (give --scenario)", key="scenario")
        scenario = load_scenario(o.scenario_path)
        self.scenario = scenario
        if o.resume_snapshot is not None:
            snap_sc = o.resume_snapshot.get("snapshot", {}).get("scenario")
            if snap_sc != scenario.name:
                raise ConfigError(f"--resume {o.resume}: its snapshot is of scenario {snap_sc!r}, the "
                                  f"scenario {o.scenario_path} is {scenario.name!r}", key="scenario")
        self.spacecraft = check_spacecraft(o.spacecraft or scenario.name)
        if o.truth_path is not None and not o.truth_path.is_file():
            raise ConfigError(f"truth file {o.truth_path} not found", key="truth")
        bundle = build_filter(scenario)
        self._warm_s = warm_up(scenario)
        sinks: list[Any] = []
        mcap = None
        recording_id = o.recording_id or str(uuid.uuid4())
        self.recording_id = recording_id
        if o.mcap_path is not None:
            mcap = McapSink(o.mcap_path, chunk_size=MCAP_CHUNK_BYTES, flush_every_messages=1 << 62,
                            flush_interval_s=math.inf,
                            metadata={"scenario": scenario.name, "spacecraft": self.spacecraft,
                                      "command": "hil serve", "scenario_path": str(o.scenario_path.resolve()),
                                      "resumed_from": "" if o.resume is None else str(o.resume.resolve())})
            sinks.append(mcap)
        self.mcap = mcap
        rrd = None
        if o.rrd_path is not None or o.rerun_connect is not None:
            from hil.io.rerun_sink import RerunSink

            rrd = RerunSink(o.rrd_path, connect_url=o.rerun_connect, recording_id=recording_id)
            sinks.append(rrd)
        self.rrd = rrd
        self.truth_sink = None
        if o.truth_path is not None:
            from hil.io.truth import TruthSink, TruthTable

            self.truth_sink = TruthSink(TruthTable.from_csv(o.truth_path), [s for s in sinks])
            sinks.append(self.truth_sink)
        service = self

        class _Status(Sink):
            """Feeds the status line and the checkpoint cadence (states only)."""

            def on_state(self, rec: Any) -> None:
                service._since_checkpoint += 1
                service._last_state = rec

        self._last_state: Any = None
        sinks.append(_Status())
        self.pipe = Pipeline(bundle, scenario, sinks, assembler_timeout_s=ASSEMBLER_TIMEOUT_S)
        if mcap is not None:
            self.recorder = SnapshotRecorder(mcap, extra={
                "scenario_path": str(o.scenario_path.resolve()),
                "truth_path": None if o.truth_path is None else str(o.truth_path.resolve()),
                "spacecraft": self.spacecraft, "recording_id": recording_id})
        if o.resume_snapshot is not None:
            snap = o.resume_snapshot["snapshot"]
            self.pipe.restore(snap)
            c = self.pipe.counters
            # resumed_skip[_frames]: this run's; *_total: over the run and all its resumes (a snapshot
            # without the totals holds the cumulative figure under the per-run names)
            self._skip_base = (int(c.pop("resumed_skip_total", c.get("resumed_skip", 0))),
                               int(c.pop("resumed_skip_frames_total", c.get("resumed_skip_frames", 0))))
            c.pop("resumed_skip", None)
            c.pop("resumed_skip_frames", None)
            if snap.get("last_t_ms") is not None:
                self.gate = ResumeGate(int(snap["last_t_ms"]))
                c["resumed_skip"] = c["resumed_skip_frames"] = 0
            if self.gate is not None or any(self._skip_base):
                c["resumed_skip_total"], c["resumed_skip_frames_total"] = self._skip_base
            self.say(f"resuming {o.resume} from its snapshot at {o.resume_snapshot.get('time_utc')} "
                     f"({int(self.pipe.counters.get('samples_processed', 0))} samples processed)")

    def _open_transport(self) -> None:
        from hil.io.can_source import CanSource

        if self.opts.rx_queue_max is None:
            self.source = CanSource(self.opts.bus)
        else:
            self.source = CanSource(self.opts.bus, max_backlog=self.opts.rx_queue_max)
        self.pipe.counters["rx_backlog_limit"] = self.source.max_backlog
        self.rx_buffer_bytes = enlarge_rx_buffer(self.source.bus)
        self.source.start()
        if self.opts.zenoh is not None:
            from hil.io.zenoh_io import ZenohSink

            self.zenoh_sink = ZenohSink(self.opts.zenoh, self.spacecraft)
            self.pipe.add_sink(self.zenoh_sink)

    def _describe(self) -> str:
        b = self.opts.bus
        bus = f"{b.interface} {b.channel}" + (f" port {b.extra['port']}" if "port" in b.extra else "")
        if self.rx_buffer_bytes is not None:
            bus += f" (receive buffer {self.rx_buffer_bytes >> 10} KiB)"
        parts = [f"scenario {self.scenario.name}", f"bus {bus}"]
        if self.zenoh_sink is not None:
            try:
                eps = self.opts.zenoh.get_json("listen/endpoints")
            except Exception:  # noqa: BLE001 - a description only
                eps = "?"
            parts.append(f"zenoh hil/{self.spacecraft}/... listen {eps}")
        else:
            parts.append("zenoh off")
        if self.mcap is not None:
            parts.append(f"mcap {self.mcap.path}")
        if self.rrd is not None and self.rrd.path is not None:
            parts.append(f"rrd {self.rrd.path}")
        if self.truth_sink is not None:
            parts.append(f"truth {self.opts.truth_path}")
        return ", ".join(parts)

    # -- running -------------------------------------------------------------------------------
    def _feed(self, fr: Any) -> None:
        pipe = self.pipe
        if fr.is_special and fr.message is not None:
            out = pipe.on_can_message(fr.message, t_mono_ns=fr.t_mono_ns)
        else:
            out = pipe.on_frame(fr.t_rx, fr.arbitration_id, fr.data, fr.dlc, t_mono_ns=fr.t_mono_ns)
        if out and self.recorder is not None and self._since_checkpoint > 0:
            if not self._first_state_checkpointed or self._since_checkpoint >= self.opts.snapshot_every or \
                    time.monotonic() - self.recorder.t_last >= FLUSH_INTERVAL_S:
                self._first_state_checkpointed = True
                self._checkpoint("samples")

    def _checkpoint(self, reason: str) -> None:
        if self.recorder is not None:
            self.recorder.checkpoint(self.pipe, reason)
        self._since_checkpoint = 0

    async def _receive(self) -> None:
        assert self.source is not None
        gate = self.gate
        src, c = self.source, self.pipe.counters
        async for fr in src:
            self.n_rx += 1
            self._t_last_frame = time.monotonic()
            # the receive queue in /health (and so over zenoh): what waits for the filter right now
            c["rx_backlog"] = src.backlog
            c["rx_backlog_max"] = src.backlog_max
            c["rx_dropped"] = src.n_dropped
            if gate is None:
                self._feed(fr)
                continue
            for f in gate.push(fr):
                self._feed(f)
            c["resumed_skip"] = gate.n_skipped_samples
            c["resumed_skip_frames"] = gate.n_skipped_frames
            c["resumed_skip_total"] = self._skip_base[0] + gate.n_skipped_samples
            c["resumed_skip_frames_total"] = self._skip_base[1] + gate.n_skipped_frames
            if gate.open:
                self.say(f"resume gate open: {gate.n_skipped_samples} samples already processed were "
                         "skipped")
                gate = None

    async def _housekeeping(self) -> None:
        o = self.opts
        polled = True
        while not self._stopping:
            await asyncio.sleep(HOUSEKEEPING_S)
            now = time.monotonic()
            quiet_s = now - self._t_last_frame
            if self.n_rx and quiet_s > ASSEMBLER_TIMEOUT_S and not polled:
                self.pipe.poll(time.time())
                polled = True
            elif quiet_s <= ASSEMBLER_TIMEOUT_S:
                polled = False
            if o.idle_exit_s is not None and self.n_rx and quiet_s >= o.idle_exit_s:
                self.say(f"no frame for {o.idle_exit_s:g} s: stopping (--idle-exit)")
                self.stop("idle")
                return
            frames = self.pipe.counters.get("frames", 0)
            if now - self._t_health >= HEALTH_INTERVAL_S:
                if frames != self._frames_at_health:
                    # Pipeline has no public "emit a health record now"; its own private helper resets the
                    # latency window like the periodic records do.
                    self.pipe._emit_health("interval")
                    self._frames_at_health = frames
                self._t_health = now
            # Samples flowing: _feed checkpoints at their boundaries.  Here only (a) once the bus has been
            # quiet for FLUSH_INTERVAL_S (an open sample was timed out by poll above) and (b) as a last
            # resort when nothing but bad frames arrives (then possibly mid-sample: module docstring).
            r = self.recorder
            if r is not None and r.messages_since() > 0 and (
                    (now - r.t_last >= FLUSH_INTERVAL_S and quiet_s >= FLUSH_INTERVAL_S)
                    or now - r.t_last >= JUNK_FLUSH_INTERVAL_S):
                self._checkpoint("interval")
            self._status(now)

    def _status(self, now: float, final: bool = False) -> None:
        if self.opts.quiet:
            return
        tty = bool(getattr(self.err, "isatty", lambda: False)())
        if not final and now - self._t_status < (1.0 if tty else 10.0):
            return
        self._t_status = now
        c = self.pipe.counters
        st = self._last_state
        where = "" if st is None else f"  t {_iso(st.t_unix_utc_s)}  sigma_pos {st.sigma_pos_m / 1e3:.3f} km"
        text = (f"frames {c.get('frames', 0)}  samples {c.get('samples_processed', 0)}  "
                f"rejects {sum(self.pipe.rejects.values())}{where}")
        if tty:
            self.err.write("\rhil serve: " + text + ("\n" if final else ""))
            self.err.flush()
        else:
            self.say(text)

    def _install_signals(self, loop: asyncio.AbstractEventLoop) -> list[signal.Signals]:
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.stop, f"signal {sig.name}")
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):  # not the main thread / platform
                pass
        return installed

    async def run(self) -> ServeResult:
        """Set up, serve until stopped, finish the outputs; returns the :class:`ServeResult`."""
        w0 = time.perf_counter()
        loop = asyncio.get_running_loop()
        installed = self._install_signals(loop)
        try:
            self._setup()
            try:
                self._open_transport()
                self._checkpoint("start")  # from here on a kill leaves a file --resume can continue
            except BaseException:
                if self.source is not None:
                    self.source.close()
                self.pipe.close()
                raise
            self.say(f"ready ({self._describe()}; warm-up {self._warm_s:.2f} s)")
            self._t_status = time.monotonic()
            hk = asyncio.create_task(self._housekeeping())
            try:
                if not self._stopping:
                    await self._receive()
                if not self.stop_reason:
                    self.stop_reason = "bus closed"
            finally:
                self._stopping = True
                hk.cancel()
                try:
                    await hk
                except asyncio.CancelledError:
                    pass
                if self.source is not None:
                    self.source.close()
                if self.gate is not None and not self.gate.open:
                    for f in self.gate.flush():
                        self._feed(f)
                try:
                    self._checkpoint("close")
                finally:
                    self.pipe.close()
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
        self._status(time.monotonic(), final=True)
        pipe = self.pipe
        zs = self.zenoh_sink.stats() if self.zenoh_sink is not None else {}
        h = pipe.health("close")
        return ServeResult(self.scenario.name, self.spacecraft, dict(pipe.counters), dict(pipe.rejects),
                           dict(pipe.gate_rejects), self.n_rx, self.stop_reason, time.perf_counter() - w0,
                           self._warm_s, None if self.mcap is None else self.mcap.path,
                           None if self.rrd is None else self.rrd.path,
                           0 if self.recorder is None else self.recorder.n_written, pipe.last_state,
                           dict(h.latency_total_ms), zs, self.opts.resume,
                           self.source.stats() if self.source is not None else {})


def serve(opts: ServeOptions, *, stderr: TextIO | None = None) -> ServeResult:
    """Run the service in a new event loop until it stops (blocking); see :class:`Service`."""
    return asyncio.run(Service(opts, stderr=stderr).run())


# ------------------------------------------------------------------------------------ command line


def _add_bus_and_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    """The CAN and zenoh flags, with the ``dest`` names :func:`hil.io.can_source.bus_config_from_args` and
    :func:`hil.io.zenoh_io.config_from_args` read (declared here, not imported, so ``hil --help`` stays
    free of python-can, zenoh and numpy)."""
    g = p.add_argument_group("CAN bus")
    g.add_argument("--interface", default=None,
                   help="python-can interface: socketcan | udp_multicast | virtual | ... "
                        "(default: socketcan if vcan0 is up, else udp_multicast)")
    g.add_argument("--channel", default=None,
                   help="bus channel (default: vcan0; udp_multicast: python-can's IPv6 group)")
    g.add_argument("--bitrate", type=int, default=None, help="bit rate [bit/s] for real controllers")
    g.add_argument("--can-config", default=None, metavar="FILE",
                   help="python-can INI file ([default]: interface, channel, port, can_filters, ...)")
    g.add_argument("--can-filter", action="append", default=None, metavar="ID:MASK",
                   help="receive filter in hex, repeatable (e.g. 100:7F8); or a JSON list")
    z = p.add_argument_group("zenoh")
    z.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", default=None,
                   help="endpoint to listen on, repeatable (default: tcp/127.0.0.1:7447); "
                        "'none' listens nowhere")
    z.add_argument("--zenoh-connect", dest="zenoh_connect", action="append", metavar="ENDPOINT", default=None,
                   help="endpoint to connect to, repeatable (default: none), e.g. a zenoh router")
    z.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="zenoh config file (JSON5: endpoints, TLS, access control); the flags override it")
    z.add_argument("--no-zenoh", action="store_true", help="run without zenoh")


def register(subparsers: Any) -> None:
    """Add ``hil serve`` to the ``hil`` command line."""
    p = subparsers.add_parser("serve", help="the estimator service: live CAN in, zenoh/MCAP/Rerun out",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_bus_and_zenoh_arguments(p)
    g = p.add_argument_group("estimation and outputs")
    g.add_argument("--scenario", type=Path, default=None,
                   help="scenario file (default: the shipped recordings/magsat-1980-02-02/scenario.toml; "
                        "with --resume: the snapshot's)")
    g.add_argument("--truth", type=Path, default=None,
                   help="truth.csv: also record /truth/state and /estimate/error (output side only)")
    g.add_argument("--spacecraft", default=None, help="the <spacecraft> of hil/<spacecraft>/... "
                   "(default: the scenario's name)")
    g.add_argument("--mcap", type=Path, default=None,
                   help="MCAP output (default: runs/serve-<UTC time>/run.mcap; with --resume RUN.mcap: "
                        "RUN.resumed.mcap)")
    g.add_argument("--rrd", type=Path, default=None, help="Rerun .rrd output (default: beside the MCAP)")
    g.add_argument("--rerun-connect", default=None, metavar="URL",
                   help="also stream to a running Rerun viewer (rerun+http://127.0.0.1:9876/proxy)")
    r = p.add_argument_group("crash safety and running")
    r.add_argument("--resume", type=Path, default=None, metavar="RUN.mcap",
                   help="continue from the last snapshot in RUN.mcap (replay the recording again: samples "
                        "already processed are skipped)")
    r.add_argument("--snapshot-every", type=int, default=DEFAULT_SNAPSHOT_EVERY, metavar="N",
                   help=f"checkpoint (snapshot + MCAP flush) every N samples "
                        f"(default {DEFAULT_SNAPSHOT_EVERY}; also every {FLUSH_INTERVAL_S:g} s)")
    r.add_argument("--idle-exit", type=float, default=None, metavar="S",
                   help="stop after S seconds without a frame, once frames have arrived")
    r.add_argument("--rx-queue-max", type=int, default=None, metavar="N",
                   help="frames the receive queue holds at most; beyond, new frames are dropped and "
                        "counted in /health rx_dropped (default 500000)")
    r.add_argument("--quiet", action="store_true", help="no status lines and no summary")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace) -> ServeOptions:
    """Resolve the command line (and a ``--resume`` snapshot's defaults) into :class:`ServeOptions`."""
    from hil.io.can_source import bus_config_from_args

    if args.snapshot_every < 1:
        raise ConfigError(f"--snapshot-every must be >= 1, got {args.snapshot_every}", key="snapshot_every")
    if args.rx_queue_max is not None and args.rx_queue_max < 1:
        raise ConfigError(f"--rx-queue-max must be >= 1 frame, got {args.rx_queue_max}", key="rx_queue_max")
    if args.idle_exit is not None and not args.idle_exit > 0:
        raise ConfigError(f"--idle-exit must be > 0 s, got {args.idle_exit}", key="idle_exit")
    snap_msg = None
    scenario_path = args.scenario
    truth_path = args.truth
    spacecraft = args.spacecraft
    recording_id = None
    if args.resume is not None:
        snap_msg = last_snapshot(args.resume)
        if scenario_path is None and snap_msg.get("scenario_path"):
            scenario_path = Path(snap_msg["scenario_path"])
        if truth_path is None and snap_msg.get("truth_path"):
            truth_path = Path(snap_msg["truth_path"])
        if spacecraft is None and snap_msg.get("spacecraft"):
            spacecraft = str(snap_msg["spacecraft"])
        recording_id = snap_msg.get("recording_id")
    if scenario_path is None:
        scenario_path = default_scenario_path()
        if not scenario_path.is_file():
            raise ConfigError(f"no --scenario given and the default {scenario_path} does not exist",
                              key="scenario")
    if args.resume is not None:
        mcap = args.mcap if args.mcap is not None else resumed_path(args.resume, ".mcap")
        rrd = args.rrd if args.rrd is not None else resumed_path(args.resume, ".rrd")
        if mcap.resolve() == args.resume.resolve():
            raise ConfigError("--mcap must differ from the --resume file", key="mcap")
    else:
        mcap = args.mcap if args.mcap is not None else Path("runs") / f"serve-{_utc_stamp()}" / "run.mcap"
        rrd = args.rrd if args.rrd is not None else mcap.with_suffix(".rrd")
    zcfg = None
    if not args.no_zenoh:
        from hil.io.zenoh_io import config_from_args

        zcfg = config_from_args(args, role="serve")
    return ServeOptions(bus=bus_config_from_args(args), scenario_path=scenario_path, mcap_path=mcap,
                        rrd_path=rrd, truth_path=truth_path, spacecraft=spacecraft, zenoh=zcfg,
                        rerun_connect=args.rerun_connect, resume=args.resume,
                        snapshot_every=args.snapshot_every, idle_exit_s=args.idle_exit, quiet=args.quiet,
                        rx_queue_max=args.rx_queue_max,
                        recording_id=recording_id, resume_snapshot=snap_msg)


def _summary_lines(res: ServeResult) -> list[str]:
    c = res.counters

    def line(k: str, v: Any) -> str:
        return f"  {k:<22} {v}"

    out = [f"hil serve: {res.scenario} (spacecraft {res.spacecraft}), stopped: {res.stop_reason}",
           line("frames received", res.frames_received),
           line("samples processed", c.get("samples_processed", 0))]
    if "resumed_skip" in c:
        text = f"{c['resumed_skip']} samples, {c.get('resumed_skip_frames', 0)} frames already processed"
        total = c.get("resumed_skip_total", c["resumed_skip"])
        if total != c["resumed_skip"]:
            text += f" (cumulative over all resumes: {total} samples, " \
                    f"{c.get('resumed_skip_frames_total', 0)} frames)"
        out.append(line("skipped (resumed)", text))
    rej = res.rejects
    out.append(line("input rejects", sum(rej.values()))
               + (f"  ({', '.join(f'{k} {v}' for k, v in sorted(rej.items()))})" if rej else ""))
    gate = res.gate_rejects
    out.append(line("gate rejections", sum(gate.values()) if gate else 0))
    rx = res.receive
    if rx:
        out.append(line("receive queue", f"backlog max {rx.get('backlog_max', 0)} of "
                                         f"{rx.get('backlog_limit', 0)} frames, longest wait "
                                         f"{rx.get('wait_max_s', 0.0):.2f} s, "
                                         f"dropped {rx.get('n_dropped', 0)}"))
    lat = res.latency_ms
    if lat.get("n"):
        out.append(line("latency (ms)", f"p50 {lat['p50']:.2f}  p99 {lat['p99']:.2f}  max {lat['max']:.2f} "
                                        "(frame received -> state recorded)"))
    if res.zenoh:
        puts = res.zenoh.get("n_published", {})
        out.append(line("zenoh puts", ", ".join(f"{k} {v}" for k, v in puts.items())))
    out.append(line("snapshots", res.snapshots))
    out.append(line("wall time", f"{res.wall_time_s:.1f} s (warm-up {res.warm_up_s:.2f} s)"))
    if res.mcap_path is not None:
        out.append(line("mcap", res.mcap_path))
    if res.rrd_path is not None:
        out.append(line("rrd", res.rrd_path))
    return out


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil serve``: exit 0 after a signal or ``--idle-exit``; 1 bus or zenoh failure;
    2 a bad scenario, config or flag."""
    logging.basicConfig(level=logging.WARNING, format="hil serve: %(levelname)s %(name)s: %(message)s")
    opts = options_from_args(args)
    res = serve(opts)
    if not opts.quiet:
        print("\n".join(_summary_lines(res)), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.serve ...`` (the same as ``hil serve ...``)."""
    from hil.cli import main as cli_main

    return cli_main(["serve", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    sys.exit(main())

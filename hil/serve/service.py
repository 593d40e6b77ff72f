"""The estimator service: one asyncio event loop from the CAN bus to the sinks, its housekeeping and
its checkpoints (:mod:`hil.serve` describes the data flow, start-up order, health, stopping and
resume).
"""

from __future__ import annotations

import asyncio
import gc
import math
import signal
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from hil.errors import ConfigError, EstimationError
from hil.serve.outputs import Outputs, build_outputs
from hil.serve.resume import ResumeGate, SnapshotRecorder, iso_utc_or_none, restore_pipeline

if TYPE_CHECKING:
    from hil.pipeline import Sink, StateRecord

__all__ = ["DEFAULT_SNAPSHOT_EVERY", "FLUSH_INTERVAL_S", "ServeOptions", "ServeResult", "Service",
           "bus_quiet_s", "enlarge_rx_buffer", "idle_exit_due", "serve", "warm_up"]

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
#: Before its idle work the loop waits for the zenoh publisher to put the states, polling every
#: IDLE_PUBLISH_POLL_S [s] at most IDLE_PUBLISH_WAIT_POLLS times (the thread needs the GIL for a put,
#: which the loop holds while it works).
IDLE_PUBLISH_POLL_S = 2e-4
IDLE_PUBLISH_WAIT_POLLS = 50
#: The chunk size of the service's MCAP [bytes]: large, so chunks close at checkpoints, not by size.
MCAP_CHUNK_BYTES = 32 << 20
#: The codec assembler's incomplete-sample time-out on the receive clock [s] (the pipeline's default).
ASSEMBLER_TIMEOUT_S = 1.0
#: Frames taken from the receive queue at most at a time [frames]: the loop runs its other tasks
#: (housekeeping, reading the socket) between two such batches.
FEED_BATCH_MAX = 32
#: A batch of at least this many frames [frames] goes through the pipeline's batch path
#: (:meth:`hil.pipeline.Pipeline.on_frame_batch`); fewer (a bus not faster than the service) frame by
#: frame, where the batch's fixed cost would be larger than what it saves.
FEED_BATCH_MIN = 10
#: Receive buffer asked for on the bus socket [bytes] (the kernel caps it at net.core.rmem_max and
#: doubles it for bookkeeping).  The default (~208 KiB, ~200 small datagrams or ~400 CAN frames) is
#: 0.1 s at 2,000 frames/s: a chunk compression, a Rerun batch or a busy machine can stall longer.
RX_BUFFER_BYTES = 8 << 20


def warm_up(scenario: Any) -> float:
    """Compile (or load from numba's cache) the filter's kernels before the service says ready.

    Builds a throw-away filter of ``scenario`` (:func:`~hil.estimation.setup.build_filter`; the
    service's own filter stays untouched, so its results do not depend on the warm-up) and runs an
    update at its epoch (as the first sample does: no prediction before it), then two predict/update
    steps, with a made-up measurement (|B| = 30,000 nT, identity attitude), and the lock monitor's
    check of the state after it.  Returns the wall time [s]:
    about 0.05 s with a warm numba cache.
    """
    import numpy as np

    from hil.estimation.lock import physically_possible
    from hil.estimation.setup import build_filter

    t0 = time.perf_counter()
    b = build_filter(scenario)
    f = b.filter
    m = int(getattr(b.measurement, "m", 1))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    dt = float(scenario.sample_interval_s)
    for k in (0, 1, 2):
        try:
            if k:
                f.predict(k * dt)
            f.update(np.full(m, 30_000.0 / math.sqrt(m)), k * dt, model=b.measurement.for_sample(q))
        except EstimationError:  # the made-up numbers may upset the filter: compiling was the point
            break
    physically_possible(f.x, f.P, b.layout.r)  # the lock monitor's check after every update
    _warm_up_acquisition(b, np.full(m, 30_000.0 / math.sqrt(m)), q, dt)
    return time.perf_counter() - t0


def _warm_up_acquisition(b: Any, y: Any, q: Any, dt: float) -> None:
    """The kernels of the acquisition's batch fit (:func:`hil.estimation.batch.batch_fit`: the
    batch propagation and measurement predictions) and of its hand-over (a state set from the fit,
    then predicted), on three made-up samples."""
    import numpy as np

    from hil.estimation.batch import BatchSample, batch_fit
    from hil.estimation.ukf import FilterState

    f = b.filter
    model = b.measurement.for_sample(q)
    r2 = float(model.measurement_noise_cov(dt)[0, 0])
    samples = [BatchSample(k * dt, y, model, r2) for k in (1, 2, 3)]
    try:
        sol = batch_fit(b.process, b.layout, samples, 0.0, np.asarray(b.x0), np.asarray(b.P0), max_iter=1)
        f.set_state(FilterState(0.0, sol.x0, np.array(sol.P0, dtype=np.float64)))
        f.predict(dt)
    except (EstimationError, np.linalg.LinAlgError, ValueError):
        pass


def idle_exit_due(idle_exit_s: float | None, now_s: float, t_last_rx_s: float | None, backlog: int) -> bool:
    """Whether ``--idle-exit`` may stop the service now: the bus has been silent for ``idle_exit_s``.

    ``now_s`` and ``t_last_rx_s`` are ``time.monotonic()`` [s]; ``t_last_rx_s`` is when the latest
    frame was read from the bus (:attr:`~hil.io.can_source.CanSource.t_last_rx_monotonic`), None
    before the first frame (no idle counting yet); ``backlog`` is the number of frames waiting in the
    receive queue [frames].  Never while frames wait: a consumer that was busy for longer than
    ``idle_exit_s`` (a long filter step, a stalled machine) is not a quiet bus.  ``idle_exit_s``
    None (no ``--idle-exit``) is never due.
    """
    if idle_exit_s is None or t_last_rx_s is None or backlog > 0:
        return False
    return now_s - t_last_rx_s >= idle_exit_s


def bus_quiet_s(now_s: float, t_last_taken_s: float, t_last_rx_s: float | None, backlog: int) -> float:
    """How long [s] the bus has been quiet, for the assembler's time-out: since the later of the last
    frame taken from the receive queue (``t_last_taken_s``) and the last one read from the bus
    (``t_last_rx_s``, None before the first), all ``time.monotonic()`` [s]; 0 while ``backlog``
    frames wait in the queue.  A sample whose last frames wait behind a long filter step is not
    incomplete."""
    if backlog > 0:
        return 0.0
    return now_s - (t_last_taken_s if t_last_rx_s is None else max(t_last_taken_s, t_last_rx_s))


def enlarge_rx_buffer(bus: Any, n_bytes: int = RX_BUFFER_BYTES) -> int | None:
    """Ask for an ``n_bytes`` kernel receive buffer on a python-can bus's socket; the size granted
    [bytes] (``getsockopt``), or None when the bus has no socket we know (e.g. ``virtual``).

    Socketcan buses expose ``bus.socket``; udp_multicast keeps its socket at ``bus._multicast._socket``
    (python-can 4.x).  Frames wait there only until the loop next comes round:
    :class:`~hil.io.can_source.CanSource` then drains the socket into its own queue, and the service
    takes at most :data:`FEED_BATCH_MAX` frames between two passes, so the buffer bounds one pass of
    the loop (a batch of filter steps, a checkpoint), not a backlog.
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


# ------------------------------------------------------------------------------------ options


@dataclass
class ServeOptions:
    """What ``hil serve`` runs with (the command line resolves into this:
    :func:`hil.serve.cli.options_from_args`).

    ``bus``: a :class:`~hil.io.can_source.CanBusConfig`; ``zenoh``: a ``zenoh.Config`` or None (no zenoh);
    paths are None for "no such output"; ``resume``: an MCAP to resume from; ``idle_exit_s``: stop
    once the bus has delivered no frame for that many seconds and the receive queue is empty (idle
    counting starts with the first frame; :func:`idle_exit_due`), None = never.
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
    """One run of the service (:mod:`hil.serve`); :meth:`run` is the coroutine, :func:`serve` the wrapper.

    Construction does nothing; :meth:`run` sets everything up in the start-up order of
    :mod:`hil.serve`, processes frames until stopped (:meth:`stop`, a signal, ``idle_exit_s``, the bus
    failing) and finishes every output.
    """

    #: Batches of at least this many frames go through the pipeline's batch path
    #: (:meth:`_feed_many`); a subclass that acts on single frames in :meth:`_feed` raises it.
    feed_batch_min: float = FEED_BATCH_MIN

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
        self._checkpoint_due = False  # a checkpoint fell due at a sample boundary: taken when idle
        self._t_last_frame = 0.0
        self._stopping = False
        self._warm_s = 0.0
        self._skip_base = (0, 0)
        self._t_status = 0.0
        self.rx_buffer_bytes: int | None = None
        self._t_health = time.monotonic()
        self._frames_at_health = 0
        self._last_state: StateRecord | None = None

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
        from hil.pipeline import Pipeline

        o = self.opts
        scenario = self._load_scenario()
        bundle = build_filter(scenario)
        self._warm_s = warm_up(scenario)
        self.recording_id = o.recording_id or str(uuid.uuid4())
        out = self._build_outputs()
        self.mcap, self.rrd, self.truth_sink = out.mcap, out.rrd, out.truth
        self.pipe = Pipeline(bundle, scenario, out.sinks, assembler_timeout_s=ASSEMBLER_TIMEOUT_S)
        if self.mcap is not None:
            self.recorder = SnapshotRecorder(self.mcap, extra={
                "scenario_path": str(o.scenario_path.resolve()),
                "truth_path": None if o.truth_path is None else str(o.truth_path.resolve()),
                "spacecraft": self.spacecraft, "recording_id": self.recording_id})
        if o.resume_snapshot is not None:
            self.gate, self._skip_base = restore_pipeline(self.pipe, o.resume_snapshot)
            self.say(f"resuming {o.resume} from its snapshot at {o.resume_snapshot.get('time_utc')} "
                     f"({int(self.pipe.counters.get('samples_processed', 0))} samples processed)")

    def _load_scenario(self) -> Any:
        """The scenario (checked against a resume snapshot's), the spacecraft name, the truth file."""
        from hil.io.zenoh_io import check_spacecraft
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
        return scenario

    def _build_outputs(self) -> Outputs:
        """MCAP (chunks closed at checkpoints only), Rerun, the truth comparison, the status sink."""
        o = self.opts
        return build_outputs(
            mcap_path=o.mcap_path,
            mcap_metadata={"scenario": self.scenario.name, "spacecraft": self.spacecraft,
                           "command": "hil serve", "scenario_path": str(o.scenario_path.resolve()),
                           "resumed_from": "" if o.resume is None else str(o.resume.resolve())},
            mcap_options={"chunk_size": MCAP_CHUNK_BYTES, "flush_every_messages": 1 << 62,
                          "flush_interval_s": math.inf, "background": True},
            rrd_path=o.rrd_path, rerun_connect=o.rerun_connect, recording_id=self.recording_id,
            truth=o.truth_path, after=[self._status_sink()])

    def _status_sink(self) -> Sink:
        """A sink feeding the status line and the checkpoint cadence (states only)."""
        from hil.pipeline import Sink

        service = self

        class _Status(Sink):
            def on_state(self, rec: StateRecord) -> None:
                service._since_checkpoint += 1
                service._last_state = rec

        return _Status()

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

            # puts on the sink's own thread: zenoh's waits do not hold up the loop (ZenohSink)
            self.zenoh_sink = ZenohSink(self.opts.zenoh, self.spacecraft, background=True)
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
        self._after_records(out)

    def _checkpoint(self, reason: str) -> None:
        if self.recorder is not None:  # samples flowing: the chunk is compressed on the writer's thread
            self.recorder.checkpoint(self.pipe, reason, wait=reason not in ("samples", "interval"))
        self._since_checkpoint = 0
        self._checkpoint_due = False

    def _after_records(self, out: list[Any]) -> None:
        """After a frame that completed samples (``out``: their records): a checkpoint when due.

        The first one is taken here; a later one is left to the loop's next idle moment (after the
        states have been published, :meth:`_idle_work`), unless one was already left so at an earlier
        sample boundary: then it is taken here."""
        if out and self.recorder is not None and self._since_checkpoint > 0:
            if self._checkpoint_due:
                self._checkpoint("samples")
            elif not self._first_state_checkpointed:
                self._first_state_checkpointed = True
                self._checkpoint("samples")
            elif self._since_checkpoint >= self.opts.snapshot_every or \
                    time.monotonic() - self.recorder.t_last >= FLUSH_INTERVAL_S:
                self._checkpoint_due = True

    async def _idle_work(self) -> None:
        """Nothing waits to be processed: first let the zenoh publisher put the states, then (each
        while still nothing waits) the checkpoint left due at the last sample boundary, the next
        sample's preparation (:meth:`~hil.pipeline.Pipeline.prefetch`) and the MCAP's held records
        (:meth:`~hil.io.mcap_sink.McapSink.release`).  This work costs the latency of no sample that
        has come."""
        src = self.source
        assert src is not None
        z = self.zenoh_sink
        for _ in range(IDLE_PUBLISH_WAIT_POLLS):  # the publisher thread takes the GIL while the loop waits
            if z is None or z.idle or src.backlog:
                break
            await asyncio.sleep(IDLE_PUBLISH_POLL_S)
        if src.backlog:
            return
        if self._checkpoint_due and not self.pipe.assembler.sample_open:
            self._checkpoint("samples")
        if src.backlog:
            return
        self.pipe.prefetch()
        if self.mcap is not None and not src.backlog:
            self.mcap.release()

    def _feed_many(self, frames: list[Any]) -> None:
        """Frames taken from the receive queue together: as :meth:`_feed` one by one, or (at least
        :data:`FEED_BATCH_MIN` frames, none of them special) through
        :meth:`~hil.pipeline.Pipeline.on_frame_batch`, which gives the same records and checkpoints at
        the same frames, with the complete samples decoded together (:attr:`feed_batch_min`)."""
        if len(frames) < self.feed_batch_min or any(fr.is_special for fr in frames):
            for fr in frames:
                self._feed(fr)
            return
        from hil.can.codec import FrameBatch

        batch = FrameBatch.from_frames([fr.t_rx for fr in frames], [fr.arbitration_id for fr in frames],
                                       [fr.data for fr in frames], [fr.dlc for fr in frames])
        self.pipe.on_frame_batch(batch, after=self._after_records, keep=False)

    async def _receive(self) -> None:
        assert self.source is not None
        gate = self.gate
        src, c = self.source, self.pipe.counters
        while True:
            try:
                frames = await src.recv_batch(FEED_BATCH_MAX)
            except StopAsyncIteration:
                break
            self.n_rx += len(frames)
            self._t_last_frame = time.monotonic()
            # the receive queue in /health (and so over zenoh): what waits for the filter right now
            c["rx_backlog"] = src.backlog
            c["rx_backlog_max"] = src.backlog_max
            c["rx_dropped"] = src.n_dropped
            k = 0
            while gate is not None and k < len(frames):
                for f in gate.push(frames[k]):
                    self._feed(f)
                k += 1
                c["resumed_skip"] = gate.n_skipped_samples
                c["resumed_skip_frames"] = gate.n_skipped_frames
                c["resumed_skip_total"] = self._skip_base[0] + gate.n_skipped_samples
                c["resumed_skip_frames_total"] = self._skip_base[1] + gate.n_skipped_frames
                if gate.open:
                    self.say(f"resume gate open: {gate.n_skipped_samples} samples already processed were "
                             "skipped")
                    gate = None
            if k < len(frames):
                self._feed_many(frames[k:])
            if not src.backlog:
                await self._idle_work()

    def _idle_due(self, now: float) -> bool:
        """:func:`idle_exit_due` for the service's receive queue (idle counting starts with the first
        frame taken from it)."""
        src = self.source
        if src is None or not self.n_rx:
            return False
        return idle_exit_due(self.opts.idle_exit_s, now, src.t_last_rx_monotonic, src.backlog)

    def _bus_quiet_s(self, now: float) -> float:
        """:func:`bus_quiet_s` of the service's receive queue."""
        src = self.source
        if src is None:
            return now - self._t_last_frame
        return bus_quiet_s(now, self._t_last_frame, src.t_last_rx_monotonic, src.backlog)

    async def _housekeeping(self) -> None:
        """Every :data:`HOUSEKEEPING_S` [s]: idle exit, assembler time-out, interval health and
        checkpoints, the status line.

        The idle exit has to be due (:func:`idle_exit_due`) on two passes in a row: a pass that runs
        right after the loop was busy may come before the loop has read the bus socket (or the
        receive thread got the GIL back), and the loop passes between two housekeeping passes read
        whatever arrived meanwhile.
        """
        o = self.opts
        polled = True
        idle_seen = False
        while not self._stopping:
            await asyncio.sleep(HOUSEKEEPING_S)
            now = time.monotonic()
            quiet_s = self._bus_quiet_s(now)
            if self.n_rx and quiet_s > ASSEMBLER_TIMEOUT_S and not polled:
                self.pipe.poll(time.time())
                polled = True
            elif quiet_s <= ASSEMBLER_TIMEOUT_S:
                polled = False
            if self._idle_due(now):
                if idle_seen:
                    self.say(f"no frame received for {o.idle_exit_s:g} s and none queued: stopping "
                             "(--idle-exit)")
                    self.stop("idle")
                    return
                idle_seen = True
            else:
                idle_seen = False
            frames = self.pipe.counters.get("frames", 0)
            if now - self._t_health >= HEALTH_INTERVAL_S:
                if frames != self._frames_at_health:
                    self.pipe.emit_health("interval")
                    self._frames_at_health = frames
                self._t_health = now
            # Samples flowing: _feed checkpoints at their boundaries.  Here only (a) once the bus has been
            # quiet for FLUSH_INTERVAL_S (an open sample was timed out by poll above) and (b) as a last
            # resort when nothing but bad frames arrives (then possibly mid-sample: hil.serve, crash safety).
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
        where = "" if st is None else \
            f"  t {iso_utc_or_none(st.t_unix_utc_s)}  sigma_pos {st.sigma_pos_m / 1e3:.3f} km"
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
            gc.collect()  # the set-up's objects out of the collector's scans while serving
            gc.freeze()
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

"""``hil serve --idle-exit``: idle means a quiet bus, not a busy consumer.

* The decision (:func:`hil.serve.service.idle_exit_due`): never while frames wait in the receive
  queue, never while the bus delivered a frame less than ``idle_exit_s`` ago, due after real silence.
* :attr:`CanSource.t_last_rx_monotonic` moves on while the event loop is blocked (the receive thread
  sets it before the hand-over to the loop).
* In process on ``virtual``: the service's consumer blocks the event loop for four times
  ``idle_exit_s`` once while the sender keeps sending, and the sender goes on for a while after.
  Every frame sent is processed, and the service stops for idle only after the sender went quiet,
  with nothing left in the queue.
* A stop while frames wait in the queue (:meth:`Service.stop`, which ``--idle-exit`` and the signals
  call) processes them all before the outputs are finished.

Waits are bounded; the only time assertion is an ordering (the stop comes at least ``idle_exit_s``
after the last frame sent), never a speed.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import pytest

from hil.can.candump import read_log, to_message
from hil.io.can_source import CanSource, can_bus_config
from hil.serve import ASSEMBLER_TIMEOUT_S, HOUSEKEEPING_S, ServeOptions, ServeResult, Service, idle_exit_due

ROOT = Path(__file__).resolve().parents[1]
REC = ROOT / "recordings" / "magsat-1980-02-02"
FRAMES_PER_SAMPLE = 5


def unique_channel() -> str:
    return f"test-idle-{uuid.uuid4().hex[:12]}"


# ------------------------------------------------------------------ the decision


def test_no_idle_exit_while_frames_wait_in_the_queue() -> None:
    # a stall far longer than idle_exit_s, the last frame read long ago, but frames still queued
    assert not idle_exit_due(0.5, now_s=100.0, t_last_rx_s=90.0, backlog=1)
    assert not idle_exit_due(0.5, now_s=100.0, t_last_rx_s=90.0, backlog=10_000)


def test_no_idle_exit_while_the_bus_delivered_a_frame_recently() -> None:
    # the consumer took its last frame long ago (a stall), but the bus delivered one 0.1 s ago
    assert not idle_exit_due(0.5, now_s=100.0, t_last_rx_s=99.9, backlog=0)
    assert not idle_exit_due(2.0, now_s=100.0, t_last_rx_s=98.5, backlog=0)


def test_idle_exit_after_real_silence() -> None:
    assert idle_exit_due(0.5, now_s=100.0, t_last_rx_s=99.5, backlog=0)
    assert idle_exit_due(0.5, now_s=100.0, t_last_rx_s=10.0, backlog=0)


def test_no_idle_exit_before_the_first_frame_or_without_the_option() -> None:
    assert not idle_exit_due(0.5, now_s=100.0, t_last_rx_s=None, backlog=0)
    assert not idle_exit_due(None, now_s=100.0, t_last_rx_s=10.0, backlog=0)


# ------------------------------------------------------------------ the receive time


def test_receive_time_moves_on_while_the_loop_is_blocked() -> None:
    ch = unique_channel()
    tx = can.Bus(interface="virtual", channel=ch)

    async def main() -> tuple[float | None, float, float | None, int, int, bool]:
        async with CanSource(can_bus_config("virtual", ch)) as src:
            before = src.t_last_rx_monotonic
            t_sent = time.monotonic()
            tx.send(can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False))
            deadline = time.monotonic() + 10.0
            while src.t_last_rx_monotonic is None and time.monotonic() < deadline:
                time.sleep(0.01)  # blocks the event loop: the hand-over to the queue cannot run
            during, backlog_during = src.t_last_rx_monotonic, src.backlog
            await asyncio.sleep(0.2)  # the loop runs the hand-over
            backlog_after = src.backlog
            got = await src.recv(5.0)
            return before, t_sent, during, backlog_during, backlog_after, got is not None

    try:
        before, t_sent, during, backlog_during, backlog_after, got = asyncio.run(main())
    finally:
        tx.shutdown()
    assert before is None
    assert during is not None and during >= t_sent
    assert backlog_during == 0, "the frame reached the queue while the loop was blocked"
    assert backlog_after == 1 and got


# ------------------------------------------------------------------ the service, in process

IDLE_S = 0.5                         #: --idle-exit [s]
STALL_S = 4 * IDLE_S                 #: how long the consumer blocks the event loop once [s]
PRE_S = 3 * HOUSEKEEPING_S           #: a short block before the stall [s] (see _StallingService)
PAUSE_AT = 20 * FRAMES_PER_SAMPLE    #: the sender pauses after this many frames (a sample boundary)
STALL_AT = PAUSE_AT + FRAMES_PER_SAMPLE  #: the consumer stalls on this frame (the last one queued)
PACE_S = 0.02                        #: the sender's pause after each sample [s]
AFTER_STALL_S = 3 * IDLE_S           #: the sender goes on this long after the stall ended [s]
MAX_FRAMES = 600 * FRAMES_PER_SAMPLE  #: frames available to the sender
WAIT_S = 30.0                        #: bound of every wait for the other side [s]
WATCHDOG_S = 180.0                   #: the service is stopped by force after this long [s] (a failure)


class _OpenedService(Service):
    """A service that tells the test thread when its bus is open (:attr:`opened`)."""

    def __init__(self, opts: ServeOptions) -> None:
        super().__init__(opts)
        self.opened = threading.Event()

    def _open_transport(self) -> None:
        super()._open_transport()
        self.opened.set()


def run_with_watchdog(svc: Service) -> ServeResult:
    """``svc.run()`` in a fresh event loop, stopped by force after :data:`WATCHDOG_S` (a failure)."""

    async def main() -> ServeResult:
        watchdog = asyncio.get_running_loop().call_later(WATCHDOG_S, svc.stop, "watchdog")
        try:
            return await svc.run()
        finally:
            watchdog.cancel()

    return asyncio.run(main())


class _StallingService(_OpenedService):
    """A service whose consumer blocks the event loop for :data:`STALL_S` once (a filter step longer
    than ``--idle-exit``) while the sender keeps sending.

    The stall is arranged so that the housekeeping's next pass comes right after it, before the
    frames that arrived meanwhile are in the queue (the moment an idle clock on the consumer's side
    would stop the service): on frame :data:`PAUSE_AT` (the sender paused there, the queue is empty)
    the consumer blocks for :data:`PRE_S` (the housekeeping's timer comes due), lets the sender send
    one more sample and waits until the receive thread has it; the loop then hands that sample over,
    runs the housekeeping's timer and resumes the consumer first, which blocks for :data:`STALL_S` on
    the sample's last frame (:data:`STALL_AT`), with the housekeeping pass queued behind it.
    """

    feed_batch_min = math.inf  # every frame through _feed, where the stall is arranged

    def __init__(self, opts: ServeOptions) -> None:
        super().__init__(opts)
        self.go = threading.Event()
        self.stalled = threading.Event()
        self.resumed = threading.Event()
        self.t_stop: float | None = None
        self.backlog_at_stop: int | None = None

    def _feed(self, fr: Any) -> None:
        super()._feed(fr)
        n = self.pipe.counters["frames"]
        if n == PAUSE_AT and not self.go.is_set():
            time.sleep(PRE_S)
            t_go = time.monotonic()
            self.go.set()
            deadline = t_go + WAIT_S
            while (self.source.t_last_rx_monotonic or 0.0) < t_go and time.monotonic() < deadline:
                time.sleep(0.005)
            time.sleep(0.05)  # the rest of the sample's frames
        elif n == STALL_AT and not self.stalled.is_set():
            self.stalled.set()
            time.sleep(STALL_S)
            self.resumed.set()

    def stop(self, reason: str) -> None:
        if not self._stopping:
            self.t_stop = time.monotonic()
            self.backlog_at_stop = None if self.source is None else self.source.backlog
        super().stop(reason)


class _Sender(threading.Thread):
    """Sends the recording's frames, one sample every :data:`PACE_S`: :data:`PAUSE_AT` frames, one
    sample on the consumer's word, then through the stall and for :data:`AFTER_STALL_S` after it;
    then the bus is quiet."""

    def __init__(self, svc: _StallingService, channel: str) -> None:
        super().__init__(name="idle-exit sender", daemon=True)
        self.svc, self.channel = svc, channel
        self.n_sent = self.n_during_stall = self.n_after_stall = 0
        self.t_last_send: float | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def _wait(self, ev: threading.Event, what: str) -> None:
        if not ev.wait(WAIT_S):
            raise AssertionError(f"timed out waiting for {what}")

    def _run(self) -> None:
        svc = self.svc
        self._wait(svc.opened, "the service to open its bus")
        frames = list(itertools.islice(read_log(REC / "frames.log"), MAX_FRAMES))
        tx = can.Bus(interface="virtual", channel=self.channel)
        t_resumed: float | None = None
        try:
            for k in range(0, len(frames), FRAMES_PER_SAMPLE):
                if k == PAUSE_AT:
                    self._wait(svc.go, "the consumer to reach the pause")
                elif k == STALL_AT:
                    self._wait(svc.stalled, "the consumer to stall")
                if svc.resumed.is_set():
                    t_resumed = t_resumed or time.monotonic()
                    if time.monotonic() - t_resumed >= AFTER_STALL_S:
                        break
                for fr in frames[k:k + FRAMES_PER_SAMPLE]:
                    tx.send(to_message(fr))
                self.t_last_send = time.monotonic()
                self.n_sent += FRAMES_PER_SAMPLE
                if svc.resumed.is_set():
                    self.n_after_stall += FRAMES_PER_SAMPLE
                elif svc.stalled.is_set():
                    self.n_during_stall += FRAMES_PER_SAMPLE
                if k != PAUSE_AT:
                    time.sleep(PACE_S)
        finally:
            tx.shutdown()


def test_a_stalled_consumer_is_not_idle_and_every_frame_is_processed() -> None:
    ch = unique_channel()
    opts = ServeOptions(bus=can_bus_config("virtual", ch), scenario_path=REC / "scenario.toml",
                        mcap_path=None, idle_exit_s=IDLE_S, quiet=True)
    svc = _StallingService(opts)
    sender = _Sender(svc, ch)

    sender.start()
    try:
        result = run_with_watchdog(svc)
    finally:
        svc.opened.set()  # a service that failed early must not leave the sender waiting long
        sender.join(2 * WAIT_S)
    assert not sender.is_alive() and sender.error is None, sender.error
    assert svc.stalled.is_set() and svc.resumed.is_set(), "the consumer never stalled"
    assert sender.n_during_stall > 0 and sender.n_after_stall > 0, (
        f"no traffic around the stall: {sender.n_during_stall} during, {sender.n_after_stall} after")

    assert result.stop_reason == "idle"
    assert svc.backlog_at_stop == 0
    assert sender.t_last_send is not None and svc.t_stop is not None
    assert svc.t_stop >= sender.t_last_send + IDLE_S, "stopped for idle while the sender was sending"

    n = sender.n_sent
    assert result.frames_received == n, f"{n - result.frames_received} of {n} frames lost"
    assert result.counters["frames"] == n
    assert result.receive["n_frames"] == n and result.receive["n_dropped"] == 0
    assert result.counters["samples_decoded"] == n // FRAMES_PER_SAMPLE
    assert result.rejects.get("incomplete_sample", 0) == 0


class _StopWithBacklog(_OpenedService):
    """A service stopped (as ``--idle-exit`` or a signal stops it) while frames wait in its queue:
    the consumer blocks on its first sample until the whole burst is at the receive thread, then
    :meth:`stop` runs on the loop after the thread's hand-overs."""

    feed_batch_min = math.inf  # every frame through _feed, where the stop is arranged

    def __init__(self, opts: ServeOptions, sent: threading.Event) -> None:
        super().__init__(opts)
        self.sent = sent
        self.backlog_at_stop: int | None = None

    def _feed(self, fr: Any) -> None:
        super()._feed(fr)
        if self.pipe.counters["frames"] == FRAMES_PER_SAMPLE:
            self.sent.wait(WAIT_S)
            time.sleep(0.2)  # the receive thread reads the burst and hands it to the loop
            asyncio.get_running_loop().call_soon(self.stop, "test")

    def stop(self, reason: str) -> None:
        if not self._stopping:
            self.backlog_at_stop = None if self.source is None else self.source.backlog
        super().stop(reason)


def test_stop_processes_the_frames_already_queued() -> None:
    ch = unique_channel()
    n_samples = 40
    frames = list(itertools.islice(read_log(REC / "frames.log"), n_samples * FRAMES_PER_SAMPLE))
    sent = threading.Event()
    opts = ServeOptions(bus=can_bus_config("virtual", ch), scenario_path=REC / "scenario.toml",
                        mcap_path=None, quiet=True)
    svc = _StopWithBacklog(opts, sent)

    def send() -> None:
        if not svc.opened.wait(WAIT_S):
            return
        tx = can.Bus(interface="virtual", channel=ch)
        try:
            for fr in frames:
                tx.send(to_message(fr))
        finally:
            tx.shutdown()
            sent.set()

    sender = threading.Thread(target=send, name="burst sender", daemon=True)
    sender.start()
    try:
        result = asyncio.run(svc.run())
    finally:
        svc.opened.set()
        sender.join(WAIT_S)
    assert result.stop_reason == "test"
    assert svc.backlog_at_stop is not None and svc.backlog_at_stop > 0, "nothing was queued at the stop"
    assert result.frames_received == result.counters["frames"] == len(frames)
    assert result.counters["samples_decoded"] == n_samples and result.receive["n_dropped"] == 0


# ------------------------------------------------------------------ the assembler time-out


def test_the_assembler_time_out_counts_bus_silence() -> None:
    from hil.serve.service import bus_quiet_s

    # the consumer took its last frame 5 s ago (a stall), the bus delivered one 0.2 s ago
    assert bus_quiet_s(100.0, t_last_taken_s=95.0, t_last_rx_s=99.8, backlog=0) == pytest.approx(0.2)
    # frames wait in the queue: not quiet, however long ago anything was read
    assert bus_quiet_s(100.0, t_last_taken_s=95.0, t_last_rx_s=95.0, backlog=3) == 0.0
    # a quiet bus
    assert bus_quiet_s(100.0, t_last_taken_s=97.0, t_last_rx_s=96.5, backlog=0) == pytest.approx(3.0)
    assert bus_quiet_s(100.0, t_last_taken_s=97.0, t_last_rx_s=None, backlog=0) == pytest.approx(3.0)


MID_AT = 30 * FRAMES_PER_SAMPLE + 2        #: the consumer stalls on the 2nd frame of a sample
MID_STALL_S = 2.5 * ASSEMBLER_TIMEOUT_S    #: longer than the assembler's time-out [s]


class _MidSampleStall(_OpenedService):
    """A consumer that blocks the event loop for :data:`MID_STALL_S` in the middle of a sample, once,
    while the sample's last frames (and more) arrive at the receive thread."""

    def __init__(self, opts: ServeOptions) -> None:
        super().__init__(opts)
        self.stalled = threading.Event()
        self.resumed = threading.Event()

    def _feed(self, fr: Any) -> None:
        super()._feed(fr)
        if self.pipe.counters["frames"] == MID_AT and not self.stalled.is_set():
            self.stalled.set()
            time.sleep(MID_STALL_S)
            self.resumed.set()


def test_a_stall_in_the_middle_of_a_sample_leaves_no_incomplete_sample() -> None:
    """A stall longer than the assembler's time-out in the middle of a sample, while the sample's last
    frames and more arrive: every sample is decoded, none is timed out."""
    ch = unique_channel()
    n_samples = 60
    frames = list(itertools.islice(read_log(REC / "frames.log"), n_samples * FRAMES_PER_SAMPLE))
    opts = ServeOptions(bus=can_bus_config("virtual", ch), scenario_path=REC / "scenario.toml",
                        mcap_path=None, idle_exit_s=IDLE_S, quiet=True)
    svc = _MidSampleStall(opts)

    def send() -> None:
        if not svc.opened.wait(WAIT_S):
            return
        tx = can.Bus(interface="virtual", channel=ch)
        try:
            for k in range(0, len(frames), FRAMES_PER_SAMPLE):
                for fr in frames[k:k + FRAMES_PER_SAMPLE]:
                    tx.send(to_message(fr))
                # through the stall the sender keeps going, with a sample every 0.1 s
                time.sleep(0.1 if svc.stalled.is_set() and not svc.resumed.is_set() else PACE_S)
        finally:
            tx.shutdown()

    sender = threading.Thread(target=send, name="mid-sample sender", daemon=True)
    sender.start()
    try:
        result = run_with_watchdog(svc)
    finally:
        svc.opened.set()
        sender.join(2 * WAIT_S)
    assert svc.stalled.is_set() and svc.resumed.is_set(), "the consumer never stalled"
    assert result.stop_reason == "idle"
    assert result.frames_received == result.counters["frames"] == len(frames)
    assert result.rejects.get("incomplete_sample", 0) == 0
    assert result.counters["samples_decoded"] == n_samples

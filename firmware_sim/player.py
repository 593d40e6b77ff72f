"""Paced replay of recorded frames onto a CAN bus: the recorded spacing divided by ``speed``.

Why not ``can.MessageSync``: it replays only in real time and clamps gaps over 60 s.  Here an
asyncio scheduler computes, for each frame, the target monotonic time

    target_k = T0 + (t_k − t_first) / speed

(``t_k`` the frame's recorded mission time), sleeps until then and sends.  Frames that share a
time are sent back to back.  Lateness (send time − target) is bounded: when a frame is more than
``max_lateness_s`` late (the machine stalled), the schedule is re-anchored (it slips so that the
frame keeps its recorded spacing to the previous frame actually sent) instead of bursting out
the backlog, and the re-anchor is counted in :class:`PlayStats`; so no frame is sent more than
``max_lateness_s`` late against the (slipped) schedule, and after a stall the spacing resumes.
On this machine the loop's timer granularity (epoll, 1 ms) is the floor of the lateness.

Decimation is by *samples*: ``decimate=5`` keeps every 5th sample with all of its frames (a 12 s
recording becomes 60 s).  A sample begins at a frame for which ``new_sample(msg)`` is true,
by default the MAG_TIME frame (``hil.can.codec.is_sample_start``).  ``start_offset_s``
skips the samples that begin earlier than ``t_first + start_offset_s``.
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from collections.abc import Awaitable, Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from hil.can.codec import is_sample_start
from hil.errors import ConfigError, TransportError

__all__ = ["PlayProgress", "PlayStats", "TextProgress", "play", "play_log", "default_channel", "open_bus"]


@dataclass(frozen=True)
class PlayProgress:
    """Handed to the progress callback: frames sent so far, of ``total`` (None if unknown)."""

    sent: int
    total: int | None
    elapsed_s: float
    frames_per_s: float
    lateness_s: float
    mission_time_s: float
    done: bool = False


@dataclass(frozen=True)
class PlayStats:
    """Result of :func:`play`. Lateness = send time − scheduled time [s]."""

    sent: int
    skipped: int
    elapsed_s: float
    lateness_mean_s: float
    lateness_max_s: float
    reanchors: int
    send_retries: int


def _select(frames: Iterable[tuple[float, Any]], start_offset_s: float, decimate: int,
            new_sample: Callable[[Any], bool], skipped: list[int]) -> Iterator[tuple[float, Any]]:
    """Keep whole samples: those starting at/after ``t_first + start_offset_s``, every ``decimate``-th."""
    t_first: float | None = None
    keep = True
    n_kept_samples = 0
    started = False
    for t_s, msg in frames:
        if t_first is None:
            t_first = t_s
        if new_sample(msg) or not started:
            started = True
            if t_s < t_first + start_offset_s:
                keep = False
            else:
                keep = n_kept_samples % decimate == 0
                n_kept_samples += 1
        if keep:
            yield t_s, msg
        else:
            skipped[0] += 1


class _Pacer:
    """The replay schedule: frame ``t_s`` is due at ``anchor + (t_s − t_first)/speed`` on ``clock``.

    When a frame is later than ``max_lateness_s`` (the process stalled), the schedule slips so that the
    frame keeps its recorded spacing to the previous one instead of sending the backlog in a burst.
    """

    def __init__(self, speed: float, max_lateness_s: float, clock: Callable[[], float],
                 sleep: Callable[[float], Awaitable[Any]]) -> None:
        self.speed = speed
        self.unpaced = math.isinf(speed)
        self.max_lateness_s = max_lateness_s
        self.clock = clock
        self.sleep = sleep
        self.anchor: float | None = None
        self.t_first = 0.0
        self.t_prev = self.t_sent_prev = 0.0
        self.reanchors = 0

    async def wait(self, t_s: float) -> float:
        """Wait until frame ``t_s`` is due; returns its lateness [s]."""
        if self.anchor is None:
            self.anchor, self.t_first = self.clock(), t_s
        if self.unpaced:
            await self.sleep(0)
            return 0.0
        target = self.anchor + (t_s - self.t_first) / self.speed
        now = self.clock()
        if now - target > self.max_lateness_s:
            new_target = max(now, self.t_sent_prev + (t_s - self.t_prev) / self.speed)
            self.anchor += new_target - target
            target = new_target
            self.reanchors += 1
        if target > now:
            await self.sleep(target - now)
            now = self.clock()
        return now - target

    def sent(self, t_s: float) -> None:
        """Record that frame ``t_s`` went out now."""
        self.t_sent_prev, self.t_prev = self.clock(), t_s


async def _send(bus: Any, msg: Any, max_retries: int, sleep: Callable[[float], Awaitable[Any]],
                retry_on: type[Exception]) -> int:
    """``bus.send(msg)``, retried every 1 ms on ``retry_on`` (e.g. ENOBUFS: the TX queue is full) up to
    ``max_retries`` times; returns the retries, TransportError when they run out."""
    for attempt in range(max_retries + 1):
        try:
            bus.send(msg)
            return attempt
        except retry_on as exc:
            if attempt == max_retries:
                raise TransportError(f"bus.send failed {attempt + 1} times: {exc}") from exc
            await sleep(0.001)
    return max_retries


async def play(frames: Iterable[tuple[float, Any]], bus: Any, speed: float = 1.0, start_offset_s: float = 0.0,
               decimate: int = 1, progress: Callable[[PlayProgress], None] | None = None, *,
               max_lateness_s: float = 0.25, progress_interval_s: float = 0.25,
               new_sample: Callable[[Any], bool] | None = None, max_send_retries: int = 50,
               clock: Callable[[], float] = time.monotonic,
               sleep: Callable[[float], Awaitable[Any]] = asyncio.sleep) -> PlayStats:
    """Send ``(t_s, can.Message)`` frames on ``bus`` keeping the recorded spacing divided by ``speed``.

    Parameters
    ----------
    frames : iterable of (t_s, can.Message)
        Recorded (mission) time [s] and the frame, in recording order (e.g.
        :func:`hil.can.candump.read_messages`).  A sequence gives the progress a total.
    bus : can.BusABC (anything with ``send(msg)``)
    speed : float
        Replay speed factor (> 0); ``math.inf`` sends unpaced (yielding to the loop per frame).
    start_offset_s : float
        Skip samples that begin earlier than this many recorded seconds after the first frame.
    decimate : int
        Keep every ``decimate``-th sample (all of its frames).
    progress : callable(PlayProgress), optional
        Called about every ``progress_interval_s`` and once at the end (``done=True``).
    max_lateness_s : float
        Bound on lateness before the schedule is re-anchored (no backlog bursts).
    clock, sleep : callable
        The time source [s] and the coroutine that waits (``time.monotonic`` and ``asyncio.sleep``);
        a test passes a virtual clock to check the schedule exactly, independent of machine load.
    """
    if not speed > 0:
        raise ConfigError(f"speed must be > 0, got {speed}", key="speed")
    if decimate < 1:
        raise ConfigError(f"decimate must be >= 1, got {decimate}", key="decimate")
    if start_offset_s < 0:
        raise ConfigError(f"start offset must be >= 0 s, got {start_offset_s}", key="start_offset_s")
    import can

    skipped = [0]
    starts = new_sample or (lambda m: is_sample_start(m.arbitration_id))
    selected: Iterable[tuple[float, Any]] = _select(frames, start_offset_s, decimate, starts, skipped)
    total: int | None = None
    if isinstance(frames, Sequence):
        selected = list(selected)
        total = len(selected)
    pacer = _Pacer(speed, max_lateness_s, clock, sleep)
    t_start = clock()
    sent = retries = 0
    late_sum = late_max = late = 0.0
    next_report = t_start + progress_interval_s
    t_s = 0.0
    for t_s, msg in selected:
        late = await pacer.wait(t_s)
        retries += await _send(bus, msg, max_send_retries, sleep, can.CanOperationError)
        pacer.sent(t_s)
        sent += 1
        late_sum += late
        late_max = max(late_max, late)
        if progress is not None:
            now = clock()
            if now >= next_report:
                next_report = now + progress_interval_s
                el = now - t_start
                progress(PlayProgress(sent, total, el, sent / el if el > 0 else 0.0, late, t_s))
    elapsed = clock() - t_start
    rate = sent / elapsed if elapsed > 0 else 0.0
    if progress is not None:
        progress(PlayProgress(sent, total, elapsed, rate, late, t_s, done=True))
    late_mean = late_sum / sent if sent else 0.0
    return PlayStats(sent, skipped[0], elapsed, late_mean, late_max, pacer.reanchors, retries)


class TextProgress:
    """A text progress bar with frames/s on a stream (``\\r`` updates on a terminal, lines otherwise)."""

    def __init__(self, stream: TextIO | None = None, width: int = 30, line_interval_s: float = 10.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.line_interval_s = line_interval_s
        self._last_line = -math.inf

    def __call__(self, p: PlayProgress) -> None:
        if p.total:
            frac = min(1.0, p.sent / p.total)
            filled = round(frac * self.width)
            bar = f"[{'#' * filled}{'.' * (self.width - filled)}] {100 * frac:5.1f}% {p.sent}/{p.total}"
        else:
            bar = f"{p.sent} frames"
        text = f"{bar} frames  {p.frames_per_s:7.1f} fr/s  late {1e3 * p.lateness_s:6.2f} ms"
        if self.tty:
            self.stream.write("\r" + text + ("\n" if p.done else ""))
            self.stream.flush()
        elif p.done or p.elapsed_s - self._last_line >= self.line_interval_s:
            self._last_line = p.elapsed_s
            self.stream.write(text + "\n")
            self.stream.flush()


def default_channel(interface: str) -> str | None:
    """Default channel per interface: vcan0 (socketcan, virtual), python-can's IPv6 group (udp_multicast)."""
    if interface == "udp_multicast":
        import can.interfaces.udp_multicast as udp

        return str(udp.UdpMulticastBus.DEFAULT_GROUP_IPv6)
    if interface in ("socketcan", "virtual"):
        return "vcan0"
    return None


def open_bus(interface: str, channel: str | None = None, **kwargs: Any) -> Any:
    """``can.Bus(interface=, channel=)`` with the default channel; errors become TransportError."""
    import can

    if interface == "udp_multicast":
        import can.interfaces.udp_multicast  # noqa: F401  (registers constants; see NOTES)
    ch = channel if channel is not None else default_channel(interface)
    try:
        return can.Bus(interface=interface, channel=ch, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise TransportError(f"cannot open CAN bus interface={interface!r} channel={ch!r}: {exc}") from exc


def play_log(path: str | Path, interface: str = "udp_multicast", channel: str | None = None,
             speed: float = 1.0, start_offset_s: float = 0.0, decimate: int = 1, quiet: bool = False,
             stream: TextIO | None = None, bus_kwargs: dict[str, Any] | None = None,
             **play_kwargs: Any) -> PlayStats:
    """Replay a ``candump -L`` file: open the bus, :func:`play` with a progress bar, close the bus."""
    from hil.can.candump import read_messages

    frames = list(read_messages(path))
    bus = open_bus(interface, channel, **(bus_kwargs or {}))
    try:
        progress = None if quiet else TextProgress(stream)
        return asyncio.run(play(frames, bus, speed, start_offset_s, decimate, progress, **play_kwargs))
    finally:
        bus.shutdown()

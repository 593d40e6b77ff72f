"""Live CAN receive for ``hil serve``: a python-can bus read on asyncio, as an async iterator.

Data flow::

    can.Bus ──(loop.add_reader on the bus fd: drain what is waiting; or a receive thread for buses
              without one)──► _Reader (an asyncio.Queue in user space) ──►
    ``async for frame in source`` ──► ``pipeline.on_frame(frame.t_rx, frame.arbitration_id, frame.data)``

The event loop also runs the filter, so the receive path must never wait for it.  Socketcan and
udp_multicast expose a file descriptor: whenever the loop comes round, one callback reads *every*
frame waiting on the socket (``bus.recv(0)`` until empty, :data:`_RX_BATCH` at a time) into the
queue, and the consumer yields to the loop every :data:`_YIELD_EVERY` frames (:meth:`CanSource.recv`)
or after every batch (:meth:`CanSource.recv_batch`, as ``hil serve`` reads) even while a backlog
is queued.  So the kernel's receive buffer (8 MiB asked, ``net.core.rmem_max`` granted: 4 MiB
here, about 10,000 datagrams) only has to bridge one pass of the loop, and when frames arrive faster than
the filter takes them the backlog grows in this process's queue and is worked off afterwards.
(python-can's ``Notifier(loop=...)`` reads one frame per pass and only when its queue is empty, so
the kernel buffer would absorb the whole deficit: a ``hil demo`` replay at 2,000 frames/s on a 2-core
host, where the service takes about 1,900, loses frames.  A receive *thread* does not help: each
``recv`` releases the GIL and waits up to the 5 ms switch interval to get it back from the busy
filter thread.)  ``virtual`` has no descriptor, so it is read by one daemon thread
(``recv`` timeout :data:`NOTIFIER_TIMEOUT_S`, which bounds :meth:`CanSource.close`) that hands its
frames over with ``call_soon_threadsafe``.  The queue is bounded (``max_backlog``, default
:data:`RX_BACKLOG_MAX` frames): a full queue drops new frames, counted in :attr:`CanSource.n_dropped`,
so a sender far faster than the filter costs frames, never memory, and the service recovers as soon
as the queue has room again.

Every frame is yielded, error frames and remote frames included, flagged (``is_error_frame``,
``is_remote_frame``), so the pipeline can count them (``SampleAssembler.push_message`` turns them
into ``error_frame`` rejects).  ``t_rx`` is the bus's receive timestamp (POSIX s): the kernel's
``SO_TIMESTAMPNS`` time for socketcan and udp_multicast; the send time for ``virtual`` (python-can
stamps the copy it hands to the other virtual buses); ``time.time()`` if a bus gives none.

Bus configuration (:func:`can_bus_config`), resolved in one order: flags (``interface``,
``channel``, ``bitrate``, ``filters``) → python-can's environment variables (``CAN_INTERFACE``,
``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG``; consulted only together with a config file, as
``can.util.load_config`` does) → the config file's section (``[default]`` unless ``section``) →
defaults: interface from :func:`hil.vcan.default_can_interface` (socketcan when vcan0 is up,
else udp_multicast), channel from :func:`default_channel`.  Without a config file neither the
environment nor ``~/.canrc`` is read, so a flag-only run is reproducible.

A config file (python-can's INI format)::

    [default]
    interface = udp_multicast
    channel = ff15:7079:7468:6f6e:6465:6d6f:6d63:6173
    port = 43113
    can_filters = [{"can_id": "0x100", "can_mask": "0x7F8"}]

Filters are a list of ``{"can_id", "can_mask"[, "extended"]}`` (python-can's form: a frame passes
when ``id & can_mask == can_id & can_mask``); in a file or on the command line they are JSON
(ids may be numbers or ``"0x..."`` strings) or the candump-like ``ID:MASK[,ID:MASK...]`` (hex).
Buses without hardware filters (virtual, udp_multicast) apply them in software in ``bus.recv``.
"""

from __future__ import annotations

import argparse
import asyncio
import configparser
import json
import threading
import time
import weakref
from collections.abc import AsyncIterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import can

from hil.errors import ConfigError, TransportError

__all__ = ["RxFrame", "CanBusConfig", "CanSource", "can_bus_config", "default_channel", "parse_can_filters",
           "bus_config_from_args"]

#: Receive-thread poll period (buses without a file descriptor) [s]: bounds how long ``close()`` waits.
NOTIFIER_TIMEOUT_S = 0.1
#: Frames the receive queue holds at most before new ones are dropped (and counted) [frames]; about
#: 0.5 KB each, so ≤ 250 MB — 3.5 recordings of 48 h at 12 s, i.e. a replay far beyond any backlog.
RX_BACKLOG_MAX = 500_000
#: Frames read from the bus in one go (one loop callback, or one batch of the receive thread).
_RX_BATCH = 256
#: The consumer yields to the event loop once every this many frames (see :meth:`CanSource.recv`).
_YIELD_EVERY = 16
_MAX_ID = 0x1FFFFFFF
_KEY = "can_filters"


class RxFrame(NamedTuple):
    """One received frame.  The first five fields are what the pipeline needs."""

    t_rx: float            #: receive timestamp, POSIX s (see the module docstring)
    arbitration_id: int
    data: bytes
    dlc: int
    is_error_frame: bool
    is_remote_frame: bool = False
    is_extended_id: bool = False
    is_fd: bool = False
    channel: str | None = None
    t_mono_ns: int = 0     #: ``time.perf_counter_ns()`` when the consumer took it from the queue
    message: can.Message | None = None  #: the python-can message itself

    @classmethod
    def from_message(cls, msg: can.Message, t_mono_ns: int | None = None) -> RxFrame:
        ts = float(msg.timestamp) if msg.timestamp else time.time()
        return cls(ts, int(msg.arbitration_id), bytes(msg.data or b""), int(msg.dlc),
                   bool(msg.is_error_frame), bool(msg.is_remote_frame), bool(msg.is_extended_id),
                   bool(msg.is_fd),
                   None if msg.channel is None else str(msg.channel),
                   time.perf_counter_ns() if t_mono_ns is None else t_mono_ns, msg)

    @property
    def is_special(self) -> bool:
        """An error frame, remote frame or extended-ID frame: feed it as a message
        (``Pipeline.on_can_message``) so the decoder rejects it with the right reason."""
        return self.is_error_frame or self.is_remote_frame or self.is_extended_id

    def to_message(self) -> can.Message:
        """A ``can.Message`` again (e.g. for ``SampleAssembler.push_message``)."""
        return can.Message(timestamp=self.t_rx, arbitration_id=self.arbitration_id, data=self.data,
                           dlc=self.dlc, is_error_frame=self.is_error_frame,
                           is_remote_frame=self.is_remote_frame,
                           is_extended_id=self.is_extended_id, is_fd=self.is_fd, channel=self.channel,
                           check=False)


# ------------------------------------------------------------------ configuration


def default_channel(interface: str) -> str | None:
    """Default channel per interface: ``vcan0`` (socketcan, virtual); python-can's IPv6 group (udp_multicast).

    The same rule as ``firmware_sim.player.default_channel`` (which ``hil`` may not import, docs/design.md).
    """
    if interface == "udp_multicast":
        import can.interfaces.udp_multicast as udp

        return str(udp.UdpMulticastBus.DEFAULT_GROUP_IPv6)
    if interface in ("socketcan", "virtual"):
        return "vcan0"
    return None


def _int(v: Any, what: str) -> int:
    if isinstance(v, bool):
        raise ConfigError(f"can filter {what} must be an integer, got {v!r}", key="can_filters")
    if isinstance(v, int):
        return v
    if isinstance(v, str):
        try:
            return int(v, 0)
        except ValueError:
            pass
    raise ConfigError(f"can filter {what} must be an integer or a '0x..' string, got {v!r}", key=_KEY)


def parse_can_filters(spec: str | Sequence[Mapping[str, Any]] | None) -> list[dict[str, Any]] | None:
    """Filters as python-can wants them: ``[{"can_id": int, "can_mask": int[, "extended": bool]}]``.

    ``spec``: ``None``; a list of mappings; a JSON list (string); or ``"ID:MASK[,ID:MASK...]"`` in hex
    (``"101:7FF,102:7FF"``).  Wrong shapes or values → :class:`ConfigError` (key ``can_filters``).
    """
    if spec is None:
        return None
    items: Any
    if isinstance(spec, str):
        text = spec.strip()
        if text.startswith("["):
            try:
                items = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ConfigError(f"can_filters is not valid JSON: {exc}", key="can_filters") from exc
        else:
            items = []
            for part in filter(None, (p.strip() for p in text.split(","))):
                ident, sep, mask = part.partition(":")
                if not sep:
                    raise ConfigError(f"can filter {part!r} must be ID:MASK in hex, e.g. 101:7FF",
                                      key="can_filters")
                try:
                    items.append({"can_id": int(ident, 16), "can_mask": int(mask, 16)})
                except ValueError as exc:
                    raise ConfigError(f"can filter {part!r}: ID and MASK must be hex", key=_KEY) from exc
    else:
        items = spec
    if not isinstance(items, (list, tuple)):
        raise ConfigError(f"can_filters must be a list of {{can_id, can_mask}}, got {type(items).__name__}",
                          key="can_filters")
    out: list[dict[str, Any]] = []
    for f in items:
        if not isinstance(f, Mapping):
            raise ConfigError(f"can filter {f!r} must be an object with can_id and can_mask", key=_KEY)
        unknown = set(f) - {"can_id", "can_mask", "extended"}
        if unknown or "can_id" not in f or "can_mask" not in f:
            raise ConfigError(f"can filter {dict(f)!r}: keys must be can_id, can_mask and optionally extended"
                              + (f" (unknown: {', '.join(sorted(map(str, unknown)))})" if unknown else ""),
                              key="can_filters")
        can_id, can_mask = _int(f["can_id"], "can_id"), _int(f["can_mask"], "can_mask")
        for name, v in (("can_id", can_id), ("can_mask", can_mask)):
            if not 0 <= v <= _MAX_ID:
                raise ConfigError(f"can filter {name} 0x{v:X} is outside 0..0x1FFFFFFF", key="can_filters")
        d: dict[str, Any] = {"can_id": can_id, "can_mask": can_mask}
        if "extended" in f:
            if not isinstance(f["extended"], bool):
                raise ConfigError(f"can filter extended must be true/false, got {f['extended']!r}",
                                  key="can_filters")
            d["extended"] = f["extended"]
        out.append(d)
    return out


@dataclass(frozen=True)
class CanBusConfig:
    """A resolved bus configuration: what :meth:`open` passes to ``can.Bus``."""

    interface: str
    channel: str | None
    bitrate: int | None = None
    filters: tuple[dict[str, Any], ...] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    source: str = "flags"   #: where it came from ("flags" or the config file path), for messages

    def bus_kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = dict(self.extra)
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        if self.filters is not None:
            kw["can_filters"] = [dict(f) for f in self.filters]
        return kw

    def open(self) -> can.BusABC:
        """``can.Bus(interface=, channel=, ...)``; failures become :class:`TransportError`."""
        if self.interface == "udp_multicast":
            import can.interfaces.udp_multicast as _udp  # noqa: F401  (load it explicitly; see NOTES)
        try:
            return can.Bus(interface=self.interface, channel=self.channel, **self.bus_kwargs())
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, TypeError) as exc:
            raise TransportError(f"cannot open CAN bus interface={self.interface!r} channel={self.channel!r} "
                                 f"({self.source}): {exc}") from exc


def _check_interface(interface: Any, source: str) -> str:
    if not isinstance(interface, str) or interface not in can.VALID_INTERFACES:
        allowed = ", ".join(sorted(can.VALID_INTERFACES))
        raise ConfigError(f"unknown CAN interface {interface!r} ({source}); allowed: {allowed}",
                          key="interface")
    return interface


def can_bus_config(interface: str | None = None, channel: str | None = None, bitrate: int | None = None,
                   config_file: str | Path | None = None,
                   filters: str | Sequence[Mapping[str, Any]] | None = None,
                   section: str | None = None, **extra: Any) -> CanBusConfig:
    """Resolve the bus configuration (order in the module docstring).

    ``extra`` keyword arguments go to ``can.Bus`` unchanged (e.g. ``port=`` for udp_multicast,
    ``receive_own_messages=``).  Unknown interface, missing file or section, bad filters →
    :class:`ConfigError` naming the key.
    """
    flags: dict[str, Any] = {k: v for k, v in (("interface", interface), ("channel", channel),
                                                ("bitrate", bitrate)) if v is not None}
    flags.update(extra)
    if filters is not None:
        flags["can_filters"] = parse_can_filters(filters)
    source = "flags"
    if config_file is not None:
        path = Path(config_file)
        source = str(path)
        if not path.is_file():
            raise ConfigError(f"CAN config file {str(path)!r} does not exist", key="can_config")
        parser = configparser.ConfigParser()
        try:
            parser.read(path)
        except configparser.Error as exc:
            raise ConfigError(f"CAN config file {str(path)!r}: {exc}", key="can_config") from exc
        sect = section or "default"
        if not parser.has_section(sect):
            raise ConfigError(f"CAN config file {str(path)!r} has no [{sect}] section "
                              f"(sections: {', '.join(parser.sections()) or 'none'})", key="can_config")
        try:
            loaded = can.util.load_config(path=str(path), config=flags, context=section)
            resolved: dict[str, Any] = dict(loaded)
        except can.CanInterfaceNotImplementedError as exc:
            raise ConfigError(f"CAN config file {str(path)!r}: {exc}; allowed: "
                              f"{', '.join(sorted(can.VALID_INTERFACES))}", key="interface") from exc
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"CAN config file {str(path)!r}: {exc}", key="can_config") from exc
        if isinstance(resolved.get("can_filters"), str):
            resolved["can_filters"] = parse_can_filters(resolved["can_filters"])
    else:
        resolved = dict(flags)
    iface = resolved.pop("interface", None)
    if iface is None:
        from hil.vcan import default_can_interface

        iface, default_ch = default_can_interface()
        if resolved.get("channel") is None:
            resolved["channel"] = default_ch
    iface = _check_interface(iface, source)
    ch = resolved.pop("channel", None)
    if ch is None:
        ch = default_channel(iface)
    br = resolved.pop("bitrate", None)
    if br is not None and (isinstance(br, bool) or not isinstance(br, int) or br <= 0):
        raise ConfigError(f"bitrate must be a positive integer [bit/s], got {br!r} ({source})", key="bitrate")
    flt = resolved.pop("can_filters", None)
    flt = parse_can_filters(flt) if flt is not None else None
    return CanBusConfig(iface, None if ch is None else str(ch), br, None if flt is None else tuple(flt),
                        resolved, source)


def bus_config_from_args(args: argparse.Namespace, **extra: Any) -> CanBusConfig:
    """:func:`can_bus_config` from the CAN flags of ``hil serve`` (``interface``, ``channel``,
    ``bitrate``, ``can_config``, and ``can_filter``: a list of filter specs)."""
    flt: list[dict[str, Any]] | None = None
    for spec in getattr(args, "can_filter", None) or []:
        flt = (flt or []) + (parse_can_filters(spec) or [])
    return can_bus_config(getattr(args, "interface", None), getattr(args, "channel", None),
                          getattr(args, "bitrate", None), getattr(args, "can_config", None), flt, **extra)


# ------------------------------------------------------------------ the source


class _END:
    """Sentinel queued by :meth:`CanSource.close` after the last frame."""


#: the buses a started, unclosed CanSource reads (one reader per bus, as python-can's Notifier)
_ACTIVE: weakref.WeakSet[can.BusABC] = weakref.WeakSet()
_ACTIVE_LOCK = threading.Lock()


class _Reader:
    """The receive queue, filled on the event loop (by :func:`_drain` or :class:`_RxThread`'s batches):
    each item is ``(perf_counter_ns at arrival, can.Message)``, a bus error (raised from the iterator) or
    the end marker.  Frames beyond ``max_backlog`` queued are dropped and counted.

    ``t_last_rx`` is the ``time.monotonic()`` [s] at which the latest frame was read from the bus
    (None before the first), dropped frames included: set by :func:`_drain` as it reads the socket,
    and by :class:`_RxThread` as frames leave ``bus.recv``, before the hand-over to the loop (a float
    assignment, atomic under the GIL), so there it moves on while the event loop is busy."""

    def __init__(self, max_backlog: int = RX_BACKLOG_MAX) -> None:
        self.buffer: asyncio.Queue[Any] = asyncio.Queue()
        self.max_backlog = int(max_backlog)
        self.n_dropped = 0
        self.t_last_rx: float | None = None

    def put_batch(self, items: list[tuple[int, can.Message]]) -> None:
        room = self.max_backlog - self.buffer.qsize()
        for item in items[:max(room, 0)]:
            self.buffer.put_nowait(item)
        self.n_dropped += max(len(items) - max(room, 0), 0)

    def on_error(self, exc: Exception) -> None:
        self.buffer.put_nowait(exc)

    def end(self) -> None:
        self.buffer.put_nowait(_END)


def _read_waiting(bus: can.BusABC, batch: list[tuple[int, can.Message]]) -> None:
    """Append what is already waiting on ``bus`` (``recv(0)``, stamped on arrival) until it is empty
    or ``batch`` holds :data:`_RX_BATCH`; a bus error propagates, ``batch`` keeps what came before."""
    clock = time.perf_counter_ns
    while len(batch) < _RX_BATCH and (msg := bus.recv(0.0)) is not None:
        batch.append((clock(), msg))


def _drain(bus: can.BusABC, reader: _Reader) -> bool:
    """``loop.add_reader`` callback: move up to :data:`_RX_BATCH` waiting frames into the queue (the
    descriptor is level-triggered, so more waiting means another call on the next pass).  False after
    a bus error, which is queued behind the frames read before it."""
    batch: list[tuple[int, can.Message]] = []
    error: Exception | None = None
    try:
        _read_waiting(bus, batch)
    except Exception as exc:  # noqa: BLE001 - any bus failure goes to the consumer
        error = exc
    if batch:
        reader.t_last_rx = time.monotonic()
    reader.put_batch(batch)
    if error is not None:
        reader.on_error(error)
        return False
    return True


class _RxThread(threading.Thread):
    """Reads ``bus`` until stopped and hands the frames to ``reader`` on ``loop`` (module docstring).

    Each frame is stamped with ``perf_counter_ns`` as it leaves ``bus.recv``; what is already waiting
    is read without blocking (up to :data:`_RX_BATCH`) and handed over as one batch, so a burst costs
    one ``call_soon_threadsafe``.  The reader's ``t_last_rx`` is set here, before the hand-over, so a
    busy loop that has not run the hand-over yet still sees that the bus is not quiet.  A bus error is
    handed over and ends the thread.
    """

    def __init__(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop, reader: _Reader) -> None:
        super().__init__(name=f"CanSource rx {getattr(bus, 'channel_info', '?')}", daemon=True)
        self.bus, self.loop, self.reader = bus, loop, reader
        self.stopping = threading.Event()

    def run(self) -> None:
        bus, clock, reader = self.bus, time.perf_counter_ns, self.reader
        while not self.stopping.is_set():
            try:
                msg = bus.recv(NOTIFIER_TIMEOUT_S)
                if msg is None:
                    continue
                reader.t_last_rx = time.monotonic()
                batch = [(clock(), msg)]
                _read_waiting(bus, batch)
            except Exception as exc:  # noqa: BLE001 - any bus failure goes to the consumer
                if not self.stopping.is_set():
                    self._hand(self.reader.on_error, exc)
                return
            reader.t_last_rx = time.monotonic()
            self._hand(self.reader.put_batch, batch)

    def _hand(self, fn: Any, arg: Any) -> None:
        try:
            self.loop.call_soon_threadsafe(fn, arg)
        except RuntimeError:  # the loop is closed: nobody is listening any more
            self.stopping.set()


class CanSource:
    """Frames from a live bus as an async iterator of :class:`RxFrame`.

    Parameters
    ----------
    bus : can.BusABC | CanBusConfig
        An open bus (kept open by :meth:`close` unless ``own_bus=True``), or a config to open
        one (then shut down by :meth:`close`).
    max_backlog : int
        Frames the receive queue holds at most (default :data:`RX_BACKLOG_MAX`); beyond it new
        frames are dropped and counted (:attr:`n_dropped`).

    Examples
    --------
    Use inside a running event loop::

        async with CanSource(can_bus_config("virtual", "vcan0")) as src:
            async for f in src:
                pipeline.on_frame(f.t_rx, f.arbitration_id, f.data)

    :meth:`recv` with a timeout lets the caller run housekeeping (``SampleAssembler.poll``) when
    the bus is quiet.  :meth:`close` stops reading, delivers what is already queued, then
    ends the iteration (``StopAsyncIteration``) and shuts the bus down.  Counters: :attr:`n_frames`,
    :attr:`n_error_frames`, :attr:`n_remote_frames`, :attr:`backlog_max` (largest queue length seen),
    :attr:`n_dropped` (frames the full queue dropped), :attr:`wait_max_s` (longest a frame waited in the
    queue, from leaving ``bus.recv`` to the consumer; the ``t_mono_ns`` of each :class:`RxFrame` is the
    moment the consumer took it, so the pipeline's latency is its own work, as with a loop-driven read).
    :attr:`backlog` (frames queued now) and :attr:`t_last_rx_monotonic` (when the bus last delivered a
    frame) tell a quiet bus from a busy consumer.
    """

    def __init__(self, bus: can.BusABC | CanBusConfig, *, own_bus: bool | None = None,
                 max_backlog: int = RX_BACKLOG_MAX) -> None:
        if int(max_backlog) < 1:
            raise ValueError(f"max_backlog must be >= 1 frame, got {max_backlog}")
        self.max_backlog = int(max_backlog)
        if isinstance(bus, CanBusConfig):
            self.config: CanBusConfig | None = bus
            self.bus = bus.open()
            self._own_bus = True if own_bus is None else own_bus
        else:
            self.config = None
            self.bus = bus
            self._own_bus = bool(own_bus)
        self._reader: _Reader | None = None
        self._thread: _RxThread | None = None
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._ended = False
        self.n_frames = 0
        self.n_error_frames = 0
        self.n_remote_frames = 0
        self.backlog_max = 0
        self.wait_max_s = 0.0
        self._pending_error: Exception | None = None

    @property
    def channel_info(self) -> str:
        return str(getattr(self.bus, "channel_info", "?"))

    def start(self) -> None:
        """Start reading for the running loop (done on first use; call early to not miss frames).  A
        bus that another :class:`CanSource` already reads is a TransportError."""
        if self._loop is not None:
            return
        if self._closed:
            raise TransportError("CanSource is closed")
        with _ACTIVE_LOCK:
            if self.bus in _ACTIVE:
                raise TransportError(f"cannot read bus {self.channel_info}: another CanSource reads it")
            _ACTIVE.add(self.bus)
        self._loop = asyncio.get_running_loop()
        self._reader = _Reader(self.max_backlog)
        fd = -1
        try:
            fd = int(self.bus.fileno())
        except (NotImplementedError, OSError, ValueError):
            pass
        if fd >= 0:
            self._fd = fd
            self._loop.add_reader(fd, self._on_readable)
        else:
            self._thread = _RxThread(self.bus, self._loop, self._reader)
            self._thread.start()

    def _on_readable(self) -> None:
        assert self._reader is not None and self._loop is not None
        if not _drain(self.bus, self._reader):
            self._stop_reading()

    def _stop_reading(self) -> None:
        if self._fd is not None and self._loop is not None:
            try:
                self._loop.remove_reader(self._fd)
            except (RuntimeError, ValueError, OSError):  # loop closed
                pass
            self._fd = None
        if self._thread is not None:
            self._thread.stopping.set()
            self._thread.join(timeout=max(1.0, 5 * NOTIFIER_TIMEOUT_S))

    @property
    def backlog(self) -> int:
        """Frames waiting in the receive queue now."""
        return 0 if self._reader is None else self._reader.buffer.qsize()

    @property
    def n_dropped(self) -> int:
        """Frames dropped because the receive queue held ``max_backlog`` frames already."""
        return 0 if self._reader is None else self._reader.n_dropped

    @property
    def t_last_rx_monotonic(self) -> float | None:
        """``time.monotonic()`` [s] when the latest frame was read from the bus (queued or dropped),
        None before the first.  It is the bus's activity, not the consumer's: it moves on while the
        consumer is busy (the receive thread sets it; a bus with a descriptor is read by the loop,
        so there it moves on as soon as the loop next comes round)."""
        return None if self._reader is None else self._reader.t_last_rx

    def _check_open(self) -> None:
        if self._ended:
            raise StopAsyncIteration
        err, self._pending_error = self._pending_error, None
        if err is not None:
            raise TransportError(f"CAN bus {self.channel_info} failed: {err}") from err

    def _frame_of(self, item: Any) -> RxFrame:
        """The frame of a queue item (the end marker: StopAsyncIteration; a bus error: TransportError)."""
        if item is _END:
            self._ended = True
            raise StopAsyncIteration
        if isinstance(item, Exception):
            raise TransportError(f"CAN bus {self.channel_info} failed: {item}") from item
        t_arrival_ns, msg = item
        t_mono_ns = time.perf_counter_ns()  # taken up now: the pipeline's latency is its own work
        self.wait_max_s = max(self.wait_max_s, (t_mono_ns - t_arrival_ns) * 1e-9)
        frame = RxFrame.from_message(msg, t_mono_ns)
        self.n_frames += 1
        if frame.is_error_frame:
            self.n_error_frames += 1
        elif frame.is_remote_frame:
            self.n_remote_frames += 1
        return frame

    def _open_queue(self) -> asyncio.Queue[Any]:
        """The receive queue, the source started (StopAsyncIteration once closed, TransportError for
        a bus error held back), with the backlog's maximum updated."""
        self._check_open()
        self.start()
        assert self._reader is not None
        q = self._reader.buffer
        self.backlog_max = max(self.backlog_max, q.qsize())
        return q

    async def recv_batch(self, max_frames: int = _RX_BATCH) -> list[RxFrame]:
        """The next frame and those queued behind it, at most ``max_frames`` (waits for the first);
        raises StopAsyncIteration once closed and everything queued was taken, TransportError for a
        bus error (after the frames queued before it).  Lets the loop run its other tasks after a
        batch of more than one frame, as :meth:`recv` does every :data:`_YIELD_EVERY` frames."""
        q = self._open_queue()
        frames = [self._frame_of(await q.get())]
        while len(frames) < max_frames and not q.empty():
            item = q.get_nowait()
            if item is _END:
                self._ended = True
                break
            if isinstance(item, Exception):
                self._pending_error = item
                break
            frames.append(self._frame_of(item))
        if len(frames) > 1:
            await asyncio.sleep(0)
        return frames

    async def recv(self, timeout_s: float | None = None) -> RxFrame | None:
        """The next frame, or None after ``timeout_s`` without one; raises StopAsyncIteration once closed."""
        q = self._open_queue()
        try:
            item: Any = await (q.get() if timeout_s is None else asyncio.wait_for(q.get(), timeout_s))
        except TimeoutError:
            return None
        frame = self._frame_of(item)
        if self.n_frames % _YIELD_EVERY == 0:
            # get() on a non-empty queue never suspends: while a backlog is worked off, let the loop run
            # its other tasks (housekeeping, the thread's batches) now and then
            await asyncio.sleep(0)
        return frame

    def __aiter__(self) -> AsyncIterator[RxFrame]:
        return self

    async def __anext__(self) -> RxFrame:
        frame = await self.recv(None)
        assert frame is not None
        return frame

    def stats(self) -> dict[str, Any]:
        return {"n_frames": self.n_frames, "n_error_frames": self.n_error_frames,
                "n_remote_frames": self.n_remote_frames, "backlog_max": self.backlog_max,
                "backlog_limit": self.max_backlog, "n_dropped": self.n_dropped, "wait_max_s": self.wait_max_s,
                "channel": self.channel_info}

    def close(self) -> None:
        """Stop reading, end the iteration after the frames already queued, shut the bus down
        (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._loop is not None:
            self._stop_reading()
            with _ACTIVE_LOCK:
                _ACTIVE.discard(self.bus)
        if self._reader is not None:
            assert self._loop is not None
            if self._thread is None:  # the loop's reader: everything read is queued already
                self._reader.end()
            else:
                try:  # after the batches the thread has handed over (the loop runs callbacks in order)
                    self._loop.call_soon_threadsafe(self._reader.end)
                except RuntimeError:  # loop closed
                    self._reader.end()
        else:
            self._ended = True
        if self._own_bus:
            self.bus.shutdown()

    async def __aenter__(self) -> CanSource:
        self.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        self.close()

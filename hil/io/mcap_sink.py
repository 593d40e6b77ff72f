"""MCAP recording of a run (docs/guide/service.md): JSON messages with jsonschema schemas, zstd chunks,
crash-safe.

:class:`McapSink` writes every topic of :mod:`hil.io.schemas`; the log time (and publish time) of a
message is its mission time in ns, so a replay in Foxglove runs on the spacecraft's clock and two
runs over the same frames give the same timestamps.  Beside them, Foxglove's well-known channels
(:mod:`hil.io.foxglove_channels`: ``foxglove.LocationFix`` for the Map panel, ``foxglove.FrameTransforms``
and ``foxglove.SceneUpdate`` for the 3D panel; protobuf, with the schemas foxglove-sdk publishes);
``docs/foxglove-layout.json`` is a layout for them and the JSON topics.

Crash safety: :meth:`McapSink.flush` closes the chunk in progress and flushes the file (the mcap
writer's ``flush``); it runs every ``flush_every_messages`` messages and, checked at each message,
when ``flush_interval_s`` of wall time have passed.  A process killed by SIGKILL leaves a file
without summary and footer: :func:`read_topics` then falls back to a streaming read
(``NonSeekingReader``, file order) that yields every message of the completed chunks and stops at
the torn end.  A clean :meth:`close` (SIGINT/SIGTERM in ``hil serve``) writes the summary.

The Foxglove positions are built in blocks (:meth:`FoxgloveChannels.take`, one vectorised geometry
for up to :data:`FOX_BLOCK` positions): the messages after a queued position are held in order and
written when its block is built, at the latest at the next flush, so the file holds the same
messages in the same order, with the same chunks, as when each is written at once.

    >>> sink = McapSink("run.mcap")                       # doctest: +SKIP
    >>> pipeline = Pipeline(bundle, scenario, [sink])     # doctest: +SKIP
    >>> read_topics("run.mcap")["/estimate/state"][0]["r_j2000_m"]   # doctest: +SKIP
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from hil.errors import DataError, TransportError
from hil.io import schemas as S
from hil.pipeline import Sink, records

__all__ = ["McapSink", "McapReadResult", "read_mcap", "read_topics"]

PROFILE = ""
LIBRARY = "magnav-hil"
#: zstd level of the chunks.  Level 1 compresses this project's JSON (mostly covariances: float text)
#: about twice as fast as the ``mcap`` library's level 3, into a file no larger.
ZSTD_LEVEL = 1
#: Foxglove positions built together (:meth:`FoxgloveChannels.take`): the messages after a queued one
#: are held until its block is built, at the latest at this many positions or at a flush.
FOX_BLOCK = 512
_FLUSH = object()


class McapSink(Sink):
    """Write the pipeline's records to an MCAP file.

    Parameters
    ----------
    path: output file (created or truncated; the parent directory is created).
    chunk_size: target uncompressed chunk size, bytes.
    flush_every_messages, flush_interval_s: crash-safety cadence (module docstring).
    frames: record ``/can/frames`` (every raw frame; the largest topic).
    metadata: written as an MCAP metadata record ``magnav-hil`` (e.g. scenario name, paths).
    foxglove: also write Foxglove's well-known channels (:mod:`hil.io.foxglove_channels`: Map and 3D).
    background: compress and write the closed chunks on a worker thread
        (:class:`~hil.io.mcap_writer.ChunkedMcapWriter`; :meth:`flush` still waits for them).  Off by
        default: it pays only where a core is free for the worker.
    zstd_level: the chunks' compression level (:data:`ZSTD_LEVEL`).
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20, flush_every_messages: int = 5000,
                 flush_interval_s: float = 2.0, frames: bool = True,
                 metadata: dict[str, str] | None = None, foxglove: bool = True,
                 background: bool = False, zstd_level: int = ZSTD_LEVEL) -> None:
        from hil.io.mcap_writer import ChunkedMcapWriter

        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise TransportError(f"cannot open MCAP output {self.path}: {exc}") from None
        self._w = ChunkedMcapWriter(self._fh, chunk_size=chunk_size, background=background,
                                    zstd_level=zstd_level)
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        for topic, (name, schema) in S.SCHEMAS.items():
            sid = self._w.register_schema(name=name, encoding="jsonschema",
                                          data=json.dumps(schema, ensure_ascii=False).encode())
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json",
                                                             schema_id=sid)
        self._fox = None
        if foxglove:
            from hil.io.foxglove_channels import FoxgloveChannels

            self._fox = FoxgloveChannels(self._write_raw)
            for topic, name, encoding, data in self._fox.schemas():
                sid = self._w.register_schema(name=name, encoding=encoding, data=data)
                self._channels[topic] = self._w.register_channel(topic=topic, message_encoding=encoding,
                                                                 schema_id=sid)
        if metadata:
            self._w.add_metadata("magnav-hil", {str(k): str(v) for k, v in metadata.items()})
        self.flush_every_messages = int(flush_every_messages)
        self.flush_interval_s = float(flush_interval_s)
        self.record_frames = bool(frames)
        self.counts: dict[str, int] = dict.fromkeys(S.TOPICS, 0)
        self.n_flushes = 0
        self._since_flush = 0
        self._t_flush = time.monotonic()
        self._release_due = False
        self._seq = 0
        self._closed = False
        #: messages held behind a queued Foxglove position (``None``: one of its messages, ``_FLUSH``: a
        #: flush due there); None while no position is queued
        self._held: list[Any] | None = None

    # --------------------------------------------------------------- writing
    def add_json_topic(self, topic: str, schema_name: str, schema: dict[str, Any]) -> None:
        """Register one more JSON topic (with its jsonschema) beside those of :mod:`hil.io.schemas`."""
        if topic in self._channels:
            return
        self._release()  # the schema and channel records after the messages written so far
        sid = self._w.register_schema(name=schema_name, encoding="jsonschema",
                                      data=json.dumps(schema, ensure_ascii=False).encode())
        self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def write(self, topic: str, log_time_ns: int, message: dict[str, Any]) -> None:
        """Add one message (already in its schema's form) to ``topic``."""
        self._write_raw(topic, log_time_ns, S.encode_json(message))

    def _write_raw(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Add one encoded message to ``topic`` (held, in order, behind a queued Foxglove position)."""
        if self._closed:
            return
        held = self._held
        if held is None:
            self._seq += 1
            try:
                self._w.add_message(self._channels[topic], log_time_ns, data, log_time_ns, self._seq)
            except OSError as exc:
                raise TransportError(f"MCAP write to {self.path} failed: {exc}") from None
        else:
            held.append((topic, log_time_ns, data))
        self._count(topic)
        if self._release_due:
            self._release()

    def _count(self, topic: str) -> None:
        """Count one message (written, held or a queued position's); at the flush cadence, flush after it."""
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self._since_flush += 1
        if self._since_flush >= self.flush_every_messages or \
                time.monotonic() - self._t_flush >= self.flush_interval_s:
            self._cadence_flush()

    def _cadence_flush(self) -> None:
        """The flush the cadence asks for after the last message (module docstring): now, or where
        it falls among the held messages when they are written."""
        if self._held is None:
            self._flush_writer()
        else:
            self._held.append(_FLUSH)
            self._release_due = True
        self._flushed()

    def _position(self, who: str, t: float, r: Any, log_time_ns: int, p_rr: Any = None) -> None:
        """Queue a Foxglove position (:meth:`FoxgloveChannels.position`); the messages after it are held
        until its block is built (:meth:`_release`: at a flush, or at :data:`FOX_BLOCK` positions)."""
        assert self._fox is not None
        self._fox.position(who, t, r, log_time_ns, p_rr)
        if self._held is None:
            self._held = []
        for topic in self._fox.position_topics(who):  # its three messages, counted now
            self._held.append(None)
            self._count(topic)
        if self._release_due or len(self._fox) >= FOX_BLOCK:
            self._release()

    def _release(self) -> None:
        """Build the queued Foxglove positions (one vectorised block) and write every held message in
        order, flushing where a flush fell due."""
        held, self._held = self._held, None
        self._release_due = False
        if held is None:
            return
        assert self._fox is not None
        fox = iter([m for position in self._fox.take() for m in position])
        add, channels, seq = self._w.add_message, self._channels, self._seq
        try:
            for item in held:
                if item is None:
                    topic, log_time_ns, data = next(fox)
                elif item is _FLUSH:
                    self._seq = seq
                    self._flush_writer()
                    continue
                else:
                    topic, log_time_ns, data = item
                seq += 1
                add(channels[topic], log_time_ns, data, log_time_ns, seq)
        except OSError as exc:
            raise TransportError(f"MCAP write to {self.path} failed: {exc}") from None
        finally:
            self._seq = seq

    def _flush_writer(self, wait: bool = True) -> None:
        try:
            self._w.flush(wait)
        except OSError as exc:
            raise TransportError(f"MCAP flush of {self.path} failed: {exc}") from None

    def _flushed(self) -> None:
        self.n_flushes += 1
        self._since_flush = 0
        self._t_flush = time.monotonic()

    def flush(self, wait: bool = True) -> None:
        """Close the current chunk and flush the file: everything so far survives a SIGKILL.

        ``wait=False`` (a ``background`` sink): the chunk is compressed and written on the writer's
        thread, and this returns before (:meth:`ChunkedMcapWriter.flush`)."""
        if self._closed:
            return
        self._release()
        self._flush_writer(wait)
        self._flushed()

    def release(self) -> None:
        """Build the queued Foxglove positions and write the messages held behind them now (an idle
        moment's work that the next flush would otherwise do); the file is the same."""
        if not self._closed:
            self._release()

    def close(self) -> None:
        """Write the summary and footer (``finish``) and close the file.  Idempotent."""
        if self._closed:
            return
        self._release()
        if self._fox is not None:
            self._fox.finish()
        self._closed = True
        try:
            self._w.finish()
        finally:
            self._fh.close()

    # ------------------------------------------------------------ sink hooks
    def on_frame(self, rec: records.FrameRecord) -> None:
        if self.record_frames:
            self.write("/can/frames", *S.frame_message(rec))

    def on_sample(self, rec: records.SampleRecord) -> None:
        self.write("/mag/sample", *S.sample_message(rec))

    def on_reject(self, rec: records.RejectRecord) -> None:
        self.write("/mag/reject", *S.reject_message(rec))

    def on_residual(self, rec: records.ResidualRecord) -> None:
        self.write("/estimate/residual", *S.residual_message(rec))

    def on_state(self, rec: records.StateRecord) -> None:
        log_time, data = S.encoded_state_message(rec)
        self._write_raw("/estimate/state", log_time, data)
        if self._fox is not None:
            self._position("estimate", rec.t_unix_utc_s, rec.r_j2000_m, log_time, rec.P_rr_m2)

    def on_truth(self, rec: records.TruthRecord) -> None:
        log_time, msg = S.truth_message(rec)
        self.write("/truth/state", log_time, msg)
        if self._fox is not None:
            self._position("truth", rec.t_unix_utc_s, rec.r_j2000_m, log_time)

    def on_error(self, rec: records.ErrorRecord) -> None:
        self.write("/estimate/error", *S.error_message(rec))

    def on_health(self, rec: records.HealthRecord) -> None:
        self.write("/health", *S.health_message(rec))


# ------------------------------------------------------------------ reading


@dataclass
class McapReadResult:
    """Messages by topic (decoded JSON, file order), the schemas by topic, and whether the file had
    its summary (``finished``; False for a file whose writer was killed)."""

    topics: dict[str, list[dict[str, Any]]]
    log_times: dict[str, list[int]]
    schemas: dict[str, dict[str, Any]]
    finished: bool
    truncated: bool


def _read(path: str | Path, topics: set[str] | None, decode: bool = True) -> McapReadResult:
    from mcap.reader import NonSeekingReader, make_reader

    p = Path(path)
    out: dict[str, list[Any]] = {}
    times: dict[str, list[int]] = {}
    schemas: dict[str, dict[str, Any]] = {}
    finished = True
    truncated = False

    def take(schema: Any, channel: Any, message: Any) -> None:
        topic = channel.topic
        if topics is not None and topic not in topics:
            return
        is_json = channel.message_encoding == "json"
        if topics is None and not is_json:  # the Foxglove channels are read by name only
            return
        if topic not in schemas and schema is not None and schema.encoding == "jsonschema":
            schemas[topic] = json.loads(schema.data)
        out.setdefault(topic, []).append(S.decode_json(message.data) if decode and is_json else message.data)
        times.setdefault(topic, []).append(int(message.log_time))

    try:
        fh = open(p, "rb")  # noqa: SIM115
    except OSError as exc:
        raise DataError(f"cannot read MCAP file {p}: {exc}") from None
    with fh:
        summary = None
        try:
            summary = make_reader(fh).get_summary()
        except Exception:  # a torn file has no summary (the mcap reader raises several kinds)
            summary = None
        fh.seek(0)
        if summary is not None:
            try:
                for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
                    take(schema, channel, message)
                return McapReadResult(out, times, schemas, True, False)
            except Exception:  # fall back to the streaming read below
                out.clear()
                times.clear()
                fh.seek(0)
        finished = False
        try:
            for schema, channel, message in NonSeekingReader(fh).iter_messages(log_time_order=False):
                take(schema, channel, message)
        except Exception:  # the torn end of a killed writer's file
            truncated = True
    return McapReadResult(out, times, schemas, finished, truncated)


def read_mcap(path: str | Path, topics: set[str] | None = None) -> McapReadResult:
    """Read (decoded JSON) messages, schemas and the finished/truncated flags of an MCAP file.

    With ``topics=None`` only the JSON topics are read; a non-JSON topic (the Foxglove channels) named
    in ``topics`` comes back as the raw encoded messages (bytes)."""
    return _read(path, topics)


def read_topics(path: str | Path, topics: set[str] | None = None) -> dict[str, list[dict[str, Any]]]:
    """Decoded messages by topic, in file order — also for a file whose writer was killed."""
    return _read(path, topics).topics

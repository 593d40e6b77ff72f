"""A chunked MCAP writer with a cheap per-message path, byte for byte the file of ``mcap.writer.Writer``.

The ``mcap`` library's writer builds a ``Message`` dataclass and packs each field through a
``BytesIO`` per message (~3 µs each; a 48 h run writes ~230,000 messages).  :class:`ChunkedMcapWriter`
keeps the library's record classes for everything rare (header, schemas, channels, metadata,
chunks, indexes, summary) and packs a message record with one ``struct`` call into the open chunk;
a chunk's message indexes are packed whole when it closes.  With the library's defaults (ZSTD chunks,
all indexes, schemas and channels repeated in the summary, statistics, summary offsets, chunk CRCs,
no data-section CRC) and ``zstd_level=3`` the file is the one ``mcap.writer.Writer`` writes for the
same calls (``tests/test_mcap_writer.py`` compares the bytes).

``background=True`` compresses and writes closed chunks on one worker thread, in order; :meth:`flush`
and :meth:`finish` wait for it, so what they promise holds as before (``flush(wait=False)`` hands the
stream's flush to the worker too and returns).  It pays only where a core is free
for the worker (:class:`hil.io.mcap_sink.McapSink` leaves it off unless asked; ``hil serve`` asks).
"""

from __future__ import annotations

import struct
import zlib
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import IO, Any

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

__all__ = ["ChunkedMcapWriter"]

#: opcode, record length, channel id, sequence, log time, publish time (the message record's head).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_HEAD_BYTES = _MESSAGE_HEAD.size  # 31 = 9 (opcode, length) + 22
_pack_message_head = _MESSAGE_HEAD.pack
_OP_MESSAGE = int(Opcode.MESSAGE)
#: Chunks closed but not yet written that the worker may hold (bounds the memory ahead of the file).
_MAX_PENDING = 2


class _OpenChunk:
    """The records of the chunk being filled: parts to join, byte count, per-channel index, times."""

    __slots__ = ("count", "end_ns", "index", "n", "parts", "start_ns")

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.count = 0
        self.n = 0
        self.start_ns = 0
        self.end_ns = 0
        self.index: dict[int, list[int]] = {}  # channel id → [log time, offset, log time, offset, …]


class ChunkedMcapWriter:
    """The calls of ``mcap.writer.Writer`` that a recording needs: :meth:`start`, :meth:`register_schema`,
    :meth:`register_channel`, :meth:`add_metadata`, :meth:`add_message`, :meth:`flush`, :meth:`finish`.

    Parameters
    ----------
    stream: a binary stream open for writing (not closed here).
    chunk_size: a chunk closes once its uncompressed records exceed this many bytes.
    background: compress and write closed chunks on a worker thread (module docstring).
    zstd_level: the chunks' zstd compression level (the ``mcap`` library's is 3).
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = 1 << 20, background: bool = False,
                 zstd_level: int = 3) -> None:
        self._stream = stream
        self._zstd = zstandard.ZstdCompressor(level=int(zstd_level))
        self._chunk_size = int(chunk_size)
        self._rb = RecordBuilder()
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._message_counts: dict[int, int] = {}
        self._n_messages = 0
        self._start_ns = 0
        self._end_ns = 0
        self._n_chunks = 0
        self._n_metadata = 0
        self._chunk = _OpenChunk()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-chunks") if background else None
        self._pending: deque[Future[None]] = deque()

    # ----------------------------------------------------------------- records
    def start(self, profile: str = "", library: str = "") -> None:
        """The magic and the header record."""
        self._stream.write(MCAP0_MAGIC)
        Header(profile, library).write(self._rb)
        self._write_records()

    def _write_records(self) -> None:
        self._stream.write(self._rb.end())

    def _add_to_chunk(self, record: Any) -> None:
        rb = RecordBuilder()
        record.write(rb)
        data = rb.end()
        c = self._chunk
        c.parts.append(data)
        c.count += len(data)
        if c.count > self._chunk_size:
            self._close_chunk()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema (recorded in the open chunk and in the summary); returns its id (1, 2, …)."""
        sid = len(self._schemas) + 1
        schema = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._schemas[sid] = schema
        self._add_to_chunk(schema)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """A channel (recorded in the open chunk and in the summary); returns its id (1, 2, …)."""
        cid = len(self._channels) + 1
        channel = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata or {}))
        self._channels[cid] = channel
        self._add_to_chunk(channel)
        return cid

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record in the data section (outside chunks), indexed in the summary."""
        self._drain()
        offset = self._stream.tell()
        self._n_metadata += 1
        Metadata(name=name, metadata=data).write(self._rb)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._rb.count, name=name))
        self._write_records()

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """One message (``log_time``, ``publish_time`` in ns) into the open chunk (its times, counts and
        the file's statistics are taken from the chunk's index when it closes)."""
        c = self._chunk
        n = len(data)
        idx = c.index.get(channel_id)
        if idx is None:
            c.index[channel_id] = [log_time, c.count]
        else:
            idx += (log_time, c.count)
        c.parts += (_pack_message_head(_OP_MESSAGE, n + 22, channel_id, sequence, log_time, publish_time),
                    data)
        c.count += _MESSAGE_HEAD_BYTES + n
        if c.count > self._chunk_size:
            self._close_chunk()

    # ------------------------------------------------------------------ chunks
    def _close_chunk(self) -> None:
        """Hand the open chunk (if it holds a message) to the writer of chunks; start a new one."""
        c = self._chunk
        if not c.index:
            return
        counts = self._message_counts
        for cid, flat in c.index.items():  # channels in order of their first message, as the library counts
            times = flat[0::2]
            c.n += len(times)
            counts[cid] = counts.get(cid, 0) + len(times)
            lo, hi = min(times), max(times)
            if c.n == len(times):
                c.start_ns, c.end_ns = lo, hi
            else:
                c.start_ns, c.end_ns = min(c.start_ns, lo), max(c.end_ns, hi)
        if self._n_messages == 0:
            self._start_ns, self._end_ns = c.start_ns, c.end_ns
        else:
            self._start_ns, self._end_ns = min(self._start_ns, c.start_ns), max(self._end_ns, c.end_ns)
        self._n_messages += c.n
        self._n_chunks += 1
        self._chunk = _OpenChunk()
        if self._pool is None:
            self._write_chunk(c)
            return
        self._submit(self._write_chunk, c)

    def _submit(self, fn: Any, *args: Any) -> None:
        """Hand ``fn(*args)`` to the worker, in order, after the oldest pending jobs beyond
        :data:`_MAX_PENDING` are done."""
        assert self._pool is not None
        while len(self._pending) >= _MAX_PENDING:
            self._pending.popleft().result()
        self._pending.append(self._pool.submit(fn, *args))

    def _write_chunk(self, c: _OpenChunk) -> None:
        """Compress one chunk and write it and its message indexes (the library's record order)."""
        data = b"".join(c.parts)
        compressed = self._zstd.compress(data)
        rb = RecordBuilder()
        Chunk(compression="zstd", data=compressed, message_start_time=c.start_ns, message_end_time=c.end_ns,
              uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data)).write(rb)
        stream = self._stream
        chunk_start = stream.tell()
        chunk_bytes = rb.end()
        stream.write(chunk_bytes)
        index_start = chunk_start + len(chunk_bytes)
        offsets: dict[int, int] = {}
        parts = []
        pos = 0
        for cid, flat in c.index.items():
            offsets[cid] = index_start + pos
            head = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + 8 * len(flat), cid, 8 * len(flat))
            body = struct.pack(f"<{len(flat)}Q", *flat)
            parts.append(head)
            parts.append(body)
            pos += len(head) + len(body)
        stream.write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=c.start_ns, message_end_time=c.end_ns, chunk_start_offset=chunk_start,
            chunk_length=len(chunk_bytes), message_index_offsets=offsets, message_index_length=pos,
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(data)))

    def _drain(self) -> None:
        """Wait until every closed chunk is in the stream (re-raising a write error of the worker)."""
        while self._pending:
            self._pending.popleft().result()

    def flush(self, wait: bool = True) -> None:
        """Close the open chunk, wait for the chunks to be written and flush the stream.

        ``wait=False`` with ``background``: the worker flushes the stream after the chunk, and this
        returns at once (the chunk is in the file a compression later; until then a kill loses it, and
        the file ends at the chunk before, as a kill during a waiting flush leaves it)."""
        self._close_chunk()
        if wait or self._pool is None:
            self._drain()
            self._stream.flush()
            return
        self._submit(self._stream.flush)

    # ----------------------------------------------------------------- summary
    def finish(self) -> None:
        """The last chunk, data end, summary (schemas, channels, statistics, chunk indexes, attachment
        and metadata indexes, summary offsets), footer and closing magic.  Does not close the stream."""
        self._close_chunk()
        self._drain()
        if self._pool is not None:
            self._pool.shutdown()
        DataEnd(0).write(self._rb)
        self._write_records()
        stream = self._stream
        summary_start = stream.tell()
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, items: Any) -> None:
            start = sb.count
            for item in items:
                item.write(sb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=sb.count - start))

        stats = Statistics(attachment_count=0, channel_count=len(self._channels),
                           channel_message_counts=self._message_counts, chunk_count=self._n_chunks,
                           message_count=self._n_messages, metadata_count=self._n_metadata,
                           message_start_time=self._start_ns, message_end_time=self._end_ns,
                           schema_count=len(self._schemas))
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + sb.count
        for off in offsets:
            off.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start if summary else 0,
                                     summary_offset_start), crc)
        stream.write(summary)
        Footer(summary_start=summary_start if summary else 0, summary_offset_start=summary_offset_start,
               summary_crc=crc).write(self._rb)
        self._write_records()
        stream.write(MCAP0_MAGIC)

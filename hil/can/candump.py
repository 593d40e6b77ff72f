"""frames.log: CAN frames in can-utils ``candump -L`` format, written byte-for-byte deterministically.

One line per frame::

    (1580000000.000000) vcan0 101#0011223344556677

exactly as ``candump -L`` prints it (``"(%010lu.%06lu) %s %s"``: seconds zero-padded to 10
digits, microseconds to 6; 3 upper-case hex digits for an 11-bit ID, 8 for a 29-bit one; data
as upper-case hex without separators; ``\\n`` line ends, no trailing ``R``/``T`` flag).  This is
what can-utils ``canplayer -I`` and ``log2long`` parse and what ``can.LogReader`` reads (the
``.log`` suffix selects its candump reader).  python-can's own ``CanutilsLogWriter`` is not
used: it appends `` R``/`` T`` and formats the time through a float ``%f``.

The timestamp is the frame's *mission* time (the sample's POSIX UTC time tag plus the frame's
offset within the sample), so the spacing in the log is the recorded spacing.  It is written
from integer microseconds (``round(t_s * 1e6)``), so the same frames always give the same bytes.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hil.can.codec import FrameBatch, TimedFrame
from hil.errors import DataError

__all__ = ["DEFAULT_CHANNEL", "format_line", "parse_line", "write_log", "read_log", "read_log_batch",
           "to_message", "read_messages", "log_times", "truncate_log"]

DEFAULT_CHANNEL = "vcan0"


def format_line(t_s: float, arbitration_id: int, data: bytes, channel: str = DEFAULT_CHANNEL) -> str:
    """One ``candump -L`` line (with its ``\\n``) for a data frame at mission time ``t_s`` [s]."""
    us = round(t_s * 1_000_000)
    if us < 0:
        raise ValueError(f"negative timestamp {t_s!r} s cannot be written in candump format")
    sec, usec = divmod(us, 1_000_000)
    ident = f"{arbitration_id:08X}" if arbitration_id > 0x7FF else f"{arbitration_id:03X}"
    return f"({sec:010d}.{usec:06d}) {channel} {ident}#{bytes(data).hex().upper()}\n"


def parse_line(line: str) -> TimedFrame | None:
    """Parse one ``candump -L`` data-frame line; ``None`` for a blank line.

    Raises :class:`hil.errors.DataError` for a line that is not ``(SEC.USEC) IFACE ID#HEX``
    (remote frames ``ID#R`` and CAN FD ``ID##F...`` are not frames of this device).
    """
    text = line.strip()
    if not text:
        return None
    try:
        stamp, _iface, frame = text.split()[:3]
        if not (stamp.startswith("(") and stamp.endswith(")")):
            raise ValueError("timestamp not in parentheses")
        sec, _, usec = stamp[1:-1].partition(".")
        t_s = int(sec) + int(usec.ljust(6, "0")[:6]) * 1e-6 if usec else float(int(sec))
        ident, _, hexdata = frame.partition("#")
        if hexdata.startswith(("#", "R", "r")):
            raise ValueError("CAN FD and remote frames are not supported")
        data = bytes.fromhex(hexdata)
        return TimedFrame(t_s, int(ident, 16), data)
    except ValueError as exc:
        raise DataError(f"not a candump -L line: {line.rstrip()!r} ({exc})") from None


def write_log(path: str | Path | TextIO, frames: Iterable[TimedFrame | tuple[float, int, bytes]],
              channel: str = DEFAULT_CHANNEL) -> int:
    """Write frames ``(t_s, arbitration_id, data)`` to ``path`` (or an open text file); returns the count."""
    n = 0
    if isinstance(path, (str, Path)):
        with open(path, "w", encoding="ascii", newline="\n") as fh:
            return write_log(fh, frames, channel)
    for t_s, fid, data in frames:
        path.write(format_line(t_s, fid, data, channel))
        n += 1
    return n


def read_log(path: str | Path) -> Iterator[TimedFrame]:
    """Frames of a ``candump -L`` file, in file order (mission time, ID, data)."""
    with open(path, encoding="ascii") as fh:
        for lineno, line in enumerate(fh, 1):
            try:
                fr = parse_line(line)
            except DataError as exc:
                raise DataError(f"{path}:{lineno}: {exc}") from None
            if fr is not None:
                yield fr


#: ASCII byte → hex digit value, 255 for a byte that is not a hex digit.
_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i


def read_log_batch(path: str | Path) -> FrameBatch | None:
    """All frames of a ``candump -L`` file at once, as a :class:`~hil.can.codec.FrameBatch`, when
    every line has the layout :func:`format_line` writes for a standard 8-byte frame with one
    interface name and one width of the seconds field (what ``firmware-sim generate`` writes);
    None for any other file (blank lines, other IDs or lengths, a malformed line...): then
    :func:`read_log` reads it line by line, with its errors.

    The values are those of :func:`parse_line` bit for bit: the time is ``float(sec) +
    float(usec) * 1e-6`` as there, the ID and the data are the same hex digits.
    """
    raw = Path(path).read_bytes()
    if not raw.endswith(b"\n"):
        return None
    width = raw.find(b"\n") + 1
    if width < 40 or len(raw) % width:
        return None
    n = len(raw) // width
    a = np.frombuffer(raw, dtype=np.uint8).reshape(n, width)
    if not raw.isascii():  # read_log reads ASCII text only
        return None
    dot = raw.find(b".")
    close = dot + 7
    if dot < 2 or raw[close:close + 2] != b") " or raw[0:1] != b"(":
        return None
    sp = raw.find(b" ", close + 2)
    head = a[0, :sp + 1]
    # the fixed columns: "(" digits "." 6 digits ") IFACE " 3 hex "#" 16 hex "\n", one IFACE on all lines
    if width != sp + 1 + 3 + 1 + 16 + 1 or not (a[:, :1] == ord("(")).all() \
            or not (a[:, dot] == ord(".")).all() or not (a[:, close:sp + 1] == head[close:]).all() \
            or not (a[:, sp + 4] == ord("#")).all() or not (a[:, -1] == ord("\n")).all():
        return None
    sec_d = a[:, 1:dot].astype(np.int64) - ord("0")
    usec_d = a[:, dot + 1:close].astype(np.int64) - ord("0")
    if ((sec_d < 0) | (sec_d > 9)).any() or ((usec_d < 0) | (usec_d > 9)).any():
        return None
    hexes = _HEX[a[:, sp + 1:sp + 4]], _HEX[a[:, sp + 5:sp + 21]]
    if (hexes[0] == 255).any() or (hexes[1] == 255).any():
        return None
    sec = sec_d @ (10 ** np.arange(dot - 2, -1, -1, dtype=np.int64))
    usec = usec_d @ (10 ** np.arange(5, -1, -1, dtype=np.int64))
    t_s = sec.astype(np.float64) + usec.astype(np.float64) * 1e-6
    ident = hexes[0].astype(np.int64) @ np.array([256, 16, 1], dtype=np.int64)
    if (ident > 0x7FF).any():
        return None
    nib = hexes[1].reshape(n, 8, 2)
    payload = np.ascontiguousarray((nib[:, :, 0] << 4) | nib[:, :, 1])
    blob = payload.tobytes()
    data = [blob[k:k + 8] for k in range(0, 8 * n, 8)]
    eight = np.full(n, 8, dtype=np.int64)
    return FrameBatch(t_s, ident, eight, data, payload, eight.copy())


def to_message(frame: TimedFrame | tuple[float, int, bytes], channel: str | None = None) -> Any:
    """A ``can.Message`` for a frame (timestamp = mission time, DLC = data length)."""
    import can

    t_s, fid, data = frame
    return can.Message(timestamp=t_s, arbitration_id=fid, is_extended_id=fid > 0x7FF, data=data,
                       dlc=len(data), channel=channel)


def read_messages(path: str | Path) -> Iterator[tuple[float, Any]]:
    """``(t_s, can.Message)`` pairs of a log, the input form of :func:`firmware_sim.player.play`."""
    for fr in read_log(path):
        yield fr.t_s, to_message(fr)


def log_times(path: Path) -> tuple[float, float, int]:
    """First and last timestamp [s] and the number of frames of a ``candump -L`` file."""
    first = last = float("nan")
    n = 0
    with open(path, "rb") as fh:
        for line in fh:
            if not line.startswith(b"("):
                continue
            t = float(line[1:line.index(b")")])
            if n == 0:
                first = t
            last = t
            n += 1
    return first, last, n


def truncate_log(src: Path, dst: Path, duration_h: float) -> int:
    """Copy the samples of ``src`` that begin within ``duration_h`` of its first frame to ``dst``.

    A sample begins at a MAG_TIME frame (ID 0x101); the cut is before the first MAG_TIME frame later
    than the limit, so whole samples are kept.  Lines are copied byte for byte.  Returns the frames kept.
    """
    limit = None
    n = 0
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        for line in fi:
            if not line.startswith(b"("):
                continue
            t = float(line[1:line.index(b")")])
            if limit is None:
                limit = t + duration_h * 3600.0
            if t > limit and b" 101#" in line:
                break
            fo.write(line)
            n += 1
    return n

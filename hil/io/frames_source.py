"""Frame sources for the pipeline: ``(t_rx, arbitration_id, data)`` events.

Offline: a ``frames.log`` (can-utils ``candump -L``, parsed by the device's own reader
:func:`hil.can.candump.read_log`, which shares the interface definition like the codec).  The
log's timestamps are mission time, so a pipeline fed from it runs with ``rx_is_mission_time=True``.
A live CAN source (python-can bus → the same events, or :meth:`hil.pipeline.Pipeline.on_can_message`)
sits beside this one.

    >>> for t_rx, fid, data in iter_frames("rec/frames.log"):   # doctest: +SKIP
    ...     pipeline.on_frame(t_rx, fid, data)
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from hil.can.candump import read_log
from hil.errors import DataError

__all__ = ["FrameEvent", "iter_frames", "count_frames"]

#: ``(t_rx [s], arbitration_id, data)``.
FrameEvent = tuple[float, int, bytes]


def iter_frames(path: str | Path) -> Iterator[FrameEvent]:
    """Frames of a ``candump -L`` log in file order; a malformed line is a
    :class:`~hil.errors.DataError` naming the file and line."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"frames log {p} does not exist")
    for fr in read_log(p):
        yield fr.t_s, fr.arbitration_id, fr.data


def count_frames(path: str | Path) -> int:
    """Number of non-blank lines of a log (fast; for a progress bar's total)."""
    n = 0
    with open(path, "rb") as fh:
        for line in fh:
            if line.strip():
                n += 1
    return n

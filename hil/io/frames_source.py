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

from hil.can.candump import read_log, read_log_batch
from hil.can.codec import FrameBatch
from hil.errors import DataError

__all__ = ["FrameEvent", "FrameLog", "iter_frames", "count_frames"]

#: ``(t_rx [s], arbitration_id, data)``.
FrameEvent = tuple[float, int, bytes]


class FrameLog:
    """The frames of a ``candump -L`` log: iterating gives :data:`FrameEvent` tuples in file order
    (read line by line; a malformed line is a :class:`~hil.errors.DataError` naming the file and
    line, raised when the iteration reaches it); :meth:`frame_batch` gives them all at once as
    arrays when the whole file has the generator's regular layout
    (:func:`~hil.can.candump.read_log_batch`), which :meth:`hil.pipeline.Pipeline.run` uses.
    Nothing is read before either is called; a missing file is a DataError then."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def _check(self) -> None:
        if not self.path.is_file():
            raise DataError(f"frames log {self.path} does not exist")

    def __iter__(self) -> Iterator[FrameEvent]:
        self._check()
        for fr in read_log(self.path):
            yield fr.t_s, fr.arbitration_id, fr.data

    def frame_batch(self) -> FrameBatch | None:
        """All frames as one :class:`~hil.can.codec.FrameBatch`, or None when the file is not of the
        regular layout (then iterate)."""
        self._check()
        return read_log_batch(self.path)


def iter_frames(path: str | Path) -> FrameLog:
    """Frames of a ``candump -L`` log in file order (a :class:`FrameLog`); a malformed line is a
    :class:`~hil.errors.DataError` naming the file and line."""
    return FrameLog(path)


def count_frames(path: str | Path) -> int:
    """Number of non-blank lines of a log (fast; for a progress bar's total)."""
    n = 0
    with open(path, "rb") as fh:
        for line in fh:
            if line.strip():
                n += 1
    return n

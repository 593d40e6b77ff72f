"""Pipeline snapshots on disk: the JSON-safe dict of :meth:`hil.pipeline.Pipeline.snapshot`, written
atomically and read back (the resume point of a run; :mod:`hil.pipeline`, Resume)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from hil.errors import DataError, TransportError

__all__ = ["SNAPSHOT_FORMAT", "load_snapshot", "save_snapshot"]

#: ``format`` of :meth:`hil.pipeline.Pipeline.snapshot` dicts.
SNAPSHOT_FORMAT = "magnav-hil-pipeline-snapshot/2"


def save_snapshot(path: str | Path, snap: dict[str, Any]) -> None:
    """Write a :meth:`~hil.pipeline.Pipeline.snapshot` as JSON atomically (temporary file, fsync,
    rename), so a kill at any moment leaves either the previous or the new snapshot.  Floats
    round-trip exactly."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(snap, fh, allow_nan=False, separators=(",", ":"))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except (OSError, ValueError) as exc:
        raise TransportError(f"cannot write the pipeline snapshot {p}: {exc}") from None


def load_snapshot(path: str | Path) -> dict[str, Any]:
    """Read a snapshot written by :func:`save_snapshot` (:class:`~hil.errors.DataError` if unreadable)."""
    p = Path(path)
    try:
        with open(p, encoding="utf-8") as fh:
            snap = json.load(fh)
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read the pipeline snapshot {p}: {exc}") from None
    if not isinstance(snap, dict) or snap.get("format") != SNAPSHOT_FORMAT:
        raise DataError(f"{p}: not a pipeline snapshot ({SNAPSHOT_FORMAT})")
    return snap

"""Crash safety and resume of ``hil serve``: the snapshot messages in the MCAP, and the gate that skips
what a resumed run has already processed (:mod:`hil.serve`, "Crash safety and resume").

* :class:`SnapshotRecorder` writes :meth:`hil.pipeline.Pipeline.snapshot` on ``/estimate/snapshot``
  (schema :data:`SNAPSHOT_SCHEMA`) and flushes the MCAP: a checkpoint.
* :func:`last_snapshot` reads the last one back from a finished or torn MCAP.
* :func:`restore_pipeline` continues a pipeline from it; :class:`ResumeGate` then drops the frames
  of every sample at or before the snapshot's last time tag.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, DataError

__all__ = ["RESUME_GATE_MAX_PENDING", "SNAPSHOT_SCHEMA", "SNAPSHOT_SCHEMA_NAME", "SNAPSHOT_TOPIC",
           "ResumeGate", "SnapshotRecorder", "iso_utc_or_none", "last_snapshot", "restore_pipeline",
           "resumed_path"]

#: MCAP topic of the pipeline snapshots (crash-safe resume points).
SNAPSHOT_TOPIC = "/estimate/snapshot"
SNAPSHOT_SCHEMA_NAME = "magnav_hil.PipelineSnapshot"
#: Frames the resume gate holds at most while it waits for a sample to decide.
RESUME_GATE_MAX_PENDING = 10_000

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
         "required": ["sec", "nsec"], "additionalProperties": False}
#: JSON schema of ``/estimate/snapshot`` messages.
SNAPSHOT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "PipelineSnapshot",
    "description": "A resume point of hil serve: hil.pipeline.Pipeline.snapshot() after the last sample "
                   "recorded before it (filter state x, P and counters, acquisition state, last time tag and "
                   "counter). `hil serve --resume RUN.mcap` continues from the last one in the file.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "time_utc": {"type": ["string", "null"],
                     "description": "time of the filter state it holds, ISO-8601 UTC: the last processed "
                                    "time tag (the scenario epoch before the first sample)"},
        "reason": {"type": "string", "enum": ["start", "samples", "interval", "close"]},
        "samples_processed": {"type": "integer", "minimum": 0},
        "frames": {"type": "integer", "minimum": 0},
        "scenario_path": {"type": ["string", "null"]},
        "truth_path": {"type": ["string", "null"]},
        "spacecraft": {"type": "string"},
        "recording_id": {"type": ["string", "null"], "description": "Rerun recording id of the run"},
        "snapshot": {"type": "object", "description": "hil.pipeline.Pipeline.snapshot()",
                     "properties": {"format": {"type": "string"}}, "required": ["format"]},
    },
    "required": ["timestamp", "time_utc", "reason", "samples_processed", "frames", "scenario_path",
                 "truth_path", "spacecraft", "recording_id", "snapshot"],
    "additionalProperties": False,
}


def resumed_path(path: Path, suffix: str) -> Path:
    """``RUN.mcap`` → ``RUN.resumed<suffix>`` (the default outputs of ``--resume RUN.mcap``)."""
    return path.with_name(path.stem + ".resumed" + suffix)


def iso_utc_or_none(t_unix_s: float | None) -> str | None:
    """ISO-8601 UTC with milliseconds and ``Z`` of a POSIX time [s]; None for None or a non-finite time."""
    if t_unix_s is None or not math.isfinite(t_unix_s):
        return None
    ms = round(t_unix_s * 1000.0)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ms // 1000)) + f".{ms % 1000:03d}Z"


def last_snapshot(mcap_path: str | Path) -> dict[str, Any]:
    """The last ``/estimate/snapshot`` message of an MCAP (finished or left torn by a SIGKILL).

    Raises :class:`~hil.errors.ConfigError` when the file does not exist and
    :class:`~hil.errors.DataError` when it holds no snapshot.
    """
    from hil.io.mcap_sink import read_mcap

    p = Path(mcap_path)
    if not p.is_file():
        raise ConfigError(f"--resume {p}: no such MCAP file", key="resume")
    fresh = "Nothing can be resumed from it: start hil serve without --resume and replay the recording " \
            "from the start."
    if p.stat().st_size == 0:
        raise DataError(f"--resume {p}: the file holds no {SNAPSHOT_TOPIC} message: it is empty (0 bytes), "
                        f"so the run that wrote it was stopped before its first checkpoint. {fresh}")
    res = read_mcap(p, topics={SNAPSHOT_TOPIC})
    msgs = res.topics.get(SNAPSHOT_TOPIC, [])
    if not msgs:
        command = _mcap_command(p)
        state = "finished" if res.finished else "torn (its writer was killed)"
        if command == "hil serve":
            why = f"a {state} file of hil serve that was stopped before its first checkpoint"
        elif command is not None:
            why = f"a {state} file written by {command}, which records no snapshots; only hil serve's " \
                  "files can be resumed"
        else:
            why = f"a {state} MCAP without magnav-hil metadata, not written by hil serve"
        raise DataError(f"--resume {p}: the file holds no {SNAPSHOT_TOPIC} message: it is {why}. {fresh}")
    return msgs[-1]


def _mcap_command(path: Path) -> str | None:
    """The ``command`` of an MCAP's ``magnav-hil`` metadata record (also of a torn file), or None."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as fh:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Metadata) and rec.name == "magnav-hil":
                    return rec.metadata.get("command")
    except Exception:  # noqa: BLE001 - the torn end of a killed writer's file, or not an MCAP at all
        return None
    return None


class SnapshotRecorder:
    """Checkpoints into an :class:`~hil.io.mcap_sink.McapSink`: a snapshot message, then a flush.

    Registers the ``/estimate/snapshot`` topic on the sink (beside the topics of
    :mod:`hil.io.schemas`).  :meth:`checkpoint` is called by :class:`~hil.serve.service.Service` at
    sample boundaries (:mod:`hil.serve`, "Crash safety and resume").  A snapshot that is not finite
    JSON (a diverged filter) is not written (counted in :attr:`n_unwritable`); the flush happens
    anyway.
    """

    def __init__(self, mcap: Any, *, extra: dict[str, Any]) -> None:
        self.mcap = mcap
        self.extra = dict(extra)
        mcap.add_json_topic(SNAPSHOT_TOPIC, SNAPSHOT_SCHEMA_NAME, SNAPSHOT_SCHEMA)
        mcap.counts[SNAPSHOT_TOPIC] = 0
        self.n_written = 0
        self.n_unwritable = 0
        self.t_last = time.monotonic()
        self.n_messages_at_last = 0

    def messages_since(self) -> int:
        """Messages written to the MCAP since the last checkpoint."""
        return int(sum(self.mcap.counts.values())) - self.n_messages_at_last

    def checkpoint(self, pipe: Any, reason: str, wait: bool = True) -> None:
        """Write ``pipe.snapshot()`` on ``/estimate/snapshot`` and flush the MCAP (close the chunk);
        ``wait=False``: the chunk is compressed and written on the MCAP writer's thread
        (:meth:`~hil.io.mcap_sink.McapSink.flush`)."""
        from hil.io.schemas import time_ns, timestamp

        snap = pipe.snapshot()
        t = snap.get("last_t_unix_utc_s")
        if not isinstance(t, (int, float)) and snap.get("last_t_ms") is None:
            t = float(pipe.epoch.unix_utc)  # nothing processed yet: the filter's state is the epoch's
        t_f = float(t) if isinstance(t, (int, float)) and math.isfinite(t) else 0.0
        t_iso = iso_utc_or_none(t if isinstance(t, (int, float)) else None)
        msg = {"timestamp": timestamp(t_f), "time_utc": t_iso, "reason": reason,
               "samples_processed": int(pipe.counters.get("samples_processed", 0)),
               "frames": int(pipe.counters.get("frames", 0)), **self.extra, "snapshot": snap}
        try:
            json.dumps(snap, allow_nan=False)
        except (ValueError, TypeError):
            self.n_unwritable += 1
        else:
            self.mcap.write(SNAPSHOT_TOPIC, time_ns(t_f), msg)
            self.n_written += 1
        self.mcap.flush(wait)
        self.t_last = time.monotonic()
        self.n_messages_at_last = int(sum(self.mcap.counts.values()))


class ResumeGate:
    """Drops the frames of samples a resumed pipeline has already processed (:mod:`hil.serve`).

    ``last_t_ms``: the snapshot's last processed time tag [POSIX ms].  :meth:`push` takes every
    received frame (a :class:`~hil.io.can_source.RxFrame`) and returns the frames to feed to the
    pipeline now, in order: ``[]`` while frames are held or dropped; once the first sample later
    than ``last_t_ms`` completes, the frames held since the last dropped sample (that sample's own
    frames and any stray frames before it) and from then on every frame as it comes (:attr:`open`).
    A held sample that fails to decode stays held until a later sample decides: dropped with the
    next already-done sample, passed on (and rejected by the pipeline's own codec) with the first
    new one.  At most ``max_pending`` frames are held (older ones are dropped and counted).
    """

    def __init__(self, last_t_ms: int, max_pending: int = RESUME_GATE_MAX_PENDING) -> None:
        from hil.can.codec import SampleAssembler

        self.last_t_ms = int(last_t_ms)
        self.max_pending = int(max_pending)
        self._asm = SampleAssembler(timeout_s=None)
        self._pending: list[Any] = []
        self.open = False
        self.n_skipped_samples = 0
        self.n_skipped_frames = 0

    def push(self, frame: Any) -> list[Any]:
        """Take one received frame; the frames to feed to the pipeline now, in order."""
        if self.open:
            return [frame]
        from hil.can.codec import MagSample
        from hil.pipeline.validation import time_tag_ms

        self._pending.append(frame)
        if frame.is_special and frame.message is not None:
            events = self._asm.push_message(frame.message)
        else:
            events = self._asm.push(frame.arbitration_id, frame.data, frame.dlc, frame.t_rx)
        for ev in events:
            if not isinstance(ev, MagSample):
                continue
            if time_tag_ms(ev) <= self.last_t_ms:
                self.n_skipped_samples += 1
                self.n_skipped_frames += len(self._pending)
                self._pending = []
            else:
                self.open = True
                out, self._pending = self._pending, []
                return out
        if len(self._pending) > self.max_pending:
            n = len(self._pending) - self.max_pending
            self.n_skipped_frames += n
            del self._pending[:n]
        return []

    def flush(self) -> list[Any]:
        """At the end of the stream: the frames still held (a stream that ended undecided)."""
        out, self._pending = self._pending, []
        return out


def restore_pipeline(pipe: Any, snapshot_message: dict[str, Any]
                     ) -> tuple[ResumeGate | None, tuple[int, int]]:
    """Continue ``pipe`` from a :func:`last_snapshot` message; the gate for the replayed frames (None
    when the snapshot was taken before the first sample) and the skip counts of the earlier runs.

    The pipeline's counters then hold ``resumed_skip`` / ``resumed_skip_frames`` (this run's, from
    0; only with a gate) and ``resumed_skip_total`` / ``resumed_skip_frames_total`` (over the run
    and all its earlier resumes); the returned ``(samples, frames)`` are the totals before this run.
    """
    snap = snapshot_message["snapshot"]
    pipe.restore(snap)
    c = pipe.counters
    # a snapshot without the totals holds the cumulative figure under the per-run names
    skip_base = (int(c.pop("resumed_skip_total", c.get("resumed_skip", 0))),
                 int(c.pop("resumed_skip_frames_total", c.get("resumed_skip_frames", 0))))
    c.pop("resumed_skip", None)
    c.pop("resumed_skip_frames", None)
    gate = None
    if snap.get("last_t_ms") is not None:
        gate = ResumeGate(int(snap["last_t_ms"]))
        c["resumed_skip"] = c["resumed_skip_frames"] = 0
    if gate is not None or any(skip_base):
        c["resumed_skip_total"], c["resumed_skip_frames_total"] = skip_base
    return gate, skip_base

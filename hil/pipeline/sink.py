"""The listeners of the pipeline: :class:`Sink` (every hook a no-op) and :class:`RecordCollector`,
a sink keeping the records it receives in memory.

MCAP, Rerun, the truth comparison, zenoh and the progress bar are sinks (:mod:`hil.io`,
:mod:`hil.estimate`); :class:`RecordCollector` serves the commands that only look at the records
afterwards (``hil estimate``'s error summary, ``hil sweep``'s statistics) and the tests.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

from hil.pipeline import records

__all__ = ["RECORD_KINDS", "RecordCollector", "Sink"]

#: The record kinds, each named as its hook (``on_<kind>``).
RECORD_KINDS = ("frame", "sample", "reject", "residual", "state", "truth", "error", "health")


class Sink:
    """A listener of the pipeline; override what you need (all hooks are no-ops).

    A sink raising :class:`~hil.errors.TransportError` is counted (``sink_errors`` in health) and
    the pipeline goes on; any other exception is a bug and propagates.
    """

    def on_frame(self, rec: records.FrameRecord) -> None:
        """A raw frame (every frame, good or bad)."""

    def on_sample(self, rec: records.SampleRecord) -> None:
        """A sample the decoder accepted (before the pipeline's own checks)."""

    def on_reject(self, rec: records.RejectRecord) -> None:
        """A frame or sample that will not reach the filter."""

    def on_residual(self, rec: records.ResidualRecord) -> None:
        """A filter update (accepted or gated out)."""

    def on_state(self, rec: records.StateRecord) -> None:
        """The state after a sample reached the filter."""

    def on_truth(self, rec: records.TruthRecord) -> None:
        """The truth at a state's time (emitted by :class:`hil.io.truth.TruthSink`)."""

    def on_error(self, rec: records.ErrorRecord) -> None:
        """Estimate − truth (emitted by :class:`hil.io.truth.TruthSink`)."""

    def on_health(self, rec: records.HealthRecord) -> None:
        """Counters and latency."""

    def close(self) -> None:
        """End of the run: finish files."""


class RecordCollector(Sink):
    """A sink keeping the records it receives, per kind, in the order they arrive.

    The kept items are in the lists ``frames``, ``samples``, ``rejects``, ``residuals``, ``states``,
    ``truths``, ``errors`` and ``health``; ``closed`` counts the calls of :meth:`close`.  Error and
    truth records arrive only when the collector is also among the targets of a
    :class:`~hil.io.truth.TruthSink`.

    Parameters
    ----------
    kinds:
        The kinds to keep (of :data:`RECORD_KINDS`; default all); the others are ignored.
    convert:
        For some kinds, a function of the record whose result is kept instead of the record (e.g. a
        few floats of each state rather than the state with its n × n covariance, for a long run).
    """

    def __init__(self, kinds: Iterable[str] = RECORD_KINDS, *,
                 convert: Mapping[str, Callable[[Any], Any]] | None = None) -> None:
        self.kinds = frozenset(kinds)
        unknown = (self.kinds | set(convert or {})) - set(RECORD_KINDS)
        if unknown:
            raise ValueError(f"unknown record kinds {sorted(unknown)}; the kinds are {RECORD_KINDS}")
        self.convert: dict[str, Callable[[Any], Any]] = dict(convert or {})
        self.frames: list[Any] = []
        self.samples: list[Any] = []
        self.rejects: list[Any] = []
        self.residuals: list[Any] = []
        self.states: list[Any] = []
        self.truths: list[Any] = []
        self.errors: list[Any] = []
        self.health: list[Any] = []
        self.closed = 0

    def _keep(self, kind: str, into: list[Any], rec: Any) -> None:
        if kind in self.kinds:
            conv = self.convert.get(kind)
            into.append(rec if conv is None else conv(rec))

    def on_frame(self, rec: records.FrameRecord) -> None:
        self._keep("frame", self.frames, rec)

    def on_sample(self, rec: records.SampleRecord) -> None:
        self._keep("sample", self.samples, rec)

    def on_reject(self, rec: records.RejectRecord) -> None:
        self._keep("reject", self.rejects, rec)

    def on_residual(self, rec: records.ResidualRecord) -> None:
        self._keep("residual", self.residuals, rec)

    def on_state(self, rec: records.StateRecord) -> None:
        self._keep("state", self.states, rec)

    def on_truth(self, rec: records.TruthRecord) -> None:
        self._keep("truth", self.truths, rec)

    def on_error(self, rec: records.ErrorRecord) -> None:
        self._keep("error", self.errors, rec)

    def on_health(self, rec: records.HealthRecord) -> None:
        self._keep("health", self.health, rec)

    def close(self) -> None:
        self.closed += 1

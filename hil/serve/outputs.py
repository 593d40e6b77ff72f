"""The output sinks of a run, in the order the pipeline calls them: the one chain ``hil estimate`` and
``hil serve`` both write through.

::

    McapSink · RerunSink · extra sinks · TruthSink (feeds the sinks before it, and an error collector)
    · the caller's sinks after them (progress bar, status line)

The truth comparison comes after the sinks it feeds, so each of them sees a state before the truth
and the error of the same time.  The service adds its zenoh publisher once its session is up
(:meth:`hil.pipeline.Pipeline.add_sink`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hil.io.mcap_sink import McapSink
    from hil.io.rerun_sink import RerunSink
    from hil.io.truth import TruthSink, TruthTable
    from hil.pipeline import RecordCollector, Sink

__all__ = ["Outputs", "build_outputs"]


@dataclass
class Outputs:
    """The sinks of a run (:attr:`sinks`, in the pipeline's order) and those a caller asks for by
    name: the MCAP and Rerun sinks, the truth comparison and the error collector (each None when
    the run has none)."""

    sinks: list[Sink] = field(default_factory=list)
    mcap: McapSink | None = None
    rrd: RerunSink | None = None
    truth: TruthSink | None = None
    errors: RecordCollector | None = None


def build_outputs(*, mcap_path: str | Path | None = None, mcap_metadata: dict[str, str] | None = None,
                  mcap_options: Mapping[str, Any] | None = None, rrd_path: str | Path | None = None,
                  rerun_connect: str | None = None, recording_id: str | None = None,
                  extra_sinks: Iterable[Sink] = (), truth: TruthTable | str | Path | None = None,
                  collect_errors: bool = False, after: Iterable[Sink] = ()) -> Outputs:
    """The sink chain of the module docstring.

    Parameters
    ----------
    mcap_path, mcap_metadata, mcap_options:
        An MCAP output (None: none), its ``magnav-hil`` metadata record and further
        :class:`~hil.io.mcap_sink.McapSink` options (chunk size, flush cadence).
    rrd_path, rerun_connect, recording_id:
        A Rerun ``.rrd`` file and/or a viewer to stream to (both None: no Rerun sink), and the
        recording id.
    extra_sinks:
        Sinks after MCAP and Rerun that the truth comparison feeds too.
    truth:
        A :class:`~hil.io.truth.TruthTable`, or a ``truth.csv`` (read after the files are opened);
        None: no truth comparison.
    collect_errors:
        With a truth: keep its error records in a :class:`~hil.pipeline.RecordCollector`
        (:attr:`Outputs.errors`).
    after:
        Sinks at the end of the chain (not fed by the truth comparison).
    """
    out = Outputs()
    if mcap_path is not None:
        from hil.io.mcap_sink import McapSink

        out.mcap = McapSink(mcap_path, **dict(mcap_options or {}), metadata=mcap_metadata)
        out.sinks.append(out.mcap)
    if rrd_path is not None or rerun_connect is not None:
        from hil.io.rerun_sink import RerunSink

        out.rrd = RerunSink(rrd_path, connect_url=rerun_connect, recording_id=recording_id)
        out.sinks.append(out.rrd)
    out.sinks.extend(extra_sinks)
    if truth is not None:
        from hil.io.truth import TruthSink, TruthTable
        from hil.pipeline import RecordCollector

        table = truth if isinstance(truth, TruthTable) else TruthTable.from_csv(truth)
        out.truth = TruthSink(table, list(out.sinks))
        if collect_errors:
            out.errors = RecordCollector(("error",))
            out.truth.targets.append(out.errors)
        out.sinks.append(out.truth)
    out.sinks.extend(after)
    return out

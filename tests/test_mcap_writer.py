"""The MCAP writer and encoder of the recordings: the file of the ``mcap`` library's writer byte for byte,
and every JSON channel decoding to the messages the standard library's ``json`` encodes."""

from __future__ import annotations

import io
import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Collect, fake_bundle, make_samples, scenario_text, write_frames, write_truth_csv
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hil.can.layout import Status
from hil.io import schemas as S
from hil.io.frames_source import iter_frames
from hil.io.jsonable import to_jsonable
from hil.io.mcap_sink import McapSink
from hil.io.mcap_writer import ChunkedMcapWriter
from hil.io.truth import TruthSink, TruthTable
from hil.pipeline import Pipeline
from hil.scenario import parse_scenario


def _write_calls(w: Any, seed: int) -> None:
    """A recording's calls: header, schemas and channels, metadata, messages of irregular sizes and
    times (some out of order), flushes, a channel registered mid-run."""
    rnd = random.Random(seed)
    w.start(profile="", library="magnav-hil")
    a = w.register_channel("/a", "json", w.register_schema("A", "jsonschema", b'{"type":"object"}'))
    b = w.register_channel("/b", "protobuf", w.register_schema("B", "protobuf", bytes(range(40))))
    w.add_metadata("magnav-hil", {"scenario": "σ test", "frames": "/x/frames.log"})
    channels = [a, b]
    t = 10**18
    for seq in range(1, 6001):
        t += rnd.randint(-5_000, 1_000_000)
        data = rnd.randbytes(rnd.choice((0, 3, 100, 2000)))
        w.add_message(rnd.choice(channels), log_time=t, data=data, publish_time=t, sequence=seq)
        if seq % 1500 == 0:
            w.flush()
        if seq == 4000:
            channels.append(w.register_channel("/c", "json", w.register_schema("C", "jsonschema", b"{}")))
    w.finish()


@pytest.mark.parametrize("background", [False, True])
def test_writer_writes_the_mcap_librarys_file(background: bool) -> None:
    ref, got = io.BytesIO(), io.BytesIO()
    _write_calls(Writer(ref, chunk_size=1 << 15, compression=CompressionType.ZSTD), 7)
    _write_calls(ChunkedMcapWriter(got, chunk_size=1 << 15, background=background, zstd_level=3), 7)
    assert got.getvalue() == ref.getvalue()


def test_writer_at_another_zstd_level_holds_the_same_records() -> None:
    ref, got = io.BytesIO(), io.BytesIO()
    _write_calls(Writer(ref, chunk_size=1 << 15), 8)
    _write_calls(ChunkedMcapWriter(got, chunk_size=1 << 15, background=True, zstd_level=1), 8)

    def records(buf: io.BytesIO) -> tuple[Any, list[tuple[str, int, int, int, bytes]]]:
        reader = make_reader(io.BytesIO(buf.getvalue()))
        summary = reader.get_summary()
        assert summary is not None
        msgs = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in reader.iter_messages(log_time_order=False)]
        return (summary.statistics, summary.channels, summary.schemas, list(reader.iter_metadata())), msgs

    assert records(got) == records(ref)


N = 80


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A short run (with status-flagged and rejected samples) through the default :class:`McapSink`,
    and the records the sink received."""
    d = tmp_path_factory.mktemp("enc")
    status = {5: int(Status.SENSOR_FAULT), 9: int(Status.ATTITUDE_DEGRADED)}
    write_frames(d / "frames.log", make_samples(N, status=status))
    write_truth_csv(d / "truth.csv", N)
    mcap = McapSink(d / "run.mcap", flush_every_messages=150)
    col = Collect()
    truth = TruthSink(TruthTable.from_csv(d / "truth.csv"), [mcap, col])
    Pipeline(fake_bundle(), parse_scenario(scenario_text()), [mcap, col, truth],
             rx_is_mission_time=True).run(iter_frames(d / "frames.log"))
    return {"path": d / "run.mcap", "col": col}


def _plain(built: tuple[int, dict[str, Any]]) -> tuple[int, Any]:
    """A builder's message as the standard library encodes it (lists, NaN → null), decoded."""
    log_time, msg = built
    return log_time, json.loads(json.dumps(to_jsonable(msg), allow_nan=False))


def test_every_json_channel_decodes_to_the_standard_librarys_messages(recorded: dict[str, Any]) -> None:
    col = recorded["col"]
    expected: dict[str, list[tuple[int, Any]]] = {
        "/can/frames": [_plain(S.frame_message(r)) for r in col.frames],
        "/mag/sample": [_plain(S.sample_message(r)) for r in col.samples],
        "/mag/reject": [_plain(S.reject_message(r)) for r in col.rejects],
        "/estimate/residual": [_plain(S.residual_message(r)) for r in col.residuals],
        "/estimate/state": [_plain(S.state_message(r)) for r in col.states],
        "/truth/state": [_plain(S.truth_message(r)) for r in col.truths],
        "/estimate/error": [_plain(S.error_message(r)) for r in col.errors],
        "/health": [_plain(S.health_message(r)) for r in col.health],
    }
    assert set(expected) == set(S.TOPICS)
    got: dict[str, list[tuple[int, Any]]] = {}
    with open(recorded["path"], "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                got.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    for topic, msgs in expected.items():
        assert msgs, topic  # the run exercises every channel
        assert got[topic] == msgs, topic


def test_state_message_with_arrays_encodes_as_with_lists(recorded: dict[str, Any]) -> None:
    rec = recorded["col"].states[-1]
    _, with_lists = S.state_message(rec)
    _, with_arrays = S.state_message(rec, arrays=True)
    assert isinstance(with_arrays["covariance"], np.ndarray)
    assert S.encode_json(with_arrays) == S.encode_json(with_lists)
    assert json.loads(S.encode_json(with_arrays)) == json.loads(json.dumps(with_lists))


def test_summary_counts_match_the_records(recorded: dict[str, Any]) -> None:
    path: Path = recorded["path"]
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    col = recorded["col"]
    assert counts["/can/frames"] == len(col.frames) and counts["/estimate/state"] == len(col.states)
    assert summary.statistics.message_count == sum(counts.values())

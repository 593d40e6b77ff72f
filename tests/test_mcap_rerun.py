"""MCAP and Rerun outputs read back from real files: topics, counts, schemas, a killed writer, the .rrd."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import (
    EPOCH_UNIX,
    Collect,
    fake_bundle,
    make_samples,
    scenario_text,
    truth_rv,
    write_frames,
    write_truth_csv,
)
from jsonschema import Draft202012Validator

from hil.io.frames_source import iter_frames
from hil.io.mcap_sink import McapSink, read_mcap, read_topics
from hil.io.rerun_sink import ERROR_ENTITIES, TIME_SERIES_VIEWS, TIMELINE, RerunSink
from hil.io.schemas import SCHEMAS, TOPICS
from hil.io.truth import TruthSink, TruthTable
from hil.physics.orbits import to_rsw
from hil.pipeline import Pipeline
from hil.review import review_stats
from hil.scenario import parse_scenario

N = 120




@pytest.fixture(scope="module")
def run_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("run")
    samples = make_samples(N)
    write_frames(d / "frames.log", samples, "crc=@16,nan=@30,seed=1")  # 2 samples lost, 3 rejects
    write_truth_csv(d / "truth.csv", N)
    sc = parse_scenario(scenario_text())
    mcap = McapSink(d / "run.mcap", flush_every_messages=300)
    rrd = RerunSink(d / "run.rrd", recording_id="test-run", batch=50)
    col = Collect()
    truth = TruthSink(TruthTable.from_csv(d / "truth.csv"), [mcap, rrd, col])
    col_errors: list[Any] = []

    class Errs(Collect):
        def on_error(self, rec: Any) -> None:
            col_errors.append(rec)

    truth.targets.append(Errs())
    p = Pipeline(fake_bundle(), sc, [mcap, rrd, truth, col], rx_is_mission_time=True, health_every=40)
    p.run(iter_frames(d / "frames.log"))
    return {"dir": d, "pipeline": p, "col": col, "errors": col_errors, "mcap": mcap, "rrd": rrd,
            "truth": truth}


def test_mcap_holds_every_topic_with_matching_counts(run_files: dict[str, Any]) -> None:
    res = read_mcap(run_files["dir"] / "run.mcap")
    assert res.finished and not res.truncated
    col = run_files["col"]
    got = {k: len(v) for k, v in res.topics.items()}
    n_frames = sum(1 for _ in iter_frames(run_files["dir"] / "frames.log"))
    assert got == {
        "/can/frames": n_frames,
        "/mag/sample": len(col.samples),
        "/mag/reject": len(col.rejects),
        "/estimate/state": len(col.states),
        "/estimate/residual": len(col.residuals),
        "/truth/state": len(col.states),
        "/estimate/error": len(col.states),
        "/health": len(col.health),
    }
    assert got["/estimate/state"] == N - 2 and got["/mag/reject"] == 3
    assert got == {k: v for k, v in run_files["mcap"].counts.items() if not k.startswith("/foxglove/")}
    # log times are mission time: the state of sample k at epoch + 10 k s
    st = res.topics["/estimate/state"]
    assert res.log_times["/estimate/state"][0] == round(EPOCH_UNIX * 1e9)
    assert st[0]["timestamp"] == {"sec": int(EPOCH_UNIX), "nsec": 0}
    np.testing.assert_array_equal(np.array(st[-1]["r_j2000_m"]), col.states[-1].r_j2000_m)
    reasons = sorted(m["reason"] for m in res.topics["/mag/reject"])
    assert reasons == ["bad_crc", "incomplete_sample", "nan_value"]


def test_mcap_messages_validate_against_their_schemas(run_files: dict[str, Any]) -> None:
    res = read_mcap(run_files["dir"] / "run.mcap")
    assert set(res.schemas) == set(TOPICS)
    for topic in TOPICS:
        schema = res.schemas[topic]
        assert schema == SCHEMAS[topic][1]
        Draft202012Validator.check_schema(schema)
        v = Draft202012Validator(schema)
        msgs = res.topics[topic]
        for m in msgs[:5] + msgs[-5:]:
            v.validate(m)
    # a broken message is caught by the schema (the check can fail)
    bad = dict(res.topics["/estimate/error"][0], rss_km="far")
    assert not Draft202012Validator(SCHEMAS["/estimate/error"][1]).is_valid(bad)


def test_error_topic_matches_truth_difference(run_files: dict[str, Any]) -> None:
    errs = read_topics(run_files["dir"] / "run.mcap", {"/estimate/error", "/estimate/state"})
    col = run_files["col"]
    for m, s in zip(errs["/estimate/error"], col.states, strict=True):
        r_true, v_true = truth_rv(np.array([s.t_s]))
        dr = s.r_j2000_m - r_true[0]
        assert m["rss_km"] == pytest.approx(np.linalg.norm(dr) / 1000.0, rel=1e-9, abs=1e-9)
        comp = np.array([m["radial_km"], m["along_km"], m["cross_km"]])
        # truth.csv rounds positions to 0.1 mm: components agree to that (1e-7 km)
        np.testing.assert_allclose(comp, to_rsw(dr, r_true[0], v_true[0]) / 1000.0, rtol=0, atol=1e-7)
        # radial = projection on r̂ of the truth
        assert m["radial_km"] == pytest.approx(dr @ r_true[0] / np.linalg.norm(r_true[0]) / 1000.0, abs=1e-9)
        sig3 = np.array([m["sigma3_radial_km"], m["sigma3_along_km"], m["sigma3_cross_km"]])
        # the 3σ of the three RSW axes hold the same total variance as P_rr
        assert np.sum((sig3 / 3.0) ** 2) == pytest.approx(np.trace(s.P_rr_m2) / 1e6, rel=1e-9)
    assert run_files["truth"].n_missing == 0


SIGKILL_CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from conftest import fake_bundle, scenario_text
    from hil.io.frames_source import iter_frames
    from hil.io.mcap_sink import McapSink
    from hil.pipeline import Pipeline
    from hil.scenario import parse_scenario
    sink = McapSink({out!r}, flush_every_messages=10**9, flush_interval_s=1e9)
    p = Pipeline(fake_bundle(), parse_scenario(scenario_text()), [sink], rx_is_mission_time=True)
    frames = list(iter_frames({log!r}))
    for k, (t, fid, data) in enumerate(frames):
        p.on_frame(t, fid, data)
        if k == 249 or k == 449:
            sink.flush()
            if k == 449:
                print(" ".join(f"{{t}}={{n}}" for t, n in sink.counts.items()), flush=True)
    time.sleep(600)
""")


def test_killed_writer_leaves_a_file_readable_up_to_the_last_flush(tmp_path: Path) -> None:
    write_frames(tmp_path / "frames.log", make_samples(N))
    out = tmp_path / "killed.mcap"
    code = SIGKILL_CHILD.format(tests=str(Path(__file__).parent), out=str(out),
                                log=str(tmp_path / "frames.log"))
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    with subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, env=env) as proc:
        try:
            assert proc.stdout is not None and proc.stderr is not None
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
            counts = {k: int(v) for k, v in (item.split("=") for item in line.split())}
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    res = read_mcap(out)
    assert not res.finished  # no summary: the fallback reader was used
    got = {k: len(v) for k, v in res.topics.items()}
    # frames 450..599 were processed after the last flush only if the child continued: it did (the
    # loop ran to the end before sleeping), but their messages sit in an unfinished chunk and are lost
    assert got["/can/frames"] == counts["/can/frames"] == 450
    for topic in ("/mag/sample", "/estimate/state", "/estimate/residual"):
        assert got[topic] == counts[topic] == 90
    assert [m["index"] for m in res.topics["/can/frames"]] == list(range(450))
    st = review_stats(out, (0.0, 1.0))  # hil review reads it too
    assert st["finished"] is False and st["n_updates"] == 90


def test_rrd_holds_the_error_tracks_and_a_blueprint(run_files: dict[str, Any]) -> None:
    import rerun as rr

    reader = rr.chunk.RrdReader(str(run_files["dir"] / "run.rrd"))
    rows: dict[str, int] = {}
    firsts: dict[str, Any] = {}
    for ch in reader.stream():
        if ch.is_static:  # styles and the Earth
            continue
        rb = ch.to_record_batch()
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
        if TIMELINE in rb.schema.names and ch.entity_path not in firsts:
            firsts[ch.entity_path] = rb
    n_states = len(run_files["col"].states)
    for ent in ERROR_ENTITIES:
        assert rows.get("/" + ent) == n_states, (ent, rows)
    assert rows["/orbit/estimate"] == rows["/orbit/truth"] == n_states
    assert rows["/state/sigma_pos_km"] == n_states
    assert rows["/residual/innovation/0"] == rows["/residual/nis"] == n_states  # all accepted here
    # values: the RSS track equals the error records
    rb = firsts["/error/rss_km"]
    vals = [v[0] for v in rb.column("Scalars:scalars").to_pylist()]
    assert vals[0] == pytest.approx(run_files["errors"][0].rss_km)
    assert reader.blueprints(), "the .rrd carries the default blueprint"
    ranges = []
    for ch in reader.stream(store=reader.blueprints()[0]):
        rb = ch.to_record_batch()
        if "VisibleTimeRanges:ranges" in rb.schema.names:
            ranges += [r for row in rb.column("VisibleTimeRanges:ranges").to_pylist() for r in row]
    assert ranges and all(r["timeline"] == TIMELINE for r in ranges)
    # every time-series view, and the two trajectories of each of the 3D, ground-track and map views
    assert len(ranges) == len(TIME_SERIES_VIEWS) + 3 * 2

"""``hil serve`` stopped and killed mid-run, resumed, and with zenoh peers coming and going
(docs/guide/service.md).

* SIGTERM mid-run: a finished MCAP (summary present, ``make_reader`` works) and a readable ``.rrd``.
* SIGKILL mid-run: the MCAP is readable up to its last flushed chunk, which ends with a snapshot taken
  after the last sample it holds; ``hil serve --resume RUN.mcap`` with the recording replayed again
  from the start skips the samples already processed (``resumed_skip``, not rejects) and continues to
  the *same* final estimate as an uninterrupted run — bit for bit; old and new file together hold
  every state exactly once.
* Zenoh: with no peer at all, and with a ``hil watch`` that appears and disappears mid-run, the
  service keeps estimating and recording: every sample processed, estimates equal to ``hil estimate``.
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import (
    FAST,
    N_FRAMES,
    N_SAMPLES,
    PY,
    Bus,
    Procs,
    free_port,
    make_recording,
    play,
    play_cmd,
    serve_cmd,
    start_serve,
    states_equal,
    wait_exit,
    wait_for,
)

from hil.errors import DataError
from hil.io.mcap_sink import read_mcap

#: Processes and networks end to end: not in ``pytest -m "not slow"`` (docs/guide/testing.md).
pytestmark = pytest.mark.slow

#: ~450 frames/s: a 451-sample replay lasts about 5 s, long enough to act in the middle of it.
SLOW = 1000.0
SNAP_EVERY = 50


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_recording(tmp_path_factory.mktemp("resume"))


@pytest.fixture(scope="module")
def offline(rec: Path, tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    from hil.estimate import estimate

    out = tmp_path_factory.mktemp("offline") / "off.mcap"
    estimate(rec, mcap_path=out, rrd_path=None)
    return read_mcap(out).topics["/estimate/state"]


def _snapshots(mcap: Path) -> list[dict[str, Any]]:
    if not mcap.exists():
        return []
    return read_mcap(mcap, topics={"/estimate/snapshot"}).topics.get("/estimate/snapshot", [])


def _snapshot_after(mcap: Path, n: int) -> bool:
    """A snapshot taken after at least ``n`` samples is in the readable part of the file."""
    return any(s["samples_processed"] >= n for s in _snapshots(mcap))


def _in_write_order(mcap: Path) -> list[tuple[str, dict[str, Any], int]]:
    """(topic, decoded message, log time) of every message, in the order they were written."""
    import json

    from mcap.reader import NonSeekingReader

    out = []
    with open(mcap, "rb") as fh:
        for _schema, channel, message in NonSeekingReader(fh).iter_messages(log_time_order=False):
            if channel.message_encoding != "json":  # the Foxglove channels are protobuf
                continue
            out.append((channel.topic, json.loads(message.data), int(message.log_time)))
    return out


def _health_matches_states(mcap: Path, carried: int) -> int:
    """Every /health record's samples_processed = the samples carried over from the snapshot resumed
    from + the states recorded before it in this file; returns the number of /health records."""
    n_states = n_health = 0
    for topic, msg, _t in _in_write_order(mcap):
        if topic == "/estimate/state":
            n_states += 1
        elif topic == "/health":
            n_health += 1
            assert msg["counters"]["samples_processed"] == carried + n_states, (msg["event"], n_states)
    return n_health


def _head(frames: Path, n_samples: int, out: Path) -> Path:
    """The first ``n_samples`` samples (5 frames each) of a frames.log."""
    lines = frames.read_text().splitlines(keepends=True)
    out.write_text("".join(lines[:5 * n_samples]))
    return out


def _resume_cmd(bus: Bus, d: Path, name: str, resume: Path, mcap: Path) -> list[str]:
    return [PY, "-m", "hil.cli", "serve", "--can-config", str(bus.ini(d / f"{name}.ini")), "--resume",
            str(resume), "--mcap", str(mcap), "--no-zenoh", "--idle-exit", "1.5"]


@pytest.fixture(scope="module")
def reference(rec: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """An uninterrupted run; a `hil watch` connects 1 s into the replay and leaves 1.5 s later."""
    d = tmp_path_factory.mktemp("reference")
    pr = Procs(d)
    try:
        bus = Bus.private()
        ep = f"tcp/127.0.0.1:{free_port()}"
        mcap = d / "run.mcap"
        serve = start_serve(pr, "serve", serve_cmd(rec, bus, d, mcap, "--idle-exit", "2", zenoh=ep))
        player = pr.start("play", play_cmd(rec / "frames.log", bus, SLOW), env=bus.player_env())
        time.sleep(1.0)
        watch = pr.start("watch", [PY, "-m", "hil.cli", "watch", "--connect", ep, "--timeout", "1.5",
                                   "--interval", "0"])
        assert wait_exit(watch, 30.0) == 0, pr.text("watch")
        watch_gone_mid_run = player.poll() is None
        assert wait_exit(player) == 0, pr.text("play")
        assert wait_exit(serve) == 0, pr.text("serve")
        yield {"mcap": mcap, "watch_out": pr.text("watch", "out"), "watch_gone_mid_run": watch_gone_mid_run,
               "states": read_mcap(mcap).topics["/estimate/state"]}
    finally:
        pr.close()


def test_a_peer_appearing_and_disappearing_does_not_disturb(reference: dict[str, Any],
                                                            offline: list[dict[str, Any]]) -> None:
    assert reference["watch_gone_mid_run"]  # it left while frames were still coming
    lines = reference["watch_out"].splitlines()
    assert any("serve-e2e-600km" in ln and "sigma_pos" in ln for ln in lines), lines[:5]  # it saw states
    res = read_mcap(reference["mcap"])
    c = res.topics["/health"][-1]["counters"]
    assert c["frames"] == N_FRAMES and c["samples_processed"] == N_SAMPLES and c["rejects_total"] == 0
    states_equal(reference["states"], offline)  # estimates unaffected, bit for bit


def _serve_until_snapshots(rec: Path, tmp_path: Path, procs: Procs, mcap: Path,
                           intervals: int) -> tuple[Bus, Any, Any]:
    """A service with snapshots and zenoh on (nobody connected), a slow player feeding it; returns
    once the MCAP holds a snapshot after ``intervals`` snapshot intervals, mid-run."""
    bus = Bus.private()
    serve = start_serve(procs, "serve", serve_cmd(rec, bus, tmp_path, mcap, "--snapshot-every",
                                                  str(SNAP_EVERY), zenoh=f"tcp/127.0.0.1:{free_port()}"))
    player = procs.start("play", play_cmd(rec / "frames.log", bus, SLOW), env=bus.player_env())
    wait_for(lambda: _snapshot_after(mcap, intervals * SNAP_EVERY), 30.0, f"{intervals} snapshot intervals",
             poll_s=0.1)
    return bus, serve, player


def test_sigterm_mid_run_leaves_a_finished_mcap_and_rrd(rec: Path, tmp_path: Path, procs: Procs) -> None:
    from mcap.reader import make_reader

    mcap = tmp_path / "run.mcap"
    bus, serve, player = _serve_until_snapshots(rec, tmp_path, procs, mcap, 2)
    serve.send_signal(signal.SIGTERM)
    assert player.poll() is None  # mid-run: the front end is still sending
    assert wait_exit(serve, 30.0) == 0, procs.text("serve")
    with open(mcap, "rb") as fh:
        assert make_reader(fh).get_summary() is not None
    res = read_mcap(mcap)
    assert res.finished and not res.truncated
    n = len(res.topics["/estimate/state"])
    assert 2 * SNAP_EVERY <= n < N_SAMPLES
    last = res.topics["/estimate/snapshot"][-1]
    assert last["reason"] == "close" and last["samples_processed"] == n
    assert res.topics["/health"][-1]["event"] == "close"
    assert "stopped: signal SIGTERM" in procs.text("serve", "out")
    import rerun as rr

    rows = sum(ch.num_rows for ch in rr.chunk.RrdReader(str(mcap.with_suffix(".rrd"))).stream()
               if ch.entity_path == "/error/rss_km" and not ch.is_static)
    assert rows == n  # the .rrd got everything up to the stop


def test_sigkill_then_resume_reaches_the_same_final_estimate(rec: Path, tmp_path: Path, procs: Procs,
                                                             reference: dict[str, Any]) -> None:
    from mcap.reader import make_reader

    mcap = tmp_path / "run.mcap"
    bus, serve, player = _serve_until_snapshots(rec, tmp_path, procs, mcap, 3)
    serve.send_signal(signal.SIGKILL)
    assert wait_exit(serve, 10.0) == -signal.SIGKILL
    assert player.poll() is None  # killed mid-run
    player.kill()
    # the torn file: no summary, but every completed chunk readable, ending with a snapshot
    with open(mcap, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 - the mcap reader raises several kinds on a torn file
            summary = None
    assert summary is None
    old = read_mcap(mcap)
    assert not old.finished
    snap = old.topics["/estimate/snapshot"][-1]
    k = snap["samples_processed"]
    assert 3 * SNAP_EVERY <= k < N_SAMPLES
    assert len(old.topics["/estimate/state"]) == k  # the readable part ends exactly at the snapshot
    ref = reference["states"]
    states_equal(old.topics["/estimate/state"], ref[:k])
    # resume: the scenario and the truth come from the snapshot; the recording is replayed from the start
    bus2 = Bus.private()
    cmd = [PY, "-m", "hil.cli", "serve", "--can-config", str(bus2.ini(tmp_path / "can2.ini")), "--resume",
           str(mcap), "--no-zenoh", "--idle-exit", "2"]
    serve2 = start_serve(procs, "resume", cmd)
    play(rec / "frames.log", bus2, FAST)
    assert wait_exit(serve2) == 0, procs.text("resume")
    new_path = tmp_path / "run.resumed.mcap"
    assert (tmp_path / "run.resumed.rrd").stat().st_size > 0
    new = read_mcap(new_path)
    assert new.finished
    h = new.topics["/health"][-1]
    c = h["counters"]
    assert c["resumed_skip"] == k and c["resumed_skip_frames"] == 5 * k  # skipped silently ...
    assert c["resumed_skip_total"] == k and c["resumed_skip_frames_total"] == 5 * k  # the first resume
    assert h["rejects"] == {} and c["rejects_total"] == 0  # ... not as faults
    assert c["samples_processed"] == N_SAMPLES  # carried over: k before the kill + the rest now
    assert c["frames"] == N_FRAMES  # frames fed to the pipeline: k·5 before, the rest after the gate
    # no sample lost, none repeated: old + new = the uninterrupted run, bit for bit
    states_equal(old.topics["/estimate/state"] + new.topics["/estimate/state"], ref)
    assert new.topics["/estimate/state"][-1] == ref[-1]
    assert len(new.topics["/estimate/error"]) == N_SAMPLES - k  # the truth came from the snapshot
    assert "resume gate open" in procs.text("resume")


#: Samples of the three runs of the resume chain: A processes the first 100 and finishes; B resumes A
#: with a replay of the first 60 (all already processed: it only skips); C resumes B with the first 200.
CHAIN_A, CHAIN_B, CHAIN_C = 100, 60, 200


@pytest.fixture(scope="module")
def chain(rec: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    d = tmp_path_factory.mktemp("chain")
    pr = Procs(d)
    try:
        frames = rec / "frames.log"
        a, b, c = d / "a.mcap", d / "b.mcap", d / "c.mcap"
        bus = Bus.private()
        cmd = serve_cmd(rec, bus, d, a, "--snapshot-every", "1000", "--idle-exit", "1.5", truth=False)
        serve = start_serve(pr, "a", cmd)
        play(_head(frames, CHAIN_A, d / "a.log"), bus, FAST)
        assert wait_exit(serve) == 0, pr.text("a")
        for name, resume, out, n in (("b", a, b, CHAIN_B), ("c", b, c, CHAIN_C)):
            bus = Bus.private()
            serve = start_serve(pr, name, _resume_cmd(bus, d, name, resume, out))
            play(_head(frames, n, d / f"{name}.log"), bus, FAST)
            assert wait_exit(serve) == 0, pr.text(name)
        yield {"a": read_mcap(a), "b": read_mcap(b), "c": read_mcap(c), "paths": (a, b, c),
               "c_out": pr.text("c", "out"), "b_err": pr.text("b"), "c_err": pr.text("c")}
    finally:
        pr.close()


def test_first_checkpoints_come_at_the_start_and_after_the_first_sample(chain: dict[str, Any]) -> None:
    snaps = chain["a"].topics["/estimate/snapshot"]
    assert snaps[0]["reason"] == "start" and snaps[0]["samples_processed"] == 0
    assert snaps[0]["time_utc"] == "2000-01-01T12:00:00.000Z"  # nothing processed: the epoch's state
    assert snaps[1]["reason"] == "samples" and snaps[1]["samples_processed"] == 1
    assert snaps[1]["time_utc"] == chain["a"].topics["/estimate/state"][0]["time_utc"]
    assert snaps[-1]["reason"] == "close" and snaps[-1]["samples_processed"] == CHAIN_A


def test_a_snapshot_taken_while_skipping_carries_its_real_time(chain: dict[str, Any]) -> None:
    a_last = chain["a"].topics["/estimate/snapshot"][-1]
    a_log_t = chain["a"].log_times["/estimate/snapshot"][-1]
    b = chain["b"]
    assert "/estimate/state" not in b.topics  # B only skipped
    assert b.topics["/health"][-1]["counters"]["resumed_skip"] == CHAIN_B
    for snap, log_t in zip(b.topics["/estimate/snapshot"], b.log_times["/estimate/snapshot"], strict=True):
        assert snap["time_utc"] == a_last["time_utc"] is not None
        assert log_t == a_log_t > 0
        assert snap["snapshot"]["last_t_unix_utc_s"] == a_last["snapshot"]["last_t_unix_utc_s"]
        assert snap["samples_processed"] == CHAIN_A
    assert len(b.topics["/estimate/snapshot"]) >= 2  # its start and its close, both while skipping
    assert f"from its snapshot at {a_last['time_utc']}" in chain["c_err"]  # what the next resume says


def test_skip_counts_are_per_run_with_the_cumulative_figure_named(chain: dict[str, Any],
                                                                  offline: list[dict[str, Any]]) -> None:
    c = chain["c"]
    h = c.topics["/health"][-1]["counters"]
    assert h["resumed_skip"] == CHAIN_A and h["resumed_skip_frames"] == 5 * CHAIN_A  # this run's skips
    assert h["resumed_skip_total"] == CHAIN_A + CHAIN_B  # and over every resume of the run
    assert h["resumed_skip_frames_total"] == 5 * (CHAIN_A + CHAIN_B)
    assert h["samples_processed"] == CHAIN_C and h["rejects_total"] == 0
    out = chain["c_out"]
    n, m = CHAIN_A + CHAIN_B, 5 * (CHAIN_A + CHAIN_B)
    assert (f"skipped (resumed)      {CHAIN_A} samples, {5 * CHAIN_A} frames already processed "
            f"(cumulative over all resumes: {n} samples, {m} frames)") in out
    # the chain lost and repeated nothing: A + C = the offline run's first 200 states, bit for bit
    states_equal(chain["a"].topics["/estimate/state"] + c.topics["/estimate/state"], offline[:CHAIN_C])


def test_health_counts_match_the_recorded_states(chain: dict[str, Any]) -> None:
    a, b, c = chain["paths"]
    assert _health_matches_states(a, 0) >= 1
    assert _health_matches_states(b, CHAIN_A) >= 1
    assert _health_matches_states(c, CHAIN_A) >= 1


def test_a_kill_before_the_first_sample_leaves_a_resumable_file(rec: Path, tmp_path: Path, procs: Procs,
                                                                 offline: list[dict[str, Any]]) -> None:
    bus = Bus.private()
    mcap = tmp_path / "run.mcap"
    serve = start_serve(procs, "serve", serve_cmd(rec, bus, tmp_path, mcap))
    serve.send_signal(signal.SIGKILL)  # ready, but not a single frame yet
    assert wait_exit(serve, 10.0) == -signal.SIGKILL
    snaps = _snapshots(mcap)
    assert [s["reason"] for s in snaps] == ["start"] and snaps[0]["samples_processed"] == 0
    bus2 = Bus.private()
    serve2 = start_serve(procs, "resume", _resume_cmd(bus2, tmp_path, "can2", mcap, tmp_path / "new.mcap"))
    play(rec / "frames.log", bus2, FAST)
    assert wait_exit(serve2) == 0, procs.text("resume")
    new = read_mcap(tmp_path / "new.mcap")
    c = new.topics["/health"][-1]["counters"]
    assert c["samples_processed"] == N_SAMPLES and c.get("resumed_skip", 0) == 0
    states_equal(new.topics["/estimate/state"], offline)  # the same run as an uninterrupted one


# ------------------------------------------------------------------------------ pieces, in-process


def test_resume_gate_skips_done_samples_and_keeps_the_rest(rec: Path) -> None:
    import can

    from hil.can.candump import read_log
    from hil.io.can_source import RxFrame
    from hil.serve import ResumeGate

    frames = [RxFrame(f.t_s, f.arbitration_id, f.data, len(f.data), False)
              for f in read_log(rec / "frames.log")]
    last_ms = round(frames[5 * 9].t_rx * 1000.0)  # samples 0..9 are done (their first frame's time = the tag)
    junk_done = RxFrame(frames[12].t_rx, 0x7FF, bytes(8), 8, False)
    junk_new = RxFrame(frames[49].t_rx, 0x7FF, bytes(8), 8, False)
    err = RxFrame(frames[49].t_rx, 0x101, b"", 0, True,
                  message=can.Message(arbitration_id=0x101, is_error_frame=True, is_extended_id=False))
    stream = frames[:12] + [junk_done] + frames[12:50] + [junk_new, err] + frames[50:60]
    gate = ResumeGate(last_ms)
    out: list[Any] = []
    for i, f in enumerate(stream):
        got = gate.push(f)
        out += got
        if i < 50 + 1 + 2 + 4:
            assert got == [] and not gate.open  # held or dropped until sample 10 completes
    assert gate.open and gate.n_skipped_samples == 10 and gate.n_skipped_frames == 51
    assert out == [junk_new, err] + frames[50:60]  # stray frames after the last done sample are kept
    assert gate.push(frames[0]) == [frames[0]]  # open: everything passes (the pipeline judges it)


def test_resume_of_a_file_without_snapshots_is_an_error(tmp_path: Path, rec: Path) -> None:
    from hil.estimate import estimate
    from hil.serve import last_snapshot, resumed_path

    estimate(rec, mcap_path=tmp_path / "est.mcap", rrd_path=None)
    with pytest.raises(DataError, match="no /estimate/snapshot") as exc:
        last_snapshot(tmp_path / "est.mcap")
    assert "written by hil estimate, which records no snapshots" in str(exc.value)
    assert "start hil serve without --resume" in str(exc.value)
    assert resumed_path(Path("a/run.mcap"), ".mcap") == Path("a/run.resumed.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")  # what a kill before the first flush used to leave
    with pytest.raises(DataError, match="no /estimate/snapshot") as exc:
        last_snapshot(tmp_path / "empty.mcap")
    assert "empty (0 bytes)" in str(exc.value) and "stopped before its first checkpoint" in str(exc.value)
    assert "was it written by hil serve" not in str(exc.value)
    for name, what in (("est.mcap", "written by hil estimate"), ("empty.mcap", "empty (0 bytes)")):
        cp = subprocess.run([PY, "-m", "hil.cli", "serve", "--resume", str(tmp_path / name), "--no-zenoh"],
                            capture_output=True, text=True, timeout=60, check=False)
        assert cp.returncode == 1 and "no /estimate/snapshot" in cp.stderr and what in cp.stderr
        assert "start hil serve without --resume" in cp.stderr


def test_resume_with_another_scenario_is_a_config_error(reference: dict[str, Any], tmp_path: Path, rec: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    other = tmp_path / "other.toml"
    text = (rec / "scenario.toml").read_text()
    other.write_text(text.replace('name = "serve-e2e-600km"', 'name = "other"'))
    assert main(["serve", "--resume", str(reference["mcap"]), "--scenario", str(other), "--no-zenoh",
                 "--interface", "virtual", "--mcap", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert "'serve-e2e-600km'" in err and "'other'" in err
    assert not (tmp_path / "x.mcap").exists()  # nothing opened

"""``hil serve`` end to end, as users run it: three processes on a real cross-process bus.

front end (``firmware-sim play`` subprocess) ──udp_multicast, private group and port──▶ service
(``hil serve`` subprocess) ──zenoh, loopback peer on a free port──▶ subscriber (a third process,
:data:`SUBSCRIBER`), and the service's MCAP and .rrd read back afterwards.  The estimates must equal
``hil estimate`` on the same recording exactly (docs/design.md, layer rule 4: one pipeline, live and offline).

The helpers here (:class:`Procs`, :func:`make_recording`, :func:`start_serve`, ...) are shared with
tests/test_serve_faults.py and tests/test_serve_resume.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import (
    FAST,
    N_FRAMES,
    N_SAMPLES,
    PY,
    READY_TIMEOUT_S,
    SCENARIO,
    Bus,
    Procs,
    free_port,
    make_recording,
    play,
    serve_cmd,
    start_serve,
    states_equal,
    wait_exit,
    wait_for,
)

from hil.cli import main
from hil.io.mcap_sink import read_mcap

#: Processes and networks end to end: not in ``pytest -m "not slow"`` (docs/guide/testing.md).
pytestmark = pytest.mark.slow

#: The subscriber process: records every state (seq, time tag, r, v) it gets over zenoh; writes
#: ``<out>.ready`` once the estimator's liveliness token is seen; once it has ``n`` states (or at
#: SIGTERM) it asks the queryable for the latest state and writes ``<out>`` (JSON).
SUBSCRIBER = r"""
import json, signal, sys, threading, time
from hil.io.zenoh_io import ZenohWatcher, zenoh_config
endpoint, spacecraft, out, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
got, health = [], []
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
def on_state(rec):
    pub = rec["pub"]
    got.append({"seq": pub["seq"], "time_utc": rec["time_utc"], "r": rec["r_j2000_m"],
                "v": rec["v_j2000_m_s"], "lat_ms": (pub["rx_unix_s"] - pub["t_unix_s"]) * 1e3})
    if len(got) >= n:
        stop.set()
w = ZenohWatcher(zenoh_config(listen=[], connect=[endpoint], role="watch"), spacecraft,
                 on_state=on_state, on_health=health.append)
if not w.wait_alive(60.0):
    sys.exit("subscriber: no estimator alive")
time.sleep(0.3)  # let the subscription's declaration reach the service
open(out + ".ready", "w").close()
stop.wait(120.0)
latest = w.get_latest("state")
w.close()
res = {"states": got, "n_health": len(health), "latest_seq": None if latest is None else latest["pub"]["seq"]}
json.dump(res, open(out, "w"))
"""


# ------------------------------------------------------------------------------ shared helpers


























# ------------------------------------------------------------------------------ the run


@pytest.fixture(scope="module")
def e2e(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    d = tmp_path_factory.mktemp("e2e")
    rec = make_recording(d)
    pr = Procs(d)
    try:
        bus = Bus.private()
        ep = f"tcp/127.0.0.1:{free_port()}"
        mcap = d / "serve" / "run.mcap"
        serve = start_serve(pr, "serve", serve_cmd(rec, bus, d, mcap, "--idle-exit", "2", zenoh=ep))
        sub_out = d / "sub.json"
        sub = pr.start("sub", [PY, "-c", SUBSCRIBER, ep, "serve-e2e-600km", str(sub_out), str(N_SAMPLES)])
        wait_for(lambda: Path(str(sub_out) + ".ready").exists() or sub.poll() is not None, 60.0,
                 "the subscriber")
        assert sub.poll() is None, pr.text("sub")
        t0 = time.monotonic()
        play(rec / "frames.log", bus, FAST)
        t_play = time.monotonic() - t0
        assert wait_exit(sub, 30.0) == 0, pr.text("sub")  # it has every state (or the assert below says)
        assert wait_exit(serve) == 0, pr.text("serve")
        yield {"dir": d, "rec": rec, "mcap": mcap, "rrd": mcap.with_suffix(".rrd"),
               "sub": json.loads(sub_out.read_text()), "stderr": pr.text("serve"),
               "stdout": pr.text("serve", "out"), "t_play": t_play}
    finally:
        pr.close()


def test_every_sample_processed_and_every_state_reaches_the_subscriber(e2e: dict[str, Any]) -> None:
    res = read_mcap(e2e["mcap"])
    health = res.topics["/health"][-1]
    assert health["event"] == "close"
    c = health["counters"]
    assert c["frames"] == N_FRAMES and c["samples_processed"] == N_SAMPLES
    assert health["rejects"] == {} and c["rejects_total"] == 0
    # the receive queue's counters: nothing dropped; the last frame found the queue empty behind it
    assert c["rx_dropped"] == 0 and c["rx_backlog"] == 0 and c["rx_backlog_max"] >= 0
    sub = e2e["sub"]
    assert [s["seq"] for s in sub["states"]] == list(range(N_SAMPLES))  # every state, in order, once
    assert sub["latest_seq"] == N_SAMPLES - 1  # the queryable answered with the latest state
    mstates = res.topics["/estimate/state"]
    for s, m in zip(sub["states"], mstates, strict=True):  # zenoh carries the MCAP's numbers exactly
        assert s["time_utc"] == m["time_utc"] and s["r"] == m["r_j2000_m"] and s["v"] == m["v_j2000_m_s"]
    lat = sorted(s["lat_ms"] for s in sub["states"])
    print(f"\nmedian put -> subscriber {lat[len(lat) // 2]:.2f} ms")  # a figure: depends on the load
    assert lat[0] >= -1.0  # same host clock: received after published
    assert "ready" in e2e["stderr"] and "stopped: idle" in e2e["stdout"]
    assert health["latency_total_ms"]["n"] == N_SAMPLES and health["latency_total_ms"]["p50"] >= 0.0


def test_mcap_holds_every_topic_with_matching_counts(e2e: dict[str, Any]) -> None:
    from mcap.reader import make_reader

    with open(e2e["mcap"], "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None  # finished properly (idle exit → close)
    res = read_mcap(e2e["mcap"])
    n = {k: len(v) for k, v in res.topics.items()}
    for topic in ("/mag/sample", "/estimate/state", "/estimate/residual", "/truth/state", "/estimate/error"):
        assert n[topic] == N_SAMPLES, topic
    assert n["/can/frames"] == N_FRAMES
    assert "/mag/reject" not in n
    assert n["/health"] >= 1 and n["/estimate/snapshot"] >= 1
    assert res.schemas["/estimate/snapshot"]["title"] == "PipelineSnapshot"
    assert set(res.schemas) >= set(n)  # every channel has its JSON schema
    snap = res.topics["/estimate/snapshot"][-1]
    assert snap["reason"] == "close" and snap["samples_processed"] == N_SAMPLES
    assert snap["snapshot"]["last_t_unix_utc_s"] == res.topics["/mag/sample"][-1]["t_unix_utc_s"]
    ids = [f["id"] for f in res.topics["/can/frames"]]
    assert ids == [0x101, 0x102, 0x103, 0x104, 0x105] * N_SAMPLES


def test_rrd_holds_the_error_tracks(e2e: dict[str, Any]) -> None:
    import rerun as rr

    from hil.io.rerun_sink import ERROR_ENTITIES

    rows: dict[str, int] = {}
    for ch in rr.chunk.RrdReader(str(e2e["rrd"])).stream():
        if not ch.is_static:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    for ent in ERROR_ENTITIES:
        assert rows.get("/" + ent) == N_SAMPLES, (ent, rows)
    assert rows["/orbit/estimate"] == rows["/orbit/truth"] == N_SAMPLES


def test_live_estimates_equal_hil_estimate_offline(e2e: dict[str, Any], tmp_path: Path) -> None:
    from hil.estimate import estimate

    off = estimate(e2e["rec"], mcap_path=tmp_path / "off.mcap", rrd_path=None)
    assert off.summary["counters"]["samples_processed"] == N_SAMPLES
    live = read_mcap(e2e["mcap"]).topics
    offline = read_mcap(tmp_path / "off.mcap").topics
    states_equal(live["/estimate/state"], offline["/estimate/state"])  # bit-identical, every sample
    for topic in ("/estimate/residual", "/estimate/error", "/mag/sample", "/truth/state"):
        assert live[topic] == offline[topic], topic
    # and the filter did its job on the way: from ~52 km to a few km within 1.5 h
    err = [e["rss_km"] for e in live["/estimate/error"]]
    assert err[0] > 30.0 and err[-1] < 15.0
    assert off.final_error is not None
    np.testing.assert_array_equal(live["/estimate/error"][-1]["rss_km"], off.final_error["rss_km"])


def test_estimate_on_the_service_mcap_is_bit_identical_and_smooths(
        e2e: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.review import review_stats

    out = tmp_path / "re"
    # the scenario comes from the recording's metadata; the truth from its /truth/state
    assert main(["estimate", str(e2e["mcap"]), "--smooth", "--quiet", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    stem = Path(e2e["mcap"]).stem + ".estimate"
    assert summary["mcap"] == str(out / f"{stem}.mcap") and summary["rrd"] == str(out / f"{stem}.rrd")
    live = read_mcap(e2e["mcap"]).topics
    again = read_mcap(out / f"{stem}.mcap").topics
    states_equal(live["/estimate/state"], again["/estimate/state"])  # bit-identical, every sample
    for topic in ("/estimate/residual", "/estimate/error", "/mag/sample", "/truth/state"):
        assert live[topic] == again[topic], topic
    # the smoother's track: a state at every epoch of the filter (here the first sample is at the
    # filter's initial epoch), an error against the truth at each
    smooth = again["/smooth/state"]
    assert [m["t_s"] for m in smooth] == [m["t_s"] for m in live["/estimate/state"]]
    assert len(again["/smooth/error"]) == N_SAMPLES
    last, filt = smooth[-1], live["/estimate/state"][-1]
    assert last["r_j2000_m"] == filt["r_j2000_m"]  # at the end, smoothed = filtered
    np.testing.assert_array_equal(np.array(last["covariance"]), np.array(filt["covariance"]))
    st = review_stats(out / f"{stem}.mcap", (0.0, 2.0))
    assert st["smooth_rss_mean_km"] is not None and st["smooth_rss_mean_km"] < st["rss_mean_km"]
    assert main(["review", str(out / f"{stem}.mcap"), "--window-h", "0", "2"]) == 0
    assert "smoother RSS mean/max" in capsys.readouterr().out
    import rerun as rr

    rows: dict[str, int] = {}
    for ch in rr.chunk.RrdReader(str(out / f"{stem}.rrd")).stream():
        if not ch.is_static:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    assert rows["/smooth/rss_km"] == len(again["/smooth/error"]) == rows["/error/radial/smoothed_km"]


def test_replay_was_fast_and_lossless(e2e: dict[str, Any]) -> None:
    # ~2,000 frames/s: 2,255 frames in about 1.1 s (bounded generously for a loaded machine)
    assert e2e["t_play"] < 15.0


# ------------------------------------------------------------------------------ command-line errors


def test_bad_command_lines_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--scenario", str(tmp_path / "none.toml"), "--no-zenoh"]) == 2
    assert "scenario" in capsys.readouterr().err
    (tmp_path / "sc.toml").write_text(SCENARIO.replace("[filter]", "[filter]\ndynamic = 'E'"))
    assert main(["serve", "--scenario", str(tmp_path / "sc.toml"), "--no-zenoh", "--interface", "virtual",
                 "--mcap", str(tmp_path / "x.mcap")]) == 2
    assert "filter.dynamic" in capsys.readouterr().err
    assert main(["serve", "--snapshot-every", "0"]) == 2
    assert main(["serve", "--idle-exit", "-1"]) == 2
    assert main(["serve", "--interface", "nonsense", "--no-zenoh"]) == 2
    assert "allowed" in capsys.readouterr().err
    assert main(["serve", "--resume", str(tmp_path / "missing.mcap")]) == 2


def test_serve_flags_used_by_docker_compose_exist() -> None:
    from hil.cli import build_parser

    args = build_parser().parse_args(["serve", "--interface", "socketcan", "--channel", "vcan0", "--scenario",
                                      "F", "--truth", "T", "--mcap", "/out/run.mcap", "--rrd", "/out/run.rrd",
                                      "--zenoh-config", "/etc/hil/zenoh.json5"])
    assert args.interface == "socketcan" and args.zenoh_config == "/etc/hil/zenoh.json5"
    # the dest names hil.io.can_source / hil.io.zenoh_io read
    for dest in ("interface", "channel", "bitrate", "can_config", "can_filter", "zenoh_listen",
                 "zenoh_connect", "zenoh_config"):
        assert hasattr(args, dest), dest


# ------------------------------------------------------------------------------ hil demo


def test_demo_on_a_short_replay(e2e: dict[str, Any], tmp_path: Path) -> None:
    from hil.demo import demo, summary_lines

    res = demo(e2e["rec"], out_dir=tmp_path / "demo", duration_h=0.5, quiet=True)
    assert res.ok, res.problems
    n = 151  # the samples that begin in the first half hour (0 … 1800 s at 12 s)
    assert res.samples_expected == n and res.frames_sent == 5 * n
    assert res.health["counters"]["samples_processed"] == n and res.states_over_zenoh == n
    assert res.zenoh_seq_gaps == 0 and res.interface == "udp_multicast" and res.port is not None
    assert res.review["rss_mean_km"] > 0 and res.final_error is not None
    text = "\n".join(summary_lines(res))
    assert str(res.mcap_path) in text and str(res.rrd_path) in text and "lost 0" in text
    assert read_mcap(res.mcap_path).finished and res.rrd_path.stat().st_size > 0
    # the demo replayed its own cut of the log, byte for byte the head of the original
    cut = (tmp_path / "demo" / "frames.log").read_bytes()
    assert (e2e["rec"] / "frames.log").read_bytes().startswith(cut) and cut.count(b"\n") == 5 * n


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit() and int(p.name) != os.getpid():
            try:
                if text.encode() in (p / "cmdline").read_bytes():
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def test_demo_ctrl_c_stops_every_child_and_finishes_the_files(e2e: dict[str, Any], tmp_path: Path) -> None:
    import signal

    out = tmp_path / "demo-int"
    # slow replay (100x: 2,255 frames in ~54 s) so the interrupt lands in the middle of it
    p = subprocess.Popen([PY, "-m", "hil.cli", "demo", "--recording", str(e2e["rec"]), "--out", str(out),
                          "--speed", "100", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: (out / "play.log").exists() or p.poll() is not None, READY_TIMEOUT_S, "the replay")
        time.sleep(1.0)
        assert len(_processes_mentioning(str(out))) >= 2  # the service and the front end run
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert _processes_mentioning(str(out)) == []  # no child left behind
    res = read_mcap(out / "run.mcap")
    assert res.finished and 0 < len(res.topics["/estimate/state"]) < N_SAMPLES

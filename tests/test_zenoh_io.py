"""The zenoh adapter against real zenoh sessions (peer mode, explicit loopback endpoints, multicast
scouting off, free ports), publisher and subscriber in different processes where it matters.

Every session, subprocess and thread is started by the test and closed after; loops are bounded.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from hil.errors import ConfigError, TransportError
from hil.io.jsonable import to_jsonable
from hil.io.zenoh_io import (
    PAYLOAD_SCHEMA,
    ZenohSink,
    ZenohWatcher,
    decode_payload,
    encode_record,
    payload_schema,
    zenoh_config,
)
from hil.pipeline import StateRecord

ROOT = Path(__file__).resolve().parents[1]
SC = "testsat"
T0_UNIX = 946_728_000.0  # 2000-01-01T12:00:00Z


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_state(i: int, n: int = 11) -> StateRecord:
    """A pipeline state record with a plausible 600 km orbit and an n×n covariance."""
    rng = np.random.default_rng(i)
    a = rng.normal(size=(n, n))
    P = a @ a.T + n * np.eye(n)
    r = np.array([6_978_137.0, 1000.0 * i, 0.0])
    v = np.array([0.0, 7_557.0, 1.0])
    x = np.concatenate([r, v, [0.04], np.zeros(n - 7)])
    return StateRecord(
        t_unix_utc_s=T0_UNIX + 12.0 * i, t_s=12.0 * i, epoch_utc="2000-01-01T12:00:00Z", counter=i % 256,
        x=x, P=P, labels=tuple(f"x{k}" for k in range(n)), r_j2000_m=r, v_j2000_m_s=v, bstar_m2_kg=0.04,
        bias_nT=np.zeros(0), P_rr_m2=P[:3, :3], P_vv_m2_s2=P[3:6, 3:6],
        sigma_pos_m=float(np.sqrt(np.trace(P[:3, :3]))), acquisition=i < 10, n_updates=i, n_rejected=0)


#: A watcher in another process: prints READY once it sees the estimator alive, then one JSON line
#: per state (seq, publish and receive times, time tag), then the latest state's seq from a query.
WATCHER = r"""
import json, sys, threading, time
from hil.io.zenoh_io import ZenohWatcher, zenoh_config
endpoint, sc, n_expect, timeout_s = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
lock = threading.Lock(); got = [0]; done = threading.Event()
def on_state(rec):
    with lock:
        print(json.dumps({"seq": rec["pub"]["seq"], "t_pub": rec["pub"]["t_unix_s"],
                          "t_rx": rec["pub"]["rx_unix_s"], "time_utc": rec.get("time_utc")}), flush=True)
        got[0] += 1
        if got[0] >= n_expect:
            done.set()
w = ZenohWatcher(zenoh_config(connect=[endpoint], role="watch"), sc, on_state=on_state)
if not w.wait_alive(timeout_s):
    print("NOT_ALIVE", flush=True); sys.exit(3)
with lock:
    print("READY", flush=True)
done.wait(timeout_s)
latest = w.get_latest("state", timeout_s=5.0)
with lock:
    print("LATEST " + json.dumps(None if latest is None else latest["pub"]["seq"]), flush=True)
w.close()
"""

#: A publisher in another process: a sink with N states, READY, then waits for stdin to close.
PUBLISHER = r"""
import sys
sys.path.insert(0, sys.argv[4])
from test_zenoh_io import make_state
from hil.io.zenoh_io import ZenohSink, zenoh_config
endpoint, sc, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
sink = ZenohSink(zenoh_config(listen=[endpoint]), sc)
for i in range(n):
    sink.on_state(make_state(i))
print("READY", flush=True)
sys.stdin.read()
sink.close()
"""


def _spawn(code: str, *args: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-c", code, *args], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def _readline(proc: subprocess.Popen[str], timeout_s: float) -> str:
    """One stdout line of ``proc`` within ``timeout_s`` (a reader thread keeps it bounded)."""
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(proc.stdout.readline() if proc.stdout else ""),
                         daemon=True)
    t.start()
    t.join(timeout_s)
    if not out:
        proc.kill()
        raise AssertionError(f"no line from subprocess within {timeout_s} s")
    return out[0].strip()


def _finish(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=10)


def _wait(cond: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def sink(endpoint: str) -> Iterator[ZenohSink]:
    s = ZenohSink(zenoh_config(listen=[endpoint]), SC)
    yield s
    s.close()


# ------------------------------------------------------------------ cross-process publish/subscribe


def test_every_state_reaches_a_watcher_in_another_process_in_order(sink: ZenohSink, endpoint: str) -> None:
    n = 200
    proc = _spawn(WATCHER, endpoint, SC, str(n), "20")
    try:
        assert _readline(proc, 15) == "READY"
        assert _wait(lambda: sink.has_subscribers("state"), 10), "subscriber never matched"
        states = [make_state(i) for i in range(n)]
        for st in states:
            sink.on_state(st)
            time.sleep(0.001)  # a paced stream, as in service (and a fair latency measurement)
        out, err = proc.communicate(timeout=30)
    finally:
        _finish(proc)
    assert proc.returncode == 0, err
    lines = out.strip().splitlines()
    recs = [json.loads(line) for line in lines if line.startswith("{")]
    assert [r["seq"] for r in recs] == list(range(n)), "lost, duplicated or reordered states"
    expect_utc = [f"2000-01-01T{12 + 12 * i // 3600:02d}:{12 * i // 60 % 60:02d}:{12 * i % 60:02d}.000Z"
                  for i in range(n)]
    assert [r["time_utc"] for r in recs] == expect_utc
    assert lines[-1] == f"LATEST {n - 1}", "the queryable did not answer the latest state"
    assert sink.n_published["state"] == n and sink.n_errors["state"] == 0
    lat_ms = np.array([(r["t_rx"] - r["t_pub"]) * 1e3 for r in recs])
    assert (lat_ms > -1.0).all()  # same host clock; receive after publish
    print(f"\nzenoh publish -> subscriber (other process), {n} states of "
          f"{len(encode_record(states[0], kind='state', spacecraft=SC, seq=0))} B: "
          f"median {np.median(lat_ms):.3f} ms, p99 {np.percentile(lat_ms, 99):.3f} ms, "
          f"max {lat_ms.max():.3f} ms")  # a figure: it depends on the load of the machine


def test_a_background_sink_publishes_every_record_in_order(endpoint: str) -> None:
    """``background=True`` (the service's sink): states and health from the publisher thread, in the
    order they came, none lost; close() puts what still waits first.  The states come at 1,000 a
    second, about what a saturated CAN bus gives (1,600 samples/s at most): zenoh drops what a burst
    faster than the link drains leaves over (CongestionControl.DROP, by design)."""
    n = 150
    bg = ZenohSink(zenoh_config(listen=[endpoint]), SC, background=True)
    proc = _spawn(WATCHER, endpoint, SC, str(n), "20")
    try:
        assert _readline(proc, 15) == "READY"
        assert _wait(lambda: bg.has_subscribers("state"), 10), "subscriber never matched"
        for i in range(n):
            bg.on_state(make_state(i))
            if i % 50 == 0:
                bg.on_health({"i": i})
            time.sleep(1e-3)
        bg.close()  # at once: what waits goes out before the session closes
        out, err = proc.communicate(timeout=30)
    finally:
        bg.close()
        _finish(proc)
    assert proc.returncode == 0, err
    recs = [json.loads(line) for line in out.strip().splitlines() if line.startswith("{")]
    assert [r["seq"] for r in recs] == list(range(n)), "lost, duplicated or reordered states"
    assert bg.n_published["state"] == n and bg.n_published["health"] == 3
    assert bg.stats()["n_dropped"] == {"state": 0, "residual": 0, "health": 0}
    bg.on_state(make_state(0))  # after close: ignored, as without the thread
    assert bg.n_published["state"] == n


def test_a_full_background_queue_drops_and_leaves_a_seq_gap() -> None:
    bg = ZenohSink(zenoh_config(listen=[]), SC, background=True, background_max=1)
    try:
        gate = threading.Event()
        real_put = bg._put

        def slow_put(kind: str, record: Any, seq: int) -> None:
            gate.wait(10)
            real_put(kind, record, seq)

        bg._put = slow_put  # type: ignore[method-assign]
        for i in range(5):
            bg.on_state(make_state(i))
        gate.set()
    finally:
        bg.close()
    # one record in the thread's put, at most one waiting: the others were dropped, seq consumed
    assert bg.n_dropped["state"] >= 3
    assert bg.n_published["state"] + bg.n_dropped["state"] == 5


def test_health_arrives_in_order_with_the_states(sink: ZenohSink, endpoint: str) -> None:
    """A watcher of states and health sees each health record right after the state it counts: its
    samples_processed equals the states received before it (the pipeline emits a health record
    after the state of the same sample; zenoh keeps order only within one priority and one
    subscriber)."""
    n_states, every = 3000, 10
    lock = threading.Lock()
    got: list[tuple[int, int]] = []  # (samples_processed of a health record, states received before it)
    n = [0]

    def on_state(_rec: dict[str, Any]) -> None:
        with lock:
            n[0] += 1

    def on_health(rec: dict[str, Any]) -> None:
        with lock:
            got.append((rec["counters"]["samples_processed"], n[0]))

    with ZenohWatcher(zenoh_config(connect=[endpoint], role="watch"), SC, on_state=on_state,
                      on_health=on_health) as w:
        assert w.wait_alive(10)
        wait = time.monotonic() + 10.0
        while not (sink.has_subscribers("state") and sink.has_subscribers("health")):
            assert time.monotonic() < wait, "the watcher's subscription never reached the sink"
            time.sleep(0.05)
        for i in range(1, n_states + 1):  # bursts of ten, up to 5,000 states a second: they batch up
            sink.on_state({"t_unix_utc_s": float(i)})
            if i % every == 0:
                sink.on_health({"t_unix_utc_s": float(i), "counters": {"samples_processed": i}})
                time.sleep(2e-3)  # unpaced, thousands of puts back to back can outrun the link (DROP)
        wait = time.monotonic() + 20.0
        while len(got) < n_states // every and time.monotonic() < wait:
            time.sleep(0.05)
    assert n[0] == n_states and len(got) == n_states // every
    assert [k for k, _ in got] == list(range(every, n_states + 1, every))
    assert [seen for _, seen in got] == [k for k, _ in got]  # no health record behind a later state


def test_queryable_answers_the_latest_of_each_kind(sink: ZenohSink, endpoint: str) -> None:
    with ZenohWatcher(zenoh_config(connect=[endpoint], role="watch"), SC) as w:
        assert w.wait_alive(10)
        assert w.get_latest("state", timeout_s=1.0) is None  # nothing published yet: no reply
        for i in range(5):
            sink.on_state(make_state(i))
        sink.on_health({"event": "periodic", "counters": {"rejects_total": 3}})
        latest = w.get_latest("state", timeout_s=5.0)
        assert latest is not None
        assert latest["pub"]["seq"] == 4 and latest["counter"] == 4
        assert latest["r_j2000_m"] == [6_978_137.0, 4000.0, 0.0]
        health = w.get_latest("health", timeout_s=5.0)
        assert health is not None and health["counters"]["rejects_total"] == 3
        # one query for all kinds (hil/<sc>/*/latest) through the raw session
        kinds = sorted(str(r.ok.key_expr) for r in w.session.get(f"hil/{SC}/*/latest", timeout=5.0)
                       if r.ok is not None)
        assert kinds == [f"hil/{SC}/health/latest", f"hil/{SC}/state/latest"]


def test_liveliness_token_appears_and_disappears_on_close(endpoint: str) -> None:
    events: list[tuple[str, str]] = []
    with ZenohWatcher(zenoh_config(connect=[endpoint], role="watch"), "*",
                      on_alive=lambda n: events.append(("alive", n)),
                      on_gone=lambda n: events.append(("gone", n))) as w:
        assert not w.alive
        s = ZenohSink(zenoh_config(listen=[endpoint]), SC)
        try:
            assert w.wait_alive(15, SC), "token never seen (the watcher retries connecting ~1 s apart)"
            assert w.alive_now(2.0) == {SC}
        finally:
            s.close()
        assert w.wait_gone(5, SC)
        assert events == [("alive", SC), ("gone", SC)]
        assert w.alive_now(1.0) == set()


def test_liveliness_disappears_when_the_publisher_process_is_sigkilled(endpoint: str) -> None:
    proc = _spawn(PUBLISHER, endpoint, SC, "3", str(ROOT / "tests"))
    try:
        assert _readline(proc, 15) == "READY"
        with ZenohWatcher(zenoh_config(connect=[endpoint], role="watch"), SC) as w:
            assert w.wait_alive(15, SC)
            latest = w.get_latest("state", timeout_s=5.0)
            assert latest is not None and latest["pub"]["seq"] == 2
            t_kill = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            assert w.wait_gone(10, SC), "liveliness token outlived a SIGKILLed publisher"
            dt = time.monotonic() - t_kill
            print(f"\nliveliness DELETE after SIGKILL: {1e3 * dt:.1f} ms")
            assert w.get_latest("state", timeout_s=0.5) is None
    finally:
        _finish(proc)


# ------------------------------------------------------------------ never stall, never raise


def _all_publishers_drop(sink: ZenohSink) -> bool:
    """Every publisher drops rather than blocks when a peer is slow (what keeps a put from stalling;
    the put times themselves are printed, not asserted: they depend on the load of the machine)."""
    pubs = list(sink._pubs.values())
    return bool(pubs) and all(p.congestion_control == zenoh.CongestionControl.DROP for p in pubs)


def test_publishing_with_no_peer_neither_raises_nor_blocks(sink: ZenohSink) -> None:
    worst = 0.0
    t0 = time.monotonic()
    for i in range(1000):
        a = time.monotonic()
        sink.on_state(make_state(i))
        sink.on_residual({"nis": float("nan"), "accepted": False})
        worst = max(worst, time.monotonic() - a)
    elapsed = time.monotonic() - t0
    print(f"\n1000 puts with no peer: {elapsed:.3f} s, worst put {1e3 * worst:.1f} ms")
    assert sink.n_published["state"] == 1000 and sink.n_errors == {"state": 0, "residual": 0, "health": 0}
    assert _all_publishers_drop(sink)
    assert not sink.has_subscribers("state")
    latest = sink.latest("residual")
    assert latest is not None and latest["nis"] is None  # NaN travels as null
    sink.close()
    sink.on_state(make_state(0))  # after close: ignored, no exception
    assert sink.n_published["state"] == 1000


def test_a_stalled_subscriber_does_not_stall_the_publisher(sink: ZenohSink, endpoint: str) -> None:
    """Congestion control DROP: a SIGSTOPped watcher (full TCP buffers) costs the estimator nothing.
    With BLOCK the same loop stalls for seconds per put once ~10 MB are queued."""
    proc = _spawn(WATCHER, endpoint, SC, "1000000", "30")
    try:
        assert _readline(proc, 15) == "READY"
        assert _wait(lambda: sink.has_subscribers("state"), 10)
        os.kill(proc.pid, signal.SIGSTOP)
        big = {"P": np.random.default_rng(0).random((60, 60))}  # ~70 kB JSON
        worst, t0 = 0.0, time.monotonic()
        for _ in range(600):  # ~40 MB, more than the loopback socket buffers hold
            a = time.monotonic()
            sink.on_state(big)
            worst = max(worst, time.monotonic() - a)
        elapsed = time.monotonic() - t0
        print(f"\n600 puts to a stopped subscriber: {elapsed:.2f} s, worst put {1e3 * worst:.1f} ms")
        assert sink.n_errors["state"] == 0 and sink.n_published["state"] == 600
        assert _all_publishers_drop(sink)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
        _finish(proc)


def test_peer_that_appears_and_disappears_mid_run(sink: ZenohSink, endpoint: str) -> None:
    stop = threading.Event()
    worst = [0.0]

    def publish() -> None:
        i = 0
        while not stop.is_set() and i < 20_000:
            a = time.monotonic()
            sink.on_state(make_state(i))
            worst[0] = max(worst[0], time.monotonic() - a)
            i += 1
            time.sleep(0.002)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        seqs: list[list[int]] = []
        for _peer in range(2):
            proc = _spawn(WATCHER, endpoint, SC, "30", "20")
            try:
                got: list[int] = []
                while len(got) < 30:  # states may come before READY: the stream is running
                    line = _readline(proc, 15)
                    if line.startswith("{"):
                        got.append(json.loads(line)["seq"])
                    else:
                        assert line == "READY", line
                os.kill(proc.pid, signal.SIGKILL)  # the peer disappears without a goodbye
            finally:
                _finish(proc)
            # in order and never twice; the publishers drop under congestion (CongestionControl.DROP, the
            # test above), so a loaded machine may lose a few while a peer's session is set up
            assert all(b > a for a, b in zip(got, got[1:], strict=False)), "states out of order"
            assert got[-1] - got[0] + 1 <= 2 * len(got), "most states lost"
            seqs.append(got)
            time.sleep(0.2)  # publishing goes on with nobody there
    finally:
        stop.set()
        th.join(10)
    assert seqs[1][0] > seqs[0][-1], "the second peer must receive later states"
    assert sink.n_errors["state"] == 0
    print(f"\nworst put with peers coming and going: {1e3 * worst[0]:.1f} ms")


# ------------------------------------------------------------------ payload


def test_payload_is_the_mcap_state_message_plus_pub_envelope() -> None:
    st = make_state(7)
    rec = decode_payload(encode_record(st, kind="state", spacecraft=SC, seq=7, t_pub_unix_s=1.5))
    assert rec["pub"] == {"kind": "state", "spacecraft": SC, "seq": 7, "t_unix_s": 1.5,
                          "schema": PAYLOAD_SCHEMA}
    assert rec["time_utc"] == "2000-01-01T12:01:24.000Z" and rec["n"] == 11
    assert len(rec["covariance"]) == 121 and rec["covariance"][0] == pytest.approx(float(st.P[0, 0]))
    assert rec["sigma_pos_m"] == pytest.approx(st.sigma_pos_m)
    schema = payload_schema("state")
    assert set(rec) == set(schema["properties"])
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(rec, schema)


def test_payload_values_are_the_standard_library_encoding() -> None:
    """orjson payloads: the same JSON values, key order and NaN → null as ``json.dumps`` of
    :func:`record_to_dict`'s object (the encoding before orjson)."""
    from hil.io.zenoh_io import record_to_dict

    st = make_state(3, n=33)
    P = np.array(st.P)
    P[0, 1] = np.nan
    P.setflags(write=False)
    nan_state = dataclasses.replace(st, P=P, sigma_pos_m=float("nan"), bstar_m2_kg=float("inf"))
    cases: list[tuple[str, Any]] = [("state", st), ("state", nan_state),
                                    ("health", {"a": np.float64(np.nan), "b": [1, 2]})]
    for kind, rec in cases:
        body = to_jsonable(record_to_dict(kind, rec))
        got = decode_payload(encode_record(rec, kind=kind, spacecraft=SC, seq=5, t_pub_unix_s=2.5))
        want = json.loads(json.dumps({**body, "pub": got["pub"]}, allow_nan=False))
        assert json.dumps(got) == json.dumps(want)


def test_state_payload_shares_the_mcap_encoding_byte_for_byte() -> None:
    """A state's payload is the MCAP message's bytes with ``"pub"`` appended: the bytes of encoding
    the body with ``"pub"`` as its last key, for a fresh record and for one the MCAP side encoded."""
    from hil.io import schemas

    for st in (make_state(4, n=33), make_state(5)):
        pub = {"kind": "state", "spacecraft": "sc-σ", "seq": 9, "t_unix_s": 3.25, "schema": PAYLOAD_SCHEMA}
        body = schemas.state_message(st, arrays=True)[1]
        want = schemas.encode_json({**body, "pub": pub})
        fresh = encode_record(st, kind="state", spacecraft="sc-σ", seq=9, t_pub_unix_s=3.25)
        assert fresh == want
        t_ns, mcap_bytes = schemas.encoded_state_message(st)
        assert mcap_bytes == schemas.encode_json(body) and t_ns == schemas.state_message(st)[0]
        assert schemas.encoded_state_message(st)[1] is mcap_bytes  # kept: encoded once
        assert encode_record(st, kind="state", spacecraft="sc-σ", seq=9, t_pub_unix_s=3.25) == want


def test_residual_and_health_records_match_their_schemas() -> None:
    import dataclasses

    from hil.estimation.ukf import UpdateResult
    from hil.pipeline import HealthRecord, ResidualRecord

    jsonschema = pytest.importorskip("jsonschema")
    res = UpdateResult(t_s=12.0, accepted=False, reason="nis_gate", nis=41.0, threshold=10.8, dof=1,
                       innovation=np.array([250.0]), y_pred=np.array([40_000.0]), S=np.array([[400.0]]),
                       S_nominal=np.array([[400.0]]), nis_nominal=41.0, K=None, repairs=(),
                       sigma_points="redrawn")
    rr = ResidualRecord(t_unix_utc_s=T0_UNIX + 12.0, t_s=12.0, counter=1, measured=np.array([40_250.0]),
                        result=res, predict_repairs=(), acquisition=True, underweight_p=0.0,
                        innovation_scale=1.0)
    lat = {"n": 0, "mean": float("nan"), "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    hr = HealthRecord(t_unix_utc_s=T0_UNIX, event="periodic", counters={"frames": 5, "rejects_total": 0},
                      rejects={}, gate_rejects={"nis_gate": 1}, repairs={}, flagged={}, acquisition=True,
                      transitions=(), latency_ms=lat, latency_total_ms=lat, sink_errors=0, wall_elapsed_s=1.0)
    for kind, rec in (("residual", rr), ("health", hr)):
        out = decode_payload(encode_record(rec, kind=kind, spacecraft=SC, seq=0))
        jsonschema.validate(out, payload_schema(kind))
        assert out["pub"]["kind"] == kind
    assert decode_payload(encode_record(hr, kind="health", spacecraft=SC, seq=0))["latency_ms"]["p50"] is None
    nan_state = dataclasses.replace(make_state(1), sigma_pos_m=float("nan"))
    assert decode_payload(encode_record(nan_state, kind="state", spacecraft=SC, seq=0))["sigma_pos_m"] is None


def test_to_jsonable_rules() -> None:
    import datetime as dt
    import enum

    class K(enum.Enum):
        A = "a"

    obj = {"a": np.array([1.0, np.nan, np.inf]), "b": np.float32(2.5), "c": np.int64(3), "d": K.A,
           "e": dt.datetime(2000, 1, 1, 12, tzinfo=dt.UTC), "f": b"\x01\xff", "g": (1, float("-inf")),
           "h": np.arange(4).reshape(2, 2)}
    out = to_jsonable(obj)
    assert out == {"a": [1.0, None, None], "b": 2.5, "c": 3, "d": "a", "e": "2000-01-01T12:00:00Z",
                   "f": "01ff", "g": [1, None], "h": [[0, 1], [2, 3]]}
    json.dumps(out, allow_nan=False)


# ------------------------------------------------------------------ configuration


def test_embedded_default_is_loopback_peer_without_multicast() -> None:
    cfg = zenoh_config()
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    w = zenoh_config(role="watch")
    assert json.loads(w.get_json("listen/endpoints")) == []
    assert json.loads(w.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    flag = zenoh_config(listen=["tcp/127.0.0.1:9"])
    assert json.loads(flag.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9"]


def test_config_file_keeps_defaults_it_does_not_set(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{\n  // only a QoS tweak\n  transport: { unicast: { max_links: 2 } },\n}\n')
    cfg = zenoh_config(config_file=f)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("transport/unicast/max_links")) == 2
    g = tmp_path / "g.json5"
    g.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } }, '
                 'listen: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    cfg = zenoh_config(config_file=g)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is True  # the file says so
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    cfg = zenoh_config(listen=["tcp/127.0.0.1:7998"], config_file=g)  # the flag wins
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7998"]


def test_config_file_errors_are_config_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{\n  mode: "peer",\n  scouting: { multicast: { enabled: false, bogus_key: 1 } },\n}\n')
    with pytest.raises(ConfigError, match=r"bad\.json5.*'bogus_key'.*line 3") as ei:
        zenoh_config(config_file=bad)
    assert ei.value.key == "bogus_key"
    top = tmp_path / "top.json5"
    top.write_text('{ lisen: { endpoints: [] } }')
    with pytest.raises(ConfigError, match="'lisen'"):
        zenoh_config(config_file=top)
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "peer", ')
    with pytest.raises(ConfigError, match="broken.json5"):
        zenoh_config(config_file=broken)
    with pytest.raises(ConfigError, match="does not exist"):
        zenoh_config(config_file=tmp_path / "missing.json5")
    with pytest.raises(ConfigError, match="protocol"):
        zenoh_config(listen=["127.0.0.1:7447"])
    with pytest.raises(ConfigError, match="Endpoints must be of the form"):
        zenoh_config(connect=["tcp/"])  # zenoh's own endpoint check, mapped
    with pytest.raises(ConfigError, match="spacecraft"):
        ZenohSink(zenoh_config(listen=[]), "bad/name")


def test_listen_port_in_use_is_a_transport_error(sink: ZenohSink, endpoint: str) -> None:
    with pytest.raises(TransportError, match="another estimator"):
        ZenohSink(zenoh_config(listen=[endpoint]), "other")

"""``hil watch`` end to end: the real command line against a live ZenohSink in another process.

Sessions on explicit loopback endpoints (free ports), multicast scouting off; every process is
started here and ended after; all waits bounded.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil.io.zenoh_io import ZenohSink, zenoh_config
from hil.watch import format_state_line

ROOT = Path(__file__).resolve().parents[1]
SC = "watchsat"

#: A service stand-in: a sink with N pipeline state records (+ a residual and health), READY, then
#: it waits until its stdin is closed.
PUBLISHER = r"""
import sys
import numpy as np
from hil.io.zenoh_io import ZenohSink, zenoh_config
from hil.pipeline import StateRecord
endpoint, sc, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
sink = ZenohSink(zenoh_config(listen=[endpoint]), sc)
P = np.diag([1e6, 4e6, 4e6, 1.0, 1.0, 1.0, 1e-6])
for i in range(n):
    r = np.array([6978137.0, 1000.0 * i, 0.0]); v = np.array([0.0, 7557.0, 1.0])
    sink.on_state(StateRecord(946728000.0 + 12 * i, 12.0 * i, "2000-01-01T12:00:00Z", i, np.r_[r, v, 0.04], P,
                              tuple("x%d" % k for k in range(7)), r, v, 0.04, np.zeros(0), P[:3, :3],
                              P[3:6, 3:6], float(np.sqrt(np.trace(P[:3, :3]))), i < 3, i + 1, 0))
print("READY", flush=True)
sys.stdin.read()
sink.close()
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hil(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"))


class Publisher:
    """The PUBLISHER script as a context manager (ready on enter, ended on exit)."""

    def __init__(self, endpoint: str, n: int) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint, SC, str(n)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, cwd=ROOT)

    def __enter__(self) -> Publisher:
        line: list[str] = []
        out = self.proc.stdout
        t = threading.Thread(target=lambda: line.append(out.readline() if out else ""), daemon=True)
        t.start()
        t.join(20)
        assert line and line[0].strip() == "READY", "publisher did not start"
        return self

    def __exit__(self, *_exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.communicate(input="", timeout=10)  # closing stdin ends it cleanly


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def test_once_prints_the_latest_state_json_and_exits_0(endpoint: str) -> None:
    with Publisher(endpoint, 5):
        res = hil("watch", "--once", "--connect", endpoint, "--spacecraft", SC, "--timeout", "15")
    assert res.returncode == 0, res.stderr
    state = json.loads(res.stdout)
    assert state["pub"]["spacecraft"] == SC and state["pub"]["seq"] == 4 and state["pub"]["kind"] == "state"
    assert state["time_utc"] == "2000-01-01T12:00:48.000Z"
    assert state["sigma_pos_m"] == pytest.approx(3000.0)
    assert state["acquisition"] is False and state["n_updates"] == 5


def test_once_with_the_default_wildcard_spacecraft(endpoint: str) -> None:
    with Publisher(endpoint, 2):
        res = hil("watch", "--once", "--connect", endpoint, "--timeout", "15")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["pub"]["seq"] == 1


def test_once_exits_1_within_the_timeout_when_nobody_is_alive(endpoint: str) -> None:
    t0 = time.monotonic()
    res = hil("watch", "--once", "--connect", endpoint, "--spacecraft", SC, "--timeout", "1.5")
    elapsed = time.monotonic() - t0
    assert res.returncode == 1
    assert res.stdout == ""
    assert f"no estimator alive on hil/{SC}/alive via {endpoint} within 1.5 s" in res.stderr
    print(f"\nhil watch --once --timeout 1.5 with nobody alive: exit after {elapsed:.2f} s")  # a figure


def test_once_alive_without_state(endpoint: str) -> None:
    with Publisher(endpoint, 0):
        res = hil("watch", "--once", "--connect", endpoint, "--spacecraft", SC, "--timeout", "15")
        strict = hil("watch", "--once", "--connect", endpoint, "--spacecraft", SC, "--timeout", "1.5",
                     "--require-state")
    assert res.returncode == 0 and json.loads(res.stdout) is None
    assert "no state published yet" in res.stderr
    assert strict.returncode == 1 and "alive but no state" in strict.stderr


def test_bad_spacecraft_or_config_is_exit_2(tmp_path: Path) -> None:
    assert hil("watch", "--once", "--spacecraft", "a/b", "--timeout", "0.1").returncode == 2
    bad = tmp_path / "z.json5"
    bad.write_text("{ nonsense_key: 1 }")
    res = hil("watch", "--once", "--zenoh-config", str(bad), "--timeout", "0.1")
    assert res.returncode == 2 and "nonsense_key" in res.stderr


def test_continuous_watch_prints_liveliness_and_rate_limited_state_lines(endpoint: str) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "watch", "--connect", endpoint,
                             "--spacecraft", SC, "--timeout", "30", "--interval", "0.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        sink = ZenohSink(zenoh_config(listen=[endpoint]), SC)
        try:
            deadline = time.monotonic() + 15
            kinds = ("state", "residual", "health")
            while not all(map(sink.has_subscribers, kinds)) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert all(map(sink.has_subscribers, kinds))
            sink.on_residual({"nis": 0.87, "accepted": True})
            sink.on_health({"counters": {"rejects_total": 7}})
            time.sleep(0.2)
            t_end = time.monotonic() + 1.0
            i = 0
            while time.monotonic() < t_end:  # ~200 states/s for 1 s: far above the print rate
                sink.on_state({"time_utc": f"2000-01-01T12:00:{i % 60:02d}.000Z", "sigma_pos_m": 1234.5,
                               "bstar_m2_kg": 0.04012, "acquisition": True, "n_updates": i, "n_rejected": 2})
                i += 1
                time.sleep(0.005)
            time.sleep(0.6)  # the last pending state gets its line
        finally:
            sink.close()
        time.sleep(0.5)  # the "gone" line
        proc.send_signal(signal.SIGTERM)  # a clean stop, exit 0
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    lines = out.strip().splitlines()
    assert lines[0].endswith(f"estimator {SC} alive")
    assert lines[-1].endswith(f"estimator {SC} gone")
    states = [ln for ln in lines if not ln.startswith("#")]
    assert 2 <= len(states) <= 5, states  # 1 s of states at ≤ 2 lines/s (+ the trailing one)
    assert f"{SC}  ACQ  sigma_pos     1.234 km  B* 0.04012  NIS   0.87" in states[0]
    assert "rej 2/7" in states[0]
    assert any("skipped" in ln for ln in states)
    assert f"upd {i - 1}" in states[-1], "the latest state must be the last one printed"


def test_format_state_line_handles_missing_fields() -> None:
    line = format_state_line({"pub": {"spacecraft": "s"}}, {"nis": None, "accepted": False}, None, skipped=3)
    assert line == "-  s  -  sigma_pos         - km  B* -  NIS      - GATED  upd -  rej -/-  (+3 skipped)"

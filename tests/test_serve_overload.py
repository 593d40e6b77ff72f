"""``hil serve`` under overload: a replay about ten times faster than the service can take.

The service runs with a small receive-queue bound (``--rx-queue-max``) so that the first replay
(:data:`OVERLOAD_SPEED`, ~20,000 frames/s sent in one burst; the service takes about 2,000 frames/s,
README's bench) fills it many times over.  Then, once the service has worked its backlog off, the
rest of the recording comes at :data:`CALM_SPEED` (~500 frames/s).  Checked:

* the service stays up (it keeps publishing and recording, and stops cleanly on SIGTERM);
* the queue is bounded: its largest backlog is exactly the bound, never more;
* drops are counted on ``/health`` (over zenoh while running, and in the MCAP) and every frame
  sent is either processed or counted as dropped;
* it recovers: every sample of the calm replay becomes a state;
* the MCAP stays readable while the service runs (its last checkpoint) and is finished at the end.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import PY, Bus, Procs, free_port, make_recording, play, start_serve, wait_exit, wait_for

from hil.io.mcap_sink import read_mcap
from hil.io.zenoh_io import ZenohWatcher, zenoh_config

#: Processes and networks end to end: not in ``pytest -m "not slow"`` (docs/guide/testing.md).
pytestmark = pytest.mark.slow

SC = "overload-600km"
#: 3 h at 12 s: 901 samples of 5 frames.
SCENARIO = f"""
name = "{SC}"
epoch = "2000-01-01T12:00:00Z"
duration_h = 3.0
sample_interval_s = 12.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
"""
N_SAMPLES = 901
#: Samples of the overload replay; the calm replay sends the rest.
N_BURST = 700
#: The service's receive-queue bound [frames] (``--rx-queue-max``): a seventh of the burst.
QUEUE = 500
#: ~20,000 frames/s for 12 s samples of 5 frames: 10 times what the service takes.
OVERLOAD_SPEED = 48_000.0
#: ~500 frames/s: a quarter of what it takes.
CALM_SPEED = 1_200.0
#: Bounded waits [s].
DRAIN_TIMEOUT_S = 120.0
QUIET_S = 1.5


class Seen:
    """States and health records a zenoh watcher received (called on zenoh's threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.states: list[dict[str, Any]] = []
        self.health: list[dict[str, Any]] = []
        self.t_last_state = time.monotonic()

    def on_state(self, rec: dict[str, Any]) -> None:
        with self.lock:
            self.states.append(rec)
            self.t_last_state = time.monotonic()

    def on_health(self, rec: dict[str, Any]) -> None:
        with self.lock:
            self.health.append(rec)

    def quiet_for(self, s: float) -> bool:
        with self.lock:
            return bool(self.states) and time.monotonic() - self.t_last_state >= s

    def times(self) -> list[str]:
        with self.lock:
            return [r["time_utc"] for r in self.states]


def _split(frames: Path, n_first: int, d: Path) -> tuple[Path, Path, int, int]:
    lines = frames.read_text().splitlines(keepends=True)
    a, b = d / "burst.log", d / "calm.log"
    a.write_text("".join(lines[:5 * n_first]))
    b.write_text("".join(lines[5 * n_first:]))
    return a, b, 5 * n_first, len(lines) - 5 * n_first


def test_overload_drops_counted_queue_bounded_and_recovery(tmp_path: Path, procs: Procs) -> None:
    rec = make_recording(tmp_path / "data", SCENARIO)
    burst, calm, n_burst_frames, n_calm_frames = _split(rec / "frames.log", N_BURST, tmp_path)
    bus = Bus.private()
    ep = f"tcp/127.0.0.1:{free_port()}"
    mcap = tmp_path / "run.mcap"
    cmd = [PY, "-m", "hil.cli", "serve", "--can-config", str(bus.ini(tmp_path / "can.ini")), "--scenario",
           str(rec / "scenario.toml"), "--mcap", str(mcap), "--rrd", str(tmp_path / "run.rrd"),
           "--zenoh-listen", ep, "--rx-queue-max", str(QUEUE), "--snapshot-every", "100"]
    serve = start_serve(procs, "serve", cmd)
    seen = Seen()
    w = ZenohWatcher(zenoh_config(listen=[], connect=[ep], role="watch"), SC, on_state=seen.on_state,
                     on_health=seen.on_health)
    try:
        assert w.wait_alive(30.0, SC)
        time.sleep(0.3)  # the subscriptions reach the service
        play(burst, bus, OVERLOAD_SPEED)
        # the backlog is worked off: no new state for a while (a bounded wait, not a measurement)
        wait_for(lambda: seen.quiet_for(QUIET_S), DRAIN_TIMEOUT_S, "the backlog to be worked off", poll_s=0.1)
        assert serve.poll() is None, procs.text("serve")  # still up after the overload
        mid = read_mcap(mcap)  # readable while the service runs: up to its last checkpoint
        assert not mid.finished and mid.topics["/estimate/snapshot"]

        calm_times = _sample_times(rec)[N_BURST:]
        play(calm, bus, CALM_SPEED)
        wait_for(lambda: set(calm_times) <= set(_state_times(mcap)), DRAIN_TIMEOUT_S,
                 "every calm sample's state in the MCAP", poll_s=0.5)
        live_drops = [h["counters"].get("rx_dropped", 0) for h in seen.health]
        serve.send_signal(signal.SIGTERM)
        assert wait_exit(serve) == 0, procs.text("serve")
    finally:
        w.close()

    assert max(live_drops) > 0  # the drops were on /health over zenoh while it ran
    res = read_mcap(mcap)
    assert res.finished
    c = res.topics["/health"][-1]["counters"]
    assert c["rx_backlog_limit"] == QUEUE
    assert c["rx_backlog_max"] == QUEUE  # the queue filled up to its bound, and never beyond
    assert c["rx_dropped"] > 0
    # every frame sent was either processed or counted as dropped (the kernel buffer, MiBs, holds far
    # more than one pass of the loop, so nothing is lost before the queue)
    assert c["frames"] + c["rx_dropped"] == n_burst_frames + n_calm_frames
    states = res.topics["/estimate/state"]
    assert c["samples_processed"] == len(states)
    times = [s["time_utc"] for s in states]
    assert times == sorted(set(times))  # each state once, in time order
    assert len(calm_times) == N_SAMPLES - N_BURST
    assert times[-len(calm_times):] == calm_times  # recovered: the whole calm replay was processed
    n_burst_states = len(times) - len(calm_times)
    assert 0 < n_burst_states < N_BURST  # during the burst some samples became states, others were lost
    assert "dropped" in procs.text("serve", "out")


def _state_times(mcap: Path) -> list[str]:
    topic = "/estimate/state"
    return [s["time_utc"] for s in read_mcap(mcap, topics={topic}).topics.get(topic, [])]


def _sample_times(rec: Path) -> list[str]:
    """The time tags of every sample of a recording, as the MCAP writes them."""
    from hil.io.schemas import iso_utc

    out = []
    for line in (rec / "frames.log").read_text().splitlines()[::5]:
        t = float(line.split(")")[0].lstrip("("))
        out.append(iso_utc(round(t * 1000) / 1000))
    return out

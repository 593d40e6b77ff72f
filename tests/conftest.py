"""Helpers and fixtures shared by several test modules.

Test modules import the helpers by name (``from conftest import make_samples``): ``tests/`` is on
``sys.path`` under pytest's default import mode, and the subprocess scripts of some tests put it there.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from firmware_sim.faults import FaultInjector
from hil.can.candump import write_log
from hil.can.codec import MagSample, encode_stream
from hil.estimation.state_layout import StateLayout
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter
from hil.io.schemas import iso_utc
from hil.physics.attitude import quat_to_matrix
from hil.physics.time import PAPER_EOP_2000, Timescale
from hil.pipeline import RecordCollector
from hil.truth_csv import write_truth_csv as write_truth_rows

# ---------------------------------------------------------------- pipeline: fake filter, synthetic samples

EPOCH = "2000-01-01T12:00:00Z"
EPOCH_UNIX = 946728000.0
#: "field" gain of the fake: b_J2000 = K r  [nT/m]
K_NT_PER_M = 1e-3
NOISE_NT = 1.0
R0_M = np.array([7.0e6, 1.0e5, -2.0e5])
V0_M_S = np.array([10.0, 7500.0, 30.0])


def scenario_text(name: str = "fake", *, measurement: str = "vector", acquisition: bool = False,
                  extra: str = "", duration_h: float = 2.0, interval_s: float = 10.0) -> str:
    return f"""
name = "{name}"
epoch = "{EPOCH}"
duration_h = {duration_h}
sample_interval_s = {interval_s}
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
[filter]
tuning = "paper"
measurement = "{measurement}"
measurement_noise_nT = {NOISE_NT}
acquisition.enabled = {"true" if acquisition else "false"}
{extra}
"""


# ------------------------------------------------------------------------------ the fake bundle
class CVProcess:
    """r₁ = r + v dt + ½ w dt², v₁ = v + w dt (acceleration w held over the interval)."""

    def __init__(self, sigma_acc_m_s2: float) -> None:
        self.sigma = sigma_acc_m_s2

    def propagate(self, x: np.ndarray, w: np.ndarray, t0_s: float, t1_s: float) -> np.ndarray:
        dt = t1_s - t0_s
        out = np.array(x, dtype=float)
        out[:, 0:3] = x[:, 0:3] + x[:, 3:6] * dt + 0.5 * w * dt * dt
        out[:, 3:6] = x[:, 3:6] + w * dt
        return out

    def process_noise_cov(self, t0_s: float, t1_s: float, x: np.ndarray | None = None) -> np.ndarray:
        return np.eye(3) * self.sigma**2


class BoundVector:
    def __init__(self, A: np.ndarray) -> None:
        self.A = A

    def predict(self, x: np.ndarray, t_s: float) -> np.ndarray:
        return (K_NT_PER_M * x[:, 0:3]) @ self.A.T

    def measurement_noise_cov(self, t_s: float) -> np.ndarray:
        return np.eye(3) * NOISE_NT**2


class BoundScalar:
    def predict(self, x: np.ndarray, t_s: float) -> np.ndarray:
        return K_NT_PER_M * np.linalg.norm(x[:, 0:3], axis=1)[:, None]

    def measurement_noise_cov(self, t_s: float) -> np.ndarray:
        return np.eye(1) * NOISE_NT**2


class FakeMeasurement:
    def __init__(self, kind: str) -> None:
        self.kind = kind

    def for_sample(self, q_body_from_j2000: np.ndarray) -> Any:
        if self.kind == "vector":
            return BoundVector(quat_to_matrix(q_body_from_j2000))
        return BoundScalar()


@dataclass
class FakeBundle:
    filter: Any
    layout: StateLayout
    measurement: Any
    timescale: Timescale
    epoch: Any


def fake_bundle(kind: str = "vector", *, dr0_m: tuple[float, float, float] = (3000.0, -2000.0, 1000.0),
                sigma_r_m: float = 10e3, sigma_v_m_s: float = 10.0, sigma_acc: float = 1e-5,
                kappa: float | str = "3-L") -> FakeBundle:
    ts = Timescale(PAPER_EOP_2000)
    epoch = ts.from_iso(EPOCH)
    x0 = np.concatenate([R0_M + np.array(dr0_m), V0_M_S])
    P0 = np.diag([sigma_r_m**2] * 3 + [sigma_v_m_s**2] * 3)
    meas = FakeMeasurement(kind)
    ukf = UnscentedKalmanFilter(CVProcess(sigma_acc), BoundScalar(), FilterState(0.0, x0, P0), kappa=kappa)
    return FakeBundle(ukf, StateLayout(has_bstar=False, n_bias=0), meas, ts, epoch)


def truth_rv(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=float)[:, None]
    return R0_M + V0_M_S * t, np.broadcast_to(V0_M_S, (t.shape[0], 3)).copy()


def make_samples(n: int, interval_s: float = 10.0, seed: int = 3, status: dict[int, int] | None = None
                 ) -> list[MagSample]:
    """Samples of the fake world at t = k·interval after the epoch (TT = UTC + const, so POSIX too)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * interval_s
    r, _ = truth_rv(t)
    out = []
    for k in range(n):
        ang = 0.01 * k
        q = np.array([math.cos(ang / 2), 0.3 * math.sin(ang / 2), 0.0, math.sqrt(0.91) * math.sin(ang / 2)])
        q /= np.linalg.norm(q)
        b = quat_to_matrix(q) @ (K_NT_PER_M * r[k]) + rng.normal(0.0, NOISE_NT, 3)
        st = (status or {}).get(k, 0)
        out.append(MagSample(k & 0xFF, EPOCH_UNIX + t[k], b, q, st))
    return out


def write_frames(path: Path, samples: list[MagSample], faults: str | None = None) -> FaultInjector | None:
    if faults:
        inj = FaultInjector(faults)
        write_log(path, inj.inject(samples))
        return inj
    write_log(path, encode_stream(samples))
    return None


class Collect(RecordCollector):
    """Keeps every record (for tests)."""


# ---------------------------------------------------------------------- truth.csv of the synthetic orbit


def write_truth_csv(path: Path, n: int, interval_s: float = 10.0) -> None:
    """truth.csv of :func:`truth_rv` at ``n`` samples from :data:`EPOCH_UNIX`."""
    t = np.arange(n) * interval_s
    r, v = truth_rv(t)
    write_truth_rows(path, [iso_utc(EPOCH_UNIX + tk) for tk in t], r, v)


# ------------------------------------------------- end to end: recording, bus, serve and player processes

PY = sys.executable

#: 1.5 h at 12 s from the epoch: 451 samples, 2255 frames; a filter that starts 52 km off.
SCENARIO = """
name = "serve-e2e-600km"
epoch = "2000-01-01T12:00:00Z"
duration_h = 1.5
sample_interval_s = 12.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
[filter]
initial_position_error_km = [30.0, 30.0, 30.0]
acquisition.enabled = false              # start tracking: the gate then acts on the injected faults
"""

N_SAMPLES = 451
N_FRAMES = 5 * N_SAMPLES
#: Replay speed giving ~2,000 frames/s for 12 s samples (hil demo's rate).
FAST = 4800.0
#: Bounded waits [s].
READY_TIMEOUT_S = 120.0
RUN_TIMEOUT_S = 60.0


def free_port(kind: int = 1) -> int:
    """A free port: UDP (``kind=2``, IPv6 wildcard as python-can binds) or TCP on loopback (``kind=1``)."""
    from hil.demo import free_tcp_port, free_udp_port

    return free_udp_port() if kind == 2 else free_tcp_port()


@dataclass
class Bus:
    """A private udp_multicast bus: its own group *and* port (a port is what separates runs on Linux)."""

    group: str
    port: int

    @classmethod
    def private(cls) -> Bus:
        from hil.demo import private_group

        return cls(private_group(random.Random()), free_port(2))

    def ini(self, path: Path) -> Path:
        path.write_text(f"[default]\ninterface = udp_multicast\nchannel = {self.group}\nport = {self.port}\n")
        return path

    def player_env(self) -> dict[str, str]:
        """``firmware-sim play`` has no port flag: python-can reads ``CAN_CONFIG`` (JSON) in ``can.Bus``."""
        return {**os.environ, "CAN_CONFIG": json.dumps({"port": self.port})}


class Procs:
    """Child processes of one test; every one is killed in :meth:`close` (the fixture's finally)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []
        self.files: list[IO[bytes]] = []

    def start(self, name: str, cmd: Sequence[str],
              env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        out = open(self.tmp / f"{name}.out", "wb")  # noqa: SIM115 - closed in close()
        err = open(self.tmp / f"{name}.err", "wb")  # noqa: SIM115
        self.files += [out, err]
        p = subprocess.Popen(list(cmd), stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env)
        self.procs.append(p)
        return p

    def text(self, name: str, stream: str = "err") -> str:
        return (self.tmp / f"{name}.{stream}").read_text(errors="replace")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:  # pragma: no cover - a kernel problem
                pass
        for f in self.files:
            f.close()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    pr = Procs(tmp_path)
    try:
        yield pr
    finally:
        pr.close()


def make_recording(d: Path, scenario: str = SCENARIO) -> Path:
    """A short recording (firmware_sim.generate) in ``d/rec``."""
    from firmware_sim.generate import generate

    d.mkdir(parents=True, exist_ok=True)
    (d / "sc.toml").write_text(scenario)
    generate(d / "sc.toml", d / "rec", quiet=True)
    return d / "rec"


def wait_for(pred: Any, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def serve_cmd(rec: Path, bus: Bus, ini_dir: Path, mcap: Path, *extra: str, zenoh: str | None = None,
              truth: bool = True, rrd: Path | None = None) -> list[str]:
    cmd = [PY, "-m", "hil.cli", "serve", "--can-config", str(bus.ini(ini_dir / "can.ini")),
           "--scenario", str(rec / "scenario.toml"), "--mcap", str(mcap),
           "--rrd", str(rrd if rrd is not None else mcap.with_suffix(".rrd"))]
    if truth:
        cmd += ["--truth", str(rec / "truth.csv")]
    cmd += ["--zenoh-listen", zenoh] if zenoh is not None else ["--no-zenoh"]
    return cmd + list(extra)


def start_serve(procs: Procs, name: str, cmd: Sequence[str]) -> subprocess.Popen[bytes]:
    """Start ``hil serve`` and wait for its ready line (warm filter, bus open, zenoh token declared)."""
    p = procs.start(name, cmd)

    def ready() -> bool:
        if p.poll() is not None:
            raise AssertionError(f"hil serve exited {p.returncode}:\n{procs.text(name)}")
        return "hil serve: ready" in procs.text(name)
    wait_for(ready, READY_TIMEOUT_S, "hil serve to be ready")
    return p


def play_cmd(frames: Path, bus: Bus, speed: float, *extra: str) -> list[str]:
    return [PY, "-m", "firmware_sim.cli", "play", str(frames), "--interface", "udp_multicast",
            "--channel", bus.group, "--speed", repr(speed), "--quiet", *extra]


def play(frames: Path, bus: Bus, speed: float, *extra: str) -> None:
    cp = subprocess.run(play_cmd(frames, bus, speed, *extra), env=bus.player_env(), capture_output=True,
                        text=True, timeout=RUN_TIMEOUT_S, check=False)
    assert cp.returncode == 0, cp.stderr


def wait_exit(p: subprocess.Popen[bytes], timeout_s: float = RUN_TIMEOUT_S) -> int:
    try:
        return p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        raise AssertionError(f"process {p.args!r} did not exit within {timeout_s:g} s") from None


def states_equal(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> None:
    """Every state of two runs identical: time tag, r, v and the full covariance, bit for bit."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x["time_utc"] == y["time_utc"]
        assert x["r_j2000_m"] == y["r_j2000_m"] and x["v_j2000_m_s"] == y["v_j2000_m_s"]
        assert x["covariance"] == y["covariance"] and x["bstar_m2_kg"] == y["bstar_m2_kg"]

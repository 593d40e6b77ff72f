"""frames.log (candump -L) writing/reading and paced replay, including a real cross-process bus.

The pacing is checked on a virtual clock (:class:`VirtualClock`, passed to :func:`play` as ``clock`` and
``sleep``): the send times are then the schedule the player computes, exactly, whatever the load on
the machine.  The real-bus test checks what arrives (every frame, in order, unchanged, decoded) and
prints the measured spacing as a figure, without asserting it.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import selectors
import shutil
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from firmware_sim.player import PlayProgress, PlayStats, TextProgress, default_channel, play, play_log
from hil.can.candump import format_line, parse_line, read_log, read_messages, to_message, write_log
from hil.can.codec import FRAMES_PER_SAMPLE, MagSample, TimedFrame, encode_stream
from hil.errors import ConfigError, DataError

T0 = 1580000000.0
REPO = Path(__file__).resolve().parents[1]


def samples(n: int, dt_s: float = 12.0, t0: float = T0) -> list[MagSample]:
    return [MagSample(i, t0 + dt_s * i, [20000.0 + i, -3000.5, 41000.25], [1.0, 0.0, 0.0, 0.0])
            for i in range(n)]


class VirtualClock:
    """Time that passes only when the player sleeps (or a :class:`ListBus` stalls)."""

    def __init__(self, t0: float = 1000.0) -> None:
        self.t = t0

    def __call__(self) -> float:
        return self.t

    async def sleep(self, dt: float) -> None:
        self.t += max(dt, 0.0)
        await asyncio.sleep(0)


class ListBus:
    """A bus stand-in recording (send time on ``clock``, message); a send can stall ``slow_s``."""

    def __init__(self, clock: VirtualClock | None = None, slow_at: int | None = None,
                 slow_s: float = 0.0) -> None:
        self.clock = clock or VirtualClock()
        self.sent: list[tuple[float, Any]] = []
        self.slow_at, self.slow_s = slow_at, slow_s

    def send(self, msg: Any, timeout: float | None = None) -> None:
        if len(self.sent) == self.slow_at:
            self.clock.t += self.slow_s
        self.sent.append((self.clock(), msg))

    def play(self, frames: list[tuple[float, Any]], **kwargs: Any) -> PlayStats:
        return asyncio.run(play(frames, self, clock=self.clock, sleep=self.clock.sleep, **kwargs))


# ------------------------------------------------------------------------------------------- candump


def test_line_format_is_candump_exact() -> None:
    data = bytes.fromhex("0011223344556677")
    assert format_line(1580000000.0, 0x101, data) == "(1580000000.000000) vcan0 101#0011223344556677\n"
    assert format_line(320000000.000250, 0x7F, b"\xab") == "(0320000000.000250) vcan0 07F#AB\n"
    assert format_line(1.5, 0x18FF50E5, b"", channel="can1") == "(0000000001.500000) can1 18FF50E5#\n"
    fr = parse_line("(1580000000.000250) vcan0 102#DEADBEEF00112233")
    assert fr == TimedFrame(pytest.approx(1580000000.00025, abs=1e-7), 0x102,  # type: ignore[arg-type]
                            bytes.fromhex("DEADBEEF00112233"))
    assert parse_line("   \n") is None
    with pytest.raises(DataError):
        parse_line("1580000000.0 vcan0 101#00")


def test_write_is_byte_identical_and_round_trips(tmp_path: Path) -> None:
    frames = encode_stream(samples(50))
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    assert write_log(a, frames) == len(frames)
    write_log(b, list(frames))
    assert a.read_bytes() == b.read_bytes()
    lines = a.read_text().splitlines()
    assert lines[0].startswith("(1580000000.000000) vcan0 101#00")
    assert lines[1].startswith("(1580000000.000250) vcan0 102#00")
    back = list(read_log(a))
    assert [(f.arbitration_id, f.data) for f in back] == [(f.arbitration_id, f.data) for f in frames]
    assert max(abs(x.t_s - y.t_s) for x, y in zip(back, frames, strict=True)) < 1e-6


def test_can_logreader_reads_frames_log(tmp_path: Path) -> None:
    frames = encode_stream(samples(30))
    path = tmp_path / "frames.log"
    write_log(path, frames)
    got = list(can.LogReader(path))
    assert len(got) == len(frames)
    for m, f in zip(got, frames, strict=True):
        assert m.arbitration_id == f.arbitration_id and bytes(m.data) == f.data and m.dlc == 8
        assert not m.is_extended_id and m.channel == "vcan0"
        assert abs(m.timestamp - f.t_s) < 1e-6


@pytest.mark.skipif(shutil.which("log2long") is None, reason="can-utils not installed")
def test_can_utils_parses_frames_log(tmp_path: Path) -> None:
    """log2long uses canplayer's parser (can-utils lib.c); canplayer itself needs AF_CAN."""
    frames = encode_stream(samples(4))
    path = tmp_path / "frames.log"
    write_log(path, frames)
    with path.open() as fh:
        out = subprocess.run(["log2long"], stdin=fh, capture_output=True, text=True, timeout=10, check=True)
    rows = [line.split() for line in out.stdout.splitlines()]
    assert len(rows) == len(frames)
    for row, f in zip(rows, frames, strict=True):
        assert row[0] == format_line(f.t_s, f.arbitration_id, f.data).split()[0]
        assert int(row[2], 16) == f.arbitration_id and row[3] == "[8]"
        assert bytes.fromhex("".join(row[4:12])) == f.data


# ------------------------------------------------------------------------------------ paced replay


def test_decimate_by_samples_and_start_offset() -> None:
    frames = [(f.t_s, to_message(f)) for f in encode_stream(samples(40))]
    bus = ListBus()
    stats = bus.play(frames, speed=math.inf, decimate=5)
    assert stats.sent == 8 * FRAMES_PER_SAMPLE and stats.skipped == 32 * FRAMES_PER_SAMPLE
    counters = [m.data[0] for _, m in bus.sent]
    assert counters == [c for c in range(0, 40, 5) for _ in range(FRAMES_PER_SAMPLE)]
    assert [m.arbitration_id for _, m in bus.sent[:5]] == [0x101, 0x102, 0x103, 0x104, 0x105]
    bus2 = ListBus()
    bus2.play(frames, speed=math.inf, start_offset_s=12.0 * 10 - 1e-3, decimate=2)
    assert sorted({m.data[0] for _, m in bus2.sent}) == list(range(10, 40, 2))


def test_paced_schedule_progress_and_validation() -> None:
    """Each frame goes out at T0 + (t_k − t_first)/speed: the recorded spacing, divided by the speed."""
    frames = [(f.t_s, to_message(f)) for f in encode_stream(samples(11, dt_s=2.0))]
    bus = ListBus()
    reports: list[PlayProgress] = []
    stats = bus.play(frames, speed=100.0, progress=reports.append, progress_interval_s=0.05)
    t = np.array([s for s, _ in bus.sent])
    schedule = (np.array([t_s for t_s, _ in frames]) - frames[0][0]) / 100.0
    np.testing.assert_allclose(t - t[0], schedule, rtol=0, atol=1e-9)
    assert [m for _, m in bus.sent] == [m for _, m in frames]  # in recording order
    assert stats.sent == 55 and stats.reanchors == 0 and stats.lateness_max_s <= 1e-9
    assert stats.elapsed_s == pytest.approx(schedule[-1], abs=1e-9)
    assert reports and reports[-1].done and reports[-1].sent == 55 and reports[-1].total == 55
    assert [r.sent for r in reports] == sorted(r.sent for r in reports) and len(reports) > 2
    with pytest.raises(ConfigError):
        asyncio.run(play(frames, bus, speed=0.0))
    with pytest.raises(ConfigError):
        asyncio.run(play(frames, bus, decimate=0))


def test_lateness_is_bounded_by_reanchoring() -> None:
    """A 0.3 s stall must not be followed by a burst: the schedule slips and the spacing is kept."""
    frames = [(0.1 * i, can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False))
              for i in range(8)]
    bus = ListBus(slow_at=3, slow_s=0.3)
    stats = bus.play(frames, speed=1.0, max_lateness_s=0.1, new_sample=lambda m: True)
    assert stats.reanchors == 1 and stats.sent == 8
    gaps = np.diff([s for s, _ in bus.sent])
    assert gaps[2] == pytest.approx(0.4)  # the fourth frame's send stalled 0.3 s
    np.testing.assert_allclose(np.delete(gaps, 2), 0.1, rtol=0, atol=1e-9)  # then the spacing resumes


def test_text_progress_output() -> None:
    out = io.StringIO()
    bar = TextProgress(out, width=10)
    bar(PlayProgress(5, 10, 1.0, 5.0, 0.001, T0))
    bar(PlayProgress(10, 10, 2.0, 5.0, 0.001, T0, done=True))
    text = out.getvalue()
    assert "[##########] 100.0% 10/10" in text and "fr/s" in text and text.endswith("\n")
    assert default_channel("udp_multicast") == "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"
    assert default_channel("socketcan") == "vcan0"


# ------------------------------------------------------------------------- real bus, other process

RECEIVER = textwrap.dedent("""
    import json, sys, time
    import can
    import can.interfaces.udp_multicast as udp
    from hil.can.codec import SampleAssembler

    port, n_expected, timeout_s, out = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    bus = can.Bus(interface="udp_multicast", channel=udp.UdpMulticastBus.DEFAULT_GROUP_IPv6, port=port)
    asm = SampleAssembler(timeout_s=None)
    got = []
    print("READY", flush=True)
    deadline = time.monotonic() + timeout_s
    try:
        while len(got) < n_expected and time.monotonic() < deadline:
            m = bus.recv(timeout=0.2)
            if m is None:
                continue
            got.append([m.timestamp, m.arbitration_id, bytes(m.data).hex()])
            asm.push_message(m)
    finally:
        bus.shutdown()
    asm.close()
    rejects = {str(k): v for k, v in asm.counts.items() if v}
    with open(out, "w") as fh:
        json.dump({"frames": got, "n_samples": asm.n_samples, "rejects": rejects}, fh)
""")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return int(s.getsockname()[1])


def _wait_line(proc: subprocess.Popen[str], want: str, timeout_s: float) -> None:
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if sel.select(timeout=0.2):
                line = proc.stdout.readline()
                if line.strip() == want:
                    return
                if not line and proc.poll() is not None:
                    break
        raise AssertionError(f"receiver did not say {want!r}: rc={proc.poll()}")
    finally:
        sel.close()


def test_play_log_over_udp_multicast_to_another_process(tmp_path: Path) -> None:
    n_samples, dt_s, speed = 40, 12.0, 240.0  # 50 ms between samples, 200 frames, 2 s
    frames = encode_stream(samples(n_samples, dt_s))
    log = tmp_path / "frames.log"
    write_log(log, frames)
    script, result = tmp_path / "receiver.py", tmp_path / "received.json"
    script.write_text(RECEIVER)
    port = _free_udp_port()
    progress = io.StringIO()
    with subprocess.Popen([sys.executable, str(script), str(port), str(len(frames)), "20", str(result)],
                          cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        try:
            _wait_line(proc, "READY", 30.0)
            stats = play_log(log, "udp_multicast", speed=speed, stream=progress, bus_kwargs={"port": port})
            proc.wait(timeout=25)
            assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=5)
    assert stats.sent == len(frames)
    assert "fr/s" in progress.getvalue()
    got = json.loads(result.read_text())
    # every frame, in order, unchanged; decoded into every sample with no reject
    received = [(fid, bytes.fromhex(h)) for _, fid, h in got["frames"]]
    assert received == [(f.arbitration_id, f.data) for f in frames]
    assert got["n_samples"] == n_samples and got["rejects"] == {}
    # the pacing as measured at the receiver (kernel receive stamps): a figure, not a check, since
    # it depends on the load of the machine; the schedule itself is checked on the virtual clock above
    rx = np.array([t for t, _, _ in got["frames"]])
    err = np.diff(rx) - np.diff([f.t_s for f in frames]) / speed
    print(f"udp_multicast replay: spacing error median {1e3 * np.median(np.abs(err)):.2f} ms, "
          f"p99 {1e3 * np.percentile(np.abs(err), 99):.2f} ms, re-anchors {stats.reanchors}")


def test_read_messages_feeds_play(tmp_path: Path) -> None:
    log = tmp_path / "f.log"
    write_log(log, encode_stream(samples(3)))
    pairs = list(read_messages(log))
    assert len(pairs) == 15 and pairs[0][1].arbitration_id == 0x101 and pairs[0][0] == T0

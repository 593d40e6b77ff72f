"""The service benchmark: ``hil serve`` as its own process on a private udp_multicast group and zenoh
port, fed the recording's frames paced as the player paces them; throughput steps and the CAN frame →
zenoh state latency (the definitions: :mod:`hil.bench`)."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from hil.bench.figures import FRAMES_PER_SAMPLE

__all__ = ["service_bench", "service_figures"]

#: Completing frame of a sample (MAG_QUAT_B, the fifth of five): its send time starts the latency.
_LAST_FRAME_ID = 0x105
_FIRST_FRAME_ID = 0x101


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _read_close_health(mcap: Path) -> dict[str, Any] | None:
    from hil.io.mcap_sink import read_topics

    try:
        health = read_topics(mcap, {"/health"}).get("/health", [])
    except Exception:  # noqa: BLE001 - a torn or missing file: no health record
        return None
    close = [h for h in health if h.get("event") == "close"]
    pick = close or health
    return pick[-1] if pick else None


class _Service:
    """One ``hil serve`` subprocess on a private udp_multicast group/port and zenoh port."""

    def __init__(self, rec_dir: Path, work: Path, tag: str, idle_exit_s: float) -> None:
        self.work = work
        self.group = f"ff15:7079:7468:6f6e:6465:6d6f:{os.getpid() & 0xFFFF:04x}:{_free_port() & 0xFFFF:04x}"
        self.port = _free_port(socket.SOCK_DGRAM)
        self.zport = _free_port()
        self.spacecraft = f"bench-{os.getpid()}-{tag}"
        self.mcap = work / f"service-{tag}.mcap"
        ini = work / f"can-{tag}.ini"
        ini.write_text(f"[default]\ninterface = udp_multicast\nchannel = {self.group}\nport = {self.port}\n",
                       encoding="ascii")
        self.log = open(work / f"service-{tag}.log", "w", encoding="utf-8")  # noqa: SIM115 - closed in wait
        cmd = [sys.executable, "-m", "hil.cli", "serve", "--can-config", str(ini),
               "--scenario", str(rec_dir / "scenario.toml"), "--spacecraft", self.spacecraft,
               "--mcap", str(self.mcap), "--rrd", str(work / f"service-{tag}.rrd"),
               "--zenoh-listen", f"tcp/127.0.0.1:{self.zport}", "--idle-exit", f"{idle_exit_s:g}"]
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)

    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zport}"

    def wait(self, timeout_s: float) -> int | None:
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                rc = self.proc.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                rc = self.proc.wait()
        self.log.close()
        return rc


def _paced_send(bus: Any, frames: Sequence[tuple[float, Any]], speed: float,
                on_sent: Callable[[Any, float], None] | None = None) -> tuple[int, float, float]:
    """Send ``(t_s, can.Message)`` at T₀ + (t − t_first)/speed, as the player paces.

    Returns (frames sent, elapsed s, largest lateness s)."""
    import can

    clock = time.perf_counter
    t_first = frames[0][0]
    t0 = clock()
    late_max = 0.0
    sent = 0
    for t_s, msg in frames:
        target = t0 + (t_s - t_first) / speed
        now = clock()
        if target - now > 2e-4:
            time.sleep(target - now)
            now = clock()
        late_max = max(late_max, now - target)
        for attempt in range(100):
            try:
                bus.send(msg)
                break
            except can.CanOperationError:  # ENOBUFS: the socket's send queue is full
                if attempt == 99:
                    raise
                time.sleep(0.0005)
        sent += 1
        if on_sent is not None:
            on_sent(msg, time.time())
    return sent, clock() - t0, late_max


def _frames_of_samples(rec_dir: Path, n_samples: int) -> list[tuple[float, Any]]:
    from hil.can.candump import read_messages

    out: list[tuple[float, Any]] = []
    for t_s, msg in read_messages(rec_dir / "frames.log"):
        if msg.arbitration_id == _FIRST_FRAME_ID and len(out) >= n_samples * FRAMES_PER_SAMPLE:
            break
        out.append((t_s, msg))
    return out


def _lost_nothing(step: dict[str, Any]) -> bool:
    """A throughput step that ran and lost no frame."""
    return not step.get("error") and step.get("frames_lost") == 0


def _service_step(rec_dir: Path, work: Path, tag: str, frames: Sequence[tuple[float, Any]], rate_fps: float,
                  *, measure_latency: bool, start_timeout_s: float = 90.0) -> dict[str, Any]:
    """One fresh service, the frames sent at ``rate_fps`` mean frames/s; counts and (optionally) latency."""
    from hil.io.can_source import can_bus_config
    from hil.io.zenoh_io import ZenohWatcher, zenoh_config

    svc = _Service(rec_dir, work, tag, idle_exit_s=2.0)
    send_t: dict[int, float] = {}
    rx_t: dict[int, float] = {}
    lock = threading.Lock()
    last_tag = [0]

    sent_span = [math.nan, math.nan]  # wall time of the first and the last frame sent

    def on_state(rec: dict[str, Any]) -> None:
        ts = rec.get("timestamp") or {}
        key = int(ts.get("sec", 0)) * 1000 + int(ts.get("nsec", 0)) // 1_000_000
        with lock:
            rx_t[key] = float(rec["pub"].get("rx_unix_s", time.time()))

    def on_sent(msg: Any, t_wall: float) -> None:
        if math.isnan(sent_span[0]):
            sent_span[0] = t_wall
        sent_span[1] = t_wall
        if msg.arbitration_id == _FIRST_FRAME_ID:
            last_tag[0] = round(float(msg.timestamp) * 1000.0)
        elif msg.arbitration_id == _LAST_FRAME_ID and measure_latency:
            send_t[last_tag[0]] = t_wall

    out: dict[str, Any] = {"step": tag, "target_frames_per_s": rate_fps}
    watcher = None
    bus = None
    try:
        watcher = ZenohWatcher(zenoh_config(connect=[svc.endpoint()], role="watch"), svc.spacecraft,
                               on_state=on_state)
        if not watcher.wait_alive(start_timeout_s, svc.spacecraft):
            out["error"] = f"service not alive after {start_timeout_s:g} s (see {svc.log.name})"
            return out
        bus = can_bus_config("udp_multicast", svc.group, port=svc.port).open()
        span = frames[-1][0] - frames[0][0]
        speed = max(rate_fps * span / max(len(frames) - 1, 1), 1e-9)
        sent, elapsed, late = _paced_send(bus, frames, speed, on_sent)
        out.update({"speed": speed, "frames_sent": sent, "send_s": elapsed,
                    "measured_frames_per_s": sent / elapsed if elapsed > 0 else math.nan,
                    "max_lateness_ms": late * 1e3})
        _wait_for_states(rx_t, len(frames) // FRAMES_PER_SAMPLE)
    finally:
        if bus is not None:
            bus.shutdown()
        rc = svc.wait(120.0)
        if watcher is not None:
            watcher.close()
    health = _read_close_health(svc.mcap)
    out["service_exit_code"] = rc
    if health is None:
        out["error"] = f"no /health record in {svc.mcap}"
        return out
    _step_figures(out, health, rx_t, send_t, sent_span)
    return out


def _wait_for_states(rx_t: dict[int, float], n_expected: int, timeout_s: float = 120.0,
                     quiet_s: float = 3.0) -> None:
    """The service may trail the sender: wait until ``n_expected`` states came to ``rx_t`` or none came
    for ``quiet_s`` [s] (at most ``timeout_s`` [s])."""
    deadline = time.monotonic() + timeout_s
    last_n, last_change = -1, time.monotonic()
    while len(rx_t) < n_expected and time.monotonic() < deadline:
        time.sleep(0.2)
        if len(rx_t) != last_n:
            last_n, last_change = len(rx_t), time.monotonic()
        elif time.monotonic() - last_change > quiet_s:
            break


def _step_figures(out: dict[str, Any], health: dict[str, Any], rx_t: dict[int, float],
                  send_t: dict[int, float], sent_span: Sequence[float]) -> None:
    """A step's counts from the service's final ``/health`` record, its end-to-end rate from the states'
    arrival times ``rx_t`` [s, wall], and the latency from the send times ``send_t`` when measured
    (empty when not), into ``out``."""
    import numpy as np

    c = health.get("counters", {})
    out.update({"frames_received": int(c.get("frames", 0)),
                "samples_processed": int(c.get("samples_processed", 0)),
                "rejects": health.get("rejects", {}), "states_at_subscriber": len(rx_t),
                "pipeline_latency_ms": health.get("latency_total_ms", {})})
    out["frames_lost"] = int(out.get("frames_sent", 0)) - out["frames_received"]
    if rx_t and math.isfinite(sent_span[0]):
        t_last = max(rx_t.values())
        out["last_state_lag_s"] = t_last - sent_span[1]
        # end to end: every frame through decoding, the filter, MCAP, Rerun and zenoh
        out["end_to_end_frames_per_s"] = out["frames_received"] / (t_last - sent_span[0])
    lat = [1e3 * (rx_t[k] - send_t[k]) for k in send_t if k in rx_t]
    if lat:
        p50, p99 = np.percentile(lat, [50.0, 99.0])
        out.update({"latency_p50_ms": float(p50), "latency_p99_ms": float(p99),
                    "latency_max_ms": float(max(lat)), "latency_n": len(lat)})


def service_bench(rec_dir: str | Path, work_dir: str | Path, *, rates_fps: Sequence[float] = (
        500.0, 1000.0, 2000.0, 3000.0, 4500.0, 6000.0, 8000.0, 10000.0), step_s: float = 4.0,
        latency_speed: float = 600.0, latency_samples: int = 300, quick: bool = False,
        whole: bool = True, progress: TextIO | None = None) -> dict[str, Any]:
    """Service throughput and latency over a real cross-process bus (:mod:`hil.bench`).

    The ramp of ``rates_fps`` (``step_s`` of frames each) finds the rate the service keeps up with;
    with ``whole`` the whole recording is then sent at the highest target rate of a step that lost
    nothing, and ``service_frames_per_s`` and ``service_frames_lost`` are that run's."""
    import importlib.util

    if importlib.util.find_spec("hil.serve") is None:
        return {"service_error": "hil.serve is not installed: service figures not measured"}
    d = Path(rec_dir)
    work = Path(work_dir)
    steps: list[dict[str, Any]] = []
    if quick:
        frames = _frames_of_samples(d, 200)
        st = _service_step(d, work, "quick", frames, 1000.0, measure_latency=True)
        steps.append(st)
        lat_step = st
    else:
        for i, r in enumerate(rates_fps):
            n = max(200, int(r * step_s / FRAMES_PER_SAMPLE))
            st = _service_step(d, work, f"rate{i}", _frames_of_samples(d, n), r, measure_latency=False)
            steps.append(st)
            if progress is not None:
                progress.write(f"hil bench: service step {r:g} frames/s: sent {st.get('frames_sent')}, "
                               f"lost {st.get('frames_lost')}\n")
            if not _lost_nothing(st):
                break
        kept = [s for s in steps if _lost_nothing(s)]
        if whole and kept:
            rate = max(float(s["target_frames_per_s"]) for s in kept)
            st = _service_step(d, work, "whole", _frames_of_samples(d, 10**9), rate, measure_latency=False)
            steps.append(st)
            if progress is not None:
                progress.write(f"hil bench: service, the whole recording at {rate:g} frames/s: sent "
                               f"{st.get('frames_sent')}, lost {st.get('frames_lost')}\n")
        frames = _frames_of_samples(d, latency_samples)
        span = frames[-1][0] - frames[0][0]
        rate = latency_speed * (len(frames) - 1) / span
        lat_step = _service_step(d, work, "latency", frames, rate, measure_latency=True)
    return service_figures(steps, lat_step)


def service_figures(steps: Sequence[dict[str, Any]], lat_step: dict[str, Any]) -> dict[str, Any]:
    """The service figures of the throughput ``steps`` and the latency step (:func:`service_bench`):
    ``service_frames_per_s`` of the ``whole`` step when there is one and it lost nothing (else none,
    and ``service_error`` says why), of the best ramp step with zero loss without one."""
    steps = list(steps)
    ok = [s for s in steps if _lost_nothing(s)]
    out: dict[str, Any] = {"service_steps": steps, "service_latency_step": lat_step}
    whole_step = next((s for s in steps if s.get("step") == "whole"), None)
    ramp_ok = [s for s in ok if s is not whole_step]
    if ramp_ok:
        out["service_ramp_frames_per_s"] = max(s.get("end_to_end_frames_per_s", 0.0) for s in ramp_ok)
    if whole_step is not None:  # the figure is the whole recording's, at zero loss only
        out["service_frames_lost"] = whole_step.get("frames_lost")
        out["service_best_step"] = "whole"
        if whole_step.get("error"):
            out["service_error"] = f"whole recording: {whole_step['error']}"
        elif whole_step.get("frames_lost") != 0:
            out["service_error"] = (f"the whole recording lost {whole_step.get('frames_lost')} frames at "
                                    f"{whole_step.get('target_frames_per_s'):g} frames/s")
        else:
            out["service_frames_per_s"] = whole_step.get("end_to_end_frames_per_s")
    elif ok:
        best = max(ok, key=lambda s: s.get("end_to_end_frames_per_s", 0.0))
        out["service_frames_per_s"] = best.get("end_to_end_frames_per_s")
        out["service_frames_lost"] = best["frames_lost"]
        out["service_best_step"] = best["step"]
    elif steps and "frames_lost" in steps[0]:
        out["service_frames_per_s"] = steps[0].get("end_to_end_frames_per_s")
        out["service_frames_lost"] = steps[0]["frames_lost"]
        out["service_error"] = "frames were lost at every rate tried"
    else:
        out["service_error"] = "; ".join(str(s.get("error")) for s in steps) or "no service step ran"
    for k in ("latency_p50_ms", "latency_p99_ms"):
        if k in lat_step:
            out[k] = lat_step[k]
    if "latency_p50_ms" not in lat_step:
        out.setdefault("service_error", f"latency not measured: {lat_step.get('error', 'no state matched')}")
    return out

"""``hil demo``: the whole bench in one command — front end → real bus → service → zenoh, MCAP, Rerun.

    hil demo [--recording DIR] [--speed X] [--duration-h H] [--out DIR]
             [--interface I] [--channel C] [--ready-timeout S] [--quiet]

What it does, as separate processes (the same commands a user would start by hand):

1. picks the bus: socketcan ``vcan0`` when it is up (:func:`hil.vcan.default_can_interface`), else
   python-can's ``udp_multicast`` on a **private** IPv6 group *and* UDP port (a free port, so two
   demos — or a demo and a ``hil serve`` — never hear each other: on Linux a socket bound to a port
   receives every group joined on that port, so a private group alone is not enough); and a free
   loopback TCP port for zenoh;
2. starts ``hil serve`` (``python -m hil.cli serve --scenario ... --truth ... --mcap OUT/run.mcap
   --rrd OUT/run.rrd --zenoh-listen tcp/127.0.0.1:PORT --idle-exit 3``) and waits until its zenoh
   liveliness token appears — the service declares it only after its filter is warm (numba compiled
   or loaded from cache) and its bus is open, so no frame can be missed;
3. subscribes itself over zenoh (a :class:`~hil.io.zenoh_io.ZenohWatcher` in this process: every
   state, health, liveliness) and draws a progress bar from the states it receives;
4. starts ``firmware-sim play`` on the recording's ``frames.log`` at ``--speed`` (default: what gives
   :data:`TARGET_FRAMES_PER_S` frames/s — 4,800× for the 12 s MAGSAT-like recording, 72,005 frames in
   about 36 s; a Xeon host keeps up with margin, about 800 samples/s = 4,000 frames/s);
5. when the replay has ended the service works off what its receive queue still holds (on a slow host
   the replay outruns the filter: on a 2-core AMD EPYC up to 21,000 frames waited, 12 s, none lost)
   and stops by itself 3 s after the last frame (finishing the MCAP and the .rrd); then the summary:
   errors against the recording's ``truth.csv`` (``hil review`` of
   the MCAP: RSS mean/max over 20–48 h — the window clipped to the data for a shorter replay — and at
   the end, the time to 5 km), frames sent and received, samples, rejects by reason, states received
   over zenoh, latencies, wall times, and the paths of the MCAP and the .rrd.

Every child is stopped on exit, on Ctrl-C and on SIGTERM (the service with SIGINT first, so its files
are finished).  Outputs go to ``--out`` (default ``runs/demo-<UTC time>/``): ``run.mcap``, ``run.rrd``,
``serve.log``, ``play.log`` and, for udp_multicast, the ``can.ini`` the service read.  Exit code 0 when
every frame arrived and every sample was processed, 1 otherwise (with the reason).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any, TextIO

from hil.can.candump import log_times, truncate_log
from hil.errors import ConfigError, HilError, TransportError

__all__ = ["DEFAULT_RECORDING", "TARGET_FRAMES_PER_S", "DemoResult", "auto_speed", "demo", "free_tcp_port",
           "free_udp_port", "private_group", "register", "run", "truncate_log"]

#: Replay rate the default ``--speed`` aims at [frames/s] (service capacity: ~4,000 frames/s on a Xeon,
#: ~1,200–1,900 on a 2-core AMD EPYC, where a backlog waits in the service's receive queue).
TARGET_FRAMES_PER_S = 2000.0
#: How long the service waits for more frames after the replay before it finishes its files [s].
IDLE_EXIT_S = 3.0
#: Default wait for the service to become ready [s] (a cold numba cache compiles for about a minute).
READY_TIMEOUT_S = 300.0
_GROUP_PREFIX = "ff15:7079:7468:6f6e:6465:6d6f"  # python-can's default group's first 96 bits


def _repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


#: The shipped MAGSAT-like recording.
DEFAULT_RECORDING = _repo_root() / "recordings" / "magsat-1980-02-02"


# ------------------------------------------------------------------------------------ helpers


def free_udp_port() -> int:
    """A UDP port free right now on this host (IPv6 wildcard, as python-can's udp_multicast binds)."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    """A loopback TCP port free right now (for the service's zenoh listen endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def private_group(rng: random.Random | None = None) -> str:
    """A random transient site-local IPv6 multicast group ``ff15:7079:7468:6f6e:6465:6d6f:XXXX:XXXX``."""
    r = rng or random.Random()
    return f"{_GROUP_PREFIX}:{r.getrandbits(16):04x}:{r.getrandbits(16):04x}"


def auto_speed(frames_log: Path, frames_per_s: float = TARGET_FRAMES_PER_S) -> float:
    """The replay speed that sends ``frames_per_s`` on average: ``frames_per_s · (t_last − t_first)/(n − 1)``
    (``t`` the log's timestamps, ``n`` its frames)."""
    t0, t1, n = log_times(frames_log)
    if n < 2 or not t1 > t0:
        return 1.0
    return frames_per_s * (t1 - t0) / (n - 1)


def _pct(values: Sequence[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    k = min(len(v) - 1, max(0, int(math.ceil(q / 100.0 * len(v))) - 1))
    return v[k]


class _Child:
    """A child process with its output in a log file; :meth:`stop` escalates signal by signal."""

    def __init__(self, name: str, cmd: Sequence[str], log_path: Path,
                 env: dict[str, str] | None = None) -> None:
        self.name = name
        self.cmd = list(cmd)
        self.log_path = log_path
        self._fh: IO[bytes] = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        full_env = None if env is None else {**os.environ, **env}
        self.proc = subprocess.Popen(self.cmd, stdout=self._fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=full_env, start_new_session=True)

    def running(self) -> bool:
        return self.proc.poll() is None

    def stop(self, first: signal.Signals = signal.SIGTERM, grace_s: float = 10.0) -> int:
        """Send ``first``, then SIGTERM, then SIGKILL, each after ``grace_s`` without exit; the exit code."""
        for sig in (first, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                continue
        rc = self.proc.wait()
        if not self._fh.closed:
            self._fh.close()
        return rc

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


class _Board:
    """What the zenoh callbacks (zenoh's threads) hand to the main thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.n_states = 0
        self.seq_gaps = 0
        self._next_seq: int | None = None
        self.zenoh_ms: list[float] = []
        self.last_state: dict[str, Any] | None = None
        self.last_health: dict[str, Any] | None = None
        self.alive: list[str] = []

    def on_state(self, rec: dict[str, Any]) -> None:
        pub = rec.get("pub") or {}
        with self.lock:
            self.n_states += 1
            seq = pub.get("seq")
            if isinstance(seq, int):
                if self._next_seq is not None and seq != self._next_seq:
                    self.seq_gaps += 1
                self._next_seq = seq + 1
            t_pub, t_rx = pub.get("t_unix_s"), pub.get("rx_unix_s")
            if isinstance(t_pub, (int, float)) and isinstance(t_rx, (int, float)):
                self.zenoh_ms.append((t_rx - t_pub) * 1e3)
            self.last_state = rec

    def on_health(self, rec: dict[str, Any]) -> None:
        with self.lock:
            self.last_health = rec

    def on_alive(self, name: str) -> None:
        with self.lock:
            self.alive.append(name)


class _Bar:
    """One progress line: states received over zenoh of the samples expected."""

    def __init__(self, stream: TextIO, total: int, quiet: bool) -> None:
        self.stream = stream
        self.total = max(1, total)
        self.quiet = quiet
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self._t_line = -math.inf

    def draw(self, board: _Board, phase: str, final: bool = False) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if not self.tty and not final and now - self._t_line < 5.0:
            return
        self._t_line = now
        with board.lock:
            n = board.n_states
            st = board.last_state
        frac = min(1.0, n / self.total)
        width = 30
        bar = "#" * int(frac * width)
        el = now - self.t0
        extra = ""
        if st is not None:
            sig = st.get("sigma_pos_m")
            t = st.get("time_utc", "")
            extra = f"  {t[:16]}Z" if isinstance(t, str) and t else ""
            if isinstance(sig, (int, float)):
                extra += f"  sigma {sig / 1e3:7.3f} km"
        text = (f"hil demo [{bar:<{width}}] {100 * frac:5.1f}% {n}/{self.total} states  {phase}{extra}  "
                f"{el:5.1f} s")
        if self.tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


@dataclass
class DemoResult:
    """What the demo measured (also printed as its summary table)."""

    scenario: str
    out_dir: Path
    mcap_path: Path
    rrd_path: Path
    interface: str
    channel: str
    port: int | None
    speed: float
    frames_sent: int
    samples_expected: int
    health: dict[str, Any]
    review: dict[str, Any]
    final_error: dict[str, Any] | None
    states_over_zenoh: int
    zenoh_seq_gaps: int
    zenoh_latency_ms: dict[str, float | None]
    ready_s: float
    replay_s: float
    wall_s: float
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


# ------------------------------------------------------------------------------------ the run


@dataclass
class _Bus:
    """The CAN bus the service and the player share: python-can interface, channel, UDP port."""

    interface: str
    channel: str | None
    port: int | None
    serve_args: list[str]
    play_env: dict[str, str]

    def describe(self) -> str:
        port = f" port {self.port}" if self.port is not None else ""
        return f"{self.interface} {self.channel or ''}{port}"


def _bus(interface: str | None, channel: str | None, out: Path) -> _Bus:
    """The bus to replay over: the given interface, or vcan0 where SocketCAN works, else a private
    UDP-multicast group on a free port (written to ``out/can.ini`` for the service)."""
    if interface is None:
        from hil.vcan import default_can_interface

        interface, default_ch = default_can_interface()
        if channel is None and interface == "socketcan":
            channel = default_ch
    if interface == "udp_multicast":
        channel = channel or private_group()
        port = free_udp_port()
        ini = out / "can.ini"
        ini.write_text(f"[default]\ninterface = udp_multicast\nchannel = {channel}\nport = {port}\n")
        play_env = {"CAN_CONFIG": json.dumps({"port": port})}  # firmware-sim play has no --port flag
        return _Bus(interface, channel, port, ["--can-config", str(ini)], play_env)
    serve_args = ["--interface", interface] + (["--channel", channel] if channel else [])
    return _Bus(interface, channel, None, serve_args, {})


def _check_recording(rec: Path, duration_h: float | None, speed: float | None) -> None:
    for name in ("frames.log", "scenario.toml"):
        if not (rec / name).is_file():
            raise ConfigError(f"recording {rec}: no {name} (a directory written by `firmware-sim generate`)",
                              key="recording")
    if duration_h is not None and not duration_h > 0:
        raise ConfigError(f"--duration-h must be > 0, got {duration_h}", key="duration_h")
    if speed is not None and not speed > 0:
        raise ConfigError(f"--speed must be > 0, got {speed}", key="speed")


def _wait_ready(service: _Child, watcher: Any, timeout_s: float) -> None:
    """Block until the service answers on zenoh; TransportError when it exits or times out first."""
    deadline = time.monotonic() + timeout_s
    while not watcher.wait_alive(0.25):
        if not service.running():
            raise TransportError(f"hil serve exited ({service.proc.returncode}) before it was ready; "
                                 f"{service.log_path}:\n{service.tail()}")
        if time.monotonic() > deadline:
            raise TransportError(f"hil serve not ready within {timeout_s:g} s; "
                                 f"{service.log_path}:\n{service.tail()}")


def _replay(player: _Child, board: _Board, bar: _Bar, budget_s: float) -> None:
    """Wait for the player to finish, drawing progress; TransportError when it fails or overruns."""
    t_play = time.monotonic()
    while player.running():
        bar.draw(board, "replaying")
        if time.monotonic() - t_play > budget_s:
            raise TransportError(f"firmware-sim play did not finish within {budget_s:.0f} s")
        time.sleep(0.2)
    if player.proc.returncode != 0:
        raise TransportError(f"firmware-sim play exited {player.proc.returncode}; {player.log_path}:\n"
                             f"{player.tail()}")
    player.stop()


def _finish(service: _Child, board: _Board, bar: _Bar, problems: list[str]) -> None:
    """Let the service work off its backlog and stop by itself (idle exit).

    Frames wait in its receive queue when the replay outruns the filter: wait while states keep coming,
    give up after 60 s without one and stop it with SIGINT (it then finishes its files)."""
    t_progress, n_seen = time.monotonic(), board.n_states
    while service.running():
        bar.draw(board, "finishing")
        if board.n_states != n_seen:
            t_progress, n_seen = time.monotonic(), board.n_states
        if time.monotonic() - t_progress > 60.0 + IDLE_EXIT_S:
            problems.append("the service did not stop by itself after the replay; stopped with SIGINT")
            break
        time.sleep(0.2)
    rc = service.stop(signal.SIGINT, grace_s=30.0)
    bar.draw(board, "done", final=True)
    if rc != 0:
        raise TransportError(f"hil serve exited {rc}; {service.log_path}:\n{service.tail()}")


def demo(recording: Path = DEFAULT_RECORDING, *, out_dir: Path | None = None, speed: float | None = None,
         duration_h: float | None = None, interface: str | None = None, channel: str | None = None,
         ready_timeout_s: float = READY_TIMEOUT_S, quiet: bool = False,
         stream: TextIO | None = None) -> DemoResult:
    """Run the demo (module docstring); blocking.  Raises :class:`~hil.errors.ConfigError` for a bad
    recording or option and :class:`~hil.errors.TransportError` when a child process fails."""
    from hil.io.zenoh_io import ZenohWatcher, zenoh_config
    from hil.scenario import load_scenario

    w0 = time.monotonic()
    err = stream if stream is not None else sys.stderr
    rec = Path(recording)
    _check_recording(rec, duration_h, speed)
    scenario = load_scenario(rec / "scenario.toml")
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out = Path(out_dir) if out_dir is not None else Path("runs") / f"demo-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    frames = rec / "frames.log"
    if duration_h is not None:
        frames = out / "frames.log"
        truncate_log(rec / "frames.log", frames, duration_h)
    t_first, t_last, n_frames = log_times(frames)
    if n_frames == 0:
        raise ConfigError(f"{frames}: no frames", key="recording")
    samples_expected = n_frames // 5
    replay_speed = speed if speed is not None else auto_speed(frames)
    bus = _bus(interface, channel, out)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    mcap, rrd = out / "run.mcap", out / "run.rrd"
    truth = rec / "truth.csv"
    py = sys.executable
    serve_cmd = [py, "-m", "hil.cli", "serve", *bus.serve_args, "--scenario", str(rec / "scenario.toml"),
                 "--mcap", str(mcap), "--rrd", str(rrd), "--zenoh-listen", endpoint,
                 "--idle-exit", f"{IDLE_EXIT_S:g}", "--spacecraft", scenario.name]
    if truth.is_file():
        serve_cmd += ["--truth", str(truth)]
    play_cmd = [py, "-m", "firmware_sim.cli", "play", str(frames), "--interface", bus.interface,
                "--speed", repr(replay_speed), "--quiet"]
    if bus.channel:
        play_cmd += ["--channel", bus.channel]
    if not quiet:
        err.write(f"hil demo: {scenario.name}: {n_frames} frames ({(t_last - t_first) / 3600:.1f} h) at "
                  f"{replay_speed:g}x over {bus.describe()}; outputs in {out}\n")
        err.write("hil demo: starting the service (the first run compiles the filter: about a minute)\n")
        err.flush()
    board = _Board()
    children: list[_Child] = []
    watcher: Any = None
    old_term = None
    if threading.current_thread() is threading.main_thread():
        def _on_term(_sig: int, _frame: FrameType | None) -> None:
            raise KeyboardInterrupt
        old_term = signal.signal(signal.SIGTERM, _on_term)
    problems: list[str] = []
    ready_s = replay_s = 0.0
    try:
        service = _Child("hil serve", serve_cmd, out / "serve.log")
        children.append(service)
        watcher = ZenohWatcher(zenoh_config(listen=[], connect=[endpoint], role="watch"), scenario.name,
                               on_state=board.on_state, on_health=board.on_health, on_alive=board.on_alive)
        _wait_ready(service, watcher, ready_timeout_s)
        ready_s = time.monotonic() - w0
        bar = _Bar(err, samples_expected, quiet)
        t_play = time.monotonic()
        player = _Child("firmware-sim play", play_cmd, out / "play.log", env=bus.play_env)
        children.append(player)
        _replay(player, board, bar, 60.0 + 3.0 * (t_last - t_first) / replay_speed)
        replay_s = time.monotonic() - t_play
        _finish(service, board, bar, problems)
    finally:
        for ch in reversed(children):  # the player first, then the service (SIGINT: finish the files)
            ch.stop(signal.SIGINT if ch.name == "hil serve" else signal.SIGTERM, grace_s=15.0)
        if watcher is not None:
            watcher.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return _result(scenario.name, out, mcap, rrd, bus.interface, str(bus.channel or ""), bus.port,
                   replay_speed, n_frames, samples_expected, board, ready_s, replay_s, time.monotonic() - w0,
                   problems)


def _result(name: str, out: Path, mcap: Path, rrd: Path, interface: str, channel: str, port: int | None,
            speed: float, n_frames: int, samples_expected: int, board: _Board, ready_s: float,
            replay_s: float, wall_s: float, problems: list[str]) -> DemoResult:
    from hil.io.mcap_sink import read_mcap
    from hil.review import review_stats

    res = read_mcap(mcap, topics={"/health", "/estimate/error"})
    if not res.finished:
        problems.append(f"{mcap} has no summary (the service did not finish it)")
    health = res.topics.get("/health", [{}])[-1]
    errors = res.topics.get("/estimate/error", [])
    review = review_stats(mcap) if errors else {}
    final = errors[-1] if errors else None
    c = health.get("counters", {})
    if c.get("frames", 0) != n_frames:
        problems.append(f"the service received {c.get('frames', 0)} of {n_frames} frames "
                        "(try a lower --speed)")
    if c.get("samples_processed", 0) != samples_expected:
        problems.append(f"{c.get('samples_processed', 0)} of {samples_expected} samples processed")
    if board.n_states != c.get("samples_processed", 0):
        problems.append(f"{board.n_states} states received over zenoh of {c.get('samples_processed', 0)}")
    lat: dict[str, float | None] = {"p50": _pct(board.zenoh_ms, 50), "p99": _pct(board.zenoh_ms, 99)}
    return DemoResult(name, out, mcap, rrd, interface, channel, port, speed, n_frames, samples_expected,
                      health, review, final, board.n_states, board.seq_gaps, lat, ready_s, replay_s, wall_s,
                      problems)


def _fmt(x: Any, spec: str = ".3f", unit: str = "") -> str:
    if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x):
        return f"{x:{spec}}{unit}"
    return "-"


def summary_lines(r: DemoResult) -> list[str]:
    """The summary table of a :class:`DemoResult`."""
    c = r.health.get("counters", {})
    rej = r.health.get("rejects", {})
    gate = r.health.get("gate_rejects", {})
    lat = r.health.get("latency_total_ms", {})
    rv = r.review
    w = rv.get("window_h") or [math.nan, math.nan]
    fe = r.final_error or {}

    def row(k: str, v: str) -> str:
        return f"  {k:<24} {v}"

    bus = f"{r.interface} {r.channel}" + (f" port {r.port}" if r.port is not None else "")
    out = [f"hil demo: {r.scenario}, replayed at {r.speed:g}x over {bus}",
           row("frames", f"sent {r.frames_sent}, received {c.get('frames', 0)} "
                         f"(lost {r.frames_sent - int(c.get('frames', 0))})"),
           row("samples", f"{c.get('samples_decoded', 0)} decoded, {c.get('samples_processed', 0)} processed "
                          f"of {r.samples_expected}; updates accepted {c.get('updates_accepted', 0)}, "
                          f"gated {sum(gate.values()) if gate else 0}"
                          + (f" ({', '.join(f'{k} {v}' for k, v in sorted(gate.items()))})" if gate else "")),
           row("input rejects", ", ".join(f"{k} {v}" for k, v in sorted(rej.items())) if rej else "none"),
           row("states over zenoh", f"{r.states_over_zenoh} (sequence gaps {r.zenoh_seq_gaps})")]
    if "rx_backlog_max" in c:
        out.append(row("service receive queue", f"backlog max {c['rx_backlog_max']} frames, dropped "
                                                f"{c.get('rx_dropped', 0)} (frames waiting for the filter)"))
    if rv:
        out += [row(f"RSS error {w[0]:g}-{w[1]:g} h", f"mean {_fmt(rv.get('rss_mean_km'))} km, "
                    f"max {_fmt(rv.get('rss_max_km'))} km" + (f"  ({rv['window_note']})"
                                                              if rv.get("window_note") else "")),
                row("final error", f"RSS {_fmt(fe.get('rss_km'))} km (R/A/C "
                    f"{_fmt(fe.get('radial_km'), '+.3f')} {_fmt(fe.get('along_km'), '+.3f')} "
                    f"{_fmt(fe.get('cross_km'), '+.3f')} km) at "
                    f"{_fmt(fe.get('t_h'), '.2f')} h"),
                row("time to 5 km", _fmt(rv.get("time_to_5km_h"), ".2f", " h")
                    if rv.get("time_to_5km_h") is not None else "never below 5 km to the end"),
                row("NIS mean (window)", _fmt(rv.get("nis_mean"), ".2f"))]
    out += [row("latency, service", f"p50 {_fmt(lat.get('p50'), '.2f')} ms, "
                f"p99 {_fmt(lat.get('p99'), '.2f')} ms (frame received -> state recorded)"),
            row("latency, zenoh", f"p50 {_fmt(r.zenoh_latency_ms.get('p50'), '.2f')} ms, "
                f"p99 {_fmt(r.zenoh_latency_ms.get('p99'), '.2f')} ms (state put -> received here)"),
            row("wall time", f"{r.wall_s:.1f} s (service ready after {r.ready_s:.1f} s, "
                f"replay {r.replay_s:.1f} s)"),
            row("mcap", str(r.mcap_path)), row("rrd", str(r.rrd_path)),
            row("look at it", f"hil review {r.mcap_path}   |   python -m rerun {r.rrd_path}")]
    for p in r.problems:
        out.append(f"  PROBLEM: {p}")
    return out


# ------------------------------------------------------------------------------------ command line


def register(subparsers: Any) -> None:
    """Add ``hil demo`` to the ``hil`` command line."""
    p = subparsers.add_parser("demo", help="replay the shipped MAGSAT-like recording through the service "
                              "over a real bus; summary and MCAP/RRD paths", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recording", type=Path, default=DEFAULT_RECORDING, metavar="DIR",
                   help="recording directory (default: recordings/magsat-1980-02-02)")
    p.add_argument("--speed", type=float, default=None,
                   help=f"replay speed factor (default: {TARGET_FRAMES_PER_S:g} frames/s, "
                        "4800x for 12 s samples)")
    p.add_argument("--duration-h", type=float, default=None, metavar="H",
                   help="replay only the first H hours of the recording")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output directory (default: runs/demo-<UTC time>/)")
    p.add_argument("--interface", default=None,
                   help="python-can interface (default: socketcan if vcan0 is up, else udp_multicast)")
    p.add_argument("--channel", default=None,
                   help="bus channel (default: vcan0, or a private udp_multicast group)")
    p.add_argument("--ready-timeout", type=float, default=READY_TIMEOUT_S, metavar="S",
                   help=f"wait this long for the service to be ready (default {READY_TIMEOUT_S:g} s)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil demo`` (0: every frame and sample made it; 1: see the PROBLEM lines)."""
    res = demo(args.recording, out_dir=args.out, speed=args.speed, duration_h=args.duration_h,
               interface=args.interface, channel=args.channel, ready_timeout_s=args.ready_timeout,
               quiet=args.quiet)
    if args.json:
        obj = {k: (str(v) if isinstance(v, Path) else v) for k, v in res.__dict__.items()}
        obj["ok"] = res.ok
        print(json.dumps(obj, default=str))
    else:
        print("\n".join(summary_lines(res)), flush=True)
    if not res.ok:
        raise HilError("; ".join(res.problems))
    return 0

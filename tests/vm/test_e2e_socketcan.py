"""The service end to end over real SocketCAN (VM stage only: ``.ci/vm/run-stage.sh``, HIL_IN_VM=1).

front end (``firmware-sim play --interface socketcan``) → vcan0 → ``hil serve --interface socketcan``
→ a zenoh subscriber process and the MCAP, with can-utils ``candump -L vcan0`` recording the bus
alongside: its log must hold exactly the frames the service recorded on ``/can/frames``.  Then the
same recording replayed by can-utils ``canplayer`` must be accepted too (every sample processed).

The guest's CPU is emulated (TCG): everything is ~10–30× slower than on the host, so the recording
is short — the first 20 minutes of the shipped MAGSAT-like recording (101 samples at 12 s, 505
frames; cut, not generated: generating a truth orbit in the guest takes minutes) — and the replays
slow (~100 frames/s).  The guest's CPU model differs from the host's, so the host's own numba cache
does not apply here: ``.ci/vm/run-stage.sh`` compiles the kernels on the host for a generic x86-64
CPU before the boot and runs the guest with ``NUMBA_CPU_NAME=generic``, so the services load them
(with ``HIL_VM_PRECOMPILE=0`` they compile in the guest instead, 500–700 s before "ready").

Nothing here prints: in the guest pytest's capture files live on the 9p-mounted /tmp, where
truncating an unlinked file fails (ENOENT), so any captured output would break the run.  The
measured numbers go to ``<HIL_VM_OUT>/e2e-socketcan/metrics.json`` instead.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from _vmutil import VM_MARKS, Background, Candump, canplayer, frame_key, out_dir, require_can_up, wait_for

from hil.io.mcap_sink import read_mcap

pytestmark = VM_MARKS

PY = sys.executable
CHANNEL = "vcan0"
#: The shipped recording and how much of it is replayed [h].
RECORDING = Path(__file__).resolve().parents[2] / "recordings" / "magsat-1980-02-02"
DURATION_H = 20.0 / 60.0
N_SAMPLES = 101
N_FRAMES = 5 * N_SAMPLES
#: ~100 frames/s for 12 s samples: 505 frames in about 5 s.
SPEED = 240.0
#: Emulated CPU: imports and loading the numba cache take long here, and a compile in the guest
#: (``HIL_VM_PRECOMPILE=0``) took 500–700 s before "ready" on an AMD EPYC host.
READY_TIMEOUT_S = 900.0
RUN_TIMEOUT_S = 300.0
#: The service publishes with zenoh's DROP congestion control (hil.io.zenoh_io): a put that finds
#: the transmit queue full is dropped after a wait.  On the emulated CPU the guest's zenoh threads,
#: the replay, candump and the subscriber share the vCPUs, and states were lost there (the second
#: state of the run, in two stage runs; in the second with a wait of 1 s instead of 1 ms).  What
#: this test checks is the path, not the guest's speed, so its service overrides the publishers'
#: congestion control to BLOCK (zenoh's ``qos/publication`` overwrite): the service's publisher
#: thread then waits for a slot, and the filter, which hands the records over to that thread,
#: does not.  The second state was lost once with BLOCK too; the subscriber (a ZenohWatcher) then
#: still imported its decoder in zenoh's callback thread on the first record, which takes seconds
#: on this CPU, and now imports it before it subscribes.  Which of the two lost it is not known.
ZENOH_CONFIG = ('{qos: {publication: [{key_exprs: ["hil/**"], config: {congestion_control: "block"}}]}}\n')
SUBSCRIBER = r"""
import json, signal, sys, threading
from hil.io.zenoh_io import ZenohWatcher, zenoh_config
endpoint, out, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
got = []
stop = threading.Event()
for sig in (signal.SIGINT, signal.SIGTERM):  # stopped early: still write what arrived
    signal.signal(sig, lambda *a: stop.set())
def on_state(rec):
    got.append({"seq": rec["pub"]["seq"], "time_utc": rec["time_utc"], "r": rec["r_j2000_m"]})
    if len(got) >= n:
        stop.set()
w = ZenohWatcher(zenoh_config(listen=[], connect=[endpoint], role="watch"), "*", on_state=on_state)
if not w.wait_alive(600.0):
    sys.exit("subscriber: no estimator alive")
open(out + ".ready", "w").close()
stop.wait(600.0)
w.close()
json.dump(got, open(out, "w"))
"""


@pytest.fixture(scope="module")
def rec() -> Path:
    """The first 20 minutes of the shipped recording: frames.log cut at a sample boundary, the
    scenario, the truth rows of those samples."""
    from hil.demo import truncate_log

    d = out_dir("e2e-rec")
    assert truncate_log(RECORDING / "frames.log", d / "frames.log", DURATION_H) == N_FRAMES
    (d / "scenario.toml").write_bytes((RECORDING / "scenario.toml").read_bytes())
    lines = (RECORDING / "truth.csv").read_text().splitlines()
    (d / "truth.csv").write_text("\n".join(lines[: 1 + N_SAMPLES]) + "\n")
    return d


def _err(bg: Background) -> str:
    """The stderr file of a background process (also after it was stopped)."""
    return bg.stderr_path.read_text(errors="replace")


def _free_tcp_port() -> int:
    from hil.demo import free_tcp_port

    return free_tcp_port()


def _start_serve(out: Path, rec: Path, name: str, channel: str, *extra: str) -> Background:
    cmd = [PY, "-m", "hil.cli", "serve", "--interface", "socketcan", "--channel", channel,
           "--scenario", str(rec / "scenario.toml"), "--truth", str(rec / "truth.csv"),
           "--mcap", str(out / f"{name}.mcap"), "--rrd", str(out / f"{name}.rrd"), "--idle-exit", "5", *extra]
    return Background(cmd, out / name, grace_s=30.0)


def _wait_ready(bg: Background) -> Background:
    try:
        wait_for(lambda: "hil serve: ready" in _err(bg) or not bg.running(), READY_TIMEOUT_S, poll_s=0.5)
    except BaseException:
        bg.stop()
        raise
    assert bg.running(), _err(bg)
    return bg


@pytest.fixture(scope="module")
def canplayer_service(rec: Path) -> Iterator[tuple[Background, Path]]:
    """The second test's service, on its own vcan1, started early: in the emulated guest a service
    needs minutes to import and load its kernels, so the two start-ups overlap.  Their compilations
    take turns (hil._jit_cache.serialise_compiles): what one compiled, the other loads."""
    from hil.vcan import vcan_down, vcan_up

    vcan_up("vcan1")
    out = out_dir("e2e-canplayer")
    bg = _start_serve(out, rec, "serve", "vcan1", "--no-zenoh")
    try:
        yield bg, out
    finally:
        bg.stop()
        vcan_down("vcan1")


def _wait(bg: Background, timeout_s: float = RUN_TIMEOUT_S) -> int:
    deadline = time.monotonic() + timeout_s
    while bg.running() and time.monotonic() < deadline:
        time.sleep(0.2)
    return bg.stop()


def test_front_end_to_service_to_zenoh_and_mcap_with_candump_alongside(
        rec: Path, canplayer_service: tuple[Background, Path]) -> None:
    require_can_up(CHANNEL)
    out = out_dir("e2e-socketcan")
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    dump = Candump(CHANNEL, out / "candump")
    serve = sub = None
    try:
        zcfg = out / "zenoh.json5"
        zcfg.write_text(ZENOH_CONFIG)
        serve = _wait_ready(_start_serve(out, rec, "serve", CHANNEL, "--zenoh-listen", ep,
                                         "--zenoh-config", str(zcfg)))
        sub_out = out / "sub.json"
        sub = Background([PY, "-c", SUBSCRIBER, ep, str(sub_out), str(N_SAMPLES)], out / "sub")
        # the subscriber imports zenoh and opens its session on the emulated CPU too: the service's budget
        ready = wait_for(lambda: Path(str(sub_out) + ".ready").exists() or not sub.running(), READY_TIMEOUT_S,
                         poll_s=0.2)
        assert ready, f"the subscriber did not declare its subscription: {_err(sub)}"
        assert sub.running(), _err(sub)
        time.sleep(1.0)  # the subscription's declaration reaches the service
        t0 = time.monotonic()
        play = Background([PY, "-m", "firmware_sim.cli", "play", str(rec / "frames.log"), "--interface",
                           "socketcan", "--channel", CHANNEL, "--speed", str(SPEED)], out / "play")
        assert _wait(play) == 0, _err(play)
        t_play = time.monotonic() - t0
        sub_done = wait_for(lambda: not sub.running(), RUN_TIMEOUT_S, poll_s=0.2)
        assert _wait(serve) == 0, _err(serve)
    finally:
        for bg in (sub, serve):
            if bg is not None:
                bg.stop()
        dump.stop()
    states: list[dict[str, Any]] = json.loads(sub_out.read_text()) if sub_out.exists() else []
    seqs = [s["seq"] for s in states]
    missing = sorted(set(range(N_SAMPLES)) - set(seqs))
    assert sub_done, f"subscriber still waiting for states: {len(states)} arrived, missing seq {missing}"
    res = read_mcap(out / "serve.mcap")
    assert res.finished
    c = res.topics["/health"][-1]["counters"]
    assert c["frames"] == N_FRAMES and c["samples_processed"] == N_SAMPLES and c["rejects_total"] == 0
    n = {k: len(v) for k, v in res.topics.items()}
    for topic in ("/mag/sample", "/estimate/state", "/estimate/residual", "/truth/state", "/estimate/error"):
        assert n[topic] == N_SAMPLES, topic
    assert seqs == list(range(N_SAMPLES))  # every state over zenoh, in order
    assert [s["r"] for s in states] == [m["r_j2000_m"] for m in res.topics["/estimate/state"]]
    # candump saw exactly the frames the service recorded (ID, data, in order)
    import base64

    dumped = [frame_key(m) for m in dump.frames()]
    recorded = [(f["id"], False, f["dlc"], base64.b64decode(f["data"])) for f in res.topics["/can/frames"]]
    assert len(dumped) == N_FRAMES and dumped == recorded
    lat = res.topics["/health"][-1]["latency_total_ms"]
    ready = next(ln for ln in _err(serve).splitlines() if "hil serve: ready" in ln)
    (out / "metrics.json").write_text(json.dumps({"replay_s": t_play, "frames": N_FRAMES, "latency_ms": lat,
                                                  "ready_line": ready}))


def test_a_canplayer_replay_is_accepted(rec: Path, canplayer_service: tuple[Background, Path]) -> None:
    require_can_up(CHANNEL)
    serve, out = canplayer_service
    _wait_ready(serve)
    # -t: ignore the log's 12 s gaps, send with a 10 ms gap per frame (~100 frames/s); the log's
    # frames were logged on vcan0, canplayer writes them on vcan1 (WRITE_IF=LOG_IF)
    canplayer(rec / "frames.log", ("vcan1=vcan0",), "-t", "-g", "10", timeout_s=RUN_TIMEOUT_S)
    rc = _wait(serve)
    assert rc == 0, _err(serve)
    res = read_mcap(out / "serve.mcap")
    c = res.topics["/health"][-1]["counters"]
    assert c["frames"] == N_FRAMES and c["samples_processed"] == N_SAMPLES and c["rejects_total"] == 0
    assert len(res.topics["/estimate/error"]) == N_SAMPLES

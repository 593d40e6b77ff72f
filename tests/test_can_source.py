"""Live CAN receive (hil.io.can_source): in-process on ``virtual``, across processes on
``udp_multicast`` with the real player, filters, configuration, clean shutdown.

Every bus, loop and subprocess is started here and closed after; waits are bounded.  The
udp_multicast tests use their own group and a free port so parallel runs do not hear each other.
"""

from __future__ import annotations

import asyncio
import os
import random
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from hil.can.candump import write_log
from hil.can.codec import MagSample, RejectReason, SampleAssembler, encode_sample, encode_stream
from hil.errors import ConfigError, TransportError
from hil.io.can_source import CanBusConfig, CanSource, RxFrame, can_bus_config, parse_can_filters

ROOT = Path(__file__).resolve().parents[1]
T0_UNIX = 946_728_000.0


def samples(n: int, dt_s: float = 1.0) -> list[MagSample]:
    rng = np.random.default_rng(1)
    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])
    return [MagSample(i, T0_UNIX + dt_s * i, rng.uniform(-5e4, 5e4, 3), q) for i in range(n)]


def frames_of(ss: list[MagSample]) -> list[tuple[int, bytes]]:
    return [f for s in ss for f in encode_sample(s)]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::1", 0))
        return int(s.getsockname()[1])


def unique_channel() -> str:
    return f"test-{uuid.uuid4().hex[:12]}"


async def collect(src: CanSource, n: int, timeout_s: float) -> list[RxFrame]:
    out: list[RxFrame] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        f = await src.recv(remaining)
        if f is not None:
            out.append(f)
    return out


# ------------------------------------------------------------------ virtual, in process


def test_virtual_receives_frames_in_order_with_timestamps_and_flags() -> None:
    ch = unique_channel()
    ss = samples(40)
    sent = frames_of(ss)

    async def main() -> tuple[list[RxFrame], float, float, dict[str, int | str]]:
        async with CanSource(can_bus_config("virtual", ch)) as src:
            tx = can.Bus(interface="virtual", channel=ch)
            try:
                t_a = time.time()
                for k, (fid, data) in enumerate(sent):
                    tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
                    if k == 17:
                        tx.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, dlc=8))
                    if k == 33:
                        tx.send(can.Message(arbitration_id=0x101, is_remote_frame=True, dlc=8,
                                            is_extended_id=False))
                t_b = time.time()
                got = await collect(src, len(sent) + 2, 10.0)
            finally:
                tx.shutdown()
            return got, t_a, t_b, src.stats()

    got, t_a, t_b, stats = asyncio.run(main())
    assert len(got) == len(sent) + 2
    plain = [f for f in got if not f.is_special]
    assert [(f.arbitration_id, f.data) for f in plain] == sent, "frames lost or reordered"
    assert all(f.dlc == 8 and f.message is not None for f in plain)
    err = [i for i, f in enumerate(got) if f.is_error_frame]
    rtr = [i for i, f in enumerate(got) if f.is_remote_frame]
    assert err == [18] and rtr == [35], "error/remote frames not passed through at their place"
    assert stats["n_frames"] == len(sent) + 2
    assert stats["n_error_frames"] == 1 and stats["n_remote_frames"] == 1
    t = np.array([f.t_rx for f in got])
    assert (np.diff(t) >= 0).all() and t[0] >= t_a - 1e-3 and t[-1] <= t_b + 1e-3
    mono = np.array([f.t_mono_ns for f in got])
    assert (np.diff(mono) >= 0).all()
    # the decoder takes the frames as they come: every sample back, the two oddities rejected
    asm = SampleAssembler(timeout_s=None)
    events = [e for f in got for e in asm.push_message(f.message)]
    decoded = [e for e in events if isinstance(e, MagSample)]
    assert asm.counts[RejectReason.ERROR_FRAME] == 2
    assert len(decoded) == len(ss) and all(a.close_to(b) for a, b in zip(decoded, ss, strict=True))


def test_filters_are_honoured() -> None:
    ch = unique_channel()
    sent = frames_of(samples(10))

    async def main(flt: str) -> list[RxFrame]:
        src = CanSource(can_bus_config("virtual", ch, filters=flt))
        src.start()
        tx = can.Bus(interface="virtual", channel=ch)
        try:
            for fid, data in sent:
                tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            tx.send(can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=True))
            got = await collect(src, 1000, 0.5)
        finally:
            tx.shutdown()
            src.close()
        return got

    only_time = asyncio.run(main("101:7FF"))  # python-can: no "extended" key matches both ID kinds
    assert [(f.arbitration_id, f.is_extended_id) for f in only_time] == [(0x101, False)] * 10 + \
        [(0x101, True)]
    two = asyncio.run(main('[{"can_id": "0x102", "can_mask": "0x7FE", "extended": false}]'))  # 0x102, 0x103
    assert [f.arbitration_id for f in two] == [0x102, 0x103] * 10


def test_close_ends_iteration_and_shuts_the_bus_down() -> None:
    ch = unique_channel()

    async def main() -> tuple[float, CanSource]:
        src = CanSource(can_bus_config("virtual", ch))
        src.start()

        async def consume() -> int:
            n = 0
            async for _f in src:
                n += 1
            return n

        task = asyncio.create_task(consume())
        await asyncio.sleep(0.05)
        t0 = time.monotonic()
        src.close()
        n = await asyncio.wait_for(task, 5.0)
        assert n == 0
        src.close()  # idempotent
        with pytest.raises(StopAsyncIteration):
            await src.recv(0.1)
        return time.monotonic() - t0, src

    dt, src = asyncio.run(main())
    assert dt < 2.0
    assert src.bus._is_shutdown
    assert src._thread is not None and not src._thread.is_alive()


def test_borrowed_bus_is_left_open_and_queued_frames_are_delivered_before_the_end() -> None:
    ch = unique_channel()
    bus = can.Bus(interface="virtual", channel=ch)
    tx = can.Bus(interface="virtual", channel=ch)

    async def main() -> list[RxFrame]:
        src = CanSource(bus)
        src.start()
        with pytest.raises(TransportError, match="another CanSource"):  # one reader per bus
            CanSource(bus).start()
        for i in range(5):
            tx.send(can.Message(arbitration_id=0x100 + i, data=bytes(8), is_extended_id=False))
        await asyncio.sleep(0.3)  # let them reach the queue
        src.close()
        got = [f async for f in src]
        again = CanSource(bus)  # closed: the bus may be read again
        again.start()
        again.close()
        return got

    try:
        got = asyncio.run(main())
        assert [f.arbitration_id for f in got] == [0x100, 0x101, 0x102, 0x103, 0x104]
        assert not bus._is_shutdown
    finally:
        tx.shutdown()
        bus.shutdown()


def test_a_full_queue_drops_new_frames_and_counts_them() -> None:
    ch = unique_channel()
    tx = can.Bus(interface="virtual", channel=ch)

    async def main() -> tuple[list[RxFrame], dict[str, object], int]:
        src = CanSource(can_bus_config("virtual", ch), max_backlog=10)
        src.start()
        for i in range(50):  # nobody takes frames yet: the queue fills, the rest is dropped
            tx.send(can.Message(arbitration_id=0x100 + i, data=bytes(8), is_extended_id=False))
        wait = time.monotonic() + 10.0
        while src.n_dropped < 40 and time.monotonic() < wait:
            await asyncio.sleep(0.05)
        first = await collect(src, 10, 5.0)
        tx.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))  # room again
        later = await collect(src, 1, 5.0)
        backlog_after = src.backlog
        src.close()
        return first + later, src.stats(), backlog_after

    try:
        got, stats, backlog_after = asyncio.run(main())
    finally:
        tx.shutdown()
    assert [f.arbitration_id for f in got] == [0x100 + i for i in range(10)] + [0x7F0]  # the oldest kept
    assert stats["n_dropped"] == 40 and stats["backlog_max"] == 10 and stats["backlog_limit"] == 10
    assert backlog_after == 0
    bus = can.Bus(interface="virtual", channel=unique_channel())
    try:
        with pytest.raises(ValueError, match="max_backlog"):
            CanSource(bus, max_backlog=0)
    finally:
        bus.shutdown()


# ------------------------------------------------------------------ udp_multicast, across processes

SENDER = r"""
import sys
from firmware_sim.player import play_log
path, group, port, speed = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
st = play_log(path, "udp_multicast", group, speed=speed, quiet=True, bus_kwargs={"port": port})
print(st.sent, flush=True)
"""


def test_udp_multicast_across_processes_with_the_player(tmp_path: Path) -> None:
    ss = samples(100, dt_s=1.0)
    log = tmp_path / "frames.log"
    write_log(log, encode_stream(ss))
    group = f"ff15:7079:7468:6f6e:6465:6d6f:{random.randrange(1, 0xFFFF):x}:{random.randrange(1, 0xFFFF):x}"
    port = free_udp_port()

    async def main() -> tuple[list[RxFrame], str]:
        async with CanSource(can_bus_config("udp_multicast", group, port=port)) as src:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-c", SENDER, str(log), group, str(port), "200",
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"))
            try:
                got = await collect(src, 500, 30.0)
                out, err = await asyncio.wait_for(proc.communicate(), 30.0)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            return got, out.decode() + err.decode()

    got, text = asyncio.run(main())
    assert text.strip() == "500", text
    assert len(got) == 500, f"{500 - len(got)} frames lost"
    asm = SampleAssembler(timeout_s=None)
    events = [e for f in got for e in asm.push(f.arbitration_id, f.data, f.dlc, f.t_rx)]
    decoded = [e for e in events if isinstance(e, MagSample)]
    assert asm.n_rejects == 0, [(str(e.reason), e.detail) for e in events if not isinstance(e, MagSample)]
    assert len(decoded) == 100 and all(a.close_to(b) for a, b in zip(decoded, ss, strict=True))
    t = np.array([f.t_rx for f in got])
    starts = t[::5]
    # kernel receive timestamps: increasing, paced at 1 s / 200 = 5 ms per sample
    assert (np.diff(t) >= 0).all()
    assert np.median(np.diff(starts)) == pytest.approx(1.0 / 200, abs=2e-3)
    assert abs(t[-1] - time.time()) < 30.0


def test_a_consumer_slower_than_the_bus_loses_nothing(tmp_path: Path) -> None:
    """The event loop also runs the filter: frames that arrive while it is busy must wait in the
    source's queue, not in the kernel's receive buffer, which overflows silently.

    The player sends 3,000 frames at up to 2,000 frames/s; the consumer holds the loop 2 ms per frame
    (a filter taking 500 frames/s), so when the replay ends most frames are still to be taken.  The
    socket's buffer is cut to 256 KiB (~500 frames, a quarter of a second of the replay: room for a
    loaded machine's scheduling, far short of the backlog of more than 1,000 frames that must wait in
    the source's queue).  A source that read one frame per pass
    of the loop, and only when its queue was empty (python-can's ``Notifier(loop=...)``, as an earlier
    version did), lost most of them here.
    """
    from hil.serve import enlarge_rx_buffer

    n = 3000
    ss = samples(n // 5, dt_s=1.0)
    log = tmp_path / "frames.log"
    write_log(log, encode_stream(ss))
    group = f"ff15:7079:7468:6f6e:6465:6d6f:{random.randrange(1, 0xFFFF):x}:{random.randrange(1, 0xFFFF):x}"
    port = free_udp_port()

    async def main() -> tuple[list[RxFrame], str, dict]:
        async with CanSource(can_bus_config("udp_multicast", group, port=port)) as src:
            assert enlarge_rx_buffer(src.bus, 1 << 18) is not None
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-c", SENDER, str(log), group, str(port), "400",
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"))
            got: list[RxFrame] = []
            try:
                deadline = time.monotonic() + 60.0
                while len(got) < n and time.monotonic() < deadline:
                    f = await src.recv(3.0)
                    if f is None:
                        break  # quiet for 3 s: whatever was lost is lost
                    got.append(f)
                    t_busy = time.perf_counter()
                    while time.perf_counter() - t_busy < 2e-3:  # the "filter", holding the loop
                        pass
                out, err = await asyncio.wait_for(proc.communicate(), 30.0)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            return got, out.decode() + err.decode(), src.stats()

    got, text, st = asyncio.run(main())
    assert text.strip() == str(n), text
    assert len(got) == n, f"{n - len(got)} frames lost; {st}"
    assert st["n_dropped"] == 0 and st["backlog_max"] > 1000  # the backlog was real, and it waited here
    asm = SampleAssembler(timeout_s=None)
    events = [e for f in got for e in asm.push(f.arbitration_id, f.data, f.dlc, f.t_rx)]
    assert asm.n_rejects == 0 and sum(isinstance(e, MagSample) for e in events) == n // 5


# ------------------------------------------------------------------ configuration


def test_config_file_and_flags(tmp_path: Path) -> None:
    ini = tmp_path / "can.ini"
    ini.write_text('[default]\ninterface = virtual\nchannel = benchbus\nbitrate = 500000\n'
                   'can_filters = [{"can_id": "0x100", "can_mask": "0x7F8"}]\n'
                   '[other]\ninterface = udp_multicast\nport = 43999\nchannel = ff15::1\n')
    cfg = can_bus_config(config_file=ini)
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("virtual", "benchbus", 500000)
    assert cfg.filters == ({"can_id": 0x100, "can_mask": 0x7F8},)
    assert cfg.source == str(ini)
    flagged = can_bus_config(channel="mine", config_file=ini)  # flags win over the file
    assert flagged.channel == "mine" and flagged.interface == "virtual"
    other = can_bus_config(config_file=ini, section="other")  # python-can layers it over [default]
    assert other.interface == "udp_multicast" and other.extra == {"port": 43999}
    assert other.channel == "ff15::1" and other.bitrate == 500000
    udp = tmp_path / "udp.ini"
    udp.write_text("[default]\ninterface = udp_multicast\n")
    assert can_bus_config(config_file=udp).channel == "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"
    assert can_bus_config("virtual").channel == "vcan0"
    assert isinstance(can_bus_config(), CanBusConfig)  # default interface picked, no error


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        can_bus_config(config_file=tmp_path / "nope.ini")
    ini = tmp_path / "a.ini"
    ini.write_text("[bench]\ninterface = virtual\n")
    with pytest.raises(ConfigError, match=r"no \[default\] section.*bench"):
        can_bus_config(config_file=ini)
    with pytest.raises(ConfigError, match="unknown CAN interface 'vcan'") as ei:
        can_bus_config("vcan")
    assert ei.value.key == "interface"
    bad = tmp_path / "b.ini"
    bad.write_text("[default]\ninterface = nosuchbus\n")
    with pytest.raises(ConfigError, match="nosuchbus"):
        can_bus_config(config_file=bad)
    for spec in ("101", "zz:7FF", "[{\"can_id\": 1}]", "[{\"can_id\": 1, \"can_mask\": 2, \"x\": 3}]",
                 "[{\"can_id\": 1, \"can_mask\": 536870912}]", "[1, 2]", "{not json"):
        with pytest.raises(ConfigError) as ei:
            parse_can_filters(spec if not spec.startswith("{") else "[" + spec)
        assert ei.value.key == "can_filters", spec
    assert parse_can_filters("101:7FF, 200:700") == [{"can_id": 0x101, "can_mask": 0x7FF},
                                                     {"can_id": 0x200, "can_mask": 0x700}]
    with pytest.raises(ConfigError, match="bitrate"):
        can_bus_config("virtual", bitrate=-5)


def test_unopenable_bus_is_a_transport_error() -> None:
    from hil.vcan import af_can_available

    if af_can_available():
        pytest.skip("this kernel has SocketCAN; the failure path needs one without it")
    with pytest.raises(TransportError, match="socketcan"):
        CanSource(can_bus_config("socketcan", "vcan0"))

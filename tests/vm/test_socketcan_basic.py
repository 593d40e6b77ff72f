"""Real SocketCAN on vcan0 (VM stage only): python-can buses, candump -L recording, canplayer replay.

These prove the transport the service relies on (docs/guide/socketcan.md): python-can's ``socketcan``
interface between two sockets, can-utils ``candump -L`` recording what python-can sent (and python-can reading
that recording back), and ``canplayer -I FILE WRITE_IF=LOG_IF`` replaying a candump-format file,
including the ``frames.log`` that ``hil.can.candump`` writes, onto vcan0.
"""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest
from _vmutil import (
    VM_MARKS,
    Candump,
    canplayer,
    frame_key,
    open_bus,
    out_dir,
    recv_all,
    require_can_up,
    send_frames,
    wait_for,
)

from hil.vcan import af_can_available

pytestmark = VM_MARKS

CHANNEL = "vcan0"


def _frames() -> list[can.Message]:
    """Standard and extended IDs at the edges of their ranges, DLC 0..8, varied payloads."""
    frames = [can.Message(arbitration_id=i, is_extended_id=False, data=bytes(range(i % 9)))
              for i in (0x000, 0x001, 0x123, 0x456, 0x7FF)]
    frames += [can.Message(arbitration_id=i, is_extended_id=True, data=bytes([0xA5] * n))
               for n, i in enumerate((0x00000000, 0x00000800, 0x1ABCDE0F, 0x1FFFFFFF))]
    frames += [can.Message(arbitration_id=0x100 + k, is_extended_id=False,
                           data=k.to_bytes(2, "big") + bytes([0xFF, 0x00, k & 0xFF, 0x55, 0xAA, 0x01]))
               for k in range(40)]
    return frames


def _write_candump(path: Path, frames: list[can.Message], t0_s: float, dt_s: float, iface: str) -> None:
    """A candump -L file written by hand (the format: ``(SSSSSSSSSS.UUUUUU) IFACE ID#HEX``)."""
    with open(path, "w", encoding="ascii") as fh:
        for k, m in enumerate(frames):
            us = round((t0_s + k * dt_s) * 1e6)
            ident = f"{m.arbitration_id:08X}" if m.is_extended_id else f"{m.arbitration_id:03X}"
            sec, usec = divmod(us, 1_000_000)
            fh.write(f"({sec:010d}.{usec:06d}) {iface} {ident}#{bytes(m.data).hex().upper()}\n")


def test_vcan0_is_up_and_af_can_works() -> None:
    require_can_up(CHANNEL)
    assert af_can_available()


def test_send_receive_between_two_buses() -> None:
    sent = _frames()
    with open_bus(CHANNEL) as tx, open_bus(CHANNEL) as rx:
        t_before = time.time()
        assert send_frames(tx, sent) == len(sent)
        got = recv_all(rx, len(sent), timeout_s=5.0)
        t_after = time.time()
        assert [frame_key(m) for m in got] == [frame_key(m) for m in sent]
        assert all(m.channel == CHANNEL for m in got)
        stamps = [m.timestamp for m in got]
        assert stamps == sorted(stamps)
        assert t_before - 0.01 <= stamps[0] and stamps[-1] <= t_after + 0.01
        # The sender does not hear itself (receive_own_messages defaults to False) ...
        assert tx.recv(timeout=0.2) is None
        assert rx.recv(timeout=0.05) is None
    # ... unless asked to.
    with open_bus(CHANNEL, receive_own_messages=True) as echo:
        echo.send(sent[2])
        back = echo.recv(timeout=2.0)
        assert back is not None and frame_key(back) == frame_key(sent[2])


def test_candump_records_what_python_can_sent() -> None:
    out = out_dir("candump_record")
    sent = _frames()
    with Candump(CHANNEL, out / "candump") as dump, open_bus(CHANNEL) as tx:
        t_before = time.time()
        send_frames(tx, sent, gap_s=0.001)
        t_after = time.time()
        ids = {f"{m.arbitration_id:08X}#" if m.is_extended_id else f"{m.arbitration_id:03X}#" for m in sent}
        # candump flushes each frame: wait until the last one is in the file.
        last = sent[-1]
        last_text = f" {last.arbitration_id:03X}#{bytes(last.data).hex().upper()}"
        assert wait_for(lambda: last_text in dump.log_path.read_text(), timeout_s=5.0)
    assert dump.proc.returncode is not None
    got = dump.frames()
    assert [frame_key(m) for m in got] == [frame_key(m) for m in sent]
    assert all(m.channel == CHANNEL for m in got)
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)
    assert t_before - 0.01 <= stamps[0] and stamps[-1] <= t_after + 0.01
    lines = [ln for ln in dump.log_path.read_text().splitlines() if "1FFFFFFE#" not in ln]
    assert len(lines) == len(sent)
    assert all(ln.startswith("(") and f") {CHANNEL} " in ln and ln.split()[2].split("#")[0] + "#" in ids
               for ln in lines)


def test_canplayer_replays_a_candump_file_with_its_gaps() -> None:
    out = out_dir("canplayer_replay")
    frames = _frames()[:10]
    dt_s = 0.010
    log = out / "ten.log"
    _write_candump(log, frames, t0_s=1_580_000_000.0, dt_s=dt_s, iface=CHANNEL)
    with open_bus(CHANNEL) as rx:
        canplayer(log, [f"{CHANNEL}={CHANNEL}"])
        got = recv_all(rx, len(frames), timeout_s=5.0)
    assert [frame_key(m) for m in got] == [frame_key(m) for m in frames]
    # canplayer reproduces the logged spacing: 9 gaps of 10 ms (lower bound: it sleeps until each
    # frame's offset; upper bounds would only measure the emulated machine's jitter).
    span_s = got[-1].timestamp - got[0].timestamp
    assert span_s >= 0.8 * 9 * dt_s, span_s


def test_canplayer_maps_the_logged_interface() -> None:
    """``vcan0=can0``: frames logged on can0 (absent here) are written to vcan0."""
    out = out_dir("canplayer_map")
    frames = _frames()[5:15]
    log = out / "from_can0.log"
    _write_candump(log, frames, t0_s=1_000.0, dt_s=0.001, iface="can0")
    with pytest.raises(RuntimeError, match="exited"):
        canplayer(log, [])  # no assignment: canplayer wants can0 itself
    with open_bus(CHANNEL) as rx:
        canplayer(log, [f"{CHANNEL}=can0"])
        got = recv_all(rx, len(frames), timeout_s=5.0)
    assert [frame_key(m) for m in got] == [frame_key(m) for m in frames]


def test_firmware_sim_frames_log_replays_with_canplayer() -> None:
    """The ``frames.log`` writer of the CAN interface (docs/guide/can.md) produces what canplayer replays."""
    candump = pytest.importorskip("hil.can.candump")
    out = out_dir("frames_log")
    frames = _frames()[:12]
    log = out / "frames.log"
    n = candump.write_log(log, [(100.0 + 0.002 * k, m.arbitration_id, bytes(m.data))
                                for k, m in enumerate(frames)], channel=CHANNEL)
    assert n == len(frames)
    with open_bus(CHANNEL) as rx:
        canplayer(log, [f"{CHANNEL}={CHANNEL}"])
        got = recv_all(rx, len(frames), timeout_s=5.0)
    # frames.log carries no extended flag: IDs above 0x7FF are written with 8 digits (extended).
    def pairs(msgs: list[can.Message]) -> list[tuple[int, bytes]]:
        return [(m.arbitration_id, bytes(m.data)) for m in msgs]

    assert pairs(got) == pairs(frames)
    assert [m.is_extended_id for m in got] == [m.arbitration_id > 0x7FF for m in frames]

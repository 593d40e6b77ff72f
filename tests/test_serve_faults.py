"""``hil serve`` under every kind of bad input of docs/guide/service.md, live over a cross-process bus.

The front end injects the faults itself (``firmware-sim play --faults``, :mod:`firmware_sim.faults`:
drop, dup, reorder, crc, dlc, unknown id, nan, saturated, freeze, jump) at explicit, well separated
places, so each fault has exactly one expected outcome (the mapping of the faults module's
docstring).  Then three old samples are replayed (time tags out of order) and an error frame, a
remote frame and an extended-ID frame are sent.  The service must finish, count and record every
one with its reason — ``/mag/reject`` and the final ``/health`` — matching the fault ledger, take the
jump to its NIS gate, and otherwise estimate exactly what ``hil estimate`` does on the same frames.
"""

from __future__ import annotations

import subprocess
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import (
    FAST,
    PY,
    RUN_TIMEOUT_S,
    Bus,
    Procs,
    free_port,
    make_recording,
    play,
    play_cmd,
    serve_cmd,
    start_serve,
    states_equal,
    wait_exit,
)

from hil.io.mcap_sink import read_mcap

#: Processes and networks end to end: not in ``pytest -m "not slow"`` (docs/guide/testing.md).
pytestmark = pytest.mark.slow

#: Frame indices (of the clean stream, 5 per sample) and sample indices, far apart.  Sample 200's
#: frames are 1000..1004, so reorder=@1001 swaps its 2nd and 3rd frame.
SPEC = ("drop=@502,dup=@753,reorder=@1001,crc=@1252,dlc=@1503,unknown=@1750,nan=@120,sat=@170,"
        "freeze=380:3,jump=5040:3000,seed=7")
#: What the decoder reports for one fault of each frame-level / rate kind (firmware_sim.faults).
ONE_FAULT = {
    "drop": {"incomplete_sample": 1},
    "dup": {"duplicate_frame": 1},
    "reorder": {"frame_out_of_order": 1, "incomplete_sample": 1},
    "crc": {"bad_crc": 1, "incomplete_sample": 1},
    "dlc": {"wrong_dlc": 1, "incomplete_sample": 1},
    "unknown": {"unknown_id": 1},
    "nan": {"nan_value": 1},
    "sat": {"saturated": 1},
}
FREEZE_N = 3  # freeze=380:3 → 2 counter_repeat + 1 counter_gap
OLD_SAMPLES = (10, 11, 12)  # replayed after the end: time tags out of order
#: Sends an error frame, a remote frame and an extended-ID frame on the bus (argv: group, port).
SPECIALS = r"""
import sys, can, can.interfaces.udp_multicast
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], port=int(sys.argv[2]))
bus.send(can.Message(arbitration_id=0x101, is_error_frame=True, is_extended_id=False, data=b""))
bus.send(can.Message(arbitration_id=0x101, is_remote_frame=True, is_extended_id=False, dlc=8))
bus.send(can.Message(arbitration_id=0x18FF0101, is_extended_id=True, data=bytes(8)))
bus.shutdown()
"""


def _expected(ledger: Counter[str]) -> Counter[str]:
    exp: Counter[str] = Counter()
    for kind, n in ledger.items():
        for reason, k in ONE_FAULT.get(kind, {}).items():
            exp[reason] += n * k
    exp["counter_repeat"] += ledger["freeze"] * (FREEZE_N - 1)
    exp["counter_gap"] += ledger["freeze"]
    return exp


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    from firmware_sim.faults import FaultSpec
    from firmware_sim.generate import frames_with_faults
    from hil.can.candump import read_log, write_log

    d = tmp_path_factory.mktemp("faults")
    rec = make_recording(d)
    # the ledger of exactly what `play --faults SPEC` injects (deterministic, seeded)
    clean = list(read_log(rec / "frames.log"))
    frames, ledger = frames_with_faults(clean, FaultSpec.parse(SPEC))
    off = d / "offline"
    off.mkdir()
    write_log(off / "frames.log", frames)
    old = d / "old.log"
    write_log(old, [f for f in clean if f.t_s >= clean[5 * OLD_SAMPLES[0]].t_s][: 5 * len(OLD_SAMPLES)])
    for name in ("scenario.toml", "truth.csv"):
        (off / name).write_bytes((rec / name).read_bytes())
    pr = Procs(d)
    try:
        bus = Bus.private()
        mcap = d / "serve" / "run.mcap"
        serve = start_serve(pr, "serve", serve_cmd(rec, bus, d, mcap, "--idle-exit", "3",
                                                   zenoh=f"tcp/127.0.0.1:{free_port()}"))
        loud = [c for c in play_cmd(rec / "frames.log", bus, FAST, "--faults", SPEC) if c != "--quiet"]
        cp = subprocess.run(loud, env=bus.player_env(), capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                            check=False)
        assert cp.returncode == 0, cp.stderr
        play(old, bus, FAST)
        sp = subprocess.run([PY, "-c", SPECIALS, bus.group, str(bus.port)], capture_output=True, text=True,
                            timeout=30, check=False)
        assert sp.returncode == 0, sp.stderr
        assert wait_exit(serve) == 0, pr.text("serve")
        yield {"dir": d, "rec": rec, "off": off, "mcap": mcap, "ledger": Counter(ledger), "player": cp.stderr,
               "clean": clean}
    finally:
        pr.close()


def test_the_ledger_is_what_the_spec_asked_for(faulty: dict[str, Any]) -> None:
    led = faulty["ledger"]
    assert led == Counter({k: 1 for k in ("drop", "dup", "reorder", "crc", "dlc", "unknown", "nan", "sat",
                                          "freeze", "jump")})
    assert "faults injected:" in faulty["player"]  # the front end reported them too
    for kind in led:
        assert f"{kind} 1" in faulty["player"]


def test_every_fault_counted_and_recorded_with_its_reason(faulty: dict[str, Any]) -> None:
    res = read_mcap(faulty["mcap"])
    assert res.finished
    rejects = res.topics["/mag/reject"]
    got = Counter(r["reason"] for r in rejects)
    exp = _expected(faulty["ledger"])
    exp["time_out_of_order"] += len(OLD_SAMPLES)
    exp["counter_gap"] += 1  # the counter jumps back to the old samples'
    exp["error_frame"] += 2  # the error frame and the remote frame
    exp["unknown_id"] += 1  # the extended-ID frame
    assert got == exp
    health = res.topics["/health"][-1]
    assert health["event"] == "close"
    assert Counter(health["rejects"]) == exp and health["counters"]["rejects_total"] == sum(exp.values())
    for r in rejects:  # each with a reason, a detail and who decided
        assert r["detail"] and r["source"] in ("decoder", "pipeline")
    # where: the NaN and the saturated sample are the ones the ledger names
    t = [f.t_s for f in faulty["clean"][::5]]
    from hil.io.schemas import iso_utc

    by = {r["reason"]: r for r in rejects}
    assert by["nan_value"]["time_utc"] == iso_utc(t[120])
    assert by["saturated"]["time_utc"] == iso_utc(t[170])
    assert sorted(r["time_utc"] for r in rejects if r["reason"] == "time_out_of_order") == \
        [iso_utc(t[i]) for i in OLD_SAMPLES]
    c = health["counters"]
    assert c["samples_processed"] == 451 - 4 - 1 - 1 - (FREEZE_N - 1)  # incomplete, nan, sat, repeats


def test_the_jump_goes_to_the_nis_gate(faulty: dict[str, Any]) -> None:
    res = read_mcap(faulty["mcap"])
    gated = [r for r in res.topics["/estimate/residual"] if not r["accepted"]]
    t_first = faulty["clean"][0].t_s
    from hil.io.schemas import iso_utc

    assert [(r["time_utc"], r["reason"]) for r in gated] == \
        [(iso_utc(t_first + 5040.0), "nis_above_threshold")]
    assert gated[0]["nis"] > 1000.0 > gated[0]["threshold"]
    assert res.topics["/health"][-1]["gate_rejects"] == {"nis_above_threshold": 1}


def test_live_equals_offline_on_the_faulty_frames(faulty: dict[str, Any], tmp_path: Path) -> None:
    from hil.estimate import estimate

    estimate(faulty["off"], mcap_path=tmp_path / "off.mcap", rrd_path=None)
    live = read_mcap(faulty["mcap"]).topics
    offline = read_mcap(tmp_path / "off.mcap").topics
    states_equal(live["/estimate/state"], offline["/estimate/state"])
    assert live["/estimate/residual"] == offline["/estimate/residual"]
    extra = Counter({"time_out_of_order": len(OLD_SAMPLES), "counter_gap": 1, "error_frame": 2,
                     "unknown_id": 1})
    assert Counter(r["reason"] for r in live["/mag/reject"]) == \
        Counter(r["reason"] for r in offline["/mag/reject"]) + extra

"""The fault matrix of docs/guide/service.md, end to end through ``hil estimate`` (the Pipeline with its MCAP
sink).

Each row of §8 that concerns the input stream and the filter, injected into the first 160 real
samples of the shipped recording (``firmware_sim.faults.FaultInjector`` at explicit indices, and
time-tag faults by hand), with the count each must produce derived from the decoder's documented
rules (``firmware_sim/faults.py`` docstring, ``SampleAssembler`` rules), not from a previous run:

=========================  ======================================  ==================================
§8 row                     injection                               expected record(s)
=========================  ======================================  ==================================
wrong DLC                  frame 5·40+2 truncated                  wrong_dlc 1 + incomplete_sample 1
unknown ID                 foreign frame after 5·45+1              unknown_id 1
bad CRC                    one bit of frame 5·50+3 flipped         bad_crc 1 + incomplete_sample 1
incomplete sample          frame 5·55+4 dropped                    incomplete_sample 1
counter gap                all five frames of sample 60 dropped    counter_gap 1
duplicate frame            frame 5·65+2 sent twice                 duplicate_frame 1
out-of-order frame         frames 5·70+1, +2 swapped               frame_out_of_order 1 + incomplete 1
counter repeat             samples 75, 76 carry one counter        counter_repeat 1 + counter_gap 1
NaN value                  one field axis of sample 80 NaN         nan_value 1
saturated value            one field axis of sample 85 saturated   saturated 1
duplicate time tag         sample 110 has sample 109's tag         time_duplicate 1
out-of-order time tag      sample 120 has sample 100's tag         time_out_of_order 1
measurement jump/outlier   +2000 nT along B at sample 130          one residual gated (NIS), recorded
=========================  ======================================  ==================================

Every reject is counted (pipeline counters, final ``/health``) and recorded on ``/mag/reject``
with its reason; no faulty sample reaches the filter (samples processed = 160 − 10); the clean
samples are all processed.  Also: a forced covariance repair (a resumed snapshot whose P is not
positive definite) is repaired and flagged (``/health`` ``repairs``), and a bad scenario is exit
code 2 with the key named.  (Zenoh peer loss and signals are the service's: tests/test_serve_*.py.)
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_sim.faults import FaultInjector
from hil.can.candump import read_log, write_log
from hil.can.codec import FRAME_SPACING_S, MagSample, SampleAssembler
from hil.cli import main as hil_main
from hil.estimate import estimate
from hil.estimation.setup import build_filter
from hil.io.mcap_sink import McapSink, read_topics
from hil.pipeline import Pipeline
from hil.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
REC = ROOT / "recordings" / "magsat-1980-02-02"
N = 160
JUMP_SAMPLE, JUMP_NT = 130, 2000.0

SPEC = ("dlc=@202,unknown=@226,crc=@253,drop=@279/300/301/302/303/304,dup=@327,reorder=@351,"
        "freeze=75:2,nan=@80,sat=@85,seed=7," f"jump={JUMP_SAMPLE * 12}:{JUMP_NT:g}")
EXPECTED = {"wrong_dlc": 1, "unknown_id": 1, "bad_crc": 1, "incomplete_sample": 4, "counter_gap": 2,
            "duplicate_frame": 1, "frame_out_of_order": 1, "counter_repeat": 1, "nan_value": 1,
            "saturated": 1, "time_duplicate": 1, "time_out_of_order": 1}
UNPROCESSED = 10  # samples 40, 50, 55, 60, 70, 76, 80, 85, 110, 120


def _scenario(**changes: Any) -> Scenario:
    """The recording's scenario, converged start (1 km, 1 m/s), no acquisition mode; gate as shipped."""
    base = load_scenario(REC / "scenario.toml")
    f = dataclasses.replace(base.filter, acquisition=False, initial_position_error_km=(1.0, -1.0, 1.0),
                            initial_velocity_error_m_s=(1.0, 1.0, -1.0), sigma_position_km=10.0,
                            sigma_velocity_m_s=10.0)
    f = dataclasses.replace(f, **changes)
    return dataclasses.replace(base, filter=f)


def _clean_samples(n: int) -> list[MagSample]:
    asm = SampleAssembler(timeout_s=None)
    out: list[MagSample] = []
    for fr in read_log(REC / "frames.log"):
        out += [e for e in asm.push(fr.arbitration_id, fr.data, None, fr.t_s) if isinstance(e, MagSample)]
        if len(out) >= n:
            return out[:n]
    raise AssertionError("recording too short")


def _recording(d: Path, scenario: Scenario, samples: list[MagSample], spec: str | None) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / "scenario.toml").write_text(scenario.to_toml(), encoding="utf-8")
    inj = FaultInjector(spec)
    write_log(d / "frames.log", inj.inject(samples, FRAME_SPACING_S))
    return d


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    samples = _clean_samples(N)
    samples[110] = samples[110].replace(t_unix_utc_s=samples[109].t_unix_utc_s)  # duplicate time tag
    samples[120] = samples[120].replace(t_unix_utc_s=samples[100].t_unix_utc_s)  # earlier time tag
    d = _recording(tmp_path_factory.mktemp("faults"), _scenario(), samples, SPEC)
    res = estimate(d, mcap_path=d / "run.mcap", rrd_path=None, truth=False)
    topics = read_topics(d / "run.mcap")
    return {"res": res, "topics": topics, "dir": d, "samples": samples}


def test_every_input_fault_is_counted_with_its_reason(faulty_run: dict[str, Any]) -> None:
    rejects = dict(faulty_run["res"].summary["rejects"])
    assert rejects == EXPECTED


def test_every_reject_is_recorded_in_mcap_with_its_reason(faulty_run: dict[str, Any]) -> None:
    topics = faulty_run["topics"]
    recorded = Counter(m["reason"] for m in topics["/mag/reject"])
    assert dict(recorded) == EXPECTED
    assert all(m["detail"] for m in topics["/mag/reject"])  # a human-readable why, every time
    health = [h for h in topics["/health"] if h["event"] == "close"][-1]
    assert health["rejects"] == EXPECTED
    assert health["counters"]["rejects_total"] == sum(EXPECTED.values())


def test_no_faulty_sample_reaches_the_filter_and_no_clean_one_is_lost(faulty_run: dict[str, Any]) -> None:
    c = faulty_run["res"].summary["counters"]
    assert c["samples_processed"] == N - UNPROCESSED
    states = faulty_run["topics"]["/estimate/state"]
    assert len(states) == N - UNPROCESSED
    bad_tags = {faulty_run["samples"][i].t_unix_utc_s for i in (40, 50, 55, 60, 70, 76, 80, 85)}
    tags = [s["timestamp"]["sec"] + s["timestamp"]["nsec"] * 1e-9 for s in states]
    assert not bad_tags & {round(t, 3) for t in tags}
    assert all(b > a for a, b in zip(tags, tags[1:], strict=False))  # the filter only moves forward
    assert all(math.isfinite(x) for s in states for x in s["r_j2000_m"])


def test_the_outlier_is_gated_and_recorded(faulty_run: dict[str, Any]) -> None:
    gate = faulty_run["res"].summary["gate_rejects"]
    assert sum(gate.values()) == 1, gate
    res = faulty_run["topics"]["/estimate/residual"]
    rejected = [r for r in res if not r["accepted"]]
    assert len(rejected) == 1
    r = rejected[0]
    t_jump = faulty_run["samples"][JUMP_SAMPLE].t_unix_utc_s
    assert r["timestamp"]["sec"] + r["timestamp"]["nsec"] * 1e-9 == pytest.approx(t_jump, abs=1e-3)
    # the innovation is the jump (the filter's |B| prediction is good to ~30 nT) and the NIS is far
    # above the gate: S ≈ (30 nT)² → NIS ≈ 2000²/900 ≈ 4400 ≫ 25
    assert r["innovation"][0] == pytest.approx(JUMP_NT, abs=200.0)
    assert r["nis"] > 25.0 and r["nis"] > r["threshold"]
    accepted = [x["nis"] for x in res if x["accepted"]]
    assert max(accepted) < 25.0


def test_a_forced_covariance_repair_is_flagged(tmp_path: Path) -> None:
    """A run resumed from a snapshot whose covariance is not positive definite (the x–y position
    correlation set to 2, impossible for a covariance): repaired, counted in ``/health`` ``repairs``
    and the run goes on with a positive definite P.  (In normal operation the paper's α, β, κ keep
    P̄ and P̂ positive semi-definite in exact arithmetic, so a repair needs rounding or bad input.)"""
    scenario = _scenario()
    samples = _clean_samples(80)
    d = _recording(tmp_path / "rep", scenario, samples, None)
    frames = [(fr.t_s, fr.arbitration_id, fr.data) for fr in read_log(d / "frames.log")]
    first = Pipeline(build_filter(scenario), scenario, [], rx_is_mission_time=True)
    first.run(frames[: 5 * 40])
    snap = first.snapshot()
    P = np.array(snap["filter"]["P"])
    P[0, 1] = P[1, 0] = 2.0 * math.sqrt(P[0, 0] * P[1, 1])
    snap["filter"]["P"] = P.tolist()
    mcap = McapSink(d / "run.mcap")
    second = Pipeline(build_filter(scenario), scenario, [mcap], rx_is_mission_time=True)
    second.restore(snap)
    assert dict(second.repairs) == {"set_state:eigenvalue": 1}
    second.run(frames[5 * 40:])
    assert second.counters["samples_processed"] == 80 and not second.rejects
    topics = read_topics(d / "run.mcap", {"/health", "/estimate/state"})
    health = [h for h in topics["/health"] if h["event"] == "close"][-1]
    assert health["repairs"] == {"set_state:eigenvalue": 1}
    final = topics["/estimate/state"][-1]
    n = int(final["n"])
    Pf = np.array(final["covariance"], dtype=float).reshape(n, n)
    sd = np.sqrt(np.diagonal(Pf))
    corr = Pf / np.outer(sd, sd)  # correlation space (P's entries span many decades)
    assert np.all(np.linalg.eigvalsh(0.5 * (corr + corr.T)) > 0.0)
    assert np.all(np.abs(corr[np.triu_indices(n, 1)]) < 1.0)


@pytest.mark.parametrize(("line", "key", "allowed"), [
    ("dynamic = \"E\"", "filter.dynamic", "dynamics"),       # unknown key: named, allowed keys listed
    ("type = \"pf\"", "filter.type", "ukf"),                  # bad value: named, allowed values listed
    ("gate_nis = -1.0", "filter.gate_nis", "gate_nis"),
])
def test_a_bad_scenario_is_exit_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  line: str, key: str, allowed: str) -> None:
    d = tmp_path / "bad"
    d.mkdir()
    text = (REC / "scenario.toml").read_text(encoding="utf-8")
    field = line.split(" = ")[0]
    lines = [ln for ln in text.splitlines() if not ln.startswith(field + " ")]
    i = lines.index("[filter]")
    lines.insert(i + 1, line)
    (d / "scenario.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    head = (REC / "frames.log").read_text(encoding="ascii")[:2000].rsplit("\n", 1)[0]
    (d / "frames.log").write_text(head + "\n", encoding="ascii")
    rc = hil_main(["estimate", str(d), "--no-mcap", "--no-rrd", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert key in err and allowed in err

"""Fault injection: every fault is seen by the decoder, with counts that match the injector's ledger."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.faults import BiasStep, FaultInjector, FaultSpec, Freeze, Jump, Rate
from hil.can.codec import (
    FRAMES_PER_SAMPLE,
    MagSample,
    Reject,
    RejectReason,
    SampleAssembler,
    TimedFrame,
    encode_stream,
)
from hil.errors import ConfigError

T0 = 946728000.0
DT_S = 12.0
N = 800  # samples: 4000 frames, 2.7 h at 12 s


def clean_samples(n: int = N) -> list[MagSample]:
    """A plausible field (|B| 20–50 µT varying along the orbit), fixed attitude, 12 s cadence."""
    k = np.arange(n)
    ph = 2 * np.pi * k * DT_S / 5800.0
    b = np.stack([30000 * np.cos(ph), 18000 * np.sin(ph), -25000 + 8000 * np.sin(2 * ph)], axis=1)
    q = [math.cos(0.2), 0.0, math.sin(0.2), 0.0]
    return [MagSample(i % 256, T0 + DT_S * i, b[i], q) for i in range(n)]


def decode(frames: list[TimedFrame]) -> tuple[list[MagSample], list[Reject], SampleAssembler]:
    asm = SampleAssembler(timeout_s=None)
    events = []
    for f in frames:
        events += asm.push(f.arbitration_id, f.data, len(f.data), f.t_s)
    events += asm.close()
    accepted = [e for e in events if isinstance(e, MagSample)]
    return accepted, [e for e in events if isinstance(e, Reject)], asm


def nonzero(asm: SampleAssembler) -> dict[str, int]:
    return {str(k): v for k, v in asm.counts.items() if v}


def run(spec: str) -> tuple[FaultInjector, list[MagSample], list[Reject], SampleAssembler]:
    inj = FaultInjector(spec)
    samples, rejects, asm = decode(inj.inject(clean_samples()))
    return inj, samples, rejects, asm


def affected_samples(inj: FaultInjector, kind: str) -> set[int]:
    return {e.sample_index for e in inj.ledger if e.kind == kind}


# ------------------------------------------------------------------------------------------- parsing


def test_parse_the_documented_example_and_round_trip() -> None:
    text = ("drop=0.01,dup=0.005,reorder=0.005,crc=0.002,dlc=0.001,"
            "bias_step=3600:x:50,jump=7200:200,freeze=100:5")
    spec = FaultSpec.parse(text)
    assert spec.drop == Rate(0.01) and spec.dlc == Rate(0.001)
    assert spec.bias_steps == (BiasStep(3600.0, 0, 50.0),)
    assert spec.jumps == (Jump(7200.0, 200.0, None),)
    assert spec.freezes == (Freeze(100, 5),)
    assert FaultSpec.parse(str(spec)) == spec
    idx = FaultSpec.parse("crc=@5/9/12,unknown=0.1,nan=@3,jump=10:-40:z,seed=4")
    assert idx.crc.at == frozenset({5, 9, 12}) and idx.jumps[0].axis == 2 and idx.seed == 4
    assert FaultSpec.parse(str(idx)) == idx
    assert FaultSpec.parse("").is_empty and FaultSpec.parse("none").is_empty and str(FaultSpec()) == "none"


@pytest.mark.parametrize(("text", "key"), [
    ("drop=1.5", "drop"), ("bogus=1", "bogus"), ("bias_step=10:w:5", "bias_step"), ("freeze=3", "freeze"),
    ("drop=0.6,dup=0.6", "faults"), ("drop", "drop"), ("drop=0.1,drop=0.2", "drop"), ("jump=1:2:3:4", "jump"),
])
def test_parse_errors_name_the_key(text: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        FaultSpec.parse(text)
    assert err.value.key == key


def test_deterministic_and_kinds_independent() -> None:
    samples = clean_samples(200)
    a = FaultInjector("drop=0.02,crc=0.01,seed=3").inject(samples)
    b = FaultInjector("drop=0.02,crc=0.01,seed=3").inject(samples)
    assert a == b
    assert a != FaultInjector("drop=0.02,crc=0.01,seed=4").inject(samples)
    inj1, inj2 = FaultInjector("drop=0.02,seed=3"), FaultInjector("drop=0.02,dup=0.03,nan=0.1,seed=3")
    inj1.inject(samples)
    inj2.inject(samples)
    drops = {e.frame_index for e in inj1.ledger if e.kind == "drop"}
    affected = {e.frame_index for e in inj2.ledger if e.kind == "drop"}
    assert drops and drops == affected  # adding other kinds does not move the drops


def test_no_faults_no_rejects() -> None:
    inj, samples, rejects, asm = run("none")
    assert not inj.ledger and not rejects and len(samples) == N


# ----------------------------------------------------------------------------------- frame level


def test_drop_gives_incomplete_samples() -> None:
    inj, samples, _, asm = run("drop=0.01,seed=1")
    hit = affected_samples(inj, "drop")
    per_sample = np.bincount([e.sample_index for e in inj.ledger], minlength=N)
    assert hit and per_sample.max() < FRAMES_PER_SAMPLE  # no sample lost whole (checked below)
    assert nonzero(asm) == {"incomplete_sample": len(hit)}
    assert len(samples) == N - len(hit)


def test_drop_of_a_whole_sample_gives_a_counter_gap() -> None:
    whole = "/".join(str(i) for i in range(5 * FRAMES_PER_SAMPLE, 6 * FRAMES_PER_SAMPLE))
    inj, samples, rejects, asm = run(f"drop=@{whole}")
    assert inj.counts()["drop"] == FRAMES_PER_SAMPLE
    assert nonzero(asm) == {"counter_gap": 1} and asm.n_missing_samples == 1
    assert len(samples) == N - 1 and 5 not in {round((s.t_unix_utc_s - T0) / DT_S) for s in samples}


def test_duplicate_frames() -> None:
    inj, samples, _, asm = run("dup=0.01,seed=2")
    assert inj.counts()["dup"] > 10
    assert nonzero(asm) == {"duplicate_frame": inj.counts()["dup"]}
    assert len(samples) == N


def test_reordered_frames() -> None:
    inj, samples, _, asm = run("reorder=0.01,seed=3")
    hit = affected_samples(inj, "reorder")
    n = inj.counts()["reorder"]
    assert n > 10
    assert nonzero(asm) == {"frame_out_of_order": n, "incomplete_sample": len(hit)}
    assert len(samples) == N - len(hit)


def test_reorder_across_a_sample_boundary() -> None:
    i = 7 * FRAMES_PER_SAMPLE - 1  # last frame of sample 6 swapped with the first of sample 7
    inj, samples, rejects, asm = run(f"reorder=@{i}")
    assert nonzero(asm) == {"frame_out_of_order": 1, "incomplete_sample": 1}
    assert [r.counter for r in rejects if r.reason == RejectReason.INCOMPLETE_SAMPLE] == [6]
    assert len(samples) == N - 1


def test_corrupted_crc() -> None:
    inj, samples, _, asm = run("crc=0.01,seed=4")
    hit = affected_samples(inj, "crc")
    assert nonzero(asm) == {"bad_crc": inj.counts()["crc"], "incomplete_sample": len(hit)}
    assert len(samples) == N - len(hit)


def test_wrong_dlc() -> None:
    inj, samples, _, asm = run("dlc=0.01,seed=5")
    hit = affected_samples(inj, "dlc")
    assert nonzero(asm) == {"wrong_dlc": inj.counts()["dlc"], "incomplete_sample": len(hit)}
    assert len(samples) == N - len(hit)


def test_unknown_id() -> None:
    inj, samples, _, asm = run("unknown=0.01,seed=6")
    assert inj.counts()["unknown"] > 10
    assert nonzero(asm) == {"unknown_id": inj.counts()["unknown"]}
    assert len(samples) == N


# ---------------------------------------------------------------------------------- sample level


def test_frozen_counter() -> None:
    inj, samples, rejects, asm = run("freeze=100:5")
    assert nonzero(asm) == {"counter_repeat": 4, "counter_gap": 1} and asm.n_missing_samples == 4
    rep = sorted(round((r.t_unix_utc_s - T0) / DT_S) for r in rejects  # type: ignore[operator]
                 if r.reason == RejectReason.COUNTER_REPEAT)
    assert rep == [101, 102, 103, 104]
    assert len(samples) == N - 4


@pytest.mark.parametrize(("kind", "reason"), [("nan", "nan_value"), ("sat", "saturated")])
def test_nan_and_saturated_values_are_flagged(kind: str, reason: str) -> None:
    inj, samples, rejects, asm = run(f"{kind}=0.02,seed=7")
    hit = affected_samples(inj, kind)
    assert len(hit) > 5
    assert nonzero(asm) == {reason: len(hit)}
    assert {round((r.t_unix_utc_s - T0) / DT_S) for r in rejects} == hit  # type: ignore[operator]
    assert len(samples) == N - len(hit)


def test_bias_step_passes_the_decoder_at_the_right_time() -> None:
    """Physical: the decoder passes it on (the filter's bias states / NIS gate deal with it)."""
    clean = clean_samples()
    inj, samples, rejects, asm = run("bias_step=3600:x:50,bias_step=7200:z:-20")
    assert not rejects and len(samples) == N
    t = np.array([s.t_unix_utc_s for s in samples]) - T0
    d = np.array([s.b_body_nT for s in samples]) - np.array([s.b_body_nT for s in clean])
    lsb = 0.01
    np.testing.assert_allclose(d[:, 0], np.where(t >= 3600, 50.0, 0.0), atol=lsb)
    np.testing.assert_allclose(d[:, 1], 0.0, atol=lsb)
    np.testing.assert_allclose(d[:, 2], np.where(t >= 7200, -20.0, 0.0), atol=lsb)
    assert [e.sample_index for e in inj.ledger] == [300, 600]


def test_field_jump_passes_the_decoder_at_one_sample() -> None:
    """A one-sample outlier: |B| changes by the jump size at the first sample at/after T only."""
    clean = clean_samples()
    inj, samples, rejects, asm = run("jump=7200:200,jump=1000:-30:y")
    assert not rejects and len(samples) == N
    mag = np.linalg.norm([s.b_body_nT for s in samples], axis=1)
    mag0 = np.linalg.norm([s.b_body_nT for s in clean], axis=1)
    i_mag = 600                       # 7200 s / 12 s
    i_y = math.ceil(1000 / DT_S)      # first sample at/after 1000 s
    dmag = mag - mag0
    assert dmag[i_mag] == pytest.approx(200.0, abs=0.02)
    by = np.array([s.b_body_nT[1] for s in samples]) - np.array([s.b_body_nT[1] for s in clean])
    assert by[i_y] == pytest.approx(-30.0, abs=0.01)
    others = np.delete(np.arange(N), [i_mag, i_y])
    assert np.abs(dmag[others]).max() < 0.02
    assert sorted(e.sample_index for e in inj.ledger) == sorted([i_mag, i_y])


# --------------------------------------------------------------------------------------- together


def test_all_faults_together_nothing_bad_passes() -> None:
    spec = ("drop=0.01,dup=0.005,reorder=0.005,crc=0.002,dlc=0.001,unknown=0.003,nan=0.005,sat=0.005,"
            "bias_step=3600:x:50,jump=7200:200,freeze=100:5,seed=11")
    clean = clean_samples()
    inj = FaultInjector(spec)
    faulty = inj.apply_samples(clean)
    frames = inj.apply_frames(encode_stream(faulty))
    samples, rejects, asm = decode(frames)
    c = inj.counts()
    # frame-level checks happen before any state: exact
    assert asm.counts[RejectReason.BAD_CRC] == c["crc"]
    assert asm.counts[RejectReason.WRONG_DLC] == c["dlc"]
    assert asm.counts[RejectReason.UNKNOWN_ID] == c["unknown"]
    # samples untouched by a damaging fault are all accepted, unchanged; damaged ones never are
    damaging = {"drop", "reorder", "crc", "dlc", "nan", "sat"}
    bad = {e.sample_index for e in inj.ledger if e.kind in damaging} | {101, 102, 103, 104}
    by_index = {round((s.t_unix_utc_s - T0) / DT_S): s for s in samples}
    assert len(by_index) == len(samples)
    assert set(by_index) == set(range(N)) - bad
    for i, s in by_index.items():
        assert s.close_to(faulty[i]), i
    assert asm.n_samples == len(samples)
    assert all(isinstance(r.reason, RejectReason) for r in rejects)

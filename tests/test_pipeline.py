"""The pipeline: frames → codec → validation → filter → records, with a small linear fake filter bundle.

The fake is a real :class:`~hil.estimation.ukf.UnscentedKalmanFilter` on a linear model (constant
velocity; the "field" in J2000 is K·r, seen in the body frame through the sample's attitude), so the
filter's answers are exact Kalman answers and the tests are about the pipeline: every sample once,
rejects with reasons, snapshot/restore, acquisition mode.  The fake is also used by
tests/test_mcap_rerun.py and tests/test_estimate_review.py.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import (
    EPOCH_UNIX,
    Collect,
    FakeBundle,
    fake_bundle,
    make_samples,
    scenario_text,
    truth_rv,
    write_frames,
)

from hil.can.codec import Status, encode_stream
from hil.io.frames_source import iter_frames
from hil.pipeline import Pipeline, RejectRecord, StateRecord
from hil.scenario import parse_scenario


def run_log(path: Path, scenario_src: str, bundle: FakeBundle | None = None,
            **kw: Any) -> tuple[Pipeline, Collect]:
    sc = parse_scenario(scenario_src)
    col = Collect()
    b = bundle or fake_bundle(sc.filter.resolved_measurement)
    p = Pipeline(b, sc, [col], rx_is_mission_time=True, **kw)
    p.run(iter_frames(path))
    return p, col


# ------------------------------------------------------------------------------ tests
def test_every_sample_processed_once_and_filter_converges(tmp_path: Path) -> None:
    n = 200
    samples = make_samples(n)
    write_frames(tmp_path / "frames.log", samples)
    p, col = run_log(tmp_path / "frames.log", scenario_text(), health_every=50)
    assert len(col.frames) == 5 * n and p.counters["frames"] == 5 * n
    assert [s.sample.counter for s in col.samples] == [s.counter for s in samples]
    assert len(col.states) == len(col.residuals) == n
    assert not col.rejects
    t = np.array([s.t_s for s in col.states])
    np.testing.assert_allclose(t, np.arange(n) * 10.0, atol=1e-6)  # one state per sample, in order
    assert p.counters["samples_processed"] == n == p.counters["updates_accepted"]
    # a linear-Gaussian filter: the final error is inside 4σ per axis, and σ shrank from 10 km
    last = col.states[-1]
    r_true, _ = truth_rv(np.array([last.t_s]))
    err = last.r_j2000_m - r_true[0]
    sig = np.sqrt(np.diag(last.P_rr_m2))
    assert np.all(np.abs(err) < 4 * sig), (err, sig)
    assert last.sigma_pos_m < 3000.0
    # health: every 50 samples + close; latency measured for every processed sample
    assert [h.event for h in col.health] == ["periodic"] * 4 + ["close"]
    assert col.health[-1].latency_total_ms["n"] == n and col.health[-1].latency_total_ms["max"] > 0
    assert col.closed == 1
    p.close()  # idempotent
    assert col.closed == 1


def test_scalar_measurement_uses_field_magnitude(tmp_path: Path) -> None:
    samples = make_samples(20)
    write_frames(tmp_path / "frames.log", samples)
    p, col = run_log(tmp_path / "frames.log", scenario_text(measurement="scalar"))
    assert len(col.residuals) == 20
    for res, s in zip(col.residuals, samples, strict=True):
        assert res.measured.shape == (1,)
        assert res.measured[0] == pytest.approx(float(np.linalg.norm(s.b_body_nT)), abs=0.01)


def test_injected_faults_are_rejected_with_reasons(tmp_path: Path) -> None:
    n = 60
    samples = make_samples(n)
    # frame indices (5 per sample): crc in sample 3, dlc in sample 7, unknown after a frame of 11,
    # dup in 15 (harmless), drop in 20; sample-level NaN in 30, saturated in 40
    spec = "crc=@16,dlc=@37,unknown=@57,dup=@77,drop=@101,nan=@30,sat=@40,seed=2"
    inj = write_frames(tmp_path / "frames.log", samples, spec)
    assert inj is not None
    p, col = run_log(tmp_path / "frames.log", scenario_text())
    reasons = [r.reason for r in col.rejects]
    assert reasons.count("bad_crc") == 1 and reasons.count("wrong_dlc") == 1
    assert reasons.count("unknown_id") == 1 and reasons.count("duplicate_frame") == 1
    assert reasons.count("nan_value") == 1 and reasons.count("saturated") == 1
    assert reasons.count("incomplete_sample") == 3  # crc, dlc, drop each break one sample
    assert all(r.source == "decoder" for r in col.rejects)
    # the broken samples never reached the filter; all others did, exactly once
    lost = {3, 7, 20, 30, 40}
    assert [s.counter for s in col.states] == [k for k in range(n) if k not in lost]
    assert p.rejects == {k: reasons.count(k) for k in set(reasons)}
    assert col.health[-1].rejects == dict(p.rejects)
    # the decoder's counts are the pipeline's
    assert sum(p.assembler.counts.values()) == len(col.rejects)


def test_status_flags_and_pipeline_checks(tmp_path: Path) -> None:
    status = {5: int(Status.SENSOR_FAULT), 6: int(Status.TIME_NOT_SYNCED), 7: int(Status.CALIBRATION_INVALID),
              8: int(Status.ATTITUDE_DEGRADED), 9: int(Status.TEMPERATURE_OUT_OF_RANGE)}
    samples = make_samples(15, status=status)
    # sample 10: attitude unknown (no-value quaternion + STATUS bit 1): vector model needs it
    samples[10] = samples[10].replace(q_body_from_j2000=np.full(4, np.nan), status=Status.ATTITUDE_INVALID)
    write_frames(tmp_path / "frames.log", samples)
    p, col = run_log(tmp_path / "frames.log", scenario_text())
    got = {r.counter: r.reason for r in col.rejects}
    assert got == {5: "sensor_fault", 6: "time_not_synced", 7: "calibration_invalid", 10: "attitude_invalid"}
    assert all(r.source == "pipeline" for r in col.rejects)
    assert p.flagged == {"attitude_degraded": 1, "temperature_out_of_range": 1}
    assert len(col.states) == 11
    # the scalar model needs no attitude: the same sample 10 is used there
    p2, col2 = run_log(tmp_path / "frames.log", scenario_text(measurement="scalar"))
    assert 10 in [s.counter for s in col2.states]


def test_step_rejects_time_order_against_filter_and_epoch() -> None:
    sc = parse_scenario(scenario_text())
    col = Collect()
    p = Pipeline(fake_bundle(), sc, [col])
    s = make_samples(3)
    assert isinstance(p.step(s[1]), StateRecord)
    assert p.step(s[1]).reason == "time_duplicate"  # type: ignore[union-attr]
    assert p.step(s[0]).reason == "time_out_of_order"  # type: ignore[union-attr]
    early = s[0].replace(t_unix_utc_s=EPOCH_UNIX - 60.0)
    p2 = Pipeline(fake_bundle(), sc, [])
    assert p2.step(early).reason == "before_epoch"  # type: ignore[union-attr]
    assert p.filter.t_s == pytest.approx(10.0)  # nothing moved the filter


def _split_run(tmp_path: Path, src: str, n: int, n_a: int) -> tuple[Collect, Collect, Pipeline, Pipeline]:
    samples = make_samples(n)
    write_frames(tmp_path / "all.log", samples)
    frames = list(iter_frames(tmp_path / "all.log"))
    sc = parse_scenario(src)
    kind = sc.filter.resolved_measurement
    full = Collect()
    p_full = Pipeline(fake_bundle(kind), sc, [full], rx_is_mission_time=True)
    p_full.run(frames)
    part_a = Collect()
    p_a = Pipeline(fake_bundle(kind), sc, [part_a], rx_is_mission_time=True)
    p_a.run(frames[: 5 * n_a], close=False)
    snap = json.loads(json.dumps(p_a.snapshot()))  # survives a JSON file
    part_b = Collect()
    p_b = Pipeline(fake_bundle(kind), sc, [part_b], rx_is_mission_time=True)
    p_b.restore(snap)
    p_b.run(frames[5 * n_a:])
    return full, part_b, p_full, p_b


def test_snapshot_restore_continues_identically(tmp_path: Path) -> None:
    full, part_b, p_full, p_b = _split_run(tmp_path, scenario_text(), 80, 33)
    tail = full.states[33:]
    assert len(part_b.states) == len(tail) == 47
    for a, b in zip(tail, part_b.states, strict=True):
        assert a.t_s == b.t_s
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.P, b.P)
    assert p_full.counters == p_b.counters
    assert not part_b.rejects  # the counter continues across the resume: no gap


def test_snapshot_restore_with_acquisition_and_guards(tmp_path: Path) -> None:
    src = scenario_text(acquisition=True, extra="acquisition.exit_sigma_km = 3.0\n"
                        "acquisition.exit_updates = 5\nacquisition.underweight = 2.0")
    full, part_b, p_full, p_b = _split_run(tmp_path, src, 80, 10)  # the split falls inside acquisition
    assert full.states[9].acquisition, "precondition: still acquiring at the split"
    assert [s.acquisition for s in full.states[10:]] == [s.acquisition for s in part_b.states]
    np.testing.assert_array_equal(full.states[-1].x, part_b.states[-1].x)
    assert p_full.transitions == p_b.transitions and len(p_b.transitions) == 1
    # a replayed old sample after a restore is rejected by the pipeline's guard
    old = make_samples(5)[2]
    rej = p_b.step(old)
    assert isinstance(rej, RejectRecord) and rej.reason == "time_out_of_order" and rej.source == "pipeline"
    # a snapshot of another scenario is refused
    from hil.errors import DataError
    other = Pipeline(fake_bundle(), parse_scenario(scenario_text(name="other")), [])
    with pytest.raises(DataError, match="scenario"):
        other.restore(p_b.snapshot())


def test_acquisition_transition_follows_the_rule(tmp_path: Path) -> None:
    exit_km, k_upd = 3.0, 5
    src = scenario_text(acquisition=True, extra=f"acquisition.exit_sigma_km = {exit_km}\n"
                        f"acquisition.exit_updates = {k_upd}\nacquisition.underweight = 2.0\n"
                        "acquisition.kappa = 0.0")
    samples = make_samples(120)
    write_frames(tmp_path / "frames.log", samples)
    bundle = fake_bundle()
    p, col = run_log(tmp_path / "frames.log", src, bundle=bundle)
    assert len(p.transitions) == 1
    tr = p.transitions[0]
    sig = np.array([s.sigma_pos_m for s in col.states])
    acq = np.array([s.acquisition for s in col.states])
    below = sig < exit_km * 1000.0
    # first index i with k_upd consecutive states below the threshold ending at i
    i_exit = next(i for i in range(k_upd - 1, len(sig)) if below[i - k_upd + 1:i + 1].all())
    assert tr.t_s == pytest.approx(col.states[i_exit].t_s)
    assert acq[: i_exit + 1].all() and not acq[i_exit + 1:].any()
    # the knobs: κ = 0 and underweighting (p = f − 1 = 1) while acquiring, the scenario's after
    assert {r.underweight_p for r in col.residuals[: i_exit + 1]} == {1.0}
    assert {r.underweight_p for r in col.residuals[i_exit + 1:]} == {0.0}
    assert bundle.filter.kappa == "3-L" and bundle.filter.underweight_p == 0.0
    ev = [h for h in col.health if h.event == "acquisition_exit"]
    assert len(ev) == 1 and ev[0].transitions == (tr,) and not ev[0].acquisition
    # acquisition_min_h delays the exit
    src_late = src + "acquisition.min_h = 0.25\n"
    p2, col2 = run_log(tmp_path / "frames.log", src_late)
    assert p2.transitions[0].t_s >= 900.0 > tr.t_s


def test_runs_are_deterministic(tmp_path: Path) -> None:
    samples = make_samples(50)
    write_frames(tmp_path / "frames.log", samples, "crc=@16,nan=@30,seed=1")
    _, a = run_log(tmp_path / "frames.log", scenario_text())
    _, b = run_log(tmp_path / "frames.log", scenario_text())
    assert len(a.states) == len(b.states) == 48
    for x, y in zip(a.states, b.states, strict=True):
        np.testing.assert_array_equal(x.x, y.x)
        np.testing.assert_array_equal(x.P, y.P)
    assert [r.reason for r in a.rejects] == [r.reason for r in b.rejects]


def test_can_messages_feed_the_same_path() -> None:
    """The live path: python-can messages (error frames, extended IDs) into the same pipeline."""
    import can

    from hil.can.candump import to_message

    sc = parse_scenario(scenario_text())
    col = Collect()
    p = Pipeline(fake_bundle(), sc, [col])
    frames = encode_stream(make_samples(4))
    msgs = [to_message(f) for f in frames]
    msgs.insert(7, can.Message(timestamp=frames[6].t_s, is_error_frame=True))
    msgs.insert(3, can.Message(timestamp=frames[2].t_s, arbitration_id=0x18FF0101, is_extended_id=True,
                               data=bytes(8)))
    for m in msgs:
        p.on_can_message(m)
    p.close()
    assert len(col.states) == 4 and len(col.frames) == 22
    assert sorted(r.reason for r in col.rejects) == ["error_frame", "unknown_id"]
    # receive time is not mission time here: frames and frame rejects are mapped onto the time tags
    err = next(r for r in col.rejects if r.reason == "error_frame")
    assert err.t_mission == pytest.approx(make_samples(4)[1].t_unix_utc_s, abs=0.01)

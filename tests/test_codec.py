"""CAN codec: round trip within the quantisation, DBC ↔ fast path agreement, CRC, assembler rules."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.can import codec
from hil.can.codec import (
    FIELD_LSB_NT,
    FIELD_MAX_NT,
    FRAME_IDS,
    QUAT_LSB,
    TIME_LSB_S,
    MagSample,
    RejectReason,
    SampleAssembler,
    Status,
    crc8,
    decode_frames,
    encode_sample,
    encode_stream,
    load_dbc,
    verify_dbc_layout,
)
from hil.errors import DataError

T_2000 = 946728000.0   # 2000-01-01T12:00:00Z
T_2100 = 4102444800.0  # 2100-01-01T00:00:00Z


def _unit_q(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _sample(i: int = 0, t: float = T_2000, **kw: object) -> MagSample:
    args: dict[str, object] = dict(counter=i, t_unix_utc_s=t, b_body_nT=[21000.5, -33000.25, 12000.0],
                                   q_body_from_j2000=[0.5, 0.5, -0.5, 0.5], status=Status(0))
    args.update(kw)
    return MagSample(**args)  # type: ignore[arg-type]


def _push_all(asm: SampleAssembler, frames: list[tuple[int, bytes]], ts: float = 0.0) -> list[codec.Event]:
    out: list[codec.Event] = []
    for fid, data in frames:
        out += asm.push(fid, data, len(data), ts)
    return out


# ---------------------------------------------------------------------------------------------- CRC


def test_crc8_sae_j1850_check_value_and_table() -> None:
    assert crc8(b"123456789") == 0x4B  # catalogue check value of CRC-8/SAE-J1850

    def bitwise(data: bytes) -> int:
        crc = 0xFF
        for b in data:
            crc ^= b
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        return crc ^ 0xFF

    rng = np.random.default_rng(1)
    for n in (0, 1, 7, 9, 33):
        data = bytes(rng.integers(0, 256, n, dtype=np.uint8).tolist())
        assert crc8(data) == bitwise(data)


def test_frame_crc_covers_id_and_payload() -> None:
    for fid, data in encode_sample(_sample()):
        assert data[7] == crc8(bytes([fid >> 8, fid & 0xFF]) + data[:7])


def test_crc_detects_every_single_bit_flip() -> None:
    frames = encode_sample(_sample(7))
    n = 0
    for k, (fid, data) in enumerate(frames):
        for bit in range(64):
            bad = bytearray(data)
            bad[bit // 8] ^= 1 << (bit % 8)
            asm = SampleAssembler()
            ev = _push_all(asm, frames[:k])
            ev += asm.push(fid, bytes(bad), 8, 0.0)
            assert [e.reason for e in ev if isinstance(e, codec.Reject)] == [RejectReason.BAD_CRC]
            n += 1
    assert n == 5 * 64


def test_crc_detects_payload_under_another_valid_id() -> None:
    frames = encode_sample(_sample(3))
    for fid, data in frames:
        for other in FRAME_IDS:
            if other != fid:
                ev = SampleAssembler().push(other, data, 8, 0.0)
                assert [e.reason for e in ev] == [RejectReason.BAD_CRC]  # type: ignore[union-attr]


# ------------------------------------------------------------------------------------------ round trip


_field = st.floats(min_value=-FIELD_MAX_NT, max_value=FIELD_MAX_NT, allow_nan=False)
_quat = st.lists(st.floats(min_value=-1.0, max_value=1.0, allow_nan=False), min_size=4, max_size=4)


@settings(max_examples=300, deadline=None)
@given(counter=st.integers(0, 10_000), t=st.floats(min_value=0.0, max_value=T_2100),
       b=st.lists(_field, min_size=3, max_size=3), q=_quat, status=st.integers(0, 0xFFFF))
def test_round_trip_within_quantisation(counter: int, t: float, b: list[float], q: list[float],
                                        status: int) -> None:
    s = MagSample(counter, t, b, q, Status(status))
    frames = encode_sample(s)
    assert [fid for fid, _ in frames] == list(FRAME_IDS)
    assert all(len(d) == 8 for _, d in frames)
    out = decode_frames([d for _, d in frames])
    assert out.counter == counter % 256
    assert int(out.status) == status
    assert abs(out.t_unix_utc_s - t) <= TIME_LSB_S / 2 + 1e-6  # float64 of a 4e9 s time: ~5e-7 s
    assert np.all(np.abs(out.b_body_nT - s.b_body_nT) <= FIELD_LSB_NT / 2 * (1 + 1e-9) + 1e-9)
    assert np.all(np.abs(out.q_body_from_j2000 - s.q_body_from_j2000) <= QUAT_LSB / 2 * (1 + 1e-9))


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), t=st.floats(min_value=T_2000, max_value=T_2100))
def test_assembler_accepts_valid_samples_within_quantisation(seed: int, t: float) -> None:
    rng = np.random.default_rng(seed)
    s = MagSample(int(rng.integers(256)), t, rng.uniform(-65000, 65000, 3), _unit_q(rng),
                  Status(int(rng.integers(0, 0x80)) & ~Status.SENSOR_SATURATED))
    ev = _push_all(SampleAssembler(), encode_sample(s))
    assert len(ev) == 1 and isinstance(ev[0], MagSample)
    assert ev[0].close_to(s)


def test_edge_values() -> None:
    s = MagSample(256 + 5, 0.0, [FIELD_MAX_NT, -FIELD_MAX_NT, 0.0], [1.0, -1.0, 0.0, 0.0])
    out = decode_frames([d for _, d in encode_sample(s)])
    assert out.counter == 5 and out.t_unix_utc_s == 0.0
    np.testing.assert_allclose(out.b_body_nT, [FIELD_MAX_NT, -FIELD_MAX_NT, 0.0], atol=1e-9)
    np.testing.assert_allclose(out.q_body_from_j2000, [1.0, -1.0, 0.0, 0.0], atol=0)
    # 2100 in ms
    assert decode_frames([d for _, d in encode_sample(_sample(t=T_2100))]).t_unix_utc_s == T_2100
    # beyond range and ±inf clamp to the saturated code; NaN gives the no-value code
    s2 = MagSample(1, T_2000, [1e6, -math.inf, math.nan], [math.nan, 0, 0, 0])
    raw = codec._raw_from_frames([d for _, d in encode_sample(s2)])
    assert raw.b == (codec.I24_SATURATED, -codec.I24_SATURATED, codec.I24_NO_VALUE)
    assert raw.q[0] == codec.I24_NO_VALUE
    out2 = decode_frames([d for _, d in encode_sample(s2)])
    assert math.isnan(out2.b_body_nT[2]) and math.isnan(out2.q_body_from_j2000[0])
    nan_t = decode_frames([d for _, d in encode_sample(_sample(t=math.nan))])
    assert math.isnan(nan_t.t_unix_utc_s)
    with pytest.raises(ValueError, match="1970"):
        encode_sample(_sample(t=-1.0))


def test_sample_is_frozen_and_arrays_read_only() -> None:
    s = _sample()
    with pytest.raises(AttributeError):
        s.counter = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        s.b_body_nT[0] = 1.0
    assert s.b_body_nT.shape == (3,) and s.q_body_from_j2000.shape == (4,)


# ------------------------------------------------------------------------------------------------- DBC


def _cantools_raw(db: object, fid: int, data: bytes) -> dict[str, int]:
    return db.decode_message(fid, data, decode_choices=False, scaling=False)  # type: ignore[attr-defined]


def test_dbc_loads_and_matches_layout() -> None:
    db = load_dbc()
    assert sorted(m.frame_id for m in db.messages) == sorted(FRAME_IDS)
    assert all(m.length == 8 and not m.is_extended_frame for m in db.messages)


def test_verify_layout_catches_a_moved_signal(tmp_path: Path) -> None:
    text = codec.DBC_PATH.read_text().replace("SG_ B_BODY_Y : 32|24@1-", "SG_ B_BODY_Y : 32|24@1+")
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    import cantools

    with pytest.raises(DataError, match="B_BODY_Y"):
        verify_dbc_layout(cantools.database.load_file(str(bad)))


def test_cantools_decode_agrees_with_fast_path_on_every_signal() -> None:
    db = load_dbc()
    rng = np.random.default_rng(42)
    samples = [MagSample(i, T_2000 + 12.0 * i + rng.uniform(0, 1), rng.uniform(-83000, 83000, 3),
                         _unit_q(rng), Status(int(rng.integers(0, 0x10000)))) for i in range(300)]
    samples.append(MagSample(9, math.nan, [math.nan, 1e9, -1e9], [math.nan] * 4))  # sentinels, saturation
    n_signals = 0
    for s in samples:
        frames = encode_sample(s)
        raw = codec._raw_from_frames([d for _, d in frames])
        ours = decode_frames([d for _, d in frames])
        want_raw = {
            0x101: {"T_UNIX_UTC": raw.t_ms},
            0x102: {"B_BODY_X": raw.b[0], "B_BODY_Y": raw.b[1]},
            0x103: {"B_BODY_Z": raw.b[2], "STATUS": raw.status, "SPARE": 0},
            0x104: {"Q0": raw.q[0], "Q1": raw.q[1]},
            0x105: {"Q2": raw.q[2], "Q3": raw.q[3]},
        }
        b, q = ours.b_body_nT, ours.q_body_from_j2000
        phys = {"T_UNIX_UTC": ours.t_unix_utc_s, "B_BODY_X": b[0], "B_BODY_Y": b[1], "B_BODY_Z": b[2],
                "Q0": q[0], "Q1": q[1], "Q2": q[2], "Q3": q[3]}
        for fid, data in frames:
            got = _cantools_raw(db, fid, data)
            want = {"COUNTER": s.counter % 256, "CRC": data[7], **want_raw[fid]}
            assert got == want, hex(fid)
            scaled = db.decode_message(fid, data, decode_choices=False)
            assert isinstance(scaled, dict)
            for name, v in scaled.items():
                if name in phys and not math.isnan(phys[name]):
                    assert float(v) == pytest.approx(phys[name], rel=1e-12, abs=1e-12), name  # type: ignore[arg-type]
                n_signals += 1
    assert n_signals == len(samples) * 20  # 3 + 4 + 5 + 4 + 4 signals


def test_cantools_encode_is_decoded_by_fast_path() -> None:
    """The reverse direction: frames built by cantools from raw values decode to the same raw values."""
    db = load_dbc()
    rng = np.random.default_rng(7)
    for _ in range(200):
        c = int(rng.integers(256))
        t = int(rng.integers(0, 2**48 - 1))
        b = rng.integers(-(2**23) + 1, 2**23 - 1, 3).tolist()
        q = rng.integers(-(2**23) + 1, 2**23 - 1, 4).tolist()
        status = int(rng.integers(0, 0x10000))
        values = {0x101: {"T_UNIX_UTC": t}, 0x102: {"B_BODY_X": b[0], "B_BODY_Y": b[1]},
                  0x103: {"B_BODY_Z": b[2], "STATUS": status, "SPARE": 0},
                  0x104: {"Q0": q[0], "Q1": q[1]}, 0x105: {"Q2": q[2], "Q3": q[3]}}
        frames = []
        for fid in FRAME_IDS:
            data = bytearray(db.encode_message(fid, {"COUNTER": c, "CRC": 0, **values[fid]}, scaling=False,
                                               strict=False))
            data[7] = codec.frame_crc(fid, data)
            frames.append(bytes(data))
        raw = codec._raw_from_frames(frames)
        assert raw == codec.RawSample(c, t, tuple(b), tuple(q), status)


# --------------------------------------------------------------------------------------- quaternion


# ------------------------------------------------------------------------------------- assembler rules


def test_clean_stream_over_counter_wrap_has_no_rejects() -> None:
    samples = [_sample(i, T_2000 + 12.0 * i) for i in range(600)]
    asm = SampleAssembler()
    out = []
    for f in encode_stream(samples):
        out += asm.push(f.arbitration_id, f.data, len(f.data), f.t_s)
    out += asm.close()
    assert asm.n_rejects == 0 and asm.n_samples == 600 and asm.n_frames == 3000
    assert [s.counter for s in out] == [i % 256 for i in range(600)]


def _reasons(events: list[codec.Event]) -> list[str]:
    return [str(e.reason) for e in events if isinstance(e, codec.Reject)]


def test_wrong_dlc_unknown_id_error_frames() -> None:
    import can

    asm = SampleAssembler()
    fid, data = encode_sample(_sample())[0]
    assert _reasons(asm.push(fid, data[:7], 7, 0.0)) == ["wrong_dlc"]
    assert _reasons(asm.push(fid, data, 7, 0.0)) == ["wrong_dlc"]  # DLC field disagrees with 8 bytes
    assert _reasons(asm.push(0x7FF, data, 8, 0.0)) == ["unknown_id"]
    assert _reasons(asm.push_message(can.Message(arbitration_id=fid, data=data, is_extended_id=True))) \
        == ["unknown_id"]
    assert _reasons(asm.push_message(can.Message(is_error_frame=True))) == ["error_frame"]
    assert _reasons(asm.push_message(can.Message(arbitration_id=fid, is_remote_frame=True, dlc=8,
                                                 is_extended_id=False))) == ["error_frame"]
    assert asm.counts[RejectReason.WRONG_DLC] == 2 and asm.counts[RejectReason.UNKNOWN_ID] == 2


def test_time_tags_duplicate_and_out_of_order() -> None:
    asm = SampleAssembler()
    ev = _push_all(asm, encode_sample(_sample(0, T_2000)))
    ev += _push_all(asm, encode_sample(_sample(1, T_2000)))       # same time tag
    ev += _push_all(asm, encode_sample(_sample(2, T_2000 - 12)))  # backwards
    ev += _push_all(asm, encode_sample(_sample(3, T_2000 + 12)))
    assert _reasons(ev) == ["time_duplicate", "time_out_of_order"]
    assert asm.n_samples == 2


def test_nan_saturated_and_quaternion_checks() -> None:
    cases = {
        "nan_value": _sample(b_body_nT=[1.0, math.nan, 2.0]),
        "saturated": _sample(b_body_nT=[1.0, 2.0, -1e5]),
        "bad_quaternion": _sample(q_body_from_j2000=[0.9, 0.0, 0.0, 0.0]),
    }
    for want, s in cases.items():
        assert _reasons(_push_all(SampleAssembler(), encode_sample(s))) == [want]
    sat_flag = _sample(status=Status.SENSOR_SATURATED)
    assert _reasons(_push_all(SampleAssembler(), encode_sample(sat_flag))) == ["saturated"]
    no_att = _sample(q_body_from_j2000=[math.nan] * 4)
    assert _reasons(_push_all(SampleAssembler(), encode_sample(no_att))) == ["nan_value"]
    declared = _sample(q_body_from_j2000=[math.nan] * 4, status=Status.ATTITUDE_INVALID)
    ev = _push_all(SampleAssembler(), encode_sample(declared))
    assert len(ev) == 1 and isinstance(ev[0], MagSample) and np.isnan(ev[0].q_body_from_j2000).all()


def test_incomplete_by_next_counter_timeout_and_close() -> None:
    f0 = encode_sample(_sample(0, T_2000))
    f1 = encode_sample(_sample(1, T_2000 + 12))
    asm = SampleAssembler(timeout_s=0.5)
    ev = _push_all(asm, f0[:3], ts=10.0)
    assert ev == []
    assert _reasons(asm.poll(10.4)) == []
    assert _reasons(asm.poll(10.6)) == ["incomplete_sample"]
    assert _reasons(asm.push(*f0[3], 8, 10.7)) == ["frame_out_of_order"]  # late frame of a closed sample
    ev = _push_all(asm, f1[:2], ts=11.0)
    assert _reasons(ev) == []
    assert _reasons(asm.close()) == ["incomplete_sample"]
    asm2 = SampleAssembler(timeout_s=None)
    _push_all(asm2, f0[:4])
    assert _reasons(_push_all(asm2, f1)) == ["incomplete_sample"]
    assert asm2.n_samples == 1


def test_counter_gap_late_frame_and_long_outage() -> None:
    asm = SampleAssembler()
    ev = _push_all(asm, encode_sample(_sample(10, T_2000)))
    ev += _push_all(asm, encode_sample(_sample(13, T_2000 + 36)))
    assert _reasons(ev) == ["counter_gap"] and asm.n_missing_samples == 2
    late = encode_sample(_sample(12, T_2000 + 24))[1]
    assert _reasons(asm.push(*late, 8, 0.0)) == ["frame_out_of_order"]
    # an outage of 200 samples wraps the counter "behind" by 56: taken as a forward jump, not stale
    ev = _push_all(asm, encode_sample(_sample((13 + 200) % 256, T_2000 + 36 + 2400)))
    assert _reasons(ev) == ["counter_gap"] and asm.n_samples == 3

"""The batched ingest (whole log parsed into arrays, complete samples decoded together) against the
per-frame path, on the shipped recording's frames, clean and with every kind of corruption: the
same records (bit for bit), counters, rejects and assembler state."""

from __future__ import annotations

import dataclasses
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.can.candump import read_log, read_log_batch, write_log
from hil.can.codec import (
    FRAMES_PER_SAMPLE,
    FrameBatch,
    SampleAssembler,
    Status,
    decode_frames,
    decode_groups,
    encode_sample,
)
from hil.estimation.setup import build_filter
from hil.io.frames_source import FrameLog, iter_frames
from hil.pipeline import Pipeline, RecordCollector
from hil.scenario import load_scenario

REC = Path(__file__).resolve().parents[1] / "recordings" / "magsat-1980-02-02"
N_SAMPLES = 120

Frame = tuple[float, int, bytes]


def _frames(n_samples: int = N_SAMPLES) -> list[Frame]:
    out: list[Frame] = []
    for fr in read_log(REC / "frames.log"):
        out.append((fr.t_s, fr.arbitration_id, fr.data))
        if len(out) == n_samples * FRAMES_PER_SAMPLE:
            break
    return out


def _reencode(frames: list[Frame], k: int, **changes: Any) -> None:
    """Sample ``k`` (frames 5k..5k+4) decoded, changed, encoded again at the same times."""
    i = FRAMES_PER_SAMPLE * k
    s = decode_frames([d for _, _, d in frames[i:i + FRAMES_PER_SAMPLE]]).replace(**changes)
    for j, (fid, data) in enumerate(encode_sample(s)):
        frames[i + j] = (frames[i + j][0], fid, data)


def _corrupted() -> list[Frame]:
    f = _frames()
    _reencode(f, 3, b_body_nT=np.array([math.nan, 1.0, 2.0]))            # nan_value
    _reencode(f, 5, b_body_nT=np.array([1e6, 0.0, 0.0]))                 # saturated
    _reencode(f, 7, q_body_from_j2000=np.array([0.9, 0.0, 0.0, 0.0]))    # bad_quaternion
    _reencode(f, 9, status=int(Status.SENSOR_SATURATED))                 # saturated (status)
    _reencode(f, 11, status=int(Status.SENSOR_FAULT))                    # pipeline reject
    _reencode(f, 13, status=int(Status.ATTITUDE_INVALID),
              q_body_from_j2000=np.full(4, math.nan))                    # attitude declared invalid
    t14 = decode_frames([d for _, _, d in f[70:75]]).t_unix_utc_s
    _reencode(f, 15, t_unix_utc_s=t14)                                   # time_duplicate
    _reencode(f, 17, t_unix_utc_s=t14 - 1.0)                             # time_out_of_order
    _reencode(f, 19, status=int(Status.ATTITUDE_DEGRADED) | 0x100)       # flagged, reserved bits
    _reencode(f, 21, t_unix_utc_s=math.nan)                              # no time tag
    # frame-level faults, at sample k = frames 5k..5k+4, applied from the end backwards so the
    # indices of the earlier ones stay put
    s100 = decode_frames([d for _, _, d in f[500:505]])
    again = [(f[500 + j][0] + 0.5, fid, data) for j, (fid, data) in enumerate(encode_sample(
        s100.replace(t_unix_utc_s=s100.t_unix_utc_s + 0.5, b_body_nT=np.array([1.0, 2.0, 3.0]))))]
    f[505:505] = again                                                   # counter_repeat (sample 100)
    f.insert(475, (f[475][0], 0x101, bytes(8)))                          # bad CRC at a group's start
    f.insert(450, (f[450][0], f[431][1], f[431][2]))                     # a late frame of sample 86
    for k in (428, 429):                                                 # timeout (1 s) in sample 85
        f[k] = (f[k][0] + 2.0, f[k][1], f[k][2])
    f.insert(402, (f[402][0], 0x321, bytes(8)))                          # unknown_id
    t, fid, d = f[376]
    f[376] = (t, fid, d[:7])                                             # wrong_dlc
    del f[350:355]                                                       # counter_gap (sample 70)
    f[327], f[328] = f[328], f[327]                                      # frame_out_of_order
    f.insert(302, f[301])                                                # duplicate_frame
    del f[277]                                                           # incomplete_sample
    t, fid, d = f[252]
    f[252] = (t, fid, d[:7] + bytes((d[7] ^ 0x5A,)))                     # bad_crc
    return f


def _norm(v: Any) -> Any:
    """A comparable form: arrays by dtype, shape and bytes; floats by their bits; records by fields."""
    if isinstance(v, np.ndarray):
        return ("nd", v.dtype.str, v.shape, np.ascontiguousarray(v).tobytes())
    if isinstance(v, float):
        return ("f", struct.pack("<d", v))
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    if isinstance(v, dict):
        return {k: _norm(x) for k, x in v.items() if k not in ("latency_ms", "latency_total_ms")}
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        skip = {"latency_ms", "latency_total_ms", "wall_elapsed_s"}
        return (type(v).__name__, {f.name: _norm(getattr(v, f.name)) for f in dataclasses.fields(v)
                                   if f.name not in skip})
    if hasattr(v, "__dict__") and not isinstance(v, type):
        return (type(v).__name__, {k: _norm(x) for k, x in vars(v).items()})
    return v


def _run(frames: list[Frame] | FrameBatch, timeout_s: float | None = 1.0) -> tuple[Pipeline, RecordCollector]:
    sc = load_scenario(REC / "scenario.toml")
    col = RecordCollector()
    p = Pipeline(build_filter(sc), sc, [col], rx_is_mission_time=True, assembler_timeout_s=timeout_s)
    p.run(frames)
    return p, col


def _same_run(a: tuple[Pipeline, RecordCollector], b: tuple[Pipeline, RecordCollector]) -> None:
    (pa, ca), (pb, cb) = a, b
    for kind in ("frames", "samples", "rejects", "residuals", "states", "health"):
        ra, rb = getattr(ca, kind), getattr(cb, kind)
        assert len(ra) == len(rb), kind
        for k, (x, y) in enumerate(zip(ra, rb, strict=True)):
            assert _norm(x) == _norm(y), (kind, k)
    assert pa.counters == pb.counters
    assert pa.rejects == pb.rejects
    assert pa.snapshot() == pb.snapshot()
    assert vars(pa.assembler) == vars(pb.assembler)


def _batch(frames: list[Frame]) -> FrameBatch:
    return FrameBatch.from_frames([t for t, _, _ in frames], [i for _, i, _ in frames],
                                  [d for _, _, d in frames])


def test_clean_frames_batch_equals_per_frame() -> None:
    frames = _frames()
    one = _run(frames)
    batch = _batch(frames)
    groups = decode_groups(batch, 1.0)
    assert groups.start.size == N_SAMPLES and bool(groups.valid.all())
    both = _run(batch)
    _same_run(one, both)
    assert both[0].counters["samples_processed"] == N_SAMPLES


@pytest.mark.parametrize("timeout_s", [1.0, None])
def test_corrupted_frames_batch_equals_per_frame(timeout_s: float | None) -> None:
    frames = _corrupted()
    one = _run(frames, timeout_s)
    both = _run(_batch(frames), timeout_s)
    _same_run(one, both)
    rejects = one[0].rejects
    for reason in ("nan_value", "saturated", "bad_quaternion", "sensor_fault", "time_duplicate",
                   "time_out_of_order", "bad_crc", "incomplete_sample", "duplicate_frame",
                   "frame_out_of_order", "counter_gap", "wrong_dlc", "unknown_id", "counter_repeat"):
        assert rejects.get(reason, 0) > 0, reason
    assert one[0].flagged["attitude_degraded"] == 1


def test_assembler_take_group_matches_pushes() -> None:
    """Group by group: take_group leaves the assembler as five pushes do, or declines and changes
    nothing."""
    frames = _corrupted()
    batch = _batch(frames)
    groups = decode_groups(batch, 1.0)
    fast, slow = SampleAssembler(1.0), SampleAssembler(1.0)
    starts = set(groups.start.tolist())
    j = 0
    i = 0
    taken = 0
    while i < len(frames):
        if i in starts:
            j = groups.start.tolist().index(i)
            before = dict(vars(fast))
            s = fast.take_group(groups, j, batch)
            if s is not None:
                evs = [e for k in range(5) for e in slow.push(frames[i + k][1], frames[i + k][2], None,
                                                              frames[i + k][0])]
                assert len(evs) == 1 and _norm(evs[0]) == _norm(s)
                assert vars(fast) == vars(slow)
                taken += 1
                i += 5
                continue
            assert vars(fast) == before
        t, fid, d = frames[i]
        assert _norm(fast.push(fid, d, None, t)) == _norm(slow.push(fid, d, None, t))
        i += 1
    assert vars(fast) == vars(slow) and taken > 90


def test_read_log_batch_equals_read_log(tmp_path: Path) -> None:
    whole = read_log_batch(REC / "frames.log")
    assert whole is not None
    ref = list(read_log(REC / "frames.log"))
    assert len(whole) == len(ref)
    assert whole.t_s.tolist() == [f.t_s for f in ref]
    assert whole.arbitration_id.tolist() == [f.arbitration_id for f in ref]
    assert list(whole.data) == [f.data for f in ref]
    assert bytes(whole.payload.tobytes()) == b"".join(f.data for f in ref)
    # FrameLog: the same frames by iteration; frame_batch for the regular file
    log = iter_frames(REC / "frames.log")
    assert isinstance(log, FrameLog) and log.frame_batch() is not None


@pytest.mark.parametrize("edit", ["blank", "short", "extended", "lower", "crlf", "bad"])
def test_read_log_batch_declines_irregular_logs(tmp_path: Path, edit: str) -> None:
    frames = _frames(4)
    p = tmp_path / "frames.log"
    write_log(p, frames)
    lines = p.read_text(encoding="ascii").splitlines(keepends=True)
    if edit == "blank":
        lines.insert(3, "\n")
    elif edit == "short":
        lines[2] = lines[2].replace("#" + lines[2].split("#")[1].strip(), "#0011") + ""
    elif edit == "extended":
        write_log(p, [*frames, (frames[-1][0] + 1.0, 0x18FF0001, bytes(8))])
        lines = p.read_text(encoding="ascii").splitlines(keepends=True)
    elif edit == "lower":
        lines[1] = lines[1].lower()
    elif edit == "crlf":
        lines = [ln.replace("\n", "\r\n") for ln in lines]
    elif edit == "bad":
        lines[5] = lines[5].replace("#", "x")
    p.write_bytes("".join(lines).encode("ascii"))
    got = read_log_batch(p)
    if edit == "lower":  # lower-case hex is still the layout: same values as the line reader
        assert got is not None and list(got.data) == [f.data for f in read_log(p)]
        return
    assert got is None
    if edit == "bad":  # the line reader's error, through the pipeline as before
        with pytest.raises(Exception, match=r"frames.log:6"):
            _run(iter_frames(p))  # type: ignore[arg-type]
    else:
        a = _run(iter_frames(p))  # type: ignore[arg-type]
        b = _run([(f.t_s, f.arbitration_id, f.data) for f in read_log(p)])
        _same_run(a, b)


def test_frame_log_is_lazy(tmp_path: Path) -> None:
    log = iter_frames(tmp_path / "missing.log")
    with pytest.raises(Exception, match="does not exist"):
        list(log)
    with pytest.raises(Exception, match="does not exist"):
        log.frame_batch()

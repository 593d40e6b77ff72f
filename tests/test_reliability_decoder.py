"""Reliability of the inputs (docs/guide/can.md, docs/guide/scenarios.md): property tests of the CAN sample
decoder and the scenario reader.

The decoder (:class:`hil.can.codec.SampleAssembler`) must never raise, whatever bytes, IDs,
DLCs and times arrive, and must account for every frame.  The invariant it guarantees (read from its
rules): each frame pushed ends in exactly one of

* a frame-level reject — ``unknown_id``, ``wrong_dlc``, ``bad_crc``, ``duplicate_frame``,
  ``frame_out_of_order`` (and ``error_frame`` through ``push_message``): one reject per frame;
* a slot of a sample that completed — accepted (a :class:`MagSample`) or rejected whole
  (``counter_repeat``, ``nan_value``, ``saturated``, ``bad_quaternion``, ``time_duplicate``,
  ``time_out_of_order``): five frames each;
* a slot of a sample closed incomplete (``incomplete_sample``; its detail names the missing frames,
  so it held 5 − #missing frames);
* the one sample still open (none after :meth:`close`).

``counter_gap`` is an extra event and holds no frame.  So, after ``close()``:
``pushed = frame_rejects + 5·(samples + sample_rejects) + Σ(5 − missing)``, and
``assembler.n_frames = pushed``, ``assembler.counts`` = the rejects seen.

The scenario reader: beyond tests/test_scenario.py's fuzzing (anything parses or raises
ConfigError), an unknown key or a value of the wrong type at a *known* key must raise a
ConfigError whose ``key`` is that dotted key (docs/guide/scenarios.md: a clear error naming the key).
"""

from __future__ import annotations

import math
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.can.codec import (
    FRAME_IDS,
    FRAMES_PER_SAMPLE,
    MagSample,
    Reject,
    RejectReason,
    SampleAssembler,
    Status,
    encode_sample,
)
from hil.errors import ConfigError
from hil.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[1]
TABLE2 = ROOT / "scenarios" / "table2-600km-caseE.toml"
MAGSAT = ROOT / "scenarios" / "magsat-1980-02-02.toml"

R = RejectReason
FRAME_LEVEL = {R.UNKNOWN_ID, R.WRONG_DLC, R.BAD_CRC, R.DUPLICATE_FRAME, R.FRAME_OUT_OF_ORDER, R.ERROR_FRAME}
SAMPLE_LEVEL = {R.COUNTER_REPEAT, R.NAN_VALUE, R.SATURATED, R.BAD_QUATERNION, R.TIME_DUPLICATE,
                R.TIME_OUT_OF_ORDER}
T0 = 946_728_000.0  # 2000-01-01T12:00:00Z
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _frames_held(ev: Reject) -> int:
    """Frames a reject accounts for (module docstring)."""
    if ev.reason in FRAME_LEVEL:
        return 1
    if ev.reason in SAMPLE_LEVEL:
        return FRAMES_PER_SAMPLE
    if ev.reason == R.INCOMPLETE_SAMPLE:
        missing = ev.detail.rsplit("missing ", 1)[1].split(", ")
        assert 1 <= len(missing) <= FRAMES_PER_SAMPLE - 1, ev.detail
        return FRAMES_PER_SAMPLE - len(missing)
    assert ev.reason == R.COUNTER_GAP, ev.reason
    return 0


def _check(asm: SampleAssembler, events: list[Any], n_pushed: int) -> Counter[str]:
    """The invariant of the module docstring over all events of a closed assembler; the tally by kind."""
    tally: Counter[str] = Counter()
    held = 0
    for ev in events:
        if isinstance(ev, MagSample):
            tally["sample"] += 1
            held += FRAMES_PER_SAMPLE
            assert math.isfinite(ev.t_unix_utc_s) and np.all(np.isfinite(ev.b_body_nT))
        else:
            assert isinstance(ev, Reject)
            tally[str(ev.reason)] += 1
            held += _frames_held(ev)
    assert held == n_pushed, (held, n_pushed, tally)
    assert asm.n_frames == n_pushed
    counts = {str(k): v for k, v in asm.counts.items() if v}
    assert counts == {k: v for k, v in tally.items() if k != "sample"}
    assert asm.n_samples == tally["sample"]
    assert asm.close(0.0) == []  # nothing left open
    return tally


def _account(asm: SampleAssembler, pushes: list[tuple[int, bytes, int | None, float]]) -> Counter[str]:
    """Push everything, close, check the invariant."""
    events: list[Any] = []
    for fid, data, dlc, t in pushes:
        out = asm.push(fid, data, dlc, t)
        assert isinstance(out, list)
        events += out
    events += asm.close(pushes[-1][3] if pushes else 0.0)
    return _check(asm, events, len(pushes))


def _sample(k: int, status: int = 0) -> MagSample:
    q = np.array([0.5, 0.5, -0.5, 0.5])
    return MagSample(k & 0xFF, T0 + 12.0 * k, [21_000.0 + k, -3_000.5, 40_000.25], q, status)


# ----------------------------------------------------------------------------- arbitrary input

_ids = st.one_of(st.sampled_from(FRAME_IDS), st.integers(0, 0x7FF), st.integers(0x800, 0x1FFFFFFF))
_data = st.binary(min_size=0, max_size=12)
_dlc = st.one_of(st.none(), st.integers(0, 15))
_times = st.floats(min_value=-1e3, max_value=1e10, allow_nan=False)


@FUZZ
@given(st.lists(st.tuples(_ids, _data, _dlc, _times), max_size=60), st.sampled_from([None, 0.5, 1.0]))
def test_arbitrary_frames_never_raise_and_are_all_accounted(
        pushes: list[tuple[int, bytes, int | None, float]], timeout: float | None) -> None:
    _account(SampleAssembler(timeout_s=timeout), pushes)


@st.composite
def _mangled_stream(draw: st.DrawFn) -> list[tuple[int, bytes, int | None, float]]:
    """Valid encodings of a few samples, then dropped, duplicated, swapped, bit-flipped, truncated,
    foreign or counter-shifted frames: the faults a bus really produces (the decoder's hard cases)."""
    n = draw(st.integers(1, 8))
    start = draw(st.integers(0, 300))
    frames: list[tuple[int, bytes]] = []
    for k in range(start, start + n):
        status = draw(st.sampled_from([0, 0, 0, int(Status.SENSOR_SATURATED), int(Status.ATTITUDE_INVALID)]))
        frames += encode_sample(_sample(k, status))
    kinds = ["drop", "dup", "swap", "flip", "trunc", "foreign", "recount"]
    ops = draw(st.lists(st.tuples(st.sampled_from(kinds), st.integers(0, 10_000), st.integers(0, 63)),
                        max_size=8))
    for op, i, bit in ops:
        if not frames:
            break
        j = i % len(frames)
        fid, data = frames[j]
        if op == "drop":
            del frames[j]
        elif op == "dup":
            frames.insert(j, (fid, data))
        elif op == "swap" and j + 1 < len(frames):
            frames[j], frames[j + 1] = frames[j + 1], frames[j]
        elif op == "flip" and data:  # (a truncated frame may have fewer than 8 bytes left)
            b = bytearray(data)
            k = bit % (8 * len(data))
            b[k // 8] ^= 1 << (k % 8)
            frames[j] = (fid, bytes(b))
        elif op == "trunc":
            frames[j] = (fid, data[: bit % 8])
        elif op == "foreign":
            frames.insert(j, (0x200 + bit, data))
        elif op == "recount" and data:  # the counter byte changed, CRC not recomputed (fails)
            frames[j] = (fid, bytes([(data[0] + 1 + bit) & 0xFF]) + data[1:])
    dt = draw(st.sampled_from([0.0, 0.00025, 0.5]))
    return [(fid, data, None, i * dt) for i, (fid, data) in enumerate(frames)]


@FUZZ
@given(_mangled_stream(), st.sampled_from([None, 1.0]))
def test_mangled_real_streams_are_all_accounted(pushes: list[tuple[int, bytes, int | None, float]],
                                                timeout: float | None) -> None:
    tally = _account(SampleAssembler(timeout_s=timeout), pushes)
    # a bit flip never passes as data: CRC-8 detects every single-bit error, so every accepted
    # sample is one of the encoded ones
    assert tally["sample"] <= len(pushes) // FRAMES_PER_SAMPLE


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 1000), st.integers(1, 40))
def test_clean_streams_decode_every_sample_exactly(start: int, n: int) -> None:
    asm = SampleAssembler()
    samples = [_sample(k) for k in range(start, start + n)]
    got: list[MagSample] = []
    for i, s in enumerate(samples):
        for fid, data in encode_sample(s):
            got += [e for e in asm.push(fid, data, None, i * 12.0) if isinstance(e, MagSample)]
    assert len(got) == n and asm.n_rejects == 0
    assert all(a.close_to(b) for a, b in zip(samples, got, strict=True))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans(), st.booleans(), _ids, _data), max_size=30),
       st.integers(0, 200))
def test_can_messages_with_error_remote_and_extended_frames(msgs: list[tuple[bool, bool, bool, int, bytes]],
                                                            start: int) -> None:
    """``push_message``: error/remote frames → ``error_frame``, extended IDs → ``unknown_id``, mixed into
    a valid stream; every message accounted for."""
    can = pytest.importorskip("can")
    asm = SampleAssembler()
    good = [m for k in range(start, start + 3) for m in encode_sample(_sample(k))]
    stream = [can.Message(arbitration_id=fid, is_extended_id=False, data=data) for fid, data in good]
    for i, (err, rtr, ext, fid, data) in enumerate(msgs):
        remote = rtr and not err
        m = can.Message(arbitration_id=fid if ext else fid & 0x7FF, is_extended_id=ext, is_error_frame=err,
                        is_remote_frame=remote, data=b"" if remote else data[:8], check=False)
        stream.insert((7 * i) % (len(stream) + 1), m)
    events: list[Any] = []
    for m in stream:
        events += asm.push_message(m)
    events += asm.close()
    tally = _check(asm, events, len(stream))
    assert tally["error_frame"] == sum(1 for err, rtr, _, _, _ in msgs if err or rtr)
    assert tally["unknown_id"] >= sum(1 for err, rtr, ext, _, _ in msgs if ext and not (err or rtr))


# ----------------------------------------------------------------------------- scenario keys


def _known_keys(path: Path) -> list[tuple[str, str, Any]]:
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    out = []
    for k, v in doc.items():
        if isinstance(v, dict):
            out += [(k, kk, vv) for kk, vv in v.items()]
        else:
            out.append(("", k, v))
    return out


_KNOWN = [(p, *k) for p in (TABLE2, MAGSAT) for k in _known_keys(p)]


def _wrong_type(key: str, value: Any) -> list[Any]:
    """Values of a type the key cannot take (numbers ↔ strings, scalars ↔ tables); κ keys take both a
    number and "3-L", so only tables and booleans are wrong there."""
    if "kappa" in key:
        return [True, {"a": 1}, "3-M"]
    if isinstance(value, bool):
        return ["yes", 1.5, {"a": 1}]
    if isinstance(value, (int, float)):
        return ["not a number", True, [1.0, 2.0, 3.0, 4.0, 5.0], {"a": 1}]
    if isinstance(value, str):
        return [12345, 1.5, True, {"a": 1}, "no-such-choice-!"]
    if isinstance(value, list):
        return ["abc", 3.0, [["nested"]], [math.nan] * len(value)]
    return [12345]


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(_KNOWN), st.data())
def test_a_wrong_type_at_a_known_key_names_that_key(entry: tuple[Path, str, str, Any],
                                                    data: st.DataObject) -> None:
    path, table, key, value = entry
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    bad = data.draw(st.sampled_from(_wrong_type(key, value)))
    (doc[table] if table else doc)[key] = bad
    dotted = f"{table}.{key}" if table else key
    with pytest.raises(ConfigError) as exc:
        parse_scenario(doc)
    k = exc.value.key or ""
    assert k == dotted or k.startswith(dotted + "["), (dotted, bad, str(exc.value))  # or its element
    assert dotted in str(exc.value)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["", "orbit", "spacecraft", "truth", "sensor", "filter"]),
       st.from_regex(r"[a-z][a-z0-9_]{0,20}", fullmatch=True), st.sampled_from([TABLE2, MAGSAT]))
def test_an_unknown_key_is_named(table: str, key: str, path: Path) -> None:
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    target = doc if not table else doc.setdefault(table, {})
    if key in target or (not table and key in ("orbit", "spacecraft", "truth", "sensor", "filter")):
        return
    target[key] = 1.0
    dotted = f"{table}.{key}" if table else key
    with pytest.raises(ConfigError) as exc:
        parse_scenario(doc)
    assert exc.value.key == dotted and dotted in str(exc.value)

"""Fuzzing at scale: mutated CAN frame streams through the decoder and the pipeline, mutated scenario
files through the reader.  Seeded mutators (not hypothesis), so that the count is large and every
failure names the seed that reproduces it.

CI runs :data:`N_FRAMES` = 25,000 frames and :data:`N_SCENARIOS` = 400 files; ``HIL_FUZZ_FULL=1``
runs at least 1,000,000 frames and 10,000 files.

**Frames.**  Each episode is a fresh :class:`~hil.pipeline.Pipeline` (the real decoder, validation,
unscented filter and records; the filter on the linear fake world of tests/test_pipeline.py, so an
episode is fast and its clean samples are consistent) fed :data:`EPISODE_SAMPLES` encoded samples
mangled by :func:`mangle`: frames dropped, duplicated, swapped, bit-flipped, truncated, padded,
given a foreign or extended ID, a wrong DLC or a changed counter; error and remote frames; samples
re-encoded with a valid CRC but NaN, saturated or absurd fields, random STATUS bits, a broken
quaternion, or a time tag repeated, moved back or before the epoch; receive times with gaps
(assembler time-outs) and jumps back.  The mutation rate varies per episode from a few per cent to
nearly everything.  Nothing may raise, and after ``close()`` every frame is accounted for
(tests/test_reliability_decoder.py's invariant, here read from the pipeline's records): each frame
is one frame-level reject, or one of the five frames of a decoded sample or of a sample rejected
whole, or one of the frames an ``incomplete_sample`` held; each decoded sample is a state or a
pipeline reject; every counter agrees with the records.

**Scenario files.**  The shipped scenarios, mutated by :func:`mutate_scenario` (bytes flipped,
inserted, deleted, non-UTF-8, truncated; lines duplicated, dropped, swapped; values replaced by
other types, extreme or non-finite numbers, huge integers, dates, arrays, tables; keys renamed;
unknown tables), each written to a file and read with :func:`hil.scenario.load_scenario`: it must
parse or raise :class:`~hil.errors.ConfigError`, nothing else.
"""

from __future__ import annotations

import math
import os
import random
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from conftest import EPOCH_UNIX, fake_bundle, make_samples, scenario_text

from hil.can.codec import FRAMES_PER_SAMPLE, MagSample, RejectReason, encode_sample
from hil.errors import ConfigError
from hil.pipeline import Pipeline, RejectRecord, Sink
from hil.scenario import Scenario, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
FULL = os.environ.get("HIL_FUZZ_FULL", "") not in ("", "0")
#: Frames pushed in all (at least; whole episodes).
N_FRAMES = 1_000_000 if FULL else 25_000
#: Scenario files read.
N_SCENARIOS = 10_000 if FULL else 400
#: Clean samples per episode (10 s apart: 1.4 h of the fake world, within the codec's field range).
EPISODE_SAMPLES = 500
SEED = int(os.environ.get("HIL_FUZZ_SEED", "20"))

R = RejectReason
FRAME_LEVEL = {R.UNKNOWN_ID, R.WRONG_DLC, R.BAD_CRC, R.DUPLICATE_FRAME, R.FRAME_OUT_OF_ORDER, R.ERROR_FRAME}
SAMPLE_LEVEL = {R.COUNTER_REPEAT, R.NAN_VALUE, R.SATURATED, R.BAD_QUATERNION, R.TIME_DUPLICATE,
                R.TIME_OUT_OF_ORDER}


# ------------------------------------------------------------------------------ frames

#: one push: ("frame", t_rx, id, data, dlc) or ("message", can.Message)
Push = tuple[Any, ...]


def _resample(rng: random.Random, s: MagSample) -> MagSample:
    """The same sample re-encoded (valid CRC) with one field made wrong."""
    b = np.array(s.b_body_nT, dtype=float)
    q = np.array(s.q_body_from_j2000, dtype=float)
    t, status, counter = s.t_unix_utc_s, int(s.status), s.counter
    kind = rng.randrange(8)
    if kind == 0:
        b[rng.randrange(3)] = rng.choice([math.nan, math.inf, -math.inf, 1e9, -1e9, 83_886.07, 0.0])
    elif kind == 1:
        status = rng.getrandbits(16)
    elif kind == 2:
        q = np.array([rng.uniform(-2, 2) for _ in range(4)])
    elif kind == 3:
        q[rng.randrange(4)] = math.nan
    elif kind == 4:
        t = t - rng.choice([10.0, 0.001, 3600.0, 1e6])  # the previous tag again, steps back, pre-epoch
    elif kind == 5:
        t = rng.choice([math.nan, t + 1e7, EPOCH_UNIX - 1.0, 0.0])
    elif kind == 6:
        counter = rng.getrandbits(8)
    else:
        b = b * rng.choice([-1.0, 10.0, 1e-3, 1e3])
    try:
        return MagSample(counter, t, b, q, status)
    except (ValueError, TypeError):  # the mutator asked for something MagSample refuses: keep it
        return s


def _encode(rng: random.Random, s: MagSample) -> list[tuple[int, bytes]]:
    try:
        return encode_sample(s)
    except ValueError:  # a time tag before 1970 cannot be encoded (the device never sends one)
        return encode_sample(MagSample(s.counter, EPOCH_UNIX, s.b_body_nT, s.q_body_from_j2000, s.status))


def mangle(rng: random.Random, samples: list[MagSample]) -> list[Push]:
    """One episode's pushes: the samples' frames with faults at a rate drawn for the episode."""
    rate = rng.choice([0.01, 0.05, 0.2, 0.5, 0.95])
    frames: list[tuple[int, bytes]] = []
    for s in samples:
        if rng.random() < rate / 4:
            s = _resample(rng, s)
        frames += _encode(rng, s)
    out: list[Push] = []
    t = EPOCH_UNIX
    i = 0
    while i < len(frames):
        fid, data = frames[i]
        i += 1
        t += 9.999 if fid == 0x101 else 0.00025  # a sample every 10 s, its frames 0.25 ms apart
        dlc: int | None = None
        if rng.random() < rate:
            op = rng.randrange(14)
            if op == 0:
                continue  # dropped
            if op == 1:
                out.append(("frame", t, fid, data, None))  # duplicated
            elif op == 2 and i < len(frames):
                frames[i - 1], frames[i] = frames[i], frames[i - 1]
                fid, data = frames[i - 1]
            elif op == 3:
                b = bytearray(data)
                k = rng.randrange(8 * len(b))
                b[k // 8] ^= 1 << (k % 8)
                data = bytes(b)
            elif op == 4:
                data = data[: rng.randrange(8)]
            elif op == 5:
                data = data + bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 9)))
            elif op == 6:
                fid = rng.randrange(0x800)
            elif op == 7:
                dlc = rng.randrange(16)
            elif op == 8:
                data = bytes([(data[0] + rng.randrange(1, 256)) & 0xFF]) + data[1:]
            elif op == 9:
                data = bytes(rng.getrandbits(8) for _ in range(8))
            elif op == 10:
                t -= rng.choice([0.001, 1.0, 100.0])  # the receive clock jumps back
            elif op == 11:
                t += rng.choice([1.5, 60.0, 1e5])  # a gap: the assembler times the open sample out
            else:
                kind = op - 12
                out.append(("message", can.Message(
                    timestamp=t, arbitration_id=fid if kind else rng.getrandbits(29), data=data,
                    is_error_frame=kind == 1 and rng.random() < 0.5, is_remote_frame=kind == 1,
                    is_extended_id=kind == 0, check=False)))
                continue
        out.append(("frame", t, fid, data, dlc))
    return out


class Tally(Sink):
    """Counts records (an episode's accounting), keeps none."""

    def __init__(self) -> None:
        self.n = Counter[str]()
        self.held = 0
        self.decoder_rejects = Counter[str]()
        self.pipeline_rejects = Counter[str]()

    def on_frame(self, rec: Any) -> None:
        self.n["frame"] += 1

    def on_sample(self, rec: Any) -> None:
        self.n["sample"] += 1
        self.held += FRAMES_PER_SAMPLE

    def on_reject(self, rec: RejectRecord) -> None:
        if rec.source != "decoder":
            self.pipeline_rejects[rec.reason] += 1
            return
        self.decoder_rejects[rec.reason] += 1
        reason = R(rec.reason)
        if reason in FRAME_LEVEL:
            self.held += 1
        elif reason in SAMPLE_LEVEL:
            self.held += FRAMES_PER_SAMPLE
        elif reason == R.INCOMPLETE_SAMPLE:
            missing = rec.detail.rsplit("missing ", 1)[1].split(", ")
            assert 1 <= len(missing) <= FRAMES_PER_SAMPLE - 1, rec.detail
            self.held += FRAMES_PER_SAMPLE - len(missing)
        else:
            assert reason == R.COUNTER_GAP, reason

    def on_residual(self, rec: Any) -> None:
        self.n["residual"] += 1

    def on_state(self, rec: Any) -> None:
        self.n["state"] += 1
        assert np.all(np.isfinite(rec.r_j2000_m)) and math.isfinite(rec.sigma_pos_m)

    def on_health(self, rec: Any) -> None:
        self.n["health"] += 1


def run_episode(seed: int, base: list[MagSample], sc: Scenario) -> Counter[str]:
    rng = random.Random(seed)
    pushes = mangle(rng, base)
    tally = Tally()
    pipe = Pipeline(fake_bundle(), sc, [tally], assembler_timeout_s=rng.choice([None, 1.0]),
                    health_every=100)
    for p in pushes:
        if p[0] == "frame":
            pipe.on_frame(p[1], p[2], p[3], p[4])
        else:
            pipe.on_can_message(p[1])
    pipe.close()
    c = pipe.counters
    n = len(pushes)
    where = f"episode seed {seed}"
    assert c["frames"] == tally.n["frame"] == n, where
    assert tally.held == n, (where, tally.held, n, tally.decoder_rejects)  # every frame accounted for
    assert c["samples_decoded"] == tally.n["sample"], where
    assert c["samples_decoded"] == c["samples_processed"] + sum(tally.pipeline_rejects.values()), where
    assert tally.n["state"] == tally.n["residual"] == c["samples_processed"], where
    assert Counter(pipe.rejects) == tally.decoder_rejects + tally.pipeline_rejects, where
    out = Counter({"frames": n, "samples": c["samples_decoded"], "states": c["samples_processed"],
                   "rejects": sum(pipe.rejects.values())})
    out.update({f"reject:{k}": v for k, v in pipe.rejects.items()})
    return out


def test_mangled_frame_streams_through_decoder_and_pipeline() -> None:
    base = make_samples(EPISODE_SAMPLES)
    sc = parse_scenario(scenario_text())
    totals = Counter[str]()
    episodes = 0
    t0 = time.perf_counter()
    while totals["frames"] < N_FRAMES:
        totals.update(run_episode(SEED * 1_000_003 + episodes, base, sc))
        episodes += 1
    wall = time.perf_counter() - t0
    assert totals["frames"] >= N_FRAMES
    # the mutators reached every path: clean samples, rejected samples and states all occur
    assert totals["states"] > 0 and totals["rejects"] > 0 and totals["samples"] > totals["states"]
    reasons = ", ".join(f"{k[7:]} {v}" for k, v in sorted(totals.items()) if k.startswith("reject:"))
    print(f"\nfuzz frames: {totals['frames']} frames in {episodes} episodes, {totals['samples']} samples "
          f"decoded, {totals['states']} states, {totals['rejects']} rejects ({reasons}), 0 crashes, "
          f"{wall:.1f} s")


# ------------------------------------------------------------------------------ scenario files

_VALUES = ["0", "-1", "1e308", "-1e308", "1e-320", "nan", "inf", "-inf", "-0.0", str(10 ** 30), "''",
           '"x"', '"' + "é" * 300 + '"', "true", "false", "[]", "[1, 2, 3]", "[[1], [2]]", '["a", 1]',
           "{}", "{a = 1}", "1979-05-27T07:32:00Z", "1979-05-27", "07:32:00", '"2000-13-45T99:00:00Z"',
           '"not a date"', "0x7F", "0o17", "0b101", "1_000", "3.0e2", "+5", '"""multi\nline"""']


def mutate_scenario(rng: random.Random, text: str) -> bytes:
    """One mutated scenario file (module docstring); 1–3 mutations of one of the kinds."""
    lines = text.splitlines(keepends=True)
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(10)
        kv = [i for i, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
        if op <= 3 and kv:  # a value replaced
            i = rng.choice(kv)
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {rng.choice(_VALUES)}\n"
        elif op == 4 and kv:  # a key renamed
            i = rng.choice(kv)
            key, val = lines[i].split("=", 1)
            lines[i] = f"{key.strip()}{rng.choice(['_x', 's', '2', ''])}x = {val.lstrip()}"
        elif op == 5 and lines:  # a line dropped, duplicated or two swapped
            i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
            k = rng.randrange(3)
            if k == 0:
                del lines[i]
            elif k == 1:
                lines.insert(i, lines[i])
            else:
                lines[i], lines[j] = lines[j], lines[i]
        elif op == 6:  # an unknown table, or a known one opened twice
            lines.append(rng.choice(["[unknown]\nx = 1\n", "[orbit]\nx = 1\n", "[filter.extra]\na = 2\n",
                                     "[[orbit]]\n"]))
        else:  # bytes
            raw = bytearray("".join(lines).encode())
            if not raw:
                break
            k = rng.randrange(4)
            pos = rng.randrange(len(raw))
            if k == 0:
                raw[pos] = rng.getrandbits(8)
            elif k == 1:
                raw[pos:pos] = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 8)))
            elif k == 2:
                del raw[pos:pos + rng.randint(1, 40)]
            else:
                del raw[pos:]
            return bytes(raw)
    return "".join(lines).encode()


def _bases() -> list[str]:
    paths = sorted((ROOT / "scenarios").rglob("*.toml"))
    paths += sorted((ROOT / "recordings").rglob("scenario.toml"))
    return [p.read_text() for p in paths]


def test_mutated_scenario_files_parse_or_are_config_errors(tmp_path: Path) -> None:
    bases = _bases()
    assert len(bases) >= 3
    rng = random.Random(SEED)
    outcome = Counter[str]()
    t0 = time.perf_counter()
    path = tmp_path / "scenario.toml"
    for i in range(N_SCENARIOS):
        raw = mutate_scenario(rng, rng.choice(bases))
        path.write_bytes(raw)
        try:
            sc = load_scenario(path)
        except ConfigError as exc:
            assert str(exc), raw
            outcome["config_error"] += 1
        except Exception as exc:  # noqa: BLE001 - a crash: report the file that caused it
            pytest.fail(f"file {i} (seed {SEED}) raised {type(exc).__name__}: {exc}\n--- file:\n{raw!r}")
        else:
            assert isinstance(sc, Scenario) and sc.name
            outcome["parsed"] += 1
    wall = time.perf_counter() - t0
    assert outcome["parsed"] + outcome["config_error"] == N_SCENARIOS  # every file accounted for
    assert outcome["parsed"] > 0 and outcome["config_error"] > 0  # both paths reached
    print(f"\nfuzz scenarios: {N_SCENARIOS} files, {outcome['parsed']} parsed, {outcome['config_error']} "
          f"ConfigError, 0 crashes, {wall:.1f} s")

"""Fault injection for ``firmware-sim generate`` / ``play``: seeded, deterministic, with a ledger.

Two levels:

* **sample level** (before encoding, physical or device faults): bias step, field jump (a one-
  sample outlier), frozen counter, NaN value, saturated value;
* **frame level** (after encoding, transport faults): drop, duplicate, reorder (swap with the
  next frame), corrupt (one bit flipped → CRC fails), wrong DLC (frame truncated), unknown ID
  (a foreign frame inserted).

Every injection is written to :attr:`FaultInjector.ledger` so a test can compare with the
decoder's :attr:`~hil.can.codec.SampleAssembler.counts`.

Spec string (``FaultSpec.parse``), comma-separated ``key=value`` items, e.g.
``"drop=0.01,dup=0.005,reorder=0.005,crc=0.002,dlc=0.001,bias_step=3600:x:50,jump=7200:200,freeze=100:5"``::

    ==================  ======================================================================
    ``drop=R``          drop a frame; ``R`` is a probability per frame (``0.01``) or explicit
    ``dup=R``           0-based frame indices of the clean stream, ``@i/j/k`` (``drop=@7/12``).
    ``reorder=R``       swap the frame with the next one (which then gets no other fault)
    ``crc=R``           flip one random bit of the 8 data bytes (CRC-8 detects every 1-bit error)
    ``dlc=R``           truncate the frame to a random length 0..7 (wrong DLC)
    ``unknown=R``       insert, after the frame, a frame with a random ID that is not ours
    ``nan=R``           sample level (``R`` per sample / sample indices): one random field axis NaN
    ``sat=R``           sample level: one random field axis beyond range (→ saturated code)
    ``bias_step=T:A:B`` from ``T`` s after the first sample on, add ``B`` nT on axis ``A`` (x|y|z);
                        repeatable, steps add up
    ``jump=T:S[:A]``    one-sample outlier of ``S`` nT at the first sample at or after ``T`` s; axis
                        ``A`` = x|y|z|mag (default ``mag``: along the field, so |B| changes by S)
    ``freeze=N:K``      samples N..N+K−1 (sample indices) all carry sample N's counter; repeatable
    ``seed=S``          seed of the generators (default 0)
    ==================  ======================================================================

Frame-level faults are exclusive per frame: one uniform draw per frame against the cumulative
probabilities in the order drop, dup, reorder, crc, dlc, unknown (explicit indices win, in the
same order).  The probabilities must add up to ≤ 1.  ``nan`` and ``sat`` are exclusive per
sample (nan first).  Each fault kind draws from its own generator
``numpy.random.default_rng([seed, kind_number])``, so adding one kind does not change where
the others fall.

What the decoder reports (see ``SampleAssembler``): drop → ``incomplete_sample`` (or
``counter_gap`` if all five frames of a sample went); dup → ``duplicate_frame``; reorder →
``frame_out_of_order`` + ``incomplete_sample``; crc → ``bad_crc`` + ``incomplete_sample``;
dlc → ``wrong_dlc`` + ``incomplete_sample``; unknown → ``unknown_id``; freeze N:K → K−1
``counter_repeat`` + one ``counter_gap``; nan → ``nan_value``; sat → ``saturated``.  Bias steps
and jumps are physically plausible: the decoder passes them on, the filter's innovation (NIS)
gate and bias states deal with them.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hil.can.codec import (
    FRAME_IDS,
    FRAME_SPACING_S,
    FRAMES_PER_SAMPLE,
    MagSample,
    TimedFrame,
    encode_stream,
)
from hil.errors import ConfigError

__all__ = ["Rate", "BiasStep", "Jump", "Freeze", "FaultSpec", "Injection", "FaultInjector",
           "FRAME_FAULTS", "SAMPLE_RATE_FAULTS"]

#: Frame-level fault kinds, in the order of the exclusive draw.
FRAME_FAULTS = ("drop", "dup", "reorder", "crc", "dlc", "unknown")
#: Sample-level rate faults.
SAMPLE_RATE_FAULTS = ("nan", "sat")
_KIND_NUMBER = {k: i for i, k in enumerate(FRAME_FAULTS + SAMPLE_RATE_FAULTS + ("frame_aux",))}
_AXES = {"x": 0, "y": 1, "z": 2}
_AXIS_NAMES = "xyz"
#: Value written into a "saturated" axis [nT]; the encoder clamps it to the saturated code.
SATURATING_VALUE_NT = 1.0e6


@dataclass(frozen=True)
class Rate:
    """A fault rate: probability per item ``p`` and/or explicit 0-based indices ``at``."""

    p: float = 0.0
    at: frozenset[int] = frozenset()

    def __bool__(self) -> bool:
        return self.p > 0.0 or bool(self.at)

    def __str__(self) -> str:
        if self.at and self.p == 0.0:
            return "@" + "/".join(str(i) for i in sorted(self.at))
        return repr(self.p)


@dataclass(frozen=True)
class BiasStep:
    """From ``t_s`` seconds after the first sample on, ``b_nT`` is added on body ``axis`` (0..2)."""

    t_s: float
    axis: int
    b_nT: float


@dataclass(frozen=True)
class Jump:
    """One-sample outlier of ``size_nT`` at the first sample at/after ``t_s``; ``axis`` None = along B."""

    t_s: float
    size_nT: float
    axis: int | None = None


@dataclass(frozen=True)
class Freeze:
    """Samples ``start`` .. ``start + n − 1`` all carry the counter of sample ``start``."""

    start: int
    n: int


@dataclass(frozen=True)
class FaultSpec:
    """What to inject; parse from a CLI string with :meth:`parse`, ``str()`` gives it back."""

    drop: Rate = Rate()
    dup: Rate = Rate()
    reorder: Rate = Rate()
    crc: Rate = Rate()
    dlc: Rate = Rate()
    unknown: Rate = Rate()
    nan: Rate = Rate()
    sat: Rate = Rate()
    bias_steps: tuple[BiasStep, ...] = ()
    jumps: tuple[Jump, ...] = ()
    freezes: tuple[Freeze, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        total = sum(getattr(self, k).p for k in FRAME_FAULTS)
        if total > 1.0:
            raise ConfigError(f"frame fault probabilities add up to {total} > 1", key="faults")
        if self.nan.p + self.sat.p > 1.0:
            raise ConfigError("nan + sat probabilities add up to more than 1", key="faults")

    @property
    def is_empty(self) -> bool:
        return not (any(getattr(self, k) for k in FRAME_FAULTS + SAMPLE_RATE_FAULTS)
                    or self.bias_steps or self.jumps or self.freezes)

    @classmethod
    def parse(cls, text: str | None) -> FaultSpec:
        """Parse ``"drop=0.01,crc=@5/9,bias_step=3600:x:50,jump=7200:200,freeze=100:5,seed=3"``.

        Empty text or ``"none"`` → no faults.  Errors are :class:`hil.errors.ConfigError` naming
        the item and the allowed form.
        """
        kw: dict[str, object] = {}
        steps: list[BiasStep] = []
        jumps: list[Jump] = []
        freezes: list[Freeze] = []
        if text is None or text.strip().lower() in ("", "none"):
            return cls()
        for item in text.split(","):
            item = item.strip()
            if not item:
                continue
            key, sep, val = item.partition("=")
            key, val = key.strip(), val.strip()
            if not sep or not val:
                raise ConfigError(f"fault item {item!r} is not key=value", key=key or item)
            try:
                if key in FRAME_FAULTS or key in SAMPLE_RATE_FAULTS:
                    if key in kw:
                        raise ConfigError(f"fault {key!r} given twice", key=key)
                    kw[key] = _parse_rate(val)
                elif key == "bias_step":
                    t, a, b = val.split(":")
                    steps.append(BiasStep(float(t), _axis(a), float(b)))
                elif key == "jump":
                    parts = val.split(":")
                    if len(parts) not in (2, 3):
                        raise ValueError("want T:SIZE[:AXIS]")
                    axis = None if len(parts) == 2 or parts[2].strip() == "mag" else _axis(parts[2])
                    jumps.append(Jump(float(parts[0]), float(parts[1]), axis))
                elif key == "freeze":
                    n0, k = val.split(":")
                    fr = Freeze(int(n0), int(k))
                    if fr.start < 0 or fr.n < 1:
                        raise ValueError("want N >= 0 and K >= 1")
                    freezes.append(fr)
                elif key == "seed":
                    kw["seed"] = int(val)
                else:
                    allowed = ", ".join(FRAME_FAULTS + SAMPLE_RATE_FAULTS
                                        + ("bias_step", "jump", "freeze", "seed"))
                    raise ConfigError(f"unknown fault {key!r}; allowed: {allowed}", key=key)
            except ConfigError:
                raise
            except ValueError as exc:
                raise ConfigError(f"bad fault item {item!r}: {exc} (syntax: {_SYNTAX.get(key, '')})",
                                  key=key) from None
        return cls(bias_steps=tuple(steps), jumps=tuple(jumps), freezes=tuple(freezes), **kw)  # type: ignore[arg-type]

    def __str__(self) -> str:
        items = [f"{k}={getattr(self, k)}" for k in FRAME_FAULTS + SAMPLE_RATE_FAULTS if getattr(self, k)]
        items += [f"bias_step={_g(s.t_s)}:{_AXIS_NAMES[s.axis]}:{_g(s.b_nT)}" for s in self.bias_steps]
        items += [f"jump={_g(j.t_s)}:{_g(j.size_nT)}:{'mag' if j.axis is None else _AXIS_NAMES[j.axis]}"
                  for j in self.jumps]
        items += [f"freeze={f.start}:{f.n}" for f in self.freezes]
        if self.seed:
            items.append(f"seed={self.seed}")
        return ",".join(items) if items else "none"


_SYNTAX = {k: "P in [0,1] or @i/j/k" for k in FRAME_FAULTS + SAMPLE_RATE_FAULTS}
_SYNTAX.update(bias_step="T_s:AXIS:B_nT, AXIS x|y|z", jump="T_s:SIZE_nT[:AXIS], AXIS x|y|z|mag",
               freeze="N:K (sample index, count)", seed="integer")


def _g(x: float) -> str:
    return f"{x:g}"


def _axis(a: str) -> int:
    a = a.strip().lower()
    if a not in _AXES:
        raise ValueError(f"axis {a!r} is not x, y or z")
    return _AXES[a]


def _parse_rate(val: str) -> Rate:
    if val.startswith("@"):
        idx = frozenset(int(x) for x in val[1:].split("/") if x)
        if any(i < 0 for i in idx):
            raise ValueError("indices must be >= 0")
        return Rate(0.0, idx)
    p = float(val)
    if not 0.0 <= p <= 1.0 or math.isnan(p):
        raise ValueError(f"probability {p} not in [0, 1]")
    return Rate(p)


@dataclass(frozen=True)
class Injection:
    """One ledger line: ``kind`` (a FaultSpec key), the sample and (frame faults) frame index."""

    kind: str
    sample_index: int
    frame_index: int | None
    detail: str


class FaultInjector:
    """Apply a :class:`FaultSpec` to samples and frames, recording every injection.

    Sample indices are positions in the sample sequence given to :meth:`apply_samples`; frame
    indices are positions in the (clean) frame sequence given to :meth:`apply_frames`, and a
    frame fault's ``sample_index`` is ``frame_index // 5`` (valid for the regular stream of
    :func:`~hil.can.codec.encode_stream`).
    """

    def __init__(self, spec: FaultSpec | str | None) -> None:
        self.spec = spec if isinstance(spec, FaultSpec) else FaultSpec.parse(spec)
        self.ledger: list[Injection] = []

    def _rng(self, kind: str) -> np.random.Generator:
        return np.random.default_rng([self.spec.seed, _KIND_NUMBER[kind]])

    def _log(self, kind: str, sample_index: int, frame_index: int | None, detail: str) -> None:
        self.ledger.append(Injection(kind, sample_index, frame_index, detail))

    def counts(self) -> Counter[str]:
        """Number of injections per kind."""
        return Counter(e.kind for e in self.ledger)

    # -- sample level ------------------------------------------------------------------------
    def apply_samples(self, samples: Sequence[MagSample]) -> list[MagSample]:
        """Sample-level faults: bias steps, jumps, NaN / saturated axes, frozen counters."""
        spec = self.spec
        n = len(samples)
        if n == 0:
            return []
        t_s = np.array([s.t_unix_utc_s for s in samples])
        b = np.array([s.b_body_nT for s in samples])  # (n, 3), a writable copy
        counters = [s.counter for s in samples]
        t0 = t_s[0]
        for st in spec.bias_steps:
            hit = t_s >= t0 + st.t_s
            if hit.any():
                b[hit, st.axis] += st.b_nT
                self._log("bias_step", int(np.argmax(hit)), None,
                          f"{st.b_nT:g} nT on {_AXIS_NAMES[st.axis]} from t0+{st.t_s:g} s "
                          f"({int(hit.sum())} samples)")
        for jp in spec.jumps:
            hit = t_s >= t0 + jp.t_s
            if hit.any():
                i = int(np.argmax(hit))
                if jp.axis is None:
                    norm = float(np.linalg.norm(b[i]))
                    u = b[i] / norm if norm > 0 else np.array([1.0, 0.0, 0.0])
                    b[i] += jp.size_nT * u
                else:
                    b[i, jp.axis] += jp.size_nT
                self._log("jump", i, None, f"{jp.size_nT:g} nT along "
                          f"{'B' if jp.axis is None else _AXIS_NAMES[jp.axis]} at t0+{t_s[i] - t0:g} s")
        nan_hit = self._hits("nan", spec.nan, n)
        sat_hit = self._hits("sat", spec.sat, n) & ~nan_hit
        rng_nan, rng_sat = self._rng("nan"), self._rng("sat")
        for i in np.flatnonzero(nan_hit).tolist():
            ax = int(rng_nan.integers(3))
            b[i, ax] = np.nan
            self._log("nan", int(i), None, f"axis {_AXIS_NAMES[ax]} NaN")
        for i in np.flatnonzero(sat_hit).tolist():
            ax = int(rng_sat.integers(3))
            sign = 1.0 if rng_sat.random() < 0.5 else -1.0
            b[i, ax] = sign * SATURATING_VALUE_NT
            self._log("sat", int(i), None, f"axis {_AXIS_NAMES[ax]} {sign * SATURATING_VALUE_NT:+g} nT")
        for fr in spec.freezes:
            if fr.start >= n:
                continue
            c = counters[fr.start]
            stop = min(n, fr.start + fr.n)
            for i in range(fr.start, stop):
                counters[i] = c
            self._log("freeze", fr.start, None, f"samples {fr.start}..{stop - 1} carry counter {c & 0xFF}")
        return [s if (counters[i] == s.counter and np.array_equal(b[i], s.b_body_nT))
                else dataclasses.replace(s, counter=counters[i], b_body_nT=b[i])
                for i, s in enumerate(samples)]

    def _hits(self, kind: str, rate: Rate, n: int) -> np.ndarray:
        u = self._rng(kind).random(n)
        hit = u < rate.p
        for i in rate.at:
            if i < n:
                hit[i] = True
        return hit

    # -- frame level -------------------------------------------------------------------------
    def apply_frames(self, frames: Sequence[TimedFrame]) -> list[TimedFrame]:
        """Frame-level faults on a frame sequence; the output keeps timestamps non-decreasing."""
        spec = self.spec
        n = len(frames)
        rates = [getattr(spec, k) for k in FRAME_FAULTS]
        if not any(rates):
            return list(frames)
        u = self._rng("drop").random(n)  # the one exclusive draw per frame
        cum = np.cumsum([r.p for r in rates])
        aux = self._rng("frame_aux")
        out: list[TimedFrame] = []
        i = 0
        while i < n:
            f = frames[i]
            kind = next((k for k, r in zip(FRAME_FAULTS, rates, strict=True) if i in r.at), None)
            if kind is None:
                j = int(np.searchsorted(cum, u[i], side="right"))
                kind = FRAME_FAULTS[j] if j < len(FRAME_FAULTS) and u[i] < cum[-1] else None
            si = i // FRAMES_PER_SAMPLE
            if kind is None:
                out.append(f)
            elif kind == "drop":
                self._log("drop", si, i, f"0x{f.arbitration_id:03X} dropped")
            elif kind == "dup":
                out += [f, f]
                self._log("dup", si, i, f"0x{f.arbitration_id:03X} sent twice")
            elif kind == "reorder":
                if i + 1 >= n:
                    out.append(f)
                else:
                    g = frames[i + 1]
                    out += [TimedFrame(f.t_s, g.arbitration_id, g.data),
                            TimedFrame(g.t_s, f.arbitration_id, f.data)]
                    self._log("reorder", si, i, f"frames {i} and {i + 1} swapped")
                    i += 1
            elif kind == "crc":
                bit = int(aux.integers(8 * len(f.data)))
                data = bytearray(f.data)
                data[bit // 8] ^= 1 << (bit % 8)
                out.append(TimedFrame(f.t_s, f.arbitration_id, bytes(data)))
                self._log("crc", si, i, f"0x{f.arbitration_id:03X} bit {bit} flipped")
            elif kind == "dlc":
                length = int(aux.integers(len(f.data)))
                out.append(TimedFrame(f.t_s, f.arbitration_id, f.data[:length]))
                self._log("dlc", si, i, f"0x{f.arbitration_id:03X} truncated to {length} bytes")
            else:  # unknown
                fid = int(aux.integers(0x800))
                while fid in FRAME_IDS:
                    fid = int(aux.integers(0x800))
                payload = bytes(aux.integers(0, 256, 8, dtype=np.uint8).tolist())
                out += [f, TimedFrame(f.t_s, fid, payload)]
                self._log("unknown", si, i, f"foreign frame 0x{fid:03X} inserted")
            i += 1
        return out

    def inject(self, samples: Sequence[MagSample],
               frame_spacing_s: float = FRAME_SPACING_S) -> list[TimedFrame]:
        """Sample faults, encode (:func:`~hil.can.codec.encode_stream`), frame faults."""
        return self.apply_frames(encode_stream(self.apply_samples(samples), frame_spacing_s))

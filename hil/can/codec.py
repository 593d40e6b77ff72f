"""The CAN codec of the magnetometer front end: ONE module for both sides of the bus.

The device (``firmware_sim``) encodes each :class:`MagSample` into five classic 8-byte CAN frames
with 11-bit IDs; the receiver (``hil``) feeds frames one by one into a :class:`SampleAssembler`,
which returns completed samples and :class:`Reject` records (docs/guide/can.md: every bad input counted,
never an exception, never silently passed on).  The interface definition is ``magnav.dbc`` next
to this file; the frames, signals, STATUS bits and CRC are in :mod:`hil.can.layout` (re-exported
here), which checks its layout against the DBC; encoding and decoding here are integer bit
operations on that layout.

Special raw codes: i24 ``-2**23`` = no value (NaN); field ``±(2**23 - 1)`` = saturated (a value
beyond ±83,886.07 nT is clamped there by the encoder); time ``2**48 - 1`` = no value.

Quaternion convention: ``q_body_from_j2000 = (q0, q1, q2, q3)``, scalar first, unit norm,
Hamilton product, rotating J2000 vectors into the body frame::

    v_body = q ⊗ (0, v_J2000) ⊗ q*  =  A(q) · v_J2000,
    A(q) = (q0² − |q_v|²) I + 2 q_v q_vᵀ + 2 q0 [q_v×],   q_v = (q1, q2, q3)

(the matrix is :func:`hil.physics.attitude.quat_to_matrix`).  ``q`` and ``−q`` are the same attitude.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.can.layout import (
    CRC8_INIT,
    CRC8_POLY,
    CRC8_XOROUT,
    DBC_PATH,
    FIELD_LSB_NT,
    FRAME_IDS,
    FRAME_SPACING_S,
    FRAMES,
    FRAMES_PER_SAMPLE,
    QUAT_LSB,
    TIME_LSB_S,
    FrameDef,
    SignalDef,
    Status,
    crc8,
    frame_crc,
    load_dbc,
    verify_dbc_layout,
)

__all__ = [
    "DBC_PATH", "FRAMES", "FRAME_IDS", "FRAMES_PER_SAMPLE", "FRAME_SPACING_S", "FIELD_LSB_NT",
    "QUAT_LSB", "TIME_LSB_S", "FIELD_MAX_NT", "MagSample", "Status", "RejectReason", "Reject",
    "Event", "TimedFrame", "SampleAssembler", "crc8", "frame_crc", "load_dbc", "verify_dbc_layout",
    "encode_sample", "encode_stream", "decode_frames", "is_sample_start", "FrameBatch", "GroupDecode",
    "decode_groups",
    "CRC8_INIT", "CRC8_POLY", "CRC8_XOROUT", "FrameDef", "SignalDef",
]

_TIME_TICKS_PER_S = 1000  # time tag ticks per second (1 / TIME_LSB_S)

_I24_MAX = (1 << 23) - 1
#: Raw i24 code for "no value" (NaN).
I24_NO_VALUE = -(1 << 23)
#: Raw i24 codes ±I24_SATURATED mean "saturated" (field) / invalid (quaternion).
I24_SATURATED = _I24_MAX
_U48_MAX = (1 << 48) - 1
#: Raw u48 time code for "no value".
TIME_NO_VALUE = _U48_MAX
#: Largest field magnitude per axis that is not saturated [nT].
FIELD_MAX_NT = (_I24_MAX - 1) * FIELD_LSB_NT
#: Tolerance on |q| − 1 of a received quaternion (quantisation gives ≤ 4e-7).
QUAT_NORM_TOL = 1e-3

_M8 = 0xFF
_M16 = 0xFFFF
_M24 = 0xFFFFFF
_M48 = _U48_MAX

_SLOT_OF_ID: dict[int, int] = {fid: i for i, fid in enumerate(FRAME_IDS)}
#: STATUS words seen so far as :class:`Status` values (an IntFlag costs about a microsecond to make).
_STATUS_OF: dict[int, Status] = {}


# --------------------------------------------------------------------------------------------
# The sample
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, init=False)
class MagSample:
    """One magnetometer sample as produced by the device.

    Attributes
    ----------
    counter : int
        Per-sample counter, 0..255, +1 per sample, wraps 255 → 0 (the encoder masks with 0xFF).
    t_unix_utc_s : float
        POSIX time of the measurement [s], UTC (leap seconds not counted), 1 ms resolution on
        the wire.  Travels in the payload: receive time means nothing in a faster-than-real-time
        replay.
    b_body_nT : ndarray (3,)
        Measured magnetic field in the body frame [nT].
    q_body_from_j2000 : ndarray (4,)
        Attitude quaternion, scalar first, unit, rotating J2000 vectors into the body frame
        (``v_body = A(q) v_J2000``, see :func:`hil.physics.attitude.quat_to_matrix`).  NaN where the
        attitude is unknown (then ``Status.ATTITUDE_INVALID`` must be set).
    status : Status
        Bit flags (:class:`Status`).

    Notes
    -----
    Arrays are stored as read-only float64 copies.  Equality is identity (arrays inside); compare
    with :meth:`close_to`.
    """

    counter: int
    t_unix_utc_s: float
    b_body_nT: NDArray[np.float64]
    q_body_from_j2000: NDArray[np.float64]
    status: Status = Status(0)

    def __init__(self, counter: int, t_unix_utc_s: float, b_body_nT: ArrayLike, q_body_from_j2000: ArrayLike,
                 status: int = 0) -> None:
        b = np.array(b_body_nT, dtype=np.float64).reshape(3)
        q = np.array(q_body_from_j2000, dtype=np.float64).reshape(4)
        b.setflags(write=False)
        q.setflags(write=False)
        object.__setattr__(self, "counter", int(counter))
        object.__setattr__(self, "t_unix_utc_s", float(t_unix_utc_s))
        object.__setattr__(self, "b_body_nT", b)
        object.__setattr__(self, "q_body_from_j2000", q)
        object.__setattr__(self, "status", Status(int(status)))

    @classmethod
    def _of_decoded(cls, counter: int, t_unix_utc_s: float, b_body_nT: NDArray[np.float64],
                    q_body_from_j2000: NDArray[np.float64], status: int) -> MagSample:
        """A sample from values already decoded into read-only float64 arrays (3,) and (4,), kept as
        they are (:func:`decode_groups` hands out rows of its read-only blocks)."""
        s = object.__new__(cls)
        object.__setattr__(s, "counter", counter)
        object.__setattr__(s, "t_unix_utc_s", t_unix_utc_s)
        object.__setattr__(s, "b_body_nT", b_body_nT)
        object.__setattr__(s, "q_body_from_j2000", q_body_from_j2000)
        st = _STATUS_OF.get(status)
        if st is None:
            st = _STATUS_OF.setdefault(status, Status(status))
        object.__setattr__(s, "status", st)
        return s

    def replace(self, **changes: Any) -> MagSample:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def close_to(self, other: MagSample, *, b_tol_nT: float = FIELD_LSB_NT / 2 + 1e-9,
                 q_tol: float = QUAT_LSB / 2 + 1e-12, t_tol_s: float = TIME_LSB_S / 2 + 1e-6) -> bool:
        """True when ``other`` equals this sample within the wire quantisation (NaN == NaN)."""
        return (self.counter & _M8) == (other.counter & _M8) and int(self.status) == int(other.status) \
            and abs(self.t_unix_utc_s - other.t_unix_utc_s) <= t_tol_s \
            and bool(np.allclose(self.b_body_nT, other.b_body_nT, rtol=0, atol=b_tol_nT, equal_nan=True)) \
            and bool(np.allclose(self.q_body_from_j2000, other.q_body_from_j2000, rtol=0, atol=q_tol,
                                 equal_nan=True))


# --------------------------------------------------------------------------------------------
# Encoder (device side)
# --------------------------------------------------------------------------------------------


class TimedFrame(NamedTuple):
    """A frame with its recording time: ``t_s`` mission time [POSIX s], ``data`` (DLC = len)."""

    t_s: float
    arbitration_id: int
    data: bytes


def _q_i24(x: float, lsb: float) -> int:
    """Quantise to i24: NaN → no-value code; beyond range (incl. ±inf) → ±saturated code."""
    if math.isnan(x):
        return I24_NO_VALUE
    r = x / lsb
    if r >= _I24_MAX:
        return _I24_MAX
    if r <= -_I24_MAX:
        return -_I24_MAX
    return round(r)


def _time_raw(t_s: float) -> int:
    if math.isnan(t_s):
        return TIME_NO_VALUE
    raw = round(t_s * _TIME_TICKS_PER_S)
    if not 0 <= raw < TIME_NO_VALUE:
        raise ValueError(f"time tag {t_s!r} s is outside the u48 ms range 1970..+8900 years")
    return raw


def _frame(arbitration_id: int, word: int) -> bytes:
    """Pack a 56-bit payload word (counter in bits 0..7) and append the CRC in byte 7."""
    body = (word & ((1 << 56) - 1)).to_bytes(7, "little")
    return body + bytes((frame_crc(arbitration_id, body),))


def encode_sample(sample: MagSample) -> list[tuple[int, bytes]]:
    """Encode one sample into its five frames ``[(arbitration_id, data8), ...]`` in sending order.

    Quantisation: time rounded to 1 ms, field to 0.01 nT (clamped to the saturated code beyond
    ±83,886.06 nT), quaternion components to 2**-22; NaN → the no-value code.  The counter is
    taken mod 256 and the status mod 2**16.  Raises ``ValueError`` only for a time tag before
    1970 (a programming error on the device side).
    """
    c = sample.counter & _M8
    b = sample.b_body_nT
    q = sample.q_body_from_j2000
    bx, by, bz = (_q_i24(float(v), FIELD_LSB_NT) & _M24 for v in b)
    q0, q1, q2, q3 = (_q_i24(float(v), QUAT_LSB) & _M24 for v in q)
    status = int(sample.status) & _M16
    return [
        (0x101, _frame(0x101, c | (_time_raw(sample.t_unix_utc_s) << 8))),
        (0x102, _frame(0x102, c | (bx << 8) | (by << 32))),
        (0x103, _frame(0x103, c | (bz << 8) | (status << 32))),
        (0x104, _frame(0x104, c | (q0 << 8) | (q1 << 32))),
        (0x105, _frame(0x105, c | (q2 << 8) | (q3 << 32))),
    ]


def encode_stream(samples: Iterable[MagSample], frame_spacing_s: float = FRAME_SPACING_S) -> list[TimedFrame]:
    """Frames of many samples with recording times: frame k of a sample at ``t + k·frame_spacing_s``.

    The recording time is the sample's own time tag (mission time), so a log's spacing is the
    sampling spacing.
    """
    out: list[TimedFrame] = []
    for s in samples:
        for k, (fid, data) in enumerate(encode_sample(s)):
            out.append(TimedFrame(s.t_unix_utc_s + k * frame_spacing_s, fid, data))
    return out


def is_sample_start(arbitration_id: int) -> bool:
    """True for the frame that opens a sample in the sending order (MAG_TIME)."""
    return arbitration_id == FRAME_IDS[0]


# --------------------------------------------------------------------------------------------
# Decoder (receiver side)
# --------------------------------------------------------------------------------------------


def _s24(u: int) -> int:
    return u - ((u & 0x800000) << 1)


class RawSample(NamedTuple):
    """Raw integer codes of one sample (as on the wire)."""

    counter: int
    t_ms: int
    b: tuple[int, int, int]
    q: tuple[int, int, int, int]
    status: int


def _raw_from_frames(frames: Sequence[bytes]) -> RawSample:
    v0, v1, v2, v3, v4 = (int.from_bytes(f, "little") for f in frames)
    return RawSample(
        v0 & _M8,
        (v0 >> 8) & _M48,
        (_s24((v1 >> 8) & _M24), _s24((v1 >> 32) & _M24), _s24((v2 >> 8) & _M24)),
        (_s24((v3 >> 8) & _M24), _s24((v3 >> 32) & _M24), _s24((v4 >> 8) & _M24), _s24((v4 >> 32) & _M24)),
        (v2 >> 32) & _M16,
    )


def _sample_from_raw(raw: RawSample) -> MagSample:
    nan = math.nan
    b = [nan if r == I24_NO_VALUE else r * FIELD_LSB_NT for r in raw.b]
    q = [nan if r == I24_NO_VALUE else r * QUAT_LSB for r in raw.q]
    t = nan if raw.t_ms == TIME_NO_VALUE else raw.t_ms / _TIME_TICKS_PER_S
    return MagSample(raw.counter, t, np.array(b), np.array(q), Status(raw.status))


def decode_frames(frames: Sequence[bytes]) -> MagSample:
    """Decode the five data fields (in :data:`FRAMES` order) of one sample, no checks at all.

    Sentinels become NaN; saturated codes decode to ±83,886.07 nT.  For checked decoding use
    :class:`SampleAssembler`.
    """
    return _sample_from_raw(_raw_from_frames(frames))


# --------------------------------------------------------------------------------------------
# Batch decoding: many frames at once, for the assembler's fast path
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FrameBatch:
    """Frames as arrays, in arrival order: ``t_s`` (N,) receive (or mission) time [s],
    ``arbitration_id`` (N,) int64, ``dlc`` (N,) int64, ``data`` the N payloads as ``bytes``, and
    ``payload`` (N, 8) uint8 (a payload's first 8 bytes, zero-padded; meaningful where
    ``len(data[k]) == 8``).  :func:`decode_groups`, :meth:`hil.pipeline.Pipeline.on_frame_batch` and
    :meth:`hil.pipeline.Pipeline.run` take it."""

    t_s: NDArray[np.float64]
    arbitration_id: NDArray[np.int64]
    dlc: NDArray[np.int64]
    data: Sequence[bytes]
    payload: NDArray[np.uint8]
    data_len: NDArray[np.int64]

    @classmethod
    def from_frames(cls, t_s: Sequence[float], arbitration_id: Sequence[int], data: Sequence[bytes],
                    dlc: Sequence[int] | None = None) -> FrameBatch:
        """A batch from per-frame sequences (``dlc`` defaults to each payload's length)."""
        blobs = [bytes(d) for d in data]
        n = len(blobs)
        lens = np.fromiter((len(d) for d in blobs), dtype=np.int64, count=n)
        payload = np.zeros((n, 8), dtype=np.uint8)
        if n and bool((lens == 8).all()):
            payload[:] = np.frombuffer(b"".join(blobs), dtype=np.uint8).reshape(n, 8)
        else:
            for k, d in enumerate(blobs):
                payload[k, :min(len(d), 8)] = np.frombuffer(d[:8], dtype=np.uint8)
        dl = lens.copy() if dlc is None else np.asarray(dlc, dtype=np.int64).reshape(n)
        return cls(np.asarray(t_s, dtype=np.float64).reshape(n),
                   np.asarray(arbitration_id, dtype=np.int64).reshape(n), dl, blobs, payload, lens)

    def __len__(self) -> int:
        return len(self.data)


_CRC8_NP = np.array([crc8(bytes((b,)), init=0, xorout=0) for b in range(256)], dtype=np.uint8)


class GroupDecode(NamedTuple):
    """The well-formed sample groups of a :class:`FrameBatch` (:func:`decode_groups`), one entry per
    group, in frame order: ``start`` index of its MAG_TIME frame, its ``counter``, raw time tag
    ``t_ms``, the decoded values (``t_unix_utc_s``, ``b_body_nT`` (G, 3), ``q_body_from_j2000``
    (G, 4), ``status``), and ``valid``: the sample passes every check of
    :meth:`SampleAssembler._complete` but the time order (which depends on the samples accepted
    before it)."""

    start: NDArray[np.int64]
    counter: NDArray[np.int64]
    t_ms: NDArray[np.int64]
    t_unix_utc_s: NDArray[np.float64]
    b_body_nT: NDArray[np.float64]
    q_body_from_j2000: NDArray[np.float64]
    status: NDArray[np.int64]
    valid: NDArray[np.bool_]


def _frame_crcs(ids: NDArray[np.int64], payload: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """:func:`frame_crc` of every frame (the same table walk, over all frames at once)."""
    table = _CRC8_NP
    crc = table[(CRC8_INIT ^ ((ids >> 8) & 0xFF)).astype(np.intp)]
    crc = table[crc ^ (ids & 0xFF).astype(np.uint8)]
    for i in range(7):
        crc = table[crc ^ payload[:, i]]
    return crc ^ np.uint8(CRC8_XOROUT)


def _s24_np(u: NDArray[np.int64]) -> NDArray[np.int64]:
    return u - ((u & 0x800000) << 1)


def decode_groups(batch: FrameBatch, timeout_s: float | None) -> GroupDecode:
    """Find the well-formed groups of a batch and decode them at once.

    A well-formed group is five consecutive frames with the IDs 0x101..0x105 in sending order, DLC 8
    and 8 data bytes each, a good CRC each, one counter, and each frame's time no more than
    ``timeout_s`` [s] after the first's (None: no limit), i.e. frames that
    :meth:`SampleAssembler.push`, given them one by one after a closed sample of the previous
    counter, takes into one sample without a reject.  Values are decoded by the rules of
    :func:`decode_frames` with the same float64 operations, so they are bit for bit the per-frame
    path's.
    """
    ids, pl = batch.arbitration_id, batch.payload
    n = len(batch)
    empty_i = np.zeros(0, dtype=np.int64)
    if n < FRAMES_PER_SAMPLE:
        z = np.zeros((0,), dtype=np.float64)
        return GroupDecode(empty_i, empty_i, empty_i, z, np.zeros((0, 3)), np.zeros((0, 4)), empty_i,
                           np.zeros(0, dtype=bool))
    ok = (batch.dlc == 8) & (batch.data_len == 8) & (_frame_crcs(ids, pl) == pl[:, 7])
    m = n - FRAMES_PER_SAMPLE + 1
    cand = np.ones(m, dtype=bool)
    c0 = pl[:m, 0]
    t0 = batch.t_s[:m]
    for k, fid in enumerate(FRAME_IDS):
        sl = slice(k, k + m)
        cand &= (ids[sl] == fid) & ok[sl] & (pl[sl, 0] == c0)
        if k and timeout_s is not None:
            cand &= ~(batch.t_s[sl] - t0 > timeout_s)
    start = np.flatnonzero(cand).astype(np.int64)
    w = [pl[start + k].astype(np.int64) for k in range(FRAMES_PER_SAMPLE)]

    def field(k: int, byte0: int, nbytes: int) -> NDArray[np.int64]:
        v = np.zeros(start.size, dtype=np.int64)
        for j in range(nbytes):
            v |= w[k][:, byte0 + j] << (8 * j)
        return v

    t_ms = field(0, 1, 6)
    b = np.stack([_s24_np(field(1, 1, 3)), _s24_np(field(1, 4, 3)), _s24_np(field(2, 1, 3))], axis=1)
    status = field(2, 4, 2)
    q = np.stack([_s24_np(field(3, 1, 3)), _s24_np(field(3, 4, 3)), _s24_np(field(4, 1, 3)),
                  _s24_np(field(4, 4, 3))], axis=1)
    att_invalid = (status & int(Status.ATTITUDE_INVALID)) != 0
    q_none = q == I24_NO_VALUE
    valid = (t_ms != TIME_NO_VALUE) & ~(b == I24_NO_VALUE).any(axis=1) & (att_invalid | ~q_none.any(axis=1))
    valid &= ~(np.abs(b) == _I24_MAX).any(axis=1) & ~(np.abs(q) == _I24_MAX).any(axis=1)
    valid &= (status & int(Status.SENSOR_SATURATED)) == 0
    bf = b.astype(np.float64) * FIELD_LSB_NT
    qf = np.where(q_none, np.nan, q.astype(np.float64) * QUAT_LSB)
    # |q| as _complete sums it: ((q0² + q1²) + q2²) + q3²
    qn = np.sqrt(((qf[:, 0] * qf[:, 0] + qf[:, 1] * qf[:, 1]) + qf[:, 2] * qf[:, 2]) + qf[:, 3] * qf[:, 3])
    with np.errstate(invalid="ignore"):
        q_ok = np.isfinite(qn) & ~(np.abs(qn - 1.0) > QUAT_NORM_TOL)
    valid &= att_invalid | q_ok
    t = t_ms.astype(np.float64) / _TIME_TICKS_PER_S
    bf.setflags(write=False)
    qf.setflags(write=False)
    return GroupDecode(start, w[0][:, 0].copy(), t_ms, t, bf, qf, status, valid)


class RejectReason(enum.StrEnum):
    """Why a frame or a sample was rejected (docs/guide/can.md). The value is the stable string code."""

    WRONG_DLC = "wrong_dlc"                    #: frame DLC / data length ≠ 8
    UNKNOWN_ID = "unknown_id"                  #: arbitration ID not one of ours (or extended)
    BAD_CRC = "bad_crc"                        #: CRC-8 mismatch
    ERROR_FRAME = "error_frame"                #: bus error frame or remote frame (push_message)
    COUNTER_GAP = "counter_gap"                #: counter skipped ≥ 1 sample (one per gap)
    COUNTER_REPEAT = "counter_repeat"          #: a new sample reused the previous counter
    DUPLICATE_FRAME = "duplicate_frame"        #: byte-identical frame received again
    FRAME_OUT_OF_ORDER = "frame_out_of_order"  #: frame out of sending order or of an older sample
    INCOMPLETE_SAMPLE = "incomplete_sample"    #: next counter began / timeout before all 5 frames
    TIME_DUPLICATE = "time_duplicate"          #: time tag equal to the last accepted sample's
    TIME_OUT_OF_ORDER = "time_out_of_order"    #: time tag earlier than the last accepted sample's
    NAN_VALUE = "nan_value"                    #: a no-value code in time/field (or undeclared in q)
    SATURATED = "saturated"                    #: saturated field code or Status.SENSOR_SATURATED
    BAD_QUATERNION = "bad_quaternion"          #: | |q| − 1 | > QUAT_NORM_TOL with valid attitude


@dataclass(frozen=True)
class Reject:
    """A rejected frame or sample.

    ``timestamp`` is the receive time of the frame that triggered the decision [s] (the bus's
    clock, or the log's mission time offline).  Sample-level rejects carry ``counter``,
    ``t_unix_utc_s`` (when known) and the decoded ``sample`` (values may be NaN / saturated).
    """

    reason: RejectReason
    detail: str
    timestamp: float
    arbitration_id: int | None = None
    counter: int | None = None
    t_unix_utc_s: float | None = None
    sample: MagSample | None = field(default=None, repr=False)


Event = MagSample | Reject

#: A frame whose counter is 1..STALE_WINDOW samples behind the current one is a late frame
#: (out of order); farther back is taken as a forward jump (a long outage wrapped the counter).
STALE_WINDOW = 8


class SampleAssembler:
    """Receiver: frames in, completed samples and :class:`Reject` records out.

    Rules (every violation is one :class:`Reject`, counted in :attr:`counts`; nothing raises):

    1. Per frame: known ID (else ``unknown_id``), DLC 8 (``wrong_dlc``), CRC (``bad_crc``).
    2. Frames group by counter. A counter 1..247 ahead of the current one finalises the current
       sample (``incomplete_sample`` if it lacks frames) and opens a new one; more than 1 ahead
       is also one ``counter_gap`` (detail: how many samples are missing).  1..STALE_WINDOW
       behind: ``frame_out_of_order`` (a late frame; dropped).
    3. Within a sample the frames must arrive in sending order (0x101..0x105); a frame for a slot
       before one already filled is ``frame_out_of_order`` (dropped, so the sample ends
       incomplete).  A byte-identical copy of a received frame is ``duplicate_frame`` (dropped,
       harmless).  A *different* frame for a filled slot with the same counter is a new sample
       that reused the counter: the current one is finalised, the new one is rejected whole as
       ``counter_repeat`` when it completes.
    4. A sample is complete when all five slots are filled; then, in this order: counter repeat,
       ``nan_value`` (time or field no-value code; quaternion no-value unless
       ``Status.ATTITUDE_INVALID`` is set), ``saturated`` (field code ±(2**23−1) or
       ``Status.SENSOR_SATURATED``; quaternion extreme codes too), ``bad_quaternion``,
       ``time_duplicate`` / ``time_out_of_order`` against the last *accepted* sample.
    5. A sample still open ``timeout_s`` after its first frame (by the ``timestamp`` passed in)
       is ``incomplete_sample`` at the next :meth:`push` or :meth:`poll`; :meth:`close` ends the
       stream (an open sample is incomplete).

    Bias steps and field jumps are physically plausible values: they pass here and are the
    filter's innovation gate's business.
    """

    def __init__(self, timeout_s: float | None = 1.0) -> None:
        self.timeout_s = timeout_s
        self.counts: dict[RejectReason, int] = {r: 0 for r in RejectReason}
        self.n_frames = 0
        self.n_samples = 0
        self.n_missing_samples = 0
        self._cur: int | None = None
        self._slots: list[bytes | None] = [None] * FRAMES_PER_SAMPLE
        self._n_filled = 0
        self._hi = -1
        self._open = False
        self._repeat = False
        self._open_ts = 0.0
        self._last_t_ms: int | None = None

    @property
    def sample_open(self) -> bool:
        """True while some but not all frames of a sample have come."""
        return self._open

    # -- helpers -----------------------------------------------------------------------------
    def _reject(self, reason: RejectReason, detail: str, ts: float, arbitration_id: int | None = None,
                counter: int | None = None, t_unix_utc_s: float | None = None,
                sample: MagSample | None = None) -> Reject:
        self.counts[reason] += 1
        return Reject(reason, detail, ts, arbitration_id, counter, t_unix_utc_s, sample)

    def _start(self, counter: int, ts: float, repeat: bool = False) -> None:
        self._cur = counter
        self._slots = [None] * FRAMES_PER_SAMPLE
        self._n_filled = 0
        self._hi = -1
        self._open = True
        self._repeat = repeat
        self._open_ts = ts

    def _incomplete(self, ts: float, why: str) -> Reject:
        self._open = False
        missing = [FRAMES[i].name for i, s in enumerate(self._slots) if s is None]
        t = None
        if self._slots[0] is not None:
            t_ms = (int.from_bytes(self._slots[0], "little") >> 8) & _M48
            t = None if t_ms == TIME_NO_VALUE else t_ms / _TIME_TICKS_PER_S
        return self._reject(RejectReason.INCOMPLETE_SAMPLE, f"{why}; missing {', '.join(missing)}", ts,
                            counter=self._cur, t_unix_utc_s=t)

    def _complete(self, ts: float) -> Event:
        self._open = False
        raw = _raw_from_frames(self._slots)  # type: ignore[arg-type]
        sample = _sample_from_raw(raw)
        t = sample.t_unix_utc_s
        tt = None if math.isnan(t) else t
        R = RejectReason

        def rej(reason: RejectReason, detail: str) -> Reject:
            return self._reject(reason, detail, ts, counter=raw.counter, t_unix_utc_s=tt, sample=sample)

        if self._repeat:
            return rej(R.COUNTER_REPEAT, f"counter {raw.counter} reused by a new sample")
        att_invalid = bool(raw.status & Status.ATTITUDE_INVALID)
        nan_fields = [n for n, r in zip(("bx", "by", "bz"), raw.b, strict=True) if r == I24_NO_VALUE]
        if raw.t_ms == TIME_NO_VALUE:
            nan_fields.insert(0, "t")
        if not att_invalid:
            nan_fields += [f"q{i}" for i, r in enumerate(raw.q) if r == I24_NO_VALUE]
        if nan_fields:
            return rej(R.NAN_VALUE, "no value in " + ", ".join(nan_fields))
        sat = [n for n, r in zip(("bx", "by", "bz"), raw.b, strict=True) if r in (_I24_MAX, -_I24_MAX)]
        sat += [f"q{i}" for i, r in enumerate(raw.q) if r in (_I24_MAX, -_I24_MAX)]
        if raw.status & Status.SENSOR_SATURATED:
            sat.append("status SENSOR_SATURATED")
        if sat:
            return rej(R.SATURATED, "saturated " + ", ".join(sat))
        if not att_invalid:
            qn = math.sqrt(sum(x * x for x in sample.q_body_from_j2000))
            if not math.isfinite(qn) or abs(qn - 1.0) > QUAT_NORM_TOL:
                return rej(R.BAD_QUATERNION, f"|q| = {qn:.6f}")
        last = self._last_t_ms
        if last is not None and raw.t_ms <= last:
            if raw.t_ms == last:
                return rej(R.TIME_DUPLICATE, f"time tag {raw.t_ms} ms equals the previous sample's")
            return rej(R.TIME_OUT_OF_ORDER, f"time tag {raw.t_ms} ms < previous {last} ms")
        self._last_t_ms = raw.t_ms
        self.n_samples += 1
        return sample

    # -- public ------------------------------------------------------------------------------
    def push(self, arbitration_id: int, data: bytes | bytearray | memoryview, dlc: int | None = None,
             timestamp: float = 0.0) -> list[Event]:
        """Take one frame; return the samples completed and the rejects caused by it (often ``[]``).

        ``dlc`` defaults to ``len(data)``; ``timestamp`` is the receive time [s] used for the
        timeout and recorded in rejects.
        """
        self.n_frames += 1
        events: list[Event] = []
        if self._open and self.timeout_s is not None and timestamp - self._open_ts > self.timeout_s:
            events.append(self._incomplete(timestamp, f"timeout {self.timeout_s} s"))
        R = RejectReason
        slot = _SLOT_OF_ID.get(arbitration_id)
        if slot is None:
            events.append(self._reject(R.UNKNOWN_ID, f"ID 0x{arbitration_id:X}", timestamp, arbitration_id))
            return events
        n = len(data)
        if dlc is None:
            dlc = n
        if dlc != 8 or n != 8:
            events.append(self._reject(R.WRONG_DLC, f"DLC {dlc}, {n} data bytes", timestamp, arbitration_id))
            return events
        if frame_crc(arbitration_id, data) != data[7]:
            want = frame_crc(arbitration_id, data)
            events.append(self._reject(R.BAD_CRC, f"CRC 0x{data[7]:02X} != 0x{want:02X}",
                                       timestamp, arbitration_id, data[0]))
            return events
        c = data[0]
        cur = self._cur
        if cur is None:
            self._start(c, timestamp)
        else:
            d = (c - cur) & _M8
            if d == 0:
                prev = self._slots[slot]
                if prev is not None:
                    if prev == data:
                        events.append(self._reject(R.DUPLICATE_FRAME, FRAMES[slot].name, timestamp,
                                                   arbitration_id, c))
                        return events
                    if self._open:
                        events.append(self._incomplete(timestamp, f"counter {c} reused by a new sample"))
                    self._start(c, timestamp, repeat=True)
                elif not self._open or slot < self._hi:
                    why = "sample already closed" if not self._open else f"after {FRAMES[self._hi].name}"
                    events.append(self._reject(R.FRAME_OUT_OF_ORDER, f"{FRAMES[slot].name} {why}", timestamp,
                                               arbitration_id, c))
                    return events
            elif d >= 256 - STALE_WINDOW:
                events.append(self._reject(R.FRAME_OUT_OF_ORDER,
                                           f"{FRAMES[slot].name} of counter {c}, {256 - d} sample(s) late",
                                           timestamp, arbitration_id, c))
                return events
            else:
                if self._open:
                    events.append(self._incomplete(timestamp, f"next counter {c} began"))
                if d > 1:
                    self.n_missing_samples += d - 1
                    events.append(self._reject(R.COUNTER_GAP,
                                               f"counter {cur} -> {c}: {d - 1} sample(s) missing",
                                               timestamp, counter=c))
                self._start(c, timestamp)
        self._slots[slot] = bytes(data)
        self._n_filled += 1
        if slot > self._hi:
            self._hi = slot
        if self._n_filled == FRAMES_PER_SAMPLE:
            events.append(self._complete(timestamp))
        return events

    def take_group(self, groups: GroupDecode, j: int, batch: FrameBatch) -> MagSample | None:
        """Take the well-formed group ``j`` of :func:`decode_groups` (frames ``groups.start[j]`` ..
        ``+4`` of ``batch``) whole, as five :meth:`push` calls would: the sample, with the
        assembler's state and counts exactly as after those pushes.  None, with nothing changed,
        when the pushes would give any reject (a sample still open, a counter that is not the next,
        a check of the sample, its time tag not after the last accepted one's): then push the five
        frames one by one."""
        c = int(groups.counter[j])
        cur = self._cur
        if self._open or (cur is not None and ((c - cur) & _M8) != 1) or not groups.valid[j]:
            return None
        t_ms = int(groups.t_ms[j])
        last = self._last_t_ms
        if last is not None and t_ms <= last:
            return None
        i = int(groups.start[j])
        self.n_frames += FRAMES_PER_SAMPLE
        self._cur = c
        self._slots = list(batch.data[i:i + FRAMES_PER_SAMPLE])
        self._n_filled = FRAMES_PER_SAMPLE
        self._hi = FRAMES_PER_SAMPLE - 1
        self._open = False
        self._repeat = False
        self._open_ts = float(batch.t_s[i])
        self._last_t_ms = t_ms
        self.n_samples += 1
        return MagSample._of_decoded(c, float(groups.t_unix_utc_s[j]), groups.b_body_nT[j],
                                     groups.q_body_from_j2000[j], int(groups.status[j]))

    def push_message(self, msg: Any) -> list[Event]:
        """Take a ``can.Message``: error/remote frames → ``error_frame``, extended IDs → ``unknown_id``."""
        ts = float(msg.timestamp or 0.0)
        if msg.is_error_frame or msg.is_remote_frame:
            self.n_frames += 1
            kind = "error frame" if msg.is_error_frame else "remote frame"
            return [self._reject(RejectReason.ERROR_FRAME, kind, ts, msg.arbitration_id)]
        if msg.is_extended_id:
            self.n_frames += 1
            return [self._reject(RejectReason.UNKNOWN_ID, f"extended ID 0x{msg.arbitration_id:08X}", ts,
                                 msg.arbitration_id)]
        return self.push(msg.arbitration_id, msg.data, msg.dlc, ts)

    def poll(self, now: float) -> list[Event]:
        """Time out an open sample older than ``timeout_s`` (call when no frame came for a while)."""
        if self._open and self.timeout_s is not None and now - self._open_ts > self.timeout_s:
            return [self._incomplete(now, f"timeout {self.timeout_s} s")]
        return []

    def close(self, now: float = 0.0) -> list[Event]:
        """End of stream: an open sample is ``incomplete_sample``."""
        if self._open:
            return [self._incomplete(now, "end of stream")]
        return []

    @property
    def n_rejects(self) -> int:
        return sum(self.counts.values())

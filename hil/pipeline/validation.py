"""The pipeline's own checks of a decoded sample, before it may reach the filter.

The codec (:class:`~hil.can.codec.SampleAssembler`) has checked the frames and the sample's
integrity already; what is checked here (:mod:`hil.pipeline`, "Where each check lives"), in this
order, each failure a reject with its reason:

1. a time tag at all (``nan_value``);
2. STATUS flags that make a sample useless for the filter (:data:`STATUS_REJECTS`);
3. the attitude, when the measurement model needs it and STATUS says it is invalid
   (``attitude_invalid``);
4. a finite field and (when valid) attitude (``nan_value``);
5. the time tag against the last one the filter processed (``time_duplicate``,
   ``time_out_of_order``: after a restore the assembler's own memory is gone);
6. the filter time against the filter's epoch (``before_epoch``).

A sample that passes may still carry flags that leave it usable (:data:`STATUS_FLAGGED`, reserved
bits); they are counted (:func:`count_flags`).
"""

from __future__ import annotations

import math
from collections import Counter

from hil.can.codec import MagSample, Status

__all__ = ["STATUS_FLAGGED", "STATUS_REJECTS", "count_flags", "counter_gap", "reject_reason", "time_tag_ms"]

#: STATUS bits that make a sample unusable (pipeline reject with this reason).
STATUS_REJECTS: tuple[tuple[Status, str], ...] = (
    (Status.SENSOR_FAULT, "sensor_fault"),
    (Status.TIME_NOT_SYNCED, "time_not_synced"),
    (Status.CALIBRATION_INVALID, "calibration_invalid"),
)
#: STATUS bits that leave the sample usable but are counted in health (``flagged``).
STATUS_FLAGGED: tuple[tuple[Status, str], ...] = (
    (Status.ATTITUDE_DEGRADED, "attitude_degraded"),
    (Status.TEMPERATURE_OUT_OF_RANGE, "temperature_out_of_range"),
)
_RESERVED_STATUS_MASK = 0xFF80
# plain-int masks for the per-sample fast path (IntFlag arithmetic costs ~2 µs per operation)
_REJECT_STATUS_MASK = sum(int(bit) for bit, _ in STATUS_REJECTS)
_FLAGGED_STATUS_MASK = sum(int(bit) for bit, _ in STATUS_FLAGGED)
ATTITUDE_INVALID_BIT = int(Status.ATTITUDE_INVALID)


def time_tag_ms(sample: MagSample) -> int:
    """The sample's time tag in whole POSIX ms (the order of samples is decided on these)."""
    return round(sample.t_unix_utc_s * 1000.0)


def reject_reason(sample: MagSample, t_s: float, *, needs_attitude: bool, measurement_kind: str,
                  last_t_ms: int | None, filter_t_s: float) -> tuple[str, str] | None:
    """The first check of the module docstring that ``sample`` fails, as ``(reason, detail)``, or None.

    ``t_s``: its filter time (NaN without a time tag); ``needs_attitude``: the measurement model
    (``measurement_kind``) uses the attitude; ``last_t_ms``: the time tag of the last sample the
    filter processed [POSIX ms], None before the first; ``filter_t_s``: the filter's current time.
    """
    if not math.isfinite(t_s):
        return "nan_value", "no time tag"
    st = int(sample.status)
    if st & _REJECT_STATUS_MASK:
        for bit, reason in STATUS_REJECTS:
            if st & bit:
                return reason, f"STATUS 0x{st:04X}: {bit.name}"
    att_invalid = bool(st & ATTITUDE_INVALID_BIT)
    if att_invalid and needs_attitude:
        return "attitude_invalid", (f"measurement {measurement_kind!r} needs the attitude; "
                                    "STATUS ATTITUDE_INVALID")
    b = sample.b_body_nT
    q = sample.q_body_from_j2000
    if not math.isfinite(float(b.sum())) or (not att_invalid and not math.isfinite(float(q.sum()))):
        return "nan_value", "non-finite field or attitude"
    t_ms = time_tag_ms(sample)
    if last_t_ms is not None and t_ms <= last_t_ms:
        reason = "time_duplicate" if t_ms == last_t_ms else "time_out_of_order"
        return reason, f"time tag {t_ms} ms ≤ last processed {last_t_ms} ms"
    if t_s < filter_t_s - 1e-9:
        return "before_epoch", f"t = {t_s:.3f} s before the filter epoch {filter_t_s:.3f} s"
    return None


def count_flags(status: int, flagged: Counter[str]) -> None:
    """Count the usable-sample flags of a STATUS word (:data:`STATUS_FLAGGED`, reserved bits) in
    ``flagged``."""
    if status & _FLAGGED_STATUS_MASK:
        for bit, name in STATUS_FLAGGED:
            if status & bit:
                flagged[name] += 1
    if status & _RESERVED_STATUS_MASK:
        flagged["reserved_status_bits"] += 1


def counter_gap(last_counter: int, counter: int) -> bool:
    """Whether the 8-bit sample counter jumped from ``last_counter`` to ``counter`` (not +1 mod 256)."""
    return ((counter - last_counter) & 0xFF) != 1

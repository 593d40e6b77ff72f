"""JSON schemas of every recorded topic (docs/guide/service.md) and the builders of their messages.

MCAP channels use the ``json`` message encoding with ``jsonschema`` schemas (JSON Schema draft
2020-12), which Foxglove decodes; its Plot panel plots any numeric field, so the quantities worth
plotting are flat numbers (``/estimate/error.radial_km``), not nested arrays.

Conventions
-----------
* Every message has a Foxglove time ``timestamp = {sec, nsec}``: the sample's time tag (mission time,
  POSIX UTC) — or, for frames and frame-level rejects, the frame's mission time.  The MCAP log time
  is the same instant in ns (:func:`time_ns`); see :mod:`hil.pipeline` for the mission time of frames.
* ``time_utc``: the same instant as ISO-8601 UTC with milliseconds and ``Z``.
* Units are in the field names (``r_j2000_m``, ``b_body_nT``, ``rss_km``); frames too (J2000, body,
  RSW of the truth).
* Matrices are row-major flat lists with their dimension beside them (``covariance`` with ``n``).
* Non-finite numbers are written as ``null`` (JSON has no NaN); the schemas allow ``null`` where a
  value can be missing (a rejected update's NIS, an unknown quaternion).

Topics (:data:`TOPICS`): ``/can/frames``, ``/mag/sample``, ``/mag/reject``, ``/estimate/state``,
``/estimate/residual``, ``/truth/state``, ``/estimate/error``, ``/health``.  ``/mag/reject`` is this
project's addition to the topic list of docs/guide/service.md: every frame or sample not used, with the
reason (docs/guide/service.md).
"""

from __future__ import annotations

import base64
import datetime as _dt
import json
import math
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
import orjson
from numpy.typing import ArrayLike

from hil.estimation.lock import MODES
from hil.io.jsonable import to_jsonable
from hil.pipeline import records

__all__ = [
    "JSON_SCHEMA_DIALECT",
    "SCHEMAS",
    "TOPICS",
    "decode_json",
    "encode_json",
    "encoded_state_message",
    "error_message",
    "frame_message",
    "health_message",
    "iso_utc",
    "json_values",
    "reject_message",
    "residual_message",
    "sample_message",
    "state_message",
    "time_ns",
    "timestamp",
    "truth_message",
]

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
_UNIX_EPOCH = _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)

# ------------------------------------------------------------------------------ schema pieces
_TIME = {
    "type": "object", "title": "time", "description": "Foxglove time: sample time tag (POSIX UTC)",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"], "additionalProperties": False,
}
_NUM = {"type": "number"}
_NNUM = {"type": ["number", "null"]}
_INT = {"type": "integer"}
_NINT = {"type": ["integer", "null"]}
_STR = {"type": "string"}
_NSTR = {"type": ["string", "null"]}
_BOOL = {"type": "boolean"}
_ISO = {"type": "string", "pattern": r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}\.\d{3}Z$"}


def _vec(n: int | None = None, item: dict[str, Any] | None = None) -> dict[str, Any]:
    s: dict[str, Any] = {"type": "array", "items": item or _NUM}
    if n is not None:
        s["minItems"] = n
        s["maxItems"] = n
    return s


def _counts() -> dict[str, Any]:
    return {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}}


def _obj(title: str, description: str, props: dict[str, Any],
         required: list[str] | None = None) -> dict[str, Any]:
    return {"$schema": JSON_SCHEMA_DIALECT, "title": title, "description": description, "type": "object",
            "properties": props, "required": list(props) if required is None else required,
            "additionalProperties": False}


_LATENCY = {"type": "object", "properties": {k: _NNUM for k in ("n", "mean", "p50", "p99", "max")},
            "required": ["n", "mean", "p50", "p99", "max"], "additionalProperties": False}
_REPAIR = {"type": "object", "properties": {"stage": _STR, "kind": _STR, "min_eigenvalue": _NNUM,
                                            "n_clipped": _INT, "max_rel_variance_change": _NNUM,
                                            "n_nonpositive_variances": _INT},
           "required": ["stage", "kind"], "additionalProperties": False}
_TRANSITION = {"type": "object", "properties": {"t_unix_utc_s": _NUM, "t_s": _NUM, "n_updates": _INT,
                                                "sigma_pos_km": _NUM,
                                                "kappa_after": {"type": ["number", "string"]}},
               "required": ["t_unix_utc_s", "t_s", "n_updates", "sigma_pos_km", "kappa_after"],
               "additionalProperties": False}

#: topic → (schema name, JSON schema)
#: The filter mode (hil.estimation.lock.MODES).
_MODE: dict[str, Any] = {"type": "string", "enum": list(MODES)}

SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/can/frames": ("magnav_hil.CanFrame", _obj(
        "CanFrame", "One raw CAN frame as received (classic CAN, 11-bit ID), good or bad.",
        {"timestamp": _TIME, "index": _INT, "t_rx": _NUM, "id": {"type": "integer", "minimum": 0},
         "dlc": {"type": "integer", "minimum": 0, "maximum": 15},
         "data": {"type": "string", "contentEncoding": "base64", "description": "payload bytes, base64"}})),
    "/mag/sample": ("magnav_hil.MagSample", _obj(
        "MagSample", "A magnetometer sample accepted by the CAN decoder.",
        {"timestamp": _TIME, "time_utc": _ISO, "t_unix_utc_s": _NUM, "t_s": _NUM,
         "counter": {"type": "integer", "minimum": 0, "maximum": 255},
         "b_body_nT": _vec(3, _NNUM), "q_body_from_j2000": _vec(4, _NNUM),
         "status": {"type": "integer", "minimum": 0, "maximum": 65535}, "status_flags": _vec(None, _STR)})),
    "/mag/reject": ("magnav_hil.Reject", _obj(
        "Reject", "A frame or sample that did not reach the filter, and why (docs/guide/can.md).",
        {"timestamp": _TIME, "reason": _STR, "detail": _STR,
         "source": {"type": "string", "enum": ["decoder", "pipeline", "filter"]}, "t_rx": _NUM,
         "id": _NINT, "counter": _NINT, "time_utc": {"type": ["string", "null"]}})),
    "/estimate/state": ("magnav_hil.EstimateState", _obj(
        "EstimateState", "Filter state after a sample: J2000 position/velocity, B*, body-frame biases, "
        "covariance (row-major, state order = labels, SI units of the labels).",
        {"timestamp": _TIME, "epoch_utc": _STR, "time_utc": _ISO, "t_s": _NUM, "counter": _INT,
         "r_j2000_m": _vec(3), "v_j2000_m_s": _vec(3), "bstar_m2_kg": _NNUM, "bias_nT": _vec(),
         "labels": _vec(None, _STR), "n": _INT, "covariance": _vec(), "sigma_pos_m": _NUM,
         "sigma_vel_m_s": _NUM, "acquisition": _BOOL, "n_updates": _INT, "n_rejected": _INT, "mode": _MODE})),
    "/estimate/residual": ("magnav_hil.Residual", _obj(
        "Residual", "One measurement update: innovation ν = y − ŷ, innovation covariance S (row-major), "
        "NIS = νᵀS⁻¹ν and the gate's decision.",
        {"timestamp": _TIME, "time_utc": _ISO, "t_s": _NUM, "counter": _INT, "measured": _vec(None, _NNUM),
         "predicted": _vec(None, _NNUM), "innovation": _vec(None, _NNUM), "S": _vec(None, _NNUM),
         "S_nominal": _vec(None, _NNUM), "nis": _NNUM, "nis_nominal": _NNUM, "dof": _INT, "accepted": _BOOL,
         "reason": _STR, "threshold": _NNUM, "repairs": _vec(None, _REPAIR), "constrained": _BOOL,
         "sigma_points": _STR, "acquisition": _BOOL, "underweight_p": _NUM, "innovation_scale": _NUM,
         "mode": _MODE})),
    "/truth/state": ("magnav_hil.TruthState", _obj(
        "TruthState", "The truth (truth.csv) at a sample time, J2000.",
        {"timestamp": _TIME, "time_utc": _ISO, "t_s": _NUM, "r_j2000_m": _vec(3), "v_j2000_m_s": _vec(3),
         "interpolated": _BOOL})),
    "/estimate/error": ("magnav_hil.EstimateError", _obj(
        "EstimateError", "Estimate − truth: RSS and radial/along/cross components in the truth's RSW "
        "frame, 3σ per RSW axis from the covariance rotated into RSW, NEES.",
        {"timestamp": _TIME, "time_utc": _ISO, "t_s": _NUM, "t_h": _NUM, "rss_km": _NUM, "radial_km": _NUM,
         "along_km": _NUM, "cross_km": _NUM, "sigma3_radial_km": _NNUM, "sigma3_along_km": _NNUM,
         "sigma3_cross_km": _NNUM, "nees_pos": _NNUM, "nees": _NNUM, "vel_rss_m_s": _NUM,
         "acquisition": _BOOL, "mode": _MODE})),
    "/health": ("magnav_hil.Health", _obj(
        "Health", "Pipeline counters, rejects by reason, gate rejections, covariance repairs, latency "
        "(ms, receipt of a sample's last frame → its state record).",
        {"timestamp": _TIME, "time_utc": _NSTR, "event": _STR, "counters": _counts(), "rejects": _counts(),
         "gate_rejects": _counts(), "repairs": _counts(), "flagged": _counts(), "acquisition": _BOOL,
         "transitions": _vec(None, _TRANSITION), "latency_ms": _LATENCY, "latency_total_ms": _LATENCY,
         "sink_errors": _INT, "wall_elapsed_s": _NUM, "mode": _MODE, "mode_counts": _counts(),
         "mode_events": _vec(None, {"type": "object"})})),
}
#: The recorded topics, in a stable order.
TOPICS: tuple[str, ...] = tuple(SCHEMAS)


# ------------------------------------------------------------------------------ helpers
#: The last time :func:`time_ns` converted: its ns and their (sec, nsec) (one tuple, replaced whole);
#: the records of one sample share their time tag, and each message asks for both forms.
_NS_LAST: tuple[float, int, int, int] = (math.nan, 0, 0, 0)


def _ns_entry(t_unix_s: float) -> tuple[float, int, int, int]:
    global _NS_LAST
    last = _NS_LAST
    if t_unix_s == last[0]:
        return last
    ns = max(0, round(t_unix_s * 1e6) * 1000) if math.isfinite(t_unix_s) else 0
    sec, nsec = divmod(ns, 1_000_000_000)
    _NS_LAST = last = (t_unix_s, ns, sec, nsec)
    return last


def time_ns(t_unix_s: float) -> int:
    """POSIX seconds → integer ns at 1 µs resolution (float64 at ~1e9 s holds 0.1 µs); ≥ 0."""
    return _ns_entry(t_unix_s)[1]


def timestamp(t_unix_s: float) -> dict[str, int]:
    """Foxglove time ``{sec, nsec}`` of a POSIX time (a new dict each call)."""
    _, _, sec, nsec = _ns_entry(t_unix_s)
    return {"sec": sec, "nsec": nsec}


#: The last time :func:`iso_utc` formatted and its text (one tuple, replaced whole: safe across threads):
#: the records of one sample (sample, residual, state, truth, error) share their time tag.
_ISO_LAST: tuple[float, str] = (math.nan, "")


def iso_utc(t_unix_s: float) -> str:
    """ISO-8601 UTC with milliseconds and ``Z`` (POSIX time: no leap second of its own)."""
    global _ISO_LAST
    last = _ISO_LAST
    if t_unix_s == last[0]:
        return last[1]
    ms = round(t_unix_s * 1000.0)
    d = _UNIX_EPOCH + _dt.timedelta(milliseconds=ms)
    text = d.strftime("%Y-%m-%dT%H:%M:%S") + f".{ms % 1000:03d}Z"
    _ISO_LAST = (t_unix_s, text)
    return text


def _f(x: float | None) -> float | None:
    if x is None:
        return None
    xf = float(x)
    return xf if math.isfinite(xf) else None


def _nums(a: ArrayLike) -> list[Any]:
    """A flat list of floats (row-major); a non-finite one is written as ``null`` by :func:`encode_json`."""
    out: list[Any] = np.asarray(a, dtype=np.float64).ravel().tolist()
    return out


def _default(obj: Any) -> Any:
    """What orjson does not encode itself: numpy arrays that are not C-contiguous, other numpy values
    (as their Python values)."""
    if isinstance(obj, (np.generic, np.ndarray)):
        return obj.tolist()
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


#: orjson's options for every message: numpy arrays encoded in place (no list of Python floats first),
#: integer keys as strings (as the standard library writes them).
_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def encode_json(msg: dict[str, Any]) -> bytes:
    """Compact UTF-8 JSON bytes of a message (orjson: floats in their shortest round-trip form, so the
    values read back are those of the standard library's encoding); NaN and ±inf become ``null``, as
    JSON has no NaN.  A float64 array is encoded as the list of its values, row-major nesting kept."""
    return orjson.dumps(msg, default=_default, option=_OPTIONS)


#: The integers orjson encodes (64-bit, signed or unsigned); beyond them :func:`encode_json` raises.
_INT_MIN, _INT_MAX = -(2**63), 2**64 - 1


def json_values(msg: Any) -> Any:
    """``decode_json(encode_json(msg))`` without the bytes: the same JSON values (dicts, lists, str,
    int, float, bool, None; non-finite floats as ``None``, tuples as lists) built directly.

    Plain Python values and float64 scalars are converted here; anything else (numpy arrays, other
    numpy scalars, non-string keys, integers beyond 64 bits) goes through the encoder and back, so
    the result is always the round trip's."""
    t = type(msg)
    if t is dict:
        out = {}
        for k, v in msg.items():
            if type(k) is not str:
                return decode_json(encode_json(msg))
            tv = type(v)
            if tv is float:
                out[k] = v if v - v == 0.0 else None  # v − v is NaN for NaN and ±inf
            elif tv is str or tv is bool or v is None:
                out[k] = v
            else:
                out[k] = json_values(v)
        return out
    if t is list or t is tuple:
        return [(v if v - v == 0.0 else None) if type(v) is float else json_values(v) for v in msg]
    if t is float or t is np.float64:
        v = float(msg)
        return v if v - v == 0.0 else None
    if t is str or t is bool or msg is None:
        return msg
    if t is int:
        return msg if _INT_MIN <= msg <= _INT_MAX else decode_json(encode_json(msg))
    return decode_json(encode_json(msg))


def decode_json(data: bytes | str) -> Any:
    """A message's JSON back as Python values (orjson; floats parsed to the same doubles as the standard
    library's).  JSON that orjson refuses but the standard library reads (``NaN``, ``Infinity``, as
    files written by ``json.dumps`` may hold) is read by the standard library."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


def _status_flags(status: int) -> list[str]:
    from hil.can.codec import Status

    return [s.name or str(int(s)) for s in Status if status & s]


# ------------------------------------------------------------------------------ builders
# Each returns (log_time_ns, message dict).


def frame_message(rec: records.FrameRecord) -> tuple[int, dict[str, Any]]:
    """``/can/frames``."""
    t = time_ns(rec.t_mission)
    return t, {"timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "index": rec.index,
               "t_rx": rec.t_rx, "id": rec.arbitration_id, "dlc": rec.dlc,
               "data": base64.b64encode(rec.data).decode("ascii")}


def sample_message(rec: records.SampleRecord) -> tuple[int, dict[str, Any]]:
    """``/mag/sample``."""
    s = rec.sample
    t = s.t_unix_utc_s
    st = int(s.status)
    return time_ns(t), {"timestamp": timestamp(t), "time_utc": iso_utc(t), "t_unix_utc_s": t, "t_s": rec.t_s,
                        "counter": s.counter, "b_body_nT": _nums(s.b_body_nT),
                        "q_body_from_j2000": _nums(s.q_body_from_j2000), "status": st,
                        "status_flags": _status_flags(st) if st else []}


def reject_message(rec: records.RejectRecord) -> tuple[int, dict[str, Any]]:
    """``/mag/reject``."""
    t = rec.t_mission
    return time_ns(t), {"timestamp": timestamp(t), "reason": rec.reason, "detail": rec.detail,
                        "source": rec.source, "t_rx": rec.t_rx, "id": rec.arbitration_id,
                        "counter": rec.counter,
                        "time_utc": None if rec.t_unix_utc_s is None else iso_utc(rec.t_unix_utc_s)}


def state_message(rec: records.StateRecord, *, arrays: bool = False) -> tuple[int, dict[str, Any]]:
    """``/estimate/state``; ``arrays``: the covariance as a flat float64 array (for :func:`encode_json`,
    which writes it as the same list without making one) instead of a list."""
    t = rec.t_unix_utc_s
    cov: Any = np.ascontiguousarray(rec.P, dtype=np.float64).reshape(-1) if arrays else _nums(rec.P)
    return time_ns(t), {
        "timestamp": timestamp(t), "epoch_utc": rec.epoch_utc, "time_utc": iso_utc(t), "t_s": rec.t_s,
        "counter": rec.counter, "r_j2000_m": _nums(rec.r_j2000_m), "v_j2000_m_s": _nums(rec.v_j2000_m_s),
        "bstar_m2_kg": _f(rec.bstar_m2_kg), "bias_nT": _nums(rec.bias_nT), "labels": list(rec.labels),
        "n": int(rec.x.shape[0]), "covariance": cov, "sigma_pos_m": rec.sigma_pos_m,
        "sigma_vel_m_s": math.sqrt(max(float(np.trace(rec.P_vv_m2_s2)), 0.0)), "acquisition": rec.acquisition,
        "n_updates": rec.n_updates, "n_rejected": rec.n_rejected, "mode": rec.mode}


#: How many of the latest states :func:`encoded_state_message` keeps encoded.
STATE_JSON_KEEP = 64
_STATE_JSON: OrderedDict[int, tuple[records.StateRecord, int, bytes]] = OrderedDict()
_STATE_JSON_LOCK = threading.Lock()


def encoded_state_message(rec: records.StateRecord) -> tuple[int, bytes]:
    """``(log time ns, encode_json(state_message(rec, arrays=True)[1]))``, kept for the latest
    :data:`STATE_JSON_KEEP` records: the MCAP sink and the zenoh publisher (on its own thread) encode
    a state's covariance once between them.  A record is found by identity (the record is held, so
    its id is not reused while kept)."""
    key = id(rec)
    with _STATE_JSON_LOCK:
        hit = _STATE_JSON.get(key)
    if hit is not None and hit[0] is rec:
        return hit[1], hit[2]
    t, msg = state_message(rec, arrays=True)
    data = encode_json(msg)
    with _STATE_JSON_LOCK:
        _STATE_JSON[key] = (rec, t, data)
        _STATE_JSON.move_to_end(key)
        while len(_STATE_JSON) > STATE_JSON_KEEP:
            _STATE_JSON.popitem(last=False)
    return t, data


def residual_message(rec: records.ResidualRecord) -> tuple[int, dict[str, Any]]:
    """``/estimate/residual``."""
    r = rec.result
    t = rec.t_unix_utc_s
    repairs = [rp.to_dict() for rp in tuple(rec.predict_repairs) + tuple(r.repairs)]
    return time_ns(t), {
        "timestamp": timestamp(t), "time_utc": iso_utc(t), "t_s": rec.t_s, "counter": rec.counter,
        "measured": _nums(rec.measured), "predicted": _nums(r.y_pred), "innovation": _nums(r.innovation),
        "S": _nums(r.S), "S_nominal": _nums(r.S_nominal), "nis": _f(r.nis), "nis_nominal": _f(r.nis_nominal),
        "dof": int(r.dof), "accepted": bool(r.accepted), "reason": str(r.reason),
        "threshold": _f(r.threshold),
        "repairs": to_jsonable(repairs), "constrained": bool(r.constrained),
        "sigma_points": str(r.sigma_points),
        "acquisition": rec.acquisition, "underweight_p": rec.underweight_p,
        "innovation_scale": rec.innovation_scale, "mode": rec.mode}


def truth_message(rec: records.TruthRecord) -> tuple[int, dict[str, Any]]:
    """``/truth/state``."""
    t = rec.t_unix_utc_s
    return time_ns(t), {"timestamp": timestamp(t), "time_utc": iso_utc(t), "t_s": rec.t_s,
                        "r_j2000_m": _nums(rec.r_j2000_m), "v_j2000_m_s": _nums(rec.v_j2000_m_s),
                        "interpolated": rec.interpolated}


def error_message(rec: records.ErrorRecord) -> tuple[int, dict[str, Any]]:
    """``/estimate/error``."""
    t = rec.t_unix_utc_s
    e = rec.rsw_km
    s = rec.sigma3_rsw_km
    return time_ns(t), {
        "timestamp": timestamp(t), "time_utc": iso_utc(t), "t_s": rec.t_s, "t_h": rec.t_s / 3600.0,
        "rss_km": rec.rss_km, "radial_km": float(e[0]), "along_km": float(e[1]), "cross_km": float(e[2]),
        "sigma3_radial_km": _f(s[0]), "sigma3_along_km": _f(s[1]), "sigma3_cross_km": _f(s[2]),
        "nees_pos": _f(rec.nees_pos), "nees": _f(rec.nees), "vel_rss_m_s": rec.vel_rss_m_s,
        "acquisition": rec.acquisition, "mode": rec.mode}


def health_message(rec: records.HealthRecord) -> tuple[int, dict[str, Any]]:
    """``/health``."""
    t = rec.t_unix_utc_s
    return time_ns(t), {
        "timestamp": timestamp(t), "time_utc": iso_utc(t) if math.isfinite(t) else None, "event": rec.event,
        "counters": dict(rec.counters), "rejects": dict(rec.rejects), "gate_rejects": dict(rec.gate_rejects),
        "repairs": dict(rec.repairs), "flagged": dict(rec.flagged), "acquisition": rec.acquisition,
        "transitions": to_jsonable([tr.to_dict() for tr in rec.transitions]),
        "latency_ms": to_jsonable(dict(rec.latency_ms)),
        "latency_total_ms": to_jsonable(dict(rec.latency_total_ms)),
        "sink_errors": rec.sink_errors, "wall_elapsed_s": rec.wall_elapsed_s, "mode": rec.mode,
        "mode_counts": dict(rec.mode_counts), "mode_events": to_jsonable(list(rec.mode_events))}

"""Zenoh key expressions and payloads of the estimator's publications: the names and bytes on the bus,
apart from the sessions of :mod:`hil.io.zenoh_io`.

Key expressions (``<sc>`` = spacecraft, the scenario's ``name`` unless ``--spacecraft``)::

    hil/<sc>/state             put per filter step       publisher, congestion control DROP
    hil/<sc>/residual          put per measurement       publisher, DROP
    hil/<sc>/health            put per health record     publisher, DROP
    hil/<sc>/<kind>/latest     queryable (kind = state | residual | health): replies with the latest
                               payload published on ``hil/<sc>/<kind>``; a query on
                               ``hil/<sc>/*/latest`` gets all three
    hil/<sc>/alive             liveliness token, declared while the sink is open

**Payload** (encoding ``application/json``, UTF-8): one JSON object, the *same* message MCAP
records for the record (``hil.io.schemas.state_message`` → ``/estimate/state``,
``residual_message`` → ``/estimate/residual``, ``health_message`` → ``/health``; a plain mapping
is taken as is), plus one reserved key ``"pub"`` added by the sink (:func:`payload_schema` gives
the JSON Schema: the MCAP topic's schema with ``pub`` added)::

    {..record fields..,
     "pub": {"kind": "state", "spacecraft": "table2-600km-caseE", "seq": 17,
             "t_unix_s": 1718000000.123456, "schema": "magnav-hil/zenoh/1"}}

``seq`` counts puts per kind from 0 (a gap at a subscriber = a sample dropped on the way);
``t_unix_s`` is the wall-clock time of the put (POSIX s), for latency measurements.  Encoding
rules for mappings (:func:`hil.io.jsonable.to_jsonable`): numpy arrays → nested lists, numpy
scalars → numbers, NaN/±inf → ``null`` (JSON has no NaN), ``datetime`` → ISO-8601 with ``Z``, enums →
their value, dataclasses and mappings → objects, bytes → lower-case hex string, anything else →
``str()``.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Mapping
from typing import Any

import zenoh

from hil.errors import ConfigError
from hil.io.jsonable import to_jsonable

__all__ = [
    "ENCODING", "KEY_PREFIX", "KINDS", "PAYLOAD_SCHEMA", "alive_key", "check_spacecraft", "decode_payload",
    "encode_record", "key_for", "latest_key", "payload_schema", "record_to_dict", "spacecraft_of_key",
]

#: Published kinds, each on ``hil/<sc>/<kind>`` with a ``.../latest`` queryable.
KINDS: tuple[str, ...] = ("state", "residual", "health")
#: Value of ``pub.schema`` in every payload; bump when the envelope changes.
PAYLOAD_SCHEMA = "magnav-hil/zenoh/1"
ENCODING = "application/json"
KEY_PREFIX = "hil"

# characters that are key-expression syntax (wildcards, selectors, verbatim chunks, separators)
_BAD_SPACECRAFT = re.compile(r"[/*$?#\s]")


# ------------------------------------------------------------------ key expressions


def check_spacecraft(name: str, *, allow_wildcard: bool = False) -> str:
    """Validate a spacecraft name as one key-expression chunk; ``"*"`` only if ``allow_wildcard``.

    Raises :class:`ConfigError` (key ``spacecraft``) for an empty name or one containing ``/``,
    ``*``, ``$``, ``?``, ``#`` or white space.
    """
    if allow_wildcard and name == "*":
        return name
    if not isinstance(name, str) or not name or _BAD_SPACECRAFT.search(name):
        raise ConfigError(f"spacecraft name {name!r} is not a valid zenoh key chunk: it must be non-empty "
                          "and contain none of / * $ ? # or white space (use --spacecraft NAME)",
                          key="spacecraft")
    try:
        zenoh.KeyExpr(f"{KEY_PREFIX}/{name}")
    except zenoh.ZError as exc:
        raise ConfigError(f"spacecraft name {name!r}: {exc}", key="spacecraft") from exc
    return name


def key_for(spacecraft: str, kind: str) -> str:
    """``hil/<spacecraft>/<kind>`` (kind in :data:`KINDS`)."""
    return f"{KEY_PREFIX}/{spacecraft}/{kind}"


def latest_key(spacecraft: str, kind: str = "state") -> str:
    """``hil/<spacecraft>/<kind>/latest``: the queryable answering the latest ``kind`` payload."""
    return f"{KEY_PREFIX}/{spacecraft}/{kind}/latest"


def alive_key(spacecraft: str) -> str:
    """``hil/<spacecraft>/alive``: the liveliness token of a running estimator."""
    return f"{KEY_PREFIX}/{spacecraft}/alive"


def spacecraft_of_key(key: str | zenoh.KeyExpr) -> str:
    """The ``<spacecraft>`` chunk of ``hil/<spacecraft>/...``."""
    parts = str(key).split("/")
    return parts[1] if len(parts) > 1 else ""


# ------------------------------------------------------------------ payload encoding


#: kind → (MCAP topic whose message builder and JSON schema the payload reuses, builder name)
_TOPIC_OF_KIND = {"state": ("/estimate/state", "state_message"),
                  "residual": ("/estimate/residual", "residual_message"),
                  "health": ("/health", "health_message")}

_PUB_SCHEMA: dict[str, Any] = {
    "type": "object", "description": "zenoh envelope added by ZenohSink",
    "properties": {"kind": {"type": "string", "enum": list(KINDS)}, "spacecraft": {"type": "string"},
                   "seq": {"type": "integer", "minimum": 0}, "t_unix_s": {"type": "number"},
                   "schema": {"const": PAYLOAD_SCHEMA}},
    "required": ["kind", "spacecraft", "seq", "t_unix_s", "schema"], "additionalProperties": False,
}


def record_to_dict(kind: str, record: Any) -> dict[str, Any]:
    """A pipeline record (``hil.pipeline.StateRecord`` / ``ResidualRecord`` / ``HealthRecord``) as the
    same JSON object MCAP records (:mod:`hil.io.schemas` builders); a mapping is taken as is."""
    if isinstance(record, Mapping):
        body = to_jsonable(record)
    else:
        from hil.io import schemas

        build = getattr(schemas, _TOPIC_OF_KIND[kind][1])
        body = build(record)[1]  # already plain JSON types (NaN aside: see encode_record)
    if not isinstance(body, dict):
        raise TypeError(f"a {kind} record must be a mapping or a pipeline record, "
                        f"got {type(record).__name__}")
    return body


def payload_schema(kind: str) -> dict[str, Any]:
    """JSON Schema of a ``hil/<sc>/<kind>`` payload: the MCAP topic's schema plus ``pub``."""
    from hil.io import schemas

    base = schemas.SCHEMAS[_TOPIC_OF_KIND[kind][0]][1]
    out = dict(base)
    out["properties"] = {**base["properties"], "pub": _PUB_SCHEMA}
    out["required"] = [*base.get("required", []), "pub"]
    out["title"] = f"zenoh hil/<spacecraft>/{kind}"
    return out


def encode_record(record: Any, *, kind: str, spacecraft: str, seq: int,
                  t_pub_unix_s: float | None = None) -> bytes:
    """The JSON payload of one put: ``record`` (:func:`record_to_dict`) plus the reserved ``"pub"``
    envelope, as compact UTF-8 JSON bytes.

    Encoded as MCAP encodes its messages (:func:`hil.io.schemas.encode_json`: orjson, floats in
    their shortest round-trip form, NaN and ±inf as ``null``), a state's covariance straight from
    its array (``state_message(..., arrays=True)``): the same JSON values as the standard library's
    encoder of :func:`record_to_dict`'s object, in about a thirtieth of its time for a 33-state
    covariance.  A value orjson does not take is cleaned (:func:`~hil.io.jsonable.to_jsonable`) and
    encoded by the standard library."""
    from hil.io import schemas

    pub = {"kind": kind, "spacecraft": spacecraft, "seq": seq,
           "t_unix_s": time.time() if t_pub_unix_s is None else t_pub_unix_s, "schema": PAYLOAD_SCHEMA}
    if kind == "state" and not isinstance(record, Mapping):
        try:  # the MCAP's encoding of the state with "pub" appended as its last member: the same bytes
            data = schemas.encoded_state_message(record)[1]
            return data[:-1] + b',"pub":' + schemas.encode_json(pub) + b"}"
        except TypeError:
            body = schemas.state_message(record, arrays=True)[1]
    else:
        body = record_to_dict(kind, record)
    body["pub"] = pub
    try:
        return schemas.encode_json(body)
    except TypeError:  # a type orjson does not take (e.g. an integer beyond 64 bits): clean and retry
        return json.dumps(to_jsonable(body), separators=(",", ":"), allow_nan=False).encode()


def decode_payload(payload: bytes | bytearray | memoryview | zenoh.ZBytes) -> dict[str, Any]:
    """Inverse of :func:`encode_record`: a JSON object (raises ``ValueError`` if it is not one), read by
    :func:`hil.io.schemas.decode_json` (orjson: the standard library's values, in a fraction of its
    time for a state's covariance)."""
    from hil.io.schemas import decode_json

    raw = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else bytes(payload)
    obj = decode_json(raw)
    if not isinstance(obj, dict):
        raise ValueError(f"payload is a JSON {type(obj).__name__}, not an object")
    return obj

"""The MCAP JSON encoder (hil.io.schemas.encode_json): same JSON values as the standard library's,
non-finite numbers as null, numpy scalars and arrays accepted, compact UTF-8."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.io.schemas import encode_json


def test_values_round_trip_like_the_standard_library() -> None:
    rng = np.random.default_rng(3)
    floats = (rng.standard_normal(200) * 10.0 ** rng.integers(-300, 300, 200)).tolist()
    msg = {"timestamp": {"sec": 1, "nsec": 999_999_999}, "x": floats, "label": "σ_pos≥3km", "ok": True,
           "none": None, "n": 17, "nested": [{"a": -0.0}, [1e-5, 5e-324, 1.7976931348623157e308]]}
    out = encode_json(msg)
    assert isinstance(out, bytes) and b", " not in out and b": " not in out  # compact separators
    assert json.loads(out) == json.loads(json.dumps(msg))  # every float back bit for bit
    assert "σ_pos≥3km".encode() in out  # UTF-8, not \\u escapes


def test_non_finite_numbers_and_numpy_values() -> None:
    msg = {"nis": math.nan, "v": [1.0, math.inf, -math.inf], "f": np.float64(2.5), "i": np.int64(7),
           "a": np.array([[1.0, math.nan], [3.0, 4.0]])}
    assert json.loads(encode_json(msg)) == {"nis": None, "v": [1.0, None, None], "f": 2.5, "i": 7,
                                            "a": [[1.0, None], [3.0, 4.0]]}
    with pytest.raises(TypeError):
        encode_json({"x": object()})


def test_decode_json_reads_what_encode_json_wrote_and_old_nan_literals() -> None:
    """``decode_json`` gives the standard library's values for the messages' JSON (the floats to the
    bit), and reads the ``NaN``/``Infinity`` literals that ``json.dumps`` writes, which orjson refuses."""
    import json
    import math

    import numpy as np

    from hil.io.schemas import decode_json, encode_json

    rng = np.random.default_rng(7)
    msg = {"t_s": 1234.5, "x": rng.standard_normal(33) * 10.0 ** rng.integers(-300, 300, 33),
           "P": rng.standard_normal((4, 4)), "n": 2**62, "flags": ["a", "b"], "missing": math.nan}
    data = encode_json(msg)
    assert decode_json(data) == json.loads(data)
    assert decode_json(data)["missing"] is None
    old = json.dumps({"nis": math.nan, "hi": math.inf, "v": 0.1})
    back = decode_json(old)
    assert math.isnan(back["nis"]) and back["hi"] == math.inf and back["v"] == 0.1


def _identical(a: object, b: object) -> bool:
    """Equal JSON values of equal types, floats to the bit (so −0.0 is not 0.0)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        assert isinstance(b, float)
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    if isinstance(a, dict):
        assert isinstance(b, dict)
        return a.keys() == b.keys() and all(_identical(a[k], b[k]) for k in a)
    if isinstance(a, list):
        assert isinstance(b, list)
        return len(a) == len(b) and all(_identical(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_json_values_are_the_round_trips_values() -> None:
    """``json_values(m)`` builds what ``decode_json(encode_json(m))`` gives: NaN and ±inf as None, tuples
    as lists, numpy values, float32 arrays (encoded at float32 precision), integer keys, big integers."""
    from hil.io.schemas import decode_json, json_values

    rng = np.random.default_rng(11)
    floats = (rng.standard_normal(50) * 10.0 ** rng.integers(-300, 300, 50)).tolist()
    msgs = [
        {"t": 1.5, "nan": math.nan, "inf": -math.inf, "z": -0.0, "x": floats, "tup": (1.0, math.nan, "a"),
         "nested": {"k": [{"a": math.inf}, None, True, 3]}, "s": "σ", "b": False, "n": -(2**63),
         "f64": np.float64(math.nan), "f64b": np.float64(0.1), "i64": np.int64(5), "bool_": np.bool_(True),
         "a32": np.array([0.1, 1e-3], dtype=np.float32), "a64": np.array([[1.0, math.nan]]),
         "big": 2**64 - 1},
        {1: "integer key", "x": 2.0},
        [math.nan, (2.0, [math.inf])],
        math.nan, 7, "x", None,
    ]
    for m in msgs:
        assert _identical(json_values(m), decode_json(encode_json(m))), m
    with pytest.raises(TypeError):  # beyond 64 bits: the encoder's error, as the round trip's
        json_values({"n": 2**64})

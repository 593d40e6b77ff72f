"""Writing a :class:`~hil.scenario.Scenario` back out: the TOML text (with the sub-tables of
``[filter]``) and the flat dict of stored values.

A small TOML writer for the value types a scenario holds (strings, booleans, integers, floats with
±inf, lists of numbers); floats are written in their shortest round-tripping form, so
``parse_scenario(s.to_toml()) == s``.
"""

from __future__ import annotations

import math
import re
from typing import Any

from hil.scenario.schema import Table, declared, flat_name, key_of, layout

__all__ = ["flat_dict", "toml_document", "toml_text", "toml_key", "toml_value"]

_BARE_KEY_RE = re.compile(r"[A-Za-z0-9_\-]+")
_HEADER = "# magnav-hil scenario (canonical dump of hil.scenario.Scenario)"


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def flat_dict(spec: Any) -> dict[str, Any]:
    """The stored values of a spec, one dict per nested table, each key by its flat name
    (:func:`hil.scenario.schema.flat_name`), ``None`` omitted."""
    out: dict[str, Any] = {}
    for f, key in declared(type(spec)):
        v = getattr(spec, f.name)
        if v is None:
            continue
        out[flat_name(f)] = flat_dict(v) if isinstance(key, Table) else _plain(v)
    return out


def toml_document(spec: Any) -> dict[str, Any]:
    """The stored values of a spec as the TOML document nests them: tables and sub-tables as dicts,
    each key by its TOML name, ``None`` omitted (an empty sub-table too)."""
    cls: type = type(spec)
    lay = layout(cls)
    out: dict[str, Any] = {}
    for name, f in lay.keys.items():
        v = getattr(spec, f.name)
        if v is not None:
            out[name] = toml_document(v) if isinstance(key_of(f), Table) else _plain(v)
    for sub, fields in lay.subtables.items():
        values = {n: _plain(v) for n, f in fields.items() if (v := getattr(spec, f.name)) is not None}
        if values:
            out[sub] = values
    return out


def toml_text(scenario: Any) -> str:
    """Canonical TOML text of a scenario: the top-level keys, then every table and sub-table."""
    lines = [_HEADER]
    _write_table(lines, [], toml_document(scenario))
    return "\n".join(lines) + "\n"


def _write_table(lines: list[str], path: list[str], table: dict[str, Any]) -> None:
    if path:
        lines += ["", "[" + ".".join(toml_key(p) for p in path) + "]"]
    lines += [f"{toml_key(k)} = {toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    for k, v in table.items():
        if isinstance(v, dict):
            _write_table(lines, [*path, k], v)


def toml_key(k: str) -> str:
    """A bare key, or a quoted one when it needs quotes."""
    return k if _BARE_KEY_RE.fullmatch(k) else _toml_string(k)


def _toml_string(s: str) -> str:
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def toml_value(v: Any) -> str:
    """A value as TOML: booleans, integers, floats (±inf; NaN is refused), strings, lists of them."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            raise ValueError("NaN has no place in a scenario")  # unreachable: validation rejects NaN
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest round-tripping form; valid TOML (1e-05, 600.0, 1e+16)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")

"""Reading a scenario: TOML text or a mapping → a validated :class:`~hil.scenario.Scenario`.

The tables are read along the declarations (:func:`hil.scenario.schema.layout`): unknown keys first
(at any level, named with the allowed ones and a "did you mean"), then missing required keys, then
the values, which the spec dataclasses check.

A key of a ``[filter]`` sub-table may also be given directly in ``[filter]`` under its flat name
(``acquisition_arc_h`` for ``arc_h`` in ``[filter.acquisition]``; ``acquisition = true`` for
``enabled``).  In TOML text that spelling is deprecated and gives a :class:`DeprecationWarning`
naming the sub-table spelling; a mapping (the Python side: ``Scenario.to_dict()`` and the overrides
edited into it) takes either spelling without a warning.  A key given both ways is a
:class:`~hil.errors.ConfigError`, and an error names a key as the table spells it.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, ScenarioDeprecationWarning
from hil.scenario.schema import Table, TableLayout, dotted_key, key_of, layout, show
from hil.scenario.specs import Scenario

__all__ = ["parse_scenario", "load_scenario"]

#: A flat spelling met while reading: (the table's dotted name, the spelling, its field).
_Flat = tuple[str, str, dataclasses.Field[Any]]


def _dotted(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _unknown(name: str, allowed: list[str], dotted: str) -> ConfigError:
    close = difflib.get_close_matches(name, allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"{dotted}: unknown key{hint}; allowed: {', '.join(allowed)}", key=dotted)


def _check_names(table: Mapping[Any, Any], lay: TableLayout, prefix: str) -> None:
    """Every name of the table (and of its sub-tables) is a string the layout knows."""
    where = prefix or "the top level"
    allowed = lay.allowed
    for k, value in table.items():
        if not isinstance(k, str):
            raise ConfigError(f"{where}: key {show(k)} is not a string", key=prefix or None)
        if k in lay.subtables and isinstance(value, Mapping):
            sub_allowed = sorted(lay.subtables[k])
            for n in value:
                if not isinstance(n, str):
                    raise ConfigError(f"{_dotted(prefix, k)}: key {show(n)} is not a string",
                                      key=_dotted(prefix, k))
                if n not in lay.subtables[k]:
                    raise _unknown(n, sub_allowed, f"{_dotted(prefix, k)}.{n}")
        elif k not in lay.keys and k not in lay.subtables and k not in lay.flat_spellings:
            raise _unknown(k, allowed, _dotted(prefix, k))


def _put(kwargs: dict[str, Any], f: dataclasses.Field[Any], value: Any, dotted: str, prefix: str) -> None:
    if isinstance(value, Mapping):
        raise ConfigError(f"{dotted}: expected a value, not a table", key=dotted)
    if f.name in kwargs:
        flat, nested = _dotted(prefix, f.name), dotted_key(prefix, f)
        raise ConfigError(f"{flat}: given twice, as {flat} and as {nested}; keep {nested}", key=flat)
    kwargs[f.name] = value


def _build(cls: type, table: Any, prefix: str, flats: list[_Flat]) -> Any:
    """Check a table's names (unknown first, then missing) and construct ``cls`` (which validates)."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix} = {show(table)}: expected a table [{prefix}]", key=prefix or None)
    lay = layout(cls)
    _check_names(table, lay, prefix)
    for name, f in lay.keys.items():
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required and name not in table:
            raise ConfigError(f"{_dotted(prefix, name)}: missing required key", key=_dotted(prefix, name))
    kwargs: dict[str, Any] = {}
    for k, value in table.items():
        dotted = _dotted(prefix, k)
        if k in lay.subtables and isinstance(value, Mapping):
            for n, v in value.items():
                _put(kwargs, lay.subtables[k][n], v, f"{dotted}.{n}", prefix)
        elif k in lay.flat_spellings:
            f = lay.flat_spellings[k][1]
            flats.append((prefix, k, f))
            _put(kwargs, f, value, dotted, prefix)
        elif k in lay.subtables:
            raise ConfigError(f"{dotted} = {show(value)}: expected a table [{dotted}]", key=dotted)
        elif isinstance(nested := key_of(lay.keys[k]), Table):
            kwargs[lay.keys[k].name] = _build(nested.cls, value, dotted, flats)
        else:
            _put(kwargs, lay.keys[k], value, dotted, prefix)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        written = {dotted_key(p, f): _dotted(p, k) for p, k, f in flats if p == prefix}
        raise _as_written(exc, written) from None


def _as_written(exc: ConfigError, written: dict[str, str]) -> ConfigError:
    """``exc`` naming the key as the table wrote it (a flat spelling) rather than its sub-table spelling."""
    key = exc.key or ""
    for nested, flat in written.items():
        if key == nested or key.startswith(nested + "["):
            msg = str(exc)
            msg = flat + msg[len(nested):] if msg.startswith(nested) else msg
            return ConfigError(msg, key=flat + key[len(nested):])
    return exc


def _deprecation(prefix: str, spelled: str, f: dataclasses.Field[Any]) -> str:
    """The message for a flat spelling: the sub-table spelling to write instead."""
    key = key_of(f)
    name = key.toml or f.name
    lead = f"{prefix}.{spelled}" + (" = true|false" if spelled == key.sub else "")
    return (f"{lead} is deprecated: write {name} in [{prefix}.{key.sub}] "
            f"(or {key.sub}.{name} in [{prefix}])")


def _load_toml(text: str, source: str) -> Any:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        where = ""
        if "(at end of document)" in str(exc):  # tomllib gives no line there: add the last one
            where = f" (line {text.count(chr(10)) + 1})"
        raise ConfigError(f"{source}: TOML syntax error: {exc}{where}") from None
    except RecursionError:
        raise ConfigError(f"{source}: TOML syntax error: nesting too deep") from None


def _parse(text_or_dict: str | bytes | Mapping[str, Any], source: str) -> tuple[Scenario, list[str]]:
    """The scenario and, for TOML text, the deprecation messages of its flat spellings."""
    if isinstance(text_or_dict, bytes):
        try:
            text_or_dict = text_or_dict.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{source}: not UTF-8 text ({exc})") from None
    if isinstance(text_or_dict, str):
        data: Any = _load_toml(text_or_dict, source)
    elif isinstance(text_or_dict, Mapping):
        data = text_or_dict
    else:
        raise ConfigError(f"{source}: expected TOML text or a mapping, got {type(text_or_dict).__name__}")
    flats: list[_Flat] = []
    try:
        scenario: Scenario = _build(Scenario, data, "", flats)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}", key=exc.key) from None
    except RecursionError:
        raise ConfigError(f"{source}: value nesting too deep") from None
    notes = [] if data is text_or_dict else [f"{source}: {_deprecation(*flat)}" for flat in flats]
    return scenario, notes


def parse_scenario(text_or_dict: str | bytes | Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Parse TOML text (or an already parsed mapping) into a validated :class:`Scenario`.

    Every failure is a :class:`ConfigError` whose message starts with ``source`` and names the
    dotted key; TOML syntax errors carry tomllib's line and column.  A flat spelling of a sub-table key
    in TOML text gives a :class:`DeprecationWarning` (module docstring).
    """
    scenario, notes = _parse(text_or_dict, source)
    for note in notes:
        warnings.warn(note, ScenarioDeprecationWarning, stacklevel=2)
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Read and parse a scenario file; an unreadable file is a :class:`ConfigError` too."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read scenario file ({exc.strerror or exc})") from None
    scenario, notes = _parse(raw, str(p))
    for note in notes:
        warnings.warn(note, ScenarioDeprecationWarning, stacklevel=2)
    return scenario

"""The scenario schema: how a key is declared, checked, named and laid out in TOML.

Every key of a scenario is one field of a spec dataclass (:mod:`hil.scenario.specs`), declared with a
constructor of this module that holds all there is to know about it: the Python type (the field's
annotation), the default (or *derived*: stored as ``None`` and filled by a property or the tuning
preset), the bounds or allowed values, the unit, a one-line doc, and where it sits in the file (the
spec's table, an optional sub-table, its TOML name).  Validation and its messages
(:func:`validate`), the reader (:mod:`hil.scenario.parse`), the writer
(:mod:`hil.scenario.toml_writer`) and the reference page (``docs/gen_reference.py``) all read these
declarations.

    >>> import dataclasses
    >>> @dataclasses.dataclass(frozen=True, kw_only=True)
    ... class Probe:
    ...     TABLE = "probe"
    ...     gain_db: float = number(3.0, "amplifier gain", unit="dB", lo=0.0, hi=40.0)
    ...     def __post_init__(self) -> None:
    ...         validate(self)
    >>> Probe(gain_db=50)
    Traceback (most recent call last):
    ...
    hil.errors.ConfigError: probe.gain_db = 50: must be in [0, 40], finite

Messages name the dotted TOML key (``filter.acquisition.arc_h``) and what is allowed; every failure
is a :class:`hil.errors.ConfigError` whose ``key`` is that dotted key.
"""

from __future__ import annotations

import abc
import dataclasses
import datetime as _dt
import functools
import math
import re
from collections.abc import Iterator
from typing import Any

from hil.errors import ConfigError

__all__ = [
    "Key",
    "Number",
    "Integer",
    "Boolean",
    "Choice",
    "Vector",
    "Kappa",
    "Name",
    "Epoch",
    "Table",
    "number",
    "integer",
    "boolean",
    "choice",
    "vector",
    "kappa",
    "name_key",
    "epoch_key",
    "table",
    "REQUIRED",
    "show",
    "check_number",
    "check_integer",
    "declared",
    "key_of",
    "dotted_key",
    "flat_name",
    "toml_name",
    "validate",
    "TableLayout",
    "layout",
]

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")
_EPOCH_RE = re.compile(r"[0-9]{4}-[0-9]{2}-[0-9]{2}T[0-9]{2}:[0-9]{2}:[0-9]{2}(\.[0-9]{1,6})?Z")


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


#: The default of a key the file must give.
REQUIRED: Any = _Required()


# --------------------------------------------------------------------------------------------------
# value checks: each takes the raw value and the dotted key, returns the normalised value or raises
# --------------------------------------------------------------------------------------------------


def show(value: Any) -> str:
    """A short ``repr`` for messages (long values are cut)."""
    try:
        text = repr(value)
    except Exception:  # a hostile __repr__ must not escape
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 60 else text[:57] + "..."


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    left = "(" if (lo_open or lo is None) else "["
    right = ")" if (hi_open or hi is None) else "]"
    return f"{left}{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}{right}"


def _int_text(n: int) -> str:
    """``1000000000`` as ``1e9`` (a power of ten from 10⁴ on), any other integer as it is."""
    text = str(n)
    if n >= 10**4 and text.strip("0") == "1":
        return f"1e{len(text) - 1}"
    return text


def check_number(value: Any, key: str, *, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False, hi_open: bool = False, allow_inf: bool = False) -> float:
    """A float (ints accepted, bools not) inside ``lo..hi``; NaN never, ±inf only if ``allow_inf``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} = {show(value)}: expected a number", key=key)
    try:
        x = float(value)
    except OverflowError:
        raise ConfigError(f"{key} = {show(value)}: out of range {_range_text(lo, hi, lo_open, hi_open)}",
                          key=key) from None
    if math.isnan(x):
        raise ConfigError(f"{key} = nan: expected a number, not NaN", key=key)
    ok = math.isfinite(x) or allow_inf
    if lo is not None and (x < lo or (lo_open and x == lo)):
        ok = False
    if hi is not None and (x > hi or (hi_open and x == hi)):
        ok = False
    if not ok:
        rng = _range_text(lo, hi, lo_open, hi_open)
        raise ConfigError(f"{key} = {show(value)}: must be in {rng}" + ("" if allow_inf else ", finite"),
                          key=key)
    return x


def check_integer(value: Any, key: str, *, lo: int, hi: int) -> int:
    """An integer (bools not) in ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key} = {show(value)}: expected an integer", key=key)
    if not lo <= value <= hi:
        raise ConfigError(f"{key} = {show(value)}: must be an integer in [{lo}, {hi}]", key=key)
    return int(value)


# --------------------------------------------------------------------------------------------------
# the declarations
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class Key(abc.ABC):
    """What a key is besides its type and default: its doc, unit and place in the file.

    ``doc``: one line for the reference; ``unit``: of the value (empty: none); ``derived``: a ``None``
    default is filled by a derivation the doc describes (else ``None`` means "not given");
    ``sub``: the sub-table of the spec's table (``[filter.<sub>]``, empty: the table itself);
    ``toml``: the name in its (sub-)table, empty: the field's name.
    """

    doc: str
    unit: str = ""
    derived: bool = False
    sub: str = ""
    toml: str = ""

    @abc.abstractmethod
    def check(self, value: Any, key: str) -> Any:
        """The normalised value, or :class:`ConfigError` naming ``key``."""

    @abc.abstractmethod
    def allowed(self) -> str:
        """What the key accepts, for the reference page."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Number(Key):
    """A real number in a range (``lo_open``/``hi_open``: the bound is excluded; ``allow_inf``: ±inf)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    allow_inf: bool = False

    def check(self, value: Any, key: str) -> float:
        return check_number(value, key, lo=self.lo, hi=self.hi, lo_open=self.lo_open, hi_open=self.hi_open,
                            allow_inf=self.allow_inf)

    def allowed(self) -> str:
        text = _range_text(self.lo, self.hi, self.lo_open, self.hi_open)
        return text[:-1] + "]" if self.allow_inf and self.hi is None else text


@dataclasses.dataclass(frozen=True, kw_only=True)
class Integer(Key):
    """An integer in ``[lo, hi]``."""

    lo: int
    hi: int

    def check(self, value: Any, key: str) -> int:
        return check_integer(value, key, lo=self.lo, hi=self.hi)

    def allowed(self) -> str:
        return f"integer in [{_int_text(self.lo)}, {_int_text(self.hi)}]"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Boolean(Key):
    """``true`` or ``false``."""

    def check(self, value: Any, key: str) -> bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {show(value)}: expected true or false", key=key)
        return value

    def allowed(self) -> str:
        return "true | false"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Choice(Key):
    """One of a few strings."""

    choices: tuple[str, ...]

    def check(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or value not in self.choices:
            raise ConfigError(f"{key} = {show(value)}: allowed {', '.join(self.choices)}", key=key)
        return value

    def allowed(self) -> str:
        return " | ".join(self.choices)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Vector(Key):
    """A list of ``length`` numbers, each in ``[lo, hi]``; stored as a tuple of floats."""

    length: int
    lo: float
    hi: float

    def check(self, value: Any, key: str) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)) or len(value) != self.length:
            raise ConfigError(f"{key} = {show(value)}: expected a list of {self.length} numbers", key=key)
        return tuple(check_number(v, f"{key}[{i}]", lo=self.lo, hi=self.hi) for i, v in enumerate(value))

    def allowed(self) -> str:
        return f"{self.length} numbers, each in {_range_text(self.lo, self.hi, False, False)}"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Kappa(Key):
    """The unscented κ: a number in ``[lo, hi]`` or the string ``"3-L"``."""

    lo: float = -1e6
    hi: float = 1e6
    spelled: str = "3-L"

    def check(self, value: Any, key: str) -> float | str:
        if isinstance(value, str):
            if value != self.spelled:
                raise ConfigError(f"{key} = {show(value)}: allowed a number or '{self.spelled}'", key=key)
            return value
        return check_number(value, key, lo=self.lo, hi=self.hi)

    def allowed(self) -> str:
        return f'a number in {_range_text(self.lo, self.hi, False, False)} or "{self.spelled}"'


@dataclasses.dataclass(frozen=True, kw_only=True)
class Name(Key):
    """A scenario name: 1–64 characters of ``[A-Za-z0-9_.-]``, the first a letter or digit."""

    def check(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not _NAME_RE.fullmatch(value):
            raise ConfigError(f"{key} = {show(value)}: 1–64 characters of A–Z a–z 0–9 _ . -, "
                              "starting with a letter or digit", key=key)
        return value

    def allowed(self) -> str:
        return "1–64 characters `[A-Za-z0-9_.-]`, the first a letter or digit"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Epoch(Key):
    """A UTC date-time: an ISO string ending in ``Z`` or a TOML offset date-time at +00:00."""

    first_year: int = 1900
    last_year: int = 2100

    def check(self, value: Any, key: str) -> str:
        if isinstance(value, _dt.datetime):
            off = value.utcoffset()
            if off is None or off != _dt.timedelta(0):
                raise ConfigError(f"{key} = {show(value)}: must be UTC (end in Z)", key=key)
            frac = f".{value.microsecond:06d}" if value.microsecond else ""
            value = value.strftime("%Y-%m-%dT%H:%M:%S") + frac + "Z"
        if not isinstance(value, str) or not _EPOCH_RE.fullmatch(value):
            raise ConfigError(f"{key} = {show(value)}: expected UTC 'YYYY-MM-DDTHH:MM:SS[.ffffff]Z'", key=key)
        try:
            t = _dt.datetime.fromisoformat(value)
        except ValueError as exc:
            raise ConfigError(f"{key} = {show(value)}: not a valid date-time ({exc}; leap second 60 is not "
                              "accepted)", key=key) from None
        if not self.first_year <= t.year <= self.last_year:
            raise ConfigError(f"{key} = {show(value)}: year must be in [{self.first_year}, {self.last_year}]",
                              key=key)
        return value

    def allowed(self) -> str:
        return (f"`YYYY-MM-DDTHH:MM:SS[.ffffff]Z` or a TOML date-time at +00:00, years "
                f"{self.first_year}–{self.last_year}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Table(Key):
    """A nested table ``[name]``: an instance of the spec class ``cls``."""

    cls: type

    def check(self, value: Any, key: str) -> Any:
        if not isinstance(value, self.cls):
            raise ConfigError(f"{key}: expected a {self.cls.__name__}", key=key)
        return value

    def allowed(self) -> str:
        return "table"


# --------------------------------------------------------------------------------------------------
# declaring a field
# --------------------------------------------------------------------------------------------------


def _field(default: Any, key: Key) -> Any:
    meta = {"key": key}
    if default is REQUIRED:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def number(default: Any, doc: str, *, unit: str = "", lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False, allow_inf: bool = False, derived: bool = False,
           sub: str = "", toml: str = "") -> Any:
    """Declare a real-number key (see :class:`Number`); ``default`` a float, ``None`` or :data:`REQUIRED`."""
    return _field(default, Number(doc=doc, unit=unit, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                                  allow_inf=allow_inf, derived=derived, sub=sub, toml=toml))


def integer(default: Any, doc: str, *, lo: int, hi: int, unit: str = "", derived: bool = False,
            sub: str = "", toml: str = "") -> Any:
    """Declare an integer key (see :class:`Integer`)."""
    return _field(default, Integer(doc=doc, unit=unit, lo=lo, hi=hi, derived=derived, sub=sub, toml=toml))


def boolean(default: Any, doc: str, *, derived: bool = False, sub: str = "", toml: str = "") -> Any:
    """Declare a true/false key."""
    return _field(default, Boolean(doc=doc, derived=derived, sub=sub, toml=toml))


def choice(default: Any, doc: str, choices: tuple[str, ...], *, derived: bool = False, sub: str = "",
           toml: str = "") -> Any:
    """Declare a key that takes one of ``choices``."""
    return _field(default, Choice(doc=doc, choices=tuple(choices), derived=derived, sub=sub, toml=toml))


def vector(default: Any, doc: str, *, length: int, lo: float, hi: float, unit: str = "",
           derived: bool = False, sub: str = "", toml: str = "") -> Any:
    """Declare a key that is a list of ``length`` numbers (see :class:`Vector`)."""
    return _field(default, Vector(doc=doc, unit=unit, length=length, lo=lo, hi=hi, derived=derived,
                                  sub=sub, toml=toml))


def kappa(default: Any, doc: str, *, spelled: str, derived: bool = False) -> Any:
    """Declare the unscented κ key (see :class:`Kappa`)."""
    return _field(default, Kappa(doc=doc, spelled=spelled, derived=derived))


def name_key(doc: str) -> Any:
    """Declare the required scenario name (see :class:`Name`)."""
    return _field(REQUIRED, Name(doc=doc))


def epoch_key(doc: str, *, toml: str) -> Any:
    """Declare the required epoch (see :class:`Epoch`), written as ``toml`` in the file."""
    return _field(REQUIRED, Epoch(doc=doc, toml=toml))


def table(cls: type, doc: str, *, required: bool = False) -> Any:
    """Declare a nested table of spec class ``cls`` (its defaults when not given, unless ``required``)."""
    key = Table(doc=doc, cls=cls)
    if required:
        return dataclasses.field(metadata={"key": key})
    return dataclasses.field(default_factory=cls, metadata={"key": key})


# --------------------------------------------------------------------------------------------------
# reading the declarations
# --------------------------------------------------------------------------------------------------


def key_of(f: dataclasses.Field[Any]) -> Key:
    """The declaration of a spec field."""
    key: Key = f.metadata["key"]
    return key


def declared(cls: type) -> Iterator[tuple[dataclasses.Field[Any], Key]]:
    """The fields of spec class ``cls`` and their declarations, in declaration order."""
    for f in dataclasses.fields(cls):
        yield f, key_of(f)


def toml_name(f: dataclasses.Field[Any]) -> str:
    """The key's name in its (sub-)table."""
    return key_of(f).toml or f.name


def flat_name(f: dataclasses.Field[Any]) -> str:
    """The key's name directly in its spec's table: its TOML name, or for a key of a sub-table the
    field name (the flat spelling, which :meth:`Scenario.to_dict` uses)."""
    return f.name if key_of(f).sub else toml_name(f)


def dotted_key(table_name: str, f: dataclasses.Field[Any]) -> str:
    """The full dotted TOML key, e.g. ``filter.acquisition.arc_h``."""
    parts = [p for p in (table_name, key_of(f).sub, toml_name(f)) if p]
    return ".".join(parts)


def validate(obj: Any) -> None:
    """Check and normalise every declared field of a spec instance in place (its ``__post_init__``).

    A ``None`` is left alone for a key whose default is ``None`` (unset); everything else goes through
    its declaration's check, and the normalised value (floats for numbers, tuples for vectors) is
    stored back.
    """
    table_name = type(obj).TABLE
    for f, key in declared(type(obj)):
        value = getattr(obj, f.name)
        if value is None and f.default is None:
            continue
        object.__setattr__(obj, f.name, key.check(value, dotted_key(table_name, f)))


@dataclasses.dataclass(frozen=True)
class TableLayout:
    """Where the keys of a spec class sit in its TOML table.

    ``keys``: name directly in the table → field (keys and nested tables); ``subtables``: sub-table →
    name in it → field, in the order of the class's ``SUBTABLES``; ``flat_spellings``: a sub-table
    key's name directly in the table (its field name, the flat spelling) →
    (sub-table, field).
    """

    keys: dict[str, dataclasses.Field[Any]]
    subtables: dict[str, dict[str, dataclasses.Field[Any]]]
    flat_spellings: dict[str, tuple[str, dataclasses.Field[Any]]]

    @property
    def allowed(self) -> list[str]:
        """The names a table may hold, sorted: its keys and its sub-tables."""
        return sorted({*self.keys, *self.subtables})


@functools.cache
def layout(cls: type) -> TableLayout:
    """The :class:`TableLayout` of spec class ``cls`` (its ``SUBTABLES`` name the sub-tables' order)."""
    order: dict[str, str] = getattr(cls, "SUBTABLES", {})
    keys: dict[str, dataclasses.Field[Any]] = {}
    subtables: dict[str, dict[str, dataclasses.Field[Any]]] = {sub: {} for sub in order}
    flat: dict[str, tuple[str, dataclasses.Field[Any]]] = {}
    for f, key in declared(cls):
        if not key.sub:
            keys[toml_name(f)] = f
            continue
        if key.sub not in subtables:
            raise TypeError(f"{cls.__name__}.{f.name}: sub-table {key.sub!r} is not in SUBTABLES")
        subtables[key.sub][toml_name(f)] = f
        flat[f.name] = (key.sub, f)
    return TableLayout(keys, subtables, flat)

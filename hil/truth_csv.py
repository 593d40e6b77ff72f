"""``truth.csv``, the truth orbit of a recording: its one writer and its one reader.

``firmware-sim generate`` and ``firmware-sim import`` write it, the estimator's output-side comparison
(:class:`hil.io.truth.TruthTable`) and the tests read it.  It is a library layer (like
:mod:`hil.scenario`): numpy and :mod:`hil.errors` only, so both sides of the bus may import it.

Format::

    time_utc,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s
    2000-01-01T12:00:00.000Z,6978137.0000,0.0000,0.0000,0.0000000,1085.1634000,7477.6770000

one row per sample: ISO-8601 UTC with milliseconds and ``Z``; J2000 position (m, 4 decimals) and
velocity (m/s, 7 decimals); ``\\n`` line ends.  A row inside a leap second (``…T23:59:60…Z``) is
valid in the file; POSIX time has no such instant (:func:`is_leap_second`).
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import DataError

FloatArray = NDArray[np.float64]

__all__ = ["TRUTH_CSV_HEADER", "TruthRows", "write_truth_csv", "read_truth_csv", "parse_time_unix_ms",
           "is_leap_second"]

#: Header line of truth.csv.
TRUTH_CSV_HEADER = "time_utc,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s"
_N_COLUMNS = 7
_UNIX_EPOCH = _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)


class TruthRows(NamedTuple):
    """The rows of a truth.csv: time strings as written, J2000 positions (N, 3) m, velocities (N, 3) m/s."""

    time_utc: list[str]
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray


def is_leap_second(time_utc: str) -> bool:
    """True for a time string inside a leap second (seconds field ``60``, ``…T23:59:60…Z``)."""
    return time_utc[17:19] == "60"


def parse_time_unix_ms(text: str) -> int:
    """``YYYY-MM-DDTHH:MM:SS[.fff…]Z`` → POSIX milliseconds (rounded); ValueError otherwise."""
    s = text.strip()
    if not s.endswith("Z"):
        raise ValueError(f"time {s!r} does not end in Z")
    d = _dt.datetime.fromisoformat(s[:-1] + "+00:00")
    delta = d - _UNIX_EPOCH
    return (delta.days * 86400 + delta.seconds) * 1000 + round(delta.microseconds / 1000.0)


def write_truth_csv(path: str | Path, time_utc_iso: Sequence[str], r_j2000_m: ArrayLike,
                    v_j2000_m_s: ArrayLike) -> int:
    """Write truth.csv (module docstring); returns the number of rows."""
    r = np.asarray(r_j2000_m, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(v_j2000_m_s, dtype=np.float64).reshape(-1, 3)
    if not (len(time_utc_iso) == r.shape[0] == v.shape[0]):
        raise ValueError("truth.csv: times, positions and velocities must have the same length")
    lines = [TRUTH_CSV_HEADER]
    lines += [f"{t},{x[0]:.4f},{x[1]:.4f},{x[2]:.4f},{w[0]:.7f},{w[1]:.7f},{w[2]:.7f}"
              for t, x, w in zip(time_utc_iso, r, v, strict=True)]
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write("\n".join(lines) + "\n")
    return r.shape[0]


def read_truth_csv(path: str | Path) -> TruthRows:
    """Read truth.csv, every row (blank lines skipped); a malformed file is a :class:`~hil.errors.DataError`
    naming the line.

    Checked per row: 7 columns, a time :func:`parse_time_unix_ms` accepts (or a leap second, which
    it cannot represent), six numbers.
    """
    p = Path(path)
    try:
        lines = p.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read truth file {p}: {exc}") from None
    if not lines or lines[0].strip() != TRUTH_CSV_HEADER:
        raise DataError(f"{p}: first line must be {TRUTH_CSV_HEADER!r}")
    times: list[str] = []
    vals: list[list[float]] = []
    for k, ln in enumerate(lines[1:], 2):
        if not ln.strip():
            continue
        parts = ln.split(",")
        try:
            if len(parts) != _N_COLUMNS:
                raise ValueError(f"{len(parts)} columns, expected {_N_COLUMNS}")
            if not is_leap_second(parts[0]):
                parse_time_unix_ms(parts[0])
            vals.append([float(x) for x in parts[1:]])
        except ValueError as exc:
            raise DataError(f"{p}:{k}: {exc}") from None
        times.append(parts[0])
    a = np.array(vals, dtype=np.float64).reshape(-1, 6)
    return TruthRows(times, np.ascontiguousarray(a[:, :3]), np.ascontiguousarray(a[:, 3:]))

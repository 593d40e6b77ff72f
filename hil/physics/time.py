"""One explicit time context: leap seconds, Earth-orientation values and the time scales.

Every epoch in magnav-hil is a :class:`Time` built by a :class:`Timescale`; the timescale holds
the Earth-orientation parameters (EOP: UT1−UTC, polar motion) and the rule for leap seconds.
Derived scales (UTC, UT1, TDB, MJD, decimal year, ...) are computed on first use and cached on
the (otherwise immutable) :class:`Time` object.  This is the habit of Skyfield's ``timelib``.

Design
------
* A :class:`Time` stores **TT** as a two-part Julian date ``(jd1, jd2)`` (numpy arrays of any
  shape; ``jd1 + jd2`` is the JD, the split keeps ~10 ps resolution).  TT is the uniform scale
  of the dynamics (SI seconds), so :meth:`Time.plus_seconds` adds SI seconds to TT.
* UTC and UT1 are derived through pyerfa (``erfa.tttai``, ``erfa.taiutc``, ``erfa.utcut1``, ...),
  whose built-in leap-second table (``erfa.dat``) is used unless the EOP object fixes
  TAI−UTC to a constant (the paper's convention, see :data:`PAPER_EOP_2000`).
* UTC Julian dates are ERFA "quasi-JDs": on a day with a leap second the fraction of the day
  is scaled by 86401 s, so ``23:59:60`` is representable.

Two EOP kinds share one small interface (:class:`EarthOrientation`):

* :class:`ConstantEOP` — constant UT1−UTC and polar motion, as the paper uses
  (Roh, Park & Choi 2007: UT1−UTC = 0.355491 s, UTC−TAI = −32 s, x = 0.04328″, y = 0.37783″).
* :class:`IERSEOP` — the IERS EOP 20 C04 series (and IERS Bulletin A beyond its end) shipped
  by the ``astropy-iers-data`` package, interpolated linearly in MJD (UTC), offline.

Example
-------
>>> ts = Timescale(PAPER_EOP_2000)
>>> t = ts.from_iso("2000-01-01T12:00:00Z")
>>> round(float(t.tt_seconds_since_j2000), 6)        # TT − UTC = 64.184 s in 2000
64.184
>>> t2 = t.plus_seconds(np.arange(0.0, 120.0, 30.0))   # array of 4 epochs
>>> str(t2.iso_utc()[1])
'2000-01-01T12:00:30.000Z'
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from typing import Any, Protocol, runtime_checkable

import erfa
import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import DataError
from hil.physics.constants import DAY_S, J2000_JD, MJD_OFFSET_D, TT_MINUS_TAI_S

__all__ = [
    "cadence_tags",
    "EarthOrientation",
    "ConstantEOP",
    "IERSEOP",
    "PAPER_EOP_2000",
    "Timescale",
    "Time",
]

FloatArray = NDArray[np.float64]

#: Julian date of the POSIX epoch 1970-01-01T00:00:00 UTC.
UNIX_EPOCH_JD = 2440587.5


def _readonly(a: ArrayLike) -> FloatArray:
    """A float64 copy of ``a`` that cannot be written (cached values stay what they were)."""
    out = np.array(a, dtype=np.float64)
    out.flags.writeable = False
    return out


def _normalise_jd(jd1: ArrayLike, jd2: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Split ``jd1 + jd2`` into an integer part and a fraction in [0, 1) without losing digits."""
    a = np.asarray(jd1, dtype=np.float64)
    b = np.asarray(jd2, dtype=np.float64)
    i1 = np.floor(a)
    s = (a - i1) + b  # a − floor(a) is exact
    i2 = np.floor(s)
    return np.asarray(i1 + i2), np.asarray(s - i2)


# ----------------------------------------------------------------------------- EOP


@runtime_checkable
class EarthOrientation(Protocol):
    """What a :class:`Timescale` needs from an Earth-orientation source.

    ``tai_minus_utc_s``: a constant TAI−UTC in seconds, or ``None`` to take leap seconds from
    ERFA's table (``erfa.dat``).

    ``at(mjd_utc)``: ``(ut1_minus_utc_s, xp_arcsec, yp_arcsec)``, arrays shaped like
    ``mjd_utc`` (MJD on the UTC scale, days).  ``xp, yp`` are the pole coordinates of the
    IERS (CIP in the ITRF), arcseconds.
    """

    @property
    def tai_minus_utc_s(self) -> float | None: ...

    def at(self, mjd_utc: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]: ...


@dataclass(frozen=True)
class ConstantEOP:
    """Constant Earth-orientation values (the paper's simplification).

    Parameters
    ----------
    ut1_minus_utc_s : UT1 − UTC, s.
    xp_arcsec, yp_arcsec : polar motion, arcsec.
    tai_minus_utc_s : constant TAI − UTC, s (leap seconds frozen, correct only between two
        leap seconds), or ``None`` to use ERFA's leap-second table.
    """

    ut1_minus_utc_s: float
    xp_arcsec: float
    yp_arcsec: float
    tai_minus_utc_s: float | None = None

    def at(self, mjd_utc: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(UT1−UTC [s], xp [arcsec], yp [arcsec])`` broadcast to the shape of ``mjd_utc``."""
        shape = np.shape(mjd_utc)
        return (
            np.full(shape, self.ut1_minus_utc_s),
            np.full(shape, self.xp_arcsec),
            np.full(shape, self.yp_arcsec),
        )


#: The paper's values at its 2000 epoch (Roh, Park & Choi 2007, §II.B): UT1−UTC = 0.355491 s,
#: UTC−TAI = −32 s (valid 1999-01-01 … 2005-12-31; the paper's text prints "−0.32", which can
#: only mean −32 s), polar motion x = 0.04328″, y = 0.37783″.
PAPER_EOP_2000 = ConstantEOP(
    ut1_minus_utc_s=0.355491, xp_arcsec=0.04328, yp_arcsec=0.37783, tai_minus_utc_s=32.0
)


def _dat_s(mjd_utc: FloatArray) -> FloatArray:
    """TAI − UTC (s) from ERFA's table at UTC MJDs (``erfa.dat``; 'dubious year' tolerated).

    Only used to remove the leap-second steps from a tabulated UT1−UTC series, where a
    'dubious year' (a date beyond ERFA's release + 5 years) is expected for predictions.
    """
    iy, im, iday, fd = erfa.jd2cal(MJD_OFFSET_D, mjd_utc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        return np.asarray(erfa.dat(iy, im, iday, fd), dtype=np.float64)


def _iers_data_file(name: str) -> Any:
    """A file of the ``astropy-iers-data`` package, located with importlib.resources."""
    try:
        ref = resources.files("astropy_iers_data").joinpath("data", name)
    except ModuleNotFoundError as exc:  # pragma: no cover - dependency is declared
        raise DataError(
            "package 'astropy-iers-data' is not installed; `pip install astropy-iers-data`"
        ) from exc
    if not ref.is_file():
        raise DataError(f"astropy-iers-data has no file {name!r}; reinstall astropy-iers-data")
    return ref


def _read_eopc04(text: str) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Parse IERS EOP 20 C04 (``eopc04.1962-now``): columns YR MM DD HH MJD x y UT1−UTC ..."""
    rows = [ln.split() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    data = np.array([r[4:8] for r in rows], dtype=np.float64)
    return data[:, 0], data[:, 1], data[:, 2], data[:, 3]


def _read_finals2000a(text: str) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Parse IERS Bulletin A ``finals2000A.all`` (fixed columns, see ReadMe.finals2000A).

    Columns (1-based): MJD 8–15, PM x 19–27, PM y 38–46, UT1−UTC 59–68 (Bulletin A values,
    final, rapid or predicted).  Rows without UT1−UTC (far future) are skipped.
    """
    mjd, xp, yp, dut = [], [], [], []
    for ln in text.splitlines():
        if len(ln) < 68 or not ln[58:68].strip() or not ln[18:27].strip():
            continue
        mjd.append(float(ln[7:15]))
        xp.append(float(ln[18:27]))
        yp.append(float(ln[37:46]))
        dut.append(float(ln[58:68]))
    return (np.array(mjd), np.array(xp), np.array(yp), np.array(dut))


#: The parsed ``astropy-iers-data`` columns (MJD, UT1−UTC, xp, yp), read-only, by
#: ``extend_with_bulletin_a``: the text files are parsed once per process (~1 s), not per filter.
_IERS_COLUMNS: dict[bool, tuple[FloatArray, ...]] = {}


class IERSEOP:
    """Tabulated IERS Earth-orientation values, linearly interpolated in UTC MJD.

    UT1−UTC jumps by 1 s at each leap second, so the series interpolated is the smooth
    ``UT1−TAI = (UT1−UTC) − (TAI−UTC)`` (TAI−UTC from ``erfa.dat`` at each tabulated 0h UTC);
    the TAI−UTC of the query instant is added back.  Polar motion is interpolated directly.
    Outside the table the end values are held (no extrapolation).

    Use :meth:`from_astropy_iers_data` to load the tables shipped by ``astropy-iers-data``
    (offline).  ``tai_minus_utc_s`` is ``None``: leap seconds come from ERFA.
    """

    tai_minus_utc_s: float | None = None

    def __init__(
        self, mjd_utc: ArrayLike, ut1_minus_utc_s: ArrayLike, xp_arcsec: ArrayLike, yp_arcsec: ArrayLike
    ) -> None:
        mjd = np.asarray(mjd_utc, dtype=np.float64)
        if mjd.ndim != 1 or mjd.size < 2 or np.any(np.diff(mjd) <= 0.0):
            raise DataError("EOP table: MJDs must be a strictly increasing 1-D array of >= 2 values")
        self.mjd_utc = _readonly(mjd)
        self.ut1_minus_tai_s = _readonly(np.asarray(ut1_minus_utc_s, dtype=np.float64) - _dat_s(mjd))
        self.xp_arcsec = _readonly(xp_arcsec)
        self.yp_arcsec = _readonly(yp_arcsec)

    @classmethod
    def from_astropy_iers_data(cls, *, extend_with_bulletin_a: bool = True) -> IERSEOP:
        """Load IERS EOP 20 C04 (``eopc04.1962-now``) from the ``astropy-iers-data`` package.

        With ``extend_with_bulletin_a`` the Bulletin A rows of ``finals2000A.all`` after the
        last C04 day (rapid values and predictions) are appended.  No network access.
        """
        key = bool(extend_with_bulletin_a)
        cols = _IERS_COLUMNS.get(key)
        if cols is None:
            mjd, xp, yp, dut = _read_eopc04(_iers_data_file("eopc04.1962-now").read_text())
            if extend_with_bulletin_a:
                ma, xa, ya, da = _read_finals2000a(_iers_data_file("finals2000A.all").read_text())
                later = ma > mjd[-1]
                mjd = np.concatenate([mjd, ma[later]])
                xp = np.concatenate([xp, xa[later]])
                yp = np.concatenate([yp, ya[later]])
                dut = np.concatenate([dut, da[later]])
            cols = tuple(_readonly(a) for a in (mjd, dut, xp, yp))
            _IERS_COLUMNS[key] = cols
        return cls(*cols)

    @property
    def mjd_range(self) -> tuple[float, float]:
        """First and last tabulated UTC MJD."""
        return float(self.mjd_utc[0]), float(self.mjd_utc[-1])

    def at(self, mjd_utc: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(UT1−UTC [s], xp [arcsec], yp [arcsec])`` at UTC MJDs (any shape), linear in MJD."""
        m = np.asarray(mjd_utc, dtype=np.float64)
        ut1_tai = np.interp(m, self.mjd_utc, self.ut1_minus_tai_s)
        xp = np.interp(m, self.mjd_utc, self.xp_arcsec)
        yp = np.interp(m, self.mjd_utc, self.yp_arcsec)
        return np.asarray(ut1_tai + _dat_s(m)), np.asarray(xp), np.asarray(yp)


# ----------------------------------------------------------------------------- Timescale

_ISO_RE = re.compile(
    r"^\s*(\d{4})-(\d{2})-(\d{2})"
    r"(?:[T ](\d{2}):(\d{2})(?::(\d{2}(?:\.\d*)?))?)?"
    r"\s*(Z|[+-]00:?00|UTC)?\s*$",
    re.IGNORECASE,
)


class Timescale:
    """The time context: builds :class:`Time` objects with one EOP source.

    Parameters
    ----------
    eop : an :class:`EarthOrientation` (:class:`ConstantEOP`, :class:`IERSEOP`).

    Notes
    -----
    All constructors broadcast numpy-style and return a :class:`Time` of the broadcast shape
    (a 0-d shape for scalars).
    """

    def __init__(self, eop: EarthOrientation) -> None:
        if not isinstance(eop, EarthOrientation):
            raise TypeError("Timescale(eop): eop needs .at(mjd_utc) and .tai_minus_utc_s")
        self.eop = eop

    def __repr__(self) -> str:
        return f"Timescale({self.eop!r})"

    # -- UTC <-> TAI under this context's leap-second rule
    def _utc_scale(self) -> str:
        """ERFA scale name for calendar <-> JD: leap-second aware only with ERFA's table."""
        return "UTC" if self.eop.tai_minus_utc_s is None else ""

    def _tai_from_utc(self, u1: FloatArray, u2: FloatArray) -> tuple[FloatArray, FloatArray]:
        if self.eop.tai_minus_utc_s is None:
            a1, a2 = erfa.utctai(u1, u2)
            return np.asarray(a1), np.asarray(a2)
        return _normalise_jd(u1, u2 + self.eop.tai_minus_utc_s / DAY_S)

    def _utc_from_tai(self, a1: FloatArray, a2: FloatArray) -> tuple[FloatArray, FloatArray]:
        if self.eop.tai_minus_utc_s is None:
            u1, u2 = erfa.taiutc(a1, a2)
            return np.asarray(u1), np.asarray(u2)
        return _normalise_jd(a1, a2 - self.eop.tai_minus_utc_s / DAY_S)

    # -- constructors
    def tt_jd(self, jd1: ArrayLike, jd2: ArrayLike = 0.0) -> Time:
        """A :class:`Time` from a TT Julian date, optionally two-part (``jd1 + jd2``)."""
        a, b = np.broadcast_arrays(np.asarray(jd1, dtype=np.float64), np.asarray(jd2, dtype=np.float64))
        return Time(self, *_normalise_jd(a, b))

    def from_tt_seconds_since_j2000(self, seconds: ArrayLike) -> Time:
        """A :class:`Time` from TT seconds since J2000.0 (2000-01-01T12:00:00 TT)."""
        s = np.asarray(seconds, dtype=np.float64)
        days = np.floor(s / DAY_S)
        return self.tt_jd(J2000_JD + days, (s - days * DAY_S) / DAY_S)

    def _from_utc_jd(self, u1: FloatArray, u2: FloatArray) -> Time:
        a1, a2 = self._tai_from_utc(u1, u2)
        t1, t2 = erfa.taitt(a1, a2)
        return Time(self, *_normalise_jd(t1, t2))

    def utc(
        self,
        year: ArrayLike,
        month: ArrayLike = 1,
        day: ArrayLike = 1,
        hour: ArrayLike = 0,
        minute: ArrayLike = 0,
        second: ArrayLike = 0.0,
    ) -> Time:
        """A :class:`Time` from UTC calendar fields (Gregorian), broadcast numpy-style.

        Fields must be in range (``second`` < 60, or < 61 in the last minute of a leap-second
        day); to offset an epoch use :meth:`Time.plus_seconds`.  Raises ``ValueError``
        otherwise.
        """
        fields = np.broadcast_arrays(
            np.asarray(year), np.asarray(month), np.asarray(day), np.asarray(hour), np.asarray(minute)
        )
        ints = [np.asarray(f) for f in fields]
        for f, name in zip(ints, ("year", "month", "day", "hour", "minute"), strict=True):
            if np.any(f != np.round(f)):
                raise ValueError(f"Timescale.utc: {name} must be whole numbers, got {f!r}")
        iy, im, iday, ih, imin = (f.astype(np.int32) for f in ints)
        sec = np.asarray(second, dtype=np.float64)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                u1, u2 = erfa.dtf2d(self._utc_scale(), iy, im, iday, ih, imin, sec)
            except erfa.ErfaError as exc:
                raise ValueError(f"Timescale.utc: calendar field out of range ({exc})") from exc
        for w in caught:
            if "end of day" in str(w.message):
                raise ValueError(
                    "Timescale.utc: second beyond the end of the UTC day (no leap second there); "
                    "use Time.plus_seconds() for offsets"
                )
            warnings.warn(w.message, w.category, stacklevel=2)
        return self._from_utc_jd(np.asarray(u1), np.asarray(u2))

    def from_iso(self, text: str | Sequence[str]) -> Time:
        """A :class:`Time` from ISO-8601 UTC string(s): ``"2000-01-01T12:00:00Z"``.

        Accepted: ``YYYY-MM-DD[THH:MM[:SS[.fff]]]`` followed by ``Z``, ``+00:00`` or nothing
        (always read as UTC).  A list of strings gives an array-valued :class:`Time`.
        Other UTC offsets are refused (``ValueError``).
        """
        strings = [text] if isinstance(text, str) else list(text)
        fields = np.zeros((len(strings), 5), dtype=np.int64)
        secs = np.zeros(len(strings))
        for k, s in enumerate(strings):
            m = _ISO_RE.match(s)
            if m is None:
                raise ValueError(f"not an ISO-8601 UTC time: {s!r} (expected e.g. '2000-01-01T12:00:00Z')")
            fields[k] = [int(m.group(i) or 0) for i in range(1, 6)]
            secs[k] = float(m.group(6) or 0.0)
        t = self.utc(fields[:, 0], fields[:, 1], fields[:, 2], fields[:, 3], fields[:, 4], secs)
        return t[0] if isinstance(text, str) else t

    def from_unix_utc(self, seconds: ArrayLike) -> Time:
        """A :class:`Time` from POSIX time (seconds since 1970-01-01 UTC, leap seconds not
        counted: every day is 86400 "POSIX seconds"; a leap second has no POSIX value of its own).
        """
        s = np.asarray(seconds, dtype=np.float64)
        days = np.floor(s / DAY_S)
        return self._from_utc_jd(np.asarray(UNIX_EPOCH_JD + days), np.asarray((s - days * DAY_S) / DAY_S))


# ----------------------------------------------------------------------------- Time


class Time:
    """An epoch or an array of epochs, held as TT two-part Julian dates.

    Build it with a :class:`Timescale`, not directly.  Every derived quantity is a lazily
    computed, cached, read-only array shaped like :attr:`shape` (0-d for a scalar epoch).

    Attributes: ``ts`` (the :class:`Timescale`), ``tt_jd1``, ``tt_jd2`` (TT JD parts, days).
    """

    ts: Timescale
    tt_jd1: FloatArray
    tt_jd2: FloatArray

    def __init__(self, ts: Timescale, tt_jd1: ArrayLike, tt_jd2: ArrayLike) -> None:
        a, b = np.broadcast_arrays(np.asarray(tt_jd1, dtype=np.float64), np.asarray(tt_jd2, dtype=np.float64))
        object.__setattr__(self, "ts", ts)
        object.__setattr__(self, "tt_jd1", _readonly(a))
        object.__setattr__(self, "tt_jd2", _readonly(b))

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("Time is immutable; use plus_seconds() or the Timescale to make a new one")

    # -- array protocol
    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the epoch array (``()`` for a single epoch)."""
        return self.tt_jd1.shape

    def __len__(self) -> int:
        if self.tt_jd1.ndim == 0:
            raise TypeError("len() of a scalar Time")
        return int(self.tt_jd1.shape[0])

    def __getitem__(self, index: Any) -> Time:
        return Time(self.ts, self.tt_jd1[index], self.tt_jd2[index])

    def __repr__(self) -> str:
        iso = self.iso_utc()
        if self.shape == ():
            return f"<Time {iso}>"
        flat = np.ravel(iso)
        return f"<Time shape={self.shape} {flat[0]} … {flat[-1]}>"

    # -- TT
    @cached_property
    def tt_jd(self) -> FloatArray:
        """TT Julian date as one float (days; ~40 µs resolution — use the parts for precision)."""
        return _readonly(self.tt_jd1 + self.tt_jd2)

    @property
    def tt_jd_parts(self) -> tuple[FloatArray, FloatArray]:
        """TT two-part Julian date ``(jd1, jd2)``, days."""
        return self.tt_jd1, self.tt_jd2

    @cached_property
    def tt_seconds_since_j2000(self) -> FloatArray:
        """TT seconds since J2000.0 = 2000-01-01T12:00:00 TT (SI seconds)."""
        return _readonly(((self.tt_jd1 - J2000_JD) + self.tt_jd2) * DAY_S)

    # -- TAI / UTC
    @cached_property
    def tai_jd_parts(self) -> tuple[FloatArray, FloatArray]:
        """TAI two-part Julian date, TAI = TT − 32.184 s."""
        a1, a2 = erfa.tttai(self.tt_jd1, self.tt_jd2)
        return _readonly(a1), _readonly(a2)

    @cached_property
    def utc_jd_parts(self) -> tuple[FloatArray, FloatArray]:
        """UTC two-part (ERFA quasi-)Julian date, leap seconds per the timescale's rule."""
        u1, u2 = self.ts._utc_from_tai(*self.tai_jd_parts)
        return _readonly(u1), _readonly(u2)

    @cached_property
    def mjd_utc(self) -> FloatArray:
        """Modified Julian date on the UTC scale, days (MJD = JD − 2400000.5)."""
        u1, u2 = self.utc_jd_parts
        return _readonly((u1 - MJD_OFFSET_D) + u2)

    @cached_property
    def tai_minus_utc_s(self) -> FloatArray:
        """TAI − UTC, s: the timescale's constant, or ``erfa.dat`` at the UTC calendar date.

        On a leap-second day the value before the leap second holds through ``23:59:60.x``.
        """
        const = self.ts.eop.tai_minus_utc_s
        if const is not None:
            return _readonly(np.full(self.shape, const))
        iy, im, iday, fd = erfa.jd2cal(*self.utc_jd_parts)
        return _readonly(erfa.dat(iy, im, iday, fd))

    @cached_property
    def tt_minus_utc_s(self) -> FloatArray:
        """TT − UTC, s (= 32.184 s + TAI−UTC)."""
        return _readonly(TT_MINUS_TAI_S + self.tai_minus_utc_s)

    @cached_property
    def decimal_year_utc(self) -> FloatArray:
        """UTC year plus the elapsed fraction of that calendar year (365 or 366 days).

        ``year + (MJD − MJD(Jan 1 of year)) / (days in year)``; the model time of IGRF.
        """
        u1, u2 = self.utc_jd_parts
        iy, _, _, _ = erfa.jd2cal(u1, u2)
        _, m0 = erfa.cal2jd(iy, 1, 1)
        _, m1 = erfa.cal2jd(iy + 1, 1, 1)
        return _readonly(iy + (self.mjd_utc - m0) / (m1 - m0))

    @cached_property
    def unix_utc(self) -> FloatArray:
        """POSIX time, s since 1970-01-01T00:00:00 UTC (86400 s per day; a leap second
        ``23:59:60.x`` maps onto the next day's ``00:00:00.x``, as POSIX clocks do)."""
        u1, u2 = self.utc_jd_parts
        # Day number (whole UTC days) and the seconds of that day, leap-second aware via ERFA.
        iy, im, iday, ihmsf = erfa.d2dtf(self.ts._utc_scale(), 9, u1, u2)
        _, mjd0 = erfa.cal2jd(iy, im, iday)
        sod = ihmsf["h"] * 3600.0 + ihmsf["m"] * 60.0 + ihmsf["s"] + ihmsf["f"] * 1e-9
        return _readonly((mjd0 - (UNIX_EPOCH_JD - MJD_OFFSET_D)) * DAY_S + sod)

    def iso_utc(self, places: int = 3) -> NDArray[np.str_]:
        """ISO-8601 UTC strings ``YYYY-MM-DDTHH:MM:SS.fffZ`` (``places`` decimals of second).

        Returns a numpy string array shaped like :attr:`shape` (a 0-d array for a scalar;
        ``str(t.iso_utc())`` gives the plain string).
        """
        u1, u2 = self.utc_jd_parts
        iy, im, iday, ihmsf = erfa.d2dtf(self.ts._utc_scale(), places, u1, u2)
        out = np.empty(self.shape, dtype=object)
        flat = out.reshape(-1)
        y, mo, d = np.ravel(iy), np.ravel(im), np.ravel(iday)
        f = np.ravel(ihmsf)
        for k in range(flat.size):  # string formatting only; no physics in this loop
            frac = f"{int(f['f'][k]):0{places}d}" if places > 0 else ""
            sep = "." if places > 0 else ""
            flat[k] = (
                f"{int(y[k]):04d}-{int(mo[k]):02d}-{int(d[k]):02d}T"
                f"{int(f['h'][k]):02d}:{int(f['m'][k]):02d}:{int(f['s'][k]):02d}{sep}{frac}Z"
            )
        return out.astype(np.str_)

    # -- EOP and UT1
    @cached_property
    def eop(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(UT1−UTC [s], xp [arcsec], yp [arcsec])`` at these epochs, from the timescale's EOP."""
        dut1, xp, yp = self.ts.eop.at(self.mjd_utc)
        return _readonly(dut1), _readonly(xp), _readonly(yp)

    @cached_property
    def ut1_jd_parts(self) -> tuple[FloatArray, FloatArray]:
        """UT1 two-part Julian date: UT1 = TAI + (UT1−UTC) − (TAI−UTC)."""
        dut1 = self.eop[0]
        a1, a2 = self.tai_jd_parts
        b1, b2 = erfa.taiut1(a1, a2, dut1 - self.tai_minus_utc_s)
        return _readonly(b1), _readonly(b2)

    # -- TDB
    @cached_property
    def tdb_minus_tt_s(self) -> FloatArray:
        """TDB − TT at the geocentre, s (``erfa.dtdb``, Fairhead & Bretagnon; |·| < 1.7 ms)."""
        return _readonly(erfa.dtdb(self.tt_jd1, self.tt_jd2, 0.0, 0.0, 0.0, 0.0))

    @cached_property
    def tdb_jd_parts(self) -> tuple[FloatArray, FloatArray]:
        """TDB two-part Julian date (geocentric), days."""
        return _readonly(self.tt_jd1), _readonly(self.tt_jd2 + self.tdb_minus_tt_s / DAY_S)

    @cached_property
    def tdb_jd(self) -> FloatArray:
        """TDB Julian date as one float, days."""
        b1, b2 = self.tdb_jd_parts
        return _readonly(b1 + b2)

    # -- arithmetic
    def plus_seconds(self, dt_s: ArrayLike) -> Time:
        """A new :class:`Time` ``dt_s`` SI seconds later (on TT), broadcast with this one.

        E.g. a scalar epoch plus ``np.arange(0, 86400, 12.0)`` gives a 7200-epoch Time.
        """
        dt = np.asarray(dt_s, dtype=np.float64)
        days = np.round(dt / DAY_S)
        a, b = _normalise_jd(self.tt_jd1 + days, self.tt_jd2 + (dt - days * DAY_S) / DAY_S)
        return Time(self.ts, a, b)

    def seconds_since(self, other: Time) -> FloatArray:
        """TT seconds from ``other`` to this epoch (broadcast)."""
        return np.asarray(((self.tt_jd1 - other.tt_jd1) + (self.tt_jd2 - other.tt_jd2)) * DAY_S)


def cadence_tags(t_s: float, last_s: float | None, n: int) -> list[float]:
    """The POSIX times a cache filled ahead at ``t_s`` will be asked for: the next ``n`` from ``t_s`` at
    the step ``t_s − last_s``, ``(t_ms + j·Δ_ms) / 1000`` (the CAN time tag's ms → s rule), when ``t_s``
    is a whole millisecond after ``last_s``; else just ``[t_s]``."""
    if last_s is not None and t_s > last_s:
        t_ms, d_ms = round(t_s * 1000.0), round((t_s - last_s) * 1000.0)
        if d_ms > 0 and t_ms / 1000 == t_s:
            return [(t_ms + j * d_ms) / 1000 for j in range(n)]
    return [t_s]

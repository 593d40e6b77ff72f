"""Truth-side thermosphere: NRLMSIS 2.x through :mod:`pymsis`, driven by the vendored space weather.

The filter never sees this model (docs/design.md: truth NRLMSIS, filter Harris–Priester).

**Space weather.** ``hil/data/atmosphere/SW-All_1957-2016_from_GMAT.csv`` (CelesTrak SW-All layout,
observed 1957-10-01 … 2016-09-20) is parsed here by :meth:`SpaceWeather.load` and the indices are
passed *explicitly* to ``pymsis.calculate`` (``f107s``, ``f107as``, ``aps``), so pymsis never looks
for its own file and never tries to download one.  The indices follow pymsis' (and MSIS') own
definitions exactly:

* ``f107``  — observed F10.7 of the *previous* day (solar flux units, at the Earth–Sun distance);
  values ≤ 0 or > 400 (radio bursts) are replaced by the 81-day mean, as pymsis does;
* ``f107a`` — observed F10.7, 81-day mean centred on the day (``F10.7_OBS_CENTER81``);
* ``aps`` (7) — daily Ap; the 3-hour ap of the current interval and 3, 6, 9 h before; the means of
  the eight 3-hour values 12–33 h and 36–57 h before (used only in storm-time mode,
  ``geomagnetic_activity=-1``; the default is daily-Ap mode).

Indices are step functions of time (daily, 3-hourly), as in pymsis without ``interpolate_indices``.

**Reference values** (tests/test_atmosphere.py; the values of PROVENANCE.md, whose location and time
were found to be the equator at 0° longitude, 400 km geodetic, MSIS 2.1):
1980-02-02T12:00Z → 9.10e-12 kg/m³ (F10.7 of 1980-02-01 = 218.9); 2000-01-01T00:00Z → 3.30e-12.

**Cost** (measured here, one point per call, time and position changing every call as in an
integrator): ``pymsis.calculate`` with explicit indices ≈ 26 µs, of which the Fortran itself is
≈ 8 µs (it is cheaper, ≈ 3 µs, when only the position changes); :func:`msis_density_kg_m3` ≈ 65 µs
(index look-up and broadcasting on top).  :class:`MsisPointEvaluator` is the cheap path for the
truth integrator's one-point-per-RHS calls, ≈ 14 µs: indices are looked up from the pre-parsed
arrays (and reused within a 3-hour ap interval) and the compiled ``pymsiscalc`` is called directly
(falling back to ``pymsis.calculate`` if that private entry point is ever missing).  For many points
at once, :func:`msis_density_kg_m3` costs ≈ 8 µs per point.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from hil.errors import DataError

__all__ = ["MsisPointEvaluator", "SpaceWeather", "msis_density_kg_m3"]

FloatArray = npt.NDArray[np.float64]

#: Default NRLMSIS version passed to pymsis.
DEFAULT_MSIS_VERSION = 2.1

# CelesTrak SW-All columns used (0-based): DATE, AP1..AP8, AP_AVG, F10.7_OBS, F10.7_OBS_CENTER81
_COL_DATE, _COL_AP1, _COL_AP_AVG, _COL_F107_OBS, _COL_F107_C81 = 0, 12, 20, 24, 27
_RADIO_BURST_SFU = 400.0
_MINUTE = np.timedelta64(1, "m")
_MILLISECOND = np.timedelta64(1, "ms")


@dataclass(frozen=True)
class SpaceWeather:
    """Observed daily F10.7 and Ap/ap tables, and the derived MSIS input arrays.

    Attributes:
        first_day: date of row 0 (``datetime64[D]``).
        f107_prev: (D,) F10.7 of the previous day (NaN on day 0), sfu.
        f107a: (D,) 81-day centred mean of the observed F10.7, sfu.
        ap_inputs: (8·D, 7) the MSIS ``aps`` vector for every 3-hour interval (NaN where the history
            needed is before the table).
    """

    first_day: np.datetime64
    f107_prev: FloatArray
    f107a: FloatArray
    ap_inputs: FloatArray

    @property
    def n_days(self) -> int:
        return int(self.f107a.shape[0])

    @staticmethod
    @lru_cache(maxsize=2)
    def load(path: str | None = None) -> SpaceWeather:
        """Parse the vendored SW-All CSV (or another in the same layout); cached by path (read-only)."""
        if path is None:
            from hil.data import data_path

            p = data_path("atmosphere", "SW-All_1957-2016_from_GMAT.csv")
        else:
            p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise DataError(f"cannot read space-weather file {p}: {exc}") from exc
        lines = text.splitlines()
        header = lines[0].split(",") if lines else []
        expect = {_COL_DATE: "DATE", _COL_AP1: "AP1", _COL_AP_AVG: "AP_AVG", _COL_F107_OBS: "F10.7_OBS",
                  _COL_F107_C81: "F10.7_OBS_CENTER81"}
        for col, name in expect.items():
            if len(header) <= col or header[col].strip() != name:
                raise DataError(f"{p}: column {col} should be {name} (CelesTrak SW-All layout)")
        rows = [ln.split(",") for ln in lines[1:] if ln.strip() and "PRM" not in ln]
        try:
            dates = np.array([r[_COL_DATE] for r in rows], dtype="datetime64[D]")
            ap3 = np.array([r[_COL_AP1:_COL_AP1 + 8] for r in rows], dtype=np.float64)
            ap_day = np.array([r[_COL_AP_AVG] for r in rows], dtype=np.float64)
            f107 = np.array([r[_COL_F107_OBS] for r in rows], dtype=np.float64)
            f107c = np.array([r[_COL_F107_C81] for r in rows], dtype=np.float64)
        except (ValueError, IndexError) as exc:
            raise DataError(f"{p}: malformed or missing value ({exc}); the table must be complete") from exc
        if np.any(np.diff(dates) != np.timedelta64(1, "D")):
            raise DataError(f"{p}: dates must be consecutive days")
        return SpaceWeather.from_daily(dates[0], f107, f107c, ap_day, ap3)

    @classmethod
    def from_daily(cls, first_day: np.datetime64, f107_obs: FloatArray, f107_obs_center81: FloatArray,
                   ap_daily: FloatArray, ap_3h: FloatArray) -> SpaceWeather:
        """Build from daily columns: F10.7 (D,), its centred 81-day mean (D,), Ap (D,), ap (D, 8)."""
        f107 = np.array(f107_obs, dtype=np.float64)
        f107a = np.array(f107_obs_center81, dtype=np.float64)
        bad = (f107 <= 0.0) | (f107 > _RADIO_BURST_SFU)
        f107[bad] = f107a[bad]
        f107_prev = np.full_like(f107, np.nan)
        f107_prev[1:] = f107[:-1]
        ap = np.asarray(ap_3h, dtype=np.float64).reshape(-1).copy()
        ap[ap < 0] = np.nan
        daily = np.asarray(ap_daily, dtype=np.float64).copy()
        daily[daily < 0] = np.nan
        n = ap.shape[0]
        aps = np.full((n, 7), np.nan)
        aps[:, 0] = np.repeat(daily, 8)
        aps[:, 1] = ap
        aps[1:, 2] = ap[:-1]
        aps[2:, 3] = ap[:-2]
        aps[3:, 4] = ap[:-3]
        # mean of the 8 three-hour values 12–33 h before (intervals k-11 … k-4), and 36–57 h (k-19 … k-12)
        csum = np.concatenate(([0.0], np.cumsum(ap)))
        k = np.arange(n)
        ok5 = k >= 11
        aps[ok5, 5] = (csum[k[ok5] - 3] - csum[k[ok5] - 11]) / 8.0
        ok6 = k >= 19
        aps[ok6, 6] = (csum[k[ok6] - 11] - csum[k[ok6] - 19]) / 8.0
        for arr in (f107_prev, f107a, aps):
            arr.setflags(write=False)
        day0 = cast(np.datetime64, np.asarray(first_day, dtype="datetime64[D]")[()])
        return cls(day0, f107_prev, f107a, aps)

    def _offsets(self, t_utc: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ms]"))
        minutes = (t - self.first_day) // _MINUTE
        day = minutes // 1440
        slot = minutes // 180
        if np.any(day < 0) or np.any(day >= self.n_days):
            last = self.first_day + np.timedelta64(self.n_days - 1, "D")
            raise DataError(f"space weather covers {self.first_day} … {last}; got {t.min()} … {t.max()}")
        return day.astype(np.int64), slot.astype(np.int64)

    def indices(self, t_utc: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """MSIS inputs at UTC instants: (f107 (N,), f107a (N,), aps (N, 7)).

        Raises:
            DataError: a time outside the table, or one whose history (previous day, 57 h of ap)
                is not in it.
        """
        day, slot = self._offsets(t_utc)
        f107 = self.f107_prev[day]
        f107a = self.f107a[day]
        aps = self.ap_inputs[slot]
        if not (np.all(np.isfinite(f107)) and np.all(np.isfinite(f107a)) and np.all(np.isfinite(aps))):
            raise DataError("space-weather history missing for the requested times (needs the previous "
                            "day's F10.7 and 57 h of ap)")
        return f107, f107a, aps


def msis_density_kg_m3(t_utc: npt.ArrayLike, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike,
                       alt_km: npt.ArrayLike, space_weather: SpaceWeather | None = None,
                       version: float = DEFAULT_MSIS_VERSION, **options: Any) -> FloatArray:
    """NRLMSIS total mass density along a trajectory (fly-through: one value per point), kg/m³.

    Args:
        t_utc: UTC instants, ``datetime64`` (any unit), scalar or (N,).
        lat_deg: geodetic latitude(s), WGS-84, degrees, scalar or (N,).
        lon_deg: longitude(s), degrees, scalar or (N,).
        alt_km: geodetic height(s), WGS-84, km, scalar or (N,).
        space_weather: indices; default the vendored table (:meth:`SpaceWeather.load`).
        version: MSIS version for pymsis (0, 2.0, 2.1).
        **options: pymsis switches (e.g. ``geomagnetic_activity=-1`` for storm-time ap).

    Returns:
        (N,) densities (float64 from MSIS' float32), even for scalar inputs broadcast to N = 1.
    """
    from pymsis import msis

    sw = SpaceWeather.load() if space_weather is None else space_weather
    t = np.atleast_1d(np.asarray(t_utc, dtype="datetime64[ms]"))
    lat, lon, alt = (np.atleast_1d(np.asarray(x, dtype=np.float64)) for x in (lat_deg, lon_deg, alt_km))
    n = max(t.shape[0], lat.shape[0], lon.shape[0], alt.shape[0])
    t = np.broadcast_to(t, (n,))
    lat, lon, alt = (np.broadcast_to(x, (n,)) for x in (lat, lon, alt))
    f107, f107a, aps = sw.indices(t)
    out = msis.calculate(t, lon, lat, alt, f107, f107a, aps, version=version, **options)
    return np.asarray(out[..., 0], dtype=np.float64).reshape(n)


class MsisPointEvaluator:
    """Cheap single-point NRLMSIS density for the truth integrator (one call per RHS evaluation).

    Looks the indices up in the pre-parsed :class:`SpaceWeather` arrays and calls the compiled
    ``pymsiscalc`` of pymsis directly with float32 inputs, after initialising its switches once with
    pymsis' own routine — same numbers as :func:`msis_density_kg_m3` (tested), ~4× cheaper.
    Calls are serialised with pymsis' global lock (the Fortran has global state).

    Example::

        ev = MsisPointEvaluator()
        rho = ev.density_kg_m3(np.datetime64("2000-01-01T00:00"), 0.0, 0.0, 400.0)
    """

    def __init__(self, space_weather: SpaceWeather | None = None, version: float = DEFAULT_MSIS_VERSION,
                 **options: Any) -> None:
        from pymsis import msis

        self.space_weather = SpaceWeather.load() if space_weather is None else space_weather
        self._version = version
        self._options = options
        self._msis = msis
        libs = {"0": "msis00f", "2.0": "msis20f", "2.1": "msis21f", "2": "msis21f"}
        self._lib: Any = getattr(msis, libs.get(str(version), ""), None)
        self._opts = msis.create_options(**options)
        self._buf = np.zeros((1, 14), dtype=np.float32, order="F")
        self._lock: threading.Lock = getattr(msis, "_lock", threading.Lock())
        self._day_cache: tuple[int, int] = (-1, -1)

    def density_kg_m3(self, t_utc: np.datetime64, lat_deg: float, lon_deg: float, alt_km: float) -> float:
        """NRLMSIS total mass density at one point (arguments as in :func:`msis_density_kg_m3`)."""
        if self._lib is None or not hasattr(self._lib, "pymsiscalc"):
            return float(msis_density_kg_m3(t_utc, lat_deg, lon_deg, alt_km, self.space_weather,
                                            self._version, **self._options)[0])
        sw = self.space_weather
        ms = int((np.asarray(t_utc, dtype="datetime64[ms]") - sw.first_day) // _MILLISECOND)
        day, slot = ms // 86_400_000, ms // 10_800_000
        b = self._buf
        if (day, slot) != self._day_cache:
            if day < 0 or day >= sw.n_days:
                raise DataError(f"space weather does not cover {t_utc}")
            vals = np.concatenate(([sw.f107_prev[day], sw.f107a[day]], sw.ap_inputs[slot]))
            if not np.all(np.isfinite(vals)):
                raise DataError(f"space-weather history missing for {t_utc}")
            b[0, 5:] = vals
            date = sw.first_day + np.timedelta64(day, "D")
            b[0, 0] = float((date - date.astype("datetime64[Y]")).astype(np.int64) + 1)  # day of year
            self._day_cache = (day, slot)
        b[0, 1] = float((ms - day * 86_400_000) // 1000)  # whole UT seconds of day, as pymsis does
        b[0, 2] = lon_deg
        b[0, 3] = lat_deg
        b[0, 4] = alt_km
        with self._lock:
            if self._lib._last_used_options != self._opts:
                self._lib.pyinitswitch(self._opts, parmpath=self._msis._MSIS_PARAMETER_PATH)
                self._lib._last_used_options = self._opts
            out = self._lib.pymsiscalc(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4], b[:, 5], b[:, 6],
                                       b[:, 7:])
        return float(out[0, 0])

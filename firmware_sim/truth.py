"""The truth orbit of a scenario: the truth column of docs/design.md, integrated with DOP853 at tight
tolerances.

Force model (``[truth]`` of the scenario, :func:`hil.physics.forces.truth_force_model`)::

    r̈ = a_EGM96(70×70) + a_drag(NRLMSIS 2.1, observed F10.7/Ap, B* = C_D A/m)
        + a_sun + a_moon (JPL DE421) + a_SRP(C_R, A/m, conical Earth shadow)

in J2000 (EME2000), with J2000 → ITRF by IAU-1976/1980 precession–nutation, GAST and polar motion
under the **IERS** Earth-orientation series (:class:`hil.physics.time.IERSEOP`, offline from
``astropy-iers-data``): the truth uses the real EOP, whatever the filter assumes (``filter.eop``).

Initial state: the scenario's osculating Keplerian elements (``[orbit]``, J2000, at the epoch)
turned into Cartesian coordinates with the gravity model's own GM (EGM96: 3.986004415e14 m³/s²)
by :func:`hil.physics.orbits.kepler_to_cartesian`.

Sample times: ``t_k = k · sample_interval_s`` for k = 0 … ⌊duration / interval⌋ (both ends
included), SI seconds on TT after the epoch.  A 48 h arc at 12 s is 14 401 samples.

Speed: the right-hand side needs the Earth orientation and the Sun/Moon at every stage time.
Evaluating :class:`hil.physics.forces.Environment` for one instant costs ~0.3 ms (ERFA calls on
scalars), more than the 70×70 gravity itself, so :class:`GridEnvironment` evaluates the same
functions *once, vectorised, on a grid* (default 60 s) and interpolates:

* N·P (precession–nutation) and W (polar motion) linearly, element by element — over 60 s they
  change by ~1e-9 rad, the curvature error is < 1e-15 rad;
* GAST linearly in the unwrapped angle — its second derivative (nutation in RA) is ~1e-16 rad/s²,
  error < 1e-13 rad (< 1 µm at 7000 km);
* the Sun and the Moon with cubic Hermite polynomials on positions and finite-difference slopes
  (error < 1 m at 1 AU and 384 000 km: a relative 1e-11 in the third-body force);
* the UTC instant (for NRLMSIS) linearly in POSIX time.

The matrix is then rebuilt as ``W · R3(GAST) · N·P``, exactly as :mod:`hil.physics.frames` does
(tests/test_truth.py checks it against ``Environment.at`` to 1e-12).

Measured here (2 shared cores): about 0.2 ms per right-hand side; see recordings/README.md for
the 48 h wall time.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.physics.forces import Environment, EnvState, ForceModel, acceleration_j2000_m_s2, truth_force_model
from hil.physics.frames import (
    gast_rad,
    j2000_to_itrf_matrix,
    polar_motion_matrix,
    precession_nutation_matrix,
)
from hil.physics.integrators import dop853_propagate
from hil.physics.msis import MsisPointEvaluator
from hil.physics.orbits import kepler_to_cartesian
from hil.physics.time import IERSEOP, Time, Timescale
from hil.scenario import Scenario

__all__ = [
    "TruthArc",
    "GridEnvironment",
    "ProgressPrinter",
    "truth_timescale",
    "truth_models",
    "initial_state_j2000",
    "sample_times_s",
    "propagate_truth",
    "propagate_truth_cached",
    "truth_key",
    "TRUTH_ATOL_M",
    "ENV_GRID_STEP_S",
]

FloatArray = NDArray[np.float64]

#: Absolute tolerance of the truth integrator on positions (m) and velocities (m/s).
TRUTH_ATOL_M = 1e-6
#: Grid step of :class:`GridEnvironment`, s.
ENV_GRID_STEP_S = 60.0
_TWO_PI = 2.0 * math.pi

_EOP_CACHE: dict[str, IERSEOP] = {}


def truth_timescale() -> Timescale:
    """The truth's time context: IERS EOP 20 C04 (+ Bulletin A), leap seconds from ERFA.

    The parsed table is cached per process (read-only data, keyed by its source name).
    """
    eop = _EOP_CACHE.get("astropy-iers-data")
    if eop is None:
        eop = IERSEOP.from_astropy_iers_data()
        _EOP_CACHE["astropy-iers-data"] = eop
    return Timescale(eop)


def truth_models(scenario: Scenario) -> ForceModel:
    """The truth force model of ``scenario`` (``[truth]`` + ``[spacecraft]``)."""
    tr, sc = scenario.truth, scenario.spacecraft
    return truth_force_model(
        cd=sc.cd, area_to_mass_m2_kg=sc.area_to_mass_m2_kg, cr=sc.cr, gravity=tr.gravity_model,
        degree=tr.gravity_degree, atmosphere=tr.atmosphere.lower(), third_body=tr.third_body.lower(),
        srp="shadow" if tr.srp == "shadow" else "none",
    )


def initial_state_j2000(scenario: Scenario, gm_m3_s2: float) -> tuple[FloatArray, FloatArray]:
    """``(r_m (3,), v_m_s (3,))`` in J2000 from the scenario's osculating elements and ``gm_m3_s2``."""
    o = scenario.orbit
    return kepler_to_cartesian(o.semi_major_axis_m, o.eccentricity_value, math.radians(o.inclination_deg),
                               math.radians(o.raan_deg), math.radians(o.arg_perigee_deg),
                               math.radians(o.true_anomaly_deg), gm_m3_s2)


def sample_times_s(duration_s: float, interval_s: float) -> FloatArray:
    """``k · interval_s`` for k = 0 … ⌊duration_s / interval_s⌋ (both ends included), s."""
    n = int(math.floor(duration_s / interval_s + 1e-9))
    return np.arange(n + 1, dtype=np.float64) * interval_s


# --------------------------------------------------------------------------------------------------
# environment on a grid
# --------------------------------------------------------------------------------------------------


def _rotation_z(angle_rad: float) -> FloatArray:
    """R3(θ) = [[c, s, 0], [−s, c, 0], [0, 0, 1]] (axes rotated by θ about z)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class GridEnvironment:
    """The truth's :class:`Environment` sampled once on a time grid and interpolated (module docstring).

    Covers ``[t0_s − step, t1_s + step]`` (the integrator may probe slightly outside the arc).
    :meth:`at` returns an :class:`EnvState` for one instant, the input of
    :func:`hil.physics.forces.acceleration_j2000_m_s2`.
    """

    env: Environment
    t0_s: float
    t1_s: float
    step_s: float = ENV_GRID_STEP_S
    _grid: dict[str, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        n = int(math.ceil((self.t1_s - self.t0_s) / self.step_s)) + 3
        t = self.t0_s - self.step_s + self.step_s * np.arange(n, dtype=np.float64)
        st = self.env.at(t)  # Sun, Moon and UTC, vectorised over the grid
        time = self.env.epoch.plus_seconds(t)
        gast = np.unwrap(np.asarray(gast_rad(time)))
        unix = np.asarray(time.unix_utc, dtype=np.float64)
        dt = self.step_s
        sun, moon = st.sun_j2000_m, st.moon_j2000_m
        self._grid = {
            "t": t, "np": precession_nutation_matrix(time), "w": polar_motion_matrix(time), "gast": gast,
            "sun": sun, "moon": moon,
            "dsun": np.gradient(sun, dt, axis=0), "dmoon": np.gradient(moon, dt, axis=0),
            "unix": unix,
        }

    def at(self, t_s: float) -> EnvState:
        """Geometry at one instant ``t_s`` (s after the epoch, TT), interpolated."""
        g = self._grid
        t = g["t"]
        x = (t_s - t[0]) / self.step_s
        k = min(max(int(math.floor(x)), 0), t.shape[0] - 2)
        u = x - k
        np_ = g["np"][k] + u * (g["np"][k + 1] - g["np"][k])
        w = g["w"][k] + u * (g["w"][k + 1] - g["w"][k])
        gast = g["gast"][k] + u * (g["gast"][k + 1] - g["gast"][k])
        m = w @ _rotation_z(gast) @ np_
        # cubic Hermite basis on [k, k+1]
        u2, u3 = u * u, u * u * u
        h00, h10, h01, h11 = 2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u, -2 * u3 + 3 * u2, u3 - u2
        h = self.step_s
        sun = h00 * g["sun"][k] + h10 * h * g["dsun"][k] + h01 * g["sun"][k + 1] + h11 * h * g["dsun"][k + 1]
        moon = (h00 * g["moon"][k] + h10 * h * g["dmoon"][k] + h01 * g["moon"][k + 1]
                + h11 * h * g["dmoon"][k + 1])
        unix = g["unix"][k] + u * (g["unix"][k + 1] - g["unix"][k])
        utc = np.datetime64("1970-01-01T00:00:00", "ms") + np.timedelta64(int(round(unix * 1e3)), "ms")
        return EnvState(np.asarray(t_s, dtype=np.float64), m, sun, moon, np.asarray(utc))


# --------------------------------------------------------------------------------------------------
# progress
# --------------------------------------------------------------------------------------------------


class ProgressPrinter:
    """Percentage / ETA lines on a stream (stderr), at most one per ``interval_s`` of wall time.

    Call it with the integrator's current time; it prints e.g.
    ``truth: 37.5% (18.0 of 48.0 h), 41 s elapsed, ETA 68 s``.
    """

    def __init__(self, total_s: float, label: str = "truth", stream: TextIO | None = None,
                 interval_s: float = 2.0) -> None:
        self.total_s = total_s
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.t_start = _time.perf_counter()
        self._next = self.t_start + interval_s
        self._done_s = 0.0

    def __call__(self, t_s: float) -> None:
        self._done_s = max(self._done_s, t_s)
        now = _time.perf_counter()
        if now < self._next:
            return
        self._next = now + self.interval_s
        frac = min(1.0, self._done_s / self.total_s) if self.total_s > 0 else 1.0
        el = now - self.t_start
        eta = el * (1.0 - frac) / frac if frac > 0 else float("nan")
        self.stream.write(f"{self.label}: {100 * frac:5.1f}% ({self._done_s / 3600:.1f} of "
                          f"{self.total_s / 3600:.1f} h), {el:.0f} s elapsed, ETA {eta:.0f} s\n")
        self.stream.flush()

    def finish(self) -> float:
        """Print the final line; returns the wall time, s."""
        el = _time.perf_counter() - self.t_start
        self.stream.write(f"{self.label}: 100.0% ({self.total_s / 3600:.1f} h) in {el:.1f} s\n")
        self.stream.flush()
        return el


# --------------------------------------------------------------------------------------------------
# propagation
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TruthArc:
    """The truth orbit at the sample times.

    Attributes:
        epoch: scenario epoch on the truth timescale (IERS EOP).
        t_s: (N,) seconds after the epoch (TT, SI).
        r_j2000_m, v_j2000_m_s: (N, 3) position (m) and velocity (m/s), J2000.
        force_model: the truth's :class:`ForceModel`.
        n_rhs: number of right-hand-side evaluations of the integration.
        wall_time_s: wall time of the integration, s.
    """

    epoch: Time
    t_s: FloatArray
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray
    force_model: ForceModel
    n_rhs: int = 0
    wall_time_s: float = 0.0

    @property
    def times(self) -> Time:
        """(N,) :class:`Time` of the samples (truth timescale)."""
        return self.epoch.plus_seconds(self.t_s)

    def m_j2000_to_itrf(self) -> FloatArray:
        """(N, 3, 3) J2000 → ITRF rotations at the sample times (IERS EOP)."""
        return np.asarray(j2000_to_itrf_matrix(self.times))

    def r_itrf_m(self) -> FloatArray:
        """(N, 3) ITRF positions, m."""
        return np.asarray(np.einsum("kij,kj->ki", self.m_j2000_to_itrf(), self.r_j2000_m))

    @property
    def orbital_period_s(self) -> float:
        """Two-body period of the initial state, s (with the gravity model's GM)."""
        gm = self.force_model.gravity.gm_m3_s2
        r = float(np.linalg.norm(self.r_j2000_m[0]))
        v2 = float(np.dot(self.v_j2000_m_s[0], self.v_j2000_m_s[0]))
        a = 1.0 / (2.0 / r - v2 / gm)
        return _TWO_PI * math.sqrt(a**3 / gm)


Rhs = Callable[[float, FloatArray], FloatArray]


def make_rhs(model: ForceModel, genv: GridEnvironment, msis: MsisPointEvaluator | None,
             on_time: Callable[[float], None] | None = None) -> tuple[Rhs, list[int]]:
    """ẋ = [v, a(t, r, v)] for one state x = [r m, v m/s] (6,); returns (f, call counter)."""
    calls = [0]

    def f(t_s: float, x: FloatArray) -> FloatArray:
        calls[0] += 1
        if on_time is not None:
            on_time(t_s)
        a = acceleration_j2000_m_s2(model, genv.at(t_s), x[:3], x[3:], msis=msis)
        return np.concatenate([x[3:], a])

    return f, calls


def propagate_truth(scenario: Scenario, t_eval_s: ArrayLike | None = None, *, quiet: bool = True,
                    stream: TextIO | None = None, model: ForceModel | None = None,
                    x0: ArrayLike | None = None) -> TruthArc:
    """Integrate the truth orbit of ``scenario`` with DOP853 (rtol = ``truth.rtol``, atol 1 µm).

    Args:
        scenario: the scenario (``[orbit]``, ``[spacecraft]``, ``[truth]``, epoch).
        t_eval_s: (K,) output times, s after the epoch; default :func:`sample_times_s` of the scenario.
        quiet: no progress lines when True (the default for library use; the CLI passes False).
        stream: where progress goes (default stderr).
        model: override the force model (tests: gravity only).
        x0: override the initial state [r m, v m/s] (6,) in J2000.

    Returns:
        :class:`TruthArc` at ``t_eval_s``.
    """
    ts = truth_timescale()
    epoch = ts.from_iso(scenario.epoch_utc)
    fm = truth_models(scenario) if model is None else model
    t_eval = (sample_times_s(scenario.duration_s, scenario.sample_interval_s) if t_eval_s is None
              else np.asarray(t_eval_s, dtype=np.float64))
    if x0 is None:
        r0, v0 = initial_state_j2000(scenario, fm.gravity.gm_m3_s2)
        y0 = np.concatenate([r0, v0])
    else:
        y0 = np.asarray(x0, dtype=np.float64).reshape(6)
    t_end = float(t_eval.max())
    env = Environment(epoch, third_body="de421" if fm.third_body == "de421" else "analytic")
    genv = GridEnvironment(env, 0.0, t_end)
    msis = MsisPointEvaluator() if fm.drag == "nrlmsis" else None
    printer = None if quiet else ProgressPrinter(t_end, stream=stream)
    f, calls = make_rhs(fm, genv, msis, printer)
    t0 = _time.perf_counter()
    y = dop853_propagate(f, 0.0, y0, t_eval, rtol=scenario.truth.rtol, atol=TRUTH_ATOL_M)
    wall = _time.perf_counter() - t0
    if printer is not None:
        printer.finish()
    return TruthArc(epoch, t_eval, np.ascontiguousarray(y[:, :3]), np.ascontiguousarray(y[:, 3:]), fm,
                    calls[0], wall)


# --------------------------------------------------------------------------------------------------
# a directory of propagated arcs
# --------------------------------------------------------------------------------------------------


def truth_key(scenario: Scenario) -> str:
    """What the truth orbit depends on, hashed (16 hex digits): the scenario without its name, sensor
    and filter sections (the epoch, arc, cadence, orbit, spacecraft and ``[truth]``).  Scenarios that
    differ only in the sensor (its noise, bias, seed) have the same truth orbit."""
    d = scenario.to_dict()
    for k in ("name", "sensor", "filter"):
        d.pop(k, None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def propagate_truth_cached(scenario: Scenario, cache_dir: str | Path, *, quiet: bool = True,
                           stream: TextIO | None = None) -> tuple[TruthArc, bool]:
    """:func:`propagate_truth` of ``scenario`` at its sample times, kept in ``cache_dir`` under
    :func:`truth_key`: ``(arc, from_cache)``.

    A hit returns the stored float64 arrays, so a recording made from it is the one the integration
    would give, bit for bit.  The directory belongs to one campaign of one version of the code (the
    key does not hold the code's version): its owner removes it.  A file is written under a temporary
    name and renamed, so concurrent generators never read a partial one."""
    d = Path(cache_dir)
    path = d / f"truth-{truth_key(scenario)}.npz"
    if path.is_file():
        with np.load(path) as z:
            t_s, r, v = z["t_s"], z["r_j2000_m"], z["v_j2000_m_s"]
            n_rhs, wall = int(z["n_rhs"]), float(z["wall_time_s"])
        epoch = truth_timescale().from_iso(scenario.epoch_utc)
        return TruthArc(epoch, t_s, r, v, truth_models(scenario), n_rhs, wall), True
    arc = propagate_truth(scenario, quiet=quiet, stream=stream)
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{path.stem}.{os.getpid()}.npz"
    np.savez(tmp, t_s=arc.t_s, r_j2000_m=arc.r_j2000_m, v_j2000_m_s=arc.v_j2000_m_s,
             n_rhs=np.int64(arc.n_rhs), wall_time_s=np.float64(arc.wall_time_s))
    os.replace(tmp, path)
    return arc, False

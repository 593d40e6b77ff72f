"""Ordinary-differential-equation integrators for orbit propagation.

Two tools, for two jobs:

* :func:`rk4_step` / :func:`rk4_propagate` — the classical fixed-step fourth-order Runge–Kutta method,
  vectorised over states, so a filter moves all its sigma points (or an EKF its state plus STM) through
  one force evaluation per stage.  With ẋ = f(t, x):

      k1 = f(t, x),  k2 = f(t + h/2, x + h k1/2),  k3 = f(t + h/2, x + h k2/2),  k4 = f(t + h, x + h k3),
      x(t + h) ≈ x + h (k1 + 2 k2 + 2 k3 + k4) / 6,

  local error O(h⁵), global error O(h⁴) (halving h divides the error by ≈ 16).
* :func:`dop853_propagate` — the adaptive 8(5,3) Dormand–Prince pair of Hairer, Nørsett & Wanner
  (scipy's ``solve_ivp(method="DOP853")``) for one state: the accurate reference (truth orbits, tests).

Reference: E. Hairer, S. P. Nørsett, G. Wanner, *Solving Ordinary Differential Equations I*, 2nd ed.,
Springer 1993, §II.1 (RK4) and §II.10 (DOP853); Montenbruck & Gill, *Satellite Orbits*, §4.1.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from hil.errors import EstimationError

__all__ = ["STEP_COUNT_TOLERANCE", "rk4_step", "rk4_propagate", "dop853_propagate"]

#: A span longer than n steps by less than this fraction of a step is integrated in n steps: 1e-6 of a
#: 6 s step is 6 µs, far above the rounding of a difference of two times since the epoch (~1e-11 s
#: at 2 days, where 1e-12 of a step is 6e-12 s and the count would flip with the rounding) and far below
#: the millisecond time tags.
STEP_COUNT_TOLERANCE = 1e-6

#: f(t_s, x) → ẋ; x is (n,) or (N, n) and ẋ has the same shape.
Dynamics = Callable[[float, NDArray[np.float64]], NDArray[np.float64]]


def rk4_step(f: Dynamics, t_s: float, x: NDArray[np.float64], h_s: float) -> NDArray[np.float64]:
    """One classical RK4 step of length ``h_s`` from time ``t_s`` (s).

    Args:
        f: dynamics f(t_s, x) → ẋ, evaluated on the whole batch at once (x (N, n) → (N, n)).
        t_s: time at the start of the step, s (any consistent origin).
        x: (n,) one state or (N, n) N states (e.g. sigma points); it is not modified.
        h_s: step, s (negative integrates backwards).

    Returns:
        x(t_s + h_s), same shape as ``x``.
    """
    x = np.asarray(x, dtype=np.float64)
    half = 0.5 * h_s
    k1 = f(t_s, x)
    k2 = f(t_s + half, x + half * k1)
    k3 = f(t_s + half, x + half * k2)
    k4 = f(t_s + h_s, x + h_s * k3)
    return np.asarray(x + (h_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4))


def rk4_propagate(f: Dynamics, t0_s: float, x0: NDArray[np.float64], t1_s: float,
                  max_step_s: float) -> NDArray[np.float64]:
    """Propagate from t0_s to t1_s with RK4 in ceil(|t1 − t0| / max_step_s) equal sub-steps (a span within
    :data:`STEP_COUNT_TOLERANCE` of a step of a whole number of steps takes that number).

    Args:
        f, x0: as in :func:`rk4_step` ((n,) or (N, n)).
        t0_s, t1_s: start and end time, s (t1 < t0 integrates backwards; t1 = t0 returns a copy).
        max_step_s: largest allowed sub-step, s (> 0).

    Returns:
        x(t1_s), same shape as ``x0``.

    Raises:
        ValueError: ``max_step_s`` not positive and finite.
    """
    if not (max_step_s > 0.0 and math.isfinite(max_step_s)):
        raise ValueError(f"max_step_s must be positive and finite, got {max_step_s}")
    x = np.array(x0, dtype=np.float64)
    span = t1_s - t0_s
    n_steps = math.ceil(abs(span) / max_step_s - STEP_COUNT_TOLERANCE) if span != 0.0 else 0
    if n_steps == 0:
        return x
    h = span / n_steps
    for k in range(n_steps):
        x = rk4_step(f, t0_s + k * h, x, h)
    return x


def dop853_propagate(f: Callable[[float, NDArray[np.float64]], NDArray[np.float64]], t0_s: float,
                     x0: NDArray[np.float64], t_eval_s: NDArray[np.float64], rtol: float = 1e-12,
                     atol: float | NDArray[np.float64] = 1e-6) -> NDArray[np.float64]:
    """Propagate one state with the adaptive DOP853 method and return it at the requested times.

    Args:
        f: dynamics f(t_s, x (n,)) → ẋ (n,).
        t0_s: initial time, s.
        x0: (n,) initial state (e.g. [r m, v m/s]).
        t_eval_s: (K,) output times, s, monotonic in the direction of integration (may include t0_s).
        rtol: relative tolerance.
        atol: absolute tolerance in the units of the state (scalar, or (n,) per component: 1e-6 means
            µm for positions and µm/s for velocities).

    Returns:
        (K, n) states at ``t_eval_s``.

    Raises:
        EstimationError: the solver failed (step size underflow, non-finite derivative, ...): the
            propagation cannot go on, which for a filter's prediction or a truth arc is the same kind of
            failure as a covariance that cannot be repaired.  The message carries scipy's reason.
        ValueError: bad arguments (x0 not 1-D, t_eval not monotonic).
    """
    y0 = np.asarray(x0, dtype=np.float64)
    t_eval = np.atleast_1d(np.asarray(t_eval_s, dtype=np.float64))
    if y0.ndim != 1:
        raise ValueError(f"x0 must be one state of shape (n,), got {y0.shape}")
    if t_eval.ndim != 1 or t_eval.size == 0:
        raise ValueError("t_eval_s must be a non-empty 1-D array of times")
    t_end = float(t_eval[np.argmax(np.abs(t_eval - t0_s))])
    if t_end == t0_s:
        return np.repeat(y0[None, :], t_eval.size, axis=0)
    direction = np.sign(t_end - t0_s)
    d = np.diff(t_eval) * direction
    if np.any(d < 0.0) or np.any((t_eval - t0_s) * direction < 0.0):
        raise ValueError("t_eval_s must be monotonic in the direction of integration and not before t0_s")
    sol = solve_ivp(f, (t0_s, t_end), y0, method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol)
    if sol.status != 0 or sol.y.shape[1] != t_eval.size:
        raise EstimationError(f"DOP853 propagation from t={t0_s} s to {t_end} s failed at "
                              f"t={sol.t[-1] if sol.t.size else t0_s} s: {sol.message}")
    y = np.asarray(sol.y.T)
    if not np.all(np.isfinite(y)):
        raise EstimationError(f"DOP853 propagation from t={t0_s} s produced non-finite states; check the "
                              "force model (e.g. a trajectory through the Earth's centre)")
    return y

"""The output-side error of a state against the truth (:func:`hil.io.truth.state_error`).

The NEES are solved by Gaussian elimination with partial pivoting in a compiled kernel
(:func:`hil.estimation.consistency.state_error_terms`). Two backward-stable solves of the same system
differ by at most about κ(P) ε relative, so the values are held to ``np.linalg.solve``'s within
64 κ ε, also for covariances as ill-conditioned as a filter's (positions in m, velocities in m/s,
strongly correlated); NaN for a singular one.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from hil.io.truth import TruthTable, state_error
from hil.physics.orbits import rsw_matrix
from hil.pipeline import StateRecord

REC = Path(__file__).resolve().parents[1] / "recordings" / "magsat-1980-02-02"


def _state(t: float, r: np.ndarray, v: np.ndarray, P: np.ndarray) -> StateRecord:
    n = P.shape[0]
    x = np.concatenate([r, v, np.zeros(max(n - 6, 0))])[:max(n, 6)]
    p_vv = P[3:6, 3:6] if n >= 6 else np.zeros((3, 3))
    return StateRecord(t, 0.0, "1980-02-02T00:00:00Z", 0, x, P, tuple(f"s{i}" for i in range(n)), r, v, None,
                       np.zeros(0), P[:3, :3], p_vv, math.sqrt(float(np.trace(P[:3, :3]))), False, 1, 0)


def _covariance(rng: np.random.Generator, n: int) -> np.ndarray:
    """SPD, scaled as a filter's: km-level positions, m/s-level velocities, correlated (r, v)."""
    scale = np.concatenate([[800.0, 2000.0, 500.0], [2.0, 0.8, 0.5], np.full(n - 6, 0.1)])
    a = rng.normal(size=(n, n))
    a[3:6, :3] += 4.0 * a[:3, :3]  # along-track position and velocity errors go together
    P = (a @ a.T) * np.outer(scale, scale) / n
    return np.asarray(P + np.eye(n) * 1e-6)


@pytest.mark.parametrize("n", [6, 9, 33])
def test_state_error_matches_the_reference_formulas(n: int) -> None:
    table = TruthTable.from_csv(REC / "truth.csv")
    rng = np.random.default_rng(11 + n)
    for k in range(0, len(table), 997):
        r_t, v_t = table.r_j2000_m[k], table.v_j2000_m_s[k]
        P = _covariance(rng, n)
        r = r_t + rng.normal(size=3) * 1500.0
        v = v_t + rng.normal(size=3) * 1.5
        e = state_error(_state(float(table.t_ms[k]) / 1000.0, r, v, P), r_t, v_t)
        dr, dv = r - r_t, v - v_t
        d6 = np.concatenate([dr, dv])
        for got, A, d in ((e.nees_pos, P[:3, :3], dr), (e.nees, P[:6, :6], d6)):
            tol = 64.0 * np.linalg.cond(A) * np.finfo(float).eps
            assert got == pytest.approx(float(d @ np.linalg.solve(A, d)), rel=tol)
        M = rsw_matrix(r_t, v_t)
        np.testing.assert_allclose(e.rsw_km, M @ dr / 1000.0, rtol=0, atol=1e-15 * np.linalg.norm(r_t))
        s3 = 3.0 * np.sqrt(np.diag(M @ P[:3, :3] @ M.T)) / 1000.0
        np.testing.assert_allclose(e.sigma3_rsw_km, s3, rtol=1e-13)
        assert e.rss_km == pytest.approx(np.linalg.norm(dr) / 1000.0, rel=1e-15)
        assert e.vel_rss_m_s == pytest.approx(np.linalg.norm(dv), rel=1e-15)


def test_singular_covariance_gives_nan_without_a_warning() -> None:
    table = TruthTable.from_csv(REC / "truth.csv")
    r_t, v_t = table.r_j2000_m[0], table.v_j2000_m_s[0]
    P = np.zeros((7, 7))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        e = state_error(_state(0.0, r_t + 10.0, v_t, P), r_t, v_t)
    assert math.isnan(e.nees_pos) and math.isnan(e.nees)
    small = state_error(_state(0.0, r_t + 10.0, v_t, np.eye(3) * 4.0), r_t, v_t)
    assert small.nees_pos == pytest.approx(3 * 100.0 / 4.0) and math.isnan(small.nees)

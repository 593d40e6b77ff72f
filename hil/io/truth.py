"""The truth as a *file* (``truth.csv``) and the output-side comparison estimate − truth.

The filter never sees the truth (docs/design.md, layer rule 2): :class:`TruthSink` listens to the pipeline's
state records and emits ``/truth/state`` and ``/estimate/error`` records to the sinks it wraps.
Nothing here imports ``firmware_sim``; ``truth.csv`` is read as the file docs/guide/can.md defines::

    time_utc,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s
    2000-01-01T12:00:00.000Z,6978137.0000,0.0000,0.0000,0.0000000,1085.1634000,7477.6770000

(J2000 position in m, velocity in m/s, one row per sample; the one reader and writer of the format
are :mod:`hil.truth_csv`, shared with ``firmware_sim``).

Lookup: the truth is on the sample grid, so a time tag normally matches a row exactly (by integer
milliseconds); otherwise the state is the cubic Hermite interpolant of the two bracketing rows,
using positions and velocities (for h = t₁ − t₀, s = (t − t₀)/h)::

    r(s) = h00 r₀ + h10 h v₀ + h01 r₁ + h11 h v₁,   v(s) = (h00' r₀ + h10' h v₀ + h01' r₁ + h11' h v₁)/h
    h00 = 2s³ − 3s² + 1, h10 = s³ − 2s² + s, h01 = −2s³ + 3s², h11 = s³ − s²

whose position error for an orbit is ≈ h⁴ |r⁽⁴⁾| / 384 ≈ 0.3 m at h = 60 s in LEO (n⁴ r h⁴/384 with
n ≈ 1.1e-3 s⁻¹).  Times outside the file (beyond half a step) have no truth.  Times are POSIX:
an interval that holds a leap second is off by 1 s (none of the shipped arcs crosses one).

Error (:func:`state_error`): δr = r̂ − r, rss = |δr|; the RSW components (radial, along-track,
cross-track) in the truth's frame, ``M = rsw_matrix(r, v)``, δr_RSW = M δr; the 3σ bounds
3 √diag(M P_rr Mᵀ); NEES_pos = δrᵀ P_rr⁻¹ δr (χ²₃ for a consistent filter), NEES over (r, v) with
the 6×6 block (χ²₆), by the compiled :func:`hil.estimation.consistency.state_error_terms`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import DataError
from hil.estimation.consistency import N_TERMS, state_error_terms
from hil.pipeline import ErrorRecord, Sink, StateRecord, TruthRecord
from hil.truth_csv import is_leap_second, parse_time_unix_ms, read_truth_csv

FloatArray = NDArray[np.float64]

__all__ = ["TruthTable", "TruthSink", "hermite_state", "state_error"]



def hermite_state(t: float, t0: float, r0: FloatArray, v0: FloatArray, t1: float, r1: FloatArray,
                  v1: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Cubic Hermite position and velocity at ``t`` between two states (module docstring); (3,) each."""
    h = t1 - t0
    s = (t - t0) / h
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
    r = h00 * r0 + h10 * h * v0 + h01 * r1 + h11 * h * v1
    v = (d00 * r0 + d10 * h * v0 + d01 * r1 + d11 * h * v1) / h
    return r, v


@dataclass(frozen=True)
class TruthTable:
    """The truth orbit: ``t_ms`` (N,) POSIX ms, ``r_j2000_m`` (N, 3) m, ``v_j2000_m_s`` (N, 3) m/s, J2000."""

    t_ms: NDArray[np.int64]
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray
    _index: dict[int, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.t_ms.ndim != 1 or self.r_j2000_m.shape != (self.t_ms.size, 3) \
                or self.v_j2000_m_s.shape != (self.t_ms.size, 3):
            raise DataError("truth table: shapes of times, positions and velocities disagree")
        if self.t_ms.size and np.any(np.diff(self.t_ms) <= 0):
            raise DataError("truth table: times must increase strictly")
        object.__setattr__(self, "_index", {int(t): i for i, t in enumerate(self.t_ms)})

    @classmethod
    def from_csv(cls, path: str | Path) -> TruthTable:
        """Read ``truth.csv`` (:func:`hil.truth_csv.read_truth_csv`); a malformed file is a
        :class:`~hil.errors.DataError` naming the line.

        Rows inside a leap second (``…T23:59:60…Z``) are skipped: POSIX time, the time tags' scale, has
        no such instant, so no state can be compared with them."""
        rows = read_truth_csv(path)
        keep = [i for i, s in enumerate(rows.time_utc) if not is_leap_second(s)]
        t = [parse_time_unix_ms(rows.time_utc[i]) for i in keep]
        try:
            return cls(np.array(t, dtype=np.int64), np.ascontiguousarray(rows.r_j2000_m[keep]),
                       np.ascontiguousarray(rows.v_j2000_m_s[keep]))
        except DataError as exc:
            raise DataError(f"{Path(path)}: {exc}") from None

    @classmethod
    def from_arrays(cls, t_unix_utc_s: ArrayLike, r_j2000_m: ArrayLike, v_j2000_m_s: ArrayLike) -> TruthTable:
        """From POSIX seconds (rounded to ms) and (N, 3) arrays."""
        t = np.round(np.asarray(t_unix_utc_s, dtype=np.float64) * 1000.0).astype(np.int64).reshape(-1)
        return cls(t, np.asarray(r_j2000_m, dtype=np.float64).reshape(-1, 3).copy(),
                   np.asarray(v_j2000_m_s, dtype=np.float64).reshape(-1, 3).copy())

    def __len__(self) -> int:
        return int(self.t_ms.size)

    def state_at(self, t_unix_utc_s: float) -> tuple[FloatArray, FloatArray, bool] | None:
        """``(r (3,), v (3,), interpolated)`` at a POSIX time, or None outside the table."""
        if not math.isfinite(t_unix_utc_s) or self.t_ms.size == 0:
            return None
        ms = round(t_unix_utc_s * 1000.0)
        i = self._index.get(ms)
        if i is not None:
            return self.r_j2000_m[i], self.v_j2000_m_s[i], False
        tq = t_unix_utc_s * 1000.0
        j = int(np.searchsorted(self.t_ms, tq))
        if j == 0 or j == self.t_ms.size:
            return None
        t0, t1 = float(self.t_ms[j - 1]) / 1000.0, float(self.t_ms[j]) / 1000.0
        r, v = hermite_state(t_unix_utc_s, t0, self.r_j2000_m[j - 1], self.v_j2000_m_s[j - 1], t1,
                             self.r_j2000_m[j], self.v_j2000_m_s[j])
        return r, v, True


def state_error(state: StateRecord, r_true_m: FloatArray, v_true_m_s: FloatArray) -> ErrorRecord:
    """Estimate − truth at one state (module docstring for the equations), in one call of
    :func:`hil.estimation.consistency.state_error_terms`."""
    out = np.empty(N_TERMS)
    f64 = np.float64
    state_error_terms(np.asarray(state.r_j2000_m, dtype=f64), np.asarray(state.v_j2000_m_s, dtype=f64),
                      np.asarray(r_true_m, dtype=f64), np.asarray(v_true_m_s, dtype=f64),
                      np.asarray(state.P, dtype=f64), out)
    rsw_km = out[1:4] / 1000.0
    sig3_km = 3.0 * np.sqrt(np.maximum(out[4:7], 0.0)) / 1000.0
    rss_m, nees_pos, nees, dv_m_s = out[[0, 7, 8, 9]].tolist()
    return ErrorRecord(state.t_unix_utc_s, state.t_s, rss_m / 1000.0, rsw_km, sig3_km, nees_pos, nees, dv_m_s,
                       state.acquisition,
                       getattr(state, "mode", "acquiring" if state.acquisition else "tracking"))


class TruthSink(Sink):
    """Compares every state with the truth and forwards ``on_truth`` / ``on_error`` to ``targets``.

    Put it in the pipeline's sink list *with* the targets (MCAP, Rerun …) it feeds; states without
    a truth row are counted in :attr:`n_missing`.  ``close`` does not close the targets (the pipeline
    closes every sink it holds).
    """

    def __init__(self, table: TruthTable, targets: Iterable[Sink] = ()) -> None:
        self.table = table
        self.targets: list[Sink] = list(targets)
        self.n_compared = 0
        self.n_missing = 0
        self.last_error: ErrorRecord | None = None

    def on_state(self, rec: StateRecord) -> None:
        got = self.table.state_at(rec.t_unix_utc_s)
        if got is None:
            self.n_missing += 1
            return
        r, v, interp = got
        truth = TruthRecord(rec.t_unix_utc_s, rec.t_s, r, v, interp)
        err = state_error(rec, r, v)
        self.n_compared += 1
        self.last_error = err
        for s in self.targets:
            s.on_truth(truth)
            s.on_error(err)


def errors_from_states(states: Sequence[StateRecord], table: TruthTable) -> list[ErrorRecord]:
    """The error records of many states (states without truth skipped)."""
    out = []
    for st in states:
        got = table.state_at(st.t_unix_utc_s)
        if got is not None:
            out.append(state_error(st, got[0], got[1]))
    return out

"""Lock integrity: the filter's mode, a windowed consistency monitor, and the acquisition that re-locks.

Modes (on every state record, :data:`MODES`):

``acquiring``
    From the start until the filter is *consistent*.  With ``acquisition_method = "batch"`` the samples
    are buffered while the UKF runs; once they span ``acquisition_arc_h`` a batch least-squares fit
    (:func:`hil.estimation.batch.batch_fit`) is made from the state at the start of the arc, and, if its
    normalised cost χ²/dof is at most ``acquisition_chi2_max``, the filter is restarted from the fit and
    its covariance (×4, the fit has no process noise), propagated to the present by the filter's own
    prediction.  A fit
    that does not pass waits for more samples (up to twice the arc), then restarts the arc from the
    filter's current state.  Acquisition ends when the mean NIS per degree of freedom over the last
    :attr:`LockMonitor.exit_window` updates is at most :attr:`LockMonitor.exit_nis` *and* the position σ
    has stayed below ``acquisition_exit_sigma_km`` for ``acquisition_exit_updates`` updates — never on a
    small σ alone.
``tracking``
    The monitor watches the innovations.
``lost``
    The state of the sample at which the monitor found the filter inconsistent, or at which the state
    was physically impossible (not finite, below the Earth's surface, beyond 10 Earth radii).  Such a
    state is published with this mode, never as a normal estimate.  The next sample starts
    re-acquisition.
``reacquiring``
    As ``acquiring``, from the last state with its covariance re-inflated to the re-acquisition prior.

The monitor (:class:`LockMonitor`) keeps the NIS per degree of freedom of the last
:attr:`~LockMonitor.window` updates (one orbital period by default), each clipped at
:data:`NIS_CLIP`, so one outlier moves the mean by at most ``NIS_CLIP / window``; updates the step
detector holds (a field jump it has recognised) are left out.  Loss is declared when the window is full
and its mean exceeds ``lock_nis_max`` (2 by default: for a consistent filter the mean of 100 χ²₁ values
has σ ≈ 0.14, so a false alarm needs a 7σ excursion, while a filter whose error is comparable with the
noise already doubles it).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.physics.constants import WGS84_A_M

__all__ = ["MODES", "NIS_CLIP", "LockMonitor", "physically_possible"]

FloatArray = NDArray[np.float64]

#: The filter's modes, in the order a run meets them.
MODES = ("acquiring", "tracking", "lost", "reacquiring")
#: Per-update NIS/dof is clipped at this value inside the window mean.
NIS_CLIP = 25.0
#: The physically possible range of |r|, m: the Earth's surface to 10 Earth radii.
R_MIN_M, R_MAX_M = WGS84_A_M, 10.0 * WGS84_A_M


@functools.cache
def _all_finite_pair() -> Any:
    """:func:`~hil.estimation.compiled_common.all_finite_pair`, imported at the first check rather than
    with this module: the record schemas import :data:`MODES` from here, and a zenoh subscriber that
    decodes them should not import numba for it."""
    from hil.estimation.compiled_common import all_finite_pair

    return all_finite_pair


def _flat_readonly(a: Any) -> FloatArray:
    """``a`` as a read-only contiguous (K,) float64 array (a view when it already is one): the one
    argument type of :func:`~hil.estimation.compiled_common.all_finite_pair` here, so that a single
    compiled specialisation serves every caller (the service warms it up before it says ready)."""
    v = np.ascontiguousarray(a, dtype=np.float64).reshape(-1)
    if v.flags.writeable:
        v = v.view()
        v.flags.writeable = False
    return v


def physically_possible(x: FloatArray, P: FloatArray, r: slice) -> bool:
    """True when the state and its covariance are finite and R⊕ ≤ |r| ≤ 10 R⊕ (J2000 position, m)."""
    if not _all_finite_pair()(_flat_readonly(x), _flat_readonly(P)):
        return False
    rr = x[r]
    d = math.sqrt(float(rr[0] * rr[0] + rr[1] * rr[1] + rr[2] * rr[2]))
    return R_MIN_M <= d <= R_MAX_M


@dataclass
class LockMonitor:
    """Windowed NIS consistency test (module docstring).

    ``window``: number of updates in the loss test; ``nis_max``: loss threshold on the mean NIS/dof;
    ``exit_window`` and ``exit_nis``: the consistency test that ends acquisition.
    """

    window: int
    nis_max: float = 2.0
    exit_window: int = 0
    exit_nis: float = 0.0

    def __post_init__(self) -> None:
        self.window = max(int(self.window), 10)
        if self.exit_window <= 0:
            self.exit_window = max(self.window // 3, 10)
        if self.exit_nis <= 0.0:
            self.exit_nis = 0.5 * (1.0 + self.nis_max)
        self._values: deque[float] = deque(maxlen=self.window)
        self._sum = 0.0

    def reset(self) -> None:
        """Forget every value (after a hand-over or a re-inflation)."""
        self._values.clear()
        self._sum = 0.0

    def add(self, nis: float, dof: int) -> None:
        """One update's NIS (non-finite values count as the clip)."""
        v = nis / max(dof, 1) if math.isfinite(nis) else NIS_CLIP
        v = min(max(v, 0.0), NIS_CLIP)
        if len(self._values) == self._values.maxlen:
            self._sum -= self._values[0]
        self._values.append(v)
        self._sum += v

    @property
    def n(self) -> int:
        """Values held."""
        return len(self._values)

    @property
    def mean(self) -> float:
        """Mean clipped NIS/dof over the window (NaN when empty)."""
        return self._sum / len(self._values) if self._values else math.nan

    def recent_mean(self, k: int) -> float:
        """Mean over the last ``k`` values (NaN when fewer are held)."""
        if len(self._values) < k:
            return math.nan
        return float(np.mean(list(self._values)[-k:]))

    @property
    def lost(self) -> bool:
        """A full window whose mean exceeds ``nis_max``."""
        return len(self._values) >= self.window and self.mean > self.nis_max

    @property
    def consistent(self) -> bool:
        """The last ``exit_window`` values average at most ``exit_nis``."""
        m = self.recent_mean(self.exit_window)
        return math.isfinite(m) and m <= self.exit_nis

    def to_dict(self) -> dict[str, Any]:
        return {"values": list(self._values)}

    def load(self, d: dict[str, Any] | None) -> None:
        self.reset()
        for v in (d or {}).get("values", []):
            self._values.append(float(v))
            self._sum += float(v)

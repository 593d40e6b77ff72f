"""Innovation gating: normalised innovation squared (NIS) against a chi-square threshold.

For an innovation ``ν = y − ŷ`` ``(m,)`` with innovation covariance ``S`` ``(m, m)`` the
normalised innovation squared is

    NIS = νᵀ S⁻¹ ν,

which for a consistent filter is χ²-distributed with m degrees of freedom. A sample whose NIS
exceeds the threshold — the χ²_m quantile for a probability p (default 0.9999, i.e. one good sample
in 10 000 rejected), or a fixed value — is rejected: the filter does **not** update (the prediction
stands) and the decision is recorded with its reason (docs/guide/service.md; Orekit ``DynamicOutlierFilter``
habit). During a warm-up of the first K updates nothing is gated, because the initial covariance
is not yet a statement the gate can trust.

Reasons (the ``reason`` field of :class:`GateDecision` and of the filters' update results):

======================================  ==============================================================
``"accepted"``                          gated and inside the threshold
``"warmup"``                            accepted without gating (update index < ``warmup_updates``)
``"gate_disabled"``                     accepted, gating switched off
``"nis_above_threshold"``               rejected by the gate
``"non_finite_measurement"``            rejected: NaN/inf in the measurement (never a silent update)
``"non_finite_prediction"``             rejected: NaN/inf in the predicted measurement or its covariance
``"innovation_covariance_not_pd"``      rejected: S not positive definite (cannot normalise)
``"step_detected"``                     rejected: inside the NIS gate, but part of a persistent step
                                        (:class:`StepDetector`)
======================================  ==============================================================

Steps (jumps that persist).  A measurement jump of a few σ that lasts minutes (a magnetometer step, a
field-aligned current) passes a per-sample gate: each sample is only ~2σ off, yet a hundred of them in
a row pull the orbit kilometres along-track.  :class:`StepDetector` watches the *sum* of the last N
whitened innovations z_k = L_k⁻¹ ν_k (L_k L_kᵀ = S_k): for a consistent filter the z_k are white N(0, 1),
so T = |Σ z_k| / √N is |N(0, 1)| per component, while a step of size d (in units of √S) gives
T ≈ d √N.  When T exceeds ``threshold_sigma`` (any component) the detector holds: this and every
following sample are rejected (reason ``"step_detected"``) while their z keep filling the window, until
T falls below ``release_sigma`` (the step is over) or ``max_hold`` samples have been held; the window
then starts empty.  Samples the NIS gate rejects never enter the window.  The z of the samples already
taken before the alarm are not undone (at most N, a fraction of a typical step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtri

from hil.errors import ConfigError

FloatArray = NDArray[np.float64]

__all__ = [
    "REASON_ACCEPTED",
    "REASON_GATE_DISABLED",
    "REASON_NIS",
    "REASON_NONFINITE_MEASUREMENT",
    "REASON_NONFINITE_PREDICTION",
    "REASON_S_NOT_PD",
    "REASON_STEP",
    "REASON_WARMUP",
    "GateConfig",
    "GateDecision",
    "InnovationGate",
    "StepConfig",
    "StepDetector",
    "chi2_quantile",
    "normalised_innovation_squared",
]

REASON_ACCEPTED = "accepted"
REASON_WARMUP = "warmup"
REASON_GATE_DISABLED = "gate_disabled"
REASON_NIS = "nis_above_threshold"
REASON_NONFINITE_MEASUREMENT = "non_finite_measurement"
REASON_NONFINITE_PREDICTION = "non_finite_prediction"
REASON_S_NOT_PD = "innovation_covariance_not_pd"
REASON_STEP = "step_detected"


def chi2_quantile(probability: float, dof: int) -> float:
    """The χ² quantile: ``x`` with ``P(χ²_dof ≤ x) = probability``.

    >>> round(chi2_quantile(0.95, 1), 4)
    3.8415
    """
    return float(chdtri(dof, 1.0 - probability))


def normalised_innovation_squared(nu: FloatArray, S: FloatArray) -> float:
    """``νᵀ S⁻¹ ν`` by a Cholesky solve (``ν`` ``(m,)``, ``S`` ``(m, m)`` positive definite)."""
    Lc = np.linalg.cholesky(S)
    z = np.linalg.solve(Lc, nu)
    return float(z @ z)


@dataclass(frozen=True, slots=True)
class GateConfig:
    """Gate settings.

    ``probability``: χ² probability for the threshold (used when ``threshold`` is None);
    ``threshold``: a fixed NIS threshold, any dof (overrides ``probability``);
    ``warmup_updates``: number of first updates (the filter state's ``n_updates`` counter) accepted
    without gating; ``enabled``: False accepts everything finite (reason ``"gate_disabled"``).
    """

    probability: float = 0.9999
    threshold: float | None = None
    warmup_updates: int = 0
    enabled: bool = True

    def __post_init__(self) -> None:
        if self.threshold is None:
            if not (0.0 < self.probability < 1.0):
                raise ConfigError(f"gate probability must be in (0, 1), got {self.probability!r}",
                                  key="gate.probability")
        elif not (math.isfinite(self.threshold) and self.threshold > 0.0):
            raise ConfigError(f"gate threshold must be a positive number, got {self.threshold!r}",
                              key="gate.threshold")
        if self.warmup_updates < 0:
            raise ConfigError(f"gate warmup_updates must be ≥ 0, got {self.warmup_updates!r}",
                              key="gate.warmup_updates")


@dataclass(frozen=True, slots=True)
class GateDecision:
    """The gate's record: ``accepted``, ``reason`` (see module table), ``nis``, ``threshold``, ``dof``.

    ``threshold`` is NaN when no gating took place (warm-up, disabled, invalid data).
    """

    accepted: bool
    reason: str
    nis: float
    threshold: float
    dof: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return {"accepted": self.accepted, "reason": self.reason, "nis": self.nis,
                "threshold": self.threshold, "dof": self.dof}


@dataclass(slots=True)
class InnovationGate:
    """Stateless apart from a cache of thresholds per dof; the update counter lives in the filter state.

    >>> g = InnovationGate(GateConfig(probability=0.99, warmup_updates=2))
    >>> g.decide(100.0, 1, n_previous_updates=0).reason, g.decide(100.0, 1, 2).reason
    ('warmup', 'nis_above_threshold')
    """

    config: GateConfig = field(default_factory=GateConfig)
    _cache: dict[int, float] = field(default_factory=dict, init=False, repr=False)

    def threshold(self, dof: int) -> float:
        """NIS threshold for ``dof`` degrees of freedom."""
        if self.config.threshold is not None:
            return float(self.config.threshold)
        t = self._cache.get(dof)
        if t is None:
            t = chi2_quantile(self.config.probability, dof)
            self._cache[dof] = t
        return t

    def decide(self, nis: float, dof: int, n_previous_updates: int) -> GateDecision:
        """Decision for one sample; ``n_previous_updates``: updates processed before this one."""
        cfg = self.config
        if not cfg.enabled:
            return GateDecision(True, REASON_GATE_DISABLED, nis, math.nan, dof)
        if n_previous_updates < cfg.warmup_updates:
            return GateDecision(True, REASON_WARMUP, nis, math.nan, dof)
        thr = self.threshold(dof)
        if nis <= thr:
            return GateDecision(True, REASON_ACCEPTED, nis, thr, dof)
        return GateDecision(False, REASON_NIS, nis, thr, dof)

    @staticmethod
    def invalid(reason: str, dof: int, nis: float = math.nan) -> GateDecision:
        """A rejection that did not reach the threshold test (non-finite data, S not PD)."""
        return GateDecision(False, reason, nis, math.nan, dof)


@dataclass(frozen=True, slots=True)
class StepConfig:
    """Step-detector settings (module docstring): ``window`` N samples (0 = off), alarm when
    T = |Σ z| / √N exceeds ``threshold_sigma``, release when it falls below ``release_sigma`` or after
    ``max_hold`` held samples."""

    window: int = 0
    threshold_sigma: float = 4.5
    release_sigma: float = 2.0
    max_hold: int = 150

    def __post_init__(self) -> None:
        if self.window < 0:
            raise ConfigError(f"step window must be ≥ 0, got {self.window!r}",
                              key="filter.step_detector.window")
        if not (math.isfinite(self.threshold_sigma) and self.threshold_sigma > 0.0):
            raise ConfigError(f"step threshold must be a positive number, got {self.threshold_sigma!r}",
                              key="filter.step_detector.threshold_sigma")
        if not (0.0 <= self.release_sigma < self.threshold_sigma):
            raise ConfigError(f"step release {self.release_sigma!r} must be in [0, threshold "
                              f"{self.threshold_sigma!r})", key="filter.step_detector.release_sigma")
        if self.max_hold < 1:
            raise ConfigError(f"step max_hold must be ≥ 1, got {self.max_hold!r}",
                              key="filter.step_detector.max_hold")


class StepDetector:
    """Windowed sum of whitened innovations; holds (rejects) samples during a persistent step.

    ``armed``: set by the owner (the pipeline disarms it during acquisition, when innovations are
    rightly large and correlated); a disarmed detector forgets its window.  Its state —
    the window and the hold count — is part of the filter state (:meth:`to_dict`, :meth:`load`), so a
    resumed run holds the same samples as an uninterrupted one.

    >>> d = StepDetector(StepConfig(window=4, threshold_sigma=3.0, release_sigma=1.0, max_hold=10))
    >>> [d.observe(np.array([z])) for z in (0.1, -0.2, 0.3, 0.0)]
    [False, False, False, False]
    >>> [d.observe(np.array([2.5])) for _ in range(4)]   # T = 1.3, 2.65, 3.75 (alarm), 5.0
    [False, False, True, True]
    >>> d.holding, [d.observe(np.array([0.0])) for _ in range(4)]   # T = 3.75, 2.5, 1.25, 0 (released)
    (2, [True, True, True, False])
    """

    def __init__(self, config: StepConfig) -> None:
        self.config = config
        self.armed = True
        self._z: list[list[float]] = []  # the window, oldest first: plain floats (a few µs per sample)
        self._hold = 0

    @property
    def holding(self) -> int:
        """Samples held so far in the current step (0 = not holding)."""
        return self._hold

    def statistic(self) -> float:
        """T = max over components of |Σ z| / √N over the current window (0 when empty)."""
        zs = self._z
        if not zs:
            return 0.0
        if len(zs[0]) == 1:  # a scalar measurement: the one column's sum, without the max over columns
            return abs(sum(next(zip(*zs, strict=True)))) / math.sqrt(len(zs))
        return max(abs(sum(col)) for col in zip(*zs, strict=True)) / math.sqrt(len(zs))

    def observe(self, z: FloatArray) -> bool:
        """Add one accepted-by-the-gate sample's whitened innovation ``z`` (m,); True = reject it."""
        cfg = self.config
        if not self.armed or cfg.window == 0:
            self._z.clear()
            self._hold = 0
            return False
        self._z.append(z.tolist() if type(z) is np.ndarray and z.dtype == np.float64 and z.ndim == 1
                       else np.asarray(z, dtype=np.float64).reshape(-1).tolist())
        if len(self._z) > cfg.window:
            del self._z[0]
        t = self.statistic()
        if self._hold:
            if t < cfg.release_sigma or self._hold >= cfg.max_hold:
                self._hold = 0
                self._z.clear()
                return False
            self._hold += 1
            return True
        if len(self._z) == cfg.window and t > cfg.threshold_sigma:
            self._hold = 1
            return True
        return False

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe state: ``{"z": [[...], ...], "hold": int}`` (floats round-trip exactly)."""
        return {"z": [list(z) for z in self._z], "hold": self._hold}

    def load(self, d: dict[str, Any] | None) -> None:
        """Restore :meth:`to_dict` output (None: empty window, not holding)."""
        d = d or {}
        self._z = [np.asarray(z, dtype=np.float64).reshape(-1).tolist() for z in d.get("z", [])]
        self._hold = int(d.get("hold", 0))

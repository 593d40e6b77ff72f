"""The records the pipeline hands its sinks, one frozen dataclass per kind, and its run summary.

Times: ``t_unix_utc_s`` is a sample's time tag (POSIX UTC s, the mission time of every record),
``t_s`` the filter time (TT SI seconds since the scenario epoch), ``t_rx`` the receive time [s];
:mod:`hil.pipeline` (Time) says how they relate.  Vectors are in J2000 (position, velocity) or the
body frame (field, biases), as their names say.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.can.codec import MagSample

FloatArray = NDArray[np.float64]

__all__ = [
    "AcquisitionTransition",
    "ErrorRecord",
    "FrameRecord",
    "HealthRecord",
    "RejectRecord",
    "ResidualRecord",
    "RunSummary",
    "SampleRecord",
    "StateRecord",
    "TruthRecord",
]


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """One raw CAN frame as received: ``t_rx`` [s] receive time, ``t_mission`` [POSIX s] its
    mission time (:mod:`hil.pipeline`, Time), ID, data bytes, DLC, running index from 0."""

    index: int
    t_rx: float
    t_mission: float
    arbitration_id: int
    data: bytes
    dlc: int


@dataclass(frozen=True, slots=True)
class SampleRecord:
    """A sample the decoder accepted: the :class:`~hil.can.codec.MagSample`, its filter time
    ``t_s`` (TT s since the epoch), the receive time of its last frame and a running index."""

    index: int
    sample: MagSample
    t_s: float
    t_rx: float


@dataclass(frozen=True, slots=True)
class RejectRecord:
    """An input the filter did not use, and why.

    ``source``: ``"decoder"`` (codec :class:`~hil.can.codec.RejectReason`), ``"pipeline"``
    (STATUS flags, attitude, time order against the filter), ``"filter"`` (prediction failed).
    ``t_mission``: the sample's time tag when known, else the mission time of the frame.
    """

    reason: str
    detail: str
    source: str
    t_rx: float
    t_mission: float
    arbitration_id: int | None = None
    counter: int | None = None
    t_unix_utc_s: float | None = None


@dataclass(frozen=True, slots=True)
class ResidualRecord:
    """One filter update: the measurement ``measured`` ``(m,)``, the filter's
    :class:`~hil.estimation.ukf.UpdateResult` (innovation, ŷ, S, NIS, gate decision, repairs), the
    repairs of the prediction before it, and the mode it ran in."""

    t_unix_utc_s: float
    t_s: float
    counter: int
    measured: FloatArray
    result: Any  # hil.estimation.ukf.UpdateResult
    predict_repairs: tuple[Any, ...]
    acquisition: bool
    underweight_p: float
    innovation_scale: float
    mode: str = "tracking"


@dataclass(frozen=True, slots=True)
class StateRecord:
    """The filter state after a sample: J2000 ``r_j2000_m`` (3,), ``v_j2000_m_s`` (3,), ``bstar_m2_kg``
    (None without B*), ``bias_nT`` (n_bias,) body frame, the full ``x`` (n,) and ``P`` (n, n) in
    :attr:`labels` order, ``sigma_pos_m = √trace(P_rr)``."""

    t_unix_utc_s: float
    t_s: float
    epoch_utc: str
    counter: int
    x: FloatArray
    P: FloatArray
    labels: tuple[str, ...]
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray
    bstar_m2_kg: float | None
    bias_nT: FloatArray
    P_rr_m2: FloatArray
    P_vv_m2_s2: FloatArray
    sigma_pos_m: float
    acquisition: bool
    n_updates: int
    n_rejected: int
    mode: str = "tracking"


@dataclass(frozen=True, slots=True)
class TruthRecord:
    """The truth state at a sample time (from ``truth.csv``; output-side only)."""

    t_unix_utc_s: float
    t_s: float
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray
    interpolated: bool


@dataclass(frozen=True, slots=True)
class ErrorRecord:
    """Estimate − truth at a sample time.

    ``rss_km`` = |r̂ − r|; ``rsw_km`` (3,) radial/along/cross components in the *truth's* RSW frame
    (:func:`hil.physics.orbits.to_rsw`); ``sigma3_rsw_km`` (3,) = 3·√diag(M P_rr Mᵀ) with M the
    same rotation; ``nees_pos`` = δrᵀ P_rr⁻¹ δr (χ²₃ if consistent); ``nees`` over (r, v) (χ²₆);
    ``vel_rss_m_s`` = |v̂ − v|.
    """

    t_unix_utc_s: float
    t_s: float
    rss_km: float
    rsw_km: FloatArray
    sigma3_rsw_km: FloatArray
    nees_pos: float
    nees: float
    vel_rss_m_s: float
    acquisition: bool
    mode: str = "tracking"


@dataclass(frozen=True, slots=True)
class AcquisitionTransition:
    """The filter left acquisition mode after this sample."""

    t_unix_utc_s: float
    t_s: float
    n_updates: int
    sigma_pos_km: float
    kappa_after: float | str

    def to_dict(self) -> dict[str, Any]:
        return {"t_unix_utc_s": self.t_unix_utc_s, "t_s": self.t_s, "n_updates": self.n_updates,
                "sigma_pos_km": self.sigma_pos_km, "kappa_after": self.kappa_after}


@dataclass(frozen=True, slots=True)
class HealthRecord:
    """Counters and latency; ``event`` says why it was emitted: ``periodic``, ``acquisition_exit``,
    ``close``.  ``latency_ms``: statistics (n, mean, p50, p99, max) of the processing latency —
    monotonic time from the receipt of a sample's completing frame to its state record — over the
    samples since the previous health record; ``latency_total_ms`` over the whole run (n, mean,
    max exact; p50/p99 over the latest :data:`~hil.pipeline.latency.LATENCY_TOTAL_KEEP` samples:
    constant memory)."""

    t_unix_utc_s: float
    event: str
    counters: dict[str, int]
    rejects: dict[str, int]
    gate_rejects: dict[str, int]
    repairs: dict[str, int]
    flagged: dict[str, int]
    acquisition: bool
    transitions: tuple[AcquisitionTransition, ...]
    latency_ms: dict[str, float]
    latency_total_ms: dict[str, float]
    sink_errors: int
    wall_elapsed_s: float
    mode: str = "tracking"
    mode_counts: dict[str, int] = field(default_factory=dict)
    mode_events: tuple[dict[str, Any], ...] = ()


@dataclass
class RunSummary:
    """What :meth:`hil.pipeline.Pipeline.run` returns: final counters and the last state (None if no
    sample)."""

    counters: dict[str, int]
    rejects: dict[str, int]
    gate_rejects: dict[str, int]
    transitions: tuple[AcquisitionTransition, ...]
    last_state: StateRecord | None
    wall_time_s: float
    latency_total_ms: dict[str, float] = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        n = self.counters.get("samples_processed", 0)
        return n / self.wall_time_s if self.wall_time_s > 0 else math.nan

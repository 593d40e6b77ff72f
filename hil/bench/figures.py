"""The figures of ``hil bench``: their keys, their targets and verdicts, the recording they are measured
on and the machine that measures them.

Nothing here measures anything; the measuring modules (:mod:`hil.bench.filters`,
:mod:`hil.bench.offline`, :mod:`hil.bench.service`, :mod:`hil.bench.campaign`) and the report
(:mod:`hil.bench.report`) share
these definitions.
"""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path
from typing import Any

__all__ = [
    "BENCH_KEYS",
    "FRAMES_PER_SAMPLE",
    "SAMPLES_48H_12S",
    "TARGETS",
    "cpu_model",
    "default_recording",
    "machine_info",
    "met",
    "usable_cores",
]

#: Keys every ``hil bench --json`` object has (docs/reference/benchmarks.md).
BENCH_KEYS: tuple[str, ...] = (
    "ukf_update_us", "ekf_update_us", "ukf_over_ekf", "filterpy_ukf_update_us", "speedup_vs_filterpy",
    "estimate_48h_12s_s", "service_frames_per_s", "service_frames_lost", "latency_p50_ms", "latency_p99_ms",
    "estimate_48h_12s_pipeline_s", "campaign_runs_per_min", "campaign_serial_runs_per_min",
    "campaign_speedup",
)
#: Targets (docs/reference/benchmarks.md): a target is met when the measured value is on the right side of it.
TARGETS: dict[str, tuple[str, float]] = {
    "ukf_update_us": ("<=", 60.0),
    "ukf_over_ekf": ("<=", 1.2),
    "speedup_vs_filterpy": (">=", 100.0),
    "estimate_48h_12s_s": ("<=", 4.0),
    "estimate_48h_12s_pipeline_s": ("<=", 1.0),
    "service_frames_per_s": (">=", 8000.0),
    "latency_p99_ms": ("<=", 5.0),
}
#: Samples in a 48 h arc at 12 s (plus the epoch sample).
SAMPLES_48H_12S = 14_400
#: CAN frames of one sample in a recording's ``frames.log`` (MAG_TIME … MAG_QUAT_B).
FRAMES_PER_SAMPLE = 5


def default_recording() -> Path:
    """The shipped MAGSAT-like recording next to the package (``recordings/magsat-1980-02-02``)."""
    return Path(__file__).resolve().parents[2] / "recordings" / "magsat-1980-02-02"


def met(value: Any, op: str, target: float) -> bool | None:
    """Whether ``value`` is on the ``op`` side (``"<="`` or ``">="``) of ``target``; None when not a
    finite number (not measured)."""
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value <= target if op == "<=" else value >= target


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (else what :mod:`platform` knows)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(name: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; the logical cores where that is unknown)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def machine_info() -> dict[str, Any]:
    """CPU model, cores (logical and usable), load average, OS and the versions that matter."""
    usable = usable_cores()
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    return {"cpu": cpu_model(), "cores_logical": os.cpu_count(), "cores_usable": usable,
            "load_average_1_5_15": load, "platform": platform.platform(), "python": platform.python_version(),
            "numpy": _version("numpy"), "numba": _version("numba"), "scipy": _version("scipy"),
            "filterpy": _version("filterpy"), "mcap": _version("mcap"),
            "eclipse-zenoh": _version("eclipse-zenoh"), "python-can": _version("python-can"),
            "rerun-sdk": _version("rerun-sdk")}

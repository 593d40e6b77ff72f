"""``hil bench``: the benchmarks of docs/reference/benchmarks.md, every figure measured in the same run as
its peer.

    hil bench [--json] [--quick] [--recording DIR] [--out DIR] [--no-service] [--samples N] [--repeats K]

What is measured (all on the shipped recording ``recordings/magsat-1980-02-02``, 12 s samples, unless
``--recording``), and exactly how:

* **Filter cost per measurement update** (``ukf_update_us``, ``ekf_update_us``, ``ukf_over_ekf``):
  the recording's scenario turned into the benchmark case (:func:`bench_scenario`: Case E plus one
  magnetometer bias, ``estimate_bias = "x"``, so L = 13; the field error model off; acquisition mode
  off; a 1 km / 1 m/s initial error inside a 10 km / 10 m/s P₀ so the EKF converges too; the NIS gate
  off), built with :func:`hil.estimation.setup.build_filter` as ``ukf`` and as ``ekf``.  One update = what the
  pipeline does per sample: ``predict(t)``, ``measurement.for_sample(q)``, ``update(|b|, t)``.
  Timed over ``N`` consecutive real samples of the recording (default 300) from a freshly built
  filter, so the environment and IGRF caches are filled inside the timed pass as in a real run;
  the figure is that pass's total / N (amortised mean), the minimum over ``K`` passes (default 3;
  the machine is shared); the per-update median is reported beside it.  A throw-away filter of each
  kind runs first (numba compilation or cache loading, reported as ``warmup_s``).  The figures are
  those of the default, compiled filters (:mod:`hil.estimation.compiled`); the numpy reference
  filters run in the same passes (``ukf_update_reference_us``, ``ekf_update_reference_us``, their
  ratios ``*_compiled_speedup``, and ``reference_agreement_m``: largest position difference between
  the two UKFs after the pass).
* **The default filter** (``ukf_default_update_us``, ``ukf_default_update_reference_us``,
  ``ukf_default_state_dim``): the same pass with the UKF a minimal ``[filter]`` gets, the field-model
  error at its derived default (:func:`default_filter_scenario`: 24 Gauss-coefficient corrections and
  the field rotation estimated, L = 33), compiled and reference.  No target; it shows what the
  field-model states cost beside the benchmark case.
* **FilterPy peer** (``filterpy_ukf_update_us``, ``speedup_vs_filterpy``): the *same* UKF step
  through ``filterpy.kalman.UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints(L, α, β, κ = 3 − L)``
  and our model functions called the way FilterPy calls them — ``fx(x, dt)`` on ONE sigma point
  (our :meth:`~hil.estimation.orbit_process.OrbitProcessModel.propagate` on a (1, n) array) and
  ``hx(x)`` on ONE point (our measurement model's ``predict``).  FilterPy has no augmented process
  noise, so the augmentation is emulated: FilterPy's state is ``xᵃ = [x; w]`` (dimension L = n + q),
  ``fx`` propagates x with the point's w and returns w = 0, FilterPy's additive ``Q`` is
  ``blkdiag(0, Q_w)`` so the predicted ``Pᵃ = blkdiag(P̄, Q_w)``, and after each update the w part is
  reset to ``0`` / ``Q_w`` (it stays so up to rounding anyway).  FilterPy 2.x redraws its update
  sigma points from the predicted ``(x̄ᵃ, Pᵃ)`` in L dimensions: with κ = 3 − L and the w points
  leaving h unchanged, that is algebraically our ``sigma_update = "redraw"`` update in n dimensions
  with κ = 3 − n (same spread γ² = 3α², same weights on the x points, the w points' weights add up to
  the difference of the centre weights), so the two filters compute the same estimate;
  ``filterpy_agreement_m`` (largest position difference after the pass) shows it.  What FilterPy
  does not do and we do: symmetrisation and a Cholesky check with repair of every covariance, the
  NIS gate (off here), the B* state constraint; FilterPy inverts S where we solve.
* **FilterPy with pure-numpy models** (``filterpy_numpy_ukf_update_us``, ``speedup_vs_filterpy_numpy``):
  the same FilterPy filter with ``fx``/``hx`` of :class:`hil.bench_models.NumpyOrbitModels` — the
  same models written in numpy for one state per call, as a FilterPy user writes them.  One pass
  over the first 40 samples (it costs tens of ms per update); ``filterpy_numpy_agreement_m`` is the
  largest position difference to the FilterPy pass with our models over the same samples.
* **``estimate_48h_12s_s``**: wall time of :func:`hil.estimate.estimate` (what ``hil estimate DIR``
  runs, with ``run.mcap`` and ``run.rrd`` written and the truth comparison on, no progress bar) over
  the whole recording (48 h at 12 s, 14,401 samples), measured after a warm-up call on a 0.5 h arc of
  the same recording (``estimate_warmup_s``: numba cache loading, imports — compile time apart).
  Beside it ``estimate_48h_12s_pipeline_s``: the same without outputs and truth.
* **Service** (``service_frames_per_s``, ``service_frames_lost``, ``latency_p50_ms``,
  ``latency_p99_ms``): ``hil serve`` as its own process on udp_multicast with a private multicast
  group and port (a ``--can-config`` INI), zenoh on a private loopback port, MCAP and RRD written.
  The front end runs in the bench process: the recording's frames paced as
  :func:`firmware_sim.player.play` paces them (target time T₀ + (t_k − t_first)/speed, frames of one
  target back to back) and sent with python-can on the same group and port.  (``firmware-sim play``
  cannot select a private port, and ``hil`` must not import ``firmware_sim.player``: docs/design.md, layer
  rule 2,
  ``tests/test_layers.py``.)  *Throughput*: a fresh service per step, steps at increasing target
  frame rates (about 4 s of frames each, stopping after the first step that loses frames); frames
  lost = frames sent − ``counters.frames`` of the service's final ``/health`` record in its MCAP.
  The service reads the socket into a queue and may fall behind without losing anything, so the
  rate reported is end to end: frames received / (arrival of the step's last ``state`` at the zenoh
  subscriber − send time of its first frame) — frames decoded, filtered, recorded and published
  per second.  ``service_frames_per_s`` is the highest such rate of a step with zero frames lost,
  ``service_frames_lost`` the frames lost in that step (0 when there is one; else the loss of the
  first step); each step also reports its send rate and ``last_state_lag_s`` (how far processing
  trailed the sender).  *Latency* (a separate
  paced step, default 600× real time = 250 frames/s): from ``bus.send()`` of a sample's completing
  (fifth) CAN frame in the bench process to the arrival of that sample's ``hil/<sc>/state`` message
  at a zenoh subscriber in the same process (both ``time.time()``), matched by the sample's time
  tag; so it includes the UDP hop, decoding, the filter step, the MCAP/Rerun records written before
  the zenoh sink and zenoh's delivery.  p50 and p99 over the step's samples.

``--quick`` (for ``tests/test_bench_smoke.py``): fewer samples and one pass (8 for FilterPy with
the numpy models), a 2 h arc for
``hil estimate`` (``estimate_48h_12s_s`` then *extrapolated* ×14,400/N and flagged in ``notes``), one
short service step used for both throughput and latency.  ``--json`` prints one object with at least
:data:`BENCH_KEYS` plus ``machine`` and per-part details.  Timings are never asserted by tests.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, TextIO

__all__ = [
    "BENCH_KEYS",
    "bench_scenario",
    "default_filter_scenario",
    "default_recording",
    "estimate_timing",
    "filter_costs",
    "format_table",
    "machine_info",
    "register",
    "run",
    "run_bench",
    "service_bench",
]

#: Keys every ``hil bench --json`` object has (docs/reference/benchmarks.md).
BENCH_KEYS: tuple[str, ...] = (
    "ukf_update_us", "ekf_update_us", "ukf_over_ekf", "filterpy_ukf_update_us", "speedup_vs_filterpy",
    "estimate_48h_12s_s", "service_frames_per_s", "service_frames_lost", "latency_p50_ms", "latency_p99_ms",
    "estimate_48h_12s_pipeline_s",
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
#: Completing frame of a sample (MAG_QUAT_B, the fifth of five): its send time starts the latency.
_LAST_FRAME_ID = 0x105
_FIRST_FRAME_ID = 0x101
_FRAMES_PER_SAMPLE = 5


def default_recording() -> Path:
    """The shipped MAGSAT-like recording next to the package (``recordings/magsat-1980-02-02``)."""
    return Path(__file__).resolve().parents[1] / "recordings" / "magsat-1980-02-02"


# ------------------------------------------------------------------------------------------ machine


def _cpu_model() -> str:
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


def machine_info() -> dict[str, Any]:
    """CPU model, cores (logical and usable), load average, OS and the versions that matter."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 0
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    return {"cpu": _cpu_model(), "cores_logical": os.cpu_count(), "cores_usable": usable,
            "load_average_1_5_15": load, "platform": platform.platform(), "python": platform.python_version(),
            "numpy": _version("numpy"), "numba": _version("numba"), "scipy": _version("scipy"),
            "filterpy": _version("filterpy"), "mcap": _version("mcap"),
            "eclipse-zenoh": _version("eclipse-zenoh"), "python-can": _version("python-can"),
            "rerun-sdk": _version("rerun-sdk")}


# ------------------------------------------------------------------------------------ filter costs


def bench_scenario(scenario: Any, kind: str) -> Any:
    """The benchmark case from a recording's scenario (module docstring): Case E + x bias, ``kind``; the
    field error model off (the case's L stays 13; the field-model states would add 25, the
    :func:`default_filter_scenario`)."""
    f = replace(scenario.filter, type=kind, dynamics="E", estimate_bias="x", measurement=None,
                field_model_error="off",
                acquisition=False, initial_position_error_km=(1.0, -1.0, 1.0),
                initial_velocity_error_m_s=(1.0, 1.0, -1.0), sigma_position_km=10.0, sigma_velocity_m_s=10.0,
                gate_nis=math.inf)
    return replace(scenario, filter=f)


def default_filter_scenario(scenario: Any) -> Any:
    """The default UKF on the benchmark case: :func:`bench_scenario` with the field-model error left to
    its derived default (corrections of degrees 1–4 and the field rotation estimated, so L = 33) and no
    ring-current state."""
    f = replace(bench_scenario(scenario, "ukf").filter, field_model_error=None, estimate_external_field=False)
    return replace(scenario, filter=f)


def _load_samples(frames_path: Path, n: int) -> list[Any]:
    """The first ``n`` samples the codec accepts from a ``frames.log``."""
    from hil.can.codec import MagSample, SampleAssembler
    from hil.io.frames_source import iter_frames

    asm = SampleAssembler(timeout_s=None)
    out: list[Any] = []
    for t_rx, fid, data in iter_frames(frames_path):
        for ev in asm.push(fid, data, None, t_rx):
            if isinstance(ev, MagSample):
                out.append(ev)
        if len(out) >= n:
            break
    return out[:n]


def _prepared_inputs(bundle: Any, samples: Sequence[Any]) -> tuple[list[float], list[Any], list[Any]]:
    import numpy as np

    t = bundle.t_s_from_unix(np.array([s.t_unix_utc_s for s in samples])).tolist()
    y = [np.array([math.sqrt(float(s.b_body_nT @ s.b_body_nT))]) for s in samples]
    q = [s.q_body_from_j2000 for s in samples]
    return t, y, q


def _time_ours(bundle: Any, samples: Sequence[Any]) -> tuple[float, float, Any]:
    """(mean µs per update over the pass, median µs, final x) of one pass of our filter."""
    import numpy as np

    t, y, q = _prepared_inputs(bundle, samples)
    f, meas = bundle.filter, bundle.measurement
    per = np.empty(len(t))
    clock = time.perf_counter_ns
    w0 = clock()
    for k in range(len(t)):
        a = clock()
        f.predict(t[k])
        f.update(y[k], t[k], model=meas.for_sample(q[k]))
        per[k] = clock() - a
    total = clock() - w0
    return total / len(t) / 1e3, float(np.median(per)) / 1e3, np.array(f.x)


def _time_filterpy(bundle: Any, samples: Sequence[Any], models: str = "ours") -> tuple[float, float, Any]:
    """The same pass through FilterPy's UKF with augmented noise emulated (module docstring).

    ``models``: ``"ours"`` (the filter's compiled models, one point per call) or ``"numpy"``
    (:class:`hil.bench_models.NumpyOrbitModels`, pure numpy)."""
    import numpy as np
    from filterpy.kalman import MerweScaledSigmaPoints
    from filterpy.kalman import UnscentedKalmanFilter as FilterPyUKF

    from hil.estimation.sigma_points import resolve_kappa

    lay, proc, meas = bundle.layout, bundle.process, bundle.measurement
    ukf = bundle.filter
    n, q = lay.n, lay.q
    L = n + q
    Qw = np.asarray(proc.process_noise_cov(0.0, 1.0), dtype=float)

    if models == "numpy":
        from hil.bench_models import NumpyOrbitModels

        nm = NumpyOrbitModels(bundle)

        def fx(xa: Any, dt: float, t0_s: float, t1_s: float) -> Any:
            return nm.fx(xa, dt, t0_s, t1_s)

        def hx(xa: Any, model: Any, t_s: float) -> Any:
            return nm.hx(xa, model.attitude_matrix, t_s)
    else:
        def fx(xa: Any, dt: float, t0_s: float, t1_s: float) -> Any:
            out = np.zeros(L)
            out[:n] = proc.propagate(xa[None, :n], xa[None, n:], t0_s, t1_s)[0]
            return out

        def hx(xa: Any, model: Any, t_s: float) -> Any:
            return model.predict(xa[None, :n], t_s)[0]

    pts = MerweScaledSigmaPoints(L, alpha=ukf.alpha, beta=ukf.beta, kappa=resolve_kappa(ukf.kappa, L))
    fp = FilterPyUKF(dim_x=L, dim_z=1, dt=1.0, hx=hx, fx=fx, points=pts)
    fp.x = np.concatenate([bundle.x0, np.zeros(q)])
    Pa = np.zeros((L, L))
    Pa[:n, :n] = bundle.P0
    Pa[n:, n:] = Qw
    fp.P = Pa
    Qa = np.zeros((L, L))
    Qa[n:, n:] = Qw
    fp.Q = Qa
    fp.R = np.asarray(meas.measurement_noise_cov(0.0), dtype=float).reshape(1, 1)
    t, y, qs = _prepared_inputs(bundle, samples)
    per = np.empty(len(t))
    clock = time.perf_counter_ns
    t_prev = 0.0
    w0 = clock()
    for k in range(len(t)):
        a = clock()
        if t[k] > t_prev:
            fp.predict(dt=t[k] - t_prev, t0_s=t_prev, t1_s=t[k])
        else:  # no prediction (sample at the epoch): FilterPy's update needs its sigma points drawn
            fp.sigmas_f = pts.sigma_points(fp.x, fp.P)
        fp.update(y[k], model=meas.for_sample(qs[k]), t_s=t[k])
        fp.x[n:] = 0.0  # the augmentation: w has mean 0 and covariance Q_w, uncorrelated with x
        fp.P[n:, :] = 0.0
        fp.P[:, n:] = 0.0
        fp.P[n:, n:] = Qw
        t_prev = t[k]
        per[k] = clock() - a
    total = clock() - w0
    return total / len(t) / 1e3, float(np.median(per)) / 1e3, np.array(fp.x[:n])


def filter_costs(rec_dir: str | Path, n_samples: int = 300, repeats: int = 3,
                 numpy_samples: int = 40) -> dict[str, Any]:
    """UKF, EKF (compiled and reference) and FilterPy-UKF cost per measurement update (module
    docstring), in one run.  The FilterPy pass with pure-numpy models runs over the first
    ``numpy_samples`` samples only (it costs tens of ms per update); its figure is that pass's mean."""
    import numpy as np

    from hil.estimation.setup import build_filter
    from hil.scenario import load_scenario

    d = Path(rec_dir)
    base = load_scenario(d / "scenario.toml")
    samples = _load_samples(d / "frames.log", n_samples)
    scen = {k: bench_scenario(base, k) for k in ("ukf", "ekf")}
    scen["ukf_default"] = default_filter_scenario(base)
    impls = {"ukf": ("ukf", "compiled"), "ekf": ("ekf", "compiled"),
             "ukf_reference": ("ukf", "reference"), "ekf_reference": ("ekf", "reference"),
             "ukf_default": ("ukf_default", "compiled"),
             "ukf_default_reference": ("ukf_default", "reference")}
    w0 = time.perf_counter()
    for kind, impl in impls.values():  # compile or load the kernels; fill nothing the timed passes reuse
        _time_ours(build_filter(scen[kind], implementation=impl), samples[:3])
    warm = time.perf_counter() - w0
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in (*impls, "filterpy", "filterpy_numpy")}
    agreement = agreement_np = agreement_ref = math.nan
    x_ours: Any = None
    n_np = max(1, min(numpy_samples, len(samples)))
    for rep in range(max(1, repeats)):
        for key, (kind, impl) in impls.items():
            mean, med, x = _time_ours(build_filter(scen[kind], implementation=impl), samples)
            runs[key].append((mean, med))
            if key == "ukf":
                x_ours = x
            elif key == "ukf_reference" and x_ours is not None:
                agreement_ref = float(np.max(np.abs(x[:3] - x_ours[:3])))
        mean, med, x_fp = _time_filterpy(build_filter(scen["ukf"]), samples)
        runs["filterpy"].append((mean, med))
        if x_ours is not None:
            agreement = float(np.max(np.abs(x_fp[:3] - x_ours[:3])))
        if rep == 0:  # one pass: it is slow, and its spread is far below its distance to ours
            mean, med, x_np = _time_filterpy(build_filter(scen["ukf"]), samples[:n_np], models="numpy")
            runs["filterpy_numpy"].append((mean, med))
            _, _, x_fp_short = _time_filterpy(build_filter(scen["ukf"]), samples[:n_np])
            agreement_np = float(np.max(np.abs(x_np[:3] - x_fp_short[:3])))

    def best(k: str) -> tuple[float, float]:
        return min(runs[k])

    ukf, ekf, fpy, fnp = best("ukf"), best("ekf"), best("filterpy"), best("filterpy_numpy")
    ukf_ref, ekf_ref = best("ukf_reference"), best("ekf_reference")
    dflt, dflt_ref = best("ukf_default"), best("ukf_default_reference")
    return {"ukf_update_us": ukf[0], "ekf_update_us": ekf[0], "ukf_over_ekf": ukf[0] / ekf[0],
            "filterpy_ukf_update_us": fpy[0], "speedup_vs_filterpy": fpy[0] / ukf[0],
            "filterpy_numpy_ukf_update_us": fnp[0], "speedup_vs_filterpy_numpy": fnp[0] / ukf[0],
            "ukf_update_reference_us": ukf_ref[0], "ekf_update_reference_us": ekf_ref[0],
            "ukf_compiled_speedup": ukf_ref[0] / ukf[0], "ekf_compiled_speedup": ekf_ref[0] / ekf[0],
            "ukf_default_update_us": dflt[0], "ukf_default_update_reference_us": dflt_ref[0],
            "ukf_default_state_dim": int(build_filter(scen["ukf_default"]).layout.n),
            "ukf_update_median_us": ukf[1], "ekf_update_median_us": ekf[1],
            "filterpy_ukf_update_median_us": fpy[1], "filterpy_numpy_ukf_update_median_us": fnp[1],
            "filterpy_agreement_m": agreement, "filterpy_numpy_agreement_m": agreement_np,
            "reference_agreement_m": agreement_ref, "filter_samples": len(samples),
            "filterpy_numpy_samples": n_np, "filter_repeats": max(1, repeats), "filter_warmup_s": warm,
            "filter_case": "E + x bias (L = 13), acquisition off, gate off, 12 s samples",
            "filter_all_passes_us": {k: [r[0] for r in v] for k, v in runs.items()}}


# -------------------------------------------------------------------------------- hil estimate


def _short_recording(src: Path, dst: Path, n_samples: int) -> Path:
    """A recording directory with the first ``n_samples`` samples of ``src`` (frames and truth)."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "scenario.toml", dst / "scenario.toml")
    with open(src / "frames.log", encoding="ascii") as fi, \
            open(dst / "frames.log", "w", encoding="ascii") as fo:
        for i, line in enumerate(fi):
            if i >= n_samples * _FRAMES_PER_SAMPLE:
                break
            fo.write(line)
    truth = src / "truth.csv"
    if truth.is_file():
        with open(truth, encoding="ascii") as fi, open(dst / "truth.csv", "w", encoding="ascii") as fo:
            for i, line in enumerate(fi):
                if i > n_samples:  # header + n rows
                    break
                fo.write(line)
    return dst


def estimate_timing(rec_dir: str | Path, work_dir: str | Path, quick: bool = False) -> dict[str, Any]:
    """Wall time of :func:`hil.estimate.estimate` with MCAP and RRD written (module docstring)."""
    from hil.estimate import estimate

    src = Path(rec_dir)
    work = Path(work_dir)
    warm_dir = _short_recording(src, work / "arc-0.5h", 150)
    t0 = time.perf_counter()
    estimate(warm_dir, mcap_path=work / "warm.mcap", rrd_path=work / "warm.rrd")
    warm = time.perf_counter() - t0
    arc = _short_recording(src, work / "arc-2h", 600) if quick else src
    t0 = time.perf_counter()
    res = estimate(arc, mcap_path=work / "run.mcap", rrd_path=work / "run.rrd")
    full = time.perf_counter() - t0
    n = int(res.summary["counters"].get("samples_processed", 0))
    t0 = time.perf_counter()
    estimate(arc, mcap_path=None, rrd_path=None, truth=False)
    bare = time.perf_counter() - t0
    scale = SAMPLES_48H_12S / n if (quick and n) else 1.0
    out: dict[str, Any] = {
        "estimate_48h_12s_s": full * scale, "estimate_48h_12s_pipeline_s": bare * scale,
        "estimate_warmup_s": warm, "estimate_samples": n,
        "estimate_pipeline_wall_s": float(res.summary.get("pipeline_wall_time_s", math.nan)) * scale,
        "estimate_us_per_sample": full / n * 1e6 if n else math.nan,
        "estimate_extrapolated": bool(quick)}
    for p in (work / "run.mcap", work / "run.rrd"):
        if p.is_file():
            out[f"estimate_{p.suffix[1:]}_bytes"] = p.stat().st_size
    return out


# ------------------------------------------------------------------------------------ service


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _read_close_health(mcap: Path) -> dict[str, Any] | None:
    from hil.io.mcap_sink import read_topics

    try:
        health = read_topics(mcap, {"/health"}).get("/health", [])
    except Exception:  # noqa: BLE001 - a torn or missing file: no health record
        return None
    close = [h for h in health if h.get("event") == "close"]
    pick = close or health
    return pick[-1] if pick else None


class _Service:
    """One ``hil serve`` subprocess on a private udp_multicast group/port and zenoh port."""

    def __init__(self, rec_dir: Path, work: Path, tag: str, idle_exit_s: float) -> None:
        self.work = work
        self.group = f"ff15:7079:7468:6f6e:6465:6d6f:{os.getpid() & 0xFFFF:04x}:{_free_port() & 0xFFFF:04x}"
        self.port = _free_port(socket.SOCK_DGRAM)
        self.zport = _free_port()
        self.spacecraft = f"bench-{os.getpid()}-{tag}"
        self.mcap = work / f"service-{tag}.mcap"
        ini = work / f"can-{tag}.ini"
        ini.write_text(f"[default]\ninterface = udp_multicast\nchannel = {self.group}\nport = {self.port}\n",
                       encoding="ascii")
        self.log = open(work / f"service-{tag}.log", "w", encoding="utf-8")  # noqa: SIM115 - closed in wait
        cmd = [sys.executable, "-m", "hil.cli", "serve", "--can-config", str(ini),
               "--scenario", str(rec_dir / "scenario.toml"), "--spacecraft", self.spacecraft,
               "--mcap", str(self.mcap), "--rrd", str(work / f"service-{tag}.rrd"),
               "--zenoh-listen", f"tcp/127.0.0.1:{self.zport}", "--idle-exit", f"{idle_exit_s:g}"]
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)

    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zport}"

    def wait(self, timeout_s: float) -> int | None:
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                rc = self.proc.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                rc = self.proc.wait()
        self.log.close()
        return rc


def _paced_send(bus: Any, frames: Sequence[tuple[float, Any]], speed: float,
                on_sent: Callable[[Any, float], None] | None = None) -> tuple[int, float, float]:
    """Send ``(t_s, can.Message)`` at T₀ + (t − t_first)/speed, as the player paces.

    Returns (frames sent, elapsed s, largest lateness s)."""
    import can

    clock = time.perf_counter
    t_first = frames[0][0]
    t0 = clock()
    late_max = 0.0
    sent = 0
    for t_s, msg in frames:
        target = t0 + (t_s - t_first) / speed
        now = clock()
        if target - now > 2e-4:
            time.sleep(target - now)
            now = clock()
        late_max = max(late_max, now - target)
        for attempt in range(100):
            try:
                bus.send(msg)
                break
            except can.CanOperationError:  # ENOBUFS: the socket's send queue is full
                if attempt == 99:
                    raise
                time.sleep(0.0005)
        sent += 1
        if on_sent is not None:
            on_sent(msg, time.time())
    return sent, clock() - t0, late_max


def _frames_of_samples(rec_dir: Path, n_samples: int) -> list[tuple[float, Any]]:
    from hil.can.candump import read_messages

    out: list[tuple[float, Any]] = []
    for t_s, msg in read_messages(rec_dir / "frames.log"):
        if msg.arbitration_id == _FIRST_FRAME_ID and len(out) >= n_samples * _FRAMES_PER_SAMPLE:
            break
        out.append((t_s, msg))
    return out


def _service_step(rec_dir: Path, work: Path, tag: str, frames: Sequence[tuple[float, Any]], rate_fps: float,
                  *, measure_latency: bool, start_timeout_s: float = 90.0) -> dict[str, Any]:
    """One fresh service, the frames sent at ``rate_fps`` mean frames/s; counts and (optionally) latency."""
    import numpy as np

    from hil.io.can_source import can_bus_config
    from hil.io.zenoh_io import ZenohWatcher, zenoh_config

    svc = _Service(rec_dir, work, tag, idle_exit_s=2.0)
    send_t: dict[int, float] = {}
    rx_t: dict[int, float] = {}
    lock = threading.Lock()
    last_tag = [0]

    sent_span = [math.nan, math.nan]  # wall time of the first and the last frame sent

    def on_state(rec: dict[str, Any]) -> None:
        ts = rec.get("timestamp") or {}
        key = int(ts.get("sec", 0)) * 1000 + int(ts.get("nsec", 0)) // 1_000_000
        with lock:
            rx_t[key] = float(rec["pub"].get("rx_unix_s", time.time()))

    def on_sent(msg: Any, t_wall: float) -> None:
        if math.isnan(sent_span[0]):
            sent_span[0] = t_wall
        sent_span[1] = t_wall
        if msg.arbitration_id == _FIRST_FRAME_ID:
            last_tag[0] = round(float(msg.timestamp) * 1000.0)
        elif msg.arbitration_id == _LAST_FRAME_ID and measure_latency:
            send_t[last_tag[0]] = t_wall

    out: dict[str, Any] = {"step": tag, "target_frames_per_s": rate_fps}
    watcher = None
    bus = None
    try:
        watcher = ZenohWatcher(zenoh_config(connect=[svc.endpoint()], role="watch"), svc.spacecraft,
                               on_state=on_state)
        if not watcher.wait_alive(start_timeout_s, svc.spacecraft):
            out["error"] = f"service not alive after {start_timeout_s:g} s (see {svc.log.name})"
            return out
        bus = can_bus_config("udp_multicast", svc.group, port=svc.port).open()
        span = frames[-1][0] - frames[0][0]
        speed = max(rate_fps * span / max(len(frames) - 1, 1), 1e-9)
        sent, elapsed, late = _paced_send(bus, frames, speed, on_sent)
        out.update({"speed": speed, "frames_sent": sent, "send_s": elapsed,
                    "measured_frames_per_s": sent / elapsed if elapsed > 0 else math.nan,
                    "max_lateness_ms": late * 1e3})
        # the service may trail the sender: wait for the states until all came or none for 3 s
        n_expected = len(frames) // _FRAMES_PER_SAMPLE
        deadline = time.monotonic() + 120.0
        last_n, last_change = -1, time.monotonic()
        while len(rx_t) < n_expected and time.monotonic() < deadline:
            time.sleep(0.2)
            if len(rx_t) != last_n:
                last_n, last_change = len(rx_t), time.monotonic()
            elif time.monotonic() - last_change > 3.0:
                break
    finally:
        if bus is not None:
            bus.shutdown()
        rc = svc.wait(120.0)
        if watcher is not None:
            watcher.close()
    health = _read_close_health(svc.mcap)
    out["service_exit_code"] = rc
    if health is None:
        out["error"] = f"no /health record in {svc.mcap}"
        return out
    c = health.get("counters", {})
    out.update({"frames_received": int(c.get("frames", 0)),
                "samples_processed": int(c.get("samples_processed", 0)),
                "rejects": health.get("rejects", {}), "states_at_subscriber": len(rx_t),
                "pipeline_latency_ms": health.get("latency_total_ms", {})})
    out["frames_lost"] = int(out.get("frames_sent", 0)) - out["frames_received"]
    if rx_t and math.isfinite(sent_span[0]):
        t_last = max(rx_t.values())
        out["last_state_lag_s"] = t_last - sent_span[1]
        # end to end: every frame through decoding, the filter, MCAP, Rerun and zenoh
        out["end_to_end_frames_per_s"] = out["frames_received"] / (t_last - sent_span[0])
    if measure_latency:
        lat = [1e3 * (rx_t[k] - send_t[k]) for k in send_t if k in rx_t]
        if lat:
            p50, p99 = np.percentile(lat, [50.0, 99.0])
            out.update({"latency_p50_ms": float(p50), "latency_p99_ms": float(p99),
                        "latency_max_ms": float(max(lat)), "latency_n": len(lat)})
    return out


def service_bench(rec_dir: str | Path, work_dir: str | Path, *, rates_fps: Sequence[float] = (
        500.0, 1000.0, 2000.0, 3000.0, 4500.0, 6000.0), step_s: float = 4.0, latency_speed: float = 600.0,
        latency_samples: int = 300, quick: bool = False,
        progress: TextIO | None = None) -> dict[str, Any]:
    """Service throughput and latency over a real cross-process bus (module docstring)."""
    import importlib.util

    if importlib.util.find_spec("hil.serve") is None:
        return {"service_error": "hil.serve is not installed: service figures not measured"}
    d = Path(rec_dir)
    work = Path(work_dir)
    steps: list[dict[str, Any]] = []
    if quick:
        frames = _frames_of_samples(d, 200)
        st = _service_step(d, work, "quick", frames, 1000.0, measure_latency=True)
        steps.append(st)
        lat_step = st
    else:
        for i, r in enumerate(rates_fps):
            n = max(200, int(r * step_s / _FRAMES_PER_SAMPLE))
            st = _service_step(d, work, f"rate{i}", _frames_of_samples(d, n), r, measure_latency=False)
            steps.append(st)
            if progress is not None:
                progress.write(f"hil bench: service step {r:g} frames/s: sent {st.get('frames_sent')}, "
                               f"lost {st.get('frames_lost')}\n")
            if st.get("error") or st.get("frames_lost", 1) != 0:
                break
        frames = _frames_of_samples(d, latency_samples)
        span = frames[-1][0] - frames[0][0]
        rate = latency_speed * (len(frames) - 1) / span
        lat_step = _service_step(d, work, "latency", frames, rate, measure_latency=True)
    ok = [s for s in steps if not s.get("error") and s.get("frames_lost") == 0]
    out: dict[str, Any] = {"service_steps": steps, "service_latency_step": lat_step}
    if ok:
        best = max(ok, key=lambda s: s.get("end_to_end_frames_per_s", 0.0))
        out["service_frames_per_s"] = best.get("end_to_end_frames_per_s")
        out["service_frames_lost"] = best["frames_lost"]
        out["service_best_step"] = best["step"]
    elif steps and "frames_lost" in steps[0]:
        out["service_frames_per_s"] = steps[0].get("end_to_end_frames_per_s")
        out["service_frames_lost"] = steps[0]["frames_lost"]
        out["service_error"] = "frames were lost at every rate tried"
    else:
        out["service_error"] = "; ".join(str(s.get("error")) for s in steps) or "no service step ran"
    for k in ("latency_p50_ms", "latency_p99_ms"):
        if k in lat_step:
            out[k] = lat_step[k]
    if "latency_p50_ms" not in lat_step:
        out.setdefault("service_error", f"latency not measured: {lat_step.get('error', 'no state matched')}")
    return out


# ------------------------------------------------------------------------------------ the run


def run_bench(rec_dir: str | Path | None = None, *, quick: bool = False, service: bool = True,
              work_dir: str | Path | None = None, n_samples: int | None = None, repeats: int | None = None,
              progress: TextIO | None = None) -> dict[str, Any]:
    """Everything of docs/reference/benchmarks.md in one run; returns the ``--json`` object
    (:data:`BENCH_KEYS` always present,
    ``None`` where a figure could not be measured, with the reason in ``notes``)."""
    d = Path(rec_dir) if rec_dir is not None else default_recording()
    result: dict[str, Any] = dict.fromkeys(BENCH_KEYS)
    notes: list[str] = []
    result["machine"] = machine_info()
    result["recording"] = str(d)
    result["quick"] = bool(quick)
    tmp = tempfile.mkdtemp(prefix="hil-bench-") if work_dir is None else None
    work = Path(tmp) if tmp is not None else Path(work_dir)  # type: ignore[arg-type]
    work.mkdir(parents=True, exist_ok=True)

    def say(text: str) -> None:
        if progress is not None:
            progress.write(f"hil bench: {text}\n")
            progress.flush()

    w0 = time.perf_counter()
    try:
        say("filter cost per update (UKF, EKF, FilterPy) ...")
        result.update(filter_costs(d, n_samples or (120 if quick else 300), repeats or (1 if quick else 3),
                                   numpy_samples=8 if quick else 40))
        say("hil estimate ...")
        result.update(estimate_timing(d, work / "estimate", quick=quick))
        if quick:
            notes.append(f"--quick: estimate_48h_12s_s extrapolated from {result['estimate_samples']} "
                         "samples")
        if service:
            say("service throughput and latency (hil serve) ...")
            (work / "service").mkdir(exist_ok=True)
            svc = service_bench(d, work / "service", quick=quick, progress=progress)
            result.update(svc)
            if "service_error" in svc:
                notes.append(f"service: {svc['service_error']}")
        else:
            notes.append("service figures not measured (--no-service)")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    result["targets"] = {k: {"target": f"{op} {v:g}", "met": _met(result.get(k), op, v)}
                         for k, (op, v) in TARGETS.items()}
    result["notes"] = notes
    result["bench_wall_s"] = time.perf_counter() - w0
    return result


def _met(value: Any, op: str, target: float) -> bool | None:
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value <= target if op == "<=" else value >= target


def _fmt(v: Any, unit: str = "", digits: int = 1) -> str:
    if v is None:
        return "not measured"
    if isinstance(v, float):
        return f"{v:,.{digits}f}{unit}"
    return f"{v}{unit}"


def format_table(r: dict[str, Any]) -> str:
    """The human-readable table of a :func:`run_bench` result (Markdown, ready for the README)."""
    m = r.get("machine", {})
    t = r.get("targets", {})

    def tgt(k: str) -> str:
        e = t.get(k)
        if not e:
            return ""
        return f"{e['target']} ({'met' if e['met'] else 'not met' if e['met'] is not None else '—'})"

    rows = [
        ("UKF update (Case E + 1 bias, 12 s)", _fmt(r.get("ukf_update_us"), " µs"), tgt("ukf_update_us")),
        ("EKF update (same case)", _fmt(r.get("ekf_update_us"), " µs"), ""),
        ("UKF / EKF", _fmt(r.get("ukf_over_ekf"), "", 2), tgt("ukf_over_ekf")),
        ("  … numpy reference UKF / EKF (same run)", f"{_fmt(r.get('ukf_update_reference_us'), ' µs')} / "
         f"{_fmt(r.get('ekf_update_reference_us'), ' µs')}", ""),
        (f"default UKF update (field-model states, L = {r.get('ukf_default_state_dim')}), "
         "compiled / reference", f"{_fmt(r.get('ukf_default_update_us'), ' µs')} / "
         f"{_fmt(r.get('ukf_default_update_reference_us'), ' µs')}", ""),
        ("FilterPy UKF update (same models, per point)", _fmt(r.get("filterpy_ukf_update_us"), " µs"), ""),
        ("speed-up vs FilterPy", _fmt(r.get("speedup_vs_filterpy"), "×", 1), tgt("speedup_vs_filterpy")),
        ("FilterPy vs ours, position after the pass", _fmt(r.get("filterpy_agreement_m"), " m", 6), ""),
        ("FilterPy UKF update, pure-numpy models", _fmt(r.get("filterpy_numpy_ukf_update_us"), " µs"), ""),
        ("speed-up vs FilterPy, pure-numpy models", _fmt(r.get("speedup_vs_filterpy_numpy"), "×", 1), ""),
        ("`hil estimate` 48 h at 12 s, MCAP + RRD + truth", _fmt(r.get("estimate_48h_12s_s"), " s", 2),
         tgt("estimate_48h_12s_s")),
        ("  … pipeline only (no outputs)", _fmt(r.get("estimate_48h_12s_pipeline_s"), " s", 2),
         tgt("estimate_48h_12s_pipeline_s")),
        ("  … warm-up call on 0.5 h (compile/cache)", _fmt(r.get("estimate_warmup_s"), " s", 2), ""),
        ("service throughput, zero loss", _fmt(r.get("service_frames_per_s"), " frames/s", 0),
         tgt("service_frames_per_s")),
        ("service frames lost at that rate", _fmt(r.get("service_frames_lost")), ""),
        ("latency CAN frame → zenoh state, p50", _fmt(r.get("latency_p50_ms"), " ms", 2), ""),
        ("latency CAN frame → zenoh state, p99", _fmt(r.get("latency_p99_ms"), " ms", 2),
         tgt("latency_p99_ms")),
    ]
    lines = [f"Machine: {m.get('cpu')}, {m.get('cores_usable')} usable cores of {m.get('cores_logical')}, "
             f"load {m.get('load_average_1_5_15')}; Python {m.get('python')}, numpy {m.get('numpy')}, "
             f"numba {m.get('numba')}, scipy {m.get('scipy')}, FilterPy {m.get('filterpy')}"
             + ("  [--quick]" if r.get("quick") else ""), "",
             "| benchmark | measured | target |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    for n in r.get("notes", []):
        lines.append(f"\nnote: {n}")
    return "\n".join(lines)


def register(subparsers: Any) -> None:
    """Add ``bench`` to the ``hil`` command line."""
    p = subparsers.add_parser("bench", help="benchmarks against peers (docs/reference/benchmarks.md)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--quick", action="store_true", help="short version (< 60 s; numbers extrapolated)")
    p.add_argument("--recording", type=Path, default=None,
                   help="recording directory (default: the shipped one)")
    p.add_argument("--out", type=Path, default=None,
                   help="keep the work files (MCAP, logs) in this directory")
    p.add_argument("--no-service", action="store_true", help="skip the hil serve benchmarks")
    p.add_argument("--samples", type=int, default=None, help="samples per filter-cost pass")
    p.add_argument("--repeats", type=int, default=None, help="filter-cost passes (the minimum is reported)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil bench``."""
    from hil.errors import ConfigError

    rec = args.recording if args.recording is not None else default_recording()
    if not (Path(rec) / "frames.log").is_file() or not (Path(rec) / "scenario.toml").is_file():
        raise ConfigError(f"{rec}: not a recording directory (frames.log and scenario.toml)", key="recording")
    res = run_bench(rec, quick=args.quick, service=not args.no_service, work_dir=args.out,
                    n_samples=args.samples, repeats=args.repeats, progress=sys.stderr)
    if args.json:
        print(json.dumps(res, default=str, allow_nan=True))
    else:
        print(format_table(res))
    return 0

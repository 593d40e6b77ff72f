"""Filter cost per measurement update: our UKF and EKF (compiled and numpy reference), the default UKF,
and the FilterPy peer with our models and with pure-numpy ones, all timed in the same passes over the
same real samples (the definitions: :mod:`hil.bench`)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

__all__ = ["bench_scenario", "default_filter_scenario", "filter_costs", "load_samples", "prepared_inputs"]


def bench_scenario(scenario: Any, kind: str) -> Any:
    """The benchmark case from a recording's scenario (:mod:`hil.bench`): Case E + x bias, ``kind``; the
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


def load_samples(frames_path: Path, n: int) -> list[Any]:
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


def prepared_inputs(bundle: Any, samples: Sequence[Any]) -> tuple[list[float], list[Any], list[Any]]:
    import numpy as np

    t = bundle.t_s_from_unix(np.array([s.t_unix_utc_s for s in samples])).tolist()
    y = [np.array([math.sqrt(float(s.b_body_nT @ s.b_body_nT))]) for s in samples]
    q = [s.q_body_from_j2000 for s in samples]
    return t, y, q


def _time_ours(bundle: Any, samples: Sequence[Any]) -> tuple[float, float, Any]:
    """(mean µs per update over the pass, median µs, final x) of one pass of our filter."""
    import numpy as np

    t, y, q = prepared_inputs(bundle, samples)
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
    """The same pass through FilterPy's UKF with augmented noise emulated (:mod:`hil.bench`).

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
    t, y, qs = prepared_inputs(bundle, samples)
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
    """UKF, EKF (compiled and reference) and FilterPy-UKF cost per measurement update
    (:mod:`hil.bench`), in one run.  The FilterPy pass with pure-numpy models runs over the first
    ``numpy_samples`` samples only (it costs tens of ms per update); its figure is that pass's mean."""
    import numpy as np

    from hil.estimation.setup import build_filter
    from hil.scenario import load_scenario

    d = Path(rec_dir)
    base = load_scenario(d / "scenario.toml")
    samples = load_samples(d / "frames.log", n_samples)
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

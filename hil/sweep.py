"""``hil sweep``: the default filter on random LEO orbits, judged against its own information bound.

    hil sweep --runs N --seed S [--regime paper|realistic|both] [--duration-h H] [--measurement vector]
              [--jobs J | --scheduler ADDRESS] --out DIR [--work DIR] [--no-figure] [--resume]

From the seed, :func:`draw_scenarios` draws N orbits over the envelope the defaults are meant for: perigee
350–1500 km, e 0–0.02, inclination 0–180°, RAAN, argument of perigee and anomaly uniform, epochs 1998–2000
in the paper regime (where IGRF9 and IGRF10 coincide: :data:`REGIME_YEARS`) and 2000–2004 in the realistic
one, sample interval 10–60 s, sensor noise 5–50 nT, a 3-axis bias of up to 60 nT per axis in 30 % of the
runs (then ``estimate_bias = "xyz"``), A/m 0.005–0.03 m²/kg, initial position error 100–1000 km in a random
direction and a velocity error of up to 1 m/s per km of it (up to 1 km/s), in a random direction. The
scenario's ``[filter]`` names only the filter, the dynamics (Case E), the field model (IGRF9 paper regime,
IGRF8 realistic), the bias states, the initial error and the measurement noise: every other key takes its
derived default (:mod:`hil.estimation.tuning`).  ``--measurement vector`` flies the same draws with the
vector measurement and the attitude of each frame, whose knowledge error (1σ per axis) is drawn apart,
0.005–0.05° (the filter's noise adds it: :func:`hil.estimation.setup.attitude_sigma_nT`).

Each run (a dask job, :mod:`hil.campaign`) makes its recording with ``firmware-sim generate`` (a
subprocess: ``hil`` never imports the truth models), runs the service's pipeline over it, and runs the
*information bound*: the same recording through an EKF with the same P₀, started at the true initial state,
with no process noise, gate, acquisition or lock monitor.  Its covariance recursion is then the prior plus
the Fisher information of every sample, with the measurement and dynamics linearised along (a km of) the
true trajectory: the Bayesian Cramér–Rao bound of the run, were the dynamics the filter's own.  (An UKF
with a prior of hundreds of km would spread its sigma points far outside the linear region and overstate
it.)

Per run (``DIR/sweep.json`` ``runs``): the orbit and initial error; ``converged`` (RSS below 5 km for
good by 12 h: ``good_from_h`` ≤ 12); over the window (20–48 h of a 48 h arc; the same fractions of a
shorter one) ``rss_mean_km``, ``rss_max_km``, ``bound_sigma_km`` (the bound run's mean √trace P_rr),
``bound_sigma_at_converged_by_km`` (its √trace P_rr at 12 h: where three times it exceeds 5 km, even the
bound does not promise convergence; the summary counts those runs apart),
``coverage`` [R, A, C] (fraction of states whose error is inside ±3σ on that axis), ``nis_mean``,
``nees_pos_mean``; the mode counts and events; ``worker``.  ``summary``: per regime, the done criteria
of the robust-defaults work (all converge; per-axis coverage ≥ 0.9 in ≥ 95 % of runs; median of
``rss_mean_km / bound_sigma_km`` ≤ 1.3 and none above 3), and inclinations below 20° apart.
``DIR/sweep.md`` is the table, ``DIR/sweep.png`` the figure (error against bound; coverage).
``DIR/runs.jsonl`` gets each run as it finishes; Ctrl-C stops the sweep and writes the three files for the
runs done so far; ``--resume`` keeps the finished runs of the same plan and runs the rest.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, DataError

__all__ = ["draw_scenarios", "register", "run", "run_one", "summarize"]

#: Window of a 48 h arc, h (scaled to shorter arcs).
WINDOW_H = (20.0, 48.0)
#: "Converged": RSS below this for good …
CONVERGED_KM = 5.0
#: … by this time, h.
CONVERGED_BY_H = 12.0
CADENCES_S = (10.0, 12.0, 15.0, 20.0, 30.0, 40.0, 60.0)
REGIME_FIELD = {"paper": "IGRF9", "realistic": "IGRF8"}
#: Epoch ranges (decimal years).  Paper regime: where the filter's IGRF9 *is* the truth's IGRF10 (both
#: interpolate DGRF1995 → DGRF2000; after 2000.0 IGRF9 extrapolates its predictive secular variation and
#: drifts from IGRF10 by ≈ 1.6 nT RMS per year in |B| at 7000 km — a field-model error, which is the
#: realistic regime's subject).  Realistic regime: IGRF8 against IGRF10 over 2000–2003.
REGIME_YEARS = {"paper": (1998.0, 1999.99), "realistic": (2000.0, 2003.99)}
FORMAT = "magnav-hil-sweep/1"
LOW_INCLINATION_DEG = 20.0
#: Attitude knowledge error of the vector runs, 1σ per axis, deg (uniform; star-tracker class).
VECTOR_ATTITUDE_NOISE_DEG = (0.005, 0.05)


def _epoch(year: float, hour: int) -> str:
    import datetime as dt

    y = int(year)
    start = dt.datetime(y, 1, 1, tzinfo=dt.UTC)
    days = (dt.datetime(y + 1, 1, 1, tzinfo=dt.UTC) - start).days
    d = start + dt.timedelta(days=int((year - y) * days), hours=hour)
    return d.strftime("%Y-%m-%dT%H:00:00Z")


def draw_scenarios(n: int, seed: int, regime: str, duration_h: float = 48.0,
                   measurement: str = "scalar") -> list[dict[str, Any]]:
    """N scenario dicts (``hil.scenario`` TOML layout) drawn from ``seed`` (module docstring).

    The draw of run k does not depend on N or on the regime except through the filter's field model and
    the epoch range, so ``--runs 10`` is the first ten of ``--runs 100``.  ``measurement = "vector"``:
    the same orbits, sensors and initial errors, flown with the vector measurement and an attitude
    knowledge error drawn apart (:data:`VECTOR_ATTITUDE_NOISE_DEG`).
    """
    import numpy as np

    if regime not in REGIME_FIELD:
        raise ConfigError(f"--regime {regime!r}: allowed {', '.join(REGIME_FIELD)}", key="regime")
    if measurement not in ("scalar", "vector"):
        raise ConfigError(f"--measurement {measurement!r}: allowed scalar, vector", key="measurement")
    out = []
    for k in range(n):
        rng = np.random.default_rng([int(seed), k])
        hp = float(rng.uniform(350.0, 1500.0))
        lo, hi = REGIME_YEARS[regime]
        year = float(rng.uniform(lo, hi))
        hour = int(rng.integers(0, 24))
        dt_s = float(rng.choice(CADENCES_S))
        noise = round(float(rng.uniform(5.0, 50.0)), 1)
        bias = bool(rng.random() < 0.3)
        b = [round(float(x), 1) for x in rng.uniform(-60.0, 60.0, 3)] if bias else [0.0, 0.0, 0.0]
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        er_km = float(rng.uniform(100.0, 1000.0))
        uv = rng.standard_normal(3)
        uv /= np.linalg.norm(uv)
        ev_m_s = float(rng.uniform(0.0, 1.0)) * er_km
        att_deg = 0.0
        if measurement == "vector":
            lo_att, hi_att = VECTOR_ATTITUDE_NOISE_DEG
            att_deg = round(float(np.random.default_rng([int(seed), k, 1]).uniform(lo_att, hi_att)), 4)
        tag = "" if measurement == "scalar" else "vector-"
        out.append({
            "name": f"sweep-{regime}-{tag}s{seed}-{k:03d}", "epoch": _epoch(year, hour),
            "duration_h": float(duration_h),
            "sample_interval_s": dt_s,
            "orbit": {"perigee_altitude_km": round(hp, 1),
                      "eccentricity": round(float(rng.uniform(0.0, 0.02)), 4),
                      "inclination_deg": round(float(rng.uniform(0.0, 180.0)), 2),
                      "raan_deg": round(float(rng.uniform(0.0, 360.0)), 2),
                      "arg_perigee_deg": round(float(rng.uniform(0.0, 360.0)), 2),
                      "true_anomaly_deg": round(float(rng.uniform(0.0, 360.0)), 2)},
            "spacecraft": {"cd": 2.2, "area_to_mass_m2_kg": round(float(rng.uniform(0.005, 0.03)), 4),
                           "cr": 1.3},
            "truth": {"field_model": "IGRF10"},
            "sensor": {"noise_nT": noise, "bias_nT": b, "attitude": "nadir", "attitude_noise_deg": att_deg,
                       "seed": int(rng.integers(1, 2**31 - 1))},
            "filter": {"type": "ukf", "dynamics": "E", "field_model": REGIME_FIELD[regime],
                       "estimate_bias": "xyz" if bias else "none",
                       "initial_position_error_km": [round(float(x), 3) for x in u * er_km],
                       "initial_velocity_error_m_s": [round(float(x), 3) for x in uv * ev_m_s],
                       "measurement_noise_nT": noise,
                       **({"measurement": "vector"} if measurement == "vector" else {})},
        })
    return out


# --------------------------------------------------------------------------------------------------
# one run (inside a worker)
# --------------------------------------------------------------------------------------------------


def _nis_point(rec: Any) -> tuple[float, float]:
    """(t [h], NIS per degree of freedom) of a residual record."""
    return rec.t_s / 3600.0, float(rec.result.nis_nominal) / max(int(rec.result.dof), 1)


def _sigma_point(rec: Any) -> tuple[float, float]:
    """(t [h], √trace P_rr [km]) of a state record."""
    return rec.t_s / 3600.0, rec.sigma_pos_m / 1000.0


def _pipeline(rec_dir: Path, scenario: Any) -> tuple[Any, Any]:
    """Run the scenario's filter over ``rec_dir``; a :class:`~hil.pipeline.RecordCollector` of the error
    records, the (t, NIS) of every residual and the (t, σ) of every state, and the pipeline."""
    from hil.estimation.setup import build_filter
    from hil.io.frames_source import iter_frames
    from hil.io.truth import TruthSink, TruthTable
    from hil.pipeline import Pipeline, RecordCollector

    bundle = build_filter(scenario)
    col = RecordCollector(("residual", "state", "error"),
                          convert={"residual": _nis_point, "state": _sigma_point})
    truth = TruthSink(TruthTable.from_csv(rec_dir / "truth.csv"), [col])
    pipe = Pipeline(bundle, scenario, [col, truth], rx_is_mission_time=True)
    pipe.run(iter_frames(rec_dir / "frames.log"))
    return col, pipe


def window_of(duration_h: float) -> tuple[float, float]:
    """The statistics window: 20–48 h of a 48 h arc, the same fractions of another."""
    f = duration_h / 48.0
    return WINDOW_H[0] * f, WINDOW_H[1] * f


def _columns(points: list[tuple[float, float]]) -> tuple[list[float], list[float]]:
    """The two columns of a list of (t, value) points."""
    return [p[0] for p in points], [p[1] for p in points]


def _stats(col: Any, bound: Any, duration_h: float) -> dict[str, Any]:
    import numpy as np

    errors = col.errors
    t = np.asarray([e.t_s / 3600.0 for e in errors])
    rsw = np.asarray([e.rsw_km for e in errors], dtype=float).reshape(-1, 3)
    s3 = np.asarray([e.sigma3_rsw_km for e in errors], dtype=float).reshape(-1, 3)
    rss = np.linalg.norm(rsw, axis=1)
    w0, w1 = window_of(duration_h)
    w = (t >= w0) & (t <= w1)
    bad = np.nonzero(~(rss < CONVERGED_KM))[0]
    if bad.size == 0:
        good_from = 0.0
    elif bad[-1] + 1 < t.size:
        good_from = float(t[bad[-1] + 1])
    else:
        good_from = math.inf
    bt, bs = (np.asarray(v) for v in _columns(bound.states))
    bw = (bt >= w0) & (bt <= w1)
    by_h = CONVERGED_BY_H * duration_h / 48.0
    b_at = bs[bt >= by_h]
    nt, nis = (np.asarray(v) for v in _columns(col.residuals))
    nw = (nt >= w0) & (nt <= w1) & np.isfinite(nis)
    cov = (np.abs(rsw[w]) <= s3[w]).mean(axis=0) if w.any() else np.full(3, math.nan)
    nees = np.asarray([e.nees_pos for e in errors])[w]
    return {
        "converged": bool(good_from <= CONVERGED_BY_H * duration_h / 48.0),
        "good_from_h": good_from if math.isfinite(good_from) else None,
        "window_h": [w0, w1],
        "rss_mean_km": float(np.mean(rss[w])) if w.any() else None,
        "rss_max_km": float(np.max(rss[w])) if w.any() else None,
        "rsw_rms_km": [float(x) for x in np.sqrt(np.mean(rsw[w] ** 2, axis=0))] if w.any() else None,
        "sigma3_mean_km": [float(x) for x in np.mean(s3[w], axis=0)] if w.any() else None,
        "bound_sigma_km": float(np.mean(bs[bw])) if bw.any() else None,
        "bound_sigma_at_converged_by_km": float(b_at[0]) if b_at.size else None,
        "coverage": [float(x) for x in cov],
        "nis_mean": float(np.mean(nis[nw])) if nw.any() else None,
        "nees_pos_mean": float(np.mean(nees[np.isfinite(nees)])) if np.isfinite(nees).any() else None,
        "final_rss_km": float(rss[-1]) if rss.size else None,
    }


def _run_and_bound(rec: Path, scenario: Any, entry: dict[str, Any]) -> tuple[Any, Any, Any]:
    """The run's pipeline over the recording ``rec`` and its information bound's (the EKF without
    process noise, from the truth with the run's prior σ): ``(track, pipeline, bound track)``; their
    wall times into ``entry``."""
    from hil.estimation.tuning import resolve_filter_spec
    from hil.scenario import parse_scenario

    t1 = time.perf_counter()
    col, pipe = _pipeline(rec, scenario)
    entry["estimate_wall_s"] = time.perf_counter() - t1
    d = scenario.to_dict()
    prior = resolve_filter_spec(scenario)
    d["filter"].update({"type": "ekf", "process_noise_acc_m_s2": 0.0, "process_noise_bstar": 0.0,
                        "process_noise_bias_nT": 0.0, "gate_nis": math.inf, "lock_monitor": False,
                        "acquisition": False, "initial_position_error_km": [0.0, 0.0, 0.0],
                        "initial_velocity_error_m_s": [0.0, 0.0, 0.0],
                        "sigma_position_km": prior.sigma_position_km,
                        "sigma_velocity_m_s": prior.sigma_velocity_m_s})
    t2 = time.perf_counter()
    bound, _ = _pipeline(rec, parse_scenario(d, source=f"{scenario.name} (bound)"))
    entry["bound_wall_s"] = time.perf_counter() - t2
    return col, pipe, bound


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """One sweep run (module docstring): ``job`` = ``{"index", "regime", "scenario", "work"}``."""
    from hil.campaign import worker_name
    from hil.estimation.orbit_process import geometry_memo
    from hil.scenario import parse_scenario

    sc_dict = job["scenario"]
    scenario = parse_scenario(sc_dict, source=sc_dict["name"])
    entry: dict[str, Any] = {"index": job["index"], "regime": job["regime"], "name": scenario.name,
                             "epoch": scenario.epoch_utc, "sample_interval_s": scenario.sample_interval_s,
                             "orbit": sc_dict["orbit"], "noise_nT": sc_dict["sensor"]["noise_nT"],
                             "bias_nT": sc_dict["sensor"]["bias_nT"],
                             "measurement": sc_dict["filter"].get("measurement", "scalar"),
                             "attitude_noise_deg": sc_dict["sensor"]["attitude_noise_deg"],
                             "estimate_bias": sc_dict["filter"]["estimate_bias"],
                             "initial_position_error_km": sc_dict["filter"]["initial_position_error_km"],
                             "initial_velocity_error_m_s": sc_dict["filter"]["initial_velocity_error_m_s"],
                             "worker": worker_name()}
    Path(job["work"]).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"{scenario.name}-", dir=job["work"]))
    t0 = time.perf_counter()
    try:
        sc_file = tmp / "scenario.toml"
        sc_file.write_text(scenario.to_toml(), encoding="utf-8")
        rec = tmp / "rec"
        proc = subprocess.run([sys.executable, "-m", "firmware_sim.cli", "generate", str(sc_file), "--out",
                               str(rec), "--quiet"], capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise DataError(f"firmware-sim generate failed ({proc.returncode}): "
                            f"{proc.stderr.strip()[-1000:]}")
        entry["generate_wall_s"] = time.perf_counter() - t0
        with geometry_memo():  # the run and its bound share the geometry of their recording
            col, pipe, bound = _run_and_bound(rec, scenario, entry)
        entry.update(_stats(col, bound, scenario.duration_h))
        entry["modes"] = dict(pipe.mode_counts)
        entry["mode_events"] = [e.to_dict() for e in pipe.modes.events]
        entry["n_lost"] = sum(1 for e in pipe.modes.events if e.kind in ("lost", "impossible_state"))
        entry["updates_rejected"] = int(pipe.counters.get("updates_rejected", 0))
    except Exception as exc:  # a failing run is reported; the sweep goes on
        entry["error"] = f"{type(exc).__name__}: {exc}"
        entry["converged"] = False
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    entry["wall_s"] = time.perf_counter() - t0
    return entry


# --------------------------------------------------------------------------------------------------
# summary, table, figure
# --------------------------------------------------------------------------------------------------


def _ratio(r: dict[str, Any]) -> float | None:
    a, b = r.get("rss_mean_km"), r.get("bound_sigma_km")
    return a / b if a is not None and b else None


def _group(runs: list[dict[str, Any]]) -> dict[str, Any]:
    import numpy as np

    n = len(runs)
    ok = [r for r in runs if not r.get("error")]
    conv = sum(1 for r in runs if r.get("converged"))
    # Runs whose information bound allows the convergence criterion at 3σ: the bound run's RSS σ at the
    # convergence deadline is below CONVERGED_KM / 3 (no process noise, so it only falls afterwards).
    reach = [r for r in ok if (r.get("bound_sigma_at_converged_by_km") or math.inf) * 3.0 <= CONVERGED_KM]
    cov_ok = sum(1 for r in ok if r.get("coverage") and min(r["coverage"]) >= 0.9)
    ratios = [x for x in (_ratio(r) for r in ok) if x is not None]
    means = [r["rss_mean_km"] for r in ok if r.get("rss_mean_km") is not None]
    return {
        "n": n, "errors": n - len(ok), "converged": conv, "converged_fraction": conv / n if n else None,
        "coverage_ok": cov_ok, "coverage_ok_fraction": cov_ok / n if n else None,
        "bound_allows_convergence": len(reach),
        "converged_where_bound_allows": sum(1 for r in reach if r.get("converged")),
        "ratio_median": float(np.median(ratios)) if ratios else None,
        "ratio_max": float(np.max(ratios)) if ratios else None,
        "ratio_over_3": sum(1 for x in ratios if x > 3.0),
        "rss_mean_median_km": float(np.median(means)) if means else None,
        "rss_mean_max_km": float(np.max(means)) if means else None,
        "coverage_median": ([float(np.median([r["coverage"][i] for r in ok])) for i in range(3)]
                            if ok else None),
        "n_lost": sum(int(r.get("n_lost", 0)) for r in ok),
    }


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per regime: everything, inclinations ≥ 20° and < 20°, and the done verdicts (module docstring)."""
    out: dict[str, Any] = {}
    for regime in sorted({r["regime"] for r in runs}):
        rr = [r for r in runs if r["regime"] == regime]
        g = _group(rr)
        g["verdicts"] = {
            "all_converge": g["converged"] == g["n"],
            "coverage_95pct": (g["coverage_ok_fraction"] or 0.0) >= 0.95,
            "ratio_median_le_1.3": g["ratio_median"] is not None and g["ratio_median"] <= 1.3,
            "ratio_none_over_3": g["ratio_over_3"] == 0 and g["errors"] == 0,
        }
        g["low_inclination"] = _group([r for r in rr if min(r["orbit"]["inclination_deg"],
                                                             180.0 - r["orbit"]["inclination_deg"])
                                       < LOW_INCLINATION_DEG])
        out[regime] = g
    return out


def _f(x: Any, spec: str = ".2f") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def render_markdown(res: dict[str, Any]) -> str:
    """``sweep.md``: the summary per regime, then one line per run."""
    planned = res.get("n_planned", res["n_runs"])
    what = f"{res['n_runs']} orbits"
    if planned != res["n_runs"]:
        what += f" of {planned} planned (interrupted)"
    lines = [f"# hil sweep: {what}, seed {res['seed']}, {res['duration_h']:g} h",
             "", f"Command: `{res['command']}`; wall {res['wall_s'] / 60.0:.1f} min on {res['where']}.", "",
             "| regime | runs | converged (≤ 12 h) | bound allows it | converged of those "
             "| per-axis 3σ coverage ≥ 90 % | median avg/bound "
             "| max avg/bound | > 3 | median avg RSS km | losses |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for regime, g in res["summary"].items():
        for label, gg in ((regime, g), (f"{regime}, i < 20°", g["low_inclination"])):
            if not gg["n"]:
                continue
            conv = _f(100 * gg["converged_fraction"], ".0f")
            lines.append(f"| {label} | {gg['n']} | {gg['converged']} ({conv} %) "
                         f"| {gg.get('bound_allows_convergence', '—')} "
                         f"| {gg.get('converged_where_bound_allows', '—')} "
                         f"| {gg['coverage_ok']} ({_f(100 * gg['coverage_ok_fraction'], '.0f')} %) "
                         f"| {_f(gg['ratio_median'])} | {_f(gg['ratio_max'])} | {gg['ratio_over_3']} "
                         f"| {_f(gg['rss_mean_median_km'])} | {gg['n_lost']} |")
    lines += ["", "Verdicts (robust-defaults targets, paper regime): " + "; ".join(
        f"{regime}: " + ", ".join(f"{k} {'pass' if v else 'FAIL'}" for k, v in g["verdicts"].items())
        for regime, g in res["summary"].items()), "",
        "| # | regime | h_p km | e | i ° | Δt s | noise nT | bias | |δr| km | |δv| m/s | conv | good from h "
        "| avg km | max km | bound σ km | bound σ at 12 h km | avg/bound | cov R/A/C | NIS | losses |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        o = r["orbit"]
        dr = math.sqrt(sum(x * x for x in r["initial_position_error_km"]))
        dv = math.sqrt(sum(x * x for x in r["initial_velocity_error_m_s"]))
        if r.get("error"):
            lines.append(f"| {r['index']} | {r['regime']} | {o['perigee_altitude_km']:.0f} | | | | | | | | "
                         f"| ERROR {r['error'][:80]} |")
            continue
        cov = "/".join(_f(100 * c, ".0f") for c in r["coverage"])
        lines.append(f"| {r['index']} | {r['regime']} | {o['perigee_altitude_km']:.0f} "
                     f"| {o['eccentricity']:.3f} "
                     f"| {o['inclination_deg']:.1f} | {r['sample_interval_s']:g} | {r['noise_nT']:g} "
                     f"| {r['estimate_bias']} | {dr:.0f} | {dv:.0f} | {'yes' if r['converged'] else 'NO'} "
                     f"| {_f(r['good_from_h'], '.1f')} | {_f(r['rss_mean_km'])} | {_f(r['rss_max_km'])} "
                     f"| {_f(r['bound_sigma_km'])} | {_f(r.get('bound_sigma_at_converged_by_km'))} "
                     f"| {_f(_ratio(r))} | {cov} | {_f(r['nis_mean'])} "
                     f"| {r.get('n_lost', 0)} |")
    return "\n".join(lines) + "\n"


def draw_figure(res: dict[str, Any], path: Path) -> None:
    """Average RSS against the bound σ (log–log, the 1×, 1.3× and 3× lines) and per-axis coverage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    marks = {"paper": ("o", "k"), "realistic": ("s", "0.55")}
    lim = [math.inf, 0.0]
    for regime in res["summary"]:
        rr = [r for r in res["runs"] if r["regime"] == regime and not r.get("error")
              and r.get("bound_sigma_km") and r.get("rss_mean_km")]
        x = [r["bound_sigma_km"] for r in rr]
        y = [r["rss_mean_km"] for r in rr]
        if x:
            lim = [min(lim[0], *x, *y), max(lim[1], *x, *y)]
        m, c = marks.get(regime, ("^", "k"))
        a1.scatter(x, y, marker=m, facecolors="none", edgecolors=c, label=regime)
        for i, axis in enumerate("RAC"):
            cov = sorted(r["coverage"][i] for r in rr)
            a2.plot([100 * v for v in cov], [100 * (k + 1) / len(cov) for k in range(len(cov))],
                    ls=("-", "--", ":")[i], color=c, label=f"{regime} {axis}")
    if math.isfinite(lim[0]):
        xs = [lim[0] * 0.8, lim[1] * 1.2]
        for f, ls in ((1.0, "-"), (1.3, "--"), (3.0, ":")):
            a1.plot(xs, [f * v for v in xs], color="0.3", ls=ls, lw=0.8, label=f"{f:g}× bound")
    a1.set_xscale("log")
    a1.set_yscale("log")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    for axis in (a1.xaxis, a1.yaxis):
        axis.set_major_formatter(ScalarFormatter())
        axis.set_minor_formatter(NullFormatter())
    a1.set_xlabel("information bound σ_pos, km (20–48 h mean)")
    a1.set_ylabel("average RSS error, km (20–48 h)")
    a1.legend(fontsize=8)
    a2.axvline(90.0, color="0.3", lw=0.8)
    a2.set_xlabel("3σ coverage per axis, %")
    a2.set_ylabel("cumulative fraction of runs, %")
    a2.legend(fontsize=7)
    fig.suptitle(f"hil sweep: {res['n_runs']} orbits, seed {res['seed']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------


def register(subparsers: Any) -> None:
    """Add ``sweep`` to the ``hil`` command line."""
    p = subparsers.add_parser("sweep", help="the default filter on N random LEO orbits (Dask)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, required=True, help="orbits per regime")
    p.add_argument("--seed", type=int, required=True, help="seed of the draw")
    p.add_argument("--regime", choices=("paper", "realistic", "both"), default="paper",
                   help="paper = filter IGRF9, realistic = IGRF8, both (default paper)")
    p.add_argument("--duration-h", type=float, default=48.0, help="arc length, h (default 48)")
    p.add_argument("--measurement", choices=("scalar", "vector"), default="scalar",
                   help="scalar |B| (default) or the vector with the attitude of each frame")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--jobs", type=int, default=None, help="local cluster workers (default: the cores)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--out", type=Path, required=True,
                   help="output directory (sweep.json, sweep.md, sweep.png)")
    p.add_argument("--work", type=Path, default=None,
                   help="work directory for the recordings (default: a temporary directory)")
    p.add_argument("--no-figure", action="store_true", help="do not draw sweep.png")
    p.add_argument("--resume", action="store_true",
                   help="keep the finished runs in DIR/runs.jsonl (same seed, regime, arc); run the rest")
    p.set_defaults(func=run)


def _resumable(path: Path, jobs: list[dict[str, Any]], duration_h: float) -> dict[str, dict[str, Any]]:
    """Runs of ``path`` (``runs.jsonl``) that belong to ``jobs``: same name (seed, regime, index), epoch,
    cadence and window; runs that ended in an error are run again."""
    if not path.is_file():
        return {}
    planned = {j["scenario"]["name"]: j["scenario"] for j in jobs}
    window = list(window_of(duration_h))
    kept: dict[str, dict[str, Any]] = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}:{n}: not a JSON line ({exc.msg})") from exc
        sc = planned.get(r.get("name"))
        if (sc is None or r.get("error") or r.get("window_h") != window
                or r.get("sample_interval_s") != sc["sample_interval_s"] or r.get("orbit") != sc["orbit"]):
            continue
        kept[r["name"]] = r
    return kept


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil sweep`` (module docstring)."""
    from hil.campaign import run_campaign
    from hil.io.schemas import encode_json

    if args.runs < 1:
        raise ConfigError(f"--runs {args.runs}: need ≥ 1", key="runs")
    if not 0.5 <= args.duration_h <= 240.0:
        raise ConfigError(f"--duration-h {args.duration_h:g}: allowed 0.5–240", key="duration_h")
    regimes = ("paper", "realistic") if args.regime == "both" else (args.regime,)
    work_tmp = None
    if args.work is None:
        work_tmp = tempfile.mkdtemp(prefix="hil-sweep-")
        work = Path(work_tmp)
    else:
        work = Path(args.work)
    jobs: list[dict[str, Any]] = [{"index": k, "regime": regime, "scenario": sc, "work": str(work)}
            for regime in regimes
            for k, sc in enumerate(draw_scenarios(args.runs, args.seed, regime, args.duration_h,
                                                  getattr(args, "measurement", "scalar")))]

    def describe(i: int, r: dict[str, Any]) -> str:
        if r.get("error"):
            return f"{r['name']}: ERROR {r['error'][:120]}"
        return (f"{r['name']}: avg {_f(r['rss_mean_km'])} km, bound {_f(r['bound_sigma_km'])} km, "
                f"cov {'/'.join(_f(100 * c, '.0f') for c in r['coverage'])} %, "
                f"{'converged' if r['converged'] else 'NOT converged'} ({r['wall_s']:.0f} s)")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / "runs.jsonl"  # one line per finished run, as it finishes
    kept = _resumable(partial, jobs, args.duration_h) if getattr(args, "resume", False) else {}
    partial.write_text("".join(encode_json(r).decode("utf-8") + "\n" for r in kept.values()),
                       encoding="utf-8")
    if kept:
        print(f"hil sweep: resuming, {len(kept)} of {len(jobs)} runs kept from {partial}", file=sys.stderr)
    todo = [j for j in jobs if j["scenario"]["name"] not in kept]

    def save(i: int, r: dict[str, Any]) -> None:
        with open(partial, "a", encoding="utf-8") as fh:
            fh.write(encode_json(r).decode("utf-8") + "\n")

    t0 = time.perf_counter()
    try:
        done: list[dict[str, Any] | None] = list(kept.values())
        if todo:
            done += run_campaign(run_one, todo, jobs=args.jobs, scheduler=args.scheduler, label="hil sweep",
                                 describe=describe, on_result=save)
    finally:
        if work_tmp is not None:
            shutil.rmtree(work_tmp, ignore_errors=True)
    runs = sorted((r for r in done if r is not None), key=lambda r: (regimes.index(r["regime"]), r["index"]))
    if not runs:
        raise DataError("hil sweep: no run finished")
    wall = time.perf_counter() - t0
    where = (f"scheduler {args.scheduler}" if args.scheduler
             else f"a local cluster ({args.jobs or 'all'} workers)")
    cmd = " ".join(["hil", "sweep", *sys.argv[2:]]) if len(sys.argv) > 2 else "hil sweep"
    res = {"format": FORMAT, "seed": args.seed, "n_runs": len(runs), "n_planned": len(jobs),
           "regimes": list(regimes), "measurement": getattr(args, "measurement", "scalar"),
           "duration_h": args.duration_h, "wall_s": wall, "where": where, "command": cmd,
           "summary": summarize(runs), "runs": runs}
    res = json.loads(encode_json(res))  # non-finite numbers → null (hil.io.schemas)
    (out / "sweep.json").write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")
    md = render_markdown(res)
    (out / "sweep.md").write_text(md, encoding="utf-8")
    if not args.no_figure:
        draw_figure(res, out / "sweep.png")
    print(md)
    return 0

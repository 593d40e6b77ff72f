"""``hil paper``'s results: the verdict of each row (the done criteria), the statistics over seeds, and
the ``results.json`` object every run is aggregated into.

Averages over seeds are mean and [min–max] (:func:`spread`); distances in km, times in h since the
epoch.  The verdicts and the aggregation are pure functions of the run records of
:func:`hil.paper.jobs.run_job`.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.paper.rows import (
    ALL_ROWS,
    AVG_FACTOR,
    BIAS_FACTOR,
    FIG1_CASES,
    MAGSAT_ACQUIRE_H,
    MAGSAT_RECORDING_SEED,
    MAGSAT_WINDOW_H,
    MAX_FACTOR,
    QUICK_DURATION_H,
    REGIME_FIELD,
    REPO_ROOT,
    RESULTS_FORMAT,
    SMOOTHER_TARGET,
    WINDOW_H,
    PaperRow,
    side_runs,
)

__all__ = ["is_finite", "verdict", "spread", "SPREAD_STATS", "aggregate_runs", "head_commit", "build_results"]


def is_finite(x: Any) -> bool:
    """``x`` is a finite number (``bool`` is not)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(float(x))


def verdict(row: PaperRow, avg_km: float | None, max_km: float | None, *, ref_avg_km: float | None = None,
            time_to_5km_h: float | None = None) -> dict[str, Any]:
    """The done-criterion verdict of one row from our paper-regime means (module docstring).

    Returns ``{"status": "pass"|"fail"|"info", "reason": str}``; missing or non-finite numbers fail
    (a diverged or crashed run), except for ``info`` rows.
    """
    c = row.criterion
    if c in ("ekf", "magsat_ekf"):
        return {"status": "info", "reason": "EKF: reported beside the UKF, not judged"}
    if c == "bias_noest":
        if not (is_finite(avg_km) and is_finite(ref_avg_km)):
            return {"status": "fail", "reason": "missing result for this row or its reference row"}
        assert avg_km is not None and ref_avg_km is not None
        k = avg_km / ref_avg_km if ref_avg_km > 0 else math.inf
        ok = k >= BIAS_FACTOR
        return {"status": "pass" if ok else "fail",
                "reason": f"no-estimation/with-estimation = {k:.2f} ({'≥' if ok else '<'} {BIAS_FACTOR:g})"}
    if c == "ukf":
        if (not (is_finite(avg_km) and is_finite(max_km)) or row.paper_avg_km is None
                or row.paper_max_km is None):
            return {"status": "fail", "reason": "missing result"}
        assert avg_km is not None and max_km is not None
        ra, rm = avg_km / row.paper_avg_km, max_km / row.paper_max_km
        ok_a, ok_m = ra <= AVG_FACTOR, rm <= MAX_FACTOR
        why = (f"avg {ra:.2f}× ({'≤' if ok_a else '>'} {AVG_FACTOR:g}), "
               f"max {rm:.2f}× ({'≤' if ok_m else '>'} {MAX_FACTOR:g})")
        return {"status": "pass" if ok_a and ok_m else "fail", "reason": why}
    if c == "magsat":
        if not is_finite(max_km) or row.paper_max_km is None:
            return {"status": "fail", "reason": "missing result"}
        assert max_km is not None
        ok_t = is_finite(time_to_5km_h) and float(time_to_5km_h) <= MAGSAT_ACQUIRE_H  # type: ignore[arg-type]
        rm = max_km / row.paper_max_km
        ok_m = rm <= MAX_FACTOR
        t5 = "never" if not is_finite(time_to_5km_h) else f"{float(time_to_5km_h):.1f} h"  # type: ignore[arg-type]
        why = (f"< 5 km from {t5} ({'≤' if ok_t else '>'} {MAGSAT_ACQUIRE_H:g} h), "
               f"max 24–36 h {rm:.2f}× ({'≤' if ok_m else '>'} {MAX_FACTOR:g})")
        return {"status": "pass" if ok_t and ok_m else "fail", "reason": why}
    raise ValueError(f"unknown criterion {c!r}")


def spread(values: Sequence[Any]) -> dict[str, Any]:
    """``{"mean", "min", "max", "n", "values"}`` of the finite values (None entries = failed runs)."""
    vals = [float(v) for v in values if is_finite(v)]
    if not vals:
        return {"mean": None, "min": None, "max": None, "n": 0, "n_failed": len(values),
                "values": list(values)}
    return {"mean": sum(vals) / len(vals), "min": min(vals), "max": max(vals), "n": len(vals),
            "n_failed": len(values) - len(vals),
            "values": [None if not is_finite(v) else float(v) for v in values]}


#: The seed statistics :func:`aggregate_runs` gives: its key → the run statistic (of
#: :func:`hil.review.review_stats`, and the filter's mean σ_pos) it spreads over the seeds.
SPREAD_STATS = (("avg_km", "rss_mean_km"), ("max_km", "rss_max_km"), ("sigma_pos_km", "sigma_pos_mean_km"),
                ("radial_max_km", "radial_max_km"), ("along_max_km", "along_max_km"),
                ("cross_max_km", "cross_max_km"), ("coverage_radial", "sigma_coverage_radial"),
                ("coverage_along", "sigma_coverage_along"), ("coverage_cross", "sigma_coverage_cross"),
                ("nis_mean", "nis_mean"), ("time_to_5km_h", "time_to_5km_h"),
                ("first_below_5km_h", "first_below_5km_h"))


def aggregate_runs(row: PaperRow, runs: Sequence[dict[str, Any]], window: str = "main") -> dict[str, Any]:
    """Seed statistics of one row in one regime from its run records (:func:`~hil.paper.jobs.run_job`).

    Every quantity over the seeds: ``avg_km`` (RSS mean), ``max_km``, ``sigma_pos_km`` (the filter's own
    mean √trace P_rr), R/A/C maxima, 3σ coverage, time to 5 km; ``nis_consistent`` "k/n";
    ``ratio_avg``/``ratio_max`` = mean / paper.
    """
    st = [r.get("stats", {}).get(window) or {} for r in runs]
    out: dict[str, Any] = {
        "seeds": [r["seed"] for r in runs],
        "window_h": st[0].get("window_h") if st and st[0] else None,
        **{key: spread([s.get(stat) for s in st]) for key, stat in SPREAD_STATS},
        "nis_consistent": f"{sum(1 for s in st if s.get('nis_consistent'))}/{len(st)}",
        "errors": [r["error"] for r in runs if r.get("error")],
    }
    a, m = out["avg_km"]["mean"], out["max_km"]["mean"]
    out["ratio_avg"] = a / row.paper_avg_km if is_finite(a) and row.paper_avg_km else None
    out["ratio_max"] = m / row.paper_max_km if is_finite(m) and row.paper_max_km else None
    return out


def head_commit() -> str | None:
    """``git rev-parse --short HEAD`` of the repository (``None`` outside a git checkout)."""
    try:
        p = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                           text=True, check=False, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() or None if p.returncode == 0 else None


def _machine() -> dict[str, Any]:
    """The machine the results were made on: node, platform, CPU model and count, Python."""
    cpu = platform.processor() or ""
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"node": platform.node(), "platform": platform.platform(), "machine": platform.machine(),
            "cpu": cpu, "cpu_count": os.cpu_count(), "python": platform.python_version()}



def build_results(rows: Sequence[PaperRow], job_results: Sequence[dict[str, Any]], *, seeds: Sequence[int],
                  regimes: Sequence[str], quick: bool, wall_s: float, jobs: int,
                  git_commit: str | None = None) -> dict[str, Any]:
    """Aggregate every run into the ``results.json`` object (rows, verdicts, extras, timings).

    ``git_commit``: the commit the runs were made at (default: ``git rev-parse --short HEAD`` now)."""
    runs = [r for j in job_results for r in j.get("runs", [])]
    by: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in runs:
        by.setdefault((r["row_id"], r["kind"], r["regime"]), []).append(r)
    for v in by.values():
        v.sort(key=lambda r: r["seed"])
    entries = [_row_entry(row, by, regimes) for row in rows]
    out_rows = [entry for entry, _ in entries]
    _judge(entries, quick)
    counts: dict[str, int] = {}
    for e in out_rows:
        counts[e["verdict"]["status"]] = counts.get(e["verdict"]["status"], 0) + 1
    return {"format": RESULTS_FORMAT, "git_commit": git_commit or head_commit(), "machine": _machine(),
            "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "settings": _settings(seeds, regimes, quick, runs),
            "verdict_counts": counts, "rows": out_rows, "smoother": _smoother_summary(runs),
            "fig1_cases": _fig1_cases(runs), "timing": _timing(rows, runs, job_results, wall_s, jobs),
            "job_errors": [j["error"] for j in job_results if j.get("error")]}


def _row_entry(row: PaperRow, by: dict[tuple[str, str, str], list[dict[str, Any]]],
               regimes: Sequence[str]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """One row of ``results.json`` (without its verdict) from the runs ``by`` (row, kind, regime), and
    the aggregate it is judged on (``None``: not run in the judged regime)."""
    pw = list(row.paper_window_h) if row.paper_window_h else None
    entry: dict[str, Any] = {"id": row.id, "table": row.table, "label": row.label,
                             "scenario": row.scenario, "filter": row.filter_type,
                             "criterion": row.criterion,
                             "paper": {"avg_km": row.paper_avg_km, "max_km": row.paper_max_km,
                                       "rac_max_km": row.paper_rac_max_km, "window_h": pw},
                             "regimes": {}}
    kinds = ("magsat",) if row.table == "magsat" else ("row",)
    reg_list = ("realistic",) if row.table == "magsat" else tuple(regimes)
    for regime in reg_list:
        rr = [r for k in kinds for r in by.get((row.id, k, regime), [])]
        if rr:
            entry["regimes"][regime] = _regime_aggregate(row, rr, regime)
    for kind, extra in side_runs(row, True, True):
        side = by.get((row.id, kind, "paper"), [])
        if side:
            sa = aggregate_runs(row, side)
            # strict JSON has no inf: a non-finite value is kept as its TOML spelling ("inf")
            sa["overrides"] = {k: str(v) if isinstance(v, float) and not math.isfinite(v) else v
                               for k, v in extra}
            sa["runs"] = [{k: r.get(k) for k in ("seed", "stats", "wall_s", "error")} for r in side]
            entry[kind] = sa
    return entry, entry["regimes"].get("realistic" if row.table == "magsat" else "paper")


def _regime_aggregate(row: PaperRow, rr: Sequence[dict[str, Any]], regime: str) -> dict[str, Any]:
    """A row's aggregate in one regime (:func:`aggregate_runs`), with its other windows, the field model
    and the run records."""
    agg = aggregate_runs(row, rr)
    if row.paper_window_h is not None and any("paper_window" in (r.get("stats") or {}) for r in rr):
        agg["paper_window"] = aggregate_runs(row, rr, "paper_window")
    if row.table == "magsat":
        agg["w20_48"] = aggregate_runs(row, rr, "w20_48")
        rec = [r for r in rr if r["seed"] == MAGSAT_RECORDING_SEED]
        agg["recording"] = ((rec[0].get("stats") or {}).get("main") or {}) if rec else None
    agg["field_model"] = "IGRF3" if row.table == "magsat" else REGIME_FIELD[regime]
    agg["runs"] = [{k: r.get(k) for k in ("seed", "stats", "wall_s", "estimate_wall_s", "transitions",
                                           "error", "track_file")} for r in rr]
    return agg


def _judge(entries: Sequence[tuple[dict[str, Any], dict[str, Any] | None]], quick: bool) -> None:
    """Set every row's ``verdict`` from its judged aggregate (the bias row against its reference row's)."""
    paper_avg = {entry["id"]: judged["avg_km"]["mean"] for entry, judged in entries if judged}
    for entry, judged in entries:
        row = ALL_ROWS[entry["id"]]
        if judged is None:
            entry["verdict"] = {"status": "not run", "reason": "no paper-regime run"}
            continue
        entry["verdict"] = verdict(row, judged["avg_km"]["mean"], judged["max_km"]["mean"],
                                   ref_avg_km=paper_avg.get(row.ref) if row.ref else None,
                                   time_to_5km_h=judged["time_to_5km_h"]["max"] if row.table == "magsat"
                                   else None)
        if quick:
            entry["verdict"]["note"] = "--quick: short arcs, not comparable with the paper"


def _smoother_summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The smoother runs over the seeds against :data:`~hil.paper.rows.SMOOTHER_TARGET` (``None``: none)."""
    smoother = [{"seed": r["seed"], **r["smoother"], "track_file": r.get("track_file")}
                for r in runs if r["kind"] == "smoother" and not r.get("error")]
    if not smoother:
        return None
    ratios = [s["main"]["ratio"] for s in smoother]
    return {"row": "table2-600km", "regime": "paper", "target_ratio": SMOOTHER_TARGET,
            "filter_avg_km": spread([s["main"]["filter_avg_km"] for s in smoother]),
            "smoother_avg_km": spread([s["main"]["smoother_avg_km"] for s in smoother]),
            "smoother_max_km": spread([s["main"]["smoother_max_km"] for s in smoother]),
            "ratio": spread(ratios),
            "sigma_ratio": spread([s["main"].get("sigma_ratio") for s in smoother]),
            "status": "pass" if all(is_finite(x) and x <= SMOOTHER_TARGET for x in ratios)
            else "fail",
            "runs": smoother}


def _fig1_cases(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Fig. 1's Cases A–D beside the paper's Table 2 values for them, by case."""
    cases = []
    for r in runs:
        if r["kind"] != "case":
            continue
        s = (r.get("stats") or {}).get("main") or {}
        pa, pm = FIG1_CASES[r["case"]]
        cases.append({"case": r["case"], "seed": r["seed"], "paper_avg_km": pa, "paper_max_km": pm,
                      "avg_km": s.get("rss_mean_km"), "max_km": s.get("rss_max_km"),
                      "sigma_pos_km": s.get("sigma_pos_mean_km"), "error": r.get("error"),
                      "track_file": r.get("track_file")})
    cases.sort(key=lambda c: c["case"])
    return cases


def _timing(rows: Sequence[PaperRow], runs: Sequence[dict[str, Any]], job_results: Sequence[dict[str, Any]],
            wall_s: float, jobs: int) -> dict[str, Any]:
    """Wall and CPU-serial times, s: the whole, the recordings, the estimates, the mean run of each row."""
    per_row: dict[str, float] = {}
    for row in rows:
        w = [r["wall_s"] for r in runs if r["row_id"] == row.id and r["kind"] in ("row", "magsat")]
        if w:
            per_row[row.id] = sum(w) / len(w)
    return {"wall_s": wall_s, "jobs": jobs, "n_runs": len(runs),
            "generate_s_total": sum(j.get("generate_wall_s", 0.0) for j in job_results),
            "run_s_total": sum(r.get("wall_s", 0.0) for r in runs),
            "per_row_mean_run_s": per_row}


def _settings(seeds: Sequence[int], regimes: Sequence[str], quick: bool,
              runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The settings of the runs: seeds, regimes, windows (h) and the done criteria's factors."""
    quick_window = [QUICK_DURATION_H / 2, QUICK_DURATION_H]
    return {"seeds": list(seeds), "regimes": list(regimes), "quick": quick,
            "window_h": quick_window if quick else list(WINDOW_H),
            "magsat_window_h": list(quick_window) if quick else list(MAGSAT_WINDOW_H),
            "magsat_seeds": sorted({r["seed"] for r in runs if r["kind"] == "magsat"}),
            "criteria": {"avg_factor": AVG_FACTOR, "max_factor": MAX_FACTOR,
                         "bias_factor": BIAS_FACTOR, "magsat_acquire_h": MAGSAT_ACQUIRE_H,
                         "smoother_target": SMOOTHER_TARGET}}

"""``hil paper``: the paper's tables (Roh, Park & Choi 2007, Tables 2–5 and the MAGSAT case) side by side.

    hil paper [table2|table3|table4|table5|magsat|all ...] [--seeds 1 2 3]
              [--regime paper|realistic|consider|both|all]
              [--jobs N] [--out docs/paper] [--work DIR] [--rows ID ...] [--no-figures] [--quick]
              [--figures-only]

What one row is
---------------
A row of docs/paper/README.md (:data:`ROWS`) names a scenario file in ``scenarios/paper/`` and the paper's
numbers.
For every seed (``sensor.seed``) and every regime — *paper* (filter field IGRF9 against the truth's
IGRF10: the field-model error the paper most likely had, i.e. almost none) and *realistic* (IGRF8, the
preliminary IGRF 2000 an onboard filter would really have flown with; docs/design.md) and *consider* (the
realistic filter with Schmidt consider parameters on the degree-1–2 Gauss coefficients, σ 3 nT each,
:data:`REGIME_OVERRIDES`: what this project adds so that the covariance owns up to the field error) — it

1. makes the recording with ``firmware-sim generate`` (a *subprocess*: the truth models of
   ``firmware_sim`` are never imported into ``hil``, docs/design.md, layer rule 2).  The recording depends on
   the
   truth and sensor sections and the seed only, so the UKF and EKF rows of Table 5, the two bias rows
   of Table 4 and both regimes share one recording per seed (:func:`recording_key`); it is deleted when
   the job that made it is done;
2. runs :func:`hil.estimate.estimate` — the service's own pipeline — with an MCAP output and a
   :class:`TrackSink` that keeps the error track in memory;
3. takes the statistics of :func:`hil.review.review_stats` (the same numbers as ``hil review``) over
   the window 20–48 h (docs/paper/README.md), and where the paper used another window (Table 4: "excluding the
   first 5 h"; Table 3, i = 0: "first 30 h") also over that one (``paper_window``, reported, not judged).

Averages over seeds are reported as mean and [min–max]; the ratio is ours (mean) / paper.

Verdict (:func:`verdict`, the done criteria)
--------------------------------------------
* UKF rows (paper regime): average RSS ≤ 1.5 × paper and maximum ≤ 2 × paper → ``pass``.
* The no-bias-estimation row of Table 4: our average must be ≥ 3 × our with-estimation average (the
  paper's effect, 11.96 vs 0.53 km, reproduced in kind); its absolute size is not judged.
* EKF rows: ``info`` (reported beside, not judged).
* MAGSAT (UKF; realistic by construction: IGRF3 against DGRF1980 + crustal + external fields +
  jumps): RSS below 5 km for good within 12 h and the maximum over 24–36 h ≤ 2 × the paper's (~2 km at
  12 s, ≤ 3 km at 60 s).  The 12 s recording ``recordings/magsat-1980-02-02`` (seed 1980) is the
  headline; with ``--seeds`` it is regenerated with those seeds too.  The 60 s variant keeps every
  5th sample (re-encoded with consecutive counters, as a 60 s sensor would send them) and sets
  ``acquisition_underweight = 2.0`` for both filters (the recording's 12 s setting is 10; an earlier prototype
  saw underweighting harmful at 60 s for its UKF.  Measured here on the recording at 60 s: the UKF is
  insensitive to it, max 24–36 h 5.05 / 5.00 / 5.04 km for f = 1 / 2 / 3, while the EKF diverges with
  f = 1 (10⁴ km) and converges with f = 2–5 (max 5.1–5.4 km); f = 2 keeps one tuning for both).
* Realistic-regime rows are reported, never judged (the paper has no such numbers).

Extras
------
* Smoother: on Table 2, 600 km (paper regime) the unscented RTS smoother
  (:class:`hil.estimation.smoother.UnscentedRTSSmoother`) runs over the filter's recorded history
  (:func:`hil.estimation.setup.build_filter`, ``record_history`` switched on, driven by the same
  :class:`hil.pipeline.Pipeline`); its average RSS over 20–48 h is compared with the filter's
  (target ≤ 0.5 ×), and so are their own covariances (the σ ratio).
* Information bound: every judged UKF row of Tables 2–5 also runs with no process noise
  (:data:`BOUND_OVERRIDES`, paper regime, every seed).  That filter's σ_pos is the linearised Bayesian
  Cramér–Rao bound of the row — what its |B| samples can give with perfect dynamics — and the table
  sets the paper's average and ours against it (reported, not judged).
* Fig. 1 needs Cases A–D at 400 km: extra runs on the table2-400km recording, seed 1, paper regime,
  with ``filter.dynamics`` overridden (and listed beside the paper's Table 2 values for those cases).
* Figures (matplotlib Agg, PNG, black-and-white line styles as in the paper, log RSS where the paper
  uses it): ``fig1_cases_400km.png``, ``fig2_inclinations.png``, ``fig3_bias.png``,
  ``fig4_rac_40s.png``, ``fig5_magsat.png``, each from seed 1 (MAGSAT: the recording).

Outputs (``--out``, default ``docs/paper``): ``results.json`` (every run's statistics, the aggregates,
verdicts, timings, ``git rev-parse --short HEAD``, the machine), ``results.md`` (the tables; also
printed), the PNGs.  Work files (recordings while needed, MCAPs while read, the error tracks as
``.npz`` for ``--figures-only``) go to ``--work`` (default ``$XDG_CACHE_HOME/magnav-hil/paper``).

``--quick`` shortens every arc to :data:`QUICK_DURATION_H` h and moves every window to its second half
(for tests and smoke runs; the numbers then mean nothing against the paper).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, DataError

__all__ = [
    "ROWS",
    "MAGSAT_ROWS",
    "FIG1_CASES",
    "TABLES",
    "PaperRow",
    "RunSpec",
    "Job",
    "TrackSink",
    "WINDOW_H",
    "MAGSAT_WINDOW_H",
    "QUICK_DURATION_H",
    "AVG_FACTOR",
    "MAX_FACTOR",
    "BIAS_FACTOR",
    "MAGSAT_ACQUIRE_H",
    "SMOOTHER_TARGET",
    "REGIME_FIELD",
    "verdict",
    "aggregate_runs",
    "row_scenario",
    "recording_key",
    "plan_jobs",
    "run_job",
    "decimate_recording",
    "build_results",
    "render_markdown",
    "draw_figures",
    "register",
    "run",
]

# --------------------------------------------------------------------------------------------------
# the paper's numbers (docs/paper/README.md; Tables 2–5 and §III.E of the paper)
# --------------------------------------------------------------------------------------------------

#: Statistics window of every §6 row, h since the epoch (the paper's "nontransient state").
WINDOW_H = (20.0, 48.0)
#: Window of the MAGSAT maxima (paper: "remained around 2 km after 1 day"; docs/paper/README.md: 24–36 h).
MAGSAT_WINDOW_H = (24.0, 36.0)
#: Arc length of ``--quick`` runs, h.
QUICK_DURATION_H = 2.0
#: Done criteria: ours/paper average RSS at most this (UKF rows) ...
AVG_FACTOR = 1.5
#: ... and ours/paper maximum error at most this (UKF rows, MAGSAT maxima).
MAX_FACTOR = 2.0
#: The no-bias-estimation row must be at least this many times the with-estimation row.
BIAS_FACTOR = 3.0
#: MAGSAT: RSS below 5 km for good within this many hours (paper: "from 1000 km to < 5 km in 12 h").
MAGSAT_ACQUIRE_H = 12.0
#: Smoother target: smoothed average RSS at most this fraction of the filter's.
SMOOTHER_TARGET = 0.5
#: Filter field model per regime for the 2000-epoch scenarios (docs/design.md).
REGIME_FIELD = {"paper": "IGRF9", "realistic": "IGRF8", "consider": "IGRF8"}
#: ``[filter]`` keys a regime sets on top of the row's (the consider regime: the Schmidt consider
#: filter on the degree-1–2 Gauss coefficients, a-priori σ 3 nT, from the start).
REGIME_OVERRIDES: dict[str, tuple[tuple[str, Any], ...]] = {
    "consider": (("consider_field_degree", 2), ("consider_field_sigma_nT", 3.0))}
#: ``--regime`` shorthands.
REGIME_SETS = {"both": ("paper", "realistic"), "all": ("paper", "realistic", "consider")}
#: Table keys the command line accepts, in report order.
TABLES = ("table2", "table3", "table4", "table5", "magsat")
#: Repository root (scenarios/, recordings/ are found from here).
REPO_ROOT = Path(__file__).resolve().parents[1]
SCENARIO_DIR = REPO_ROOT / "scenarios" / "paper"
MAGSAT_RECORDING = REPO_ROOT / "recordings" / "magsat-1980-02-02"
#: Seed of the shipped MAGSAT-like recording (its scenario's ``sensor.seed``).
MAGSAT_RECORDING_SEED = 1980
RESULTS_FORMAT = "magnav-hil-paper/1"
#: Raw job results of the last run, in the work directory (``--figures-only`` re-aggregates them).
RAW_RESULTS = "raw_results.json"


@dataclass(frozen=True)
class PaperRow:
    """One row of docs/paper/README.md: what to run and what the paper reported.

    ``criterion``: ``"ukf"`` (≤ 1.5× avg, ≤ 2× max), ``"bias_noest"`` (≥ 3× the ``ref`` row's average),
    ``"ekf"`` (reported, not judged), ``"magsat"`` (acquisition ≤ 12 h, max 24–36 h ≤ 2× paper),
    ``"magsat_ekf"`` (reported).  ``paper_rac_max_km``: Table 5's max |radial|/|along|/|cross|.
    ``paper_window_h``: the paper's own window when it differs from 20–48 h.  ``sample_every``: MAGSAT
    decimation factor; ``overrides``: ``[filter]`` keys set on top of the scenario file.  ``literal``:
    ``[filter]`` keys that put back the paper's own tuning where the scenario file departs from it
    (Tables 2–4: P0 and σ_w, explained in each file's header); ``hil paper`` runs those too, beside.
    """

    id: str
    table: str
    label: str
    scenario: str
    paper_avg_km: float | None
    paper_max_km: float | None
    filter_type: str = "ukf"
    criterion: str = "ukf"
    ref: str | None = None
    paper_rac_max_km: tuple[float, float, float] | None = None
    paper_window_h: tuple[float, float] | None = None
    sample_every: int = 1
    overrides: tuple[tuple[str, Any], ...] = ()
    literal: tuple[tuple[str, Any], ...] = ()

    @property
    def scenario_path(self) -> Path:
        """The scenario file (``scenarios/paper/<scenario>``, or the MAGSAT recording's)."""
        if self.table == "magsat":
            return MAGSAT_RECORDING / "scenario.toml"
        return SCENARIO_DIR / self.scenario


#: The paper's own P0, σ_w and κ for Tables 2 and 4 (§III.A, §III.C) and Table 3 (§III.B), where the scenario
#: files use P0 = 100 km / 100 m/s, σ_w per RSW axis from the unmodelled gravity and κ = 0, and Table 3 an
#: acquisition mode with underweighting (see their headers).  ``None`` unsets a key (isotropic σ_w).
_ISOTROPIC: tuple[tuple[str, Any], ...] = (("process_noise_acc_rsw_m_s2", None),)
LITERAL_T2_T4: tuple[tuple[str, Any], ...] = (("tuning", "paper"), ("sigma_position_km", 30.0),
                                              ("sigma_velocity_m_s", 30.0), ("process_noise_acc_m_s2", 1e-5),
                                              *_ISOTROPIC, ("kappa", "3-L"))
LITERAL_T3: tuple[tuple[str, Any], ...] = (("tuning", "paper"), ("sigma_position_km", 100.0),
                                           ("sigma_velocity_m_s", 100.0), ("process_noise_acc_m_s2", 1e-5),
                                           *_ISOTROPIC, ("kappa", "3-L"), ("acquisition", False))

#: The information bound of a row: the same filter, recording and P0 with *no* process noise.  Its
#: covariance is then the prior plus the Fisher information of every |B| sample so far, linearised along
#: the estimate (the Bayesian Cramér–Rao bound of the row, were the dynamics exactly the filter's
#: deterministic model): no estimator that uses only these samples beats it on average.
BOUND_OVERRIDES: tuple[tuple[str, Any], ...] = (("process_noise_acc_m_s2", 0.0), *_ISOTROPIC,
                                                ("process_noise_bstar", 0.0), ("process_noise_bias_nT", 0.0),
                                                ("gate_nis", math.inf), ("lock_monitor", False))


def has_bound(row: PaperRow) -> bool:
    """Rows whose information bound ``hil paper`` measures: the judged UKF rows of Tables 2–5."""
    return row.table != "magsat" and row.criterion == "ukf"


def _side_runs(row: PaperRow, literal: bool, bound: bool) -> list[tuple[str, tuple[tuple[str, Any], ...]]]:
    """The extra paper-regime runs of ``row`` on its own recordings: ``(kind, [filter] overrides)``."""
    out: list[tuple[str, tuple[tuple[str, Any], ...]]] = []
    if literal and row.literal:
        out.append(("literal", row.literal))
    if bound and has_bound(row):
        out.append(("bound", BOUND_OVERRIDES))
    return out


def _t2(alt: int, avg: float, mx: float) -> PaperRow:
    return PaperRow(f"table2-{alt}km", "table2", f"Case E, {alt} km, i 98.3°, 30 s", f"table2-{alt}km.toml",
                    avg, mx, literal=LITERAL_T2_T4)


def _t3(inc: int, avg: float, mx: float, window: tuple[float, float] | None = None) -> PaperRow:
    return PaperRow(f"table3-i{inc}", "table3", f"400 km, e 0, i {inc}°", f"table3-i{inc}.toml", avg, mx,
                    paper_window_h=window, literal=LITERAL_T3)


def _t4(name: str, label: str, avg: float, mx: float, criterion: str = "ukf",
        ref: str | None = None) -> PaperRow:
    return PaperRow(f"table4-{name}", "table4", label, f"table4-{name}.toml", avg, mx, criterion=criterion,
                    ref=ref, paper_window_h=(5.0, 48.0), literal=LITERAL_T2_T4)


def _t5(ft: str, dt: str, label: str, avg: float, mx: float, rac: tuple[float, float, float]) -> PaperRow:
    return PaperRow(f"table5-{ft}-{dt}", "table5", f"{ft.upper()} {label}", f"table5-{ft}-{dt}.toml", avg, mx,
                    filter_type=ft, criterion="ukf" if ft == "ukf" else "ekf", paper_rac_max_km=rac)


#: Every row of docs/paper/README.md except MAGSAT, in the paper's order.
ROWS: tuple[PaperRow, ...] = (
    _t2(400, 0.71, 1.79), _t2(600, 0.45, 1.12), _t2(800, 0.48, 1.10), _t2(1000, 0.59, 1.82),
    _t2(1500, 0.70, 1.62),
    _t3(0, 4.02, 7.33, (30.0, 48.0)), _t3(30, 2.67, 7.71), _t3(60, 1.18, 3.48), _t3(90, 0.99, 2.69),
    _t4("noise10", "600 km, 10 nT", 0.33, 1.08), _t4("noise50", "600 km, 50 nT", 0.84, 3.08),
    _t4("noise100", "600 km, 100 nT", 1.35, 4.33),
    _t4("bias50-noest", "20 nT + 50 nT x-bias, not estimated", 11.96, 19.62, "bias_noest",
        "table4-bias50-est"),
    _t4("bias50-est", "20 nT + 50 nT x-bias, estimated", 0.53, 2.02),
    _t5("ukf", "10s", "10 s, i 98.3°", 0.36, 1.11, (0.16, 1.11, 0.40)),
    _t5("ukf", "20s", "20 s, i 98.3°", 0.43, 1.47, (0.22, 1.42, 0.34)),
    _t5("ukf", "40s", "40 s, i 98.3°", 0.65, 1.89, (0.28, 1.86, 0.61)),
    _t5("ukf", "40s-equatorial", "40 s, i 0°", 1.33, 3.70, (0.23, 3.70, 0.44)),
    _t5("ekf", "10s", "10 s, i 98.3°", 0.28, 0.72, (0.11, 0.72, 0.38)),
    _t5("ekf", "20s", "20 s, i 98.3°", 0.38, 1.28, (0.19, 0.93, 1.23)),
    _t5("ekf", "40s", "40 s, i 98.3°", 1.16, 3.53, (0.56, 2.91, 3.53)),
    _t5("ekf", "40s-equatorial", "40 s, i 0°", 2.58, 4.97, (0.10, 4.48, 0.21)),
)

#: The MAGSAT row (paper §III.E, Fig. 5): UKF and EKF at 12 s and 60 s; maxima over 24–36 h.
MAGSAT_ROWS: tuple[PaperRow, ...] = (
    PaperRow("magsat-ukf-12s", "magsat", "UKF 12 s", "magsat", None, 2.0, criterion="magsat"),
    PaperRow("magsat-ukf-60s", "magsat", "UKF 60 s", "magsat", None, 3.0, criterion="magsat", sample_every=5,
             overrides=(("acquisition_underweight", 2.0),)),
    PaperRow("magsat-ekf-12s", "magsat", "EKF 12 s", "magsat", None, 4.0, filter_type="ekf",
             criterion="magsat_ekf"),
    PaperRow("magsat-ekf-60s", "magsat", "EKF 60 s", "magsat", None, None, filter_type="ekf",
             criterion="magsat_ekf", sample_every=5, overrides=(("acquisition_underweight", 2.0),)),
)

#: Fig. 1 / Table 2 at 400 km for the other dynamic models: paper avg (max), km.
FIG1_CASES: dict[str, tuple[float, float]] = {"A": (1.94, 2.83), "B": (4.29, 6.02), "C": (4.35, 5.67),
                                              "D": (1.05, 2.82), "E": (0.71, 1.79)}

_ALL_ROWS = {r.id: r for r in ROWS + MAGSAT_ROWS}


# --------------------------------------------------------------------------------------------------
# verdicts and aggregation (pure functions; unit-tested)
# --------------------------------------------------------------------------------------------------


def format_overrides(overrides: dict[str, Any]) -> str:
    """``{"kappa": "3-L", "process_noise_acc_m_s2": 1e-05}`` → ``"kappa 3-L, process_noise_acc_m_s2 1e-05"``
    (numbers in ``%g``, ``None`` as "unset", anything else as written)."""
    return ", ".join(f"{k} {v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool)
                     else f"{k} unset" if v is None else f"{k} {v}" for k, v in overrides.items())


def _finite(x: Any) -> bool:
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
        if not (_finite(avg_km) and _finite(ref_avg_km)):
            return {"status": "fail", "reason": "missing result for this row or its reference row"}
        assert avg_km is not None and ref_avg_km is not None
        k = avg_km / ref_avg_km if ref_avg_km > 0 else math.inf
        ok = k >= BIAS_FACTOR
        return {"status": "pass" if ok else "fail",
                "reason": f"no-estimation/with-estimation = {k:.2f} ({'≥' if ok else '<'} {BIAS_FACTOR:g})"}
    if c == "ukf":
        if not (_finite(avg_km) and _finite(max_km)) or row.paper_avg_km is None or row.paper_max_km is None:
            return {"status": "fail", "reason": "missing result"}
        assert avg_km is not None and max_km is not None
        ra, rm = avg_km / row.paper_avg_km, max_km / row.paper_max_km
        ok_a, ok_m = ra <= AVG_FACTOR, rm <= MAX_FACTOR
        why = (f"avg {ra:.2f}× ({'≤' if ok_a else '>'} {AVG_FACTOR:g}), "
               f"max {rm:.2f}× ({'≤' if ok_m else '>'} {MAX_FACTOR:g})")
        return {"status": "pass" if ok_a and ok_m else "fail", "reason": why}
    if c == "magsat":
        if not _finite(max_km) or row.paper_max_km is None:
            return {"status": "fail", "reason": "missing result"}
        assert max_km is not None
        ok_t = _finite(time_to_5km_h) and float(time_to_5km_h) <= MAGSAT_ACQUIRE_H  # type: ignore[arg-type]
        rm = max_km / row.paper_max_km
        ok_m = rm <= MAX_FACTOR
        t5 = "never" if not _finite(time_to_5km_h) else f"{float(time_to_5km_h):.1f} h"  # type: ignore[arg-type]
        why = (f"< 5 km from {t5} ({'≤' if ok_t else '>'} {MAGSAT_ACQUIRE_H:g} h), "
               f"max 24–36 h {rm:.2f}× ({'≤' if ok_m else '>'} {MAX_FACTOR:g})")
        return {"status": "pass" if ok_t and ok_m else "fail", "reason": why}
    raise ValueError(f"unknown criterion {c!r}")


def _spread(values: Sequence[Any]) -> dict[str, Any]:
    """``{"mean", "min", "max", "n", "values"}`` of the finite values (None entries = failed runs)."""
    vals = [float(v) for v in values if _finite(v)]
    if not vals:
        return {"mean": None, "min": None, "max": None, "n": 0, "n_failed": len(values),
                "values": list(values)}
    return {"mean": sum(vals) / len(vals), "min": min(vals), "max": max(vals), "n": len(vals),
            "n_failed": len(values) - len(vals),
            "values": [None if not _finite(v) else float(v) for v in values]}


def aggregate_runs(row: PaperRow, runs: Sequence[dict[str, Any]], window: str = "main") -> dict[str, Any]:
    """Seed statistics of one row in one regime from its run records (:func:`run_job`).

    Every quantity over the seeds: ``avg_km`` (RSS mean), ``max_km``, ``sigma_pos_km`` (the filter's own
    mean √trace P_rr), R/A/C maxima, 3σ coverage, time to 5 km; ``nis_consistent`` "k/n";
    ``ratio_avg``/``ratio_max`` = mean / paper.
    """
    st = [r.get("stats", {}).get(window) or {} for r in runs]

    def col(key: str) -> list[Any]:
        return [s.get(key) for s in st]

    out: dict[str, Any] = {
        "seeds": [r["seed"] for r in runs],
        "window_h": st[0].get("window_h") if st and st[0] else None,
        "avg_km": _spread(col("rss_mean_km")),
        "max_km": _spread(col("rss_max_km")),
        "sigma_pos_km": _spread(col("sigma_pos_mean_km")),
        "radial_max_km": _spread(col("radial_max_km")),
        "along_max_km": _spread(col("along_max_km")),
        "cross_max_km": _spread(col("cross_max_km")),
        "coverage_radial": _spread(col("sigma_coverage_radial")),
        "coverage_along": _spread(col("sigma_coverage_along")),
        "coverage_cross": _spread(col("sigma_coverage_cross")),
        "nis_mean": _spread(col("nis_mean")),
        "time_to_5km_h": _spread(col("time_to_5km_h")),
        "first_below_5km_h": _spread(col("first_below_5km_h")),
        "nis_consistent": f"{sum(1 for s in st if s.get('nis_consistent'))}/{len(st)}",
        "errors": [r["error"] for r in runs if r.get("error")],
    }
    a, m = out["avg_km"]["mean"], out["max_km"]["mean"]
    out["ratio_avg"] = a / row.paper_avg_km if _finite(a) and row.paper_avg_km else None
    out["ratio_max"] = m / row.paper_max_km if _finite(m) and row.paper_max_km else None
    return out


# --------------------------------------------------------------------------------------------------
# scenarios, recordings and jobs
# --------------------------------------------------------------------------------------------------


def row_scenario(path: str | Path, *, seed: int | None = None, field_model: str | None = None,
                 filter_overrides: Iterable[tuple[str, Any]] = (), duration_h: float | None = None,
                 sample_interval_s: float | None = None, name_suffix: str = "") -> Any:
    """The scenario file with overrides, re-parsed (so every value is validated): ``sensor.seed``,
    ``filter.field_model``, further ``[filter]`` keys, the arc length, the cadence, a name suffix.
    Returns a :class:`hil.scenario.Scenario`."""
    from hil.scenario import load_scenario, parse_scenario

    sc = load_scenario(path)
    d = sc.to_dict()
    if seed is not None:
        d.setdefault("sensor", {})["seed"] = int(seed)
    if field_model is not None:
        d.setdefault("filter", {})["field_model"] = field_model
    for k, v in filter_overrides:
        d.setdefault("filter", {})[k] = v
    if duration_h is not None:
        d["duration_h"] = float(duration_h)
    if sample_interval_s is not None:
        d["sample_interval_s"] = float(sample_interval_s)
    if name_suffix:
        d["name"] = (d["name"] + name_suffix)[:64]
    return parse_scenario(d, source=f"{path} (hil paper overrides)")


def recording_key(scenario: Any) -> str:
    """What the recording depends on — everything but ``name`` and ``[filter]`` — hashed (12 hex digits).

    Rows that differ only in the filter (UKF/EKF, bias estimation on/off, regime) share a recording.
    """
    d = scenario.to_dict()
    d.pop("name", None)
    d.pop("filter", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class RunSpec:
    """One estimation run inside a job.

    ``kind``: ``"row"`` (a §6 row), ``"case"`` (Fig. 1 Cases A–D), ``"smoother"`` (Table 2 600 km with
    the RTS smoother), ``"literal"`` (the paper's tuning), ``"bound"`` (no process noise),
    ``"magsat"``.  ``scenario_toml``: the full scenario (the filter reads only its
    ``[filter]``, epoch, cadence and name).  ``windows``: name → (a, b) h.  ``sample_every``: use the
    job's decimated recording.
    """

    row_id: str
    kind: str
    regime: str
    seed: int
    filter_type: str
    scenario_toml: str
    windows: tuple[tuple[str, tuple[float, float]], ...]
    sample_every: int = 1
    case: str = "E"

    @property
    def tag(self) -> str:
        """File-name tag: ``<row>__<kind/case>__<regime>__s<seed>``."""
        k = self.kind if self.kind != "case" else f"case{self.case}"
        return f"{self.row_id}__{k}__{self.regime}__s{self.seed}"


@dataclass(frozen=True)
class Job:
    """One recording (generated, or an existing directory) and the runs made on it.

    ``source``: ``"generate"`` (``gen_toml`` → ``firmware-sim generate``) or ``"existing"`` (``rec_dir``).
    """

    key: str
    seed: int
    source: str
    gen_toml: str
    rec_dir: str
    work_dir: str
    runs: tuple[RunSpec, ...]
    cost: float = 0.0


def _windows(row: PaperRow, quick: bool, duration_h: float) -> tuple[tuple[str, tuple[float, float]], ...]:
    if quick:
        w = (duration_h / 2.0, duration_h)
        return (("main", w),)
    main = MAGSAT_WINDOW_H if row.table == "magsat" else WINDOW_H
    out: list[tuple[str, tuple[float, float]]] = [("main", main)]
    if row.table == "magsat":
        out.append(("w20_48", WINDOW_H))
    if row.paper_window_h is not None:
        out.append(("paper_window", row.paper_window_h))
    return tuple(out)


def plan_jobs(rows: Sequence[PaperRow], seeds: Sequence[int], regimes: Sequence[str], work_dir: str | Path, *,
              quick: bool = False, fig_cases: bool = True, smoother: bool = True,
              literal: bool = True, bound: bool = True) -> list[Job]:
    """The jobs for ``rows`` × ``seeds`` × ``regimes`` (one job per recording and seed), longest first.

    ``literal``: also run every row that has :attr:`PaperRow.literal` with the paper's own tuning (paper
    regime, every seed; reported beside the row, not judged).  ``bound``: also run every
    :func:`has_bound` row with :data:`BOUND_OVERRIDES` (paper regime, every seed; reported).

    Fig. 1's Cases A–D ride on the table2-400km job of the first seed (paper regime), the smoother on
    every table2-600km paper-regime job; MAGSAT rows give one job per seed (the recording for
    :data:`MAGSAT_RECORDING_SEED`, regenerated for the others) with the decimated 60 s runs in it.
    """
    work = Path(work_dir)
    dur = QUICK_DURATION_H if quick else None
    groups: dict[tuple[str, int], dict[str, Any]] = {}
    for row in rows:
        if row.table == "magsat":
            continue
        for seed in seeds:
            for regime in regimes:
                sc = row_scenario(row.scenario_path, seed=seed, field_model=REGIME_FIELD[regime],
                                  filter_overrides=row.overrides + REGIME_OVERRIDES.get(regime, ()),
                                  duration_h=dur, name_suffix=f"-s{seed}-{regime}")
                key = recording_key(sc)
                g = groups.setdefault((key, seed), {"gen": sc, "runs": []})
                wins = _windows(row, quick, sc.duration_h)
                g["runs"].append(RunSpec(row.id, "row", regime, seed, row.filter_type, sc.to_toml(), wins))
                if smoother and row.id == "table2-600km" and regime == "paper":
                    g["runs"].append(RunSpec(row.id, "smoother", regime, seed, row.filter_type, sc.to_toml(),
                                             wins))
                for kind, extra in _side_runs(row, literal, bound) if regime == "paper" else ():
                    xs = row_scenario(row.scenario_path, seed=seed, field_model=REGIME_FIELD[regime],
                                      filter_overrides=row.overrides + extra, duration_h=dur,
                                      name_suffix=f"-{kind}-s{seed}")
                    g["runs"].append(RunSpec(row.id, kind, regime, seed, row.filter_type, xs.to_toml(), wins))
                if fig_cases and row.id == "table2-400km" and regime == "paper" and seed == seeds[0]:
                    for case in ("A", "B", "C", "D"):
                        cs = row_scenario(row.scenario_path, seed=seed, field_model=REGIME_FIELD[regime],
                                          filter_overrides=(("dynamics", case),), duration_h=dur,
                                          name_suffix=f"-case{case}-s{seed}")
                        g["runs"].append(RunSpec(row.id, "case", regime, seed, "ukf", cs.to_toml(), wins,
                                                 case=case))
    jobs: list[Job] = []
    for (key, seed), g in groups.items():
        sc = g["gen"]
        n_samples = sc.duration_h * 3600.0 / sc.sample_interval_s
        cost = n_samples * sum(3.0 if r.filter_type == "ukf" else 1.0 for r in g["runs"])
        jobs.append(Job(key, seed, "generate", sc.to_toml(), str(work / f"rec-{key}-s{seed}"),
                        str(work), tuple(g["runs"]), cost))
    mrows = [r for r in rows if r.table == "magsat"]
    if mrows:
        mseeds = [MAGSAT_RECORDING_SEED] + [s for s in seeds if s != MAGSAT_RECORDING_SEED]
        for seed in mseeds:
            runs: list[RunSpec] = []
            base = None
            for row in mrows:
                sc = row_scenario(row.scenario_path, seed=seed, filter_overrides=(("type", row.filter_type),)
                                  + row.overrides, duration_h=dur, name_suffix=f"-{row.id[7:]}-s{seed}")
                if row.sample_every != 1:
                    sc = row_scenario(row.scenario_path, seed=seed,
                                      filter_overrides=(("type", row.filter_type),) + row.overrides,
                                      duration_h=dur, name_suffix=f"-{row.id[7:]}-s{seed}",
                                      sample_interval_s=sc.sample_interval_s * row.sample_every)
                if base is None:
                    base = row_scenario(row.scenario_path, seed=seed, duration_h=dur)
                runs.append(RunSpec(row.id, "magsat", "realistic", seed, row.filter_type, sc.to_toml(),
                                    _windows(row, quick, sc.duration_h), sample_every=row.sample_every))
            assert base is not None
            existing = seed == MAGSAT_RECORDING_SEED and not quick
            n_samples = base.duration_h * 3600.0 / base.sample_interval_s
            cost = n_samples * sum((3.0 if r.filter_type == "ukf" else 1.0) / r.sample_every for r in runs)
            jobs.append(Job(f"magsat-{recording_key(base)}", seed, "existing" if existing else "generate",
                            base.to_toml(), str(MAGSAT_RECORDING) if existing
                            else str(work / f"rec-magsat-{recording_key(base)}-s{seed}"), str(work),
                            tuple(runs), cost))
    jobs.sort(key=lambda j: -j.cost)
    return jobs


def decimate_recording(src_dir: str | Path, dst_dir: str | Path, every: int,
                       scenario_toml: str | None = None) -> int:
    """Keep every ``every``-th sample of a recording (a 12 s recording becomes 60 s with ``every = 5``).

    The samples are decoded (:class:`hil.can.codec.SampleAssembler`), every ``every``-th kept,
    given consecutive counters (as a sensor sampling at the longer interval would send them) and
    re-encoded; ``truth.csv`` keeps the matching rows (one per sample).  ``scenario_toml`` (text) is
    written as the new ``scenario.toml`` (default: a copy).  Returns the number of samples kept.
    """
    from hil.can.candump import write_log
    from hil.can.codec import MagSample, SampleAssembler, encode_stream
    from hil.io.frames_source import iter_frames

    src, dst = Path(src_dir), Path(dst_dir)
    dst.mkdir(parents=True, exist_ok=True)
    asm = SampleAssembler(timeout_s=None)
    samples: list[MagSample] = []
    for t, fid, data in iter_frames(src / "frames.log"):
        samples.extend(ev for ev in asm.push(fid, data, timestamp=t) if isinstance(ev, MagSample))
    samples.extend(ev for ev in asm.close() if isinstance(ev, MagSample))
    kept = [s.replace(counter=i & 0xFF) for i, s in enumerate(samples[::every])]
    write_log(dst / "frames.log", encode_stream(kept))
    lines = (src / "truth.csv").read_text(encoding="ascii").splitlines()
    rows = lines[1:]
    if len(rows) != len(samples):
        raise DataError(f"{src}: truth.csv has {len(rows)} rows for {len(samples)} samples")
    (dst / "truth.csv").write_text("\n".join([lines[0], *rows[::every]]) + "\n", encoding="ascii")
    if scenario_toml is None:
        shutil.copyfile(src / "scenario.toml", dst / "scenario.toml")
    else:
        (dst / "scenario.toml").write_text(scenario_toml, encoding="utf-8")
    return len(kept)


# --------------------------------------------------------------------------------------------------
# running (inside a worker process)
# --------------------------------------------------------------------------------------------------


class TrackSink:
    """Pipeline sink keeping the error track in memory: per error record ``t_h``, ``rss_km``,
    ``rsw_km`` (3,), ``sig3_km`` (3,) and the filter's ``sigma_pos_km`` = √trace P_rr of the same state,
    plus B* and the bias estimates (for Fig. 3).  Put it among the sinks the truth sink feeds
    (:func:`hil.estimate.estimate` ``extra_sinks`` does that)."""

    def __init__(self) -> None:
        self.t_h: list[float] = []
        self.rss_km: list[float] = []
        self.rsw_km: list[Any] = []
        self.sig3_km: list[Any] = []
        self.sigma_pos_km: list[float] = []
        self.bias_nT: list[Any] = []
        self.bstar: list[float] = []
        self._sigma = math.nan
        self._bias: Any = ()
        self._bstar = math.nan

    # the Sink interface, duck-typed (hil.pipeline.Sink: every hook optional)
    def on_frame(self, rec: Any) -> None: ...
    def on_sample(self, rec: Any) -> None: ...
    def on_reject(self, rec: Any) -> None: ...
    def on_residual(self, rec: Any) -> None: ...
    def on_truth(self, rec: Any) -> None: ...
    def on_health(self, rec: Any) -> None: ...
    def close(self) -> None: ...

    def on_state(self, rec: Any) -> None:
        self._sigma = rec.sigma_pos_m / 1000.0
        self._bias = tuple(float(b) for b in rec.bias_nT)
        self._bstar = math.nan if rec.bstar_m2_kg is None else float(rec.bstar_m2_kg)

    def on_error(self, rec: Any) -> None:
        self.t_h.append(rec.t_s / 3600.0)
        self.rss_km.append(rec.rss_km)
        self.rsw_km.append(rec.rsw_km)
        self.sig3_km.append(rec.sigma3_rsw_km)
        self.sigma_pos_km.append(self._sigma)
        self.bias_nT.append(self._bias)
        self.bstar.append(self._bstar)

    def arrays(self) -> dict[str, Any]:
        """The track as numpy arrays (``float32`` except time)."""
        import numpy as np

        n_b = len(self.bias_nT[0]) if self.bias_nT else 0
        return {"t_h": np.asarray(self.t_h, dtype=np.float64),
                "rss_km": np.asarray(self.rss_km, dtype=np.float32),
                "rsw_km": np.asarray(self.rsw_km, dtype=np.float32).reshape(-1, 3),
                "sig3_km": np.asarray(self.sig3_km, dtype=np.float32).reshape(-1, 3),
                "sigma_pos_km": np.asarray(self.sigma_pos_km, dtype=np.float32),
                "bias_nT": np.asarray(self.bias_nT, dtype=np.float32).reshape(len(self.t_h), n_b),
                "bstar": np.asarray(self.bstar, dtype=np.float32)}


def _note(text: str) -> None:
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _generate(toml_text: str, out_dir: Path) -> float:
    """``firmware-sim generate`` in a subprocess (hil never imports the truth models); wall time, s."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sc_file = out_dir.parent / f"{out_dir.name}.scenario.toml"
    sc_file.write_text(toml_text, encoding="utf-8")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "firmware_sim.cli", "generate", str(sc_file), "--out",
                           str(out_dir), "--quiet"], capture_output=True, text=True, check=False)
    sc_file.unlink(missing_ok=True)
    if proc.returncode != 0:
        raise DataError(f"firmware-sim generate failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    return time.perf_counter() - t0


def _window_mean(t_h: Any, values: Any, window: tuple[float, float]) -> float | None:
    import numpy as np

    w = (t_h >= window[0]) & (t_h <= window[1]) & np.isfinite(values)
    return float(np.mean(values[w])) if w.any() else None


Windows = Sequence[tuple[str, tuple[float, float]]]


def _stats(mcap: Path, arrays: dict[str, Any], windows: Windows) -> dict[str, Any]:
    from hil.io.jsonable import to_jsonable
    from hil.review import review_stats

    out: dict[str, Any] = {}
    for name, win in windows:
        s = review_stats(mcap, win)
        s.pop("file", None)
        s["sigma_pos_mean_km"] = _window_mean(arrays["t_h"], arrays["sigma_pos_km"], win)
        out[name] = to_jsonable(s)
    return out


def _smooth(rec_dir: Path, scenario: Any, windows: Windows) -> dict[str, Any]:
    """Filter + unscented RTS smoother over one recording (the pipeline driven directly, history on)."""
    import numpy as np

    from hil.estimation.setup import build_filter
    from hil.estimation.smoother import UnscentedRTSSmoother
    from hil.io.frames_source import iter_frames
    from hil.io.truth import TruthSink, TruthTable
    from hil.pipeline import Pipeline

    t0 = time.perf_counter()
    bundle = build_filter(scenario)
    bundle.filter.record_history = True
    table = TruthTable.from_csv(rec_dir / "truth.csv")
    track = TrackSink()
    truth_sink = TruthSink(table, [track])  # type: ignore[list-item]
    pipe = Pipeline(bundle, scenario, [track, truth_sink], rx_is_mission_time=True)  # type: ignore[list-item]
    pipe.run(iter_frames(rec_dir / "frames.log"))
    t_filter = time.perf_counter() - t0
    hist = bundle.filter.history()
    sm = UnscentedRTSSmoother().smooth(hist)
    t_smooth = time.perf_counter() - t0 - t_filter
    unix = bundle.unix_from_t_s(sm.t_s)
    lay = bundle.layout
    t_h, rss, sig = [], [], []
    for k in range(sm.t_s.size):
        got = table.state_at(float(unix[k]))
        if got is None:
            continue
        r_true = got[0]
        t_h.append(sm.t_s[k] / 3600.0)
        rss.append(float(np.linalg.norm(sm.x[k, lay.r] - r_true)) / 1000.0)
        sig.append(math.sqrt(max(float(np.trace(sm.P[k, lay.r, lay.r])), 0.0)) / 1000.0)
    ts, rs, ss = np.asarray(t_h), np.asarray(rss), np.asarray(sig)
    fa = track.arrays()
    out: dict[str, Any] = {"filter_wall_s": t_filter, "smoother_wall_s": t_smooth, "n_steps": len(hist.steps),
                           "track": {"t_h": ts, "rss_km": rs.astype(np.float32),
                                     "sigma_pos_km": ss.astype(np.float32)},
                           "filter_track": fa}
    for name, win in windows:
        w = (ts >= win[0]) & (ts <= win[1])
        wf = (fa["t_h"] >= win[0]) & (fa["t_h"] <= win[1])
        f_avg = float(np.mean(fa["rss_km"][wf])) if wf.any() else None
        s_avg = float(np.mean(rs[w])) if w.any() else None
        out[name] = {"window_h": list(win), "filter_avg_km": f_avg,
                     "filter_max_km": float(np.max(fa["rss_km"][wf])) if wf.any() else None,
                     "smoother_avg_km": s_avg, "smoother_max_km": float(np.max(rs[w])) if w.any() else None,
                     "smoother_sigma_pos_km": float(np.mean(ss[w])) if w.any() else None,
                     "filter_sigma_pos_km": float(np.mean(fa["sigma_pos_km"][wf])) if wf.any() else None,
                     "ratio": s_avg / f_avg if s_avg is not None and f_avg else None}
        f_sig, s_sig = out[name]["filter_sigma_pos_km"], out[name]["smoother_sigma_pos_km"]
        out[name]["sigma_ratio"] = s_sig / f_sig if s_sig is not None and f_sig else None
    return out


def _save_track(work: Path, tag: str, arrays: dict[str, Any]) -> str:
    import numpy as np

    d = work / "tracks"
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"{tag}.npz"
    np.savez_compressed(p, **arrays)
    return str(p.relative_to(work))


def _one_run(spec: RunSpec, rec_dir: Path, work: Path) -> dict[str, Any]:
    from hil.estimate import estimate
    from hil.scenario import parse_scenario

    res: dict[str, Any] = {"row_id": spec.row_id, "kind": spec.kind, "regime": spec.regime, "seed": spec.seed,
                           "filter_type": spec.filter_type, "case": spec.case, "tag": spec.tag}
    t0 = time.perf_counter()
    sc_file = work / f"{spec.tag}.scenario.toml"
    sc_file.write_text(spec.scenario_toml, encoding="utf-8")
    if spec.kind == "smoother":
        scenario = parse_scenario(spec.scenario_toml, source=spec.tag)
        sm = _smooth(rec_dir, scenario, spec.windows)
        tr = sm.pop("track")
        res["track_file"] = _save_track(work, spec.tag, {**tr, **{f"filter_{k}": v for k, v in
                                                                sm.pop("filter_track").items()}})
        res["smoother"] = sm
        sc_file.unlink(missing_ok=True)
        res["wall_s"] = time.perf_counter() - t0
        return res
    mcap = work / f"{spec.tag}.mcap"
    track = TrackSink()
    try:
        est = estimate(rec_dir, scenario_path=sc_file, mcap_path=mcap, rrd_path=None, progress=None,
                       extra_sinks=(track,))
        arrays = track.arrays()
        res["stats"] = _stats(mcap, arrays, spec.windows)
        res["estimate_wall_s"] = est.wall_time_s
        res["counters"] = est.summary.get("counters", {})
        res["transitions"] = est.summary.get("transitions", [])
        res["track_file"] = _save_track(work, spec.tag, arrays)
    finally:
        mcap.unlink(missing_ok=True)
        sc_file.unlink(missing_ok=True)
    res["wall_s"] = time.perf_counter() - t0
    return res


def _summary_line(r: dict[str, Any]) -> str:
    if r.get("error"):
        return f"ERROR {r['error'][:200]}"
    if r["kind"] == "smoother":
        s = r["smoother"].get("main", {})
        return (f"filter avg {s.get('filter_avg_km') or math.nan:.3f} km, smoother avg "
                f"{s.get('smoother_avg_km') or math.nan:.3f} km")
    s = r["stats"]["main"]
    t5 = s.get("time_to_5km_h")
    return (f"avg {s.get('rss_mean_km') or math.nan:.3f} max {s.get('rss_max_km') or math.nan:.3f} km, "
            f"σ_pos {s.get('sigma_pos_mean_km') or math.nan:.3f} km, t<5km "
            f"{'—' if t5 is None else f'{t5:.1f} h'}")


def run_job(job: Job) -> dict[str, Any]:
    """Make (or take) the job's recording, run its estimates, delete what it generated.

    Returns ``{"key", "seed", "generate_wall_s", "runs": [run record, ...]}``; a failing run is a
    record with ``"error"`` (the others go on).
    """
    work = Path(job.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    rec = Path(job.rec_dir)
    out: dict[str, Any] = {"key": job.key, "seed": job.seed, "generate_wall_s": 0.0, "runs": []}
    made: list[Path] = []
    try:
        if job.source == "generate":
            out["generate_wall_s"] = _generate(job.gen_toml, rec)
            made.append(rec)
        decimated: dict[int, Path] = {}
        for spec in job.runs:
            t0 = time.perf_counter()
            src = rec
            try:
                if spec.sample_every != 1:
                    if spec.sample_every not in decimated:
                        d = work / f"{rec.name}-every{spec.sample_every}-s{job.seed}"
                        decimate_recording(rec, d, spec.sample_every)
                        decimated[spec.sample_every] = d
                        made.append(d)
                    src = decimated[spec.sample_every]
                r = _one_run(spec, src, work)
            except Exception as exc:  # a failing run is reported, the table goes on
                r = {"row_id": spec.row_id, "kind": spec.kind, "regime": spec.regime, "seed": spec.seed,
                     "filter_type": spec.filter_type, "case": spec.case, "tag": spec.tag,
                     "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}
            out["runs"].append(r)
            extra = spec.case if spec.kind == "case" else ""
            what = spec.row_id + ("" if spec.kind == "row" else f" [{spec.kind}{extra}]")
            _note(f"hil paper: {what} {spec.regime} seed {spec.seed} {spec.filter_type}: {_summary_line(r)} "
                  f"({r['wall_s']:.1f} s)")
    except Exception as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
        _note(f"hil paper: job {job.key} seed {job.seed} failed: {out['error']}")
    finally:
        for p in made:
            shutil.rmtree(p, ignore_errors=True)
    return out


# --------------------------------------------------------------------------------------------------
# results: aggregation, JSON, markdown
# --------------------------------------------------------------------------------------------------


def _git_commit() -> str | None:
    try:
        p = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                           text=True, check=False, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() or None if p.returncode == 0 else None


def _machine() -> dict[str, Any]:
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
    out_rows: list[dict[str, Any]] = []
    paper_avg: dict[str, float | None] = {}
    for row in rows:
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
            if not rr:
                continue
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
            entry["regimes"][regime] = agg
        for kind, extra in _side_runs(row, True, True):
            side = by.get((row.id, kind, "paper"), [])
            if side:
                sa = aggregate_runs(row, side)
                sa["overrides"] = dict(extra)
                sa["runs"] = [{k: r.get(k) for k in ("seed", "stats", "wall_s", "error")} for r in side]
                entry[kind] = sa
        judged = entry["regimes"].get("realistic" if row.table == "magsat" else "paper")
        if judged:
            paper_avg[row.id] = judged["avg_km"]["mean"]
        entry["_judged"] = judged
        out_rows.append(entry)
    for entry in out_rows:
        row = _ALL_ROWS[entry["id"]]
        judged = entry.pop("_judged")
        if judged is None:
            entry["verdict"] = {"status": "not run", "reason": "no paper-regime run"}
            continue
        entry["verdict"] = verdict(row, judged["avg_km"]["mean"], judged["max_km"]["mean"],
                                   ref_avg_km=paper_avg.get(row.ref) if row.ref else None,
                                   time_to_5km_h=judged["time_to_5km_h"]["max"] if row.table == "magsat"
                                   else None)
        if quick:
            entry["verdict"]["note"] = "--quick: short arcs, not comparable with the paper"
    smoother = [{"seed": r["seed"], **r["smoother"], "track_file": r.get("track_file")}
                for r in runs if r["kind"] == "smoother" and not r.get("error")]
    sm_summary: dict[str, Any] | None = None
    if smoother:
        ratios = [s["main"]["ratio"] for s in smoother]
        sm_summary = {"row": "table2-600km", "regime": "paper", "target_ratio": SMOOTHER_TARGET,
                      "filter_avg_km": _spread([s["main"]["filter_avg_km"] for s in smoother]),
                      "smoother_avg_km": _spread([s["main"]["smoother_avg_km"] for s in smoother]),
                      "smoother_max_km": _spread([s["main"]["smoother_max_km"] for s in smoother]),
                      "ratio": _spread(ratios),
                      "sigma_ratio": _spread([s["main"].get("sigma_ratio") for s in smoother]),
                      "status": "pass" if all(_finite(x) and x <= SMOOTHER_TARGET for x in ratios)
                      else "fail",
                      "runs": smoother}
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
    per_row: dict[str, float] = {}
    for row in rows:
        w = [r["wall_s"] for r in runs if r["row_id"] == row.id and r["kind"] in ("row", "magsat")]
        if w:
            per_row[row.id] = sum(w) / len(w)
    timing: dict[str, Any] = {"wall_s": wall_s, "jobs": jobs, "n_runs": len(runs),
                              "generate_s_total": sum(j.get("generate_wall_s", 0.0) for j in job_results),
                              "run_s_total": sum(r.get("wall_s", 0.0) for r in runs),
                              "per_row_mean_run_s": per_row}
    counts: dict[str, int] = {}
    for e in out_rows:
        counts[e["verdict"]["status"]] = counts.get(e["verdict"]["status"], 0) + 1
    return {"format": RESULTS_FORMAT, "git_commit": git_commit or _git_commit(), "machine": _machine(),
            "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "settings": {"seeds": list(seeds), "regimes": list(regimes), "quick": quick,
                         "window_h": [QUICK_DURATION_H / 2, QUICK_DURATION_H] if quick else list(WINDOW_H),
                         "magsat_window_h": [QUICK_DURATION_H / 2, QUICK_DURATION_H] if quick
                         else list(MAGSAT_WINDOW_H), "magsat_seeds": sorted(
                             {r["seed"] for r in runs if r["kind"] == "magsat"}),
                         "criteria": {"avg_factor": AVG_FACTOR, "max_factor": MAX_FACTOR,
                                      "bias_factor": BIAS_FACTOR, "magsat_acquire_h": MAGSAT_ACQUIRE_H,
                                      "smoother_target": SMOOTHER_TARGET}},
            "verdict_counts": counts, "rows": out_rows, "smoother": sm_summary, "fig1_cases": cases,
            "timing": timing, "job_errors": [j["error"] for j in job_results if j.get("error")]}


def _f(x: Any, spec: str = ".2f") -> str:
    return "–" if not _finite(x) else format(float(x), spec)


def _ms(s: dict[str, Any], spec: str = ".2f") -> str:
    """``mean [min–max]`` of a :func:`_spread` dict."""
    if not s or s.get("mean") is None:
        return "–"
    if s["n"] == 1:
        return _f(s["mean"], spec)
    return f"{_f(s['mean'], spec)} [{_f(s['min'], spec)}–{_f(s['max'], spec)}]"


def _cov(a: dict[str, Any]) -> str:
    return "/".join(_f(a[k]["mean"], ".2f") for k in ("coverage_radial", "coverage_along", "coverage_cross"))


def _paper(row: dict[str, Any]) -> str:
    p = row["paper"]
    if p["avg_km"] is None:
        return f"max ≈ {_f(p['max_km'])}" if p["max_km"] is not None else "(worse than UKF)"
    return f"{_f(p['avg_km'])} ({_f(p['max_km'])})"


def render_markdown(res: dict[str, Any]) -> str:
    """The tables of ``results.md`` (also printed by ``hil paper``)."""
    st = res["settings"]
    L: list[str] = [
        "# `hil paper`: Roh, Park & Choi (2007) reproduced",
        "",
        f"commit `{res.get('git_commit')}` · {res['created_utc']} · {res['machine'].get('cpu')} "
        f"({res['machine'].get('cpu_count')} cores) · seeds {st['seeds']} · wall "
        f"{res['timing']['wall_s'] / 60.0:.1f} min with {res['timing']['jobs']} jobs"
        + (" · **--quick (short arcs: not comparable with the paper)**" if st["quick"] else ""),
        "",
        f"Window {st['window_h'][0]:g}–{st['window_h'][1]:g} h (MAGSAT maxima: "
        f"{st['magsat_window_h'][0]:g}–{st['magsat_window_h'][1]:g} h). avg = mean RSS position error, max = "
        "maximum RSS, km; ours = mean over seeds [min–max]; ratio = ours/paper; σ_pos = the filter's own "
        "mean √trace P_rr; 3σ cov = fraction of samples with |error| ≤ 3σ (radial/along/cross); NIS ok = "
        "seeds whose mean NIS lies in its 95 % interval. Verdict (paper regime, UKF): avg ≤ "
        f"{st['criteria']['avg_factor']:g}× and max ≤ {st['criteria']['max_factor']:g}× paper; bias row: "
        f"no-estimation ≥ {st['criteria']['bias_factor']:g}× with-estimation; EKF: info.",
        "",
        f"Verdicts: {', '.join(f'{k} {v}' for k, v in sorted(res['verdict_counts'].items()))}.",
        "",
    ]
    for regime, title in (("paper", "Paper regime (filter IGRF9 vs truth IGRF10)"),
                          ("realistic", "Realistic regime (filter IGRF8 vs truth IGRF10)"),
                          ("consider", "Realistic regime with consider parameters (filter IGRF8 + Schmidt "
                                       "consider on the degree-1–2 Gauss coefficients, σ 3 nT)")):
        rows = [r for r in res["rows"] if regime in r["regimes"] and r["table"] != "magsat"]
        if not rows:
            continue
        L += [f"## {title}", ""]
        head = ("| row | paper avg (max) | ours avg | ours max | ratio avg / max | σ_pos | 3σ cov R/A/C "
                "| NIS ok |")
        sep = "|---|---|---|---|---|---|---|---|"
        if regime == "paper":
            head += " verdict |"
            sep += "---|"
        L += [head, sep]
        for r in rows:
            a = r["regimes"][regime]
            line = (f"| {r['id']} ({r['label']}) | {_paper(r)} | {_ms(a['avg_km'])} | {_ms(a['max_km'])} | "
                    f"{_f(a['ratio_avg'])} / {_f(a['ratio_max'])} | {_ms(a['sigma_pos_km'])} | {_cov(a)} | "
                    f"{a['nis_consistent']} |")
            if regime == "paper":
                v = r["verdict"]
                line += f" **{v['status']}**: {v['reason']} |"
            L.append(line)
        L.append("")
    t5 = [r for r in res["rows"] if r["table"] == "table5"]
    if t5:
        L += ["## Table 5: max radial / along / cross, km (mean over seeds)", "",
              "| row | paper R/A/C | ours paper regime | ours realistic | ours consider |",
              "|---|---|---|---|---|"]
        for r in t5:
            pr = r["paper"]["rac_max_km"]
            cells = []
            for regime in ("paper", "realistic", "consider"):
                a = r["regimes"].get(regime)
                keys = ("radial_max_km", "along_max_km", "cross_max_km")
                cells.append("–" if a is None else "/".join(_f(a[k]["mean"]) for k in keys))
            prs = "/".join(_f(x) for x in pr) if pr else "–"
            L.append(f"| {r['id']} | {prs} | {cells[0]} | {cells[1]} | {cells[2]} |")
        L.append("")
    pw = [r for r in res["rows"] if r["paper"]["window_h"] and "paper" in r["regimes"]
          and "paper_window" in r["regimes"]["paper"]]
    if pw:
        L += ["## In the paper's own window (reported, not judged)", "",
              "| row | window h | paper avg (max) | ours avg | ours max | realistic avg | realistic max |",
              "|---|---|---|---|---|---|---|"]
        for r in pw:
            a = r["regimes"]["paper"]["paper_window"]
            b = r["regimes"].get("realistic", {}).get("paper_window") or {}
            w = r["paper"]["window_h"]
            L.append(f"| {r['id']} | {w[0]:g}–{w[1]:g} | {_paper(r)} | {_ms(a['avg_km'])} | "
                     f"{_ms(a['max_km'])} | "
                     f"{_ms(b.get('avg_km', {}))} | {_ms(b.get('max_km', {}))} |")
        L.append("")
    lit = [r for r in res["rows"] if r.get("literal") and "paper" in r["regimes"]]
    if lit:
        L += ["## Tables 2–4 with the paper's literal tuning (paper regime; reported, not judged)", "",
              "The scenario files use P0 = 100 km / 100 m/s (Tables 2 and 4; the paper: 30 km / 30 m/s) and "
              "σ_w per RSW axis from the gravity Case E leaves out (the paper: isotropic 1e-5 m/s²); the "
              "reasons are in each file's header; Table 3 also runs in acquisition mode with underweighting. "
              "These runs put the paper's values back on the same recordings (and Table 3's acquisition "
              "mode off).", "",
              "| row | paper avg (max) | literal: overrides | literal avg | literal max | σ_pos "
              "| 3σ cov R/A/C | ours (scenario file) avg / max |", "|---|---|---|---|---|---|---|---|"]
        for r in lit:
            a = r["literal"]
            b = r["regimes"]["paper"]
            ov = format_overrides(a["overrides"])
            L.append(f"| {r['id']} | {_paper(r)} | {ov} | {_ms(a['avg_km'])} | {_ms(a['max_km'])} | "
                     f"{_ms(a['sigma_pos_km'])} | {_cov(a)} | {_f(b['avg_km']['mean'])} / "
                     f"{_f(b['max_km']['mean'])} |")
        L.append("")
    bd = [r for r in res["rows"] if r.get("bound") and "paper" in r["regimes"]]
    if bd:
        L += ["## Information bound (paper regime; reported, not judged)", "",
              "The same filter, recording and P0 with no process noise ("
              + format_overrides(dict(BOUND_OVERRIDES)) + "): its σ_pos is then the linearised Bayesian "
              "Cramér–Rao bound of the row, i.e. what these |B| samples can give with perfect dynamics, "
              "for any estimator.  An unbiased estimator at the bound has a mean RSS of about 0.8–0.9 × "
              "σ_pos (0.8 when one axis dominates).  Its own avg shows what dropping the process noise "
              "costs against a truth the filter's dynamics do not match.", "",
              "| row | paper avg (max) | ours avg | ours σ_pos | bound σ_pos | paper avg / bound "
              "| ours avg / bound | bound run avg |", "|---|---|---|---|---|---|---|---|"]
        for r in bd:
            a = r["bound"]
            b = r["regimes"]["paper"]
            sb = a["sigma_pos_km"]["mean"]
            pr = r["paper"]["avg_km"]
            ok = _finite(sb) and sb > 0.0
            L.append(f"| {r['id']} | {_paper(r)} | {_f(b['avg_km']['mean'])} | "
                     f"{_f(b['sigma_pos_km']['mean'])} | {_ms(a['sigma_pos_km'])} | "
                     f"{_f(pr / sb if ok and pr is not None else None)} | "
                     f"{_f(b['avg_km']['mean'] / sb if ok and _finite(b['avg_km']['mean']) else None)} | "
                     f"{_ms(a['avg_km'])} |")
        L.append("")
    mg = [r for r in res["rows"] if r["table"] == "magsat" and r["regimes"]]
    if mg:
        L += ["## MAGSAT-like recording (realistic by construction: filter IGRF3 vs DGRF1980 + crustal + "
              "external + jumps; ~1000 km / 1 km/s initial error)", "",
              f"Seeds {st['magsat_seeds']} ({MAGSAT_RECORDING_SEED} = the shipped recording, Fig. 5).", "",
              "| row | paper | < 5 km for good from, h (recording; seeds) | first < 5 km, h (seeds) | "
              "max 24–36 h (recording; seeds) | avg 20–48 h | σ_pos 24–36 h | 3σ cov R/A/C | verdict |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in mg:
            a = r["regimes"]["realistic"]
            rec = a.get("recording") or {}
            t5 = a["time_to_5km_h"]
            t5s = "" if t5["n"] == len(a["seeds"]) else f" ({t5['n_failed']} never)"
            pre = "t<5 km ≤ 12 h; " if r["filter"] == "ukf" and "12" in r["id"] else ""
            L.append(f"| {r['id']} | {pre}{_paper(r)} | {_f(rec.get('time_to_5km_h'), '.1f')}; "
                     f"{_ms(t5, '.1f')}{t5s} | {_ms(a.get('first_below_5km_h') or {}, '.1f')} | "
                     f"{_f(rec.get('rss_max_km'))}; {_ms(a['max_km'])} | {_ms(a['w20_48']['avg_km'])} | "
                     f"{_ms(a['sigma_pos_km'])} | {_cov(a)} | **{r['verdict']['status']}**: "
                     f"{r['verdict']['reason']} |")
        L.append("")
    sm = res.get("smoother")
    if sm:
        L += ["## Unscented RTS smoother (table2-600km, paper regime)", "",
              "σ ratio = the smoother's mean √trace P_rr over the filter's (their own covariances).  For a "
              "filter whose error matches its σ, the smoothed covariance combines the forward filter's with "
              "the backward prediction's, which is no smaller; in a steady state that bounds the σ ratio "
              "near 1/√2 ≈ 0.71, so an error ratio far below it needs a filter that is worse than its own "
              "σ says.", "",
              "| filter avg | smoother avg | smoother max | smoother/filter | σ ratio | target | status |",
              "|---|---|---|---|---|---|---|",
              f"| {_ms(sm['filter_avg_km'], '.3f')} | {_ms(sm['smoother_avg_km'], '.3f')} | "
              f"{_ms(sm['smoother_max_km'], '.3f')} | {_ms(sm['ratio'])} | "
              f"{_ms(sm.get('sigma_ratio') or {})} | ≤ {sm['target_ratio']:g} | **{sm['status']}** |", ""]
    if res.get("fig1_cases"):
        L += ["## Table 2 at 400 km, other dynamic models (Fig. 1; seed "
              f"{res['fig1_cases'][0]['seed']}, paper regime)", "",
              "| case | paper avg (max) | ours avg (max) | σ_pos |", "|---|---|---|---|"]
        e_row = next((r for r in res["rows"] if r["id"] == "table2-400km" and "paper" in r["regimes"]), None)
        for c in res["fig1_cases"]:
            L.append(f"| {c['case']} | {_f(c['paper_avg_km'])} ({_f(c['paper_max_km'])}) | {_f(c['avg_km'])} "
                     f"({_f(c['max_km'])}) | {_f(c['sigma_pos_km'])} |")
        if e_row is not None:
            s0 = e_row["regimes"]["paper"]["runs"][0]
            s = (s0.get("stats") or {}).get("main") or {}
            L.append(f"| E | 0.71 (1.79) | {_f(s.get('rss_mean_km'))} ({_f(s.get('rss_max_km'))}) | "
                     f"{_f(s.get('sigma_pos_mean_km'))} |")
        L.append("")
    tm = res["timing"]
    L += ["## Timing", "",
          f"{tm['n_runs']} runs, wall {tm['wall_s']:.0f} s with {tm['jobs']} jobs; recordings generated in "
          f"{tm['generate_s_total']:.0f} s, estimates {tm['run_s_total']:.0f} s (CPU-serial sums).", ""]
    errs = [e for r in res["rows"] for a in r["regimes"].values() for e in a.get("errors", [])]
    errs += res.get("job_errors", [])
    if errs:
        L += ["## Errors", ""] + [f"- {e}" for e in errs] + [""]
    figs = res.get("figures") or []
    if figs:
        L += ["## Figures", ""] + [f"![{Path(f).stem}]({Path(f).name})" for f in figs] + [""]
    return "\n".join(L)


# --------------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------------


def _load(path: str | None, work: Path | None = None) -> dict[str, Any] | None:
    """A saved track: ``path`` as results.json holds it, relative to the work directory ``work``."""
    import numpy as np

    if not path:
        return None
    full = Path(path) if work is None else Path(work) / path
    if not full.is_file():
        return None
    with np.load(full) as z:
        return {k: z[k] for k in z.files}


def _track_of(res: dict[str, Any], row_id: str, regime: str = "paper",
              seed: int | None = None, work: Path | None = None) -> dict[str, Any] | None:
    row = next((r for r in res["rows"] if r["id"] == row_id), None)
    if row is None or regime not in row["regimes"]:
        return None
    runs = row["regimes"][regime]["runs"]
    if not runs:
        return None
    run = next((r for r in runs if r["seed"] == seed), runs[0]) if seed is not None else runs[0]
    return _load(run.get("track_file"), work)


def draw_figures(res: dict[str, Any], out_dir: str | Path, work: Path | None = None) -> list[str]:
    """Figs. 1–5 of the paper from the saved tracks (seed 1 / the MAGSAT recording) under the work
    directory ``work`` (default :func:`_default_work`); returns the PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    work = _default_work() if work is None else Path(work)
    made: list[str] = []
    styles = [("k", "-"), ("0.45", "--"), ("k", ":"), ("0.3", "-."), ("0.6", "-")]

    def finish(fig: Any, ax: Any, name: str, log: bool = True) -> None:
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("time (h)")
        ax.set_xlim(0, 48)
        ax.grid(True, which="both", lw=0.3, color="0.85")
        ax.legend(fontsize=8, loc="upper right", frameon=False)
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=120)
        plt.close(fig)
        made.append(str(p))

    # Fig. 1: Cases A–E at 400 km
    tracks = {c["case"]: _load(c.get("track_file"), work) for c in res.get("fig1_cases", [])}
    tracks["E"] = _track_of(res, "table2-400km", work=work)
    if any(v is not None for v in tracks.values()):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for (case, tr), (col, ls) in zip(sorted(tracks.items()), styles, strict=False):
            if tr is not None:
                ax.plot(tr["t_h"], tr["rss_km"], color=col, ls=ls, lw=1.0, label=f"Case {case}")
        if tracks["E"] is not None:
            te = tracks["E"]
            ax.plot(te["t_h"], te["sigma_pos_km"], color="k", lw=0.4, label="σ_pos (Case E)")
        ax.set_ylabel("RSS position error (km)")
        ax.set_title("Fig. 1: Cases A–E, 400 km, i 98.3° (paper regime, seed 1)", fontsize=9)
        finish(fig, ax, "fig1_cases_400km.png")
    # Fig. 2: inclinations
    inc = [(i, _track_of(res, f"table3-i{i}", work=work)) for i in (0, 30, 60, 90)]
    if any(t is not None for _, t in inc):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for (i, tr), (col, ls) in zip(inc, styles, strict=False):
            if tr is not None:
                ax.plot(tr["t_h"], tr["rss_km"], color=col, ls=ls, lw=1.0, label=f"i = {i}°")
                ax.plot(tr["t_h"], tr["sigma_pos_km"], color=col, ls=ls, lw=0.35)
        ax.set_ylabel("RSS position error (km)")
        ax.set_title("Fig. 2: 400 km, e = 0 (thin: σ_pos; paper regime, seed 1)", fontsize=9)
        finish(fig, ax, "fig2_inclinations.png")
    # Fig. 3: bias estimation
    no = _track_of(res, "table4-bias50-noest", work=work)
    yes = _track_of(res, "table4-bias50-est", work=work)
    if no is not None or yes is not None:
        fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 5.6), sharex=True,
                                      gridspec_kw={"height_ratios": [2, 1]})
        if no is not None:
            ax.plot(no["t_h"], no["rss_km"], color="k", ls="-", lw=1.0, label="without bias estimation")
        if yes is not None:
            ax.plot(yes["t_h"], yes["rss_km"], color="0.45", ls="--", lw=1.0, label="with bias estimation")
            ax.plot(yes["t_h"], yes["sigma_pos_km"], color="0.45", lw=0.4, label="σ_pos (with)")
            if yes["bias_nT"].size:
                ax2.plot(yes["t_h"], yes["bias_nT"][:, 0], color="k", lw=1.0, label="estimated x bias")
                ax2.axhline(50.0, color="0.5", ls=":", lw=1.0, label="true bias 50 nT")
        ax.set_yscale("log")
        ax.set_ylabel("RSS position error (km)")
        ax.grid(True, which="both", lw=0.3, color="0.85")
        ax.legend(fontsize=8, frameon=False)
        ax.set_title("Fig. 3: 50 nT x-axis bias + 20 nT noise, 600 km (paper regime, seed 1)", fontsize=9)
        ax2.set_ylabel("bias (nT)")
        finish(fig, ax2, "fig3_bias.png", log=False)
    # Fig. 4: R/A/C at 40 s
    panels = [("table5-ekf-40s-equatorial", "EKF, i = 0°"), ("table5-ukf-40s-equatorial", "UKF, i = 0°"),
              ("table5-ekf-40s", "EKF, i = 98.3°"), ("table5-ukf-40s", "UKF, i = 98.3°")]
    trs = [(_track_of(res, rid, work=work), lab) for rid, lab in panels]
    if any(t is not None for t, _ in trs):
        fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
        for ax, (tr, lab) in zip(axes.ravel(), trs, strict=True):
            if tr is not None:
                comps = (("-", "radial"), (":", "along-track"), ("--", "cross-track"))
                for k, (ls, name) in enumerate(comps):
                    ax.plot(tr["t_h"], tr["rsw_km"][:, k], color="k", ls=ls, lw=0.9, label=name)
            ax.set_title(lab, fontsize=9)
            ax.set_ylim(-6, 6)
            ax.set_xlim(0, 48)
            ax.grid(True, lw=0.3, color="0.85")
            ax.set_ylabel("error (km)")
        axes[0, 0].legend(fontsize=7, frameon=False, loc="upper right")
        for ax in axes[1]:
            ax.set_xlabel("time (h)")
        fig.suptitle("Fig. 4: radial / along / cross-track errors at 40 s (paper regime, seed 1)",
                     fontsize=10)
        fig.tight_layout()
        p = out / "fig4_rac_40s.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        made.append(str(p))
    # Fig. 5: MAGSAT
    mg = [(rid, _track_of(res, rid, "realistic", MAGSAT_RECORDING_SEED, work=work)) for rid in
          ("magsat-ekf-12s", "magsat-ukf-12s", "magsat-ekf-60s", "magsat-ukf-60s")]
    if any(t is not None for _, t in mg):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        look = {"magsat-ekf-12s": ("0.55", "-"), "magsat-ukf-12s": ("0.55", "--"),
                "magsat-ekf-60s": ("k", "-"), "magsat-ukf-60s": ("k", "--")}
        for rid, tr in mg:
            if tr is not None:
                col, ls = look[rid]
                lab = rid.replace("magsat-", "").replace("-", " ").upper()
                ax.plot(tr["t_h"], tr["rss_km"], color=col, ls=ls, lw=1.0, label=lab)
        ukf = dict(mg)["magsat-ukf-12s"]
        if ukf is not None:
            ax.plot(ukf["t_h"], ukf["sigma_pos_km"], color="0.55", lw=0.4, label="σ_pos (UKF 12 S)")
        ax.axhline(5.0, color="0.7", lw=0.6, ls=":")
        ax.set_ylabel("RSS position error (km)")
        ax.set_title("Fig. 5: MAGSAT-like recording, IGRF3 filter (gray 12 s, black 60 s; dashed UKF)",
                     fontsize=9)
        finish(fig, ax, "fig5_magsat.png")
    return made


# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------


def select_rows(tables: Sequence[str], ids: Sequence[str] | None = None) -> list[PaperRow]:
    """The rows of the named tables (``all`` = every table), optionally only the given ids."""
    want = set(TABLES) if (not tables or "all" in tables) else set(tables)
    bad = want - set(TABLES)
    if bad:
        raise ConfigError(f"hil paper: unknown table(s) {', '.join(sorted(bad))}; allowed: "
                          f"{', '.join(TABLES)}, all")
    rows = [r for r in ROWS + MAGSAT_ROWS if r.table in want]
    if ids:
        unknown = set(ids) - set(_ALL_ROWS)
        if unknown:
            raise ConfigError(f"--rows: unknown row id(s) {', '.join(sorted(unknown))}; allowed: "
                              f"{', '.join(_ALL_ROWS)}", key="rows")
        rows = [r for r in ROWS + MAGSAT_ROWS if r.id in ids]
    return rows


def _default_work() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "magnav-hil" / "paper"


def register(subparsers: Any) -> None:
    """Add ``paper`` to the ``hil`` command line."""
    p = subparsers.add_parser("paper", help="reproduce the paper's tables side by side (both field regimes)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("tables", nargs="*", default=["all"], metavar="TABLE",
                   help=f"{' | '.join(TABLES)} | all (default all)")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3], help="sensor seeds (default 1 2 3)")
    p.add_argument("--regime", choices=("paper", "realistic", "consider", "both", "all"), default="all",
                   help="paper = filter IGRF9, realistic = IGRF8, consider = IGRF8 with consider "
                        "parameters; both = paper + realistic; all = the three (default all)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--jobs", type=int, default=None,
                   help="workers of the local dask cluster (default: the cores; 1 = in this process)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the jobs on a running dask scheduler, e.g. tcp://host:8786 (hil.campaign)")
    p.add_argument("--out", type=Path, default=Path("docs/paper"),
                   help="output directory (default docs/paper)")
    p.add_argument("--work", type=Path, default=None,
                   help="work directory for recordings, MCAPs and tracks "
                        "(default $XDG_CACHE_HOME/magnav-hil/paper)")
    p.add_argument("--rows", nargs="+", default=None, metavar="ID",
                   help="only these row ids (e.g. table2-600km)")
    p.add_argument("--no-figures", action="store_true", help="do not draw the PNG figures")
    p.add_argument("--no-extras", action="store_true",
                   help="skip the smoother, Fig. 1's Cases A–D, the information bound and the rows with the "
                        "paper's literal tuning")
    p.add_argument("--quick", action="store_true",
                   help=f"short arcs ({QUICK_DURATION_H:g} h; windows = second half) for tests and smoke "
                        "runs")
    p.add_argument("--figures-only", action="store_true",
                   help="redraw figures and results.md from OUT/results.json and the saved tracks")
    p.set_defaults(func=run)


def _write(res: dict[str, Any], out: Path, figures: bool, work: Path | None = None) -> str:
    out.mkdir(parents=True, exist_ok=True)
    if figures:
        res["figures"] = [Path(f).name for f in draw_figures(res, out, work)]
    md = render_markdown(res)
    (out / "results.json").write_text(json.dumps(res, indent=1, allow_nan=False, default=str) + "\n",
                                      encoding="utf-8")
    (out / "results.md").write_text(md + "\n", encoding="utf-8")
    return md


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil paper`` (module docstring)."""
    out = Path(args.out)
    work = Path(args.work) if args.work is not None else _default_work()
    if args.figures_only:
        raw_file = work / RAW_RESULTS
        f = out / "results.json"
        if raw_file.is_file():  # re-aggregate with this code (the runs are not repeated)
            res = _results_from_raw(json.loads(raw_file.read_text(encoding="utf-8")))
        elif f.is_file():
            res = json.loads(f.read_text(encoding="utf-8"))
        else:
            raise ConfigError(f"--figures-only: neither {raw_file} nor {f} found (run `hil paper` first)")
        print(_write(res, out, figures=not args.no_figures, work=work))
        return 0
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: need ≥ 1", key="jobs")
    if not args.seeds:
        raise ConfigError("--seeds: give at least one seed", key="seeds")
    rows = select_rows(args.tables, args.rows)
    regimes = REGIME_SETS.get(args.regime, (args.regime,))
    work.mkdir(parents=True, exist_ok=True)
    jobs = plan_jobs(rows, args.seeds, regimes, work, quick=args.quick, fig_cases=not args.no_extras,
                     smoother=not args.no_extras, literal=not args.no_extras,
                     bound=not args.no_extras)
    n_runs = sum(len(j.runs) for j in jobs)
    _note(f"hil paper: {len(rows)} rows, {len(jobs)} recordings, {n_runs} runs, {args.jobs} jobs; "
          f"work {work}")
    t0 = time.perf_counter()
    commit = _git_commit()
    from hil.campaign import run_campaign

    def describe(i: int, r: dict[str, Any]) -> str:
        failed = f" FAILED {r['error']}" if r.get("error") else ""
        return f"recording {r.get('key')} seed {r.get('seed')}{failed}"

    done = run_campaign(run_job, jobs, jobs=args.jobs, scheduler=args.scheduler, label="hil paper",
                        describe=describe)
    results = [r for r in done if r is not None]
    wall = time.perf_counter() - t0
    raw = {"tables": list(args.tables), "rows": args.rows, "seeds": list(args.seeds),
           "regimes": list(regimes), "quick": bool(args.quick), "wall_s": wall,
           "jobs": args.jobs or os.cpu_count() or 1, "scheduler": args.scheduler,
           "git_commit": commit, "job_results": results}
    (work / RAW_RESULTS).write_text(json.dumps(raw, default=str) + "\n", encoding="utf-8")
    res = _results_from_raw(raw)
    md = _write(res, out, figures=not args.no_figures, work=work)
    print(md)
    _note(f"hil paper: wrote {out / 'results.json'} and {out / 'results.md'} in {wall:.0f} s")
    return 0


def _results_from_raw(raw: dict[str, Any]) -> dict[str, Any]:
    """``results.json`` from the raw job results a run saved in the work directory."""
    rows = select_rows(raw["tables"], raw.get("rows"))
    return build_results(rows, raw["job_results"], seeds=raw["seeds"], regimes=raw["regimes"],
                         quick=raw["quick"], wall_s=raw["wall_s"], jobs=raw["jobs"],
                         git_commit=raw.get("git_commit"))

"""The paper's rows (docs/paper/README.md; Tables 2–5 and §III.E of Roh, Park & Choi 2007) and the settings
every part of ``hil paper`` shares.

A :class:`PaperRow` names a scenario file and the paper's numbers; :data:`ROWS` and :data:`MAGSAT_ROWS` are
every row in the paper's order.  Beside them: the statistics windows (h since the epoch), the done
criteria's factors, the filter field model of each regime, the ``[filter]`` overrides of the paper's
literal tuning and of the information bound, and where the scenarios, the MAGSAT recording and the work
files are.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

__all__ = [
    "WINDOW_H", "MAGSAT_WINDOW_H", "QUICK_DURATION_H", "AVG_FACTOR", "MAX_FACTOR", "BIAS_FACTOR",
    "MAGSAT_ACQUIRE_H", "SMOOTHER_TARGET", "REGIME_FIELD", "REGIME_OVERRIDES", "REGIME_SETS", "TABLES",
    "REPO_ROOT", "SCENARIO_DIR", "MAGSAT_RECORDING", "MAGSAT_RECORDING_SEED", "RESULTS_FORMAT", "RAW_RESULTS",
    "PaperRow", "LITERAL_T2_T4", "LITERAL_T3", "LITERAL_T5", "BOUND_OVERRIDES", "has_bound", "side_runs",
    "ROWS", "MAGSAT_ROWS", "FIG1_CASES", "ALL_ROWS", "select_rows", "default_work",
]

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
REPO_ROOT = Path(__file__).resolve().parents[2]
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
    (Tables 2–4: P0, σ_w and κ; the UKF rows of Table 5: the paper's Table 5 tuning); ``hil paper`` runs
    those too, beside.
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


#: The paper's own P0, σ_w and κ for Tables 2 and 4 (§III.A, §III.C) and Table 3 (§III.B), and its Table 5
#: tuning (§III.D), on top of scenario files whose ``[filter]`` is the minimal one (the derived preset fills
#: the tuning; Tables 2 and 4 keep the paper's start, P0 100 km / 100 m/s without acquisition).  ``None``
#: unsets a key (isotropic σ_w).
_ISOTROPIC: tuple[tuple[str, Any], ...] = (("process_noise_acc_rsw_m_s2", None),)
LITERAL_T2_T4: tuple[tuple[str, Any], ...] = (("tuning", "paper"), ("sigma_position_km", 30.0),
                                              ("sigma_velocity_m_s", 30.0), ("process_noise_acc_m_s2", 1e-5),
                                              *_ISOTROPIC, ("kappa", "3-L"))
LITERAL_T3: tuple[tuple[str, Any], ...] = (("tuning", "paper"), ("sigma_position_km", 100.0),
                                           ("sigma_velocity_m_s", 100.0), ("process_noise_acc_m_s2", 1e-5),
                                           *_ISOTROPIC, ("kappa", "3-L"), ("acquisition", False))
LITERAL_T5: tuple[tuple[str, Any], ...] = (("tuning", "paper"), ("sigma_position_km", 3.0),
                                           ("sigma_velocity_m_s", 3.0), ("sigma_bstar", 0.001),
                                           ("bstar0", 0.01),
                                           ("process_noise_acc_m_s2", 1e-4), *_ISOTROPIC,
                                           ("process_noise_bstar", 1e-5), ("process_noise_bias_nT", 0.1),
                                           ("alpha", 1.0), ("beta", 2.0), ("kappa", "3-L"),
                                           ("gate_nis", math.inf))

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


def side_runs(row: PaperRow, literal: bool, bound: bool) -> list[tuple[str, tuple[tuple[str, Any], ...]]]:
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
                    filter_type=ft, criterion="ukf" if ft == "ukf" else "ekf", paper_rac_max_km=rac,
                    literal=LITERAL_T5 if ft == "ukf" else ())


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
    PaperRow("magsat-ukf-60s", "magsat", "UKF 60 s", "magsat", None, 3.0, criterion="magsat", sample_every=5),
    PaperRow("magsat-ekf-12s", "magsat", "EKF 12 s", "magsat", None, 4.0, filter_type="ekf",
             criterion="magsat_ekf"),
    PaperRow("magsat-ekf-60s", "magsat", "EKF 60 s", "magsat", None, None, filter_type="ekf",
             criterion="magsat_ekf", sample_every=5),
)

#: Fig. 1 / Table 2 at 400 km for the other dynamic models: paper avg (max), km.
FIG1_CASES: dict[str, tuple[float, float]] = {"A": (1.94, 2.83), "B": (4.29, 6.02), "C": (4.35, 5.67),
                                              "D": (1.05, 2.82), "E": (0.71, 1.79)}

#: Every row, MAGSAT's too, by id.
ALL_ROWS = {r.id: r for r in ROWS + MAGSAT_ROWS}


def select_rows(tables: Sequence[str], ids: Sequence[str] | None = None) -> list[PaperRow]:
    """The rows of the named tables (``all`` = every table), optionally only the given ids."""
    want = set(TABLES) if (not tables or "all" in tables) else set(tables)
    bad = want - set(TABLES)
    if bad:
        raise ConfigError(f"hil paper: unknown table(s) {', '.join(sorted(bad))}; allowed: "
                          f"{', '.join(TABLES)}, all")
    rows = [r for r in ROWS + MAGSAT_ROWS if r.table in want]
    if ids:
        unknown = set(ids) - set(ALL_ROWS)
        if unknown:
            raise ConfigError(f"--rows: unknown row id(s) {', '.join(sorted(unknown))}; allowed: "
                              f"{', '.join(ALL_ROWS)}", key="rows")
        rows = [r for r in ROWS + MAGSAT_ROWS if r.id in ids]
    return rows


def default_work() -> Path:
    """The default work directory: ``$XDG_CACHE_HOME/magnav-hil/paper`` (``~/.cache`` without it)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "magnav-hil" / "paper"

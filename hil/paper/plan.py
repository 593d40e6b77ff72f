"""Planning ``hil paper``: each row's scenario with its overrides, the recordings the rows share, and the
jobs (one recording and the estimation runs made on it).

A recording depends on the truth and sensor sections and the seed only (:func:`recording_key`), so rows
that differ only in the filter share one; :func:`plan_jobs` groups the runs by recording and seed.
Recordings that differ only in the sensor (another seed, another noise) share their truth orbit: the
campaign's generators keep it in the work directory's :data:`TRUTH_CACHE_DIR`
(``firmware-sim generate --truth-cache``), removed before and after each campaign.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.paper.rows import (
    MAGSAT_RECORDING,
    MAGSAT_RECORDING_SEED,
    MAGSAT_WINDOW_H,
    QUICK_DURATION_H,
    REGIME_FIELD,
    REGIME_OVERRIDES,
    WINDOW_H,
    PaperRow,
    side_runs,
)

__all__ = ["TRUTH_CACHE_DIR", "row_scenario", "recording_key", "RunSpec", "Job", "plan_jobs"]

#: The work directory's directory of propagated truth orbits (``firmware-sim generate --truth-cache``).
TRUTH_CACHE_DIR = "truth-cache"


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
    """The jobs for ``rows`` × ``seeds`` × ``regimes`` (one job per recording and seed): seed by seed,
    longest first within a seed, so that the recordings of a later seed find their truth orbit
    propagated (:data:`TRUTH_CACHE_DIR`).

    ``literal``: also run every row that has :attr:`PaperRow.literal` with the paper's own tuning (paper
    regime, every seed; reported beside the row, not judged).  ``bound``: also run every
    :func:`~hil.paper.rows.has_bound` row with :data:`~hil.paper.rows.BOUND_OVERRIDES` (paper regime, every
    seed; reported).

    Fig. 1's Cases A–D ride on the table2-400km job of the first seed (paper regime), the smoother on
    every table2-600km paper-regime job; MAGSAT rows give one job per seed (the recording for
    :data:`~hil.paper.rows.MAGSAT_RECORDING_SEED`, regenerated for the others) with the decimated 60 s runs
    in it.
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
                g["runs"] += _row_runs(row, sc, seed, regime, dur, _windows(row, quick, sc.duration_h),
                                       cases=fig_cases and seed == seeds[0], smoother=smoother,
                                       literal=literal, bound=bound)
    jobs = [Job(key, seed, "generate", g["gen"].to_toml(), str(work / f"rec-{key}-s{seed}"), str(work),
                tuple(g["runs"]), _cost(g["gen"], g["runs"])) for (key, seed), g in groups.items()]
    mrows = [r for r in rows if r.table == "magsat"]
    if mrows:
        mseeds = [MAGSAT_RECORDING_SEED] + [s for s in seeds if s != MAGSAT_RECORDING_SEED]
        jobs += [_magsat_job(mrows, seed, work, quick, dur) for seed in mseeds]
    rank = {seed: i for i, seed in enumerate(dict.fromkeys([MAGSAT_RECORDING_SEED, *seeds]))}
    jobs.sort(key=lambda j: (rank[j.seed], -j.cost))
    return jobs


def _row_runs(row: PaperRow, sc: Any, seed: int, regime: str, dur: float | None,
              wins: tuple[tuple[str, tuple[float, float]], ...], *, cases: bool, smoother: bool,
              literal: bool, bound: bool) -> list[RunSpec]:
    """The runs of one row, seed and regime on its recording: the row's own (scenario ``sc``), then in
    the paper regime the smoother, the side runs and Fig. 1's Cases A–D where asked for."""

    def variant(overrides: tuple[tuple[str, Any], ...], tag: str) -> str:
        return row_scenario(row.scenario_path, seed=seed, field_model=REGIME_FIELD[regime],
                            filter_overrides=overrides, duration_h=dur,
                            name_suffix=f"-{tag}-s{seed}").to_toml()

    runs = [RunSpec(row.id, "row", regime, seed, row.filter_type, sc.to_toml(), wins)]
    if regime != "paper":
        return runs
    if smoother and row.id == "table2-600km":
        runs.append(RunSpec(row.id, "smoother", regime, seed, row.filter_type, sc.to_toml(), wins))
    for kind, extra in side_runs(row, literal, bound):
        runs.append(RunSpec(row.id, kind, regime, seed, row.filter_type, variant(row.overrides + extra, kind),
                            wins))
    if cases and row.id == "table2-400km":
        runs += [RunSpec(row.id, "case", regime, seed, "ukf", variant((("dynamics", case),), f"case{case}"),
                         wins, case=case) for case in ("A", "B", "C", "D")]
    return runs


def _magsat_job(mrows: Sequence[PaperRow], seed: int, work: Path, quick: bool, dur: float | None) -> Job:
    """The MAGSAT job of one seed: the shipped recording (its own seed, full length) or a regenerated one,
    and every MAGSAT row's run on it (the 60 s rows at their decimated cadence)."""
    runs: list[RunSpec] = []
    for row in mrows:
        overrides = (("type", row.filter_type),) + row.overrides
        sc = row_scenario(row.scenario_path, seed=seed, filter_overrides=overrides, duration_h=dur,
                          name_suffix=f"-{row.id[7:]}-s{seed}")
        if row.sample_every != 1:
            sc = row_scenario(row.scenario_path, seed=seed, filter_overrides=overrides, duration_h=dur,
                              name_suffix=f"-{row.id[7:]}-s{seed}",
                              sample_interval_s=sc.sample_interval_s * row.sample_every)
        runs.append(RunSpec(row.id, "magsat", "realistic", seed, row.filter_type, sc.to_toml(),
                            _windows(row, quick, sc.duration_h), sample_every=row.sample_every))
    base = row_scenario(mrows[0].scenario_path, seed=seed, duration_h=dur)
    key = recording_key(base)
    existing = seed == MAGSAT_RECORDING_SEED and not quick
    rec_dir = MAGSAT_RECORDING if existing else work / f"rec-magsat-{key}-s{seed}"
    return Job(f"magsat-{key}", seed, "existing" if existing else "generate", base.to_toml(), str(rec_dir),
               str(work), tuple(runs), _cost(base, runs))


def _cost(scenario: Any, runs: Sequence[RunSpec]) -> float:
    """A job's estimated cost: the recording's samples × the runs' weights (a UKF 3, an EKF 1, each over
    its decimation factor)."""
    n_samples = scenario.duration_h * 3600.0 / scenario.sample_interval_s
    return n_samples * sum((3.0 if r.filter_type == "ukf" else 1.0) / r.sample_every for r in runs)

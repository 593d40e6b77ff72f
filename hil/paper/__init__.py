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
2. runs :func:`hil.estimate.estimate` — the service's own pipeline — with a :class:`TrackSink` that keeps
   the error track in memory and a :class:`hil.review.ReviewSink` that keeps the messages ``hil review``
   reads (no MCAP is written);
3. takes the statistics of :func:`hil.review.review_stats` (the same numbers as ``hil review`` of the
   run's MCAP, :func:`hil.review.stats_of_topics`) over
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
  5th sample (re-encoded with consecutive counters, as a 60 s sensor would send them), with the
  recording's own ``[filter]`` unchanged (docs/robust-defaults.md measures it against the
  ``acquisition.underweight = 2.0`` the 60 s rows once set).
* Realistic-regime rows are reported, never judged (the paper has no such numbers).

Extras
------
* Smoother: on Table 2, 600 km (paper regime) the unscented RTS smoother
  (:class:`hil.estimation.smoother.UnscentedRTSSmoother`) runs over the filter's recorded history
  (:func:`hil.estimation.setup.build_filter`, ``record_history`` switched on, driven by the same
  :class:`hil.pipeline.Pipeline`); its average RSS over 20–48 h is compared with the filter's
  (target ≤ 0.5 ×), and so are their own covariances (the σ ratio).
* Literal tuning: every row of Tables 2–4 and the UKF rows of Table 5 also run with the paper's own
  tuning on top of their scenario files (:data:`LITERAL_T2_T4`, :data:`LITERAL_T3`, :data:`LITERAL_T5`;
  paper regime, every seed; reported, not judged).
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
printed), the PNGs.  Work files (recordings while needed, the error tracks as
``.npz`` for ``--figures-only``) go to ``--work`` (default ``$XDG_CACHE_HOME/magnav-hil/paper``).

``--quick`` shortens every arc to :data:`QUICK_DURATION_H` h and moves every window to its second half
(for tests and smoke runs; the numbers then mean nothing against the paper).
"""

from __future__ import annotations

from hil.paper.cli import register, run
from hil.paper.figures import draw_figures
from hil.paper.jobs import TrackSink, Windows, decimate_recording, run_job
from hil.paper.markdown import format_overrides, render_markdown
from hil.paper.plan import Job, RunSpec, plan_jobs, recording_key, row_scenario
from hil.paper.results import aggregate_runs, build_results, verdict
from hil.paper.rows import (
    AVG_FACTOR,
    BIAS_FACTOR,
    BOUND_OVERRIDES,
    FIG1_CASES,
    LITERAL_T2_T4,
    LITERAL_T3,
    LITERAL_T5,
    MAGSAT_ACQUIRE_H,
    MAGSAT_RECORDING,
    MAGSAT_RECORDING_SEED,
    MAGSAT_ROWS,
    MAGSAT_WINDOW_H,
    MAX_FACTOR,
    QUICK_DURATION_H,
    RAW_RESULTS,
    REGIME_FIELD,
    REGIME_OVERRIDES,
    REGIME_SETS,
    REPO_ROOT,
    RESULTS_FORMAT,
    ROWS,
    SCENARIO_DIR,
    SMOOTHER_TARGET,
    TABLES,
    WINDOW_H,
    PaperRow,
    has_bound,
    select_rows,
)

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
    "BOUND_OVERRIDES",
    "LITERAL_T2_T4",
    "LITERAL_T3",
    "LITERAL_T5",
    "REGIME_OVERRIDES",
    "REGIME_SETS",
    "REPO_ROOT",
    "SCENARIO_DIR",
    "MAGSAT_RECORDING",
    "MAGSAT_RECORDING_SEED",
    "RESULTS_FORMAT",
    "RAW_RESULTS",
    "Windows",
    "has_bound",
    "select_rows",
    "format_overrides",
]

"""The ``hil paper`` command line: its options, the run over a campaign of jobs, and the outputs
(``results.json``, ``results.md``, the figures) in ``--out``.

``--figures-only`` repeats no run: it re-aggregates the raw job results the last run left in the work
directory (or, without them, takes ``results.json`` as it is) and writes the outputs again.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.paper.figures import draw_figures
from hil.paper.jobs import note, run_job
from hil.paper.markdown import render_markdown
from hil.paper.plan import TRUTH_CACHE_DIR, plan_jobs
from hil.paper.results import build_results, head_commit
from hil.paper.rows import QUICK_DURATION_H, RAW_RESULTS, REGIME_SETS, TABLES, default_work, select_rows

__all__ = ["register", "run", "results_from_raw"]


def register(subparsers: Any) -> None:
    """Add ``paper`` to the ``hil`` command line (its description: the :mod:`hil.paper` docstring)."""
    from hil import paper

    p = subparsers.add_parser("paper", help="reproduce the paper's tables side by side (both field regimes)",
                              description=paper.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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
                   help="work directory for recordings and error tracks "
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
    """Write the figures (if ``figures``), ``results.json`` and ``results.md`` to ``out``; returns the
    Markdown."""
    out.mkdir(parents=True, exist_ok=True)
    if figures:
        res["figures"] = [Path(f).name for f in draw_figures(res, out, work)]
    md = render_markdown(res)
    (out / "results.json").write_text(json.dumps(res, indent=1, allow_nan=False, default=str) + "\n",
                                      encoding="utf-8")
    (out / "results.md").write_text(md + "\n", encoding="utf-8")
    return md


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil paper`` (the :mod:`hil.paper` docstring)."""
    out = Path(args.out)
    work = Path(args.work) if args.work is not None else default_work()
    if args.figures_only:
        raw_file = work / RAW_RESULTS
        f = out / "results.json"
        if raw_file.is_file():  # re-aggregate with this code (the runs are not repeated)
            res = results_from_raw(json.loads(raw_file.read_text(encoding="utf-8")))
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
    note(f"hil paper: {len(rows)} rows, {len(jobs)} recordings, {n_runs} runs; work {work}")
    t0 = time.perf_counter()
    commit = head_commit()
    from hil.campaign import run_campaign

    def describe(i: int, r: dict[str, Any]) -> str:
        failed = f" FAILED {r['error']}" if r.get("error") else ""
        return f"recording {r.get('key')} seed {r.get('seed')}{failed}"

    truth_cache = work / TRUTH_CACHE_DIR  # this campaign's truth orbits only (never an older version's)
    shutil.rmtree(truth_cache, ignore_errors=True)
    try:
        done = run_campaign(run_job, jobs, jobs=args.jobs, scheduler=args.scheduler, label="hil paper",
                            describe=describe)
    finally:
        shutil.rmtree(truth_cache, ignore_errors=True)
    results = [r for r in done if r is not None]
    wall = time.perf_counter() - t0
    raw = {"tables": list(args.tables), "rows": args.rows, "seeds": list(args.seeds),
           "regimes": list(regimes), "quick": bool(args.quick), "wall_s": wall,
           "jobs": args.jobs or os.cpu_count() or 1, "scheduler": args.scheduler,
           "git_commit": commit, "job_results": results}
    (work / RAW_RESULTS).write_text(json.dumps(raw, default=str) + "\n", encoding="utf-8")
    res = results_from_raw(raw)
    md = _write(res, out, figures=not args.no_figures, work=work)
    print(md)
    note(f"hil paper: wrote {out / 'results.json'} and {out / 'results.md'} in {wall:.0f} s")
    return 0


def results_from_raw(raw: dict[str, Any]) -> dict[str, Any]:
    """``results.json`` from the raw job results a run saved in the work directory."""
    rows = select_rows(raw["tables"], raw.get("rows"))
    return build_results(rows, raw["job_results"], seeds=raw["seeds"], regimes=raw["regimes"],
                         quick=raw["quick"], wall_s=raw["wall_s"], jobs=raw["jobs"],
                         git_commit=raw.get("git_commit"))

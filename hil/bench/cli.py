"""``hil bench`` on the command line: one run of every benchmark (:func:`run_bench`), printed as a table
or a JSON object, and written as the page docs/reference/benchmarks.md (:mod:`hil.bench.report`) —
from the run, or from a recorded run's JSON without measuring anything."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from hil.bench.campaign import campaign_throughput
from hil.bench.figures import BENCH_KEYS, TARGETS, default_recording, machine_info, met
from hil.bench.filters import filter_costs
from hil.bench.offline import estimate_timing
from hil.bench.report import format_table, write_page
from hil.bench.service import service_bench

__all__ = ["load_result", "measuring_command", "register", "run", "run_bench"]


def run_bench(rec_dir: str | Path | None = None, *, quick: bool = False, service: bool = True,
              work_dir: str | Path | None = None, n_samples: int | None = None, repeats: int | None = None,
              progress: TextIO | None = None) -> dict[str, Any]:
    """Everything of docs/reference/benchmarks.md in one run; returns the ``--json`` object
    (:data:`~hil.bench.figures.BENCH_KEYS` always present, ``None`` where a figure could not be
    measured, with the reason in ``notes``; ``date_utc`` the run's start, ISO 8601 UTC)."""
    d = Path(rec_dir) if rec_dir is not None else default_recording()
    result: dict[str, Any] = dict.fromkeys(BENCH_KEYS)
    notes: list[str] = []
    result["machine"] = machine_info()
    result["date_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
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
        say("campaign throughput (sweep runs on a local dask cluster and one after the other) ...")
        camp = campaign_throughput(work / "campaign", quick=quick)
        result.update(camp)
        if "campaign_error" in camp:
            notes.append(f"campaign: {camp['campaign_error']}")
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
    result["targets"] = {k: {"target": f"{op} {v:g}", "met": met(result.get(k), op, v)}
                         for k, (op, v) in TARGETS.items()}
    result["notes"] = notes
    result["bench_wall_s"] = time.perf_counter() - w0
    return result


def measuring_command(args: argparse.Namespace) -> str:
    """The ``hil bench`` command line of ``args`` with the options that change what is measured."""
    parts = ["hil", "bench"]
    if args.quick:
        parts.append("--quick")
    if args.recording is not None:
        parts += ["--recording", str(args.recording)]
    if args.no_service:
        parts.append("--no-service")
    if args.samples is not None:
        parts += ["--samples", str(args.samples)]
    if args.repeats is not None:
        parts += ["--repeats", str(args.repeats)]
    return " ".join(parts)


def load_result(path: str | Path) -> dict[str, Any]:
    """A ``hil bench --json`` object from a file; :class:`~hil.errors.ConfigError` when it is not one."""
    from hil.errors import ConfigError

    try:
        r = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a hil bench --json file ({exc})", key="from-json") from exc
    if not isinstance(r, dict) or not any(k in r for k in BENCH_KEYS):
        raise ConfigError(f"{path}: not a hil bench --json object (none of its keys)", key="from-json")
    return r


def register(subparsers: Any) -> None:
    """Add ``bench`` to the ``hil`` command line."""
    import hil.bench

    p = subparsers.add_parser("bench", help="benchmarks against peers (docs/reference/benchmarks.md)",
                              description=hil.bench.__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--page", type=Path, default=None, metavar="PATH",
                   help="also write the Markdown page of the figures (docs/reference/benchmarks.md): "
                        "targets and verdicts, peers, machine, date, command")
    p.add_argument("--from-json", type=Path, default=None, metavar="FILE",
                   help="measure nothing: report the figures of a recorded --json output (with --page: "
                        "write its page)")
    p.add_argument("--quick", action="store_true", help="short version (< 60 s; numbers extrapolated)")
    p.add_argument("--recording", type=Path, default=None,
                   help="recording directory (default: the shipped one)")
    p.add_argument("--out", type=Path, default=None,
                   help="keep the work files (MCAP, logs) in this directory")
    p.add_argument("--no-service", action="store_true", help="skip the hil serve benchmarks")
    p.add_argument("--samples", type=int, default=None, help="samples per filter-cost pass")
    p.add_argument("--repeats", type=int, default=None, help="filter-cost passes (the minimum is reported)")
    p.set_defaults(func=run)


def _measure(args: argparse.Namespace) -> dict[str, Any]:
    from hil.errors import ConfigError

    rec = args.recording if args.recording is not None else default_recording()
    if not (Path(rec) / "frames.log").is_file() or not (Path(rec) / "scenario.toml").is_file():
        raise ConfigError(f"{rec}: not a recording directory (frames.log and scenario.toml)", key="recording")
    res = run_bench(rec, quick=args.quick, service=not args.no_service, work_dir=args.out,
                    n_samples=args.samples, repeats=args.repeats, progress=sys.stderr)
    res["command"] = measuring_command(args)
    return res


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil bench``."""
    from hil.errors import ConfigError

    if args.from_json is not None:
        measuring = [o for o, on in (("--quick", args.quick), ("--recording", args.recording is not None),
                                     ("--out", args.out is not None), ("--no-service", args.no_service),
                                     ("--samples", args.samples is not None),
                                     ("--repeats", args.repeats is not None)) if on]
        if measuring:
            raise ConfigError(f"--from-json measures nothing: {', '.join(measuring)} do not apply",
                              key="from-json")
        res = load_result(args.from_json)
    else:
        res = _measure(args)
    if args.json:
        print(json.dumps(res, default=str, allow_nan=True))
    else:
        print(format_table(res))
    if args.page is not None:
        write_page(res, args.page)
        print(f"hil bench: wrote {args.page}", file=sys.stderr)
    return 0

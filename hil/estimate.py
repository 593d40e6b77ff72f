"""``hil estimate DIR``: the service's pipeline, offline, straight from a recording's ``frames.log``::

    hil estimate DIR [--scenario F] [--out D] [--mcap F] [--rrd F] [--no-mcap] [--no-rrd]
                     [--no-truth] [--quiet] [--json]
    hil estimate RUN.mcap [--scenario F] [--smooth] [same options]

With ``RUN.mcap`` (a recorded service run) the filter is re-run on its ``/can/frames`` in the order
and with the receive times the service saw, and its ``/truth/state`` when present; the scenario is
``--scenario`` (another filter or tuning on the same pass) or the one the recording names.  Outputs
default to ``RUN.estimate.mcap`` / ``RUN.estimate.rrd`` beside it.  ``--smooth`` adds the unscented
RTS smoother's track (:func:`smooth_outputs`): ``/smooth/state``, ``/smooth/error`` and the Rerun
entities ``smooth/rss_km``, ``error/{axis}/smoothed_km``.

Reads ``DIR/scenario.toml`` (or ``--scenario``), ``DIR/frames.log`` and, unless ``--no-truth``,
``DIR/truth.csv`` when present; builds the scenario's filter (:func:`hil.estimation.setup.build_filter`)
and runs the same :class:`hil.pipeline.Pipeline` that ``hil serve`` runs live (docs/design.md, layer rule 4),
with
the MCAP and Rerun sinks and, with a truth, the output-side error comparison.

Outputs: ``run.mcap`` and ``run.rrd`` in ``--out`` (default: the recording directory itself, next to
the frames they came from); ``--mcap``/``--rrd`` name a file explicitly and win over ``--out``.
A progress line goes to stderr (samples/s, ETA) unless ``--quiet``; the summary goes to stdout
(``--json``: one JSON object).  A bad scenario or a missing input is a
:class:`~hil.errors.ConfigError` (exit 2 via the CLI).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from hil.errors import ConfigError

__all__ = ["EstimateResult", "estimate", "estimate_mcap", "make_progress_sink", "register", "run",
           "smooth_outputs"]


@dataclass
class EstimateResult:
    """What :func:`estimate` did: counts, errors, paths and timings."""

    scenario: str
    summary: dict[str, Any]
    mcap_path: Path | None
    rrd_path: Path | None
    wall_time_s: float
    final_error: dict[str, float] | None = None
    error_stats: dict[str, float] = field(default_factory=dict)


def _fmt_eta(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def make_progress_sink(total_samples: int, stream: TextIO, interval_s: float = 0.25) -> Any:
    """A :class:`hil.pipeline.Sink` drawing a one-line progress bar (built here so that importing this
    module, which ``hil --help`` does, stays free of numpy)."""
    from hil.pipeline import Sink, StateRecord

    class ProgressSink(Sink):
        """A one-line progress bar on ``stream``: done/total samples, samples/s, ETA."""

        def __init__(self) -> None:
            self.total = max(int(total_samples), 1)
            self.n = 0
            self.t0 = time.monotonic()
            self.t_last = 0.0
            self.width = 28

        def on_state(self, rec: StateRecord) -> None:
            self.n += 1
            now = time.monotonic()
            if now - self.t_last >= interval_s:
                self.t_last = now
                self._draw(now)

        def _draw(self, now: float) -> None:
            el = max(now - self.t0, 1e-9)
            rate = self.n / el
            frac = min(self.n / self.total, 1.0)
            eta = (self.total - self.n) / rate if rate > 0 else math.inf
            bar = "#" * int(frac * self.width)
            stream.write(f"\rhil estimate [{bar:<{self.width}}] {frac * 100:5.1f}% {self.n}/{self.total} "
                         f"samples {rate:7.1f}/s ETA {_fmt_eta(eta)} ")
            stream.flush()

        def close(self) -> None:
            self._draw(time.monotonic())
            stream.write("\n")
            stream.flush()

    return ProgressSink()


def _error_summary(errors: list[Any]) -> tuple[dict[str, float], dict[str, float]]:
    """The last error record's components and the RSS statistics [km] over all ``errors`` (error
    records, at least one): ``(final_error, error_stats)`` of :class:`EstimateResult`."""
    total = largest = 0.0
    for rec in errors:
        total += rec.rss_km
        largest = max(largest, rec.rss_km)
    rec = errors[-1]
    last = {"t_h": rec.t_s / 3600.0, "rss_km": rec.rss_km, "radial_km": float(rec.rsw_km[0]),
            "along_km": float(rec.rsw_km[1]), "cross_km": float(rec.rsw_km[2]),
            "sigma3_radial_km": float(rec.sigma3_rsw_km[0]),
            "sigma3_along_km": float(rec.sigma3_rsw_km[1]),
            "sigma3_cross_km": float(rec.sigma3_rsw_km[2])}
    return last, {"n": len(errors), "rss_mean_km_all": total / len(errors), "rss_max_km_all": largest}


def estimate(rec_dir: str | Path, *, scenario_path: str | Path | None = None,
             mcap_path: str | Path | None = None, rrd_path: str | Path | None = None, truth: bool = True,
             progress: TextIO | None = None,
             extra_sinks: tuple[Any, ...] = (), recording_id: str | None = None) -> EstimateResult:
    """Run the pipeline over ``rec_dir/frames.log`` (module docstring); ``None`` paths = no such output."""
    from hil.estimation.setup import build_filter
    from hil.io.frames_source import count_frames, iter_frames
    from hil.pipeline import Pipeline
    from hil.scenario import load_scenario
    from hil.serve.outputs import build_outputs

    d = Path(rec_dir)
    if not d.is_dir():
        raise ConfigError(f"{d}: not a recording directory (expected frames.log and scenario.toml in it)")
    frames = d / "frames.log"
    if not frames.is_file():
        raise ConfigError(f"{d}: no frames.log (make one with `firmware-sim generate SCENARIO --out {d}`)")
    sc_path = Path(scenario_path) if scenario_path is not None else d / "scenario.toml"
    if not sc_path.is_file():
        raise ConfigError(f"{sc_path}: scenario file not found (give --scenario)")
    scenario = load_scenario(sc_path)
    w0 = time.perf_counter()
    bundle = build_filter(scenario)
    truth_file = d / "truth.csv"
    out = build_outputs(
        mcap_path=mcap_path,
        mcap_metadata={"scenario": scenario.name, "frames": str(frames.resolve()),
                       "scenario_path": str(sc_path.resolve()), "command": "hil estimate"},
        rrd_path=rrd_path, recording_id=recording_id, extra_sinks=extra_sinks,
        truth=truth_file if truth and truth_file.is_file() else None, collect_errors=True,
        after=[make_progress_sink(count_frames(frames) // 5, progress)] if progress is not None else [])
    pipe = Pipeline(bundle, scenario, out.sinks, rx_is_mission_time=True)
    gc.collect()  # what the process holds by now (modules, kernels, the filter) is left out of the
    gc.freeze()   # collector's scans during the run: its collections cost what the run's objects cost
    try:
        summary = pipe.run(iter_frames(frames))
    except BaseException:  # Ctrl-C or a bad line in frames.log: still finish the MCAP and the .rrd
        pipe.close()
        raise
    return _result(scenario.name, summary, out, time.perf_counter() - w0)


def _result(name: str, summary: Any, out: Any, wall_s: float, *, extra_stats: dict[str, Any] | None = None,
            **extra: Any) -> EstimateResult:
    """The :class:`EstimateResult` of a run: its :class:`~hil.pipeline.RunSummary` (with ``extra``
    entries), the outputs' paths and, with error records, the final error and the RSS statistics
    (with ``extra_stats``)."""
    result = EstimateResult(name, {
        "counters": summary.counters, "rejects": summary.rejects, "gate_rejects": summary.gate_rejects,
        "transitions": [t.to_dict() for t in summary.transitions],
        "pipeline_wall_time_s": summary.wall_time_s, "samples_per_s": summary.samples_per_s,
        "latency_ms": summary.latency_total_ms, **extra,
    }, None if out.mcap is None else out.mcap.path, None if out.rrd is None else out.rrd.path, wall_s)
    if out.errors is not None and out.errors.errors:
        final, stats = _error_summary(out.errors.errors)
        result.final_error, result.error_stats = final, {**stats, **(extra_stats or {})}
    return result


_TIMESTAMP = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
SMOOTH_STATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "magnav-hil smoothed state",
    "type": "object",
    "required": ["timestamp", "t_s", "r_j2000_m", "v_j2000_m_s", "sigma_pos_m", "covariance", "n"],
    "properties": {
        "timestamp": _TIMESTAMP, "t_s": {"type": "number"}, "n": {"type": "integer"},
        "r_j2000_m": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "v_j2000_m_s": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "x": {"type": "array", "items": {"type": "number"}},
        "covariance": {"type": "array", "items": {"type": "number"}},
        "sigma_pos_m": {"type": "number"},
    },
}
SMOOTH_ERROR_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "magnav-hil smoothed error",
    "type": "object", "required": ["timestamp", "t_s", "rss_km", "radial_km", "along_km", "cross_km"],
    "properties": {
        "timestamp": _TIMESTAMP, "t_s": {"type": "number"}, "rss_km": {"type": "number"},
        "radial_km": {"type": "number"},
        "along_km": {"type": "number"}, "cross_km": {"type": "number"},
        "sigma3_radial_km": {"type": "number"}, "sigma3_along_km": {"type": "number"},
        "sigma3_cross_km": {"type": "number"},
    },
}


def _last_contiguous(history: Any) -> Any:
    """The history's last run of contiguous predictions: when the filter was restarted (a hand-over
    from the batch acquisition, a re-acquisition), the steps before the restart belong to a track the
    final state does not continue, and the smoother runs over the track that ends in it."""
    import dataclasses

    steps = history.steps
    start = 0
    for k in range(1, len(steps)):
        if abs(steps[k].t0_s - steps[k - 1].t1_s) > 1e-6:
            start = k
    return dataclasses.replace(history, steps=tuple(steps[start:])) if start else history


def smooth_outputs(bundle: Any, truth: Any, mcap: Any, rrd: Any) -> dict[str, float]:
    """The unscented RTS smoother (:mod:`hil.estimation.smoother`) over the filter's recorded history:
    ``/smooth/state`` and, with a truth, ``/smooth/error`` into ``mcap``, the track into ``rrd`` (either
    may be None).  Returns the smoother's RSS mean/max over the arc (empty without a truth)."""
    import numpy as np

    from hil.estimation.smoother import UnscentedRTSSmoother
    from hil.io.schemas import time_ns
    from hil.physics.orbits import rsw_matrix

    sm = UnscentedRTSSmoother().smooth(_last_contiguous(bundle.filter.history()))
    lay = bundle.layout
    unix = np.asarray(bundle.unix_from_t_s(sm.t_s), dtype=np.float64)
    if mcap is not None:
        mcap.add_json_topic("/smooth/state", "magnav_hil.SmoothedState", SMOOTH_STATE_SCHEMA)
        mcap.add_json_topic("/smooth/error", "magnav_hil.SmoothedError", SMOOTH_ERROR_SCHEMA)
    t_err: list[float] = []
    rss: list[float] = []
    rsw: list[Any] = []
    sig3: list[Any] = []
    for k in range(sm.t_s.size):
        tn = time_ns(float(unix[k]))
        ts = {"sec": tn // 1_000_000_000, "nsec": tn % 1_000_000_000}
        x, P = sm.x[k], sm.P[k]
        r, v = x[lay.r], x[lay.v]
        P_rr = P[lay.r, lay.r]
        if mcap is not None:
            mcap.write("/smooth/state", tn, {
                "timestamp": ts, "t_s": float(sm.t_s[k]), "n": int(x.size), "x": x.tolist(),
                "r_j2000_m": r.tolist(), "v_j2000_m_s": v.tolist(), "covariance": P.reshape(-1).tolist(),
                "sigma_pos_m": float(np.sqrt(max(float(np.trace(P_rr)), 0.0)))})
        got = None if truth is None else truth.state_at(float(unix[k]))
        if got is None:
            continue
        r_t, v_t = got[0], got[1]
        M = rsw_matrix(r_t, v_t)
        e = M @ (r - r_t) / 1000.0
        s3 = 3.0 * np.sqrt(np.clip(np.diag(M @ P_rr @ M.T), 0.0, None)) / 1000.0
        t_err.append(float(unix[k]))
        rss.append(float(np.linalg.norm(r - r_t)) / 1000.0)
        rsw.append(e)
        sig3.append(s3)
        if mcap is not None:
            mcap.write("/smooth/error", tn, {
                "timestamp": ts, "t_s": float(sm.t_s[k]), "rss_km": rss[-1], "radial_km": float(e[0]),
                "along_km": float(e[1]), "cross_km": float(e[2]), "sigma3_radial_km": float(s3[0]),
                "sigma3_along_km": float(s3[1]), "sigma3_cross_km": float(s3[2])})
    if rrd is not None and t_err:
        rrd.log_smoothed(t_err, rss, rsw, sig3)
    return {"smooth_rss_mean_km_all": float(np.mean(rss)), "smooth_rss_max_km_all": float(np.max(rss)),
            "smooth_n": len(rss)} if rss else {}


def _mcap_inputs(path: Path) -> tuple[list[tuple[float, int, bytes]], Any, dict[str, str]]:
    """A recorded run's ``/can/frames`` (in recorded order) as pipeline events, its ``/truth/state`` as a
    :class:`~hil.io.truth.TruthTable` (None without one) and its ``magnav-hil`` metadata."""
    import base64

    import numpy as np
    from mcap.reader import make_reader

    from hil.io.mcap_sink import read_mcap
    from hil.io.truth import TruthTable

    res = read_mcap(path, {"/can/frames", "/truth/state"})
    frames = sorted(res.topics.get("/can/frames") or [], key=lambda m: m["index"])
    if not frames:
        raise ConfigError(f"{path}: no /can/frames in this MCAP (recorded with frames off?)")
    events = [(float(m["t_rx"]), int(m["id"]), base64.b64decode(m["data"])) for m in frames]
    truth = None
    tr = res.topics.get("/truth/state") or []
    if tr:
        t_ms = np.array([round((m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"]) / 1e6)
                         for m in tr], dtype=np.int64)
        t_ms, first = np.unique(t_ms, return_index=True)
        truth = TruthTable(t_ms, np.array([tr[i]["r_j2000_m"] for i in first], dtype=np.float64),
                           np.array([tr[i]["v_j2000_m_s"] for i in first], dtype=np.float64))
    meta: dict[str, str] = {}
    try:
        with open(path, "rb") as fh:
            for md in make_reader(fh).iter_metadata():
                if md.name == "magnav-hil":
                    meta.update(md.metadata)
    except Exception:  # a file without summary (killed writer): no metadata index
        pass
    return events, truth, meta


def estimate_mcap(run_mcap: str | Path, *, scenario_path: str | Path | None = None,
                  mcap_path: str | Path | None = None, rrd_path: str | Path | None = None, truth: bool = True,
                  smooth: bool = False, progress: TextIO | None = None,
                  recording_id: str | None = None) -> EstimateResult:
    """Re-run the filter on a recorded run's ``/can/frames`` (and its ``/truth/state``), as the service
    received them; ``smooth``: add the RTS smoother's track (``/smooth/state``, ``/smooth/error``)."""
    from hil.estimation.setup import build_filter
    from hil.pipeline import Pipeline
    from hil.scenario import load_scenario
    from hil.serve.outputs import build_outputs

    src = Path(run_mcap)
    if not src.is_file():
        raise ConfigError(f"{src}: no such MCAP file")
    events, table, meta = _mcap_inputs(src)
    sc = Path(scenario_path) if scenario_path is not None else (
        Path(meta["scenario_path"]) if meta.get("scenario_path") else None)
    if sc is None or not sc.is_file():
        raise ConfigError(f"{src}: give --scenario (the recording names no readable scenario file: {sc})")
    scenario = load_scenario(sc)
    w0 = time.perf_counter()
    bundle = build_filter(scenario)
    if smooth:
        bundle.filter.record_history = True
    out = build_outputs(
        mcap_path=mcap_path,
        mcap_metadata={"scenario": scenario.name, "scenario_path": str(sc.resolve()),
                       "frames": str(src.resolve()), "command": "hil estimate"},
        rrd_path=rrd_path, recording_id=recording_id, truth=table if truth else None, collect_errors=True,
        after=[make_progress_sink(len(events) // 5, progress)] if progress is not None else [])
    pipe = Pipeline(bundle, scenario, out.sinks)  # the service's: receive times are not mission time
    try:
        summary = pipe.run(events, close=False)
        smooth_stats = smooth_outputs(bundle, table if truth else None, out.mcap, out.rrd) if smooth else {}
    finally:
        pipe.close()
    return _result(scenario.name, summary, out, time.perf_counter() - w0, extra_stats=smooth_stats,
                   source=str(src))


def register(subparsers: Any) -> None:
    """Add ``estimate`` to the ``hil`` command line."""
    p = subparsers.add_parser("estimate", help="run the estimator offline over a recording's frames.log",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", type=Path, metavar="DIR|RUN.mcap",
                   help="recording directory (frames.log, scenario.toml, truth.csv) or a recorded run's MCAP")
    p.add_argument("--scenario", type=Path, help="scenario file (default: DIR/scenario.toml)")
    p.add_argument("--out", type=Path, help="directory for run.mcap and run.rrd (default: DIR)")
    p.add_argument("--mcap", type=Path, help="MCAP output file (default: OUT/run.mcap)")
    p.add_argument("--rrd", type=Path, help="Rerun output file (default: OUT/run.rrd)")
    p.add_argument("--no-mcap", action="store_true", help="write no MCAP")
    p.add_argument("--no-rrd", action="store_true", help="write no .rrd")
    p.add_argument("--no-truth", action="store_true", help="ignore DIR/truth.csv (no /estimate/error)")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--smooth", action="store_true",
                   help="RUN.mcap only: add the RTS smoother's track (/smooth/state, /smooth/error)")
    p.set_defaults(func=run)


def _line(k: str, v: Any) -> str:
    return f"  {k:<22} {v}"


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil estimate`` (see the module docstring)."""
    from_mcap = args.dir.suffix.lower() == ".mcap"
    if from_mcap:  # outputs beside the input, never over it: RUN.estimate.mcap, RUN.estimate.rrd
        out = args.out if args.out is not None else args.dir.parent
        stem = args.dir.stem + ".estimate"
    else:
        if args.smooth:
            raise ConfigError("--smooth works on a recorded run: hil estimate RUN.mcap --smooth",
                              key="smooth")
        out = args.out if args.out is not None else args.dir
        stem = "run"
    mcap = None if args.no_mcap else (args.mcap if args.mcap is not None else out / f"{stem}.mcap")
    rrd = None if args.no_rrd else (args.rrd if args.rrd is not None else out / f"{stem}.rrd")
    if from_mcap:
        res = estimate_mcap(args.dir, scenario_path=args.scenario, mcap_path=mcap, rrd_path=rrd,
                            truth=not args.no_truth, smooth=args.smooth,
                            progress=None if args.quiet else sys.stderr)
    else:
        res = estimate(args.dir, scenario_path=args.scenario, mcap_path=mcap, rrd_path=rrd,
                       truth=not args.no_truth, progress=None if args.quiet else sys.stderr)
    c = res.summary["counters"]
    if args.json:
        obj = {"scenario": res.scenario, "mcap": None if res.mcap_path is None else str(res.mcap_path),
               "rrd": None if res.rrd_path is None else str(res.rrd_path), "wall_time_s": res.wall_time_s,
               **res.summary, "final_error": res.final_error, "error_stats": res.error_stats}
        print(json.dumps(obj, default=str, allow_nan=True))
        return 0
    print(f"hil estimate: {res.scenario}")
    print(_line("frames", c.get("frames", 0)))
    print(_line("samples decoded", c.get("samples_decoded", 0)))
    print(_line("samples processed", c.get("samples_processed", 0)))
    print(_line("updates accepted", c.get("updates_accepted", 0)))
    gate = res.summary["gate_rejects"]
    print(_line("gate rejections", sum(gate.values()) if gate else 0)
          + (f"  ({', '.join(f'{k} {v}' for k, v in sorted(gate.items()))})" if gate else ""))
    rej = res.summary["rejects"]
    print(_line("input rejects", sum(rej.values()) if rej else 0)
          + (f"  ({', '.join(f'{k} {v}' for k, v in sorted(rej.items()))})" if rej else ""))
    for tr in res.summary["transitions"]:
        print(_line("acquisition left",
                    f"t = {tr['t_s'] / 3600.0:.3f} h (σ_pos {tr['sigma_pos_km']:.2f} km)"))
    if res.final_error:
        e = res.final_error
        print(_line("final error", f"RSS {e['rss_km']:.3f} km  R/A/C {e['radial_km']:+.3f} "
                    f"{e['along_km']:+.3f} {e['cross_km']:+.3f} km at {e['t_h']:.2f} h"))
        print(_line("RSS over the arc", f"mean {res.error_stats['rss_mean_km_all']:.3f} km, "
                    f"max {res.error_stats['rss_max_km_all']:.3f} km (`hil review` for the window)"))
        if "smooth_rss_mean_km_all" in res.error_stats:
            print(_line("smoothed RSS", f"mean {res.error_stats['smooth_rss_mean_km_all']:.3f} km, "
                        f"max {res.error_stats['smooth_rss_max_km_all']:.3f} km"))
    rate = res.summary["samples_per_s"]
    print(_line("wall time", f"{res.wall_time_s:.2f} s ({rate:.0f} samples/s incl. outputs)"))
    if res.mcap_path is not None:
        print(_line("mcap", res.mcap_path))
    if res.rrd_path is not None:
        print(_line("rrd", res.rrd_path))
    return 0

"""Running ``hil paper``'s jobs, inside a worker process: make (or take) a job's recording, run each
estimate on it and keep its statistics and error track.

The recording comes from ``firmware-sim generate`` in a *subprocess* (the truth models of
``firmware_sim`` are never imported into ``hil``, docs/design.md, layer rule 2); each run is
:func:`hil.estimate.estimate` with a :class:`TrackSink` and a :class:`hil.review.ReviewSink`, its
statistics those of :func:`hil.review.review_stats` (what ``hil review`` of the run's MCAP gives, here
from the messages kept in memory, no file written) over the job's windows (h since the epoch).  The
smoother runs drive the pipeline directly with the filter's history recorded and the unscented RTS
smoother over it.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.errors import DataError
from hil.paper.plan import TRUTH_CACHE_DIR, Job, RunSpec
from hil.pipeline.sink import Sink

__all__ = ["TrackSink", "Windows", "note", "run_job", "decimate_recording"]


class TrackSink(Sink):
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


def note(text: str) -> None:
    """One progress line on stderr (flushed: the workers' lines interleave)."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _generate(toml_text: str, out_dir: Path, truth_cache: Path | None = None) -> float:
    """``firmware-sim generate`` in a subprocess (hil never imports the truth models), with the
    campaign's ``truth_cache`` directory when given; wall time, s."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sc_file = out_dir.parent / f"{out_dir.name}.scenario.toml"
    sc_file.write_text(toml_text, encoding="utf-8")
    cache = [] if truth_cache is None else ["--truth-cache", str(truth_cache)]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "firmware_sim.cli", "generate", str(sc_file), "--out",
                           str(out_dir), *cache, "--quiet"], capture_output=True, text=True, check=False)
    sc_file.unlink(missing_ok=True)
    if proc.returncode != 0:
        raise DataError(f"firmware-sim generate failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    return time.perf_counter() - t0


def _window_mean(t_h: Any, values: Any, window: tuple[float, float]) -> float | None:
    import numpy as np

    w = (t_h >= window[0]) & (t_h <= window[1]) & np.isfinite(values)
    return float(np.mean(values[w])) if w.any() else None


#: Statistics windows of a run: name → (start, end), h since the epoch.
Windows = Sequence[tuple[str, tuple[float, float]]]


def _stats(topics: dict[str, list[dict[str, Any]]], arrays: dict[str, Any], windows: Windows
           ) -> dict[str, Any]:
    from hil.io.jsonable import to_jsonable
    from hil.review import stats_of_topics

    out: dict[str, Any] = {}
    for name, win in windows:
        s = stats_of_topics(topics, win)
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
    truth_sink = TruthSink(table, [track])
    pipe = Pipeline(bundle, scenario, [track, truth_sink], rx_is_mission_time=True)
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


def _run_record(spec: RunSpec) -> dict[str, Any]:
    """What a run record says of its run first: row, kind, regime, seed, filter, case and tag."""
    return {"row_id": spec.row_id, "kind": spec.kind, "regime": spec.regime, "seed": spec.seed,
            "filter_type": spec.filter_type, "case": spec.case, "tag": spec.tag}


def _one_run(spec: RunSpec, rec_dir: Path, work: Path) -> dict[str, Any]:
    from hil.estimate import estimate
    from hil.review import ReviewSink
    from hil.scenario import parse_scenario

    res = _run_record(spec)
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
    track = TrackSink()
    review = ReviewSink()
    try:
        est = estimate(rec_dir, scenario_path=sc_file, mcap_path=None, rrd_path=None, progress=None,
                       extra_sinks=(track, review))
        arrays = track.arrays()
        res["stats"] = _stats(review.topics, arrays, spec.windows)
        res["estimate_wall_s"] = est.wall_time_s
        res["counters"] = est.summary.get("counters", {})
        res["transitions"] = est.summary.get("transitions", [])
        res["track_file"] = _save_track(work, spec.tag, arrays)
    finally:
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


def _run_spec(spec: RunSpec, job: Job, rec: Path, work: Path, decimated: dict[int, Path],
              made: list[Path]) -> dict[str, Any]:
    """One run of ``job`` on its recording ``rec`` (or on its decimation, made once and noted in
    ``decimated`` and ``made``); a failing run is a record with ``"error"``."""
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
        r = {**_run_record(spec), "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}
    extra = spec.case if spec.kind == "case" else ""
    what = spec.row_id + ("" if spec.kind == "row" else f" [{spec.kind}{extra}]")
    note(f"hil paper: {what} {spec.regime} seed {spec.seed} {spec.filter_type}: {_summary_line(r)} "
         f"({r['wall_s']:.1f} s)")
    return r


def run_job(job: Job) -> dict[str, Any]:
    """Make (or take) the job's recording, run its estimates, delete what it generated.

    Returns ``{"key", "seed", "generate_wall_s", "runs": [run record, ...]}``; a failing run is a
    record with ``"error"`` (the others go on).
    """
    from hil.estimation.orbit_process import geometry_memo

    work = Path(job.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    rec = Path(job.rec_dir)
    out: dict[str, Any] = {"key": job.key, "seed": job.seed, "generate_wall_s": 0.0, "runs": []}
    made: list[Path] = []
    try:
        if job.source == "generate":
            out["generate_wall_s"] = _generate(job.gen_toml, rec, work / TRUTH_CACHE_DIR)
            made.append(rec)
        decimated: dict[int, Path] = {}
        with geometry_memo():  # the runs on this recording share the geometry they evaluate
            for spec in job.runs:
                out["runs"].append(_run_spec(spec, job, rec, work, decimated, made))
    except Exception as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
        note(f"hil paper: job {job.key} seed {job.seed} failed: {out['error']}")
    finally:
        for p in made:
            shutil.rmtree(p, ignore_errors=True)
    return out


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

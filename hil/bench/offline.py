"""``hil estimate`` timed: the wall time of :func:`hil.estimate.estimate` over a recording, with its
outputs and without (the definitions: :mod:`hil.bench`)."""

from __future__ import annotations

import math
import shutil
import time
from pathlib import Path
from typing import Any

from hil.bench.figures import FRAMES_PER_SAMPLE, SAMPLES_48H_12S

__all__ = ["estimate_timing", "short_recording"]


def short_recording(src: Path, dst: Path, n_samples: int) -> Path:
    """A recording directory with the first ``n_samples`` samples of ``src`` (frames and truth)."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "scenario.toml", dst / "scenario.toml")
    with open(src / "frames.log", encoding="ascii") as fi, \
            open(dst / "frames.log", "w", encoding="ascii") as fo:
        for i, line in enumerate(fi):
            if i >= n_samples * FRAMES_PER_SAMPLE:
                break
            fo.write(line)
    truth = src / "truth.csv"
    if truth.is_file():
        with open(truth, encoding="ascii") as fi, open(dst / "truth.csv", "w", encoding="ascii") as fo:
            for i, line in enumerate(fi):
                if i > n_samples:  # header + n rows
                    break
                fo.write(line)
    return dst


def estimate_timing(rec_dir: str | Path, work_dir: str | Path, quick: bool = False) -> dict[str, Any]:
    """Wall time of :func:`hil.estimate.estimate` with MCAP and RRD written (:mod:`hil.bench`)."""
    from hil.estimate import estimate

    src = Path(rec_dir)
    work = Path(work_dir)
    warm_dir = short_recording(src, work / "arc-0.5h", 150)
    t0 = time.perf_counter()
    estimate(warm_dir, mcap_path=work / "warm.mcap", rrd_path=work / "warm.rrd")
    warm = time.perf_counter() - t0
    arc = short_recording(src, work / "arc-2h", 600) if quick else src
    t0 = time.perf_counter()
    res = estimate(arc, mcap_path=work / "run.mcap", rrd_path=work / "run.rrd")
    full = time.perf_counter() - t0
    n = int(res.summary["counters"].get("samples_processed", 0))
    t0 = time.perf_counter()
    estimate(arc, mcap_path=None, rrd_path=None, truth=False)
    bare = time.perf_counter() - t0
    scale = SAMPLES_48H_12S / n if (quick and n) else 1.0
    out: dict[str, Any] = {
        "estimate_48h_12s_s": full * scale, "estimate_48h_12s_pipeline_s": bare * scale,
        "estimate_warmup_s": warm, "estimate_samples": n,
        "estimate_pipeline_wall_s": float(res.summary.get("pipeline_wall_time_s", math.nan)) * scale,
        "estimate_us_per_sample": full / n * 1e6 if n else math.nan,
        "estimate_extrapolated": bool(quick)}
    for p in (work / "run.mcap", work / "run.rrd"):
        if p.is_file():
            out[f"estimate_{p.suffix[1:]}_bytes"] = p.stat().st_size
    return out

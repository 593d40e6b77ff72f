"""Campaign throughput: sweep runs per minute through a dask ``LocalCluster``, beside the same runs one
after the other in this process (the definitions: :mod:`hil.bench`).

The jobs are those of ``hil sweep`` (:func:`hil.sweep.run_one`: ``firmware-sim generate``, the service's
pipeline, the information bound) on the first draws of a fixed seed in the paper regime, over a short arc.
The cluster's figure is the wall time from the call of :func:`hil.campaign.run_campaign` to its last
result, so it includes what a user's campaign pays: starting the cluster and its workers, and the workers
loading the compiled kernels.  The serial peer runs the same jobs with ``jobs = 1`` in this process, whose
kernels are already loaded.  Both must give the same numbers (``campaign_results_match``).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

__all__ = ["CAMPAIGN_SEED", "campaign_jobs", "campaign_throughput"]

#: The seed of the benchmark's draws (``hil sweep --seed``).
CAMPAIGN_SEED = 1
#: Result keys of a sweep run that depend on the computation alone (compared between the two passes).
_COMPARED = ("converged", "good_from_h", "rss_mean_km", "rss_max_km", "bound_sigma_km", "coverage",
             "nis_mean")


def campaign_jobs(n: int, arc_h: float, work: Path) -> list[dict[str, Any]]:
    """The ``n`` sweep jobs of the benchmark: draws 0 … n − 1 of :data:`CAMPAIGN_SEED`, paper regime,
    ``arc_h`` hours each, working under ``work``."""
    from hil.sweep import draw_scenarios

    return [{"index": k, "regime": "paper", "scenario": sc, "work": str(work)}
            for k, sc in enumerate(draw_scenarios(n, CAMPAIGN_SEED, "paper", duration_h=arc_h))]


def _same(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    if a is None or b is None or "error" in a or "error" in b:
        return False
    return all(a.get(k) == b.get(k) for k in _COMPARED)


def campaign_throughput(work_dir: str | Path, quick: bool = False,
                        workers: int | None = None) -> dict[str, Any]:
    """Sweep runs per minute on a local cluster of ``workers`` (default: the usable cores) and one after
    the other in this process, over the same jobs (module docstring)."""
    from hil.bench.figures import usable_cores
    from hil.campaign import run_campaign
    from hil.sweep import run_one

    n_workers = max(1, int(workers or usable_cores()))
    n_jobs, arc_h = (n_workers, 1.0) if quick else (2 * n_workers, 6.0)
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    jobs = campaign_jobs(n_jobs, arc_h, work)
    t0 = time.perf_counter()
    serial = run_campaign(run_one, jobs, jobs=1, label="hil bench (serial)")
    serial_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cluster = run_campaign(run_one, jobs, jobs=n_workers, label="hil bench (cluster)")
    cluster_s = time.perf_counter() - t0
    errors = [r["error"] for r in (*serial, *cluster) if r is not None and "error" in r]
    per_min = 60.0 * n_jobs / cluster_s if cluster_s > 0 else math.nan
    serial_per_min = 60.0 * n_jobs / serial_s if serial_s > 0 else math.nan
    out: dict[str, Any] = {
        "campaign_runs_per_min": per_min, "campaign_serial_runs_per_min": serial_per_min,
        "campaign_speedup": per_min / serial_per_min if serial_per_min > 0 else math.nan,
        "campaign_jobs": n_jobs, "campaign_arc_h": arc_h, "campaign_workers": n_workers,
        "campaign_wall_s": cluster_s, "campaign_serial_wall_s": serial_s,
        "campaign_results_match": all(_same(a, b) for a, b in zip(serial, cluster, strict=True)),
        "campaign_workers_seen": sorted({str(r.get("worker")) for r in cluster if r is not None}),
    }
    if errors:
        out["campaign_error"] = errors[0]
    return out

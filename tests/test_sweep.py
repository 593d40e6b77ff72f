"""``hil sweep`` and the dask campaign runner: the draw, the statistics, and identical results whether the
jobs run on a local cluster the command starts or on a running scheduler given by address."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil import sweep
from hil.cli import main
from hil.errors import ConfigError
from hil.scenario import parse_scenario
from hil.sweep import REGIME_FIELD, REGIME_YEARS, _resumable, draw_scenarios, summarize


def test_draw_covers_the_envelope_and_is_reproducible() -> None:
    a = draw_scenarios(60, 11, "paper")
    assert a == draw_scenarios(60, 11, "paper")
    assert a[:10] == draw_scenarios(10, 11, "paper")  # run k does not depend on N
    for sc in a:
        s = parse_scenario(sc)  # every draw is a valid scenario
        o = s.orbit
        assert 350.0 <= o.perigee_altitude_km <= 1500.0 and 0.0 <= o.eccentricity_value <= 0.02
        assert 0.0 <= o.inclination_deg <= 180.0 and 10.0 <= s.sample_interval_s <= 60.0
        dr = float(np.linalg.norm(s.filter.initial_position_error_km))
        dv = float(np.linalg.norm(s.filter.initial_velocity_error_m_s))
        assert 100.0 <= dr <= 1000.0 and dv <= dr * 1.0 + 1e-9
        lo, hi = REGIME_YEARS["paper"]
        assert lo <= s.epoch_datetime.year + s.epoch_datetime.timetuple().tm_yday / 366.0 <= hi + 0.01
        assert s.filter.field_model == REGIME_FIELD["paper"]
        # the minimal [filter]: no tuning key is set
        f = sc["filter"]
        assert set(f) == {"type", "dynamics", "field_model", "estimate_bias", "initial_position_error_km",
                          "initial_velocity_error_m_s", "measurement_noise_nT"}
    incl = [sc["orbit"]["inclination_deg"] for sc in a]
    assert min(incl) < 30.0 and max(incl) > 150.0
    assert any(sc["filter"]["estimate_bias"] == "xyz" for sc in a)
    assert draw_scenarios(3, 11, "realistic")[0]["filter"]["field_model"] == "IGRF8"


def _run(i: int, regime: str, inc: float, conv: bool, avg: float, bound: float,
         cov: list[float]) -> dict[str, Any]:
    return {"index": i, "regime": regime, "orbit": {"inclination_deg": inc}, "converged": conv,
            "rss_mean_km": avg, "bound_sigma_km": bound, "coverage": cov, "n_lost": 0}


def test_vector_draw_is_the_scalar_draw_with_an_attitude() -> None:
    """--measurement vector: the same orbits, sensors and initial errors, the vector measurement, an
    attitude knowledge error in its documented range drawn apart, and names of their own."""
    scal = draw_scenarios(6, 11, "realistic")
    vec = draw_scenarios(6, 11, "realistic", measurement="vector")
    lo, hi = sweep.VECTOR_ATTITUDE_NOISE_DEG
    for a, b in zip(scal, vec, strict=True):
        assert a["orbit"] == b["orbit"] and a["epoch"] == b["epoch"]
        assert a["filter"]["initial_position_error_km"] == b["filter"]["initial_position_error_km"]
        sa, sb = a["sensor"], b["sensor"]
        assert (sa["noise_nT"], sa["seed"]) == (sb["noise_nT"], sb["seed"])
        assert a["sensor"]["attitude_noise_deg"] == 0.0 and lo <= b["sensor"]["attitude_noise_deg"] <= hi
        assert b["filter"]["measurement"] == "vector" and "measurement" not in a["filter"]
        assert a["name"] != b["name"]
        assert parse_scenario(b, source="t").filter.resolved_measurement == "vector"
    with pytest.raises(ConfigError):
        draw_scenarios(1, 1, "realistic", measurement="gradient")


def test_summary_applies_the_done_criteria() -> None:
    runs = [_run(0, "paper", 98.0, True, 0.5, 0.5, [1.0, 0.95, 0.99]),
            _run(1, "paper", 45.0, True, 1.2, 1.0, [0.97, 0.92, 0.95]),
            _run(2, "paper", 10.0, False, 4.0, 1.0, [0.5, 0.3, 0.9])]
    s = summarize(runs)["paper"]
    assert s["n"] == 3 and s["converged"] == 2 and s["coverage_ok"] == 2
    assert s["ratio_median"] == pytest.approx(1.2) and s["ratio_max"] == pytest.approx(4.0)
    assert s["ratio_over_3"] == 1
    assert s["verdicts"] == {"all_converge": False, "coverage_95pct": False, "ratio_median_le_1.3": True,
                             "ratio_none_over_3": False}
    assert s["low_inclination"]["n"] == 1  # i = 10°
    # the bound's σ at 12 h decides whether the criterion is reachable at 3σ
    runs[1]["bound_sigma_at_converged_by_km"] = 2.0  # 3σ = 6 km > 5 km: not reachable
    runs[0]["bound_sigma_at_converged_by_km"] = runs[2]["bound_sigma_at_converged_by_km"] = 1.0
    s = summarize(runs)["paper"]
    assert s["bound_allows_convergence"] == 2 and s["converged_where_bound_allows"] == 1


def test_resume_keeps_only_runs_of_the_same_plan(tmp_path: Path) -> None:
    jobs = [{"index": k, "regime": "paper", "scenario": sc, "work": str(tmp_path)}
            for k, sc in enumerate(draw_scenarios(3, 4, "paper"))]
    other = draw_scenarios(1, 5, "paper")[0]  # another seed: another name

    def entry(sc: dict[str, Any], **kw: Any) -> dict[str, Any]:
        return {"name": sc["name"], "regime": "paper", "index": 0, "orbit": sc["orbit"],
                "sample_interval_s": sc["sample_interval_s"], "window_h": [20.0, 48.0], **kw}

    lines = [entry(jobs[0]["scenario"]), entry(jobs[1]["scenario"], error="DataError: x"),
             entry(jobs[2]["scenario"], window_h=[10.0, 24.0]), entry(other)]
    path = tmp_path / "runs.jsonl"
    path.write_text("".join(json.dumps(x) + "\n" for x in lines), encoding="utf-8")
    kept = _resumable(path, jobs, 48.0)
    assert list(kept) == [jobs[0]["scenario"]["name"]]  # the errored, other-arc and other-seed runs go
    assert _resumable(tmp_path / "absent.jsonl", jobs, 48.0) == {}


def _strip(res: dict[str, Any]) -> list[dict[str, Any]]:
    keep = []
    for r in res["runs"]:
        keep.append({k: v for k, v in r.items() if k != "worker" and not k.endswith("wall_s")})
    return keep


@pytest.mark.slow
def test_two_job_campaign_local_cluster_and_scheduler_address_agree(tmp_path: Path) -> None:
    from distributed import LocalCluster

    args = ["sweep", "--runs", "2", "--seed", "3", "--duration-h", "1.0", "--no-figure"]
    assert main([*args, "--jobs", "2", "--out", str(tmp_path / "local"), "--work", str(tmp_path / "w1")]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=40) as cluster:
        addr = cluster.scheduler_address
        assert main([*args, "--scheduler", addr, "--out", str(tmp_path / "remote"),
                     "--work", str(tmp_path / "w2")]) == 0
        workers = set(cluster.scheduler_info["workers"])
    a = json.loads((tmp_path / "local" / "sweep.json").read_text())
    b = json.loads((tmp_path / "remote" / "sweep.json").read_text())
    assert len(a["runs"]) == len(b["runs"]) == 2
    assert _strip(a) == _strip(b)  # bit-identical statistics, whichever cluster ran them
    assert all(not r.get("error") for r in a["runs"])
    # each run names the worker that ran it; the scheduler's workers are its own
    assert all(r["worker"].startswith("tcp://") for r in a["runs"] + b["runs"])
    assert {r["worker"] for r in b["runs"]} <= workers
    for r in a["runs"]:
        assert r["rss_mean_km"] is not None and math.isfinite(r["rss_mean_km"])
        assert len(r["coverage"]) == 3 and r["bound_sigma_km"] > 0.0
    md = (tmp_path / "local" / "sweep.md").read_text()
    assert "| paper |" in md and "avg/bound" in md

"""``hil paper``: the row table against docs/paper/README.md, the scenario files against the paper's
settings, the verdict
logic, the aggregation, the decimation of a recording, and one short ``--quick`` run end to end."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil import paper
from hil.paper import MAGSAT_ROWS, ROWS, PaperRow, aggregate_runs, recording_key, row_scenario, verdict
from hil.scenario import Scenario, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]

#: docs/paper/README.md, typed in again here (independently of hil.paper): id → (avg, max) km.
SPEC6 = {
    "table2-400km": (0.71, 1.79), "table2-600km": (0.45, 1.12), "table2-800km": (0.48, 1.10),
    "table2-1000km": (0.59, 1.82), "table2-1500km": (0.70, 1.62),
    "table3-i0": (4.02, 7.33), "table3-i30": (2.67, 7.71), "table3-i60": (1.18, 3.48),
    "table3-i90": (0.99, 2.69),
    "table4-noise10": (0.33, 1.08), "table4-noise50": (0.84, 3.08), "table4-noise100": (1.35, 4.33),
    "table4-bias50-noest": (11.96, 19.62), "table4-bias50-est": (0.53, 2.02),
    "table5-ukf-10s": (0.36, 1.11), "table5-ukf-20s": (0.43, 1.47), "table5-ukf-40s": (0.65, 1.89),
    "table5-ukf-40s-equatorial": (1.33, 3.70),
    "table5-ekf-10s": (0.28, 0.72), "table5-ekf-20s": (0.38, 1.28), "table5-ekf-40s": (1.16, 3.53),
    "table5-ekf-40s-equatorial": (2.58, 4.97),
}
#: Paper Table 5, max radial/along/cross, km.
TABLE5_RAC = {
    "table5-ekf-10s": (0.11, 0.72, 0.38), "table5-ekf-20s": (0.19, 0.93, 1.23),
    "table5-ekf-40s": (0.56, 2.91, 3.53),
    "table5-ekf-40s-equatorial": (0.10, 4.48, 0.21), "table5-ukf-10s": (0.16, 1.11, 0.40),
    "table5-ukf-20s": (0.22, 1.42, 0.34), "table5-ukf-40s": (0.28, 1.86, 0.61),
    "table5-ukf-40s-equatorial": (0.23, 3.70, 0.44),
}


def _row(rid: str) -> PaperRow:
    return next(r for r in ROWS + MAGSAT_ROWS if r.id == rid)


def _sc(rid: str) -> Scenario:
    return load_scenario(_row(rid).scenario_path)


# ------------------------------------------------------------------------------------------ row table


def test_row_table_covers_every_spec6_row_with_its_numbers() -> None:
    assert {r.id for r in ROWS} == set(SPEC6)
    assert len(ROWS) == 22
    for r in ROWS:
        assert (r.paper_avg_km, r.paper_max_km) == SPEC6[r.id], r.id
        assert r.scenario_path.is_file(), r.scenario_path
    for rid, rac in TABLE5_RAC.items():
        assert _row(rid).paper_rac_max_km == rac
    # every scenario file of scenarios/paper belongs to exactly one row
    files = sorted(p.name for p in (ROOT / "scenarios" / "paper").glob("*.toml"))
    assert sorted(r.scenario for r in ROWS) == files
    # MAGSAT: UKF and EKF at 12 s and 60 s, on the shipped recording
    assert {r.id for r in MAGSAT_ROWS} == {"magsat-ukf-12s", "magsat-ukf-60s", "magsat-ekf-12s",
                                           "magsat-ekf-60s"}
    rec = ROOT / "recordings" / "magsat-1980-02-02" / "scenario.toml"
    assert all(r.scenario_path == rec for r in MAGSAT_ROWS)
    for rid in ("magsat-ukf-60s", "magsat-ekf-60s"):
        assert _row(rid).sample_every == 5 and not _row(rid).overrides  # the recording's own [filter]
    # criteria: UKF judged, EKF beside, the bias pair judged against each other
    assert {r.id for r in ROWS if r.criterion == "ekf"} == {i for i in SPEC6 if i.startswith("table5-ekf")}
    assert _row("table4-bias50-noest").criterion == "bias_noest"
    assert _row("table4-bias50-noest").ref == "table4-bias50-est"


#: Tables 2 and 4 start as the paper did (P0 100 km / 100 m/s, the paper's Table 3 value, no acquisition
#: mode): the derived batch acquisition measured 20 % worse in the 20–48 h window at 600 km.
PAPER_START = {"sigma_position_km": 100.0, "sigma_velocity_m_s": 100.0, "acquisition": False}
#: The keys a Table 2–5 file's [filter] may set: the model, the initial error and the noise (the tuning is
#: derived, hil.estimation.tuning).
MINIMAL_FILTER_KEYS = {"type", "dynamics", "field_model", "estimate_bias", "initial_position_error_km",
                       "initial_velocity_error_m_s", "measurement_noise_nT"}


def _common(sc: Scenario, *, dt_s: float = 30.0, noise: float = 20.0, L: int = 11) -> None:
    f = sc.filter
    assert sc.epoch_utc == "2000-01-01T12:00:00Z" and sc.duration_h == 48.0
    assert sc.sample_interval_s == dt_s
    assert sc.truth.field_model == "IGRF10" and f.field_model == "IGRF9"
    assert (sc.spacecraft.cd, sc.spacecraft.area_to_mass_m2_kg, sc.spacecraft.cr) == (2.0, 0.02, 1.0)
    assert sc.sensor.noise_nT == noise and f.measurement_noise_nT == noise
    # L of the paper's state and noise, plus the 25 field corrections of the field error model (derived)
    assert f.dynamics == "E" and f.L == L + f.n_consider
    assert f.n_consider == (25 if f.field_model_error_on else 0)
    assert sc.orbit.eccentricity_value == 0.0
    assert (sc.orbit.raan_deg, sc.orbit.arg_perigee_deg, sc.orbit.true_anomaly_deg) == (0.0, 0.0, 0.0)
    assert f.initial_velocity_error_m_s == (0.0, 0.0, 0.0)
    # the derived preset fills the tuning; Tables 2 and 4 keep the paper's start
    written = tomllib.loads((ROOT / "scenarios" / "paper" / f"{sc.name}.toml").read_text())["filter"]
    keeps_start = sc.name.startswith(("table2-", "table4-"))
    allowed = MINIMAL_FILTER_KEYS | (set(PAPER_START) if keeps_start else set())
    assert set(written) <= allowed, (sc.name, set(written) - allowed)
    assert f.tuning == "derived"
    if keeps_start:
        assert all(getattr(f, k) == v for k, v in PAPER_START.items()), sc.name


def _literal(rid: str) -> Scenario:
    """The row's scenario with the paper's own tuning put back (what ``hil paper`` runs beside)."""
    r = _row(rid)
    return row_scenario(r.scenario_path, filter_overrides=r.literal)


def test_table2_scenarios_match_the_paper() -> None:
    """§III.A: 98.3°, 30 s, 20 nT, 300 km per axis, P0 (30 km)², (30 m/s)², (0.001)²; σ_w 1e-5.

    The files set no tuning (the derived preset fills it); the row's ``literal`` overrides put the paper's
    back under the paper preset.
    """
    for alt in (400, 600, 800, 1000, 1500):
        sc = _sc(f"table2-{alt}km")
        _common(sc)
        assert sc.orbit.perigee_altitude_km == alt and sc.orbit.inclination_deg == 98.3
        f = sc.filter
        assert f.initial_position_error_km == (300.0, 300.0, 300.0)
        assert f.estimate_bias == "none"
        lf = _literal(f"table2-{alt}km").filter
        assert lf.tuning == "paper"
        assert (lf.sigma_position_km, lf.sigma_velocity_m_s, lf.process_noise_acc_m_s2) == (30.0, 30.0, 1e-5)
        assert lf.kappa == "3-L" and lf.initial_position_error_km == f.initial_position_error_km


def test_table3_scenarios_match_the_paper() -> None:
    """§III.B: perigee 400 km, e 0, i 0/30/60/90°, 300 km per axis, P0 (100 km)², (100 m/s)²."""
    for inc in (0, 30, 60, 90):
        sc = _sc(f"table3-i{inc}")
        _common(sc)
        assert sc.orbit.perigee_altitude_km == 400.0 and sc.orbit.inclination_deg == inc
        f = sc.filter
        assert f.initial_position_error_km == (300.0, 300.0, 300.0)
        lf = _literal(f"table3-i{inc}").filter
        assert lf.tuning == "paper" and (lf.sigma_position_km, lf.sigma_velocity_m_s) == (100.0, 100.0)
        assert lf.process_noise_acc_m_s2 == 1e-5 and lf.kappa == "3-L" and not lf.acquisition


def test_table4_scenarios_match_the_paper() -> None:
    """§III.C: 600 km, 98.3°, 100 km per axis, P0 as §III.A; noise 10/50/100 nT; 50 nT x bias, 0.1 nT walk."""
    for n in (10, 50, 100):
        sc = _sc(f"table4-noise{n}")
        _common(sc, noise=float(n))
        assert sc.sensor.bias_nT == (0.0, 0.0, 0.0) and sc.filter.estimate_bias == "none"
    for name, est, L in (("noest", "none", 11), ("est", "x", 13)):
        sc = _sc(f"table4-bias50-{name}")
        _common(sc, L=L)
        assert sc.sensor.bias_nT == (50.0, 0.0, 0.0) and sc.filter.estimate_bias == est
        assert sc.filter.process_noise_bias_nT == 0.1
    for rid in ("table4-noise10", "table4-noise50", "table4-noise100", "table4-bias50-noest",
                "table4-bias50-est"):
        sc = _sc(rid)
        assert sc.orbit.perigee_altitude_km == 600.0 and sc.orbit.inclination_deg == 98.3
        f = sc.filter
        assert f.initial_position_error_km == (100.0, 100.0, 100.0)
        lf = _literal(rid).filter
        assert lf.tuning == "paper"
        assert (lf.sigma_position_km, lf.sigma_velocity_m_s, lf.process_noise_acc_m_s2) == (30.0, 30.0, 1e-5)
        assert lf.kappa == "3-L"


def test_table5_scenarios_match_the_paper() -> None:
    """§III.D: r0 = r + 10 km/axis, v0 = v, B*0 = 0.01, P0 (3 km)², (3 m/s)², (0.001)², σ_w 1e-4, 20 nT."""
    for ft in ("ukf", "ekf"):
        for tag, dt, inc in (("10s", 10.0, 98.3), ("20s", 20.0, 98.3), ("40s", 40.0, 98.3),
                             ("40s-equatorial", 40.0, 0.0)):
            sc = _sc(f"table5-{ft}-{tag}")
            _common(sc, dt_s=dt)
            f = sc.filter
            assert f.type == ft == _row(f"table5-{ft}-{tag}").filter_type
            assert sc.orbit.perigee_altitude_km == 600.0 and sc.orbit.inclination_deg == inc
            assert f.initial_position_error_km == (10.0, 10.0, 10.0)
            if ft == "ekf":  # reported beside the UKF rows, with the same derived tuning
                assert not _row(f"table5-{ft}-{tag}").literal
                continue
            # the UKF rows' literal runs: the paper's Table 5 tuning, every key literal
            lf = _literal(f"table5-{ft}-{tag}").filter
            assert lf.tuning == "paper" and lf.type == "ukf"
            assert (lf.sigma_position_km, lf.sigma_velocity_m_s, lf.sigma_bstar) == (3.0, 3.0, 0.001)
            assert lf.bstar0 == 0.01 and lf.process_noise_acc_m_s2 == 1e-4
            assert lf.process_noise_acc_rsw_m_s2 is None  # isotropic σ_w
            assert lf.process_noise_bstar == 1e-5 and lf.process_noise_bias_nT == 0.1
            assert (lf.alpha, lf.beta, lf.kappa) == (1.0, 2.0, "3-L")
            assert math.isinf(lf.gate_nis)  # the paper's filter: no gate
            assert not lf.acquisition_on and not lf.lock_monitor_on
            assert lf.initial_position_error_km == f.initial_position_error_km
            assert lf.measurement_noise_nT == f.measurement_noise_nT == 20.0


def test_overrides_and_shared_recordings() -> None:
    p = _row("table5-ukf-10s").scenario_path
    a = row_scenario(p, seed=2, field_model="IGRF8", name_suffix="-x")
    assert a.sensor.seed == 2 and a.filter.field_model == "IGRF8" and a.name == "table5-ukf-10s-x"
    e = row_scenario(_row("table5-ekf-10s").scenario_path, seed=2)
    assert e.filter.type == "ekf"
    # the filter never changes the recording; the seed, the cadence and the arc do
    assert recording_key(a) == recording_key(e)
    assert recording_key(a) != recording_key(row_scenario(p, seed=3))
    assert recording_key(a) != recording_key(row_scenario(p, seed=2, duration_h=2.0))
    jobs = paper.plan_jobs([_row("table5-ukf-10s"), _row("table5-ekf-10s")], [1, 2], ["paper", "realistic"],
                           "/nonexistent", fig_cases=False, smoother=False, literal=False, bound=False)
    assert len(jobs) == 2 and all(len(j.runs) == 4 for j in jobs)
    assert {(r.filter_type, r.regime) for r in jobs[0].runs} == {(t, g) for t in ("ukf", "ekf")
                                                                  for g in ("paper", "realistic")}
    for j in jobs:
        for r in j.runs:
            sc = parse_scenario(r.scenario_toml)
            assert sc.sensor.seed == j.seed == r.seed
            assert sc.filter.field_model == paper.REGIME_FIELD[r.regime]
            assert dict(r.windows)["main"] == paper.WINDOW_H


def test_literal_tuning_runs_ride_on_the_row_recording() -> None:
    """Rows with ``literal`` overrides get one extra run per seed (paper regime only) on the same recording,
    with the paper's P0, σ_w and κ and nothing else changed; ``literal=False`` drops them."""
    row = _row("table2-600km")
    jobs = paper.plan_jobs([row], [1, 2], ["paper", "realistic"], "/nonexistent", fig_cases=False,
                           smoother=False, bound=False)
    assert len(jobs) == 2
    for j in jobs:
        kinds = sorted((r.kind, r.regime) for r in j.runs)
        assert kinds == [("literal", "paper"), ("row", "paper"), ("row", "realistic")]
        lit = next(r for r in j.runs if r.kind == "literal")
        base = next(r for r in j.runs if r.kind == "row" and r.regime == "paper")
        a, b = parse_scenario(lit.scenario_toml), parse_scenario(base.scenario_toml)
        assert recording_key(a) == recording_key(b)
        assert (a.filter.sigma_position_km, a.filter.process_noise_acc_m_s2) == (30.0, 1e-5)
        da, db = a.to_dict()["filter"], b.to_dict()["filter"]
        changed = {k for k in da.keys() | db.keys() if da.get(k) != db.get(k)}
        # the row leaves the tuning to the derived preset; the literal run names the paper's
        assert b.filter.tuning == "derived" and a.filter.tuning == "paper"
        assert changed == {"tuning", "sigma_position_km", "sigma_velocity_m_s", "process_noise_acc_m_s2",
                           "kappa"}
    jobs = paper.plan_jobs([row], [1], ["paper"], "/nonexistent", fig_cases=False, smoother=False,
                           literal=False, bound=False)
    assert [r.kind for r in jobs[0].runs] == ["row"]
    assert _row("table5-ukf-10s").literal and not _row("table5-ekf-10s").literal


def test_bound_runs_drop_only_the_process_noise() -> None:
    """Judged UKF rows of Tables 2–5 get one information-bound run per seed (paper regime) on the row's own
    recording, with every process-noise key zeroed, no gate or lock monitor, and nothing else changed; other
    rows get none."""
    row = _row("table4-noise100")
    jobs = paper.plan_jobs([row], [1, 2], ["paper", "realistic"], "/nonexistent", fig_cases=False,
                           smoother=False, literal=False)
    for j in jobs:
        assert sorted((r.kind, r.regime) for r in j.runs) == [("bound", "paper"), ("row", "paper"),
                                                                ("row", "realistic")]
        bnd = next(r for r in j.runs if r.kind == "bound")
        base = next(r for r in j.runs if r.kind == "row" and r.regime == "paper")
        a, b = parse_scenario(bnd.scenario_toml), parse_scenario(base.scenario_toml)
        assert recording_key(a) == recording_key(b)
        da, db = a.to_dict()["filter"], b.to_dict()["filter"]
        rsw = {"process_noise_acc_rsw_m_s2"} if b.filter.process_noise_acc_rsw_m_s2 is not None else set()
        # no process noise; and no gate or lock monitor, which would act on the smug bound filter
        assert {k for k in da.keys() | db.keys() if da.get(k) != db.get(k)} == {
            "process_noise_acc_m_s2", "process_noise_bstar", "process_noise_bias_nT", "gate_nis",
            "lock_monitor"} | rsw
        assert a.filter.process_noise_acc_m_s2 == a.filter.process_noise_bstar == 0.0
        assert a.filter.process_noise_acc_rsw_m_s2 is None
    assert {r.id for r in paper.ROWS if paper.has_bound(r)} == {
        r.id for r in paper.ROWS if r.criterion == "ukf"}
    for rid in ("table4-bias50-noest", "table5-ekf-10s"):
        jobs = paper.plan_jobs([_row(rid)], [1], ["paper"], "/nonexistent", fig_cases=False, smoother=False,
                               literal=False)
        assert "bound" not in {r.kind for j in jobs for r in j.runs}


def test_bound_and_smoother_sigma_from_real_runs(tmp_path: Path) -> None:
    """A 2 h arc of Table 2 at 600 km with the smoother and the bound run: without process noise the
    filter's own σ_pos is smaller (the covariance is monotone in Q), the smoother's σ is below the
    filter's, and both tables render."""
    rows = [_row("table2-600km")]
    jobs = paper.plan_jobs(rows, [1], ["paper"], tmp_path, quick=True, fig_cases=False, literal=False)
    assert sorted(r.kind for j in jobs for r in j.runs) == ["bound", "row", "smoother"]
    results = [paper.run_job(j) for j in jobs]
    assert not any(r.get("error") for j in results for r in j["runs"])
    res = paper.build_results(rows, results, seeds=[1], regimes=["paper"], quick=True, wall_s=1.0, jobs=1,
                              git_commit="test")
    (row,) = res["rows"]
    s_row = row["regimes"]["paper"]["sigma_pos_km"]["mean"]
    s_bound = row["bound"]["sigma_pos_km"]["mean"]
    assert 0.0 < s_bound < s_row
    sm = res["smoother"]
    assert 0.0 < sm["sigma_ratio"]["mean"] < 1.0
    md = paper.render_markdown(res)
    assert "## Information bound" in md and "σ ratio" in md
    line = next(ln for ln in md.splitlines() if ln.startswith("| table2-600km") and "0.45 (1.12)" in ln
                and ln.count("|") == 9)
    assert f"{0.45 / s_bound:.2f}" in line


# ------------------------------------------------------------------------------------------ verdicts


def test_verdict_ukf_thresholds() -> None:
    row = _row("table2-600km")  # paper 0.45 (1.12)
    assert verdict(row, 0.45 * 1.5, 1.12 * 2.0)["status"] == "pass"  # the bounds are inclusive
    assert verdict(row, 0.45 * 1.51, 1.0)["status"] == "fail"
    assert verdict(row, 0.3, 1.12 * 2.01)["status"] == "fail"
    assert verdict(row, 0.3, 0.5)["status"] == "pass"  # better than the paper passes
    assert verdict(row, None, 1.0)["status"] == "fail"
    assert verdict(row, math.nan, 1.0)["status"] == "fail"
    assert "avg 1.00×" in verdict(row, 0.45, 1.12)["reason"]


def test_verdict_bias_pair_ekf_and_magsat() -> None:
    noest = _row("table4-bias50-noest")
    assert verdict(noest, 3.0, 9.0, ref_avg_km=1.0)["status"] == "pass"
    assert verdict(noest, 2.9, 9.0, ref_avg_km=1.0)["status"] == "fail"
    assert verdict(noest, 30.0, 90.0, ref_avg_km=None)["status"] == "fail"
    ekf = _row("table5-ekf-40s")
    assert verdict(ekf, 100.0, 100.0)["status"] == "info"
    assert verdict(ekf, None, None)["status"] == "info"
    m12 = _row("magsat-ukf-12s")  # max ≈ 2 km → ≤ 4 km, acquired within 12 h
    assert verdict(m12, None, 3.9, time_to_5km_h=11.0)["status"] == "pass"
    assert verdict(m12, None, 4.1, time_to_5km_h=11.0)["status"] == "fail"
    assert verdict(m12, None, 1.0, time_to_5km_h=12.5)["status"] == "fail"
    assert verdict(m12, None, 1.0, time_to_5km_h=None)["status"] == "fail"  # never acquired
    assert verdict(_row("magsat-ekf-60s"), None, 50.0)["status"] == "info"


def _fake_run(seed: int, avg: float, mx: float, sig: float, nis_ok: bool) -> dict[str, Any]:
    return {"seed": seed, "stats": {"main": {"rss_mean_km": avg, "rss_max_km": mx, "sigma_pos_mean_km": sig,
                                             "radial_max_km": 0.1, "along_max_km": mx, "cross_max_km": 0.2,
                                             "sigma_coverage_radial": 0.9, "sigma_coverage_along": 1.0,
                                             "sigma_coverage_cross": 1.0, "nis_mean": 1.0,
                                             "nis_consistent": nis_ok, "time_to_5km_h": 3.0,
                                             "window_h": [20.0, 48.0]}}}


def test_aggregate_mean_spread_and_ratio() -> None:
    row = _row("table2-600km")
    runs = [_fake_run(1, 0.4, 1.0, 0.3, True), _fake_run(2, 0.6, 1.4, 0.3, False),
            _fake_run(3, 0.5, 1.2, 0.3, True)]
    a = aggregate_runs(row, runs)
    assert a["avg_km"]["mean"] == pytest.approx(0.5)
    assert a["avg_km"]["min"] == 0.4 and a["avg_km"]["max"] == 0.6
    assert a["max_km"]["mean"] == pytest.approx(1.2)
    assert a["ratio_avg"] == pytest.approx(0.5 / 0.45) and a["ratio_max"] == pytest.approx(1.2 / 1.12)
    assert a["nis_consistent"] == "2/3" and a["seeds"] == [1, 2, 3]
    # a failed seed is counted, not averaged
    runs.append({"seed": 4, "stats": {}, "error": "EstimationError: boom"})
    b = aggregate_runs(row, runs)
    assert b["avg_km"]["n"] == 3 and b["avg_km"]["n_failed"] == 1 and b["errors"] == ["EstimationError: boom"]


# ------------------------------------------------------------------------------------------ recordings


def test_decimate_recording_keeps_every_kth_sample_with_consecutive_counters(tmp_path: Path) -> None:
    from hil.can.candump import write_log
    from hil.can.codec import MagSample, SampleAssembler, encode_stream
    from hil.io.frames_source import iter_frames

    t0 = 946728000.0
    q = np.array([1.0, 0.0, 0.0, 0.0])
    samples = [MagSample(k & 0xFF, t0 + 12.0 * k, [20000.0 + k, -5000.0, 30000.0], q) for k in range(300)]
    src = tmp_path / "src"
    src.mkdir()
    write_log(src / "frames.log", encode_stream(samples))
    rows = [f"2000-01-01T12:{(12 * k) // 60:02d}:{(12 * k) % 60:02d}.000Z,{k}.0,0.0,0.0,0.0,0.0,0.0"
            for k in range(300)]
    (src / "truth.csv").write_text("time_utc,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s\n" + "\n".join(rows) + "\n")
    (src / "scenario.toml").write_text("# x\n")
    n = paper.decimate_recording(src, tmp_path / "dst", 5)
    assert n == 60
    asm = SampleAssembler(timeout_s=None)
    events = [ev for t, fid, data in iter_frames(tmp_path / "dst" / "frames.log")
              for ev in asm.push(fid, data, timestamp=t)] + asm.close()
    got = [g for g in events if isinstance(g, MagSample)]
    assert len(events) == len(got) == 60  # no gaps, no rejects
    assert [g.counter for g in got] == list(range(60))
    assert np.allclose(np.diff([g.t_unix_utc_s for g in got]), 60.0)
    assert got[7].b_body_nT[0] == pytest.approx(20035.0, abs=0.01)
    truth = (tmp_path / "dst" / "truth.csv").read_text().splitlines()
    assert len(truth) == 61 and truth[8].split(",")[1] == "35.0"


# ------------------------------------------------------------------------------------------ end to end


def test_literal_overrides_render_numbers_and_strings() -> None:
    ov = dict(_row("table3-i0").literal)
    assert paper.format_overrides(ov) == ("tuning paper, sigma_position_km 100, sigma_velocity_m_s 100, "
                                          "process_noise_acc_m_s2 1e-05, process_noise_acc_rsw_m_s2 unset, "
                                          "kappa 3-L, acquisition False")
    assert paper.format_overrides({"acquisition": True, "n": 3}) == "acquisition True, n 3"


def test_quick_run_writes_results(tmp_path: Path) -> None:
    """One row, one seed, both regimes and the side runs (literal tuning, information bound), 2 h arc:
    results.json/.md with the keys and the ratio."""
    from hil.cli import main

    out, work = tmp_path / "out", tmp_path / "work"
    rc = main(["paper", "table2", "--rows", "table2-600km", "--quick", "--seeds", "1", "--jobs", "1",
               "--no-figures", "--out", str(out), "--work", str(work)])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    for k in ("format", "git_commit", "machine", "created_utc", "settings", "rows", "timing",
              "verdict_counts"):
        assert k in res, k
    assert res["settings"]["quick"] is True and res["settings"]["seeds"] == [1]
    (row,) = res["rows"]
    assert row["id"] == "table2-600km"
    assert row["paper"] == {"avg_km": 0.45, "max_km": 1.12, "rac_max_km": None, "window_h": None}
    for regime, field_model in (("paper", "IGRF9"), ("realistic", "IGRF8")):
        a = row["regimes"][regime]
        assert a["field_model"] == field_model and a["seeds"] == [1]
        assert a["window_h"][0] == 1.0 and 1.9 <= a["window_h"][1] <= 2.0  # clipped to the last sample
        avg, mx = a["avg_km"]["mean"], a["max_km"]["mean"]
        assert 0.0 < avg <= mx  # a real run: the mean below the maximum
        assert a["ratio_avg"] == pytest.approx(avg / 0.45) and a["ratio_max"] == pytest.approx(mx / 1.12)
        assert a["sigma_pos_km"]["mean"] > 0.0
        track = a["runs"][0]["track_file"]  # relative to the work directory: no machine path in results
        assert not Path(track).is_absolute() and (work / track).is_file()
    assert row["verdict"]["status"] in ("pass", "fail") and "note" in row["verdict"]
    # the bound run has no gate (gate_nis = inf): strict JSON keeps it as its TOML spelling
    assert row["bound"]["overrides"]["gate_nis"] == "inf"
    assert row["literal"]["overrides"]["tuning"] == "paper"
    md = (out / "results.md").read_text()
    assert "table2-600km" in md and "Paper regime" in md and "Realistic regime" in md
    assert not list(work.glob("rec-*")), "recordings must be deleted after use"
    assert not list(work.glob("*.mcap"))
    # re-aggregation from the saved raw results gives the same table
    assert main(["paper", "--figures-only", "--no-figures", "--out", str(out), "--work", str(work)]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["rows"][0]["regimes"]["paper"]["avg_km"] == row["regimes"]["paper"]["avg_km"]


def test_figures_from_tracks(tmp_path: Path) -> None:
    """Fig. 2 is drawn from saved tracks (synthetic here, named relative to the work directory), log
    scale, one PNG."""
    res: dict[str, list[dict[str, object]]] = {"rows": [], "fig1_cases": []}
    t = np.linspace(0.0, 48.0, 200)
    (tmp_path / "tracks").mkdir()
    for inc in (0, 30, 60, 90):
        f = f"tracks/i{inc}.npz"
        np.savez(tmp_path / f, t_h=t, rss_km=np.exp(-t / 5.0) * 300 + 1.0, sigma_pos_km=np.full_like(t, 0.5),
                 rsw_km=np.zeros((t.size, 3)))
        res["rows"].append({"id": f"table3-i{inc}", "regimes": {"paper": {"runs": [{"seed": 1,
                                                                                   "track_file": f}]}}})
    made = paper.draw_figures(res, tmp_path, work=tmp_path)
    assert [Path(m).name for m in made] == ["fig2_inclinations.png"]
    assert (tmp_path / "fig2_inclinations.png").stat().st_size > 10_000

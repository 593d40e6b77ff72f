"""``hil estimate`` and ``hil review``: statistics checked against records; a real recording end to end."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Collect, fake_bundle, make_samples, scenario_text, write_frames, write_truth_csv

from hil.cli import main
from hil.io.frames_source import iter_frames
from hil.io.mcap_sink import McapSink, read_topics
from hil.io.truth import TruthSink, TruthTable
from hil.pipeline import ErrorRecord, Pipeline, Sink
from hil.review import ReviewSink, review_stats, stats_of_topics, time_below_h
from hil.scenario import parse_scenario

N = 150  # 10 s apart: 0 … 0.414 h
SPEC_KEYS = ("rss_mean_km", "rss_max_km", "radial_max_km", "along_max_km", "cross_max_km", "window_h",
             "n_updates", "n_rejected", "nis_mean", "time_to_5km_h")


class NoErrors(McapSink):
    """An MCAP without /estimate/error (review must recompute it from states and truth)."""

    def on_error(self, rec: ErrorRecord) -> None:
        pass


class Errors(Sink):
    def __init__(self) -> None:
        self.errors: list[ErrorRecord] = []

    def on_error(self, rec: ErrorRecord) -> None:
        self.errors.append(rec)


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("fake")
    write_frames(d / "frames.log", make_samples(N), "nan=@40,seed=1")
    write_truth_csv(d / "truth.csv", N)
    sc = parse_scenario(scenario_text())
    table = TruthTable.from_csv(d / "truth.csv")
    mcap, bare, errs, kept = McapSink(d / "run.mcap"), NoErrors(d / "bare.mcap"), Errors(), ReviewSink()
    sinks = [mcap, bare, errs, kept]
    bundle = fake_bundle(dr0_m=(20e3, -15e3, 10e3), sigma_r_m=30e3)
    pipe = Pipeline(bundle, sc, [*sinks, TruthSink(table, sinks)], rx_is_mission_time=True)
    pipe.run(iter_frames(d / "frames.log"))
    return {"dir": d, "errors": errs.errors, "kept": kept.topics}


def test_review_stats_match_the_error_records(fake_run: dict[str, Any]) -> None:
    errs: list[ErrorRecord] = fake_run["errors"]
    t_h = np.array([e.t_s for e in errs]) / 3600.0
    rss = np.array([e.rss_km for e in errs])
    rsw = np.array([e.rsw_km for e in errs])
    sig3 = np.array([e.sigma3_rsw_km for e in errs])
    w = (t_h >= 0.1) & (t_h <= 0.3)
    st = review_stats(fake_run["dir"] / "run.mcap", (0.1, 0.3))
    assert st["window_h"] == [0.1, 0.3] and st["window_note"] is None
    assert st["n_window"] == int(w.sum()) > 50
    assert st["rss_mean_km"] == pytest.approx(rss[w].mean(), rel=1e-12)
    assert st["rss_max_km"] == pytest.approx(rss[w].max(), rel=1e-12)
    for i, k in enumerate(("radial", "along", "cross")):
        assert st[f"{k}_max_km"] == pytest.approx(np.abs(rsw[w, i]).max(), rel=1e-12)
        assert st[f"sigma_coverage_{k}"] == pytest.approx(np.mean(np.abs(rsw[w, i]) <= sig3[w, i]))
    assert st["time_to_5km_h"] == time_below_h(t_h, rss, 5.0)
    below = np.flatnonzero(rss < 5.0)
    assert st["first_below_5km_h"] == (t_h[below[0]] if below.size else None)
    assert st["n_updates"] == N - 1 and st["n_rejected"] == 0 and st["n_input_rejects"] == 1
    # a consistent linear filter: NIS mean inside its 95 % interval, NEES near its dof
    assert st["nis_dof"] == 3 and st["nis_consistent"] is True
    lo, hi = st["nees_pos_interval_95"]
    assert lo < 3.0 < hi
    # default window 20–48 h lies beyond the data: whole arc, and it says so
    d = review_stats(fake_run["dir"] / "run.mcap")
    assert "outside the data" in d["window_note"] and d["n_window"] == len(errs)


def test_stats_of_the_messages_kept_in_memory_are_those_of_the_mcap(fake_run: dict[str, Any]) -> None:
    kept = fake_run["kept"]
    assert kept["/mag/reject"] and kept["/estimate/residual"] and kept["/estimate/error"] and kept["/health"]
    for window in ((0.1, 0.3), (0.0, 0.4), (1.0, 2.0)):
        from_file = review_stats(fake_run["dir"] / "run.mcap", window)
        assert from_file.pop("file") == str(fake_run["dir"] / "run.mcap")
        in_memory = stats_of_topics(kept, window)
        assert in_memory.pop("file") is None
        assert json.dumps(in_memory, sort_keys=True) == json.dumps(from_file, sort_keys=True)


def test_time_below_threshold_rule() -> None:
    t = np.arange(6.0)
    assert time_below_h(t, [9, 6, 4, 5, 3, 2], 5.0) == 4.0  # last at/above 5 km: index 3
    assert time_below_h(t, [1, 2, 3, 1, 2, 1], 5.0) == 0.0  # never above: from the start
    assert time_below_h(t, [9, 1, 1, 1, 1, 7], 5.0) is None  # ends above
    assert time_below_h([], [], 5.0) is None


def test_review_recomputes_errors_from_states_and_truth(fake_run: dict[str, Any]) -> None:
    topics = read_topics(fake_run["dir"] / "bare.mcap")
    assert "/estimate/error" not in topics and "/truth/state" in topics
    a = review_stats(fake_run["dir"] / "run.mcap", (0.0, 0.4))
    b = review_stats(fake_run["dir"] / "bare.mcap", (0.0, 0.4))
    assert b["error_source"] == "/estimate/state vs /truth/state"
    for k in ("rss_mean_km", "rss_max_km", "radial_max_km", "along_max_km", "cross_max_km", "nees_mean",
              "nees_pos_mean", "sigma_coverage_radial", "sigma_coverage_along", "sigma_coverage_cross"):
        assert b[k] == pytest.approx(a[k], rel=1e-9), k


def test_review_cli_json_and_plot(fake_run: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                  ) -> None:
    png = tmp_path / "err.png"
    assert main(["review", str(fake_run["dir"] / "run.mcap"), "--json", "--window-h", "0.1", "0.3",
                 "--plot", str(png)]) == 0
    obj = json.loads(capsys.readouterr().out)
    for k in SPEC_KEYS:
        assert k in obj, k
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["review", str(fake_run["dir"] / "run.mcap")]) == 0
    assert "RSS mean" in capsys.readouterr().out
    assert main(["review", str(tmp_path / "missing.mcap")]) == 2


def test_review_plot_dir_writes_every_figure_and_links_them(fake_run: dict[str, Any], tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib.image as mpimg

    out = tmp_path / "figs"
    assert main(["review", str(fake_run["dir"] / "run.mcap"), "--plot", str(out)]) == 0
    text = capsys.readouterr().out
    names = ("errors", "residuals", "state", "ground_track")
    for name in names:
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert png.resolve().as_uri() in text, name  # linked from the text output
        img = mpimg.imread(png)
        assert img.shape[0] > 300 and img[..., :3].std() > 0.05, name  # a drawn figure, not a blank page
    assert main(["review", str(fake_run["dir"] / "run.mcap"), "--json", "--plot", str(out)]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert sorted(obj["figures"]) == sorted(names)


# ------------------------------------------------------------------------------ real recording
SCENARIO = """
name = "est-test-600km"
epoch = "2000-01-01T12:00:00Z"
duration_h = 1.0
sample_interval_s = 30.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
[filter]
initial_position_error_km = [30.0, 30.0, 30.0]
"""


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    gen = pytest.importorskip("firmware_sim.generate")
    d = tmp_path_factory.mktemp("rec")
    (d / "sc.toml").write_text(SCENARIO)
    gen.generate(d / "sc.toml", d / "rec", quiet=True, faults="crc=@50,nan=@70,seed=1")
    return d / "rec"


def test_estimate_writes_mcap_and_rrd_and_is_deterministic(recording: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    import rerun as rr

    runs = []
    for run in range(2):
        out = tmp_path / f"out{run}"
        assert main(["estimate", str(recording), "--out", str(out), "--quiet", "--json"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert Path(summary["mcap"]) == out / "run.mcap" and (out / "run.rrd").stat().st_size > 0
        runs.append((summary, read_topics(out / "run.mcap")))
    (s0, t0), (s1, t1) = runs
    assert s0["counters"] == s1["counters"]
    assert s0["counters"]["samples_processed"] == 121 - 2  # one CRC-broken, one NaN sample
    assert sorted(s0["rejects"]) == ["bad_crc", "incomplete_sample", "nan_value"]
    for topic in ("/estimate/state", "/estimate/residual", "/estimate/error", "/truth/state", "/mag/sample",
                  "/mag/reject", "/can/frames"):
        assert t0[topic] == t1[topic], topic  # bit-identical numbers
    # the filter converges from 52 km toward the truth within the hour
    err = t0["/estimate/error"]
    assert err[0]["rss_km"] > 30.0 and err[-1]["rss_km"] < 15.0
    reader = rr.chunk.RrdReader(str(tmp_path / "out0" / "run.rrd"))
    entities = {ch.entity_path for ch in reader.stream()}
    assert {"/error/rss_km", "/error/radial/plus3sigma_km", "/orbit/estimate", "/orbit/truth"} <= entities
    assert main(["review", str(tmp_path / "out0" / "run.mcap"), "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    for k in SPEC_KEYS:
        assert k in obj, k
    assert obj["n_updates"] == 119 and obj["rss_max_km"] > obj["rss_mean_km"] > 0


def test_estimate_bad_inputs_exit_2(tmp_path: Path, recording: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["estimate", str(tmp_path / "nowhere")]) == 2
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "frames.log").write_bytes((recording / "frames.log").read_bytes())
    (bad / "scenario.toml").write_text(SCENARIO.replace("[filter]", "[filter]\ndynamic = 'E'"))
    assert main(["estimate", str(bad), "--quiet", "--no-rrd", "--no-mcap"]) == 2
    assert "filter.dynamic" in capsys.readouterr().err


def test_resume_with_the_real_filter(recording: Path, tmp_path: Path) -> None:
    """run(A+B) vs run(A) → snapshot file → restore → run(B) with build_filter's UKF.

    Bit-identical: the models' EnvironmentCache evaluates every entry at its own µs key, so the
    geometry never depends on the history of requests (docs/guide/service.md: resume to the same final
    estimate).
    """
    from hil.estimation.setup import build_filter
    from hil.pipeline import load_snapshot, save_snapshot

    sc = parse_scenario((recording / "scenario.toml").read_text())
    frames = list(iter_frames(recording / "frames.log"))
    full = Collect()
    p_full = Pipeline(build_filter(sc), sc, [full], rx_is_mission_time=True)
    p_full.run(frames)
    a = Pipeline(build_filter(sc), sc, [], rx_is_mission_time=True)
    a.run(frames[: 5 * 40], close=False)
    save_snapshot(tmp_path / "snap.json", a.snapshot())
    part = Collect()
    b = Pipeline(build_filter(sc), sc, [part], rx_is_mission_time=True)
    b.restore(load_snapshot(tmp_path / "snap.json"))
    b.run(frames[5 * 40:])
    tail = [s for s in full.states if s.t_s > a.filter.t_s]
    assert len(tail) == len(part.states) > 60
    for x, y in zip(tail, part.states, strict=True):
        assert x.t_s == y.t_s
        np.testing.assert_array_equal(y.r_j2000_m, x.r_j2000_m)
        np.testing.assert_array_equal(y.v_j2000_m_s, x.v_j2000_m_s)
    assert b.counters == p_full.counters and b.rejects == p_full.rejects  # counters carried over


def test_smoother_takes_the_track_the_final_state_continues() -> None:
    from types import SimpleNamespace

    from hil.estimate import _last_contiguous
    from hil.estimation.ukf import FilterHistory

    def step(t0: float, t1: float) -> SimpleNamespace:
        return SimpleNamespace(t0_s=t0, t1_s=t1)

    first = tuple(step(12.0 * k, 12.0 * (k + 1)) for k in range(5))  # a pass abandoned at 60 s
    second = tuple(step(12.0 * k, 12.0 * (k + 1)) for k in range(8))  # the restarted track, to 96 s
    final = SimpleNamespace(t_s=96.0)
    h = FilterHistory(steps=first + second, final=final)  # type: ignore[arg-type]
    assert _last_contiguous(h).steps == second and _last_contiguous(h).final is final
    whole = FilterHistory(steps=second, final=final)  # type: ignore[arg-type]
    assert _last_contiguous(whole) is whole

"""Lock integrity: the windowed NIS monitor, batch acquisition, loss, re-acquisition, modes on the bus."""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg

from hil.estimation.batch import BatchSample, batch_fit
from hil.estimation.lock import MODES, NIS_CLIP, LockMonitor, physically_possible
from hil.estimation.setup import build_filter
from hil.estimation.ukf import FilterState
from hil.io.frames_source import iter_frames
from hil.io.truth import TruthSink, TruthTable
from hil.pipeline import Pipeline, Sink
from hil.scenario import load_scenario

#: 12 h at 30 s, 600 km, i = 60°, started 520 km and 200 m/s off in a direction of no particular meaning.
SCENARIO = """
name = "lock-600km"
epoch = "1999-06-01T00:00:00Z"
duration_h = 12.0
sample_interval_s = 30.0
[orbit]
perigee_altitude_km = 600.0
eccentricity = 0.004
inclination_deg = 60.0
raan_deg = 40.0
arg_perigee_deg = 10.0
true_anomaly_deg = 250.0
[sensor]
noise_nT = 20.0
seed = 5
[filter]
initial_position_error_km = [-300.0, 250.0, 340.0]
initial_velocity_error_m_s = [120.0, -100.0, 120.0]
measurement_noise_nT = 20.0
"""
JUMP_AT_H = 6.0
JUMP_M = 300e3


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from firmware_sim.generate import generate

    d = tmp_path_factory.mktemp("lock")
    (d / "sc.toml").write_text(SCENARIO)
    generate(d / "sc.toml", d / "rec", quiet=True)
    return d / "rec"


# ------------------------------------------------------------------------------------ the monitor


def test_one_outlier_does_not_trip_the_monitor_a_sustained_bias_does() -> None:
    rng = np.random.default_rng(1)
    m = LockMonitor(window=200)
    for _ in range(400):
        m.add(float(rng.chisquare(1)), 1)
    assert not m.lost and m.consistent and abs(m.mean - 1.0) < 0.4
    before = m.mean
    m.add(1e9, 1)  # a wild outlier: clipped, so it moves the mean by at most NIS_CLIP / window
    assert not m.lost and m.mean - before <= NIS_CLIP / 200 + 1e-12
    for _ in range(200):  # innovations at 1.8σ on average: a filter off by about its own noise
        m.add(float(rng.chisquare(1)) * 3.3, 1)
    assert m.lost and not m.consistent
    m.reset()
    assert m.n == 0 and not m.lost


def test_impossible_states() -> None:
    r = slice(0, 3)
    P = np.eye(6)
    assert physically_possible(np.array([7e6, 0, 0, 0, 7.5e3, 0.0]), P, r)
    assert not physically_possible(np.array([6e6, 0, 0, 0, 7.5e3, 0.0]), P, r)       # below the surface
    assert not physically_possible(np.array([7e7, 0, 0, 0, 7.5e3, 0.0]), P, r)       # beyond 10 R⊕
    assert not physically_possible(np.array([7e6, 0, math.nan, 0, 7.5e3, 0.0]), P, r)
    P_bad = P.copy()
    P_bad[1, 1] = math.inf
    assert not physically_possible(np.array([7e6, 0, 0, 0, 7.5e3, 0.0]), P_bad, r)
    big = np.eye(40)  # a covariance of the default filter's size, read-only as the filter holds it
    big[39, 38] = math.nan
    big.setflags(write=False)
    assert not physically_possible(np.array([7e6, 0, 0, 0, 7.5e3, 0.0]), big, r)
    assert not physically_possible(np.array([7e6, 0, 0, 0, 7.5e3, -math.inf]), np.eye(40), r)
    assert physically_possible(np.array([7e6, 0, 0, 0, 7.5e3, 0.0]), np.eye(40)[::2, ::2], r)  # any layout


# ------------------------------------------------------------------------------- batch acquisition


def _samples(rec: Path, hours: float) -> tuple[Any, list[BatchSample]]:
    sc = load_scenario(rec / "scenario.toml")
    b = build_filter(sc)

    class Grab(Sink):
        def __init__(self) -> None:
            self.s: list[BatchSample] = []

        def on_sample(self, r: Any) -> None:
            if r.t_s <= hours * 3600.0:
                y = np.array([float(np.linalg.norm(r.sample.b_body_nT))])
                self.s.append(BatchSample(r.t_s, y, b.measurement.for_sample(None), 400.0))

    g = Grab()
    p = Pipeline(build_filter(sc), sc, [g], rx_is_mission_time=True)
    for ev in iter_frames(rec / "frames.log"):
        if g.s and g.s[-1].t_s >= hours * 3600.0:
            break
        p.on_frame(*ev)
    return b, g.s


def test_batch_fit_finds_the_orbit_from_500_km_and_says_how_well(recording: Path) -> None:
    b, samples = _samples(recording, 3.2)
    table = TruthTable.from_csv(recording / "truth.csv")
    r_true, v_true, _ = table.state_at(float(b.unix_from_t_s(0.0)))
    sol = batch_fit(b.process, b.layout, samples, 0.0, b.x0, b.P0)
    err = sol.x0[:3] - r_true
    assert np.linalg.norm(b.x0[:3] - r_true) > 500e3
    # the fit explains the data: χ²/dof of a consistent fit is 1 ± √(2/dof) (dof ≈ 380)
    assert 0.7 < sol.chi2_dof < 1.5
    # and its covariance covers its error (NEES of 3 position axes below the 99.9 % point of χ²₃ = 16.3)
    nees = float(err @ np.linalg.solve(sol.P0[:3, :3], err))
    assert nees < 16.3, (np.linalg.norm(err), nees)
    assert np.linalg.norm(err) < 20e3


def test_the_batch_fit_holds_the_information_of_every_sample_of_the_arc(recording: Path) -> None:
    """Each sample is weighted with the noise of its cadence, so the fit uses every one of a default arc:
    every fourth of them holds a quarter of the information (the rows of the Jacobian change little over
    the 2 min between neighbours), and its position covariance is four times larger, each eigenvalue
    within the quarter's own sampling of the arc (interleaved subsets differ by the change of the rows
    over one interval, a few % of a revolution's variation)."""
    b, samples = _samples(recording, 3.2)
    assert len(samples) > 300
    full = batch_fit(b.process, b.layout, samples, 0.0, b.x0, b.P0)
    quarter = batch_fit(b.process, b.layout, samples[::4], 0.0, b.x0, b.P0)
    assert full.n_samples == len(samples) and quarter.n_samples == len(samples[::4])
    ratio = scipy.linalg.eigh(quarter.P0[:3, :3], full.P0[:3, :3], eigvals_only=True)
    np.testing.assert_allclose(ratio, 4.0, rtol=0.15)


def test_the_batch_hands_the_consider_parameters_over_with_their_correlation(recording: Path) -> None:
    """The consider batch (field error model): the same fit, a covariance that grows by S P_cc Sᵀ and
    carries P_xc = S P_cc, still a covariance."""
    b, samples = _samples(recording, 3.2)
    c = b.layout.consider
    assert b.layout.n_field == 25  # degrees 1–4 and the rotation
    sig = np.full(25, 5.0)
    plain = batch_fit(b.process, b.layout, samples, 0.0, b.x0, b.P0)
    cons = batch_fit(b.process, b.layout, samples, 0.0, b.x0, b.P0, consider_sigma_nT=sig,
                     covariance_scale=2.0)
    np.testing.assert_array_equal(cons.x0, plain.x0)
    np.testing.assert_allclose(np.diag(cons.P0)[c], 25.0)
    grown = cons.P0[:6, :6] - 2.0 * plain.P0[:6, :6]
    assert np.linalg.eigvalsh(0.5 * (grown + grown.T)).min() > -1e-9 * np.abs(grown).max()
    assert np.trace(grown[:3, :3]) > 0.0 and np.abs(cons.P0[:6, c]).max() > 0.0
    full = 0.5 * (cons.P0 + cons.P0.T)
    assert np.linalg.eigvalsh(full / np.sqrt(np.outer(np.diag(full), np.diag(full)))).min() > 0.0


def test_a_batch_with_no_fit_is_rejected_not_an_error(recording: Path) -> None:
    """An arc too short for any stage of the fit: a solution with χ²/dof = inf (rejected), the prior kept."""
    b, samples = _samples(recording, 0.2)
    sol = batch_fit(b.process, b.layout, samples[:2], 0.0, b.x0, b.P0)
    assert math.isinf(sol.chi2_dof) and sol.chi2_dof > 2.0
    np.testing.assert_array_equal(sol.x0, b.x0)


# ---------------------------------------------------- loss, re-acquisition, mode on the zenoh bus


class Track(Sink):
    def __init__(self) -> None:
        self.t_h: list[float] = []
        self.mode: list[str] = []
        self.rss_km: list[float] = []
        self.health: list[Any] = []

    def on_state(self, rec: Any) -> None:
        self.t_h.append(rec.t_s / 3600.0)
        self.mode.append(rec.mode)

    def on_error(self, rec: Any) -> None:
        self.rss_km.append(rec.rss_km)

    def on_health(self, rec: Any) -> None:
        self.health.append(rec)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_a_300_km_jump_is_detected_reacquired_and_the_mode_is_on_the_bus(recording: Path) -> None:
    from hil.io.zenoh_io import ZenohSink, ZenohWatcher, zenoh_config

    sc = load_scenario(recording / "scenario.toml")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    got: list[tuple[int, str]] = []
    lock = threading.Lock()

    def on_state(rec: dict[str, Any]) -> None:
        with lock:
            got.append((int(rec["pub"]["seq"]), rec["mode"]))

    zs = ZenohSink(zenoh_config(listen=[ep]), sc.name)
    watcher = ZenohWatcher(zenoh_config(connect=[ep], role="watch"), sc.name, on_state=on_state)
    try:
        deadline = time.monotonic() + 20.0
        while not zs.has_subscribers("state") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert zs.has_subscribers("state")
        track = Track()
        bundle = build_filter(sc)
        truth = TruthSink(TruthTable.from_csv(recording / "truth.csv"), [track])
        pipe = Pipeline(bundle, sc, [track, truth, zs], rx_is_mission_time=True)
        jumped_at = None
        for ev in iter_frames(recording / "frames.log"):
            pipe.on_frame(*ev)
            if jumped_at is None and track.t_h and track.t_h[-1] >= JUMP_AT_H:
                assert track.mode[-1] == "tracking", "not tracking before the jump"
                st = bundle.filter.state
                x = np.array(st.x)
                x[0:3] += JUMP_M * np.array([0.6, 0.0, 0.8])
                bundle.filter.set_state(FilterState(st.t_s, x, st.P, st.n_updates, st.n_rejected))
                jumped_at = len(track.mode)
        pipe.close()
        deadline = time.monotonic() + 10.0
        seen, quiet_since = -1, time.monotonic()
        while time.monotonic() < deadline and time.monotonic() - quiet_since < 2.0:
            with lock:
                if got and got[-1][0] == len(track.mode) - 1:
                    break
                if len(got) != seen:
                    seen, quiet_since = len(got), time.monotonic()
            time.sleep(0.05)
    finally:
        watcher.close()
        zs.close()
    assert jumped_at is not None
    modes = track.mode
    assert set(modes) <= set(MODES)
    t = np.array(track.t_h)
    # detected within one orbital period (97 min) of the jump, as "lost" on exactly one state
    lost = [i for i, m in enumerate(modes) if m == "lost"]
    assert len(lost) == 1 and lost[0] > jumped_at and t[lost[0]] - t[jumped_at] < 97.0 / 60.0
    # then re-acquisition, then tracking again, with the error back below 5 km by the end
    after = modes[lost[0] + 1:]
    assert after[0] == "reacquiring" and after[-1] == "tracking"
    assert np.all(np.array(track.rss_km[-60:]) < 5.0), track.rss_km[-60:]
    # the states reached the subscriber with their modes, in order.  The publisher drops rather than
    # blocks the estimator (congestion control DROP, hil.io.zenoh_io): on a CPU-starved machine a few
    # of a replay's states at full speed may be lost, which the subscriber sees as seq gaps
    with lock:
        seqs = [q for q, _ in got]
        assert seqs == sorted(set(seqs)) and seqs and seqs[-1] < len(modes)
        assert all(m == modes[q] for q, m in got)
        assert len(got) >= 0.99 * len(modes), (len(got), len(modes))
        assert {"lost", "reacquiring", "tracking"} <= {m for _, m in got}
    # /health carried the loss as an event and counts the modes
    ev = [h for h in track.health if h.event == "lost"]
    assert len(ev) == 1 and ev[0].mode == "reacquiring"
    final = track.health[-1]
    assert sum(final.mode_counts.values()) == len(modes) and final.mode_counts["lost"] == 1


@pytest.mark.slow
def test_a_tiny_p0_with_a_large_error_stays_acquiring_until_the_arc_restarts(recording: Path) -> None:
    """σ_pos 1 km against a 520 km error (strange but legal): the batch fits are rejected, a staged
    number of times, the arc restarts from the re-acquisition prior, and no state far off is published
    as ``tracking``."""
    from hil.estimation.acquisition import ARC_GROWTH, ARC_STAGE
    from hil.scenario import parse_scenario

    base = load_scenario(recording / "scenario.toml").to_dict()
    base["filter"].update({"sigma_position_km": 1.0, "sigma_velocity_m_s": 1.0})
    sc = parse_scenario(base, source="tiny-p0")
    track = Track()
    bundle = build_filter(sc)
    truth = TruthSink(TruthTable.from_csv(recording / "truth.csv"), [track])
    pipe = Pipeline(bundle, sc, [track, truth], rx_is_mission_time=True)
    for ev in iter_frames(recording / "frames.log"):
        pipe.on_frame(*ev)
    pipe.close()
    kinds = [e.kind for e in pipe.modes.events]
    assert "arc_restart" in kinds and "handover" in kinds
    first_restart = kinds.index("arc_restart")
    # the fit is retried as the arc grows by a stage, not at every sample
    assert kinds[:first_restart].count("batch_rejected") <= round((ARC_GROWTH - 1.0) / ARC_STAGE)
    rss = np.array(track.rss_km)
    modes = np.array(track.mode)
    assert not np.any((modes == "tracking") & (rss > 20.0)), "tracking while far off"
    # handed over from the restarted arc at about 10 h: below the sweep's 5 km by the end of the arc
    assert modes[-1] == "tracking" and np.all(rss[-10:] < 5.0), rss[-10:]


@pytest.mark.parametrize("measurement", ["scalar", "vector"])
def test_an_initial_estimate_below_the_surface_is_lifted_and_acquires(recording: Path,
                                                                      measurement: str) -> None:
    """An initial error of 980 km straight down (inside the envelope, below the surface at 600 km): the
    initial state is moved radially to the nominal orbit radius (an event says so), states the UKF's
    acquisition updates make impossible never hold the filter back in time (every state record is at
    its sample's time: a restart from an old state would make every later prediction longer), and the
    batch hands over to a filter that tracks below 5 km."""
    from hil.physics.orbits import kepler_to_cartesian
    from hil.scenario import parse_scenario

    base = load_scenario(recording / "scenario.toml")
    o = base.orbit
    r0, _ = kepler_to_cartesian(o.semi_major_axis_m, o.eccentricity_value, math.radians(o.inclination_deg),
                                math.radians(o.raan_deg), math.radians(o.arg_perigee_deg),
                                math.radians(o.true_anomaly_deg), 3.986004415e14)
    d = base.to_dict()
    down_km = -980.0 * np.asarray(r0) / np.linalg.norm(r0)
    d["filter"].update({"initial_position_error_km": [float(v) for v in down_km],
                        "initial_velocity_error_m_s": [0.0, 0.0, 0.0]})
    if measurement == "vector":
        d["filter"]["measurement"] = "vector"
    sc = parse_scenario(d, source=f"below-surface-{measurement}")
    bundle = build_filter(sc)
    assert not physically_possible(bundle.x0, bundle.P0, bundle.layout.r)

    class Behind(Track):
        def __init__(self) -> None:
            super().__init__()
            self.lag_s: list[float] = []

        def on_state(self, rec: Any) -> None:
            super().on_state(rec)
            self.lag_s.append(rec.t_s - bundle.filter.t_s)

    track = Behind()
    truth = TruthSink(TruthTable.from_csv(recording / "truth.csv"), [track])
    pipe = Pipeline(bundle, sc, [track, truth], rx_is_mission_time=True)
    for ev in iter_frames(recording / "frames.log"):
        pipe.on_frame(*ev)
    pipe.close()
    first = pipe.modes.events[0]
    assert first.kind == "impossible_state" and first.t_s == 0.0 and "nominal orbit radius" in first.detail
    assert max(abs(v) for v in track.lag_s) < 1e-6
    assert "handover" in [e.kind for e in pipe.modes.events]
    rss = np.array(track.rss_km)
    assert track.mode[-1] == "tracking" and np.all(rss[-10:] < 5.0), rss[-10:]

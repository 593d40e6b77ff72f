"""The persistent-step detector (hil.estimation.gating.StepDetector) alone, inside a filter, and wired
from the scenario: detection delay and false alarms against the statistics of white innovations, the
hold and its release, and state that survives a resume bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.gating import REASON_STEP, GateConfig, StepConfig, StepDetector
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter
from hil.scenario import parse_scenario

CFG = StepConfig(window=10, threshold_sigma=4.5, release_sigma=2.0, max_hold=150)


def _run(det: StepDetector, z: np.ndarray) -> np.ndarray:
    return np.array([det.observe(np.array([v])) for v in z])


def test_white_innovations_almost_never_hold() -> None:
    # T over a full window of white N(0, 1) is |N(0, 1)|: P(T > 4.5) = 6.8e-6 per sample, so 50 000
    # samples expect 0.34 alarms (correlated windows: fewer distinct ones).  Allow 2.
    z = np.random.default_rng(7).standard_normal(50_000)
    held = _run(StepDetector(CFG), z)
    starts = np.count_nonzero(held[1:] & ~held[:-1]) + int(held[0])
    assert starts <= 2


def test_a_two_sigma_step_is_held_soon_and_released_after_it_ends() -> None:
    rng = np.random.default_rng(3)
    z = rng.standard_normal(700)
    z[300:450] += 2.0  # a step of 2√S for 150 samples (30 min at 12 s)
    held = _run(StepDetector(CFG), z)
    first = int(np.argmax(held))
    # T ≈ 2k/√10 after k samples of step: above 4.5 from k ≈ 7; noise (σ 1) moves that by a few samples
    assert 300 <= first <= 300 + 14
    assert held[first:450].mean() > 0.95  # held for the rest of the step ...
    assert not held[450 + 2 * CFG.window:].any()  # ... and released within a window or two of its end
    assert not held[:300].any()


def test_max_hold_bounds_a_step_that_never_ends() -> None:
    det = StepDetector(StepConfig(window=5, threshold_sigma=3.0, release_sigma=1.0, max_hold=20))
    held = _run(det, np.full(200, 3.0))
    assert held.any()
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, held.astype(int), 0])))[::2]
    assert runs.max() == 20  # never longer than max_hold, then a fresh window


def test_disarmed_detector_forgets_and_never_holds() -> None:
    det = StepDetector(CFG)
    _run(det, np.full(9, 3.0))
    det.armed = False
    assert not _run(det, np.full(50, 3.0)).any()
    assert det.to_dict() == {"z": [], "hold": 0}
    det.armed = True
    assert not _run(det, np.full(9, 3.0)).any()  # the window refills from empty first


def test_state_round_trip_gives_the_same_decisions() -> None:
    z = np.random.default_rng(11).standard_normal(400) + np.r_[np.zeros(200), np.full(200, 1.8)]
    a = StepDetector(CFG)
    first = _run(a, z[:220])
    b = StepDetector(CFG)
    b.load(a.to_dict())
    assert a.holding == b.holding and first[-1]
    np.testing.assert_array_equal(_run(a, z[220:]), _run(b, z[220:]))


@pytest.mark.parametrize("kw", [dict(window=-1), dict(threshold_sigma=0.0), dict(release_sigma=5.0),
                                dict(max_hold=0), dict(threshold_sigma=math.inf)])
def test_bad_config_is_refused(kw: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        StepConfig(**kw)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- inside a filter


class _RW:
    """A random walk observed directly (σ_w² = 1e-4 per s, R = 1)."""

    def propagate(self, x: np.ndarray, w: np.ndarray, t0: float, t1: float) -> np.ndarray:
        return x + w

    def propagate_with_stm(self, x: np.ndarray, t0: float, t1: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.asarray(x, dtype=float).reshape(1), np.eye(1), np.eye(1)

    def process_noise_cov(self, t0: float, t1: float, x: np.ndarray | None = None) -> np.ndarray:
        return np.eye(1) * 1e-4 * (t1 - t0)

    def predict(self, x: np.ndarray, t: float) -> np.ndarray:
        return x

    def predict_with_jacobian(self, x: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(x, dtype=float).reshape(1), np.eye(1)

    def measurement_noise_cov(self, t: float) -> np.ndarray:
        return np.eye(1)


def _filter(kind: str, step: bool) -> UnscentedKalmanFilter | ExtendedKalmanFilter:
    st = FilterState(0.0, [0.0], [[1.0]])
    gate = GateConfig(threshold=25.0, warmup_updates=10)
    f: UnscentedKalmanFilter | ExtendedKalmanFilter
    if kind == "ukf":
        f = UnscentedKalmanFilter(_RW(), _RW(), st, gate=gate, kappa=0.0)
    else:
        f = ExtendedKalmanFilter(_RW(), _RW(), st, gate=gate)
    if step:
        f.step_detector = StepDetector(CFG)
    return f


def _measurements() -> np.ndarray:
    y = np.random.default_rng(5).standard_normal(900)
    y[400:550] += 2.5  # a 2.5σ step for 150 samples: each one passes the NIS gate (25 = 5σ)
    return y


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_filter_holds_the_step_and_keeps_its_estimate(kind: str) -> None:
    y = _measurements()
    out = {}
    for step in (False, True):
        f = _filter(kind, step)
        reasons, xs = [], []
        for k, yk in enumerate(y, 1):
            r = f.step([yk], float(k))
            reasons.append(r.reason)
            xs.append(float(f.x[0]))
        out[step] = (np.array(xs), reasons)
    x_off, r_off = out[False]
    x_on, r_on = out[True]
    assert REASON_STEP not in r_off and r_on.count(REASON_STEP) >= 120  # most of the 150 held
    # the truth is 0: without the detector the estimate follows the step (a 2.5 offset filtered with
    # a steady-state gain of ~0.01 per sample: ~1.5 after 150 samples); with it, it stays near 0
    assert abs(x_off[548]) > 1.0
    assert abs(x_on[548]) < 0.5


def test_filter_state_carries_the_detector_and_resume_is_bit_identical() -> None:
    y = _measurements()
    a = _filter("ukf", True)
    for k in range(1, 431):
        a.step([y[k - 1]], float(k))
    d = a.state.to_dict()
    assert d["step_detector"]["hold"] > 0  # mid-step
    b = _filter("ukf", True)
    b.set_state(FilterState.from_dict(d))
    for k in range(431, 900):
        ra, rb = a.step([y[k - 1]], float(k)), b.step([y[k - 1]], float(k))
        assert ra.reason == rb.reason
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    assert "step_detector" not in _filter("ukf", False).state.to_dict()


# ----------------------------------------------------------------------------- from the scenario

_SCEN = """
name = "step-keys"
epoch = "2000-01-01T12:00:00Z"
duration_h = 1.0
sample_interval_s = 30.0
[orbit]
perigee_altitude_km = 600.0
eccentricity = 0.0
inclination_deg = 98.3
[filter]
{extra}
"""


def test_scenario_keys_validate_and_build_the_detector() -> None:
    from hil.estimation.setup import build_filter

    with pytest.raises(ConfigError) as e:
        parse_scenario(_SCEN.format(extra="step_detector.window = 10\nstep_detector.release_sigma = 5.0"))
    assert e.value.key == "filter.step_detector.release_sigma"
    with pytest.raises(ConfigError) as e:
        parse_scenario(_SCEN.format(extra="step_detector.window = -1"))
    assert e.value.key == "filter.step_detector.window"
    assert build_filter(parse_scenario(_SCEN.format(extra=""))).filter.step_detector is None
    b = build_filter(parse_scenario(_SCEN.format(extra="step_detector.window = 12\n"
                                                       "step_detector.max_hold = 40")))
    det = b.filter.step_detector
    assert det is not None and det.config == StepConfig(window=12, max_hold=40)


def test_pipeline_disarms_the_detector_while_acquiring() -> None:
    from hil.estimation.setup import build_filter
    from hil.pipeline import Pipeline

    sc = parse_scenario(_SCEN.format(extra="step_detector.window = 10\nacquisition.enabled = true"))
    p = Pipeline(build_filter(sc), sc)
    assert p.acquiring and p.filter.step_detector is not None and not p.filter.step_detector.armed
    p.modes.mode = "tracking"
    p._apply_mode()
    assert p.filter.step_detector.armed

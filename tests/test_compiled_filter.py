"""The compiled filter step (hil.estimation.compiled) against the numpy reference it replaces.

Both implementations run the same pipeline on the shipped MAGSAT-like recording; every state record's
mean and covariance must agree to ≤ 1e-9 relative (a component's difference against its own scale,
|x_i| + σ_i; a covariance entry against √(P_ii P_jj)).  The recording's own scenario exercises
acquisition (κ switching, underweighting), the gate, the step detector and the ring-current state;
a variant adds degree-1 consider parameters (switched on during the run), RSW process noise and
three vector-bias states; another the derived field-model corrections and rotation without the ring
current, for the UKF and the EKF; the EKF runs the benchmark case.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.errors import ConfigError, EstimationError
from hil.estimation.compiled import CompiledEKF, CompiledUKF
from hil.estimation.setup import build_filter
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter
from hil.io.frames_source import iter_frames
from hil.pipeline import Pipeline, Sink
from hil.scenario import Scenario, load_scenario

REC = Path(__file__).resolve().parents[1] / "recordings" / "magsat-1980-02-02"
FRAMES_PER_SAMPLE = 5
TOL = 1e-9


class _States(Sink):
    def __init__(self) -> None:
        self.x: list[Any] = []
        self.P: list[Any] = []
        self.accepted: list[bool] = []

    def on_state(self, rec: Any) -> None:
        self.x.append(np.array(rec.x))
        self.P.append(np.array(rec.P))

    def on_residual(self, rec: Any) -> None:
        self.accepted.append(bool(rec.result.accepted))


def _run(scenario: Scenario, implementation: str, n_samples: int) -> tuple[_States, Any]:
    bundle = build_filter(scenario, implementation=implementation)
    sink = _States()
    pipe = Pipeline(bundle, scenario, [sink], rx_is_mission_time=True)
    pipe.run(itertools.islice(iter_frames(REC / "frames.log"), n_samples * FRAMES_PER_SAMPLE))
    return sink, bundle.filter


def _assert_agree(a: _States, b: _States) -> None:
    assert len(a.x) == len(b.x) > 0
    assert a.accepted == b.accepted
    x_a, x_b = np.array(a.x), np.array(b.x)
    P_a, P_b = np.array(a.P), np.array(b.P)
    sig = np.sqrt(np.einsum("kii->ki", P_b))
    rel_x = np.abs(x_a - x_b) / (np.abs(x_b) + sig)
    assert float(rel_x.max()) <= TOL, f"mean differs by {rel_x.max():.2e} relative"
    rel_P = np.abs(P_a - P_b) / (sig[:, :, None] * sig[:, None, :])
    assert float(rel_P.max()) <= TOL, f"covariance differs by {rel_P.max():.2e} relative"


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(REC / "scenario.toml")


def test_default_is_compiled(scenario: Scenario) -> None:
    assert type(build_filter(scenario).filter) is CompiledUKF
    ekf = replace(scenario, filter=replace(scenario.filter, type="ekf"))
    assert type(build_filter(ekf).filter) is CompiledEKF
    assert type(build_filter(scenario, implementation="reference").filter) is UnscentedKalmanFilter
    with pytest.raises(ConfigError):
        build_filter(scenario, implementation="fast")


def test_ukf_pipeline_matches_reference(scenario: Scenario) -> None:
    """Acquisition from ~1000 km with κ = 0 and underweighting, gate, step detector, ring current."""
    ref, f_ref = _run(scenario, "reference", 160)
    cmp_, f_cmp = _run(scenario, "compiled", 160)
    _assert_agree(cmp_, ref)
    assert f_cmp.n_updates == f_ref.n_updates and f_cmp.n_rejected == f_ref.n_rejected


def test_ukf_consider_rsw_vector_bias_matches_reference(scenario: Scenario) -> None:
    """Schmidt consider states switched on mid-run, RSW process noise, three bias states."""
    f = replace(scenario.filter, consider_field_degree=1, consider_field_start_h=0.2,
                field_correction="consider", field_rotation=False,
                process_noise_acc_rsw_m_s2=(2e-5, 1e-6, 2e-5), estimate_bias="xyz", acquisition=False,
                initial_position_error_km=(2.0, -2.0, 2.0), initial_velocity_error_m_s=(2.0, 2.0, -2.0),
                sigma_position_km=10.0, sigma_velocity_m_s=10.0)
    sc = replace(scenario, filter=f)
    ref, _ = _run(sc, "reference", 120)
    cmp_, f_cmp = _run(sc, "compiled", 120)
    assert f_cmp.consider is not None
    _assert_agree(cmp_, ref)


@pytest.mark.parametrize("measurement", [None, "vector"])
def test_ukf_field_corrections_and_rotation_match_reference(scenario: Scenario,
                                                             measurement: str | None) -> None:
    """The derived field-model error (corrections of degrees 1–4, or 1–6 for the vector measurement, and
    the rotation, estimated) without the ring current, scalar and vector with three biases: the update
    kernel's own correction terms."""
    f = replace(scenario.filter, estimate_external_field=False, measurement=measurement,
                estimate_bias="xyz" if measurement else scenario.filter.estimate_bias)
    sc = replace(scenario, filter=f)
    ref, _ = _run(sc, "reference", 120)
    cmp_, f_cmp = _run(sc, "compiled", 120)
    lay = build_filter(sc).layout
    n_corr = 24 if measurement is None else 48  # degrees 1–4 (scalar) or 1–6 (vector)
    assert (lay.n_consider, lay.n_rotation, lay.n_external) == (n_corr, 1, 0) and f_cmp.consider is None
    assert float(np.abs(np.array(ref.x)[-1, lay.consider]).max()) > 0.0  # the corrections moved
    _assert_agree(cmp_, ref)


@pytest.mark.parametrize("measurement", [None, "vector"])
def test_ekf_field_corrections_and_rotation_match_reference(scenario: Scenario, measurement: str | None,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """The EKF with the derived field-model error: its measurement with the corrections and the rotation
    runs in the compiled kernel (every update), and agrees with the reference's numpy Jacobian."""
    import hil.estimation.compiled as compiled

    calls = []
    kernel = compiled.ekf_corrected_measurement_kernel

    def counted(*args: Any) -> Any:
        calls.append(1)
        return kernel(*args)

    f = replace(scenario.filter, type="ekf", estimate_external_field=False, measurement=measurement,
                estimate_bias="xyz" if measurement else scenario.filter.estimate_bias, acquisition=False,
                initial_position_error_km=(1.0, -1.0, 1.0), initial_velocity_error_m_s=(1.0, 1.0, -1.0),
                sigma_position_km=10.0, sigma_velocity_m_s=10.0)
    sc = replace(scenario, filter=f)
    ref, _ = _run(sc, "reference", 120)
    monkeypatch.setattr(compiled, "ekf_corrected_measurement_kernel", counted)
    cmp_, f_cmp = _run(sc, "compiled", 120)
    lay = build_filter(sc).layout
    assert lay.n_consider > 0 and lay.n_rotation == 1 and f_cmp.consider is None
    assert len(calls) == f_cmp.n_updates + f_cmp.n_rejected > 0
    assert float(np.abs(np.array(ref.x)[-1, lay.consider]).max()) > 1.0  # nT: the corrections moved
    _assert_agree(cmp_, ref)


@pytest.mark.parametrize("estimate_bias", ["x", "none"])
def test_ekf_matches_reference(scenario: Scenario, estimate_bias: str) -> None:
    f = replace(scenario.filter, type="ekf", estimate_bias=estimate_bias, acquisition=False,
                initial_position_error_km=(1.0, -1.0, 1.0), initial_velocity_error_m_s=(1.0, 1.0, -1.0),
                sigma_position_km=10.0, sigma_velocity_m_s=10.0,
                process_noise_acc_rsw_m_s2=(2e-5, 1e-6, 2e-5) if estimate_bias == "none" else None)
    sc = replace(scenario, filter=f)
    ref, _ = _run(sc, "reference", 120)
    cmp_, _ = _run(sc, "compiled", 120)
    _assert_agree(cmp_, ref)


def test_set_state_and_scaling_take_effect(scenario: Scenario) -> None:
    """A re-inflated state set on the filter and a κ switch reach the compiled kernels."""
    runs = {}
    for impl in ("reference", "compiled"):
        b = build_filter(scenario, implementation=impl)
        filt, meas = b.filter, b.measurement
        t_s = 12.0
        filt.predict(t_s)
        filt.set_state(FilterState(t_s, filt.x, np.array(filt.P) * 4.0))
        filt.set_scaling(kappa=0.0)
        filt.underweight_p = 0.5
        res = filt.update(np.array([30000.0]), t_s, model=meas.for_sample([1.0, 0.0, 0.0, 0.0]))
        filt.predict(24.0)
        runs[impl] = (res, np.array(filt.x), np.array(filt.P))
    (r_ref, x_ref, P_ref), (r_cmp, x_cmp, P_cmp) = runs["reference"], runs["compiled"]
    assert r_cmp.accepted == r_ref.accepted
    assert math.isclose(r_cmp.nis, r_ref.nis, rel_tol=TOL)
    assert math.isclose(float(r_cmp.S[0, 0]), float(r_ref.S[0, 0]), rel_tol=TOL)
    # field corrections not yet switched on move by ~1e-17 nT: rounding, held to 1e-12 absolute (m, m/s, nT)
    np.testing.assert_allclose(x_cmp, x_ref, rtol=TOL, atol=1e-12)
    np.testing.assert_allclose(P_cmp, P_ref, rtol=1e-8, atol=1e-9 * float(np.abs(P_ref).max()))


def test_foreign_models_use_the_reference_methods() -> None:
    """Models other than the orbit filter's own run through the reference code, same result."""

    class RW:
        def propagate(self, x: Any, w: Any, t0: float, t1: float) -> Any:
            return x + w

        def process_noise_cov(self, t0: float, t1: float, x: Any) -> Any:
            return np.eye(1) * (t1 - t0)

        def predict(self, x: Any, t: float) -> Any:
            return x

        def measurement_noise_cov(self, t: float) -> Any:
            return np.eye(1)

    out = []
    for cls in (UnscentedKalmanFilter, CompiledUKF):
        f = cls(RW(), RW(), FilterState(0.0, [0.0], [[1.0]]))
        r = f.step([0.3], 1.0)
        out.append((float(f.x[0]), float(f.P[0, 0]), r.nis))
    assert out[0] == out[1]


def test_stage_arrays_equal_the_process_models_geometry(scenario: Scenario) -> None:
    """Cadence-cached stage geometry = the model's own per prediction, also when an interval a rounding
    longer than a multiple of the step needs one more sub-step, or the cadence changes."""
    from hil.estimation.compiled import StageArrays

    proc = build_filter(scenario).process
    stages = StageArrays(proc, ahead=20)
    t = 0.0
    for k in range(60):
        dt = 12.0 if k % 7 else 12.0 + 3e-11  # 12 s + rounding: 3 sub-steps of 6 s instead of 2
        if k == 30:
            dt = 60.0
        _assert_model_geometry(stages, proc, t, dt)
        t += dt


def _assert_model_geometry(stages: Any, proc: Any, t: float, dt: float) -> None:
    """The stage arrays' geometry of the prediction t → t + dt is the process model's, bit for bit."""
    nsub, h, ms, suns, moons = stages.get(t, t + dt)
    n_ref, h_ref, se = proc.stage_environment(t, t + dt)
    assert (nsub, h) == (n_ref, h_ref)
    np.testing.assert_array_equal(ms, se.m_j2000_to_itrf)
    np.testing.assert_array_equal(suns, se.sun_j2000_m)
    np.testing.assert_array_equal(moons, se.moon_j2000_m)


def test_stage_arrays_grow_along_a_regular_cadence(scenario: Scenario) -> None:
    """A regular cadence makes each fill twice the last one (up to FILL_GROWTH_MAX · ahead predictions),
    a break starts again at ``ahead``; the geometry stays the model's."""
    from hil.estimation.compiled import StageArrays

    proc = build_filter(scenario).process
    stages = StageArrays(proc, ahead=3)
    sizes = []
    t = 0.0
    for k in range(70):
        dt = 12.0 if k != 40 else 30.0
        n_before = stages._last_j, stages._next
        _assert_model_geometry(stages, proc, t, dt)
        if (stages._last_j, stages._next) != n_before:
            sizes.append(stages._last_j)
        t += dt
    assert sizes[:5] == [3, 6, 12, 12, 12] and sizes[5] == 3  # k = 40 breaks the cadence


def test_attitude_binding_equals_quat_to_matrix() -> None:
    """The per-sample attitude matrix (scalar arithmetic) is quat_to_matrix's, bit for bit."""
    from hil.estimation.field_measurement import FieldMeasurementModel
    from hil.physics.attitude import quat_to_matrix

    rng = np.random.default_rng(7)
    for _ in range(500):
        q = rng.standard_normal(4) * rng.uniform(0.01, 100.0)
        np.testing.assert_array_equal(FieldMeasurementModel._attitude(q), quat_to_matrix(q))

    for bad in ([0.0, 0.0, 0.0, 0.0], [1.0, math.nan, 0.0, 0.0], [1.0, 0.0, 0.0]):
        with pytest.raises(EstimationError):
            FieldMeasurementModel._attitude(bad)


def test_smoother_on_the_compiled_history_matches_the_reference(scenario: Scenario) -> None:
    """The cross-covariances the compiled predict records give the reference's RTS smoother track."""
    from hil.bench import bench_scenario, load_samples, prepared_inputs
    from hil.estimation.smoother import UnscentedRTSSmoother

    sc = bench_scenario(scenario, "ukf")
    samples = load_samples(REC / "frames.log", 60)
    tracks = {}
    for impl in ("reference", "compiled"):
        b = build_filter(sc, implementation=impl)
        b.filter.record_history = True
        t, y, q = prepared_inputs(b, samples)
        for k in range(len(t)):
            b.filter.predict(t[k])
            b.filter.update(y[k], t[k], model=b.measurement.for_sample(q[k]))
        tracks[impl] = UnscentedRTSSmoother().smooth(b.filter.history())
    ref, cmp_ = tracks["reference"], tracks["compiled"]
    sig = np.sqrt(np.einsum("kii->ki", ref.P))
    assert float((np.abs(cmp_.x - ref.x) / (np.abs(ref.x) + sig)).max()) <= TOL
    assert float((np.abs(cmp_.P - ref.P) / (sig[:, :, None] * sig[:, None, :])).max()) <= TOL


def test_the_cross_covariance_is_left_out_only_without_a_history(scenario: Scenario) -> None:
    """Without ``record_history`` the compiled UKF skips the smoother's cross-covariance and its state is
    the same bits; with it, the cross-covariance is the reference's; a history without it is refused."""
    from hil.bench import bench_scenario, load_samples, prepared_inputs
    from hil.estimation.filter_records import FilterHistory
    from hil.estimation.smoother import UnscentedRTSSmoother

    sc = bench_scenario(scenario, "ukf")
    samples = load_samples(REC / "frames.log", 20)
    runs = {}
    for impl, hist in (("compiled", False), ("compiled", True), ("reference", True)):
        b = build_filter(sc, implementation=impl)
        b.filter.record_history = hist
        t, y, q = prepared_inputs(b, samples)
        recs = []
        for k in range(len(t)):
            recs.append(b.filter.predict(t[k]))
            b.filter.update(y[k], t[k], model=b.measurement.for_sample(q[k]))
        runs[(impl, hist)] = (recs, np.array(b.filter.x), np.array(b.filter.P), b.filter.state)
    bare, kept, ref = runs[("compiled", False)], runs[("compiled", True)], runs[("reference", True)]
    assert all(r is None or r.C is None for r in bare[0])
    assert np.array_equal(bare[1], kept[1]) and np.array_equal(bare[2], kept[2])
    for a, b_ in zip(kept[0], ref[0], strict=True):
        if a is None:
            continue
        s = np.sqrt(np.outer(np.diagonal(a.P0), np.diagonal(a.P1)))
        assert a.C is not None and float((np.abs(a.C - b_.C) / s).max()) <= TOL
    steps = tuple(r for r in bare[0] if r is not None)
    with pytest.raises(EstimationError, match="cross-covariance"):
        UnscentedRTSSmoother().smooth(FilterHistory(steps, bare[3]))


@pytest.mark.parametrize("kind", ["ukf", "ekf"])
def test_vector_measurement_matches_reference(scenario: Scenario, kind: str) -> None:
    """The vector model (m = 3, body frame, three biases, ring current) through both implementations."""
    f = replace(scenario.filter, type=kind, measurement="vector", estimate_bias="xyz", acquisition=False,
                initial_position_error_km=(1.0, -1.0, 1.0), initial_velocity_error_m_s=(1.0, 1.0, -1.0),
                sigma_position_km=10.0, sigma_velocity_m_s=10.0)
    sc = replace(scenario, filter=f)
    ref, _ = _run(sc, "reference", 60)
    cmp_, f_cmp = _run(sc, "compiled", 60)
    assert f_cmp.measurement.m == 3
    _assert_agree(cmp_, ref)

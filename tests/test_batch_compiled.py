"""The batch fit's compiled residuals (hil.estimation.compiled_batch) against the per-sample reference.

On the shipped MAGSAT-like recording, states like the fit's (a start, its difference columns, and
states with the field-model corrections, the rotation, the ring current and the biases moved) give the
same whitened residuals by :class:`~hil.estimation.compiled_batch.BatchArrays` as by the reference
:func:`hil.estimation.batch._residuals`, to ≤ 1e-9 relative (an entry's difference against the
measurement's scale |y|/σ), for the recording's filter (scalar |B|, B*, ring current, corrections of
degrees 1–4 and the rotation), scalar with a bias, the vector measurement with three biases (corrections
of degrees 1–6), and the default filter of a minimal ``[filter]`` section; whole fits agree to rounding.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.estimation.batch import BatchSample, _residuals, batch_fit
from hil.estimation.compiled_batch import BatchArrays
from hil.estimation.setup import build_filter
from hil.io.frames_source import iter_frames
from hil.pipeline import Pipeline, Sink
from hil.scenario import Scenario, load_scenario, parse_scenario

REC = Path(__file__).resolve().parents[1] / "recordings" / "magsat-1980-02-02"
FRAMES_PER_SAMPLE = 5
N_SAMPLES = 240  # 48 min at 12 s
TOL = 1e-9


class _Samples(Sink):
    def __init__(self) -> None:
        self.raw: list[tuple[float, Any, Any]] = []

    def on_sample(self, rec: Any) -> None:
        s = rec.sample
        self.raw.append((float(rec.t_s), np.array(s.b_body_nT), np.array(s.q_body_from_j2000)))


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(REC / "scenario.toml")


@pytest.fixture(scope="module")
def raw(scenario: Scenario) -> list[tuple[float, Any, Any]]:
    sink = _Samples()
    pipe = Pipeline(build_filter(scenario), scenario, [sink], rx_is_mission_time=True)
    pipe.run(itertools.islice(iter_frames(REC / "frames.log"), N_SAMPLES * FRAMES_PER_SAMPLE))
    return sink.raw


def _variant(scenario: Scenario, name: str) -> Scenario:
    f = scenario.filter
    if name == "scalar_bias":
        f = replace(f, measurement="scalar_bias", estimate_bias="x")
    elif name == "vector":
        f = replace(f, measurement="vector", estimate_bias="xyz")
    elif name == "minimal":
        d = scenario.to_dict()
        d["filter"] = {"initial_position_error_km": [20.0, -20.0, 20.0],
                       "initial_velocity_error_m_s": [20.0, 20.0, -20.0]}
        return parse_scenario(d, source="minimal-filter")
    return replace(scenario, filter=f)


def _bundle_samples(sc: Scenario, raw: list[tuple[float, Any, Any]]) -> tuple[Any, list[BatchSample]]:
    b = build_filter(sc)
    meas = b.measurement
    vector = int(meas.m) == 3
    r2 = float(meas.sigma_nT) ** 2
    out = []
    for t, bb, q in raw:
        y = bb if vector else np.array([float(np.linalg.norm(bb))])
        out.append(BatchSample(t, y, meas.for_sample(q), r2))
    return b, out


def _states(b: Any) -> Any:
    """A start at the prior, its difference columns (position, velocity, biases), and states with every
    non-dynamic state moved (corrections, rotation, ring current, biases) and the orbit 5 km off."""
    lay = b.layout
    x0 = np.asarray(b.x0, dtype=np.float64)
    rows = [x0.copy()]
    for i, step in [*((i, 20.0) for i in range(3)), *((i, 0.02) for i in range(3, 6)),
                    *((i, 0.5) for i in range(lay.bias.start, lay.bias.stop))]:
        x = x0.copy()
        x[i] += step
        rows.append(x)
    rng = np.random.default_rng(7)
    for k in range(3):
        x = x0.copy()
        x[0:3] += rng.normal(size=3) * 5e3
        x[3:6] += rng.normal(size=3) * 5.0
        x[lay.bias] += rng.normal(size=lay.n_bias) * 20.0
        x[lay.external] += rng.normal(size=lay.n_external) * 15.0
        x[lay.consider] += rng.normal(size=lay.n_field) * (3.0 if k else 0.0)
        rows.append(x)
        rows.append(x.copy())  # a repeated row: its dynamic part is integrated once
    return np.array(rows)


@pytest.mark.parametrize("variant", ["recording", "scalar_bias", "vector", "minimal"])
def test_compiled_residuals_match_the_reference(scenario: Scenario, raw: list[tuple[float, Any, Any]],
                                                variant: str) -> None:
    sc = _variant(scenario, variant)
    b, samples = _bundle_samples(sc, raw)
    lay = b.layout
    if variant == "vector":
        assert (b.measurement.m, lay.n_bias) == (3, 3)
    if variant == "scalar_bias":
        assert lay.n_bias == 1
    assert lay.n_field > 0 and lay.n_rotation == 1  # the field-model corrections and the rotation
    arrays = BatchArrays.build(b.process, samples, 0.0)
    assert arrays is not None and arrays.n_samples == len(samples) == N_SAMPLES
    X = _states(b)
    scale = np.concatenate([np.abs(s.y) / np.sqrt(s.r_nT2) for s in samples])
    for K in (3, 100, len(samples)):  # the arc's stages are prefixes of its samples
        ref = _residuals(b.process, 0.0, X, samples[:K])
        fast = arrays.residuals(X, K)
        assert fast.shape == ref.shape == (X.shape[0], K * b.measurement.m)
        rel = np.abs(fast - ref) / scale[None, : ref.shape[1]]
        assert float(rel.max()) <= TOL, f"{variant}, {K} samples: {rel.max():.2e} relative"
    assert float(np.abs(ref).max()) < 1e5  # finite residuals: the comparison is of the physics


@pytest.mark.parametrize("starts", [1, 5])
def test_compiled_and_reference_fits_agree(scenario: Scenario, raw: list[tuple[float, Any, Any]],
                                           starts: int) -> None:
    """A whole fit (the arc's stages, the consider covariance; one or five starts) by both paths.

    The residuals differ by ~1e-13 (an ulp of |B|/σ); the iterations of a fit that has not converged
    within ``max_iter`` (this short arc) carry that to ~1e-9 of the cost and ~1e-8 σ of the solution.
    One start: the same iterations, solution, covariance and costs to that.  Five starts that converge
    to the same minimum: which one wins is a tie the rounding decides, and each stops within the fit's
    convergence tolerance (1e-4 σ + 1 % of the difference step per parameter), so the solutions agree
    to that."""
    b, samples = _bundle_samples(scenario, raw[:150])
    x_prior = np.asarray(b.x0, dtype=np.float64).copy()
    x_prior[0:3] += np.array([8e3, -5e3, 3e3])
    lay = b.layout
    kw: dict[str, Any] = {"start_sigma_m": 5e3 if starts > 1 else 0.0,
                          "consider_sigma_nT": np.full(lay.n_field, 2.0)}
    ref = batch_fit(b.process, lay, samples, 0.0, x_prior, b.P0, compiled=False, **kw)
    fast = batch_fit(b.process, lay, samples, 0.0, x_prior, b.P0, **kw)
    assert len(fast.costs) == len(ref.costs) == starts and fast.n_samples == ref.n_samples
    np.testing.assert_allclose(fast.costs, ref.costs, rtol=1e-8)
    assert fast.chi2_dof == pytest.approx(ref.chi2_dof, rel=1e-8)
    assert fast.rms_residual_nT == pytest.approx(ref.rms_residual_nT, rel=1e-8)
    sig = np.sqrt(np.diagonal(ref.P0))
    dx = np.abs(fast.x0 - ref.x0)
    dP = float((np.abs(fast.P0 - ref.P0) / np.outer(sig, sig)).max())
    if starts == 1:
        assert (fast.iterations, fast.start) == (ref.iterations, ref.start)
        assert float((dx[:6] / sig[:6]).max()) <= 1e-6 and dP <= 1e-6
    else:
        step = np.array([20.0] * 3 + [0.02] * 3)
        assert np.all(dx[:6] <= 2.0 * (1e-4 * sig[:6] + 0.01 * step)) and dP <= 1e-3
    assert np.array_equal(fast.x0[6:], ref.x0[6:])  # the states not fitted stay at the prior


def test_other_models_use_the_reference(scenario: Scenario, raw: list[tuple[float, Any, Any]]) -> None:
    """A measurement model that is not the orbit filter's own: no compiled arrays, the fit still runs."""
    b, samples = _bundle_samples(scenario, raw[:20])

    class Radius:
        m = 1

        def predict(self, X: Any, t_s: float) -> Any:
            return np.linalg.norm(np.asarray(X)[:, 0:3], axis=1).reshape(-1, 1) / 1e3

    own = [BatchSample(s.t_s, np.array([6.9e3]), Radius(), 1.0) for s in samples]
    assert BatchArrays.build(b.process, own, 0.0) is None
    mixed = [*samples[:10], *own[10:]]
    assert BatchArrays.build(b.process, mixed, 0.0) is None
    sol = batch_fit(b.process, b.layout, own, 0.0, b.x0, b.P0, max_iter=2)
    assert np.isfinite(sol.x0).all()


def test_the_arrays_of_a_fit_serve_a_refit_of_the_same_samples(scenario: Scenario,
                                                               raw: list[tuple[float, Any, Any]]) -> None:
    """The acquisition's multi-start retry reuses the first fit's arrays: the same result bit for bit;
    arrays of other samples or another epoch are not used."""
    b, samples = _bundle_samples(scenario, raw[:40])
    arrays = BatchArrays.build(b.process, samples, 0.0)
    assert arrays is not None and arrays.serves(b.process, samples, 0.0)
    assert not arrays.serves(b.process, samples[:-1], 0.0) and not arrays.serves(b.process, samples, 12.0)
    assert not arrays.serves(b.process, [*samples[:-1], replace(samples[-1])], 0.0)
    plain = batch_fit(b.process, b.layout, samples, 0.0, b.x0, b.P0, max_iter=3)
    reused = batch_fit(b.process, b.layout, samples, 0.0, b.x0, b.P0, max_iter=3, arrays=arrays)
    other = BatchArrays.build(b.process, samples[:30], 0.0)
    rebuilt = batch_fit(b.process, b.layout, samples, 0.0, b.x0, b.P0, max_iter=3, arrays=other)
    for sol in (reused, rebuilt):
        assert np.array_equal(sol.x0, plain.x0) and np.array_equal(sol.P0, plain.P0)
        assert sol.costs == plain.costs and sol.iterations == plain.iterations

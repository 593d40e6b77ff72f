"""Orbit process and field measurement models of the filters (orbit_process, field_measurement).

What is proved, and where each tolerance comes from:

* the fused kernel computes the same accelerations as :func:`hil.physics.forces.acceleration_j2000_m_s2`
  (rounding: 1e-12 relative; the kernel's 2 Bowring iterations agree with 4 to 2e-9 m in height);
* a batch of 27 sigma points gives exactly what each point gives alone (same arithmetic);
* RK4 with a point-mass force reproduces Kepler: the error of RK4 over one orbit scales as h⁴, and for
  n h = 6.6e-3 rad (6 s in LEO) the phase error 2π (n h)⁴/120 ≈ 1e-10 rad is < 1 mm — bound 1 cm, and
  halving h must divide the error by 16 ± 30 %;
* the STM and Γ are the exact Jacobians of the RK4 map (internal differentiation), so they agree with
  central differences of :meth:`propagate` to the differences' own error: rounding ε|x₁|/δ
  (2.2e-16 · 7e6 m / 1 m ≈ 1.6e-9 in the normalised Φ), truncation δ²·|∂³x₁| (< 1e-12) → 1e-7;
* drag partials (the part of A that is tiny next to gravity) are checked on the difference of the
  Case E and Case C derivatives, which is the drag term alone (identical gravity bits cancel);
* measurement Jacobians against central differences: |∂²B| δ/|∂B| ≈ 4 δ/r (δ = 1 m) → 1e-6 relative;
* the UKF's predicted covariance over 30 s equals the EKF's Φ P Φᵀ + Γ Q Γᵀ to the nonlinearity:
  the UT and the linearisation differ at second order (odd moments cancel), ε² with
  ε ≈ 3γσ_r/r = 3·√3·100 m/7e6 m ≈ 7e-5, so the whitened eigenvalues must be 1 ± O(ε² ≈ 5e-9): bound 1e-6
  (measured: 8e-11 at σ_r = 100 m, growing as σ² — 7e-9 at 1 km, 7e-7 at 10 km).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from hil.errors import ConfigError, EstimationError
from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.field_measurement import ScalarBiasFieldModel, ScalarFieldModel, VectorFieldModel
from hil.estimation.orbit_process import (
    EnvironmentCache,
    GeometryMemo,
    OrbitProcessModel,
    geometry_memo,
    rk4_substeps,
)
from hil.estimation.state_layout import StateLayout
from hil.estimation.ukf import FilterState, UnscentedKalmanFilter
from hil.geomag.igrf import IGRFModel
from hil.physics.atmosphere import load_harris_priester_table
from hil.physics.forces import Environment, ForceModel, acceleration_j2000_m_s2, paper_case
from hil.physics.frames import geodetic_from_itrf
from hil.physics.gravity import load_gravity_field
from hil.physics.orbits import cartesian_to_kepler, kepler_to_cartesian, rsw_matrix
from hil.physics.time import PAPER_EOP_2000, Timescale

EPOCH = "2000-01-01T12:00:00Z"
RE = 6378137.0


@pytest.fixture(scope="module")
def env() -> Environment:
    return Environment(Timescale(PAPER_EOP_2000).from_iso(EPOCH))


@pytest.fixture(scope="module")
def cache(env: Environment) -> EnvironmentCache:
    return EnvironmentCache(env)


@pytest.fixture(scope="module")
def igrf() -> IGRFModel:
    return IGRFModel("IGRF9", 13)


def test_cache_lookups_equal_the_environment_bit_for_bit(env: Environment) -> None:
    """Fresh and non-fresh lookups, overlapping requests and period-ahead chunks all give the values of
    ``Environment.at`` at each time's µs key; a non-fresh lookup evaluates only the absent times."""
    c = EnvironmentCache(env, memo=GeometryMemo())  # its own memo: the counts below are this test's
    a = 100.0 + 3.0 * np.arange(9)
    first = c.lookup(a, period_s=12.0)
    n0 = c.n_evaluated
    b = np.concatenate([a[4:], 5000.5 + 2.0 * np.arange(5), a[:2]])  # mixes cached and new times
    got = c.lookup(b, fresh=False)
    assert c.n_evaluated - n0 == 5
    for times, g in ((a, first), (b, got)):
        want = env.at(np.rint(times * 1e6) / 1e6)
        assert np.array_equal(g.m_j2000_to_itrf, want.m_j2000_to_itrf.reshape(-1, 3, 3))
        assert np.array_equal(g.sun_j2000_m, want.sun_j2000_m.reshape(-1, 3))
        assert np.array_equal(g.moon_j2000_m, want.moon_j2000_m.reshape(-1, 3))
    again = c.lookup(b)  # every time cached: nothing evaluated, same values
    assert c.n_evaluated - n0 == 5
    assert np.array_equal(again.m_j2000_to_itrf, got.m_j2000_to_itrf)
    assert np.array_equal(again.decimal_year, got.decimal_year)
    small = EnvironmentCache(env, chunk_intervals=1, max_entries=6, memo=None)
    small.lookup(a[:4])
    c_new = np.array([a[0], 7000.5, 7002.5, 7004.5])  # a[0]'s chunk is dropped for the new times
    got = small.lookup(c_new, fresh=False)
    assert small.n_evaluated == 4 + 3 + 4  # the three absent times, then all four again into one chunk
    assert np.array_equal(got.m_j2000_to_itrf, env.at(np.rint(c_new * 1e6) / 1e6).m_j2000_to_itrf)
    keys = EnvironmentCache.keys(np.array([0.0000005, 0.0000015, -2.5e-7, 1.2345675]))
    assert keys.tolist() == [EnvironmentCache.key(x) for x in (0.0000005, 0.0000015, -2.5e-7, 1.2345675)]


def test_geometry_memo_serves_another_cache_the_same_values(env: Environment) -> None:
    """A second cache of the same environment asking for the same times evaluates nothing and gets the
    same bits, read-only; another epoch is another environment; the memo keeps to its byte budget.
    Caches made inside a ``geometry_memo`` block share its memo, those made outside use none, and the
    block drops what it kept."""
    t = 60.0 + 6.0 * np.arange(40)
    assert EnvironmentCache(env).memo is None
    with geometry_memo() as memo:
        first = EnvironmentCache(env)
        a = first.lookup(t, period_s=30.0)
        second = EnvironmentCache(Environment(Timescale(PAPER_EOP_2000).from_iso(EPOCH)))
        b = second.lookup(t, period_s=30.0)
        assert first.memo is memo and second.memo is memo
    assert EnvironmentCache(env).memo is None and not memo._d
    assert first.n_evaluated > 0 and second.n_evaluated == 0 and memo.hits == 1
    memo = GeometryMemo()
    first = EnvironmentCache(env, memo=memo)
    a = first.lookup(t, period_s=30.0)
    for x, y in ((a.m_j2000_to_itrf, b.m_j2000_to_itrf), (a.sun_j2000_m, b.sun_j2000_m),
                 (a.moon_j2000_m, b.moon_j2000_m), (a.decimal_year, b.decimal_year)):
        assert np.array_equal(x, y)
    want = env.at(np.rint(t * 1e6) / 1e6)
    assert np.array_equal(b.m_j2000_to_itrf, want.m_j2000_to_itrf)
    held = next(iter(memo._d.values()))
    assert not any(arr.flags.writeable for arr in held)
    next_day = Environment(Timescale(PAPER_EOP_2000).from_iso("2000-01-02T12:00:00Z"))
    other = EnvironmentCache(next_day, memo=memo)
    c = other.lookup(t, period_s=30.0)
    assert other.n_evaluated > 0 and not np.array_equal(c.m_j2000_to_itrf, b.m_j2000_to_itrf)
    chunk_bytes = sum(arr.nbytes for arr in held)
    tight = GeometryMemo(max_bytes=chunk_bytes)
    for day in ("2000-01-03T12:00:00Z", "2000-01-04T12:00:00Z"):
        EnvironmentCache(Environment(Timescale(PAPER_EOP_2000).from_iso(day)), memo=tight).lookup(
            t, period_s=30.0)
    assert len(tight._d) == 1 and tight._bytes <= tight.max_bytes  # the older chunk dropped


def _state(alt_km: float, layout: StateLayout, e: float = 0.001, bstar: float = 0.04) -> np.ndarray:
    r, v = kepler_to_cartesian(RE + alt_km * 1e3, e, math.radians(97.0), 0.3, 0.2, 0.1, 3.986004415e14)
    return np.concatenate([r, v, [bstar] * layout.has_bstar, [7.0, -3.0, 5.0][: layout.n_bias]])


def _model(case: str, n_bias: int, cache: EnvironmentCache, **kw: Any) -> OrbitProcessModel:
    return OrbitProcessModel(paper_case(case), cache, StateLayout(case in "DE", n_bias), **kw)


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


# ------------------------------------------------------------------------------------------- layout
@pytest.mark.parametrize("case,n_bias,n,q,L", [("A", 0, 6, 3, 9), ("C", 0, 6, 3, 9), ("D", 0, 7, 4, 11),
                                              ("E", 0, 7, 4, 11), ("E", 1, 8, 5, 13), ("E", 3, 10, 7, 17)])
def test_layout_dimensions_are_the_papers(case: str, n_bias: int, n: int, q: int, L: int) -> None:
    lay = StateLayout.for_filter(case, {0: "none", 1: "x", 3: "xyz"}[n_bias])
    assert (lay.n, lay.q, lay.L) == (n, q, L)
    assert len(lay.state_labels) == n and len(lay.noise_labels) == q
    x = np.arange(n, dtype=float)
    assert x[lay.r].tolist() == [0, 1, 2] and x[lay.v].tolist() == [3, 4, 5]
    assert x[lay.bias].size == n_bias and (lay.bstar == 6) == lay.has_bstar


def test_rk4_substeps_rule() -> None:
    assert rk4_substeps(0.0, 12.0, 6.0) == (2, 6.0)
    assert rk4_substeps(0.0, 30.0, 6.0) == (5, 6.0)
    assert rk4_substeps(0.0, 13.0, 6.0) == (3, 13.0 / 3)
    assert rk4_substeps(5.0, 5.0, 6.0) == (0, 0.0)


# ------------------------------------------------------------------------------------------- forces
@pytest.mark.parametrize("case", ["A", "B", "C", "D", "E"])
def test_kernel_acceleration_equals_force_model(case: str, cache: EnvironmentCache, env: Environment) -> None:
    lay = StateLayout(case in "DE", 0)
    pm = OrbitProcessModel(paper_case(case), cache, lay)
    x = _state(350.0, lay, e=0.01)
    f, _ = pm.derivative_and_jacobian(x, 100.0)
    bstar = np.array([x[6]]) if lay.has_bstar else None
    a_ref = acceleration_j2000_m_s2(paper_case(case), env.at(100.0), x[:3], x[3:6], bstar)
    assert np.all(f[:3] == x[3:6])
    assert np.abs(f[3:6] - a_ref).max() <= 1e-12 * np.linalg.norm(a_ref)


def test_drag_partials_against_finite_differences(cache: EnvironmentCache) -> None:
    pe, pc = _model("E", 0, cache), _model("C", 0, cache)
    x = _state(300.0, pe.layout, bstar=0.1)
    t = 50.0
    r_itrf = cache.lookup([t]).m_j2000_to_itrf[0] @ x[:3]
    h = float(geodetic_from_itrf(r_itrf)[2])
    assert np.min(np.abs(load_harris_priester_table().h_m - h)) > 1e3  # FD stays inside one table interval

    def drag(xx: np.ndarray) -> np.ndarray:
        return pe.derivative_and_jacobian(xx, t)[0][3:6] - pc.derivative_and_jacobian(xx[:6], t)[0][3:6]

    A_drag = pe.derivative_and_jacobian(x, t)[1][3:6] - np.pad(pc.derivative_and_jacobian(x[:6], t)[1][3:6],
                                                              ((0, 0), (0, 1)))
    # truncation (δ/H)²/6 < 1e-7 (H ≈ 45 km, |w| ≈ 7.5 km/s); the f_E − f_C difference still carries the
    # rounding of the total acceleration, ε|a|/δ per difference quotient.
    eps_a = np.finfo(float).eps * np.linalg.norm(pe.derivative_and_jacobian(x, t)[0][3:6])
    steps = [30.0] * 3 + [1.0] * 3 + [1e-3]
    for j, d in enumerate(steps):
        e = np.zeros(7)
        e[j] = d
        fd = (drag(x + e) - drag(x - e)) / (2 * d)
        assert np.abs(fd - A_drag[:, j]).max() <= 1e-6 * np.abs(A_drag[:, j]).max() + 4 * eps_a / d, j
    assert np.abs(A_drag[:, 3:6]).max() > 0 and np.abs(A_drag[:, :3]).max() > 0


# ------------------------------------------------------------------------------------------ propagate
def test_batch_equals_each_point_alone(cache: EnvironmentCache) -> None:
    pm = _model("E", 1, cache)
    rng = np.random.default_rng(3)
    x = _state(600.0, pm.layout)
    X = x + rng.normal(size=(27, 8)) * np.array([1e4] * 3 + [10.0] * 3 + [1e-3, 5.0])
    W = rng.normal(size=(27, 5)) * np.array([1e-5] * 3 + [1e-5, 0.1])
    X1 = pm.propagate(X, W, 0.0, 12.0)
    assert X1.shape == (27, 8)
    alone = np.array([pm.propagate(X[i], W[i], 0.0, 12.0) for i in range(27)])
    np.testing.assert_array_equal(X1, alone)
    np.testing.assert_array_equal(X1[:, 7], X[:, 7] + W[:, 4])  # b₁ = b₀ + w_bias
    np.testing.assert_allclose(X1[:, 6], X[:, 6] + 12.0 * W[:, 3], rtol=0, atol=1e-15)  # B* rate


def _kepler_reference(x0: np.ndarray, dt: float, gm: float) -> np.ndarray:
    el = cartesian_to_kepler(x0[:3], x0[3:6], gm)
    a, e, nu = el["a_m"], el["e"], el["nu_rad"]
    E0 = 2 * math.atan2(math.sqrt(1 - e) * math.sin(nu / 2), math.sqrt(1 + e) * math.cos(nu / 2))
    M = E0 - e * math.sin(E0) + math.sqrt(gm / a**3) * dt
    E = M
    for _ in range(50):
        E -= (E - e * math.sin(E) - M) / (1 - e * math.cos(E))
    nu1 = 2 * math.atan2(math.sqrt(1 + e) * math.sin(E / 2), math.sqrt(1 - e) * math.cos(E / 2))
    r, v = kepler_to_cartesian(a, e, el["i_rad"], el["raan_rad"], el["argp_rad"], nu1, gm)
    return np.concatenate([r, v])


def test_two_body_reproduces_kepler_with_h4_error(cache: EnvironmentCache) -> None:
    grav = load_gravity_field("JGM3")
    two_body = ForceModel(name="2body", gravity=grav, degree=0, order=0)
    lay = StateLayout(False, 0)
    x0 = _state(700.0, lay, e=0.05)
    a_m = cartesian_to_kepler(x0[:3], x0[3:], grav.gm_m3_s2)["a_m"]
    period = 2 * math.pi * math.sqrt(a_m**3 / grav.gm_m3_s2)
    ref = _kepler_reference(x0, period, grav.gm_m3_s2)
    errs = []
    for step in (6.0, 3.0):
        pm = OrbitProcessModel(two_body, cache, lay, step_s=step)
        x1 = pm.propagate(x0, np.zeros(3), 0.0, period)
        errs.append(float(np.linalg.norm(x1[:3] - ref[:3])))
    assert errs[0] < 0.01
    assert 16 / 1.3 < errs[0] / errs[1] < 16 * 1.3


def test_bstar_is_clipped_for_the_force_only(cache: EnvironmentCache) -> None:
    pm = _model("E", 0, cache, bstar_bounds=(0.0, 1.0))
    x = _state(400.0, pm.layout, bstar=-0.5)
    x_lo = x.copy()
    x_lo[6] = 0.0
    w = np.zeros(4)
    a, b = pm.propagate(x, w, 0.0, 30.0), pm.propagate(x_lo, w, 0.0, 30.0)
    np.testing.assert_array_equal(a[:6], b[:6])
    assert a[6] == -0.5
    _, Phi, _ = pm.propagate_with_stm(x, 0.0, 30.0)
    assert np.all(Phi[:6, 6] == 0.0)
    _, Phi_in, _ = pm.propagate_with_stm(_state(400.0, pm.layout, bstar=0.04), 0.0, 30.0)
    assert np.abs(Phi_in[:3, 6]).max() > 0.0


def test_process_noise_cov(cache: EnvironmentCache) -> None:
    pm = _model("E", 3, cache, sigma_acc_m_s2=2e-5, sigma_bstar_rate=3e-6, sigma_bias_nT=0.1)
    Q = pm.process_noise_cov(0.0, 30.0)
    np.testing.assert_allclose(np.diag(Q), [4e-10] * 3 + [9e-12] + [0.01] * 3, rtol=1e-15)
    assert np.count_nonzero(Q - np.diag(np.diag(Q))) == 0


def test_process_noise_in_the_rsw_frame_follows_the_mean_state(cache: EnvironmentCache) -> None:
    """σ per RSW axis: in the frame of the mean state Q's acceleration block is diag(σ_R², σ_S², σ_W²);
    it turns with the orbit, keeps its trace and the other blocks; isotropic σ is the J2000 form."""
    sig = (6e-5, 2e-6, 4e-5)
    pm = _model("E", 1, cache, sigma_acc_m_s2=1.0, sigma_acc_rsw_m_s2=sig, sigma_bias_nT=0.1)
    iso = _model("E", 1, cache, sigma_acc_m_s2=3e-5, sigma_bias_nT=0.1)
    x = _state(600.0, pm.layout)
    with pytest.raises(EstimationError, match="mean state"):
        pm.process_noise_cov(0.0, 30.0)
    for k in range(4):  # four points around a revolution of an inclined orbit
        xk = pm.propagate(x, np.zeros(pm.layout.q), 0.0, 1450.0 * k)
        Q = pm.process_noise_cov(0.0, 30.0, xk)
        M = rsw_matrix(xk[:3], xk[3:6])
        np.testing.assert_allclose(M @ Q[:3, :3] @ M.T, np.diag(np.square(sig)), atol=1e-22)
        assert np.trace(Q[:3, :3]) == pytest.approx(sum(s * s for s in sig), rel=1e-12)
        np.testing.assert_array_equal(Q[3:, 3:], iso.process_noise_cov(0.0, 30.0)[3:, 3:])
        assert np.all(Q[:3, 3:] == 0.0)
    # an along-track-only noise moves sigma points along v̂ only (the UKF's augmented points)
    Qs = _model("E", 0, cache, sigma_acc_rsw_m_s2=(0.0, 1e-4, 0.0)).process_noise_cov(0.0, 30.0, xk[:7])
    v_hat = xk[3:6] / np.linalg.norm(xk[3:6])
    s_hat = rsw_matrix(xk[:3], xk[3:6])[1]
    np.testing.assert_allclose(Qs[:3, :3], 1e-8 * np.outer(s_hat, s_hat), atol=1e-22)
    assert abs(float(s_hat @ v_hat)) > 0.999  # near-circular: S ≈ v̂
    same = _model("E", 1, cache, sigma_acc_rsw_m_s2=(3e-5,) * 3, sigma_bias_nT=0.1)
    np.testing.assert_allclose(same.process_noise_cov(0.0, 30.0, x), iso.process_noise_cov(0.0, 30.0),
                               atol=1e-24)
    with pytest.raises(ConfigError, match="sigma_acc_rsw"):
        _model("E", 0, cache, sigma_acc_rsw_m_s2=(1e-5, -1.0, 1e-5))


def test_filters_use_the_rsw_noise_of_their_own_mean(cache: EnvironmentCache, igrf: IGRFModel) -> None:
    """One predict of UKF and EKF with along-track-only noise: what the noise adds to the velocity
    covariance is rank one, σ_S² Δt² along Ŝ of the mean at t₀ (the acceleration is held over Δt)."""
    dP = {}
    for name, cls in (("ukf", UnscentedKalmanFilter), ("ekf", ExtendedKalmanFilter)):
        out = []
        for rsw in ((0.0, 0.0, 0.0), (0.0, 1e-3, 0.0)):
            pm = _model("E", 0, cache, sigma_acc_rsw_m_s2=rsw, sigma_bstar_rate=0.0)
            x = _state(600.0, pm.layout)
            P0 = np.diag([1e2] * 3 + [1e-2] * 3 + [1e-8])
            f = cls(pm, ScalarFieldModel(igrf, cache, pm.layout, 20.0), FilterState(0.0, x, P0))
            f.predict(60.0)
            out.append(f.P)
        dP[name] = out[1] - out[0]
        w, V = np.linalg.eigh(0.5 * (dP[name][3:6, 3:6] + dP[name][3:6, 3:6].T))
        assert w[-1] == pytest.approx((1e-3 * 60.0) ** 2, rel=0.01)
        assert max(abs(w[0]), abs(w[1])) < 1e-3 * w[-1]
        assert abs(float(V[:, -1] @ rsw_matrix(x[:3], x[3:6])[1])) > 0.9999
    # UKF and EKF add the same covariance (r and v blocks; tolerance 0.1 % of σ_S²Δt² times Δt)
    np.testing.assert_allclose(dP["ukf"][:6, :6], dP["ekf"][:6, :6], rtol=0.0,
                               atol=1e-3 * (1e-3 * 60.0) ** 2 * 60.0)


# ------------------------------------------------------------------------------------------ STM, Γ
def test_stm_and_gamma_against_finite_differences(cache: EnvironmentCache) -> None:
    pm = _model("E", 1, cache)
    lay = pm.layout
    x = _state(430.0, lay, e=0.003, bstar=0.05)
    t0, t1 = 600.0, 630.0
    x1, Phi, Gam = pm.propagate_with_stm(x, t0, t1)
    w0 = np.zeros(lay.q)
    np.testing.assert_array_equal(x1, pm.propagate(x, w0, t0, t1))
    d = np.array([1.0] * 3 + [1e-3] * 3 + [1e-4, 1e-2])
    fd = np.empty_like(Phi)
    for j in range(lay.n):
        e = np.zeros(lay.n)
        e[j] = d[j]
        fd[:, j] = (pm.propagate(x + e, w0, t0, t1) - pm.propagate(x - e, w0, t0, t1)) / (2 * d[j])
    norm = d[None, :] / d[:, None]  # Φ in units of the perturbations
    assert np.abs((fd - Phi) * norm).max() < 1e-7
    dw = np.array([1e-6] * 3 + [1e-3, 1e-2])  # B* ± 0.03 over 30 s stays inside the bounds
    fdg = np.empty_like(Gam)
    for j in range(lay.q):
        e = np.zeros(lay.q)
        e[j] = dw[j]
        fdg[:, j] = (pm.propagate(x, e, t0, t1) - pm.propagate(x, -e, t0, t1)) / (2 * dw[j])
    # the map is linear in w up to feedback of order (Γ δw)/r; what remains is rounding, ε|x₁|/δw
    # (e.g. 1.5e-3 m/(m/s²) against |Γ_r,acc| ≈ 450 s²)
    rounding = 4 * np.finfo(float).eps * np.abs(x1)[:, None] / dw[None, :]
    assert np.all(np.abs(fdg - Gam) <= 1e-6 * np.abs(Gam).max(axis=0) + rounding)
    dt = t1 - t0
    # closed form [½Δt² I; Δt I] up to the gravity-gradient correction ~ (n Δt)² ≈ 1e-3
    np.testing.assert_allclose(np.diag(Gam[:3, :3]), 0.5 * dt**2, rtol=2e-3)
    np.testing.assert_allclose(np.diag(Gam[3:6, :3]), dt, rtol=2e-3)
    assert Gam[6, 3] == pytest.approx(dt, rel=1e-14) and Gam[7, 4] == 1.0


def test_ukf_prediction_matches_ekf_linearisation(cache: EnvironmentCache, igrf: IGRFModel) -> None:
    pm = _model("E", 1, cache)
    meas = ScalarFieldModel(igrf, cache, pm.layout, 20.0)
    x = _state(600.0, pm.layout)
    P = np.diag([100.0**2] * 3 + [0.1**2] * 3 + [1e-3**2, 1.0])
    ukf = UnscentedKalmanFilter(pm, meas, FilterState(0.0, x, P))
    ekf = ExtendedKalmanFilter(pm, meas, FilterState(0.0, x, P))
    ukf.predict(30.0)
    ekf.predict(30.0)
    Lc = np.linalg.cholesky(ekf.P)
    Wt = np.linalg.solve(Lc, np.linalg.solve(Lc, ukf.P).T)
    eig = np.linalg.eigvalsh(0.5 * (Wt + Wt.T))
    assert np.abs(eig - 1.0).max() < 1e-6
    assert np.linalg.norm(ukf.x[:3] - ekf.x[:3]) < 1e-3  # ½ tr(∂²x₁/∂x₀² P) ~ (3GM/r⁴) Δt² σ² ≈ 2e-6 m


# ------------------------------------------------------------------------------------------ measurements
def test_scalar_model_is_igrf_magnitude(cache: EnvironmentCache, env: Environment, igrf: IGRFModel) -> None:
    lay = StateLayout(True, 0)
    meas = ScalarFieldModel(igrf, cache, lay, 20.0)
    rng = np.random.default_rng(5)
    X = _state(600.0, lay) + rng.normal(size=(23, 7)) * np.array([5e4] * 3 + [10] * 3 + [1e-3])
    t = 1234.0
    y = meas.predict(X, t)
    assert y.shape == (23, 1) and meas.predict(X[0], t).shape == (1,)
    M = env.at(t).m_j2000_to_itrf
    dy = float(env.epoch.plus_seconds(t).decimal_year_utc)
    ref = np.linalg.norm(igrf.field_itrf_nT(X[:, :3] @ M.T, dy), axis=1)
    np.testing.assert_allclose(y[:, 0], ref, rtol=1e-12)
    assert meas.measurement_noise_cov(t).tolist() == [[400.0]]


def test_bias_model_with_identity_attitude_is_norm_of_field_plus_bias(
        cache: EnvironmentCache, env: Environment, igrf: IGRFModel) -> None:
    t = 777.0
    M = env.at(t).m_j2000_to_itrf
    dy = float(env.epoch.plus_seconds(t).decimal_year_utc)
    for n_bias in (1, 3):
        lay = StateLayout(True, n_bias)
        x = _state(600.0, lay)
        b = np.zeros(3)
        b[:n_bias] = x[lay.bias]
        b_j2000 = M.T @ igrf.field_itrf_nT(M @ x[:3], dy)
        m = ScalarBiasFieldModel(igrf, cache, lay, 20.0).for_sample([1.0, 0.0, 0.0, 0.0])
        assert m.predict(x, t)[0] == pytest.approx(np.linalg.norm(b_j2000 + b), rel=1e-12)
        v = VectorFieldModel(igrf, cache, lay, 20.0).for_sample([1.0, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(v.predict(x, t), b_j2000 + b, rtol=1e-12)


def test_attitude_is_required_and_bound_per_sample(cache: EnvironmentCache, igrf: IGRFModel) -> None:

    lay = StateLayout(True, 1)
    m = ScalarBiasFieldModel(igrf, cache, lay, 20.0)
    with pytest.raises(EstimationError, match="for_sample"):
        m.predict(_state(600.0, lay), 0.0)
    q = np.array([math.cos(0.5), 0.0, 0.0, math.sin(0.5)])  # 1 rad about z
    bound = m.for_sample(q)
    assert bound is not m and m.attitude_matrix is None
    A = bound.attitude_matrix
    assert A is not None
    np.testing.assert_allclose(A @ [1.0, 0.0, 0.0], [math.cos(1.0), math.sin(1.0), 0.0], atol=1e-15)
    s = ScalarFieldModel(igrf, cache, lay, 20.0)
    assert s.for_sample(q) is s


@pytest.mark.parametrize("kind,n_bias", [("scalar", 0), ("scalar", 1), ("scalar_bias", 1), ("scalar_bias", 3),
                                         ("vector", 0), ("vector", 3)])
def test_measurement_jacobians_against_finite_differences(kind: str, n_bias: int, cache: EnvironmentCache,
                                                          igrf: IGRFModel) -> None:
    lay = StateLayout(True, n_bias)
    cls = {"scalar": ScalarFieldModel, "scalar_bias": ScalarBiasFieldModel, "vector": VectorFieldModel}[kind]
    rng = np.random.default_rng(11)
    model = cls(igrf, cache, lay, 20.0).for_sample(_random_quat(rng))
    x = _state(600.0, lay)
    t = 4321.0
    y, H = model.predict_with_jacobian(x, t)
    np.testing.assert_allclose(y, model.predict(x, t), rtol=1e-13)
    d = np.array([1.0] * 3 + [1e-2] * 3 + [1e-3] + [0.1] * n_bias)
    fd = np.empty_like(H)
    for j in range(lay.n):
        e = np.zeros(lay.n)
        e[j] = d[j]
        fd[:, j] = (model.predict(x + e, t) - model.predict(x - e, t)) / (2 * d[j])
    assert np.abs(fd - H).max() <= 1e-6 * np.abs(H).max()
    assert np.all(H[:, 3:7] == 0.0)
    if kind == "scalar":
        assert np.all(H[:, lay.bias] == 0.0)
    else:
        assert n_bias == 0 or np.abs(H[:, lay.bias]).max() > 0.0

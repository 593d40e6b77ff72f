"""Spherical-harmonic gravity: reader, acceleration against brahe, analytic gradient, shapes.

The reference is brahe 1.8's own spherical-harmonic kernel (Rust, Clenshaw summation — an independent
implementation).  brahe ships a JGM3 too, but not the same numbers as GMAT's file (its C̄20 is
−4.84169548456e-4, ours −4.84165374886e-4: another tide system, and 12-digit rounding), so we hand
brahe *our* coefficients, GM and R through an ICGEM ``.gfc`` file written from our parsed field.
What is compared is then only the two evaluation algorithms.
"""

from __future__ import annotations

from pathlib import Path

import brahe as bh
import numpy as np
import pytest
from _gfc import write_gfc

from hil.errors import ConfigError, DataError
from hil.physics.gravity import (
    GravityField,
    acceleration_and_gradient_itrf,
    acceleration_itrf_m_s2,
    acceleration_j2000_m_s2,
    load_gravity_field,
    read_cof,
)

EPS = np.finfo(float).eps
DEGREES = [(2, 0), (4, 4), (20, 20), (70, 70), (70, 30)]




@pytest.fixture(scope="module")
def jgm3() -> GravityField:
    return load_gravity_field("JGM3")


@pytest.fixture(scope="module")
def brahe_jgm3(jgm3: GravityField, tmp_path_factory: pytest.TempPathFactory) -> bh.GravityModel:
    return bh.GravityModel.from_file(str(write_gfc(jgm3, tmp_path_factory.mktemp("gfc") / "jgm3.gfc")))


@pytest.fixture(scope="module")
def positions_m(jgm3: GravityField) -> np.ndarray:
    """300 ITRF positions, 200–2000 km altitude, random directions plus poles and near-poles."""
    rng = np.random.default_rng(20240101)
    u = rng.normal(size=(300, 3))
    u[:8] = np.array([[0, 0, 1], [0, 0, -1], [1e-9, 0, 1], [0, -1e-9, -1], [1e-6, 2e-6, 1],
                      [3e-4, -1e-4, -1], [0.01, 0.02, 1], [1, 0, 0]])
    u /= np.linalg.norm(u, axis=1)[:, None]
    alt = rng.uniform(200e3, 2000e3, size=300)
    alt[:4] = [200e3, 2000e3, 200e3, 2000e3]
    return np.asarray(u * (jgm3.radius_m + alt)[:, None])


def test_reader_parses_gmat_cof(jgm3: GravityField) -> None:
    assert jgm3.name == "JGM3" and jgm3.max_degree == 70
    assert jgm3.c.shape == jgm3.s.shape == (71, 71)
    assert jgm3.gm_m3_s2 == 3.986004415e14 and jgm3.radius_m == 6378136.3
    # first and last lines of the file, including the touching-numbers case "2.4e-06-1.4e-06"
    assert jgm3.c[2, 0] == -4.84165374886470e-04 and jgm3.s[2, 0] == 0.0
    assert jgm3.c[2, 2] == 2.43926074865630e-06 and jgm3.s[2, 2] == -1.40026639758800e-06
    assert jgm3.c[70, 70] == -6.43069333699900e-10 and jgm3.s[70, 70] == -1.86195961771390e-10
    assert jgm3.c[0, 0] == 1.0 and not jgm3.c[1].any() and not np.triu(jgm3.c, 1).any()
    assert not jgm3.c.flags.writeable
    assert load_gravity_field("jgm3") is jgm3  # cached per name
    egm = load_gravity_field("EGM96")
    assert egm.max_degree == 70 and egm.c[2, 0] == -4.84165371736000e-04


def test_truncated_keeps_only_requested_terms(jgm3: GravityField) -> None:
    t = jgm3.truncated(4, 2)
    assert t.c.shape == (5, 5) and t.max_degree == 4
    assert t.c[4, 2] == jgm3.c[4, 2] and t.c[4, 3] == 0.0 and t.s[3, 3] == 0.0
    r = np.array([4.0e6, -3.0e6, 4.5e6])
    np.testing.assert_array_equal(acceleration_itrf_m_s2(r, t), acceleration_itrf_m_s2(r, jgm3, 4, 2))


def test_bad_inputs_raise(jgm3: GravityField, tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        load_gravity_field("GGM05")
    with pytest.raises(ConfigError):
        acceleration_itrf_m_s2(np.ones(3) * 4e6, jgm3, 71, 0)
    with pytest.raises(ConfigError):
        acceleration_itrf_m_s2(np.ones(3) * 4e6, jgm3, 4, 5)
    with pytest.raises(ValueError):
        acceleration_itrf_m_s2(np.ones((4, 2)), jgm3, 4, 4)
    bad = tmp_path / "bad.cof"
    bad.write_text("POTFIELD 2 2  1 3.986e14 6.378e6 1.0\nRECOEF    3  0   -4.8e-04\n")
    with pytest.raises(DataError):
        read_cof(bad)
    bad.write_text("RECOEF    2  0   -4.8e-04\n")
    with pytest.raises(DataError):
        read_cof(bad)
    with pytest.raises(DataError):
        read_cof(tmp_path / "missing.cof")


def test_central_term_is_point_mass(jgm3: GravityField, positions_m: np.ndarray) -> None:
    a = acceleration_itrf_m_s2(positions_m, jgm3, 0, 0)
    r = np.linalg.norm(positions_m, axis=1)[:, None]
    expected = -jgm3.gm_m3_s2 * positions_m / r**3
    np.testing.assert_allclose(a, expected, rtol=16 * EPS, atol=0)


@pytest.mark.parametrize(("degree", "order"), DEGREES)
def test_acceleration_agrees_with_brahe(jgm3: GravityField, brahe_jgm3: bh.GravityModel,
                                        positions_m: np.ndarray, degree: int, order: int) -> None:
    """Same coefficients, GM, R; two algorithms.  Criterion of the issue: ≤ 1e-9 relative."""
    ours = acceleration_itrf_m_s2(positions_m, jgm3, degree, order)
    ref = np.array([brahe_jgm3.compute_spherical_harmonics(r, degree, order) for r in positions_m])
    rel = np.linalg.norm(ours - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert rel.max() <= 1e-9
    # and the non-central part alone to 1e-6 of itself (the 1e-9 above is mostly the central term)
    pert = ref - acceleration_itrf_m_s2(positions_m, jgm3, 0, 0)
    assert np.linalg.norm(ours - ref, axis=1).max() <= 1e-6 * np.linalg.norm(pert, axis=1).min()


def test_shapes_single_and_batch(jgm3: GravityField, positions_m: np.ndarray) -> None:
    r = positions_m[:5]
    a = acceleration_itrf_m_s2(r, jgm3, 20, 20)
    a_g, g = acceleration_and_gradient_itrf(r, jgm3, 20, 20)
    assert a.shape == (5, 3) and a_g.shape == (5, 3) and g.shape == (5, 3, 3)
    for k in range(5):
        a1 = acceleration_itrf_m_s2(r[k], jgm3, 20, 20)
        a1g, g1 = acceleration_and_gradient_itrf(list(r[k]), jgm3, 20, 20)  # type: ignore[arg-type]
        assert a1.shape == (3,) and a1g.shape == (3,) and g1.shape == (3, 3)
        np.testing.assert_array_equal(a1, a[k])
        np.testing.assert_array_equal(g1, g[k])
    np.testing.assert_allclose(a_g, a, rtol=4 * EPS, atol=0)


def test_j2000_helper_rotates_in_and_out(jgm3: GravityField, positions_m: np.ndarray) -> None:
    ang = np.array([0.3, 1.1, 2.9])
    mats = np.array([[[np.cos(t), np.sin(t), 0.0], [-np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]]
                     for t in ang])
    r = positions_m[:3]
    for k in range(3):
        expected = mats[k].T @ acceleration_itrf_m_s2(mats[k] @ r[k], jgm3, 4, 4)
        np.testing.assert_allclose(acceleration_j2000_m_s2(r[k], mats[k], jgm3, 4, 4), expected,
                                   rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(acceleration_j2000_m_s2(r, mats[k], jgm3, 4, 4)[k], expected,
                                   rtol=1e-15, atol=1e-15)
    batch = acceleration_j2000_m_s2(r, mats, jgm3, 4, 4)
    for k in range(3):
        np.testing.assert_allclose(batch[k], mats[k].T @ acceleration_itrf_m_s2(mats[k] @ r[k], jgm3, 4, 4),
                                   rtol=1e-15, atol=1e-15)


def test_point_mass_gradient_closed_form(jgm3: GravityField, positions_m: np.ndarray) -> None:
    _, g = acceleration_and_gradient_itrf(positions_m, jgm3, 0, 0)
    r = np.linalg.norm(positions_m, axis=1)
    u = positions_m / r[:, None]
    expected = -jgm3.gm_m3_s2 / r[:, None, None] ** 3 * (np.eye(3) - 3.0 * u[:, :, None] * u[:, None, :])
    np.testing.assert_allclose(g, expected, rtol=0, atol=64 * EPS * np.abs(expected).max())


@pytest.mark.parametrize(("degree", "order"), DEGREES)
def test_gradient_matches_central_differences(jgm3: GravityField, positions_m: np.ndarray,
                                              degree: int, order: int) -> None:
    """∂a_i/∂r_j against (a(r + h e_j) − a(r − h e_j)) / 2h with h = 20 m.

    Error budget of the difference quotient: truncation h²/6 · |∂³a| ≤ h²/6 · 24 GM/r⁵ · (1 + J2-ish
    0.1) ≈ 6e-17 s⁻² at r ≥ R; rounding δa/h with δa ≤ 1e-14 · |a| (the acceleration's own rounding,
    measured ≤ 5e-15 relative against brahe even at 70×70) gives ≤ 5e-15 s⁻².  Tolerance 1e-14 s⁻²,
    which is 1e-6 of the J2 part of the gradient (~1.2e-8 s⁻²): a wrong harmonic term cannot hide.
    """
    h = 20.0
    r = positions_m[::3]
    a, g = acceleration_and_gradient_itrf(r, jgm3, degree, order)
    g_fd = np.empty_like(g)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        g_fd[:, :, j] = (acceleration_itrf_m_s2(r + e, jgm3, degree, order)
                         - acceleration_itrf_m_s2(r - e, jgm3, degree, order)) / (2.0 * h)
    assert np.abs(g - g_fd).max() <= 1e-14
    _, g0 = acceleration_and_gradient_itrf(r, jgm3, 0, 0)
    assert np.abs(g - g0).max() > 1e-9  # the harmonic part really is tested
    # Hessian of a potential: symmetric; outside the masses harmonic, so trace zero (Laplace)
    np.testing.assert_array_equal(g, np.swapaxes(g, 1, 2))
    assert np.abs(np.trace(g, axis1=1, axis2=2)).max() <= 1e-13 * np.abs(g).max()


def test_front_doors_keep_the_coefficient_sets_and_agree_bit_for_bit(jgm3: GravityField,
                                                                      positions_m: np.ndarray) -> None:
    """The front doors build a truncation's coefficient sets once (a truth integration calls them at
    every step) and give what sets built afresh for the call give, to the bit, for every truncation
    and after another truncation was asked for in between."""
    from hil.physics.gravity import (
        _acceleration_batch,
        _acceleration_gradient_batch,
        _derivative_sets,
        derivative_coefficients,
        recursion_tables,
    )

    ta, tb, tsect = recursion_tables(jgm3.max_degree + 2)
    r = np.ascontiguousarray(positions_m)
    for degree, order in DEGREES + [(4, 4)]:
        g1, g2 = derivative_coefficients(jgm3.c, jgm3.s, degree, order, True)
        fresh_a = _acceleration_batch(r, jgm3.gm_m3_s2, jgm3.radius_m, g1, degree, order, ta, tb, tsect)
        fresh_ag = _acceleration_gradient_batch(r, jgm3.gm_m3_s2, jgm3.radius_m, g1, g2, degree, order,
                                                ta, tb, tsect)
        np.testing.assert_array_equal(acceleration_itrf_m_s2(r, jgm3, degree, order), fresh_a)
        a, g = acceleration_and_gradient_itrf(r, jgm3, degree, order)
        np.testing.assert_array_equal(a, fresh_ag[0])
        np.testing.assert_array_equal(g, fresh_ag[1])
        kept, _ = _derivative_sets(jgm3, degree, order, False)
        assert kept is _derivative_sets(jgm3, degree, order, False)[0]
        assert not kept.flags.writeable

from __future__ import annotations

import numpy as np

from hil.physics.attitude import (
    matrix_to_quat,
    nadir_matrix_body_from_j2000,
    quat_multiply,
    quat_to_matrix,
    small_rotation_quat,
)


def _random_quats(n: int, seed: int = 3) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.sign(q[:, :1])


def test_matrix_is_rotation_and_round_trips() -> None:
    q = _random_quats(500)
    a = quat_to_matrix(q)
    np.testing.assert_allclose(a @ np.swapaxes(a, 1, 2), np.broadcast_to(np.eye(3), a.shape), atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(a), 1.0, atol=1e-13)
    np.testing.assert_allclose(matrix_to_quat(a), q, atol=1e-12)


def test_product_composes_matrices() -> None:
    p, q = _random_quats(50, 1), _random_quats(50, 2)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(p, q)), quat_to_matrix(p) @ quat_to_matrix(q),
                               atol=1e-13)


def test_small_rotation_about_z_follows_bus_convention() -> None:
    # q = (cos θ/2, 0, 0, sin θ/2) maps J2000 x̂ to (cos θ, sin θ, 0) in the body (codec docstring).
    a = quat_to_matrix(small_rotation_quat([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(a @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


def _hamilton(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    p0, pv, q0, qv = p[0], p[1:], q[0], q[1:]
    return np.concatenate([[p0 * q0 - pv @ qv], p0 * qv + q0 * pv + np.cross(pv, qv)])


def test_matrix_is_the_quaternion_sandwich_of_the_bus_convention() -> None:
    """A(q) v = q ⊗ (0, v) ⊗ q* (Hamilton), the convention of the CAN codec's quaternion."""
    qs = _random_quats(20, 9)
    a = quat_to_matrix(qs)
    assert a.shape == (20, 3, 3)
    v = np.random.default_rng(4).normal(size=3)
    for q, ai in zip(qs, a, strict=True):
        conj = q * np.array([1, -1, -1, -1])
        rotated = _hamilton(_hamilton(q, np.concatenate([[0.0], v])), conj)[1:]
        np.testing.assert_allclose(ai @ v, rotated, atol=1e-13)
        np.testing.assert_array_equal(quat_to_matrix(q), ai)  # one quaternion = one row of the batch
    th = 0.3
    az = quat_to_matrix([np.cos(th / 2), 0, 0, np.sin(th / 2)])
    np.testing.assert_allclose(az @ [1.0, 0, 0], [np.cos(th), np.sin(th), 0], atol=1e-15)


def test_nadir_frame() -> None:
    r = np.array([7e6, 0.0, 0.0])
    v = np.array([0.0, 7.5e3, 0.0])
    a = nadir_matrix_body_from_j2000(r, v)
    np.testing.assert_allclose(a @ r, [0.0, 0.0, -7e6], atol=1e-6)   # r points to −z (zenith)
    assert (a @ v)[0] > 7.4e3                                          # x along velocity
    np.testing.assert_allclose(a @ a.T, np.eye(3), atol=1e-15)

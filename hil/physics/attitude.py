"""Attitude kinematics: quaternions and the attitude models of the simulated spacecraft.

Convention (the CAN bus's, ``hil/can/codec.py``, and everywhere in magnav-hil):
``q_body_from_j2000`` is a unit quaternion, scalar first ``[q0, q1, q2, q3]``, Hamilton product, such
that a J2000 vector ``b_j2000`` has body-frame components ``b_body = q ⊗ b_j2000 ⊗ q* = A(q) b_j2000``:

    A(q) = (q0² − |q⃗|²) I + 2 q⃗ q⃗ᵀ + 2 q0 [q⃗×].

Example: q = (cos θ/2, 0, 0, sin θ/2) gives A x̂ = (cos θ, sin θ, 0).

Models: ``nadir`` (LVLH: body z toward nadir −r̂, body y along −ĥ = −(r × v)/|r × v|, body x = y × z,
roughly along the velocity) and ``inertial`` (body axes = J2000 axes).
All functions take (4,)/(3,) or batched (N, 4)/(N, 3) arrays.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "small_rotation_quat",
    "nadir_matrix_body_from_j2000",
]


def quat_to_matrix(q_in: ArrayLike) -> NDArray[np.float64]:
    """Attitude matrix A (…, 3, 3) of scalar-first unit quaternions q (…, 4); body ← J2000."""
    q = np.asarray(q_in, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    a = np.empty(q.shape[:-1] + (3, 3))
    a[..., 0, 0] = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    a[..., 0, 1] = 2 * (q1 * q2 - q0 * q3)
    a[..., 0, 2] = 2 * (q1 * q3 + q0 * q2)
    a[..., 1, 0] = 2 * (q1 * q2 + q0 * q3)
    a[..., 1, 1] = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
    a[..., 1, 2] = 2 * (q2 * q3 - q0 * q1)
    a[..., 2, 0] = 2 * (q1 * q3 - q0 * q2)
    a[..., 2, 1] = 2 * (q2 * q3 + q0 * q1)
    a[..., 2, 2] = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
    return a


def matrix_to_quat(a_in: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`quat_to_matrix` (Shepperd's method), with q0 ≥ 0; shape (…, 3, 3) → (…, 4)."""
    # Shepperd's formulas below are written for Aᵀ (the passive form); transpose once.
    a = np.swapaxes(np.asarray(a_in, dtype=float), -1, -2)
    tr = a[..., 0, 0] + a[..., 1, 1] + a[..., 2, 2]
    cand = np.stack([tr, a[..., 0, 0], a[..., 1, 1], a[..., 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    # Each branch is computed for all entries, then selected: no Python loop over samples.
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = np.sqrt(np.maximum(1 + tr, 0)) * 2
        b0 = np.stack([s0 / 4, (a[..., 1, 2] - a[..., 2, 1]) / s0, (a[..., 2, 0] - a[..., 0, 2]) / s0,
                       (a[..., 0, 1] - a[..., 1, 0]) / s0], axis=-1)
        s1 = np.sqrt(np.maximum(1 + 2 * a[..., 0, 0] - tr, 0)) * 2
        b1 = np.stack([(a[..., 1, 2] - a[..., 2, 1]) / s1, s1 / 4, (a[..., 0, 1] + a[..., 1, 0]) / s1,
                       (a[..., 2, 0] + a[..., 0, 2]) / s1], axis=-1)
        s2 = np.sqrt(np.maximum(1 + 2 * a[..., 1, 1] - tr, 0)) * 2
        b2 = np.stack([(a[..., 2, 0] - a[..., 0, 2]) / s2, (a[..., 0, 1] + a[..., 1, 0]) / s2, s2 / 4,
                       (a[..., 1, 2] + a[..., 2, 1]) / s2], axis=-1)
        s3 = np.sqrt(np.maximum(1 + 2 * a[..., 2, 2] - tr, 0)) * 2
        b3 = np.stack([(a[..., 0, 1] - a[..., 1, 0]) / s3, (a[..., 2, 0] + a[..., 0, 2]) / s3,
                       (a[..., 1, 2] + a[..., 2, 1]) / s3, s3 / 4], axis=-1)
    q: NDArray[np.float64] = np.choose(k[..., None], [b0, b1, b2, b3])
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply(p_in: ArrayLike, q_in: ArrayLike) -> NDArray[np.float64]:
    """Hamilton quaternion product p ⊗ q, so that A(p ⊗ q) = A(p) A(q); shapes (…, 4)."""
    p = np.asarray(p_in, dtype=float)
    q = np.asarray(q_in, dtype=float)
    p0, pv = p[..., :1], p[..., 1:]
    q0, qv = q[..., :1], q[..., 1:]
    s = p0 * q0 - np.sum(pv * qv, axis=-1, keepdims=True)
    v = p0 * qv + q0 * pv + np.cross(pv, qv)
    return np.concatenate([s, v], axis=-1)


def small_rotation_quat(rot_vec_rad: ArrayLike) -> NDArray[np.float64]:
    """Quaternion of a rotation by |θ| about θ/|θ| (rotation vector θ, rad), shape (…, 3) → (…, 4)."""
    th = np.asarray(rot_vec_rad, dtype=float)
    ang = np.linalg.norm(th, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(ang > 0, th / ang, 0.0)
    return np.concatenate([np.cos(ang / 2), axis * np.sin(ang / 2)], axis=-1)


def nadir_matrix_body_from_j2000(r_j2000_m: ArrayLike, v_j2000_m_s: ArrayLike) -> NDArray[np.float64]:
    """Attitude matrix (…, 3, 3) of the nadir-pointing LVLH attitude; rows are the body axes in J2000.

    z_b = −r̂ (nadir), y_b = −ĥ (negative orbit normal), x_b = y_b × z_b (≈ velocity direction).
    """
    r = np.asarray(r_j2000_m, dtype=float)
    v = np.asarray(v_j2000_m_s, dtype=float)
    z = -r / np.linalg.norm(r, axis=-1, keepdims=True)
    h = np.cross(r, v)
    y = -h / np.linalg.norm(h, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-2)

"""The simulated three-axis magnetometer and the attitude that carries it (``[sensor]``).

For the true field b_J2000 (nT, J2000 axes) at N samples::

    A_nom   = nominal attitude, body ← J2000            (nadir LVLH or inertial, hil.physics.attitude)
    A_true  = R(δθ) · A_nom,  δθ ~ N(0, σ_att² I₃)      (attitude_noise_deg; a fresh rotation per sample)
    b_body  = A_true · b_J2000 + b_extra                 (b_extra: body-frame field pieces, fields.py)
    b_meas  = b_body + bias + σ ξ,  ξ ~ N(0, I₃)         (bias_nT, noise_nT per axis)
    b_meas  = Δ · round(b_meas / Δ)                      (quantisation_nT = Δ; 0 = none)
    |b_meas,i| > S  →  b_meas,i = ±S, Status.SENSOR_SATURATED   (saturation_nT = S)

The quaternion sent on the bus is the *nominal* attitude: the difference between A_true and A_nom
is the attitude knowledge error a bias or vector filter meets (|B| is unchanged by it).

Quaternion on the bus: the codec's convention (:mod:`hil.can.codec`; Hamilton,
``A(q) = (q0² − |q_v|²) I + 2 q_v q_vᵀ + 2 q0 [q_v×]``), whose one matrix function is
:func:`hil.physics.attitude.quat_to_matrix`; :func:`bus_quaternion` is
:func:`hil.physics.attitude.matrix_to_quat` and tests/test_sensor.py checks ``quat_to_matrix(q) == A_nom``
through a real encode/decode.

Randomness: ``numpy.random.default_rng([seed, stream])`` with the streams of
:data:`firmware_sim.fields.STREAMS` ("noise", "attitude"), so the same seed gives the same numbers
and turning attitude noise on does not change the white noise.  The noise is drawn even when
``noise_nT = 0`` (same stream positions for every setting).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from firmware_sim.fields import rng_for
from hil.can.codec import MagSample, Status
from hil.physics.attitude import (
    matrix_to_quat,
    nadir_matrix_body_from_j2000,
    quat_to_matrix,
    small_rotation_quat,
)
from hil.scenario import SensorSpec

__all__ = ["SensorReadings", "nominal_attitude", "bus_quaternion", "simulate_sensor", "to_mag_samples"]

FloatArray = NDArray[np.float64]


def nominal_attitude(kind: str, r_j2000_m: ArrayLike, v_j2000_m_s: ArrayLike) -> FloatArray:
    """Attitude matrices body ← J2000, (N, 3, 3): ``"nadir"`` (LVLH: z to nadir, y = −orbit normal)
    or ``"inertial"`` (identity)."""
    r = np.asarray(r_j2000_m, dtype=np.float64).reshape(-1, 3)
    if kind == "nadir":
        v = np.asarray(v_j2000_m_s, dtype=np.float64).reshape(-1, 3)
        return np.asarray(nadir_matrix_body_from_j2000(r, v))
    if kind == "inertial":
        return np.repeat(np.eye(3)[None], r.shape[0], axis=0)
    raise ValueError(f"attitude {kind!r}: allowed nadir, inertial")


def bus_quaternion(a_body_from_j2000: ArrayLike) -> FloatArray:
    """Bus quaternion(s) (…, 4), scalar first, q0 ≥ 0, with ``quat_to_matrix(q) == A``."""
    return np.asarray(matrix_to_quat(a_body_from_j2000))


@dataclass(frozen=True)
class SensorReadings:
    """What the magnetometer produced at N samples.

    Attributes:
        b_body_nT: (N, 3) measured field, body frame, quantised and clamped, nT.
        q_body_from_j2000: (N, 4) nominal attitude for the bus (codec convention).
        status: (N,) int Status bits (SENSOR_SATURATED where an axis clipped).
        b_true_body_nT: (N, 3) the true field in the true body frame (before bias and noise), nT.
        a_true: (N, 3, 3) the true attitude body ← J2000.
    """

    b_body_nT: FloatArray
    q_body_from_j2000: FloatArray
    status: NDArray[np.int64]
    b_true_body_nT: FloatArray
    a_true: FloatArray


def simulate_sensor(spec: SensorSpec, b_j2000_nT: ArrayLike, r_j2000_m: ArrayLike, v_j2000_m_s: ArrayLike,
                    body_extra_nT: ArrayLike | None = None) -> SensorReadings:
    """The magnetometer model of the module docstring for N samples (all arrays (N, 3))."""
    b = np.asarray(b_j2000_nT, dtype=np.float64).reshape(-1, 3)
    n = b.shape[0]
    a_nom = nominal_attitude(spec.attitude, r_j2000_m, v_j2000_m_s)
    att = rng_for(spec.seed, "attitude").standard_normal((n, 3))
    if spec.attitude_noise_deg > 0.0:
        a_err = quat_to_matrix(small_rotation_quat(att * math.radians(spec.attitude_noise_deg)))
        a_true = np.asarray(a_err @ a_nom)
    else:
        a_true = a_nom
    b_body = np.einsum("kij,kj->ki", a_true, b)
    if body_extra_nT is not None:
        b_body = b_body + np.asarray(body_extra_nT, dtype=np.float64).reshape(n, 3)
    xi = rng_for(spec.seed, "noise").standard_normal((n, 3))
    meas = b_body + np.asarray(spec.bias_nT)[None, :] + spec.noise_nT * xi
    if spec.quantisation_nT > 0.0:
        meas = spec.quantisation_nT * np.round(meas / spec.quantisation_nT)
    sat_axis = np.abs(meas) > spec.saturation_nT
    meas = np.clip(meas, -spec.saturation_nT, spec.saturation_nT)
    status = np.where(sat_axis.any(axis=1), int(Status.SENSOR_SATURATED), 0).astype(np.int64)
    return SensorReadings(np.ascontiguousarray(meas), bus_quaternion(a_nom), status, b_body, a_true)


def to_mag_samples(t_unix_utc_s: ArrayLike, readings: SensorReadings,
                   first_counter: int = 0) -> list[MagSample]:
    """Bus samples: counter (first_counter + k) mod 256, POSIX UTC time tags (s), the readings."""
    t = np.asarray(t_unix_utc_s, dtype=np.float64).reshape(-1)
    b, q, st = readings.b_body_nT, readings.q_body_from_j2000, readings.status
    return [MagSample((first_counter + k) & 0xFF, float(t[k]), b[k], q[k], int(st[k]))
            for k in range(t.shape[0])]

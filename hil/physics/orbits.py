"""Two-body orbital elements and local orbital frames.

Everything here is pure geometry of a Cartesian state: the frame of the inputs is the frame of the
outputs (in magnav-hil that is J2000).  Angles in radians unless the name says ``_deg``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["kepler_to_cartesian", "cartesian_to_kepler", "rsw_matrix", "to_rsw"]


def kepler_to_cartesian(
    a_m: float, e: float, i_rad: float, raan_rad: float, argp_rad: float, nu_rad: float, gm_m3_s2: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Osculating Keplerian elements → position (m) and velocity (m/s) in the elements' frame.

    Uses the perifocal frame P, Q, W rotated by R3(−Ω) R1(−i) R3(−ω) (Vallado alg. 10)::

        p = a (1 − e²),   r_pqw = p/(1 + e cos ν) [cos ν, sin ν, 0],
        v_pqw = sqrt(GM/p) [−sin ν, e + cos ν, 0].

    Example: a circular equatorial orbit at ν = 0 starts on +x moving along +y::

        >>> r, v = kepler_to_cartesian(7e6, 0.0, 0.0, 0.0, 0.0, 0.0, 3.986004415e14)
        >>> r.round(3).tolist(), bool(v[1] > 7000)
        ([7000000.0, 0.0, 0.0], True)
    """
    if not (0.0 <= e < 1.0):
        raise ValueError(f"eccentricity must be in [0, 1) for a closed orbit, got {e}")
    p = a_m * (1.0 - e * e)
    cn, sn = np.cos(nu_rad), np.sin(nu_rad)
    r_pqw = np.array([cn, sn, 0.0]) * (p / (1.0 + e * cn))
    v_pqw = np.array([-sn, e + cn, 0.0]) * np.sqrt(gm_m3_s2 / p)
    co, so = np.cos(raan_rad), np.sin(raan_rad)
    ci, si = np.cos(i_rad), np.sin(i_rad)
    cw, sw = np.cos(argp_rad), np.sin(argp_rad)
    rot = np.array(
        [
            [co * cw - so * sw * ci, -co * sw - so * cw * ci, so * si],
            [so * cw + co * sw * ci, -so * sw + co * cw * ci, -co * si],
            [sw * si, cw * si, ci],
        ]
    )
    return rot @ r_pqw, rot @ v_pqw


def cartesian_to_kepler(r_m: ArrayLike, v_m_s: ArrayLike, gm_m3_s2: float) -> dict[str, float]:
    """Position and velocity → osculating elements ``a_m, e, i_rad, raan_rad, argp_rad, nu_rad``.

    Undefined angles (circular or equatorial orbits) are set to 0 and the remaining angle carries the
    position, so that :func:`kepler_to_cartesian` reproduces the state.
    """
    r = np.asarray(r_m, dtype=float)
    v = np.asarray(v_m_s, dtype=float)
    rn, vn = np.linalg.norm(r), np.linalg.norm(v)
    h = np.cross(r, v)
    hn = np.linalg.norm(h)
    n = np.cross([0.0, 0.0, 1.0], h)
    nn = np.linalg.norm(n)
    e_vec = ((vn * vn - gm_m3_s2 / rn) * r - np.dot(r, v) * v) / gm_m3_s2
    e = float(np.linalg.norm(e_vec))
    energy = 0.5 * vn * vn - gm_m3_s2 / rn
    a = -gm_m3_s2 / (2.0 * energy)
    i = float(np.arccos(np.clip(h[2] / hn, -1.0, 1.0)))
    tiny = 1e-11
    raan = float(np.arctan2(n[1], n[0])) if nn > tiny * hn else 0.0
    node = n / nn if nn > tiny * hn else np.array([1.0, 0.0, 0.0])
    w_hat = h / hn
    if e > tiny:
        argp = float(np.arctan2(np.dot(np.cross(node, e_vec), w_hat), np.dot(node, e_vec)))
        nu = float(np.arctan2(np.dot(np.cross(e_vec, r), w_hat), np.dot(e_vec, r)))
    else:
        argp = 0.0
        nu = float(np.arctan2(np.dot(np.cross(node, r), w_hat), np.dot(node, r)))
    return {"a_m": float(a), "e": e, "i_rad": i, "raan_rad": raan % (2 * np.pi),
            "argp_rad": argp % (2 * np.pi), "nu_rad": nu % (2 * np.pi)}


def _rsw_one(rx: float, ry: float, rz: float, vx: float, vy: float, vz: float) -> NDArray[np.float64]:
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    ux, uy, uz = rx / rn, ry / rn, rz / rn
    wx, wy, wz = ry * vz - rz * vy, rz * vx - rx * vz, rx * vy - ry * vx
    wn = math.sqrt(wx * wx + wy * wy + wz * wz)
    wx, wy, wz = wx / wn, wy / wn, wz / wn
    return np.array([[ux, uy, uz], [wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux], [wx, wy, wz]])


def rsw_matrix(r_m: ArrayLike, v_m_s: ArrayLike) -> NDArray[np.float64]:
    """Rotation from the inertial frame into the RSW (radial, along-track, cross-track) frame.

    R = r/|r|, W = (r × v)/|r × v|, S = W × R.  Rows of the returned (…, 3, 3) matrix are R, S, W, so
    ``M @ dr`` gives (radial, along, cross) components of an inertial vector ``dr``.
    Accepts (3,) or (N, 3) inputs.  A single state is done in scalar arithmetic (``np.cross`` on (3,)
    arrays costs ~50× more; the filter calls this once per prediction with RSW process noise).
    """
    r = np.asarray(r_m, dtype=float)
    v = np.asarray(v_m_s, dtype=float)
    if r.shape == (3,) and v.shape == (3,):
        return _rsw_one(*(float(c) for c in r), *(float(c) for c in v))
    rh = r / np.linalg.norm(r, axis=-1, keepdims=True)
    w = np.cross(r, v)
    wh = w / np.linalg.norm(w, axis=-1, keepdims=True)
    sh = np.cross(wh, rh)
    return np.stack([rh, sh, wh], axis=-2)


def to_rsw(dr_m: ArrayLike, r_ref_m: ArrayLike, v_ref_m_s: ArrayLike) -> NDArray[np.float64]:
    """Components (radial, along, cross) of ``dr_m`` in the RSW frame of the reference state.

    Shapes: (3,) or (N, 3) for all three arguments (broadcast).
    """
    m = rsw_matrix(r_ref_m, v_ref_m_s)
    return np.einsum("...ij,...j->...i", m, np.asarray(dr_m, dtype=float))

"""Foxglove well-known channels beside the JSON topics of an MCAP run: a Map and a 3D scene.

Messages are built and encoded by ``foxglove-sdk`` (:mod:`foxglove.messages`) and written with the
schema it publishes for them (``foxglove.LocationFix`` …, protobuf ``FileDescriptorSet``), so
Foxglove's Map and 3D panels read them as they read the SDK's own recordings.  Topics::

    /foxglove/location/estimate   foxglove.LocationFix     sub-satellite point of the estimate (WGS-84;
                                                           altitude = ellipsoidal height, m) with the
                                                           position covariance in ENU, m²
    /foxglove/location/truth      foxglove.LocationFix     the same for the truth (when given)
    /foxglove/tf                  foxglove.FrameTransforms J2000 → ITRF (the Earth's rotation),
                                                           J2000 → estimate, J2000 → truth (m)
    /foxglove/scene               foxglove.SceneUpdate     the WGS-84 Earth (an ellipsoid in ITRF), both
                                                           orbits as line strips in J2000 (one entity per
                                                           ``TRAIL_CHUNK`` samples, kept) and spheres at
                                                           the current positions

The ITRF rotation is the display one of :mod:`hil.io.geo` (UT1 − UTC and polar motion taken as 0).
Positions are queued (:meth:`FoxgloveChannels.position`) and built in blocks (:meth:`~FoxgloveChannels.take`):
the geometry of a block (ITRF positions, geodetic coordinates, ENU covariances) is one vectorised
computation over ``(N, 3)`` arrays, the messages are then built one by one in the order queued.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.io.geo import j2000_to_itrf_matrices
from hil.physics.frames import geodetic_from_itrf
from hil.physics.time import cadence_tags

__all__ = ["FOXGLOVE_TOPICS", "TRAIL_CHUNK", "FoxgloveChannels", "enu_matrices"]

#: topic → foxglove message class name.
FOXGLOVE_TOPICS: dict[str, str] = {
    "/foxglove/location/estimate": "LocationFix",
    "/foxglove/location/truth": "LocationFix",
    "/foxglove/tf": "FrameTransforms",
    "/foxglove/scene": "SceneUpdate",
}
#: samples per orbit line-strip entity (each entity is written once and kept by the 3D panel).
TRAIL_CHUNK = 50
_WGS84_A_M = 6378137.0
_WGS84_B_M = 6356752.314245
_COLORS = {"estimate": (0.12, 0.47, 0.71), "truth": (0.17, 0.63, 0.17)}
#: Display rotations computed together on a miss (the next ones of the current cadence, see ``_u``).
_U_AHEAD = 100


def _quat_xyzw(m: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method: the largest of w, x, y, z
    first, so no division by a small number)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m.tolist()
    tr = m00 + m11 + m22
    if tr >= max(m00, m11, m22):
        w = 0.5 * math.sqrt(1.0 + tr)
        x, y, z = (m21 - m12) / (4 * w), (m02 - m20) / (4 * w), (m10 - m01) / (4 * w)
    elif m00 >= m11 and m00 >= m22:
        x = 0.5 * math.sqrt(1.0 + m00 - m11 - m22)
        w, y, z = (m21 - m12) / (4 * x), (m01 + m10) / (4 * x), (m02 + m20) / (4 * x)
    elif m11 >= m22:
        y = 0.5 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, z = (m02 - m20) / (4 * y), (m01 + m10) / (4 * y), (m12 + m21) / (4 * y)
    else:
        z = 0.5 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y = (m10 - m01) / (4 * z), (m02 + m20) / (4 * z), (m12 + m21) / (4 * z)
    return x, y, z, w


def enu_matrices(lat_deg: Any, lon_deg: Any) -> np.ndarray:
    """Rows: east, north, up unit vectors in ITRF at geodetic latitudes/longitudes (deg), ``(N,)`` each →
    ``(N, 3, 3)``."""
    la = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lo = np.radians(np.asarray(lon_deg, dtype=np.float64))
    sl, cl, so, co = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
    out = np.empty(la.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = -so, co, 0.0
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = -sl * co, -sl * so, cl
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = cl * co, cl * so, sl
    return out


class FoxgloveChannels:
    """Builds the Foxglove messages of a run: :meth:`position` queues one, :meth:`take` returns the
    queued ones' messages; ``write(topic, log_time_ns, data)`` adds one encoded message (the last
    strips, :meth:`finish`).

    ``schemas()`` lists ``(topic, schema name, schema encoding, schema data)`` for registration.
    """

    def __init__(self, write: Any) -> None:
        import foxglove.messages as fm

        self._fm = fm
        self._write = write
        self._earth_sent = False
        self._trail: dict[str, list[list[float]]] = {"estimate": [], "truth": []}
        self._trail_n: dict[str, int] = {"estimate": 0, "truth": 0}
        self._u_cache: dict[float, np.ndarray] = {}
        self._u_last: float | None = None
        self._last: tuple[Any, int] | None = None
        self._queue: list[tuple[str, float, np.ndarray, int, np.ndarray | None]] = []
        # pieces every message of a kind shares (the SDK's constructors copy what they are given)
        self._stamp_last: tuple[float, Any] = (math.nan, None)
        self._colors = {who: fm.Color(r=r, g=g, b=b, a=1.0) for who, (r, g, b) in _COLORS.items()}
        self._identity = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        self._origin_pose = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=self._identity)
        self._zero = fm.Vector3(x=0.0, y=0.0, z=0.0)
        self._current_size = fm.Vector3(x=2.0e5, y=2.0e5, z=2.0e5)
        self._known = fm.LocationFixPositionCovarianceType.Known
        self._unknown = fm.LocationFixPositionCovarianceType.Unknown

    def schemas(self) -> list[tuple[str, str, str, bytes]]:
        out = []
        for topic, cls_name in FOXGLOVE_TOPICS.items():
            sch = getattr(self._fm, cls_name).get_schema()
            out.append((topic, sch.name, sch.encoding, bytes(sch.data)))
        return out

    # ----------------------------------------------------------------- helpers
    def _u(self, t: float) -> np.ndarray:
        """The display rotation J2000 → ITRF (3, 3) at POSIX time ``t``.

        On a miss the next ``_U_AHEAD`` times of the current cadence (``(t_ms + j·Δ_ms) / 1000``, the
        codec's ms → s rule) go through one vectorised :func:`~hil.io.geo.j2000_to_itrf_matrices`;
        that function is elementwise, so a cached matrix has the bits of a single-time call, and a time
        off the cadence is simply a miss."""
        last, self._u_last = self._u_last, t
        hit = self._u_cache.get(t)
        if hit is not None:
            return hit
        tags = cadence_tags(t, last, _U_AHEAD)
        us = j2000_to_itrf_matrices(tags)
        self._u_cache = dict(zip(tags, us, strict=True))
        return self._u_cache[t]

    def _stamp(self, t: float) -> Any:
        """The Foxglove timestamp of the JSON topics at POSIX time ``t`` (the last one kept: the
        estimate and the truth of a sample share it)."""
        from hil.io.schemas import time_ns

        if self._stamp_last[0] == t:
            return self._stamp_last[1]
        sec, nsec = divmod(time_ns(t), 1_000_000_000)
        stamp = self._fm.Timestamp(sec=sec, nsec=nsec)
        self._stamp_last = (t, stamp)
        return stamp

    def _color(self, who: str) -> Any:
        return self._colors[who]

    def _pose(self, p: Any = None) -> Any:
        if p is None:
            return self._origin_pose
        fm = self._fm
        return fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                       orientation=self._identity)

    # ------------------------------------------------------------------ records
    def position(self, who: str, t: float, r_j2000_m: Any, log_time_ns: int, p_rr_m2: Any = None) -> None:
        """Queue one position of ``who`` (``estimate`` or ``truth``) at POSIX time ``t``: J2000 ``r`` (m),
        with the position covariance ``p_rr_m2`` (J2000, m²) for the estimate.  Its three messages
        (LocationFix, its frame, the scene) are built by :meth:`take`, in the order queued."""
        self._queue.append((who, t, np.asarray(r_j2000_m, dtype=np.float64), log_time_ns,
                            None if p_rr_m2 is None else np.asarray(p_rr_m2, dtype=np.float64)))

    @staticmethod
    def position_topics(who: str) -> tuple[str, str, str]:
        """The topics of one position's three messages (:meth:`take`), in their order."""
        return f"/foxglove/location/{who}", "/foxglove/tf", "/foxglove/scene"

    def __len__(self) -> int:
        """Positions queued and not yet taken."""
        return len(self._queue)

    def take(self) -> list[list[tuple[str, int, bytes]]]:
        """The messages of the queued positions, ``(topic, log_time_ns, data)`` three a position, in the
        order queued (the queue is emptied).

        The geometry of the whole queue is one vectorised computation: the ITRF positions
        ``U @ r`` (stacked matmul), :func:`~hil.physics.frames.geodetic_from_itrf` over them and
        the covariances in ENU, ``E P Eᵀ`` with ``E = ENU(φ, λ) U``; each element is the same
        arithmetic as for a single position, so the messages are those of a queue of one."""
        queue, self._queue = self._queue, []
        if not queue:
            return []
        u = np.stack([self._u(item[1]) for item in queue])
        r = np.stack([item[2] for item in queue])
        lat_r, lon_r, h = geodetic_from_itrf(np.matmul(u, r[:, :, None])[:, :, 0])
        lat, lon = np.degrees(lat_r), np.degrees(lon_r)
        p_rr = {k: item[4] for k, item in enumerate(queue) if item[4] is not None}
        with_cov = list(p_rr)
        covs: dict[int, list[float]] = {}
        if with_cov:
            e = np.matmul(enu_matrices(lat[with_cov], lon[with_cov]), u[with_cov])
            p = np.stack(list(p_rr.values()))
            c = np.matmul(np.matmul(e, p), np.swapaxes(e, -1, -2)).reshape(len(with_cov), 9)
            covs = dict(zip(with_cov, c.tolist(), strict=True))
        out = []
        for k, ((who, t, rk, log_time_ns, _), lat_k, lon_k, h_k) in enumerate(
                zip(queue, lat.tolist(), lon.tolist(), h.tolist(), strict=True)):
            out.append(self._messages(who, t, rk, u[k], log_time_ns, lat_k, lon_k, h_k, covs.get(k)))
        return out

    def _messages(self, who: str, t: float, r: np.ndarray, u: np.ndarray, log_time_ns: int, lat: float,
                  lon: float, h: float, cov: list[float] | None) -> list[tuple[str, int, bytes]]:
        """The three messages of one position: its sub-satellite point (deg, m), the ENU covariance."""
        fm = self._fm
        stamp = self._stamp(t)
        fix = fm.LocationFix(timestamp=stamp, frame_id=who, latitude=lat, longitude=lon, altitude=h,
                             position_covariance=cov,
                             position_covariance_type=self._unknown if cov is None else self._known,
                             color=self._color(who))
        rx, ry, rz = r.tolist()
        tfs = [fm.FrameTransform(timestamp=stamp, parent_frame_id="J2000", child_frame_id=who,
                                 translation=fm.Vector3(x=rx, y=ry, z=rz), rotation=self._identity)]
        if who == "estimate":  # one Earth rotation per sample (the truth shares the time)
            qx, qy, qz, qw = _quat_xyzw(u.T)  # ITRF axes in J2000: p_J2000 = Uᵀ p_ITRF
            tfs.insert(0, fm.FrameTransform(timestamp=stamp, parent_frame_id="J2000", child_frame_id="ITRF",
                                            translation=self._zero,
                                            rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw)))
        loc, tf, scene = self.position_topics(who)
        return [(loc, log_time_ns, fix.encode()),
                (tf, log_time_ns, fm.FrameTransforms(transforms=tfs).encode()),
                (scene, log_time_ns, self._scene(who, stamp, r, log_time_ns))]

    def _strip(self, who: str, stamp: Any) -> Any:
        fm = self._fm
        k = self._trail_n[who]
        self._trail_n[who] = k + 1
        trail = self._trail[who]
        self._trail[who] = [trail[-1]]  # the next strip starts where this one ends
        return fm.SceneEntity(
            timestamp=stamp, frame_id="J2000", id=f"orbit/{who}/{k}",
            lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=self._pose(), thickness=2.0,
                                    scale_invariant=True, color=self._color(who),
                                    points=[fm.Point3(x=p[0], y=p[1], z=p[2]) for p in trail])])

    def finish(self) -> None:
        """Write the orbits' last, partial strips (after :meth:`take` of every queued position)."""
        if self._queue:
            raise RuntimeError("FoxgloveChannels.finish: positions still queued (take them first)")
        if self._last is None:
            return
        stamp, log_time_ns = self._last
        entities = [self._strip(who, stamp) for who in ("estimate", "truth") if len(self._trail[who]) > 1]
        if entities:
            self._write("/foxglove/scene", log_time_ns, self._fm.SceneUpdate(entities=entities).encode())

    def _scene(self, who: str, stamp: Any, r: np.ndarray, log_time_ns: int) -> bytes:
        fm = self._fm
        self._last = (stamp, log_time_ns)
        entities = []
        if not self._earth_sent:
            self._earth_sent = True
            size = fm.Vector3(x=2 * _WGS84_A_M, y=2 * _WGS84_A_M, z=2 * _WGS84_B_M)
            entities.append(fm.SceneEntity(
                timestamp=stamp, frame_id="ITRF", id="earth", frame_locked=True,
                spheres=[fm.SpherePrimitive(pose=self._pose(), size=size,
                                            color=fm.Color(r=0.24, g=0.39, b=0.63, a=0.7))]))
        self._trail[who].append(r.tolist())
        if len(self._trail[who]) > TRAIL_CHUNK:
            entities.append(self._strip(who, stamp))
        entities.append(fm.SceneEntity(
            timestamp=stamp, frame_id="J2000", id=f"current/{who}",
            spheres=[fm.SpherePrimitive(pose=self._pose(r), color=self._color(who),
                                        size=self._current_size)]))
        return bytes(fm.SceneUpdate(entities=entities).encode())

"""Foxglove positions built in blocks: the same geometry as one position at a time, the same MCAP file.

References are per point: :func:`hil.physics.frames.geodetic_from_itrf` of one ``(3,)`` point and the
ENU covariance of one position, on the shipped MAGSAT recording's truth orbit.  numpy evaluates
``sin``, ``arctan2``, ``**`` of a 0-d value by other routines than over an array (vectorised ones on
AVX-512), so a latitude may differ by an ulp or two; the tolerances are a few ulps of the values.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import fake_bundle, make_samples, scenario_text, write_frames, write_truth_csv

from hil.io.foxglove_channels import FoxgloveChannels, enu_matrices
from hil.io.frames_source import iter_frames
from hil.io.geo import j2000_to_itrf_matrices
from hil.io.mcap_sink import McapSink
from hil.io.truth import TruthSink, TruthTable
from hil.physics.frames import geodetic_from_itrf
from hil.pipeline import Pipeline
from hil.scenario import parse_scenario

REC = Path(__file__).resolve().parents[1] / "recordings" / "magsat-1980-02-02"
EPS = float(np.finfo(np.float64).eps)
N = 700


@pytest.fixture(scope="module")
def orbit() -> dict[str, Any]:
    """J2000 positions and times of the recording's truth, their display rotations and ITRF positions,
    and a position covariance per point (random SPD, J2000, m²)."""
    table = TruthTable.from_csv(REC / "truth.csv")
    t = table.t_ms[:N] / 1000.0
    r = table.r_j2000_m[:N]
    u = j2000_to_itrf_matrices(t)
    rng = np.random.default_rng(5)
    a = rng.normal(size=(N, 3, 3)) * np.array([300.0, 2000.0, 800.0])
    p = np.matmul(a, np.swapaxes(a, 1, 2)) + np.eye(3) * 1.0e3
    return {"t": t, "r": r, "u": u, "itrf": np.stack([u[k] @ r[k] for k in range(N)]), "p": p}


def test_geodetic_over_an_array_matches_each_point(orbit: dict[str, Any]) -> None:
    x = orbit["itrf"]
    lat, lon, h = geodetic_from_itrf(x)
    one = np.array([[float(v) for v in geodetic_from_itrf(x[k])] for k in range(N)])
    np.testing.assert_allclose(lat, one[:, 0], rtol=0, atol=4 * EPS)
    np.testing.assert_allclose(lon, one[:, 1], rtol=0, atol=4 * EPS)
    # h = p cos φ + z sin φ − a w: a latitude ulp moves it by ~|r| ε
    np.testing.assert_allclose(h, one[:, 2], rtol=0, atol=8 * EPS * float(np.max(np.linalg.norm(x, axis=1))))


def test_stacked_rotation_is_the_per_point_product(orbit: dict[str, Any]) -> None:
    u, r = orbit["u"], orbit["r"]
    assert np.array_equal(np.matmul(u, r[:, :, None])[:, :, 0], orbit["itrf"])


def _reference_fix(t: float, r: np.ndarray, p: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    """One LocationFix's values, one position at a time (the per-point form of the channels)."""
    u = j2000_to_itrf_matrices([t])[0]
    lat_r, lon_r, h = geodetic_from_itrf(u @ r)
    lat, lon = float(np.degrees(lat_r)), float(np.degrees(lon_r))
    la, lo = np.radians(lat), np.radians(lon)
    sl, cl, so, co = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
    e = np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]]) @ u
    return lat, lon, float(h), e @ p @ e.T


def _decode(data: bytes) -> Any:
    import foxglove.messages as fm
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    sch = fm.LocationFix.get_schema()
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(bytes(sch.data)).file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(sch.name))
    m = cls()
    m.ParseFromString(data)
    return m


def _messages(orbit: dict[str, Any], block: int) -> list[tuple[str, int, bytes]]:
    """Every message of the estimate and the truth at each time, taken every ``block`` positions."""
    out: list[tuple[str, int, bytes]] = []
    fox = FoxgloveChannels(lambda *m: out.append(m))
    for k in range(N):
        t = float(orbit["t"][k])
        lt = round(t * 1e9)
        fox.position("estimate", t, orbit["r"][k] + 1500.0, lt, orbit["p"][k])
        fox.position("truth", t, orbit["r"][k], lt)
        if len(fox) >= block:
            out += [m for pos in fox.take() for m in pos]
    out += [m for pos in fox.take() for m in pos]
    fox.finish()
    return out


def test_a_block_writes_the_messages_of_single_positions(orbit: dict[str, Any]) -> None:
    ones = _messages(orbit, 1)
    blocks = _messages(orbit, 256)
    assert len(ones) == len(blocks) == 6 * N + 1  # three a position, and the last strips
    assert [m[:2] for m in ones] == [m[:2] for m in blocks]
    for a, b in zip(ones, blocks, strict=True):
        if a[0].startswith("/foxglove/location/"):
            fa, fb = _decode(a[2]), _decode(b[2])
            for f in ("latitude", "longitude"):
                assert getattr(fa, f) == pytest.approx(getattr(fb, f), rel=0, abs=4 * EPS * 180.0)
            assert fa.altitude == pytest.approx(fb.altitude, rel=0, abs=1e-8)
            np.testing.assert_allclose(fa.position_covariance, fb.position_covariance, rtol=1e-13, atol=0)
        else:
            assert a == b  # frames and scene: no geodetic value in them


def test_block_location_fixes_match_the_per_point_reference(orbit: dict[str, Any]) -> None:
    msgs = [m for m in _messages(orbit, 256) if m[0] == "/foxglove/location/estimate"]
    for k in range(0, N, 7):
        lat, lon, h, cov = _reference_fix(float(orbit["t"][k]), orbit["r"][k] + 1500.0, orbit["p"][k])
        fix = _decode(msgs[k][2])
        assert fix.latitude == pytest.approx(lat, rel=0, abs=4 * EPS * 180.0)
        assert fix.longitude == pytest.approx(lon, rel=0, abs=4 * EPS * 180.0)
        assert fix.altitude == pytest.approx(h, rel=0, abs=1e-8)
        # E P Eᵀ: a rotation of P; rounding of a few ε of its largest eigenvalue
        np.testing.assert_allclose(np.reshape(fix.position_covariance, (3, 3)), cov, rtol=0,
                                   atol=16 * EPS * float(np.linalg.eigvalsh(orbit["p"][k])[-1]))


def test_enu_matrices_are_rotations() -> None:
    lat = np.array([-89.0, -30.0, 0.0, 45.0, 90.0])
    lon = np.array([-179.0, 10.0, 0.0, 120.0, 180.0])
    e = enu_matrices(lat, lon)
    np.testing.assert_allclose(np.matmul(e, np.swapaxes(e, 1, 2)), np.broadcast_to(np.eye(3), e.shape),
                               atol=4 * EPS)
    assert np.allclose(np.linalg.det(e), 1.0)


def _run(d: Path, name: str, **kw: Any) -> Path:
    """A run into ``name``, then one more JSON topic and a message on it (as the smoother adds)."""
    mcap = McapSink(d / name, flush_interval_s=math.inf, **kw)
    truth = TruthSink(TruthTable.from_csv(d / "truth.csv"), [mcap])
    pipe = Pipeline(fake_bundle(), parse_scenario(scenario_text()), [mcap, truth], rx_is_mission_time=True)
    pipe.run(iter_frames(d / "frames.log"), close=False)
    mcap.add_json_topic("/extra", "magnav_hil.Extra", {"type": "object"})
    mcap.write("/extra", 1, {"k": 1})
    pipe.close()
    return d / name


@pytest.mark.parametrize("every", [7, 200, 10**9])
def test_held_messages_give_the_same_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          every: int) -> None:
    """Blocks of one position (every message written at once) and of many: the same bytes, flushes
    (chunk boundaries) included, also where a flush falls among a position's three messages."""
    import hil.io.mcap_sink as ms
    from hil.io import schemas

    # health carries wall-clock latencies: a fixed message in its place
    monkeypatch.setattr(schemas, "health_message", lambda rec: (schemas.time_ns(rec.t_unix_utc_s),
                                                                {"event": rec.event}))
    write_frames(tmp_path / "frames.log", make_samples(130))
    write_truth_csv(tmp_path / "truth.csv", 130)
    monkeypatch.setattr(ms, "FOX_BLOCK", 1)
    one = _run(tmp_path, "one.mcap", flush_every_messages=every).read_bytes()
    monkeypatch.setattr(ms, "FOX_BLOCK", 64)
    many = _run(tmp_path, "many.mcap", flush_every_messages=every).read_bytes()
    assert one == many

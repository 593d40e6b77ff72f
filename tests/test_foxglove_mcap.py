"""Foxglove well-known channels in the MCAP: Foxglove's schemas, decodable messages, the right values."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Collect, fake_bundle, make_samples, scenario_text, write_frames, write_truth_csv
from jsonschema import Draft202012Validator

from hil.io.foxglove_channels import FOXGLOVE_TOPICS, TRAIL_CHUNK
from hil.io.frames_source import iter_frames
from hil.io.geo import j2000_to_itrf_matrices, subsatellite_points
from hil.io.mcap_sink import McapSink, read_mcap
from hil.io.truth import TruthSink, TruthTable
from hil.pipeline import Pipeline
from hil.scenario import parse_scenario

N = 130


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("fox")
    write_frames(d / "frames.log", make_samples(N))
    write_truth_csv(d / "truth.csv", N)
    mcap = McapSink(d / "run.mcap", flush_every_messages=200)
    col = Collect()
    truth = TruthSink(TruthTable.from_csv(d / "truth.csv"), [mcap, col])
    Pipeline(fake_bundle(), parse_scenario(scenario_text()), [mcap, truth, col],
             rx_is_mission_time=True).run(iter_frames(d / "frames.log"))
    return {"path": d / "run.mcap", "states": col.states}


def _decoded(path: Path) -> tuple[dict[str, Any], dict[str, list[tuple[int, Any]]]]:
    """Schemas by topic and every Foxglove message decoded with the protobuf descriptors in the file."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    schemas: dict[str, Any] = {}
    msgs: dict[str, list[tuple[int, Any]]] = {}
    classes: dict[int, Any] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if not channel.topic.startswith("/foxglove/"):
                continue
            schemas[channel.topic] = (schema, channel)
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                for fd in fds.file:
                    pool.Add(fd)
                classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            m = classes[schema.id]()
            m.ParseFromString(message.data)
            msgs.setdefault(channel.topic, []).append((message.log_time, m))
    return schemas, msgs


def test_foxglove_channels_carry_foxglove_schemas(run: dict[str, Any]) -> None:
    import foxglove.messages as fm

    schemas, msgs = _decoded(run["path"])
    assert set(schemas) == set(FOXGLOVE_TOPICS)
    for topic, (schema, channel) in schemas.items():
        published = getattr(fm, FOXGLOVE_TOPICS[topic]).get_schema()
        assert schema.name == published.name == f"foxglove.{FOXGLOVE_TOPICS[topic]}"
        assert schema.encoding == channel.message_encoding == "protobuf"
        assert schema.data == bytes(published.data)
    assert len(msgs["/foxglove/location/estimate"]) == len(run["states"]) == N
    assert len(msgs["/foxglove/location/truth"]) == N


def test_json_channels_unchanged_and_valid(run: dict[str, Any]) -> None:
    res = read_mcap(run["path"])  # JSON topics only, as before
    assert res.finished and not any(t.startswith("/foxglove/") for t in res.topics)
    for topic, schema in res.schemas.items():
        v = Draft202012Validator(schema)
        for m in res.topics[topic][:20]:
            v.validate(m)
    raw = read_mcap(run["path"], {"/foxglove/tf"}).topics["/foxglove/tf"]
    assert len(raw) == 2 * N and isinstance(raw[0], bytes)


def test_location_fixes_are_the_sub_satellite_points(run: dict[str, Any]) -> None:
    _, msgs = _decoded(run["path"])
    states = read_mcap(run["path"], {"/estimate/state", "/truth/state"}).topics
    for who, topic in (("estimate", "/estimate/state"), ("truth", "/truth/state")):
        fixes = msgs[f"/foxglove/location/{who}"]
        t = np.array([s["timestamp"]["sec"] + s["timestamp"]["nsec"] * 1e-9 for s in states[topic]])
        r = np.array([s["r_j2000_m"] for s in states[topic]])
        lat, lon, h = subsatellite_points(t, r)
        np.testing.assert_allclose([m.latitude for _, m in fixes], lat, atol=1e-9)
        np.testing.assert_allclose([m.longitude for _, m in fixes], lon, atol=1e-9)
        np.testing.assert_allclose([m.altitude for _, m in fixes], h, atol=1e-3)
        np.testing.assert_allclose([m.timestamp.seconds + m.timestamp.nanos * 1e-9 for _, m in fixes], t,
                                   atol=1e-6)
        assert [lt for lt, _ in fixes] == read_mcap(run["path"], {topic}).log_times[topic]
    # the estimate's covariance: ENU, symmetric, same trace as P_rr (a rotation)
    for (_, fix), s in zip(msgs["/foxglove/location/estimate"], states["/estimate/state"], strict=True):
        c = np.asarray(fix.position_covariance).reshape(3, 3)
        n = s["n"]
        p_rr = np.asarray(s["covariance"]).reshape(n, n)[:3, :3]
        assert fix.position_covariance_type == 3  # KNOWN
        np.testing.assert_allclose(c, c.T, rtol=1e-9, atol=1e-6)
        assert np.trace(c) == pytest.approx(np.trace(p_rr), rel=1e-9)


def test_frame_tree_and_scene(run: dict[str, Any]) -> None:
    from scipy.spatial.transform import Rotation

    _, msgs = _decoded(run["path"])
    states = read_mcap(run["path"], {"/estimate/state"}).topics["/estimate/state"]
    itrf = [(lt, tf) for lt, m in msgs["/foxglove/tf"] for tf in m.transforms if tf.child_frame_id == "ITRF"]
    est = [tf for _, m in msgs["/foxglove/tf"] for tf in m.transforms if tf.child_frame_id == "estimate"]
    assert len(itrf) == len(est) == N and all(tf.parent_frame_id == "J2000" for _, tf in itrf)
    t = np.array([s["timestamp"]["sec"] + s["timestamp"]["nsec"] * 1e-9 for s in states])
    u = j2000_to_itrf_matrices(t)
    for k in (0, N // 2, N - 1):
        q = itrf[k][1].rotation
        m = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        np.testing.assert_allclose(m, u[k].T, atol=1e-12)  # ITRF axes expressed in J2000
        tr = est[k].translation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], states[k]["r_j2000_m"], rtol=1e-12)
    entities = [e for _, m in msgs["/foxglove/scene"] for e in m.entities]
    earth = [e for e in entities if e.id == "earth"]
    assert len(earth) == 1 and earth[0].frame_id == "ITRF" and earth[0].spheres[0].size.x == 2 * 6378137.0
    for who in ("estimate", "truth"):
        strips = [e for e in entities if e.id.startswith(f"orbit/{who}/")]
        assert [e.id for e in strips] == [f"orbit/{who}/{k}" for k in range(len(strips))]
        pts = [p for e in strips for p in e.lines[0].points]
        # consecutive strips share their joint: N points + one repeat per joint
        assert len(pts) == N + len(strips) - 1
        assert len(strips) == -(-(N - 1) // TRAIL_CHUNK)
        assert all(e.frame_id == "J2000" for e in strips)
    first = [p for e in entities if e.id == "orbit/estimate/0" for p in e.lines[0].points][0]
    np.testing.assert_allclose([first.x, first.y, first.z], states[0]["r_j2000_m"], rtol=1e-12)


def test_foxglove_layout_names_recorded_topics(run: dict[str, Any]) -> None:
    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    res = read_mcap(run["path"])
    topics = set(res.topics) | set(FOXGLOVE_TOPICS)
    text = json.dumps(layout)
    used = {t for t in topics if f'"{t}' in text or f"{t}." in text}
    assert {"/foxglove/location/estimate", "/foxglove/location/truth", "/foxglove/scene",
            "/estimate/error", "/estimate/residual"} <= used
    paths = _message_paths(layout)
    assert len(paths) >= 10
    for path in paths:  # topic.field[.@modifier]: the field is in the topic's JSON schema
        topic, field = path.split(".")[:2]
        assert field in res.schemas[topic]["properties"], path


def _message_paths(obj: Any) -> list[str]:
    out: list[str] = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == "value" and isinstance(v, str) and v.startswith("/"):
                out.append(v)
            else:
                out += _message_paths(v)
    elif isinstance(obj, list):
        for v in obj:
            out += _message_paths(v)
    return out

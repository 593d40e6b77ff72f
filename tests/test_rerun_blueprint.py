"""The Rerun blueprint as saved in a .rrd: every time-series x-axis covers the recording, named series,
mode colours and rejection markers, the 3D and ground-track entities; sub-satellite points."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from hil.io.geo import subsatellite_points
from hil.io.rerun_sink import MODE_CODES, TIME_SERIES_VIEWS, TIMELINE, RerunSink

T0 = 946728000.0  # 2000-01-01T12:00:00Z
N = 60
DT = 10.0
R_KM = 6878.0


def _state(k: int, mode: str | None) -> SimpleNamespace:
    ang = 2 * np.pi * k / 90.0
    r = np.array([np.cos(ang), np.sin(ang) * 0.6, np.sin(ang) * 0.8]) * R_KM * 1000.0
    rec = SimpleNamespace(t_unix_utc_s=T0 + k * DT, bstar_m2_kg=0.01 + 1e-4 * k,
                          bias_nT=np.array([1.0, 2.0, 3.0]), sigma_pos_m=1000.0 * (N - k),
                          r_j2000_m=r, acquisition=k < 20)
    if mode is not None:
        rec.mode = mode
    return rec


def _mode(k: int) -> str:
    return "acquiring" if k < 20 else "lost" if 40 <= k < 45 else "tracking"


def _write_run(path: Path, *, with_mode: bool) -> dict[str, Any]:
    sink = RerunSink(path, recording_id="blueprint-test", batch=17)
    rejected = {25, 41}
    for k in range(N):
        t = T0 + k * DT
        accepted = k not in rejected
        nu = np.array([0.5 * k, -0.2 * k, 0.1])
        result = SimpleNamespace(innovation=nu, accepted=accepted, nis=1.0 + k)
        sink.on_residual(SimpleNamespace(t_unix_utc_s=t, result=result))
        st = _state(k, _mode(k) if with_mode else None)
        sink.on_state(st)
        sink.on_truth(SimpleNamespace(t_unix_utc_s=t, r_j2000_m=st.r_j2000_m * 1.0001))
        err = SimpleNamespace(t_unix_utc_s=t, rss_km=100.0 / (k + 1), rsw_km=np.array([0.1, -0.2, 0.3]),
                              sigma3_rsw_km=np.array([1.0, 2.0, 3.0]), nees_pos=2.0, acquisition=k < 20)
        if with_mode:
            err.mode = _mode(k)
        sink.on_error(err)
    sink.close()
    return {"rejected": rejected}


def _read(path: Path) -> tuple[dict[str, list[Any]], dict[str, list[Any]], list[Any]]:
    """(temporal record batches by entity, static record batches by entity, blueprint record batches)."""
    import rerun as rr

    reader = rr.chunk.RrdReader(str(path))
    temporal: dict[str, list[Any]] = {}
    static: dict[str, list[Any]] = {}
    for ch in reader.stream():
        (static if ch.is_static else temporal).setdefault(ch.entity_path, []).append(ch.to_record_batch())
    assert reader.blueprints(), "the .rrd carries the default blueprint"
    bp = [(ch.entity_path, ch.to_record_batch()) for ch in reader.stream(store=reader.blueprints()[0])]
    return temporal, static, bp


def _union_values(arr: Any) -> list[tuple[str, int | None]]:
    """(kind, value) of each entry of a TimeRangeBoundary dense union array."""
    kinds = [arr.type.field(i).name for i in range(arr.type.num_fields)]
    out = []
    for code, off in zip(arr.type_codes.to_pylist(), arr.offsets.to_pylist(), strict=True):
        idx = arr.type.type_codes.index(code)
        child = arr.field(idx)
        out.append((kinds[idx], child[off].as_py() if kinds[idx] in ("Absolute", "CursorRelative") else None))
    return out


def _covers(start: tuple[str, int | None], end: tuple[str, int | None], t0_ns: int, t1_ns: int) -> bool:
    ok_start = start[0] == "Infinite" or (start[0] == "Absolute" and start[1] is not None
                                          and start[1] <= t0_ns)
    ok_end = end[0] == "Infinite" or (end[0] == "Absolute" and end[1] is not None and end[1] >= t1_ns)
    return ok_start and ok_end


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("rrd")
    info = _write_run(d / "run.rrd", with_mode=True)
    temporal, static, bp = _read(d / "run.rrd")
    return {"temporal": temporal, "static": static, "bp": bp, **info}


def _time_series_views(bp: list[tuple[str, Any]]) -> dict[str, dict[str, Any]]:
    views: dict[str, dict[str, Any]] = {}
    for path, rb in bp:
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            cls = rb.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
            name = rb.column("ViewBlueprint:display_name").to_pylist()[0][0]
            views.setdefault(path, {}).update(cls=cls, name=name)
    for path, rb in bp:
        base, _, prop = path.rpartition("/")
        if prop == "TimeAxis" and base in views:
            views[base]["axis"] = rb
    return {p: v for p, v in views.items() if v["cls"] == "TimeSeries"}


def test_every_time_series_x_axis_covers_the_recording(rrd: dict[str, Any]) -> None:
    times = [t for batches in rrd["temporal"].values() for rb in batches if TIMELINE in rb.schema.names
             for t in rb.column(TIMELINE).cast("int64").to_pylist()]
    t0_ns, t1_ns = min(times), max(times)
    assert t1_ns - t0_ns == int((N - 1) * DT * 1e9)
    views = _time_series_views(rrd["bp"])
    assert views
    for v in views.values():
        assert "axis" in v, f"{v['name']}: no x-axis (TimeAxis) in the blueprint: the viewer's default zoom"
        rb = v["axis"]
        rng = rb.column("TimeAxis:view_range").flatten()
        start, end = _union_values(rng.field("start"))[0], _union_values(rng.field("end"))[0]
        assert _covers(start, end, t0_ns, t1_ns), (v["name"], start, end)
        # linked to the global range the view would ignore its own range
        assert rb.column("TimeAxis:link").to_pylist()[0][0] == 1, v["name"]  # Independent
    assert len(views) == len(TIME_SERIES_VIEWS)


def test_the_coverage_check_rejects_a_cursor_window() -> None:
    import rerun as rr
    import rerun.blueprint as rrb

    ax = rrb.TimeAxis(view_range=rr.TimeRange(start=rrb.TimeRangeBoundary.cursor_relative(seconds=-50.0),
                                              end=rrb.TimeRangeBoundary.cursor_relative()))
    arr = ax.view_range.as_arrow_array()
    start, end = _union_values(arr.field("start"))[0], _union_values(arr.field("end"))[0]
    assert start == ("CursorRelative", -50_000_000_000)
    assert not _covers(start, end, 0, 10)
    ax = rrb.TimeAxis(view_range=rr.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=5.0),
                                              end=rrb.TimeRangeBoundary.infinite()))
    arr = ax.view_range.as_arrow_array()
    start, end = _union_values(arr.field("start"))[0], _union_values(arr.field("end"))[0]
    assert _covers(start, end, 5_000_000_000, 10**12) and not _covers(start, end, 4_000_000_000, 10**12)


def test_every_view_shows_data_and_every_series_is_named(rrd: dict[str, Any]) -> None:
    temporal, static = rrd["temporal"], rrd["static"]
    for origin, contents, name, _ in TIME_SERIES_VIEWS:
        paths = [c.replace("$origin", origin.rstrip("/")) for c in contents]
        hit = [e for e in temporal for p in paths
               if e == p.removesuffix("/**") or (p.endswith("/**") and e.startswith(p[:-3] + "/"))]
        assert hit, f"{name}: no data under {paths}"
    for entity, batches in temporal.items():
        if not any("Scalars:scalars" in rb.schema.names for rb in batches):
            continue
        names = [n for rb in static.get(entity, []) for col in rb.schema.names if col.endswith(":names")
                 for n in rb.column(col).to_pylist()[0]]
        assert names and all(n and not n.isdigit() for n in names), (entity, names)
    inno = sorted(n for e in static if e.startswith("/residual/innovation/") for rb in static[e]
                  for n in rb.column("SeriesLines:names").to_pylist()[0])
    assert inno == ["ν_x", "ν_y", "ν_z"]


def test_rss_is_coloured_by_mode_and_rejections_are_marked(rrd: dict[str, Any]) -> None:
    colors: list[int] = []
    for rb in rrd["temporal"]["/error/rss_km"]:
        colors += [c[0] for c in rb.column("SeriesLines:colors").to_pylist()]
    assert len(colors) == N
    by_mode: dict[str, set[int]] = {}
    for k, c in enumerate(colors):
        by_mode.setdefault(_mode(k), set()).add(c)
    assert all(len(v) == 1 for v in by_mode.values()) and len({next(iter(v)) for v in by_mode.values()}) == 3
    # no static colour on the line: it would override the temporal one
    assert not any("SeriesLines:colors" in rb.schema.names for rb in rrd["static"]["/error/rss_km"])
    marks = [t for rb in rrd["temporal"]["/markers/rejected"]
             for t in rb.column(TIMELINE).cast("int64").to_pylist()]
    assert sorted(marks) == [int((T0 + k * DT) * 1e9) for k in sorted(rrd["rejected"])]
    modes = [v[0] for rb in rrd["temporal"]["/state/mode"] for v in rb.column("Scalars:scalars").to_pylist()]
    assert modes == [float(MODE_CODES[_mode(k)]) for k in range(N)]


def test_mode_falls_back_to_the_acquisition_flag(tmp_path: Path) -> None:
    _write_run(tmp_path / "run.rrd", with_mode=False)
    temporal, _, _ = _read(tmp_path / "run.rrd")
    modes = [v[0] for rb in temporal["/state/mode"] for v in rb.column("Scalars:scalars").to_pylist()]
    assert modes == [float(MODE_CODES["acquiring" if k < 20 else "tracking"]) for k in range(N)]


def test_3d_and_ground_track_entities(rrd: dict[str, Any]) -> None:
    temporal, static = rrd["temporal"], rrd["static"]
    assert {"/orbit/earth", "/orbit/earth_grid"} <= set(static)
    for who in ("estimate", "truth"):
        for ent in (f"/orbit/{who}", f"/orbit/current/{who}", f"/ground/{who}", f"/map/{who}"):
            assert sum(rb.num_rows for rb in temporal[ent]) == N, ent
    ground = np.array([p[0] for rb in temporal["/ground/estimate"] for p in rb.column("Points2D:positions")
                       .to_pylist()])
    geo = np.array([p[0] for rb in temporal["/map/estimate"] for p in rb.column("GeoPoints:positions")
                    .to_pylist()])
    lat, lon, _ = subsatellite_points(T0 + np.arange(N) * DT, [_state(k, None).r_j2000_m for k in range(N)])
    np.testing.assert_allclose(ground[:, 0], lon, atol=1e-4)
    np.testing.assert_allclose(ground[:, 1], -lat, atol=1e-4)
    np.testing.assert_allclose(geo, np.stack([lat, lon], axis=1), atol=1e-9)


def test_subsatellite_points_agree_with_astropy() -> None:
    from astropy import units as u
    from astropy.coordinates import GCRS, ITRS, CartesianRepresentation, EarthLocation
    from astropy.time import Time
    from astropy.utils import iers

    iers.conf.auto_download = False
    t = 1577836800.0 + np.array([0.0, 3600.0, 86400.0 * 20])  # 2020
    rng = np.random.default_rng(4)
    r = rng.normal(size=(3, 3))
    r = r / np.linalg.norm(r, axis=1, keepdims=True) * 7.0e6
    lat, lon, h = subsatellite_points(t, r)
    tt = Time(t, format="unix")
    itrs = GCRS(CartesianRepresentation(r.T * u.m), obstime=tt).transform_to(ITRS(obstime=tt))
    loc = EarthLocation.from_geocentric(itrs.x, itrs.y, itrs.z)
    # UT1 − UTC is taken as 0 here (< 0.9 s: < 0.004° of longitude); J2000 vs GCRS: 23 mas
    np.testing.assert_allclose(lat, loc.lat.deg, atol=0.01)
    np.testing.assert_allclose(((lon - loc.lon.deg) + 180.0) % 360.0 - 180.0, 0.0, atol=0.01)
    np.testing.assert_allclose(h, loc.height.to_value(u.m), atol=100.0)

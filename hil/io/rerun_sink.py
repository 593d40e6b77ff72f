"""Rerun recording of a run (docs/guide/service.md): error tracks, residuals, B*, biases, both orbits in 3D,
ground track.

Everything is on one timeline, ``mission_time`` (the sample time tags, POSIX UTC), in a
:class:`rerun.RecordingStream` of its own (not the global one, so several coexist).  Entities::

    error/rss_km                               |r̂ − r|, km; the line is coloured by the filter's mode
    error/{radial,along,cross}/error_km        RSW components (truth's frame), km
    error/{radial,along,cross}/{plus,minus}3sigma_km   ±3σ from the covariance rotated into RSW
    error/nees_pos                             position NEES (χ²₃)
    markers/rejected                           a point at each gated-out update, at the last RSS (km)
    residual/innovation/{0..m-1}               ν = y − ŷ, nT (accepted updates), named ν_x, ν_y, ν_z
    residual/nis, residual/nis_rejected        NIS of accepted / gated-out updates
    state/bstar_m2_kg, state/bias_nT/{x,y,z}, state/sigma_pos_km
    state/mode                                 the filter's mode as a step: 0 tracking, 1 acquiring,
                                               2 re-acquiring, 3 lost
    smooth/rss_km, error/{axis}/smoothed_km, error/{axis}/smoothed_plus3sigma_km
                                               the RTS smoother's track (``hil estimate --smooth``)
    orbit/estimate, orbit/truth                J2000 positions, km (Points3D per sample: the orbits)
    orbit/current/{estimate,truth}             the same, shown at the time cursor only
    orbit/earth, orbit/earth_grid              static WGS-84 ellipsoid (solid mesh + wireframe), km
    ground/{estimate,truth}                    sub-satellite points (lon, −lat) deg, for the 2D view
    ground/current/{estimate,truth}            the same at the time cursor
    ground/grid                                static 30° lon/lat grid
    map/{estimate,truth}                       GeoPoints of the sub-satellite points (map view)

Speed: one ``log`` call costs ~40 µs here (measured, rerun 0.41), a dozen per sample would cost
more than the pipeline's own work; samples are therefore buffered per entity and sent with
``send_columns`` every ``batch`` samples and at :meth:`RerunSink.close` (a killed process loses at
most one batch; the MCAP is the crash-safe record).

Blueprint (:func:`make_blueprint`): a view's ``time_ranges`` chooses which data it *queries*, not
the zoom of its x-axis; every time-series view therefore also sets its x-axis
(``rerun.blueprint.TimeAxis``) to the whole timeline, so it opens on the whole arc instead of the
viewer's default of the last ~50 s.  The 3D and ground-track views query the whole timeline for
the orbit entities and the cursor time for the current positions.
"""

from __future__ import annotations

import uuid
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import TransportError
from hil.pipeline import ErrorRecord, ResidualRecord, Sink, StateRecord, TruthRecord

__all__ = ["RerunSink", "TIMELINE", "APP_ID", "make_blueprint", "ERROR_ENTITIES", "MODE_CODES",
           "TIME_SERIES_VIEWS", "state_mode"]

TIMELINE = "mission_time"
APP_ID = "magnav-hil"
_AXES = ("radial", "along", "cross")
_BIAS_AXES = ("x", "y", "z")
#: Entities holding the error tracks (tests look for these).
ERROR_ENTITIES: tuple[str, ...] = ("error/rss_km",) + tuple(
    f"error/{a}/{k}" for a in _AXES for k in ("error_km", "plus3sigma_km", "minus3sigma_km"))
#: ``state/mode`` values; the order is the plot's y-axis.
MODE_CODES: dict[str, int] = {"tracking": 0, "acquiring": 1, "reacquiring": 2, "lost": 3}
_MODE_COLORS: dict[str, tuple[int, int, int]] = {"tracking": (30, 30, 30), "acquiring": (255, 140, 0),
                                                 "reacquiring": (148, 103, 189), "lost": (214, 39, 40)}
#: y-axis of the R/A/C panels, km: the tracking phase inside its ±3σ (the acquisition transient, up to
#: hundreds of km, runs off the top; the RSS panel, auto-scaled, shows it).
RAC_RANGE_KM = (-5.0, 5.0)
#: (origin, contents, title, y-range or None for auto) of every time-series view of :func:`make_blueprint`.
TIME_SERIES_VIEWS: tuple[tuple[str, tuple[str, ...], str, tuple[float, float] | None], ...] = (
    ("/", ("/error/rss_km", "/smooth/rss_km", "/markers/rejected"),
     "RSS error (km); orange: acquiring, red: lost, × rejected", None),
    ("/error/radial", ("$origin/**",), "Radial error ±3σ (km)", RAC_RANGE_KM),
    ("/error/along", ("$origin/**",), "Along-track error ±3σ (km)", RAC_RANGE_KM),
    ("/error/cross", ("$origin/**",), "Cross-track error ±3σ (km)", RAC_RANGE_KM),
    ("/state/mode", ("$origin",), "Mode (0 tracking, 1 acquiring, 2 re-acquiring, 3 lost)", (-0.2, 3.2)),
    ("/residual/innovation", ("$origin/**",), "Innovation ν (nT)", None),
    ("/residual", ("/residual/nis", "/residual/nis_rejected"), "NIS (accepted, rejected)", None),
    ("/state/bstar_m2_kg", ("$origin",), "B* (m²/kg)", None),
    ("/state/bias_nT", ("$origin/**",), "Bias (nT)", None),
    ("/state/sigma_pos_km", ("$origin",), "σ position (km)", None),
)
_WGS84_A_KM = 6378.137
_WGS84_B_KM = 6356.752314245


def state_mode(rec: Any) -> str:
    """The filter's mode of a state (or error) record: its ``mode`` string when it carries one, else
    ``acquiring``/``tracking`` from its ``acquisition`` flag."""
    mode = getattr(rec, "mode", None)
    if isinstance(mode, str) and mode:
        return mode.replace("-", "")
    return "acquiring" if getattr(rec, "acquisition", False) else "tracking"


def make_blueprint() -> Any:
    """The default blueprint (module docstring): time series on the whole arc, the orbits in 3D with the
    Earth, and the ground track."""
    import rerun as rr
    import rerun.blueprint as rrb

    inf = rrb.TimeRangeBoundary.infinite()
    whole = rrb.VisibleTimeRange(TIMELINE, start=inf, end=inf)
    axis = rrb.TimeAxis(view_range=rr.TimeRange(start=inf, end=inf), link="Independent", zoom_lock=False)

    def ts(origin: str, contents: tuple[str, ...], name: str, y_range: tuple[float, float] | None) -> Any:
        axis_y = None if y_range is None else rrb.ScalarAxis(range=y_range, zoom_lock=False)
        return rrb.TimeSeriesView(origin=origin, contents=list(contents), name=name, time_ranges=[whole],
                                  axis_x=axis, axis_y=axis_y, plot_legend=rrb.PlotLegend(visible=True))

    views = [ts(*v) for v in TIME_SERIES_VIEWS]
    errors = rrb.Vertical(*views[:5], row_shares=[3, 3, 3, 3, 2])
    others = rrb.Vertical(*views[5:])

    def trails(prefix: str) -> Any:
        """The trajectories over the whole timeline; everything else (current positions) at the cursor."""
        return {f"/{prefix}/{who}": [whole] for who in ("estimate", "truth")}

    orbit = rrb.Spatial3DView(origin="/orbit", name="Orbit (J2000, km): truth green, estimate blue",
                              overrides=trails("orbit"))
    bounds = rrb.VisualBounds2D(x_range=[-185.0, 185.0], y_range=[-95.0, 95.0])
    ground = rrb.Spatial2DView(origin="/ground", name="Ground track (lon, lat °)", overrides=trails("ground"),
                               visual_bounds=bounds)
    world = rrb.MapView(origin="/map", name="Ground track (map)", overrides=trails("map"))
    right = rrb.Vertical(orbit, rrb.Tabs(ground, world, active_tab=0), row_shares=[3, 2])
    return rrb.Blueprint(rrb.Horizontal(errors, others, right, column_shares=[2, 2, 3]), collapse_panels=True)


class _Columns:
    """Buffered scalar/point columns per entity."""

    def __init__(self) -> None:
        self.t: dict[str, list[float]] = defaultdict(list)
        self.v: dict[str, list[Any]] = defaultdict(list)

    def add(self, entity: str, t: float, value: Any) -> None:
        self.t[entity].append(t)
        self.v[entity].append(value)

    def __len__(self) -> int:
        return sum(len(x) for x in self.t.values())

    def clear(self) -> None:
        self.t.clear()
        self.v.clear()


def _grid_strips() -> list[list[list[float]]]:
    """A 30° lon/lat grid in the ground-track view's coordinates (lon, −lat)."""
    lines = [[[float(lon), -90.0], [float(lon), 90.0]] for lon in range(-180, 181, 30)]
    lines += [[[-180.0, -float(lat)], [180.0, -float(lat)]] for lat in range(-90, 91, 30)]
    return lines


class RerunSink(Sink):
    """Stream the run to a ``.rrd`` file (and/or a viewer).

    Parameters
    ----------
    path: ``.rrd`` output (None: no file).
    blueprint: send :func:`make_blueprint` as the default blueprint.
    spawn: start a local viewer and stream to it too.
    connect_url: stream to a running viewer (``rerun+http://host:port/proxy``).
    recording_id: the recording's id (default: a random UUID, one per run).
    batch: samples buffered before a ``send_columns`` flush.
    points3d: log the orbits in 3D and the ground track.
    """

    def __init__(self, path: str | Path | None, *, blueprint: bool = True, spawn: bool = False,
                 connect_url: str | None = None, recording_id: str | None = None, app_id: str = APP_ID,
                 batch: int = 2000, points3d: bool = True) -> None:
        import rerun as rr

        self._rr = rr
        self.path = None if path is None else Path(path)
        self.recording_id = recording_id or str(uuid.uuid4())
        self.rec = rr.RecordingStream(app_id, recording_id=self.recording_id)
        bp = make_blueprint() if blueprint else None
        sinks: list[Any] = []
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise TransportError(f"cannot create the directory of {self.path}: {exc}") from None
            sinks.append(rr.FileSink(str(self.path)))
        if spawn:
            self.rec.spawn(connect=False)
        if spawn or connect_url is not None:
            sinks.append(rr.GrpcSink(connect_url) if connect_url is not None else rr.GrpcSink())
        if not sinks:
            raise TransportError("RerunSink: give a path, spawn=True or a connect_url")
        try:
            self.rec.set_sinks(*sinks, default_blueprint=bp)
        except Exception as exc:  # rerun raises its own error types for unwritable paths
            raise TransportError(f"cannot open the Rerun output: {exc}") from None
        self.batch = int(batch)
        self.points3d = bool(points3d)
        self._cols = _Columns()
        self._rss_colors: list[int] = []
        self._points: _Columns = _Columns()
        self._n_buffered = 0
        self.n_states = 0
        self.n_errors = 0
        self._m: int | None = None
        self._last_rss_km: float | None = None
        self._closed = False
        self._static_styles()

    # ------------------------------------------------------------- statics
    def _static_styles(self) -> None:
        rr = self._rr
        log = self.rec.log
        # no static colour: the line's colour is temporal (the mode), and static data would win over it
        log("error/rss_km", rr.SeriesLines(names=["RSS"]), static=True)
        log("markers/rejected", rr.SeriesPoints(colors=[[214, 39, 40]], names=["rejected update"],
                                                markers=["Cross"], marker_sizes=[4.0]), static=True)
        for a in _AXES:
            log(f"error/{a}/error_km", rr.SeriesLines(colors=[[31, 119, 180]], names=[f"{a} error"]),
                static=True)
            for k in ("plus3sigma_km", "minus3sigma_km"):
                log(f"error/{a}/{k}", rr.SeriesLines(colors=[[214, 39, 40]], widths=[1.0],
                                                     names=["+3σ" if k.startswith("plus") else "−3σ"]),
                    static=True)
        log("error/nees_pos", rr.SeriesLines(colors=[[127, 127, 127]], names=["NEES position"]), static=True)
        log("residual/nis", rr.SeriesPoints(colors=[[44, 160, 44]], names=["NIS accepted"],
                                            marker_sizes=[1.5]), static=True)
        log("residual/nis_rejected", rr.SeriesPoints(colors=[[214, 39, 40]], names=["NIS rejected"],
                                                     markers=["Cross"], marker_sizes=[3.0]), static=True)
        log("state/mode", rr.SeriesLines(colors=[[255, 140, 0]], names=["mode"]), static=True)
        log("state/bstar_m2_kg", rr.SeriesLines(colors=[[188, 189, 34]], names=["B*"]), static=True)
        log("state/sigma_pos_km", rr.SeriesLines(colors=[[44, 160, 44]], names=["σ position"]), static=True)
        for name, color in zip(_BIAS_AXES, ([31, 119, 180], [255, 127, 14], [44, 160, 44]), strict=True):
            log(f"state/bias_nT/{name}", rr.SeriesLines(colors=[color], names=[f"bias {name}"]), static=True)
        if self.points3d:
            half = [[_WGS84_A_KM, _WGS84_A_KM, _WGS84_B_KM]]
            log("orbit/earth", rr.Ellipsoids3D(half_sizes=half, colors=[[60, 100, 160, 110]],
                                               fill_mode=rr.components.FillMode.Solid), static=True)
            log("orbit/earth_grid", rr.Ellipsoids3D(half_sizes=[[h * 1.002 for h in half[0]]],
                                                    colors=[[200, 215, 235]], line_radii=[4.0],
                                                    fill_mode=rr.components.FillMode.MajorWireframe),
                static=True)
            log("orbit/estimate", rr.Points3D.from_fields(colors=[[31, 119, 180]],
                                                          radii=[rr.Radius.ui_points(1.5)]), static=True)
            log("orbit/truth", rr.Points3D.from_fields(colors=[[44, 160, 44]],
                                                       radii=[rr.Radius.ui_points(2.5)]), static=True)
            for who, color in (("estimate", [31, 119, 180]), ("truth", [44, 160, 44])):
                top = 2.0 if who == "estimate" else 1.0  # the estimate drawn over the truth
                log(f"orbit/current/{who}", rr.Points3D.from_fields(colors=[color], radii=[150.0]),
                    static=True)
                log(f"ground/{who}", rr.Points2D.from_fields(colors=[color], draw_order=top,
                                                            radii=[0.35 if who == "estimate" else 0.7]),
                    static=True)
                log(f"ground/current/{who}", rr.Points2D.from_fields(colors=[color], radii=[3.0],
                                                                    draw_order=top + 2.0), static=True)
                log(f"map/{who}", rr.GeoPoints.from_fields(colors=[color], radii=[rr.Radius.ui_points(2.0)]),
                    static=True)
            log("ground/grid", rr.LineStrips2D(_grid_strips(), colors=[[170, 170, 170]], radii=[0.15]),
                static=True)

    def _name_innovation(self, m: int) -> None:
        rr = self._rr
        names = [f"ν_{c}" for c in "xyz"] if m == 3 else ["ν |B|"] if m == 1 else [f"ν_{i}" for i in range(m)]
        colors = ([31, 119, 180], [255, 127, 14], [44, 160, 44])
        for i, name in enumerate(names):
            self.rec.log(f"residual/innovation/{i}", rr.SeriesLines(colors=[colors[i % 3]], names=[name]),
                         static=True)

    # --------------------------------------------------------------- hooks
    def on_residual(self, rec: ResidualRecord) -> None:
        r = rec.result
        t = rec.t_unix_utc_s
        nu = np.asarray(r.innovation, dtype=np.float64)
        if self._m is None and nu.size:
            self._m = int(nu.size)
            self._name_innovation(self._m)
        if r.accepted:
            for i, x in enumerate(nu.tolist()):
                self._cols.add(f"residual/innovation/{i}", t, x)
        else:
            self._cols.add("markers/rejected", t, 0.0 if self._last_rss_km is None else self._last_rss_km)
        nis = float(r.nis)
        if np.isfinite(nis):
            self._cols.add("residual/nis" if r.accepted else "residual/nis_rejected", t, nis)

    def on_state(self, rec: StateRecord) -> None:
        t = rec.t_unix_utc_s
        c = self._cols
        if rec.bstar_m2_kg is not None:
            c.add("state/bstar_m2_kg", t, rec.bstar_m2_kg)
        for name, b in zip(_BIAS_AXES, rec.bias_nT.tolist(), strict=False):
            c.add(f"state/bias_nT/{name}", t, b)
        c.add("state/sigma_pos_km", t, rec.sigma_pos_m / 1000.0)
        c.add("state/mode", t, float(MODE_CODES.get(state_mode(rec), 0)))
        if self.points3d:
            self._points.add("orbit/estimate", t, rec.r_j2000_m / 1000.0)
        self.n_states += 1
        self._n_buffered += 1
        if self._n_buffered >= self.batch:
            self.flush()

    def on_truth(self, rec: TruthRecord) -> None:
        if self.points3d:
            self._points.add("orbit/truth", rec.t_unix_utc_s, rec.r_j2000_m / 1000.0)

    def on_error(self, rec: ErrorRecord) -> None:
        t = rec.t_unix_utc_s
        c = self._cols
        c.add("error/rss_km", t, rec.rss_km)
        r, g, b = _MODE_COLORS.get(state_mode(rec), _MODE_COLORS["tracking"])
        self._rss_colors.append((r << 24) | (g << 16) | (b << 8) | 0xFF)
        self._last_rss_km = float(rec.rss_km)
        for i, a in enumerate(_AXES):
            c.add(f"error/{a}/error_km", t, float(rec.rsw_km[i]))
            s = float(rec.sigma3_rsw_km[i])
            c.add(f"error/{a}/plus3sigma_km", t, s)
            c.add(f"error/{a}/minus3sigma_km", t, -s)
        if np.isfinite(rec.nees_pos):
            c.add("error/nees_pos", t, rec.nees_pos)
        self.n_errors += 1

    def log_smoothed(self, t_unix_utc_s: Any, rss_km: Any, rsw_km: Any | None = None,
                     sigma3_rsw_km: Any | None = None) -> None:
        """The smoother's track, sent at once: ``smooth/rss_km`` (in the RSS panel) and, with a truth,
        ``smooth/{radial,along,cross}/error_km`` (in the R/A/C panels), ``smooth/.../plus3sigma_km``."""
        rr = self._rr
        idx = [rr.TimeColumn(TIMELINE, timestamp=np.asarray(t_unix_utc_s, dtype=np.float64))]
        send = self.rec.send_columns
        self.rec.log("smooth/rss_km", rr.SeriesLines(colors=[[148, 103, 189]], names=["RSS smoothed"]),
                     static=True)
        send("smooth/rss_km", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(rss_km)))
        if rsw_km is None:
            return
        rsw = np.asarray(rsw_km, dtype=np.float64).reshape(-1, 3)
        sig = None if sigma3_rsw_km is None else np.asarray(sigma3_rsw_km, dtype=np.float64).reshape(-1, 3)
        for i, a in enumerate(_AXES):
            self.rec.log(f"error/{a}/smoothed_km", rr.SeriesLines(colors=[[148, 103, 189]],
                                                                  names=[f"{a} smoothed"]), static=True)
            send(f"error/{a}/smoothed_km", indexes=idx, columns=rr.Scalars.columns(scalars=rsw[:, i]))
            if sig is not None:
                self.rec.log(f"error/{a}/smoothed_plus3sigma_km",
                             rr.SeriesLines(colors=[[197, 176, 213]], widths=[1.0], names=["+3σ smoothed"]),
                             static=True)
                send(f"error/{a}/smoothed_plus3sigma_km", indexes=idx,
                     columns=rr.Scalars.columns(scalars=sig[:, i]))

    # --------------------------------------------------------------- output
    def _send_positions(self, who: str, ts: list[float], pos_km: Any) -> None:
        rr = self._rr
        idx = [rr.TimeColumn(TIMELINE, timestamp=np.asarray(ts))]
        send = self.rec.send_columns
        send(f"orbit/{who}", indexes=idx, columns=rr.Points3D.columns(positions=pos_km))
        send(f"orbit/current/{who}", indexes=idx, columns=rr.Points3D.columns(positions=pos_km))
        from hil.io.geo import subsatellite_points

        lat, lon, _ = subsatellite_points(ts, np.asarray(pos_km, dtype=np.float64) * 1000.0)
        flat = np.stack([lon, -lat], axis=1).astype(np.float32)
        send(f"ground/{who}", indexes=idx, columns=rr.Points2D.columns(positions=flat))
        send(f"ground/current/{who}", indexes=idx, columns=rr.Points2D.columns(positions=flat))
        send(f"map/{who}", indexes=idx, columns=rr.GeoPoints.columns(positions=np.stack([lat, lon], axis=1)))

    def flush(self) -> None:
        """Send the buffered columns (``send_columns``, one call per entity)."""
        rr = self._rr
        try:
            for entity, ts in self._cols.t.items():
                idx = [rr.TimeColumn(TIMELINE, timestamp=np.asarray(ts))]
                values = np.asarray(self._cols.v[entity])
                if entity == "error/rss_km":
                    rgba = np.asarray(self._rss_colors, dtype=np.uint32)
                    cols: Any = [*rr.Scalars.columns(scalars=values), *rr.SeriesLines.columns(colors=rgba)]
                else:
                    cols = rr.Scalars.columns(scalars=values)
                self.rec.send_columns(entity, indexes=idx, columns=cols)
            for entity, ts in self._points.t.items():
                pos = np.asarray(self._points.v[entity], dtype=np.float32).reshape(-1, 3)
                self._send_positions(entity.split("/", 1)[1], ts, pos)
        except Exception as exc:  # a broken viewer connection or a full disk
            raise TransportError(f"Rerun send failed: {exc}") from None
        finally:
            self._cols.clear()
            self._rss_colors.clear()
            self._points.clear()
            self._n_buffered = 0

    def close(self) -> None:
        """Send what is buffered, flush and close the stream (the .rrd gets its footer).  Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
        finally:
            self.rec.flush()
            self.rec.disconnect()

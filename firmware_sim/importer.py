"""``firmware-sim import``: a CSV of real (or other) magnetometer data → a recording directory.

The recording has the same layout as ``firmware-sim generate`` (:mod:`firmware_sim.generate`):
``frames.log`` (the samples as CAN frames), ``truth.csv`` (the given positions, velocities given or
differentiated), a generated ``scenario.toml`` (orbit elements from the first state) and
``manifest.json``.  Use it for e.g. MAGSAT or Swarm data you have; none is bundled.

CSV format
----------
UTF-8 text, comma-separated, one header line naming the columns (any order; extra columns are an
error so that a typo is not silently ignored), one row per sample, times strictly increasing.
Lines starting with ``#`` and blank lines are skipped::

    =================================  =========================================================
    columns                            meaning
    =================================  =========================================================
    ``time_utc``                       **required**; ISO-8601 UTC, e.g. ``1980-02-02T00:00:12.000Z``
    **position** — exactly one group:
    ``x_m, y_m, z_m``                  J2000 (EME2000) position, m
    ``x_itrf_m, y_itrf_m, z_itrf_m``   ITRF position, m (turned into J2000 with the IERS EOP)
    ``lat_deg, lon_deg, radius_m``     geocentric latitude, longitude (deg) and radius (m), ITRF
                                       (Swarm MAG L1b: ``Latitude, Longitude, Radius``)
    **velocity** — optional:
    ``vx_m_s, vy_m_s, vz_m_s``         J2000 velocity, m/s; absent → derivative of a quintic
                                       interpolating spline of the J2000 positions (smooth; error
                                       ≈ 1 mm/s at 12 s sampling, ≈ 0.1 m/s at 60 s)
    **field** — exactly one group:
    ``bx_body_nT, by_body_nT,          measured field in the body frame, nT (needs the quaternion)
    bz_body_nT``
    ``bx_j2000_nT, by_j2000_nT,        measured field in J2000 axes, nT
    bz_j2000_nT``
    ``b_n_nT, b_e_nT, b_c_nT``         measured field in geocentric North–East–Centre axes at the
                                       position, nT (Swarm ``B_NEC``)
    **attitude** — optional except with body-frame fields:
    ``q0, q1, q2, q3``                 ``q_body_from_j2000``, scalar first, the bus convention
                                       (``v_body = quat_to_matrix(q) · v_J2000``, hil.physics.attitude)
    ``status``                         optional integer Status bits (hil.can.codec.Status)
    =================================  =========================================================

With a J2000 or NEC field and a quaternion, the body-frame field sent is ``A(q) · b_J2000``; without
a quaternion the attitude is *inertial*: ``q = (1, 0, 0, 0)`` and the body frame is J2000.
Example (MAGSAT-like, J2000 field, no attitude)::

    time_utc,x_m,y_m,z_m,bx_j2000_nT,by_j2000_nT,bz_j2000_nT
    1980-11-05T00:00:00.000Z,6729017.1,0.0,0.0,-1234.5,20345.0,-30123.4
    1980-11-05T00:00:12.000Z,...

The generated scenario: ``name`` from ``--name`` or the file name, ``epoch`` = first time,
``duration_h`` = the span, ``sample_interval_s`` = the median spacing, ``[orbit]`` = osculating
elements of the first J2000 state with EGM96's GM (semi-major axis, e, i, Ω, ω, ν), ``[filter]``
with ``field_model = "IGRF14"`` (the definitive model for past epochs) and ``eop = "iers"``.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import make_interp_spline

from firmware_sim.generate import GenerateResult, sha256_file, write_recording
from firmware_sim.sensor import to_mag_samples
from firmware_sim.truth import truth_timescale
from hil.errors import ConfigError, DataError
from hil.physics.attitude import quat_to_matrix
from hil.physics.frames import itrf_to_j2000_matrix
from hil.physics.gravity import load_gravity_field
from hil.physics.orbits import cartesian_to_kepler
from hil.scenario import EARTH_RADIUS_KM, parse_scenario

__all__ = ["ImportedData", "read_import_csv", "import_csv", "POSITION_GROUPS", "FIELD_GROUPS"]

FloatArray = NDArray[np.float64]

POSITION_GROUPS: dict[str, tuple[str, str, str]] = {
    "j2000": ("x_m", "y_m", "z_m"),
    "itrf": ("x_itrf_m", "y_itrf_m", "z_itrf_m"),
    "geocentric": ("lat_deg", "lon_deg", "radius_m"),
}
VELOCITY_COLUMNS = ("vx_m_s", "vy_m_s", "vz_m_s")
FIELD_GROUPS: dict[str, tuple[str, str, str]] = {
    "body": ("bx_body_nT", "by_body_nT", "bz_body_nT"),
    "j2000": ("bx_j2000_nT", "by_j2000_nT", "bz_j2000_nT"),
    "nec": ("b_n_nT", "b_e_nT", "b_c_nT"),
}
QUAT_COLUMNS = ("q0", "q1", "q2", "q3")
_KNOWN = ({"time_utc", "status"} | set(VELOCITY_COLUMNS) | set(QUAT_COLUMNS)
          | {c for g in POSITION_GROUPS.values() for c in g} | {c for g in FIELD_GROUPS.values() for c in g})
_NAME_BAD = re.compile(r"[^A-Za-z0-9_.\-]")


@dataclass(frozen=True)
class ImportedData:
    """A CSV after conversion: N samples.

    Attributes:
        time_utc: (N,) ISO strings as written to truth.csv (milliseconds, Z).
        t_unix_utc_s: (N,) POSIX time tags, s.
        r_j2000_m, v_j2000_m_s: (N, 3) J2000 state.
        b_body_nT: (N, 3) body-frame field.
        q_body_from_j2000: (N, 4) bus quaternions.
        status: (N,) Status bits.
        position_group, field_group: which column groups were used; velocity_derived: True when the
            velocity came from the spline; inertial_attitude: True without quaternion columns.
    """

    time_utc: list[str]
    t_unix_utc_s: FloatArray
    r_j2000_m: FloatArray
    v_j2000_m_s: FloatArray
    b_body_nT: FloatArray
    q_body_from_j2000: FloatArray
    status: NDArray[np.int64]
    position_group: str
    field_group: str
    velocity_derived: bool
    inertial_attitude: bool


def _one_group(cols: set[str], groups: dict[str, tuple[str, str, str]], what: str, src: str) -> str:
    found = [k for k, g in groups.items() if any(c in cols for c in g)]
    if len(found) != 1:
        allowed = "; ".join(", ".join(g) for g in groups.values())
        raise ConfigError(f"{src}: need exactly one {what} column group ({allowed}); found "
                          f"{found or 'none'}", key=what)
    missing = [c for c in groups[found[0]] if c not in cols]
    if missing:
        raise ConfigError(f"{src}: {what} columns incomplete, missing {', '.join(missing)}", key=missing[0])
    return found[0]


def _nec_to_itrf(r_itrf_m: FloatArray, b_nec_nT: FloatArray) -> FloatArray:
    """Geocentric North–East–Centre components at ITRF positions → ITRF axes, (N, 3)."""
    x, y, z = r_itrf_m[:, 0], r_itrf_m[:, 1], r_itrf_m[:, 2]
    th = np.arctan2(np.hypot(x, y), z)
    ph = np.arctan2(y, x)
    st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
    e_n = -np.stack([ct * cp, ct * sp, -st], axis=1)  # −e_θ
    e_e = np.stack([-sp, cp, np.zeros_like(sp)], axis=1)
    e_c = -np.stack([st * cp, st * sp, ct], axis=1)  # −e_r
    return np.asarray(b_nec_nT[:, :1] * e_n + b_nec_nT[:, 1:2] * e_e + b_nec_nT[:, 2:3] * e_c)


def _read_rows(p: Path) -> tuple[list[str], list[list[str]]]:
    """The header and the data rows of the CSV (comments and blank lines dropped)."""
    src = str(p)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{src}: cannot read CSV ({exc})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) < 3:
        raise DataError(f"{src}: need a header and at least two rows")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    rows = list(reader)
    return header, rows


def _layout(header: list[str], src: str) -> tuple[str, str, bool, bool]:
    """Check the columns; returns the position group, the field group, and whether velocity and
    quaternion columns are given."""
    unknown = [h for h in header if h not in _KNOWN]
    if unknown:
        raise ConfigError(f"{src}: unknown column {unknown[0]!r}; allowed: {', '.join(sorted(_KNOWN))}",
                          key=unknown[0])
    if len(set(header)) != len(header):
        raise ConfigError(f"{src}: a column is named twice")
    cols = set(header)
    if "time_utc" not in cols:
        raise ConfigError(f"{src}: missing column time_utc", key="time_utc")
    pos_group = _one_group(cols, POSITION_GROUPS, "position", src)
    field_group = _one_group(cols, FIELD_GROUPS, "field", src)
    has_v = any(c in cols for c in VELOCITY_COLUMNS)
    has_q = any(c in cols for c in QUAT_COLUMNS)
    for group, present in ((VELOCITY_COLUMNS, has_v), (QUAT_COLUMNS, has_q)):
        if present and not all(c in cols for c in group):
            raise ConfigError(f"{src}: give all of {', '.join(group)} or none", key=group[0])
    if has_v and pos_group != "j2000":
        raise ConfigError(f"{src}: velocity columns are J2000 and need J2000 positions (x_m, y_m, z_m)",
                          key="vx_m_s")
    if field_group == "body" and not has_q:
        raise ConfigError(f"{src}: a body-frame field needs the quaternion columns q0, q1, q2, q3", key="q0")
    return pos_group, field_group, has_v, has_q


def _positions_j2000(pos: FloatArray, pos_group: str, times: Any) -> tuple[FloatArray, Any, Any]:
    """J2000 positions [m] from the CSV's position group; also the ITRF positions and the
    ITRF→J2000 matrices when they were computed on the way (else None)."""
    if pos_group == "j2000":
        return pos, None, None
    if pos_group == "itrf":
        r_itrf = pos
    else:
        lat, lon, rad = np.radians(pos[:, 0]), np.radians(pos[:, 1]), pos[:, 2]
        r_itrf = np.stack([rad * np.cos(lat) * np.cos(lon), rad * np.cos(lat) * np.sin(lon),
                           rad * np.sin(lat)], axis=1)
    to_j2000 = itrf_to_j2000_matrix(times)
    return np.einsum("kij,kj->ki", to_j2000, r_itrf), r_itrf, to_j2000


def _field_body(b: FloatArray, field_group: str, q: FloatArray, has_q: bool, times: Any,
                r_j2000: FloatArray, r_itrf: Any, to_j2000: Any) -> FloatArray:
    """The measured field in the body frame [nT] (J2000 when no attitude is given)."""
    if field_group == "body":
        return b
    if field_group == "nec":
        if r_itrf is None:
            r_itrf = np.einsum("kji,kj->ki", itrf_to_j2000_matrix(times), r_j2000)
        if to_j2000 is None:
            to_j2000 = itrf_to_j2000_matrix(times)
        b = np.einsum("kij,kj->ki", to_j2000, _nec_to_itrf(r_itrf, b))
    return np.einsum("kij,kj->ki", quat_to_matrix(q), b) if has_q else b


def _unit_quaternions(q: FloatArray, src: str) -> FloatArray:
    qn = np.linalg.norm(q, axis=1)
    if np.any(np.abs(qn - 1.0) > 1e-3):
        worst = qn[np.argmax(np.abs(qn - 1.0))]
        raise DataError(f"{src}: quaternions must have unit norm (found |q| = {worst:.6f})")
    return q / qn[:, None]


def read_import_csv(path: str | Path) -> ImportedData:
    """Read and convert an import CSV (module docstring).

    Raises ConfigError for the columns (layout), DataError for the values.
    """
    p = Path(path)
    src = str(p)
    header, rows = _read_rows(p)
    pos_group, field_group, has_v, has_q = _layout(header, src)
    idx = {h: i for i, h in enumerate(header)}
    for k, row in enumerate(rows):
        if len(row) != len(header):
            raise DataError(f"{src}: data row {k + 1} has {len(row)} fields, the header {len(header)}")

    def column(names: tuple[str, ...]) -> FloatArray:
        try:
            out = np.array([[float(row[idx[c]]) for c in names] for row in rows], dtype=np.float64)
        except ValueError as exc:
            raise DataError(f"{src}: non-numeric value in {', '.join(names)} ({exc})") from None
        if not np.all(np.isfinite(out)):
            raise DataError(f"{src}: NaN or infinite value in {', '.join(names)}")
        return out

    ts = truth_timescale()
    try:
        times = ts.from_iso([row[idx["time_utc"]].strip() for row in rows])
    except ValueError as exc:
        raise DataError(f"{src}: {exc}") from None
    t_unix = np.asarray(times.unix_utc, dtype=np.float64)
    t_rel = np.asarray(times.seconds_since(times[0]), dtype=np.float64)
    if np.any(np.diff(t_rel) <= 0.0):
        raise DataError(f"{src}: times must be strictly increasing")
    r_j2000, r_itrf, to_j2000 = _positions_j2000(column(POSITION_GROUPS[pos_group]), pos_group, times)
    if has_v:
        v_j2000 = column(VELOCITY_COLUMNS)
    else:
        k = min(5, len(rows) - 1)
        v_j2000 = np.asarray(make_interp_spline(t_rel, r_j2000, k=k).derivative()(t_rel))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(rows), 1))
    if has_q:
        q = _unit_quaternions(column(QUAT_COLUMNS), src)
    b_body = _field_body(column(FIELD_GROUPS[field_group]), field_group, q, has_q, times, r_j2000, r_itrf,
                         to_j2000)
    status = np.zeros(len(rows), dtype=np.int64)
    if "status" in idx:
        try:
            status = np.array([int(row[idx["status"]]) for row in rows], dtype=np.int64)
        except ValueError as exc:
            raise DataError(f"{src}: status must be an integer ({exc})") from None
    iso = [str(s) for s in np.asarray(times.iso_utc(3)).reshape(-1)]
    return ImportedData(iso, t_unix, np.ascontiguousarray(r_j2000), np.ascontiguousarray(v_j2000),
                        np.ascontiguousarray(b_body), np.ascontiguousarray(q), status, pos_group, field_group,
                        not has_v, not has_q)


def _scenario_text(data: ImportedData, name: str, gm_m3_s2: float, src_name: str) -> str:
    t = data.t_unix_utc_s
    duration_h = (t[-1] - t[0]) / 3600.0
    dt = float(np.median(np.diff(t)))
    el = cartesian_to_kepler(data.r_j2000_m[0], data.v_j2000_m_s[0], gm_m3_s2)
    a_km = el["a_m"] / 1000.0
    perigee_km = a_km * (1.0 - el["e"]) - EARTH_RADIUS_KM
    if not el["e"] < 1.0 or perigee_km < 100.0:
        raise DataError(f"the first state is not a closed orbit above 100 km (a = {a_km:.1f} km, "
                        f"e = {el['e']:.4f}); check the position/velocity units (m, m/s) and frame")
    d: dict[str, Any] = {
        "name": name, "epoch": data.time_utc[0], "duration_h": duration_h, "sample_interval_s": dt,
        "orbit": {"semi_major_axis_km": a_km, "eccentricity": el["e"],
                  "inclination_deg": math.degrees(el["i_rad"]), "raan_deg": math.degrees(el["raan_rad"]),
                  "arg_perigee_deg": math.degrees(el["argp_rad"]),
                  "true_anomaly_deg": math.degrees(el["nu_rad"])},
        "truth": {"field_model": "IGRF14"},
        "sensor": {"attitude": "inertial" if data.inertial_attitude else "nadir"},
        "filter": {"field_model": "IGRF14", "eop": "iers"},
    }
    scen = parse_scenario(d, source=f"scenario generated from {src_name}")
    head = [f"# Generated by firmware-sim import from {src_name}.",
            "# [orbit]: osculating elements of the first J2000 state (EGM96 GM); [truth] and [sensor]",
            "# are not used (the data are measured); [filter]: IGRF14 (definitive for past epochs),",
            "# IERS EOP."]
    return "\n".join(head) + "\n" + scen.to_toml()


def import_csv(csv_path: str | Path, out_dir: str | Path, *, name: str | None = None,
               quiet: bool = True) -> GenerateResult:
    """Turn an import CSV into a recording directory (module docstring)."""
    import sys
    import time as _time

    t0 = _time.perf_counter()
    p = Path(csv_path)
    data = read_import_csv(p)
    if name is None:
        name = _NAME_BAD.sub("-", p.stem).lstrip("-_.")[:64] or "imported"
    gm = load_gravity_field("EGM96").gm_m3_s2
    text = _scenario_text(data, name, gm, p.name)
    from firmware_sim.sensor import SensorReadings

    readings = SensorReadings(data.b_body_nT, data.q_body_from_j2000, data.status, data.b_body_nT,
                              quat_to_matrix(data.q_body_from_j2000))
    samples = to_mag_samples(data.t_unix_utc_s, readings)
    manifest: dict[str, Any] = {
        "source": "imported",
        "scenario_name": name,
        "epoch_utc": data.time_utc[0],
        "duration_h": (data.t_unix_utc_s[-1] - data.t_unix_utc_s[0]) / 3600.0,
        "sample_interval_s": float(np.median(np.diff(data.t_unix_utc_s))),
        "first_sample_utc": data.time_utc[0],
        "last_sample_utc": data.time_utc[-1],
        "import": {"csv": p.name, "csv_sha256": sha256_file(p), "position_columns": data.position_group,
                   "field_columns": data.field_group, "velocity": "quintic spline derivative"
                   if data.velocity_derived else "given",
                   "attitude": "inertial (identity quaternion)" if data.inertial_attitude else "given",
                   "eop": "IERS (astropy-iers-data) for ITRF/NEC conversions"},
        "truth_models": {"note": "measured data: truth.csv holds the given positions, not a model"},
        "quaternion_convention": "q_body_from_j2000, scalar first; "
                                 "v_body = codec.dcm_body_from_j2000(q) v_J2000",
    }
    man, n_frames = write_recording(out_dir, text.encode("utf-8"), samples, data.time_utc, data.r_j2000_m,
                                    data.v_j2000_m_s, manifest)
    total = _time.perf_counter() - t0
    if not quiet:
        sys.stderr.write(f"imported {p} -> {out_dir}: {len(samples)} samples, {n_frames} frames "
                         f"in {total:.1f} s\n")
    return GenerateResult(Path(out_dir), len(samples), n_frames, man, 0.0, total)

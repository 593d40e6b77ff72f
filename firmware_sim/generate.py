"""``firmware-sim generate``: scenario → truth orbit → field → sensor → CAN frames, as a recording.

A recording directory holds four files::

    frames.log      CAN frames, can-utils ``candump -L`` format (hil.can.candump.write_log),
                    five frames per sample (hil.can.codec), timestamps = mission time (POSIX UTC)
    truth.csv       header ``time_utc,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s``; one row per sample;
                    ISO-8601 UTC with milliseconds and ``Z``; J2000 position (m, 4 decimals) and
                    velocity (m/s, 7 decimals) (hil.truth_csv, the format's one writer and reader)
    scenario.toml   a byte copy of the input scenario
    manifest.json   tool version, scenario name, epoch, sample interval, counts, sha256 of the three
                    other files and of magnav.dbc, the truth models, the field pieces, the sensor,
                    the fault ledger when faults were injected

Everything is deterministic: the same scenario (and fault spec) gives byte-identical files; the
random numbers come from ``sensor.seed`` (firmware_sim.fields.STREAMS) and the fault spec's seed.
The manifest carries no wall-clock time for that reason (timings go to stderr).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time as _time
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from firmware_sim.faults import FaultInjector, FaultSpec
from firmware_sim.fields import TruthField
from firmware_sim.sensor import simulate_sensor, to_mag_samples
from firmware_sim.truth import TRUTH_ATOL_M, propagate_truth, propagate_truth_cached
from hil.can.candump import DEFAULT_CHANNEL, write_log
from hil.can.codec import (
    DBC_PATH,
    FRAMES_PER_SAMPLE,
    MagSample,
    SampleAssembler,
    TimedFrame,
    encode_stream,
)
from hil.errors import DataError
from hil.scenario import Scenario, parse_scenario
from hil.truth_csv import write_truth_csv

__all__ = [
    "GenerateResult",
    "generate",
    "write_recording",
    "frames_with_faults",
    "sha256_file",
    "tool_version",
    "MANIFEST_FORMAT",
]

FloatArray = NDArray[np.float64]

#: ``format`` value of manifest.json (bumped when the layout changes).
MANIFEST_FORMAT = "magnav-hil-recording/1"


def tool_version() -> str:
    """The installed magnav-hil version (``importlib.metadata``), or ``"unknown"``."""
    try:
        return metadata.version("magnav-hil")
    except metadata.PackageNotFoundError:  # pragma: no cover - the package is installed editable
        return "unknown"


def _package_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "unknown"


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class GenerateResult:
    """What :func:`generate` wrote: the directory, counts, the manifest and timings (s)."""

    out_dir: Path
    n_samples: int
    n_frames: int
    manifest: dict[str, Any]
    truth_wall_time_s: float
    total_wall_time_s: float


def write_recording(out_dir: str | Path, scenario_bytes: bytes, samples: Sequence[MagSample],
                    time_utc_iso: Sequence[str], r_j2000_m: ArrayLike, v_j2000_m_s: ArrayLike,
                    manifest: dict[str, Any], faults: FaultSpec | None = None,
                    channel: str = DEFAULT_CHANNEL) -> tuple[dict[str, Any], int]:
    """Write the four files of a recording; returns ``(manifest as written, number of frames)``.

    ``manifest`` holds the caller's entries (models, sensor, ...); this adds the counts, the file
    hashes, the DBC hash and, when ``faults`` is not empty, the fault spec and its ledger.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames: list[TimedFrame]
    ledger: list[dict[str, Any]] | None = None
    if faults is not None and not faults.is_empty:
        inj = FaultInjector(faults)
        frames = inj.inject(samples)
        ledger = [dataclasses.asdict(e) for e in inj.ledger]
        counts = dict(sorted(inj.counts().items()))
    else:
        frames = encode_stream(samples)
    n_frames = write_log(out / "frames.log", frames, channel)
    write_truth_csv(out / "truth.csv", time_utc_iso, r_j2000_m, v_j2000_m_s)
    (out / "scenario.toml").write_bytes(scenario_bytes)
    man: dict[str, Any] = {"format": MANIFEST_FORMAT, "tool": "firmware-sim", "tool_version": tool_version()}
    man.update(manifest)
    man["counts"] = {"samples": len(samples), "frames": n_frames, "frames_per_sample": FRAMES_PER_SAMPLE}
    man["channel"] = channel
    man["files"] = {name: {"sha256": sha256_file(out / name), "bytes": (out / name).stat().st_size}
                    for name in ("frames.log", "truth.csv", "scenario.toml")}
    man["dbc"] = {"file": DBC_PATH.name, "sha256": sha256_file(DBC_PATH)}
    if ledger is not None and faults is not None:
        man["faults"] = {"spec": str(faults), "counts": counts, "ledger": ledger}
    with open(out / "manifest.json", "w", encoding="utf-8", newline="\n") as fh:
        fh.write(json.dumps(man, indent=2, ensure_ascii=False) + "\n")
    return man, n_frames


def frames_with_faults(frames: Sequence[TimedFrame],
                       spec: FaultSpec) -> tuple[list[TimedFrame], dict[str, int]]:
    """Inject ``spec`` into an existing (clean) frame sequence, e.g. a frames.log to be replayed.

    Frame-level faults act on the frames as they are.  When the spec has sample-level faults the
    frames are first decoded into samples (:class:`~hil.can.codec.SampleAssembler`; a log that
    does not decode cleanly is a :class:`~hil.errors.DataError`), then re-encoded with the faults,
    which gives the same frames as ``generate --faults`` would have.  Returns the frames and the
    injection counts per kind.
    """
    inj = FaultInjector(spec)
    sample_level = bool(spec.nan or spec.sat or spec.bias_steps or spec.jumps or spec.freezes)
    if not sample_level:
        out = inj.apply_frames(frames)
        return out, dict(inj.counts())
    asm = SampleAssembler(timeout_s=None)
    samples: list[MagSample] = []
    for f in frames:
        for ev in asm.push(f.arbitration_id, f.data, timestamp=f.t_s):
            if not isinstance(ev, MagSample):
                raise DataError(f"sample-level faults need a clean log; frame at t={f.t_s:.6f}: {ev.reason} "
                                f"({ev.detail})")
            samples.append(ev)
    for ev in asm.close():
        raise DataError(f"sample-level faults need a clean log: {ev.detail}")  # type: ignore[union-attr]
    out = inj.inject(samples)
    return out, dict(inj.counts())


def _note(quiet: bool, stream: TextIO | None, text: str) -> None:
    if not quiet:
        s = stream if stream is not None else sys.stderr
        s.write(text + "\n")
        s.flush()


def _truth_models_entry(scenario: Scenario, arc_model: Any, n_rhs: int) -> dict[str, Any]:
    tr, sc = scenario.truth, scenario.spacecraft
    grav = arc_model.gravity
    return {
        "gravity": f"{tr.gravity_model} {tr.gravity_degree}x{tr.gravity_degree}",
        "gm_m3_s2": grav.gm_m3_s2,
        "atmosphere": ("NRLMSIS 2.1 (pymsis " + _package_version("pymsis") + "), observed F10.7/Ap from "
                       "hil/data/atmosphere/SW-All_1957-2016_from_GMAT.csv") if tr.atmosphere == "NRLMSIS"
        else "none",
        "bstar_m2_kg": sc.bstar_m2_kg,
        "ephemeris": "JPL DE421 (jplephem + de421), Sun and Moon" if tr.third_body == "DE421" else "none",
        "srp": (f"conical Earth shadow, cr={sc.cr:g}, A/m={sc.area_to_mass_m2_kg:g} m2/kg"
                if tr.srp == "shadow" else "none"),
        "eop": f"IERS EOP 20 C04 + Bulletin A (astropy-iers-data {_package_version('astropy-iers-data')})",
        "frames": "J2000 (FK5, IAU-1976/1980) -> ITRF by erfa pnm80, gst94, pom00",
        "integrator": f"DOP853 (scipy), rtol={tr.rtol:g}, atol={TRUTH_ATOL_M:g} m",
        "rhs_evaluations": n_rhs,
    }


def generate(scenario_path: str | Path, out_dir: str | Path, *, faults: str | FaultSpec | None = None,
             quiet: bool = False, stream: TextIO | None = None,
             truth_cache: str | Path | None = None) -> GenerateResult:
    """Make a recording from a scenario file (module docstring).

    Args:
        scenario_path: the scenario TOML (copied byte for byte).
        out_dir: the recording directory (created; existing files are overwritten).
        faults: a fault spec (:meth:`firmware_sim.faults.FaultSpec.parse` string) or None.
        quiet: no progress on ``stream`` (stderr).
        truth_cache: a directory of propagated truth orbits shared by the recordings of one campaign
            (:func:`firmware_sim.truth.propagate_truth_cached`): recordings that differ only in the
            sensor integrate their orbit once.  The same recording either way.

    Raises:
        hil.errors.ConfigError: a bad scenario or fault spec.
    """
    t_start = _time.perf_counter()
    p = Path(scenario_path)
    from hil.errors import ConfigError

    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read scenario file ({exc.strerror or exc})") from None
    scenario = parse_scenario(raw, source=str(p))
    spec = faults if isinstance(faults, FaultSpec) or faults is None else FaultSpec.parse(faults)
    _note(quiet, stream,
          f"generate {scenario.name}: {scenario.duration_h:g} h at {scenario.sample_interval_s:g} s")
    if truth_cache is None:
        arc, cached = propagate_truth(scenario, quiet=quiet, stream=stream), False
    else:
        arc, cached = propagate_truth_cached(scenario, truth_cache, quiet=quiet, stream=stream)
    times = arc.times
    m = arc.m_j2000_to_itrf()
    r_itrf = np.einsum("kij,kj->ki", m, arc.r_j2000_m)
    field = TruthField(scenario)
    pieces = field.evaluate(arc.t_s, r_itrf, np.asarray(times.decimal_year_utc), arc.orbital_period_s)
    b_j2000 = np.einsum("kji,kj->ki", m, pieces.total_itrf)  # Mᵀ b_itrf
    readings = simulate_sensor(scenario.sensor, b_j2000, arc.r_j2000_m, arc.v_j2000_m_s,
                               pieces.total_body_extra)
    samples = to_mag_samples(np.asarray(times.unix_utc), readings)
    iso = [str(s) for s in np.asarray(times.iso_utc(3)).reshape(-1)]
    sen = scenario.sensor
    manifest: dict[str, Any] = {
        "source": "generated",
        "scenario_name": scenario.name,
        "epoch_utc": scenario.epoch_utc,
        "duration_h": scenario.duration_h,
        "sample_interval_s": scenario.sample_interval_s,
        "first_sample_utc": iso[0],
        "last_sample_utc": iso[-1],
        "truth_models": _truth_models_entry(scenario, arc.force_model, arc.n_rhs),
        "initial_state_j2000": {"r_m": arc.r_j2000_m[0].tolist(), "v_m_s": arc.v_j2000_m_s[0].tolist()},
        "field_generation": {
            **field.describe(float(np.asarray(times.decimal_year_utc).reshape(-1)[0])),
            "crustal_scale": pieces.crustal_scale,
            "jumps": [dataclasses.asdict(j) for j in pieces.jumps],
            "seed": sen.seed,
        },
        "sensor": {"noise_nT": sen.noise_nT, "bias_nT": list(sen.bias_nT), "attitude": sen.attitude,
                   "attitude_noise_deg": sen.attitude_noise_deg, "quantisation_nT": sen.quantisation_nT,
                   "saturation_nT": sen.saturation_nT, "seed": sen.seed,
                   "n_saturated": int(np.count_nonzero(readings.status))},
        "quaternion_convention": "q_body_from_j2000, scalar first; "
                                 "v_body = codec.dcm_body_from_j2000(q) v_J2000 (nominal attitude; the true "
                                 "one differs by the attitude noise)",
    }
    man, n_frames = write_recording(out_dir, raw, samples, iso, arc.r_j2000_m, arc.v_j2000_m_s, manifest,
                                    spec)
    total = _time.perf_counter() - t_start
    _note(quiet, stream, f"wrote {out_dir}: {len(samples)} samples, {n_frames} frames; "
                         f"truth {'from the cache' if cached else f'{arc.wall_time_s:.1f} s'} "
                         f"({arc.n_rhs} RHS), total {total:.1f} s")
    return GenerateResult(Path(out_dir), len(samples), n_frames, man, arc.wall_time_s, total)

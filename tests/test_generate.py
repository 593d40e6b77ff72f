"""firmware-sim generate / import / the CLI, and the committed MAGSAT-like recording.

Short arcs only (1 h of the MAGSAT-like scenario: < 1 s of truth each); the 48 h recording is
generated once and committed, and the scatter test reads it.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.cli import main
from firmware_sim.generate import generate
from firmware_sim.importer import import_csv
from firmware_sim.truth import truth_timescale
from hil.can.candump import read_log
from hil.can.codec import DBC_PATH, MagSample, RejectReason, SampleAssembler
from hil.geomag import IGRFModel
from hil.physics.frames import j2000_to_itrf_matrix
from hil.scenario import load_scenario
from hil.truth_csv import TRUTH_CSV_HEADER, read_truth_csv

ROOT = Path(__file__).resolve().parents[1]
MAGSAT = ROOT / "scenarios" / "magsat-1980-02-02.toml"
RECORDING = ROOT / "recordings" / "magsat-1980-02-02"


def _short_scenario(tmp: Path, hours: float = 1.0, seed: int | None = None) -> Path:
    text = MAGSAT.read_text()
    text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", text)
    if seed is not None:
        text = re.sub(r"(?m)^seed = .*$", f"seed = {seed}", text)
    p = tmp / f"short-{hours}-{seed}.toml"
    p.write_text(text)
    return p


def _decode(path: Path) -> tuple[list[MagSample], SampleAssembler]:
    asm = SampleAssembler()
    out: list[MagSample] = []
    for fr in read_log(path):
        out += [e for e in asm.push(fr.arbitration_id, fr.data, timestamp=fr.t_s) if isinstance(e, MagSample)]
    asm.close()
    return out, asm


@pytest.fixture(scope="module")
def rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("gen")
    out = tmp / "a"
    generate(_short_scenario(tmp), out, quiet=True)
    return out


def test_two_runs_are_byte_identical_and_another_seed_differs(rec: Path, tmp_path: Path) -> None:
    scen = _short_scenario(tmp_path)
    assert main(["generate", str(scen), "--out", str(tmp_path / "b"), "--quiet"]) == 0
    for name in ("frames.log", "truth.csv", "scenario.toml", "manifest.json"):
        assert (rec / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    generate(_short_scenario(tmp_path, seed=2), tmp_path / "c", quiet=True)
    assert (tmp_path / "c" / "frames.log").read_bytes() != (rec / "frames.log").read_bytes()
    assert (tmp_path / "c" / "truth.csv").read_bytes() == (rec / "truth.csv").read_bytes()  # same orbit


def test_a_truth_cache_gives_the_same_recordings(rec: Path, tmp_path: Path) -> None:
    """With ``--truth-cache`` the first recording integrates its orbit and stores it; one that differs
    only in the sensor seed reads it back.  Both are byte for byte what generation without it writes;
    another orbit is another entry."""
    cache = tmp_path / "cache"
    seed2 = _short_scenario(tmp_path, seed=2)
    plain = tmp_path / "plain2"
    generate(seed2, plain, quiet=True)
    assert main(["generate", str(_short_scenario(tmp_path)), "--out", str(tmp_path / "a"), "--quiet",
                 "--truth-cache", str(cache)]) == 0
    assert len(list(cache.glob("truth-*.npz"))) == 1
    generate(seed2, tmp_path / "b", quiet=True, truth_cache=cache)
    assert len(list(cache.glob("truth-*.npz"))) == 1  # the same orbit: read, not integrated again
    for name in ("frames.log", "truth.csv", "scenario.toml", "manifest.json"):
        assert (tmp_path / "a" / name).read_bytes() == (rec / name).read_bytes(), name
        assert (tmp_path / "b" / name).read_bytes() == (plain / name).read_bytes(), name
    other = tmp_path / "other.toml"
    other.write_text(re.sub(r"(?m)^inclination_deg = .*$", "inclination_deg = 60.0", seed2.read_text()))
    generate(other, tmp_path / "c", quiet=True, truth_cache=cache)
    assert len(list(cache.glob("truth-*.npz"))) == 2


def test_layout_manifest_and_hashes(rec: Path, tmp_path: Path) -> None:
    man = json.loads((rec / "manifest.json").read_text())
    for name in ("frames.log", "truth.csv", "scenario.toml"):
        assert man["files"][name]["sha256"] == hashlib.sha256((rec / name).read_bytes()).hexdigest()
    assert man["dbc"]["sha256"] == hashlib.sha256(DBC_PATH.read_bytes()).hexdigest()
    assert (rec / "scenario.toml").read_bytes() == _short_scenario(tmp_path).read_bytes()
    assert man["scenario_name"] == "magsat-1980-02-02" and man["epoch_utc"] == "1980-02-02T00:00:00Z"
    assert man["sample_interval_s"] == 12.0
    assert man["counts"] == {"samples": 301, "frames": 1505, "frames_per_sample": 5}
    tm = man["truth_models"]
    assert tm["gravity"] == "EGM96 70x70" and "NRLMSIS" in tm["atmosphere"] and "DE421" in tm["ephemeris"]
    assert "IERS" in tm["eop"] and "shadow" in tm["srp"]
    fg = man["field_generation"]
    assert "IGRF14" in fg["main"] and len(fg["extra_terms"]) == 3  # crustal, external, jumps (docs/design.md)
    assert "faults" not in man


def test_frames_decode_cleanly_and_match_truth_csv(rec: Path) -> None:
    samples, asm = _decode(rec / "frames.log")
    assert asm.n_rejects == 0 and len(samples) == 301
    assert [s.counter for s in samples[:3]] == [0, 1, 2] and samples[256].counter == 0
    t = np.array([s.t_unix_utc_s for s in samples])
    np.testing.assert_allclose(np.diff(t), 12.0, atol=1e-9)
    times, r, v = read_truth_csv(rec / "truth.csv")
    assert (rec / "truth.csv").read_text().splitlines()[0] == TRUTH_CSV_HEADER
    assert times[0] == "1980-02-02T00:00:00.000Z" and times[-1] == "1980-02-02T01:00:00.000Z"
    np.testing.assert_allclose(truth_timescale().from_iso(times).unix_utc, t, atol=1e-6)
    assert np.all(np.abs(np.linalg.norm(r, axis=1) / 1e3 - 6378.137 - 465.0) < 125.0)  # 351…578 km
    assert np.all(np.abs(np.linalg.norm(v, axis=1) - 7.63e3) < 150.0)


def test_faults_are_injected_and_recorded(tmp_path: Path) -> None:
    scen = _short_scenario(tmp_path, hours=0.2)
    out = tmp_path / "f"
    args = ["generate", str(scen), "--out", str(out), "--quiet", "--faults", "crc=@7,dup=@20,seed=3"]
    assert main(args) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["faults"]["counts"] == {"crc": 1, "dup": 1}
    assert [e["frame_index"] for e in man["faults"]["ledger"]] == [7, 20]
    _, asm = _decode(out / "frames.log")
    assert asm.counts[RejectReason.BAD_CRC] == 1 and asm.counts[RejectReason.DUPLICATE_FRAME] == 1


def test_cli_errors_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(MAGSAT.read_text().replace("[sensor]", "[sensor]\nnoise_nt = 3.0"))
    assert main(["generate", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "sensor.noise_nt" in capsys.readouterr().err
    assert main(["generate", str(_short_scenario(tmp_path, 0.1)), "--out", str(tmp_path / "y"),
                 "--faults", "explode=1"]) == 2
    assert "unknown fault" in capsys.readouterr().err
    assert main(["play", str(tmp_path / "none.log"), "--interface", "virtual"]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["play", "x.log", "--speed", "-1"])
    assert exc.value.code == 2


def test_play_sends_every_frame_with_faults(rec: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["play", str(rec / "frames.log"), "--interface", "virtual", "--channel", "t-gen",
                 "--speed", "inf", "--decimate", "2", "--faults", "drop=@0/1"]) == 0
    err = capsys.readouterr().err
    assert "faults injected: drop 2" in err
    # 301 samples, every 2nd kept = 151 samples; 2 of the first sample's frames dropped
    assert "sent 753 frames" in err


def test_import_round_trip(rec: Path, tmp_path: Path) -> None:
    samples, _ = _decode(rec / "frames.log")
    times, r, v = read_truth_csv(rec / "truth.csv")
    b = np.array([s.b_body_nT for s in samples])
    q = np.array([s.q_body_from_j2000 for s in samples])
    rows = ["# round trip of a generated recording",
            "time_utc,x_m,y_m,z_m,bx_body_nT,by_body_nT,bz_body_nT,q0,q1,q2,q3"]
    rows += [f"{t},{x[0]:.4f},{x[1]:.4f},{x[2]:.4f},{bb[0]:.2f},{bb[1]:.2f},{bb[2]:.2f},"
             f"{qq[0]:.9f},{qq[1]:.9f},{qq[2]:.9f},{qq[3]:.9f}"
             for t, x, bb, qq in zip(times, r, b, q, strict=True)]
    csv = tmp_path / "magsat-like.csv"
    csv.write_text("\n".join(rows) + "\n")
    out = tmp_path / "imp"
    assert main(["import", str(csv), "--out", str(out), "--quiet"]) == 0
    back, asm = _decode(out / "frames.log")
    assert asm.n_rejects == 0 and len(back) == len(samples)
    assert all(a.close_to(c, q_tol=2.0**-21) for a, c in zip(back, samples, strict=True))
    times2, r2, v2 = read_truth_csv(out / "truth.csv")
    assert times2 == times
    np.testing.assert_allclose(r2, r, atol=1e-4)
    # quintic-spline velocity against the integrated one: mm/s at 12 s sampling (ends a little worse)
    assert np.abs(v2 - v).max() < 0.05
    assert np.median(np.abs(v2 - v)) < 1e-3
    scen = load_scenario(out / "scenario.toml")
    assert scen.epoch_utc.startswith("1980-02-02T00:00:00") and scen.sample_interval_s == pytest.approx(12.0)
    assert scen.duration_h == pytest.approx(1.0)
    assert scen.orbit.inclination_deg == pytest.approx(96.8, abs=1e-3)
    assert scen.orbit.perigee_altitude_m / 1e3 == pytest.approx(351.0, abs=0.5)
    man = json.loads((out / "manifest.json").read_text())
    assert man["source"] == "imported" and man["import"]["velocity"] == "quintic spline derivative"


def test_import_nec_field_and_geocentric_positions(rec: Path, tmp_path: Path) -> None:
    """Swarm-like columns: geocentric lat/lon/radius and B_NEC, no attitude → inertial, body = J2000."""
    times, r, _ = read_truth_csv(rec / "truth.csv")
    t = truth_timescale().from_iso(times)
    m = j2000_to_itrf_matrix(t)
    ri = np.einsum("kij,kj->ki", m, r)
    b_itrf = IGRFModel("IGRF14").field_itrf_nT(ri, 1980.09)
    rad = np.linalg.norm(ri, axis=1)
    lat, lon = np.arcsin(ri[:, 2] / rad), np.arctan2(ri[:, 1], ri[:, 0])
    e_r = ri / rad[:, None]
    e_e = np.stack([-np.sin(lon), np.cos(lon), 0 * lon], axis=1)
    e_n = np.cross(e_r, e_e)
    bn, be, bc = (np.sum(b_itrf * e, axis=1) for e in (e_n, e_e, -e_r))
    rows = ["time_utc,lat_deg,lon_deg,radius_m,b_n_nT,b_e_nT,b_c_nT"]
    rows += [f"{tt},{math.degrees(a):.10f},{math.degrees(o):.10f},{rr:.4f},{x:.3f},{y:.3f},{z:.3f}"
             for tt, a, o, rr, x, y, z in zip(times, lat, lon, rad, bn, be, bc, strict=True)]
    csv = tmp_path / "swarm-like.csv"
    csv.write_text("\n".join(rows) + "\n")
    res = import_csv(csv, tmp_path / "nec")
    back, _ = _decode(tmp_path / "nec" / "frames.log")
    assert res.n_samples == len(back) == len(times)
    np.testing.assert_allclose([s.q_body_from_j2000 for s in back], np.tile([1.0, 0, 0, 0], (len(back), 1)))
    b_j2000 = np.einsum("kji,kj->ki", m, b_itrf)
    np.testing.assert_allclose([s.b_body_nT for s in back], b_j2000, atol=0.02)
    _, r2, _ = read_truth_csv(tmp_path / "nec" / "truth.csv")
    np.testing.assert_allclose(r2, r, atol=2e-3)


# ------------------------------------------------------------------------------- the committed recording


def test_committed_recording_scatter_about_dgrf1980_is_25_to_35_nT() -> None:
    """|B| measured − |DGRF1980| (IGRF14's 1980 model at the truth positions): 1σ in 25–35 nT."""
    man = json.loads((RECORDING / "manifest.json").read_text())
    for name in ("frames.log", "truth.csv", "scenario.toml"):
        assert man["files"][name]["sha256"] == hashlib.sha256((RECORDING / name).read_bytes()).hexdigest()
    assert (RECORDING / "scenario.toml").read_bytes() == MAGSAT.read_bytes()
    samples, asm = _decode(RECORDING / "frames.log")
    assert asm.n_rejects == 0 and len(samples) == 14401 == man["counts"]["samples"]
    times, r, _ = read_truth_csv(RECORDING / "truth.csv")
    t = truth_timescale().from_iso(times)
    np.testing.assert_allclose(t.unix_utc, [s.t_unix_utc_s for s in samples], atol=1e-6)
    ri = np.einsum("kij,kj->ki", j2000_to_itrf_matrix(t), r)
    model = IGRFModel("IGRF14")
    year = np.asarray(t.decimal_year_utc)
    assert 1980.0 < year.min() and year.max() < 1980.1  # the 1980 model (DGRF1980 + its interpolation)
    ref = np.linalg.norm(model.field_itrf_nT(ri, float(year.mean())), axis=1)
    d = np.linalg.norm([s.b_body_nT for s in samples], axis=1) - ref
    sigma = float(d.std(ddof=1))
    assert 25.0 <= sigma <= 35.0, sigma
    assert abs(float(d.mean())) < 10.0  # the pieces are zero-mean-ish: no large offset

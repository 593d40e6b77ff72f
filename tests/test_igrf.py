"""IGRF coefficient files, time rule, synthesis and analytic gradient.

References: ppigrf (independent pure-Python synthesis, reads the same SHC files), published IGRF-13
secular variation, central finite differences, and properties of a potential field (∇·B = 0,
∇×B = 0) and of a dipole (|B| from B0 on the magnetic equator to 2 B0 at the magnetic poles).
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.data import data_path
from hil.errors import ConfigError, DataError
from hil.geomag.igrf import (
    IGRFModel,
    field_and_gradient_itrf,
    field_gradient_at_point,
    field_itrf_nT,
    field_spherical_nT,
    magnitude_and_gradient_itrf,
    prepare_field,
    prepare_field_many,
    prepare_synthesis,
)
from hil.geomag.shc import available_generations, decimal_year, load_generation, read_shc

A_M = 6371.2e3
GENERATIONS = ["IGRF3", "IGRF4", "IGRF8", "IGRF9", "IGRF10", "IGRF13", "IGRF14"]


def _grid() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """r (m), colatitude (rad), east longitude (rad) of a 200–2000 km grid with near-pole points."""
    alt_km = np.array([200.0, 600.0, 1100.0, 2000.0])
    colat_deg = np.array([0.01, 0.3, 15.0, 60.0, 90.0, 121.0, 165.0, 179.7, 179.99])
    lon_deg = np.array([-170.0, -95.0, -20.0, 0.0, 45.0, 110.0, 175.0])
    a, c, lo = np.meshgrid(alt_km, colat_deg, lon_deg, indexing="ij")
    return A_M + a.ravel() * 1e3, np.radians(c.ravel()), np.radians(lo.ravel())


def _cartesian(r: np.ndarray, th: np.ndarray, ph: np.ndarray) -> np.ndarray:
    return np.stack([r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)], axis=-1)


def _epoch_datetime(year: float) -> dt.datetime:
    return dt.datetime(int(year), 1, 1)


def _ppigrf_decimal_year(d: dt.datetime, epochs: np.ndarray) -> float:
    """The decimal year at which our linear-in-years rule equals ppigrf's linear-in-time rule."""
    k = int(np.searchsorted(epochs, d.year, side="right") - 1)
    k = min(max(k, 0), epochs.size - 2)
    e0, e1 = _epoch_datetime(epochs[k]), _epoch_datetime(epochs[k + 1])
    return float(epochs[k] + (epochs[k + 1] - epochs[k]) * ((d - e0) / (e1 - e0)))


def _dates_within(epochs: np.ndarray) -> list[dt.datetime]:
    """Epochs and points inside intervals (first, middle, last) of a generation, as ppigrf datetimes."""
    e = [_epoch_datetime(y) for y in epochs]
    out = [e[0], e[len(e) // 2], e[-1]]
    for k in sorted({0, (len(e) - 1) // 2, len(e) - 2}):
        out.append(e[k] + (e[k + 1] - e[k]) * 0.37)
    for special in (dt.datetime(1980, 2, 2, 6), dt.datetime(2000, 1, 2, 6)):
        if e[0] < special < e[-1]:
            out.append(special)
    return out


# --------------------------------------------------------------------------------------------------
# SHC files and time rule
# --------------------------------------------------------------------------------------------------
def test_vendored_generations_and_degrees() -> None:
    assert set(GENERATIONS) <= set(available_generations())
    for name in GENERATIONS:
        m = load_generation(name)
        assert m.nmax == 13 and m.g.shape == (m.epochs_yr.size, 14, 14) == m.h.shape
        assert np.all(m.h[:, :, 0] == 0.0) and np.all(np.triu(m.g[0], 1) == 0.0)
        assert not m.g.flags.writeable
    # Older epochs are degree 10 stored with zeros beyond; IGRF9 onwards carry degree 13 from 2000.
    assert list(load_generation("IGRF3").degree_by_epoch) == [10] * 5
    i9 = load_generation("IGRF9")
    assert i9.degree_by_epoch[i9.epochs_yr.tolist().index(1995.0)] == 10
    assert i9.degree_by_epoch[i9.epochs_yr.tolist().index(2000.0)] == 13
    assert load_generation("IGRF8").degree_by_epoch.max() == 10  # preliminary IGRF 2000: degree 10
    # The paper's models (PROVENANCE.md): preliminary IGRF 1980 and IGRF 2000.
    assert load_generation("IGRF3").coefficients(1980.0)[0][1, 0] == -29988.0
    assert load_generation("IGRF8").coefficients(2000.0)[0][1, 0] == -29615.0


def test_time_rule_interpolation_and_sv_extrapolation() -> None:
    m = load_generation("IGRF13")
    g20, h20 = m.coefficients(2020.0)
    g15, _ = m.coefficients(2015.0)
    # Midpoint between epochs is the mean of the two.
    np.testing.assert_allclose(m.coefficients(2017.5)[0], 0.5 * (g15 + g20), rtol=0, atol=1e-9)
    # After the last epoch (2025, forecast column) the slope of 2020–2025 continues: the published
    # IGRF-13 SV 2020–2025 is g10 = 5.7, g11 = 7.4, h11 = −25.9, g20 = −11.0 nT/yr.
    g27, h27 = m.coefficients(2027.0)
    assert g27[1, 0] == pytest.approx(g20[1, 0] + 7 * 5.7, abs=1e-9)
    assert g27[1, 1] == pytest.approx(g20[1, 1] + 7 * 7.4, abs=1e-9)
    assert h27[1, 1] == pytest.approx(h20[1, 1] - 7 * 25.9, abs=1e-9)
    assert g27[2, 0] == pytest.approx(g20[2, 0] - 7 * 11.0, abs=1e-9)
    # Vectorised over dates.
    gv, hv = m.coefficients(np.array([2017.5, 2020.0, 2027.0]))
    assert gv.shape == hv.shape == (3, 14, 14)
    np.testing.assert_array_equal(gv[1], g20)
    np.testing.assert_array_equal(hv[2], h27)
    with pytest.raises(DataError, match="starts at 1900"):
        m.coefficients(1899.9)
    with pytest.raises(DataError, match="extrapolation"):
        m.coefficients(2030.5)
    assert m.coefficients(2040.0, max_extrapolation_yr=math.inf)[0][1, 0] == pytest.approx(
        g20[1, 0] + 20 * 5.7, abs=1e-9
    )


def test_decimal_year() -> None:
    assert decimal_year(dt.datetime(2000, 1, 1)) == 2000.0
    assert decimal_year(dt.datetime(2000, 7, 2)) == 2000.5  # day 183 of a 366-day year
    assert decimal_year(dt.datetime(2001, 1, 1, tzinfo=dt.timezone(dt.timedelta(hours=1)))) == pytest.approx(
        2001.0 - 1.0 / (24 * 365)
    )
    np.testing.assert_array_equal(decimal_year([dt.datetime(1980, 1, 1)] * 2), [1980.0, 1980.0])


def test_bad_files_and_names(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="IGRF13"):
        load_generation("IGRF99")
    bad = tmp_path / "bad.shc"
    bad.write_text("# x\n1 1 2 2 1 2000 2005\n2000.0 2005.0\n1 0 -29000 -28990\n1 1 -1700\n")
    with pytest.raises(DataError, match=r"bad.shc:5"):
        read_shc(bad)
    bad.write_text("1 1 2 2 1 2000 2005\n2005.0 2000.0\n1 0 1 2\n")
    with pytest.raises(DataError, match="increasing"):
        read_shc(bad)
    with pytest.raises(DataError):
        read_shc(tmp_path / "missing.shc")


# --------------------------------------------------------------------------------------------------
# Synthesis against ppigrf
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", GENERATIONS)
def test_field_matches_ppigrf(name: str) -> None:
    """≤ 0.01 nT against ppigrf on the 200–2000 km grid (near poles too) at dates inside the span.

    Both are double-precision evaluations of the same finite series, so any difference above
    rounding (~1e-9 nT) would be a bug; 0.01 nT is the issue's acceptance figure.  Dates are mapped
    to the decimal year at which our linear-in-years rule equals ppigrf's linear-in-time rule.
    After the last epoch ppigrf holds the coefficients constant (no SV extrapolation), so that case
    is tested against the published SV in test_time_rule_interpolation_and_sv_extrapolation.
    """
    ppigrf = pytest.importorskip("ppigrf")
    path = str(data_path("igrf", f"{name}.shc"))
    model = load_generation(name)
    dates = _dates_within(model.epochs_yr)
    r, th, ph = _grid()
    ref = np.array(ppigrf.igrf_gc(r / 1e3, np.degrees(th), np.degrees(ph), dates, coeff_fn=path))
    for k, d in enumerate(dates):
        g, h = model.coefficients(_ppigrf_decimal_year(d, model.epochs_yr))
        ours = np.array(field_spherical_nT(r, th, ph, g, h))
        err = np.abs(ours - ref[:, k, :]).max()
        assert err <= 0.01, f"{name} {d}: max |ΔB| = {err:.3g} nT"


def test_spherical_and_itrf_components_consistent() -> None:
    g, h = load_generation("IGRF13").coefficients(2010.0)
    r, th, ph = _grid()
    br, bt, bp = field_spherical_nT(r, th, ph, g, h)
    b = field_itrf_nT(_cartesian(r, th, ph), g, h)
    e_r = _cartesian(np.ones_like(r), th, ph)
    e_t = np.stack([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)], axis=-1)
    e_p = np.stack([-np.sin(ph), np.cos(ph), np.zeros_like(ph)], axis=-1)
    back = br[:, None] * e_r + bt[:, None] * e_t + bp[:, None] * e_p
    np.testing.assert_allclose(back, b, rtol=0, atol=1e-8)
    # Broadcasting of the spherical inputs.
    out = field_spherical_nT(7e6, np.radians([[10.0], [20.0]]), np.radians([0.0, 90.0, 180.0]), g, h)
    assert all(c.shape == (2, 3) for c in out)


# --------------------------------------------------------------------------------------------------
# Analytic gradient
# --------------------------------------------------------------------------------------------------
STEP_M = 10.0
#: Central-difference error relative to |∇B|: truncation (h²/6)|∂³B|/|∂B| ≲ (h²/6)(N+3)²/r² ≈ 1e-10
#: for N = 13 at r ≥ 6571 km, plus rounding ε|B|/(h|∂B|) ≈ 1e-15 (r/3)/h ≈ 2e-10.  30× margin:
FD_REL_TOL = 1e-8


def _gradient_points() -> np.ndarray:
    r, th, ph = _grid()
    pts = _cartesian(r, th, ph)
    poles = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [3e-9, 0.0, 1.0], [0.0, -1e-7, -1.0]])
    poles *= (A_M + 600e3) / np.linalg.norm(poles, axis=1)[:, None]
    return np.vstack([pts, poles])


def _fd_jacobian(f: Callable[[np.ndarray], np.ndarray], pts: np.ndarray) -> np.ndarray:
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = STEP_M
        cols.append((f(pts + e) - f(pts - e)) / (2 * STEP_M))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize(("name", "year", "nmax"), [("IGRF13", 2020.0, 13), ("IGRF8", 2000.0, 10)])
def test_gradient_matches_finite_differences(name: str, year: float, nmax: int) -> None:
    g, h = load_generation(name).coefficients(year)
    pts = _gradient_points()
    b, grad = field_and_gradient_itrf(pts, g, h, nmax)
    np.testing.assert_array_equal(b, field_itrf_nT(pts, g, h, nmax))
    fd = _fd_jacobian(lambda p: field_itrf_nT(p, g, h, nmax), pts)
    scale = np.linalg.norm(grad, axis=(1, 2))
    rel = np.abs(fd - grad).max(axis=(1, 2)) / scale
    assert rel.max() < FD_REL_TOL, f"worst point {pts[rel.argmax()]}: {rel.max():.2e}"
    # A potential field outside its sources: curl-free (symmetric) and divergence-free (traceless).
    np.testing.assert_allclose(grad, grad.transpose(0, 2, 1), rtol=0, atol=1e-14 * scale.max())
    assert np.abs(np.trace(grad, axis1=1, axis2=2)).max() < 1e-12 * scale.max()
    # The exact pole is an ordinary point: continuous with a point 3e-9·r (2 cm) away.
    b_pole, b_near = b[-4], b[-2]
    assert np.linalg.norm(b_pole - b_near) < 0.03 * scale[-4] + 1e-9


def test_magnitude_gradient_matches_finite_differences() -> None:
    g, h = load_generation("IGRF10").coefficients(2000.0)
    pts = _gradient_points()
    mag, dmag = magnitude_and_gradient_itrf(pts, g, h)
    np.testing.assert_allclose(mag, np.linalg.norm(field_itrf_nT(pts, g, h), axis=1), rtol=1e-15)
    fd = _fd_jacobian(lambda p: np.linalg.norm(field_itrf_nT(p, g, h), axis=-1), pts)
    _, grad = field_and_gradient_itrf(pts, g, h)
    rel = np.abs(fd - dmag).max(axis=1) / np.linalg.norm(grad, axis=(1, 2))
    assert rel.max() < FD_REL_TOL


def test_shapes_single_and_many() -> None:
    g, h = load_generation("IGRF13").coefficients(2000.0)
    pts = _gradient_points()[:5]
    b, grad = field_and_gradient_itrf(pts, g, h)
    b1, grad1 = field_and_gradient_itrf(pts[2], g, h)
    assert b.shape == (5, 3) and grad.shape == (5, 3, 3) and b1.shape == (3,) and grad1.shape == (3, 3)
    np.testing.assert_array_equal(b1, b[2])
    np.testing.assert_array_equal(grad1, grad[2])
    assert field_itrf_nT(pts[2], g, h).shape == (3,)
    m1, d1 = magnitude_and_gradient_itrf(pts[2], g, h)
    assert np.shape(m1) == () and d1.shape == (3,)
    with pytest.raises(ValueError, match="nmax"):
        field_itrf_nT(pts, g, h, 14)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        field_itrf_nT(np.zeros((2, 2)), g, h)


def test_per_point_kernel_matches_array_api() -> None:
    """The building block for a fused filter kernel: prepare once, then one point at a time."""
    g, h = load_generation("IGRF13").coefficients(2000.0)
    p = _gradient_points()[7]
    cb, cg = prepare_synthesis(g, h, 13)
    work = np.empty((2, 16, 16))
    b = np.empty(3)
    grad = np.empty((3, 3))
    field_gradient_at_point(p[0], p[1], p[2], cb, cg, 13, work, b, grad)
    b_ref, grad_ref = field_and_gradient_itrf(p, g, h)
    np.testing.assert_array_equal(b, b_ref)
    np.testing.assert_array_equal(grad, grad_ref)


# --------------------------------------------------------------------------------------------------
# Physical sanity and the model-error figures of docs/design.md
# --------------------------------------------------------------------------------------------------
def _surface_sphere(r_m: float, step_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    lat = np.radians(np.arange(-90.0, 90.0 + step_deg / 2, step_deg))
    lon = np.radians(np.arange(0.0, 360.0, step_deg))
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    return _cartesian(np.full(la.size, r_m), np.pi / 2 - la.ravel(), lo.ravel()), np.cos(la.ravel())


def test_sanity_values_2000() -> None:
    model = IGRFModel("IGRF13")
    g, h = model.coefficients(2000.0)
    b0 = math.sqrt(g[1, 0] ** 2 + g[1, 1] ** 2 + h[1, 1] ** 2)
    assert 29.5e3 < b0 < 30.5e3
    # Dipole alone: |B| = B0 sqrt(1 + 3 cos²θ_m), from B0 on the magnetic equator to 2 B0 at its
    # poles; a 1° grid finds the extremes to (3/2)(0.5°)² ≈ 1e-4 relative.
    pts, _ = _surface_sphere(A_M)
    dip = np.linalg.norm(field_itrf_nT(pts, g, h, 1), axis=1)
    assert dip.min() == pytest.approx(b0, rel=2e-4) and dip.max() == pytest.approx(2 * b0, rel=2e-4)
    # Full field 2000: geographic poles ~55-65 µT; geographic equator 25-45 µT (27 µT over the
    # South Atlantic, 43 µT over Indonesia: the non-dipole field moves it ±40 % off B0 ≈ 30 µT).
    poles = np.linalg.norm(model.field_itrf_nT(np.array([[0, 0, A_M], [0, 0, -A_M]]), 2000.0), axis=1)
    assert np.all((55e3 < poles) & (poles < 65e3))
    lon = np.radians(np.arange(360.0))
    eq_pts = _cartesian(np.full(360, A_M), np.full(360, np.pi / 2), lon)
    eq = np.linalg.norm(model.field_itrf_nT(eq_pts, 2000.0), axis=1)
    assert 25e3 < eq.min() < 30e3 and 35e3 < eq.max() < 45e3
    assert 25e3 < np.sqrt(np.mean(eq**2)) < 35e3


def test_spec_model_error_figures_600km() -> None:
    """docs/design.md: at 600 km over 2000-01-01…03, |B| of IGRF8 vs IGRF10 differs by ≈ 11 nT RMS, 44 nT
    max; IGRF9 vs IGRF10 by ≈ 0.01 nT (both hold DGRF2000; only the SV to 2005 differs slightly).
    Area-weighted RMS on a 2° grid: the grid changes the RMS by < 1 % and may miss the maximum by a
    little, hence the brackets."""
    pts, w = _surface_sphere(A_M + 600e3, step_deg=2.0)
    times = [decimal_year(dt.datetime(2000, 1, 1) + dt.timedelta(hours=hh)) for hh in (0, 24, 48)]
    m8, m9, m10 = IGRFModel("IGRF8"), IGRFModel("IGRF9"), IGRFModel("IGRF10")

    def mag(m: IGRFModel, t: float) -> np.ndarray:
        return np.linalg.norm(m.field_itrf_nT(pts, t), axis=1)

    d8 = np.array([mag(m8, t) - mag(m10, t) for t in times])
    d9 = np.array([mag(m9, t) - mag(m10, t) for t in times])
    ww = np.broadcast_to(w, d8.shape)
    rms8 = math.sqrt(float((ww * d8**2).sum() / ww.sum()))
    rms9 = math.sqrt(float((ww * d9**2).sum() / ww.sum()))
    assert 10.5 < rms8 < 11.5 and 40.0 < np.abs(d8).max() < 46.0
    assert rms9 < 0.02 and np.abs(d9).max() < 0.1


def test_igrf_model_front_door() -> None:
    m = IGRFModel("IGRF10", nmax=10)
    g, h = m.coefficients(2003.0)
    assert g.shape == h.shape == (11, 11)
    p = np.array([7.0e6, -1.0e6, 2.0e5])
    np.testing.assert_array_equal(m.field_itrf_nT(p, 2003.0), field_itrf_nT(p, g, h))
    b, grad = m.field_and_gradient_itrf(p, 2003.0)
    mag, dmag = m.magnitude_and_gradient_itrf(p, 2003.0)
    assert mag == pytest.approx(np.linalg.norm(b), rel=1e-15)
    np.testing.assert_allclose(dmag, b @ grad / mag, rtol=1e-14)
    with pytest.raises(ConfigError, match="nmax"):
        IGRFModel("IGRF10", nmax=14)
    with pytest.raises(DataError):
        m.field_itrf_nT(p, 1899.0)


def test_field_coefficients_of_many_dates_in_one_call_are_those_of_each_date() -> None:
    """prepare_field_many (the per-sample cache's batch) gives each date's prepare_field, bit for bit."""
    gen = load_generation("IGRF9")
    g, h = gen.coefficients(np.array([2000.0, 2001.37, 2003.9]))
    for nmax in (10, 13):
        k = nmax + 1
        g_k, h_k = np.ascontiguousarray(g[:, :k, :k]), np.ascontiguousarray(h[:, :k, :k])
        many = prepare_field_many(g_k, h_k, nmax)
        assert many.shape == (3, 3, 2, nmax + 2, nmax + 2)
        for j in range(3):
            assert np.array_equal(many[j], prepare_field(g_k[j], h_k[j], nmax))

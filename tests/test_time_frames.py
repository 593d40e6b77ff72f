"""Time scales, EOP and the J2000 → ITRF chain, against tables and an independent library (astropy)."""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import erfa
import numpy as np
import pytest

from hil.physics import frames as F
from hil.physics.constants import ARCSEC_RAD, WGS84_A_M
from hil.physics.time import IERSEOP, PAPER_EOP_2000, ConstantEOP, Time, Timescale

MAS_RAD = ARCSEC_RAD / 1000.0


@pytest.fixture(scope="module")
def eop() -> IERSEOP:
    return IERSEOP.from_astropy_iers_data()


@pytest.fixture(scope="module")
def ts(eop: IERSEOP) -> Timescale:
    return Timescale(eop)


# ----------------------------------------------------------------------------- time scales


def test_tt_minus_utc_at_1980_and_2000(ts: Timescale) -> None:
    # TAI−UTC = 19 s from 1980-01-01 and 32 s from 1999-01-01; TT−TAI = 32.184 s exactly.
    t = ts.utc(np.array([1980, 2000]), np.array([2, 1]), np.array([2, 1]), np.array([0, 12]))
    np.testing.assert_allclose(t.tt_minus_utc_s, [51.184, 64.184], rtol=0, atol=1e-9)
    # The same from the TT/UTC Julian-date parts (independent of tai_minus_utc_s):
    u1, u2 = t.utc_jd_parts
    np.testing.assert_allclose(((t.tt_jd1 - u1) + (t.tt_jd2 - u2)) * 86400.0, [51.184, 64.184], atol=1e-6)
    # J2000.0 is 2000-01-01T12:00:00 TT, i.e. 11:58:55.816 UTC:
    assert abs(float(t[1].tt_seconds_since_j2000) - 64.184) < 1e-6
    assert str(ts.from_tt_seconds_since_j2000(0.0).iso_utc()) == "2000-01-01T11:58:55.816Z"


def test_leap_second_1998_and_ut1_continuity(ts: Timescale) -> None:
    # The leap second 1998-12-31T23:59:60 is representable and counted in SI seconds.
    t = ts.from_iso("1998-12-31T23:59:59.5Z")
    t2 = t.plus_seconds(np.array([1.0, 2.0]))
    assert list(t2.iso_utc()) == ["1998-12-31T23:59:60.500Z", "1999-01-01T00:00:00.500Z"]
    np.testing.assert_allclose(t2.tai_minus_utc_s, [31.0, 32.0])
    # UT1 runs on smoothly through the leap second (Earth rotation does not jump): 2 s ± LOD.
    ut1_a, ut1_b = t.ut1_jd_parts, t2[1].ut1_jd_parts
    dut1_s = ((ut1_b[0] - ut1_a[0]) + (ut1_b[1] - ut1_a[1])) * 86400.0
    assert abs(dut1_s - 2.0) < 1e-6


def test_iers_interpolation_removes_the_leap_second_step(eop: IERSEOP) -> None:
    # 1981-07-01 (MJD 44786) has a leap second: UT1−UTC steps by +1 s there. Half a day before,
    # the interpolated UT1−UTC is the mean of the neighbours with the step removed.
    d0 = float(eop.at(44785.0)[0])
    d1 = float(eop.at(44786.0)[0])
    assert 0.5 < d1 - d0 < 1.5  # the step really is in the table
    mid = float(eop.at(44785.5)[0])
    assert abs(mid - 0.5 * (d0 + d1 - 1.0)) < 1e-12


def test_iers_eop_at_1980_02_02(ts: Timescale, eop: IERSEOP) -> None:
    # IERS EOP 20 C04, 1980-02-02 (MJD 44271): the table gives 7 decimals for UT1−UTC (s) and
    # 6 for x, y (arcsec), so agreement to half a unit of the last digit.
    dut1, xp, yp = eop.at(44271.0)
    assert abs(float(dut1) - 0.5653602) <= 0.5e-7
    assert abs(float(xp) - 0.097709) <= 0.5e-6
    assert abs(float(yp) - 0.201809) <= 0.5e-6
    t = ts.utc(1980, 2, 2)
    np.testing.assert_allclose(np.array(t.eop), [0.5653602, 0.097709, 0.201809], atol=0.5e-6)
    lo, hi = eop.mjd_range
    assert lo <= 37665.0 and hi > 60000.0


def test_paper_constant_eop() -> None:
    ts = Timescale(PAPER_EOP_2000)
    t = ts.from_iso("2000-01-01T12:00:00Z")
    assert abs(float(t.tt_minus_utc_s) - 64.184) < 1e-12
    dut1, xp, yp = t.eop
    assert (float(dut1), float(xp), float(yp)) == (0.355491, 0.04328, 0.37783)
    u1, u2 = t.utc_jd_parts
    b1, b2 = t.ut1_jd_parts
    assert abs(((b1 - u1) + (b2 - u2)) * 86400.0 - 0.355491) < 1e-6
    # With ERFA's table instead of the frozen 32 s, the 2000 epoch is the same:
    t_erfa = Timescale(ConstantEOP(0.355491, 0.04328, 0.37783)).from_iso("2000-01-01T12:00:00Z")
    assert abs(float(t_erfa.seconds_since(t))) < 1e-6


def test_decimal_year_is_days_in_year_aware(ts: Timescale) -> None:
    t = ts.from_iso(["1980-02-02T00:00:00Z", "2000-07-02T00:00:00Z", "2001-07-02T12:00:00Z", "2003-01-01Z"])
    expected = [1980 + 32 / 366, 2000 + 183 / 366, 2001 + 182.5 / 365, 2003.0]
    np.testing.assert_allclose(t.decimal_year_utc, expected, rtol=0, atol=1e-12)


def test_plus_seconds_round_trip_and_broadcast(ts: Timescale) -> None:
    t0 = ts.utc(2000, 1, 1, 12)
    dt = np.array([-86400.0 * 400, -1.5, 0.0, 12.0, 48 * 3600.0, 3.0e7])
    t = t0.plus_seconds(dt)
    assert t.shape == (6,) and len(t) == 6
    np.testing.assert_allclose(t.seconds_since(t0), dt, rtol=0, atol=1e-8)
    np.testing.assert_allclose(t.plus_seconds(-dt).seconds_since(t0), 0.0, atol=1e-8)
    # Array + array broadcasting: (2,1) epochs × (3,) offsets → (2,3)
    tt = ts.utc(np.array([[1980], [2000]]), 1, 1).plus_seconds(np.array([0.0, 60.0, 120.0]))
    assert tt.shape == (2, 3)
    assert str(tt[1, 2].iso_utc()) == "2000-01-01T00:02:00.000Z"


def test_iso_unix_round_trips(ts: Timescale) -> None:
    iso = ["1980-02-02T00:00:00.000Z", "1995-06-01T12:34:56.789Z", "2003-07-01T00:00:00.000Z"]
    t = ts.from_iso(iso)
    assert list(t.iso_utc()) == iso
    assert isinstance(ts.from_iso(iso[0]), Time) and ts.from_iso(iso[0]).shape == ()
    # POSIX seconds: 1980-02-02 = 3684 days after 1970-01-01
    assert float(t[0].unix_utc) == 3684 * 86400.0
    t_back = ts.from_unix_utc(t.unix_utc)
    np.testing.assert_allclose(t_back.seconds_since(t), 0.0, atol=1e-6)
    with pytest.raises(ValueError, match="ISO-8601"):
        ts.from_iso("2000-01-01T12:00:00+02:00")
    with pytest.raises(ValueError):
        ts.utc(2000, 1, 1, 23, 59, 60.5)  # 2000-01-01 ends without a leap second


def test_time_is_immutable_and_cached(ts: Timescale) -> None:
    t = ts.utc(2000, 1, 1)
    with pytest.raises(AttributeError):
        t.tt_jd1 = np.array(0.0)
    assert t.mjd_utc is t.mjd_utc  # cached
    with pytest.raises(ValueError):
        t.mjd_utc[...] = 0.0  # read-only cache


def test_tdb_minus_tt_is_small_and_periodic(ts: Timescale) -> None:
    t = ts.utc(2000, 1, 1).plus_seconds(np.linspace(0.0, 365.25 * 86400.0, 50))
    d = t.tdb_minus_tt_s
    assert np.max(np.abs(d)) < 1.7e-3 and np.ptp(d) > 3e-3  # ±1.66 ms annual term


# ----------------------------------------------------------------------------- frames


def test_matrices_orthonormal_and_vectorised_equals_looped(ts: Timescale) -> None:
    t = ts.utc(1980, 2, 2).plus_seconds(np.array([0.0, 3.3e3, 8.64e4, 7.3e8]))
    m = F.j2000_to_itrf_matrix(t)
    assert m.shape == (4, 3, 3)
    np.testing.assert_allclose(m @ F.transpose(m), np.broadcast_to(np.eye(3), m.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-14)
    for k in range(len(t)):
        np.testing.assert_array_equal(F.j2000_to_itrf_matrix(t[k]), m[k])
        np.testing.assert_array_equal(F.itrf_to_j2000_matrix(t[k]), m[k].T)
    np.testing.assert_allclose(
        m, F.polar_motion_matrix(t) @ F.earth_rotation_matrix(t) @ F.precession_nutation_matrix(t), atol=0
    )
    # Polar motion is the small rotation W ≈ [[1,0,x],[0,1,−y],[−x,y,1]] (x, y in rad):
    w = F.polar_motion_matrix(t[0])
    _, xp, yp = t[0].eop
    x, y = float(xp) * ARCSEC_RAD, float(yp) * ARCSEC_RAD
    np.testing.assert_allclose(w, [[1, 0, x], [0, 1, -y], [-x, y, 1]], atol=1e-12)
    g = F.gast_rad(t)
    assert g.shape == (4,) and np.all((g >= 0) & (g < 2 * np.pi))


@pytest.mark.parametrize("eop_kind", ["paper", "iers"])
def test_interpolated_orientation_is_the_exact_one_to_rounding(eop_kind: str, ts: Timescale) -> None:
    """N P and the equation of the equinoxes between hourly nodes: the 4-point interpolant's truncation
    error is ~1e-16 rad (the 13.7 d nutation term: (3/128) h⁴ ω⁴ A), so over 1980–2030 what is left is the
    rounding of the matrix elements, ≲ 1e-14 rad (0.1 µm at 7000 km); any error in the node grid or the
    weights would show at the 1e-9–1e-6 rad scale of one hour of precession–nutation."""
    scale = Timescale(PAPER_EOP_2000) if eop_kind == "paper" else ts
    rng = np.random.default_rng(7)
    start = scale.utc(1980, 1, 6)
    t = start.plus_seconds(np.sort(rng.uniform(0.0, 50 * 365.25 * 86400.0, 4000)))
    if eop_kind == "iers":  # the IERS table ends in the 2020s
        t = start.plus_seconds(np.sort(rng.uniform(0.0, 40 * 365.25 * 86400.0, 4000)))
    np_i, gast_i = F.interpolated_orientation(t)
    assert np_i.shape == (4000, 3, 3) and gast_i.shape == (4000,)
    assert np.abs(np_i - F.precession_nutation_matrix(t)).max() < 3e-14
    dg = np.angle(np.exp(1j * (gast_i - F.gast_rad(t))))
    assert np.abs(dg).max() < 3e-14
    assert np.all((gast_i >= 0) & (gast_i < 2 * np.pi))
    m_i = F.j2000_to_itrf_matrix(t, interpolated=True)
    assert np.abs(m_i - F.j2000_to_itrf_matrix(t)).max() < 5e-14
    # on the nodes themselves the interpolant is the exact value; a scalar epoch works too
    node = scale.tt_jd(2451545.0, 3600.0 * 87654.0 / 86400.0)
    np.testing.assert_allclose(F.interpolated_orientation(node)[0], F.precession_nutation_matrix(node),
                               rtol=0, atol=1e-15)
    assert F.interpolated_orientation(node)[1].shape == ()
    # the value at a time does not depend on the other times asked with it
    np.testing.assert_array_equal(F.interpolated_orientation(t[:7])[0], np_i[:7])


def test_rotate_shapes(ts: Timescale) -> None:
    t = ts.utc(2000, 1, 1).plus_seconds(np.arange(5) * 60.0)
    m = F.j2000_to_itrf_matrix(t)
    r = np.arange(15.0).reshape(5, 3) + 7e6
    assert F.rotate(m[0], r[0]).shape == (3,)
    one_epoch_many = F.rotate(m[0], r)  # (3,3) @ (N,3)
    assert one_epoch_many.shape == (5, 3)
    np.testing.assert_allclose(one_epoch_many[2], m[0] @ r[2], rtol=1e-15)
    per_epoch = F.rotate(m, r)  # (T,3,3) @ (T,3)
    np.testing.assert_allclose(per_epoch[3], m[3] @ r[3], rtol=1e-15)
    assert F.rotate(m, r[0]).shape == (5, 3)
    assert F.rotate(m[:, None], np.broadcast_to(r, (5, 5, 3))).shape == (5, 5, 3)
    rs, vs = F.j2000_to_itrf_state(t, r, r * 1e-3)
    assert rs.shape == vs.shape == (5, 3)
    rs0, vs0 = F.j2000_to_itrf_state(t[0], r[0], r[0] * 1e-3)
    assert rs0.shape == (3,)
    np.testing.assert_allclose(rs0, rs[0], rtol=1e-15)


def test_state_round_trip_and_velocity_is_the_derivative(ts: Timescale) -> None:
    t = ts.utc(2003, 7, 1).plus_seconds(np.array([0.0, 5400.0]))
    r = np.array([[7.0e6, 1.0e5, -2.0e5], [-1.0e6, 4.0e6, 5.6e6]])
    v = np.array([[10.0, 7.5e3, 0.4e3], [-7.5e3, 200.0, 100.0]])
    ri, vi = F.j2000_to_itrf_state(t, r, v)
    rb, vb = F.itrf_to_j2000_state(t, ri, vi)
    np.testing.assert_allclose(rb, r, rtol=0, atol=1e-8)
    np.testing.assert_allclose(vb, v, rtol=0, atol=1e-11)
    # v_ITRF = d/dt (U(t) r(t)) for r(t) = r + v t: central difference over ±1 s. The analytic
    # form neglects the precession/nutation rates and GAST rate − ω (≈ 1e-4 m/s at 7000 km).
    h = 1.0
    rp = F.rotate(F.j2000_to_itrf_matrix(t.plus_seconds(h)), r + v * h)
    rm = F.rotate(F.j2000_to_itrf_matrix(t.plus_seconds(-h)), r - v * h)
    np.testing.assert_allclose(vi, (rp - rm) / (2 * h), rtol=0, atol=5e-4)


# ----------------------------------------------------------------------------- against astropy

EPOCHS = [
    "1980-02-02T00:00:00Z",
    "1980-07-15T06:30:00Z",
    "1985-03-01T00:00:00Z",
    "1995-06-01T12:00:00Z",
    "2000-01-01T12:00:00Z",
    "2003-07-01T00:00:00Z",
]


@pytest.fixture(scope="module")
def astropy_offline() -> Iterator[object]:
    """astropy with no network and the IERS EOP 20 C04 table of astropy-iers-data.

    The configuration is set with ``set_temp`` so nothing leaks to other tests.  Our IERSEOP
    reads the same file and both interpolate linearly, so both chains see the same UT1−UTC
    and polar motion (checked in the test).
    """
    pytest.importorskip("astropy")
    from astropy.utils import iers

    with (
        iers.conf.set_temp("auto_download", False),
        iers.conf.set_temp("auto_max_age", None),
        warnings.catch_warnings(),
    ):
        # Expected only when the shipped leap-second file has passed its expiry date: the ERFA
        # table, which both sides use, is still right for 1980–2003.
        warnings.filterwarnings(
            "ignore", message="leap-second file is expired", category=iers.IERSStaleWarning
        )
        table = iers.IERS_B.open(iers.IERS_B_FILE)
        with iers.earth_orientation_table.set(table):
            yield table


def _astropy_itrs_matrix(kind: str, iso: str, table: object) -> tuple[np.ndarray, float, float, float]:
    """Matrix J2000 → ITRS by astropy for one epoch (columns: images of the basis vectors)."""
    import astropy.units as u
    from astropy.coordinates import FK5, GCRS, ICRS, ITRS, CartesianRepresentation, PrecessedGeocentric
    from astropy.time import Time as ATime

    at = ATime(iso.rstrip("Z"), scale="utc")
    basis = CartesianRepresentation(np.eye(3) * u.m)
    if kind == "GCRS":
        c = GCRS(basis, obstime=at)
    elif kind == "PrecessedGeocentric":
        c = PrecessedGeocentric(basis, equinox=ATime("J2000", scale="tt"), obstime=at)
    else:  # FK5 J2000 axes (USNO Circ. 179 frame bias) carried to a geocentric GCRS vector
        icrs = FK5(basis, equinox="J2000").transform_to(ICRS())
        c = GCRS(icrs.cartesian, obstime=at)
    m = c.transform_to(ITRS(obstime=at)).cartesian.xyz.to_value(u.m)
    xp, yp = table.pm_xy(at)  # type: ignore[attr-defined]
    return m, float(at.delta_ut1_utc), float(xp.to_value(u.arcsec)), float(yp.to_value(u.arcsec))


# Limits, m at 7000 km.  astropy: IAU-2006/2000A precession–nutation, CIO, ERA(UT1), s'.  Ours:
# IAU-1976/1980 + GAST94, no frame bias.  After the EOP are made equal, what remains is the
# celestial pole and the origin of right ascension of "J2000", which has three realisations:
# * GCRS: ours taken as GCRS.  Rotation about the pole ≈ 0 (< 0.1 mas measured): UT1 and the
#   GMST82 → ERA continuity tie the classical sidereal time to the ICRS RA origin.  Pole offset
#   = frame-bias pole (ξ0 = −16.6, η0 = −6.8 mas) + IAU-1976 precession-rate error (−0.30″/cy in
#   ψ, −0.025″/cy in ε, accumulated since J2000) + IAU-1980 vs 2000A nutation (few mas): measured
#   4 mas (1980) … 23 mas (2003), i.e. 0.09–0.79 m.
# * PrecessedGeocentric(equinox=J2000): GCRS rotated by the IAU-2006 bias matrix (dα0 = −14.6 mas
#   about the pole); measured 0.53–0.90 m.
# * FK5(equinox=J2000) → ICRS: astropy's USNO Circ. 179 bias (dα0 = −22.9 mas); measured 1.0–1.42 m.
# Everything ≤ 25 mas (0.85 m) + the RA origin offset; 2 m is the criterion.
LIMIT_M = {"GCRS": 2.0, "PrecessedGeocentric": 2.0, "FK5": 2.0}


@pytest.mark.parametrize("kind", ["GCRS", "PrecessedGeocentric", "FK5"])
def test_j2000_to_itrf_agrees_with_astropy(kind: str, ts: Timescale, astropy_offline: object) -> None:
    rng = np.random.default_rng(7)
    dirs = rng.normal(size=(20, 3))
    r_j2000 = 7.0e6 * np.vstack([np.eye(3), dirs / np.linalg.norm(dirs, axis=1)[:, None]])
    t = ts.from_iso(EPOCHS)
    ours = F.j2000_to_itrf_matrix(t)  # one vectorised call for all epochs
    worst = []
    for k, iso in enumerate(EPOCHS):
        m_ast, dut1, xp, yp = _astropy_itrs_matrix(kind, iso, astropy_offline)
        # Same EOP on both sides (same file, both linear in MJD): only float rounding differs.
        np.testing.assert_allclose(np.array(t[k].eop), [dut1, xp, yp], rtol=0, atol=1e-12)
        d = np.linalg.norm(F.rotate(m_ast, r_j2000) - F.rotate(ours[k], r_j2000), axis=1)
        worst.append(float(d.max()))
        if kind == "GCRS":
            # Rotation about the pole: 1 mas ≙ 67 µs of UT1; a UT1 or leap-second slip shows here.
            dm = m_ast @ ours[k].T
            assert abs(0.5 * (dm[0, 1] - dm[1, 0])) < 1.0 * MAS_RAD, iso
    print(kind, dict(zip(EPOCHS, np.round(worst, 3), strict=True)))
    assert max(worst) <= LIMIT_M[kind], worst


def test_state_velocity_agrees_with_astropy(ts: Timescale, astropy_offline: object) -> None:
    import astropy.units as u
    from astropy.coordinates import GCRS, ITRS, CartesianDifferential, CartesianRepresentation
    from astropy.time import Time as ATime

    r = np.array([[7.0e6, 0.0, 0.0], [0.0, 4.0e6, 5.7e6]])
    v = np.array([[0.0, 7.5e3, 0.5e3], [-7.5e3, 100.0, 0.0]])
    for iso in ("1980-02-02T00:00:00Z", "2000-01-01T12:00:00Z"):
        at = ATime(iso.rstrip("Z"), scale="utc")
        rep = CartesianRepresentation(r.T * u.m, differentials=CartesianDifferential(v.T * u.m / u.s))
        itrs = GCRS(rep, obstime=at).transform_to(ITRS(obstime=at))
        ro, vo = F.j2000_to_itrf_state(ts.from_iso(iso), r, v)
        # 25 mas of pole × 7.5 km/s ≈ 1e-3 m/s, plus ~1e-4 m/s of neglected rates.
        assert np.max(np.linalg.norm(itrs.cartesian.xyz.to_value(u.m).T - ro, axis=1)) < 2.0
        assert np.max(np.linalg.norm(itrs.velocity.d_xyz.to_value(u.m / u.s).T - vo, axis=1)) < 2e-3


# ----------------------------------------------------------------------------- geodetic / spherical


def test_geodetic_round_trip() -> None:
    rng = np.random.default_rng(3)
    lat = np.concatenate([rng.uniform(-np.pi / 2, np.pi / 2, 2000), [np.pi / 2, -np.pi / 2, 0.0]])
    lon = rng.uniform(-np.pi, np.pi, lat.size)
    h = np.concatenate([rng.uniform(-5e3, 4.0e7, 2000), [1.0e5, 7.0e5, 0.0]])
    r = F.itrf_from_geodetic(lat, lon, h)
    assert r.shape == (lat.size, 3)
    lat2, lon2, h2 = F.geodetic_from_itrf(r)
    assert np.max(np.abs(h2 - h)) < 1e-3
    assert np.max(np.abs(lat2 - lat)) < 1e-10  # 1e-10 rad ≈ 0.6 mm on the ground
    off_pole = np.abs(lat) < np.pi / 2 - 1e-6
    dl = np.angle(np.exp(1j * (lon2 - lon)))[off_pole]
    assert np.max(np.abs(dl)) < 1e-12
    # Independent: ERFA's gc2gd (Fukushima's method) on the same points.
    e, p, hh = erfa.gc2gd(1, r)
    np.testing.assert_allclose(lat2, p, atol=1e-11)
    np.testing.assert_allclose(h2, hh, atol=1e-3)


def test_geodetic_known_points() -> None:
    lat, lon, h = F.geodetic_from_itrf(np.array([WGS84_A_M, 0.0, 0.0]))
    assert abs(float(lat)) < 1e-15 and abs(float(lon)) < 1e-15 and abs(float(h)) < 1e-6
    lat, _, h = F.geodetic_from_itrf(np.array([0.0, 0.0, 7.0e6]))
    assert float(lat) == pytest.approx(np.pi / 2) and abs(float(h) - (7.0e6 - 6356752.314245)) < 1e-3
    # Vallado, Fundamentals of Astrodynamics (4th ed.), Example 3-3: r = (6524.834, 6862.875,
    # 6448.296) km → φ_gd = 34.352496°, λ = 46.4464°, h = 5085.22 km (printed digits; his
    # iteration stops at ~1e-6°).
    lat, lon, h = F.geodetic_from_itrf(np.array([6524.834e3, 6862.875e3, 6448.296e3]))
    assert abs(np.degrees(float(lat)) - 34.352496) < 2e-6
    assert abs(np.degrees(float(lon)) - 46.4464) < 1e-4
    assert abs(float(h) / 1e3 - 5085.22) < 0.01


def test_spherical_from_itrf() -> None:
    r = np.array([[0.0, 0.0, 7.0e6], [0.0, 7.0e6, 0.0], [-1.0, -1.0, -np.sqrt(2.0)]])
    rr, colat, lon = F.spherical_from_itrf(r)
    np.testing.assert_allclose(rr, [7.0e6, 7.0e6, 2.0])
    np.testing.assert_allclose(colat, [0.0, np.pi / 2, 3 * np.pi / 4], atol=1e-15)
    np.testing.assert_allclose(lon[1:], [np.pi / 2, -3 * np.pi / 4], atol=1e-15)
    r1, c1, l1 = F.spherical_from_itrf(r[1])
    assert np.shape(r1) == () and float(l1) == pytest.approx(np.pi / 2)

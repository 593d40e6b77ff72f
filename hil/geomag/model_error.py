"""The error of a main-field model, as a model: a σ per degree of its Gauss coefficients.

An onboard filter flies an IGRF generation that was published before the flight; the true field has
moved on.  How far, per degree n, is measured here from the IGRF series itself (the vendored files,
``hil/data/igrf``; docs/field-model-error.md):

* **After the generation's newest main-field epoch** T_g (the column before its forecast), the
  generation predicts ``main field + Δt × SV``.  For every generation of the satellite era, IGRF3
  (1981) to IGRF13 (2019), the prediction at T_g + Δt, Δt = 0, 1, …, 5 yr, is compared with the
  newest generation (:data:`REFERENCE_GENERATION`, IGRF14: definitive DGRF models to 2020, linear
  between its 5-yearly epochs).  Per degree, the mean square difference over the 2n + 1 coefficients
  and over the generations is fitted in two steps (σ_MF² the mean at Δt = 0 over the generations
  with a provisional main field; then σ_SV² by least squares in Δt² on what remains)::

      σ_n(Δt)² = σ_MF,n² + (σ_SV,n Δt)²

  (σ_MF the error of a provisional main field at its epoch, σ_SV that of the secular variation, nT
  and nT/yr).  A generation whose newest main field is definitive (released two or more years after
  its epoch, :data:`RELEASE_YEAR`: IGRF9's DGRF 2000) has no σ_MF term and adds only to σ_SV; a
  generation whose coefficients repeat another's counts once.  IGRF1 and IGRF2 (before satellite
  surveys) are left out.
* **Inside the definitive span** (t ≤ T_g) the model interpolates 5-yearly definitive models
  linearly; its error is that of the interpolation.  For a coefficient with secular acceleration ä
  the error at s years into a 5-yr interval is ä s (5 − s) / 2 (RMS over the interval
  ä · 25 / (2√30) yr², ``sigma_interp_nT``): zero at the model epochs, largest mid-interval
  (:func:`interpolation_shape`); ä is taken from the second differences of IGRF14's DGRF models
  1965–2020.  Before a *provisional* newest main field its error enters with the interpolation
  weight of that epoch, w = 1 + (t − T_g)/5 yr.  After T_g only σ_MF (provisional) and the secular
  variation's σ_SV Δt are left.
* **A degree the model does not carry** (IGRF3 to IGRF8, and every generation's DGRFs to 1995, stop at
  degree 10; the files hold zeros above) is missing whole: its σ is the field's own RMS coefficient of
  that degree (:func:`omission_sigma_nT`).  The fit above uses a degree only where both the generation
  and the reference carry it.

What a σ per coefficient means for the scalar measurement |B| at radius r: with independent
coefficients of σ_n, the field of degree n has a mean square radial part (n+1)² σ_n² (a/r)^{2n+4} and a
horizontal part n(n+1) σ_n² (a/r)^{2n+4} (the Lowes–Mauersberger split); |B| sees the part along the
main field, whose inclination I follows the dipole, tan I = 2 cot θ_m (:func:`magnitude_sigma_nT`,
averaged over a circular orbit of inclination i to the dipole axis).

    >>> from hil.geomag.model_error import coefficient_sigma_nT
    >>> s = coefficient_sigma_nT("IGRF8", 2002.0)      # σ per degree n = 0…13 (index 0 unused), nT
    >>> bool(s[1] > s[5] > 0.0)
    True
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

from hil.errors import ConfigError
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M

__all__ = ["POPULATION", "REFERENCE_GENERATION", "RELEASE_YEAR", "carried_degrees", "coefficient_sigma_nT",
           "correlation_time_s", "degree_error_table", "equivalent_white_sigma_nT", "fit_rotation_rad",
           "forecast_rotation_rad", "interpolation_shape", "magnitude_sigma_nT",
           "magnitude_variance_by_degree_nT2", "main_field_is_definitive", "newest_main_field_epoch",
           "omission_sigma_nT", "rotation_derivative", "rotation_sigma_rad"]

FloatArray = NDArray[np.float64]

#: The generation taken as the truth of the older ones.
REFERENCE_GENERATION = "IGRF14"
#: The generations whose forecasts make the statistics (the satellite era).
POPULATION: tuple[str, ...] = tuple(f"IGRF{k}" for k in range(3, 14))
#: Δt at which each forecast is compared, yr.
_DT_YR = np.arange(6.0)
#: Year each generation was released (the IGRF publications).  A generation's newest main field is
#: definitive when it was released two or more years after that epoch (IGRF9: DGRF 2000, released 2003).
RELEASE_YEAR: dict[str, float] = {
    "IGRF1": 1969.0, "IGRF2": 1975.0, "IGRF3": 1981.0, "IGRF4": 1985.0, "IGRF5": 1990.0, "IGRF6": 1995.0,
    "IGRF7": 1999.0, "IGRF8": 2000.0, "IGRF9": 2003.0, "IGRF10": 2005.0, "IGRF11": 2010.0, "IGRF12": 2014.0,
    "IGRF13": 2019.0, "IGRF14": 2024.0,
}
#: Highest degree of the error model (IGRF's).
NMAX = 13
#: The DGRF epochs whose second differences give the interpolation error, decimal years.
_DGRF_EPOCHS = np.arange(1965.0, 2020.01, 5.0)


def main_field_is_definitive(name: str) -> bool:
    """Whether generation ``name``'s newest main field is definitive (:data:`RELEASE_YEAR`)."""
    return RELEASE_YEAR.get(name, -math.inf) - newest_main_field_epoch(name) >= 2.0


def newest_main_field_epoch(name: str) -> float:
    """T_g of a generation: the epoch of its newest main-field model (the column before its forecast),
    decimal years."""
    from hil.geomag.shc import load_generation

    return float(load_generation(name).epochs_yr[-2])


def _rms_by_degree(dg: FloatArray, dh: FloatArray) -> FloatArray:
    """(NMAX + 1,) mean square per coefficient of degree n (index 0 unused; 0 above the arrays' degree)."""
    out = np.zeros(NMAX + 1)
    for n in range(1, min(NMAX + 1, dg.shape[0])):
        d = np.concatenate([dg[n, : n + 1], dh[n, 1 : n + 1]])
        out[n] = float(np.mean(d**2))
    return out


@functools.lru_cache(maxsize=1)
def degree_error_table() -> dict[str, FloatArray]:
    """The fitted error model (module docstring): ``{"sigma_mf_nT", "sigma_sv_nT_yr", "sigma_interp_nT"}``,
    each (NMAX + 1,) with index n = degree (index 0 unused, 0)."""
    from hil.geomag.shc import load_generation

    ref = load_generation(REFERENCE_GENERATION)
    seen: list[FloatArray] = []
    rows_dt: list[float] = []
    rows_prov: list[float] = []
    rows_ms: list[FloatArray] = []
    power: list[FloatArray] = []
    for name in POPULATION:
        m = load_generation(name)
        key = np.concatenate([m.g[:, :, -2].ravel(), m.h[:, :, -2].ravel(), m.g[:, :, -1].ravel()])
        if any(k.shape == key.shape and np.array_equal(k, key) for k in seen):
            continue
        seen.append(key)
        t0 = float(m.epochs_yr[-2])
        g0, h0 = m.coefficients(t0)
        carried = carried_degrees(g0, h0)
        power.append(np.where(carried, _rms_by_degree(g0, h0), np.nan))
        for dt in _DT_YR:
            g1, h1 = m.coefficients(t0 + dt)
            g2, h2 = ref.coefficients(t0 + dt)
            n1 = min(g1.shape[0], g2.shape[0])
            rows_dt.append(float(dt))
            rows_prov.append(0.0 if main_field_is_definitive(name) else 1.0)
            ms_row = _rms_by_degree(g1[:n1, :n1] - g2[:n1, :n1], h1[:n1, :n1] - h2[:n1, :n1])
            # a degree informs the fit only where both models carry it; a degree the generation leaves
            # out is its omission error (:func:`omission_sigma_nT`), not a forecast error
            rows_ms.append(np.where(carried & carried_degrees(g2, h2), ms_row, np.nan))
    dt_arr = np.asarray(rows_dt)
    ms = np.asarray(rows_ms)
    mf = np.zeros(NMAX + 1)
    sv = np.zeros(NMAX + 1)
    prov = np.asarray(rows_prov)
    for n in range(1, NMAX + 1):
        ok = np.isfinite(ms[:, n])
        at0 = ok & (dt_arr == 0.0) & (prov == 1.0)
        mf2 = float(np.mean(ms[at0, n])) if at0.any() else 0.0
        later = ok & (dt_arr > 0.0)
        resid = ms[later, n] - prov[later] * mf2
        d2 = dt_arr[later] ** 2
        sv2 = max(float(resid @ d2) / float(d2 @ d2), 0.0) if later.any() else 0.0
        mf[n], sv[n] = math.sqrt(mf2), math.sqrt(sv2)
    # interpolation error inside the definitive span: second differences of the reference's DGRFs, of
    # the degrees all three models of a difference carry (the DGRFs before 2000 stop at degree 10)
    acc_sum = np.zeros(NMAX + 1)
    acc_n = np.zeros(NMAX + 1)
    cs = [ref.coefficients(float(t)) for t in _DGRF_EPOCHS]
    for k in range(1, len(cs) - 1):
        dg = (cs[k + 1][0] - 2.0 * cs[k][0] + cs[k - 1][0]) / 25.0
        dh = (cs[k + 1][1] - 2.0 * cs[k][1] + cs[k - 1][1]) / 25.0
        both = carried_degrees(*cs[k - 1]) & carried_degrees(*cs[k]) & carried_degrees(*cs[k + 1])
        acc_sum += np.where(both, _rms_by_degree(dg, dh), 0.0)
        acc_n += both
    acc = np.sqrt(np.divide(acc_sum, acc_n, out=np.zeros(NMAX + 1), where=acc_n > 0))
    interp = acc * 25.0 / (2.0 * math.sqrt(30.0))
    pw = np.asarray(power)
    field_rms = np.zeros(NMAX + 1)
    for n in range(1, NMAX + 1):
        vals = pw[np.isfinite(pw[:, n]), n]
        field_rms[n] = math.sqrt(float(np.mean(vals))) if vals.size else 0.0
    out = {"sigma_mf_nT": mf, "sigma_sv_nT_yr": sv, "sigma_interp_nT": interp, "field_rms_nT": field_rms}
    for v in out.values():
        v.setflags(write=False)
    return out


def coefficient_sigma_nT(model: str, decimal_year: float) -> FloatArray:
    """σ per Gauss coefficient of each degree of field model ``model`` (an IGRF generation) at
    ``decimal_year``, nT: (NMAX + 1,), index n = degree, index 0 unused (module docstring)."""
    from hil.geomag.shc import available_generations

    if model not in available_generations():
        raise ConfigError(f"field model {model!r}: no error model (allowed: IGRF generations)",
                          key="filter.field_model")
    tab = degree_error_table()
    t_g = newest_main_field_epoch(model)
    dt = float(decimal_year) - t_g
    mf = 0.0 if main_field_is_definitive(model) else 1.0
    if dt < 0.0:  # interpolating towards the newest main field, weight w of that epoch
        w = mf * max(0.0, 1.0 + dt / 5.0)
        var = ((interpolation_shape(decimal_year) * tab["sigma_interp_nT"]) ** 2
               + (w * tab["sigma_mf_nT"]) ** 2)
    else:
        var = (mf * tab["sigma_mf_nT"]) ** 2 + (tab["sigma_sv_nT_yr"] * dt) ** 2
    return np.asarray(np.sqrt(var + omission_sigma_nT(model, decimal_year) ** 2), dtype=np.float64)


def carried_degrees(g: FloatArray, h: FloatArray) -> NDArray[np.bool_]:
    """(NMAX + 1,) whether a model ``g``, ``h`` carries degree n (any nonzero coefficient; index 0 False).
    The vendored files hold every generation to degree 13; the models before 2000 stop at degree 10
    and hold zeros above."""
    out = np.zeros(NMAX + 1, dtype=bool)
    for n in range(1, min(NMAX + 1, g.shape[0])):
        out[n] = bool(np.any(g[n, : n + 1]) or np.any(h[n, 1 : n + 1]))
    return out


def omission_sigma_nT(model: str, decimal_year: float) -> FloatArray:
    """σ per coefficient of the degrees field model ``model`` leaves out at ``decimal_year``, nT (NMAX + 1,):
    a degree the model does not carry is missing whole, so its error is the field's own RMS coefficient
    of that degree (the mean square over the generations that carry it, at their newest main-field
    epochs: ``degree_error_table()["field_rms_nT"]``, 0 at index 0); 0 for the degrees it carries.  IGRF3
    to IGRF8 stop at degree 10: their degrees 11–13 miss 1.68, 0.93 and 0.63 nT per coefficient."""
    from hil.geomag.shc import load_generation

    g, h = load_generation(model).coefficients(float(decimal_year), max_extrapolation_yr=math.inf)
    return np.where(carried_degrees(g, h), 0.0, degree_error_table()["field_rms_nT"])


def interpolation_shape(decimal_year: float) -> float:
    """The linear interpolation's error at ``decimal_year`` over its RMS across the 5-yearly interval:
    s (5 − s) / (25 / √30), s = years since the last model epoch (a multiple of 5).  Zero at the epochs,
    where the definitive models are the field; √30/4 ≈ 1.37 mid-interval."""
    s = float(decimal_year) - 5.0 * math.floor(float(decimal_year) / 5.0)
    return s * (5.0 - s) * math.sqrt(30.0) / 25.0


def magnitude_variance_by_degree_nT2(sigma_by_degree_nT: FloatArray, radius_m: float,
                                     inclination_deg: float, vector: bool = False) -> FloatArray:
    """Variance of the error of |B| contributed by each degree n (index n), nT², at ``radius_m`` on a
    circular orbit of ``inclination_deg`` (to the dipole axis), mean over the orbit (module docstring).
    ``vector``: that of one Cartesian component instead (a third of the radial plus horizontal parts)."""
    s = np.asarray(sigma_by_degree_nT, dtype=np.float64)
    if vector:
        ratio = IGRF_REFERENCE_RADIUS_M / float(radius_m)
        n = np.arange(s.size, dtype=np.float64)
        var = s**2 * ratio ** (2.0 * n + 4.0) * ((n + 1.0) ** 2 + n * (n + 1.0)) / 3.0
        var[0] = 0.0
        return np.asarray(var, dtype=np.float64)
    # dipole inclination along the orbit: cos θ_m = sin i sin u; sin² I = 4 cos²θ / (1 + 3 cos²θ)
    u = np.linspace(0.0, 2.0 * math.pi, 361)[:-1]
    c2 = (math.sin(math.radians(inclination_deg)) * np.sin(u)) ** 2
    sin2_i = float(np.mean(4.0 * c2 / (1.0 + 3.0 * c2)))
    ratio = IGRF_REFERENCE_RADIUS_M / float(radius_m)
    n = np.arange(s.size, dtype=np.float64)
    var = s**2 * ratio ** (2.0 * n + 4.0) * (sin2_i * (n + 1.0) ** 2 + (1.0 - sin2_i) * n * (n + 1.0) / 2.0)
    var[0] = 0.0
    return np.asarray(var, dtype=np.float64)


def magnitude_sigma_nT(sigma_by_degree_nT: FloatArray, radius_m: float, inclination_deg: float,
                       degrees: range | None = None, vector: bool = False) -> float:
    """1σ of the error of |B| at ``radius_m`` on a circular orbit of ``inclination_deg`` (to the dipole
    axis) from independent coefficient errors ``sigma_by_degree_nT`` (index = degree) over ``degrees``
    (default 1…NMAX), nT, RMS over the orbit (module docstring); ``vector``: of one field component."""
    var = magnitude_variance_by_degree_nT2(sigma_by_degree_nT, radius_m, inclination_deg, vector)
    degs = [n for n in (range(1, var.size) if degrees is None else degrees) if 1 <= n < var.size]
    return math.sqrt(float(np.sum(var[degs]))) if degs else 0.0


def correlation_time_s(degree: int | FloatArray, period_s: float) -> FloatArray:
    """Integral time scale of the error of degree n seen along an orbit of period ``period_s``, s: the
    error's correlation over an arc ψ is P_n(cos ψ) ≈ J₀((n + ½)ψ), whose integral over its first lobe is
    1.47 / (n + ½) rad, flown at the mean motion 2π / period."""
    n = np.asarray(degree, dtype=np.float64)
    return np.asarray(1.47 / (n + 0.5) * float(period_s) / (2.0 * math.pi), dtype=np.float64)


def equivalent_white_sigma_nT(sigma_by_degree_nT: FloatArray, radius_m: float, inclination_deg: float,
                              degrees: range, period_s: float, sample_interval_s: float,
                              vector: bool = False) -> float:
    """1σ of a *white* measurement noise that carries the along-track correlated |B| error of
    ``degrees`` as a filter sees it, nT: per degree the variance times (1 + ρ)/(1 − ρ), ρ = exp(−Δt/τ_n)
    the correlation of consecutive samples (τ_n :func:`correlation_time_s`, Δt the sample interval).
    That factor is the variance of an average of correlated samples relative to independent ones: a
    filter that took the error as white would count each correlation time's samples as independent.
    ``vector``: of one field component."""
    var = magnitude_variance_by_degree_nT2(sigma_by_degree_nT, radius_m, inclination_deg, vector)
    degs = np.asarray([n for n in degrees if 1 <= n < var.size], dtype=np.int64)
    if degs.size == 0:
        return 0.0
    rho = np.exp(-float(sample_interval_s) / correlation_time_s(degs.astype(np.float64), period_s))
    return math.sqrt(float(np.sum(var[degs] * (1.0 + rho) / (1.0 - rho))))


def rotation_derivative(g: FloatArray, h: FloatArray, n_min: int = 1) -> tuple[FloatArray, FloatArray]:
    """∂(g, h)/∂ψ of a field rotated east about the ITRF z axis by ψ (rad), for the degrees ≥ ``n_min``
    (0 below): ``g_nm cos mψ − h_nm sin mψ``, ``h_nm cos mψ + g_nm sin mψ`` give ``(−m h_nm, m g_nm)``
    at ψ = 0, nT/rad, the shapes of ``g``, ``h``."""
    m = np.arange(g.shape[1], dtype=np.float64)[None, :]
    keep = (np.arange(g.shape[0]) >= int(n_min))[:, None]
    return np.where(keep, -m * h, 0.0), np.where(keep, m * g, 0.0)


def rotation_sigma_rad(g: FloatArray, h: FloatArray, sigma_by_degree_nT: FloatArray, n_min: int) -> float:
    """1σ of the rotation ψ about the ITRF z axis (rad) that the coefficient errors of the degrees ≥
    ``n_min`` hold, with independent errors of ``sigma_by_degree_nT`` (index = degree) on the model
    ``g``, ``h``: the variance of the least-squares ψ fitted to such an error along
    :func:`rotation_derivative` d, ``1 / (dᵀ Σ⁻¹ d)`` (0 when nothing rotates).  A rotation of the
    field is a rotation of the orbit's node (and, near the equator, of its along-track position): the
    scalar field cannot tell the two apart, so this much of the field error is an orbit error of the
    same size."""
    dg, dh = rotation_derivative(g, h, n_min)
    n = min(dg.shape[0], int(np.asarray(sigma_by_degree_nT).size))
    info = 0.0
    for k in range(max(int(n_min), 1), n):
        if sigma_by_degree_nT[k] > 0.0:
            d2 = float(np.sum(dg[k, : k + 1] ** 2) + np.sum(dh[k, : k + 1] ** 2))
            info += d2 / sigma_by_degree_nT[k] ** 2
    return 1.0 / math.sqrt(info) if info > 0.0 else 0.0


def fit_rotation_rad(g: FloatArray, h: FloatArray, g_ref: FloatArray, h_ref: FloatArray,
                     sigma_by_degree_nT: FloatArray, n_min: int = 1, n_max: int = NMAX
                     ) -> tuple[float, float]:
    """``(ψ, σ_ψ)``, rad: the rotation east about the ITRF z axis of the field ``g_ref``, ``h_ref`` that
    best fits the difference ``(g, h) − (g_ref, h_ref)`` over degrees ``n_min``–``n_max``, and its σ
    were that difference independent per coefficient with ``sigma_by_degree_nT`` (index = degree).

    Weighted least squares along :func:`rotation_derivative` d of the reference, weights σ_n⁻²:
    ψ = dᵀ Σ⁻¹ e / dᵀ Σ⁻¹ d, σ_ψ = (dᵀ Σ⁻¹ d)^(−1/2) (:func:`rotation_sigma_rad` for those degrees)."""
    top = min(int(n_max), g.shape[0] - 1, g_ref.shape[0] - 1, int(np.asarray(sigma_by_degree_nT).size) - 1)
    k = top + 1
    s_psi = rotation_sigma_rad(g_ref[:k, :k], h_ref[:k, :k], np.asarray(sigma_by_degree_nT)[:k], int(n_min))
    if s_psi <= 0.0:
        return 0.0, 0.0
    dg, dh = rotation_derivative(g_ref, h_ref, int(n_min))
    num = 0.0  # dᵀ Σ⁻¹ e
    for n in range(max(int(n_min), 1), k):
        if sigma_by_degree_nT[n] > 0.0:
            e_dot_d = float(np.sum(dg[n, : n + 1] * (g[n, : n + 1] - g_ref[n, : n + 1]))
                            + np.sum(dh[n, : n + 1] * (h[n, : n + 1] - h_ref[n, : n + 1])))
            num += e_dot_d / sigma_by_degree_nT[n] ** 2
    return float(num) * s_psi**2, s_psi


def forecast_rotation_rad(model: str, dt_yr: float, n_min: int = 1, n_max: int = 10) -> tuple[float, float]:
    """:func:`fit_rotation_rad` of generation ``model``'s forecast ``dt_yr`` years after its newest main
    field against :data:`REFERENCE_GENERATION` at that date, with the model's own σ
    (:func:`coefficient_sigma_nT`): ψ rotates the reference onto the forecast, so ψ > 0 means the
    forecast lies east of the field (it predicted too little westward drift).  ψ well outside ±σ_ψ
    means an error coherent across coefficients, which independent ones are not."""
    from hil.geomag.shc import load_generation

    t = newest_main_field_epoch(model) + float(dt_yr)
    g1, h1 = load_generation(model).coefficients(t, max_extrapolation_yr=math.inf)
    g2, h2 = load_generation(REFERENCE_GENERATION).coefficients(t)
    return fit_rotation_rad(g1, h1, g2, h2, coefficient_sigma_nT(model, t), n_min, n_max)

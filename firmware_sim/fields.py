"""The truth's magnetic field: main field plus the unmodelled pieces of the MAGSAT-like case.

B_true(r, t) = B_main + B_crust + B_ext (ITRF, at the truth position), and in the body frame the
sensor adds an orbital-period fluctuation and step jumps (see :mod:`firmware_sim.sensor`).  Every
piece is a pure function of arrays and a ``numpy.random.Generator``; :class:`TruthField` builds
them from the scenario with one seeded stream per piece (:data:`STREAMS`), so switching one piece
on or off never moves the random numbers of another.

Main field
    ``IGRFModel(truth.field_model, nmax = the file's 13)``; the epoch picks the model in the
    generation file (IGRF14 at 1980.09 → DGRF1980 + (t − 1980)/5 · (DGRF1985 − DGRF1980), degree 10
    by construction of those epochs).  Over an arc the coefficients are linear in time (the SHC
    rule between two epochs), so B(r, t) = B(r; g_a) + w (B(r; g_b) − B(r; g_a)) with g_a, g_b the
    coefficients at the first and last sample and w the fraction of the arc: two syntheses, exact
    unless the arc crosses an epoch node of the file (then the error is the node's kink, ≤ 0.1 nT
    per day).

Crustal field (``truth.crustal_field``)
    Random Schmidt Gauss coefficients g_n^m, h_n^m for n = 14 … 45 (:data:`CRUSTAL_DEGREES`),
    zero mean, variance σ_n² = R₀ / ((n+1)(2n+1)) so that the Lowes–Mauersberger spectrum at the
    reference sphere, R_n = (n+1) Σ_m (g² + h²), is flat (white) in expectation — the crustal
    spectrum is roughly flat at the Earth's surface for 15 ≲ n ≲ 100 (Langel & Hinze 1998).  At the
    orbit, R_n(r) = R_n (a/r)^(2n+4) falls off fast, so n ≈ 14–25 dominate at 350–580 km.  The
    scale R₀ is chosen so that the RMS of the *scalar* crustal contribution along the arc,
    B_crust · B̂_main, equals ``crustal_amplitude_nT`` (that is what a scalar magnetometer sees).
    The :mod:`hil.geomag.igrf` kernels take any degree: (46, 46) coefficient arrays at nmax = 45
    (checked against an independent Legendre-function synthesis in tests/test_sensor.py).

External field (``truth.external_field``)
    A ring-current-like uniform field along the geomagnetic dipole axis d̂ = −(g11, h11, g10)/|·|
    (the boreal geomagnetic pole of the main model at the epoch), southward at the Earth when
    active (Dst < 0):  B_e = −q(t) d̂, i.e. the external Gauss coefficient q₁⁰ in dipole
    coordinates.  q(t) = A · ½(1 − cos(2π t / P + φ)) + x(t): a storm-like build-up and recovery of
    amplitude A = ``external_amplitude_nT`` and period P = ``external_period_h`` with a random phase
    φ, plus a seeded random walk x(t) with a restoring time (first-order Gauss–Markov, correlation
    time P/4, stationary σ = 0.3 A, so it wanders but does not drift away).  Plus the field induced
    in the conducting Earth: an internal dipole g' = Q q with Q = :data:`INDUCTION_RATIO` (0.3,
    Q ≈ 0.27–0.3 for periods of hours to days), B_i = Q q (a/r)³ (3 (d̂·r̂) r̂ − d̂) — it enhances the
    horizontal and reduces the vertical disturbance, as observed.

Orbital-period fluctuation (``truth.orbital_fluctuation_nT``, body frame)
    b_k(t) = F sin(2π t / T_orb + φ_k) on each body axis k with independent random phases; F the
    amplitude, T_orb the two-body period of the initial state.  In a nadir attitude the body frame
    is locked to the orbit, so this stands for the once-per-orbit disturbance of the polar passes.

Jumps (``truth.jumps_per_day``, ``truth.jump_size_nT``, body frame)
    A Poisson number of events over the arc (rate λ per day), start times uniform, each a step of
    N(0, S²) nT on one random body axis that persists for a random duration, uniform in
    [:data:`JUMP_MIN_DURATION_S`, :data:`JUMP_MAX_DURATION_S`] (2–30 minutes), then goes away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.geomag.external import dipole_axis_itrf  # a definition (d̂ = −(g₁¹, h₁¹, g₁⁰)/|·|), not a model
from hil.geomag.igrf import IGRFModel, field_itrf_nT
from hil.physics.constants import IGRF_REFERENCE_RADIUS_M
from hil.scenario import Scenario

__all__ = [
    "STREAMS",
    "CRUSTAL_DEGREES",
    "INDUCTION_RATIO",
    "Jump",
    "FieldPieces",
    "TruthField",
    "main_field_itrf_nT",
    "crustal_coefficients",
    "crustal_field_itrf_nT",
    "dipole_axis_itrf",
    "external_amplitude_nT",
    "external_field_itrf_nT",
    "orbital_fluctuation_body_nT",
    "draw_jumps",
    "jumps_body_nT",
    "rng_for",
]

FloatArray = NDArray[np.float64]

#: Random stream numbers: ``numpy.random.default_rng([sensor.seed, STREAMS[name]])``.
STREAMS: dict[str, int] = {"noise": 0, "attitude": 1, "crustal": 2, "external": 3, "jumps": 4, "orbital": 5}
#: Degrees of the random crustal field (first, last).
CRUSTAL_DEGREES = (14, 45)
#: Ratio Q of the induced internal to the external dipole coefficient.
INDUCTION_RATIO = 0.3
#: Random walk of the external field: stationary σ as a fraction of the amplitude, and correlation
#: time as a fraction of the period.
EXTERNAL_WALK_SIGMA_FRACTION = 0.3
EXTERNAL_WALK_TAU_FRACTION = 0.25
#: Duration range of a jump, s.
JUMP_MIN_DURATION_S = 120.0
JUMP_MAX_DURATION_S = 1800.0
_A_M = IGRF_REFERENCE_RADIUS_M


def rng_for(seed: int, stream: str) -> np.random.Generator:
    """The seeded generator of one random piece (``STREAMS``), independent of the others."""
    return np.random.default_rng([int(seed), STREAMS[stream]])


# --------------------------------------------------------------------------------------------------
# main field
# --------------------------------------------------------------------------------------------------


def main_field_itrf_nT(model: IGRFModel, r_itrf_m: ArrayLike, decimal_year: ArrayLike) -> FloatArray:
    """Main field (nT, ITRF axes) at ITRF positions (m) and decimal years, shapes (N, 3) and (N,).

    Coefficients linear in time over the arc (module docstring): two syntheses, at the first and
    last decimal year, blended per point.
    """
    r = np.asarray(r_itrf_m, dtype=np.float64).reshape(-1, 3)
    y = np.asarray(decimal_year, dtype=np.float64).reshape(-1)
    ya, yb = float(y.min()), float(y.max())
    ba = model.field_itrf_nT(r, ya)
    if yb == ya:
        return np.asarray(ba)
    bb = model.field_itrf_nT(r, yb)
    w = ((y - ya) / (yb - ya))[:, None]
    return np.asarray(ba + w * (bb - ba))


# --------------------------------------------------------------------------------------------------
# crustal field
# --------------------------------------------------------------------------------------------------


def crustal_coefficients(rng: np.random.Generator, nmin: int = CRUSTAL_DEGREES[0],
                         nmax: int = CRUSTAL_DEGREES[1]) -> tuple[FloatArray, FloatArray]:
    """Random Gauss coefficients (g, h), each (nmax+1, nmax+1), zero below degree ``nmin``.

    g_n^m, h_n^m ~ N(0, 1/((n+1)(2n+1))) nT², so E[R_n] = 1 nT² at r = a for every n (flat
    Lowes–Mauersberger spectrum of unit scale); h_n^0 = 0.  Drawn as two full (nmax+1)² normal arrays
    in one call each (the draw does not depend on nmin).
    """
    k = nmax + 1
    zg = rng.standard_normal((k, k))
    zh = rng.standard_normal((k, k))
    n = np.arange(k)[:, None] * np.ones((1, k))
    m = np.arange(k)[None, :] * np.ones((k, 1))
    sigma = np.where((n >= nmin) & (m <= n), 1.0 / np.sqrt((n + 1.0) * (2.0 * n + 1.0)), 0.0)
    g = zg * sigma
    h = np.where(m > 0, zh * sigma, 0.0)
    return np.ascontiguousarray(g), np.ascontiguousarray(h)


def crustal_field_itrf_nT(r_itrf_m: ArrayLike, g: ArrayLike, h: ArrayLike) -> FloatArray:
    """Crustal field (nT, ITRF axes) of coefficients (g, h) at ITRF positions (m), (N, 3)."""
    ga = np.asarray(g, dtype=np.float64)
    return field_itrf_nT(np.asarray(r_itrf_m, dtype=np.float64).reshape(-1, 3), ga, h, ga.shape[0] - 1)


def lowes_spectrum_nT2(g: ArrayLike, h: ArrayLike, r_m: float = _A_M) -> FloatArray:
    """Lowes–Mauersberger spectrum R_n(r) = (n+1) (a/r)^(2n+4) Σ_m (g_n^m² + h_n^m²), nT², (nmax+1,)."""
    ga, ha = np.asarray(g, dtype=np.float64), np.asarray(h, dtype=np.float64)
    n = np.arange(ga.shape[0], dtype=np.float64)
    return np.asarray((n + 1.0) * (_A_M / r_m) ** (2 * n + 4) * np.sum(ga**2 + ha**2, axis=1))


# --------------------------------------------------------------------------------------------------
# external field
# --------------------------------------------------------------------------------------------------


def external_amplitude_nT(t_s: ArrayLike, amplitude_nT: float, period_s: float,
                          rng: np.random.Generator) -> FloatArray:
    """q(t) = A ½(1 − cos(2π t/P + φ)) + x(t), nT, at times ``t_s`` (N,) (module docstring).

    x is a first-order Gauss–Markov process (exact discretisation on the given times):
    x_{k+1} = e^{−Δt/τ} x_k + σ √(1 − e^{−2Δt/τ}) ξ_k, x_0 ~ N(0, σ²), τ = P/4, σ = 0.3 A.
    Draws: φ, then x_0 and the ξ_k in one call.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    phase = rng.uniform(0.0, 2.0 * math.pi)
    xi = rng.standard_normal(t.shape[0])
    sigma = EXTERNAL_WALK_SIGMA_FRACTION * amplitude_nT
    tau = EXTERNAL_WALK_TAU_FRACTION * period_s
    phi = np.exp(-np.diff(t) / tau)
    u = np.empty_like(t)
    if t.size:
        u[0] = sigma * xi[0]
        u[1:] = sigma * np.sqrt(1.0 - phi**2) * xi[1:]
    # x_k = φ_k x_{k−1} + u_k, one φ for uniform times (to 1e-12), scalar per time step
    steps = [float(phi[0])] * (t.size - 1) if t.size > 1 and np.allclose(phi, phi[0], rtol=1e-12, atol=0.0) \
        else phi.tolist()
    xs = u.tolist()
    for k in range(1, t.size):
        xs[k] = steps[k - 1] * xs[k - 1] + xs[k]
    x = np.array(xs, dtype=np.float64)
    wave = 0.5 * amplitude_nT * (1.0 - np.cos(2.0 * math.pi * t / period_s + phase))
    return np.asarray(wave + x)


def external_field_itrf_nT(r_itrf_m: ArrayLike, q_nT: ArrayLike, axis_itrf: ArrayLike,
                           induction_ratio: float = INDUCTION_RATIO) -> FloatArray:
    """External uniform field plus its induced internal dipole, nT, ITRF axes, (N, 3).

    B = −q d̂ + Q q (a/r)³ (3 (d̂·r̂) r̂ − d̂)  with q (N,) in nT, d̂ the unit axis (3,), r (N, 3) in m.
    """
    r = np.asarray(r_itrf_m, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q_nT, dtype=np.float64).reshape(-1, 1)
    d = np.asarray(axis_itrf, dtype=np.float64).reshape(1, 3)
    rn = np.linalg.norm(r, axis=1, keepdims=True)
    rh = r / rn
    cos = np.sum(rh * d, axis=1, keepdims=True)
    induced = induction_ratio * q * (_A_M / rn) ** 3 * (3.0 * cos * rh - d)
    return np.asarray(-q * d + induced)


# --------------------------------------------------------------------------------------------------
# body-frame pieces
# --------------------------------------------------------------------------------------------------


def orbital_fluctuation_body_nT(t_s: ArrayLike, amplitude_nT: float, period_s: float,
                                rng: np.random.Generator) -> FloatArray:
    """F sin(2π t/T + φ_k) on each body axis k, independent random phases; (N, 3) nT."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1, 1)
    phases = rng.uniform(0.0, 2.0 * math.pi, 3)
    return np.asarray(amplitude_nT * np.sin(2.0 * math.pi * t / period_s + phases[None, :]))


@dataclass(frozen=True)
class Jump:
    """One step jump: from ``t_start_s`` for ``duration_s`` seconds, ``size_nT`` on body ``axis``."""

    t_start_s: float
    duration_s: float
    axis: int
    size_nT: float


def draw_jumps(duration_s: float, rate_per_day: float, size_nT: float,
               rng: np.random.Generator) -> tuple[Jump, ...]:
    """A Poisson(λ · days) number of jumps, in start-time order (module docstring)."""
    if rate_per_day <= 0.0 or duration_s <= 0.0:
        return ()
    n = int(rng.poisson(rate_per_day * duration_s / 86400.0))
    starts = rng.uniform(0.0, duration_s, n)
    durations = rng.uniform(JUMP_MIN_DURATION_S, JUMP_MAX_DURATION_S, n)
    axes = rng.integers(0, 3, n)
    sizes = rng.normal(0.0, size_nT, n)
    order = np.argsort(starts, kind="stable")
    return tuple(Jump(float(starts[i]), float(durations[i]), int(axes[i]), float(sizes[i])) for i in order)


def jumps_body_nT(t_s: ArrayLike, jumps: tuple[Jump, ...]) -> FloatArray:
    """Sum of the active jumps at times ``t_s`` (N,), body frame, (N, 3) nT."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    out = np.zeros((t.shape[0], 3))
    for j in jumps:  # a handful of events, each applied to all samples at once
        on = (t >= j.t_start_s) & (t < j.t_start_s + j.duration_s)
        out[on, j.axis] += j.size_nT
    return out


# --------------------------------------------------------------------------------------------------
# the scenario's field
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FieldPieces:
    """The field pieces along an arc, (N, 3) nT each.

    ``main_itrf``, ``crustal_itrf``, ``external_itrf`` in ITRF axes (zeros when off);
    ``orbital_body``, ``jumps_body`` in the body frame; ``jumps`` the drawn events;
    ``crustal_scale`` the factor applied to the unit-spectrum coefficients (0 when off).
    """

    main_itrf: FloatArray
    crustal_itrf: FloatArray
    external_itrf: FloatArray
    orbital_body: FloatArray
    jumps_body: FloatArray
    jumps: tuple[Jump, ...] = ()
    crustal_scale: float = 0.0

    @property
    def total_itrf(self) -> FloatArray:
        """main + crustal + external, ITRF axes, nT."""
        return np.asarray(self.main_itrf + self.crustal_itrf + self.external_itrf)

    @property
    def total_body_extra(self) -> FloatArray:
        """orbital fluctuation + jumps, body frame, nT."""
        return np.asarray(self.orbital_body + self.jumps_body)


@dataclass(frozen=True)
class TruthField:
    """The truth field of a scenario (``[truth]``, seeded from ``sensor.seed``)."""

    scenario: Scenario
    model: IGRFModel = field(init=False)

    def __post_init__(self) -> None:
        from hil.geomag.shc import load_generation

        gen = self.scenario.truth.field_model
        object.__setattr__(self, "model", IGRFModel(gen, nmax=load_generation(gen).nmax))

    def describe(self, decimal_year: float | None = None) -> dict[str, object]:
        """What the field generation contains (for the manifest); ``decimal_year`` adds the degree
        of the main-field model at that date (DGRF1980 has degree 10 inside the degree-13 file)."""
        tr = self.scenario.truth
        extra: list[str] = []
        if tr.crustal_field:
            n0, n1 = CRUSTAL_DEGREES
            extra.append(f"crustal n={n0}..{n1} RMS {tr.crustal_amplitude_nT:g} nT")
        if tr.external_field:
            extra.append(f"external ring-current-like A={tr.external_amplitude_nT:g} nT "
                         f"P={tr.external_period_h:g} h"
                         f" + Gauss-Markov walk + induced Q={INDUCTION_RATIO:g}")
        if tr.orbital_fluctuation_nT > 0:
            extra.append(f"orbital-period fluctuation {tr.orbital_fluctuation_nT:g} nT per body axis")
        if tr.jumps_per_day > 0:
            extra.append(f"jumps {tr.jumps_per_day:g}/day of {tr.jump_size_nT:g} nT 1-sigma, 2-30 min")
        main = f"{tr.field_model} (the epoch picks the model), synthesis degree {self.model.nmax}"
        if decimal_year is not None:
            g, h = self.model.coefficients(decimal_year)
            nz = np.flatnonzero(np.any((g != 0.0) | (h != 0.0), axis=1))
            main += f", non-zero to degree {int(nz.max())} at {decimal_year:.4f}"
        return {"main": main, "extra_terms": extra}

    def evaluate(self, t_s: ArrayLike, r_itrf_m: ArrayLike, decimal_year: ArrayLike,
                 orbital_period_s: float) -> FieldPieces:
        """All pieces at the sample times ``t_s`` (N,) s, ITRF positions (N, 3) m, decimal years (N,)."""
        sc = self.scenario
        tr, seed = sc.truth, sc.sensor.seed
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        r = np.asarray(r_itrf_m, dtype=np.float64).reshape(-1, 3)
        y = np.asarray(decimal_year, dtype=np.float64).reshape(-1)
        main = main_field_itrf_nT(self.model, r, y)
        zeros = np.zeros_like(main)
        crust, scale = zeros, 0.0
        if tr.crustal_field and tr.crustal_amplitude_nT > 0:
            g, h = crustal_coefficients(rng_for(seed, "crustal"))
            unit = crustal_field_itrf_nT(r, g, h)
            bhat = main / np.linalg.norm(main, axis=1, keepdims=True)
            rms = float(np.sqrt(np.mean(np.sum(unit * bhat, axis=1) ** 2)))
            scale = tr.crustal_amplitude_nT / rms
            crust = unit * scale
        ext = zeros
        if tr.external_field and tr.external_amplitude_nT > 0:
            g0, h0 = self.model.coefficients(float(y[0]))
            q = external_amplitude_nT(t, tr.external_amplitude_nT, tr.external_period_h * 3600.0,
                                      rng_for(seed, "external"))
            ext = external_field_itrf_nT(r, q, dipole_axis_itrf(g0, h0))
        orb = zeros
        if tr.orbital_fluctuation_nT > 0:
            orb = orbital_fluctuation_body_nT(t, tr.orbital_fluctuation_nT, orbital_period_s,
                                              rng_for(seed, "orbital"))
        jumps = draw_jumps(float(sc.duration_s), tr.jumps_per_day, tr.jump_size_nT, rng_for(seed, "jumps"))
        jb = jumps_body_nT(t, jumps) if jumps else zeros
        return FieldPieces(main, crust, ext, orb, jb, jumps, scale)

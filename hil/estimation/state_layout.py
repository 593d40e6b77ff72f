"""Where each quantity sits in the orbit filter's state and process-noise vectors.

State (paper eqs. 1–3, Table 1; bias states of §III.C)::

    x = [ r (3)  m,      J2000 position
          v (3)  m/s,    J2000 velocity
          B*     m²/kg,  inverse ballistic coefficient C_D·A/m        (Cases D, E only)
          b (n_bias) nT, magnetometer bias, BODY frame: n_bias = 1 → b_x, 3 → (b_x, b_y, b_z)
          e (n_external) nT, ring-current amplitude q (external axial dipole, hil.geomag.external)
          c (n_consider) nT, corrections to the filter field's Gauss coefficients of degrees 1..D,
                         D (D + 2) of them: g10 g11 h11, then g20 g21 h21 g22 h22, …
          ψ (n_rotation) µrad, the rotation about the ITRF z axis of the field's degrees above D ]

The field-model corrections c and ψ (``filter.consider_field_degree``, ``filter.field_rotation``;
``consider`` is their slice) are constant (no process noise).  The filter either estimates them
(``field_correction = "estimate"``) or only carries their covariance with the orbit, with zero gain (a
Schmidt "consider" filter, ``"consider"``).

Process noise (the augmented part of the UKF's sigma points, the ``w`` of the EKF's Γ)::

    w = [ w_acc (3)        m/s²,        constant acceleration over the prediction interval
          w_bstar          m²/(kg·s),   B* rate:  B*₁ = B*₀ + w_bstar (t₁ − t₀)   (Cases D, E only)
          w_bias (n_bias)  nT,          bias increment per prediction:  b₁ = b₀ + w_bias
          w_ext (n_external) nT,        ring-current innovation, first-order Gauss–Markov:
                                        e₁ = φ e₀ + √(1 − φ²) w_ext, φ = exp(−Δt/τ), var w_ext = σ_e² ]

so ``n = 6 + [B*] + n_bias + n_external + n_consider + n_rotation``,
``q = 3 + [B*] + n_bias + n_external`` and the
paper's augmented dimension ``L = n + q``: 9 (Cases A–C), 11 (D–E), 13 (E with one bias); E with three
biases gives 17.

    >>> lay = StateLayout(has_bstar=True, n_bias=1)
    >>> lay.n, lay.q, lay.L, lay.state_labels
    (8, 5, 13, ('r_x_m', 'r_y_m', 'r_z_m', 'v_x_m_s', 'v_y_m_s', 'v_z_m_s', 'bstar_m2_kg', 'bias_x_nT'))
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.errors import ConfigError
from hil.geomag.low_degree import MAX_DEGREE, coefficient_labels
from hil.scenario import state_dimensions

__all__ = ["StateLayout"]

_AXES = ("x", "y", "z")
#: Highest degree of the Gauss-coefficient corrections, and their names in order.
_MAX_CORRECTION_DEGREE = MAX_DEGREE
_CONSIDER = coefficient_labels(MAX_DEGREE)
#: Number of corrections of degrees 1..D, by D.
_N_BY_DEGREE = {d: d * (d + 2) for d in range(_MAX_CORRECTION_DEGREE + 1)}


@dataclass(frozen=True, slots=True)
class StateLayout:
    """Index map of the state ``x`` ``(n,)`` and the process noise ``w`` ``(q,)`` (module docstring).

    Parameters: ``has_bstar`` — B* is a state (Cases D, E); ``n_bias`` — 0, 1 (body x axis) or 3 (xyz);
    ``n_consider`` — 0 or D (D + 2) (Gauss-coefficient corrections of degrees 1..D); ``n_rotation`` —
    0 or 1 (the field rotation ψ about the ITRF z axis, µrad, after them).
    Slices are plain ``slice`` objects (use ``x[..., lay.r]`` on ``(n,)`` and ``(N, n)`` alike);
    ``bstar``/``w_bstar`` are integer indices or ``None`` when B* is not estimated.
    """

    has_bstar: bool
    n_bias: int = 0
    n_consider: int = 0
    n_external: int = 0
    n_rotation: int = 0

    def __post_init__(self) -> None:
        if self.n_bias not in (0, 1, 3):
            raise ConfigError(f"n_bias must be 0, 1 or 3, got {self.n_bias!r}", key="filter.estimate_bias")
        if self.n_consider not in _N_BY_DEGREE.values():
            raise ConfigError(f"n_consider must be D (D + 2) for a degree D ≤ {_MAX_CORRECTION_DEGREE}, "
                              f"got {self.n_consider!r}",
                              key="filter.field_error.degree")
        if self.n_rotation not in (0, 1):
            raise ConfigError(f"n_rotation must be 0 or 1, got {self.n_rotation!r}",
                              key="filter.field_error.rotation")
        if self.n_external not in (0, 1):
            raise ConfigError(f"n_external must be 0 or 1, got {self.n_external!r}",
                              key="filter.external_field.estimate")
        object.__setattr__(self, "has_bstar", bool(self.has_bstar))

    # ------------------------------------------------------------------ state
    @property
    def r(self) -> slice:
        """Position, m, J2000: ``0:3``."""
        return slice(0, 3)

    @property
    def v(self) -> slice:
        """Velocity, m/s, J2000: ``3:6``."""
        return slice(3, 6)

    @property
    def rv(self) -> slice:
        """Position and velocity together: ``0:6``."""
        return slice(0, 6)

    @property
    def bstar(self) -> int | None:
        """Index of B* (m²/kg): 6, or ``None`` without B*."""
        return 6 if self.has_bstar else None

    @property
    def bias_start(self) -> int:
        """Index of the first bias state (= 6 + [B*]; equals ``n`` when there is none)."""
        return 6 + int(self.has_bstar)

    @property
    def bias(self) -> slice:
        """Bias states, nT, body frame (empty slice when ``n_bias`` = 0)."""
        return slice(self.bias_start, self.bias_start + self.n_bias)

    @property
    def external_start(self) -> int:
        """Index of the ring-current state (after the biases; equals ``consider_start`` without it)."""
        return 6 + int(self.has_bstar) + self.n_bias

    @property
    def external(self) -> slice:
        """Ring-current amplitude q, nT (empty slice when ``n_external`` = 0)."""
        return slice(self.external_start, self.external_start + self.n_external)

    @property
    def consider_start(self) -> int:
        """Index of the first consider parameter (after the biases and the ring-current state)."""
        return 6 + int(self.has_bstar) + self.n_bias + self.n_external

    @property
    def consider(self) -> slice:
        """The field-model corrections: the Gauss-coefficient corrections (nT) and, with ``n_rotation``,
        the field rotation ψ (µrad) after them (empty slice when there are none)."""
        return slice(self.consider_start, self.consider_start + self.n_consider + self.n_rotation)

    @property
    def n_field(self) -> int:
        """Number of field-model corrections: ``n_consider + n_rotation``."""
        return self.n_consider + self.n_rotation

    @property
    def n(self) -> int:
        """State dimension n (consider parameters included; :func:`hil.scenario.state_dimensions`)."""
        return self._dimensions[0]

    @property
    def _dimensions(self) -> tuple[int, int]:
        return state_dimensions(has_bstar=self.has_bstar, n_bias=self.n_bias, n_external=self.n_external,
                                n_field=self.n_field)

    # ------------------------------------------------------------------ noise
    @property
    def w_acc(self) -> slice:
        """Acceleration noise, m/s², J2000: ``0:3``."""
        return slice(0, 3)

    @property
    def w_bstar(self) -> int | None:
        """Index of the B* rate noise (m²/(kg·s)): 3, or ``None``."""
        return 3 if self.has_bstar else None

    @property
    def w_bias_start(self) -> int:
        """Index of the first bias-increment noise."""
        return 3 + int(self.has_bstar)

    @property
    def w_bias(self) -> slice:
        """Bias increments per prediction, nT (empty when ``n_bias`` = 0)."""
        return slice(self.w_bias_start, self.w_bias_start + self.n_bias)

    @property
    def w_external(self) -> slice:
        """Ring-current innovation (unit-σ_e white), nT (empty when ``n_external`` = 0)."""
        start = self.w_bias_start + self.n_bias
        return slice(start, start + self.n_external)

    @property
    def q(self) -> int:
        """Process-noise dimension q (:func:`hil.scenario.state_dimensions`)."""
        return self._dimensions[1]

    @property
    def L(self) -> int:
        """The paper's augmented dimension L = n + q (9 A–C, 11 D–E, 13 E + one bias)."""
        return self.n + self.q

    # ----------------------------------------------------------------- labels
    @property
    def state_labels(self) -> tuple[str, ...]:
        """Names with units, in state order (for outputs: zenoh, MCAP, Rerun)."""
        labels = [f"r_{a}_m" for a in _AXES] + [f"v_{a}_m_s" for a in _AXES]
        if self.has_bstar:
            labels.append("bstar_m2_kg")
        labels += [f"bias_{a}_nT" for a in _AXES[: self.n_bias]]
        labels += ["ring_current_q_nT"] * self.n_external
        labels += [f"consider_d{c}_nT" for c in _CONSIDER[: self.n_consider]]
        labels += ["field_rotation_urad"] * self.n_rotation
        return tuple(labels)

    @property
    def noise_labels(self) -> tuple[str, ...]:
        """Names with units, in process-noise order."""
        labels = [f"w_acc_{a}_m_s2" for a in _AXES]
        if self.has_bstar:
            labels.append("w_bstar_m2_kg_s")
        labels += [f"w_bias_{a}_nT" for a in _AXES[: self.n_bias]]
        labels += ["w_ring_current_nT"] * self.n_external
        return tuple(labels)

    @classmethod
    def for_filter(cls, dynamics: str, estimate_bias: str, consider_field_degree: int = 0,
                   estimate_external_field: bool = False, field_rotation: bool = False) -> StateLayout:
        """The layout of a scenario's ``[filter]``: B* for Cases D, E; ``estimate_bias`` none | x | xyz;
        ``consider_field_degree`` 0 (none) or D (D (D + 2) parameters); the field rotation; the ring
        current."""
        nb = {"none": 0, "x": 1, "xyz": 3}.get(estimate_bias)
        if nb is None:
            raise ConfigError(f"estimate_bias = {estimate_bias!r}: allowed none, x, xyz",
                              key="filter.estimate_bias")
        nc = _N_BY_DEGREE.get(int(consider_field_degree))
        if nc is None:
            raise ConfigError(f"consider_field_degree = {consider_field_degree!r}: allowed 0 to "
                              f"{_MAX_CORRECTION_DEGREE}",
                              key="filter.field_error.degree")
        return cls(has_bstar=dynamics.upper() in ("D", "E"), n_bias=nb, n_consider=nc,
                   n_external=int(bool(estimate_external_field)), n_rotation=int(bool(field_rotation)))

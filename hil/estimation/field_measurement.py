"""Magnetometer measurement models of the orbit filters: scalar |B| (paper eq. 4), scalar with bias, vector.

With M(t) the J2000→ITRF rotation of the filter's Earth-orientation model, A the attitude matrix
body ← J2000 of the sample (:func:`hil.physics.attitude.quat_to_matrix` of the received
``q_body_from_j2000``: scalar first, Hamilton, ``v_body = A(q) v_J2000`` — the CAN codec's convention,
:mod:`hil.can.codec`), B_ITRF the IGRF main field (nT) at the sample's
decimal year and b the bias states (body frame, nT; ``b = (b_x, 0, 0)`` for one bias)::

    scalar        h(x, t) = |B_ITRF(M r)|                 (m = 1; the attitude is not needed)
    scalar_bias   h(x, t) = |A Mᵀ B_ITRF(M r) + b|        (m = 1; paper §III.C)
    vector        h(x, t) =  A Mᵀ B_ITRF(M r) + b         (m = 3)

Jacobians (analytic, from the harmonic-series gradient G = ∂B_ITRF/∂r_ITRF of
:func:`hil.geomag.igrf.field_gradient_at_point`, nT/m), with C = A Mᵀ (body ← ITRF) and u = C B + b::

    vector:  ∂h/∂r = C G M,            ∂h/∂b = E  (the n_bias columns of I₃)
    scalar:  ∂h/∂r = ûᵀ C G M,         ∂h/∂b = ûᵀ E,      û = u/|u|  (C = I, b = 0 without bias)

and zero for v and B*.  Rows/columns follow the :class:`~hil.estimation.state_layout.StateLayout`.

Per-sample preparation (cached per sample time, keyed in µs): M(t) and the decimal year from the
shared :class:`~hil.estimation.orbit_process.EnvironmentCache`, the IGRF coefficients at that decimal
year (the generation's own interpolation/SV rule, :meth:`hil.geomag.shc.SHCModel.coefficients`) and
their synthesis coefficients: the field part ``cb`` (:func:`hil.geomag.igrf.prepare_field`) always,
the gradient part ``cg`` (:func:`hil.geomag.igrf.prepare_synthesis`) only when a Jacobian is asked
for (EKF).  Like the environment cache, a miss at a regular cadence prepares the Gauss coefficients
of the next ``_PREP_AHEAD`` sample times (t + j·Δt, Δt the last sample interval) in one vectorised
interpolation, and their ``cb`` in one call (:func:`hil.geomag.igrf.prepare_field_many`); every
value depends on the sample time alone (the coefficient interpolation is elementwise, so a batch
gives the same bits as one date), never on the order of requests.

Attitude binding: the attitude changes per sample, the model object does not.
``model.for_sample(q_body_from_j2000)`` returns a shallow copy bound to that attitude (sharing the
caches) to pass as ``filter.update(y, t, model=bound)``; the scalar model returns itself.

Field-model corrections (:mod:`hil.estimation.state_layout`): with corrections c (K,) nT to the filter
field's Gauss coefficients of degrees 1..D in the state, every model uses ``B_IGRF(M r) + Σ_k c_k B_k(M r)``
for the field, ``B_k`` the field of a unit coefficient
(:func:`hil.geomag.low_degree.unit_coefficient_fields_itrf_nT`): ``∂u/∂c_k = C B_k`` (vector),
``û · C B_k`` (scalar).  The field rotation ψ (µrad) is one more such term, ``B_k`` the field of the
rotation derivative of the degrees above D (:func:`hil.geomag.model_error.rotation_derivative`, per µrad).
Estimated or considered (zero gain) is the filter's choice (``filter.consider``), not the model's.

Ring current (:mod:`hil.geomag.external`, ``estimate_external_field``): with the state e (nT) every
model adds ``e · E(M r)`` to the field, E the field of a unit external axial dipole plus its induced
part along the filter model's dipole axis: ``∂u/∂e = C E``, and ``∂u/∂r`` gains ``e C (∂E/∂r) M``
(analytic).

Measurement noise: ``R = σ² I_m`` (``sigma_nT`` per component; for the scalar models the magnitude
of a vector with isotropic per-axis noise σ has, to first order, noise σ as well).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil._jit import njit
from hil.errors import ConfigError, DataError, EstimationError
from hil.estimation.orbit_process import EnvironmentCache
from hil.estimation.state_layout import StateLayout
from hil.geomag.external import DEFAULT_INDUCTION_RATIO, ring_current_basis_itrf, ring_current_gradient_itrf
from hil.geomag.igrf import (
    IGRFModel,
    contract,
    field_at_point,
    field_gradient_at_point,
    field_itrf_nT,
    prepare_field,
    prepare_field_many,
    prepare_synthesis,
)
from hil.geomag.low_degree import unit_coefficient_entries, unit_coefficient_fields_itrf_nT
from hil.physics.forces import Environment
from hil.physics.time import Time

__all__ = ["FieldMeasurementModel", "ScalarBiasFieldModel", "ScalarFieldModel", "VectorFieldModel"]

FloatArray = NDArray[np.float64]

#: Number of per-sample preparations kept (the filter needs the current one; a smoother a few).
_PREP_CACHE_SIZE = 32
#: Sample times whose Gauss coefficients are interpolated together on a miss (see module docstring).
_PREP_AHEAD = 100
#: The ring-current axis the kernels get without a ring-current state.
_NO_AXIS = np.zeros(3)
_NO_AXIS.setflags(write=False)


@njit(cache=True)
def _predict_batch(r_j2000, m, c, b3, cb, nmax, want_vector):  # pragma: no cover - compiled
    """u = C B_ITRF(M r) + b for N points (r (N, 3), b3 (N, 3)) → (N, 3) if want_vector else |u| (N, 1):
    :func:`_predict_batch_corrected` without corrections (no terms added, the same operations)."""
    n = r_j2000.shape[0]
    none = np.empty(0, dtype=np.int64)
    return _predict_batch_corrected(r_j2000, m, c, b3, cb, nmax, np.empty((n, 0)), none, none, none, none,
                                    none, np.empty(0), np.zeros((3, 2, 1, 1)), np.zeros(n), want_vector)


@njit(cache=True, inline="always")
def _add_corrections(work, xc, ent_k, ent_j, ent_i, ent_n, ent_m, ent_v, cb_rot, psi, ndeg, b):
    # pragma: no cover - compiled
    """b (3,) += Σ_k c_k B_k + ψ B_ψ at the point whose solid harmonics are in ``work`` (to ``ndeg``):
    the sparse unit-coefficient terms (:class:`CorrectionTables`) with ``xc`` the corrections, then
    ψ times the rotation's synthesis (skipped at ψ = 0 or without a rotation state)."""
    for e in range(ent_k.shape[0]):
        b[ent_i[e]] += xc[ent_k[e]] * ent_v[e] * work[ent_j[e], ent_n[e], ent_m[e]]
    if psi != 0.0:
        for i in range(3):
            b[i] += psi * contract(cb_rot[i], work, ndeg)


@njit(cache=True)
def _predict_batch_corrected(r_j2000, m, c, b3, cb, nmax, xc, ent_k, ent_j, ent_i, ent_n, ent_m, ent_v,
                             cb_rot, xpsi, want_vector):  # pragma: no cover - compiled
    """:func:`_predict_batch` with the field-model corrections: u = C (B + Σ c_k B_k + ψ B_ψ) + b for N
    points; ``xc`` (N, K) the corrections, ``xpsi`` (N,) the rotation (zeros without one)."""
    n = r_j2000.shape[0]
    out = np.empty((n, 3 if want_vector else 1))
    work = np.empty((2, nmax + 2, nmax + 2))
    bi = np.empty(3)
    for k in range(n):
        x = m[0, 0] * r_j2000[k, 0] + m[0, 1] * r_j2000[k, 1] + m[0, 2] * r_j2000[k, 2]
        y = m[1, 0] * r_j2000[k, 0] + m[1, 1] * r_j2000[k, 1] + m[1, 2] * r_j2000[k, 2]
        z = m[2, 0] * r_j2000[k, 0] + m[2, 1] * r_j2000[k, 1] + m[2, 2] * r_j2000[k, 2]
        field_at_point(x, y, z, cb, nmax, work, bi)
        _add_corrections(work, xc[k], ent_k, ent_j, ent_i, ent_n, ent_m, ent_v, cb_rot, xpsi[k], nmax + 1, bi)
        s = 0.0
        for i in range(3):
            u = c[i, 0] * bi[0] + c[i, 1] * bi[1] + c[i, 2] * bi[2] + b3[k, i]
            if want_vector:
                out[k, i] = u
            s += u * u
        if not want_vector:
            out[k, 0] = math.sqrt(s)
    return out


class CorrectionTables:
    """The field-model corrections in the form the compiled kernels contract with the solid harmonics.

    The K unit fields are held as their nonzero synthesis entries
    (:func:`hil.geomag.low_degree.unit_coefficient_entries`): entry e adds
    ``c[k_e] · v_e · {V, W}[j_e][n_e, m_e]`` to component ``i_e`` (ITRF).
    The rotation's field (per µrad) is a full synthesis ``cb_rot`` (3, 2, nmax+2, nmax+2), zero without
    a rotation state.  ``n_coef`` corrections start at state index ``start``; the rotation, if any, is
    at ``i_rot`` (−1 without)."""

    __slots__ = ("start", "n_coef", "i_rot", "k", "j", "i", "n", "m", "v", "cb_rot")

    def __init__(self, degree: int, start: int, rotation: tuple[FloatArray, FloatArray] | None,
                 nmax: int) -> None:
        self.start = int(start)
        self.n_coef = degree * (degree + 2)
        self.i_rot = self.start + self.n_coef if rotation is not None else -1
        if degree:
            self.k, self.j, self.i, self.n, self.m, self.v = unit_coefficient_entries(degree)
        else:
            none = np.empty(0, dtype=np.int64)
            self.k = self.j = self.i = self.n = self.m = none
            self.v = np.empty(0)
        self.cb_rot = (prepare_field(rotation[0], rotation[1], nmax) if rotation is not None
                       else np.zeros((3, 2, nmax + 2, nmax + 2)))

    def entries(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64],
                               NDArray[np.int64], FloatArray]:
        """``(k, j, i, n, m, v)`` of the unit-coefficient entries."""
        return self.k, self.j, self.i, self.n, self.m, self.v

    @staticmethod
    def empty(nmax: int) -> CorrectionTables:
        """The (cached) tables of no corrections for a field model of degree ``nmax``: the kernels'
        arguments for a model without correction states."""
        tab = _EMPTY_TABLES.get(nmax)
        if tab is None:
            tab = _EMPTY_TABLES[nmax] = CorrectionTables(0, 0, None, nmax)
        return tab


_EMPTY_TABLES: dict[int, CorrectionTables] = {}


class _PrepEntry:
    """One sample time's preparation: ``M`` (3, 3), Gauss ``g``, ``h`` (nmax+1, nmax+1), ``cb``, ``cg``."""

    __slots__ = ("M", "g", "h", "cb", "cg")

    def __init__(self, M: FloatArray, g: FloatArray, h: FloatArray) -> None:
        self.M, self.g, self.h = M, g, h
        self.cb: FloatArray | None = None
        self.cg: FloatArray | None = None


class _SamplePrep:
    """Per-sample-time preparations of one model and its attitude-bound copies (module docstring).

    ``entry(t_s, model, gradient)`` returns ``(M, cb, cg)`` of the µs key of ``t_s`` (``cg`` None
    unless ``gradient`` or asked for before).  State: the last ``_PREP_CACHE_SIZE`` entries, the coefficients
    interpolated ahead, the last sample time and interval (used only to guess the times ahead).
    """

    def __init__(self) -> None:
        self.done: dict[int, _PrepEntry] = {}
        self.ahead: dict[int, _PrepEntry] = {}
        self.last_t: float | None = None
        self.period: float | None = None

    def entry(self, t_s: float, model: FieldMeasurementModel, gradient: bool
              ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        key = EnvironmentCache.key(t_s)
        e = self.done.get(key)
        if e is None:
            t = self._note_time(t_s)
            if key not in self.ahead:
                self._interpolate_ahead(t, model)
            e = self.ahead.pop(key)
            if len(self.done) >= _PREP_CACHE_SIZE:
                self.done.pop(next(iter(self.done)))
            self.done[key] = e
        nmax = model.igrf.nmax
        if gradient and e.cg is None:
            cb_s, e.cg = prepare_synthesis(e.g, e.h, nmax)
            if e.cb is None:
                e.cb = cb_s
        elif e.cb is None:
            e.cb = prepare_field(e.g, e.h, nmax)
        cb = e.cb
        assert cb is not None
        return e.M, cb, e.cg

    def prefetch(self, t_s: float, model: FieldMeasurementModel) -> bool:
        """What :meth:`entry` does on a miss at ``t_s`` (the cadence noted, the coefficients interpolated
        ahead), before it is asked for; the entry itself stays among those ahead.  True when it
        interpolated.  A time outside the model's span is left to :meth:`entry` to report."""
        key = EnvironmentCache.key(t_s)
        if key in self.done or key in self.ahead:
            return False
        t = self._note_time(t_s)
        try:
            self._interpolate_ahead(t, model)
        except DataError:
            return False
        return True

    def _note_time(self, t_s: float) -> float:
        """Note a sample time asked for (s) and the interval since the last one; returns it as a float."""
        t = float(t_s)
        if self.last_t is not None and t != self.last_t:
            self.period = t - self.last_t
        self.last_t = t
        return t

    def _interpolate_ahead(self, t: float, model: FieldMeasurementModel) -> None:
        """(M, g, h) at ``t`` and, with a known cadence, at ``t + j·Δt`` for j < ``_PREP_AHEAD``."""
        igrf = model.igrf
        k = igrf.nmax + 1
        times = np.array([t])
        if self.period is not None and self.period > 0.0:
            times = t + self.period * np.arange(_PREP_AHEAD, dtype=np.float64)
            times[0] = t
        se = model.env_cache.lookup(times, period_s=self.period, fresh=False)
        try:
            g_all, h_all = igrf.shc.coefficients(se.decimal_year, igrf.max_extrapolation_yr)
        except DataError:
            if times.shape[0] == 1:
                raise
            times = times[:1]  # a date ahead is outside the model's span: this one only (raises if out)
            se = model.env_cache.lookup(times, period_s=self.period)
            g_all, h_all = igrf.shc.coefficients(se.decimal_year, igrf.max_extrapolation_yr)
        self.ahead.clear()
        g_k = np.ascontiguousarray(g_all[:, :k, :k])
        h_k = np.ascontiguousarray(h_all[:, :k, :k])
        cb_all = prepare_field_many(g_k, h_k, igrf.nmax)  # every time's field coefficients in one call
        for j, tj in enumerate(times.tolist()):
            kj = EnvironmentCache.key(tj)
            if kj not in self.done and kj not in self.ahead:
                e = self.ahead[kj] = _PrepEntry(np.ascontiguousarray(se.m_j2000_to_itrf[j]), g_k[j], h_k[j])
                e.cb = cb_all[j]


class FieldMeasurementModel:
    """Common machinery (see the module docstring); use the three concrete classes.

    Parameters
    ----------
    igrf:
        The filter's field model (``IGRFModel(filter.field_model, nmax)``).
    env:
        The filter's :class:`~hil.physics.forces.Environment` or the
        :class:`~hil.estimation.orbit_process.EnvironmentCache` shared with the process model.
    layout:
        State layout.
    sigma_nT:
        Measurement noise 1σ, nT (per component).
    epoch:
        Optional; must be the environment's epoch (t_s is seconds since it).
    q_body_from_j2000:
        Optional attitude (4,) to bind at construction (see :meth:`for_sample`).
    """

    #: Measurement dimension.
    m: int = 1
    _uses_attitude = False
    _uses_bias = False
    _vector = False

    def __init__(self, igrf: IGRFModel, env: Environment | EnvironmentCache, layout: StateLayout,
                 sigma_nT: float, epoch: Time | None = None,
                 q_body_from_j2000: ArrayLike | None = None, external_axis_itrf: ArrayLike | None = None,
                 external_induction: float = DEFAULT_INDUCTION_RATIO,
                 rotation_coefficients: tuple[ArrayLike, ArrayLike] | None = None) -> None:
        if not (sigma_nT > 0.0 and math.isfinite(sigma_nT)):
            raise ConfigError(f"measurement noise must be positive, got {sigma_nT!r}",
                              key="filter.measurement_noise_nT")
        self.igrf = igrf
        self.env_cache = env if isinstance(env, EnvironmentCache) else EnvironmentCache(env)
        if epoch is not None and float(np.asarray(epoch.seconds_since(self.env_cache.epoch))) != 0.0:
            raise ConfigError("measurement model: epoch differs from the environment's epoch")
        self.layout = layout
        self.sigma_nT = float(sigma_nT)
        self._R = np.eye(self.m) * self.sigma_nT**2
        self._R.setflags(write=False)
        self._prep = _SamplePrep()  # shared by the copies of for_sample
        self._A: FloatArray | None = None
        if q_body_from_j2000 is not None:
            self._A = self._attitude(q_body_from_j2000)
        if self._uses_bias and layout.n_bias == 0:
            raise ConfigError(f"{type(self).__name__} needs bias states (estimate_bias = x or xyz)",
                              key="filter.estimate_bias")
        self._consider_degree = math.isqrt(layout.n_consider + 1) - 1  # n = D (D + 2)
        self._ext_axis: FloatArray | None = None
        self._ext_q = float(external_induction)
        if layout.n_external:
            if external_axis_itrf is None:
                raise ConfigError("the ring-current state needs the dipole axis (external_axis_itrf)",
                                  key="filter.external_field.estimate")
            ax = np.asarray(external_axis_itrf, dtype=np.float64).reshape(3)
            self._ext_axis = ax / float(np.linalg.norm(ax))
            if not (0.0 <= self._ext_q <= 2.0):
                raise ConfigError(f"induction ratio must be in [0, 2], got {external_induction!r}",
                                  key="filter.external_field.induction")
        self._rot: tuple[FloatArray, FloatArray] | None = None
        if layout.n_rotation:
            if rotation_coefficients is None:
                raise ConfigError("measurement model: the layout has a field rotation state but no "
                                  "rotation_coefficients", key="filter.field_error.rotation")
            self._rot = (np.ascontiguousarray(rotation_coefficients[0], dtype=np.float64),
                         np.ascontiguousarray(rotation_coefficients[1], dtype=np.float64))
        self._corrections = bool(self._consider_degree or self._rot is not None)
        self._ctab = (CorrectionTables(self._consider_degree, layout.consider.start, self._rot, igrf.nmax)
                      if self._corrections and self._consider_degree <= igrf.nmax else None)

    # ----------------------------------------------------------------- attitude
    @staticmethod
    def _attitude(q: ArrayLike) -> FloatArray:
        """:func:`~hil.physics.attitude.quat_to_matrix` of one quaternion, in scalar arithmetic (the same
        operations in the same order, so the same bits, without the array overhead: once per sample)."""
        qa = q if type(q) is np.ndarray and q.dtype == np.float64 else np.asarray(q, dtype=np.float64)
        if qa.size != 4:
            raise EstimationError(f"attitude quaternion must be 4 finite numbers, not all zero; got {q!r}")
        q0, q1, q2, q3 = qa.reshape(-1).tolist()
        s = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3
        if not (math.isfinite(s) and s > 0.0):
            raise EstimationError(f"attitude quaternion must be 4 finite numbers, not all zero; got {q!r}")
        nrm = math.sqrt(s)
        q0, q1, q2, q3 = q0 / nrm, q1 / nrm, q2 / nrm, q3 / nrm
        a00 = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
        a11 = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
        a22 = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
        return np.array((a00, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2),
                         2 * (q1 * q2 + q0 * q3), a11, 2 * (q2 * q3 - q0 * q1),
                         2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), a22)).reshape(3, 3)

    def for_sample(self, q_body_from_j2000: ArrayLike | None) -> FieldMeasurementModel:
        """A copy bound to this sample's attitude (scalar, attitude-free model: ``self``)."""
        if not self._uses_attitude:
            return self
        bound = object.__new__(type(self))  # a shallow copy (copy.copy's result, at a third of its cost)
        bound.__dict__.update(self.__dict__)
        bound._A = None if q_body_from_j2000 is None else self._attitude(q_body_from_j2000)
        return bound

    @property
    def attitude_matrix(self) -> FloatArray | None:
        """The bound attitude matrix body ← J2000 (3, 3), or None."""
        return self._A

    # ----------------------------------------------------------------- per-sample preparation
    def prepared(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(M (3, 3), cb, cg)`` at ``t_s``: J2000→ITRF rotation and IGRF synthesis coefficients."""
        M, cb, cg = self._prep.entry(t_s, self, gradient=True)
        assert cg is not None
        return M, cb, cg

    def prefetch(self, t_s: float) -> bool:
        """Prepare the sample time ``t_s`` (s) ahead of its update (:meth:`_SamplePrep.prefetch`); True
        when that did work."""
        return self._prep.prefetch(t_s, self)

    def prepared_field(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """``(M (3, 3), cb)`` at ``t_s``: what :meth:`predict` needs (no gradient coefficients)."""
        M, cb, _ = self._prep.entry(t_s, self, gradient=False)
        return M, cb

    def _c_matrix(self, M: FloatArray) -> FloatArray:
        if not self._uses_attitude:
            return np.eye(3)
        if self._A is None:
            raise EstimationError(f"{type(self).__name__}: no attitude bound; use model.for_sample(q) for "
                                  "each sample (the bias and vector models need the attitude)")
        return np.ascontiguousarray(self._A @ M.T)

    def _bias3(self, x: FloatArray) -> FloatArray:
        b3 = np.zeros((x.shape[0], 3))
        if self._uses_bias or (self._vector and self.layout.n_bias > 0):
            b3[:, : self.layout.n_bias] = x[:, self.layout.bias]
        return b3

    def correction_basis_itrf_nT(self, r_itrf: FloatArray) -> FloatArray:
        """The field (nT, ITRF) of a unit of each field-model correction at ITRF positions ``r_itrf``
        (3,) or (N, 3) m: the unit Gauss coefficients (:mod:`hil.geomag.low_degree`), then the field
        rotation's 1 µrad (:func:`hil.geomag.model_error.rotation_derivative` of the degrees above
        them); (K, 3) or (N, K, 3)."""
        parts = []
        if self._consider_degree:
            parts.append(unit_coefficient_fields_itrf_nT(r_itrf, self._consider_degree))
        if self._rot is not None:
            b = field_itrf_nT(r_itrf, self._rot[0], self._rot[1], self.igrf.nmax)
            parts.append(b[..., None, :])
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-2)

    def kernel_inputs(self, t_s: float, gradient: bool) -> tuple[Any, ...] | None:
        """What the compiled filter kernels (:mod:`hil.estimation.compiled`) need at ``t_s``, or None when
        this model needs the reference code (field-model corrections without compiled tables, no attitude
        bound where one is needed).

        ``(M, A, cb, cg, i_bias, n_bias_obs, i_ext, axis, q, vector, corrections)``: M (3, 3) J2000→ITRF,
        A (3, 3) the attitude body ← J2000 (None without one), the synthesis coefficients ``cb`` and (with
        ``gradient``) ``cg``, the first bias state and how many biases u contains, the ring-current state
        (−1: none) with its unit ITRF dipole axis (zeros without) and induction ratio, whether h is the
        vector, and the :class:`CorrectionTables` (None without corrections).
        """
        tab = self._ctab
        if self._corrections and tab is None:
            return None
        lay = self.layout
        if gradient:
            M, cb, cg = self.prepared(t_s)
        else:
            M, cb = self.prepared_field(t_s)
            cg = None
        if self._uses_attitude:
            A = self._A
            if A is None:
                return None
        else:
            A = None
        n_obs = lay.n_bias if (self._uses_bias or (self._vector and lay.n_bias > 0)) else 0
        axis = self._ext_axis
        i_ext = lay.external_start if axis is not None else -1
        return (M, A, cb, cg, lay.bias_start, n_obs, i_ext, _NO_AXIS if axis is None else axis, self._ext_q,
                bool(self._vector), tab)

    # ----------------------------------------------------------------- contract
    def measurement_noise_cov(self, t_s: float) -> FloatArray:
        """``R = σ² I_m`` (m, m), nT²."""
        return self._R

    def predict(self, x: ArrayLike, t_s: float) -> FloatArray:
        """h at all states: ``x`` (N, n) → (N, m), nT (a (n,) state gives (m,))."""
        xa = np.asarray(x, dtype=np.float64)
        single = xa.ndim == 1
        x2 = np.ascontiguousarray(xa.reshape(1, -1) if single else xa)
        if x2.shape[1] != self.layout.n:
            raise EstimationError(f"state has shape {xa.shape}, expected (N, {self.layout.n})")
        M, cb = self.prepared_field(t_s)
        C = self._c_matrix(M)
        r = np.ascontiguousarray(x2[:, self.layout.r])
        tab = self._ctab
        ext = self._ext_axis
        if not self._corrections and ext is None:
            y = _predict_batch(r, M, C, self._bias3(x2), cb, self.igrf.nmax, self._vector)
            return y[0] if single else y
        want = self._vector or ext is not None or tab is None  # u as a vector, its norm taken below
        if tab is not None:  # u = C (B + Σ c_k B_k + ψ B_ψ) + b in one kernel
            xc = np.ascontiguousarray(x2[:, tab.start:tab.start + tab.n_coef])
            xpsi = np.ascontiguousarray(x2[:, tab.i_rot]) if tab.i_rot >= 0 else np.zeros(x2.shape[0])
            u = _predict_batch_corrected(r, M, C, self._bias3(x2), cb, self.igrf.nmax, xc, *tab.entries(),
                                         tab.cb_rot, xpsi, want)
        else:
            u = _predict_batch(r, M, C, self._bias3(x2), cb, self.igrf.nmax, want)  # u = C B + b
            if self._corrections:  # a correction degree above the model's (no compiled tables)
                basis = self.correction_basis_itrf_nT(r @ M.T)  # (N, K, 3) ITRF
                u = u + np.einsum("nk,nki->ni", x2[:, self.layout.consider], basis) @ C.T
        if ext is not None:
            e = ring_current_basis_itrf(r @ M.T, ext, self._ext_q)  # (N, 3) ITRF per nT
            u = u + (x2[:, self.layout.external] * e) @ C.T
        y = u if (self._vector or not want) else np.sqrt(np.einsum("ni,ni->n", u, u)).reshape(-1, 1)
        return y[0] if single else y

    def predict_with_jacobian(self, x: ArrayLike, t_s: float) -> tuple[FloatArray, FloatArray]:
        """``(y (m,), H = ∂h/∂x (m, n))`` at one state (module docstring)."""
        xa = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
        lay = self.layout
        if xa.shape[0] != lay.n:
            raise EstimationError(f"state has shape {xa.shape}, expected ({lay.n},)")
        M, cb, cg = self.prepared(t_s)
        C = self._c_matrix(M)
        r_itrf = M @ xa[lay.r]
        nmax = self.igrf.nmax
        work = np.empty((2, nmax + 3, nmax + 3))
        b_itrf = np.empty(3)
        G = np.empty((3, 3))
        field_gradient_at_point(float(r_itrf[0]), float(r_itrf[1]), float(r_itrf[2]), cb, cg, nmax, work,
                                b_itrf, G)
        b3 = self._bias3(xa.reshape(1, -1))[0]
        u = C @ b_itrf + b3
        dudr = C @ G @ M
        if self._corrections:  # u = C (B + Σ c_k B_k) + b; ∂u/∂r gains C (Σ c_k ∂B_k/∂r) M
            basis_c = self.correction_basis_itrf_nT(r_itrf) @ C.T  # (K, 3): C B_k
            c = xa[lay.consider]
            u = u + c @ basis_c
            dudr = dudr + C @ _consider_gradient(r_itrf, c, self.correction_basis_itrf_nT) @ M
        if self._ext_axis is not None:  # u gains e C E; ∂u/∂r gains e C (∂E/∂r) M
            qe = float(xa[lay.external][0])
            e_c = C @ ring_current_basis_itrf(r_itrf, self._ext_axis, self._ext_q)
            u = u + qe * e_c
            dudr = dudr + qe * (C @ ring_current_gradient_itrf(r_itrf, self._ext_axis, self._ext_q) @ M)
        H = np.zeros((self.m, lay.n))
        nb = lay.n_bias
        if self._vector:
            H[:, lay.r] = dudr
            if nb:
                H[:nb, lay.bias] = np.eye(nb)
            if self._corrections:
                H[:, lay.consider] = basis_c.T
            if self._ext_axis is not None:
                H[:, lay.external] = e_c.reshape(3, 1)
            return u, H
        norm = float(np.linalg.norm(u))
        uh = u / norm
        H[0, lay.r] = uh @ dudr
        if self._uses_bias:
            H[0, lay.bias] = uh[:nb]
        if self._corrections:
            H[0, lay.consider] = basis_c @ uh
        if self._ext_axis is not None:
            H[0, lay.external] = float(uh @ e_c)
        return np.array([norm]), H


#: The step of the central differences of the corrections' gradient, m (:func:`_consider_gradient`; the
#: compiled EKF's :func:`hil.estimation.compiled_ekf.correction_terms` takes the same).
CORRECTION_GRADIENT_STEP_M = 1.0


def _consider_gradient(r_itrf: FloatArray, c: FloatArray, basis: Callable[[FloatArray], FloatArray],
                       step_m: float = CORRECTION_GRADIENT_STEP_M) -> FloatArray:
    """∂(Σ c_k B_k)/∂r_ITRF (3, 3), nT/m, by central differences of ``basis`` (the model's
    :meth:`FieldMeasurementModel.correction_basis_itrf_nT`) over ±1 m.

    The basis fields vary on the scale r / n ≈ 5e5 m even at degree 13, so a 1 m step has truncation
    error ~(n/7e6)² relative and round-off ~1e-16 · |ΔB| / 1 m: both far below anything a correction of
    a few nT can matter for (|Σ c_k ∂B_k/∂r| ≈ (n + 2) |c| / r ≈ 1e-6 nT/m)."""
    out = np.empty((3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = step_m
        bp = c @ basis(r_itrf + d)
        bm = c @ basis(r_itrf - d)
        out[:, j] = (bp - bm) / (2.0 * step_m)
    return out


class ScalarFieldModel(FieldMeasurementModel):
    """``h = |B_IGRF(M r)|`` (paper eq. 4), m = 1; bias states, if any, are not observed by it."""

    m = 1


class ScalarBiasFieldModel(FieldMeasurementModel):
    """``h = |A Mᵀ B_IGRF(M r) + b|``, m = 1, with 1 (x) or 3 body-frame bias states; needs the attitude."""

    m = 1
    _uses_attitude = True
    _uses_bias = True


class VectorFieldModel(FieldMeasurementModel):
    """``h = A Mᵀ B_IGRF(M r) + b`` (body frame, nT), m = 3; bias states optional; needs the attitude."""

    m = 3
    _uses_attitude = True
    _vector = True

"""The batch fit's residuals compiled: every state over every sample of an arc in one numba kernel.

:func:`hil.estimation.batch.batch_fit` evaluates the whitened residuals of many states (every start and
every difference column) over the arc once per Levenberg–Marquardt iteration.  The reference
(:func:`hil.estimation.batch._residuals`) does it sample by sample: one compiled RK4 call of the process
model for all states, then the measurement model's prediction.  What does not depend on the state is
the same in every iteration and every arc stage (each stage's samples are a prefix of the next), so
:class:`BatchArrays` gathers it once per fit, for the whole arc:

* per sample interval ``t_{k−1} → t_k`` (t₋₁ = t₀): the RK4 sub-steps ``nsub``, ``h`` of
  :func:`~hil.estimation.orbit_process.rk4_substeps` and the geometry (J2000→ITRF matrices, Sun, Moon)
  at the 2·nsub + 1 stage times, looked up in one call of the process model's shared
  :class:`~hil.estimation.orbit_process.EnvironmentCache` (values of the time alone, so the
  reference's), and the ring-current transition φ of
  :meth:`~hil.estimation.orbit_process.OrbitProcessModel.external_transition`;
* per sample: the measurement model's kernel inputs
  (:meth:`~hil.estimation.field_measurement.FieldMeasurementModel.kernel_inputs`: J2000→ITRF matrix M,
  IGRF synthesis coefficients ``cb``, the attitude), with C = A Mᵀ (body ← ITRF), the measurement and
  its noise σ (nT).

:func:`batch_residuals_kernel` then runs the arc: RK4 of each distinct dynamic part ``[r, v, (B*)]``
(:func:`~hil.estimation.compiled_forces.rk4_points`, the UKF's integrator; states that differ only in a
bias, the ring current or a field-model correction are integrated once, exactly: RK4 of the same input
gives the same bits), the ring-current decay, and at each sample the field, corrections, bias and ring
current of every state (:func:`~hil.estimation.compiled_ukf.field_points`,
:func:`~hil.estimation.compiled_ukf.add_corrections_points`,
:func:`~hil.estimation.compiled_ukf.measurement_points`, the UKF update's kernels).  Without process
noise the non-dynamic states follow the reference's equations: biases and corrections constant, the
ring current ``e_k = φ_k e_{k−1}``.

The result differs from the reference's by rounding only (sums in a different order:
``tests/test_batch_compiled.py`` checks ≤ 1e-9 relative on a recording).  :meth:`BatchArrays.build`
returns None for what it does not support (another process or measurement model, a model that needs
the reference code, mixed measurement kinds); the fit then uses the reference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil._jit import njit
from hil.estimation.compiled_common import body_from_itrf_kernel
from hil.estimation.compiled_forces import rk4_points
from hil.estimation.compiled_ukf import add_corrections_points, field_points, measurement_points
from hil.estimation.field_measurement import CorrectionTables, FieldMeasurementModel
from hil.estimation.orbit_process import OrbitProcessModel, rk4_substeps

__all__ = ["BatchArrays", "batch_residuals_kernel"]

FloatArray = NDArray[np.float64]

#: The whitened residual that stands for a non-finite one (as the reference's).
_NON_FINITE = 1e6


@njit(cache=True, inline="always")
def distinct_dynamic_rows(X, nd, src):  # pragma: no cover - compiled
    """How many distinct dynamic parts (the first ``nd`` states) the rows of ``X`` (N, n) have;
    ``src[p]`` = the index of row p's among them (in order of first occurrence, compared bit for bit
    as ``==``: a NaN is never equal, so its row gets its own)."""
    N = X.shape[0]
    first = np.empty(N, dtype=np.int64)
    n_u = 0
    for p in range(N):
        src[p] = -1
        for u in range(n_u):
            q = first[u]
            same = True
            for i in range(nd):
                if X[p, i] != X[q, i]:
                    same = False
                    break
            if same:
                src[p] = u
                break
        if src[p] < 0:
            first[n_u] = p
            src[p] = n_u
            n_u += 1
    return n_u


@njit(cache=True)
def batch_residuals_kernel(X0, nd, has_b, nsub, h, stage0, ms, suns, moons, grav, hp, fp, ip, i_ext, phi_ext,
                           M, Cm, cb, nmax, i_bias, n_bias_obs, axis, qi, vector, i_corr, ent, cb_rot, i_rot,
                           y, sig, out):  # pragma: no cover - compiled
    """Whitened residuals ``out`` (N, K·m) = (y_k − h(x_p(t_k), t_k)) / σ_k of the states ``X0`` (N, n) at
    t₀ over the first K = ``out.shape[1] // m`` samples (module docstring); non-finite → 1e6.

    Per sample k: ``nsub[k]`` RK4 sub-steps of ``h[k]`` s from the previous sample (0: no propagation),
    their stage geometry from row ``stage0[k]`` of ``ms`` (S, 3, 3), ``suns``, ``moons`` (S, 3) m, the
    ring-current factor ``phi_ext[k]`` (state ``i_ext``, −1: none); ``M[k]`` (3, 3) J2000→ITRF,
    ``Cm[k]`` (3, 3) body ← ITRF, ``cb[k]`` the IGRF synthesis of degree ``nmax``, ``y[k]`` (m,) nT,
    ``sig[k]`` nT.  The measurement arguments are those of
    :func:`~hil.estimation.compiled_ukf.ukf_update_kernel`."""
    N = X0.shape[0]
    n = X0.shape[1]
    m = y.shape[1]
    K = out.shape[1] // m
    src = np.empty(N, dtype=np.int64)
    n_u = distinct_dynamic_rows(X0, nd, src)
    Yu = np.empty((nd, n_u))
    for p in range(N):
        for i in range(nd):
            Yu[i, src[p]] = X0[p, i]
    Wu = np.zeros((3, n_u))
    Wbu = np.zeros(n_u)
    X = np.empty((N, n))
    for p in range(N):
        for i in range(n):
            X[p, i] = X0[p, i]
    ri = np.empty((3, N))
    own = np.arange(N)  # each point's field from its own column of ri, V, W
    V = np.empty((nmax + 2, nmax + 2, N))
    W = np.empty((nmax + 2, nmax + 2, N))
    B = np.empty((3, N))
    Y = np.empty((N, m))
    for k in range(K):
        ns = nsub[k]
        if ns > 0:
            s0 = stage0[k]
            s1 = s0 + 2 * ns + 1
            rk4_points(Yu, Wu, Wbu, has_b, ns, h[k], ms[s0:s1], suns[s0:s1], moons[s0:s1], grav, hp, fp, ip)
            for p in range(N):
                for i in range(nd):
                    X[p, i] = Yu[i, src[p]]
                if i_ext >= 0:
                    X[p, i_ext] = phi_ext[k] * X[p, i_ext]
        Mk = M[k]
        for i in range(3):
            for p in range(N):
                ri[i, p] = Mk[i, 0] * X[p, 0] + Mk[i, 1] * X[p, 1] + Mk[i, 2] * X[p, 2]
        field_points(ri, cb[k], nmax, V, W, B)
        add_corrections_points(X, V, W, own, i_corr, ent, cb_rot, i_rot, nmax, B)
        measurement_points(X, ri, own, B, Cm[k], i_bias, n_bias_obs, i_ext, axis, qi, vector, Y)
        s = sig[k]
        for p in range(N):
            for j in range(m):
                r = (y[k, j] - Y[p, j]) / s
                out[p, k * m + j] = r if math.isfinite(r) else _NON_FINITE


class BatchArrays:
    """The state-independent part of an arc's residuals, in the arrays of :func:`batch_residuals_kernel`.

    Build with :meth:`build` (None when the compiled path does not apply); :meth:`residuals` gives the
    residuals of states over the first K samples, the same as
    :func:`hil.estimation.batch._residuals` of ``samples[:K]`` to rounding.
    """

    def __init__(self, process: OrbitProcessModel, samples: Sequence[Any], t0_s: float, m: int,
                 prop: tuple[Any, ...], meas: tuple[Any, ...]) -> None:
        self.process = process
        self.samples = tuple(samples)
        self.t0_s = float(t0_s)
        self.n_samples = len(self.samples)
        self.m = int(m)
        self._prop = prop
        self._meas = meas

    @classmethod
    def build(cls, process: Any, samples: Sequence[Any], t0_s: float) -> BatchArrays | None:
        """The arrays of ``samples`` (:class:`~hil.estimation.batch.BatchSample`, in the fit's order) from
        ``t0_s`` (s), or None: not an :class:`~hil.estimation.orbit_process.OrbitProcessModel`, a sample
        whose model is not a :class:`~hil.estimation.field_measurement.FieldMeasurementModel` of the
        process's layout with kernel inputs, or samples of different measurement kinds."""
        if type(process) is not OrbitProcessModel or not samples:
            return None
        meas = cls._measurement_arrays(process, samples)
        if meas is None:
            return None
        prop = cls._propagation_arrays(process, [float(s.t_s) for s in samples], float(t0_s))
        return cls(process, samples, t0_s, int(meas[-2].shape[1]), prop, meas)

    def serves(self, process: Any, samples: Sequence[Any], t0_s: float) -> bool:
        """Whether these are the arrays of ``samples`` (the same sample objects, in order) from ``t0_s``
        with ``process``: a fit of the same arc again (e.g. from more starting points) reuses them."""
        return (process is self.process and float(t0_s) == self.t0_s and len(samples) == self.n_samples
                and all(a is b for a, b in zip(samples, self.samples, strict=True)))

    @staticmethod
    def _measurement_arrays(process: OrbitProcessModel, samples: Sequence[Any]) -> tuple[Any, ...] | None:
        """``(nmax, i_bias, n_bias_obs, axis, qi, vector, i_corr, ent, cb_rot, i_rot, M, Cm, cb, y, σ)``
        of the samples, or None (see :meth:`build`)."""
        K = len(samples)
        first: tuple[Any, ...] | None = None
        M = np.empty((K, 3, 3))
        Cm = np.empty((K, 3, 3))
        cb: FloatArray | None = None
        y: FloatArray | None = None
        sig = np.empty(K)
        for k, s in enumerate(samples):
            model = s.model
            yk = np.asarray(s.y, dtype=np.float64).reshape(-1)
            if not isinstance(model, FieldMeasurementModel) or model.m != yk.size:
                return None
            if model.layout.n != process.layout.n:
                return None
            inputs = model.kernel_inputs(float(s.t_s), False)
            if inputs is None:
                return None
            Mk, A, cbk, _, i_bias, n_obs, i_ext, axis, qi, vector, tab = inputs
            nmax = int(model.igrf.nmax)
            const = (nmax, int(i_bias), int(n_obs), int(i_ext), tuple(np.asarray(axis).tolist()), float(qi),
                     bool(vector), id(tab))
            if first is None:
                first = (const, axis, tab)
                cb = np.empty((K, *np.shape(cbk)))
                y = np.empty((K, yk.size))
            elif const != first[0]:
                return None
            assert cb is not None and y is not None
            M[k] = Mk
            if A is None:
                Cm[k] = np.eye(3)
            else:
                body_from_itrf_kernel(A, Mk, Cm[k])
            cb[k] = cbk
            y[k] = yk
            sig[k] = math.sqrt(s.r_nT2)
        assert first is not None
        (nmax, i_bias, n_obs, i_ext, _, qi, vector, _), axis, tab = first
        if tab is None:
            tab = CorrectionTables.empty(nmax)
        return (nmax, i_bias, n_obs, np.ascontiguousarray(axis, dtype=np.float64), qi, vector, tab.start,
                tab.entries(), tab.cb_rot, tab.i_rot, M, Cm, cb, y, sig)

    @staticmethod
    def _propagation_arrays(process: OrbitProcessModel, times: list[float], t0_s: float) -> tuple[Any, ...]:
        """``(nsub (K,), h (K,), stage0 (K,), ms, suns, moons, i_ext, φ (K,))``: the reference's sample
        intervals (a sample not after the previous time is not propagated to), their RK4 sub-steps and
        stage geometry, the ring-current transition."""
        K = len(times)
        nsub = np.zeros(K, dtype=np.int64)
        h = np.zeros(K)
        stage0 = np.zeros(K, dtype=np.int64)
        phi = np.ones(K)
        lay = process.layout
        stage_times = []
        n_stage = 0
        t = t0_s
        for k, tk in enumerate(times):
            if not tk > t:
                continue
            ns, hk = rk4_substeps(t, tk, process.step_s)
            st = t + 0.5 * hk * np.arange(2 * ns + 1, dtype=np.float64)
            st[-1] = tk
            stage_times.append(st)
            nsub[k], h[k], stage0[k] = ns, hk, n_stage
            n_stage += st.shape[0]
            if lay.n_external:
                phi[k] = process.external_transition(t, tk)[0]
            t = tk
        if stage_times:
            se = process.env_cache.lookup(np.concatenate(stage_times), fresh=False)
            ms = np.ascontiguousarray(se.m_j2000_to_itrf)
            suns = np.ascontiguousarray(se.sun_j2000_m)
            moons = np.ascontiguousarray(se.moon_j2000_m)
        else:
            ms, suns, moons = np.zeros((1, 3, 3)), np.zeros((1, 3)), np.zeros((1, 3))
        i_ext = lay.external_start if lay.n_external else -1
        return nsub, h, stage0, ms, suns, moons, i_ext, phi

    def residuals(self, X0: FloatArray, n_samples: int) -> FloatArray:
        """Whitened residuals (N, K·m) of the states ``X0`` (N, n) at t₀ over the first K = ``n_samples``
        samples (non-finite → 1e6)."""
        K = int(n_samples)
        if not 0 < K <= self.n_samples:
            raise ValueError(f"{K} samples asked of an arc of {self.n_samples}")
        proc = self.process
        lay = proc.layout
        X = np.ascontiguousarray(X0, dtype=np.float64)
        nsub, h, stage0, ms, suns, moons, i_ext, phi = self._prop
        nmax, i_bias, n_obs, axis, qi, vector, i_corr, ent, cb_rot, i_rot, M, Cm, cb, y, sig = self._meas
        out = np.empty((X.shape[0], K * self.m))
        args = (X, proc.n_dynamic, lay.has_bstar, nsub, h, stage0, ms, suns, moons, *proc.force_args,
                i_ext, phi, M, Cm, cb, nmax, i_bias, n_obs, axis, qi, vector, i_corr, ent, cb_rot, i_rot,
                y, sig, out)
        batch_residuals_kernel(*args)
        return out

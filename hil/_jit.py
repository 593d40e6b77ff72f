"""numba's ``njit`` with the project's defaults: every kernel of :mod:`hil` is defined through it.

``error_model="numpy"``: a floating-point division by zero gives ±inf or nan, as numpy's does,
instead of raising ``ZeroDivisionError``.  Without the check in every division the loops over
sigma points and stage points vectorise.  A result that is finite is the same either way; the
kernels' callers test their outputs for finiteness (an impossible state, a covariance that is not
positive definite) rather than catching exceptions from inside a kernel.

Importing this module makes the process's numba compilations exclusive across processes
(:func:`hil._jit_cache.serialise_compiles`), so processes started together share one cache safely,
and makes a change to any kernel source recompile every kernel
(:func:`hil._jit_cache.stamp_with_package_sources`).
"""

from __future__ import annotations

from typing import Any

import numba

from hil._jit_cache import serialise_compiles, stamp_with_package_sources

__all__ = ["njit"]

serialise_compiles()
stamp_with_package_sources()


def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit`` (same arguments, bare or called) with ``error_model="numpy"`` unless given."""
    kwargs.setdefault("error_model", "numpy")
    return numba.njit(*args, **kwargs)

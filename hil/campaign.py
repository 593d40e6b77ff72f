"""Campaigns on ``dask.distributed``: the jobs of ``hil paper`` and ``hil sweep``.

    results = run_campaign(fn, items, jobs=2)                          # a LocalCluster here
    results = run_campaign(fn, items, scheduler="tcp://host:8786")     # a running cluster

Every item is one call ``fn(item)`` in a worker process; the results come back in the order of
``items`` whatever order they finish in, so a campaign's numbers do not depend on where or in which
order its jobs ran.  ``jobs = 1`` without a scheduler runs the items in this process, one after the
other.  A progress line per finished job goes to stderr.  Each job starts with what its process holds
so far frozen out of the garbage collector's scans (:func:`gc.freeze`): results do not change, and a
job's collections cost what its own objects cost.

A cluster on other machines (the same project installed on each, the same version)::

    dask scheduler --port 8786                        # on the scheduler host
    dask worker tcp://SCHEDULER:8786 --nworkers 2 --nthreads 1   # on each worker host
    hil sweep --runs 100 --seed 7 --scheduler tcp://SCHEDULER:8786 --out sweep/

Each worker runs one job at a time per process (``--nthreads 1``): the jobs are CPU-bound and use one
BLAS thread each.
"""

from __future__ import annotations

import functools
import gc
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from hil.errors import ConfigError

__all__ = ["run_campaign", "worker_name"]

T = TypeVar("T")
R = TypeVar("R")

#: One BLAS/numba thread per worker process: the cluster is the parallelism.
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def worker_name() -> str:
    """The address of the dask worker running this call, or ``host:pid`` outside a worker."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        import socket

        return f"{socket.gethostname()}:{os.getpid()}"


def _frozen_call(fn: Callable[[T], R], item: T) -> R:
    """``fn(item)`` after moving the objects the worker holds so far (its modules, the compiled kernels'
    dispatchers, caches) into the collector's permanent generation: the job's garbage collections then
    scan the job's own objects only.  What is left unreachable is collected first."""
    gc.collect()
    gc.freeze()
    return fn(item)


def _note(label: str, text: str) -> None:
    sys.stderr.write(f"{label}: {text}\n")
    sys.stderr.flush()


def run_campaign(fn: Callable[[T], R], items: Sequence[T], *, jobs: int | None = None,
                 scheduler: str | None = None, label: str = "campaign",
                 describe: Callable[[int, R], str] | None = None,
                 on_result: Callable[[int, R], None] | None = None) -> list[R | None]:
    """Run ``fn`` over ``items`` (module docstring); returns the results in item order.

    ``jobs``: worker processes of the local cluster (default: the machine's cores); ``scheduler``: the
    address of a running dask scheduler instead.  ``describe(index, result)`` adds to each progress line;
    ``on_result(index, result)`` is called as each job finishes (e.g. to save it).  On Ctrl-C the jobs
    still running are cancelled and the results so far are returned (``None`` for the others).
    """
    n = len(items)
    if jobs is not None and jobs < 1:
        raise ConfigError(f"--jobs {jobs}: need ≥ 1", key="jobs")
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    t0 = time.perf_counter()
    out: list[Any] = [None] * n

    def progress(k: int, i: int) -> None:
        if on_result is not None:
            on_result(i, out[i])
        el = time.perf_counter() - t0
        eta = el / k * (n - k)
        extra = f" — {describe(i, out[i])}" if describe is not None else ""
        _note(label, f"{k}/{n} done, {el / 60.0:.1f} min elapsed, ETA {eta / 60.0:.1f} min{extra}")

    if scheduler is None and (jobs == 1 or n <= 1):
        try:
            for k, item in enumerate(items, 1):
                out[k - 1] = _frozen_call(fn, item)
                progress(k, k - 1)
        except KeyboardInterrupt:
            _note(label, f"interrupted: {sum(r is not None for r in out)}/{n} jobs done")
        return out
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        n_workers = jobs if jobs is not None else (os.cpu_count() or 1)
        cluster = LocalCluster(n_workers=min(n_workers, n), threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=40)
        client = Client(cluster)
        where = f"a local cluster of {min(n_workers, n)} workers"
    else:
        try:
            client = Client(scheduler, timeout=30)
        except OSError as exc:
            raise ConfigError(f"--scheduler {scheduler}: cannot connect ({exc})", key="scheduler") from None
        where = f"the cluster at {scheduler}"
    _note(label, f"{n} jobs on {where}")
    try:
        futures = client.map(functools.partial(_frozen_call, fn), list(items), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for k, fut in enumerate(as_completed(futures), 1):
                i = index[fut.key]
                out[i] = fut.result()
                progress(k, i)
        except KeyboardInterrupt:
            client.cancel(futures)
            _note(label, f"interrupted: {sum(r is not None for r in out)}/{n} jobs done")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return out

"""numba compilations are exclusive across processes (:func:`hil._jit_cache.serialise_compiles`).

numba's cache index is read, extended and written back without a lock; two processes that compile
kernels of one file at once can lose an entry or point one at the other's code.  Every compilation
of a process that imported :mod:`hil._jit` holds an ``flock`` on :func:`compile_lock_path` for as
long as numba's in-process compiler lock.  The lock is checked here as the kernel sees it: another
open file description cannot take it while a compilation runs, and a second process that wants to
compile waits in the kernel's lock queue (``/proc/locks``) until the first lets go.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numba.core import config as numba_config
from numba.core import event

import hil._jit_cache as jit_cache
from hil._jit import njit

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """numba's cache directory (hence the lock file) moved into ``tmp_path`` for one test, so that
    no other process of the machine that compiles at the same time takes part."""
    monkeypatch.setattr(numba_config, "CACHE_DIR", str(tmp_path))
    yield tmp_path


def _try_lock(path: Path) -> bool:
    """Whether a new open file description of ``path`` gets the exclusive lock (released at once)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    finally:
        os.close(fd)  # closing releases a lock it got
    return True


def test_the_lock_file_follows_numba_s_cache_directory(private_cache: Path) -> None:
    assert jit_cache.compile_lock_path() == private_cache / jit_cache.COMPILE_LOCK_NAME


def test_a_compilation_holds_the_file_lock_and_lets_go_after(private_cache: Path) -> None:
    lock_path = jit_cache.compile_lock_path()
    seen: list[bool] = []

    class DuringCompile(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            seen.append(_try_lock(lock_path))

        def on_end(self, ev: event.Event) -> None:
            pass

    @njit
    def twice(x: np.ndarray) -> np.ndarray:
        return 2.0 * x

    with event.install_listener("numba:compile", DuringCompile()):
        assert twice(np.arange(3.0)).tolist() == [0.0, 2.0, 4.0]
    assert seen and not any(seen)  # while numba compiled, nobody else could take the lock
    assert not jit_cache.serialise_compiles().held()
    assert _try_lock(lock_path)  # and afterwards anybody can


def _waiters(path: Path) -> int:
    """Processes blocked on an flock of ``path`` (``/proc/locks`` lists them with ``->``)."""
    ino = os.stat(path).st_ino
    n = 0
    for ln in Path("/proc/locks").read_text().splitlines():
        f = ln.split()
        if "->" in f and "FLOCK" in f:
            dev_ino = f[f.index("->") + 5] if len(f) > f.index("->") + 5 else ""
            if dev_ino.rsplit(":", 1)[-1] == str(ino):
                n += 1
    return n


# Only the kernel's lock table shows that the child waits on the lock rather than being slow; without
# it (not Linux) the two tests above still check that a compilation holds the lock.
@pytest.mark.skipif(not Path("/proc/locks").exists(),
                    reason="needs /proc/locks (Linux) to see the child wait on the lock")
def test_a_second_process_waits_for_the_first_to_finish_compiling(tmp_path: Path) -> None:
    """The test holds the lock as a compiling process would; a child that compiles a kernel blocks
    on it (seen in ``/proc/locks``), and completes once the lock is released."""
    lock_path = tmp_path / jit_cache.COMPILE_LOCK_NAME
    code = ("import numpy as np\n"
            "from hil._jit import njit\n"
            "f = njit(lambda x: x + 1.0)\n"
            "print(f(np.ones(2)).sum())\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(NUMBA_CACHE_DIR=str(tmp_path), PYTHONPATH=str(ROOT))
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX)
    child = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300.0  # imports on a loaded machine; bounded either way
        while _waiters(lock_path) == 0 and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert child.poll() is None, child.communicate()  # it cannot have compiled: the lock is ours
        assert _waiters(lock_path) == 1
    finally:
        os.close(fd)  # releases the lock
        out, err = child.communicate(timeout=300)
    assert child.returncode == 0, err
    assert out.strip() == "4.0"

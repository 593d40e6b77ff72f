"""Where numba keeps the compiled kernels when the installed package cannot hold them.

The kernels are ``@njit(cache=True)``.  numba writes their cache next to the source
(``<package>/<subpackage>/__pycache__``) and, when that is not writable, into the user's cache
directory; when neither is writable (a read-only container image or system install whose user has
no writable home) the first call raises ``RuntimeError: cannot cache function ...: no locator
available``.  :func:`ensure_writable_cache` runs when :mod:`hil` is imported, before any kernel is
defined: if ``NUMBA_CACHE_DIR`` is unset and the package's kernel directories are not writable, it
points ``NUMBA_CACHE_DIR`` at the first writable one of

1. ``$XDG_CACHE_HOME/magnav-hil/numba`` (default ``~/.cache/magnav-hil/numba``),
2. ``<temp dir>/magnav-hil-numba-<uid>`` (created with mode 0700; used only when it is a real
   directory owned by this user and writable by nobody else, because numba loads pickles from it),
3. a new private temporary directory,

and issues one :class:`JitCacheWarning` naming it.  The variable is inherited by child processes,
so a service and the processes it starts share one cache and warn once.

numba's cache is not safe for processes that compile the same kernels at the same time: each
function's index file is read, extended and written back without a lock, so two processes that
save different signatures (or CPU targets) of one function at once can both number their entry
``.2``, one index entry is lost and the other can point at the other's machine code, which
crashes the next process that loads it (numba issues 4807 and 10128).  Two services started
together on a fresh installation, or the workers of a campaign, do exactly that.
:func:`serialise_compiles` makes every numba compilation of a process that imported :mod:`hil._jit`
hold an exclusive ``flock`` on one lock file beside the cache (:func:`compile_lock_path`) for as long
as it holds numba's own in-process compiler lock.  A process that waits then finds the kernels the
other one compiled in the cache and loads them instead of compiling them again.  Where the file
cannot be opened or locked (no writable cache, a file system without locks) compiling goes on
unlocked, as numba alone would.

numba marks a function's cache as fresh by a hash of the function's own source file.  A kernel
that calls (and inlines) kernels of other modules, or freezes their constants, would then load its
old machine code after only those modules changed, as after a ``git pull`` into an editable
install.  :func:`stamp_with_package_sources` makes the freshness stamp of every :mod:`hil` kernel the
hash of all the kernel sources together (:func:`kernel_sources_digest`): a change to any of them
recompiles every kernel once.
"""

from __future__ import annotations

import functools
import hashlib
import os
import stat
import sys
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Any

__all__ = ["COMPILE_LOCK_NAME", "JitCacheWarning", "KERNEL_DIRS", "compile_lock_path",
           "ensure_writable_cache", "kernel_sources_digest", "serialise_compiles",
           "stamp_with_package_sources", "writable_dir"]

#: Subpackages of :mod:`hil` that define ``cache=True`` kernels (their ``__pycache__`` holds the cache).
KERNEL_DIRS = ("physics", "geomag", "estimation")


#: The lock file every compiling process holds (in ``NUMBA_CACHE_DIR``, else in ``hil/__pycache__``).
COMPILE_LOCK_NAME = "magnav-hil-numba-compile.lock"


class JitCacheWarning(UserWarning):
    """The package directory is read-only: numba's cache went elsewhere."""


def writable_dir(path: Path) -> bool:
    """Whether ``path`` exists or can be created, and a file can be created in it (the test numba
    itself applies: permission bits alone say nothing on a read-only mount or for root)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return False
    return True


def _private_dir(path: Path) -> bool:
    """``path`` is (or was just made) a directory of this user's, not group- or world-writable."""
    try:
        path.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return False
    getuid = getattr(os, "getuid", None)
    if not stat.S_ISDIR(st.st_mode) or (getuid is not None and st.st_uid != getuid()):
        return False
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return False
    return writable_dir(path)


def _candidates() -> list[Path]:
    out = []
    xdg = os.environ.get("XDG_CACHE_HOME")
    home = Path(xdg) if xdg else Path(os.path.expanduser("~")) / ".cache"
    if str(home).startswith("~"):  # no home directory to expand
        home = Path()
    if home.is_absolute():
        out.append(home / "magnav-hil" / "numba")
    return out


def ensure_writable_cache(package_dir: Path | None = None) -> Path | None:
    """Set ``NUMBA_CACHE_DIR`` when the package's kernel directories are read-only (module docstring).

    Returns the directory chosen, or None when nothing had to change (``NUMBA_CACHE_DIR`` already
    set, or the package is writable).  Never raises.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    pkg = package_dir if package_dir is not None else Path(__file__).resolve().parent
    dirs = [pkg / d / "__pycache__" for d in KERNEL_DIRS if (pkg / d).is_dir()]
    if all(writable_dir(d) for d in dirs):
        return None
    chosen: Path | None = None
    for c in _candidates():
        if writable_dir(c):
            chosen = c
            break
    if chosen is None:
        try:
            tmp = Path(tempfile.gettempdir())
        except OSError:
            tmp = None
        if tmp is not None:
            uid = getattr(os, "getuid", lambda: "user")()
            shared = tmp / f"magnav-hil-numba-{uid}"
            if _private_dir(shared):
                chosen = shared
            else:
                try:
                    chosen = Path(tempfile.mkdtemp(prefix="magnav-hil-numba-"))
                except OSError:
                    chosen = None
    if chosen is None:
        warnings.warn(f"numba's kernel cache cannot be written: {pkg} is read-only and no cache or "
                      "temporary directory is writable; set NUMBA_CACHE_DIR to a writable directory",
                      JitCacheWarning, stacklevel=2)
        return None
    os.environ["NUMBA_CACHE_DIR"] = str(chosen)
    cfg = sys.modules.get("numba.core.config")
    if cfg is not None:  # numba was imported first: it read the environment already
        setattr(cfg, "CACHE_DIR", str(chosen))  # noqa: B010 - a module attribute numba reads
    warnings.warn(f"{pkg} is read-only: numba's kernel cache is kept in {chosen} "
                  "(set NUMBA_CACHE_DIR to choose another place)", JitCacheWarning, stacklevel=2)
    return chosen


def compile_lock_path() -> Path:
    """The file whose ``flock`` serialises numba compilations across processes: in numba's cache
    directory when ``NUMBA_CACHE_DIR`` is set (by the user or by :func:`ensure_writable_cache`), else
    in this package's ``__pycache__``, beside the kernel caches."""
    cfg = sys.modules.get("numba.core.config")
    cache_dir = getattr(cfg, "CACHE_DIR", "") if cfg is not None else os.environ.get("NUMBA_CACHE_DIR", "")
    base = Path(cache_dir) if cache_dir else Path(__file__).resolve().parent / "__pycache__"
    return base / COMPILE_LOCK_NAME


class _CompileLock:
    """A listener on numba's ``numba:compiler_lock`` event (:mod:`numba.core.event`): numba
    broadcasts its start before it takes its in-process compiler lock and its end after it let go.
    The outermost start of a thread takes this object's own re-entrant lock, then the file lock;
    the matching end releases both.  Taking the thread lock first keeps the order of the two locks
    the same for every thread, and makes the depth count a single thread's."""

    def __init__(self) -> None:
        self._thread_lock = threading.RLock()
        self._depth = 0
        self._fd: int | None = None
        self._pid = 0
        self._path: Path | None = None
        self._unavailable_path: Path | None = None  # could not be opened or locked: not tried again

    def _open(self) -> int | None:
        path = compile_lock_path()
        if self._fd is not None and self._pid == os.getpid() and path == self._path:
            return self._fd
        if self._pid == os.getpid():
            self._close()  # the cache directory changed
        self._fd = None  # a forked child shares the parent's open file, hence its lock: open anew
        if path == self._unavailable_path:
            return None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o600)
        except OSError:
            self._unavailable_path = path
            return None
        self._pid, self._path = os.getpid(), path
        return self._fd

    def on_start(self, event: Any) -> None:
        self._thread_lock.acquire()
        if self._depth == 0:
            fd = self._open()
            if fd is not None:
                try:
                    import fcntl

                    fcntl.flock(fd, fcntl.LOCK_EX)
                except (ImportError, OSError):
                    self._unavailable_path = self._path
                    self._close()
                except BaseException:  # interrupted while waiting: numba will not take its lock
                    self._thread_lock.release()
                    raise
        self._depth += 1

    def on_end(self, event: Any) -> None:
        if self._depth == 0:  # registered while a compilation was under way
            return
        self._depth -= 1
        if self._depth == 0 and self._fd is not None:
            try:
                import fcntl

                fcntl.flock(self._fd, fcntl.LOCK_UN)
            except (ImportError, OSError):
                self._close()
        self._thread_lock.release()

    def _close(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None

    def held(self) -> bool:
        """Whether this process holds the file lock now (for tests)."""
        return self._depth > 0 and self._fd is not None


_compile_lock: _CompileLock | None = None


def serialise_compiles() -> _CompileLock:
    """Register the cross-process compile lock with numba (module docstring); idempotent.
    Returns the listener."""
    global _compile_lock
    if _compile_lock is None:
        from numba.core import event

        lock = _CompileLock()

        class _Listener(event.Listener):
            def on_start(self, ev: Any) -> None:
                lock.on_start(ev)

            def on_end(self, ev: Any) -> None:
                lock.on_end(ev)

        event.register("numba:compiler_lock", _Listener())
        _compile_lock = lock
    return _compile_lock


#: The package's own directory (the kernels' sources are below it).
_PACKAGE_DIR = Path(__file__).resolve().parent


def kernel_sources_digest(package_dir: Path | None = None) -> bytes:
    """SHA-256 over the path and content of every ``.py`` file of the :data:`KERNEL_DIRS` and of
    ``_jit.py`` below ``package_dir`` (default: this package), in sorted order: what the kernels
    are compiled from, the modules they inline and the constants they freeze."""
    root = package_dir if package_dir is not None else _PACKAGE_DIR
    files = sorted({root / "_jit.py", *(f for d in KERNEL_DIRS for f in (root / d).rglob("*.py"))})
    h = hashlib.sha256()
    for f in files:
        if not f.is_file():
            continue
        h.update(f.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.digest()


@functools.cache
def _process_digest() -> bytes:
    """:func:`kernel_sources_digest` of this package, once per process: the sources the process's
    kernels were defined from (an edit while it runs does not change the code it compiles)."""
    return kernel_sources_digest()


def _in_package(py_file: str) -> bool:
    try:
        Path(py_file).resolve().relative_to(_PACKAGE_DIR)
    except (OSError, ValueError):
        return False
    return True


_stamped = False


def stamp_with_package_sources() -> bool:
    """Make :func:`kernel_sources_digest` the cache freshness stamp of every kernel defined in this
    package (module docstring); numba's own locators, in numba's order, decide where the cache is.
    Functions outside the package keep numba's stamp.  Idempotent; False when this numba has no
    locator list to extend (its own stamp then applies)."""
    global _stamped
    if _stamped:
        return True
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None)
    classes = getattr(impl, "_locator_classes", None)
    if not isinstance(classes, list):
        return False

    class _PackageStamp:
        @classmethod
        def from_function(cls, py_func: Any, py_file: str) -> Any:
            if not _in_package(py_file):
                return None
            return super().from_function(py_func, py_file)  # type: ignore[misc]

        def get_source_stamp(self) -> bytes:
            return _process_digest()

    ours = [type(f"Package{base.__name__}", (_PackageStamp, base), {})
            for base in (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator,
                         caching.UserWideCacheLocator)]
    classes[:0] = ours
    _stamped = True
    return True

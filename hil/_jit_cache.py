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
"""

from __future__ import annotations

import os
import stat
import sys
import tempfile
import warnings
from pathlib import Path

__all__ = ["JitCacheWarning", "KERNEL_DIRS", "ensure_writable_cache", "writable_dir"]

#: Subpackages of :mod:`hil` that define ``cache=True`` kernels (their ``__pycache__`` holds the cache).
KERNEL_DIRS = ("physics", "geomag", "estimation")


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

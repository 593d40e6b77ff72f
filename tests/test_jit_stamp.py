"""A change to any kernel source makes every cached kernel stale
(:func:`hil._jit_cache.stamp_with_package_sources`).

numba stamps a function's cache with the hash of that function's own file.  The filter kernels
inline kernels of other modules (``compiled_common``, ``compiled_forces``) and freeze constants of
``hil.physics.constants``, so with numba's stamp an edit of those modules alone left the old machine
code in use.  Every kernel of :mod:`hil` is stamped with the hash of all kernel sources instead.
"""

from __future__ import annotations

import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numba
from numba.core import caching

import hil._jit_cache as jit_cache
from hil._jit import njit

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hil"


def _tree(tmp_path: Path) -> Path:
    """A copy of the package's kernel sources, ``_jit.py`` and one module outside the kernel dirs."""
    root = tmp_path / "hil"
    for d in jit_cache.KERNEL_DIRS:
        shutil.copytree(PACKAGE / d, root / d, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy2(PACKAGE / "_jit.py", root / "_jit.py")
    shutil.copy2(PACKAGE / "cli.py", root / "cli.py")
    return root


def test_the_digest_follows_every_kernel_source_and_nothing_else(tmp_path: Path) -> None:
    root = _tree(tmp_path)
    d0 = jit_cache.kernel_sources_digest(root)
    assert d0 == jit_cache.kernel_sources_digest(PACKAGE)  # the same sources, wherever they lie

    common = root / "estimation" / "compiled_common.py"  # inlined into the UKF and EKF kernels
    common.write_text(common.read_text(encoding="utf-8") + "\n# edited\n", encoding="utf-8")
    d1 = jit_cache.kernel_sources_digest(root)
    assert d1 != d0

    (root / "cli.py").write_text("# not a kernel source\n", encoding="utf-8")
    assert jit_cache.kernel_sources_digest(root) == d1

    const = root / "physics" / "constants.py"  # frozen into the compiled code as constants
    const.write_text(const.read_text(encoding="utf-8").replace("6371200.0", "6371200.5"), encoding="utf-8")
    assert jit_cache.kernel_sources_digest(root) != d1


def test_package_kernels_carry_the_digest_and_other_functions_numbas_stamp() -> None:
    from hil.estimation import compiled_ukf

    assert jit_cache.stamp_with_package_sources()
    kernel = compiled_ukf.ukf_predict_kernel
    locator = kernel._cache._impl.locator
    assert type(locator).__name__.startswith("Package")
    assert locator.get_source_stamp() == jit_cache.kernel_sources_digest()

    @njit(cache=True)
    def outside(x):  # pragma: no cover - compiled
        return 2.0 * x

    other = outside._cache._impl.locator
    assert not type(other).__name__.startswith("Package")
    assert type(other) in caching.CacheImpl._locator_classes


def test_the_cache_numba_writes_is_stamped_with_the_digest(tmp_path: Path) -> None:
    """A kernel compiled in a fresh process into a private cache: its index holds the digest."""
    code = ("import numpy as np\n"
            "from hil.estimation.compiled_common import cholesky_lower\n"
            "a = np.array([[4.0, 2.0], [2.0, 3.0]]); lo = np.empty((2, 2))\n"
            "assert cholesky_lower(a, lo)\n")
    env = {"PATH": "/usr/bin:/bin", "NUMBA_CACHE_DIR": str(tmp_path), "HOME": str(tmp_path)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=600)
    indexes = [p for p in tmp_path.rglob("*.nbi") if "cholesky_lower" in p.name]
    assert len(indexes) == 1
    with open(indexes[0], "rb") as f:
        version = pickle.load(f)
        stamp, overloads = pickle.loads(f.read())
    assert version == numba.__version__
    assert overloads
    assert stamp == jit_cache.kernel_sources_digest()

"""A read-only install runs: ``hil estimate`` from a package on a read-only mount, with no writable home.

The package (``hil`` and ``firmware_sim``, without any ``__pycache__``) is copied to a directory that
a private mount namespace (``unshare -m``) bind-mounts read-only, so writes fail with EROFS even for
root.  ``HOME`` points into the same read-only tree and ``NUMBA_CACHE_DIR`` is unset, so neither of
numba's own cache locations is writable: without a fallback the first kernel call raises
``RuntimeError: cannot cache function ...: no locator available``.  The run must succeed, warn once,
and keep the compiled kernels in the temporary directory it was given.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import make_recording

from hil.io.mcap_sink import read_mcap

ROOT = Path(__file__).resolve().parents[1]
#: 0.2 h at 12 s: 61 samples.
SCENARIO = """
name = "readonly-600km"
epoch = "2000-01-01T12:00:00Z"
duration_h = 0.2
sample_interval_s = 12.0
[orbit]
perigee_altitude_km = 600.0
inclination_deg = 98.3
"""
N_SAMPLES = 61


def _ro_mount_works(tmp: Path) -> bool:
    probe = tmp / "probe"
    probe.mkdir()
    script = f'mount --bind "{probe}" "{probe}" && mount -o remount,bind,ro "{probe}" && ! touch "{probe}/x"'
    try:
        cp = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, timeout=30,
                            check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return cp.returncode == 0 and not (probe / "x").exists()


@pytest.mark.slow
def test_estimate_runs_from_a_read_only_install(tmp_path: Path) -> None:
    if shutil.which("unshare") is None or not _ro_mount_works(tmp_path):
        pytest.skip("needs unshare -m and a read-only bind mount (root or CAP_SYS_ADMIN)")
    rec = make_recording(tmp_path / "data", SCENARIO)
    ro = tmp_path / "ro"
    site = ro / "site"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for pkg in ("hil", "firmware_sim"):
        shutil.copytree(ROOT / pkg, site / pkg, ignore=ignore)
    (ro / "home").mkdir()
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("NUMBA_") and k not in ("XDG_CACHE_HOME", "PYTHONPATH")}
    env.update(PYTHONPATH=str(site), HOME=str(ro / "home"), TMPDIR=str(tmpdir))
    cmd = [sys.executable, "-c",
           "import sys, hil; print('hil from', hil.__file__, file=sys.stderr); "
           "from hil.cli import main; sys.exit(main(sys.argv[1:]))",
           "estimate", str(rec), "--out", str(out), "--no-rrd", "--quiet", "--json"]
    script = (f'mount --bind "{ro}" "{ro}" && mount -o remount,bind,ro "{ro}" && '
              f'! touch "{site}/hil/writable" 2>/dev/null && exec "$@"')
    cp = subprocess.run(["unshare", "-m", "sh", "-c", script, "sh", *cmd], capture_output=True, text=True,
                        env=env, cwd=tmp_path, timeout=1800, check=False)
    assert cp.returncode == 0, cp.stderr[-4000:]
    assert f"hil from {site / 'hil' / '__init__.py'}" in cp.stderr  # the read-only copy ran
    assert not (site / "hil" / "writable").exists()  # the mount was read-only
    warned = [ln for ln in cp.stderr.splitlines() if "JitCacheWarning" in ln]
    assert len(warned) == 1, cp.stderr[-4000:]
    cache = tmpdir / f"magnav-hil-numba-{os.getuid()}"
    assert str(cache) in warned[0]
    assert (cache.stat().st_mode & 0o077) == 0  # private: numba loads pickles from it
    assert any(cache.rglob("*.nbi")) and any(cache.rglob("*.nbc"))  # the kernels were cached there
    assert not any((site / "hil").rglob("*.nbi"))
    summary = json.loads(cp.stdout)
    assert summary["counters"]["samples_processed"] == N_SAMPLES
    assert len(read_mcap(out / "run.mcap").topics["/estimate/state"]) == N_SAMPLES

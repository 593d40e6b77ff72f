"""A crash in compiled code names where it happened: both command-line programs enable
:mod:`faulthandler`, so a segmentation fault (in a numba kernel, a native extension) prints the
Python stack of every thread to stderr before the process dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("module", ["hil.cli", "firmware_sim.cli"])
def test_a_segfault_after_the_cli_started_prints_the_python_stack(module: str) -> None:
    code = ("import ctypes, sys\n"
            f"from {module} import main\n"
            "main([])  # no command: prints its help, returns 2\n"
            "def crash_here():\n"
            "    ctypes.string_at(0)\n"
            "crash_here()\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("PYTHONFAULTHANDLER", None)
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300,
                        check=False)
    assert cp.returncode == -signal.SIGSEGV, cp.stderr[-2000:]
    assert "Fatal Python error: Segmentation fault" in cp.stderr
    assert "in crash_here" in cp.stderr

"""Serve a ``.rrd`` with the Rerun web viewer and screenshot it in headless Debian chromium.

    python .ci/browser/rerun_screenshot.py RUN.rrd OUT.png [--width 1600] [--height 1000]

Starts ``python -m rerun --serve-web`` on two free loopback ports, opens the viewer page with
``screenshot.mjs`` (playwright-core driving ``/usr/bin/chromium`` with the software rasteriser; no
browser download), waits until the page has settled and writes OUT.png.  Also used as a module
(:func:`screenshot_rrd`) by ``tests/test_rerun_browser.py``.  Needs ``npm install`` in this
directory first (``.ci/run`` does it).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

HERE = Path(__file__).resolve().parent
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")


def browser_available() -> str | None:
    """None when chromium, node and playwright-core are there, else what is missing."""
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} missing (apt-get install chromium)"
    if not (HERE / "node_modules" / "playwright-core").is_dir():
        return f"playwright-core missing (npm install in {HERE})"
    if subprocess.run(["node", "--version"], capture_output=True).returncode != 0:
        return "node missing"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun --serve-web exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            time.sleep(0.3)
    raise RuntimeError(f"rerun --serve-web did not listen on {port} within {timeout_s:.0f} s")


def screenshot_rrd(rrd: Path, out_png: Path, *, width: int = 1600, height: int = 1000,
                   timeout_s: float = 420.0, log: Path | None = None) -> bool:
    """Screenshot the viewer showing ``rrd``; True when the page settled (two identical frames)."""
    web, grpc = _free_port(), _free_port()
    env = dict(os.environ, RERUN_ANALYTICS="false")
    log_fh = open(log, "wb") if log is not None else subprocess.DEVNULL  # noqa: SIM115
    server = subprocess.Popen([sys.executable, "-m", "rerun", "--serve-web", "--bind", "127.0.0.1",
                               "--web-viewer-port", str(web), "--port", str(grpc), str(rrd)],
                              stdout=log_fh, stderr=subprocess.STDOUT, env=env,
                              start_new_session=True)  # `python -m rerun` runs the viewer binary as a child
    try:
        _wait_port(web, server, 60.0)
        _wait_port(grpc, server, 60.0)
        url = f"http://127.0.0.1:{web}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        r = subprocess.run(["node", str(HERE / "screenshot.mjs"), url, str(out_png), "--width", str(width),
                            "--height", str(height), "--timeout-s", str(int(timeout_s))],
                           capture_output=True, text=True, timeout=timeout_s + 240)
        if r.returncode not in (0, 3) or not out_png.is_file():
            raise RuntimeError(f"screenshot failed ({r.returncode}): {r.stdout}{r.stderr}")
        return r.returncode == 0
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):  # the launcher and the binary: the whole group
            try:
                os.killpg(server.pid, sig)
            except ProcessLookupError:
                break
            try:
                server.wait(10)
                break
            except subprocess.TimeoutExpired:
                continue
        if log is not None:
            log_fh.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rrd", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    a = p.parse_args()
    missing = browser_available()
    if missing:
        print(missing, file=sys.stderr)
        return 1
    settled = screenshot_rrd(a.rrd, a.out, width=a.width, height=a.height)
    print(f"{a.out} ({'settled' if settled else 'not settled: last frame'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

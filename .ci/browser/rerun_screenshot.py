"""Serve a ``.rrd`` with the Rerun web viewer and screenshot it in headless Debian chromium.

    python .ci/browser/rerun_screenshot.py RUN.rrd OUT.png [--width 1600] [--height 1000]

Starts ``python -m rerun --serve-web`` on two free loopback ports (fresh ones when another process
takes one first), opens the viewer page with ``screenshot.mjs`` (playwright-core driving
``/usr/bin/chromium`` with the software rasteriser; no browser download), waits until the page has
settled and writes OUT.png.  Also used as a module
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


def _free_ports(n: int) -> list[int]:
    """``n`` distinct loopback ports that were free a moment ago (all bound at once, then released)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def _log_tail(log: Path, n_chars: int = 2000) -> str:
    try:
        return log.read_bytes()[-n_chars:].decode("utf-8", "replace")
    except OSError:
        return ""


def _wait_ready(web: int, grpc: int, proc: subprocess.Popen[bytes], log: Path,
                timeout_s: float, web_grace_s: float = 5.0) -> str | None:
    """None once the server's log says both ports are served, else why not.

    The log, not a connect, is the proof: a port another process took still accepts connections, and
    the viewer binary, failing to bind its web port, often keeps running without a word.  So a web
    port not served ``web_grace_s`` after the gRPC one counts as taken.
    """
    hosting = f"Hosting a web-viewer at http://127.0.0.1:{web}"
    listening = f"gRPC connections on 127.0.0.1:{grpc}"
    deadline = time.monotonic() + timeout_s
    grpc_seen: float | None = None
    while time.monotonic() < deadline:
        text = _log_tail(log, 1 << 20)
        if "Address already in use" in text:
            return "a port was taken"
        if hosting in text and listening in text:
            return None
        if proc.poll() is not None:
            return f"rerun --serve-web exited with {proc.returncode}"
        if listening in text:
            grpc_seen = time.monotonic() if grpc_seen is None else grpc_seen
            if time.monotonic() - grpc_seen > web_grace_s:
                return "a port was taken (web port not served)"
        time.sleep(0.2)
    return f"rerun --serve-web did not serve {web} and {grpc} within {timeout_s:.0f} s"


def _start_server(rrd: Path, log: Path, attempts: int = 3,
                  timeout_s: float = 30.0) -> tuple[subprocess.Popen[bytes], int, int]:
    """Start the viewer's web and gRPC servers; start again on fresh ports when one was taken."""
    env = dict(os.environ, RERUN_ANALYTICS="false")
    for attempt in range(attempts):
        web, grpc = _free_ports(2)
        with open(log, "wb") as log_fh:
            server = subprocess.Popen([sys.executable, "-m", "rerun", "--serve-web", "--bind", "127.0.0.1",
                                       "--web-viewer-port", str(web), "--port", str(grpc), str(rrd)],
                                      stdout=log_fh, stderr=subprocess.STDOUT, env=env,
                                      start_new_session=True)  # `python -m rerun` runs the binary as a child
        try:
            why = _wait_ready(web, grpc, server, log, timeout_s)
        except BaseException:
            _stop(server)
            raise
        if why is None:
            return server, web, grpc
        _stop(server)
        if attempt + 1 == attempts or not why.startswith("a port was taken"):
            raise RuntimeError(f"{why}; its log ends:\n{_log_tail(log)}")
    raise AssertionError("unreachable")


def _stop(server: subprocess.Popen[bytes]) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):  # the launcher and the binary: the whole group
        try:
            os.killpg(server.pid, sig)
        except ProcessLookupError:
            return
        try:
            server.wait(10)
            return
        except subprocess.TimeoutExpired:
            continue


def screenshot_rrd(rrd: Path, out_png: Path, *, width: int = 1600, height: int = 1000,
                   timeout_s: float = 420.0, log: Path | None = None) -> bool:
    """Screenshot the viewer showing ``rrd``; True when the page settled (two identical frames).

    The server's output goes to ``log`` (default: beside ``out_png``); its tail is in the error when
    the server exits early.
    """
    log = log if log is not None else out_png.with_suffix(".serve.log")
    server, web, grpc = _start_server(rrd, log)
    try:
        url = f"http://127.0.0.1:{web}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        r = subprocess.run(["node", str(HERE / "screenshot.mjs"), url, str(out_png), "--width", str(width),
                            "--height", str(height), "--timeout-s", str(int(timeout_s))],
                           capture_output=True, text=True, timeout=timeout_s + 240)
        if r.returncode not in (0, 3) or not out_png.is_file():
            raise RuntimeError(f"screenshot failed ({r.returncode}): {r.stdout}{r.stderr}")
        return r.returncode == 0
    finally:
        _stop(server)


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

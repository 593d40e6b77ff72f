"""The .rrd as a person sees it: the Rerun web viewer in headless Debian chromium, judged by its pixels.

A recording cut from the shipped MAGSAT-like one (the first ``HIL_BROWSER_HOURS`` hours, default 3)
goes through ``hil estimate``; ``python -m rerun --serve-web`` hosts it and ``.ci/browser``'s
playwright-core script screenshots the page with the software rasteriser once it has settled.  The
screenshot stays in the test's temporary directory; with ``HIL_SCREENSHOT_DIR`` set it is also copied
there (``docs/images`` is made that way with ``HIL_BROWSER_HOURS=48``).

Needs ``/usr/bin/chromium`` and ``npm install`` in ``.ci/browser`` (``.ci/run`` installs both); without
them the test is skipped, unless ``HIL_REQUIRE_BROWSER=1`` (set by ``.ci/run``) makes that a failure.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "recordings" / "magsat-1980-02-02"

pytestmark = pytest.mark.slow


def _shooter() -> Any:
    spec = importlib.util.spec_from_file_location("rerun_screenshot", ROOT / ".ci" / "browser" /
                                                  "rerun_screenshot.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cut_recording(dst: Path, hours: float) -> None:
    """The first ``hours`` of the shipped recording (frames, truth, scenario)."""
    dst.mkdir(parents=True, exist_ok=True)
    with open(RECORDING / "frames.log") as f:
        lines = f.readlines()
    t0 = float(lines[0].split(")")[0].lstrip("("))
    (dst / "frames.log").write_text("".join(ln for ln in lines
                                            if float(ln.split(")")[0].lstrip("(")) < t0 + hours * 3600.0))
    truth = (RECORDING / "truth.csv").read_text().splitlines()
    n = int(round(hours * 3600.0 / 12.0))
    (dst / "truth.csv").write_text("\n".join(truth[: n + 1]) + "\n")
    shutil.copy(RECORDING / "scenario.toml", dst / "scenario.toml")


def top_left_panel(img: np.ndarray) -> tuple[int, int, int]:
    """(top, bottom, right) pixel bounds of the viewer's top-left view, found from the panel separators
    (uniform grey 223 lines between views)."""
    h, w, _ = img.shape
    grey = np.abs(img - 223).max(axis=2) <= 3
    band = slice(int(0.08 * h), int(0.18 * h))
    right = next(x for x in range(int(0.15 * w), int(0.6 * w)) if grey[band, x].all())
    rows = [y for y in range(int(0.02 * h), h) if grey[y, 10:right - 10].all()]
    return rows[0], rows[1], right


def plotted_span(img: np.ndarray) -> float:
    """Fraction of the top-left plot's width between its leftmost and rightmost drawn pixel (line or
    marker; the time cursor, a full-height column, left out)."""
    h, w, _ = img.shape
    top, bottom, right = top_left_panel(img)
    plot = img[top + 32: bottom - 18, int(0.03 * w): right - 4]  # below the title bar, above the x labels
    ink = plot.min(axis=2) < 150
    cols = np.flatnonzero(ink.any(axis=0) & (ink.mean(axis=0) < 0.8))
    return float((cols.max() - cols.min() + 1) / plot.shape[1]) if cols.size else 0.0


def _near(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> np.ndarray:
    return np.abs(img - np.asarray(rgb)).max(axis=2) <= tol


def test_web_viewer_opens_on_the_whole_arc(tmp_path: Path) -> None:
    shooter = _shooter()
    missing = shooter.browser_available()
    if missing:
        if os.environ.get("HIL_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser test required but {missing}")
        pytest.skip(missing)
    import matplotlib.image as mpimg

    from hil.estimate import estimate

    hours = float(os.environ.get("HIL_BROWSER_HOURS", "3"))
    rec = tmp_path / "rec"
    _cut_recording(rec, hours)
    res = estimate(rec, rrd_path=tmp_path / "run.rrd", mcap_path=None)
    assert res.rrd_path is not None and res.rrd_path.stat().st_size > 0
    png = tmp_path / "rerun-web-viewer.png"
    settled = shooter.screenshot_rrd(res.rrd_path, png, log=tmp_path / "serve.log")
    out_dir = os.environ.get("HIL_SCREENSHOT_DIR")
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        shutil.copy(png, Path(out_dir) / f"rerun-web-viewer-{hours:g}h.png")
    assert settled, f"the page did not settle: last frame in {png}"
    img = (mpimg.imread(png)[..., :3] * 255).astype(int)
    # the RSS panel (top left) draws the track across the whole arc, not the viewer's last ~50 s
    span = plotted_span(img)
    assert span >= 0.85, f"RSS line spans {span:.0%} of its panel (screenshot {png})"
    # right column: the 3D view and the ground track show both trajectories
    h, w, _ = img.shape
    right = img[int(0.05 * h):, int(0.6 * w):]
    assert _near(right, (44, 160, 44)).sum() > 2000, "no truth (green) in the 3D / ground-track views"
    assert _near(right, (31, 119, 180)).sum() > 500, "no estimate (blue) in the 3D / ground-track views"


def test_viewer_server_moves_off_a_port_another_process_holds(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A web port taken between the choice and the bind makes the server exit; it is started again on
    fresh ports instead of failing the screenshot."""
    import socket

    import rerun as rr

    shooter = _shooter()
    rrd = tmp_path / "tiny.rrd"
    rec = rr.RecordingStream("hil-port-test")
    rec.save(str(rrd))
    rec.log("x", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken = int(held.getsockname()[1])
        real = shooter._free_ports
        calls: list[list[int]] = []

        def ports(n: int) -> list[int]:
            got = [taken, real(1)[0]] if not calls else real(n)
            calls.append(got)
            return got

        monkeypatch.setattr(shooter, "_free_ports", ports)
        server, web, grpc = shooter._start_server(rrd, tmp_path / "serve.log")
        try:
            assert len(calls) == 2 and web != taken and web != grpc
            assert server.poll() is None
        finally:
            shooter._stop(server)
    assert server.poll() is not None

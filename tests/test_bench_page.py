"""The benchmark page (``hil bench --page``) renders from a figures dict alone, nothing timed.

A small fabricated ``--json`` object, one figure on each side of its target and one absent, is
rendered by :func:`hil.bench.render_page` and through ``hil bench --from-json FILE --page PATH``
(which must measure nothing): every target of :data:`hil.bench.TARGETS` has its row with the right
verdict, and the run's date, command and machine are on the page.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import hil.bench.cli
from hil.bench import BENCH_KEYS, TARGETS, render_page, verdict
from hil.cli import main as hil_main


def _figures() -> tuple[dict[str, Any], dict[str, str]]:
    """A figures dict and the verdict each target must get: met, missed, not measured in turn."""
    r: dict[str, Any] = dict.fromkeys(BENCH_KEYS)
    want: dict[str, str] = {}
    for i, (key, (op, target)) in enumerate(TARGETS.items()):
        kind = ("met", "missed", "not measured")[i % 3]
        better = 0.5 if op == "<=" else 2.0
        r[key] = {"met": target * better, "missed": target / better, "not measured": None}[kind]
        want[key] = kind
    r.update({"machine": {"cpu": "Fabricated CPU 9000", "cores_logical": 4, "cores_usable": 3,
                          "load_average_1_5_15": [0.5, 0.25, 0.125], "python": "3.11.0"},
              "date_utc": "2000-01-01T12:00:00+00:00", "command": "hil bench --samples 7",
              "recording": "recordings/magsat-1980-02-02", "ukf_update_reference_us": 210.0,
              "filterpy_ukf_update_us": 4200.0, "filterpy_agreement_m": 1e-8, "notes": ["a note"]})
    return r, want


def _target_row(page: str, key: str) -> list[str]:
    """The cells of ``key``'s row in the targets table (figure, key, measured, target, verdict)."""
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in page.splitlines()
            if line.startswith("| ")]
    hits = [cells for cells in rows if len(cells) == 5 and cells[1] == f"`{key}`"]
    assert len(hits) == 1, (key, hits)
    return hits[0]


def _check(page: str, r: dict[str, Any], want: dict[str, str]) -> None:
    for key, kind in want.items():
        cells = _target_row(page, key)
        assert cells[-1] == kind, (key, cells)
        assert verdict(key, r) == kind
        op, target = TARGETS[key]
        assert cells[-2].startswith(f"{'≤' if op == '<=' else '≥'} {target:,g}"), (key, cells)
        assert (cells[2] == "not measured") == (kind == "not measured"), (key, cells)
    assert "2000-01-01T12:00:00+00:00" in page and "`hil bench --samples 7`" in page
    assert "Fabricated CPU 9000" in page and "3 usable of 4" in page and "0.5, 0.25, 0.125" in page
    assert "a note" in page and "## What is measured" in page and "## Reading the targets" in page


def test_page_renders_targets_and_verdicts() -> None:
    r, want = _figures()
    assert set(want.values()) == {"met", "missed", "not measured"}
    _check(render_page(r), r, want)


def test_page_from_json_measures_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    r, want = _figures()
    src = tmp_path / "bench.json"
    src.write_text(json.dumps(r), encoding="utf-8")
    page = tmp_path / "benchmarks.md"

    def no_run(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("--from-json must not measure")

    monkeypatch.setattr(hil.bench.cli, "run_bench", no_run)
    assert hil_main(["bench", "--from-json", str(src), "--page", str(page)]) == 0
    text = page.read_text(encoding="utf-8")
    _check(text, r, want)
    assert text == render_page(json.loads(src.read_text(encoding="utf-8")))
    assert "| benchmark | measured | target |" in capsys.readouterr().out
    assert hil_main(["bench", "--from-json", str(src), "--quick"]) == 2
    assert hil_main(["bench", "--from-json", str(tmp_path / "missing.json")]) == 2


def _step(tag: str, target: float, e2e: float, lost: int) -> dict[str, Any]:
    return {"step": tag, "target_frames_per_s": target, "end_to_end_frames_per_s": e2e, "frames_lost": lost}


def test_the_service_figure_is_the_whole_recordings_at_zero_loss_only() -> None:
    from hil.bench.service import service_figures

    lat = {"step": "latency", "latency_p50_ms": 1.0, "latency_p99_ms": 2.0}
    ramp = [_step("rate0", 1000.0, 1000.0, 0), _step("rate1", 8000.0, 7000.0, 0),
            _step("rate2", 10000.0, 6500.0, 3)]
    kept = service_figures([*ramp, _step("whole", 8000.0, 5000.0, 0)], lat)
    assert kept["service_frames_per_s"] == 5000.0 and kept["service_frames_lost"] == 0
    assert kept["service_ramp_frames_per_s"] == 7000.0 and kept["service_best_step"] == "whole"
    assert "service_error" not in kept and kept["latency_p99_ms"] == 2.0
    lost = service_figures([*ramp, _step("whole", 8000.0, 5000.0, 12)], lat)
    assert lost.get("service_frames_per_s") is None and lost["service_frames_lost"] == 12
    assert "lost 12 frames" in lost["service_error"]
    # without a whole-recording step (--quick): the best ramp step that lost nothing
    short = service_figures(ramp, lat)
    assert short["service_frames_per_s"] == 7000.0 and short["service_best_step"] == "rate1"

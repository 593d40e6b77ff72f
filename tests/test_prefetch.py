"""``Pipeline.prefetch``: the next sample's time conversion, stage geometry and field preparation made
ahead of it (what ``hil serve`` does when nothing waits) give the same records, bit for bit.

On the first 260 samples of the shipped recording (past two stage-geometry fills and two time
conversions, which hold 100 predictions each, and the batch acquisition's hand-over), the recording's
UKF, its EKF and the default UKF of a minimal ``[filter]`` run once with a prefetch after every sample
and once without; every state's x and P and every residual are compared with ``==``.  The prefetch
must also have done work at those fills (else the comparison shows nothing), and a prefetch right
after another finds nothing left to do.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.estimation.setup import build_filter
from hil.io.frames_source import iter_frames
from hil.pipeline import Pipeline, Sink
from hil.scenario import Scenario, load_scenario, parse_scenario

REC = Path(__file__).resolve().parents[1] / "recordings" / "magsat-1980-02-02"
FRAMES_PER_SAMPLE = 5
N_SAMPLES = 260


class _Keep(Sink):
    def __init__(self) -> None:
        self.states: list[tuple[float, Any, Any]] = []
        self.residuals: list[Any] = []

    def on_state(self, rec: Any) -> None:
        self.states.append((rec.t_s, np.array(rec.x), np.array(rec.P)))

    def on_residual(self, rec: Any) -> None:
        self.residuals.append(np.array(rec.result.innovation, dtype=float))


def _scenario(kind: str) -> Scenario:
    sc = load_scenario(REC / "scenario.toml")
    if kind == "ekf":
        return replace(sc, filter=replace(sc.filter, type="ekf"))
    if kind == "default":
        d = sc.to_dict()
        d["filter"] = {"type": "ukf"}
        return parse_scenario(d, source="minimal [filter]")
    return sc


def _run(sc: Scenario, prefetch: bool) -> tuple[_Keep, list[int]]:
    keep = _Keep()
    pipe = Pipeline(build_filter(sc), sc, [keep], rx_is_mission_time=True)
    worked: list[int] = []
    frames = itertools.islice(iter_frames(REC / "frames.log"), N_SAMPLES * FRAMES_PER_SAMPLE)
    for t, fid, data in frames:
        if pipe.on_frame(t, fid, data, len(data)) and prefetch:
            if pipe.prefetch():
                worked.append(len(keep.states))
                assert not pipe.prefetch()  # all done: the second finds every cache filled
    pipe.close()
    return keep, worked


@pytest.mark.parametrize("kind", ["recording", "ekf", "default"])
def test_prefetch_leaves_every_record_the_same(kind: str) -> None:
    sc = _scenario(kind)
    plain, _ = _run(sc, prefetch=False)
    ahead, worked = _run(sc, prefetch=True)
    assert len(plain.states) == len(ahead.states) > 0.9 * N_SAMPLES
    assert len(worked) >= 3, f"prefetch did work only after samples {worked}"
    for (ta, xa, pa), (tb, xb, pb) in zip(plain.states, ahead.states, strict=True):
        assert ta == tb
        assert np.array_equal(xa, xb) and np.array_equal(pa, pb), f"state at t = {ta} s differs"
    assert len(plain.residuals) == len(ahead.residuals)
    for ra, rb in zip(plain.residuals, ahead.residuals, strict=True):
        assert np.array_equal(ra, rb, equal_nan=True)

"""Soak: the shipped 48 h recording replayed at full speed through the pipeline as ``hil estimate``
builds it (MCAP, Rerun and truth sinks); memory must stay flat and nothing may be lost.

CI runs the first 6 h (1,800 samples); ``HIL_SOAK_FULL=1`` runs all 48 h (14,401 samples).

Memory, measured inside the running pipeline (a probe sink on ``on_state``) after a warm-up (the
first third of the samples; the second reading after three thirds), with ``gc.collect()``
before each reading:

* Python heap (``tracemalloc``, current traced size).  The environment cache is designed to grow
  up to its ``max_entries`` bound (50,000 stage times ≈ 42 h at 12 s) and is bounded there by
  construction; here that bound is lowered to 2,000 entries (reached in the warm-up, the cache then
  evicts), so *anything* that still grows is a leak.  Bound: :data:`HEAP_SLACK_BYTES` over the
  rest of the run (measured ~0.1 MB, mostly dict capacity; keeping one small record per sample,
  ~1.7 kB, gives ~2 MB in the CI run).
* Resident set size (``/proc/self/status``): native memory too (numba, zstd, rerun's SDK), with a
  looser bound :data:`RSS_SLACK_BYTES` (allocator arenas, page granularity).

Nothing lost: every frame of the arc counted by the pipeline, every sample processed, no reject,
one ``/estimate/state`` and one ``/estimate/residual`` per sample in the MCAP, the ``.rrd`` written.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import tracemalloc
from pathlib import Path
from typing import Any

import pytest

from hil.estimation.compiled_stages import FILL_GROWTH_MAX
from hil.estimation.setup import build_filter
from hil.io.frames_source import iter_frames
from hil.io.mcap_sink import McapSink, read_topics
from hil.io.rerun_sink import RerunSink
from hil.io.truth import TruthSink, TruthTable
from hil.pipeline import Pipeline, Sink, StateRecord
from hil.scenario import load_scenario

#: About a minute for the replay the module's tests share (more with HIL_SOAK_FULL).
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
REC = ROOT / "recordings" / "magsat-1980-02-02"
FULL = os.environ.get("HIL_SOAK_FULL", "") not in ("", "0")
N_SAMPLES = 14_401 if FULL else 1_800
#: Environment-cache bound for the soak (module docstring).
CACHE_ENTRIES = 2_000
#: Rerun flush cadence, samples: a divisor of both readings' sample numbers (⌊N/3⌋, 3⌊N/3⌋), so both
#: are taken right after a flush (the sink buffers up to ``batch`` samples by design).
RERUN_BATCH = 300
#: Largest growth of the Python heap (env cache excluded) from the end of the warm-up to the end.
HEAP_SLACK_BYTES = 512 << 10
#: Largest growth of the resident set over the same span.
RSS_SLACK_BYTES = 64 << 20


def _rss_bytes() -> int:
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


class MemoryProbe(Sink):
    """Heap and RSS every 100 states; a reading at the warm-up's end and at the end, each after
    ``gc.collect()`` and an MCAP flush (the chunk in progress, up to ``chunk_size`` by design, is
    written out, so both readings see the same phase of it)."""

    def __init__(self, n_total: int, mcap: McapSink) -> None:
        self.mcap = mcap
        self.n_total = n_total
        self.warm = n_total // 3
        self.end = 3 * self.warm
        self.n = 0
        self.curve: list[tuple[int, int, int]] = []
        self.marks: list[tuple[int, int]] = []

    def on_state(self, rec: StateRecord) -> None:
        self.n += 1
        if self.n % 100 == 0:
            self.curve.append((self.n, tracemalloc.get_traced_memory()[0], _rss_bytes()))
        if self.n in (self.warm, self.end):
            self.mcap.flush()
            gc.collect()
            self.marks.append((tracemalloc.get_traced_memory()[0], _rss_bytes()))


def _arc(d: Path, n: int) -> Path:
    """The first ``n`` samples of the recording as a recording directory (or the recording itself)."""
    if n >= 14_401:
        return REC
    d.mkdir(parents=True, exist_ok=True)
    (d / "scenario.toml").write_bytes((REC / "scenario.toml").read_bytes())
    with open(REC / "frames.log", encoding="ascii") as fi, \
            open(d / "frames.log", "w", encoding="ascii") as fo:
        for i, line in enumerate(fi):
            if i >= 5 * n:
                break
            fo.write(line)
    with open(REC / "truth.csv", encoding="ascii") as fi, open(d / "truth.csv", "w", encoding="ascii") as fo:
        for i, line in enumerate(fi):
            if i > n:
                break
            fo.write(line)
    return d


@pytest.fixture(scope="module")
def soak(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("soak")
    arc = _arc(work / "arc", N_SAMPLES)
    scenario = load_scenario(arc / "scenario.toml")
    if not FULL:  # the batch acquisition's one-off arc buffer (2 revolutions) would fall inside the short
        # run's measured span; the steady state is what this holds (the full soak includes the batch)
        scenario = dataclasses.replace(scenario, filter=dataclasses.replace(scenario.filter,
                                                                            acquisition_method="ukf"))
    bundle = build_filter(scenario)
    bundle.env_cache.max_entries = CACHE_ENTRIES
    mcap = McapSink(work / "run.mcap", metadata={"scenario": scenario.name, "command": "test_soak"})
    rrd = RerunSink(work / "run.rrd", batch=RERUN_BATCH)
    truth = TruthSink(TruthTable.from_csv(arc / "truth.csv"), [mcap, rrd])
    probe = MemoryProbe(N_SAMPLES, mcap)
    pipe = Pipeline(bundle, scenario, [mcap, rrd, truth, probe], rx_is_mission_time=True)
    tracemalloc.start(1)
    try:
        summary = pipe.run(iter_frames(arc / "frames.log"))
    finally:
        tracemalloc.stop()
        pipe.close()
    with open(arc / "frames.log", encoding="ascii") as fh:
        n_frames = sum(1 for line in fh if line.strip())
    return {"summary": summary, "probe": probe, "work": work, "n_frames": n_frames,
            "cache_entries": len(bundle.env_cache._index)}


def test_nothing_is_lost(soak: dict[str, Any]) -> None:
    s = soak["summary"]
    assert s.counters["frames"] == soak["n_frames"] == 5 * N_SAMPLES
    assert s.counters["samples_decoded"] == s.counters["samples_processed"] == N_SAMPLES
    assert not s.rejects
    topics = read_topics(soak["work"] / "run.mcap", {"/estimate/state", "/estimate/residual", "/health"})
    assert len(topics["/estimate/state"]) == len(topics["/estimate/residual"]) == N_SAMPLES
    assert topics["/health"][-1]["counters"]["samples_processed"] == N_SAMPLES
    assert (soak["work"] / "run.rrd").stat().st_size > 0


def test_environment_cache_stays_within_its_bound(soak: dict[str, Any]) -> None:
    # one chunk beyond the bound at most: a chunk is 4 new stage times × up to FILL_GROWTH_MAX · 100
    # intervals (a StageArrays fill) at 12 s / 6 s steps
    assert soak["cache_entries"] <= CACHE_ENTRIES + 4 * FILL_GROWTH_MAX * 100


def test_python_heap_stays_flat_after_warm_up(soak: dict[str, Any]) -> None:
    probe = soak["probe"]
    (h0, _), (h1, _) = probe.marks
    per_sample = (h1 - h0) / (probe.end - probe.warm)
    assert h1 - h0 < HEAP_SLACK_BYTES, (f"heap grew {(h1 - h0) / 1e6:.2f} MB ({per_sample:.0f} B/sample) "
                                        f"after the warm-up; curve (n, heap, rss): {probe.curve[::3]}")


def test_resident_set_stays_bounded(soak: dict[str, Any]) -> None:
    (_, rss0), (_, rss1) = soak["probe"].marks
    assert rss1 - rss0 < RSS_SLACK_BYTES, (f"RSS grew {(rss1 - rss0) / 1e6:.1f} MB after the warm-up; "
                                           f"curve: {soak['probe'].curve[::3]}")

"""``hil serve``'s warm-up compiles every kernel the first samples need.

A kernel first compiled on a live sample stalls the service for seconds (minutes in an emulated VM)
while frames wait in the socket (a cold ``hil demo`` lost frames so); the warm-up must leave
nothing to compile.  Checked without timing:
numba records each type signature a dispatcher compiled (or loaded from its cache), so after the
warm-up the first samples of a real recording must add none.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

PROBE = r"""
import itertools, json, sys
from numba.core.registry import CPUDispatcher
import hil.estimation.compiled, hil.estimation.compiled_common, hil.estimation.compiled_ekf
import hil.estimation.compiled_forces, hil.estimation.compiled_stages, hil.estimation.compiled_ukf
import hil.estimation.orbit_kernels, hil.geomag.igrf
from hil.estimation.setup import build_filter
from hil.io.frames_source import iter_frames
from hil.pipeline import Pipeline
from hil.scenario import load_scenario
from hil.serve import warm_up

mods = [m for n, m in sys.modules.items() if n.startswith("hil.")]
def signatures():
    out = {}
    for m in mods:
        for name, obj in vars(m).items():
            if isinstance(obj, CPUDispatcher):
                out[f"{m.__name__}.{name}"] = len(obj.signatures)
    return out

rec, filt, n_samples = sys.argv[1], sys.argv[2], int(sys.argv[3])
sc = load_scenario(rec + "/scenario.toml")
if filt == "ekf":
    import dataclasses
    sc = dataclasses.replace(sc, filter=dataclasses.replace(sc.filter, type="ekf"))
warm_up(sc)
before = signatures()
pipe = Pipeline(build_filter(sc), sc, [], rx_is_mission_time=True)
for frame in itertools.islice(iter_frames(rec + "/frames.log"), 5 * n_samples):
    pipe.on_frame(*frame)
after = signatures()
print(json.dumps({"compiled_after_warm_up": {k: after[k] - before.get(k, 0) for k in after
                                              if after[k] != before.get(k, 0)},
                  "n_kernels": len(after), "samples": pipe.counters.get("samples_processed", 0)}))
"""


@pytest.mark.parametrize("filt", ["ukf", "ekf"])
@pytest.mark.parametrize("n_samples", [20, pytest.param(14401, marks=pytest.mark.slow)])
def test_the_first_samples_compile_nothing_after_the_warm_up(filt: str, n_samples: int) -> None:
    """20 samples: the first updates; the whole recording (14,401 samples): the acquisition's batch
    fit, the hand-over and tracking too."""
    rec = REPO / "recordings" / "magsat-1980-02-02"
    p = subprocess.run([sys.executable, "-c", PROBE, str(rec), filt, str(n_samples)], capture_output=True,
                       text=True, timeout=900, cwd=REPO)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["n_kernels"] > 10  # the probe sees the kernels
    assert res["samples"] == n_samples
    assert res["compiled_after_warm_up"] == {}

"""``hil bench --quick --json`` runs and reports every docs/reference/benchmarks.md figure (a smoke test: no
timing asserted).

It checks that the command runs end to end on the shipped recording (filters, FilterPy, ``hil
estimate``, ``hil serve`` over udp_multicast and zenoh), that the JSON object has every key of
docs/reference/benchmarks.md and the machine description, and that each figure is a positive number — except
a service
figure may be absent (None) when ``hil serve`` could not run here, with the reason in ``notes``.
Two physical checks ride along: FilterPy's UKF and ours are the same algorithm (module docstring of
:mod:`hil.bench`), so their estimates agree to far below the filter's own σ (≈ km here → < 1 m);
and the service lost no frame at the quick step's rate (1,000 frames/s, half the target).
"""

from __future__ import annotations

import json
import math

import pytest

from hil.bench import BENCH_KEYS, format_table
from hil.cli import main as hil_main

#: Processes and networks end to end: not in ``pytest -m "not slow"`` (docs/guide/testing.md).
pytestmark = pytest.mark.slow

SERVICE_KEYS = ("service_frames_per_s", "service_frames_lost", "latency_p50_ms", "latency_p99_ms")


def test_bench_quick_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = hil_main(["bench", "--quick", "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    r = json.loads(out)
    for k in BENCH_KEYS:
        assert k in r, k
    m = r["machine"]
    assert m["cpu"] and m["cores_logical"] >= 1 and m["python"] and m["numpy"] and m["numba"]
    service_missing = [k for k in SERVICE_KEYS if r[k] is None]
    for k in BENCH_KEYS:
        if k in service_missing:
            continue
        v = r[k]
        assert isinstance(v, (int, float)) and math.isfinite(v), (k, v)
        if k == "service_frames_lost":
            assert v == 0
        else:
            assert v > 0, (k, v)
    if service_missing:
        assert any("service" in n for n in r["notes"]), r["notes"]
    assert r["filterpy_agreement_m"] < 1.0
    # the pure-numpy FilterPy models are the same models, the reference filters the same filters
    assert r["filterpy_numpy_agreement_m"] < 1.0 and r["reference_agreement_m"] < 1.0
    assert r["filterpy_numpy_ukf_update_us"] > 0 and r["ukf_update_reference_us"] > 0
    assert r["ukf_over_ekf"] == pytest.approx(r["ukf_update_us"] / r["ekf_update_us"])
    assert r["speedup_vs_filterpy"] == pytest.approx(r["filterpy_ukf_update_us"] / r["ukf_update_us"])
    # the campaign ran its jobs on the cluster's workers (not in this process) and got the serial numbers
    assert r["campaign_results_match"] is True and "campaign_error" not in r
    assert r["campaign_workers_seen"] and all(w.startswith("tcp://") for w in r["campaign_workers_seen"])
    per_min, serial_per_min = r["campaign_runs_per_min"], r["campaign_serial_runs_per_min"]
    assert r["campaign_speedup"] == pytest.approx(per_min / serial_per_min)
    table = format_table(r)
    assert "UKF / EKF" in table and m["cpu"] in table

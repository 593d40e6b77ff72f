"""The report of a ``hil bench`` run: the terminal table (:func:`format_table`) and the page
docs/reference/benchmarks.md (:func:`render_page`), both from the run's ``--json`` object only.

The page is the run's figures with their targets (:data:`hil.bench.figures.TARGETS`) and verdicts,
the peers measured in the same run, the machine, the date and the command, followed by fixed text
that says what each figure and peer is.  Every number on the page comes from the object it is
rendered from; a figure the object lacks is "not measured".
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from hil.bench.figures import TARGETS, met

__all__ = ["PAGE_FIXED_TEXT", "format_table", "render_page", "verdict", "write_page"]


def _fmt(v: Any, unit: str = "", digits: int = 1) -> str:
    if v is None:
        return "not measured"
    if isinstance(v, float):
        return f"{v:,.{digits}f}{unit}"
    return f"{v}{unit}"


def format_table(r: dict[str, Any]) -> str:
    """The human-readable table of a :func:`~hil.bench.run_bench` result (Markdown, ready for the README)."""
    m = r.get("machine", {})
    t = r.get("targets", {})

    def tgt(k: str) -> str:
        e = t.get(k)
        if not e:
            return ""
        return f"{e['target']} ({'met' if e['met'] else 'not met' if e['met'] is not None else '—'})"

    rows = [
        ("UKF update (Case E + 1 bias, 12 s)", _fmt(r.get("ukf_update_us"), " µs"), tgt("ukf_update_us")),
        ("EKF update (same case)", _fmt(r.get("ekf_update_us"), " µs"), ""),
        ("UKF / EKF", _fmt(r.get("ukf_over_ekf"), "", 2), tgt("ukf_over_ekf")),
        ("  … numpy reference UKF / EKF (same run)", f"{_fmt(r.get('ukf_update_reference_us'), ' µs')} / "
         f"{_fmt(r.get('ekf_update_reference_us'), ' µs')}", ""),
        (f"default UKF update (field-model states, L = {r.get('ukf_default_state_dim')}), "
         "compiled / reference", f"{_fmt(r.get('ukf_default_update_us'), ' µs')} / "
         f"{_fmt(r.get('ukf_default_update_reference_us'), ' µs')}", ""),
        ("FilterPy UKF update (same models, per point)", _fmt(r.get("filterpy_ukf_update_us"), " µs"), ""),
        ("speed-up vs FilterPy", _fmt(r.get("speedup_vs_filterpy"), "×", 1), tgt("speedup_vs_filterpy")),
        ("FilterPy vs ours, position after the pass", _fmt(r.get("filterpy_agreement_m"), " m", 6), ""),
        ("FilterPy UKF update, pure-numpy models", _fmt(r.get("filterpy_numpy_ukf_update_us"), " µs"), ""),
        ("speed-up vs FilterPy, pure-numpy models", _fmt(r.get("speedup_vs_filterpy_numpy"), "×", 1), ""),
        ("`hil estimate` 48 h at 12 s, MCAP + RRD + truth", _fmt(r.get("estimate_48h_12s_s"), " s", 2),
         tgt("estimate_48h_12s_s")),
        ("  … pipeline only (no outputs)", _fmt(r.get("estimate_48h_12s_pipeline_s"), " s", 2),
         tgt("estimate_48h_12s_pipeline_s")),
        ("  … warm-up call on 0.5 h (compile/cache)", _fmt(r.get("estimate_warmup_s"), " s", 2), ""),
        ("service throughput, zero loss, whole recording",
         _fmt(r.get("service_frames_per_s"), " frames/s", 0), tgt("service_frames_per_s")),
        ("service frames lost at that rate", _fmt(r.get("service_frames_lost")), ""),
        ("  … best ramp step (its first hours)", _fmt(r.get("service_ramp_frames_per_s"), " frames/s", 0),
         ""),
        ("latency CAN frame → zenoh state, p50", _fmt(r.get("latency_p50_ms"), " ms", 2), ""),
        ("latency CAN frame → zenoh state, p99", _fmt(r.get("latency_p99_ms"), " ms", 2),
         tgt("latency_p99_ms")),
    ]
    lines = [f"Machine: {m.get('cpu')}, {m.get('cores_usable')} usable cores of {m.get('cores_logical')}, "
             f"load {m.get('load_average_1_5_15')}; Python {m.get('python')}, numpy {m.get('numpy')}, "
             f"numba {m.get('numba')}, scipy {m.get('scipy')}, FilterPy {m.get('filterpy')}"
             + ("  [--quick]" if r.get("quick") else ""), "",
             "| benchmark | measured | target |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    for n in r.get("notes", []):
        lines.append(f"\nnote: {n}")
    return "\n".join(lines)


#: What each target's figure is, in the page's targets table: key → (label, unit, decimals).
_TARGET_FIGURES: dict[str, tuple[str, str, int]] = {
    "ukf_update_us": ("UKF update, Case E + 1 bias (L = 13), compiled", " µs", 1),
    "ukf_over_ekf": ("UKF / EKF update cost", "", 2),
    "speedup_vs_filterpy": ("speed-up over FilterPy's UKF, same models", "×", 1),
    "estimate_48h_12s_s": ("`hil estimate` 48 h at 12 s, MCAP + RRD + truth", " s", 2),
    "estimate_48h_12s_pipeline_s": ("`hil estimate` 48 h at 12 s, pipeline only", " s", 2),
    "service_frames_per_s": ("`hil serve` end-to-end rate at zero loss, whole 48 h recording",
                             " frames/s", 0),
    "latency_p99_ms": ("latency CAN frame → zenoh state, p99", " ms", 2),
}
#: The peers of the page: (comparison, our figure [µs], the peer's figure [µs], position agreement [m]).
_PEERS: tuple[tuple[str, str, str, str | None], ...] = (
    ("UKF: FilterPy's UKF, our models called per point", "ukf_update_us", "filterpy_ukf_update_us",
     "filterpy_agreement_m"),
    ("UKF: FilterPy's UKF, pure-numpy models", "ukf_update_us", "filterpy_numpy_ukf_update_us",
     "filterpy_numpy_agreement_m"),
    ("UKF: the numpy reference UKF", "ukf_update_us", "ukf_update_reference_us", "reference_agreement_m"),
    ("UKF: the EKF (same case)", "ukf_update_us", "ekf_update_us", None),
    ("EKF: the numpy reference EKF", "ekf_update_us", "ekf_update_reference_us", None),
    ("default UKF (field-model states): its numpy reference", "ukf_default_update_us",
     "ukf_default_update_reference_us", None),
)
_VERDICT = {True: "met", False: "missed", None: "not measured"}


def _number(v: Any) -> float | None:
    """``v`` as a finite float, else None (absent, None, NaN, not a number)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _measured(v: Any, unit: str = "", digits: int = 1) -> str:
    x = _number(v)
    return "not measured" if x is None else f"{x:,.{digits}f}{unit}"


def verdict(key: str, r: dict[str, Any]) -> str:
    """``"met"``, ``"missed"`` or ``"not measured"``: figure ``key`` of ``r`` against its target in
    :data:`~hil.bench.figures.TARGETS`."""
    op, target = TARGETS[key]
    return _VERDICT[met(_number(r.get(key)), op, target)]


def _target_text(key: str, unit: str) -> str:
    op, target = TARGETS[key]
    return f"{'≤' if op == '<=' else '≥'} {target:,g}{unit}"


def _run_section(r: dict[str, Any]) -> list[str]:
    m = r.get("machine") or {}
    load = m.get("load_average_1_5_15") or []
    soft = ", ".join(f"{name} {m.get(key)}" for name, key in (
        ("Python", "python"), ("numpy", "numpy"), ("numba", "numba"), ("scipy", "scipy"),
        ("FilterPy", "filterpy"), ("python-can", "python-can"), ("eclipse-zenoh", "eclipse-zenoh"),
        ("mcap", "mcap"), ("rerun-sdk", "rerun-sdk")) if m.get(key))
    rec = r.get("recording")
    lines = ["## The run", "",
             f"- **Date** (UTC): {r.get('date_utc') or 'not recorded'}",
             f"- **Command**: `{r.get('command') or 'not recorded'}`",
             f"- **Machine**: {m.get('cpu') or 'not recorded'}; {m.get('cores_usable', '?')} usable of "
             f"{m.get('cores_logical', '?')} logical cores; load average (1, 5, 15 min) "
             f"{', '.join(f'{x:g}' for x in load) if load else 'not recorded'}"
             + (f"; {m['platform']}" if m.get("platform") else ""),
             f"- **Software**: {soft or 'not recorded'}",
             f"- **Recording**: `{Path(rec).name if rec else 'not recorded'}`; filter passes over "
             f"{r.get('filter_samples', '?')} samples, the best of {r.get('filter_repeats', '?')} "
             f"(FilterPy with pure-numpy models: {r.get('filterpy_numpy_samples', '?')} samples, one pass); "
             f"`hil estimate` over {r.get('estimate_samples', '?')} samples",
             f"- **Wall time of the run**: {_measured(r.get('bench_wall_s'), ' s', 0)}"]
    if r.get("quick"):
        lines.append("- **Quick run** (`--quick`): short filter passes, `hil estimate` over a short arc "
                     "extrapolated to 48 h, one service step at its target rate (no search for the highest "
                     "rate without loss): the verdicts are of these figures, not of a full run")
    lines += [f"- **Note**: {n}" for n in r.get("notes") or []]
    return lines + [""]


def _targets_section(r: dict[str, Any]) -> list[str]:
    lines = ["## Targets", "",
             "A target is met when the measured value is on its side (`hil.bench.TARGETS`).", "",
             "| figure | key | measured | target | verdict |", "|---|---|---|---|---|"]
    for key in TARGETS:
        label, unit, digits = _TARGET_FIGURES.get(key, (key, "", 2))
        lines.append(f"| {label} | `{key}` | {_measured(r.get(key), unit, digits)} | "
                     f"{_target_text(key, unit)} | {verdict(key, r)} |")
    return lines + [""]


def _peers_section(r: dict[str, Any]) -> list[str]:
    lines = ["## Peers in the same run", "",
             "Cost per measurement update, ours beside the peer's, timed in the same passes over the "
             "same samples; the agreement is the largest position difference [m] after the pass.", "",
             "| ours vs | ours | peer | peer / ours | agreement |", "|---|---|---|---|---|"]
    for label, ours_key, peer_key, agree_key in _PEERS:
        ours, peer = _number(r.get(ours_key)), _number(r.get(peer_key))
        ratio = f"{peer / ours:,.2f}×" if ours and peer is not None else "not measured"
        x = _number(r.get(agree_key)) if agree_key else None
        agree = "" if not agree_key else "not measured" if x is None else f"{x:.2g} m"
        lines.append(f"| {label} | {_measured(ours, ' µs')} | {_measured(peer, ' µs')} | {ratio} | {agree} |")
    dim = r.get("ukf_default_state_dim")
    if dim is not None:
        lines += ["", f"The default UKF carries L = {dim} states."]
    return lines + [""] + _campaign_section(r) + _service_section(r)


def _campaign_section(r: dict[str, Any]) -> list[str]:
    if all(_number(r.get(k)) is None for k in ("campaign_runs_per_min", "campaign_serial_runs_per_min")):
        return []
    speedup = _number(r.get("campaign_speedup"))
    match = r.get("campaign_results_match")
    return ["### Campaign throughput", "",
            f"`hil sweep` runs (paper regime, {_measured(r.get('campaign_arc_h'), ' h', 0)} arcs, "
            f"{r.get('campaign_jobs', '?')} jobs) through a dask `LocalCluster` of "
            f"{r.get('campaign_workers', '?')} workers, from the call to the last result (cluster start "
            "included), beside the same jobs one after the other in the bench process.", "",
            "| local cluster | one after the other | cluster / serial | same results |", "|---|---|---|---|",
            f"| {_measured(r.get('campaign_runs_per_min'), ' runs/min', 1)} | "
            f"{_measured(r.get('campaign_serial_runs_per_min'), ' runs/min', 1)} | "
            f"{'not measured' if speedup is None else f'{speedup:.2f}×'} | "
            f"{'not measured' if match is None else 'yes' if match else 'NO'} |", ""]


def _service_section(r: dict[str, Any]) -> list[str]:
    steps = [s for s in (r.get("service_steps") or []) if isinstance(s, dict)]
    lat = r.get("service_latency_step") if isinstance(r.get("service_latency_step"), dict) else None
    if not steps and lat is None:
        return []
    lines = ["### Service steps", "",
             "| step | target frames/s | sent frames/s | frames sent | frames lost | end to end frames/s "
             "| last state lag | latency p50 / p99 (or error) |", "|---|---|---|---|---|---|---|---|"]
    for s in steps + ([lat] if lat is not None and lat not in steps else []):
        if "latency_p50_ms" in s:
            last = (f"{_measured(s['latency_p50_ms'], ' ms', 2)} / "
                    f"{_measured(s.get('latency_p99_ms'), ' ms', 2)}")
        else:
            last = str(s.get("error") or "")
        lines.append(f"| {s.get('step')} | {_measured(s.get('target_frames_per_s'), '', 0)} | "
                     f"{_measured(s.get('measured_frames_per_s'), '', 0)} | {s.get('frames_sent', '—')} | "
                     f"{s.get('frames_lost', '—')} | {_measured(s.get('end_to_end_frames_per_s'), '', 0)} | "
                     f"{_measured(s.get('last_state_lag_s'), ' s', 3)} | {last} |")
    return lines + [""]


_PAGE_HEAD = """\
<!-- Written by `hil bench --page` from one run's figures (hil/bench/report.py); do not edit:
regenerate it with hil bench --page or hil bench --from-json FILE --page. -->

# Benchmarks

`hil bench` measures every figure next to its peer in the same run, on the machine it runs on, and
writes this page from that run:

```sh
hil bench                               # a Markdown table
hil bench --json > bench.json           # one JSON object (every key always present), for the record
hil bench --page benchmarks.md          # this page, from the run
hil bench --from-json bench.json --page benchmarks.md   # this page from a recorded run, nothing measured
hil bench --quick                       # a smoke test (tests/test_bench_smoke.py: no timing asserted)
```

The figures depend on the machine and its load: every number below is of the one run named here,
and the page changes only when it is written from another run. The paper reproduction's timings are
in [docs/paper/results.md](../paper/results.md).
"""

#: The keys of the ``--json`` object on the page: (keys, what they measure).
_KEYS_MEASURED: tuple[tuple[str, str], ...] = (
    ("`ukf_update_us`", "one UKF update, Case E + 1 bias (L = 13), 12 s cadence, compiled filter"),
    ("`ekf_update_us`", "one EKF update, same case"),
    ("`ukf_over_ekf`", "their ratio"),
    ("`filterpy_ukf_update_us`, `speedup_vs_filterpy`",
     "FilterPy's `UnscentedKalmanFilter` with the same model functions called per sigma point, and our "
     "speed-up over it"),
    ("`estimate_48h_12s_s`",
     "`hil estimate` over the shipped 48 h recording at 12 s (14,401 samples) with MCAP + RRD + truth"),
    ("`estimate_48h_12s_pipeline_s`", "the same, pipeline only (no outputs, no truth)"),
    ("`service_frames_per_s`, `service_frames_lost`",
     "`hil serve` over udp_multicast → zenoh + MCAP + RRD, end to end over the whole 48 h recording "
     "(72,005 frames) at the highest rate of a ramp step that lost nothing, and the frames it lost; "
     "`service_ramp_frames_per_s` beside it: the best ramp step's rate, over its first hours only"),
    ("`latency_p50_ms`, `latency_p99_ms`", "CAN frame → zenoh state, paced at 250 frames/s"),
    ("`campaign_runs_per_min`, `campaign_serial_runs_per_min`, `campaign_speedup`",
     "`hil sweep` runs per minute through a local dask cluster (one worker per usable core, its start "
     "included), the same runs one after the other in the bench process, and their ratio"),
)

#: The fixed text of the page, after the run's figures: what each figure and peer is.
#:
#: :meta hide-value:
PAGE_FIXED_TEXT = """\
## What is measured

The keys of the `--json` object (`hil.bench.BENCH_KEYS`, always present):

| key | what |
|---|---|
""" + "".join(f"| {keys} | {what} |\n" for keys, what in _KEYS_MEASURED) + """
Beside these, the object carries the default UKF a minimal `[filter]` gets — the benchmark case with
the field-model error at its derived default, 24 Gauss-coefficient corrections and the field rotation
estimated, L = 33 (`ukf_default_update_us`, its numpy reference `ukf_default_update_reference_us`,
`ukf_default_state_dim`) — the numpy reference filters timed in the same passes
(`ukf_update_reference_us`, `ekf_update_reference_us`, `*_compiled_speedup`), FilterPy with
pure-numpy per-point models (`filterpy_numpy_ukf_update_us`, `speedup_vs_filterpy_numpy`), the
service's rate steps, the machine description, the date and the command.

Exact definitions (what is timed, samples, repeats, the FilterPy emulation) are in the docstring of
the package `hil.bench` ([API reference](api.md)); in short:

- **per update** = `predict(t)` + `measurement.for_sample(q)` + `update(|b|, t)` over consecutive
  real samples (300 by default) from a freshly built filter (caches filled inside the timed pass),
  total / samples, the best of the passes (3 by default); acquisition off, gate off, 1 km / 1 m/s
  initial error.
- **FilterPy**: `MerweScaledSigmaPoints(L=13, α, β, κ=3−L)`, state `[x; w]`, `fx` = our `propagate`
  on ONE point, `hx` = our `predict` on ONE point, `Q = blkdiag(0, Q_w)`, w reset after each update.
  FilterPy 2.x redraws its update points from the predicted (x̄ᵃ, Pᵃ); with κ = 3 − L that is
  algebraically our default `sigma_update="redraw"` update (proof sketch in the docstring); the
  benchmark reports the position difference after the pass to confirm it. Differences: FilterPy
  inverts S, does not symmetrise, check or repair covariances, has no gate and no B* constraint.
- **FilterPy with pure-numpy models**: the same FilterPy filter with `fx`/`hx` of
  `hil.bench_models.NumpyOrbitModels`, the same models written in numpy for one state per call, as
  a FilterPy user writes them; one pass over the first samples (40 by default); its agreement is
  against the FilterPy pass with our models over the same samples.
- **service**: a fresh `hil serve` per step on a private multicast group + port (`--can-config`)
  and a private zenoh port; the front end = the recording paced as `firmware_sim.player` paces it,
  sent with python-can from the bench process (`firmware-sim play` cannot select a port; `hil` may
  not import `firmware_sim.player`). Lost = frames sent − `counters.frames` of the final `/health`
  in the service's MCAP. Rate = frames received / (arrival of the last state at a zenoh subscriber
  − first frame sent): end to end, because the service queues the socket and may trail the sender.
- **latency**: `bus.send()` of a sample's 5th frame → arrival of that sample's `hil/<sc>/state` at a
  zenoh subscriber in the sending process (both `time.time()`, matched by time tag), so it includes
  the UDP hop, decode, filter, the MCAP/Rerun records written before the zenoh sink, zenoh delivery.

## Reading the targets

- **Speed-up over FilterPy**: when both filters call the *same compiled* model functions, FilterPy's
  cost is 27 Python calls of `fx` and 27 of `hx` per step plus its own numpy work, while ours
  propagates all 27 points in one kernel; the pure-numpy comparison
  (`speedup_vs_filterpy_numpy`) is the one that measures the filter rather than the call overhead.
- **`hil estimate` 48 h**: the outputs cost more than the filter: MCAP encoding of ~144k messages
  (`/can/frames` alone is 72k of them), record building in `hil/io/schemas.py`, the truth
  comparison (`hil/io/truth.py`) and Rerun batching. `estimate_48h_12s_pipeline_s` isolates the
  pipeline.
- **latency p99** is a tail of the latency step's samples (300 by default), so the 3rd and 4th
  largest set it. The service is fresh for the step, and its first two samples take 10–30 ms: the
  first zenoh puts of its publishers and the first fills of the filter's caches. Later samples wait
  for no block work: the service does it when idle ([service operations](../guide/service.md)). On a
  loaded machine the tail is set by the scheduler descheduling the service, the sender or zenoh's
  threads, not by the pipeline, whose own processing latency (frame receipt → state record, in
  `/health`) is reported separately.
- **service rate**: a sender faster than the service does not lose frames; they wait in its receive
  queue ([service operations](../guide/service.md)), so the end-to-end rate is the service's own.
"""


def render_page(r: dict[str, Any]) -> str:
    """The Markdown of docs/reference/benchmarks.md from a ``hil bench --json`` object ``r``: the run
    (date, command, machine), the targets with their verdicts, the peers, then :data:`PAGE_FIXED_TEXT`.
    Keys ``r`` lacks are "not measured" or "not recorded"; nothing is measured here."""
    lines = [_PAGE_HEAD, *_run_section(r), *_targets_section(r), *_peers_section(r)]
    return "\n".join(lines) + "\n" + PAGE_FIXED_TEXT


def write_page(r: dict[str, Any], path: str | Path) -> Path:
    """Write :func:`render_page` of ``r`` to ``path`` (UTF-8); returns the path."""
    p = Path(path)
    p.write_text(render_page(r), encoding="utf-8")
    return p

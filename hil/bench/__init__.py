"""``hil bench``: the benchmarks of docs/reference/benchmarks.md, every figure measured in the same run as
its peer.  Usage::

    hil bench [--json] [--page PATH] [--quick] [--recording DIR] [--out DIR] [--no-service] [--samples N]
              [--repeats K]
    hil bench --from-json FILE [--json] [--page PATH]

What is measured (all on the shipped recording ``recordings/magsat-1980-02-02``, 12 s samples, unless
``--recording``), and exactly how:

* **Filter cost per measurement update** (``ukf_update_us``, ``ekf_update_us``, ``ukf_over_ekf``):
  the recording's scenario turned into the benchmark case (:func:`bench_scenario`: Case E plus one
  magnetometer bias, ``estimate_bias = "x"``, so L = 13; the field error model off; acquisition mode
  off; a 1 km / 1 m/s initial error inside a 10 km / 10 m/s P₀ so the EKF converges too; the NIS gate
  off), built with :func:`hil.estimation.setup.build_filter` as ``ukf`` and as ``ekf``.  One update = what the
  pipeline does per sample: ``predict(t)``, ``measurement.for_sample(q)``, ``update(|b|, t)``.
  Timed over ``N`` consecutive real samples of the recording (default 300) from a freshly built
  filter, so the environment and IGRF caches are filled inside the timed pass as in a real run;
  the figure is that pass's total / N (amortised mean), the minimum over ``K`` passes (default 3;
  the machine is shared); the per-update median is reported beside it.  A throw-away filter of each
  kind runs first (numba compilation or cache loading, reported as ``warmup_s``).  The figures are
  those of the default, compiled filters (:mod:`hil.estimation.compiled`); the numpy reference
  filters run in the same passes (``ukf_update_reference_us``, ``ekf_update_reference_us``, their
  ratios ``*_compiled_speedup``, and ``reference_agreement_m``: largest position difference between
  the two UKFs after the pass).
* **The default filter** (``ukf_default_update_us``, ``ukf_default_update_reference_us``,
  ``ukf_default_state_dim``): the same pass with the UKF a minimal ``[filter]`` gets, the field-model
  error at its derived default (:func:`default_filter_scenario`: 24 Gauss-coefficient corrections and
  the field rotation estimated, L = 33), compiled and reference.  No target; it shows what the
  field-model states cost beside the benchmark case.
* **FilterPy peer** (``filterpy_ukf_update_us``, ``speedup_vs_filterpy``): the *same* UKF step
  through ``filterpy.kalman.UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints(L, α, β, κ = 3 − L)``
  and our model functions called the way FilterPy calls them — ``fx(x, dt)`` on ONE sigma point
  (our :meth:`~hil.estimation.orbit_process.OrbitProcessModel.propagate` on a (1, n) array) and
  ``hx(x)`` on ONE point (our measurement model's ``predict``).  FilterPy has no augmented process
  noise, so the augmentation is emulated: FilterPy's state is ``xᵃ = [x; w]`` (dimension L = n + q),
  ``fx`` propagates x with the point's w and returns w = 0, FilterPy's additive ``Q`` is
  ``blkdiag(0, Q_w)`` so the predicted ``Pᵃ = blkdiag(P̄, Q_w)``, and after each update the w part is
  reset to ``0`` / ``Q_w`` (it stays so up to rounding anyway).  FilterPy 2.x redraws its update
  sigma points from the predicted ``(x̄ᵃ, Pᵃ)`` in L dimensions: with κ = 3 − L and the w points
  leaving h unchanged, that is algebraically our ``sigma_update = "redraw"`` update in n dimensions
  with κ = 3 − n (same spread γ² = 3α², same weights on the x points, the w points' weights add up to
  the difference of the centre weights), so the two filters compute the same estimate;
  ``filterpy_agreement_m`` (largest position difference after the pass) shows it.  What FilterPy
  does not do and we do: symmetrisation and a Cholesky check with repair of every covariance, the
  NIS gate (off here), the B* state constraint; FilterPy inverts S where we solve.
* **FilterPy with pure-numpy models** (``filterpy_numpy_ukf_update_us``, ``speedup_vs_filterpy_numpy``):
  the same FilterPy filter with ``fx``/``hx`` of :class:`hil.bench_models.NumpyOrbitModels` — the
  same models written in numpy for one state per call, as a FilterPy user writes them.  One pass
  over the first 40 samples (it costs tens of ms per update); ``filterpy_numpy_agreement_m`` is the
  largest position difference to the FilterPy pass with our models over the same samples.
* **``estimate_48h_12s_s``**: wall time of :func:`hil.estimate.estimate` (what ``hil estimate DIR``
  runs, with ``run.mcap`` and ``run.rrd`` written and the truth comparison on, no progress bar) over
  the whole recording (48 h at 12 s, 14,401 samples), measured after a warm-up call on a 0.5 h arc of
  the same recording (``estimate_warmup_s``: numba cache loading, imports — compile time apart).
  Beside it ``estimate_48h_12s_pipeline_s``: the same without outputs and truth.
* **Campaign throughput** (``campaign_runs_per_min``, ``campaign_serial_runs_per_min``,
  ``campaign_speedup``): the jobs of ``hil sweep`` (:func:`hil.sweep.run_one`: ``firmware-sim
  generate``, the pipeline, the information bound) on the first draws of seed 1, paper regime, 6 h
  arcs, two per usable core, through :func:`hil.campaign.run_campaign` on a dask ``LocalCluster`` of
  one worker per usable core: jobs / wall time from the call to the last result, so the cluster's
  start and the workers' kernel loading count.  The peer: the same jobs with ``jobs = 1``, one after
  the other in the bench process (kernels already loaded).  ``campaign_results_match``: both gave
  the same numbers (:mod:`hil.bench.campaign`).
* **Service** (``service_frames_per_s``, ``service_frames_lost``, ``latency_p50_ms``,
  ``latency_p99_ms``): ``hil serve`` as its own process on udp_multicast with a private multicast
  group and port (a ``--can-config`` INI), zenoh on a private loopback port, MCAP and RRD written.
  The front end runs in the bench process: the recording's frames paced as
  :func:`firmware_sim.player.play` paces them (target time T₀ + (t_k − t_first)/speed, frames of one
  target back to back) and sent with python-can on the same group and port.  (``firmware-sim play``
  cannot select a private port, and ``hil`` must not import ``firmware_sim.player``: docs/design.md, layer
  rule 2,
  ``tests/test_layers.py``.)  *Throughput*: a fresh service per step, steps at increasing target
  frame rates (500 to 10,000 frames/s, about 4 s of frames each, stopping after the first step that
  loses frames), then the whole recording (step ``whole``: all 72,005 frames of the 48 h) at the
  highest target rate of a ramp step that lost nothing; frames
  lost = frames sent − ``counters.frames`` of the service's final ``/health`` record in its MCAP.
  The service reads the socket into a queue and may fall behind without losing anything, so the
  rate reported is end to end: frames received / (arrival of the step's last ``state`` at the zenoh
  subscriber − send time of its first frame) — frames decoded, filtered, recorded and published
  per second.  ``service_frames_per_s`` is that rate of the whole recording, when it lost nothing
  (else no figure, and the loss in ``notes``), ``service_frames_lost`` the frames it lost;
  ``service_ramp_frames_per_s`` is the highest rate of a ramp step with zero frames lost, over its
  first hours only.  Each step also reports its send rate and ``last_state_lag_s`` (how far
  processing trailed the sender).  *Latency* (a separate
  paced step, default 600× real time = 250 frames/s): from ``bus.send()`` of a sample's completing
  (fifth) CAN frame in the bench process to the arrival of that sample's ``hil/<sc>/state`` message
  at a zenoh subscriber in the same process (both ``time.time()``), matched by the sample's time
  tag; so it includes the UDP hop, decoding, the filter step, the MCAP/Rerun records written before
  the zenoh sink and zenoh's delivery.  p50 and p99 over the step's samples.

``--quick`` (for ``tests/test_bench_smoke.py``): fewer samples and one pass (8 for FilterPy with
the numpy models), a 2 h arc for
``hil estimate`` (``estimate_48h_12s_s`` then *extrapolated* ×14,400/N and flagged in ``notes``), one
short service step used for both throughput and latency, one campaign job per core over 1 h arcs.
``--json`` prints one object with at least
:data:`~hil.bench.figures.BENCH_KEYS` plus ``machine``, ``date_utc``, ``command`` and per-part
details.  ``--page PATH`` writes the page docs/reference/benchmarks.md from the figures
(:func:`~hil.bench.report.render_page`: the targets of :data:`~hil.bench.figures.TARGETS` with
their verdicts, the peers, the machine, the date and the command, then the page's fixed text);
``--from-json FILE`` measures nothing and reports (or, with ``--page``, writes the page of) a
recorded ``--json`` output.  Timings are never asserted by tests.

The modules: :mod:`hil.bench.figures` (keys, targets, machine), :mod:`hil.bench.filters` (filter
cost per update and the FilterPy peer), :mod:`hil.bench.offline` (``hil estimate`` timed),
:mod:`hil.bench.service` (``hil serve`` throughput and latency), :mod:`hil.bench.campaign` (runs
per minute on a local cluster and serially), :mod:`hil.bench.report` (table
and page), :mod:`hil.bench.cli` (the run and the command line).
"""

from __future__ import annotations

from hil.bench.cli import load_result, measuring_command, register, run, run_bench
from hil.bench.figures import (
    BENCH_KEYS,
    FRAMES_PER_SAMPLE,
    SAMPLES_48H_12S,
    TARGETS,
    cpu_model,
    default_recording,
    machine_info,
    met,
)
from hil.bench.filters import (
    bench_scenario,
    default_filter_scenario,
    filter_costs,
    load_samples,
    prepared_inputs,
)
from hil.bench.offline import estimate_timing, short_recording
from hil.bench.report import PAGE_FIXED_TEXT, format_table, render_page, verdict, write_page
from hil.bench.service import service_bench

__all__ = [
    "BENCH_KEYS",
    "FRAMES_PER_SAMPLE",
    "PAGE_FIXED_TEXT",
    "SAMPLES_48H_12S",
    "TARGETS",
    "bench_scenario",
    "cpu_model",
    "default_filter_scenario",
    "default_recording",
    "estimate_timing",
    "filter_costs",
    "format_table",
    "load_samples",
    "prepared_inputs",
    "load_result",
    "machine_info",
    "measuring_command",
    "met",
    "register",
    "render_page",
    "run",
    "run_bench",
    "service_bench",
    "short_recording",
    "verdict",
    "write_page",
]

"""The ``hil serve`` command line: its flags, their resolution into :class:`~hil.serve.service.ServeOptions`
(with the defaults of a ``--resume`` snapshot), and the summary printed at the end.

The CAN and zenoh flags are declared here (the names :func:`hil.io.can_source.bus_config_from_args`
and :func:`hil.io.zenoh_io.config_from_args` read), not imported from those modules, so ``hil --help``
stays free of python-can, zenoh and numpy.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.serve.resume import last_snapshot, resumed_path
from hil.serve.service import DEFAULT_SNAPSHOT_EVERY, FLUSH_INTERVAL_S, ServeOptions, ServeResult, serve

__all__ = ["default_scenario_path", "main", "options_from_args", "register", "run"]


def default_scenario_path() -> Path:
    """``<repository>/recordings/magsat-1980-02-02/scenario.toml`` (the shipped recording's scenario)."""
    return Path(__file__).resolve().parents[2] / "recordings" / "magsat-1980-02-02" / "scenario.toml"


def _utc_stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def _add_bus_and_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    """The CAN and zenoh flags (module docstring)."""
    g = p.add_argument_group("CAN bus")
    g.add_argument("--interface", default=None,
                   help="python-can interface: socketcan | udp_multicast | virtual | ... "
                        "(default: socketcan if vcan0 is up, else udp_multicast)")
    g.add_argument("--channel", default=None,
                   help="bus channel (default: vcan0; udp_multicast: python-can's IPv6 group)")
    g.add_argument("--bitrate", type=int, default=None, help="bit rate [bit/s] for real controllers")
    g.add_argument("--can-config", default=None, metavar="FILE",
                   help="python-can INI file ([default]: interface, channel, port, can_filters, ...)")
    g.add_argument("--can-filter", action="append", default=None, metavar="ID:MASK",
                   help="receive filter in hex, repeatable (e.g. 100:7F8); or a JSON list")
    z = p.add_argument_group("zenoh")
    z.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", default=None,
                   help="endpoint to listen on, repeatable (default: tcp/127.0.0.1:7447); "
                        "'none' listens nowhere")
    z.add_argument("--zenoh-connect", dest="zenoh_connect", action="append", metavar="ENDPOINT", default=None,
                   help="endpoint to connect to, repeatable (default: none), e.g. a zenoh router")
    z.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="zenoh config file (JSON5: endpoints, TLS, access control); the flags override it")
    z.add_argument("--no-zenoh", action="store_true", help="run without zenoh")


def register(subparsers: Any) -> None:
    """Add ``hil serve`` to the ``hil`` command line (its description: :mod:`hil.serve`'s docstring)."""
    import hil.serve

    p = subparsers.add_parser("serve", help="the estimator service: live CAN in, zenoh/MCAP/Rerun out",
                              description=hil.serve.__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_bus_and_zenoh_arguments(p)
    g = p.add_argument_group("estimation and outputs")
    g.add_argument("--scenario", type=Path, default=None,
                   help="scenario file (default: the shipped recordings/magsat-1980-02-02/scenario.toml; "
                        "with --resume: the snapshot's)")
    g.add_argument("--truth", type=Path, default=None,
                   help="truth.csv: also record /truth/state and /estimate/error (output side only)")
    g.add_argument("--spacecraft", default=None, help="the <spacecraft> of hil/<spacecraft>/... "
                   "(default: the scenario's name)")
    g.add_argument("--mcap", type=Path, default=None,
                   help="MCAP output (default: runs/serve-<UTC time>/run.mcap; with --resume RUN.mcap: "
                        "RUN.resumed.mcap)")
    g.add_argument("--rrd", type=Path, default=None, help="Rerun .rrd output (default: beside the MCAP)")
    g.add_argument("--rerun-connect", default=None, metavar="URL",
                   help="also stream to a running Rerun viewer (rerun+http://127.0.0.1:9876/proxy)")
    r = p.add_argument_group("crash safety and running")
    r.add_argument("--resume", type=Path, default=None, metavar="RUN.mcap",
                   help="continue from the last snapshot in RUN.mcap (replay the recording again: samples "
                        "already processed are skipped)")
    r.add_argument("--snapshot-every", type=int, default=DEFAULT_SNAPSHOT_EVERY, metavar="N",
                   help=f"checkpoint (snapshot + MCAP flush) every N samples "
                        f"(default {DEFAULT_SNAPSHOT_EVERY}; also every {FLUSH_INTERVAL_S:g} s)")
    r.add_argument("--idle-exit", type=float, default=None, metavar="S",
                   help="stop once no frame was received for S seconds and none is queued (counted from "
                        "the first frame); queued frames are processed first")
    r.add_argument("--rx-queue-max", type=int, default=None, metavar="N",
                   help="frames the receive queue holds at most; beyond, new frames are dropped and "
                        "counted in /health rx_dropped (default 500000)")
    r.add_argument("--quiet", action="store_true", help="no status lines and no summary")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace) -> ServeOptions:
    """Resolve the command line (and a ``--resume`` snapshot's defaults) into :class:`ServeOptions`."""
    from hil.io.can_source import bus_config_from_args

    if args.snapshot_every < 1:
        raise ConfigError(f"--snapshot-every must be >= 1, got {args.snapshot_every}", key="snapshot_every")
    if args.rx_queue_max is not None and args.rx_queue_max < 1:
        raise ConfigError(f"--rx-queue-max must be >= 1 frame, got {args.rx_queue_max}", key="rx_queue_max")
    if args.idle_exit is not None and not args.idle_exit > 0:
        raise ConfigError(f"--idle-exit must be > 0 s, got {args.idle_exit}", key="idle_exit")
    snap_msg = None
    scenario_path = args.scenario
    truth_path = args.truth
    spacecraft = args.spacecraft
    recording_id = None
    if args.resume is not None:
        snap_msg = last_snapshot(args.resume)
        if scenario_path is None and snap_msg.get("scenario_path"):
            scenario_path = Path(snap_msg["scenario_path"])
        if truth_path is None and snap_msg.get("truth_path"):
            truth_path = Path(snap_msg["truth_path"])
        if spacecraft is None and snap_msg.get("spacecraft"):
            spacecraft = str(snap_msg["spacecraft"])
        recording_id = snap_msg.get("recording_id")
    if scenario_path is None:
        scenario_path = default_scenario_path()
        if not scenario_path.is_file():
            raise ConfigError(f"no --scenario given and the default {scenario_path} does not exist",
                              key="scenario")
    if args.resume is not None:
        mcap = args.mcap if args.mcap is not None else resumed_path(args.resume, ".mcap")
        rrd = args.rrd if args.rrd is not None else resumed_path(args.resume, ".rrd")
        if mcap.resolve() == args.resume.resolve():
            raise ConfigError("--mcap must differ from the --resume file", key="mcap")
    else:
        mcap = args.mcap if args.mcap is not None else Path("runs") / f"serve-{_utc_stamp()}" / "run.mcap"
        rrd = args.rrd if args.rrd is not None else mcap.with_suffix(".rrd")
    zcfg = None
    if not args.no_zenoh:
        from hil.io.zenoh_io import config_from_args

        zcfg = config_from_args(args, role="serve")
    return ServeOptions(bus=bus_config_from_args(args), scenario_path=scenario_path, mcap_path=mcap,
                        rrd_path=rrd, truth_path=truth_path, spacecraft=spacecraft, zenoh=zcfg,
                        rerun_connect=args.rerun_connect, resume=args.resume,
                        snapshot_every=args.snapshot_every, idle_exit_s=args.idle_exit, quiet=args.quiet,
                        rx_queue_max=args.rx_queue_max,
                        recording_id=recording_id, resume_snapshot=snap_msg)


def _summary_lines(res: ServeResult) -> list[str]:
    c = res.counters

    def line(k: str, v: Any) -> str:
        return f"  {k:<22} {v}"

    out = [f"hil serve: {res.scenario} (spacecraft {res.spacecraft}), stopped: {res.stop_reason}",
           line("frames received", res.frames_received),
           line("samples processed", c.get("samples_processed", 0))]
    if "resumed_skip" in c:
        text = f"{c['resumed_skip']} samples, {c.get('resumed_skip_frames', 0)} frames already processed"
        total = c.get("resumed_skip_total", c["resumed_skip"])
        if total != c["resumed_skip"]:
            text += f" (cumulative over all resumes: {total} samples, " \
                    f"{c.get('resumed_skip_frames_total', 0)} frames)"
        out.append(line("skipped (resumed)", text))
    rej = res.rejects
    out.append(line("input rejects", sum(rej.values()))
               + (f"  ({', '.join(f'{k} {v}' for k, v in sorted(rej.items()))})" if rej else ""))
    gate = res.gate_rejects
    out.append(line("gate rejections", sum(gate.values()) if gate else 0))
    rx = res.receive
    if rx:
        out.append(line("receive queue", f"backlog max {rx.get('backlog_max', 0)} of "
                                         f"{rx.get('backlog_limit', 0)} frames, longest wait "
                                         f"{rx.get('wait_max_s', 0.0):.2f} s, "
                                         f"dropped {rx.get('n_dropped', 0)}"))
    lat = res.latency_ms
    if lat.get("n"):
        out.append(line("latency (ms)", f"p50 {lat['p50']:.2f}  p99 {lat['p99']:.2f}  max {lat['max']:.2f} "
                                        "(frame received -> state recorded)"))
    if res.zenoh:
        puts = res.zenoh.get("n_published", {})
        out.append(line("zenoh puts", ", ".join(f"{k} {v}" for k, v in puts.items())))
    out.append(line("snapshots", res.snapshots))
    out.append(line("wall time", f"{res.wall_time_s:.1f} s (warm-up {res.warm_up_s:.2f} s)"))
    if res.mcap_path is not None:
        out.append(line("mcap", res.mcap_path))
    if res.rrd_path is not None:
        out.append(line("rrd", res.rrd_path))
    return out


def run(args: argparse.Namespace) -> int:
    """Entry point of ``hil serve``: exit 0 after a signal or ``--idle-exit``; 1 bus or zenoh failure;
    2 a bad scenario, config or flag."""
    logging.basicConfig(level=logging.WARNING, format="hil serve: %(levelname)s %(name)s: %(message)s")
    opts = options_from_args(args)
    res = serve(opts)
    if not opts.quiet:
        print("\n".join(_summary_lines(res)), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.serve ...`` (the same as ``hil serve ...``)."""
    from hil.cli import main as cli_main

    return cli_main(["serve", *(argv if argv is not None else sys.argv[1:])])

"""The ``firmware-sim`` command line: generate, play, import::

    firmware-sim generate SCENARIO.toml --out DIR [--faults SPEC] [--truth-cache DIR] [--quiet]
    firmware-sim play DIR/frames.log [--interface I] [--channel C] [--speed X] [--start-offset S]
                      [--decimate K] [--faults SPEC] [--quiet]
    firmware-sim import DATA.csv --out DIR [--name NAME] [--quiet]

Exit codes: 0 success; 2 a bad scenario, fault spec, CSV layout or command-line value
(:class:`hil.errors.ConfigError`, and argparse's own errors); 1 any other magnav-hil error
(:class:`hil.errors.HilError`: data, transport, estimation); 130 interrupted.
"""

from __future__ import annotations

import argparse
import faulthandler
import math
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from hil.errors import ConfigError, HilError, show_scenario_deprecations

#: ``--faults`` help text (the syntax of firmware_sim.faults.FaultSpec.parse).
FAULTS_HELP = ("fault injection, comma-separated key=value: drop|dup|reorder|crc|dlc|unknown|nan|sat=P or "
               "=@i/j/k, bias_step=T:AXIS:B, jump=T:SIZE[:AXIS], freeze=N:K, seed=S "
               "(e.g. 'drop=0.01,crc=0.002,bias_step=3600:x:50,seed=1')")


def _speed(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not x > 0 or math.isnan(x):
        raise argparse.ArgumentTypeError(f"must be > 0 (inf = unpaced), got {text!r}")
    return x


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="firmware-sim", description="Simulated magnetometer front end: "
                                "make recordings (CAN frames + truth), import data, replay onto a bus.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    g = sub.add_parser("generate",
                       help="scenario -> truth orbit -> sensor -> frames.log, truth.csv, manifest")
    g.add_argument("scenario", type=Path, help="scenario TOML file")
    g.add_argument("--out", type=Path, required=True, help="recording directory to write")
    g.add_argument("--faults", default=None, help=FAULTS_HELP)
    g.add_argument("--truth-cache", type=Path, default=None, metavar="DIR",
                   help="a directory of propagated truth orbits shared by the recordings of one campaign: "
                        "a scenario that differs from an earlier one only in [sensor] reuses its orbit "
                        "(the same recording, bit for bit); remove the directory after the campaign")
    g.add_argument("--quiet", action="store_true", help="no progress on stderr")
    pl = sub.add_parser("play", help="paced replay of a frames.log onto a CAN bus")
    pl.add_argument("log", type=Path, help="candump -L file (DIR/frames.log)")
    pl.add_argument("--interface", default=None,
                    help="python-can interface: socketcan, udp_multicast, virtual (default: socketcan when "
                         "vcan0 is up, else udp_multicast)")
    pl.add_argument("--channel", default=None, help="bus channel (default: vcan0, or python-can's IPv6 group "
                    "for udp_multicast)")
    pl.add_argument("--speed", type=_speed, default=1.0,
                    help="replay speed factor (default 1; inf = unpaced)")
    pl.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                    help="skip the first S recorded seconds")
    pl.add_argument("--decimate", type=int, default=1, metavar="K", help="send every K-th sample")
    pl.add_argument("--faults", default=None, help=FAULTS_HELP)
    pl.add_argument("--quiet", action="store_true", help="no progress bar")
    im = sub.add_parser("import", help="CSV of positions and measured field -> recording directory "
                        "(format: firmware_sim/importer.py)")
    im.add_argument("csv", type=Path, help="input CSV")
    im.add_argument("--out", type=Path, required=True, help="recording directory to write")
    im.add_argument("--name", default=None, help="scenario name (default: from the file name)")
    im.add_argument("--quiet", action="store_true", help="no summary on stderr")
    return p


def _default_interface() -> str:
    """socketcan when vcan0 exists and is up, else udp_multicast (docs/guide/socketcan.md)."""
    state = Path("/sys/class/net/vcan0/operstate")
    try:
        up = state.read_text().strip() in ("up", "unknown")
    except OSError:
        up = False
    return "socketcan" if up else "udp_multicast"


def _play(args: argparse.Namespace) -> int:
    from firmware_sim.player import play_log

    interface = args.interface or _default_interface()
    if args.decimate < 1:
        raise ConfigError(f"--decimate must be >= 1, got {args.decimate}", key="decimate")
    if not args.log.is_file():
        raise ConfigError(f"{args.log}: no such frames.log", key="log")
    kw = dict(interface=interface, channel=args.channel, speed=args.speed, start_offset_s=args.start_offset,
              decimate=args.decimate, quiet=args.quiet)
    if args.faults:
        from firmware_sim.faults import FaultSpec
        from firmware_sim.generate import frames_with_faults
        from hil.can.candump import read_log, write_log

        spec = FaultSpec.parse(args.faults)
        frames, ledger = frames_with_faults(list(read_log(args.log)), spec)
        if not args.quiet:
            counts = ", ".join(f"{k} {v}" for k, v in sorted(ledger.items())) or "none"
            sys.stderr.write(f"faults injected: {counts}\n")
        with tempfile.TemporaryDirectory(prefix="firmware-sim-play-") as tmp:
            path = Path(tmp) / "frames.log"
            write_log(path, frames)
            stats = play_log(path, **kw)
    else:
        stats = play_log(args.log, **kw)
    if not args.quiet:
        sys.stderr.write(f"sent {stats.sent} frames in {stats.elapsed_s:.1f} s on {interface} "
                         f"(skipped {stats.skipped}, lateness mean {1e3 * stats.lateness_mean_s:.2f} ms, "
                         f"max {1e3 * stats.lateness_max_s:.2f} ms, re-anchors {stats.reanchors})\n")
    return 0


def run(args: argparse.Namespace) -> int:
    """Execute a parsed command (errors propagate; :func:`main` maps them to exit codes)."""
    if args.command == "generate":
        from firmware_sim.generate import generate

        generate(args.scenario, args.out, faults=args.faults, quiet=args.quiet, truth_cache=args.truth_cache)
        return 0
    if args.command == "play":
        return _play(args)
    if args.command == "import":
        from firmware_sim.importer import import_csv

        import_csv(args.csv, args.out, name=args.name, quiet=args.quiet)
        return 0
    raise ConfigError(f"unknown command {args.command!r}")  # pragma: no cover - argparse rejects it


def main(argv: Sequence[str] | None = None) -> int:
    if not faulthandler.is_enabled():  # a crash in compiled code prints every thread's Python stack
        faulthandler.enable()
    show_scenario_deprecations("firmware-sim")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return run(args)
    except ConfigError as exc:
        sys.stderr.write(f"firmware-sim: configuration error: {exc}\n")
        return 2
    except HilError as exc:
        sys.stderr.write(f"firmware-sim: error: {exc}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("firmware-sim: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())

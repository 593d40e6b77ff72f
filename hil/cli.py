"""The ``hil`` command line: estimate, review, paper, sweep, serve, watch, demo, bench, vcan.

Each subcommand lives in its own module exposing ``register(subparsers)``, which adds its parser and
sets ``func`` to a ``run(args) -> int``.  Command modules keep heavy imports (numba kernels, zenoh,
rerun, mcap) inside ``run`` so ``hil --help`` stays fast.

Exit codes: 0 success; 1 a runtime failure (:class:`~hil.errors.HilError`); 2 a bad scenario, config
or command line (:class:`~hil.errors.ConfigError`, docs/guide/service.md); 130 interrupted.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import importlib.util
import sys
from collections.abc import Sequence

from hil.errors import ConfigError, HilError, show_scenario_deprecations

#: subcommand modules, in the order ``hil --help`` lists them.
COMMAND_MODULES = (
    "hil.estimate",
    "hil.review",
    "hil.paper",
    "hil.sweep",
    "hil.serve",
    "hil.watch",
    "hil.demo",
    "hil.bench",
    "hil.vcan",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hil",
        description="magnav-hil: magnetometer-only orbit determination as a hardware-in-the-loop service.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue
        module = importlib.import_module(name)
        module.register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    if not faulthandler.is_enabled():  # a crash in compiled code prints every thread's Python stack
        faulthandler.enable()
    show_scenario_deprecations("hil")
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"hil {args.command}: {exc}", file=sys.stderr)
        return 2
    except HilError as exc:
        print(f"hil {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

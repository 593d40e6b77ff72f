"""A small error family: one root, one subclass per kind of failure.

Messages say what is wrong and how to fix it.  Command-line entry points map
:class:`ConfigError` to exit code 2 (docs/guide/service.md).
"""

from __future__ import annotations

import sys
import warnings
from typing import TextIO


class HilError(Exception):
    """Root of every error raised on purpose by magnav-hil."""


class ConfigError(HilError):
    """A scenario file, a config file or a command-line value is wrong.

    ``key`` names the offending key (dotted, e.g. ``"filter.dynamics"``) when there is one.
    """

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class DataError(HilError):
    """A coefficient or data file is missing, malformed or does not cover the requested epoch."""


class TransportError(HilError):
    """A bus, zenoh session or output file could not be opened or written."""


class EstimationError(HilError):
    """The filter cannot go on (e.g. a covariance that cannot be repaired)."""


class ScenarioDeprecationWarning(DeprecationWarning):
    """A scenario key spelled the old way (a flat ``[filter]`` key that now sits in a sub-table)."""


def show_scenario_deprecations(prog: str, stream: TextIO | None = None) -> None:
    """Let a command-line tool show :class:`ScenarioDeprecationWarning` (Python hides deprecation
    warnings outside ``__main__``), once per message, as ``prog: warning: message`` on stderr."""
    warnings.simplefilter("once", ScenarioDeprecationWarning)
    shown = warnings.showwarning
    if getattr(shown, "scenario_deprecations", False):
        return

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        if issubclass(category, ScenarioDeprecationWarning):
            (stream or sys.stderr).write(f"{prog}: warning: {message}\n")
        else:
            shown(message, category, filename, lineno, file, line)

    show.scenario_deprecations = True  # type: ignore[attr-defined]
    warnings.showwarning = show


__all__ = ["HilError", "ConfigError", "DataError", "TransportError", "EstimationError",
           "ScenarioDeprecationWarning", "show_scenario_deprecations"]

"""A small error family: one root, one subclass per kind of failure.

Messages say what is wrong and how to fix it.  Command-line entry points map
:class:`ConfigError` to exit code 2 (docs/guide/service.md).
"""

from __future__ import annotations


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

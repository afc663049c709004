"""What a run prints on the terminal: one line per stage, warnings, and the bars only on a terminal.

Normal: the stage lines (the `CONSOLE` logger) and every warning, in plain words, no level or module
name; COLMAP's own log is not shown (what concerns the user is reported by our own lines).
``--verbose``: every logger of the package at DEBUG with its level and module, and COLMAP's log.
``--quiet``: warnings only. Log lines are written through tqdm, so that a bar is cleared before a
line and redrawn after it instead of being glued to it.
"""

from __future__ import annotations

import logging
import os
import sys
from enum import StrEnum

from tqdm import tqdm

__all__ = ["CONSOLE", "Verbosity", "bars_enabled", "configure"]

#: The logger of the lines a normal run shows (stage lines and the like); others show under --verbose.
CONSOLE = "colmap_hartley.console"
PACKAGE = "colmap_hartley"

# glog's minloglevel: 0 info, 1 warning, 2 error, 3 fatal (COLMAP's fatal checks raise in pycolmap).
_GLOG_ALL, _GLOG_NONE = 0, 3


class Verbosity(StrEnum):
    QUIET = "quiet"  # warnings only
    NORMAL = "normal"  # the stage lines and warnings
    VERBOSE = "verbose"  # everything, with levels and module names, and COLMAP's log


class _TqdmHandler(logging.Handler):
    """Writes to the current sys.stderr through tqdm.write (a bar in progress is cleared and redrawn)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # a log line never ends a run
            self.handleError(record)


class _PlainFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        if record.levelno >= logging.ERROR:
            return f"error: {message}"
        if record.levelno >= logging.WARNING:
            return f"warning: {message}"
        return message


def _normal_lines(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.WARNING or record.name == CONSOLE


def configure(verbosity: Verbosity) -> None:
    """The package's log on stderr as `verbosity` says, and COLMAP's glog on or off. Called again
    (several runs in one process), it replaces its own handler."""
    package = logging.getLogger(PACKAGE)
    for handler in [h for h in package.handlers if isinstance(h, _TqdmHandler)]:
        package.removeHandler(handler)
    handler = _TqdmHandler()
    if verbosity is Verbosity.VERBOSE:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        package.setLevel(logging.DEBUG)
    else:
        handler.setFormatter(_PlainFormatter())
        handler.addFilter(_normal_lines)
        package.setLevel(logging.INFO if verbosity is Verbosity.NORMAL else logging.WARNING)
    package.addHandler(handler)
    import pycolmap

    pycolmap.logging.minloglevel = _GLOG_ALL if verbosity is Verbosity.VERBOSE else _GLOG_NONE


def bars_enabled(verbosity: Verbosity, stream=None) -> bool:
    """Progress bars: on a terminal only (never in a redirected log), and not with --quiet."""
    stream = sys.stderr if stream is None else stream
    if verbosity is Verbosity.QUIET or not (hasattr(stream, "isatty") and stream.isatty()):
        return False
    try:  # a terminal of no width (a pseudo-terminal nobody sized) would show empty bars
        return os.get_terminal_size(stream.fileno()).columns > 0
    except (OSError, ValueError, AttributeError):
        return False


"""Consoles for a terminal and for a log: the same text, drawn for where it goes."""

from __future__ import annotations

import sys
from typing import TextIO

from rich.console import Console

# Off a terminal nothing is wrapped or cut to a width: a log line is as long as its text.
# (rich otherwise assumes 80 columns and ends cells and lines with "…".)
LOG_WIDTH = 1000


def is_terminal(stream: TextIO | None) -> bool:
    """Whether ``stream`` is an interactive terminal (a log file, a pipe, CI: no)."""
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError):  # closed, or not a real file
        return False


def make_console(*, stderr: bool = False, stream: TextIO | None = None,
                 quiet: bool = False) -> Console:
    """A rich console on ``stream`` (default stdout, or stderr): as rich draws it on a
    terminal; off one plain text, no colour codes, no wrapping."""
    stream = stream if stream is not None else (sys.stderr if stderr else sys.stdout)
    if is_terminal(stream):
        return Console(file=stream, quiet=quiet)
    return Console(file=stream, width=LOG_WIDTH, no_color=True, highlight=False,
                   soft_wrap=True, emoji=False, force_terminal=False, quiet=quiet)

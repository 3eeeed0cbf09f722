"""What the commands print: progress displays and tables, for a terminal and for a log file.

One path for every long command (``synth``, ``pack``, ``verify``, ``train``, ``eval``,
``predict``, ``export``): :class:`~msapr.console.progress.Progress` is a rich bar on a
terminal and a plain line per update elsewhere (no carriage returns, an ETA in every line, a
few lines a minute). :func:`~msapr.console.tables.print_table` draws a rich table on a
terminal and markdown elsewhere, so no cell is ever cut to fit 80 columns in a log.

This layer imports rich and nothing of torch: the light commands use it.
"""

from msapr.console.progress import Progress
from msapr.console.tables import markdown_lines, print_table
from msapr.console.terminal import is_terminal, make_console

__all__ = ["Progress", "is_terminal", "make_console", "markdown_lines", "print_table"]

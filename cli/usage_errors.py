"""Option-parser errors (an unknown option, a bad value, a missing argument) as one
``error:`` line on stderr with exit status 2, the way msapr's own errors read (:func:`main`
in :mod:`msapr.cli.app`), instead of click's usage line, hint and boxed message."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import typer
from typer.core import TyperGroup


def _base(name: str) -> type[Exception]:
    # click's classes, from typer's own: recent typer carries a copy of click, older uses click
    return next(c for c in typer.BadParameter.__mro__ if c.__name__ == name)


ClickException = _base("ClickException")
UsageError = _base("UsageError")


def one_line(e: Exception) -> str:
    """The error as one line; click's "Did you mean" suggestion stays in it, and the command
    whose options were wrong is named for its --help."""
    message = " ".join(e.format_message().split())
    ctx = getattr(e, "ctx", None)
    if isinstance(e, UsageError) and ctx is not None:
        message += f" (see {ctx.command_path} --help)"
    return f"error: {message}"


class OneLineErrors(TyperGroup):
    """The root command group: runs the command line and reports click's errors as one line."""

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except ClickException as e:
            # a bare `msapr` (NoArgsIsHelpError): typer printed the help already
            if type(e).__name__ != "NoArgsIsHelpError":
                typer.secho(one_line(e), fg=typer.colors.RED, err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        # without standalone mode click returns an Exit's code rather than exiting
        sys.exit(rv if isinstance(rv, int) else 0)

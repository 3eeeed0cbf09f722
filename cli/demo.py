"""`msapr demo` (not implemented yet)."""

import typer


def command() -> None:
    """Not implemented yet."""
    raise typer.Exit(1)

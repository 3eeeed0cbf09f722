"""Tables as rich draws them on a terminal and as markdown in a log.

A table is a title, a header, rows of text cells and an alignment per column (``l`` or
``r``). On a terminal rich draws it, folding a cell that does not fit rather than cutting
it; anywhere else (a file, a pipe, CI) it prints as a markdown table, which keeps every
character of every cell and reads well in a log and in ``report.md`` alike.
"""

from __future__ import annotations

from collections.abc import Sequence

from msapr.console.terminal import make_console
from rich.console import Console
from rich.table import Table
from rich.text import Text


def markdown_lines(header: Sequence[str], rows: Sequence[Sequence[str]], align: str
                   ) -> list[str]:
    """The table as markdown lines (``|`` inside a cell escaped)."""

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    out = [line(header), "|" + "|".join(":--" if a == "l" else "--:" for a in align) + "|"]
    return out + [line(r) for r in rows]


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[str]],
                align: str | None = None, *, styles: Sequence[str | None] | None = None,
                bold_last: bool = False, sections: Sequence[int] = (),
                console: Console | None = None) -> None:
    """Print a table: rich on a terminal, markdown elsewhere.

    ``align``: ``l``/``r`` per column (default: first left, the rest right); ``styles``: a
    rich style per row (terminal only, e.g. ``"dim"`` for a baseline row); ``bold_last``:
    the last column in bold (terminal only); ``sections``: row indices after which the
    terminal table draws a separator. Cells are plain text (no rich markup).
    """
    console = console or make_console()
    align = align or "l" + "r" * (len(header) - 1)
    if len(align) != len(header) or any(len(r) != len(header) for r in rows):
        raise ValueError(f"table {title!r}: every row needs {len(header)} cells")
    if not console.is_terminal:
        console.print(title, markup=False, highlight=False)
        for text in markdown_lines(header, rows, align):
            console.print(text, markup=False, highlight=False)
        return
    table = Table(title=title, title_justify="left")
    for i, (name, a) in enumerate(zip(header, align, strict=True)):
        table.add_column(name, justify="left" if a == "l" else "right", overflow="fold",
                         style="bold" if bold_last and i == len(header) - 1 else None)
    for i, row in enumerate(rows):
        # Text cells: a "[" in a cell is text, not rich markup.
        table.add_row(*(Text(str(c)) for c in row),
                      style=styles[i] if styles is not None else None,
                      end_section=i in sections)
    console.print(table)

"""msapr.console: plain progress lines off a terminal, tables that are never cut."""

from __future__ import annotations

import io

from msapr.console import Progress, make_console, markdown_lines, print_table
from msapr.console.progress import clock
from rich.console import Console


def test_plain_progress_lines_have_an_eta_and_no_carriage_return():
    out = io.StringIO()
    with Progress("rendering", 5, unit="images", stream=out, interval=0) as bar:
        for _ in range(5):
            bar.advance(info="room00")
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert len(lines) == 5  # one per update at interval 0, the last not repeated by close
    assert all(line.startswith("rendering: ") for line in lines)
    assert all(", eta " in line for line in lines[:-1])
    assert lines[-1].startswith("rendering: 5/5 images (100%), ") and ", took " in lines[-1]
    assert lines[-1].endswith(", room00")


def test_plain_progress_is_throttled_but_always_ends_with_the_final_state():
    out = io.StringIO()
    bar = Progress("packing", 1000, unit="images", stream=out, interval=3600)
    for i in range(1, 1001):
        bar.update(i)
    bar.close()
    assert out.getvalue().splitlines() == [out.getvalue().splitlines()[-1]]
    assert "1000/1000" in out.getvalue()


def test_a_training_line_waits_for_a_log_step():
    out = io.StringIO()
    bar = Progress("training", 10, unit="steps", stream=out, interval=0)
    bar.update(1, due=False)
    bar.update(2, info="loss 1.5", due=True)
    assert out.getvalue().splitlines() == [out.getvalue().splitlines()[0]]
    assert "2/10 steps" in out.getvalue() and "loss 1.5" in out.getvalue()


def test_disabled_progress_prints_nothing():
    out = io.StringIO()
    with Progress("x", 3, stream=out, enabled=False, interval=0) as bar:
        bar.advance()
        bar.message("hello")
    assert out.getvalue() == ""


def test_unknown_total_and_clock():
    out = io.StringIO()
    with Progress("verifying", None, unit="shards", stream=out, interval=0) as bar:
        bar.update(3)
    assert out.getvalue().startswith("verifying: 3 shards, ")
    assert clock(3725) == "1:02:05" and clock(65) == "1:05" and clock(float("nan")) == "?"


LONG = ["a-rather-long-dataset-name/with-a-long-scene-name", "14.96m/61.83°", "12.58m/105.14°"]


def test_tables_in_a_log_are_markdown_with_every_cell_whole():
    out = io.StringIO()
    console = make_console(stream=out)
    assert not console.is_terminal
    rows = [LONG * 3, ["x"] * 9]
    print_table("a table far wider than 80 columns", [f"c{i}" for i in range(9)], rows,
                console=console)
    text = out.getvalue()
    assert "…" not in text
    assert text.splitlines()[1:] == markdown_lines([f"c{i}" for i in range(9)], rows,
                                                   "l" + "r" * 8)
    for cell in LONG:
        assert f"| {cell} |" in text


def test_tables_on_a_narrow_terminal_fold_cells_instead_of_cutting_them():
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=50, color_system=None)
    print_table("t", ["scene", "Method A", "Method B"], [LONG], console=console)
    text = out.getvalue()
    assert "…" not in text
    body = [line.split("│")[1:-1] for line in text.splitlines() if line.startswith("│")]
    assert len(body) > 1  # folded onto several lines
    for col, cell in enumerate(LONG):
        assert "".join(parts[col].strip() for parts in body) == cell


def test_markdown_escapes_pipes():
    assert markdown_lines(["a"], [["x|y"]], "l")[-1] == "| x\\|y |"

"""Markdown tables that also read well in a terminal: what every command and the trainer print."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def markdown_table(headings: Sequence[str], rows: Iterable[Sequence[object]],
                   align: str | None = None) -> str:
    """A Markdown table padded to column width, so it also reads well in a terminal.

    Cells are shown with `str`, None as empty. `align` has one letter per column, "l" or "r"
    (default: all left).
    """
    align = align or "l" * len(headings)
    if len(align) != len(headings) or set(align) - {"l", "r"}:
        raise ValueError(f"align {align!r} needs one 'l' or 'r' per column of {list(headings)}")
    cells = [list(headings)] + [["" if c is None else str(c) for c in row] for row in rows]
    if any(len(row) != len(headings) for row in cells):
        raise ValueError(f"every row needs {len(headings)} cells, one per column")
    widths = [max(3, *(len(row[i]) for row in cells)) for i in range(len(headings))]

    def line(row):
        padded = (c.rjust(w) if a == "r" else c.ljust(w)
                  for c, w, a in zip(row, widths, align, strict=True))
        return "| " + " | ".join(padded) + " |"

    rule = "|" + "|".join("-" * (w + 1) + ":" if a == "r" else "-" * (w + 2)
                          for w, a in zip(widths, align, strict=True)) + "|"
    return "\n".join([line(cells[0]), rule] + [line(row) for row in cells[1:]])

"""Markdown tables, built one way for every generated document (the model card, docs/protocol.md, the
README's blocks, the A/B and learning-curve reports), so that a cell is never mis-joined by hand.

A table is a header row, its separator (``|---|`` per column, colons where ``align`` asks) and the rows,
each ``| a | b |``; an empty cell is ``| |``. Cells are ``str()`` of what is given: the caller formats
numbers. Stdlib only: the runtime, the ground side and the docs all use it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

#: ``align`` letters and their separator cells
ALIGN = {None: "---", "l": ":---", "c": ":---:", "r": "---:"}


def markdown_row(cells: Iterable[object]) -> str:
    """One table line: ``| a | b |``, an empty cell as ``| |``."""
    return "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"


def markdown_table(
    header: Sequence[object], rows: Iterable[Sequence[object]], align: Sequence[str | None] | None = None
) -> str:
    """The table as lines joined by newlines (no trailing newline); every row must have the header's
    number of cells, and ``align`` (one of None, "l", "c", "r" per column) as many entries."""
    align = [None] * len(header) if align is None else list(align)
    if len(align) != len(header) or any(a not in ALIGN for a in align):
        raise ValueError(
            f"markdown_table align: expected {len(header)} entries of {sorted(ALIGN, key=str)}, found {align}"
        )
    lines = [markdown_row(header), "|" + "|".join(ALIGN[a] for a in align) + "|"]
    for k, row in enumerate(rows):
        row = list(row)
        if len(row) != len(header):
            raise ValueError(
                f"markdown_table row {k}: expected {len(header)} cells ({list(header)}), found {len(row)}: {row}"
            )
        lines.append(markdown_row(row))
    return "\n".join(lines)

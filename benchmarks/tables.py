"""The one table printer of the benchmark scripts: aligned GitHub-markdown tables."""

from __future__ import annotations


def markdown_table(rows: list[list[str]], header: list[str]) -> str:
    """``header`` and string ``rows`` as a markdown table whose columns line up in a terminal."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)] if rows else [len(h) for h in header]
    line = lambda cells: "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *(line(r) for r in rows)])

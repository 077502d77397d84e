"""Plain-text and Markdown tables of result rows (what the CLI and the experiments print),
and the one way they are written to a file (:func:`write_output`)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

__all__ = ["format_table", "markdown_table", "mean_pm", "write_output"]


def mean_pm(mean: float, std: float, n: int | None = None, digits: int = 2) -> str:
    """A cell ``"mean ± std"`` with ``digits`` decimals; the mean alone when it is of one
    value (``n == 1``), whose std of 0 says nothing about the spread across episodes."""
    if n == 1:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def write_output(path: str | Path, text: str) -> Path:
    """Write ``text`` (a table, or its JSON) to ``path``, making its missing folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def format_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]]) -> str:
    """A plain-text table; ``columns`` are ``(key, header)`` pairs; cells are strings."""
    widths = [max(len(h), *(len(str(r.get(k, ""))) for r in rows)) for k, h in columns]
    line = "  ".join(h.ljust(w) for (_, h), w in zip(columns, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    for r in rows:
        out.append("  ".join(str(r.get(k, "")).ljust(w) for (k, _), w in zip(columns, widths)))
    return "\n".join(out)


def markdown_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]]) -> str:
    """The same rows as a Markdown table."""
    lines = ["| " + " | ".join(h for _, h in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(r.get(k, "")) for k, _ in columns) + " |" for r in rows]
    return "\n".join(lines)

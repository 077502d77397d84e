"""What the generators share: paths, HTML escaping, and writing a file only on change."""

from __future__ import annotations

import html
from pathlib import Path

__all__ = ["REPO", "esc", "write_if_changed", "slug", "md_cell"]

#: The repository root (docs/_ext/carp_docs/ is three levels below it).
REPO = Path(__file__).resolve().parents[3]


def esc(text, limit: int | None = None) -> str:
    """Any value as HTML text: control characters (newlines included) become spaces,
    ``< > & " '`` become entities, so a submitter's text shows as typed and never as
    markup. ``limit``: keep at most that many characters (before escaping)."""
    clean = "".join(" " if ord(ch) < 32 or 0x7f <= ord(ch) <= 0x9f or ch in "\u2028\u2029"
                    else ch for ch in str(text))
    clean = clean.strip()
    if limit is not None:
        clean = clean[:limit]
    return html.escape(clean, quote=True)


def md_cell(text) -> str:
    """Trusted text (our own labels and numbers) as one Markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def slug(identifier: str) -> str:
    """A file name for an id such as ``carp/Ring-v0/history``: ``carp_Ring-v0_history``."""
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in identifier)


def write_if_changed(path: Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` unless it already holds exactly that (so Sphinx's
    incremental builds see only real changes); return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode() if isinstance(data, str) else data
    if not path.exists() or path.read_bytes() != raw:
        path.write_bytes(raw)
    return path

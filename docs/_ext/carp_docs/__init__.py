"""The site's generated pages: made from the package's data at every build.

At ``builder-inited`` (before Sphinx looks for source files) this extension writes
``docs/_generated/``: one page per registered scenario (:mod:`.scenarios`), one page per
leaderboard board built from the result files (:mod:`.boards`), and the Markdown
fragments of the measured figures that hand-written pages ``{include}`` (:mod:`.figures`:
Table 1, CF per offset, the targets, performance, the test suite). Nothing under
``_generated/`` is committed, so no number on a page can go stale: a re-run of an
experiment changes its JSON, and the next build shows it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from carp_docs import boards, figures, scenarios
from carp_docs.util import REPO

__all__ = ["setup", "generate"]


def generate(docs_dir: Path, leaderboard_dir: Path | None = None) -> list[Path]:
    """Write every generated page and picture under ``docs_dir/_generated``; return them."""
    out = Path(docs_dir) / "_generated"
    out.mkdir(exist_ok=True)
    written = []
    written += scenarios.generate(out / "scenarios")
    written += boards.generate(out / "boards", leaderboard_dir or REPO / "leaderboards")
    written += figures.generate(out)
    stale = {p for p in out.rglob("*") if p.is_file()} - {Path(p) for p in written}
    for path in stale:  # a scenario or board that is gone leaves no page behind
        path.unlink()
    return written


def _on_builder_inited(app) -> None:
    lb = app.config.carp_leaderboard_dir
    generate(Path(app.srcdir), Path(lb) if lb else None)


_HEADING = re.compile(r"^(\s*)#{1,4} (.+?)\s*$")
#: The package's docstrings cite the design notes the code was written from ("SPEC section
#: 4", "SPEC Decision 2") and the project's tracker ("issue 10"); a reader of the site has
#: neither, so the first become a link to the task page and the second go.
_SPEC = re.compile(r"\bSPEC(?:'s)?(?:\s+(?:sections?|Decision|§)\s*\d+(?:\s+and\s+\d+)?)?")
_ISSUE = re.compile(r"\s*\(?\bissue \d+(?:'s)?(?: targets)?\)?")


def cited_notes(app, what, name, obj, options, lines) -> None:
    """Docstrings' citations of notes a reader does not have, made readable (above)."""
    for i, line in enumerate(lines):
        line = _SPEC.sub(":doc:`the task definition </task>`", line)
        lines[i] = _ISSUE.sub("", line)


def markdown_headings(app, what, name, obj, options, lines) -> None:
    """Docstrings in the style of Gymnasium's env docs mark sections with Markdown
    headings (``## Version History``); reST reads those as text. Each becomes a rubric,
    set off by blank lines, so the section's list that follows is a list."""
    out = []
    for line in lines:
        m = _HEADING.match(line)
        if m:
            if out and out[-1].strip():
                out.append("")
            out += [f"{m.group(1)}.. rubric:: {m.group(2)}", ""]
        else:
            out.append(line)
    lines[:] = out


#: Files of the repository that are pages of this site, as their page (relative to docs/).
PAGES_OF_FILES = {"SUBMITTING.md": "submitting.md", "ARCHITECTURE.md": "architecture.md",
                  "CHANGELOG.md": "changelog.md", "leaderboards/README.md": "_generated/boards/index.md"}
_LINK = re.compile(r"\]\((?![a-z][a-z0-9+.-]*:|#)([^)\s]+)\)")


def repository_url() -> str:
    """The project's home (``[project.urls] Homepage`` of pyproject.toml)."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    data = tomllib.loads((REPO / "pyproject.toml").read_text())
    return data["project"]["urls"]["Homepage"].rstrip("/")


def rewrite_included_links(app, relative_path, parent_docname, content) -> None:
    """A repository file included in a page (SUBMITTING.md, ARCHITECTURE.md, ...) links
    relative to the repository root: a link to a file that is a page of this site goes to
    that page, any other to the file in the repository's web view."""
    path = Path(relative_path)
    if path.parts and path.parts[0] == "_generated" or path.suffix != ".md":
        return
    base = (Path(app.srcdir) / path).resolve().parent
    parent_dir = (Path(app.srcdir) / parent_docname).parent
    url = repository_url()

    def fix(m: re.Match) -> str:
        target, _, anchor = m.group(1).partition("#")
        try:
            rel = (base / target).resolve().relative_to(REPO).as_posix()
        except ValueError:
            return m.group(0)
        if rel.startswith("docs/"):
            return m.group(0)
        page = PAGES_OF_FILES.get(rel)
        if page is not None:
            to = Path(os.path.relpath(Path(app.srcdir) / page, parent_dir)).as_posix()
        else:
            to = f"{url}/blob/main/{rel}"
        return f"]({to}{'#' + anchor if anchor else ''})"

    content[0] = _LINK.sub(fix, content[0])


def setup(app):
    # Where the boards' result files are read from (default: the repository's
    # leaderboards/); the tests point it at a copy with planted results.
    app.add_config_value("carp_leaderboard_dir", "", "env")
    app.connect("builder-inited", _on_builder_inited)
    app.connect("autodoc-process-docstring", markdown_headings)
    app.connect("autodoc-process-docstring", cited_notes)
    app.connect("include-read", rewrite_included_links)
    app.add_js_file("sortable.js")
    app.add_css_file("carp.css")
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}


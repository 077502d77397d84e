"""Sphinx configuration of the carp-bench documentation (Furo theme, MyST Markdown).

Build: ``python -m sphinx -W -b html docs docs/_build/html``. The pages under
``_generated/`` (scenarios, boards, measured figures) are written at every build by the
local extension ``docs/_ext/carp_docs`` from the package's data and committed JSON.
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))
sys.path.insert(0, str(HERE.parent))  # the checkout's carp_bench, also without an install

import carp_bench  # noqa: E402

project = "carp-bench"
author = "carp-bench developers"
copyright = "2026, carp-bench developers"
release = carp_bench.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx_copybutton",
    "carp_docs",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "_generated/fragments"]
myst_enable_extensions = ["colon_fence", "deflist", "dollarmath"]
myst_heading_anchors = 3
suppress_warnings = ["myst.xref_missing"]  # links into the repository (source files) are checked by the tests

autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_inherit_docstrings = False  # only the package's own docstrings

html_theme = "furo"
html_title = f"carp-bench {release}"
html_static_path = ["_static"]
html_favicon = "_static/favicon.svg"
html_show_sourcelink = False
html_theme_options = {
    "navigation_with_keys": True,
    "footer_icons": [],
}
copybutton_prompt_text = r"\$ "
copybutton_prompt_is_regexp = True

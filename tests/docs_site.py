"""What the docs tests share (no tests here): the code blocks of a page, a runner for
them, the one site build of a test session, and the result planted on its board.

The build is made once per process (``built_site``) and shared by ``test_docs.py`` and
``test_docs_browser.py``, whose build tests carry ``xdist_group("docs")`` so that one
worker runs them all and the site is built once.
"""

from __future__ import annotations

import atexit
import copy
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
sys.path.insert(0, str(DOCS / "_ext"))

#: The pages whose every ```python and ```bash block runs (each in order, in one folder).
EXECUTED_PAGES = ("index.md", "quickstart.md", "tutorials/train_sb3.md",
                  "tutorials/submit_onnx.md", "tutorials/penetration_sweep.md",
                  "tutorials/human_study.md", "tutorials/extend.md")

#: A page's own line of what it needs: "Needs the `train` extra", "Needs the `leaderboard`
#: and `train` extras" (its first paragraph).
_NEEDS = re.compile(r"^Needs the ((?:`\w+`(?:, | and )?)+) extras?\b", re.M)


def page_extras(page: str) -> tuple[str, ...]:
    """The extras a page says it needs (its "Needs the `...` extra" line), in its order."""
    text = (DOCS / page).read_text()
    first = text.split("\n\n", 2)[:2]
    match = _NEEDS.search("\n\n".join(first))
    return tuple(re.findall(r"`(\w+)`", match.group(1))) if match else ()


_FENCE = re.compile(r"^```([^\s`]*)[^\n]*\n(.*?)^```\s*$", re.M | re.S)

#: Text a submitter could plant in a result's fields to inject markup into a board page.
PLANTED_NAME = "<script>window.__carpPwned = 1</script>evil"
PLANTED_AUTHORS = ['<img src=x onerror="window.__carpPwned = 2">', "**Bold** [link](javascript:1)"]
PLANTED_DESCRIPTION = '</pre><script>window.__carpPwned = 3</script><b>"quoted" & more</b>'


def code_blocks(markdown: str) -> list[tuple[str, str]]:
    """``(language, code)`` of every fenced ```python and ```bash block, in order."""
    return [(m.group(1), m.group(2)) for m in _FENCE.finditer(markdown)
            if m.group(1) in ("python", "bash")]


#: Runs the blocks of one page in order: each python block in a fresh namespace of this
#: one interpreter (as ``python -`` would, the folder first on the import path; modules
#: imported by one block stay imported, which saves the start-up of a heavy import per
#: block), each bash block in ``bash -euo pipefail``; stops at the first that fails.
_RUNNER = """
import json, os, subprocess, sys
sys.path.insert(0, os.getcwd())
for i, (lang, code) in enumerate(json.load(open(sys.argv[1]))):
    print(f"### block {i} ({lang})", flush=True)
    if lang == "python":
        exec(compile(code, f"<block {i}>", "exec"), {"__name__": "__main__"})
    else:
        subprocess.run(["bash", "-euo", "pipefail", "-c", code], check=True)
    sys.stdout.flush()
"""


def run_blocks(blocks, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``blocks`` in ``cwd`` with this interpreter's environment (its ``python`` and
    ``carp-bench`` first on PATH, the checkout's package first on the import path)."""
    env = dict(os.environ)
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("MPLBACKEND", "Agg")
    env["SDL_VIDEODRIVER"] = "dummy"
    env["SDL_AUDIODRIVER"] = "dummy"
    (cwd / "blocks.json").write_text(json.dumps(blocks))
    (cwd / "run_blocks.py").write_text(_RUNNER)
    return subprocess.run([sys.executable, "-u", "run_blocks.py", "blocks.json"], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=timeout)


def planted_result(leaderboard_dir: Path) -> Path:
    """A copy of the Ring-v0 board's ``osl`` result whose submitter fields hold markup and
    scripts, written as ``carp/Ring-v0/planted.json``; returns its path."""
    data = json.loads((leaderboard_dir / "carp" / "Ring-v0" / "osl.json").read_text())
    data = copy.deepcopy(data)
    sub = data["submission"]
    sub.update(name=PLANTED_NAME, authors=PLANTED_AUTHORS, description=PLANTED_DESCRIPTION,
               contact="<a href='javascript:alert(1)'>me</a>", path="submissions/planted")
    path = leaderboard_dir / "carp" / "Ring-v0" / "planted.json"
    path.write_text(json.dumps(data))
    return path


class Site:
    """A built site: ``html`` (the output folder), ``leaderboard_dir`` (the board copy it
    was built from, with the planted result), ``seconds`` (the build's wall time)."""

    def __init__(self, html: Path, leaderboard_dir: Path, seconds: float, log: str):
        self.html, self.leaderboard_dir, self.seconds, self.log = html, leaderboard_dir, seconds, log


_SITE: Site | None = None

#: What a build needs (the ``docs`` extra), by import name.
BUILD_MODULES = ("sphinx", "furo", "myst_parser", "sphinx_copybutton")


def built_site() -> Site:
    """Build the docs once per process with warnings as errors (``-W``), from a copy of
    the boards with :func:`planted_result` added; raise with Sphinx's output if it fails."""
    global _SITE
    if _SITE is not None:
        return _SITE
    import time

    from needs import skip_without

    skip_without("docs", modules=BUILD_MODULES)

    root = Path(tempfile.mkdtemp(prefix="carp-docs-"))
    atexit.register(shutil.rmtree, root, True)  # (37 MB a build, left behind before)
    boards = root / "leaderboards"
    shutil.copytree(REPO / "leaderboards", boards)
    planted_result(boards)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               MPLBACKEND="Agg")
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html",
         "-d", str(root / "doctrees"), "-D", f"carp_leaderboard_dir={boards}",
         str(DOCS), str(root / "html")],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise AssertionError(f"sphinx -W failed (exit {proc.returncode}):\n{proc.stdout[-3000:]}"
                             f"\n{proc.stderr[-6000:]}")
    _SITE = Site(root / "html", boards, seconds, proc.stderr)
    return _SITE

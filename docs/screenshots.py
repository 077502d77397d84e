"""Screenshots of the built site in headless Chromium: the home page, a scenario page and
a board page.

    python -m sphinx -b html docs docs/_build/html
    python docs/screenshots.py OUT_DIR [--site docs/_build/html]

Writes ``OUT_DIR/home.png``, ``OUT_DIR/scenario.png`` and ``OUT_DIR/board.png`` (full
pages, 1280 px wide) and prints their paths.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

from carp_docs.browser import chromium, serve  # noqa: E402

PAGES = {"home": "index.html",
         "scenario": "_generated/scenarios/carp_Ring-v0.html",
         "board": "_generated/boards/carp_Ring-v0.html"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path, help="folder for the PNG files")
    parser.add_argument("--site", type=Path, default=HERE / "_build" / "html",
                        help="the built site (default docs/_build/html)")
    args = parser.parse_args(argv)
    if not (args.site / "index.html").is_file():
        parser.error(f"--site {str(args.site)!r} is invalid; allowed: a built site "
                     "(python -m sphinx -b html docs docs/_build/html)")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    with serve(args.site) as base, chromium() as web:
        for name, page in PAGES.items():
            web.get(base + page)
            time.sleep(0.3)  # fonts and images settle
            height = web.execute_script("return document.documentElement.scrollHeight")
            web.set_window_size(1280, min(int(height) + 100, 8000))
            path = args.out_dir / f"{name}.png"
            web.save_screenshot(str(path))
            print(path)
            web.set_window_size(1280, 900)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The documentation: the README as a front page, the generated pages' content and
escaping, the site built with warnings as errors, its internal links, and the code on its
pages run as written."""

from __future__ import annotations

import json
import re
import tomllib
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

from docs_site import (DOCS, EXECUTED_PAGES, PLANTED_AUTHORS, PLANTED_DESCRIPTION, PLANTED_NAME,
                       REPO, built_site, code_blocks, page_extras, planted_result,
                       run_blocks)

SITE = pytest.mark.xdist_group("docs")


# --- the README -------------------------------------------------------------------------

def _readme() -> str:
    return (REPO / "README.md").read_text()


def test_readme_is_a_front_page_that_starts_with_the_two_commands():
    text = _readme()
    assert len(text.splitlines()) <= 200
    first = re.search(r"^```bash\n(.*?)^```$", text, re.M | re.S)
    assert first and text.index("```bash") < text.index("\n## "), "the commands come first"
    commands = first.group(1).strip().splitlines()
    assert len(commands) == 2
    assert commands[0].startswith("pip install . && carp-bench evaluate ")
    # .ci/run takes the test command from line 2 of this block and needs pytest in it
    assert "pytest" in commands[1] and '".[all]"' in commands[1]


def test_the_all_extra_installs_the_docs_and_the_browser_driver():
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = {re.split(r"[<>=\[ ]", d)[0].lower() for d in extras["docs"]}
    assert {"sphinx", "furo", "myst-parser", "sphinx-copybutton", "selenium"} <= names
    assert "docs" in re.search(r"\[(.*)\]", extras["all"][0]).group(1).split(",")


def _reader_pages():
    """The README and every hand-written page: what a reader has in front of them."""
    yield REPO / "README.md"
    for path in sorted(DOCS.rglob("*.md")):
        if "_generated" not in path.parts and "_build" not in path.parts:
            yield path


@pytest.mark.parametrize("path", list(_reader_pages()), ids=lambda p: str(p.relative_to(REPO)))
def test_pages_name_nothing_a_reader_does_not_have(path):
    text = path.read_text()
    for pattern in (r"\bSPEC\b", r"\bissue \d+", r"\bDecision \d", r"#\d{1,4}\b(?![\w-])", r"/work/"):
        hit = re.search(pattern, text)
        assert hit is None, f"{path.name}: {hit.group(0)!r} at {text[:hit.start()].count(chr(10)) + 1}"


def test_readme_links_resolve_in_the_checkout():
    prose = re.sub(r"^```.*?^```$", "", _readme(), flags=re.M | re.S)
    targets = re.findall(r"\[[^\]]*\]\(([^)#\s]+)", prose)
    assert targets
    for target in targets:
        if not re.match(r"[a-z]+:", target):
            assert (REPO / unquote(target)).exists(), target


# --- generated pages, without a build ---------------------------------------------------

def test_board_html_escapes_every_field_a_submitter_controls(tmp_path):
    import shutil

    from carp_docs import boards
    from carp_bench.leaderboard.render import load_results, ranked

    lb = tmp_path / "lb"
    shutil.copytree(REPO / "leaderboards" / "carp" / "Ring-v0", lb / "carp" / "Ring-v0",
                    ignore=shutil.ignore_patterns("history", "*.png"))
    planted_result(lb)
    results = load_results(lb)
    rows = ranked(results, "carp/Ring-v0", 50)
    assert PLANTED_NAME in [r["submission"]["name"] for r, _ in rows]
    planted = next(r for r, _ in rows if r["submission"]["name"] == PLANTED_NAME)
    html = "\n".join([boards.ranked_table(rows, "carp/Ring-v0", 50, None),
                      boards.trait_table(rows, "offset_mps", "m/s"),
                      boards.result_details(planted, lb)])
    for raw in (PLANTED_NAME, PLANTED_DESCRIPTION, PLANTED_AUTHORS[0]):
        assert raw not in html
    assert "<script" not in html and "<img" not in html and "<b>" not in html
    assert 'href="javascript' not in html and "href='javascript" not in html
    # Markdown in a field is shown as typed: the tables are HTML, never parsed as Markdown
    assert PLANTED_AUTHORS[1] in html
    assert "&lt;script&gt;window.__carpPwned = 1&lt;/script&gt;evil" in html
    assert "&lt;img src=x onerror=&quot;window.__carpPwned = 2&quot;&gt;" in html
    assert "&lt;/pre&gt;&lt;script&gt;" in html and "&amp; more" in html
    # one row per result in the ranked table, the planted one among them
    table = html.split("</table>")[0]
    assert table.count("<tr>") == 1 + len(rows)


def test_board_rows_carry_their_marks_and_an_incomplete_result_no_rank(tmp_path):
    import shutil

    from carp_docs import boards
    from carp_bench.leaderboard.render import load_results, ranked

    lb = tmp_path / "lb"
    shutil.copytree(REPO / "leaderboards" / "carp" / "Ring-v0", lb / "carp" / "Ring-v0",
                    ignore=shutil.ignore_patterns("history", "*.png"))
    path = planted_result(lb)
    data = json.loads(path.read_text())
    data["results"]["50"]["aggregates"]["complete"] = False
    data["submission"]["name"] = "half-done"
    path.write_text(json.dumps(data))
    rows = ranked(load_results(lb), "carp/Ring-v0", 50)
    html = boards.ranked_table(rows, "carp/Ring-v0", 50, None)
    body = html.split("<tbody>")[1]
    cells = [row.split("</td>") for row in body.split("<tr>")[1:]]
    by_name = {next(c for c in row if 'href="#result-' in c).rsplit(">", 2)[-2].split("<")[0]: row
               for row in cells}
    assert list(by_name)[-1] == "half-done"  # ranked below every complete result
    assert by_name["half-done"][0].endswith(">–") and "⚠ incomplete" in by_name["half-done"][-2]
    assert "🔑 privileged" in by_name["ta-rp"][-2] and "🔑" not in by_name["idm"][-2]
    assert "∅ null" in by_name["idm"][-2] and "∅ null" not in by_name["ta-rp"][-2]
    assert [row[0].rsplit(">", 1)[-1] for row in cells[:-1]] == [str(i) for i in range(1, len(cells))]


def test_board_pages_label_the_learned_results_that_do_not_beat_a_reference():
    """A board page's marks carry the verdict labels exactly where the board's own results
    say a learned baseline does not beat a null or the rule with its information (as the
    README does, ``tests/test_targets.py``)."""
    from carp_docs import boards

    from carp_bench.leaderboard.protocol import board_of
    from carp_bench.leaderboard.render import _holds, load_results, ranked
    from carp_bench.leaderboard.verdicts import NULL_LABEL, RULE_LABEL, policy_verdicts

    results = load_results(REPO / "leaderboards")
    labelled = 0
    for board in sorted({board_of(r) for r in results}):
        verdicts = policy_verdicts(results, board)
        for hold in _holds([r for r in results if board_of(r) == board], board):
            rows = ranked(results, board, hold)
            html = boards.ranked_table(rows, board, hold, None)
            for r, _ in rows:
                name = r["submission"]["name"]
                failed = {v["role"] for v in verdicts
                          if v["policy"] == name and v["hold"] == hold and not v["beats"]}
                row = next(row for row in html.split("<tr>")[1:] if f">{name}</a>" in row)
                assert (RULE_LABEL in row) == ("rule" in failed), (board, hold, name)
                assert (NULL_LABEL in row) == ("null" in failed), (board, hold, name)
                labelled += bool(failed)
    assert labelled


def test_a_board_id_that_is_not_an_id_gets_no_page():
    from carp_docs.boards import BOARD_ID

    assert BOARD_ID.fullmatch("carp/Ring-v0") and BOARD_ID.fullmatch("carp/Ring-v0/history")
    for bad in ("carp/Ring-v0/<b>", "x", "a/b-v1/../../etc", "carp/Ring-v0\n# h"):
        assert not BOARD_ID.fullmatch(bad)


def test_a_scenario_page_reads_its_numbers_from_the_scenario(monkeypatch):
    import carp_bench.scenarios as scenarios
    from carp_docs.scenarios import scenario_page, version_history

    base = scenarios.get_scenario("carp/Ring-v0")
    v1 = base.replace(id="doc/Ring-v1", ring_length_m=700.0, num_vehicles=44, h_max_m=700.0)
    v0 = base.replace(id="doc/Ring-v0", ring_length_m=641.0)
    monkeypatch.setitem(scenarios._REGISTRY, v0.id, v0)
    monkeypatch.setitem(scenarios._REGISTRY, v1.id, v1)
    ids = scenarios.scenario_ids()
    page = scenario_page("doc/Ring-v1", ids, {})
    assert page.startswith("# doc/Ring-v1\n")
    assert "| ring length | 700 m |" in page and "| vehicles | 44 (5 m long) |" in page
    assert "h_max = 700" in page and "This scenario has no board." in page
    # the mean gap of R_RP's headway term: (700 - 44 * 5) / 44
    assert f"{(700 - 44 * 5) / 44:.3f} m" in page
    history = dict(version_history("doc/Ring-v1", ids))
    assert history["doc/Ring-v0"] == "first version"
    assert "`ring_length_m`: 641.0 → 700.0" in history["doc/Ring-v1"]
    assert "`num_vehicles`: 40 → 44" in history["doc/Ring-v1"]


def test_gymnasium_style_docstring_headings_become_rubrics():
    from carp_docs import markdown_headings

    lines = ["The env.", "## Version History", "* v0: first"]
    markdown_headings(None, "class", "X", None, {}, lines)
    assert lines == ["The env.", "", ".. rubric:: Version History", "", "* v0: first"]


def test_the_static_files_need_no_network():
    for path in (DOCS / "_static").iterdir():
        # an SVG names its XML namespace by URL; nothing else may point off the machine
        text = path.read_text().replace('xmlns="http://www.w3.org/2000/svg"', "")
        assert not re.search(r"https?://", text), path.name


def test_measured_figures_are_dated():
    for name in ("performance.json", "test_suite.json"):
        data = json.loads((DOCS / "data" / name).read_text())
        dates = [data["measured"]] if "measured" in data else [r["measured"] for r in data["runs"]]
        dates += [r["measured"] for r in data.get("first_command", {}).get("runs", [])]
        assert dates and all(re.fullmatch(r"\d{4}-\d{2}-\d{2}", d) for d in dates), name
        assert data["machine"]


# --- the code on the pages ----------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("page", [
    pytest.param(page, marks=pytest.mark.needs(*page_extras(page))) if page_extras(page)
    else page for page in EXECUTED_PAGES])
def test_the_code_on_a_page_runs(page, tmp_path):
    blocks = code_blocks((DOCS / page).read_text())
    assert blocks, f"{page} has no code to run"
    proc = run_blocks(blocks, tmp_path)
    assert proc.returncode == 0, f"{page}:\n{proc.stdout[-3000:]}\n{proc.stderr[-4000:]}"
    assert proc.stdout.count("### block") == len(blocks)


def test_a_page_says_the_extras_it_needs_and_its_code_is_run_with_them():
    """The first paragraph's "Needs the `...` extra(s)" of a page whose code runs: the
    extras its run skips without (naming what is missing)."""
    assert {page: page_extras(page) for page in EXECUTED_PAGES if page_extras(page)} == {
        "tutorials/train_sb3.md": ("train",),
        "tutorials/submit_onnx.md": ("leaderboard", "train"),
        "tutorials/penetration_sweep.md": ("viz",),
        "tutorials/human_study.md": ("human",)}


def test_code_blocks_are_found_in_order():
    text = "a\n```python\nx = 1\n```\n```console\n$ no\n```\n```bash\necho hi\n```\n"
    assert code_blocks(text) == [("python", "x = 1\n"), ("bash", "echo hi\n")]


# --- the built site -----------------------------------------------------------------------

class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links: list[str] = []
        self.ids: set[str] = set()
        self.resources: list[str] = []  # what the page loads: scripts, styles, images

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if attrs.get("id"):
            self.ids.add(attrs["id"])
        if tag == "a" and attrs.get("name"):
            self.ids.add(attrs["name"])
        if tag in ("script", "img", "iframe", "source") and attrs.get("src"):
            self.resources.append(attrs["src"])
        if tag == "link" and attrs.get("href") and attrs.get("rel") in ("stylesheet", "preload", "icon"):
            self.resources.append(attrs["href"])
        for key in ("href", "src"):
            if attrs.get(key) and not (tag == "link" and attrs.get("rel") == "preload"):
                self.links.append(attrs[key])


def _parse(path: Path) -> _Links:
    p = _Links()
    p.feed(path.read_text(errors="replace"))
    return p


@pytest.fixture(scope="module")
def site():
    return built_site()


@pytest.mark.slow
@SITE
def test_the_site_builds_with_warnings_as_errors_and_has_every_generated_page(site):
    import carp_bench
    from carp_bench.leaderboard.protocol import board_of
    from carp_bench.leaderboard.render import load_results
    from carp_docs.util import slug

    print(f"docs build: {site.seconds:.1f} s")
    html = site.html
    for sid in carp_bench.scenario_ids():
        page = html / "_generated" / "scenarios" / f"{slug(sid)}.html"
        assert page.is_file(), sid
        assert f"{slug(sid)}.png" in page.read_text()
    boards = {board_of(r) for r in load_results(site.leaderboard_dir)}
    assert "carp/Ring-v0/history" in boards
    for board in boards:
        assert (html / "_generated" / "boards" / f"{slug(board)}.html").is_file(), board
    for page in ("install", "quickstart", "task", "api", "changelog", "citing", "reproduction",
                 "performance", "tutorials/index"):
        assert (html / f"{page}.html").is_file(), page
    api = (html / "api.html").read_text()
    for name in ("carp_bench.scenarios.Scenario", "carp_bench.envs.gym_env.RingAdvisorEnv",
                 "carp_bench.world.RingSimulation", "carp_bench.evaluation.evaluate"):
        assert f'id="{name}"' in api, name


@pytest.mark.slow
@SITE
def test_no_internal_link_is_broken(site):
    html = site.html
    pages = {p: _parse(p) for p in html.rglob("*.html")}
    broken = []
    for page, parsed in pages.items():
        for link in parsed.links:
            parts = urlsplit(link)
            if parts.scheme or parts.netloc or link.startswith(("mailto:", "javascript:", "data:")):
                continue
            target = page if not parts.path else (page.parent / unquote(parts.path)).resolve()
            if not target.exists():
                broken.append(f"{page.relative_to(html)} -> {link}")
                continue
            if html.resolve() not in target.resolve().parents and target.resolve() != html.resolve():
                broken.append(f"{page.relative_to(html)} -> {link} (outside the site)")
                continue
            if parts.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if unquote(parts.fragment) not in ids:
                    broken.append(f"{page.relative_to(html)} -> {link} (no such anchor)")
    assert not broken, "\n".join(broken[:40])


@pytest.mark.slow
@SITE
def test_no_page_cites_notes_a_reader_does_not_have(site):
    import html as htmllib

    hits = []
    for page in site.html.rglob("*.html"):
        text = re.sub(r"(?s)<script.*?</script>", " ", page.read_text())
        text = htmllib.unescape(re.sub(r"<[^>]+>", " ", text))
        for m in re.finditer(r"\bSPEC\b|\bissue \d+|/work/", text):
            hits.append(f"{page.relative_to(site.html)}: ...{text[max(0, m.start() - 60):m.end() + 20]}...")
    assert not hits, "\n".join(hits[:20])


@pytest.mark.slow
@SITE
def test_the_site_loads_nothing_from_the_network(site):
    remote = [f"{page.relative_to(site.html)}: {url}" for page in site.html.rglob("*.html")
              for url in _parse(page).resources if urlsplit(url).scheme or url.startswith("//")]
    assert not remote, "\n".join(remote[:20])


@pytest.mark.slow
@SITE
def test_the_built_board_page_escapes_the_planted_result(site):
    page = (site.html / "_generated" / "boards" / "carp_Ring-v0.html").read_text()
    assert "window.__carpPwned" in page  # it is on the page, as text
    assert "<script>window.__carpPwned" not in page and "<img src=x" not in page
    assert "&lt;script&gt;window.__carpPwned = 1&lt;/script&gt;evil" in page


@pytest.mark.slow
@SITE
def test_the_search_index_holds_every_scenario_page(site):
    import carp_bench
    from carp_docs.util import slug

    index = (site.html / "searchindex.js").read_text()
    for sid in carp_bench.scenario_ids():
        assert f"_generated/scenarios/{slug(sid)}" in index, sid


@pytest.mark.slow
@SITE
def test_the_code_on_the_generated_scenario_pages_runs(site, tmp_path):
    pages = sorted((DOCS / "_generated" / "scenarios").glob("*_*.md"))
    blocks = [b for page in pages for b in code_blocks(page.read_text())]
    assert len(blocks) == len(pages) >= 5
    proc = run_blocks(blocks, tmp_path)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-4000:]}"

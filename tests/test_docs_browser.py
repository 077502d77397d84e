"""The built site in a real browser: headless Chromium (Debian's ``chromium`` and
``chromium-driver``) driven by selenium, the site served over HTTP on 127.0.0.1.

Every page loads without a console error and with every image loaded; a board page's
table has one row per result and re-sorts when a heading is clicked; a result planted
with scripts in its fields runs none; the site's search finds the page of carp/Ring-v0.
"""

from __future__ import annotations

import time

import pytest

from docs_site import PLANTED_NAME, built_site

from carp_docs.browser import chromium, find_chromium, serve

_BROWSER, _DRIVER, _WHY = find_chromium()
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("docs"),
              pytest.mark.skipif(_DRIVER is None, reason=f"no headless Chromium: {_WHY}")]


@pytest.fixture(scope="module")
def browser():
    site = built_site()
    with serve(site.html) as base, chromium() as web:
        web.set_page_load_timeout(30)
        yield site, base, web


def _console_errors(web) -> list[str]:
    return [f"{e['level']}: {e['message']}" for e in web.get_log("browser")
            if e["level"] in ("SEVERE", "ERROR")]


def _wait(web, script: str, *args, timeout: float = 15.0):
    end = time.monotonic() + timeout
    while True:
        value = web.execute_script(script, *args)
        if value or time.monotonic() > end:
            return value
        time.sleep(0.05)


def test_every_page_loads_without_console_errors_and_with_its_images(browser):
    site, base, web = browser
    pages = sorted(p.relative_to(site.html).as_posix() for p in site.html.rglob("*.html"))
    assert len(pages) > 30
    web.get_log("browser")  # start clean
    problems = []
    started = time.perf_counter()
    for page in pages:
        web.get(base + page)
        _wait(web, "return document.readyState === 'complete'")
        broken = web.execute_script(
            "return Array.from(document.images)"
            ".filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src)")
        errors = _console_errors(web)
        if broken:
            problems.append(f"{page}: images not loaded: {broken}")
        if errors:
            problems.append(f"{page}: console: {errors}")
    print(f"{len(pages)} pages loaded in {time.perf_counter() - started:.1f} s")
    assert not problems, "\n".join(problems[:30])
    scenario = base + "_generated/scenarios/carp_Ring-v0.html"
    web.get(scenario)
    assert web.execute_script("return document.images.length") >= 1


def _column(web, table, index: int) -> list[str]:
    return web.execute_script(
        "return Array.from(arguments[0].tBodies[0].rows).map(r => r.cells[arguments[1]].textContent.trim())",
        table, index)


def _click(web, element) -> None:
    """A user's click: the element scrolled into view first (a board table scrolls
    sideways; the theme scrolls smoothly, so wait until the element is the one under its
    centre)."""
    web.execute_script("arguments[0].scrollIntoView({block: 'center', inline: 'center', "
                       "behavior: 'instant'})", element)
    _wait(web, "const r = arguments[0].getBoundingClientRect();"
               "const hit = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2);"
               "return hit !== null && arguments[0].contains(hit);", element)
    element.click()


def test_a_board_table_has_one_row_per_result_and_resorts_on_click(browser):
    from selenium.webdriver.common.by import By

    from carp_bench.leaderboard.render import load_results, ranked

    site, base, web = browser
    results = load_results(site.leaderboard_dir)
    web.get(base + "_generated/boards/carp_Ring-v0.html")
    tables = web.find_elements(By.CSS_SELECTOR, "table.carp-board")
    holds = [int(t.get_attribute("data-hold")) for t in tables]
    assert holds == [50, 70, 100]
    for table, hold in zip(tables, holds):
        names = [r["submission"]["name"] for r, _ in ranked(results, "carp/Ring-v0", hold)]
        shown = _column(web, table, 1)
        assert len(shown) == len(names) and shown == names  # one row per result, ranked
    table = tables[0]
    headings = table.find_elements(By.CSS_SELECTOR, "thead th")
    labels = [h.text for h in headings]
    policy, sigma = labels.index("policy"), next(i for i, t in enumerate(labels) if t.startswith("σ"))
    before = _column(web, table, policy)
    _click(web, headings[policy])
    ascending = _column(web, table, policy)
    assert ascending == sorted(before, key=str.lower) and ascending != before
    assert headings[policy].get_attribute("aria-sort") == "ascending"
    _click(web, headings[policy])
    assert _column(web, table, policy) == ascending[::-1]
    _click(web, headings[sigma])  # numbers sort as numbers: σ's means, smallest first
    values = [float(v) for v in web.execute_script(
        "return Array.from(arguments[0].tBodies[0].rows).map(r => r.cells[arguments[1]].dataset.value)",
        table, sigma)]
    assert values == sorted(values)


def test_a_planted_result_runs_no_script_and_shows_its_text(browser):
    site, base, web = browser
    web.get(base + "_generated/boards/carp_Ring-v0.html")
    _wait(web, "return document.readyState === 'complete'")
    assert web.execute_script("return typeof window.__carpPwned") == "undefined"
    text = web.execute_script("return document.body.innerText")
    assert PLANTED_NAME in text  # shown as typed, not run


def test_the_search_finds_the_page_of_ring_v0(browser):
    site, base, web = browser
    web.get(base + "search.html?q=carp%2FRing-v0")
    found = _wait(web, "const links = Array.from(document.querySelectorAll('#search-results a'))"
                       ".map(a => a.getAttribute('href'));"
                       "return links.length ? links : null;", timeout=30)
    assert found, "the search returned nothing"
    assert any("_generated/scenarios/carp_Ring-v0.html" in href for href in found), found

"""One web page per leaderboard board, built from the result files.

The results are read, ranked and checked by the Markdown board's own functions
(:func:`carp_bench.leaderboard.render.load_results`, ``ranked``, ``board_order``), so the
page and ``leaderboards/README.md`` rank the same results the same way. Every field a
submitter controls (name, authors, description, contact, kind, paths) goes through
:func:`carp_docs.util.esc` before it reaches the HTML; the tables are sorted in the
browser by ``_static/sortable.js`` (no network needed).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from carp_docs.util import REPO, esc, slug, write_if_changed

__all__ = ["generate", "board_html", "COLUMNS", "BOARD_ID"]

#: What a board id looks like: a scenario id, optionally ``/<variant>``.
BOARD_ID = re.compile(r"[A-Za-z0-9_]+/[A-Za-z0-9_]+-v\d+(/[A-Za-z0-9_-]+)?")

#: The ranked table's metric columns: (metric name, how shown); headings and decimals come
#: from the metrics table (:func:`carp_bench.scoring.metrics.metric`).
COLUMNS = (("cf", "iqm"), ("cf", "pm"), ("mu", "pm"), ("sigma", "pm"),
           ("advice_mean_abs_change_mps", "pm"), ("advice_jumps", "pm"), ("collided", "count"),
           ("system_mean_speed_mps", "pm"))


def _th(label: str, kind: str) -> str:
    return f'<th data-sort="{kind}" tabindex="0" role="button">{esc(label)}</th>'


def _td(text: str, value) -> str:
    return f'<td data-value="{esc(value)}">{esc(text)}</td>'


def _marks(result: dict, agg: dict, current_hash: str | None, labels=()) -> list[tuple[str, str]]:
    """``(css class, text)`` of the marks after a policy's name; ``labels``: the verdict
    labels of a learned baseline that does not beat a reference on the board
    (:func:`carp_bench.leaderboard.verdicts.board_labels`)."""
    from carp_bench.leaderboard.render import HISTORY_MARK, NULL_MARK, PRIVILEGED_MARK, is_null

    sub = result["submission"]
    marks = []
    if is_null(result):
        marks.append(("null", NULL_MARK.strip()))
    if sub.get("observe_traits"):
        marks.append(("privileged", PRIVILEGED_MARK.strip()))
    if sub.get("observe_history"):
        marks.append(("history", HISTORY_MARK.strip()))
    marks += [("not-beaten", label) for label in labels]
    if not agg["complete"]:
        marks.append(("incomplete", "⚠ incomplete"))
    if agg.get("sigma_floored"):
        marks.append(("floored", f"σ floored in {agg['sigma_floored']} episodes"))
    if current_hash and result["protocol"]["hash"] != current_hash:
        marks.append(("stale", "⚠ stale: another scenario version"))
    return marks


def _authors(authors) -> str:
    if isinstance(authors, str):
        authors = [authors]
    if not isinstance(authors, list):
        return "–"
    return ", ".join(str(a)[:100] for a in authors[:20])


def _anchor(result: dict) -> str:
    return "result-" + slug(result["_path"]).replace(".", "-")


def ranked_table(rows, board: str, hold: int, current_hash: str | None) -> str:
    """The ranked board at one hold length as an HTML table, one row per result."""
    from carp_bench.leaderboard.verdicts import board_labels
    from carp_bench.scoring.metrics import metric

    labels = board_labels([r for r, _ in rows], board, hold)
    head = [_th("rank", "num"), _th("policy", "text"), _th("authors", "text")]
    for name, shown in COLUMNS:
        label = metric(name).label
        head.append(_th(f"IQM {label} [95 % CI]" if shown == "iqm" else label, "num"))
    head += [_th("episodes", "num"), _th("marks", "text")]
    body = []
    for rank, (r, a) in enumerate(rows, 1):
        sub = r["submission"]
        marks = _marks(r, a, current_hash, labels.get(sub["name"], ()))
        cells = [_td(str(rank) if a["complete"] else "–", rank if a["complete"] else 10_000 + rank),
                 f'<td data-value="{esc(sub["name"], 100)}"><a href="#{_anchor(r)}">'
                 f'{esc(sub["name"], 100)}</a></td>',
                 _td(_authors(sub.get("authors")), _authors(sub.get("authors")))]
        for name, shown in COLUMNS:
            m = metric(name)
            stat = a.get(m.aggregate_key)
            if shown == "iqm":
                lo, hi = stat["iqm_ci"]
                cells.append(_td(f"{stat['iqm']:.2f} [{lo:.2f}, {hi:.2f}]", f"{stat['iqm']:.6f}"))
            else:
                value = stat if isinstance(stat, (int, float)) else (stat or {}).get("mean", "")
                cells.append(_td(m.format(stat), value))
        cells.append(_td(f"{a['episodes_ok']} / {a['episodes']}", a["episodes_ok"]))
        cells.append('<td data-value="{}">{}</td>'.format(
            esc(" ".join(t for _, t in marks)),
            " ".join(f'<span class="carp-mark carp-mark-{c}">{esc(t)}</span>' for c, t in marks)))
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f'<table class="carp-board sortable" data-board="{esc(board)}" data-hold="{hold}">'
            f"<thead><tr>{''.join(head)}</tr></thead><tbody>" + "".join(body)
            + "</tbody></table>")


def trait_table(rows, trait: str, unit: str) -> str:
    """CF per value of one driver trait (mean ± std, episodes), one row per result."""
    values = sorted({row[trait] for _, a in rows for row in a["per_trait"][trait]})
    fmt = (lambda v: f"{v:+g} {unit}") if trait == "offset_mps" else (lambda v: f"{v:g} {unit}")
    head = [_th("policy", "text")] + [_th(fmt(v), "num") for v in values]
    body = []
    for r, a in rows:
        cells = {row[trait]: row for row in a["per_trait"][trait]}
        tds = [_td(str(r["submission"]["name"])[:100], str(r["submission"]["name"])[:100])]
        for v in values:
            c = cells.get(v)
            tds.append(_td("–", "") if c is None else
                       _td(f"{c['cf']['mean']:.2f} ± {c['cf']['std']:.2f} ({c['episodes']})",
                           f"{c['cf']['mean']:.6f}"))
        body.append("<tr>" + "".join(tds) + "</tr>")
    return (f'<table class="carp-traits sortable" data-trait="{esc(trait)}"><thead><tr>'
            + "".join(head) + "</tr></thead><tbody>" + "".join(body) + "</tbody></table>")


def result_details(r: dict, leaderboard_dir: Path) -> str:
    """A result's submission record (its manifest's fields), hashes and environment."""
    sub = r["submission"]
    manifest_path = leaderboard_dir / str(sub.get("path", "")) / "manifest.json"
    manifest = None
    if sub.get("path") and manifest_path.is_file() and leaderboard_dir in manifest_path.resolve().parents:
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, ValueError):
            manifest = None
    shown = manifest if isinstance(manifest, dict) else {k: v for k, v in sub.items() if k != "hash"}
    proto = r["protocol"]
    env = r.get("environment", {})
    lines = [f'<section class="carp-result" id="{_anchor(r)}">',
             f"<h3>{esc(sub['name'], 100)}</h3>",
             "<dl>",
             f"<dt>result file</dt><dd><code>{esc(r['_path'])}</code></dd>",
             f"<dt>submission sha256</dt><dd><code>{esc(sub.get('hash', '–'))}</code></dd>",
             f"<dt>kind</dt><dd>{esc(sub.get('kind', '–'))}</dd>",
             f"<dt>description</dt><dd>{esc(sub.get('description', '–'), 2000)}</dd>",
             f"<dt>contact</dt><dd>{esc(sub.get('contact', '–'), 200)}</dd>",
             f"<dt>protocol</dt><dd><code>{esc(proto.get('full_id'))}</code>, sha256 "
             f"<code>{esc(proto.get('hash'))}</code>, backend <code>{esc(proto.get('backend'))}</code></dd>",
             f"<dt>scored with</dt><dd>carp-bench {esc(env.get('carp_bench', '–'))}, Python "
             f"{esc(env.get('python', '–'))}, git <code>{esc(str(env.get('git_commit', '–'))[:12])}"
             "</code></dd>",
             "</dl>",
             "<details><summary>manifest</summary>",
             f'<pre class="carp-manifest">{esc_block(json.dumps(shown, indent=2, ensure_ascii=False))}</pre>',
             "</details>", "</section>"]
    return "\n".join(lines)


def esc_block(text: str) -> str:
    """Multi-line text for a ``<pre>``: each line escaped, the newlines kept."""
    return "\n".join(esc(line.rstrip()) if line.strip() else "" for line in text.split("\n"))


def _raw(html: str) -> list[str]:
    return ["```{raw} html", html, "```", ""]


#: Committed episode diagrams of each board's scenario (speed over time, no advice or
#: constant advice), made by ``python benchmarks/figures.py``.
DIAGRAMS = {
    "carp/Ring-v0": (("speed_time_idm.png", "no advice (idm)"),
                     ("speed_time_osl.png", "constant advice (osl)")),
    "carp/RingTwoLane-v0": (("speed_time_RingTwoLane-v0.png", "no advice"),),
    "carp/Merge-v0": (("speed_time_Merge-v0.png", "no advice"),),
    "carp/Highway-v0": (("speed_time_Highway-v0.png", "no advice"),),
}


def board_html(results, board: str, protocol, leaderboard_dir: Path, out: Path) -> str:
    """The page of one board as MyST Markdown with raw HTML tables (escaped)."""
    from carp_bench.leaderboard.render import _holds, plot_cf_intervals, protocol_paragraph, ranked

    mine = [r for r in results if _board_of(r) == board]
    holds = [h for h in _holds(mine, board) if ranked(mine, board, h)]
    scenario = board.split("/")[0] + "/" + board.split("/")[1]
    current = protocol.hash if protocol is not None else None
    out_lines = [f"# Board: {board}", ""]
    proto = next((r["protocol"] for r in mine if r["protocol"].get("published")), None)
    if proto:
        out_lines += [f"Protocol `{proto['full_id']}` (sha256 `{str(proto['hash'])[:12]}`), "
                      f"backend `{proto['backend']}`, policy time budget "
                      f"{float(proto['step_time_budget_s']):g} s per call. Scenario: "
                      f"[{scenario}](../scenarios/{slug(scenario)}.md).", ""]
    if protocol is not None:
        out_lines += [protocol_paragraph(protocol).replace(
            " The protocol is data: `carp_bench/leaderboard/protocols/`.", ""), ""]
        if protocol.variant and protocol.observe_history:
            out_lines += ["**History observation allowed**: a submission that declares "
                          "`observe_history` observes the ego's state at every 0.1 s step of "
                          "the last hold. The episodes are those of the scenario's own board, "
                          "so a policy that ignores the history scores the same here.", ""]
    out_lines += ["Ranked by mean CF (ties: IQM); click a column's heading to sort by it. "
                  "∅ null: `idm` (no advice) or `best-constant` (the best constant "
                  "advice, found on the development protocol); an advisor must beat both. "
                  "🔑 privileged: observes the driver's true traits (a yardstick, not "
                  "comparable); ⏱ history: observes the last hold's per-step states; "
                  "✗ does not beat a null / the rule with its information: a learned "
                  "baseline whose paired 95 % CI against that reference on this board's "
                  "episodes does not lie above 0 (computed from the board's results); "
                  "⚠ incomplete: some episodes failed (ranked below the complete results).", ""]
    written_plot = None
    if holds:
        written_plot = plot_cf_intervals(mine, board, out / f"{slug(board)}_cf_ci.png")
        out_lines += [f"```{{image}} {written_plot.name}", f":alt: IQM CF with 95 % CI, {board}",
                      "```", "", "*IQM CF with its 95 % stratified-bootstrap CI (bars), and the "
                      "mean CF (dots), per hold length.*", ""]
    for hold in holds:
        rows = ranked(mine, board, hold)
        out_lines += [f"## δ = {hold}", ""] + _raw(ranked_table(rows, board, hold, current))
        for trait, label, unit in (("offset_mps", "offset", "m/s"),
                                   ("reaction_time_s", "reaction time", "s")):
            out_lines += [f"### CF by driver {label}, δ = {hold}", "",
                          "Mean ± std (episodes).", ""] + _raw(trait_table(rows, trait, unit))
    if not holds:
        out_lines += ["No ranked results yet.", ""]
    figs = [(f, what) for f, what in DIAGRAMS.get(board, ())
            if (REPO / "benchmarks" / "figures" / f).is_file()]
    out_lines += ["## Episode diagrams", ""]
    for f, what in figs:
        shutil.copyfile(REPO / "benchmarks" / "figures" / f, out / f)
        out_lines += [f"```{{image}} {f}", f":alt: speed over time on {scenario}, {what}", "```",
                      "", f"*Speed of every vehicle over time, {what}.*", ""]
    out_lines += ["Any scored episode can be simulated again from its seed and drawn: "
                  "`carp-bench plot speed-time RESULT.json --episode N --hold-steps H` (or "
                  "`position-time`).", ""]
    out_lines += ["## Results", "",
                  "Each result's submission (its manifest's fields), the sha256 of the "
                  "submission's files and of the protocol it was scored under.", ""]
    seen = set()
    for hold in holds:
        for r, _ in ranked(mine, board, hold):
            if r["_path"] not in seen:
                seen.add(r["_path"])
                out_lines += _raw(result_details(r, leaderboard_dir))
    return "\n".join(out_lines), written_plot


def _board_of(result: dict) -> str:
    from carp_bench.leaderboard.protocol import board_of

    return board_of(result)


def generate(out: Path, leaderboard_dir: Path) -> list[Path]:
    """Write ``out/<board slug>.md`` (and its plot) for every board (each with results and
    each known board protocol), and ``out/index.md``."""
    from carp_bench.leaderboard.protocol import board_protocols
    from carp_bench.leaderboard.render import board_order, load_results, ranked, _holds

    leaderboard_dir = Path(leaderboard_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    results = load_results(leaderboard_dir)
    known = board_protocols()
    # A board's id becomes a page name and heading: only well-formed ids get a page. Every
    # known board protocol gets one, with results or not yet (the scenario pages link it).
    boards = [b for b in board_order({_board_of(r) for r in results} | set(known))
              if BOARD_ID.fullmatch(b)]
    written = []
    index = ["# Leaderboards", "",
             "One page per board, built from the result files when the site is built. Each "
             "result is reproducible: `carp-bench verify FILE` re-scores it and compares.", "",
             "| board | protocol | ranked results |", "|---|---|---|"]
    for board in boards:
        page, plot = board_html(results, board, known.get(board), leaderboard_dir, out)
        written.append(write_if_changed(out / f"{slug(board)}.md", page))
        if plot is not None:
            written.append(plot)
        written += [out / f for f, _ in DIAGRAMS.get(board, ()) if (out / f).is_file()]
        mine = [r for r in results if _board_of(r) == board]
        n = max((len(ranked(mine, board, h)) for h in _holds(mine, board)), default=0)
        proto = known[board].full_id if board in known else "–"
        index.append(f"| [{board}]({slug(board)}.md) | `{proto}` | {n} |")
    if not boards:
        index += ["", "No results yet."]
    index += ["", "```{toctree}", ":hidden:", ""] + [slug(b) for b in boards] + ["```", ""]
    written.append(write_if_changed(out / "index.md", "\n".join(index)))
    return written

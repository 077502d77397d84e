"""Render the published results as ``leaderboards/README.md`` and a CF plot per board.

A board is a scenario's own protocol (``leaderboards/<scenario id>/``) or a further
protocol of the scenario (``leaderboards/<scenario id>/<variant>/``, e.g. the history
board ``carp/Ring-v0/history``; :attr:`~carp_bench.leaderboard.protocol.Protocol.board`).
Reads every result file under the leaderboard directory; ranks, per board and hold
length, the results of the published protocol by mean CF (ties: IQM); results of a
reduced protocol are left out, incomplete ones are shown but marked and ranked below the
complete ones. A learned baseline that does not beat a null or the rule with its
information on the board's episodes is labelled (:func:`~carp_bench.leaderboard.verdicts.board_labels`,
computed here from the board's results). Text formatting over the loaded results; the
plot is separate.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from carp_bench.leaderboard.protocol import board_of, board_score
from carp_bench.leaderboard.verdicts import NULL_LABEL, RULE_LABEL, board_labels
from carp_bench.scenarios import DEFAULT_SCENARIO
from carp_bench.scoring.metrics import metric

__all__ = ["load_results", "render_markdown", "plot_cf_intervals", "render_leaderboard",
           "render_board", "BOARD_COLUMNS", "SYSTEM_BOARD_COLUMNS", "board_score",
           "board_columns", "PRIVILEGED_MARK", "HISTORY_MARK", "NULL_MARK",
           "is_null", "NULL_LABEL", "RULE_LABEL"]

#: After the name of a policy that observes the true traits (TA-RP, oracle-offset).
PRIVILEGED_MARK = " 🔑 privileged"
#: After the name of a policy that observes the last hold's per-step states.
HISTORY_MARK = " ⏱ history"
#: After the name of a null (:data:`carp_bench.policies.NULL_POLICIES`: ``idm``,
#: ``best-constant``), the rows an advisor must beat to be worth anything.
NULL_MARK = " ∅ null"


def is_null(result: dict) -> bool:
    """Whether a result is one of a board's nulls: the built-in ``idm`` or
    ``best-constant`` (their names are reserved for the built-ins, so no other submission
    carries one)."""
    from carp_bench.policies import NULL_POLICIES

    sub = result.get("submission", {})
    return sub.get("kind") == "builtin" and sub.get("name") in NULL_POLICIES

#: The board's metric columns: (metric name, how shown). ``"pm"``: mean ± std; ``"iqm"``:
#: IQM [CI]; ``"count"``: the count. Headings and decimals come from the metrics table.

BOARD_COLUMNS: tuple[tuple[str, str], ...] = (
    ("cf", "pm"), ("cf", "iqm"), ("mu", "pm"), ("sigma", "pm"),
    ("system_mean_speed_mps", "pm"), ("collided", "count"),
    ("advice_mean_abs_change_mps", "pm"), ("advice_jumps", "pm"))
#: The columns of a board ranked by the system score (the penetration tasks): the score,
#: the advised vehicles' mean CF beside it, the traffic's speed and spread.
SYSTEM_BOARD_COLUMNS: tuple[tuple[str, str], ...] = (
    ("system_cf", "pm"), ("system_cf", "iqm"), ("advised_cf", "pm"),
    ("system_mean_speed_mps", "pm"), ("system_speed_spread_mps", "pm"), ("collided", "count"),
    ("advice_mean_abs_change_mps", "pm"), ("advice_jumps", "pm"))


def board_columns(score: str) -> tuple[tuple[str, str], ...]:
    """The metric columns of a board ranked by ``score``."""
    return BOARD_COLUMNS if score == "cf" else SYSTEM_BOARD_COLUMNS


#: Characters with a meaning in Markdown or HTML, escaped with a backslash in a cell.
_MD_SPECIAL = set("\\`*_{}[]()#+!|~:")
_HTML = {"<": "&lt;", ">": "&gt;", "&": "&amp;", '"': "&quot;"}


def _md(text) -> str:
    """Any value as the text of one Markdown table cell: newlines and other control
    characters become spaces, HTML is entity-escaped, and every Markdown punctuation
    character (``|`` included, so a cell never splits a row) is backslash-escaped, so
    that a submitter's text shows as typed and never as a link, heading, image or tag."""
    out = []
    for ch in str(text):
        if ch in "\r\n\t" or ord(ch) < 32 or 0x7f <= ord(ch) <= 0x9f or ch in "\u2028\u2029":
            out.append(" ")
        elif ch in _HTML:
            out.append(_HTML[ch])
        elif ch in _MD_SPECIAL:
            out.append("\\" + ch)
        else:
            out.append(ch)
    return "".join(out).strip()


def _link_target(path: str) -> str:
    """A relative link target: percent-encoded, so it can close no link and start no
    scheme (``javascript:`` cannot survive: ``:`` is encoded)."""
    from urllib.parse import quote

    return quote(str(path), safe="/-_.~")


def _code(text) -> str:
    """A value as an inline code span (shown literally: HTML and Markdown do not apply in
    one); backticks and control characters are dropped so it cannot close early."""
    clean = "".join(" " if ord(ch) < 32 or 0x7f <= ord(ch) <= 0x9f else ch
                    for ch in str(text) if ch != "`")
    return f"`{clean.strip()[:200]}`"


def _heading(name: str, shown: str) -> str:
    label = metric(name).label.replace("|", "\\|")  # the metrics table's own text
    return f"IQM {label} [95 % CI]" if shown == "iqm" else label


def _cell(aggregates: dict, name: str, shown: str) -> str:
    m = metric(name)
    stat = aggregates.get(m.aggregate_key)
    return _iqm(stat) if shown == "iqm" else m.format(stat)


def _authors(authors) -> str:
    """The authors' cell: each name escaped (:func:`_md`), at most 100 characters each."""
    if isinstance(authors, str):
        authors = [authors]
    if not isinstance(authors, list):
        return "–"
    return ", ".join(_md(str(a)[:100]) for a in authors[:20])


def _read_result(path: Path) -> dict:
    """The result document in ``path``; ``ValueError`` saying why it is none: not readable
    JSON (missing, not UTF-8, truncated, nested too deep) or not a carp-bench result."""
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as err:
        raise ValueError(f"not readable JSON ({type(err).__name__}: {str(err)[:100]})") from None
    if not (isinstance(data, dict)
            and str(data.get("format", "")).startswith("carp-bench-result/")):
        raise ValueError("not a carp-bench result (its format field)")
    return data


def read_result(path: str | Path) -> dict:
    """The result file at ``path`` (what ``carp-bench submit`` writes), checked as a board
    checks it before it renders it; ``ValueError`` naming the file and why otherwise."""
    path = Path(path)
    try:
        data = _read_result(path)
        why = _unrenderable(path, data)
    except ValueError as err:
        why = str(err)
    if why is not None:
        raise ValueError(f"result file {str(path)!r} is invalid: {why}; allowed: a result file "
                         "that carp-bench submit wrote (carp-bench verify checks one)")
    return data


def load_results(leaderboard_dir: str | Path, skipped: list | None = None) -> list[dict]:
    """Every result file under ``leaderboard_dir`` (submissions/ excluded), sorted by path.

    Left out, with its path and why in ``skipped`` when a list is given: a file that is
    not readable JSON or not a result; a result too malformed to render (missing or
    mistyped fields); a result that does not hold together, by checks cheap enough for
    every render (:func:`_inconsistent`; ``carp-bench verify`` checks everything); and a
    second result of one submission name on one board (a copy would rank it twice): the
    one in ``<name>.json``, where ``submit`` writes it, is kept, else the first by path.
    """
    root = Path(leaderboard_dir)
    out = []
    skipped = skipped if skipped is not None else []
    for path in sorted(root.rglob("*.json")):
        rel = path.relative_to(root)
        if "submissions" in rel.parts:
            continue
        try:
            data = _read_result(path)
        except ValueError as err:
            skipped.append((rel.as_posix(), str(err)))
            continue
        data["_path"] = rel.as_posix()
        why = _unrenderable(path, data)
        if why is not None:
            skipped.append((data["_path"], why))
            continue
        out.append(data)
    return _one_per_name(out, skipped)


def _one_per_name(results: list[dict], skipped: list) -> list[dict]:
    """``results`` with one result per (board, submission name, without case): the one
    whose file is ``<name>.json``, else the first by path; the others go to ``skipped``."""
    from carp_bench.leaderboard.submission import shorten

    by_name: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        by_name.setdefault((board_of(r), str(r["submission"]["name"]).casefold()), []).append(r)
    dropped = set()
    for same in by_name.values():
        if len(same) > 1:
            kept = next((r for r in same if r["_path"].rsplit("/", 1)[-1]
                         == f"{r['submission']['name']}.json"), same[0])
            for r in same:
                if r is not kept:
                    dropped.add(id(r))
                    skipped.append((r["_path"], f"another result of submission "
                                                f"{shorten(r['submission']['name'], 60)} on "
                                                f"this board, {kept['_path']}, is ranked"))
    return [r for r in results if id(r) not in dropped]


#: Why a result file cannot be rendered alone (None: it can), by (path, size, mtime): a
#: file is checked once per version, not on every load of its board.
_RENDER_CHECKS: dict[tuple[str, int, int], str | None] = {}


def _unrenderable(path: Path, data: dict) -> str | None:
    """Why ``data`` (the result at ``path``) cannot be rendered alone, or None."""
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _RENDER_CHECKS:
        try:  # a result that cannot be rendered alone is left out, not the whole board
            render_markdown([data])
            plot_rows = [ranked([data], board_of(data), h) for h in data["hold_steps"]]
            for rows in plot_rows:
                for _, a in rows:
                    [float(x) for x in (a["cf"]["iqm"], a["cf"]["mean"], *a["cf"]["iqm_ci"])]
            why = _inconsistent(path, data)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
            why = f"{type(err).__name__}: {str(err)[:100]}"
        _RENDER_CHECKS[key] = why
    return _RENDER_CHECKS[key]


def _inconsistent(path: Path, data: dict) -> str | None:
    """Why the result ``data`` (at ``path``) does not hold together, or None, by checks
    cheap enough for every render: at each hold length the episode counts and the ranked
    score's mean, std, median and IQM are those of its own records (a hand-edited
    aggregate is caught; a forged record only by re-scoring, ``carp-bench verify``)."""
    from carp_bench.scoring.stats import point_summary

    score = metric(board_score(board_of(data)))
    for hold in data["hold_steps"]:
        records = [r for r in data["episodes"] if r["hold_steps"] == hold]
        ok = [r for r in records if r["status"] == "ok"]
        aggregates = data["results"][str(hold)]["aggregates"]
        if (aggregates["episodes"], aggregates["episodes_ok"]) != (len(records), len(ok)):
            return (f"δ={hold}: its aggregates count {aggregates['episodes']} episodes "
                    f"({aggregates['episodes_ok']} ok), its records {len(records)} ({len(ok)})")
        if ok:
            want = point_summary([score.value(r) for r in ok])
            got = {k: aggregates[score.aggregate_key][k] for k in want}
            if got != want:
                return (f"δ={hold}: its {score.name} aggregates are not those of its records "
                        "(edited by hand?)")
    return None


def _pm(stat: dict | None, digits: int = 2) -> str:
    return "–" if not stat else f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _iqm(stat: dict | None) -> str:
    if not stat:
        return "–"
    lo, hi = stat["iqm_ci"]
    return f"{stat['iqm']:.2f} [{lo:.2f}, {hi:.2f}]"


def ranked(results: Sequence[dict], board: str, hold: int,
           score: str | None = None) -> list[tuple[dict, dict]]:
    """``(result, aggregates)`` of the published-protocol results of ``board`` (a scenario
    id, or ``<scenario id>/<variant>``) at ``hold``, best first by mean ``score`` (default:
    :func:`board_score`; ties: its IQM)."""
    score = score or board_score(board)
    rows = []
    for r in results:
        if board_of(r) != board or not r["protocol"].get("published", False):
            continue
        entry = r["results"].get(str(hold))
        if entry is None or score not in entry["aggregates"]:
            continue
        rows.append((r, entry["aggregates"]))
    return sorted(rows, key=lambda ra: (not ra[1]["complete"], -ra[1][score]["mean"],
                                        -ra[1][score]["iqm"], ra[0]["submission"]["name"]))


def _holds(results: Sequence[dict], board: str) -> list[int]:
    return sorted({h for r in results if board_of(r) == board for h in r["hold_steps"]})


def protocol_paragraph(protocol) -> str:
    """What a published protocol fixes, in words (episodes, traits, batching, bootstrap)."""
    eps = protocol.episodes
    k = protocol.scenario.num_advised
    if k > 1:
        pairs = [p for e in eps for p in e.traits_pairs]
        rts = sorted({r for r, _ in pairs})
        offs = sorted({o for _, o in pairs})
        return (f"{len(eps)} episodes per hold length (δ ∈ {{{', '.join(map(str, protocol.hold_steps))}}}), "
                f"the same seeds and driver traits at every δ, {k} advised vehicles each. "
                f"Traits are stratified over all {len(pairs)} drivers: advised vehicle j of "
                f"episode i is driver i·{k} + j of the sequence whose n-th driver has the "
                "(n mod 5)-th reaction time (2, 3, 4, 5, 6 s) and the (n mod 7)-th offset in "
                "the order (−7.5, +7.5, −5, +5, −2.5, +2.5, 0 m/s); drivers per reaction time "
                + ", ".join(f"{r:g} s: {sum(p[0] == r for p in pairs)}" for r in rts)
                + "; per offset [m/s] "
                + ", ".join(f"{o:+g}: {sum(p[1] == o for p in pairs)}" for o in offs)
                + f". Episodes run in batches of {protocol.batch_size} rings; a policy call "
                f"(all the batch's advised vehicles) may take {protocol.step_time_budget_s:g} s; "
                f"the CI uses {protocol.bootstrap_reps} bootstrap resamples drawn within each "
                "first driver's (reaction time, offset) pair. The protocol is data: "
                "`carp_bench/leaderboard/protocols/`.")
    rt = sorted({e.reaction_time_s for e in eps})
    off = sorted({e.offset_mps for e in eps})
    rt_counts = ", ".join(f"{r:g} s: {sum(e.reaction_time_s == r for e in eps)}" for r in rt)
    off_counts = ", ".join(f"{o:+g}: {sum(e.offset_mps == o for e in eps)}" for o in off)
    return (f"{len(eps)} episodes per hold length (δ ∈ {{{', '.join(map(str, protocol.hold_steps))}}}), "
            "the same seeds and driver traits at every δ. Traits are stratified: episode i has the "
            "(i mod 5)-th reaction time (2, 3, 4, 5, 6 s) and the (i mod 7)-th offset in the order "
            "(−7.5, +7.5, −5, +5, −2.5, +2.5, 0 m/s), "
            f"so episodes per reaction time are {rt_counts}; per offset [m/s] {off_counts}"
            + (f" ({len(eps)} is not a multiple of 7; the extras are symmetric pairs first "
               "(±7.5, then ±5, ...), so the mean offset is 0)" if len(eps) % 7 else "")
            + f". Episodes run in batches of {protocol.batch_size} rings; a "
            f"policy call may take {protocol.step_time_budget_s:g} s; the CI uses "
            f"{protocol.bootstrap_reps} bootstrap resamples drawn within each (reaction time, "
            "offset) pair. The protocol is data: `carp_bench/leaderboard/protocols/`.")


def _score_paragraph(protocol, score: str) -> str:
    """How a board ranked by another score than the advised vehicle's CF reads."""
    m = metric(score)
    k = protocol.scenario.num_advised if protocol is not None else None
    return (f"**Ranked by the {m.label}**, the score this board's protocol names: {m.description}. "
            + (f"{k} vehicles are advised in every episode, each with its own driver; "
               if k else "")
            + f"{metric('advised_cf').label}: {metric('advised_cf').description}. The nulls, "
            "the labels and the plot use the same score.")


def _variant_paragraph(protocol) -> str:
    """What sets a variant protocol's board apart from its scenario's own board."""
    text = (f"A second protocol of {_md(protocol.scenario.id)}, with its own id, version and "
            "hash; results are ranked here, apart from the scenario's own board.")
    if protocol.observe_history:
        text += (" **History observation allowed** (SPEC section 10): a submission that "
                 "declares `observe_history` observes, after the PC state (and traits), the "
                 "ego's `(v_ego, v_leader, h_leader, advice in force)` at every 0.1 s step of "
                 "the last hold. The episodes are the paper protocol's (same seeds and "
                 "traits), so a policy that does not observe the history scores here what it "
                 "scores on the scenario's own board.")
    return text


#: The board every user starts from (the default scenario, version 1 of the paper's
#: ring) comes first, then the paper's version 0; the rest by id.
FIRST_BOARD = DEFAULT_SCENARIO
_LEADING_BOARDS = (FIRST_BOARD, "carp/Ring-v0")


def board_order(boards) -> list[str]:
    """Boards in the order the README shows them: the default scenario's (``carp/Ring-v1``)
    and its variants first, then ``carp/Ring-v0``'s, then the others by id."""
    def key(b):
        lead = [i for i, first in enumerate(_LEADING_BOARDS) if b == first or b.startswith(first + "/")]
        return (lead[0] if lead else len(_LEADING_BOARDS), b)

    return sorted(boards, key=key)


def render_markdown(results: Sequence[dict], plots: dict[str, str] | None = None,
                    protocols: dict | None = None) -> str:
    """The board as Markdown (deterministic for the same results)."""
    plots = plots or {}
    protocols = protocols or {}
    scenarios = board_order({board_of(r) for r in results})
    out = ["# carp-bench leaderboard", "",
           "Generated by `carp-bench leaderboard` from the result files in this directory; do "
           "not edit by hand. Every number is reproducible: `carp-bench verify FILE` re-scores "
           "a result and checks it.", "",
           "Per scenario and hold length δ (simulation steps of 0.1 s), ranked by mean CF "
           "(`CF = μ − log10(max(σ, 0.01))` of the advised vehicle over the 3000-step horizon; "
           "higher is better). CF, μ, σ: mean ± std over the protocol's episodes; IQM: "
           "interquartile mean with its 95 % stratified-bootstrap confidence interval "
           "(resampled within each (reaction time, offset) pair, so it reflects the run-to-run "
           "noise given the protocol's trait mix, and is narrower than the spread across "
           "episodes, which mostly comes from the traits). |Δa|: mean change of advice "
           "between holds; jumps: changes above 4 m/s per episode. Episodes: scored / run. "
           f"{PRIVILEGED_MARK.strip()}: the policy observes the driver's true traits "
           "(reaction time, offset), which no real advisor has; such a policy is a yardstick "
           "(SPEC section 10), ranked with the others but not comparable to them. "
           f"{HISTORY_MARK.strip()}: the policy observes the ego's state at every 0.1 s step of "
           "the last hold (allowed only on a board whose protocol allows it). "
           f"{NULL_MARK.strip()}: a null every board carries (SPEC section 11): `idm` (no "
           "advice) and `best-constant` (the constant advice with the best mean CF over the "
           "board's hold lengths, found by `carp-bench constant-sweep` on the scenario's "
           "development protocol, not on the board's episodes); an advisor is worth "
           "something only where it beats both. "
           f"{NULL_LABEL} / {RULE_LABEL}: a learned baseline whose paired 95 % CI "
           "of CF minus the reference's over this board's episodes (at that δ) does not lie "
           "above 0, against a null or against the rule that sees what it sees "
           "(`oracle-offset` for a policy that observes the traits, else `adaptive-offset`; "
           "SPEC section 10); computed from the results on the board each time it is "
           "rendered (`carp-bench reproduce targets` prints the intervals).", ""]
    for sc in scenarios:
        mine = [r for r in results if board_of(r) == sc]
        proto = next((r["protocol"] for r in mine if r["protocol"].get("published")), None)
        out += [f"## {_md(sc)}", ""]
        if proto:
            out += [f"Protocol {_code(proto['full_id'])} (sha256 {_code(str(proto['hash'])[:12])}), "
                    f"backend {_code(proto['backend'])}, policy time budget "
                    f"{float(proto['step_time_budget_s']):g} s per call.", ""]
        if sc in protocols:
            if protocols[sc].variant:
                out += [_variant_paragraph(protocols[sc]), ""]
            out += [protocol_paragraph(protocols[sc]), ""]
        score = board_score(sc)
        columns = board_columns(score)
        if score != "cf":
            out += [_score_paragraph(protocols.get(sc), score), ""]
        if sc in plots:
            out += [f"![{metric(score).label} with 95 % CI]({_link_target(plots[sc])})", ""]
        for hold in _holds(mine, sc):
            rows = ranked(mine, sc, hold, score)
            if not rows:
                continue
            out += [f"### δ = {hold}", "",
                    "| rank | policy | " + " | ".join(_heading(n, how) for n, how in columns)
                    + " | episodes | authors |",
                    "|---:|---|" + "".join("---:|" if how == "count" else "---|"
                                            for _, how in columns) + "---:|---|"]
            current = protocols[sc].hash if sc in protocols else None
            labels = board_labels(mine, sc, hold)  # from this board's own results
            for rank, (r, a) in enumerate(rows, 1):
                sub = r["submission"]
                name = (f"[{_md(sub['name'])}]({_link_target(r['_path'])})" if "_path" in r
                        else _md(sub["name"]))
                flag = NULL_MARK if is_null(r) else ""
                flag += PRIVILEGED_MARK if sub.get("observe_traits") else ""
                flag += HISTORY_MARK if sub.get("observe_history") else ""
                flag += "".join(" " + label for label in labels.get(sub["name"], ()))
                flag += "" if a["complete"] else " ⚠ incomplete"
                if a.get("sigma_floored"):
                    flag += f" (σ floored at 0.01 m/s in {a['sigma_floored']} episodes)"
                if current and r["protocol"]["hash"] != current:
                    flag += " ⚠ stale: scored under another version of the scenario; re-submit"
                out.append(
                    f"| {rank if a['complete'] else '–'} | {name}{flag} | "
                    + " | ".join(_cell(a, n, how) for n, how in columns) + " | "
                    f"{a['episodes_ok']} / {a['episodes']} | {_authors(sub.get('authors'))} |")
            out.append("")
            if score != "cf":  # the per-trait CF of one driver among many says little
                continue
            for trait, label, unit in (("offset_mps", "offset", "m/s"),
                                       ("reaction_time_s", "reaction time", "s")):
                values = sorted({row[trait] for _, a in rows for row in a["per_trait"][trait]})
                out += [f"CF by driver {label}, δ = {hold} (mean ± std, episodes in "
                        "parentheses):", "",
                        "| policy | " + " | ".join(f"{v:+g} {unit}" if trait == "offset_mps"
                                                   else f"{v:g} {unit}" for v in values) + " |",
                        "|---|" + "---|" * len(values)]
                for r, a in rows:
                    cells = {row[trait]: row for row in a["per_trait"][trait]}
                    out.append(f"| {_md(r['submission']['name'])} | " + " | ".join(
                        f"{_pm(cells[v]['cf'])} ({cells[v]['episodes']})" if v in cells else "–"
                        for v in values) + " |")
                out.append("")
    if not scenarios:
        out += ["No results yet.", ""]
    out += ["## Submitting", "",
            "The submitter's contract (the observation's layout and units, the output, the "
            "limits, torch → ONNX and safetensors examples) is [SUBMITTING.md](../SUBMITTING.md).",
            "",
            "1. Make a directory with `manifest.json` (name, authors, contact, scenario, "
            "hold_steps, kind, policy) and the policy: ONNX, a safetensors MLP, or a Python "
            "entry point (scored only with `--trust-code`). A Stable-Baselines3 model: "
            "`carp-bench export-sb3 MODEL.zip DIR --name NAME --authors ... --contact ...`. "
            "Pickles are refused; the files may hold 32 MiB in all.",
            "2. `carp-bench submit DIR` runs the protocol and writes "
            "`leaderboards/<scenario>/<name>.json` (interrupted runs resume). A name on the "
            "board belongs to its submission: another submission under it is refused unless "
            "`--replace` is given, and the built-ins' names are theirs alone.",
            "3. `carp-bench leaderboard` re-renders this page; `carp-bench verify FILE` checks a "
            "result.",
            "",
            "A result file records the protocol (id, version, sha256 of the protocol data and "
            "the scenario's fields), the submission (manifest fields, sha256 of its files), the "
            "package, Python and dependency versions and the git commit, one record per episode "
            "(seed, traits, status, and CF, μ, σ, smoothness, collisions, or the failure's "
            "reason) and per hold length the aggregates. No trajectories: `carp-bench plot "
            "speed-time|position-time RESULT --episode N` re-simulates an episode from its seed.",
            "",
            "A baseline registered in the package (`carp_bench.policies.register_policy`) is "
            "added with one command: `carp-bench submit --builtin NAME --scenario ID` (writes "
            "`leaderboards/submissions/SCENARIO/NAME/manifest.json`, or "
            "`leaderboards/submissions/NAME/manifest.json` for `carp/Ring-v0`; scores it on "
            "that scenario's board, `carp/Ring-v1` without `--scenario`; re-renders this page); "
            "`carp-bench submit --builtin all --only-missing` adds every registered policy that "
            "loads and has no up-to-date result (learned baselines appear once their weights "
            "ship).",
            ""]
    return "\n".join(out)


def plot_cf_intervals(results: Sequence[dict], scenario: str, path: str | Path) -> Path:
    """IQM of the board's score (:func:`board_score`: CF, or the system score) with its
    95 % CI (bars) and its mean (dots), per policy and hold length."""
    from carp_bench.plots import _pyplot, save_figure

    plt = _pyplot()
    score = board_score(scenario)
    holds = _holds(results, scenario)
    n_rows = max(1, max(len(ranked(results, scenario, h)) for h in holds))
    fig, axes = plt.subplots(1, len(holds), figsize=(4.2 * len(holds), 1.6 + 0.45 * n_rows),
                             sharex=True, squeeze=False)
    for ax, hold in zip(axes[0], holds):
        rows = ranked(results, scenario, hold)[::-1]
        for y, (r, a) in enumerate(rows):
            lo, hi = a[score]["iqm_ci"]
            ax.plot([lo, hi], [y, y], color="tab:blue", lw=4, solid_capstyle="butt",
                    label="IQM 95 % CI" if y == 0 else None)
            ax.plot(a[score]["iqm"], y, "|", color="navy", ms=12, mew=2,
                    label="IQM" if y == 0 else None)
            ax.plot(a[score]["mean"], y, "o", color="tab:red", ms=4,
                    label="mean" if y == 0 else None)
        ax.set_yticks(range(len(rows)), [r["submission"]["name"] + (" (null)" if is_null(r) else "")
                                         for r, _ in rows])
        ax.set_ylim(-0.6, max(len(rows), 1) - 0.4)
        ax.set_title(f"δ = {hold}")
        ax.set_xlabel(f"{metric(score).label} (higher is better)")
        ax.grid(axis="x", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(scenario)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return save_figure(fig, path, dpi=100, metadata={"Software": None})


def render_leaderboard(leaderboard_dir: str | Path = "leaderboards", plot: bool = True) -> Path:
    """Write ``<dir>/README.md`` and ``<dir>/<scenario>/cf_ci.png``; return the README path."""
    return render_board(leaderboard_dir, plot)["readme"]


def render_board(leaderboard_dir: str | Path = "leaderboards", plot: bool = True) -> dict:
    """Write the board (as :func:`render_leaderboard`) and say what was written:
    ``{"readme": Path, "plots": [Path], "results": n, "ranked": {scenario: {hold: n}},
    "skipped": [(path, why)]}``."""
    root = Path(leaderboard_dir)
    skipped: list = []
    results = load_results(root, skipped)
    plots = {}
    written = []
    boards = sorted({board_of(r) for r in results})
    for sc in boards:
        if any(ranked(results, sc, h) for h in _holds(results, sc)):
            rel = f"{sc}/cf_ci.png"
            if plot:
                written.append(plot_cf_intervals(results, sc, root / rel))
            if (root / rel).exists():  # without plot=True, link the one already there
                plots[sc] = rel
    from carp_bench.leaderboard.protocol import board_protocols

    known = board_protocols()
    protocols = {sc: known[sc] for sc in boards if sc in known}
    readme = root / "README.md"
    readme.write_text(render_markdown(results, plots, protocols))
    counts = {sc: {h: len(ranked(results, sc, h)) for h in _holds(results, sc)}
              for sc in boards}
    return {"readme": readme, "plots": written, "results": len(results), "ranked": counts,
            "skipped": skipped}

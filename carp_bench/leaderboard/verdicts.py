"""Per-policy verdicts on a board: does a learned baseline beat the nulls and the rule with
its information?

Every result on a board played the same episodes (seed and traits) at each hold length, so
two results compare episode by episode: :func:`paired_difference` is the mean over the
episodes both scored of policy CF minus reference CF, with a 95 % percentile bootstrap
interval over episodes (seeded, so the same interval every run).

A *learned* result (:func:`is_learned`: a built-in learned baseline, ``pcp``, ``pcp-osl``,
``rp``, ``ta-rp``, ``perp``, ``shared``, or a folder that training wrote, kind
``trained``, such as ``rp-own``) is compared at each hold length with

* the nulls (:data:`carp_bench.policies.NULL_POLICIES`: ``idm``, ``best-constant``), which
  every advisor must beat (SPEC section 11), and
* the rule with the same information (:func:`same_information_rule`, SPEC section 10):
  ``oracle-offset`` for a policy that observes the true traits (TA-RP), ``reaction-offset``
  for one that observes the last hold's history (on a board that allows it), else the
  no-trait adaptive rule ``adaptive-offset`` (PCP, RP, PeRP: PeRP infers the traits).

The verdict (:func:`verdict`) reads the paired interval: ``beats`` when it lies above 0,
``below`` when it lies under 0, ``tie`` when it holds 0. A learned result that does not
*beat* a reference present on the board gets a label there (:func:`board_labels`), computed
from the board's own results whenever the board is rendered, never kept by hand.
"""

from __future__ import annotations

import functools
from typing import Sequence

__all__ = ["LEARNED_POLICIES", "PAIRED_RESAMPLES", "paired_difference", "is_learned",
           "same_information_rule", "references_of", "verdict", "policy_verdicts",
           "board_labels", "RULE_LABEL", "NULL_LABEL"]

#: The built-in policies that are learned (their weights come from training).
LEARNED_POLICIES = ("pcp", "pcp-osl", "rp", "ta-rp", "perp", "shared")

#: Bootstrap resamples of the paired difference (seeded: the same interval every run).
PAIRED_RESAMPLES = 4000

#: The label after a learned result that does not beat the rule with its information.
RULE_LABEL = "✗ does not beat the rule with its information"
#: The label after a learned result that does not beat a null.
NULL_LABEL = "✗ does not beat a null"


def paired_difference(policy: dict, reference: dict, hold: int, score: str = "cf"):
    """``(mean, low, high)``: the mean over the episodes both results played at ``hold``
    (matched by episode seed; failed episodes left out) of the policy's ``score`` (a metric
    name: ``"cf"``, or a board's ``"system_cf"``) minus the reference's, with a 95 %
    percentile bootstrap interval over episodes; ``None`` when they share no scored
    episode."""
    import numpy as np

    from carp_bench.scoring.metrics import metric

    m = metric(score)

    def cf(result):
        return {e["seed"]: m.value(e) for e in result.get("episodes", [])
                if e.get("hold_steps") == hold and e.get("status", "ok") == "ok"}

    a, b = cf(policy), cf(reference)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    diff = np.array([a[k] - b[k] for k in seeds], dtype=np.float64)
    return _mean_and_interval(diff.tobytes())


@functools.lru_cache(maxsize=4096)
def _mean_and_interval(diff_bytes: bytes) -> tuple[float, float, float]:
    """:func:`paired_difference`'s numbers of the differences ``diff_bytes`` (float64): a
    pure function of them (a seeded bootstrap), so a board's rendering, its verdicts and
    its tables each pair two results at one hold length once."""
    import numpy as np

    from carp_bench.scoring.stats import stratified_bootstrap_ci

    diff = np.frombuffer(diff_bytes, dtype=np.float64)
    low, high = stratified_bootstrap_ci(diff, np.zeros(len(diff)), statistic=np.mean,
                                        reps=PAIRED_RESAMPLES, seed=0)
    return float(diff.mean()), float(low), float(high)


def is_learned(result: dict) -> bool:
    """Whether a result is of a learned baseline: a built-in of :data:`LEARNED_POLICIES`,
    or a folder training wrote (submission kind ``trained``)."""
    sub = result.get("submission", {})
    kind = sub.get("kind")
    return (kind == "builtin" and sub.get("name") in LEARNED_POLICIES) or kind == "trained"


def same_information_rule(result: dict) -> str:
    """The reference rule that sees what the result's policy sees (SPEC section 10):
    ``oracle-offset`` (true traits), ``reaction-offset`` (the last hold's history), else
    ``adaptive-offset`` (the no-trait adaptive rule)."""
    sub = result.get("submission", {})
    if sub.get("observe_traits"):
        return "oracle-offset"
    if sub.get("observe_history"):
        return "reaction-offset"
    return "adaptive-offset"


def references_of(result: dict) -> list[tuple[str, str]]:
    """``(reference, role)`` a learned result is judged against: each null (role
    ``"null"``), then its same-information rule (role ``"rule"``)."""
    from carp_bench.policies import NULL_POLICIES

    return [(n, "null") for n in NULL_POLICIES] + [(same_information_rule(result), "rule")]


def verdict(paired, margin: float = 0.0) -> str:
    """``"beats"`` when the paired interval ``(mean, low, high)`` lies above ``margin``,
    ``"below"`` when it lies under it, ``"tie"`` when it holds it; ``"no episodes"`` for
    ``None`` (no shared scored episode)."""
    if paired is None:
        return "no episodes"
    _, low, high = paired
    return "beats" if low > margin else "below" if high < margin else "tie"


def _published(results: Sequence[dict], board: str) -> dict[str, dict]:
    from carp_bench.leaderboard.protocol import board_of

    return {r["submission"]["name"]: r for r in results
            if board_of(r) == board and r.get("protocol", {}).get("published", False)}


def policy_verdicts(results: Sequence[dict], board: str, holds: Sequence[int] | None = None
                    ) -> list[dict]:
    """One row per (learned result, hold length, reference) of ``board``'s published
    results, where both played that hold length: ``policy``, ``hold``, ``reference``,
    ``role`` (``"null"`` or ``"rule"``), ``privileged`` (the policy observes the true
    traits), ``score`` (the board's, :func:`~carp_bench.leaderboard.protocol.board_score`),
    ``policy_cf`` / ``reference_cf`` (the mean of that score over the board's episodes),
    ``paired`` (:func:`paired_difference`), ``verdict`` (:func:`verdict`) and ``beats``
    (the verdict is ``"beats"``). Sorted by policy, hold, then nulls before the rule."""
    from carp_bench.leaderboard.protocol import board_score

    score = board_score(board)
    by_name = _published(results, board)
    rows = []
    for name in sorted(by_name):
        result = by_name[name]
        if not is_learned(result):
            continue
        for hold in sorted(int(h) for h in result["results"]):
            if holds is not None and hold not in holds:
                continue
            mine = result["results"][str(hold)]["aggregates"].get(score)
            for reference, role in references_of(result):
                other = by_name.get(reference)
                theirs = None if other is None else other["results"].get(str(hold))
                if theirs is None or mine is None or score not in theirs["aggregates"]:
                    continue
                paired = paired_difference(result, other, hold, score)
                v = verdict(paired)
                rows.append({"policy": name, "hold": hold, "reference": reference, "role": role,
                             "privileged": bool(result["submission"].get("observe_traits")),
                             "score": score, "policy_cf": mine["mean"],
                             "reference_cf": theirs["aggregates"][score]["mean"],
                             "paired": paired, "verdict": v, "beats": v == "beats"})
    return rows


def board_labels(results: Sequence[dict], board: str, hold: int) -> dict[str, list[str]]:
    """The labels of ``board``'s learned results at ``hold``, by submission name: for each
    that does not beat a reference on the board (:func:`policy_verdicts`),
    :data:`NULL_LABEL` (naming the nulls it does not beat) and / or :data:`RULE_LABEL`
    (naming the rule). Results that beat every reference present have no entry."""
    failed: dict[str, dict[str, list[str]]] = {}
    for row in policy_verdicts(results, board, (hold,)):
        if not row["beats"]:
            failed.setdefault(row["policy"], {}).setdefault(row["role"], []).append(row["reference"])
    labels = {}
    for name, roles in failed.items():
        labels[name] = ([f"{NULL_LABEL} ({', '.join(roles['null'])})"] if "null" in roles else []) \
            + ([f"{RULE_LABEL} ({roles['rule'][0]})"] if "rule" in roles else [])
    return labels

"""The scoring protocol of a scenario, as versioned data.

A protocol fixes everything that decides a leaderboard number except the policy: the
scenario, the hold lengths, the episodes (seed and driver traits of each), how episodes
are grouped into batches of rings, the per-step time budget of a policy and the bootstrap
of the confidence intervals. It lives in ``carp_bench/leaderboard/protocols/*.json``; a
change that alters results gets a new ``version``.

Episodes (the same list at every hold length, so hold lengths are compared on common
random numbers). Episode ``i`` has seed ``SeedSequence(seed_root).generate_state(n)[i]``,
reaction time ``REACTION[i % 5]`` and offset ``OFFSET_ORDER[i % 7]``. Because 5 and 7 are
coprime, every run of 35 consecutive episodes holds each of the 35 (reaction time, offset)
pairs exactly once. With 100 episodes: every reaction time gets exactly 20 episodes; 100
is not a multiple of 7, so offsets get 14 episodes each plus one extra for the first two
values of ``OFFSET_ORDER``, which is chosen as ``(-7.5, 7.5, ...)`` so the two extras are
the symmetric pair and the mean offset stays exactly 0. Pairs occur 3 times (30 pairs) or
2 times (5 pairs). The bootstrap is stratified by pair, so every resample keeps the design.

Finding a scenario's protocol. A scenario names its protocol
(:attr:`~carp_bench.scenarios.Scenario.protocol_id`); :func:`get_protocol` looks that id up
among the known protocol files: the package's ``protocols/*.json`` and any file given to
:func:`register_protocol_file`. So a board for a new scenario is its ``Scenario(...,
protocol_id=...)`` plus one protocol file (and, outside the package, one
``register_protocol_file(path)`` call).

Variants. A scenario may have further protocols besides its own: a file whose
``"scenario"`` is the scenario's id and which names a ``"variant"`` (e.g. ``"history"``).
A variant has its own id, version and hash and its own board,
``leaderboards/<scenario id>/<variant>/`` (:attr:`Protocol.board`). The one variant
shipped, ``carp/Ring-v0/history-leaderboard`` (``protocols/carp_Ring-v0_history.json``),
is the paper protocol's episodes with ``"observe_history": true``: a submission may
declare ``observe_history`` and then observes the ego's last hold of per-step states
(SPEC section 10). :func:`get_protocol` with ``protocol_id`` picks one;
:func:`scenario_protocols` lists a scenario's. The two fields are written only when set,
so the hashes of protocols without them are what they were before the fields existed.

Versioning. A protocol's hash covers its data and every field of its scenario that
decides the simulation (:meth:`~carp_bench.scenarios.Scenario.simulation_dict`), so a
result scored before a scenario change no longer verifies and the board marks it stale. A
new scenario version (``carp/Ring-v1``, registered with
``protocol_id="carp/Ring-v1/leaderboard"``) gets its own file, written once with::

    import json
    from carp_bench.leaderboard.protocol import write_protocol_file
    data = write_protocol_file("carp/Ring-v1")
    open("carp_bench/leaderboard/protocols/carp_Ring-v1.json", "w").write(
        json.dumps(data, indent=1) + "\\n")
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Sequence

from carp_bench.behaviour.driver import (OFFSET_ORDER_MPS, REACTION_TIMES_S, DriverTraits,
                                         stratified_drivers)
from carp_bench.envs.seeding import episode_seeds
from carp_bench.scenarios import Scenario, get_scenario, scenario_ids
from carp_bench.scoring.metrics import metric, metric_names
from carp_bench.validation import check_bool, distinct, positive_int

__all__ = ["Protocol", "ProtocolEpisode", "get_protocol", "protocol_ids", "stratified_episodes",
           "register_protocol_file", "OFFSET_ORDER_MPS", "PROTOCOL_FORMAT",
           "scenario_protocols", "known_protocols", "board_of", "board_protocols",
           "board_hold_steps", "board_score"]

PROTOCOL_FORMAT = "carp-bench-protocol/1"


@dataclass(frozen=True)
class ProtocolEpisode:
    """One scored episode: its index, seed and the simulated driver's traits."""

    index: int
    seed: int
    reaction_time_s: float
    offset_mps: float
    #: With several advised vehicles (the scenario's ``num_advised``): the traits of the
    #: 2nd, 3rd, ... one as ``(reaction_time_s, offset_mps)`` pairs; the fields above are
    #: the first one's.
    more_traits: tuple[tuple[float, float], ...] = ()

    @property
    def traits(self) -> DriverTraits | list[DriverTraits]:
        """The driver's traits; a list, one per advised vehicle, with :attr:`more_traits`."""
        first = DriverTraits(reaction_time_s=self.reaction_time_s, offset_mps=self.offset_mps)
        if not self.more_traits:
            return first
        return [first] + [DriverTraits(reaction_time_s=r, offset_mps=o)
                          for r, o in self.more_traits]

    @property
    def traits_pairs(self) -> list[tuple[float, float]]:
        """``(reaction_time_s, offset_mps)`` of every advised vehicle's driver, in order."""
        return [(self.reaction_time_s, self.offset_mps), *self.more_traits]

    @property
    def stratum(self) -> str:
        """The (reaction time, offset) pair, the bootstrap stratum."""
        return f"{self.reaction_time_s:g}s/{self.offset_mps:+g}mps"

    def as_dict(self) -> dict:
        return {"index": self.index, "seed": self.seed, "reaction_time_s": self.reaction_time_s,
                "offset_mps": self.offset_mps,
                **({"more_traits": [list(t) for t in self.more_traits]} if self.more_traits
                   else {})}


@dataclass(frozen=True)
class Protocol:
    """A scenario's scoring protocol (see the module docstring)."""

    id: str
    version: int
    scenario: Scenario
    hold_steps: tuple[int, ...]
    episodes: tuple[ProtocolEpisode, ...]
    batch_size: int = 25  # rings per batch; fixed, since batching is part of the arithmetic
    step_time_budget_s: float = 1.0  # wall time of one policy call (one hold, one batch)
    bootstrap_reps: int = 2000
    bootstrap_seed: int = 0
    confidence: float = 0.95
    backend: str = "numpy"
    seed_root: int | None = None
    description: str = ""
    #: Non-empty when this is a reduced or altered copy of a published protocol; results
    #: of such runs are not ranked on the board.
    modified: tuple[str, ...] = field(default=())
    #: The name of a further protocol of the scenario (its board's folder); "" for the
    #: scenario's own protocol.
    variant: str = ""
    #: Whether a submission may observe the ego's last hold of per-step states (SPEC
    #: section 10; off in the paper's protocol).
    observe_history: bool = False
    #: The metric the board ranks by (a metric of :mod:`carp_bench.scoring.metrics`
    #: aggregated with a CI): ``"cf"``, the advised vehicle's CF (the rings), or
    #: ``"system_cf"``, the all-vehicle score of the penetration tasks (version 1 of the
    #: roads of several lanes). Written only when it is not ``"cf"``.
    score: str = "cf"

    def __post_init__(self) -> None:
        if not self.hold_steps or any(not 1 <= h <= self.scenario.horizon_steps
                                      for h in self.hold_steps):
            raise ValueError(f"hold_steps={self.hold_steps!r} is invalid; allowed: "
                             f"values in [1, {self.scenario.horizon_steps}]")
        if not self.episodes:
            raise ValueError("a protocol needs at least one episode")
        if [e.index for e in self.episodes] != list(range(len(self.episodes))):
            raise ValueError("protocol episodes must be indexed 0, 1, ..., n-1")
        positive_int(self.batch_size, "batch_size")
        check_bool(self.observe_history, "observe_history")
        if not self.step_time_budget_s > 0:
            raise ValueError(f"step_time_budget_s={self.step_time_budget_s!r} is invalid; "
                             "allowed: a number > 0")
        if (self.score not in metric_names() or metric(self.score).aggregation != "iqm_ci"
                or not metric(self.score).higher_is_better):
            raise ValueError(f"score={self.score!r} is invalid; allowed: a metric aggregated "
                             f"with a CI whose higher values are better, e.g. 'cf' or 'system_cf'")
        k = self.scenario.num_advised
        if any(len(e.more_traits) != k - 1 for e in self.episodes):
            raise ValueError(f"every episode needs the traits of the scenario's num_advised={k} "
                             f"advised vehicles (more_traits of length {k - 1})")
        if self.variant and not all(c.isalnum() or c in "-_." for c in self.variant):
            raise ValueError(f"variant={self.variant!r} is invalid; allowed: letters, digits, "
                             "'-', '_', '.' (a folder name)")

    @property
    def extra_metrics(self) -> tuple[str, ...]:
        """Metrics aggregated beyond the summary ones: the :attr:`score` when it is not one,
        and ``advised_cf`` with several advised vehicles."""
        extra = () if metric(self.score).summary else (self.score,)
        return extra + (("advised_cf",) if self.scenario.num_advised > 1 else ())

    def aggregate(self, records: Sequence[dict]) -> dict:
        """The aggregates of one hold length's records under this protocol's bootstrap
        (:func:`carp_bench.scoring.stats.aggregate`, with :attr:`extra_metrics`)."""
        from carp_bench.scoring.stats import aggregate

        return aggregate(records, reps=self.bootstrap_reps, confidence=self.confidence,
                         seed=self.bootstrap_seed, extra=self.extra_metrics)

    @property
    def board(self) -> str:
        """The board its results go to (under the leaderboard folder): the scenario id, or
        ``<scenario id>/<variant>`` for a variant."""
        return f"{self.scenario.id}/{self.variant}" if self.variant else self.scenario.id

    @property
    def full_id(self) -> str:
        return f"{self.id}@{self.version}" + ("+" + "+".join(self.modified) if self.modified else "")

    @property
    def is_published(self) -> bool:
        return not self.modified

    def to_dict(self) -> dict:
        """The protocol as data (what the JSON file holds; the scenario by id)."""
        return {"format": PROTOCOL_FORMAT, "id": self.id, "version": self.version,
                "scenario": self.scenario.id, "hold_steps": list(self.hold_steps),
                "batch_size": self.batch_size, "step_time_budget_s": self.step_time_budget_s,
                "bootstrap_reps": self.bootstrap_reps, "bootstrap_seed": self.bootstrap_seed,
                "confidence": self.confidence, "backend": self.backend,
                "seed_root": self.seed_root, "description": self.description,
                "modified": list(self.modified),
                **({"variant": self.variant} if self.variant else {}),
                **({"observe_history": True} if self.observe_history else {}),
                **({"score": self.score} if self.score != "cf" else {}),
                "episodes": [e.as_dict() for e in self.episodes]}

    @property
    def hash(self) -> str:
        """sha256 of the protocol's data and its scenario's simulation fields."""
        payload = {"protocol": self.to_dict(), "scenario": self.scenario.simulation_dict()}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()

    def subset(self, episodes: int | None = None, hold_steps: Sequence[int] | None = None,
               step_time_budget_s: float | None = None) -> "Protocol":
        """A reduced copy (first ``episodes`` episodes, some hold lengths), marked modified."""
        changes: dict = {}
        marks = list(self.modified)
        if episodes is not None and episodes != len(self.episodes):
            if not 1 <= episodes <= len(self.episodes):
                raise ValueError(f"episodes={episodes!r} is invalid; allowed: 1..{len(self.episodes)}")
            changes["episodes"] = self.episodes[:episodes]
            marks.append(f"episodes={episodes}")
        if hold_steps is not None and tuple(hold_steps) != self.hold_steps:
            bad = [h for h in hold_steps if h not in self.hold_steps]
            if bad:
                raise ValueError(f"hold_steps={bad} is invalid; allowed: {list(self.hold_steps)}")
            distinct(hold_steps, "hold_steps", "hold length")  # the aggregates average them
            changes["hold_steps"] = tuple(int(h) for h in hold_steps)
            marks.append("hold_steps=" + ",".join(str(h) for h in hold_steps))
        if step_time_budget_s is not None and step_time_budget_s != self.step_time_budget_s:
            changes["step_time_budget_s"] = float(step_time_budget_s)
            marks.append(f"step_time_budget_s={step_time_budget_s:g}")
        if not changes:
            return self
        return replace(self, modified=tuple(marks), **changes)


def stratified_episodes(seed_root: int, n: int,
                        reaction_times_s: Sequence[float] = REACTION_TIMES_S,
                        offset_order_mps: Sequence[float] = OFFSET_ORDER_MPS,
                        num_advised: int = 1) -> list[ProtocolEpisode]:
    """The episode list of the module docstring (how the published data was made).

    With ``num_advised`` ``k > 1`` the stratified sequence runs over the ``n k`` drivers:
    advised vehicle ``j`` of episode ``i`` is driver ``i k + j`` of the sequence, so every
    episode mixes drivers of many kinds and the whole list is balanced as the sequence is
    (with ``k`` coprime to 35, as 6 and 18 are, the first drivers of 35 consecutive
    episodes again hold each (reaction time, offset) pair once: the bootstrap's strata)."""
    seeds = episode_seeds(int(seed_root), int(n))
    per_episode = stratified_drivers(n, num_advised, reaction_times_s, offset_order_mps)
    return [ProtocolEpisode(index=i, seed=seeds[i], reaction_time_s=t[0].reaction_time_s,
                            offset_mps=t[0].offset_mps,
                            more_traits=tuple((d.reaction_time_s, d.offset_mps) for d in t[1:]))
            for i, t in enumerate(per_episode)]


#: Protocols built from the known files' data, by protocol id: ``(data, scenario,
#: protocol)``, reused while the id still maps to that very data dict (a file's new
#: version, or a registration, parses to another) and the scenario is equal (Protocol is
#: frozen, so one object serves every caller). A board's pages look protocols up
#: thousands of times.
_BUILT: dict[str, tuple[dict, Scenario, Protocol]] = {}


def _protocol_of(data: dict, scenario: Scenario | None = None) -> Protocol:
    """:func:`protocol_from_dict` of a known file's ``data``, built once per file version."""
    scenario = scenario or get_scenario(data["scenario"])
    cached = _BUILT.get(data["id"])
    if cached is not None and cached[0] is data and cached[1] == scenario:
        return cached[2]
    protocol = protocol_from_dict(data, scenario)
    _BUILT[data["id"]] = (data, scenario, protocol)
    return protocol


def protocol_from_dict(data: dict, scenario: Scenario | None = None) -> Protocol:
    """Inverse of :meth:`Protocol.to_dict`."""
    if data.get("format") != PROTOCOL_FORMAT:
        raise ValueError(f"protocol format {data.get('format')!r} is unknown; allowed: "
                         f"{PROTOCOL_FORMAT!r}")
    scenario = scenario or get_scenario(data["scenario"])
    return Protocol(
        id=data["id"], version=int(data["version"]), scenario=scenario,
        hold_steps=tuple(int(h) for h in data["hold_steps"]),
        episodes=tuple(ProtocolEpisode(index=int(e["index"]), seed=int(e["seed"]),
                                       reaction_time_s=float(e["reaction_time_s"]),
                                       offset_mps=float(e["offset_mps"]),
                                       more_traits=tuple((float(r), float(o)) for r, o
                                                         in e.get("more_traits", ())))
                       for e in data["episodes"]),
        batch_size=int(data["batch_size"]), step_time_budget_s=float(data["step_time_budget_s"]),
        bootstrap_reps=int(data["bootstrap_reps"]), bootstrap_seed=int(data["bootstrap_seed"]),
        confidence=float(data["confidence"]), backend=data["backend"],
        seed_root=data.get("seed_root"), description=data.get("description", ""),
        modified=tuple(data.get("modified", ())), variant=data.get("variant", ""),
        observe_history=data.get("observe_history", False),
        score=data.get("score", "cf"))


#: Protocol files given to :func:`register_protocol_file`, by protocol id.
_EXTRA_FILES: dict[str, dict] = {}


def register_protocol_file(path: str | Path, *, overwrite: bool = False) -> str:
    """Make the protocol file at ``path`` known; returns its protocol ``id``.

    The package's own ``leaderboard/protocols/*.json`` need no registration. A scenario
    whose ``protocol_id`` is this id then has this protocol (:func:`get_protocol`).
    Raises ``ValueError`` for a file that is not a protocol, or whose id is known already
    (unless ``overwrite``).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"path={str(path)!r} is not a readable protocol file: {err}") from None
    if not isinstance(data, dict) or data.get("format") != PROTOCOL_FORMAT:
        raise ValueError(f"path={str(path)!r} is not a protocol file; allowed: a JSON file "
                         f"with format {PROTOCOL_FORMAT!r}")
    pid = data["id"]
    if not overwrite and (pid in _EXTRA_FILES or pid in _builtin()):
        raise ValueError(f"protocol id {pid!r} (from {str(path)!r}) is already known")
    _EXTRA_FILES[pid] = data
    return pid


#: The package's protocol files, parsed, by (file name, size, mtime): read once per file
#: version, not on every lookup (a v1 protocol holds every advised driver's traits).
_PARSED: dict[tuple[str, int, int], dict] = {}


def _builtin() -> dict[str, dict]:
    out = {}
    for entry in resources.files("carp_bench.leaderboard").joinpath("protocols").iterdir():
        if entry.name.endswith(".json"):
            stat = Path(str(entry)).stat()
            key = (entry.name, stat.st_size, stat.st_mtime_ns)
            data = _PARSED.get(key)
            if data is None:
                data = _PARSED[key] = json.loads(entry.read_text())
            out[data["id"]] = data
    return out


def _known() -> dict[str, dict]:
    """Protocol data by protocol id: the package's files, then the registered ones."""
    return {**_builtin(), **_EXTRA_FILES}


def _protocol_data(scenario: Scenario, known: dict[str, dict]) -> dict | None:
    data = known.get(scenario.protocol_id) if scenario.protocol_id is not None else None
    if data is not None and data["scenario"] != scenario.id:
        raise ValueError(f"protocol {scenario.protocol_id!r} is for scenario "
                         f"{data['scenario']!r}, but scenario {scenario.id!r} names it")
    return data


def protocol_ids() -> list[str]:
    """Ids of the registered scenarios that have a protocol (a known protocol file with
    their ``protocol_id``), sorted."""
    known = _known()
    out = []
    for sid in scenario_ids():
        sc = get_scenario(sid)
        data = known.get(sc.protocol_id) if sc.protocol_id is not None else None
        if data is not None and data["scenario"] == sid:
            out.append(sid)
    return out


def known_protocols() -> list[str]:
    """Ids of every known protocol file (the package's and the registered ones), sorted."""
    return sorted(_known())


def scenario_protocols(scenario: str | Scenario) -> list[str]:
    """Ids of the protocols of ``scenario``: its own first, then its variants, sorted."""
    return _protocols_of(get_scenario(scenario), _known())


def _protocols_of(sc: Scenario, known: dict[str, dict]) -> list[str]:
    mine = sorted(pid for pid, d in known.items() if d["scenario"] == sc.id)
    return sorted(mine, key=lambda pid: pid != sc.protocol_id)


def get_protocol(scenario: str | Scenario, protocol_id: str | None = None) -> Protocol:
    """The protocol of ``scenario`` (an id or a :class:`Scenario`), found through the
    scenario's ``protocol_id``; ``ValueError`` if it has none. With ``protocol_id``, that
    protocol of the scenario (its own or a variant); ``ValueError`` naming the allowed
    ids if the scenario has none of that id."""
    sc = get_scenario(scenario)
    if protocol_id is not None and protocol_id != sc.protocol_id:
        data = _known().get(protocol_id)
        if data is None or data["scenario"] != sc.id:
            raise ValueError(f"protocol={protocol_id!r} is not a protocol of {sc.id!r}; "
                             f"allowed: {scenario_protocols(sc)}")
        return _protocol_of(data, sc)
    data = _protocol_data(sc, _known())
    if data is None:
        why = ("names no protocol (protocol_id=None)" if sc.protocol_id is None else
               f"names protocol {sc.protocol_id!r}, which no known protocol file holds "
               "(see register_protocol_file)")
        raise ValueError(f"scenario {sc.id!r} {why}; scenarios with a protocol: "
                         f"{protocol_ids()}")
    return _protocol_of(data)


def board_hold_steps(scenario: str | Scenario) -> list[int]:
    """The hold lengths the scenario's own board scores (its protocol's), or all the
    scenario allows where it has no protocol (yet): the hold lengths of the board's score,
    over which ``carp-bench constant-sweep`` averages."""
    sc = get_scenario(scenario)
    try:
        return list(get_protocol(sc).hold_steps)
    except ValueError:  # no protocol, or one not written yet
        return list(sc.hold_steps_allowed)


def board_of(result: dict) -> str:
    """The board of a result document: its ``board`` (written for a variant protocol's
    results), else its scenario."""
    return result.get("board", result["scenario"])


def board_protocols() -> dict[str, Protocol]:
    """Every known protocol of a registered scenario, by its board
    (:attr:`Protocol.board`)."""
    known = _known()  # (read once: a board's pages call this for every result)
    out = {}
    for sid in scenario_ids():
        sc = get_scenario(sid)
        for pid in _protocols_of(sc, known):  # (each a protocol of this very scenario)
            p = _protocol_of(known[pid], sc)
            out[p.board] = p
    return out


def board_score(board: str) -> str:
    """The metric ``board`` (a scenario id, or ``<scenario id>/<variant>``) ranks by: its
    protocol's :attr:`Protocol.score` (``"cf"`` for a board without a known protocol)."""
    protocol = board_protocols().get(board)
    return protocol.score if protocol is not None else "cf"


def write_protocol_file(scenario_id: str, version: int = 1, seed_root: int = 20260,
                        episodes: int = 100, hold_steps: Sequence[int] | None = None,
                        score: str = "cf", description: str | None = None,
                        backend: str = "numpy") -> dict:
    """The data of a published protocol file (used once to write it; kept for review).

    ``hold_steps``: the hold lengths scored (default: all the scenario allows). Its id is
    the scenario's ``protocol_id`` (``"<scenario id>/leaderboard"`` if unset, the
    convention; set the scenario's ``protocol_id`` to it so :func:`get_protocol` finds it).
    """
    sc = get_scenario(scenario_id)
    p = Protocol(id=sc.protocol_id or f"{scenario_id}/leaderboard", version=version, scenario=sc,
                 hold_steps=tuple(hold_steps or sc.hold_steps_allowed),
                 episodes=tuple(stratified_episodes(seed_root, episodes,
                                                    num_advised=sc.num_advised)),
                 seed_root=seed_root, score=score, backend=backend,
                 description=description or (
                     f"{episodes} episodes per hold length, the same at every hold "
                     "length; traits stratified: reaction time i % 5, offset i % 7 "
                     "in the order (-7.5, 7.5, -5, 5, -2.5, 2.5, 0); see "
                     "carp_bench/leaderboard/protocol.py"))
    return p.to_dict()

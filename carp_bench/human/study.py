"""Within-subject user studies: the design file, counterbalancing and a resumable runner.

A design is a TOML file (every key optional except ``policies`` and ``hold_steps``)::

    name = "carp-user-study"
    scenario = "carp/Ring-v1"            # default: carp_bench.scenarios.DEFAULT_SCENARIO
    policies = ["pcp", "rp", "perp"]     # registered policies (carp-bench list)
    hold_steps = [50, 70, 100]           # delta [steps]; conditions = policies x hold_steps
    trial_s = 300                        # advised driving per trial [s]
    warmup_s = 30                        # driving without advice before it [s]
    break_every = 3                      # a break after every 3 trials ...
    break_s = 300                        # ... of 5 minutes (the experimenter may skip it)
    counterbalance = "latin"             # "latin" (balanced Latin square) or "random"
    seed = 0                             # seeds the traffic and the "random" orders
    units = "mph"                        # speedometer units: mps, kmh, mph
    band_halfwidth_mps = 1.0             # the green band: advice +- this

    [practice]                           # one practice trial first (no questionnaire)
    policy = "osl"
    hold_steps = 50
    trial_s = 60
    warmup_s = 10

**Counterbalancing.** Conditions are ordered by a balanced Latin square (Williams 1949):
each condition appears once in each position and follows every other condition equally
often (odd numbers of conditions use the square and its mirror, 2 n orders); participant
``P<k>`` gets order ``(k - 1) mod (number of orders)``. ``"random"`` shuffles per
participant. Every trial gets its own traffic seed, drawn from (design seed, participant,
position): the traffic is then independent of both the condition and the position (a seed
tied to the position made the order-effects test measure the traffic instead).

**Files** (under ``OUT``): ``participants/<id>/plan.json`` (the schedule, fixed on the
first run), ``trial_<nn>.npz`` (the trial log), ``trial_<nn>.json`` (metrics, answers,
timings: the trial is done once this exists), and ``results.csv`` (one tidy row per trial
of every participant, rebuilt after each trial). **Resume**: a rerun skips done trials,
asks only the questionnaire of a trial whose drive finished, and restarts an interrupted
drive from its start (the partial log is kept as ``trial_<nn>.aborted-<k>.npz``).
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import time
import tomllib
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from carp_bench.human.policies import check_policy_name
from carp_bench.human.questionnaires import ALL_ITEMS, COMMENTS_KEY, score_answers
from carp_bench.human.speedometer import UNITS
from carp_bench.human.trial import TrialConfig
from carp_bench.scenarios import DEFAULT_SCENARIO, get_scenario
from carp_bench.validation import nonnegative_int

__all__ = ["PAPER_DESIGN_TOML", "StudyDesign", "PracticeTrial", "PlannedTrial", "load_design", "balanced_latin_square",
           "participant_number", "schedule", "run_study", "write_results_csv", "RESULT_COLUMNS",
           "COUNTERBALANCING"]

COUNTERBALANCING = ("latin", "random")

#: The paper's study: PCP, RP and PeRP at delta = 50, 70, 100 (9 trials of at most 5
#: minutes, breaks after every 3), a practice drive with a policy it did not evaluate; on
#: the paper's configuration, carp/Ring-v0 (a study of version 1 names carp/Ring-v1).
PAPER_DESIGN_TOML = """\
name = "carp-user-study"
scenario = "carp/Ring-v0"
policies = ["pcp", "rp", "perp"]
hold_steps = [50, 70, 100]
trial_s = 300
warmup_s = 30
break_every = 3
break_s = 300
counterbalance = "latin"
units = "mph"
band_halfwidth_mps = 1.0

[practice]
policy = "osl"
hold_steps = 50
trial_s = 60
warmup_s = 10
"""


@dataclass(frozen=True)
class PracticeTrial:
    policy: str = "osl"
    hold_steps: int = 50
    trial_s: float = 60.0
    warmup_s: float = 10.0


@dataclass(frozen=True)
class StudyDesign:
    """A study (see the module docstring for every field)."""

    policies: tuple[str, ...]
    hold_steps: tuple[int, ...]
    name: str = "carp-user-study"
    scenario: str = DEFAULT_SCENARIO
    trial_s: float = 300.0
    warmup_s: float = 30.0
    break_every: int = 3
    break_s: float = 300.0
    counterbalance: str = "latin"
    seed: int = 0
    units: str = "mph"
    band_halfwidth_mps: float = 1.0
    practice: PracticeTrial | None = field(default_factory=PracticeTrial)

    def __post_init__(self) -> None:
        for key in ("policies", "hold_steps"):
            value = getattr(self, key)
            if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
                raise ValueError(f"design.{key}={value!r} is invalid; allowed: a list, e.g. "
                                 + ('["pcp", "rp", "perp"]' if key == "policies"
                                    else "[50, 70, 100]"))
            object.__setattr__(self, key, tuple(value))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"design.name={self.name!r} is invalid; allowed: a non-empty string")
        nonnegative_int(self.seed, "design.seed")
        if not self.policies:
            raise ValueError("design.policies is empty; allowed: one or more registered policies")
        for i, p in enumerate(self.policies):
            check_policy_name(p, f"design.policies[{i}]")
        if len(set(self.policies)) != len(self.policies):
            raise ValueError(f"design.policies={list(self.policies)} repeats a policy; allowed: "
                             "distinct names")
        sc = get_scenario(self.scenario)
        if not self.hold_steps:
            raise ValueError("design.hold_steps is empty; allowed: one or more ints, e.g. "
                             f"{list(sc.hold_steps_allowed)}")
        for i, h in enumerate(self.hold_steps):
            if isinstance(h, bool) or not isinstance(h, int) or h < 1:
                raise ValueError(f"design.hold_steps[{i}]={h!r} is invalid; allowed: an int >= 1 "
                                 f"(the paper's: {list(sc.hold_steps_allowed)})")
        if self.counterbalance not in COUNTERBALANCING:
            raise ValueError(f"design.counterbalance={self.counterbalance!r} is invalid; "
                             f"allowed: {list(COUNTERBALANCING)}")
        if self.units not in UNITS:
            raise ValueError(f"design.units={self.units!r} is invalid; allowed: {list(UNITS)}")
        for name in ("trial_s", "warmup_s", "break_s", "band_halfwidth_mps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"design.{name}={v!r} is invalid; allowed: a number >= 0")
        if not self.trial_s > 0:
            raise ValueError(f"design.trial_s={self.trial_s!r} is invalid; allowed: seconds > 0")
        nonnegative_int(self.break_every, "design.break_every", note=" (0: no breaks)")
        trials = [(f"design.hold_steps[{i}]", "design", h, self.trial_s, self.warmup_s)
                  for i, h in enumerate(self.hold_steps)]
        if self.practice is not None:
            pr = self.practice
            trials.append(("design.practice.hold_steps", "design.practice", pr.hold_steps,
                           pr.trial_s, pr.warmup_s))
        for where, prefix, hold, trial_s, warmup_s in trials:
            try:  # each trial's settings, checked as the trial will check them
                TrialConfig("idm", hold, self.scenario, trial_s, warmup_s)
            except ValueError as err:
                raise ValueError(f"{where} with {prefix}.trial_s and {prefix}.warmup_s: "
                                 f"{err}") from None
        if self.practice is not None:
            check_policy_name(self.practice.policy, "design.practice.policy")
            if self.practice.policy in self.policies:
                warnings.warn(f"design.practice.policy={self.practice.policy!r} is also evaluated; "
                              "the paper practised with a policy it did not evaluate",
                              stacklevel=3)

    @property
    def conditions(self) -> list[tuple[str, int]]:
        """``(policy, hold_steps)`` of every condition, in design order."""
        return [(p, h) for p in self.policies for h in self.hold_steps]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["policies"], d["hold_steps"] = list(self.policies), list(self.hold_steps)
        return d


def load_design(path: str | Path) -> StudyDesign:
    """Read and validate a TOML design; errors name the key and the allowed values."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--design {str(path)!r} is invalid; allowed: a TOML file that exists")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"--design {str(path)!r} is not valid TOML: {err}") from None
    return design_from_dict(raw)


def design_from_dict(raw: dict) -> StudyDesign:
    allowed = {f.name for f in fields(StudyDesign)}
    unknown = set(raw) - allowed
    if unknown:
        raise ValueError(f"design has unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    for key in ("policies", "hold_steps"):
        if key not in raw:
            raise ValueError(f"design.{key} is missing; allowed: a list, e.g. "
                             + ('["pcp", "rp", "perp"]' if key == "policies" else "[50, 70, 100]"))
    raw = dict(raw)
    practice = raw.pop("practice", None)
    if practice is False:
        practice_obj = None
    elif practice is None:
        practice_obj = PracticeTrial()
    elif isinstance(practice, dict):
        p_allowed = {f.name for f in fields(PracticeTrial)}
        p_unknown = set(practice) - p_allowed
        if p_unknown:
            raise ValueError(f"design.practice has unknown keys {sorted(p_unknown)}; allowed: "
                             f"{sorted(p_allowed)}")
        practice_obj = PracticeTrial(**practice)
    else:
        raise ValueError(f"design.practice={practice!r} is invalid; allowed: a table, or false "
                         "for no practice trial")
    return StudyDesign(practice=practice_obj, **raw)


def balanced_latin_square(n: int) -> list[list[int]]:
    """Williams' balanced Latin square: ``n`` orders (``2 n`` for odd ``n``) of ``0..n-1``,
    each item once per position, each ordered pair of neighbours equally often."""
    if n < 1:
        raise ValueError(f"n={n!r} is invalid; allowed: an int >= 1")
    seq = [0]  # the first order: 0, 1, n-1, 2, n-2, ...
    a, b = 1, n - 1
    while len(seq) < n:
        seq.append(a)
        a += 1
        if len(seq) < n:
            seq.append(b)
            b -= 1
    rows = [[(s + r) % n for s in seq] for r in range(n)]
    if n % 2 == 1:
        rows += [list(reversed(row)) for row in rows]
    return rows


_PARTICIPANT = re.compile(r"^[A-Za-z_-]*(\d+)$")


def participant_number(participant: str) -> int:
    """The number of a participant id (``P07`` -> 7)."""
    m = _PARTICIPANT.match(str(participant))
    if not m or int(m.group(1)) < 1:
        raise ValueError(f"--participant {participant!r} is invalid; allowed: letters then a "
                         "number >= 1, e.g. P07")
    return int(m.group(1))


@dataclass(frozen=True)
class PlannedTrial:
    index: int  # position in the session (0 is the practice trial when there is one)
    policy: str
    hold_steps: int
    practice: bool
    seed: int
    trial_s: float
    warmup_s: float
    break_after: bool
    position: int  # 1-based position among the experimental trials (0: practice)

    @property
    def stem(self) -> str:
        return f"trial_{self.index:02d}"


def _trial_seeds(design: StudyDesign, participant: int, count: int) -> list[int]:
    """Traffic seeds of a participant's trials, by position (0: practice)."""
    ss = np.random.SeedSequence([design.seed, participant])
    return [int(s) for s in ss.generate_state(count)]


def schedule(design: StudyDesign, participant: str) -> list[PlannedTrial]:
    """The participant's trials in order: practice, then the counterbalanced conditions."""
    k = participant_number(participant)
    conditions = design.conditions
    n = len(conditions)
    if design.counterbalance == "latin":
        orders = balanced_latin_square(n)
        order = orders[(k - 1) % len(orders)]
    else:
        rng = np.random.default_rng([design.seed, k])
        order = list(rng.permutation(n))
    seeds = _trial_seeds(design, k, n + 1)
    out = []
    if design.practice is not None:
        p = design.practice
        out.append(PlannedTrial(0, p.policy, p.hold_steps, True, seeds[0], p.trial_s, p.warmup_s,
                                False, 0))
    for pos, c in enumerate(order, start=1):
        policy, hold = conditions[c]
        brk = bool(design.break_every) and pos % design.break_every == 0 and pos < n
        out.append(PlannedTrial(len(out), policy, hold, False, seeds[pos], design.trial_s,
                                design.warmup_s, brk, pos))
    return out


RESULT_COLUMNS = list(dict.fromkeys(  # (the likelihood item is its own score: one column)
    ["study", "participant", "trial", "position", "practice", "policy", "hold_steps", "seed",
     "cf", "mu", "sigma", "sigma_floored", "advice_mean_abs_change_mps", "advice_jumps",
     "system_mean_speed_mps", "late_holds", "collided", "tlx_raw", "tlx_raw_100", "sus",
     "likelihood"]
    + [i.key for i in ALL_ITEMS] + [COMMENTS_KEY, "log", "started_unix_s", "finished_unix_s"]))


def _write_json(path: Path, payload: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, path)


def read_study_json(path: Path) -> dict:
    """A JSON file of a study folder (a plan, a finished trial's record); ``ValueError``
    naming the file when it is not readable JSON: a damaged file is named, not hidden
    behind a parser's message."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path} is not readable JSON ({type(err).__name__}: "
                         f"{str(err)[:100]}); allowed: the file as the study wrote it (remove "
                         "it, and its .npz, to run that trial again)") from None


def write_results_csv(out_dir: str | Path) -> Path:
    """Rebuild ``results.csv`` from every participant's finished trials."""
    out_dir = Path(out_dir)
    rows = []
    for path in sorted(out_dir.glob("participants/*/trial_*.json")):
        rec = read_study_json(path)
        row = {c: rec.get(c, "") for c in RESULT_COLUMNS}
        row.update({k: rec["metrics"].get(k, "") for k in RESULT_COLUMNS if k in rec["metrics"]})
        row.update({k: v for k, v in rec.get("answers", {}).items() if k in RESULT_COLUMNS})
        row.update({k: v for k, v in rec.get("scores", {}).items() if k in RESULT_COLUMNS})
        rows.append(row)
    target = out_dir / "results.csv"
    tmp = target.with_name("results.csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=RESULT_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, target)
    return target


def _plan_payload(design: StudyDesign, participant: str, plan: list[PlannedTrial]) -> dict:
    return {"participant": participant, "design": design.to_dict(),
            "trials": [asdict(t) for t in plan]}


def _wait_screen(surface, lines: list[str], seconds: float | None, speedup: float,
                 interactive: bool) -> None:
    """A message screen: until Enter (interactive), or ``seconds`` (a break) have passed."""
    import pygame

    from carp_bench.human.trial import TrialAborted

    if surface is None:
        return
    font = pygame.font.Font(None, 40)
    start = time.perf_counter()
    limit = None if seconds is None else seconds / speedup
    clock = pygame.time.Clock()
    while True:
        elapsed = time.perf_counter() - start
        if limit is not None and elapsed >= limit:
            return
        if limit is None and not interactive:
            return
        for e in pygame.event.get():
            if e.type == pygame.QUIT or (e.type == pygame.KEYDOWN and e.key == pygame.K_ESCAPE):
                raise TrialAborted("the participant quit")
            if e.type == pygame.KEYDOWN and e.key in (pygame.K_RETURN, pygame.K_KP_ENTER) and interactive:
                return
        surface.fill((16, 18, 24))
        shown = list(lines)
        if limit is not None:
            left = max(0.0, (limit - elapsed) * speedup)
            shown.append(f"{int(left // 60)}:{int(left % 60):02d} left")
        for i, line in enumerate(shown):
            surface.blit(font.render(line, True, (235, 235, 235)), (60, 200 + 50 * i))
        pygame.display.flip()
        clock.tick(20)


def run_study(design: StudyDesign, participant: str, out_dir: str | Path, *, surface=None,
              device_factory=None, participant_factory=None, answers_factory=None,
              speedup: float = 1.0, interactive: bool = True, log=print) -> list[dict]:
    """Run (or resume) one participant's session; returns the records of all its trials.

    ``device_factory()`` gives the pedal device per trial; ``participant_factory(trial)``
    a scripted participant (or None for a person); ``answers_factory(trial)`` a
    :class:`~carp_bench.human.questionnaires.ScriptedAnswers` (or None: the person
    answers in the window). ``interactive``: wait for Enter between trials.
    """
    from carp_bench.human.policies import make_advisor
    from carp_bench.human.questionnaires import ask
    from carp_bench.human.trial import TrialAborted, TrialLog, run_trial
    from carp_bench.human.view import DriveView

    out_dir = Path(out_dir)
    pdir = out_dir / "participants" / participant
    pdir.mkdir(parents=True, exist_ok=True)
    plan = schedule(design, participant)
    payload = _plan_payload(design, participant, plan)
    plan_path = pdir / "plan.json"
    if plan_path.exists():
        old = read_study_json(plan_path)
        if old != json.loads(json.dumps(payload)):
            raise ValueError(f"--design differs from the one {participant} started with "
                             f"({plan_path}); allowed: the same design to resume, or a new --out")
        log(f"resuming {participant}")
    else:
        _write_json(plan_path, payload)
    records = []
    n_exp = sum(not t.practice for t in plan)
    for trial in plan:
        rec_path = pdir / f"{trial.stem}.json"
        log_path = pdir / f"{trial.stem}.npz"
        if rec_path.exists():
            records.append(read_study_json(rec_path))
            continue
        label = "practice" if trial.practice else "advice"
        config = TrialConfig(trial.policy, trial.hold_steps, design.scenario, trial.trial_s,
                             trial.warmup_s, trial.seed, speedup=speedup,
                             band_halfwidth_mps=design.band_halfwidth_mps, units=design.units,
                             label=label)
        tlog = None
        if log_path.exists():
            tlog = TrialLog.load(log_path)
            if not tlog.meta.get("complete"):
                k = len(list(pdir.glob(f"{trial.stem}.aborted-*.npz"))) + 1
                log_path.replace(pdir / f"{trial.stem}.aborted-{k}.npz")
                log(f"{trial.stem}: restarting an interrupted drive (partial log kept)")
                tlog = None
            else:
                log(f"{trial.stem}: drive done before; asking the questionnaire")
        if tlog is None:
            title = ("Practice drive" if trial.practice
                     else f"Drive {trial.position} of {n_exp}")
            _wait_screen(surface, [title, "Press Enter to start."], None, speedup, interactive)
            advisor = make_advisor(trial.policy, design.scenario, trial.hold_steps)
            view = DriveView(config.env_scenario, design.units, design.band_halfwidth_mps)
            scripted = participant_factory(trial) if participant_factory else None
            try:
                tlog = run_trial(config, advisor, device_factory(), participant=scripted,
                                 surface=surface, view=view if surface is not None else None)
            except TrialAborted as err:
                err.log.save(log_path)
                raise
            tlog.meta.update({"participant": participant, "trial": asdict(trial)})
            tlog.save(log_path)
        answers, scores = {}, {}
        if not trial.practice:
            answerer = answers_factory(trial) if answers_factory else None
            if surface is None and answerer is None:
                raise ValueError("no window to ask the questionnaire in; allowed: a window, or "
                                 "scripted answers (--input scripted)")
            answers = ask(surface, answerer=answerer, title=f"Drive {trial.position} of {n_exp}.",
                          fps=0 if math.isinf(speedup) else 30)
            scores = score_answers(answers)
        rec = {"study": design.name, "participant": participant, "trial": trial.index,
               "position": trial.position, "practice": trial.practice, "policy": trial.policy,
               "hold_steps": trial.hold_steps, "seed": trial.seed, "log": log_path.name,
               "metrics": tlog.metrics, "env_metrics": tlog.env_metrics,
               "collided": bool(tlog.env_metrics.get("collided", False)),
               "realtime": tlog.meta.get("realtime", {}), "answers": answers, "scores": scores,
               "started_unix_s": tlog.meta.get("started_unix_s"),
               "finished_unix_s": time.time()}
        _write_json(rec_path, rec)
        write_results_csv(out_dir)
        records.append(rec)
        log(f"{trial.stem} ({trial.policy}, delta={trial.hold_steps}): CF {tlog.metrics['cf']:.2f}"
            + (f", Raw TLX {scores['tlx_raw']:.1f}, SUS {scores['sus']:.1f}" if scores else ""))
        if trial.break_after:
            _wait_screen(surface, ["Break time. Please rest.",
                                   "The experimenter can press Enter to go on."],
                         design.break_s, speedup, interactive)
    write_results_csv(out_dir)
    return records

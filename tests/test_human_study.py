"""Study designs, counterbalancing, the headless runner and its resume after a kill."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest

pytest.importorskip("pygame")

from carp_bench.human.input import KeyboardInput, ScriptedParticipant
from carp_bench.human.questionnaires import ScriptedAnswers, plausible_answers
from carp_bench.human.study import (balanced_latin_square, design_from_dict, load_design,
                                    participant_number, run_study, schedule)
from carp_bench.human.trial import TrialAborted

REPO = Path(__file__).resolve().parents[1]

DESIGN = """
name = "tiny"
policies = ["osl", "rp"]
hold_steps = [50, 100]
trial_s = 12
warmup_s = 2
break_every = 2
break_s = 5
[practice]
policy = "idm"
hold_steps = 50
trial_s = 5
warmup_s = 0
"""


@pytest.fixture
def design_file(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(DESIGN)
    return path


#: The tests of the module-scoped study go to one xdist worker, so that it runs once.
SHARES_FINISHED_STUDY = pytest.mark.xdist_group("human-finished-study")


@pytest.fixture(scope="module")
def finished_study(tmp_path_factory):
    """P03's whole tiny study, run once headless: ``(design, folder, records)``. Tests
    that change the folder work on a copy (:func:`_copy_of`)."""
    root = tmp_path_factory.mktemp("finished")
    path = root / "study.toml"
    path.write_text(DESIGN)
    d = load_design(path)
    out = root / "study"
    return d, out, _run(d, out)


def _copy_of(study: Path, tmp_path: Path) -> Path:
    out = tmp_path / "study"
    shutil.copytree(study, out)
    return out


def test_the_papers_design_loads(tmp_path):
    from carp_bench.human.study import PAPER_DESIGN_TOML

    path = tmp_path / "paper.toml"
    path.write_text(PAPER_DESIGN_TOML)
    d = load_design(path)
    assert len(d.conditions) == 9 and d.trial_s == 300 and d.practice.policy == "osl"
    plan = schedule(d, "P16")
    assert len(plan) == 10 and [t.position for t in plan if t.break_after] == [3, 6]


@pytest.mark.parametrize("n", [2, 3, 4, 6, 9])
def test_balanced_latin_square(n):
    rows = balanced_latin_square(n)
    assert len(rows) == (n if n % 2 == 0 else 2 * n)
    for row in rows:
        assert sorted(row) == list(range(n))
    for col in zip(*rows):  # each condition equally often in each position
        assert len(set(Counter(col).values())) == 1
    pairs = Counter((r[i], r[i + 1]) for r in rows for i in range(n - 1))
    assert len(pairs) == n * (n - 1) and len(set(pairs.values())) == 1  # carry-over balanced


def test_schedule_practice_first_breaks_and_a_paper_sized_study(design_file):
    d = load_design(design_file)
    plan = schedule(d, "P01")
    assert plan[0].practice and plan[0].policy == "idm"
    assert sorted((t.policy, t.hold_steps) for t in plan[1:]) == sorted(d.conditions)
    assert [t.break_after for t in plan] == [False, False, True, False, False]
    paper = design_from_dict({"policies": ["pcp", "rp", "perp"], "hold_steps": [50, 70, 100]})
    orders = [tuple((t.policy, t.hold_steps) for t in schedule(paper, f"P{k:02d}")[1:])
              for k in range(1, 17)]
    assert len(set(orders)) == 16  # 16 participants, 16 different orders of the 9 conditions
    first = Counter(o[0] for o in orders)
    assert max(first.values()) - min(first.values()) <= 1
    # each trial its own traffic, fixed by the design seed, the participant and the position
    seeds = [t.seed for k in range(1, 17) for t in schedule(paper, f"P{k:02d}")]
    assert len(set(seeds)) == len(seeds)
    assert [t.seed for t in schedule(paper, "P03")] == [t.seed for t in schedule(paper, "P03")]


@pytest.mark.parametrize("change,message", [
    ({"policies": ["rp", "warp-drive"]}, r"design.policies\[1\]='warp-drive' is unknown; allowed: \["),
    ({"hold_steps": [50, 0]}, r"design.hold_steps\[1\]=0 is invalid; allowed: an int >= 1"),
    ({"counterbalance": "abba"}, r"design.counterbalance='abba' is invalid; allowed: \['latin', 'random'\]"),
    ({"colour": "red"}, r"design has unknown keys \['colour'\]; allowed: "),
    ({"practice": {"policy": "nope"}}, r"design.practice.policy='nope' is unknown"),
])
def test_bad_designs_name_the_key_and_the_allowed_values(change, message):
    raw = {"policies": ["osl", "rp"], "hold_steps": [50]}
    raw.update(change)
    with pytest.raises(ValueError, match=message):
        design_from_dict(raw)


def test_practising_with_an_evaluated_policy_warns():
    with pytest.warns(UserWarning, match="practice.policy='rp' is also evaluated"):
        design_from_dict({"policies": ["rp"], "hold_steps": [50], "practice": {"policy": "rp"}})


def test_bad_design_file_and_participant(tmp_path):
    with pytest.raises(ValueError, match=r"--design '.*missing.toml' is invalid; allowed: a TOML file"):
        load_design(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("policies = [")
    with pytest.raises(ValueError, match="is not valid TOML"):
        load_design(tmp_path / "bad.toml")
    assert participant_number("P07") == 7
    with pytest.raises(ValueError, match=r"--participant 'alice' is invalid; allowed: .*e.g. P07"):
        participant_number("alice")


def _run(design, out, participant="P03", participant_factory=None):
    from carp_bench.human.view import open_window

    return run_study(design, participant, out, surface=open_window(headless=True),
                     device_factory=KeyboardInput,
                     participant_factory=participant_factory or (lambda t: ScriptedParticipant(seed=t.index)),
                     answers_factory=lambda t: ScriptedAnswers(plausible_answers(t.index)),
                     speedup=float("inf"), interactive=False, log=lambda *_: None)


def _rows(out):
    with (out / "results.csv").open() as f:
        return list(csv.DictReader(f))


@SHARES_FINISHED_STUDY
def test_study_runs_headless_and_writes_one_tidy_csv(finished_study):
    d, out, records = finished_study
    assert len(records) == 5
    rows = _rows(out)
    assert [r["trial"] for r in rows] == ["0", "1", "2", "3", "4"]
    exp = [r for r in rows if r["practice"] == "False"]
    assert sorted((r["policy"], r["hold_steps"]) for r in exp) == sorted(
        (p, str(h)) for p, h in d.conditions)
    for r in exp:
        assert float(r["cf"]) > 0 and r["tlx_raw"] and r["sus"] and r["likelihood"]
        assert float(r["sus"]) == float(r["sus"]) and 0 <= float(r["tlx_raw"]) <= 20
    assert rows[0]["tlx_raw"] == ""  # no questionnaire after the practice drive


def test_quit_mid_trial_keeps_the_partial_log_and_resume_restarts_it(design_file, tmp_path):
    d = load_design(design_file)
    out = tmp_path / "study"
    pdir = out / "participants" / "P03"

    class Quitter(ScriptedParticipant):
        def act(self, seen):
            import pygame

            if seen.time_s >= 3.0:
                return [(pygame.KEYDOWN, pygame.K_ESCAPE)]
            return super().act(seen)

    with pytest.raises(TrialAborted):
        _run(d, out, participant_factory=lambda t: Quitter() if t.index == 2 else ScriptedParticipant())
    assert (pdir / "trial_01.json").exists() and not (pdir / "trial_02.json").exists()
    first = (pdir / "trial_01.json").read_bytes()
    _run(d, out)
    assert (pdir / "trial_02.aborted-1.npz").exists()
    assert (pdir / "trial_01.json").read_bytes() == first  # done trials are not rerun
    assert len(_rows(out)) == 5


@SHARES_FINISHED_STUDY
def test_resume_asks_only_the_questionnaire_when_the_drive_was_done(finished_study, tmp_path):
    d, study, _ = finished_study
    out = _copy_of(study, tmp_path)
    pdir = out / "participants" / "P03"
    drive = (pdir / "trial_03.npz").stat().st_mtime_ns
    (pdir / "trial_03.json").unlink()
    _run(d, out)
    assert (pdir / "trial_03.npz").stat().st_mtime_ns == drive
    assert json.loads((pdir / "trial_03.json").read_text())["scores"]["sus"] >= 0


@SHARES_FINISHED_STUDY
def test_a_changed_design_is_refused_on_resume(finished_study, tmp_path):
    out = _copy_of(finished_study[1], tmp_path)
    changed = design_from_dict({"policies": ["osl", "rp"], "hold_steps": [50, 100], "trial_s": 99,
                                "practice": {"policy": "idm"}})
    with pytest.raises(ValueError, match="--design differs from the one P03 started with"):
        _run(changed, out)


@pytest.mark.slow  # a study process killed and resumed (whole suite, CI)
def test_the_runner_resumes_after_a_kill(design_file, tmp_path):
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "carp_bench", "study", "run", "--participant",
           "P04", "--design", str(design_file), "--out", str(out), "--headless", "--speedup", "inf"]
    env = dict(os.environ, PYTHONPATH=str(REPO), SDL_VIDEODRIVER="dummy")
    pdir = out / "participants" / "P04"
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not (pdir / "trial_02.json").exists():
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.time() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = sorted(p.name for p in pdir.glob("trial_*.json"))
    assert "trial_04.json" not in done_before  # it was killed before the end
    kept = {name: (pdir / name).read_bytes() for name in done_before}
    rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert "resuming P04" in rerun.stdout
    for name, data in kept.items():
        assert (pdir / name).read_bytes() == data
    assert sorted(p.name for p in pdir.glob("trial_*.json")) == [f"trial_{i:02d}.json" for i in range(5)]
    assert len(_rows(out)) == 5


def test_a_design_whose_trials_cannot_run_is_refused_at_load(tmp_path):
    """Before: a hold longer than a trial was refused only when that trial started (its
    plan written, so a fixed design could not resume), by a message naming neither
    trial_s nor warmup_s; a string of policies read as one policy per letter."""
    base = {"policies": ["osl", "idm"], "hold_steps": [50], "practice": False}
    cases = (({"trial_s": 2, "warmup_s": 0},
              r"design\.hold_steps\[0\] with design\.trial_s and design\.warmup_s: "
              r"hold_steps=50 does not fit the trial: warmup_s=0 and trial_s=2 make 20 steps"),
             ({"practice": {"hold_steps": 0}}, r"design\.practice\.hold_steps with "),
             ({"practice": {"trial_s": -2}}, r"design\.practice\.hold_steps with .*trial_s=-2"),
             ({"policies": "osl"}, r"design\.policies='osl' is invalid; allowed: a list"),
             ({"hold_steps": 50}, r"design\.hold_steps=50 is invalid; allowed: a list"),
             ({"seed": -1}, r"design\.seed=-1 is invalid; allowed: an int >= 0"),
             ({"name": 5}, r"design\.name=5 is invalid"))
    for change, match in cases:
        with pytest.raises(ValueError, match=match):
            design_from_dict({**base, **change})
    assert design_from_dict({**base, "trial_s": 5, "warmup_s": 0}).trial_s == 5


def test_a_damaged_trial_file_is_named(tmp_path):
    from carp_bench.human.study import RESULT_COLUMNS, read_study_json
    from carp_bench.human.trial import TrialLog

    log = tmp_path / "trial_01.npz"
    log.write_text("not an archive")
    with pytest.raises(ValueError, match=rf"{log} is not a readable trial log \(not a \.npz "
                                         r"archive\); allowed: a \.npz that carp-bench drive"):
        TrialLog.load(log)
    record = tmp_path / "trial_01.json"
    record.write_text('{"cf": \x01}')
    with pytest.raises(ValueError, match=rf"{record} is not readable JSON .*remove it, and its "
                                         r"\.npz, to run that trial again"):
        read_study_json(record)
    assert len(RESULT_COLUMNS) == len(set(RESULT_COLUMNS))  # one likelihood column

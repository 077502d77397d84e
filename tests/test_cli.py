"""The carp-bench command: evaluate, osl-sweep, list."""

import gc
import json
import os
import sys
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import carp_bench
from carp_bench.cli import main
from carp_bench.evaluation import episode_seeds, evaluate
from carp_bench.policies import ConstantAdvice


def test_evaluate_writes_per_episode_records(tmp_path, capsys, short_ring):
    out = tmp_path / "osl.json"
    short = short_ring(horizon=700)  # the records are the point, not Ring-v0's episodes
    assert main(["evaluate", "osl", "--hold-steps", "70", "--episodes", "3", "--seed", "2",
                 "--scenario", short.id, "--json", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "CF" in printed and "osl" in printed
    data = json.loads(out.read_text())
    assert len(data["episodes"]) == 3
    seeds = episode_seeds(2, 3)
    for rec, seed in zip(data["episodes"], seeds):
        assert rec["seed"] == seed and rec["hold_steps"] == 70
        assert {"reaction_time_s", "offset_mps"} <= set(rec["traits"])
        assert {"cf", "mu", "sigma"} <= set(rec)
    cfs = [r["cf"] for r in data["episodes"]]
    assert data["runs"][0]["summary"]["cf"]["mean"] == pytest.approx(np.mean(cfs))
    # the table's CF is the JSON's, to two decimals
    assert f"{np.mean(cfs):.2f} ± {np.std(cfs):.2f}" in printed


def test_evaluate_json_has_one_shape_whatever_the_number_of_hold_lengths(tmp_path, short_ring):
    short = short_ring(horizon=700)  # the JSON's shape is the point, not Ring-v0's episodes
    shapes = {}
    for holds in (["70"], ["50", "100"]):
        out = tmp_path / f"h{len(holds)}.json"
        assert main(["evaluate", "osl", "--hold-steps", *holds, "--episodes", "2", "--seed", "1",
                     "--scenario", short.id,
                     "--json", str(out), "--no-progress"]) == 0
        data = json.loads(out.read_text())
        shapes[len(holds)] = data
        assert set(data) == {"format", "scenario", "scenarios", "backend", "seed", "runs",
                             "episodes"}
        assert data["format"] == "carp-bench-evaluate/1"
        assert all(r["policy"]["name"] == "osl" for r in data["runs"])
        assert [r["hold_steps"] for r in data["runs"]] == [int(h) for h in holds]
        assert all(set(r) == {"scenario", "hold_steps", "policy", "summary", "episodes"}
                   for r in data["runs"])
        assert [e["hold_steps"] for e in data["episodes"]] == [int(h) for h in holds for _ in "ab"]
    assert shapes[1]["runs"][0]["summary"].keys() == shapes[2]["runs"][1]["summary"].keys()


def test_evaluate_scores_several_scenarios_one_table_each(tmp_path, capsys, short_ring):
    a, b = short_ring(horizon=300), short_ring(horizon=400)
    out = tmp_path / "two.json"
    assert main(["evaluate", "idm", "--hold-steps", "50", "--episodes", "2", "--scenario",
                 b.id, a.id, "--json", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert printed.index(b.id) < printed.index(a.id)  # in the order given
    data = json.loads(out.read_text())
    assert data["scenarios"] == [b.id, a.id] and data["scenario"] == b.id
    assert [r["scenario"] for r in data["runs"]] == [b.id, a.id]
    # each scenario's episodes are its own (their horizons differ)
    assert len({e["cf"] for e in data["episodes"]}) == 4


def _evaluate_json(tmp_path, *args) -> dict:
    out = tmp_path / f"run{len(list(tmp_path.iterdir()))}.json"
    assert main(["evaluate", *args, "--hold-steps", "50", "--episodes", "3", "--seed", "4",
                 "--json", str(out), "--no-progress"]) == 0
    return json.loads(out.read_text())


def test_evaluate_idm_and_fixed_offset(tmp_path, capsys, short_ring):
    """``--offset`` reaches every episode's driver (its recorded traits) and moves the ego as
    an offset should: under constant advice at the OSL, drivers 5 m/s below the advice are
    slower, by about 5 m/s; with no advice (idm) the offset has nothing to add to. On
    Ring-v0's ring with a 30 s warm-up and 100 s scored (a third of the steps): the
    drivers' response is the point, not the full episode's waves."""
    ring = ["--scenario", short_ring(warmup=300, horizon=1000).id]
    data = {off: _evaluate_json(tmp_path, "osl", "--offset", off, *ring) for off in ("-5", "0", "5")}
    osl = data["0"]["runs"][0]["policy"]["speed_mps"]
    runs = {off: d["episodes"] for off, d in data.items()}
    for off, episodes in runs.items():
        assert [e["traits"]["offset_mps"] for e in episodes] == [float(off)] * 3
    # the other traits are still sampled from the seed, the same for every offset
    reactions = [e["traits"]["reaction_time_s"] for e in runs["0"]]
    assert len(set(reactions)) > 1
    assert all([e["traits"]["reaction_time_s"] for e in r] == reactions for r in runs.values())
    mu = {off: np.array([e["mu"] for e in episodes]) for off, episodes in runs.items()}
    assert (mu["-5"] < mu["0"] - 3.0).all(), mu
    np.testing.assert_allclose(mu["-5"], osl - 5.0, atol=1.0)  # it follows advice - 5 m/s
    assert not np.allclose(mu["5"], mu["0"])
    # idm gives no advice: the fixed offset is recorded but changes nothing
    idm = {off: _evaluate_json(tmp_path, "idm", "--offset", off, *ring)["episodes"]
           for off in ("-5", "5")}
    assert [e["traits"]["offset_mps"] for e in idm["-5"]] == [-5.0] * 3
    assert [e["cf"] for e in idm["-5"]] == [e["cf"] for e in idm["5"]]
    assert "idm" in capsys.readouterr().out


def test_evaluation_is_reproducible_and_batch_independent(short_ring):
    policy, short = ConstantAdvice(8.0), short_ring(horizon=500)
    a = evaluate(policy, short, 100, episodes=4, seed=1, progress=False)
    b = evaluate(policy, short, 100, episodes=4, seed=1, progress=False, batch_size=3)
    assert len({e["cf"] for e in a.episodes}) == 4  # four different episodes
    assert [e["cf"] for e in a.episodes] == [e["cf"] for e in b.episodes]


def test_osl_sweep_prints_the_curve(capsys, short_ring):
    assert main(["osl-sweep", "--episodes", "2", "--speeds", "6,7.5,10", "--no-progress",
                 "--scenario", short_ring().id]) == 0
    out = capsys.readouterr().out
    assert "best constant advice:" in out and "<- best" in out
    assert out.count("\n6.00 ") + out.count("\n7.50 ") + out.count("\n10.00") == 3


def test_cli_errors_are_clear(capsys):
    assert main(["evaluate", "nonexistent", "--no-progress"]) == 2
    assert "policy 'nonexistent' is unknown; allowed: [" in capsys.readouterr().err
    assert main(["evaluate", "osl", "--scenario", "carp/Ring22-v0", "--no-progress"]) == 2
    assert "no OSL speed is known" in capsys.readouterr().err
    # the shared arguments are validated by the parser, naming the allowed values
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "osl", "--hold-steps", "0", "--no-progress"])
    assert exit_.value.code == 2
    assert "--hold-steps: '0' is invalid; allowed: an int >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["evaluate", "osl", "--scenario", "carp/Nope-v0"])
    assert "scenario='carp/Nope-v0' is unknown; registered scenarios:" in capsys.readouterr().err
    assert main(["evaluate", "osl", "--hold-steps", "5000", "--no-progress"]) == 2
    assert "--hold-steps 5000 is invalid; allowed: an int in [1, 3000]" in capsys.readouterr().err


SCRIPT = shutil.which("carp-bench", path=os.path.dirname(sys.executable)) or shutil.which("carp-bench")


@pytest.mark.slow  # a fresh interpreter (whole suite, CI)
@pytest.mark.skipif(SCRIPT is None, reason="console script not installed (pip install .)")
def test_console_script():
    out = subprocess.run([SCRIPT, "list"], capture_output=True, text=True, check=True)
    assert "carp/Ring-v0" in out.stdout and "osl" in out.stdout


@pytest.mark.slow  # a fresh interpreter (whole suite, CI)
def test_console_main_exits_with_mains_status_and_the_survivors_frozen():
    """``console_main`` (the script's and ``python -m carp_bench``'s entry) exits with
    ``main``'s status, the garbage collected and what is alive frozen for the shutdown."""
    probe = ("import atexit, gc, sys\n"
             "from carp_bench.cli import console_main\n"
             "atexit.register(lambda: print('frozen:', gc.get_freeze_count() > 0))\n"
             "console_main(sys.argv[1:])\n")
    for argv, status in ((["list"], 0), (["evaluate", "osl", "--hold-steps", "5000"], 2)):
        done = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == status, done.stderr[-2000:]
        assert done.stdout.rstrip().endswith("frozen: True"), done.stdout[-500:]
    frozen = gc.get_freeze_count()
    assert main(["list"]) == 0 and gc.get_freeze_count() == frozen  # main freezes nothing


def test_every_command_has_a_help_line_and_an_example(capsys):
    import argparse

    from carp_bench.cli import build_parser, commands

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    listed = {c.dest: c.help for c in sub._choices_actions}
    assert sorted(listed) == sorted(c.name for c in commands())
    for cmd in commands():
        assert listed[cmd.name], cmd.name
        with pytest.raises(SystemExit):
            main([cmd.name, "--help"])
        text = capsys.readouterr().out
        assert "example:" in text and f"carp-bench {cmd.name}" in text.split("example:")[-1], cmd.name


@pytest.mark.needs("train")
def test_train_dti_with_too_little_data_says_so(tmp_path, capsys):
    """One episode per trait value cannot give a held-out accuracy (it reported 0.000):
    refused before any simulation, naming the argument and what is allowed."""
    status = main(["train", "dti", "--trait", "offset", "--episodes-per-value", "1",
                   "--epochs", "1", "--run-dir", str(tmp_path), "--no-progress"])
    captured = capsys.readouterr()
    assert status == 2 and "accuracy" not in captured.out
    assert ("--episodes-per-value 1 is too little data for dti-offset: "
            "each of its 7 trait values needs episodes") in captured.err
    assert "allowed: an int >= 2" in captured.err
    assert not any(tmp_path.iterdir())  # nothing trained, nothing written


def test_dti_split_that_leaves_a_trait_value_untrained_is_refused():
    from carp_bench.training.configs import DTIConfig
    from carp_bench.training.dti import NotEnoughData, _check_split

    cfg = DTIConfig(trait="reaction", episodes_per_value=2)
    data = {"labels": np.array([1.0, 1.0, 2.0, 2.0]), "episodes": np.arange(4)}
    _check_split(cfg, data, np.array([True, False, True, False]))  # both values trained
    with pytest.raises(NotEnoughData, match=r"took every episode of trait value\(s\) \[2.0\]"):
        _check_split(cfg, data, np.array([False, False, True, True]))


def _all_parsers():
    """``(name, parser)`` of every ``carp-bench`` command and sub-command."""
    import argparse

    from carp_bench.cli import build_parser

    todo, out = [("carp-bench", build_parser())], []
    while todo:
        name, parser = todo.pop()
        out.append((name, parser))
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo += [(f"{name} {n}", p) for n, p in action.choices.items()]
    return out


def test_every_commands_help_shows_its_options_defaults():
    from carp_bench.cli.common import default_text

    parsers = _all_parsers()
    assert len(parsers) >= 17  # the top level, 14 commands, study run / analyze
    shown = 0
    for name, parser in parsers:
        text = " ".join(parser.format_help().split())
        for action in parser._actions:
            default = default_text(action)
            if default is None:
                continue
            help_line = " ".join((action.help or "").split())
            assert f"{help_line} (default: {default})" in text, (name, action.dest, default)
            shown += 1
    assert shown > 50  # most options have a default to show


def test_help_names_commands_that_exist(tmp_path, capsys):
    """``train --help`` says how to score a trained folder: that command scores one."""
    import re

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--trained" not in text
    command = re.search(r"score it with `carp-bench (evaluate OUT --hold-steps δ)`", text).group(1)
    out = tmp_path / "OUT"
    shutil.copytree(Path(carp_bench.__file__).parent / "_baselines" / "pcp" / "d50", out / "d50")
    argv = command.replace("OUT", str(out)).replace("δ", "50").split()
    assert main(argv + ["--episodes", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert re.search(rf"{re.escape(str(out))} +50 +2 ", printed), printed

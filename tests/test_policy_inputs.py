"""Bad options of the built-in policies and of the sweeps are refused, naming what is
allowed, before an episode runs (found by trying to break the CLI)."""

from __future__ import annotations

import json

import pytest

from carp_bench.baselines import load_builtin_policies
from carp_bench.cli import main
from carp_bench.evaluation import constant_sweep, osl_sweep
from carp_bench.policies import make_policy, policy_options

load_builtin_policies()


def test_an_option_a_policy_does_not_take_is_refused_not_dropped():
    """Before: every factory took ``**_``, so a misspelt option (a manifest's
    ``"sped_mps"``) scored the policy at its default, silently."""
    assert make_policy("osl", "carp/Ring-v1", 50, speed_mps=9.0).speed_mps == 9.0
    with pytest.raises(ValueError, match=r"options \['sped_mps'\] are invalid for policy 'osl'; "
                                         r"allowed: \['speed_mps'\]"):
        make_policy("osl", "carp/Ring-v1", 50, sped_mps=9.0)
    with pytest.raises(ValueError, match=r"invalid for policy 'idm'; allowed: none"):
        make_policy("idm", "carp/Ring-v1", 50, speed_mps=9.0)
    assert policy_options("rp") == ("path", "weights_of")
    assert "speed_mps" in policy_options("oracle-offset")


@pytest.mark.parametrize("speed", [35.5, 1000.0, -3.0, float("nan")])
def test_a_constant_speed_outside_the_advice_range_is_refused(speed):
    """Before: ``--speed 1000`` scored 35 m/s (clipped) and recorded 1000."""
    with pytest.raises(ValueError, match=r"speed_mps=.* is invalid; allowed: a speed in \[0, 35\] "
                                         r"m/s \(carp/Ring-v1's advice range\)"):
        make_policy("osl", "carp/Ring-v1", 50, speed_mps=speed)
    assert make_policy("best-constant", "carp/Ring-v1", 50, speed_mps=35.0).speed_mps == 35.0


def test_evaluate_refuses_speed_for_a_policy_that_takes_none(capsys):
    assert main(["evaluate", "idm", "--speed", "8", "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--speed is invalid for policy 'idm', which does not take it; allowed: --speed " \
           "with one of ['adaptive-offset', 'best-constant', 'followerstopper'" in err


def test_sweeps_refuse_speeds_outside_the_advice_range_before_they_run():
    for sweep in (lambda s: osl_sweep("carp/Ring-v1", 50, s, episodes=1, progress=False),
                  lambda s: constant_sweep("carp/Ring-v1", s, [50], episodes=2, progress=False)):
        with pytest.raises(ValueError, match=r"speeds_mps has \[40\] outside carp/Ring-v1's "
                                             r"advice range; allowed: speeds in \[0, 35\] m/s"):
            sweep([20.0, 40.0])
        with pytest.raises(ValueError, match="speeds_mps is empty"):
            sweep([])


@pytest.mark.parametrize("args,message", [
    (["osl-sweep", "--speeds", "9:6:0.5"], "--speeds '9:6:0.5' is invalid; allowed: START:STOP:STEP"),
    (["osl-sweep", "--plot", "curve.txt"], "--plot 'curve.txt' is invalid; allowed: a .png"),
])
def test_sweep_arguments_are_checked_before_the_sweep(args, message, capsys, monkeypatch):
    import carp_bench.evaluation as evaluation

    monkeypatch.setattr(evaluation, "_sweep_runs", lambda *a, **k: pytest.fail("the sweep ran"))
    try:
        rc = main([*args, "--no-progress"])
    except SystemExit as stop:  # (argparse's own exit, for an argument's type)
        rc = stop.code
    assert rc == 2
    assert message in capsys.readouterr().err


def test_evaluate_scores_a_transfer_with_weights_of_and_says_whose_weights(tmp_path, capsys):
    """``--weights-of`` is the command line's ``weights_of=``: the weights shipped for one
    road scored on another, recorded as such (``trained_on``); a policy that takes no
    weights refuses it, and a road without its own weights says how to ask for them."""
    out = tmp_path / "t.json"
    assert main(["evaluate", "rp", "--scenario", "carp/Ring-v0", "--weights-of", "carp/Ring-v1",
                 "--episodes", "1", "--no-progress", "--json", str(out)]) == 0
    policy = json.loads(out.read_text())["runs"][0]["policy"]
    assert policy["name"] == "rp" and policy["trained_on"] == "carp/Ring-v1"
    assert main(["evaluate", "osl", "--weights-of", "carp/Ring-v1", "--episodes", "1"]) == 2
    assert ("--weights-of is invalid for policy 'osl', which does not take it; allowed: "
            "--weights-of with one of ['pcp', 'pcp-osl', 'perp', 'rp'") in capsys.readouterr().err
    assert main(["evaluate", "rp", "--scenario", "carp/Merge-v0", "--episodes", "1"]) == 2
    assert "on the command line: a trained folder as the policy, or --weights-of" \
        in capsys.readouterr().err


def test_a_task_table_heads_the_ego_metrics_as_the_first_advised_vehicles():
    """On a road of several advised vehicles a record's ``cf``, ``mu`` … are its first
    advised vehicle's: a plain "CF" column beside "advised CF" read as the task's score."""
    from carp_bench.cli.common import summary_columns

    task = dict(summary_columns(task=True))
    assert task["cf"] == "CF (1st advised)" and task["mu"].endswith("(1st advised)")
    assert "1st" not in task["system_cf"] + task["advised_cf"] + task["collided"]
    assert "1st" not in task["system_mean_speed_mps"]
    assert dict(summary_columns(task=False))["cf"] == "CF"

"""A residual's constant base (``--base-speed``): a one-level PCP that advises one speed."""

import re

import numpy as np
import pytest

from carp_bench.baselines import (PCPAdvisor, ResidualObserver, constant_pcp, pcp_speeds,
                                  write_constant_base)
from carp_bench.mlp import load_mlp
from carp_bench.scenarios import get_scenario

SCENARIO = "carp/RingTwoLane-v1"


def test_the_constant_base_advises_its_speed_at_every_state(tmp_path):
    sc = get_scenario(SCENARIO)
    v_star = sc.osl_speed_mps
    folder = write_constant_base(v_star, sc, tmp_path)
    net = load_mlp(folder / "policy.safetensors")
    rng = np.random.default_rng(0)
    obs = rng.uniform(0.0, 1.0, size=(50, 3))
    advice = PCPAdvisor(net, sc).advise(obs)
    assert np.array_equal(advice, np.full(50, v_star))
    # a residual over it: observation (PC state, v*/v_max); the base's advice is v*
    observer = ResidualObserver(net, sc, "ta-rp")
    assert np.array_equal(observer.base_advice(obs), np.full(50, v_star))
    assert pcp_speeds(net, sc).tolist() == [v_star]


@pytest.mark.parametrize("speed", [-1.0, 1e3, float("nan")])
def test_a_constant_base_outside_the_advice_range_is_refused(speed):
    with pytest.raises(ValueError, match="speed_mps=.*allowed: a speed in"):
        constant_pcp(speed, SCENARIO)


@pytest.mark.needs("train")
def test_train_refuses_base_speed_beside_base(tmp_path, capsys):
    """Refused by ``train`` itself, before any work; the command prints its error and
    exits with status 2, as for every other bad argument."""
    from carp_bench.cli import main
    from carp_bench.experiments.train import train

    allowed = "allowed: a base speed for rp, ta-rp and perp, without a base folder"
    for what, base, why in (("ta-rp", str(tmp_path), "ta-rp with a base folder"),
                            ("pcp", None, "pcp")):
        with pytest.raises(ValueError, match=re.escape(f"base_speed=7.0 is invalid for {why}; "
                                                       f"{allowed}")):
            train(what, [50], [0], base=base, base_speed=7.0, run_dir=tmp_path / "py",
                  scenario=SCENARIO, progress=False)
    assert main(["train", "ta-rp", "--base-speed", "7", "--base", str(tmp_path),
                 "--run-dir", str(tmp_path), "--scenario", SCENARIO]) == 2
    assert (f"carp-bench: error: --base-speed 7.0 is invalid for ta-rp with a base folder; "
            f"{allowed}") in capsys.readouterr().err
    assert not (tmp_path / "py").exists() and not (tmp_path / "bases").exists()


@pytest.mark.needs("train")
def test_train_refuses_a_base_speed_outside_any_roads_advice_range(tmp_path):
    """With several roads, ``base_speed`` is one base for all of them: a speed that one
    road's ``max_advice_mps`` does not allow is refused, naming that road, before a run
    starts (not trained there with its advice clipped)."""
    import dataclasses

    from carp_bench.experiments.train import train

    slow = dataclasses.replace(get_scenario("carp/Ring-v1"), id="test/SlowRing-v1",
                               max_advice_mps=8.0, best_constant_mps=None, osl_speed_mps=None)
    with pytest.raises(ValueError, match=r"speed_mps=10\.0 is invalid; allowed: a speed in "
                                         r"\[0, 8\.0\] m/s \(test/SlowRing-v1's max_advice_mps\)"):
        train("ta-rp", [50], [0], scenario=["carp/Ring-v1", slow], base_speed=10.0,
              run_dir=tmp_path, updates=1, num_envs=2, progress=False)
    assert not any(tmp_path.iterdir())  # nothing written, nothing trained


def test_a_shared_advisors_folder_loads_as_the_shared_advisor():
    """``load_trained`` (a ``trained`` submission's loader) of a folder the shared trainer
    wrote gives the shared advisor, which sees its own advice in force, not a plain PCP."""
    from carp_bench.baselines import (SHARED_ADVISOR_NAME, SharedAdvisor, baseline_dir,
                                      load_builtin_policies, load_trained)
    from carp_bench.policies import make_policy

    load_builtin_policies()
    folder = baseline_dir(SHARED_ADVISOR_NAME, 50)
    loaded = load_trained(folder, 50, "carp/Ring-v0")
    assert isinstance(loaded, SharedAdvisor)
    shipped = make_policy("shared", "carp/Ring-v0", 50)
    rng = np.random.default_rng(1)
    for _ in range(5):  # the advice depends on the advice before it: a sequence
        obs = rng.uniform(0.0, 1.0, size=(8, 3)).astype(np.float32)
        assert np.array_equal(loaded.advise(obs), shipped.advise(obs))


@pytest.mark.needs("train")
def test_a_residual_trains_at_its_own_penetration_and_refuses_a_bad_one(tmp_path):
    """``train_num_advised``: the training rings advise K vehicles (K entries each), not
    the scenario's; a bad K names the field."""
    from carp_bench.training.configs import ResidualConfig
    from carp_bench.training.rl import make_env

    base = write_constant_base(7.0, SCENARIO, tmp_path)
    cfg = ResidualConfig(variant="ta-rp", scenario=SCENARIO, num_envs=2, base_path=str(base),
                         reward="system", train_num_advised=3)
    env = make_env(cfg)
    try:
        assert env.num_envs == 2 * 3 and env.num_advised == 3
        assert get_scenario(SCENARIO).num_advised == 18  # the board's stays
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"train_num_advised=0 is invalid; allowed: None or an int >= 1"):
        ResidualConfig(variant="ta-rp", scenario=SCENARIO, train_num_advised=0)
    with pytest.raises(ValueError, match=r"train_num_advised=True is invalid"):
        ResidualConfig(variant="ta-rp", scenario=SCENARIO, train_num_advised=True)
    cfg = ResidualConfig(variant="ta-rp", scenario=SCENARIO, train_num_advised=np.int64(3))
    assert cfg.train_num_advised == 3 and type(cfg.train_num_advised) is int  # JSON-able

"""Penetration-rate experiments: many advised vehicles, the SuperSuit pipeline, sweeps."""

import numpy as np
import pytest

import carp_bench
from carp_bench.behaviour.driver import DriverTraits
from carp_bench.envs.core import RingCore
from carp_bench.envs.placement import resolve_num_advised
from hand_run import play
from carp_bench.policies import ConstantAdvice, NoAdvice


@pytest.mark.parametrize("rate, k", [(0.025, 1), (0.05, 2), (0.1, 4), (0.25, 10), (0.5, 20), (1.0, 40)])
def test_agents_and_spaces_for_penetration_rates(rate, k):
    assert resolve_num_advised(None, rate, 40) == k
    par = carp_bench.parallel_env(penetration=rate)
    assert par.possible_agents == [f"advisor_{j}" for j in range(k)] + [f"driver_{j}" for j in range(k)]
    adv = carp_bench.advisors_parallel_env(penetration=rate)
    assert adv.possible_agents == [f"advisor_{j}" for j in range(k)]
    first = adv.possible_agents[0]
    assert all(adv.observation_space(a) == adv.observation_space(first) for a in adv.possible_agents)
    assert all(adv.action_space(a) == adv.action_space(first) for a in adv.possible_agents)
    obs, infos = adv.reset(seed=0)
    assert set(obs) == set(adv.possible_agents) and obs["advisor_0"].shape == (3,)
    assert len({info["vehicle_index"] for info in infos.values()}) == k


def test_placements_as_documented():
    even = RingCore(num_advised=4, placement="even")
    even.reset([0], [0])
    assert even.ego_idx[0].tolist() == [0, 10, 20, 30]
    platoon = RingCore(num_advised=3, placement="platoon")
    platoon.reset([0], [0])
    assert platoon.ego_idx[0].tolist() == [0, 1, 2]
    rnd = RingCore(num_advised=5, placement="random", batch_size=3)
    rnd.reset([0, 1, 2], [7, 7, 8])
    a, b, c = (rnd.ego_idx[i].tolist() for i in range(3))
    assert a == b != c  # drawn per episode from its seed
    assert len(set(a)) == 5 and a == sorted(a)


def test_advisors_env_matches_the_core_hold_for_hold(short_ring):
    ring = short_ring(horizon=700)  # 10 holds of 70
    env = carp_bench.advisors_parallel_env(ring, num_advised=2, hold_steps=70, reward="rp")
    obs, _ = env.reset(seed=3)
    core = RingCore(ring, num_advised=2, hold_steps=70, reward="rp")
    core.reset([0], [3])
    rng = np.random.default_rng(0)
    while env.agents:
        a = rng.integers(0, 36, 2)
        _, rewards, _, trunc, infos = env.step({"advisor_0": a[0], "advisor_1": a[1]})
        means = core.run_hold(a[None, :].astype(float))
        assert rewards["advisor_1"] == means["reward"][0, 1]
    assert all(trunc.values()) and infos["advisor_0"]["metrics"]["steps"] == 700


# ---------------------------------------------------------------- SuperSuit pitfalls
def _vec(**kw):
    from carp_bench.envs.supersuit_compat import shared_advisor_vec_env

    return shared_advisor_vec_env(**{"num_copies": 2, "seed": 5, "penetration": 0.05,
                                     "hold_steps": 100, **kw})


def _rollout(env, steps):
    obs = [env.reset()]
    for _ in range(steps):
        o, *_ = env.step(np.full(env.num_envs, 8))
        obs.append(o)
    return np.array(obs)


@pytest.mark.needs("train")
def test_supersuit_copies_get_distinct_seeds_and_runs_reproduce(short_ring):
    # Ring-v0's ring with a 100-step warm-up: the seeding is the point, not the warm-up
    ring = short_ring(horizon=500)
    a = _rollout(_vec(scenario=ring), 3)
    # copies are clones of one env: unseeded they would run identical episodes
    assert not np.array_equal(a[:, 0:2], a[:, 2:4])
    np.testing.assert_array_equal(a, _rollout(_vec(scenario=ring), 3))
    assert not np.array_equal(a, _rollout(_vec(scenario=ring, seed=6), 3))
    # SB3 seeds through env.seed() before its first reset: that must take effect too
    env = _vec(scenario=ring, seed=0)
    env.seed(5)
    np.testing.assert_array_equal(_rollout(env, 3), a)


@pytest.mark.needs("train")
def test_supersuit_truncation_reaches_sb3_as_truncation(short_ring):
    # Ring-v0's ring with a horizon of 5 holds: the horizon's end is the point, not its length
    env = _vec(scenario=short_ring(horizon=500))
    env.reset()
    for _ in range(5):  # 5 holds of 100 steps: the horizon
        obs, rewards, dones, infos = env.step(np.full(env.num_envs, 8))
    assert dones.all()
    assert all(info["TimeLimit.truncated"] for info in infos)
    assert all(info["terminal_observation"].shape == (3,) for info in infos)
    # and the episode after it starts afresh
    _, _, dones, _ = env.step(np.full(env.num_envs, 8))
    assert not dones.any()


@pytest.mark.needs("train")
def test_black_death_is_not_in_the_pipeline_and_why(short_ring):
    """The installed black_death_v3 ends an episode only when every agent is terminated
    AND truncated; a pipeline using it would never see the horizon."""
    import supersuit as ss

    # Ring-v0's ring with a horizon of 3 holds: the horizon's end is the point, not its length
    env = carp_bench.advisors_parallel_env(short_ring(horizon=300), num_advised=2,
                                           hold_steps=100)
    wrapped = ss.black_death_v3(env)
    wrapped.reset(seed=0)
    for _ in range(3):
        _, _, terms, truncs, _ = wrapped.step({a: 8 for a in wrapped.possible_agents})
    assert env.core.done[0]  # our env ended at the horizon (3 holds of 100 steps)
    # The pitfall in the installed SuperSuit: the wrapper swallows that ending. If this
    # fails, black_death_v3 was fixed upstream and could be used again.
    assert not any(truncs.values()) and wrapped.agents, "black_death_v3 now reports truncation"
    vec = _vec()
    layers, v = [], vec.venv
    while v is not None:
        layers.append(type(v).__name__)
        v = getattr(v, "venv", None) or getattr(v, "par_env", None)
    assert not any("black_death" in name for name in layers), layers


@pytest.mark.needs("train")
@pytest.mark.slow
def test_supersuit_pipeline_trains_a_shared_advisor_with_a_learning_signal():
    from carp_bench.training.shared import SharedAdvisorConfig, train_shared_advisor

    # 7 rollouts of 60 holds on 8 vector-env entries (2 rings x 4 advised vehicles)
    cfg = SharedAdvisorConfig(n_copies=2, n_steps=60, batch_size=240, total_timesteps=3360)
    _, history = train_shared_advisor(cfg, progress=False)
    assert len(history) == 7
    # mean ego speed per hold of the stochastic policy, first vs last rollouts [m/s]
    assert np.mean(history[-3:]) > history[0] + 1.0, history


@pytest.mark.slow  # whole episodes
# ---------------------------------------------------------------- physics and sweeps
def test_everyone_advised_at_osl_dissolves_the_waves():
    seeds = np.arange(4)
    all_advised = RingCore(batch_size=4, num_advised=40, driver_traits=DriverTraits(offset_mps=0.0))
    all_advised.reset(np.arange(4), seeds)
    play(ConstantAdvice(7.5), all_advised)
    humans = RingCore(batch_size=4, num_advised=1)
    humans.reset(np.arange(4), seeds)
    play(NoAdvice(), humans)
    spread_advised = [all_advised.episode_metrics(b)[0]["system_speed_std_mps"] for b in range(4)]
    spread_idm = [humans.episode_metrics(b)[0]["system_speed_std_mps"] for b in range(4)]
    assert np.mean(spread_idm) > 5.0  # the unadvised ring is stop-and-go
    assert np.mean(spread_advised) < 0.4 * np.mean(spread_idm)
    assert not any(all_advised.collided)


# one local Ray instance at a time on this machine (under xdist, both Ray tests run in one worker)
@pytest.mark.xdist_group("ray")
@pytest.mark.slow
def test_sweep_same_numbers_local_and_ray(tmp_path, short_ring):
    """Every executor gives the same records, on policies where the worker matters: OSL
    (advice, so the drivers' sampled offsets and noise act) and PeRP (shipped weights,
    DTI encoders, a per-vehicle hold history). A worker that loads another policy, samples
    other traits or seeds the episodes differently changes these numbers; ``idm`` would
    hide most of that (no advice: the advised drivers' traits do nothing). On Ring-v0's
    ring cut to 600 steps (5 holds), registered in this process only: the tasks carry
    the scenario to the workers."""
    pytest.importorskip("ray")
    from carp_bench.evaluation import episode_seeds
    from carp_bench.experiments.penetration import penetration_sweep
    from carp_bench.policies import make_policy

    scenario = short_ring(horizon=500)
    ring_weights = {"weights_of": "carp/Ring-v0"}  # PeRP's shipped weights on the short ring
    kw = dict(policies=["osl", "perp"], rates=[0.05, 0.5], hold_steps=100, episodes=2, seed=1,
              scenario=scenario.id, chunk=1, progress=False, workers=2,
              policy_options={"perp": ring_weights})
    serial = penetration_sweep(executor="serial", **kw)
    local = penetration_sweep(executor="local", **kw)
    ray = penetration_sweep(executor="ray", **kw)
    assert serial == local == ray
    assert len(serial) == 8 and {r["num_advised"] for r in serial} == {2, 20}
    assert all(r["status"] == "ok" for r in serial), serial
    assert [r["seed"] for r in serial] == episode_seeds(1, 2) * 4
    # the chunking of episodes into tasks does not matter either (PeRP's state is per ring)
    assert penetration_sweep(executor="serial", **{**kw, "chunk": 2}) == serial
    # the two policies really differ on the same episodes, at every rate
    by = {(r["policy"], r["rate"], r["episode"]): r for r in serial}
    for rate in (0.05, 0.5):
        for ep in range(2):
            assert by["osl", rate, ep]["ego_cf_mean"] != by["perp", rate, ep]["ego_cf_mean"]
    # and the records are those of the episodes run here by hand
    for name in ("osl", "perp"):
        core = RingCore(scenario, batch_size=2, num_advised=20, hold_steps=100, placement="even")
        core.reset(np.arange(2), episode_seeds(1, 2))
        play(make_policy(name, scenario, 100, **(ring_weights if name == "perp" else {})), core)
        for b in range(2):
            egos = core.episode_metrics(b)
            rec = by[name, 0.5, b]
            assert rec["ego_cf_mean"] == pytest.approx(np.mean([e["cf"] for e in egos]))
            assert rec["system_mean_speed_mps"] == pytest.approx(egos[0]["system_mean_speed_mps"])


def test_sweep_policy_options_must_name_a_swept_policy():
    from carp_bench.experiments.penetration import penetration_sweep

    with pytest.raises(ValueError, match=r"policy_options names \['perp'\], not among the "
                                         r"policies; allowed: \['osl'\]"):
        penetration_sweep(["osl"], [0.1], episodes=1, policy_options={"perp": {}},
                          executor="serial", progress=False)


def test_a_sweep_refuses_a_rate_or_a_policy_given_twice(tmp_path, capsys):
    """Swept twice, a (policy, rate) ran its episodes twice and summarised them as twice
    as many, with an interval narrowed by copies; refused before any episode runs, and
    named by its flag on the command line."""
    from carp_bench.cli import main
    from carp_bench.experiments.penetration import penetration_sweep

    with pytest.raises(ValueError, match=r"rates=\[0.1, 0.25, 0.1\] has 0.1 more than once; "
                                         r"allowed: each rate once"):
        penetration_sweep(["osl"], [0.1, 0.25, 0.1], episodes=1, executor="serial",
                          progress=False)
    with pytest.raises(ValueError, match=r"policies=\['osl', 'idm', 'osl'\] has 'osl' more "
                                         r"than once; allowed: each policy once"):
        penetration_sweep(["osl", "idm", "osl"], [0.1], episodes=1, executor="serial",
                          progress=False)
    assert main(["penetration", "--policy", "osl,osl", "--rates", "0.1", "--out",
                 str(tmp_path / "sweep")]) == 2
    assert "error: --policy ['osl', 'osl'] has 'osl' more than once" in capsys.readouterr().err
    assert not (tmp_path / "sweep" / "episodes.csv").exists()


@pytest.mark.needs("viz")
def test_sweep_cli_writes_csv_and_png(tmp_path, capsys, short_ring):
    from carp_bench.cli import main

    short = short_ring()  # Ring-v0's 40 vehicles, 400 steps an episode: the files are the point
    out = tmp_path / "pen"
    assert main(["penetration", "--policy", "osl,idm", "--rates", "0.025,1.0",
                 "--episodes", "2", "--hold-steps", "100", "--executor", "serial",
                 "--scenario", short.id,
                 "--out", str(out), "--no-progress"]) == 0
    text = (out / "penetration.csv").read_text().splitlines()
    assert text[0].startswith("policy,rate,num_advised,episodes,failed,system_mean_speed_mps_mean")
    assert len(text) == 1 + 4
    assert (out / "penetration.png").stat().st_size > 10_000
    assert len((out / "episodes.csv").read_text().splitlines()) == 1 + 8
    assert "mean ego CF" in capsys.readouterr().out


def test_the_sweep_table_invents_no_interval_for_one_episode_or_none(tmp_path):
    """One episode has no interval; a (policy, rate) whose every episode failed has no
    figures and printing its row crashed the command after its work; both show as such,
    with the failures counted."""
    import csv

    from carp_bench.experiments.penetration import (figures, format_sweep, summarise_sweep,
                                                    sweep_columns, write_csv)

    one = {"policy": "osl", "rate": 0.1, "num_advised": 4, "episode": 0, "status": "ok",
           "backend": "numpy", **{key: 2.5 for key in figures()}}
    lost = [{"policy": "idm", "rate": 0.1, "num_advised": 4, "episode": e, "status": "failed",
             "backend": "numpy", "reason": "injected"} for e in (0, 1)]
    rows = summarise_sweep([one, *lost])
    lines = format_sweep(rows).splitlines()
    assert lines[0].split()[-1] == "failed"
    idm, osl = lines[2], lines[3]
    assert idm.split()[:3] == ["idm", "0.1", "4"] and idm.count("–") == 4 and idm.split()[-1] == "2"
    assert osl.count("2.50 (one episode)") == 3 and "[" not in osl and osl.split()[-1] == "0"
    assert write_csv(rows, tmp_path / "p.csv").read_text().count("\n") == 3
    # the CSV keeps every column, and a blank where there is no CI, not [2.5, 2.5]
    with write_csv(rows, tmp_path / "q.csv", sweep_columns()).open() as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == sweep_columns()
    osl_row = next(r for r in table if r["policy"] == "osl")
    assert osl_row["ego_cf_mean_mean"] == "2.5" and osl_row["ego_cf_mean_ci_low"] == ""
    assert "ego_cf_mean_ci_low" not in rows[1] and rows[1]["episodes"] == 1


def _sweep_rows(rates, policies=("osl", "idm")):
    """Summary rows of a sweep (:func:`summarise_sweep`'s keys), made up for a plot."""
    from carp_bench.experiments.penetration import figures

    rows = []
    for p, policy in enumerate(policies):
        for rate in rates:
            row = {"policy": policy, "rate": rate}
            for key in figures():
                row.update({f"{key}_mean": 1.0 + p + rate, f"{key}_ci_low": 0.5 + p,
                            f"{key}_ci_high": 1.5 + p + rate})
            rows.append(row)
    return rows


@pytest.mark.parametrize("rates", [
    [0.025, 0.1, 0.5],                        # `carp-bench penetration --help`'s example
    [0.025, 0.05, 0.1, 0.25, 0.5, 1.0],       # the default
    [round(0.01 + 0.005 * i, 3) for i in range(19)],   # a dense sweep: thinned
    [0.3],
])
def test_the_sweep_plot_labels_its_rates_without_overlap(rates):
    pytest.importorskip("matplotlib")
    from carp_bench.experiments.penetration import sweep_figure
    from carp_bench.plots import _pyplot

    fig = sweep_figure(_sweep_rows(rates), "title")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        labels = [t for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
        texts = [t.get_text() for t in labels]
        assert texts[0] == f"{min(rates):g}" and texts[-1] == f"{max(rates):g}", texts
        assert set(texts) <= {f"{r:g}" for r in rates}, texts
        boxes = sorted((t.get_window_extent(renderer) for t in labels), key=lambda b: b.x0)
        for left, right in zip(boxes, boxes[1:]):
            assert left.x1 + 2 <= right.x0, texts  # at least 2 px apart
        assert not [t for t in ax.xaxis.get_minorticklabels() if t.get_text()]
    if len(rates) <= 6:  # few rates: every one labelled
        assert len(texts) == len(rates)
    _pyplot().close(fig)

"""Version 1 of the roads of several lanes as penetration tasks (SPEC section 12): several
advised vehicles, each with its own driver, changing lanes as the humans do; boards ranked
by the system score, with the privileged reference's headroom shown on their episodes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from carp_bench.scenarios import VERSION0_DEFAULTS, get_scenario

REPO = Path(__file__).resolve().parents[1]
BOARDS = REPO / "leaderboards"
TASKS = ("carp/RingTwoLane-v1", "carp/Highway-v1", "carp/Merge-v1")


def _board(scenario: str) -> dict[str, dict]:
    out = {}
    for path in sorted((BOARDS / scenario).glob("*.json")):
        result = json.loads(path.read_text())
        out[result["submission"]["name"]] = result
    return out


@pytest.mark.parametrize("sid", TASKS)
def test_each_task_is_its_version0_road_with_the_version1_driver_and_several_advised(sid):
    v1, v0 = get_scenario(sid), get_scenario(sid.replace("-v1", "-v0"))
    assert v1.advised_following == "idm" and v1.num_advised > 1
    assert v1.advised_change_lanes == (v1.merge_lane_m is None)  # a merge road's through road is one lane
    for name in ("num_lanes", "num_vehicles", "ring_length_m", "merge_lane_m", "ramp_share",
                 "warmup_steps", "horizon_steps", "idm", "lane_change"):
        assert getattr(v1, name) == getattr(v0, name), name
    assert v1.protocol_id == f"{sid}/leaderboard"
    # the reference's v* and the best constant were swept; both are known
    assert v1.osl_speed_mps is not None and v1.best_constant_mps is not None


def test_version0_hashes_leave_out_the_fields_version0_did_not_have():
    for sid in ("carp/Ring-v0", "carp/RingTwoLane-v0", "carp/Highway-v0", "carp/Merge-v0"):
        data = get_scenario(sid).simulation_dict()
        assert not set(VERSION0_DEFAULTS) & set(data), sid
    data = get_scenario("carp/Highway-v1").simulation_dict()
    assert data["num_advised"] == 18 and data["advised_change_lanes"] is True


@pytest.mark.parametrize("changes, field", [
    ({"advised_change_lanes": True}, "advised_change_lanes"),  # one lane
    ({"num_advised": 0}, "num_advised"),
    ({"num_advised": 41}, "num_advised"),
    ({"num_advised": True}, "num_advised"),
])
def test_bad_penetration_fields_name_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        get_scenario("carp/Ring-v1").replace(id="test/Bad-v1", **changes)


def test_advised_vehicles_on_a_merge_road_keep_their_lane():
    with pytest.raises(ValueError, match="advised_change_lanes.*without a merge lane"):
        get_scenario("carp/Merge-v1").replace(id="test/Bad-v1", advised_change_lanes=True)


def test_the_scenarios_penetration_is_every_views_default():
    from carp_bench.envs.carp_ring_v0 import parallel_env
    from carp_bench.envs.core import RingCore

    sc = get_scenario("carp/RingTwoLane-v1")
    core = RingCore(sc)
    assert core.num_advised == 18
    lanes = [0] * 2
    core.reset([0], [2**32 + 11])
    for lane in core.world.lanes[0][core.ego_idx[0]]:
        lanes[int(lane)] += 1
    assert min(lanes) >= 8  # spread over both lanes
    env = parallel_env(scenario=sc.id)
    assert len(env.possible_agents) == 2 * 18
    env.close()
    assert RingCore("carp/Ring-v1").num_advised == 1


@pytest.mark.parametrize("sid, moves", [("carp/RingTwoLane-v1", True),
                                        ("carp/RingTwoLane-v0", False)])
def test_advised_drivers_change_lanes_as_humans_do_only_on_version1(sid, moves):
    from carp_bench.envs.core import RingCore

    core = RingCore(sid, batch_size=4, num_advised=get_scenario(sid).num_advised or 1)
    core.reset(np.arange(4), [2**32 + 100 + i for i in range(4)])
    start = core.world.lanes.take(core._ego_flat).copy()
    changed = np.zeros_like(start, dtype=bool)
    while not core.done.all():
        core.run_hold(np.full(core.advice.shape, np.nan))
        changed |= core.world.lanes.take(core._ego_flat) != start
    assert changed.any() == moves
    if moves:  # not one vehicle by chance: several advised drivers overtake
        assert changed.sum() >= 4


@pytest.mark.parametrize("sid", TASKS)
def test_a_tasks_protocol_ranks_by_the_system_score_and_stratifies_every_driver(sid):
    from carp_bench.behaviour.driver import stratified_drivers
    from carp_bench.leaderboard.protocol import board_score, get_protocol

    p = get_protocol(sid)
    k = p.scenario.num_advised
    assert p.score == "system_cf" and board_score(sid) == "system_cf"
    assert p.extra_metrics == ("system_cf", "advised_cf")
    drivers = stratified_drivers(len(p.episodes), k)
    for ep, expected in zip(p.episodes, drivers):
        assert ep.traits_pairs == [(t.reaction_time_s, t.offset_mps) for t in expected]
        assert len(ep.traits) == k
    # the seed roots are not any other board's
    roots = {q.seed_root for q in __import__("carp_bench.leaderboard.protocol", fromlist=["x"])
             .board_protocols().values() if q.scenario.id != sid}
    assert p.seed_root not in roots


def test_a_protocol_needs_every_advised_drivers_traits_and_a_ranking_score():
    from dataclasses import replace

    from carp_bench.leaderboard.protocol import get_protocol

    p = get_protocol("carp/Merge-v1")
    short = replace(p.episodes[0], more_traits=p.episodes[0].more_traits[:-1])
    with pytest.raises(ValueError, match="num_advised=6"):
        replace(p, episodes=(short,) + p.episodes[1:])
    with pytest.raises(ValueError, match="score='sigma'"):
        replace(p, score="sigma")  # lower is better: not a score to rank by
    with pytest.raises(ValueError, match="score='speed'"):
        replace(p, score="speed")


def test_the_system_score_is_derived_from_the_records_figures():
    from carp_bench.scoring.metrics import metric
    from carp_bench.scoring.stats import aggregate

    records = [{"status": "ok", "traits": {"reaction_time_s": 2.0, "offset_mps": 0.0},
                "system_mean_speed_mps": 6.0 + i, "system_speed_std_mps": 10.0 ** (i - 1),
                "advised": [{"cf": 1.0 * i}, {"cf": 3.0}], "cf": 1.0 * i}
               for i in range(3)]
    m = metric("system_cf")
    assert [m.value(r) for r in records] == [7.0, 7.0, 7.0]
    assert metric("advised_cf").value(records[2]) == 2.5
    agg = aggregate([{**r, **{n: 0.0 for n in ("mu", "sigma", "system_speed_spread_mps",
                                              "advice_mean_abs_change_mps", "advice_jumps")},
                      "collided": False, "sigma_floored": False} for r in records],
                    extra=("system_cf", "advised_cf"))
    assert agg["system_cf"]["mean"] == 7.0 and agg["advised_cf"]["mean"] == 2.0
    # never stored in a record, so no published record changes
    assert "system_cf" not in records[0]


@pytest.mark.parametrize("sid", TASKS)
def test_a_tasks_board_is_ranked_by_the_system_score(sid):
    from carp_bench.leaderboard.render import ranked

    results = list(_board(sid).values())
    rows = ranked(results, sid, 50)
    assert len(rows) >= 6
    means = [a["system_cf"]["mean"] for _, a in rows]
    assert means == sorted(means, reverse=True)
    # ranked by CF the order would differ: the score is not the first driver's CF
    assert [r["submission"]["name"] for r, _ in rows] != [
        r["submission"]["name"] for r, _ in ranked(results, sid, 50, "cf")]


@pytest.mark.parametrize("sid", TASKS)
def test_the_privileged_reference_shows_headroom_on_the_boards_episodes(sid):
    """SPEC section 12: a road is a task only where the privileged reference beats the
    nulls with a paired 95 % CI above 0 on the board's episodes, at the board's hold length."""
    from carp_bench.leaderboard.verdicts import paired_difference

    from carp_bench.leaderboard.protocol import board_hold_steps

    board = _board(sid)
    assert board_hold_steps(sid) == [50]  # the hold-length comparison is the ring's
    for hold in board_hold_steps(sid):
        for null in ("idm", "best-constant"):
            mean, low, high = paired_difference(board["oracle-offset"], board[null], hold,
                                                "system_cf")
            assert low > 0, (sid, hold, null, mean, low, high)


@pytest.mark.parametrize("sid", TASKS)
def test_a_learned_advisor_beats_both_nulls_on_the_boards_episodes(sid):
    """The tasks' acceptance: on each road, at least one learned advisor beats `idm` and
    `best-constant` on the board's score with a paired 95 % CI above 0 (the headroom
    table's verdict, from the board's result files)."""
    from carp_bench.experiments.tasks import headroom_rows

    results = [json.loads(p.read_text()) for p in sorted((BOARDS / sid).glob("*.json"))]
    rows = headroom_rows(results, (50,), (sid,))
    winners = [r["policy"] for r in rows if r["learned"] and r["beats_nulls"]]
    assert winners, [(r["policy"], r["vs_best_constant"]) for r in rows if r["learned"]]
    for r in rows:
        if r["policy"] in winners:
            assert r["vs_idm"][1] > 0 and r["vs_best_constant"][1] > 0


def test_the_tasks_report_lists_every_advisor_trained_on_a_task_road_with_its_cost():
    """`carp-bench reproduce tasks` ends with the advisors trained on the task roads
    themselves: each trained submission whose config names its own road, with the samples
    and the training time its config recorded (a transfer, trained elsewhere, is not one)."""
    from carp_bench.experiments.reproduce import tasks_report
    from carp_bench.experiments.tasks import trained_rows

    rows = trained_rows(BOARDS / "submissions")
    mine = {}
    for sid in TASKS:
        for manifest in sorted((BOARDS / "submissions" / sid).glob("*/manifest.json")):
            m = json.loads(manifest.read_text())
            config_path = manifest.parent / "d50" / "config.json"
            if m["kind"] == "trained" and config_path.is_file():
                config = json.loads(config_path.read_text())
                if config["scenario"] == sid:
                    mine[(sid, m["name"])] = config
    assert {(r["board"], r["policy"]) for r in rows} == set(mine)
    assert ("carp/Highway-v1", "shared-own") in mine  # the penetration trainer's, shipped
    for r in rows:
        config = mine[(r["board"], r["policy"])]
        assert r["train_s"] == config["train_seconds"]
        assert r["samples"] == config.get("timesteps", config.get("total_timesteps"))
    text = tasks_report(BOARDS, holds=(50,)).text
    trained = text.split("Advisors trained on the task roads themselves", 1)[1]
    for r in rows:
        assert r["policy"] in trained and f"{r['train_s']:.0f} s" in trained


def test_the_board_shows_the_score_and_the_advised_cf_beside_it():
    text = (BOARDS / "README.md").read_text()
    section = text.split("## carp/Highway-v1", 1)[1].split("\n## ", 1)[0]
    assert "Ranked by the system score" in section
    header = next(line for line in section.splitlines() if line.startswith("| rank"))
    assert "system score" in header and "advised CF" in header
    assert not math.isnan(float(section.split("| 1 |", 1)[1].split("|")[1].split("±")[0]))


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_the_system_reward_is_the_system_score_of_the_steps_just_run(backend):
    from carp_bench.envs.core import RingCore

    core = RingCore("carp/RingTwoLane-v1", batch_size=2, reward="system", backend=backend,
                    record=True)
    core.reset([0, 1], [2**32 + 5, 2**32 + 6])
    terms = core.run_hold(np.full((2, 18), 8.0))
    v = core.trajectory(0)["speeds_mps"][core.scenario.warmup_steps + 1:].astype(float)
    assert v.shape == (50, 88)
    expected = v.mean() - math.log10(v.std())
    assert terms["reward"].shape == (2, 18)
    np.testing.assert_allclose(terms["reward"][0], expected, rtol=0, atol=1e-5)  # float32 record
    assert terms["reward"][0, 0] != terms["reward"][1, 0]  # each ring its own
    step = core.step(np.full((2, 18), 8.0))
    now = core.world.speeds_mps[1]
    np.testing.assert_allclose(step["reward"][1], now.mean() - math.log10(now.std()), atol=1e-12)


@pytest.mark.needs("train")
def test_the_training_vec_env_has_an_entry_per_advised_vehicle():
    from carp_bench.training.vec_env import RingVecEnv

    env = RingVecEnv(2, "carp/Merge-v1", hold_steps=50, reward="system", prefetch=False)
    try:
        assert (env.rings, env.num_advised, env.num_envs) == (2, 6, 12)
        obs = env.reset()
        assert obs.shape == (12, 3)
        traits = np.array([[t.reaction_time_s, t.offset_mps] for ring in env.core.traits
                           for t in ring])
        assert len({tuple(t) for t in traits}) > 1  # every advised vehicle its own driver
        done, rewards, steps = np.zeros(12, bool), None, 0
        while not done.any():
            obs, rewards, done, infos = env.step(np.zeros(12, dtype=np.int64) + 10)
            steps += 1
        assert steps == env.scenario.holds(50) and done.all()
        # a ring's advised vehicles share its system reward; each entry has its own metrics
        assert np.allclose(rewards[:6], rewards[0]) and not np.allclose(rewards[0], rewards[6])
        cfs = [info["metrics"]["cf"] for info in infos[:6]]
        assert len(set(cfs)) > 1 and all("terminal_observation" in i for i in infos)
    finally:
        env.close()


def test_evaluate_summarises_a_task_by_its_scores():
    from carp_bench.evaluation import evaluate
    from carp_bench.policies import ConstantAdvice
    from carp_bench.scoring.metrics import metric

    res = evaluate(ConstantAdvice(14.0), "carp/Merge-v1", 50, episodes=2, seed=1, progress=False)
    s = res.summary
    values = [metric("system_cf").value(e) for e in res.episodes]
    assert s["system_cf"]["mean"] == pytest.approx(np.mean(values))
    assert s["advised_cf"]["mean"] == pytest.approx(
        np.mean([np.mean([a["cf"] for a in e["advised"]]) for e in res.episodes]))

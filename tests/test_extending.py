"""Extending the benchmark: a scenario is one ``Scenario(...)`` (plus one protocol file for
a board), a backend one module plus one registry line, a metric one table entry. Each
test below goes through the normal path (gymnasium.make, evaluate, the leaderboard's
get_protocol/score/verify and runner) and checks that capabilities are honoured."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import toy_backend
from carp_bench.envs.core import RingCore, render_gui
from carp_bench.envs.seeding import SEED_SPACE, EpisodeSeeder, episode_seeds, episode_streams
from carp_bench.evaluation import evaluate
from carp_bench.leaderboard.protocol import (get_protocol, protocol_ids, register_protocol_file,
                                             stratified_episodes, write_protocol_file)
from carp_bench.policies import ConstantAdvice, NoAdvice, make_policy
from carp_bench.scenarios import Scenario, get_scenario, register_scenario
from carp_bench.world import backend_class, make_world, register_backend

TOY_ID = "toy/SmallRing-v0"


@pytest.fixture
def registries():
    """Restore the scenario, protocol-file and backend registries after the test."""
    import carp_bench.leaderboard.protocol as protocol
    import carp_bench.scenarios as scenarios
    import carp_bench.world as world

    regs = (scenarios._REGISTRY, protocol._EXTRA_FILES, world.BACKENDS)
    saved = [dict(r) for r in regs]
    toy_backend.ToyRingWorld.resets.clear()
    yield
    for reg, old in zip(regs, saved):
        reg.clear()
        reg.update(old)


def toy_scenario() -> Scenario:
    """A small ring: 10 vehicles on 150 m, 100 warm-up and 200 scored steps."""
    return Scenario(id=TOY_ID, ring_length_m=150.0, num_vehicles=10, h_max_m=150.0,
                    warmup_steps=100, horizon_steps=200, hold_steps_allowed=(50,),
                    osl_speed_mps=5.0, protocol_id=f"{TOY_ID}/leaderboard",
                    description="tests only")


def short_ring() -> Scenario:
    return get_scenario("carp/Ring-v0").replace(warmup_steps=100, horizon_steps=200)


# ---------------------------------------------------------------------- scenarios
def test_a_scenario_is_one_Scenario_and_a_board_one_protocol_file(registries, tmp_path,
                                                                   monkeypatch):
    from carp_bench.leaderboard.scorer import score, verify
    from carp_bench.leaderboard.submission import write_manifest

    register_scenario(toy_scenario())  # the one line for the scenario
    env = gym.make("carp/Ring-v0", scenario=TOY_ID)
    obs, info = env.reset(seed=1)
    assert env.unwrapped.core.world.positions_m.shape == (1, 10) and obs.shape == (3,)
    own = gym.make(TOY_ID)  # and it is a Gymnasium id of its own, from that line on
    own.reset(seed=1)
    assert own.unwrapped.scenario.id == TOY_ID
    assert own.unwrapped.core.world.positions_m.shape == (1, 10)
    assert make_policy("osl", get_scenario(TOY_ID), 50).speed_mps == 5.0  # its OSL speed

    # No board until its protocol file is known.
    assert TOY_ID not in protocol_ids()
    with pytest.raises(ValueError, match="names protocol 'toy/SmallRing-v0/leaderboard', "
                                         "which no known protocol file holds"):
        get_protocol(TOY_ID)
    path = tmp_path / "toy_SmallRing-v0.json"
    path.write_text(json.dumps(write_protocol_file(TOY_ID, episodes=4), indent=1))
    assert register_protocol_file(path) == f"{TOY_ID}/leaderboard"  # the one line for the file

    protocol = get_protocol(TOY_ID)
    assert protocol.scenario == get_scenario(TOY_ID) and TOY_ID in protocol_ids()
    assert protocol.hold_steps == (50,) and list(protocol.episodes) == stratified_episodes(20260, 4)

    # Scored and verified through the leaderboard's normal path.
    sub = tmp_path / "osl"
    write_manifest(sub, name="osl", authors=["Test User"], contact="test@example.org",
                   scenario=TOY_ID, hold_steps=[50], kind="builtin", policy={"name": "osl"})
    out = tmp_path / "board" / "osl.json"
    result = score(sub, executor="serial", out=out)
    assert result["protocol"]["full_id"] == f"{TOY_ID}/leaderboard@1" and result["complete"]
    assert result["protocol"]["published"] and result["scenario"] == TOY_ID
    monkeypatch.chdir(tmp_path)
    report = verify(out, executor="serial")
    assert report.ok and "bit-identical" in str(report), str(report)


def test_protocol_lookup_goes_through_the_scenario(registries, tmp_path):
    # A scenario naming another scenario's protocol is refused, not silently scored.
    register_scenario(toy_scenario().replace(protocol_id="carp/Ring-v0/leaderboard"))
    with pytest.raises(ValueError, match="is for scenario 'carp/Ring-v0', but scenario "
                                         "'toy/SmallRing-v0' names it"):
        get_protocol(TOY_ID)
    assert protocol_ids() == ["carp/Highway-v0", "carp/Highway-v1", "carp/Merge-v0",
                              "carp/Merge-v1", "carp/Ring-v0", "carp/Ring-v1",
                              "carp/RingTwoLane-v0", "carp/RingTwoLane-v1"]  # not the toy
    assert get_scenario("carp/Ring22-v0").protocol_id is None
    with pytest.raises(ValueError, match="names no protocol"):
        get_protocol("carp/Ring22-v0")
    # A copy under a new id is another scenario: no inherited OSL speed or board.
    copy = get_scenario("carp/Ring-v0").replace(id="toy/Copy-v0")
    assert copy.osl_speed_mps is None and copy.protocol_id is None
    with pytest.raises(ValueError, match="no OSL speed is known for scenario 'toy/Copy-v0'"):
        make_policy("osl", copy, 50)
    # Bad protocol files.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something/1"}))
    with pytest.raises(ValueError, match="is not a protocol file"):
        register_protocol_file(bad)
    published = tmp_path / "again.json"
    published.write_text(json.dumps(write_protocol_file("carp/Ring-v0")))
    with pytest.raises(ValueError, match="'carp/Ring-v0/leaderboard' .* is already known"):
        register_protocol_file(published)


def test_usage_fields_stay_out_of_the_protocol_hash():
    ring = get_scenario("carp/Ring-v0")
    assert ring.osl_speed_mps == 7.5 and ring.protocol_id == "carp/Ring-v0/leaderboard"
    # The published hash (recorded in every committed result) is unchanged.
    assert get_protocol("carp/Ring-v0").hash == (
        "30728324087cc4aca2a1bc1f9e00c93d5f5b61af228d396f56163ad0de0ba1ec")
    assert "osl_speed_mps" not in ring.simulation_dict()
    assert ring.replace(osl_speed_mps=6.0).simulation_dict() == ring.simulation_dict()
    assert ring.replace(h_max_m=600.0).simulation_dict() != ring.simulation_dict()
    with pytest.raises(ValueError, match="osl_speed_mps=-1.0 is invalid; allowed: None or a "
                                         "speed in \\[0, max_advice_mps=35.0\\] m/s"):
        ring.replace(osl_speed_mps=-1.0)


# ---------------------------------------------------------------------- backends
def test_a_backend_is_one_module_and_one_registry_line(registries):
    register_backend("toy", "toy_backend:ToyRingWorld")  # the one line
    sc = short_ring()
    runs = {}
    for backend in ("numpy", "toy"):
        env = gym.make("carp/Ring-v0", scenario=sc, backend=backend, record=True)
        obs, _ = env.reset(seed=3)
        steps = [obs]
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(9)
            steps += [obs, reward]
            done = terminated or truncated
        runs[backend] = (steps, info["metrics"], env.unwrapped.trajectory())
        env.close()
    (steps_n, m_n, traj_n), (steps_t, m_t, traj_t) = runs["numpy"], runs["toy"]
    assert type(gym.make("carp/Ring-v0", backend="toy").unwrapped.core.world).__name__ == \
        "ToyRingWorld"
    # The same kinematics, so the same episode to the last bit.
    for a, b in zip(steps_n, steps_t, strict=True):
        np.testing.assert_array_equal(a, b)
    for key in ("positions_m", "speeds_mps", "advice_mps"):
        np.testing.assert_array_equal(traj_n[key], traj_t[key])
    assert {k: m_t[k] for k in m_n} == m_n
    assert {k for k in m_t if k not in m_n} == {
        "system_fuel_mg", "system_co2_mg", "ego_fuel_mg", "ego_co2_mg",
        "system_fuel_per_km_mg", "ego_fuel_per_km_mg"}


def test_capabilities_read_without_building_a_world():
    assert backend_class("numpy").max_batch_size is None
    sumo, traci = backend_class("sumo"), backend_class("traci")
    assert (sumo.max_batch_size, sumo.supports_gui, sumo.measures_emissions) == (1, True, True)
    assert (traci.max_batch_size, traci.supports_gui, traci.measures_emissions) == (16, True, True)
    numpy_world = backend_class("numpy")
    assert not numpy_world.supports_gui and not numpy_world.measures_emissions
    assert numpy_world.frame_shape is None  # the views draw ring_frame
    highway = backend_class("highway")  # highway-env's own picture, and its window
    assert (highway.supports_gui, highway.frame_shape) == (True, (150, 600, 3))
    with pytest.raises(ValueError, match="backend='nope' is unknown; allowed: \\['highway', "
                                         "'numba', 'numpy', 'sumo', 'traci'\\]"):
        backend_class("nope")


def test_register_backend_refuses_bad_lines(registries):
    with pytest.raises(ValueError, match="backend 'numpy' is already registered"):
        register_backend("numpy", "toy_backend:ToyRingWorld")
    with pytest.raises(ValueError, match="target='toy_backend.ToyRingWorld' is invalid; "
                                         "allowed: 'package.module:Class'"):
        register_backend("toy", "toy_backend.ToyRingWorld")
    register_backend("not-a-world", "toy_backend:FUEL_MG_PER_M")
    with pytest.raises(TypeError, match="not a RingSimulation subclass"):
        backend_class("not-a-world")


def test_max_batch_size_makes_evaluate_run_one_episode_at_a_time(registries):
    register_backend("toy", "toy_backend:ToyRingWorld")
    sc = short_ring()
    toy = evaluate(ConstantAdvice(6.0), sc, 50, episodes=3, seed=2, backend="toy",
                   progress=False)
    assert toy_backend.ToyRingWorld.resets == [1, 1, 1]  # one ring per reset, one at a time
    # (the toy world is numpy's: the reference is the numpy execution)
    ref = evaluate(ConstantAdvice(6.0), sc, 50, episodes=3, seed=2, progress=False,
                   backend="numpy")
    for a, b in zip(ref.episodes, toy.episodes, strict=True):
        assert {k: b[k] for k in a if k != "backend"} == {k: v for k, v in a.items()
                                                          if k != "backend"}
    assert toy.summary == ref.summary
    with pytest.raises(ValueError, match="batch_size=3 is invalid for backend='toy'; "
                                         "allowed: an int in \\[1, 1\\]"):
        RingCore(sc, backend="toy", batch_size=3)
    # Without a limit, any backend (not only numpy) gets all episodes in one batch.
    register_backend("toy-wide", "toy_backend:WideToyRingWorld")
    toy_backend.ToyRingWorld.resets.clear()
    wide = evaluate(ConstantAdvice(6.0), sc, 50, episodes=3, seed=2, backend="toy-wide",
                    progress=False)
    assert toy_backend.ToyRingWorld.resets == [3]
    assert wide.summary == ref.summary


def test_max_batch_size_makes_the_leaderboard_runner_run_one_episode_at_a_time(registries):
    from carp_bench.leaderboard.runner import run_episodes

    register_backend("toy", "toy_backend:ToyRingWorld")
    sc = short_ring()
    episodes = get_protocol("carp/Ring-v0").episodes[:3]
    toy = run_episodes(NoAdvice(), sc, 50, episodes, budget_s=10.0, backend="toy")
    assert toy_backend.ToyRingWorld.resets == [1, 1, 1]
    ref = run_episodes(NoAdvice(), sc, 50, episodes, budget_s=10.0, backend="numpy")
    assert [r["status"] for r in toy] == ["ok"] * 3
    for a, b in zip(ref, toy, strict=True):
        assert {k: b[k] for k in a} == a


def test_max_batch_size_makes_penetration_tasks_run_one_episode_at_a_time(registries):
    from carp_bench.experiments.penetration import PenetrationTask, run_penetration_task

    register_backend("toy", "toy_backend:ToyRingWorld")
    register_scenario(toy_scenario())
    seeds = tuple(episode_seeds(4, 3))
    task = PenetrationTask("idm", TOY_ID, 50, 0.2, "even", seeds, 0, backend="toy")
    toy = run_penetration_task(task)
    assert toy_backend.ToyRingWorld.resets == [1, 1, 1]
    ref = run_penetration_task(PenetrationTask("idm", TOY_ID, 50, 0.2, "even", seeds, 0,
                                               backend="numpy"))
    assert [r["num_advised"] for r in toy] == [2, 2, 2]
    register_backend("toy-wide", "toy_backend:WideToyRingWorld")
    toy_backend.ToyRingWorld.resets.clear()
    wide = run_penetration_task(PenetrationTask("idm", TOY_ID, 50, 0.2, "even", seeds, 0,
                                                backend="toy-wide"))
    assert toy_backend.ToyRingWorld.resets == [3]
    assert [r["system_mean_speed_mps"] for r in wide] == [r["system_mean_speed_mps"] for r in toy]
    for a, b in zip(ref, toy, strict=True):
        assert {k: b[k] for k in a if k != "backend"} == {k: v for k, v in a.items()
                                                          if k != "backend"}


@pytest.mark.needs("human", modules=("pygame",))
def test_gui_follows_supports_gui(registries):
    register_backend("toy", "toy_backend:ToyRingWorld")
    register_backend("toy-gui", "toy_backend:GuiToyRingWorld")
    assert render_gui(None, "toy") is False
    # "human" on a backend without a GUI: the view's pygame window, not the world's GUI
    assert render_gui("human", "toy") is False and render_gui("human", "toy-gui") is True
    view = gym.make("carp/Ring-v0", scenario=short_ring(), backend="toy", render_mode="human")
    assert not getattr(view.unwrapped.core.world, "gui", False)
    assert view.unwrapped._window is not None
    with pytest.raises(ValueError, match="gui=True needs a backend that supports a GUI"):
        make_world("toy", short_ring(), gui=True)
    env = gym.make("carp/Ring-v0", scenario=short_ring(), backend="toy-gui", render_mode="human")
    assert env.unwrapped.core.world.gui is True and env.unwrapped._window is None
    assert gym.make("carp/Ring-v0", backend="toy-gui").unwrapped.core.world.gui is False


def test_fuel_per_km_follows_measures_emissions(registries):
    register_backend("toy", "toy_backend:ToyRingWorld")
    register_backend("toy-quiet", "toy_backend:QuietToyRingWorld")
    metrics = {}
    for backend in ("toy", "toy-quiet"):
        core = RingCore(short_ring(), backend=backend)
        core.reset([0], [5])
        while not core.done.all():
            core.run_hold(np.full((1, 1), 7.0))
        metrics[backend] = core.episode_metrics(0)[0]
    loud, quiet = metrics["toy"], metrics["toy-quiet"]
    # fuel is 50 mg per metre driven, so 50 000 mg per km, whoever drives
    assert loud["system_fuel_per_km_mg"] == pytest.approx(1000 * toy_backend.FUEL_MG_PER_M)
    assert loud["ego_fuel_per_km_mg"] == pytest.approx(1000 * toy_backend.FUEL_MG_PER_M)
    assert loud["system_co2_mg"] == pytest.approx(3 * loud["system_fuel_mg"])
    assert quiet["system_fuel_mg"] == loud["system_fuel_mg"]
    assert "system_fuel_per_km_mg" not in quiet and "ego_fuel_per_km_mg" not in quiet


# ---------------------------------------------------------------------- metrics
def test_a_metric_is_one_table_entry(monkeypatch):
    import carp_bench.scoring.metrics as metrics
    from carp_bench.scoring.stats import aggregate

    def rec(i):
        return {"status": "ok", "traits": {"reaction_time_s": 2.0, "offset_mps": float(i % 2)},
                "cf": float(i), "mu": 1.0 + i, "sigma": 0.5, "system_mean_speed_mps": 3.0,
                "system_speed_spread_mps": 1.0, "advice_mean_abs_change_mps": 0.2,
                "advice_jumps": i, "collided": i == 3, "sigma_floored": False,
                "ego_max_speed_mps": 10.0 + i}

    records = [rec(i) for i in range(6)]
    before = aggregate(records, reps=50)
    assert "ego_max_speed_mps" not in before and before["collisions"] == 1
    new = metrics.Metric("ego_max_speed_mps", "m/s", "max speed [m/s]", "mean_std",
                         description="fastest the advised vehicle drove")
    monkeypatch.setattr(metrics, "METRICS", metrics.METRICS + (new,))
    after = aggregate(records, reps=50)
    assert after["ego_max_speed_mps"] == {"mean": 12.5, "std": pytest.approx(np.std(range(6)))}
    assert metrics.summarise(records)["ego_max_speed_mps"]["mean"] == 12.5
    # everything else as before (the bootstrap streams follow the IQM metrics' order)
    assert {k: v for k, v in after.items() if k != "ego_max_speed_mps"} == before


def test_metrics_table_api():
    from carp_bench.scoring.metrics import METRICS, metric, metric_names, summary_metrics

    assert [m.name for m in summary_metrics("iqm_ci")] == ["cf", "mu", "sigma"]
    assert [m.name for m in summary_metrics()] == [
        "cf", "mu", "sigma", "system_mean_speed_mps", "system_speed_spread_mps",
        "advice_mean_abs_change_mps", "advice_jumps", "collided", "sigma_floored"]
    assert metric("collided").aggregate_key == "collisions"
    assert metric("mu").unit == "m/s" and metric("cf").higher_is_better is True
    assert metric("advice_jumps").format({"mean": 1.26, "std": 0.5}) == "1.3 ± 0.5"
    assert metric("cf").format({"mean": 1.0, "std": 0.25}) == "1.00 ± 0.25"
    assert metric("collided").format(0) == "0" and metric("cf").format(None) == "–"
    # one episode has no spread across episodes: its value alone, not "± 0.00"
    assert metric("cf").format({"mean": 1.0, "std": 0.0}, 1) == "1.00"
    assert metric("cf").format({"mean": 1.0, "std": 0.25}, 2) == "1.00 ± 0.25"
    from carp_bench.cli.common import summary_row

    one = {"episodes": 3, "failed": 2, "cf": {"mean": 5.0, "std": 0.0},
           "mu": {"mean": 4.0, "std": 0.0}}
    row = summary_row("osl", 50, one)
    assert (row["cf"], row["mu"], row["n"], row["failed"]) == ("5.00", "4.00", "3", "2")
    assert summary_row("osl", 50, {**one, "failed": 0})["cf"] == "5.00 ± 0.00"
    assert metric_names() == [m.name for m in METRICS]
    with pytest.raises(ValueError, match="metric='speed' is unknown; allowed: \\['cf', 'mu'"):
        metric("speed")
    with pytest.raises(ValueError, match="aggregation='median' is invalid; allowed: "
                                         "\\['iqm_ci', 'mean_std', 'count'\\]"):
        summary_metrics("median")

def test_every_recorded_metric_is_in_the_table(registries):
    from carp_bench.scoring.metrics import METRICS

    register_backend("toy", "toy_backend:ToyRingWorld")
    table = {m.name: m for m in METRICS}
    recorded = {}
    for backend in ("numpy", "toy"):
        core = RingCore(short_ring(), backend=backend)
        core.reset([0], [0])
        while not core.done.all():
            core.run_hold(np.full((1, 1), 7.0))
        recorded[backend] = set(core.episode_metrics(0)[0]) - {"seed", "traits", "vehicle_index"}
    # every stored metric is recorded; the derived ones (the system score, the advised
    # vehicles' CF) are computed from recorded figures, never stored
    derived = {n for n, m in table.items() if m.derive is not None}
    assert derived == {"system_cf", "advised_cf"}
    assert recorded["numpy"] | recorded["toy"] == set(table) - derived
    assert not derived & (recorded["numpy"] | recorded["toy"])
    # the emission metrics are exactly those only a backend measuring emissions records
    assert recorded["toy"] - recorded["numpy"] == {n for n, m in table.items() if m.emissions}


# ---------------------------------------------------------------------- seeding
def test_episode_streams_are_the_documented_split():
    streams = episode_streams(11, 3)
    children = np.random.SeedSequence(11).spawn(4)
    for gen, child in zip((streams.world, streams.traits, streams.placement),
                          (children[0], children[1], children[3])):
        assert gen.random() == np.random.Generator(np.random.PCG64(child)).random()
    drivers = children[2].spawn(3)
    assert [g.random() for g in streams.drivers] == [
        np.random.Generator(np.random.PCG64(c)).random() for c in drivers]
    with pytest.raises(ValueError, match="seed=-1 is invalid; allowed: an int >= 0"):
        episode_streams(-1, 1)


@pytest.mark.needs("train")
def test_every_view_draws_episode_seeds_through_the_seeder():
    import carp_bench
    from carp_bench.training.vec_env import RingVecEnv

    def expected(entropy, n):
        seeder = EpisodeSeeder(entropy)
        return [seeder() for _ in range(n)]

    first = np.random.default_rng(7).integers(SEED_SPACE)  # what reset() after seed 7 draws
    assert expected(7, 1) == [first]
    sc = short_ring()
    gym_env = gym.make("carp/Ring-v0", scenario=sc)
    assert gym_env.reset(seed=7)[1]["seed"] == 7
    assert [gym_env.reset()[1]["seed"] for _ in range(2)] == expected(7, 2)

    vec = gym.make_vec("carp/Ring-v0", num_envs=2, scenario=sc)
    vec.reset(seed=7)
    vec.reset()
    assert list(vec.unwrapped.core.seeds) == [expected(7, 1)[0], expected(8, 1)[0]]

    for env in (carp_bench.parallel_env(scenario=sc), carp_bench.advisors_parallel_env(scenario=sc)):
        env.reset(seed=7)
        seeds = []
        for _ in range(2):
            env.reset()
            seeds.append(int(env.core.seeds[0]))
        assert seeds == expected(7, 2)

    # the training env: each ring its own seeder of the development protocol's stream
    from carp_bench.development import training_seeder

    sb3 = RingVecEnv(num_envs=2, scenario=sc, seed=3)
    sb3.reset()
    assert list(sb3.core.seeds) == [training_seeder(sc, 3, ring)() for ring in (0, 1)]

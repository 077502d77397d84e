"""The SUMO backends (libsumo ``sumo`` and TraCI ``traci``) held to the numpy world, on
one lane (to rounding) and on several (SUMO's own lane changes, LC2013).

Needs the SUMO wheels (``pip install 'carp-bench[sumo]'``); skipped without libsumo.
Networks are built into a temporary cache (``CARP_BENCH_CACHE``) for this module.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import carp_bench  # noqa: F401  (registers the Gymnasium ids)
from carp_bench.behaviour.driver import DriverTraits
from carp_bench.envs.core import RingCore
from carp_bench.scenarios import get_scenario
from carp_bench.world import backend_class, make_world, scenario_backends
from carp_bench.world.sumo_world import SimulationError
from lane_agreement import (assert_advised_change_lanes, assert_advised_keep_lanes,
                            assert_ratios, assert_same_traffic, lane_statistics, seed_means,
                            step_the_env_a_little)
from test_ecosystem_checkers import display  # noqa: F401  (the checkers' Xvfb fixture)

pytestmark = [pytest.mark.sumo, pytest.mark.needs("sumo")]

TRAITS = DriverTraits(reaction_time_s=3.0, offset_mps=2.5)
ADVICE_MPS = 8.0


@pytest.fixture(scope="module", autouse=True)
def _private_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("CARP_BENCH_CACHE", str(tmp_path_factory.mktemp("carp-cache")))
        yield


def short(scenario_id="carp/Ring-v0", warmup=100, horizon=100):
    """A scenario with a short warm-up and horizon (for the slow TraCI link)."""
    return get_scenario(scenario_id).replace(id="carp/ShortTest-v0", warmup_steps=warmup,
                                             horizon_steps=horizon)


def run_episode(backend, seed=0, scenario="carp/Ring-v0", **kwargs):
    """One episode with constant advice; the state of every vehicle after every step,
    warm-up included (the initial state is checked by the world's reset itself).

    Returns ``(positions, speeds, metrics)`` with ``(steps, B, N)`` arrays.
    """
    core = RingCore(scenario, backend=backend, driver_traits=TRAITS, **kwargs)
    states = []
    world_step = core.world.step

    def recording_step(next_speeds, active=None):
        world_step(next_speeds, active)
        states.append((core.world.positions_m.copy(), core.world.speeds_mps.copy()))

    core.world.step = recording_step
    try:
        B = core.batch_size
        core.reset(np.arange(B), seed + np.arange(B))
        while not core.done.all():
            commands = core.simulated_commands()
            core.set_advice(np.full((B, 1), ADVICE_MPS), ~core.done)
            core.step(commands)
        metrics = [core.episode_metrics(b)[0] for b in range(B)]
    finally:
        core.close()
    return (np.array([s[0] for s in states]), np.array([s[1] for s in states]), metrics)


def ring_distance(a, b, length):
    return np.abs((a - b + length / 2) % length - length / 2)


# ---------------------------------------------------------------------- network
@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_network_lengths_sum_exactly_and_are_cached():
    import sumolib

    from carp_bench.world.sumo_world import build_ring_network, cache_dir

    for L in (641.0, 230.0, 333.3):
        sc = get_scenario("carp/Ring22-v0").replace(ring_length_m=L, h_max_m=L)
        net = build_ring_network(sc)
        assert str(net.net_file).startswith(str(cache_dir()))
        lanes = [sumolib.net.readNet(str(net.net_file)).getEdge(e).getLanes()[0].getLength()
                 for e in net.edge_ids]
        assert list(lanes) == list(net.edge_lengths_m)
        assert sum(lanes) == L  # exactly, in floating point
        assert net.edge_offsets_m[-1] + net.edge_lengths_m[-1] == L
        mtime = net.net_file.stat().st_mtime_ns
        assert build_ring_network(sc).net_file.stat().st_mtime_ns == mtime  # reused


# ---------------------------------------------------------------------- parity
@pytest.mark.slow  # a whole episode on each of two backends
@pytest.mark.parametrize("road", ["carp/Ring-v0", "carp/Ring-v1"])
def test_parity_with_numpy_over_a_full_episode(road):
    """Same seed, constant advice, simulated driver: 3900 steps of all 40 vehicles, on
    both versions of the ring (each its own rule for the advised vehicle)."""
    x_np, v_np, m_np = run_episode("numpy", seed=3, scenario=road)
    x_sumo, v_sumo, m_sumo = run_episode("sumo", seed=3, scenario=road)
    sc = get_scenario(road)
    assert v_np.shape == v_sumo.shape == (sc.total_steps, 1, sc.num_vehicles)
    assert np.abs(v_np - v_sumo).max() < 1e-3
    assert ring_distance(x_np, x_sumo, sc.ring_length_m).max() < 1e-3
    # in fact they agree to rounding
    assert np.abs(v_np - v_sumo).max() < 1e-9
    for key in ("cf", "mu", "sigma", "system_mean_speed_mps"):
        assert abs(m_np[0][key] - m_sumo[0][key]) < 1e-3, key
    assert m_np[0]["steps"] == m_sumo[0]["steps"] == sc.horizon_steps
    assert not m_sumo[0]["collided"]
    assert np.ptp(v_sumo[-1]) > 1.0  # the traffic is not trivially uniform


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_reset_places_vehicles_exactly_and_moves_with_semi_implicit_euler():
    from carp_bench.world.sumo_world import SumoRingWorld

    sc = get_scenario("carp/Ring-v0")
    x = np.mod(np.arange(40) * 16.0 + 3.25, sc.ring_length_m)
    v = np.linspace(0.0, 12.0, 40)
    with SumoRingWorld(sc) as w:
        w.reset([0], x[None], v[None])
        np.testing.assert_array_equal(w.positions_m[0], x)
        np.testing.assert_array_equal(w.speeds_mps[0], v)
        v_next = np.full((1, 40), 10.0)
        w.step(v_next)
        np.testing.assert_allclose(w.positions_m[0], np.mod(x + 1.0, sc.ring_length_m),
                                   rtol=0, atol=1e-9)
        np.testing.assert_array_equal(w.speeds_mps, v_next)
        w.step(v_next, active=np.array([False]))  # an inactive ring does not move
        np.testing.assert_allclose(w.positions_m[0], np.mod(x + 1.0, sc.ring_length_m),
                                   rtol=0, atol=1e-9)


# ---------------------------------------------------------------------- one per process
@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_second_live_libsumo_world_is_a_clear_error():
    from carp_bench.world.sumo_world import SumoRingWorld

    sc = get_scenario("carp/Ring-v0")
    first = SumoRingWorld(sc)
    try:
        with pytest.raises(RuntimeError, match="one simulation per process.*backend='traci'"):
            SumoRingWorld(sc)
        with pytest.raises(RuntimeError, match="one simulation per process"):
            RingCore(sc, backend="sumo")
    finally:
        first.close()
    with SumoRingWorld(sc) as again:  # closing frees the slot
        again.reset([0], (np.arange(40) * 16.0)[None], np.zeros((1, 40)))


def _child_steps(queue):
    from carp_bench.world.sumo_world import SumoRingWorld

    with SumoRingWorld(get_scenario("carp/Ring-v0")) as w:
        w.reset([0], (np.arange(40) * 16.0)[None], np.zeros((1, 40)))
        w.step(np.full((1, 40), 2.0))
        queue.put(w.positions_m.copy())


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_forked_child_gets_its_own_libsumo():
    import multiprocessing

    from carp_bench.world.sumo_world import SumoRingWorld

    x = (np.arange(40) * 16.0)[None]
    with SumoRingWorld(get_scenario("carp/Ring-v0")) as parent:
        parent.reset([0], x, np.zeros((1, 40)))
        ctx = multiprocessing.get_context("fork")
        queue = ctx.Queue()
        child = ctx.Process(target=_child_steps, args=(queue,))
        child.start()
        child_x = queue.get(timeout=60)
        child.join(timeout=60)
        assert child.exitcode == 0
        np.testing.assert_allclose(child_x, x + 0.2, rtol=0, atol=1e-9)
        parent.step(np.full((1, 40), 1.0))  # the parent's simulation is untouched
        np.testing.assert_allclose(parent.positions_m, x + 0.1, rtol=0, atol=1e-9)


def test_libsumo_batch_size_above_one_is_rejected():
    with pytest.raises(ValueError, match="batch_size=2 is invalid for backend='sumo'"):
        RingCore("carp/Ring-v0", backend="sumo", batch_size=2)


# ---------------------------------------------------------------------- determinism
_DETERMINISM_SCRIPT = textwrap.dedent("""
    import hashlib, numpy as np
    from carp_bench.envs.core import RingCore
    from carp_bench.scenarios import get_scenario
    # a 100-step warm-up: the point is the equality of the two runs, not their length
    core = RingCore(get_scenario("carp/Ring-v0").replace(id="carp/ShortTest-v0",
                                                         warmup_steps=100), backend="sumo")
    core.reset([0], [11])
    digest = hashlib.sha256()
    for _ in range(200):
        commands = core.simulated_commands()
        core.set_advice(np.full((1, 1), 9.0), np.array([True]))
        core.step(commands)
        digest.update(core.world.positions_m.tobytes())
        digest.update(core.world.speeds_mps.tobytes())
    m = core.episode_metrics(0)[0]
    digest.update(repr((m["mu"], m["system_fuel_mg"])).encode())
    core.close()
    print(digest.hexdigest())
""")


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_same_seed_same_trajectory_across_processes():
    """The script's digest in this process (whose libsumo has no other simulation open:
    the tests close theirs) and in a fresh one."""
    import contextlib
    import io

    here = io.StringIO()
    with contextlib.redirect_stdout(here):
        exec(_DETERMINISM_SCRIPT, {})
    there = subprocess.run([sys.executable, "-c", _DETERMINISM_SCRIPT], check=True,
                           capture_output=True, text=True, env=dict(os.environ)).stdout
    digests = [out.strip().splitlines()[-1] for out in (here.getvalue(), there)]
    assert len(digests[0]) == 64
    assert digests[0] == digests[1]


# ---------------------------------------------------------------------- other scenario
@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_ring22_builds_and_runs_like_numpy():
    sc = short("carp/Ring22-v0", warmup=300, horizon=300)
    x_np, v_np, _ = run_episode("numpy", seed=5, scenario=sc)
    x_s, v_s, m = run_episode("sumo", seed=5, scenario=sc)
    assert v_s.shape == (600, 1, 22)
    assert ((x_s >= 0) & (x_s < 230.0)).all()
    assert np.abs(v_np - v_s).max() < 1e-9
    assert ring_distance(x_np, x_s, 230.0).max() < 1e-9
    assert m[0]["steps"] == 300 and not m[0]["collided"]


# ---------------------------------------------------------------------- emissions
@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_emissions_present_and_positive():
    sc = short(warmup=100, horizon=200)
    core = RingCore(sc, backend="sumo", driver_traits=TRAITS)
    try:
        core.reset([0], [2])
        while not core.done[0]:
            commands = core.simulated_commands()
            core.set_advice(np.full((1, 1), ADVICE_MPS), np.array([True]))
            core.step(commands)
            extra = core.world.extra_metrics()
            assert set(extra) == {"fuel_mg", "co2_mg"}
            assert extra["fuel_mg"].shape == (1, sc.num_vehicles)
            # HBEFA cuts fuel to 0 while a vehicle decelerates; never negative
            assert (extra["fuel_mg"] >= 0).all() and (extra["co2_mg"] >= 0).all()
            assert extra["fuel_mg"].sum() > 0 and extra["co2_mg"].sum() > 0
        m = core.episode_metrics(0)[0]
    finally:
        core.close()
    for key in ("system_fuel_mg", "system_co2_mg", "ego_fuel_mg", "ego_co2_mg",
                "system_fuel_per_km_mg", "ego_fuel_per_km_mg"):
        assert math.isfinite(m[key]) and m[key] > 0, key
    assert m["system_co2_mg"] > m["system_fuel_mg"]  # ~3.1 g CO2 per g petrol
    assert m["ego_fuel_mg"] < m["system_fuel_mg"]
    km = m["system_mean_speed_mps"] * sc.num_vehicles * m["steps"] * sc.step_s / 1000
    assert m["system_fuel_per_km_mg"] == pytest.approx(m["system_fuel_mg"] / km)


# ---------------------------------------------------------------------- TraCI
@pytest.mark.slow  # two SUMO processes over TraCI (whole suite, CI)
def test_traci_two_worlds_in_one_process_and_batches():
    sc = short()
    _, v_np, m_np = run_episode("numpy", seed=7, scenario=sc, batch_size=2)
    from carp_bench.world.sumo_world import TraciRingWorld

    # two single-ring TraCI worlds open and stepping side by side
    a, b = RingCore(sc, backend="traci", driver_traits=TRAITS), RingCore(
        sc, backend="traci", driver_traits=TRAITS)
    try:
        assert isinstance(a.world, TraciRingWorld)
        a.reset([0], [7])
        b.reset([0], [8])
        for _ in range(sc.horizon_steps):
            for core in (a, b):
                commands = core.simulated_commands()
                core.set_advice(np.full((1, 1), ADVICE_MPS), np.array([True]))
                core.step(commands)
        np.testing.assert_allclose(a.world.speeds_mps[0], v_np[-1, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.world.speeds_mps[0], v_np[-1, 1], rtol=0, atol=1e-9)
        assert abs(a.episode_metrics(0)[0]["cf"] - m_np[0]["cf"]) < 1e-9
    finally:
        a.close()
        b.close()
    # one TraCI world with a batch of two rings (one SUMO process per ring)
    _, v_traci, m_traci = run_episode("traci", seed=7, scenario=sc, batch_size=2)
    assert np.abs(v_traci - v_np).max() < 1e-9
    assert [m["cf"] for m in m_traci] == pytest.approx([m["cf"] for m in m_np], abs=1e-9)


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_traci_and_libsumo_coexist():
    from carp_bench.world.sumo_world import SumoRingWorld, TraciRingWorld

    sc = get_scenario("carp/Ring-v0")
    x = (np.arange(40) * 16.0)[None]
    with SumoRingWorld(sc) as s, TraciRingWorld(sc) as t:
        s.reset([0], x, np.zeros((1, 40)))
        t.reset([0], x, np.zeros((1, 40)))
        for w in (s, t):
            w.step(np.full((1, 40), 5.0))
        np.testing.assert_array_equal(s.positions_m, t.positions_m)


# ---------------------------------------------------------------------- failures, checks
@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_sumo_reports_collisions_itself():
    from carp_bench.world.sumo_world import SumoRingWorld

    sc = get_scenario("carp/Ring-v0")
    x = np.arange(40) * 16.0
    x[1] = x[0] + 6.0  # 1 m gap behind vehicle 1
    with SumoRingWorld(sc) as w:
        w.reset([0], x[None], np.zeros((1, 40)))
        assert not w.collisions()[0]
        v = np.zeros((1, 40))
        v[0, 0] = 20.0  # 2 m in one step: into vehicle 1
        w.step(v)
        assert w.sumo_collisions[0] > 0
        assert w.collisions()[0]


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_sumo_failure_raises_simulation_error_and_reset_recovers():
    from carp_bench.world.sumo_world import SumoRingWorld

    assert issubclass(SimulationError, RuntimeError)
    sc = get_scenario("carp/Ring-v0")
    x = (np.arange(40) * 16.0)[None]
    with SumoRingWorld(sc) as w:
        with pytest.raises(SimulationError, match="before a successful reset"):
            w.step(np.zeros((1, 40)))
        w.reset([0], x, np.zeros((1, 40)))
        released = np.zeros((1, 40))
        released[0, 5] = -5.0  # setSpeed(< 0) hands the vehicle back to SUMO's model
        with pytest.raises(SimulationError, match="did not apply the commanded speed of "
                                                  "vehicle 5"):
            w.step(released)
        with pytest.raises(SimulationError):
            w.step(np.zeros((1, 40)))  # the episode is over until the next reset
        w.reset([0], x, np.zeros((1, 40)))
        w.step(np.full((1, 40), 1.0))
        np.testing.assert_allclose(w.positions_m, x + 0.1, rtol=0, atol=1e-9)
        # a route that runs out: the vehicles leave the network
        w._laps = 0  # the route is the ring once ...
        w._renew_route = lambda *args: None  # ... and is not renewed
        w.reset([0], x, np.zeros((1, 40)))
        with pytest.raises(SimulationError, match="left the network"):
            for _ in range(300):
                w.step(np.full((1, 40), 30.0))


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_routes_are_renewed_so_vehicles_loop_forever():
    from carp_bench.world.sumo_world import SumoRingWorld

    sc = get_scenario("carp/Ring22-v0")
    x = np.arange(22) * 10.0
    with SumoRingWorld(sc) as w:
        w._laps = 2  # renewed after every lap instead of every 199
        w.reset([0], x[None], np.zeros((1, 22)))
        for _ in range(400):  # 1200 m: more than 5 laps of 230 m
            w.step(np.full((1, 22), 30.0))
        expected = np.mod(x + 400 * 3.0, 230.0)
        assert ring_distance(w.positions_m[0], expected, 230.0).max() < 1e-9


def test_gui_without_display_is_a_clear_error(monkeypatch):
    from carp_bench.world.sumo_world import SumoRingWorld

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display"):
        SumoRingWorld(get_scenario("carp/Ring-v0"), gui=True)


@pytest.mark.slow  # a real sumo-gui, on a display
def test_gui_runs_where_a_display_exists(display):
    """sumo-gui, on ``$DISPLAY`` or a private Xvfb (the checkers' ``display`` fixture)."""
    from carp_bench.world.sumo_world import SumoRingWorld

    if display is None and not os.environ.get("WAYLAND_DISPLAY"):
        pytest.skip("sumo-gui needs a display (no $DISPLAY, and no Xvfb to start: "
                    "apt-get install xvfb)")

    sc = short(warmup=20, horizon=50)
    world = SumoRingWorld(sc, gui=True)
    try:
        core = RingCore(sc, world=world, driver_traits=TRAITS)
        core.reset([0], [1])
        while not core.done[0]:
            commands = core.simulated_commands()
            core.set_advice(np.full((1, 1), ADVICE_MPS), np.array([True]))
            core.step(commands)
        assert core.world.gui and core.episode_metrics(0)[0]["steps"] == 50
    finally:
        world.close()


# ---------------------------------------------------------------------- vector envs
@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_async_vector_env_with_libsumo_matches_numpy():
    gymnasium = pytest.importorskip("gymnasium")
    import carp_bench  # noqa: F401  (registers the Gymnasium ids)

    if "carp/Ring-v0" not in gymnasium.registry:
        pytest.skip("the Gymnasium env carp/Ring-v0 is not registered yet")
    # a 100-step warm-up: the two steps compared are mid-episode all the same
    kwargs = dict(driver_traits=TRAITS, scenario=short(warmup=100, horizon=300))
    envs = gymnasium.make_vec("carp/Ring-v0", num_envs=2, vectorization_mode="async",
                              backend="sumo", **kwargs)
    ref = gymnasium.make_vec("carp/Ring-v0", num_envs=2, vectorization_mode="sync",
                             backend="numpy", **kwargs)
    try:
        obs, _ = envs.reset(seed=21)
        obs_ref, _ = ref.reset(seed=21)
        np.testing.assert_allclose(obs, obs_ref, rtol=0, atol=1e-6)
        for action in ([8, 10], [12, 6]):
            obs, reward, term, trunc, _ = envs.step(np.array(action))
            obs_ref, reward_ref, term_ref, trunc_ref, _ = ref.step(np.array(action))
            np.testing.assert_allclose(obs, obs_ref, rtol=0, atol=1e-6)
            np.testing.assert_allclose(reward, reward_ref, rtol=0, atol=1e-6)
            assert term.tolist() == term_ref.tolist() and trunc.tolist() == trunc_ref.tolist()
    finally:
        envs.close()
        ref.close()


def _fail_sumo_step(monkeypatch, at_call: int, message: str) -> None:
    """Make the libsumo world raise SimulationError on its ``at_call``-th step."""
    from carp_bench.world import SimulationError
    from carp_bench.world.sumo_world import SumoRingWorld

    original = SumoRingWorld.step
    calls = {"n": 0}

    def flaky(self, next_speeds, active=None):
        calls["n"] += 1
        if calls["n"] == at_call:
            raise SimulationError(message)
        return original(self, next_speeds, active)

    monkeypatch.setattr(SumoRingWorld, "step", flaky)


@pytest.mark.slow  # a real SUMO (whole suite, CI)
@pytest.mark.sumo
def test_evaluate_flags_a_failed_sumo_episode_and_goes_on(monkeypatch):
    """A SUMO failure fails that episode with the reason; the others are scored."""
    from carp_bench.evaluation import evaluate
    from carp_bench.policies import ConstantAdvice

    _fail_sumo_step(monkeypatch, 150, "vehicle v3 teleported (injected)")  # in episode 1
    short = get_scenario("carp/Ring-v0").replace(id="test/ShortSumo-v0", warmup_steps=100,
                                                 horizon_steps=200)
    res = evaluate(ConstantAdvice(8.0), short, 50, episodes=2, seed=0, backend="sumo",
                   progress=False)
    first, second = res.episodes
    assert first["status"] == "failed" and "teleported (injected)" in first["reason"]
    assert second["status"] == "ok" and second["steps"] == 200
    assert res.summary["failed"] == 1 and res.summary["episodes"] == 2
    assert res.summary["cf"]["mean"] == pytest.approx(second["cf"])


@pytest.mark.slow  # a real SUMO (whole suite, CI)
@pytest.mark.sumo
def test_penetration_sweep_reports_fuel_with_sumo(tmp_path, short_ring):
    from carp_bench.experiments.penetration import penetration_sweep, plot_sweep, summarise_sweep

    ring22 = short_ring("carp/Ring22-v0", warmup=100, horizon=200)  # looked up by id
    records = penetration_sweep(["idm"], [0.1], hold_steps=100, episodes=1, seed=0,
                                scenario=ring22.id, backend="sumo", executor="serial",
                                progress=False)
    assert records[0]["system_fuel_per_km_mg"] > 0
    rows = summarise_sweep(records, reps=50)
    assert rows[0]["system_fuel_per_km_mg_mean"] == records[0]["system_fuel_per_km_mg"]
    assert plot_sweep(rows, tmp_path / "p.png").stat().st_size > 5_000


@pytest.mark.slow  # a real SUMO (whole suite, CI)
@pytest.mark.sumo
def test_leaderboard_runner_records_a_simulator_failure_and_goes_on(monkeypatch):
    from carp_bench.leaderboard.protocol import ProtocolEpisode
    from carp_bench.leaderboard.runner import run_episodes
    from carp_bench.policies import ConstantAdvice

    _fail_sumo_step(monkeypatch, 150, "vehicle v7 left the network (injected)")  # episode 0
    short = get_scenario("carp/Ring-v0").replace(id="test/ShortSumoBoard-v0", warmup_steps=100,
                                                 horizon_steps=200)
    episodes = [ProtocolEpisode(0, 11, 2.0, 0.0), ProtocolEpisode(1, 12, 3.0, 2.5)]
    records = run_episodes(ConstantAdvice(8.0), short, 50, episodes, budget_s=5.0,
                           backend="sumo")
    assert records[0]["status"] == "failed"
    assert "simulator failed" in records[0]["reason"] and "(injected)" in records[0]["reason"]
    assert records[1]["status"] != "failed" and "cf" in records[1]


# ---------------------------------------------------------------------- several lanes
TWO_LANE = get_scenario("carp/RingTwoLane-v0")


def test_capabilities_and_the_merge_lane_is_refused():
    for name in ("sumo", "traci"):
        cls = backend_class(name)
        assert cls.max_lanes is None and not cls.supports_merge_lane
        assert cls.simulates(TWO_LANE) and cls.simulates(get_scenario("carp/Highway-v0"))
        assert name in scenario_backends("carp/RingTwoLane-v0")
        assert name not in scenario_backends("carp/Merge-v0")
    with pytest.raises(ValueError, match=r"backend='sumo' is invalid for scenario "
                                         r"'carp/Merge-v0' .*allowed: \[.*'numpy'"):
        make_world("sumo", get_scenario("carp/Merge-v0"))


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_the_network_has_the_lanes_and_the_single_lane_key_is_unchanged():
    import sumolib

    from carp_bench.world.sumo_world import _network_key, build_ring_network

    for lanes in (2, 3):
        sc = TWO_LANE.replace(num_lanes=lanes, num_vehicles=lanes * 10)
        net = build_ring_network(sc)
        read = sumolib.net.readNet(str(net.net_file))
        for edge_id, length in zip(net.edge_ids, net.edge_lengths_m):
            edge_lanes = read.getEdge(edge_id).getLanes()
            assert len(edge_lanes) == lanes
            assert [lane.getLength() for lane in edge_lanes] == [length] * lanes
        assert _network_key(sc)["lanes"] == lanes
    one = get_scenario("carp/Ring-v0")
    assert "lanes" not in _network_key(one)  # the single-lane ring keeps its cache entry
    assert build_ring_network(one).net_file != build_ring_network(TWO_LANE).net_file


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_the_gymnasium_env_runs_on_sumo_with_two_lanes():
    step_the_env_a_little(gym.make("carp/RingTwoLane-v0", backend="sumo",
                                   scenario=TWO_LANE.replace(warmup_steps=100,
                                                             horizon_steps=200)))


def _trajectory(backend: str, seed: int, steps: int, batch_size: int = 1):
    sc = TWO_LANE.replace(warmup_steps=0, horizon_steps=steps)
    core = RingCore(sc, backend=backend, num_advised=2, batch_size=batch_size)
    try:
        core.reset(np.arange(batch_size), seed + np.arange(batch_size))
        out = []
        for _ in range(steps):
            core.step(np.full((batch_size, 2), 9.0))
            w = core.world
            out.append((w.positions_m.copy(), w.speeds_mps.copy(), w.lanes.copy()))
        return out, core.world.lane_changes.copy()
    finally:
        core.close()


def _assert_same(a, b):
    for (xa, va, la), (xb, vb, lb) in zip(a, b):
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(la, lb)


@pytest.mark.slow  # an episode on each SUMO (whole suite, CI)
def test_the_same_seed_gives_the_same_episode_on_libsumo_and_traci():
    # 100 steps from the initial queues: the released queues change lanes (17 times here)
    (a, changes), (b, _) = _trajectory("sumo", 5, 100), _trajectory("sumo", 5, 100)
    assert changes[0] > 0  # the comparison covers lane changes
    _assert_same(a, b)
    # TraCI drives the same SUMO: a batch of two rings, the first with the same seed
    c, traci_changes = _trajectory("traci", 5, 100, batch_size=2)
    _assert_same(a, [(x[:1], v[:1], lane[:1]) for x, v, lane in c])
    assert traci_changes[0] == changes[0]


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_advised_vehicles_keep_their_lane_humans_change_and_nobody_collides():
    # a 20 s warm-up: the released queues change lanes in their first 10 s
    sc = TWO_LANE.replace(warmup_steps=200)
    for seed in range(2):
        core = RingCore(sc, num_advised=4, backend="sumo")
        try:
            core.reset(np.arange(1), np.array([seed]))
            w = core.world
            start = w.lanes[0, core.ego_idx[0]].copy()
            assert w.lane_changes[0] > 0  # in the warm-up
            humans = np.setdiff1d(np.arange(TWO_LANE.num_vehicles), core.ego_idx[0])
            for _ in range(300):
                core.step(np.full((1, 4), 9.0))
                assert (w.gaps_m > 0).all() and not w.sumo_collisions.any()
            np.testing.assert_array_equal(w.lanes[0, core.ego_idx[0]], start)
            assert not core.collided.any()
            assert set(np.unique(w.lanes[0, humans])) == {0, 1}
            assert (w.lanes[0] >= 0).all() and (w.lanes[0] < 2).all()
        finally:
            core.close()


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_bad_lanes_are_refused_and_lanes_are_placed_as_asked():
    N = TWO_LANE.num_vehicles
    world = make_world("sumo", TWO_LANE)
    try:
        x = np.arange(N)[None] * 7.0
        lanes = (np.arange(N) % 2)[None]
        world.reset(np.arange(1), x, np.full((1, N), 5.0), lanes=lanes,
                    lane_keeping=np.ones((1, N), dtype=bool))
        np.testing.assert_array_equal(world.lanes, lanes)
        for _ in range(20):  # nobody may change: everyone keeps its lane
            world.step(np.full((1, N), 5.0))
        np.testing.assert_array_equal(world.lanes, lanes)
        assert world.lane_changes[0] == 0
        np.testing.assert_allclose(world.positions_m, (x + 20 * 0.5) % TWO_LANE.ring_length_m)
        with pytest.raises(ValueError, match=r"lanes=\[2\] \(some of them\) is invalid; "
                                             r"allowed: ints in \[0, 2\)"):
            world.reset(np.arange(1), x, np.zeros((1, N)), lanes=np.full((1, N), 2))
    finally:
        world.close()


# ---------------------------------------------------------------------- agreement
@pytest.mark.slow
def test_sumo_lane_changes_agree_with_the_numpy_backend_where_they_do():
    """SUMO's LC2013 and the numpy world's MOBIL on carp/RingTwoLane-v0, seeds 0-3, by
    ``tests/lane_agreement.py``'s statistics: the traffic agrees within the tolerances of
    the highway-env agreement test (seed means: mean speeds within 1 m/s, spreads within
    1.5 m/s, standstill fractions within 0.12; the horizon's lane-change rates both
    below 0.3 per vehicle and minute).

    The lane-change *rate* does not: in the warm-up SUMO changes about half as often as
    MOBIL (measured 0.17 vs 0.37 changes per vehicle and minute on these seeds; 8 seeds:
    0.16 vs 0.36), outside the highway-env test's factor 2. On both nearly all of them
    come in the first 10 s, as the queues are released (seeds 0-3: numpy 190 of 197,
    SUMO 80 of 90), where LC2013 changes for speed gain only once a gain has persisted
    (its speed-gain "probability" accumulates the relative gain over time) and MOBIL at
    the first decision that pays 0.2 m/s^2; LC2013 has no "none below 1 m/s" rule
    (``LaneChangeParams.min_speed_mps``): 52 of SUMO's 90 changes were by vehicles below
    1 m/s. The parameters are SUMO's defaults, not fitted
    (``sumo_world.LC2013_PARAMS``). So the
    test asserts the difference as measured, SUMO's rate between 0.3 and 0.8 times
    numpy's, rather than a band wide enough to call it agreement."""
    seeds = np.arange(4)
    m = seed_means(lane_statistics("numpy", TWO_LANE, seeds),
                   lane_statistics("sumo", TWO_LANE, seeds))
    assert_same_traffic(m)
    assert 0.3 <= m["warm_lc_rate"][1] / m["warm_lc_rate"][0] <= 0.8, m


@pytest.mark.slow
def test_sumo_agrees_with_the_numpy_backend_on_three_lanes():
    """carp/Highway-v0 (180 vehicles, 3 lanes, 1000 m), seeds 0-3, by the same
    tolerances: measured mean speeds 8.27 vs 7.91 m/s over the horizon, spreads 5.09 vs
    6.03 m/s, standstill 0.097 vs 0.170 (SUMO's traffic a little more stop-and-go here,
    inside the two-lane ring's tolerances). The warm-up's lane-change rate differs as on
    the ring, SUMO's 0.35 times numpy's (0.172 vs 0.488), so the band of the ring's test;
    the one advised vehicle of version 0 keeps its lane (lane-change mode 0)."""
    ref, sumo = (lane_statistics(b, get_scenario("carp/Highway-v0"), np.arange(4))
                 for b in ("numpy", "sumo"))
    m = seed_means(ref, sumo)
    assert_same_traffic(m)
    assert 0.3 <= m["warm_lc_rate"][1] / m["warm_lc_rate"][0] <= 0.8, m
    assert_advised_keep_lanes(sumo)


#: Shares the module fixture of carp/RingTwoLane-v1 (one worker computes it; libsumo's
#: one simulation per process is free again after each seed: each world is closed).
SHARES_RING_V1 = pytest.mark.xdist_group("sumo-ring-v1")


@pytest.fixture(scope="module")
def ring_v1_stats():
    """``{backend: statistics}`` of carp/RingTwoLane-v1 (18 advised vehicles held at
    9 m/s), seeds 0-5, on numpy and libsumo."""
    sc = get_scenario("carp/RingTwoLane-v1")
    return {b: lane_statistics(b, sc, np.arange(6)) for b in ("numpy", "sumo")}


@pytest.mark.slow
@SHARES_RING_V1
def test_sumo_agrees_with_the_numpy_backend_on_version_1(ring_v1_stats):
    """carp/RingTwoLane-v1 (advised vehicles drive the humans' IDM and change lanes):
    speeds, spreads and standstill within the tolerances. Lane changes: as on version 0
    LC2013 changes less than MOBIL, in the warm-up (measured 0.159 vs 0.366 per vehicle
    and minute) and over the horizon (0.091 vs 0.311), where on version 1 MOBIL's rate is
    not "rare": the 18 advised vehicles drive IDM toward the advice, 9 m/s, instead of the
    humans' 30 m/s, and the humans behind them overtake (numpy, 8 seeds: 0.295; 0.011
    with the advice at 30 m/s). So both rates are asserted as measured, SUMO's between
    0.2 and 0.8 times numpy's, not called agreement."""
    m = seed_means(ring_v1_stats["numpy"], ring_v1_stats["sumo"])
    assert_same_traffic(m, horizon_lc_below=None)
    assert_ratios(m, warm_lc_rate=(0.3, 0.8), lc_rate=(0.2, 0.8))


@pytest.mark.slow
@SHARES_RING_V1
def test_advised_vehicles_change_lanes_on_version_1_in_sumo(ring_v1_stats):
    """The core's all-False ``lane_keeping`` of version 1 reaches SUMO: advised vehicles
    get the humans' lane-change mode, and LC2013 moves them, less often than numpy's
    MOBIL as it does the humans (measured: 26 % vs 41 % of them in another lane after
    the warm-up)."""
    assert_advised_change_lanes(ring_v1_stats["numpy"], ring_v1_stats["sumo"], (0.3, 1.0))

"""carp-bench beside its peers, timed in one run on this machine, with ratios.

Each figure is the best of ``--repeats`` timings (the machine is shared, so the best is
the least disturbed), and every ratio divides two figures of the same run:

* ``kernel``: a bare numpy IDM kernel of the same ring (the same IDM, noise and
  semi-implicit Euler update, noise drawn in blocks as the world does; no driver, no
  safety rule, no scoring), f64, B = 1 and 1024 rings; the floor of what numpy can do.
* ``world``: ``RingCore.run_hold`` (what every view asks for): IDM humans, noise, the
  simulated driver, the safety rule, the update and the running sums; the ``numba``
  backend (the compiled execution, the default) and numpy (the reference).
* ``world/step``: ``RingCore.step`` one simulation step per call (what the PettingZoo view
  asks for) with the simulated drivers' commands, numpy and numba (a compiled step).
* ``gymnasium`` / ``vector`` / ``pettingzoo``: the views over the same world, ratio to
  the world they wrap (same backend, same B). Each view and its world are built once,
  started at the same step with the same seeds, and timed in alternate windows
  (``view_over_world``): both sides of a window pair do the same steps and the same noise
  draws, so the ratio (the median over the pairs) is the view's own cost, and the rate is
  the view's best window.
* ``carp/Highway-v0``: one whole episode on the default backend, numpy and libsumo, and
  the env's share of RP training there, with what its world cost a vehicle-step and
  what the target's share would let it cost (``share_budget``) (the issue targets of the
  default backend are printed last, each with its figure; ``--highway-only``: just these).
* ``libsumo`` / ``traci``: SUMO moving the same ring (the ``sumo`` / ``traci`` backends'
  ``world.step`` with given speeds, then the gaps), one ring; and one whole episode
  (reset + 900 warm-up + 3000 steps, constant advice) through ``gymnasium.make`` on each
  backend.
* ``highway-fast-v0``: highway-env's fast config (20 vehicles, 3 lanes, 5 Hz simulation,
  1 Hz policy), steps/s and simulated seconds per wall second with the IDLE action.
* ``training``: advisor decisions/s through the SB3 VecEnv (``RingVecEnv``) at 64 rings,
  PCP and RP heads; the env's share of an RP training run (its recipe: PPO + gSDE)'s wall
  time over ``--train-updates`` updates of 64 rings x 60 holds after one untimed update
  (the steady state of a long run), twice: from cProfile (which inflates Python-heavy
  parts) and from ``time.perf_counter`` around the VecEnv's calls (no profiler), each
  with the breakdown, and on the default backend what its world cost a vehicle-step
  (``share_budget``) (``--training-only``: just these).
* ``leaderboard``: wall time of ``carp-bench submit --builtin osl`` (the whole protocol,
  fresh process) into a temporary directory (``--no-submit`` skips it).

Usage: python benchmarks/bench_peers.py [--quick] [--repeats N] [--no-submit] [--training-only]
Needs: carp-bench[sumo,train,fast,bench] (numba, SUMO wheels, highway-env).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import carp_bench
from carp_bench.envs.core import RingCore
from carp_bench.envs.kernel import default_threads
from carp_bench.envs.gym_env import RingAdvisorEnv, RingAdvisorVectorEnv
from carp_bench.scenarios import get_scenario
from carp_bench.world import DEFAULT_BACKEND

sys.path.insert(0, str(Path(__file__).parent))
from bench_envs import _timed  # noqa: E402  (the same timing loop for every benchmark)

RING = get_scenario("carp/Ring-v0")
N = RING.num_vehicles


def timing(B: int):
    """The ring without warm-up and with a horizon long enough for the timing (the
    per-step work is the same); the advised speeds' log is (horizon, B), so it shrinks
    with B."""
    return RING.replace(id="bench/Peers-v0", warmup_steps=0,
                        horizon_steps=max(50_000, 20_000_000 // B))


TIMING = timing(1)
HOLD = 50


def best(fn, repeats: int) -> float:
    """The best (highest) of ``repeats`` rates."""
    return max(fn() for _ in range(repeats))


def paired(fa, fb, repeats: int) -> tuple[float, float]:
    """The best of ``repeats`` rates of each, timed alternately (a, b, a, b, ...) so that
    a change in the machine's load hits both sides of a ratio alike."""
    a, b = [], []
    for _ in range(repeats):
        a.append(fa())
        b.append(fb())
    return max(a), max(b)


def alternate(fa, fb, calls: int, rounds: int) -> tuple[np.ndarray, np.ndarray]:
    """Seconds of ``calls`` calls of ``fa`` and of ``fb``, in ``rounds`` windows timed
    alternately (a, b, a, b, ...), after one untimed window of each."""
    ta, tb = [], []
    for i in range(rounds + 1):
        for f, times in ((fa, ta), (fb, tb)):
            start = time.perf_counter()
            for _ in range(calls):
                f()
            if i:
                times.append(time.perf_counter() - start)
    return np.array(ta), np.array(tb)


def view_over_world(world_call, view_call, calls: int, rounds: int,
                    ring_steps: int) -> tuple[float, float, float]:
    """(world, view, ratio) of a view and the world it wraps, each built once and started
    at the same step: ring-steps/s of each side's best window (``ring_steps`` per call),
    and the median over the windows of the world's time / the view's time in the same
    window pair. The two sides of a pair do the same steps and the same noise draws (in
    phase, each ring drawing its block every 256 steps) one after the other, so a pair's
    ratio is the view's overhead alone, and the median keeps a window the machine
    disturbed from deciding it."""
    tw, tv = alternate(world_call, view_call, calls, rounds)
    per = ring_steps * calls
    return per / tw.min(), per / tv.min(), float(np.median(tw / tv))


# --------------------------------------------------------------------------- kernel
def bare_kernel(B: int, seconds: float, dtype=np.float64) -> float:
    """Ring-steps/s of a bare numpy IDM ring: the same maths as the world's humans."""
    sc, p = RING, RING.idm
    L, length, dt = sc.ring_length_m, sc.vehicle_length_m, sc.step_s
    rng = np.random.default_rng(0)
    x = np.tile(np.arange(N) * (L / N), (B, 1)).astype(dtype)
    v = np.zeros((B, N), dtype)
    noise = np.zeros((B, 256, N), dtype)
    two_sqrt_ab = 2.0 * np.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)
    t = [0]

    def one():
        j = t[0] % 256
        if j == 0:
            noise[...] = rng.standard_normal((B, 256, N))
        t[0] += 1
        lead_x = np.concatenate((x[:, 1:], x[:, :1]), axis=1)
        gap = np.mod(lead_x - x, L) - length
        lead_v = np.concatenate((v[:, 1:], v[:, :1]), axis=1)
        s_star = p.min_gap_m + np.maximum(0.0, v * p.time_headway_s
                                          + v * (v - lead_v) / two_sqrt_ab)
        r = v / p.desired_speed_mps
        r = r * r
        inter = s_star / np.maximum(gap, 1e-3)
        a = p.max_accel_mps2 * (1.0 - r * r - inter * inter)
        np.maximum(0.0, v + (a + sc.accel_noise_std_mps2 * noise[:, j]) * dt, out=v)
        x[...] = np.mod(x + v * dt, L)

    elapsed, calls = _timed(one, seconds)
    return B * calls / elapsed


# --------------------------------------------------------------------------- world, views
def world_hold(B: int, seconds: float, backend: str = "numpy") -> float:
    core = RingCore(timing(B), batch_size=B, backend=backend)
    core.reset(np.arange(B), np.arange(B))
    advice = np.full((B, 1), 8.0)
    elapsed, calls = _timed(lambda: core.run_hold(advice), seconds)
    assert not core.done.any(), "horizon too short for the timing"
    return B * HOLD * calls / elapsed


def gym_view_call(B: int, backend: str = "numpy"):
    """(the env, one ``step`` of it): the Gymnasium view of B rings (B = 1:
    ``RingAdvisorEnv``; B > 1: the vector env), reset with episode seeds 0 .. B - 1."""
    if B == 1:
        env = RingAdvisorEnv(TIMING, hold_steps=HOLD, backend=backend)
        env.reset(seed=0)
        return env, lambda: env.step(8)
    env = RingAdvisorVectorEnv(num_envs=B, scenario=timing(B), hold_steps=HOLD, backend=backend)
    env.reset(seed=0)  # env i: seed i
    actions = np.full(B, 8)
    return env, lambda: env.step(actions)


def gym_view(B: int, seconds: float, backend: str = "numpy") -> float:
    env, one = gym_view_call(B, backend)
    elapsed, calls = _timed(one, seconds)
    assert not env.unwrapped.core.done.any(), "horizon too short for the timing"
    return B * HOLD * calls / elapsed


def world_and_view_calls(B: int, backend: str):
    """One ``RingCore.run_hold`` call of a world and one ``step`` of the Gymnasium view
    (:func:`gym_view_call`) on the same rings, both at step 0 with seeds 0 .. B - 1."""
    core = RingCore(timing(B), batch_size=B, backend=backend)
    core.reset(np.arange(B), np.arange(B))
    advice = np.full((B, 1), 8.0)
    return (lambda: core.run_hold(advice)), gym_view_call(B, backend)[1]


def world_step_and_pettingzoo_calls(backend: str = "numpy"):
    """(world, view, env): one ``RingCore.step`` with the simulated drivers (advice set at
    each hold boundary, as the view's advisor gives it), one step of the PettingZoo view
    ``env`` with the simulated-driver policy object, on the same ring from step 0."""
    core = RingCore(TIMING, hold_steps=HOLD, backend=backend)
    core.reset([0], [0])
    advice, ring = np.full((1, 1), 8.0), np.ones(1, bool)
    env = carp_bench.parallel_env(TIMING, hold_steps=HOLD, backend=backend)
    obs = [env.reset(seed=0)[0]]
    driver = env.simulated_driver("driver_0")

    def world():
        if core.t.item(0) % HOLD == 0:
            core.set_advice(advice, ring)
        core.step(core.simulated_commands())

    def view():
        obs[0] = env.step({"advisor_0": 8, "driver_0": driver(obs[0]["driver_0"])})[0]

    return world, view, env


def episode_time(backend: str = "numpy", scenario: str = RING.id) -> float:
    """Wall time [s] of one whole episode (seed 0) through gymnasium.make."""
    env = gym.make(scenario, backend=backend)
    try:
        start = time.perf_counter()
        env.reset(seed=0)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(8)
            done = term or trunc
        return time.perf_counter() - start
    finally:
        env.close()


# --------------------------------------------------------------------------- peers
def sumo_world(backend: str, seconds: float) -> float:
    from bench_sumo import bench_world
    return bench_world(backend, RING, seconds)


def highway(seconds: float) -> tuple[float, float]:
    """highway-fast-v0 env steps/s and simulated seconds per wall second."""
    # its config: simulation_frequency 5 Hz, policy_frequency 1 Hz, 20 vehicles
    import highway_env  # noqa: F401
    gym.register_envs(highway_env)
    env = gym.make("highway-fast-v0")
    env.reset(seed=0)
    idle = 1  # DiscreteMetaAction: IDLE

    def one():
        _, _, term, trunc, _ = env.step(idle)
        if term or trunc:
            env.reset()

    elapsed, calls = _timed(one, seconds)
    rate = calls / elapsed
    return rate, rate / env.unwrapped.config["policy_frequency"]


# --------------------------------------------------------------------------- training
def _rp_env(num_envs: int, backend: str, scenario: str = RING.id, recipe=None):
    """RP's training VecEnv as ``train_rl`` builds it, on ``backend``: RP's recipe with
    ``num_envs`` rings on ``scenario``, or the ResidualConfig ``recipe`` (a shipped
    advisor's, :func:`shipped_recipe`)."""
    from dataclasses import replace

    from carp_bench.training.configs import ResidualConfig
    from carp_bench.training.rl import make_env
    if recipe is None:
        recipe = ResidualConfig(scenario=scenario, hold_steps=HOLD, num_envs=num_envs)
    cfg = replace(recipe, backend=backend)
    return cfg, make_env(cfg)


#: The penetration task whose training share is shown beside Highway-v0's, and the
#: shipped advisor whose recipe it trains with (8 rings of 9 advised vehicles).
TASK, TASK_ADVISOR = "carp/Highway-v1", "rp-own"


def shipped_recipe(scenario: str = TASK, advisor: str = TASK_ADVISOR):
    """The ResidualConfig a shipped road-trained advisor was trained with (its committed
    ``config.json``), but for its base: a constant-advice PCP there, the default base here
    (a trained PCP, which costs at least as much a decision)."""
    import json
    from dataclasses import replace

    from carp_bench.training.configs import ResidualConfig, config_from_dict
    root = Path(__file__).resolve().parents[1] / "leaderboards" / "submissions"
    config = json.loads((root / scenario / advisor / f"d{HOLD}" / "config.json").read_text())
    return replace(config_from_dict(ResidualConfig, config), base_path=None)


def vec_decisions(head: str, seconds: float, backend: str) -> float:
    from carp_bench.training.vec_env import RingVecEnv
    if head == "pcp":
        env = RingVecEnv(64, hold_steps=HOLD, backend=backend)
    else:
        env = _rp_env(64, backend)[1]
    env.reset()
    env.action_space.seed(0)
    actions = [np.stack([env.action_space.sample() for _ in range(64)]) for _ in range(256)]
    i = [0]

    def one():
        env.step(actions[i[0] % 256])
        i[0] += 1

    elapsed, calls = _timed(one, seconds)
    return 64 * calls / elapsed


def _rp_model(backend: str, scenario: str = RING.id, recipe=None):
    """RP's training env (64 rings, or ``recipe``'s) and its recipe's model, as
    ``train_rl`` builds them, after one update (untimed: the numba kernels compiled, the
    first episodes started, as in the steady state of a long run); and the decisions of
    one PPO update (one episode of every advised vehicle of every ring). Continue with
    ``model.learn(..., reset_num_timesteps=False)``."""
    from carp_bench.training.rl import _model, _ScaledReward, quiet_logger
    cfg, env = _rp_env(64, backend, scenario, recipe)
    per_update = get_scenario(cfg.scenario).holds(cfg.hold_steps) * env.num_envs
    wrapped = _ScaledReward(env, cfg.reward_scale)
    model = _model(cfg, wrapped, None)
    quiet_logger(model)  # as train_rl does
    model.learn(total_timesteps=per_update)
    return cfg, env, model, per_update


def training_timers(updates: int, backend: str, scenario: str = RING.id,
                    recipe=None) -> dict:
    """The env's share of an RP training run's wall time without a profiler:
    ``time.perf_counter`` around the VecEnv's ``reset`` and ``step_wait`` (and, inside
    them, the world's holds, the resets and the observations) while ``model.learn`` runs."""
    cfg, env, model, per_update = _rp_model(backend, scenario, recipe)
    spent: dict[str, float] = {}

    def timed(obj, name: str, part: str) -> None:
        fn = getattr(obj, name)

        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[part] = spent.get(part, 0.0) + time.perf_counter() - start

        setattr(obj, name, wrapper)

    timed(env, "_run_hold", "env: world (RingCore.run_hold)")  # whichever core is on
    timed(env, "_reset_rings", "env: resets (warm-up)")
    timed(env, "_observe", "env: observations (base PCP, observer)")
    timed(env, "step_wait", "env: step_wait")
    timed(env, "reset", "env: reset")
    timed(model.policy, "forward", "SB3: rollout policy (obs_as_tensor, forward)")
    timed(model, "train", f"SB3: {cfg.algo.upper()} update (train)")
    start = time.perf_counter()
    model.learn(total_timesteps=updates * per_update, reset_num_timesteps=False)
    wall = time.perf_counter() - start
    env.close()  # its next episodes' background job ends here, not in the next timing
    spent["env: all (VecEnv.reset + step_wait)"] = (spent.pop("env: step_wait", 0.0)
                                                    + spent.pop("env: reset", 0.0))
    first = ["env: world (RingCore.run_hold)", "env: resets (warm-up)",
             "env: observations (base PCP, observer)", "env: all (VecEnv.reset + step_wait)",
             "SB3: rollout policy (obs_as_tensor, forward)"]
    parts = {name: spent.pop(name, 0.0) for name in first}
    parts.update(spent)  # the update
    # the holds' vehicle-steps (a ring's hold serves its advised vehicles' decisions)
    ring_holds = updates * per_update * cfg.num_envs // env.num_envs
    vehicle_steps = ring_holds * cfg.hold_steps * get_scenario(cfg.scenario).num_vehicles
    return {"wall_s": wall, "parts": parts, "decisions": updates * per_update,
            "vehicle_steps": vehicle_steps}


def training_profile(updates: int, backend: str, scenario: str = RING.id,
                     recipe=None) -> dict:
    """cProfile an RP training run (its recipe's learner, 64 rings, or ``recipe``'s); the
    env's share of its wall time."""
    cfg, env, model, per_update = _rp_model(backend, scenario, recipe)
    prof = cProfile.Profile()
    start = time.perf_counter()
    prof.enable()
    model.learn(total_timesteps=updates * per_update, reset_num_timesteps=False)
    prof.disable()
    wall = time.perf_counter() - start
    env.close()
    stats = pstats.Stats(prof)

    def cum(file_part: str, func: str) -> float:
        return sum(v[3] for k, v in stats.stats.items()
                   if k[2] == func and file_part in k[0])

    parts = {
        "env: world (RingCore.run_hold)": cum("envs/core.py", "run_hold"),
        "env: resets (warm-up)": cum("training/vec_env.py", "_reset_rings"),
        "env: observations (base PCP, observer)": cum("training/vec_env.py", "_observe"),
        "env: all (VecEnv.reset + step_wait)": cum("training/vec_env.py", "step_wait")
        + cum("training/vec_env.py", "reset"),
        "SB3: rollout policy (obs_as_tensor, forward)": cum("policies.py", "forward"),
        f"SB3: {cfg.algo.upper()} update (train)": cum(f"{cfg.algo}.py", "train"),
    }
    return {"wall_s": wall, "parts": parts, "decisions": updates * per_update}


def training_shares(updates: int, scenario: str = RING.id,
                    backends=("numpy", DEFAULT_BACKEND), recipe=None,
                    recipe_name: str = "") -> tuple[dict, dict | None]:
    """Print the env's share of an RP training run on ``scenario`` (RP's recipe, 64
    rings; or ``recipe``, named ``recipe_name``), with cProfile and with timers only;
    returns the shares by (backend, how), and the default backend's timers run (None
    without it)."""
    shares, timers = {}, None
    what = f"{scenario}{f' ({recipe_name})' if recipe_name else ''}"
    for backend in backends:
        for how, measure in (("cProfile on", training_profile), ("timers, no profiler",
                                                                 training_timers)):
            prof = measure(updates, backend, scenario, recipe)
            wall = prof["wall_s"]
            env_all = prof["parts"]["env: all (VecEnv.reset + step_wait)"]
            shares[backend, how] = env_all / wall
            REPORT.line([f"RP training on {what}, {_label(backend)} ({how})",
                         f"{prof['decisions']:,} decisions in {wall:.1f} s",
                         f"env share {env_all / wall:.0%}"])
            REPORT.training.append((f"{what}, {_label(backend)}, {how}", prof))
            for name, value in prof["parts"].items():
                print(f"    {name:<46} {value:7.2f} s {value / wall:6.0%}")
            if how.startswith("timers") and backend == DEFAULT_BACKEND:
                timers = prof
    return shares, timers


def share_budget(prof: dict, line: float = 0.25) -> None:
    """Print, from a ``training_timers`` run, what its world cost a vehicle-step of its
    holds (wall time, on the threads it ran on) and what the env's share ``line`` would
    let it cost, everything else of the run (the rest of the env, SB3) as it was."""
    env = prof["parts"]["env: all (VecEnv.reset + step_wait)"]
    world = prof["parts"]["env: world (RingCore.run_hold)"]
    rest = prof["wall_s"] - env
    allowed = line / (1.0 - line) * rest - (env - world)  # the world's seconds at the line
    steps = prof["vehicle_steps"]
    have = world / steps * 1e9
    allows = allowed / steps * 1e9
    need = ("nothing" if allowed <= 0 else f"{allows:.1f} ns"
            + (f": {have / allows:.1f}x less than it costs" if have > allows else ""))
    REPORT.line([f"... its world, a vehicle-step ({steps / 1e6:.0f} M in its holds, "
                 f"{default_threads()} threads)", f"{have:.1f} ns",
                 f"a share of {line:.0%} allows {need}"], indent=1)


def _label(backend: str) -> str:
    return f"{backend} (default)" if backend == DEFAULT_BACKEND else backend


def submit_time() -> float:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "carp_bench", "submit", "--builtin", "osl",
                        "--leaderboard-dir", tmp, "--no-progress", "--no-render"],
                       check=True, env=env, cwd=tmp, stdout=subprocess.DEVNULL)
        return time.perf_counter() - start


# --------------------------------------------------------------------------- the report
class Report:
    """What a run prints, kept as data for ``--json`` (the docs' performance page is made
    from that file, not typed): sections of rows of cells, the targets, the training
    breakdowns."""

    def __init__(self) -> None:
        self.sections: list[dict] = []
        self.targets: list[list[str]] = []
        self.training: list[tuple[str, dict]] = []

    def title(self, text: str) -> None:
        print(text, flush=True)
        self.sections.append({"title": text, "rows": []})

    def line(self, cells: list[str], indent: int = 0, text: str | None = None) -> None:
        """Print ``text`` (default: the cells, aligned) and keep the cells."""
        if text is None:
            name, *rest = cells
            text = f"  {'  ' * indent}{name:<{44 - 2 * indent}} " + " ".join(
                f"{c:>14}" if i == 0 else c for i, c in enumerate(rest))
        print(text, flush=True)
        if not self.sections:
            self.sections.append({"title": "", "rows": []})
        self.sections[-1]["rows"].append({"indent": indent, "cells": cells})

    def as_json(self, command: str) -> dict:
        import platform
        import subprocess as sp

        import numba

        commit = sp.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                        text=True, cwd=Path(__file__).parent).stdout.strip() or "unknown"
        columns = ["part"] + [label for label, _ in self.training]
        parts: dict[str, list[str]] = {}
        walls = []
        for _, prof in self.training:
            walls.append(f"{prof['wall_s']:.1f} s ({prof['decisions']:,} decisions)")
            for name, value in prof["parts"].items():
                parts.setdefault(name, []).append(f"{value:.2f} s ({value / prof['wall_s']:.0%})")
        return {
            "about": "Figures of python benchmarks/bench_peers.py (one run; B = rings; "
                     "ring-steps/s = rings x 0.1 s steps per second), the issue targets of "
                     "the default backend checked against them, and the training "
                     "breakdowns (RP with its recipe, 64 rings; on carp/Highway-v1 also with "
                     "the shipped rp-own's recipe). Written by the script "
                     "(--json), not typed.",
            "measured": time.strftime("%Y-%m-%d"),
            "commit": commit,
            "machine": (f"{os.cpu_count()} CPU cores, {platform.system()} "
                        f"{platform.machine()}, Python {platform.python_version()}, numpy "
                        f"{np.__version__}, numba {numba.__version__}"),
            "command": command,
            "bench_peers": self.sections,
            "targets": {"columns": ["target", "figure (this run)", "holds?"],
                        "rows": self.targets},
            "training_profile": {"command": command, "columns": columns,
                                 "rows": [["wall time"] + walls]
                                 + [[name] + values for name, values in parts.items()]},
        }


REPORT = Report()


# --------------------------------------------------------------------------- roads of lanes
HIGHWAY = "carp/Highway-v0"


def highway_figures(repeats: int, train_updates: int) -> dict:
    """carp/Highway-v0: one whole episode on the default backend, on numpy and on libsumo
    (the same road: 180 vehicles, 3 lanes, lane changes), best of ``repeats`` taken in
    turn; and the env's share of RP training there on the default backend."""
    sc = get_scenario(HIGHWAY)
    REPORT.title(f"{HIGHWAY}: {sc.num_vehicles} vehicles, {sc.num_lanes} lanes, "
                 f"{sc.ring_length_m:g} m; one whole episode (reset, {sc.warmup_steps} "
                 f"warm-up + {sc.horizon_steps} steps) via gymnasium.make, seconds")
    times = {b: float("inf") for b in (DEFAULT_BACKEND, "numpy", "sumo")}
    for _ in range(repeats):
        for b in times:
            times[b] = min(times[b], episode_time(b, HIGHWAY))
    for b, t in times.items():
        REPORT.line([f"episode, backend={_label(b)}", f"{t:.3f} s",
                     f"{times['numpy'] / t:.2f}x numpy's, {times['sumo'] / t:.2f}x libsumo's"])
    shares, timers = training_shares(train_updates, HIGHWAY, backends=(DEFAULT_BACKEND,))
    share_budget(timers)
    # beside it, not a target: a penetration task's training, with its shipped advisor's
    # recipe (fewer rings of more advised vehicles: the world's steps serve more decisions)
    recipe = shipped_recipe()
    rings, k = recipe.num_envs, recipe.train_num_advised
    training_shares(train_updates, TASK, backends=(DEFAULT_BACKEND,), recipe=recipe,
                    recipe_name=f"{TASK_ADVISOR}'s recipe: {rings} rings of {k} advised")
    return {"highway_numpy": times["numpy"] / times[DEFAULT_BACKEND],
            "highway_sumo": times["sumo"] / times[DEFAULT_BACKEND],
            "highway_share": max(shares.values())}


#: (key, what, the line, whether the figure must be at least it): issue targets
TARGETS = [
    ("ring_episode", "one Ring-v0 episode vs the libsumo loop of the ring", 50.0, True),
    ("batch", "1024 rings vs the bare f64 numpy kernel", 1.0, True),
    ("highway_numpy", "one Highway-v0 episode vs the numpy backend", 20.0, True),
    ("highway_sumo", "one Highway-v0 episode vs libsumo, the same road", 10.0, True),
    ("highway_share", "env share of RP training on Highway-v0 (the larger)", 0.25, False),
]


def print_targets(figures: dict) -> None:
    """The targets of the default backend, each with its figure of this run."""
    print(f"targets, on the default backend ({DEFAULT_BACKEND}), this run")
    for key, what, line, at_least in TARGETS:
        if key not in figures:
            continue
        value = figures[key]
        met = value >= line if at_least else value <= line
        shown = f"{value:.0%}" if key.endswith("share") else f"{value:.2f}x"
        need = (f">= {line:g}x" if at_least else f"<= {line:.0%}")
        print(f"  {what:<56} {shown:>9}  (target {need}: {'met' if met else 'MISSED'})")
        REPORT.targets.append([f"{what} {need.replace('>=', '≥').replace('<=', '≤')}",
                               f"{shown} ({_label(DEFAULT_BACKEND)})",
                               "yes" if met else "no"])


# --------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter measurements")
    parser.add_argument("--repeats", type=int, default=3, help="timings per figure (best)")
    parser.add_argument("--train-updates", type=int, default=2)
    parser.add_argument("--no-submit", action="store_true", help="skip the leaderboard run")
    parser.add_argument("--training-only", action="store_true",
                        help="only the env's share of an RP training run")
    parser.add_argument("--highway-only", action="store_true",
                        help="only the carp/Highway-v0 figures and their targets")
    parser.add_argument("--json", type=Path, default=None,
                        help="also write the figures to this file (docs/data/performance.json "
                             "is the docs' performance page)")
    args = parser.parse_args()
    try:
        run(args)
    finally:
        if args.json is not None and REPORT.sections:
            import json
            args.json.write_text(json.dumps(REPORT.as_json(
                "python benchmarks/bench_peers.py " + " ".join(sys.argv[1:])), indent=1,
                ensure_ascii=False) + "\n")
            print(f"wrote {args.json}")


def run(args) -> None:
    if args.training_only:
        world_hold(1, 0.01, "numba")  # compile / load the numba kernel
        share_budget(training_shares(args.train_updates)[1])
        return
    if args.highway_only:
        episode_time(DEFAULT_BACKEND, HIGHWAY)  # compile / load the kernel
        print_targets(highway_figures(args.repeats, args.train_updates))
        return
    s = base_s = 0.3 if args.quick else 1.0
    R = args.repeats
    # compile / load the numba kernel before timing
    world_hold(1, 0.01, "numba")

    print(f"carp/Ring-v0: {N} vehicles on {RING.ring_length_m} m; hold {HOLD} steps; "
          f"best of {R}; one run, one machine ({os.cpu_count()} cores)")

    def row(name: str, value: float, unit: str, ref: float | None = None, ref_name: str = ""):
        indent = len(name) - len(name.lstrip())
        cells = [name.strip(), f"{value:,.0f} {unit}"]
        if ref:
            cells.append(f"{value / ref:.2f}x {ref_name}")
        REPORT.line(cells, indent // 2)

    def view_row(name: str, value: float, unit: str, ratio: float, ref_name: str):
        # a view's rate (its best window) and its median window-pair ratio to its world
        # (three decimals: the targets' lines are at 0.85 and 0.95)
        REPORT.line([name, f"{value:,.0f} {unit}", f"{ratio:.3f}x {ref_name} (paired)"])

    REPORT.title("one ring (B = 1), ring-steps/s")
    libsumo, kernel1 = paired(lambda: sumo_world("sumo", s), lambda: bare_kernel(1, s), R)
    traci = best(lambda: sumo_world("traci", s), R)
    w1, w1n = paired(lambda: world_hold(1, s), lambda: world_hold(1, s, "numba"), R)
    row("bare numpy IDM kernel f64", kernel1, "ring-steps/s", libsumo, "libsumo")
    row("libsumo (SUMO moves the ring)", libsumo, "ring-steps/s")
    row("TraCI (SUMO moves the ring)", traci, "ring-steps/s", libsumo, "libsumo")
    row("world with drivers, numpy", w1, "ring-steps/s", libsumo, "libsumo")
    row("world with drivers, numba (default)", w1n, "ring-steps/s", libsumo, "libsumo")
    row("  ... numba vs bare numpy kernel", w1n, "ring-steps/s", kernel1, "kernel")
    # the views: each beside its own world, in alternate windows of the same steps
    # (view_over_world); the ratio is the median of the window pairs'
    for backend in ("numpy", "numba"):
        calls = 128 if backend == "numba" else 16  # holds per window: ~10 ms / ~0.1 s
        _, g, ratio = view_over_world(*world_and_view_calls(1, backend), calls, 5 * R, HOLD)
        view_row(f"Gymnasium view, {_label(backend)}", g, "ring-steps/s", ratio, "its world")
    for backend in ("numpy", "numba"):
        ws, pz, ratio = view_over_world(*world_step_and_pettingzoo_calls(backend)[:2], 800,
                                        5 * R, 1)
        row(f"world one step per call, {_label(backend)}", ws, "ring-steps/s", libsumo, "libsumo")
        view_row(f"PettingZoo view (one step per call), {_label(backend)}", pz, "ring-steps/s",
                 ratio, "world/step")

    REPORT.title("batches, vehicle-steps/s")
    for B in (64, 1024):
        # noise is drawn every 256 steps (5 holds): long windows average over the draws
        s = (1 if B == 64 else 3) * base_s
        k, wn = paired(lambda: bare_kernel(B, s), lambda: world_hold(B, s), R)
        wb = best(lambda: world_hold(B, s, "numba"), R)
        row(f"B={B} bare numpy IDM kernel f64", k * N, "veh-steps/s")
        row(f"B={B} world, numpy", wn * N, "veh-steps/s", k * N, "kernel")
        row(f"B={B} world, numba (default)", wb * N, "veh-steps/s", k * N, "kernel")
        if B == 1024:
            batch_ratio = wb / k
        for backend in ("numpy", "numba"):
            calls, rounds = 16, (5 if B == 64 else 2) * R  # holds per window, windows
            _, v, ratio = view_over_world(*world_and_view_calls(B, backend), calls, rounds,
                                          B * HOLD)
            view_row(f"B={B} vector env, {_label(backend)}", v * N, "veh-steps/s", ratio, "its world")

    s = base_s
    REPORT.title("one whole episode (reset, 900 warm-up + 3000 steps) via gymnasium.make, "
                 "seconds")
    times = {b: float("inf") for b in ("numpy", "numba", "sumo", "traci")}
    for _ in range(R):  # alternately, as paired() does
        for b in times:
            times[b] = min(times[b], episode_time(b))
    loop = RING.total_steps / libsumo  # libsumo moving the same ring as many steps
    for b, t in times.items():
        REPORT.line([f"episode, backend={_label(b)}", f"{t:.3f} s",
                     f"{times['sumo'] / t:.2f}x libsumo's episode, {loop / t:.2f}x the "
                     "libsumo loop"])
    targets = {"ring_episode": loop / times[DEFAULT_BACKEND]}

    REPORT.title("highway-env highway-fast-v0 (IDLE action)")
    hw, ours = paired(lambda: highway(s)[0], lambda: gym_view(1, s), R)
    hw_steps = hw
    hw_sim = hw / 1.0  # one env step = 1 s (policy_frequency 1 Hz)
    REPORT.line(["highway-fast-v0 env steps/s", f"{hw_steps:,.1f}"])
    REPORT.line(["highway-fast-v0 simulated s per wall s", f"{hw_sim:,.1f}"])
    ours = ours * RING.step_s  # ring-steps/s x 0.1 s
    REPORT.line(["carp Gymnasium env simulated s per wall s", f"{ours:,.1f}",
                 f"{ours / hw_sim:.2f}x highway-fast (numpy)"])

    REPORT.title("training: advisor decisions/s through RingVecEnv, 64 rings")
    for head in ("pcp", "rp"):
        for backend in ("numpy", "numba"):
            d = best(lambda: vec_decisions(head, s, backend), R)
            REPORT.line([f"{head} head, {_label(backend)}", f"{d:,.0f} decisions/s"])
    share_budget(training_shares(args.train_updates)[1])  # the one-lane ring's, to compare
    targets["batch"] = batch_ratio
    targets.update(highway_figures(R, args.train_updates))

    if not args.no_submit:
        t = submit_time()
        REPORT.title("leaderboard")
        REPORT.line(["carp-bench submit --builtin osl (whole protocol, fresh process)",
                     f"{t:.1f} s"])
    print_targets(targets)


if __name__ == "__main__":
    main()

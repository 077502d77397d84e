"""Advisors only, drivers simulated inside: the view for shared-parameter training.

Every agent has the same observation and action space, so SuperSuit's
``pettingzoo_env_to_vec_env_v1`` turns the env into a vector env over the advised
vehicles, and one policy can be trained on all of them with SB3
(:func:`carp_bench.envs.supersuit_compat.shared_advisor_vec_env`).
"""

from __future__ import annotations

import functools

import numpy as np
from pettingzoo import ParallelEnv

from carp_bench.behaviour.driver import TraitDistribution
from carp_bench.envs.core import RingCore, check_options, render_gui
from carp_bench.envs.placement import resolve_num_advised
from carp_bench.envs.render import (ALL_RENDER_MODES, LiveView, check_render_mode, human_window,
                                    render_modes)
from carp_bench.envs.seeding import EpisodeSeeder, check_seed
from carp_bench.envs.spaces import (AdviceCodec, advisor_observation_space, check_action_dict,
                                    check_agent, check_max_cycles, check_open)
from carp_bench.scenarios import DEFAULT_SCENARIO, get_scenario
from carp_bench.validation import check_bool
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["CarpRingAdvisorsParallelEnv"]


class CarpRingAdvisorsParallelEnv(LiveView, ParallelEnv):
    """## Description
    ``k`` advised vehicles on the ring, each with an advisor agent ``advisor_j``; their
    drivers are the simulated drivers of SPEC section 4 (own traits each). One ``step`` is
    one hold for every advisor (``hold_steps`` simulation steps; the last hold of the
    horizon may be shorter).

    ## Agents, spaces
    ``advisor_0 .. advisor_{k-1}``, all with the observation space and the action space
    of :class:`~carp_bench.envs.gym_env.RingAdvisorEnv` (PC state, ``Discrete(36)``).
    ``k`` is ``num_advised`` or ``penetration`` (fraction of vehicles, rounded, at least 1).

    ## Rewards
    Each advisor's reward averaged over the hold: ``R_PC`` of its own vehicle or ``R_RP``
    (system speed and headway terms shared, its own advice-change penalty); or, with
    ``reward="system"``, the hold's system score ``mu - log10(max(sigma, 0.01))`` of all
    vehicles' speeds over the hold's steps, shared by every advisor (the board score of
    the penetration tasks, per hold).

    ## Episode End
    All agents are truncated together at the horizon, or after ``max_cycles`` holds when
    that comes first (terminated on a collision); there is no agent death, so
    SuperSuit's ``black_death`` wrapper is not needed.

    ## Rendering
    As :class:`~carp_bench.envs.parallel.CarpRingParallelEnv`: ``"rgb_array"`` on every
    backend, ``"human"`` on every backend (the simulator's GUI where the backend has one,
    else a pygame window of the ``"rgb_array"`` picture, redrawn after every reset and
    step); ``metadata["render_modes"]`` is this instance's.

    ## Arguments
    As :class:`~carp_bench.envs.parallel.CarpRingParallelEnv`, less the driver options;
    ``observe_history=True`` appends the last hold's per-step states and advice (as
    :class:`~carp_bench.envs.gym_env.RingAdvisorEnv`'s);
    ``observe_previous_advice=True`` appends (last) the advisor's advice in force / 35 (0
    before the first hold), which makes ``R_RP``'s advice-change penalty predictable from the
    observation; ``max_cycles`` (holds after which every agent is truncated, int >= 1;
    None: the horizon); ``render_mode`` (None, "rgb_array" or "human"). ``reset`` takes
    the parallel view's ``seed``, and ``options`` with ``driver_traits`` only.
    """

    #: Class-level: every render mode some backend has; each instance's ``metadata``
    #: lists its own backend's (and ``render_fps``: holds per second of simulated time).
    metadata = {"name": "carp_ring_advisors_v0", "render_modes": list(ALL_RENDER_MODES),
                "is_parallelizable": True}

    def __init__(self, scenario=DEFAULT_SCENARIO, hold_steps: int = 50,
                 num_advised: int | None = None, penetration: float | None = None,
                 reward: str = "pc", driver_traits=None, observe_traits: bool = False,
                 advice_levels: int | None = 36, placement: str = "even",
                 backend: str = DEFAULT_BACKEND, trait_distribution: TraitDistribution | None = None,
                 observe_previous_advice: bool = False,
                 render_mode: str | None = None, max_cycles: int | None = None,
                 observe_history: bool = False) -> None:
        observe_traits = check_bool(observe_traits, "observe_traits")
        observe_previous_advice = check_bool(observe_previous_advice, "observe_previous_advice")
        check_render_mode(render_mode, backend)
        self.max_cycles = check_max_cycles(max_cycles)
        sc = get_scenario(scenario)
        num_advised = resolve_num_advised(num_advised, penetration, sc.num_vehicles,
                                          sc.num_advised)
        self.core = RingCore(scenario, batch_size=1, num_advised=num_advised,
                             hold_steps=hold_steps, reward=reward, placement=placement,
                             backend=backend, driver_traits=driver_traits,
                             trait_distribution=trait_distribution,
                             gui=render_gui("human" if render_mode == "human" else None, backend),
                             observe_history=observe_history)
        self._cycles = 0
        self.scenario = self.core.scenario
        self.hold_steps = self.core.hold_steps
        self.num_advised = self.core.num_advised
        self.observe_traits = observe_traits
        self.observe_history = self.core.observe_history
        self.codec = AdviceCodec(self.scenario, advice_levels)
        self.possible_agents = [f"advisor_{j}" for j in range(self.num_advised)]
        self._agent_set = frozenset(self.possible_agents)
        self.agents: list[str] = []
        self.render_mode = render_mode
        self._window = human_window(render_mode, backend, f"carp-bench {self.scenario.id}")
        self.metadata = {**type(self).metadata, "render_modes": render_modes(backend),
                         "render_fps": 1.0 / (self.hold_steps * self.scenario.step_s)}
        self.observe_previous_advice = observe_previous_advice
        base = advisor_observation_space(self.observe_traits, self.core.history_steps)
        if self.observe_previous_advice:
            base = type(base)(0.0, 1.0, shape=(base.shape[0] + 1,), dtype=np.float32)
        self._obs_space = base
        self._seeder = EpisodeSeeder()

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        check_agent(agent, self.possible_agents)
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        check_agent(agent, self.possible_agents)
        return self.codec.space

    #: The keys ``reset(options=...)`` takes.
    RESET_OPTIONS = ("driver_traits",)

    def reset(self, seed: int | None = None, options: dict | None = None):
        check_open(self._closed)
        seed = check_seed(seed)
        options = check_options(options, self.RESET_OPTIONS, warn_unknown=True)
        episode_seed = self._seeder(seed)
        self.core.reset([0], [episode_seed], driver_traits=options.get("driver_traits"))
        self.agents = list(self.possible_agents)
        self._cycles = 0
        self._draw()
        return self._observations(), {a: self._info(j, None) for j, a in enumerate(self.agents)}

    def step(self, actions: dict):
        check_action_dict(actions, self.possible_agents, self.agents, self._agent_set,
                          self._closed, self.core.resets > 0)
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions lack {missing}; every advisor acts every step (one hold)")
        advice = np.array([[self.codec.decode(actions[a], f"actions[{a!r}]")
                            for a in self.possible_agents]])
        means = self.core.run_hold(advice)
        self._cycles += 1
        core = self.core
        terminated = bool(core.collided[0])
        ended = bool(core.done[0]) or (self.max_cycles is not None
                                       and self._cycles >= self.max_cycles)
        truncated = ended and not terminated
        agents = self.agents
        rewards = {a: float(means["reward"][0, j]) for j, a in enumerate(agents)}
        metrics = core.episode_metrics(0) if ended else None
        infos = {a: self._info(j, means, metrics) for j, a in enumerate(agents)}
        observations = self._observations()
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if ended:
            self.agents = []
        self._draw()
        return observations, rewards, terminations, truncations, infos

    def _observations(self) -> dict:
        core = self.core
        obs = core.observation(self.observe_traits)[0]
        if self.observe_previous_advice:
            previous = np.nan_to_num(core.advice[0], nan=0.0) / self.scenario.max_advice_mps
            obs = np.concatenate([obs, previous[:, None]], axis=1)
        return {a: obs[j].astype(np.float32) for j, a in enumerate(self.possible_agents)}

    def _info(self, j: int, means: dict | None, metrics: list | None = None) -> dict:
        core = self.core
        info = {"traits": core.traits[0][j].as_dict(), "vehicle_index": int(core.ego_idx[0, j]),
                "horizon_step": int(core.t[0])}
        if means is not None:
            info["reward_terms"] = {k: float(v[0, j]) for k, v in means.items() if k != "reward"}
            info["advice_mps"] = float(core.advice[0, j])
        if metrics is not None:
            info["metrics"] = metrics[j]
        return info

    def render(self) -> np.ndarray | None:
        """``render_mode="rgb_array"``: ring 0's picture, as
        :meth:`~carp_bench.envs.parallel.CarpRingParallelEnv.render`'s (``(256, 256, 3)``,
        or the backend's own shape: :func:`carp_bench.envs.render.frame_shape`);
        otherwise None (``"human"``: the ring is shown live, in the backend's GUI or a
        pygame window of this picture, redrawn after every reset and step and by this
        call)."""
        if self.render_mode != "rgb_array":
            if self.render_mode == "human":
                self._draw()
            return None
        return self.core.frame(0)

    _closed = False

    def close(self) -> None:
        self._closed = True
        self._close_window()
        self.core.close()

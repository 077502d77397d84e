"""The ring as a PettingZoo ``ParallelEnv`` with separate advisor and driver agents."""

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
from carp_bench.scenarios import DEFAULT_SCENARIO, get_scenario
from carp_bench.envs.spaces import (
    AdviceCodec,
    advisor_observation_space,
    check_action_dict,
    check_agent,
    check_open,
    check_max_cycles,
    decode_driver_action,
    driver_action_space,
    driver_observation_space,
)
from carp_bench.validation import check_bool
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["CarpRingParallelEnv", "SimulatedDriverPolicy"]


class SimulatedDriverPolicy:
    """The env's simulated driver for one driver agent, as a ready policy object.

    ``policy(observation) -> action``: feed it the agent's observation every step (it
    remembers advice for its reaction time). Its traits and noise come from the env's
    episode seed, so the env with these policies reproduces the Gymnasium view exactly.
    """

    def __init__(self, core: RingCore, index: int) -> None:
        self._core = core
        self._index = index
        # the one driver it acts for, as an index and as a slice
        self._act_index = np.array([index], dtype=np.intp)
        self._act_slice = slice(index, index + 1)

    @property
    def traits(self):
        return self._core.drivers.traits[self._index]

    def __call__(self, observation) -> np.ndarray:
        return self._core.drivers.act(observation, self._act_index, self._act_slice)


class CarpRingParallelEnv(LiveView, ParallelEnv):
    """## Description
    A ring road (default ``carp/Ring-v1``: 40 vehicles on 641 m) where ``num_advised``
    vehicles each have an **advisor** agent (``advisor_j``), which advises a speed, and a
    **driver** agent (``driver_j``), which turns the advice into the speed it commands.
    All other vehicles are IDM humans with acceleration noise. One ``step`` is one
    simulation step of 0.1 s. Advised vehicles are spread evenly round the ring
    (``placement="even"``; also ``"platoon"`` and ``"random"``), each driver with its own
    traits.

    ## Agents
    ``advisor_0 .. advisor_{k-1}`` and ``driver_0 .. driver_{k-1}``; ``driver_j`` drives the
    vehicle that ``advisor_j`` advises.

    ## Action Spaces
    Advisor: ``Discrete(36)`` (action ``i`` advises ``i`` m/s; see ``advice_levels``). It is
    read only at hold boundaries, every ``hold_steps`` steps, when
    ``infos[advisor]["advice_due"]`` was True in the previous return; at other steps the
    advisor's action may be omitted, and one given is checked but not read. Driver:
    ``Box(0, 35, (1,))``, the commanded speed [m/s], required every step. The vehicle then moves toward the command
    under the safety rule (it never collides). Invalid actions raise ``ValueError``.

    ## Observation Spaces
    Advisor: ``(v_ego/35, v_leader/35, h_leader/654)`` in [0, 1] (float32), plus normalised
    traits with ``observe_traits``, plus with ``observe_history`` the vehicle's last
    ``hold_steps`` simulation steps, oldest first, ``4 * hold_steps`` entries: per step
    ``(v_ego/35, v_leader/35, h_leader/654, advice_in_force/35)`` after that step (0 for no
    advice; steps before the horizon began are all 0). The window moves with every step;
    at a hold boundary, when the advisor acts, it is exactly the hold just run. Driver: the
    same three entries, ``advice/35`` and ``advice_active`` (advice in force as of the
    previous step; new advice shows in the drivers' observations one step after the
    advisor gives it).

    ## Rewards
    Each advisor gets ``R_PC = v_ego`` [m/s] of its vehicle (``reward="pc"``) or ``R_RP =
    mean_i(v_i) - mean_i(h_i) - 0.5 |a_t - a_{t-delta}|`` with its own advice change
    (``reward="rp"``), or the step's system score ``mean_i(v_i) - log10(max(std_i(v_i),
    0.01))`` over all vehicles, shared by every advisor (``reward="system"``: the board
    score of the penetration tasks, step by step). Drivers share their advisor's reward
    (the team is cooperative).
    ``infos[agent]["reward_terms"]`` has each term of the step.

    ## Starting State
    As the Gymnasium view: a queue at rest, then the 900-step warm-up (inside ``reset``;
    ``options={"record_warmup": True}`` puts it in ``infos[agent]["warmup"]``), ending in
    stop-and-go waves. Before advice reaches a simulated driver it drives as a human.
    ``reset``'s ``seed``: None or an int in ``[0, 2**63 - 1]``; its ``options``: None or a
    dict of ``driver_traits`` and ``record_warmup`` (a bool); another key is ignored with a
    ``UserWarning`` (PettingZoo's API tests pass one no env knows).

    ## Episode End
    All agents are truncated after the 3000-step horizon, or after ``max_cycles`` steps
    when that comes first, and terminated on a collision. The last
    ``infos[agent]["metrics"]`` holds the episode figures so far of that agent's vehicle
    (``cf``, ``mu``, ``sigma``, ...) and the system's.

    ## Rendering
    ``render_mode="rgb_array"`` (every backend): ``render()`` returns a picture of the
    ring, ``uint8``, the advised vehicles highlighted: from above, ``(256, 256, 3)``
    (:func:`carp_bench.envs.render.ring_frame`), or the backend's own where it draws one
    (``"highway"``: highway-env's renderer following the first advised vehicle, its
    advice and speed written on it, ``(150, 600, 3)``); the shape is
    :func:`carp_bench.envs.render.frame_shape`. ``render_mode="human"`` (every backend):
    the ring live, in the simulator's GUI on a backend that has one (``"sumo"``,
    ``"traci"``: sumo-gui; ``"highway"``: its pygame window), elsewhere in a pygame window
    of the ``rgb_array`` picture, redrawn after ``reset()`` and every ``step()`` (see
    :mod:`carp_bench.envs.render`). ``metadata["render_modes"]`` lists what this
    instance's backend can do.

    ## Arguments
    ``scenario``, ``hold_steps`` (default 50), ``num_advised`` (default: the scenario's
    ``num_advised``, 1 on every version-0 road and on the rings) or ``penetration`` (fraction of vehicles advised, rounded to the nearest count, at least
    one), ``reward``, ``render_mode`` (None, "rgb_array" or "human"),
    ``max_cycles`` (steps of 0.1 s after which every agent is truncated, int >= 1; None:
    the scenario's horizon),
    ``driver_traits`` (None = sampled per episode; one DriverTraits for all drivers; or
    one per driver), ``observe_traits``, ``observe_history`` (default False; SPEC section
    10), ``advice_levels``, ``placement``, ``backend``,
    ``trait_distribution``, ``record``.

    ## Version History
    * v0: initial release.
    """

    #: Class-level: every render mode some backend has; each instance's ``metadata``
    #: lists its own backend's (and ``render_fps``: steps per second of simulated time).
    metadata = {"name": "carp_ring_v0", "render_modes": list(ALL_RENDER_MODES),
                "is_parallelizable": True}

    def __init__(self, scenario=DEFAULT_SCENARIO, hold_steps: int = 50,
                 num_advised: int | None = None, reward: str = "pc", driver_traits=None,
                 observe_traits: bool = False, advice_levels: int | None = 36,
                 placement: str = "even", backend: str = DEFAULT_BACKEND,
                 trait_distribution: TraitDistribution | None = None, record: bool = False,
                 render_mode: str | None = None, penetration: float | None = None,
                 max_cycles: int | None = None, observe_history: bool = False) -> None:
        sc = get_scenario(scenario)
        num_advised = resolve_num_advised(num_advised, penetration, sc.num_vehicles,
                                          sc.num_advised)
        observe_traits = check_bool(observe_traits, "observe_traits")
        check_render_mode(render_mode, backend)
        self.max_cycles = check_max_cycles(max_cycles)
        self.core = RingCore(scenario, batch_size=1, num_advised=num_advised,
                             hold_steps=hold_steps, reward=reward, placement=placement,
                             backend=backend, driver_traits=driver_traits,
                             trait_distribution=trait_distribution, record=record,
                             gui=render_gui("human" if render_mode == "human" else None, backend),
                             observe_history=observe_history)
        self._cycles = 0
        self.scenario = self.core.scenario
        self.hold_steps = self.core.hold_steps
        self.num_advised = k = self.core.num_advised
        self.observe_traits = observe_traits
        self.observe_history = self.core.observe_history
        self.codec = AdviceCodec(self.scenario, advice_levels)
        self.advisors = [f"advisor_{j}" for j in range(k)]
        self.driver_agents = [f"driver_{j}" for j in range(k)]
        self.possible_agents = self.advisors + self.driver_agents
        self.agents: list[str] = []
        self.render_mode = render_mode
        self._window = human_window(render_mode, backend, f"carp-bench {self.scenario.id}")
        self.metadata = {**type(self).metadata, "render_modes": render_modes(backend),
                         "render_fps": 1.0 / self.scenario.step_s}
        self._advisor_obs_space = advisor_observation_space(self.observe_traits,
                                                            self.core.history_steps)
        self._driver_obs_space = driver_observation_space()
        self._driver_act_space = driver_action_space(self.scenario)
        self._seeder = EpisodeSeeder()
        self._policies = {d: SimulatedDriverPolicy(self.core, j)
                          for j, d in enumerate(self.driver_agents)}
        self._one_ring = np.ones(1, dtype=bool)
        self._agent_set = frozenset(self.possible_agents)
        self._advisor_set = frozenset(self.advisors)
        self._driver_set = frozenset(self.driver_agents)
        self._advisor_rows = list(enumerate(self.advisors))  # (row of the arrays, agent)
        self._driver_rows = list(enumerate(self.driver_agents))
        self._pairs = list(enumerate(zip(self.advisors, self.driver_agents)))
        self._due = False  # is advice due at the next step (set by every _infos)
        self._commands = np.zeros((1, k))  # the drivers' commands of a step, written in place
        #: how a bad action's error names it (made once, not per step)
        self._action_names = {a: f"actions[{a!r}]" for a in self.possible_agents}

    # -------------------------------------------------------------- spaces
    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        self._check_agent(agent)
        return self._advisor_obs_space if agent.startswith("advisor") else self._driver_obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        self._check_agent(agent)
        return self.codec.space if agent.startswith("advisor") else self._driver_act_space

    def _check_agent(self, agent) -> None:
        check_agent(agent, self.possible_agents)

    def simulated_driver(self, agent: str) -> SimulatedDriverPolicy:
        """The simulated driver of ``agent`` (a driver agent) as a policy object."""
        if agent not in self.driver_agents:
            raise ValueError(f"agent={agent!r} is not a driver; allowed: {self.driver_agents}")
        return self._policies[agent]

    # -------------------------------------------------------------- API
    #: The keys ``reset(options=...)`` takes.
    RESET_OPTIONS = ("driver_traits", "record_warmup")

    def reset(self, seed: int | None = None, options: dict | None = None):
        check_open(self._closed)
        seed = check_seed(seed)
        options = check_options(options, self.RESET_OPTIONS, warn_unknown=True)
        record_warmup = check_bool(options.get("record_warmup", False), "record_warmup")
        episode_seed = self._seeder(seed)
        warm = self.core.reset([0], [episode_seed], driver_traits=options.get("driver_traits"),
                               record_warmup=record_warmup)
        self.agents = list(self.possible_agents)
        self._cycles = 0
        infos = self._infos(None)
        if warm is not None:
            for info in infos.values():
                info["warmup"] = {key: value[:, 0] for key, value in warm.items()}
        self._draw()
        return self._observations(), infos

    def step(self, actions: dict):
        core = self.core
        check_action_dict(actions, self.possible_agents, self.agents, self._agent_set,
                          self._closed, core.resets > 0)
        due = self._due
        keys = actions.keys()
        if due:
            if not keys >= self._advisor_set:
                missing = [a for a in self.advisors if a not in actions]
                raise ValueError(f"advice is due but actions lack {missing}; each advisor must "
                                 "act when infos[advisor]['advice_due'] is True")
            advice = np.array([[self.codec.decode(actions[a], self._action_names[a])
                                for a in self.advisors]])
        elif len(keys) > self.num_advised:  # (more keys than drivers: some advisor's)
            # an advisor's action given between holds is not read, but must still be valid
            for a in self.advisors:
                if a in actions:
                    self.codec.decode(actions[a], self._action_names[a])
        if not keys >= self._driver_set:
            missing = [d for d in self.driver_agents if d not in actions]
            raise ValueError(f"actions lack {missing}; drivers act every step (use "
                             "env.simulated_driver(agent) for the simulated driver)")
        names, commands = self._action_names, self._commands  # RingCore.step keeps no reference
        for j, d in self._driver_rows:
            commands[0, j] = decode_driver_action(actions[d], self.scenario, names[d])
        if due:
            core.set_advice(advice, self._one_ring)
        terms = core.step(commands)
        self._cycles += 1
        reward = terms["reward"][0].tolist()
        rewards = dict(zip(self.possible_agents, reward + reward))  # advisors, then drivers
        terminated = core.collided.item(0)
        ended = core.done.item(0) or (self.max_cycles is not None
                                       and self._cycles >= self.max_cycles)
        truncated = ended and not terminated
        observations = self._observations()
        infos = self._infos(terms, core.episode_metrics(0) if ended else None)
        terminations = dict.fromkeys(self.agents, terminated)
        truncations = dict.fromkeys(self.agents, truncated)
        if ended:
            self.agents = []
        if self._window is not None:
            self._draw()
        return observations, rewards, terminations, truncations, infos

    # -------------------------------------------------------------- helpers
    def _observations(self) -> dict:
        core = self.core
        pc = core.advisor_obs()
        adv = core.observation(self.observe_traits)[0].astype(np.float32)
        drv = core.driver_obs(pc, np.float32)[0]
        # rows of two arrays made for this step alone: no later step writes into them
        # (indexed, not iterated: an array's iterator costs more than the rows)
        observations = {agent: adv[j] for j, agent in self._advisor_rows}
        for j, agent in self._driver_rows:
            observations[agent] = drv[j]
        return observations

    def _infos(self, terms, metrics=None) -> dict:
        """Each agent's info after a reset (``terms`` None) or a step: the advice in force,
        the horizon step, the traits, the step's reward terms, the episode's ``metrics``
        (at its end), and for advisors ``advice_due`` (kept as ``_due``: the next step's)."""
        core = self.core
        t = core.t.item(0)
        # core.advice_due()[0] without arrays: does the next step start a hold?
        due = self._due = not core.done.item(0) and t % self.hold_steps == 0
        advice_now = core.advice[0].tolist()
        traits = core.trait_dicts(0)  # made once per reset; copied below
        if terms is not None:
            ego, speed, headway, action = (terms["ego_speed"][0].tolist(),
                                           terms["speed_term"][0].tolist(),
                                           terms["headway_term"][0].tolist(),
                                           terms["action_term"][0].tolist())
        infos = {}
        for j, (advisor, driver) in self._pairs:
            advice = advice_now[j]
            base = {"advice_mps": None if advice != advice else advice,
                    "horizon_step": t, "traits": dict(traits[j])}
            if terms is not None:
                base["reward_terms"] = {"ego_speed": ego[j], "speed_term": speed[j],
                                        "headway_term": headway[j], "action_term": action[j]}
            if metrics is not None:
                base["metrics"] = metrics[j]
            infos[advisor] = dict(base, advice_due=due)
            infos[driver] = base
        return infos

    def render(self) -> np.ndarray | None:
        """``render_mode="rgb_array"``: ring 0's picture, ``uint8``, the advised vehicles
        highlighted: ``(256, 256, 3)`` from above, or the backend's own where it draws one
        (highway: highway-env's, ``(150, 600, 3)``; see
        :func:`carp_bench.envs.render.frame_shape`).
        ``"human"``: the ring is shown live (the backend's GUI, or a pygame window of this
        picture, redrawn after every reset and step and by this call), and this returns
        None; so does ``render_mode=None``."""
        if self.render_mode != "rgb_array":
            if self.render_mode == "human":
                self._draw()
            return None
        return self.core.frame(0)

    def state(self) -> np.ndarray:
        """Global state: positions [m] and speeds [m/s] of all vehicles, ``(2, N)``."""
        w = self.core.world
        return np.stack([w.positions_m[0], w.speeds_mps[0]])

    def trajectory(self) -> dict:
        """The recorded episode (``record=True``)."""
        return self.core.trajectory(0)

    _closed = False

    def close(self) -> None:
        self._closed = True
        self._close_window()
        self.core.close()

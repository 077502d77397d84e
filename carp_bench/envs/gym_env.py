"""The advisor as a single Gymnasium agent, with the simulated driver inside."""

from __future__ import annotations

import numpy as np
import gymnasium as gym
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from carp_bench.behaviour.driver import TraitDistribution
from carp_bench.envs.core import RingCore, check_options, render_gui
from carp_bench.envs.render import (ALL_RENDER_MODES, LiveView, check_render_mode, human_window,
                                    render_modes)
from carp_bench.envs.seeding import MAX_SEED, EpisodeSeeder, check_seed
from carp_bench.envs.spaces import (AdviceCodec, advisor_observation_space, check_open,
                                    refuse_step)
from carp_bench.validation import check_bool, positive_int
from carp_bench.world import DEFAULT_BACKEND
from carp_bench.scenarios import DEFAULT_SCENARIO, Scenario, get_scenario

__all__ = ["RingAdvisorEnv", "RingAdvisorVectorEnv"]


def _check_one_advised(scenario: Scenario, num_advised: int | None) -> None:
    """Check that a Gymnasium view may be made of ``scenario``: it advises one vehicle.
    ``num_advised=None`` (the default) takes the road's own
    :attr:`~carp_bench.scenarios.Scenario.num_advised`, so a penetration task (several
    advised vehicles) is refused, not made with one advised vehicle silently: its view is
    :func:`carp_bench.advisors_parallel_env`. ``num_advised=1`` asks for one advised
    vehicle on any road. ``ValueError`` otherwise, naming the parameter."""
    if num_advised is None:
        if scenario.num_advised != 1:
            raise ValueError(
                f"{scenario.id} is a task of {scenario.num_advised} advised vehicles (its "
                "num_advised), and the Gymnasium view advises one: use "
                f"carp_bench.advisors_parallel_env(scenario={scenario.id!r}) (an agent per "
                "advisor; carp_bench.envs.supersuit_compat.shared_advisor_vec_env trains one "
                "shared advisor with SB3), or pass num_advised=1 for one advised vehicle on "
                "this road (another task)")
    elif (isinstance(num_advised, bool) or not isinstance(num_advised, (int, np.integer))
          or num_advised != 1):
        raise ValueError(f"num_advised={num_advised!r} is invalid for the Gymnasium view; "
                         "allowed: None (the road's own, which must be 1) or 1 (several: "
                         "carp_bench.advisors_parallel_env)")


class _AdvisorView(LiveView):
    """What the single and the vector env share: one RingCore, holds, observations, the
    ``"human"`` window."""

    def _setup(self, num_envs: int, scenario, hold_steps, reward, driver_traits,
               observe_traits, advice_levels, backend, trait_distribution, record,
               render_mode=None, observe_history: bool = False,
               num_advised: int | None = None) -> None:
        num_envs = positive_int(num_envs, "num_envs")  # the name the caller gave it
        scenario = get_scenario(scenario)
        _check_one_advised(scenario, num_advised)
        observe_traits = check_bool(observe_traits, "observe_traits")  # (the rest: RingCore's)
        check_render_mode(render_mode, backend)
        gui = render_gui("human" if render_mode == "human" else None, backend)
        self.core = RingCore(scenario, batch_size=num_envs, num_advised=1,
                             hold_steps=hold_steps, reward=reward, backend=backend,
                             driver_traits=driver_traits, trait_distribution=trait_distribution,
                             record=record, gui=gui, observe_history=observe_history)
        self.render_mode = render_mode
        self.scenario = self.core.scenario
        self._window = human_window(render_mode, backend, f"carp-bench {self.scenario.id}")
        self.hold_steps = self.core.hold_steps
        self.observe_traits = observe_traits
        self.observe_history = self.core.observe_history
        self.codec = AdviceCodec(self.scenario, advice_levels)
        self._single_obs_space = advisor_observation_space(self.observe_traits,
                                                           self.core.history_steps)
        self.metadata = {**type(self).metadata, "render_modes": render_modes(backend),
                         "render_fps": 1.0 / (self.hold_steps * self.scenario.step_s)}

    def _frame(self, b: int) -> np.ndarray:
        """Ring ``b``'s picture (:meth:`~carp_bench.envs.core.RingCore.frame`)."""
        return self.core.frame(b)

    def _observe(self, ring=slice(None)) -> np.ndarray:
        """The observations ``(B, dim)`` float32 (``ring``: an int, that ring's ``(dim,)``):
        a new array, which later steps leave alone."""
        return self.core.observation(self.observe_traits)[ring, 0].astype(np.float32)

    def _traits_info(self, b: int) -> dict:
        """``info["traits"]`` of ring ``b``: a new dict each call, copied from the one the
        core made at the ring's last reset (:meth:`RingCore.trait_dicts`)."""
        return dict(self.core.trait_dicts(b)[0])

    def _info(self, b: int, terms: dict | None, advice: float | None) -> dict:
        core = self.core
        t = core.t.item(b)  # .item(): a Python int / float, without a numpy scalar
        info = {"traits": self._traits_info(b), "seed": core.seeds.item(b),
                "hold_steps": self.hold_steps, "horizon_step": t}
        if terms is not None:
            # the four terms by name (a literal, not a loop over ``terms``: a per-hold cost)
            info["reward_terms"] = {"ego_speed": terms["ego_speed"].item(b, 0),
                                    "speed_term": terms["speed_term"].item(b, 0),
                                    "headway_term": terms["headway_term"].item(b, 0),
                                    "action_term": terms["action_term"].item(b, 0)}
            info["advice_mps"] = advice
        if core.done.item(b) and t > 0 or core.collided.item(b):  # Python bools, no numpy scalars
            info["metrics"] = core.episode_metrics(b)[0]
        return info


class RingAdvisorEnv(_AdvisorView, gym.Env):
    """## Description
    The advisor of one advised ("ego") vehicle on the ring of a registered scenario
    (default ``carp/Ring-v0``: 40 vehicles on 641 m), as a single Gymnasium agent. The
    ego's driver is the simulated driver of SPEC section 4 (reaction time, intentional
    offset, instruction noise); all other vehicles are IDM humans with acceleration noise.
    One ``step`` is one hold: the advice is held for ``hold_steps`` simulation steps of
    0.1 s (the last hold of the horizon is shorter when ``hold_steps`` does not divide it).

    ## Action Space
    ``Discrete(36)``: action ``i`` advises ``i`` m/s (0..35). With ``advice_levels=n``,
    ``Discrete(n)`` over ``linspace(0, 35, n)``; ``advice_levels=None`` gives
    ``Box(0, 35, (1,))`` m/s. Invalid actions raise ``ValueError``.

    ## Observation Space
    ``Box(0, 1, (3,), float32)``: ``(v_ego / 35, v_leader / 35, h_leader / 654)`` with speeds
    in m/s and the bumper-to-bumper gap in m. With ``observe_traits=True`` (TA-RP) two more
    entries: ``reaction_time / 6 s`` and ``(offset + 7.5) / 15``. With
    ``observe_history=True`` (SPEC section 10; off in the paper's protocol) then
    ``4 * hold_steps`` more: for each 0.1 s step of the last hold, oldest first, ``(v_ego /
    35, v_leader / 35, h_leader / 654, advice_in_force / 35)``, the state right after the
    step and the advice in force during it (0 for none); all 0 before the first hold has
    run (after ``reset``). Shape ``(3 [+2] + 4 * hold_steps,)``, all in [0, 1].

    ## Rewards
    The mean over the hold's simulation steps of ``R_PC = v_ego`` [m/s] (``reward="pc"``)
    or ``R_RP = mean_i(v_i) - mean_i(h_i) - 0.5 |a_t - a_{t-delta}|`` (``reward="rp"``;
    the headway term is constant on a single-lane ring, SPEC Decision 2, and the first
    hold has no change penalty), or the hold's system score ``mu - log10(max(sigma, 0.01))``
    with ``mu`` / ``sigma`` the mean and std of all vehicles' speeds over the hold's steps
    (``reward="system"``). ``info["reward_terms"]`` has each term.

    ## Starting State
    ``reset`` places the vehicles as a queue at rest (seeded random gaps of 2.5-3.5 m) and
    runs the 900-step warm-up with every vehicle on IDM, which ends in stop-and-go waves.
    Driver traits are sampled uniformly per episode unless ``driver_traits`` fixes them
    (or ``reset(options={"driver_traits": ...})``). ``reset``'s ``seed``: None or an int in
    ``[0, 2**63 - 1]``; its ``options``: None or a dict of ``driver_traits`` and
    ``record_warmup`` (a bool); anything else raises ``ValueError``.

    ## Episode End
    Truncation after the 3000-step horizon; termination on a collision (which the
    safety rule and IDM make practically impossible). The final ``info["metrics"]`` holds
    the episode's ego ``cf``, ``mu``, ``sigma`` and system figures.

    ## Arguments
    ``scenario`` (id or :class:`~carp_bench.scenarios.Scenario`), ``hold_steps`` (int, default
    50), ``reward`` ("pc" | "rp"), ``driver_traits`` (None = sampled, or a
    :class:`~carp_bench.behaviour.DriverTraits`), ``observe_traits`` (bool),
    ``observe_history`` (bool, default False: the last hold's per-step states in the
    observation), ``advice_levels`` (int or None), ``backend`` ("numba", the default: the
    compiled model; "numpy", the reference: the same trajectories; "sumo"/"traci" with the
    ``sumo`` extra; "highway"), ``trait_distribution`` (custom trait sets), ``record`` (keep the
    trajectory, see :meth:`trajectory`), ``render_mode`` (None; "rgb_array": a picture of
    the ring, on every backend (see :meth:`render`); or "human", on every backend: the ring
    live, in the simulator's GUI on a backend with one (``"sumo"``, ``"traci"``: sumo-gui;
    ``"highway"``: its pygame window), elsewhere in a pygame window of the "rgb_array"
    picture (pygame from the ``human`` extra); a display either way, see
    :mod:`carp_bench.envs.render`). ``metadata["render_modes"]``
    lists what this instance's backend can do; ``metadata["render_fps"]`` is steps (holds)
    per second of simulated time. ``num_advised`` (None: the road's own, which must be 1;
    or 1): this view advises one vehicle, so a penetration task of several advised
    vehicles (``carp/RingTwoLane-v1``, ``carp/Highway-v1``, ``carp/Merge-v1``) raises
    ``ValueError`` pointing to its view, :func:`carp_bench.advisors_parallel_env`, unless
    ``num_advised=1`` asks for one advised vehicle on that road.

    ## Version History
    * v0: initial release (``observe_history`` added later, off by default: the default
      observation is unchanged; ``num_advised`` added later: a penetration task is refused
      instead of being made with one advised vehicle).
    """

    #: Class-level: every render mode some backend has (each instance's lists its own).
    metadata = {"render_modes": list(ALL_RENDER_MODES)}

    def __init__(self, scenario=DEFAULT_SCENARIO, hold_steps: int = 50, reward: str = "pc",
                 driver_traits=None, observe_traits: bool = False, advice_levels: int | None = 36,
                 backend: str = DEFAULT_BACKEND, trait_distribution: TraitDistribution | None = None,
                 record: bool = False, render_mode: str | None = None,
                 observe_history: bool = False, num_advised: int | None = None) -> None:
        self._setup(1, scenario, hold_steps, reward, driver_traits, observe_traits,
                    advice_levels, backend, trait_distribution, record, render_mode,
                    observe_history, num_advised)
        self.observation_space = self._single_obs_space
        self.action_space = self.codec.space
        self._seeder = EpisodeSeeder()
        self._advice = np.zeros((1, 1))  # step's advice, handed to run_hold (which copies it)

    def render(self) -> np.ndarray | None:
        """``render_mode="rgb_array"``: ring 0's picture, ``uint8``, the advised vehicle
        highlighted: ``(256, 256, 3)`` from above, or the backend's own where it draws one
        (highway: highway-env's, ``(150, 600, 3)``; see
        :func:`carp_bench.envs.render.frame_shape`).
        ``"human"``: the ring is shown live (the backend's GUI, or a pygame window of this
        picture, redrawn after every reset and step and by this call), and this returns
        None; so does ``render_mode=None``."""
        if self.render_mode == "human":
            self._draw()
        return self._frame(0) if self.render_mode == "rgb_array" else None

    #: The keys ``reset(options=...)`` takes.
    RESET_OPTIONS = ("driver_traits", "record_warmup")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        check_open(self._closed)
        seed = check_seed(seed)
        options = check_options(options, self.RESET_OPTIONS)
        record_warmup = check_bool(options.get("record_warmup", False), "record_warmup")
        super().reset(seed=seed)  # seeds self.np_random, as Gymnasium specifies
        episode_seed = self._seeder(seed)
        warm = self.core.reset([0], [episode_seed], driver_traits=options.get("driver_traits"),
                               record_warmup=record_warmup)
        info = self._info(0, None, None)
        if warm is not None:
            info["warmup"] = {k: v[:, 0] for k, v in warm.items()}
        self._draw()
        return self._observe(0), info

    def step(self, action):
        core = self.core
        if core.done.item(0) or self._closed:
            raise refuse_step(self._closed, core.resets > 0)
        advice = self.codec.decode(action)  # validated here, once
        self._advice[0, 0] = advice
        terms = core.run_hold(self._advice)  # the one ring
        terminated = core.collided.item(0)
        truncated = core.done.item(0) and not terminated
        self._draw()
        return (self._observe(0), terms["reward"].item(0, 0), terminated, truncated,
                self._info(0, terms, advice))

    def trajectory(self) -> dict:
        """The recorded episode (``record=True``): positions, speeds, advice."""
        return self.core.trajectory(0)

    _closed = False

    def close(self) -> None:
        self._closed = True
        self._close_window()
        self.core.close()


class RingAdvisorVectorEnv(_AdvisorView, VectorEnv):
    """``num_envs`` advisor envs stepped as one batch of rings in one call.

    Registered as the ``vector_entry_point`` of ``carp/Ring-v0``: ``gymnasium.make_vec(
    "carp/Ring-v0", num_envs=B)`` simulates all B rings with one batched world, not B
    Python copies. Same arguments as :class:`RingAdvisorEnv`. Autoreset mode
    ``NEXT_STEP``: the step after an episode ends resets that env (its action is ignored,
    reward 0). ``reset(seed=s)`` seeds env ``i`` with ``s + i`` (or ``seed`` may be a list
    of ``num_envs`` episode seeds); later episodes draw their seeds from per-env generators
    seeded the same way. ``reset(options={"ring_traits": [...]})`` fixes traits per env
    (the options: ``driver_traits`` and ``ring_traits``; another key raises ``ValueError``).
    """

    metadata = {"render_modes": list(ALL_RENDER_MODES), "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, scenario=DEFAULT_SCENARIO, hold_steps: int = 50,
                 reward: str = "pc", driver_traits=None, observe_traits: bool = False,
                 advice_levels: int | None = 36, backend: str = DEFAULT_BACKEND,
                 trait_distribution: TraitDistribution | None = None, record: bool = False,
                 render_mode: str | None = None, observe_history: bool = False,
                 num_advised: int | None = None) -> None:
        self._setup(num_envs, scenario, hold_steps, reward, driver_traits, observe_traits,
                    advice_levels, backend, trait_distribution, record, render_mode,
                    observe_history, num_advised)
        self.num_envs = self.core.batch_size
        self.single_observation_space = self._single_obs_space
        self.single_action_space = self.codec.space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._seeders = [EpisodeSeeder() for _ in range(self.num_envs)]
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)

    def _next_seeds(self, rings: np.ndarray) -> np.ndarray:
        return np.array([self._seeders[b]() for b in rings])

    #: The keys ``reset(options=...)`` takes.
    RESET_OPTIONS = ("driver_traits", "ring_traits")

    def _check_seeds(self, seed) -> list[int] | None:
        """``reset``'s ``seed``: None, an int ``s`` (env ``i`` gets ``s + i``) or a sequence
        of ``num_envs`` ints, each an episode seed :func:`check_seed` allows."""
        n = self.num_envs
        if seed is None:
            return None
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            first = check_seed(seed, high=MAX_SEED - (n - 1))
            return [first + i for i in range(n)]
        if isinstance(seed, (str, bytes, dict)) or not hasattr(seed, "__len__"):
            raise ValueError(f"seed={seed!r} is invalid; allowed: None, an int in [0, 2**63 - "
                             f"{n}] (env i gets seed + i) or num_envs={n} ints in "
                             "[0, 2**63 - 1]")
        if len(seed) != n:
            raise ValueError(f"seed has {len(seed)} entries; allowed: an int or "
                             f"num_envs={n} ints")
        seeds = []
        for i, s in enumerate(seed):
            if s is None:  # (check_seed allows None: one env cannot draw its own here)
                raise ValueError(f"seed[{i}]=None is invalid; allowed: an int in [0, 2**63 - 1]")
            seeds.append(check_seed(s, f"seed[{i}]"))
        return seeds

    def reset(self, *, seed=None, options: dict | None = None):
        check_open(self.closed)
        seeds = self._check_seeds(seed)
        options = check_options(options, self.RESET_OPTIONS)
        rings = np.arange(self.num_envs)
        if seeds is not None:
            seeds = [self._seeders[b](s) for b, s in zip(rings, seeds)]
        else:
            seeds = self._next_seeds(rings)
        self.core.reset(rings, seeds, driver_traits=options.get("driver_traits"),
                        ring_traits=options.get("ring_traits"))
        self._needs_reset[:] = False
        infos = self._batch_infos([self._info(b, None, None) for b in rings])
        self._draw()
        return self._observe(), infos

    def _check_running(self) -> None:
        if self.closed or self.core.resets == 0:
            raise refuse_step(self.closed, self.core.resets > 0)

    def step(self, actions):
        self._check_running()
        # decode_batch validates the actions; their speeds need no second check
        out = self._advise(self.codec.decode_batch(actions, self.num_envs))
        self._draw()
        return out

    def advise(self, advice_mps):
        """:meth:`step` with advised speeds ``(num_envs,)`` [m/s] instead of actions.

        NaN means "no advice" for that hold (the driver keeps what it had, and drives as a
        human until advice reaches it). Used by the evaluation harness, whose policies
        output speeds. Speeds outside ``[0, max_advice]`` raise ``ValueError``.
        """
        self._check_running()
        advice = np.asarray(advice_mps, dtype=float).reshape(-1)
        if advice.shape != (self.num_envs,):
            raise ValueError(f"advice_mps has shape {np.shape(advice_mps)}; allowed: "
                             f"({self.num_envs},)")
        bad = ~np.isnan(advice) & ~((advice >= 0) & (advice <= self.scenario.max_advice_mps))
        if bad.any():
            raise ValueError(f"advice_mps={float(advice[bad][0])!r} is invalid; allowed: a speed in "
                             f"[0, {self.scenario.max_advice_mps}] m/s, or NaN for no advice")
        out = self._advise(advice)
        self._draw()
        return out

    def _advise(self, advice: np.ndarray):
        """:meth:`advise` with speeds ``(num_envs,)`` already checked."""
        core = self.core
        resetting = self._needs_reset.copy()
        stepping = ~resetting
        terms = core.run_hold(advice[:, None], None if not resetting.any() else stepping)
        reward = terms["reward"][:, 0]
        if resetting.any():
            reward = np.where(stepping, reward, 0.0)
        terminated = stepping & core.collided
        truncated = stepping & core.done & ~core.collided
        if not resetting.any() and not (core.done.any() or core.collided.any()):
            # the usual step: every env has the same keys, batched at once as
            # _batch_infos would batch the per-env infos
            self._needs_reset = terminated | truncated
            return (self._observe(), reward.astype(np.float64), terminated, truncated,
                    self._step_infos(terms, advice))
        infos = [self._info(b, terms if stepping[b] else None,
                            float(advice[b]) if stepping[b] else None)
                 for b in range(self.num_envs)]
        if resetting.any():
            rings = np.flatnonzero(resetting)
            core.reset(rings, self._next_seeds(rings))
            for b in rings:
                infos[b] = self._info(b, None, None)
        self._needs_reset = terminated | truncated
        return (self._observe(), reward.astype(np.float64), terminated, truncated,
                self._batch_infos(infos))

    def _trait_columns(self) -> dict:
        """Each trait of every env's driver ``(num_envs,)``, built again only after a reset
        (``RingCore.resets`` counts them) from the core's traits dicts (the ones every
        info copies, :meth:`RingCore.trait_dicts`); the caller copies the arrays."""
        core = self.core
        cached = getattr(self, "_trait_cache", None)
        if cached is None or cached[0] != core.resets:
            first = [core.trait_dicts(b)[0] for b in range(self.num_envs)]
            columns = {}
            for key in first[0]:
                values = [d[key] for d in first]
                columns[key] = np.array(values, dtype=type(values[0]))
            cached = self._trait_cache = (core.resets, columns)
        return cached[1]

    def _step_infos(self, terms: dict, advice: np.ndarray) -> dict:
        """What ``_batch_infos([self._info(b, terms, advice[b]) ...])`` gives when every
        env stepped and none ended, built from the arrays (one pass, not B dicts)."""
        core, n = self.core, self.num_envs
        mask = np.ones(n, dtype=np.bool_)
        traits = {}
        for key, column in self._trait_columns().items():
            traits[key] = column.copy()
            traits[f"_{key}"] = mask.copy()
        terms_info = {}
        for key, value in terms.items():
            if key != "reward":
                terms_info[key] = np.array(value[:, 0], dtype=float)
                terms_info[f"_{key}"] = mask.copy()
        return {"traits": traits, "_traits": mask.copy(),
                "seed": core.seeds.astype(int), "_seed": mask.copy(),
                "hold_steps": np.full(n, self.hold_steps, dtype=int), "_hold_steps": mask.copy(),
                "horizon_step": core.t.astype(int), "_horizon_step": mask.copy(),
                "reward_terms": terms_info, "_reward_terms": mask.copy(),
                "advice_mps": np.array(advice, dtype=float), "_advice_mps": mask.copy()}

    def _batch_infos(self, infos: list[dict]) -> dict:
        out: dict = {}
        for i, info in enumerate(infos):
            out = self._add_info(out, info, i)
        return out

    def render(self) -> tuple[np.ndarray, ...] | None:
        """``render_mode="rgb_array"``: one picture per env, each as
        :class:`RingAdvisorEnv`'s (``(256, 256, 3)`` ``uint8``, or the backend's own
        shape, :func:`carp_bench.envs.render.frame_shape`); otherwise None (``"human"``:
        env 0's ring is shown live, as :class:`RingAdvisorEnv`'s)."""
        if self.render_mode != "rgb_array":
            if self.render_mode == "human":
                self._draw()
            return None
        return tuple(self._frame(b) for b in range(self.num_envs))

    def close_extras(self, **kwargs) -> None:
        self._close_window()
        self.core.close()

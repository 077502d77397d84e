"""The batched episode engine shared by every environment view.

:class:`RingCore` runs ``batch_size`` independent episodes of one scenario on one world
backend: seeding, the initial queue, warm-up, humans (IDM + noise), advised vehicles
under the safety rule, advice holds, reward terms and episode metrics. The PettingZoo
env, the Gymnasium env and the Gymnasium vector env are thin views over it, so a given
seed gives the same trajectory in each.

Its parts live in small modules of their own: which vehicles are advised in
:mod:`~carp_bench.envs.placement`, the seed streams in :mod:`~carp_bench.envs.seeding` (an
episode seed ``s`` is split with ``numpy.random.SeedSequence(s).spawn(4)`` into world,
traits, drivers and placement streams, so an episode depends only on its seed and its
arguments, never on which other rings share the batch), the observation layout in
:mod:`~carp_bench.envs.observations`, and the metric running sums in
:class:`~carp_bench.scoring.accumulator.EpisodeAccumulator`. Nothing here tests a
backend's name: what a backend can do is read from its class
(:func:`carp_bench.world.backend_class`).

Order within one simulation step (all rings at once):

1. the drivers choose commands from their observations (advice in force *before* this
   step);
2. at a hold boundary the advisors' advice replaces the advice in force;
3. humans get ``max(0, v + (a_IDM + noise) dt)``; advised vehicles the safety rule's
   speed toward their driver's command; the backend moves everyone;
4. rewards are computed from the new state.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from carp_bench.behaviour.driver import (
    DEFAULT_TRAITS,
    DRIVER_OBS_DIM,
    DriverTraits,
    SimulatedDriver,
    TraitDistribution,
)
from carp_bench.behaviour.idm import idm_next_speed
from carp_bench.behaviour.safety import advised_next_speed
from carp_bench.envs.kernel import (TERMS as KERNEL_TERMS, DriverArrays, EpisodeArrays,
                                    FusedState, NoiseAhead, RecordArrays, SumArrays,
                                    WorldArrays, default_threads, kernel_params,
                                    run_fused_hold)
from carp_bench.envs.render import ring_frame
from carp_bench.envs.observations import (HISTORY_STEP_DIM, advisor_observation,
                                          driver_observation, history_step, with_history,
                                          with_traits)
from carp_bench.envs.placement import advised_indices, initial_queue, validate_placement
from carp_bench.envs.seeding import episode_streams
from carp_bench.scenarios import DEFAULT_SCENARIO, Scenario, get_scenario
from carp_bench.scoring.accumulator import EpisodeAccumulator
from carp_bench.validation import check_bool, positive_int
from carp_bench.world import DEFAULT_BACKEND, RingSimulation, backend_class, make_world

__all__ = ["RingCore", "RewardWeights", "REWARDS", "HOLD_TERMS", "validate_hold_steps",
           "check_options", "resolve_traits", "render_gui", "RENDER_MODES"]

REWARDS = ("pc", "rp", "system")
#: Reward terms averaged over a hold by :meth:`RingCore.run_hold` ("reward" is the chosen one).
HOLD_TERMS = KERNEL_TERMS
_NOISE_BLOCK = 256  # steps of human noise drawn at once per ring (speed only)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of ``R_RP`` (SPEC section 3; the action term is a penalty, Decision 1)."""

    speed: float = 1.0  # alpha_speed [1/(m/s)]
    headway: float = 1.0  # alpha_headway [1/m]
    action: float = 0.5  # alpha_action [1/(m/s)]


def validate_hold_steps(hold_steps, scenario: Scenario) -> int:
    """``hold_steps`` as an int, or a ValueError naming the allowed values."""
    if (isinstance(hold_steps, bool) or not isinstance(hold_steps, (int, np.integer))
            or not 1 <= hold_steps <= scenario.horizon_steps):
        raise ValueError(
            f"hold_steps={hold_steps!r} is invalid; allowed: an int in "
            f"[1, {scenario.horizon_steps}] (the paper's: {list(scenario.hold_steps_allowed)})"
        )
    return int(hold_steps)


def check_options(options, allowed: tuple[str, ...], warn_unknown: bool = False) -> Mapping:
    """``options`` of a view's ``reset``: None (returned as ``{}``) or a dict whose keys are
    among ``allowed``; a ``ValueError`` naming the allowed keys otherwise: an unknown key
    is refused, never ignored silently. ``warn_unknown``: an unknown key is ignored with a
    ``UserWarning`` naming it instead (the PettingZoo views: PettingZoo's own API tests
    reset with an option no env knows, ``{"options": 1}``). The values are checked where
    they are read."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ValueError(f"options={options!r} is invalid; allowed: None or a dict with keys "
                         f"among {list(allowed)}")
    unknown = [key for key in options if key not in allowed]
    if unknown:
        message = f"options has unknown keys {unknown}; allowed keys: {list(allowed)}"
        if not warn_unknown:
            raise ValueError(message)
        warnings.warn(f"{message} (the unknown ones are ignored)", UserWarning, stacklevel=3)
    return options


RENDER_MODES = (None, "human")


def render_gui(render_mode, backend: str) -> bool:
    """Whether ``render_mode`` asks for the simulator's own GUI (``gui=True``):
    ``"human"`` on a backend whose class ``supports_gui`` (sumo-gui, highway's window).
    On any other backend ``"human"`` is the view's pygame window
    (:class:`carp_bench.envs.render.RingWindow`, drawn by the view after its steps, not
    by the core) and this is False. ``ValueError`` for a mode not in :data:`RENDER_MODES`."""
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode={render_mode!r} is invalid; allowed: {list(RENDER_MODES)}")
    return render_mode == "human" and bool(backend_class(backend).supports_gui)


_TRAIT_FIELDS = [f.name for f in fields(DriverTraits)]


def resolve_traits(driver_traits, num_advised: int, distribution: TraitDistribution,
                   name: str = "driver_traits") -> list[DriverTraits] | None:
    """``None`` (sample per episode), or ``num_advised`` validated traits: ``driver_traits``
    is one :class:`DriverTraits` (or a dict of its fields) for every advised vehicle, or a
    sequence of ``num_advised`` of them. ``ValueError`` naming ``name`` otherwise."""
    if driver_traits is None:
        return None
    allowed = ("None, a DriverTraits (or a dict of its fields "
               f"{_TRAIT_FIELDS}), or a sequence of num_advised={num_advised} of them")

    def one(t) -> DriverTraits:
        if isinstance(t, DriverTraits):
            return t
        if isinstance(t, Mapping):
            unknown = [key for key in t if key not in _TRAIT_FIELDS]
            if not unknown:
                return DriverTraits(**t)
        raise ValueError(f"{name}={driver_traits!r} is invalid; allowed: {allowed}")

    if isinstance(driver_traits, (DriverTraits, Mapping)):
        traits = [one(driver_traits)] * num_advised
    elif isinstance(driver_traits, (str, bytes)) or not hasattr(driver_traits, "__iter__"):
        raise ValueError(f"{name}={driver_traits!r} is invalid; allowed: {allowed}")
    else:
        traits = [one(t) for t in driver_traits]
    if len(traits) != num_advised:
        raise ValueError(f"driver_traits has {len(traits)} entries; allowed: one DriverTraits "
                         f"or a sequence of num_advised={num_advised}")
    return [distribution.validate(t) for t in traits]


class RingCore:
    """``batch_size`` episodes of ``scenario`` with ``num_advised`` advised vehicles each.

    Arguments are validated here once for every view; see the env docstrings.
    ``observe_history=True`` keeps each advised vehicle's last ``hold_steps`` steps (PC
    state after the step, advice in force) for :meth:`observation`; it costs nothing when
    off. ``record=True`` keeps every vehicle's position and speed at every step
    (:meth:`trajectory`). Both are recorded by whichever execution runs the world's steps:
    on a ``fused_hold`` world (the default backend, numba) every step (warm-up, hold,
    single step) runs compiled (:mod:`carp_bench.envs.kernel`), elsewhere numpy.

    ``threads``: how many threads a compiled hold (and warm-up) may split its rings over
    (``None``: ``$CARP_BENCH_THREADS``, else ``min(2, os.cpu_count())``); the results are
    the same to the bit for any count (:func:`carp_bench.envs.kernel.run_fused_hold`).
    ``noise_steps``: steps of noise each ring (and driver) draws at once (default 256);
    the numbers do not depend on it (each ring's humans take N normals a step from its
    stream, each driver two), only when and how much memory: ``warmup_steps +
    horizon_steps`` draws a whole episode's at its reset.
    """

    def __init__(self, scenario: str | Scenario = DEFAULT_SCENARIO, *, batch_size: int = 1,
                 num_advised: int | None = None, hold_steps: int = 50, reward: str = "pc",
                 placement: str = "even", backend: str = DEFAULT_BACKEND,
                 driver_traits=None, trait_distribution: TraitDistribution | None = None,
                 reward_weights: RewardWeights = RewardWeights(), record: bool = False,
                 world: RingSimulation | None = None, gui: bool = False,
                 observe_history: bool = False, threads: int | None = None,
                 noise_steps: int = _NOISE_BLOCK) -> None:
        self.scenario = sc = get_scenario(scenario)
        self.threads = default_threads() if threads is None else positive_int(threads, "threads")
        self.hold_steps = validate_hold_steps(hold_steps, sc)
        if reward not in REWARDS:
            raise ValueError(f"reward={reward!r} is invalid; allowed: {list(REWARDS)}")
        validate_placement(placement)
        if num_advised is None:  # the road's default penetration
            num_advised = sc.num_advised
        if (isinstance(num_advised, bool) or not isinstance(num_advised, (int, np.integer))
                or not 1 <= num_advised <= sc.num_vehicles):
            raise ValueError(f"num_advised={num_advised!r} is invalid; allowed: an int in "
                             f"[1, {sc.num_vehicles}]")
        if trait_distribution is not None and not isinstance(trait_distribution, TraitDistribution):
            raise TypeError("trait_distribution must be a TraitDistribution or None")
        self.reward = reward
        self.placement = placement
        self.num_advised = k = int(num_advised)
        self.trait_distribution = trait_distribution or DEFAULT_TRAITS
        self.driver_traits = resolve_traits(driver_traits, k, self.trait_distribution)
        self.weights = reward_weights
        self.record = check_bool(record, "record")
        observe_history = check_bool(observe_history, "observe_history")  # before the world
        options = {"gui": True} if check_bool(gui, "gui") else {}
        self.world = world if world is not None else make_world(backend, sc, batch_size, **options)
        self.backend = self.world.name
        self.batch_size = B = self.world.batch_size
        N, H = sc.num_vehicles, sc.horizon_steps
        self.num_holds = math.ceil(H / self.hold_steps)

        self.noise_steps = positive_int(noise_steps, "noise_steps")
        self.drivers = SimulatedDriver(sc, B * k, self.noise_steps)
        self.ego_idx = np.zeros((B, k), dtype=np.intp)
        self.traits: list[list[DriverTraits]] = [[DriverTraits()] * k for _ in range(B)]
        self.seeds = np.zeros(B, dtype=np.int64)
        self.t = np.zeros(B, dtype=np.int64)  # steps since the horizon began
        self.done = np.ones(B, dtype=bool)
        self.collided = np.zeros(B, dtype=bool)
        self.advice = np.full((B, k), np.nan)
        self.prev_advice = np.full((B, k), np.nan)
        #: The episode metrics' running sums (see :mod:`carp_bench.scoring.accumulator`).
        self.accumulator = EpisodeAccumulator(B, N, k, H, self.num_holds, sc.step_s,
                                              emissions=self.world.measures_emissions)
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._noise = np.zeros((B, self.noise_steps, N))
        self._noise_t = np.zeros(B, dtype=np.int64)
        #: one compiled ring with a second thread to spare: its noise is drawn a block ahead
        self._ahead = (NoiseAhead(self._noise[0].shape)
                       if B == 1 and self.threads > 1 and self.world.fused_hold else None)
        self._rows = np.arange(B)[:, None]
        #: ego_idx as indices into a flattened (B, N) array: one take, not a 2-D gather
        self._ego_flat = self._rows * N + self.ego_idx
        if self.record:
            T = sc.total_steps + 1
            self.rec_positions = np.zeros((T, B, N), dtype=np.float32)
            self.rec_speeds = np.zeros((T, B, N), dtype=np.float32)
            self.rec_advice = np.full((H, B, k), np.nan, dtype=np.float32)
        self.last_terms: dict[str, np.ndarray] = {}
        self._all_rings = np.ones(B, dtype=bool)
        self._one_step = np.ones(B, dtype=np.int64)  # a fused step: one step for each ring
        self._update_action_term()
        self.observe_history = observe_history
        #: the last hold_steps steps of each advised vehicle, (B, k, hold_steps, 4): step
        #: ``t`` (0-based, of the horizon) in slot ``t % hold_steps``; None when off
        self._history = (np.zeros((B, k, self.hold_steps, HISTORY_STEP_DIM))
                         if self.observe_history else None)
        #: With gui=True on a backend that draws its own pictures (``frame_shape``), ring
        #: 0's picture is redrawn into the backend's window after the reset and every step.
        self._live = bool(gui) and type(self.world).frame_shape is not None
        self._fused_state: FusedState | None = None  # made on first use after a reset
        #: the compiled execution's constants (fixed for the core's life)
        self._kernel_params = kernel_params(sc, self.weights, self.reward)
        #: how many times :meth:`reset` has run (views rebuild what depends on traits)
        self.resets = 0
        self._trait_dicts: tuple = (None, {})  # (resets when made, ring -> its dicts)

    # ------------------------------------------------------------------ reset
    def reset(self, rings, seeds, driver_traits=None, record_warmup: bool = False,
              ring_traits=None):
        """Start new episodes on ``rings`` with ``seeds``; runs the warm-up.

        ``driver_traits`` fixes the traits of every reset ring (as the constructor's
        argument does); ``ring_traits`` gives them per reset ring (None entries: sampled).

        With ``record_warmup`` returns ``{"positions_m", "speeds_mps"}`` of the warm-up,
        each ``(warmup_steps + 1, len(rings), N)``; otherwise ``None``.
        """
        rings = np.atleast_1d(np.asarray(rings, dtype=np.intp))
        seeds = np.atleast_1d(np.asarray(seeds))
        if len(seeds) != len(rings):
            raise ValueError("one seed per reset ring is required")
        sc, k, N = self.scenario, self.num_advised, self.scenario.num_vehicles
        if ring_traits is not None:
            if (isinstance(ring_traits, (str, bytes, Mapping, DriverTraits))
                    or not hasattr(ring_traits, "__len__")):
                raise ValueError(f"ring_traits={ring_traits!r} is invalid; allowed: None or a "
                                 f"sequence of one entry per reset ring ({len(rings)}), each "
                                 "None (sampled) or a driver_traits value")
            if len(ring_traits) != len(rings):
                raise ValueError(f"ring_traits has {len(ring_traits)} entries; allowed: one "
                                 f"per reset ring ({len(rings)})")
            per_ring = [resolve_traits(t, k, self.trait_distribution) if t is not None
                        else self.driver_traits for t in ring_traits]
        else:
            fixed = (resolve_traits(driver_traits, k, self.trait_distribution)
                     if driver_traits is not None else self.driver_traits)
            per_ring = [fixed] * len(rings)
        self.resets += 1  # (after the checks: a refused reset is none)
        positions = np.zeros((len(rings), N))
        lanes = np.zeros((len(rings), N), dtype=np.intp)
        for r, (b, seed) in enumerate(zip(rings, seeds)):
            fixed = per_ring[r]
            seed = int(seed)
            streams = episode_streams(seed, k)
            rng = streams.world
            self._rngs[b] = rng  # (a block drawn ahead from the last one is not used)
            positions[r], lanes[r] = initial_queue(sc, rng)
            traits = fixed or [self.trait_distribution.sample(streams.traits) for _ in range(k)]
            self.traits[b] = list(traits)
            self.drivers.assign(b * k + np.arange(k), traits, streams.drivers)
            self.ego_idx[b] = advised_indices(self.placement, N, k, streams.placement)
            self.seeds[b] = seed
        self._ego_flat = self._rows * N + self.ego_idx
        if sc.num_lanes == 1:
            self.world.reset(rings, positions, np.zeros((len(rings), N)))
        else:  # version 0: advised vehicles keep their lane (their advice is a speed)
            keep = np.zeros((len(rings), N), dtype=bool)
            if not sc.advised_change_lanes:
                keep[np.arange(len(rings))[:, None], self.ego_idx[rings]] = True
            self.world.reset(rings, positions, np.zeros((len(rings), N)), lanes=lanes,
                             lane_keeping=keep)
        self._noise_t[rings] = 0
        self._fused_state = None  # (the drivers' memory may have been made anew)
        self.t[rings] = 0
        self.done[rings] = False
        self.collided[rings] = False
        self.advice[rings] = np.nan
        self.prev_advice[rings] = np.nan
        if self._history is not None:
            self._history[rings] = 0.0
        self._update_action_term()
        self.accumulator.reset(rings)
        active = np.zeros(self.batch_size, dtype=bool)
        active[rings] = True
        self._record(0, active)
        warm = None
        if self.world.fused_hold and not record_warmup:
            steps = np.where(active, sc.warmup_steps, 0)
            self._run_compiled(self.advice, steps, warmup=True)
            self.done[rings] = self.collided[rings]
            self._show()
            return None
        if record_warmup:
            warm = {"positions_m": np.zeros((sc.warmup_steps + 1, len(rings), N)),
                    "speeds_mps": np.zeros((sc.warmup_steps + 1, len(rings), N))}
        for w in range(sc.warmup_steps + 1):
            if warm is not None:
                warm["positions_m"][w] = self.world.positions_m[rings]
                warm["speeds_mps"][w] = self.world.speeds_mps[rings]
            if w == sc.warmup_steps:
                break
            self._advance(active, ego_commands=None)
            self._record(w + 1, active)
            self.collided |= self.world.collisions() & active
        self.done[rings] = self.collided[rings]
        self._show()
        return warm

    # ------------------------------------------------------------------ observations
    def _ego(self, array: np.ndarray) -> np.ndarray:
        return array.take(self._ego_flat)

    def advisor_obs(self) -> np.ndarray:
        """PC state of each advised vehicle ``(B, k, 3)``, normalised and clipped to [0, 1]
        (:func:`~carp_bench.envs.observations.advisor_observation`); read-only, computed
        once per state of the world."""
        return self.world.derived("advisor_obs", self._advisor_obs)

    def _advisor_obs(self) -> np.ndarray:
        # computed once per world state (the world's cache); read-only, as it is shared
        w = self.world
        obs = advisor_observation(self._ego(w.speeds_mps), self._ego(w.leader_speeds_mps),
                                  self._ego(w.gaps_m), self.scenario)
        obs.flags.writeable = False
        return obs

    def driver_obs(self, advisor_obs: np.ndarray | None = None, dtype=np.float64) -> np.ndarray:
        """Each driver's observation ``(B, k, 5)``: PC state, advice / v_max, advice active
        (:func:`~carp_bench.envs.observations.driver_observation`), as ``dtype``;
        ``advisor_obs``: the :meth:`advisor_obs` of this state, if the caller has it already."""
        if advisor_obs is None:
            advisor_obs = self.advisor_obs()
        return driver_observation(advisor_obs, self.advice, self.scenario, dtype)

    def simulated_commands(self, active: np.ndarray | None = None) -> np.ndarray:
        """Commands ``(B, k)`` of the built-in simulated drivers for this step."""
        k = self.num_advised
        # Drivers see float32 observations, exactly what the PettingZoo env hands out.
        obs = self.driver_obs(dtype=np.float32)
        if active is None or active.all():
            return self.drivers.act(obs.reshape(-1, DRIVER_OBS_DIM)).reshape(-1, k)
        commands = np.zeros((self.batch_size, k))
        rings = np.flatnonzero(active)
        index = (rings[:, None] * k + np.arange(k)).ravel()
        obs = obs[rings].reshape(-1, DRIVER_OBS_DIM)
        commands[rings] = self.drivers.act(obs, index).reshape(-1, k)
        return commands

    def advice_due(self) -> np.ndarray:
        """``(B,)``: does the next step start a hold (the advisor's action is read)?"""
        return ~self.done & (self.t % self.hold_steps == 0)

    def remaining_in_hold(self) -> np.ndarray:
        """Steps until the next hold boundary or the horizon end ``(B,)``."""
        to_boundary = self.hold_steps - self.t % self.hold_steps
        return np.minimum(to_boundary, self.scenario.horizon_steps - self.t)

    def trait_dicts(self, ring: int) -> list[dict]:
        """Ring ``ring``'s drivers' traits as dicts (``DriverTraits.as_dict``), made once per
        reset: what the views put in every info. Shared: a view copies them per step."""
        made, rings = self._trait_dicts
        if made != self.resets:
            made, rings = self._trait_dicts = (self.resets, {})
        dicts = rings.get(ring)
        if dicts is None:
            dicts = rings[ring] = [t.as_dict() for t in self.traits[ring]]
        return dicts

    def advisor_obs_with_traits(self) -> np.ndarray:
        """:meth:`advisor_obs` plus each driver's normalised traits ``(B, k, 5)`` (TA-RP)."""
        return with_traits(self.advisor_obs(), self.traits)

    @property
    def history_steps(self) -> int:
        """Steps of history in :meth:`observation`: ``hold_steps`` with ``observe_history``,
        else 0."""
        return self.hold_steps if self.observe_history else 0

    def advisor_history(self) -> np.ndarray:
        """The last ``hold_steps`` steps of each advised vehicle ``(B, k, hold_steps, 4)``,
        oldest first (:func:`~carp_bench.envs.observations.history_step`; steps before the
        horizon began are 0). At a hold boundary it is the hold just run (after a shorter
        last hold of the horizon, its oldest steps are from the hold before)."""
        if self._history is None:
            raise RuntimeError("the history is kept only with observe_history=True")
        d = self.hold_steps
        order = (self.t[:, None] + np.arange(d)) % d  # slot of the oldest kept step first
        return np.take_along_axis(self._history, order[:, None, :, None], axis=2)

    def observation(self, observe_traits: bool = False) -> np.ndarray:
        """What an advisor observes ``(B, k, 3 [+2] [+4 hold_steps])``: the PC state, the
        normalised traits with ``observe_traits``, and :meth:`advisor_history` flattened
        when the core keeps it (``observe_history``). Every view and the runner build the
        advisor observation here."""
        obs = self.advisor_obs_with_traits() if observe_traits else self.advisor_obs()
        if self._history is not None:
            obs = with_history(obs, self.advisor_history())
        return obs

    def run_hold(self, advice_mps: np.ndarray, rings: np.ndarray | None = None) -> dict:
        """Advise ``rings`` (bool ``(B,)``, default all) and simulate one hold with the
        simulated drivers; returns the mean of each reward term over the hold ``(B, k)``.

        The hold ends at the next hold boundary or the horizon, so the last hold of the
        horizon may be shorter. Drivers act on what they saw before each step, as in the
        PettingZoo env: new advice reaches their observations one step after it is given.
        ``advice_mps`` ``(B, k)`` may hold NaN (no advice for that hold).
        """
        if rings is None:
            rings = self._all_rings
        steps = np.where(rings & ~self.done, self.remaining_in_hold(), 0)
        sums = self._system_sums()
        if self.world.fused_hold:
            # the whole hold in one compiled call (carp_bench.envs.kernel)
            before = self.advice.copy()
            self.set_advice(advice_mps, rings)
            terms = self._run_compiled(before, steps)
            self._show()
            return self._with_system_reward(terms, sums, steps)
        shape = (self.batch_size, self.num_advised)
        before_sums = sums
        sums = {name: np.zeros(shape) for name in HOLD_TERMS}
        taken = np.zeros(self.batch_size)
        for s in range(int(steps.max(initial=0))):
            active = rings & (steps > s) & ~self.done
            every = active.all()  # the usual step: no masks (the same numbers)
            if not every and not active.any():
                break
            commands = self.simulated_commands(None if every else active)
            if s == 0:
                self.set_advice(advice_mps, rings)
            terms = self._step(commands, None if every else active)
            taken += active
            for name, total in sums.items():
                if every:
                    total += terms[name]
                else:
                    total[active] += terms[name][active]
        self._show()
        divisor = np.maximum(taken, 1)[:, None]
        return self._with_system_reward({name: total / divisor for name, total in sums.items()},
                                        before_sums, taken)

    def _system_sums(self):
        """The all-vehicle speed sums so far (``reward="system"``; else None)."""
        if self.reward != "system":
            return None
        arrays = self.accumulator.kernel_arrays()
        return arrays["sum_v"].copy(), arrays["sum_v2"].copy()

    def _with_system_reward(self, terms: dict, before, steps) -> dict:
        """``reward="system"``: each advisor's reward is the system score of the steps just
        run, ``mu - log10(max(sigma, 0.01))`` with ``mu`` / ``sigma`` the mean and std of
        all vehicles' speeds over those steps [m/s] (the board's score, per hold; shared by
        every advised vehicle of the ring; 0 for a ring that did not step)."""
        if before is None:
            return terms
        arrays = self.accumulator.kernel_arrays()
        count = np.maximum(np.asarray(steps, dtype=float), 1.0) * self.scenario.num_vehicles
        mean = (arrays["sum_v"] - before[0]) / count
        var = np.maximum((arrays["sum_v2"] - before[1]) / count - mean * mean, 0.0)
        score = mean - np.log10(np.maximum(np.sqrt(var), 0.01))
        score = np.where(np.asarray(steps) > 0, score, 0.0)
        terms["reward"] = np.broadcast_to(score[:, None], terms["reward"].shape).copy()
        return terms

    # ------------------------------------------------------------------ step
    def set_advice(self, advice_mps: np.ndarray, rings: np.ndarray) -> None:
        """Advice ``(B, k)`` [m/s] (NaN: none) for ``rings`` (bool ``(B,)``) at a hold start."""
        rings = rings & self.advice_due()
        a = np.clip(np.asarray(advice_mps, dtype=float), 0.0, self.scenario.max_advice_mps)
        self.prev_advice[rings] = self.advice[rings]
        self.advice[rings] = a[rings]
        self._update_action_term()
        hold = self.t // self.hold_steps
        b = np.flatnonzero(rings)
        self.accumulator.log_advice(b, hold[b], a[b])

    def _update_action_term(self) -> None:
        # R_RP's advice-change penalty (B, k): it changes only when advice is given
        change = np.abs(self.advice - self.prev_advice)
        change[np.isnan(change)] = 0.0
        self._action_term = -self.weights.action * change

    def step(self, commands: np.ndarray, active: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """One simulation step of the rings ``active`` (default: all not done).

        ``commands`` ``(B, k)`` are the drivers' speed commands [m/s]. Returns the reward
        terms ``(B, k)`` of this step (of the rings that stepped; 0 for the others on a
        compiled world). On a ``fused_hold`` world (numba) the step is one compiled call
        (the kernel with these commands); otherwise the numpy step. A live window
        (``gui``) is redrawn after it.
        """
        sums = self._system_sums()
        stepping = (~self.done if active is None else active & ~self.done).astype(float)
        terms = self._with_system_reward(self._step(commands, active), sums, stepping)
        self._show()
        return terms

    def _step(self, commands: np.ndarray, active: np.ndarray | None = None) -> dict:
        # :meth:`step`, without the redraw (a hold's steps draw nothing)
        if active is None:
            active = ~self.done
        else:
            active = active & ~self.done
        if self.world.fused_hold:
            return self._fused_step(commands, active)
        every = active.all()
        self._advance(active, ego_commands=commands, every=every)
        sc, w = self.scenario, self.world
        rows = slice(None) if every else np.flatnonzero(active)
        t = self.t[rows].copy()
        self.t[rows] += 1
        v, gaps = w.speeds_mps, w.gaps_m
        ego_v = self._ego(v)
        N = sc.num_vehicles
        mean_v = self.accumulator.add_step(rows, t, v, ego_v, w.extra_metrics())
        if self._history is not None:
            self._log_history(rows, t)
        if self.record:
            self._record(sc.warmup_steps + self.t, active)
            idx = np.flatnonzero(active)
            self.rec_advice[self.t[idx] - 1, idx] = self.advice[idx]
        self.collided |= w.collisions() & active
        self.done |= active & (self.collided | (self.t >= sc.horizon_steps))
        speed_term = self.weights.speed * mean_v[:, None]
        headway_term = (-self.weights.headway / N) * gaps.sum(axis=1)[:, None]
        action_term = self._action_term.copy()  # changes only when advice is given
        zero = 0.0 * ego_v  # (B, k): the ring terms broadcast to every advised vehicle
        terms = {"ego_speed": ego_v, "speed_term": speed_term + zero,
                 "headway_term": headway_term + zero, "action_term": action_term}
        if not every:  # the rings that did not step have no terms (as in the kernel)
            still = ~active
            for value in terms.values():
                value[still] = 0.0
        return self._step_terms(terms)

    def _fused_step(self, commands: np.ndarray, active: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`step` of the rings ``active`` in one compiled call: the same
        trajectories as the numpy step; the terms from the kernel's sums, which add over
        vehicles in plain order (the last bits of the speed and headway terms may differ
        from numpy's, as for holds)."""
        shape = self.advice.shape  # (rings, advised vehicles): the kernel reads it unchecked
        if not (type(commands) is np.ndarray and commands.shape == shape
                and commands.dtype == np.float64 and commands.flags.c_contiguous):
            try:  # broadcast as the numpy step does; one dtype and layout, one compiled version
                commands = np.ascontiguousarray(np.broadcast_to(commands, shape),
                                                dtype=np.float64)
            except ValueError:
                raise ValueError(f"commands has shape {np.shape(commands)}; allowed: {shape} "
                                 "(rings, advised vehicles) or one that broadcasts to it") from None
        steps = self._one_step if active.all() else active.astype(np.int64)
        means = self._run_compiled(self.advice, steps, commands=commands)
        return self._step_terms({name: means[name] for name in HOLD_TERMS if name != "reward"})

    def _step_terms(self, terms: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A step's ``ego_speed``, ``speed_term``, ``headway_term`` and ``action_term``
        completed with ``rp``, ``pc`` and ``reward``; kept as ``last_terms``, the GUI shown."""
        terms["rp"] = terms["speed_term"] + terms["headway_term"] + terms["action_term"]
        terms["pc"] = terms["ego_speed"]
        terms["reward"] = terms[self.reward if self.reward != "system" else "pc"]  # system: set by the caller
        self.last_terms = terms
        return terms

    def _log_history(self, rows, t: np.ndarray) -> None:
        """Keep the step just taken by rings ``rows`` (their horizon step was ``t``): the PC
        state now and the advice in force during it."""
        step = history_step(self.advisor_obs()[rows], self.advice[rows], self.scenario)
        rings = np.arange(self.batch_size)[rows]
        self._history[rings, :, t % self.hold_steps] = step

    def _advance(self, active: np.ndarray, ego_commands: np.ndarray | None,
                 every: bool | None = None) -> None:
        """Move the ``active`` rings one step; advised vehicles follow ``ego_commands``.
        ``every``: ``active.all()``, if the caller knows it."""
        if every is None:
            every = active.all()
        sc, w = self.scenario, self.world
        v, lead, gaps = w.speeds_mps, w.leader_speeds_mps, w.gaps_m
        noise = sc.accel_noise_std_mps2 * self._human_noise(active)
        next_v = idm_next_speed(v, lead, gaps, sc.idm, sc.step_s, noise)
        if ego_commands is not None:
            # version 1's advised vehicle takes the humans' draw at its place (version 0's
            # rule has no noise: the draw is made and not used, as before, and not gathered)
            ego_noise = self._ego(noise) if sc.advised_following == "idm" else 0.0
            ego_next = advised_next_speed(ego_commands, self._ego(v), self._ego(lead),
                                          self._ego(gaps), sc, ego_noise)
            next_v[self._rows, self.ego_idx] = ego_next
        w.step(next_v, None if every else active)

    def _compiled_state(self) -> FusedState:
        """What the compiled execution reads and writes: this core's arrays and those of
        its world, drivers and accumulator (each through its ``kernel_arrays``)."""
        if self._fused_state is None:
            self._fused_state = FusedState(
                WorldArrays(**self.world.kernel_arrays()),
                EpisodeArrays(self.ego_idx, self.t, self.done, self.collided, self.advice,
                              self.advice, self.prev_advice),
                self._noise, self._noise_t, DriverArrays(**self.drivers.kernel_arrays()),
                SumArrays(**self.accumulator.kernel_arrays()),
                self._record_arrays(), self._kernel_params,
                self._refill_noise, self.drivers.refill)
        return self._fused_state

    def _record_arrays(self) -> RecordArrays:
        """What the kernel records per step: the history (``observe_history``) and the
        trajectories (``record``), or empty arrays where it records nothing."""
        none3, none4 = np.zeros((0, 0, 0), np.float32), np.zeros((0, 0, 0, 0))
        history = self._history if self._history is not None else none4
        if self.record:
            return RecordArrays(self._history is not None, history, True, self.rec_positions,
                                self.rec_speeds, self.rec_advice, self.scenario.warmup_steps)
        return RecordArrays(self._history is not None, history, False, none3, none3, none3,
                            self.scenario.warmup_steps)

    def _run_compiled(self, advice_before, steps, warmup: bool = False, commands=None):
        """:func:`~carp_bench.envs.kernel.run_fused_hold` on this core; the world is told
        what the kernel computed of its new state (the views read it next, for free)."""
        terms, gaps, pc = run_fused_hold(self._compiled_state(), advice_before, steps,
                                         self.threads, warmup, commands)
        self.world.state_changed(gaps=gaps, advisor_obs=pc)
        return terms

    def _refill_noise(self, b: int) -> None:
        """Draw ring ``b``'s next block of the humans' noise from its generator (drawn
        ahead, the same numbers, for one compiled ring: :class:`~carp_bench.envs.kernel.NoiseAhead`)."""
        if self._ahead is not None:
            self._ahead.next_block(self._rngs[b], self._noise[b])
        else:
            self._rngs[b].standard_normal(out=self._noise[b])

    def _human_noise(self, active: np.ndarray) -> np.ndarray:
        j = self._noise_t % self.noise_steps
        if self.batch_size == 1:  # one ring: no masks, no gathers
            j0 = int(j[0])
            if active[0]:
                if j0 == 0:
                    self._refill_noise(0)
                self._noise_t[0] += 1
            return self._noise[:, j0]
        for b in np.flatnonzero(active & (j == 0)):
            self._refill_noise(b)
        self._noise_t[active] += 1
        if (j == j[0]).all():  # rings in step: a strided view, no gather
            return self._noise[:, j[0]]
        return self._noise[np.arange(self.batch_size), j]

    def _record(self, row, active: np.ndarray) -> None:
        if not self.record:
            return
        b = np.flatnonzero(active)
        rows = np.broadcast_to(row, (self.batch_size,))[b]
        self.rec_positions[rows, b] = self.world.positions_m[b]
        self.rec_speeds[rows, b] = self.world.speeds_mps[b]

    # ------------------------------------------------------------------ results
    def episode_metrics(self, b: int) -> list[dict]:
        """Metrics of ring ``b``'s episode so far, one dict per advised vehicle
        (:meth:`~carp_bench.scoring.accumulator.EpisodeAccumulator.episode_metrics`)."""
        return self.accumulator.episode_metrics(
            b, int(self.t[b]), collided=bool(self.collided[b]), seed=int(self.seeds[b]),
            ego_vehicles=self.ego_idx[b], traits=[t.as_dict() for t in self.traits[b]])

    @property
    def advice_log(self) -> np.ndarray:
        """Advice given at each hold ``(B, holds, k)`` [m/s] (NaN: none); read-only."""
        return self.accumulator.advice_log

    @property
    def ego_speed_log(self) -> np.ndarray:
        """Advised vehicles' speeds after each horizon step ``(H, B, k)`` [m/s]; read-only."""
        return self.accumulator.ego_speed_log

    def trajectory(self, b: int = 0) -> dict[str, np.ndarray]:
        """Recorded positions/speeds ``(steps + 1, N)`` incl. warm-up, and advice ``(H, k)``."""
        if not self.record:
            raise RuntimeError("trajectories are recorded only with record=True")
        end = self.scenario.warmup_steps + int(self.t[b]) + 1
        return {"positions_m": self.rec_positions[:end, b].copy(),
                "speeds_mps": self.rec_speeds[:end, b].copy(),
                "advice_mps": self.rec_advice[: int(self.t[b]), b].copy(),
                "advised_vehicles": self.ego_idx[b].copy(),
                "warmup_steps": self.scenario.warmup_steps,
                "step_s": self.scenario.step_s}

    def frame(self, b: int = 0) -> np.ndarray:
        """Ring ``b``'s picture, the advised vehicles highlighted: the backend's own
        (:meth:`~carp_bench.world.RingSimulation.render_frame`, told the advised vehicles
        and the advice in force) where its class has a ``frame_shape``, else the ring from
        above (:func:`~carp_bench.envs.render.ring_frame`, ``(256, 256, 3)``). The shape is
        :func:`~carp_bench.envs.render.frame_shape` of the backend."""
        w, sc = self.world, self.scenario
        if type(w).frame_shape is not None:
            return w.render_frame(b, self.ego_idx[b], self.advice[b])
        return ring_frame(w.positions_m[b], sc.ring_length_m, self.ego_idx[b], w.speeds_mps[b],
                          sc.v_max_mps, lanes=w.lanes[b], num_lanes=sc.num_lanes,
                          merge_lane_m=sc.merge_lane_m)

    def _show(self) -> None:
        """Redraw ring 0 into the backend's window (gui=True on a backend that draws)."""
        if self._live:
            self.frame(0)

    def close(self) -> None:
        if self._ahead is not None:
            self._ahead.drop()
        self.world.close()

    def __getstate__(self) -> dict:
        # a copy (pickle, deepcopy) reads the generators' states: never during a draw ahead
        if self._ahead is not None:
            self._ahead.wait()
        return self.__dict__

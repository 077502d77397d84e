"""The batched episode engine shared by every environment view.

:class:`RingCore` runs ``batch_size`` independent episodes of one scenario on one world
backend: seeding, the initial queue, warm-up, humans (IDM + noise), advised vehicles
under the safety rule, advice holds, reward terms and episode metrics. The PettingZoo
env, the Gymnasium env and the Gymnasium vector env are thin views over it, so a given
seed gives the same trajectory in each.

Seeding. An episode seed ``s`` is expanded with ``numpy.random.SeedSequence(s).spawn(4)``
into independent streams: world (initial gaps and the humans' acceleration noise),
traits, drivers (one child per advised vehicle: instruction noise and human-mode noise),
placement. An episode depends only on its seed and its arguments, never on which other
rings share the batch or on global random state.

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
from dataclasses import dataclass
from typing import Sequence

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
from carp_bench.scenarios import Scenario, get_scenario
from carp_bench.scoring import ego_metrics
from carp_bench.world import RingSimulation, make_world

__all__ = ["RingCore", "RewardWeights", "REWARDS", "HOLD_TERMS", "PLACEMENTS",
           "ADVISOR_OBS_DIM", "validate_hold_steps", "resolve_traits", "EpisodeSeeder",
           "render_gui", "RENDER_MODES", "resolve_num_advised", "advised_indices"]

REWARDS = ("pc", "rp")
#: Reward terms averaged over a hold by :meth:`RingCore.run_hold` ("reward" is the chosen one).
HOLD_TERMS = ("reward", "ego_speed", "speed_term", "headway_term", "action_term")
PLACEMENTS = ("even", "random", "platoon")
ADVISOR_OBS_DIM = 3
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


RENDER_MODES = (None, "human")
_GUI_BACKENDS = ("sumo", "traci")


def render_gui(render_mode, backend: str) -> bool:
    """Whether ``render_mode`` asks for SUMO's GUI; ``ValueError`` if it is not allowed."""
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode={render_mode!r} is invalid; allowed: {list(RENDER_MODES)}")
    if render_mode == "human" and backend not in _GUI_BACKENDS:
        raise ValueError(f"render_mode='human' shows sumo-gui and needs backend in "
                         f"{list(_GUI_BACKENDS)}; got backend={backend!r}")
    return render_mode == "human"


def resolve_traits(driver_traits, num_advised: int,
                   distribution: TraitDistribution) -> list[DriverTraits] | None:
    """``None`` (sample per episode), or ``num_advised`` validated traits."""
    if driver_traits is None:
        return None
    if isinstance(driver_traits, dict):
        driver_traits = DriverTraits(**driver_traits)
    if isinstance(driver_traits, DriverTraits):
        driver_traits = [driver_traits] * num_advised
    traits = [DriverTraits(**t) if isinstance(t, dict) else t for t in driver_traits]
    if len(traits) != num_advised:
        raise ValueError(f"driver_traits has {len(traits)} entries; allowed: one DriverTraits "
                         f"or a sequence of num_advised={num_advised}")
    return [distribution.validate(t) for t in traits]


def resolve_num_advised(num_advised, penetration, num_vehicles: int) -> int:
    """The number of advised vehicles from ``num_advised`` or ``penetration``.

    ``penetration`` is the fraction of vehicles advised, in ``(0, 1]``; it is rounded to
    the nearest count (halves up) and never below one vehicle: on ``carp/Ring-v0``'s 40
    vehicles 0.025 -> 1, 0.05 -> 2, 0.1 -> 4, 0.25 -> 10, 0.5 -> 20, 1.0 -> 40. Give one of
    the two; with neither, one vehicle is advised.
    """
    if penetration is None:
        return 1 if num_advised is None else num_advised
    if num_advised is not None:
        raise ValueError("give num_advised or penetration, not both "
                         f"(num_advised={num_advised!r}, penetration={penetration!r})")
    if (isinstance(penetration, bool) or not isinstance(penetration, (int, float, np.floating))
            or not 0.0 < penetration <= 1.0):
        raise ValueError(f"penetration={penetration!r} is invalid; allowed: a fraction in (0, 1]")
    return max(1, int(math.floor(penetration * num_vehicles + 0.5)))


def advised_indices(placement: str, num_vehicles: int, num_advised: int,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """Indices of the advised vehicles (vehicle 0 is the tail of the initial queue).

    ``even``: ``round(j N / k)``, spread evenly round the ring; ``platoon``: ``0 .. k-1``,
    one behind the other; ``random``: ``k`` distinct vehicles drawn per episode.
    """
    if placement == "even":
        idx = np.floor(np.arange(num_advised) * num_vehicles / num_advised + 0.5)
        return idx.astype(np.intp)
    if placement == "platoon":
        return np.arange(num_advised, dtype=np.intp)
    return np.sort(rng.choice(num_vehicles, size=num_advised, replace=False)).astype(np.intp)


class EpisodeSeeder:
    """Episode seeds for ``reset(seed=...)``: an explicit seed is the episode's seed and
    reseeds the generator from which unseeded resets draw theirs, so a run is fixed by
    its first seed."""

    SPACE = 2**31 - 1

    def __init__(self) -> None:
        self._rng = np.random.default_rng()

    def __call__(self, seed: int | None) -> int:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            return seed
        return int(self._rng.integers(self.SPACE))


class RingCore:
    """``batch_size`` episodes of ``scenario`` with ``num_advised`` advised vehicles each.

    Arguments are validated here once for every view; see the env docstrings.
    """

    def __init__(self, scenario: str | Scenario = "carp/Ring-v0", *, batch_size: int = 1,
                 num_advised: int = 1, hold_steps: int = 50, reward: str = "pc",
                 placement: str = "even", backend: str = "numpy",
                 driver_traits=None, trait_distribution: TraitDistribution | None = None,
                 reward_weights: RewardWeights = RewardWeights(), record: bool = False,
                 world: RingSimulation | None = None, gui: bool = False) -> None:
        self.scenario = sc = get_scenario(scenario)
        self.hold_steps = validate_hold_steps(hold_steps, sc)
        if reward not in REWARDS:
            raise ValueError(f"reward={reward!r} is invalid; allowed: {list(REWARDS)}")
        if placement not in PLACEMENTS:
            raise ValueError(f"placement={placement!r} is invalid; allowed: {list(PLACEMENTS)}")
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
        self.record = bool(record)
        options = {"gui": True} if gui else {}
        self.world = world if world is not None else make_world(backend, sc, batch_size, **options)
        self.backend = self.world.name
        self.batch_size = B = self.world.batch_size
        N, H = sc.num_vehicles, sc.horizon_steps
        self.num_holds = math.ceil(H / self.hold_steps)

        self.drivers = SimulatedDriver(sc, B * k)
        self.ego_idx = np.zeros((B, k), dtype=np.intp)
        self.traits: list[list[DriverTraits]] = [[DriverTraits()] * k for _ in range(B)]
        self.seeds = np.zeros(B, dtype=np.int64)
        self.t = np.zeros(B, dtype=np.int64)  # steps since the horizon began
        self.done = np.ones(B, dtype=bool)
        self.collided = np.zeros(B, dtype=bool)
        self.advice = np.full((B, k), np.nan)
        self.prev_advice = np.full((B, k), np.nan)
        self.advice_log = np.full((B, self.num_holds, k), np.nan)
        self.ego_speed_log = np.zeros((H, B, k))
        self._sum_v = np.zeros(B)
        self._sum_v2 = np.zeros(B)
        self._sum_spread = np.zeros(B)
        self._extra_sums: dict[str, np.ndarray] = {}
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._noise = np.zeros((B, _NOISE_BLOCK, N))
        self._noise_t = np.zeros(B, dtype=np.int64)
        self._rows = np.arange(B)[:, None]
        if self.record:
            T = sc.total_steps + 1
            self.rec_positions = np.zeros((T, B, N), dtype=np.float32)
            self.rec_speeds = np.zeros((T, B, N), dtype=np.float32)
            self.rec_advice = np.full((H, B, k), np.nan, dtype=np.float32)
        self.last_terms: dict[str, np.ndarray] = {}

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
            if len(ring_traits) != len(rings):
                raise ValueError(f"ring_traits has {len(ring_traits)} entries; allowed: one "
                                 f"per reset ring ({len(rings)})")
            per_ring = [resolve_traits(t, k, self.trait_distribution) if t is not None
                        else self.driver_traits for t in ring_traits]
        else:
            fixed = (resolve_traits(driver_traits, k, self.trait_distribution)
                     if driver_traits is not None else self.driver_traits)
            per_ring = [fixed] * len(rings)
        positions = np.zeros((len(rings), N))
        for r, (b, seed) in enumerate(zip(rings, seeds)):
            fixed = per_ring[r]
            seed = int(seed)
            if seed < 0:
                raise ValueError(f"seed={seed!r} is invalid; allowed: an int >= 0")
            world_ss, trait_ss, driver_ss, place_ss = np.random.SeedSequence(seed).spawn(4)
            rng = np.random.Generator(np.random.PCG64(world_ss))
            self._rngs[b] = rng
            gaps = rng.uniform(*sc.initial_gap_range_m, size=N)
            queue = np.zeros(N)
            queue[1:] = np.cumsum(gaps[:-1] + sc.vehicle_length_m)
            # The queue's tail is a random vehicle, so the advised vehicles meet the wave
            # at a random phase when the warm-up ends.
            positions[r] = np.roll(queue, int(rng.integers(N)))
            trait_rng = np.random.Generator(np.random.PCG64(trait_ss))
            traits = fixed or [self.trait_distribution.sample(trait_rng) for _ in range(k)]
            self.traits[b] = list(traits)
            driver_rngs = [np.random.Generator(np.random.PCG64(s)) for s in driver_ss.spawn(k)]
            self.drivers.assign(b * k + np.arange(k), traits, driver_rngs)
            self.ego_idx[b] = advised_indices(self.placement, N, k,
                                              np.random.Generator(np.random.PCG64(place_ss)))
            self.seeds[b] = seed
        self.world.reset(rings, positions, np.zeros((len(rings), N)))
        self._noise_t[rings] = 0
        self.t[rings] = 0
        self.done[rings] = False
        self.collided[rings] = False
        self.advice[rings] = np.nan
        self.prev_advice[rings] = np.nan
        self.advice_log[rings] = np.nan
        self._sum_v[rings] = 0.0
        self._sum_v2[rings] = 0.0
        self._sum_spread[rings] = 0.0
        for v in self._extra_sums.values():
            v[rings] = 0.0
        active = np.zeros(self.batch_size, dtype=bool)
        active[rings] = True
        self._record(0, active)
        warm = None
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
        return warm

    # ------------------------------------------------------------------ observations
    def _ego(self, array: np.ndarray) -> np.ndarray:
        return array[self._rows, self.ego_idx]

    def advisor_obs(self) -> np.ndarray:
        """PC state of each advised vehicle ``(B, k, 3)``, normalised and clipped to [0, 1]."""
        sc = self.scenario
        w = self.world
        obs = np.empty(self.ego_idx.shape + (ADVISOR_OBS_DIM,))
        obs[..., 0] = self._ego(w.speeds_mps)
        obs[..., 1] = self._ego(w.leader_speeds_mps)
        obs[..., :2] *= 1.0 / sc.v_max_mps
        obs[..., 2] = self._ego(w.gaps_m) * (1.0 / sc.h_max_m)
        return np.clip(obs, 0.0, 1.0, out=obs)

    def driver_obs(self) -> np.ndarray:
        """Each driver's observation ``(B, k, 5)``: PC state, advice / v_max, advice active."""
        active = ~np.isnan(self.advice)
        obs = np.empty(self.ego_idx.shape + (DRIVER_OBS_DIM,))
        obs[..., :ADVISOR_OBS_DIM] = self.advisor_obs()
        obs[..., 3] = np.clip(np.where(active, self.advice, 0.0) / self.scenario.v_max_mps, 0, 1)
        obs[..., 4] = active
        return obs

    def simulated_commands(self, active: np.ndarray | None = None) -> np.ndarray:
        """Commands ``(B, k)`` of the built-in simulated drivers for this step."""
        k = self.num_advised
        # Drivers see float32 observations, exactly what the PettingZoo env hands out.
        obs = self.driver_obs().astype(np.float32)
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

    def advisor_obs_with_traits(self) -> np.ndarray:
        """:meth:`advisor_obs` plus each driver's normalised traits ``(B, k, 5)`` (TA-RP)."""
        traits = np.array([[t.normalised() for t in ring] for ring in self.traits])
        return np.concatenate([self.advisor_obs(), np.clip(traits, 0.0, 1.0)], axis=-1)

    def run_hold(self, advice_mps: np.ndarray, rings: np.ndarray | None = None) -> dict:
        """Advise ``rings`` (bool ``(B,)``, default all) and simulate one hold with the
        simulated drivers; returns the mean of each reward term over the hold ``(B, k)``.

        The hold ends at the next hold boundary or the horizon, so the last hold of the
        horizon may be shorter. Drivers act on what they saw before each step, as in the
        PettingZoo env: new advice reaches their observations one step after it is given.
        ``advice_mps`` ``(B, k)`` may hold NaN (no advice for that hold).
        """
        if rings is None:
            rings = np.ones(self.batch_size, dtype=bool)
        steps = np.where(rings & ~self.done, self.remaining_in_hold(), 0)
        shape = (self.batch_size, self.num_advised)
        sums = {name: np.zeros(shape) for name in HOLD_TERMS}
        taken = np.zeros(self.batch_size)
        for s in range(int(steps.max(initial=0))):
            active = rings & (steps > s) & ~self.done
            if not active.any():
                break
            commands = self.simulated_commands(active)
            if s == 0:
                self.set_advice(advice_mps, rings)
            terms = self.step(commands, active)
            taken += active
            every = active.all()
            for name, total in sums.items():
                if every:
                    total += terms[name]
                else:
                    total[active] += terms[name][active]
        divisor = np.maximum(taken, 1)[:, None]
        return {name: total / divisor for name, total in sums.items()}

    # ------------------------------------------------------------------ step
    def set_advice(self, advice_mps: np.ndarray, rings: np.ndarray) -> None:
        """Advice ``(B, k)`` [m/s] (NaN: none) for ``rings`` (bool ``(B,)``) at a hold start."""
        rings = rings & self.advice_due()
        a = np.clip(np.asarray(advice_mps, dtype=float), 0.0, self.scenario.max_advice_mps)
        self.prev_advice[rings] = self.advice[rings]
        self.advice[rings] = a[rings]
        hold = self.t // self.hold_steps
        b = np.flatnonzero(rings)
        self.advice_log[b, hold[b]] = a[b]

    def step(self, commands: np.ndarray, active: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """One simulation step of the rings ``active`` (default: all not done).

        ``commands`` ``(B, k)`` are the drivers' speed commands [m/s]. Returns the reward
        terms ``(B, k)`` of this step.
        """
        if active is None:
            active = ~self.done
        else:
            active = active & ~self.done
        self._advance(active, ego_commands=commands)
        sc, w = self.scenario, self.world
        rows = slice(None) if active.all() else np.flatnonzero(active)
        t = self.t[rows].copy()
        self.t[rows] += 1
        v, gaps = w.speeds_mps, w.gaps_m
        ego_v = self._ego(v)
        if isinstance(rows, slice) and (t == t[0]).all():
            self.ego_speed_log[t[0]] = ego_v
        else:
            idx = np.flatnonzero(active)
            self.ego_speed_log[self.t[idx] - 1, idx] = ego_v[idx]
        N = sc.num_vehicles
        s1 = v.sum(axis=1)
        s2 = np.einsum("bi,bi->b", v, v)
        self._sum_v[rows] += s1[rows]
        self._sum_v2[rows] += s2[rows]
        mean_v = s1 / N
        self._sum_spread[rows] += np.sqrt(np.maximum(s2 / N - mean_v * mean_v, 0.0))[rows]
        for name, value in w.extra_metrics().items():
            # per vehicle, so the ego's share is known (episode_metrics sums the rings)
            self._extra_sums.setdefault(name, np.zeros((self.batch_size, N)))[rows] += value[rows]
        if self.record:
            self._record(sc.warmup_steps + self.t, active)
            idx = np.flatnonzero(active)
            self.rec_advice[self.t[idx] - 1, idx] = self.advice[idx]
        self.collided |= w.collisions() & active
        self.done |= active & (self.collided | (self.t >= sc.horizon_steps))
        change = np.abs(self.advice - self.prev_advice)
        change[np.isnan(change)] = 0.0
        speed_term = self.weights.speed * mean_v[:, None]
        headway_term = (-self.weights.headway / N) * gaps.sum(axis=1)[:, None]
        action_term = -self.weights.action * change
        terms = {
            "ego_speed": ego_v,
            "speed_term": speed_term + 0.0 * ego_v,
            "headway_term": headway_term + 0.0 * ego_v,
            "action_term": action_term,
        }
        terms["rp"] = terms["speed_term"] + terms["headway_term"] + terms["action_term"]
        terms["pc"] = terms["ego_speed"]
        terms["reward"] = terms[self.reward]
        self.last_terms = terms
        return terms

    def _advance(self, active: np.ndarray, ego_commands: np.ndarray | None) -> None:
        """Move the ``active`` rings one step; advised vehicles follow ``ego_commands``."""
        sc, w = self.scenario, self.world
        v, lead, gaps = w.speeds_mps, w.leader_speeds_mps, w.gaps_m
        next_v = idm_next_speed(v, lead, gaps, sc.idm, sc.step_s,
                                sc.accel_noise_std_mps2 * self._human_noise(active))
        if ego_commands is not None:
            ego_next = advised_next_speed(ego_commands, self._ego(v), self._ego(lead),
                                          self._ego(gaps), sc)
            next_v[self._rows, self.ego_idx] = ego_next
        w.step(next_v, None if active.all() else active)

    def _human_noise(self, active: np.ndarray) -> np.ndarray:
        j = self._noise_t % _NOISE_BLOCK
        for b in np.flatnonzero(active & (j == 0)):
            self._noise[b] = self._rngs[b].standard_normal((_NOISE_BLOCK, self.scenario.num_vehicles))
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
        """Metrics of ring ``b``'s episode so far, one dict per advised vehicle."""
        t = int(self.t[b])
        count = max(t, 1) * self.scenario.num_vehicles
        mean = self._sum_v[b] / count
        system = {
            "system_mean_speed_mps": float(mean),
            "system_speed_std_mps": float(math.sqrt(max(self._sum_v2[b] / count - mean * mean, 0.0))),
            "system_speed_spread_mps": float(self._sum_spread[b] / max(t, 1)),
            "collided": bool(self.collided[b]),
            "steps": t,
            "seed": int(self.seeds[b]),
        }
        # Backend extras (SUMO: fuel_mg, co2_mg per vehicle and step), summed over the
        # horizon: system_<name> over all vehicles, ego_<name> for each advised vehicle.
        # Fuel per km divides by the distance driven (x' = x + v' dt, so sum of v' dt).
        dt = self.scenario.step_s
        for name, total in self._extra_sums.items():
            system[f"system_{name}"] = float(total[b].sum())
        if "fuel_mg" in self._extra_sums:
            km = float(self._sum_v[b]) * dt / 1000.0
            system["system_fuel_per_km_mg"] = system["system_fuel_mg"] / km if km > 0 else math.nan
        out = []
        for j in range(self.num_advised):
            speeds = self.ego_speed_log[:t, b, j] if t else np.zeros(1)
            m = ego_metrics(speeds, self.advice_log[b, :, j])
            m.update(system)
            for name, total in self._extra_sums.items():
                m[f"ego_{name}"] = float(total[b, self.ego_idx[b, j]])
            if "fuel_mg" in self._extra_sums:
                km = float(speeds.sum()) * dt / 1000.0
                m["ego_fuel_per_km_mg"] = m["ego_fuel_mg"] / km if km > 0 else math.nan
            m["traits"] = self.traits[b][j].as_dict()
            m["vehicle_index"] = int(self.ego_idx[b, j])
            out.append(m)
        return out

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

    def close(self) -> None:
        self.world.close()

"""The simulated driver ``pi_driver`` of SPEC section 4.

A driver has three traits, fixed for an episode:

* instruction noise ``k ~ N(0, noise_std^2)`` [m/s], redrawn every step (``noise_std`` = 1);
* reaction time ``sigma`` [s] in {2, 3, 4, 5, 6}: it acts on the advice it saw ``sigma``
  seconds ago; until advice has reached it, it drives as a human (IDM with the humans'
  acceleration noise);
* intentional offset ``m`` [m/s] in {-7.5, -5, -2.5, 0, 2.5, 5, 7.5}.

Commanded speed ``a_driver(t) = advice(t - sigma) + m + k``, clipped to ``[0, v_max]``.
The vehicle carries the command out by the scenario's rule
(:mod:`carp_bench.behaviour.safety`), which the environment applies to every driver,
simulated or not. Driving as a human before advice reaches it, the driver commands, on
version 0 (``advised_following="track"``), the speed an IDM human would drive next; on
version 1 (``"idm"``, where the command is the desired speed of the vehicle's IDM), the
humans' desired speed, so the vehicle then drives exactly as a human.

The driver observes ``(v_ego / v_max, v_leader / v_max, h_leader / h_max, advice / v_max,
advice_active)``: advice in force as of the previous step (``advice_active`` is 0 when
there is none, and then the advice entry is 0).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from carp_bench.behaviour.idm import idm_next_speed
from carp_bench.scenarios import Scenario

__all__ = [
    "REACTION_TIMES_S",
    "OFFSETS_MPS",
    "INSTRUCTION_NOISE_STD_MPS",
    "DriverTraits",
    "TraitDistribution",
    "SimulatedDriver",
    "DRIVER_OBS_DIM",
    "OFFSET_ORDER_MPS",
    "stratified_traits",
]

REACTION_TIMES_S: tuple[float, ...] = (2.0, 3.0, 4.0, 5.0, 6.0)
OFFSETS_MPS: tuple[float, ...] = (-7.5, -5.0, -2.5, 0.0, 2.5, 5.0, 7.5)
INSTRUCTION_NOISE_STD_MPS: float = 1.0
DRIVER_OBS_DIM = 5
#: Order in which episode ``i`` of a stratified episode list (a board's, a development
#: protocol's) cycles through the offsets (``i % 7``): symmetric pairs first, so a count
#: of episodes that is not a multiple of 7 keeps the mean offset at 0 whenever the
#: remainder is even.
OFFSET_ORDER_MPS: tuple[float, ...] = (-7.5, 7.5, -5.0, 5.0, -2.5, 2.5, 0.0)
assert sorted(OFFSET_ORDER_MPS) == sorted(OFFSETS_MPS)

#: Steps of noise drawn at once per driver; only speeds things up, never changes values.
_NOISE_BLOCK = 256


@dataclass(frozen=True)
class DriverTraits:
    """The traits of one simulated driver."""

    reaction_time_s: float = 2.0
    offset_mps: float = 0.0
    instruction_noise_std_mps: float = INSTRUCTION_NOISE_STD_MPS

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{f.name}={value!r} is invalid; allowed: a finite number")
        if self.reaction_time_s < 0:
            raise ValueError(f"reaction_time_s={self.reaction_time_s!r} is invalid; "
                             "allowed: a number >= 0")
        if self.instruction_noise_std_mps < 0:
            raise ValueError(f"instruction_noise_std_mps={self.instruction_noise_std_mps!r}"
                             " is invalid; allowed: a number >= 0")

    def normalised(self) -> np.ndarray:
        """``(reaction_time / 6 s, (offset + 7.5) / 15)``: the spec's sets map into [0, 1]."""
        return np.array([self.reaction_time_s / max(REACTION_TIMES_S),
                         (self.offset_mps - min(OFFSETS_MPS)) / (max(OFFSETS_MPS) - min(OFFSETS_MPS))])

    def as_dict(self) -> dict[str, float]:
        # what dataclasses.asdict gives (flat floats), without its recursive copy: views
        # put it in every info
        return {"reaction_time_s": self.reaction_time_s, "offset_mps": self.offset_mps,
                "instruction_noise_std_mps": self.instruction_noise_std_mps}


@dataclass(frozen=True)
class TraitDistribution:
    """Uniform distribution over each trait's set of values (SPEC's sets by default).

    Passing a custom distribution is how a caller opts into trait values outside the
    spec's sets.
    """

    reaction_times_s: tuple[float, ...] = REACTION_TIMES_S
    offsets_mps: tuple[float, ...] = OFFSETS_MPS
    instruction_noise_std_mps: tuple[float, ...] = (INSTRUCTION_NOISE_STD_MPS,)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            values = tuple(float(v) for v in getattr(self, f.name))
            if not values:
                raise ValueError(f"{f.name} is empty; allowed: one or more values")
            object.__setattr__(self, f.name, values)
        # Each value must itself be a valid trait.
        for r in self.reaction_times_s:
            DriverTraits(reaction_time_s=r)
        for s in self.instruction_noise_std_mps:
            DriverTraits(instruction_noise_std_mps=s)

    def sample(self, rng: np.random.Generator) -> DriverTraits:
        return DriverTraits(
            reaction_time_s=float(rng.choice(self.reaction_times_s)),
            offset_mps=float(rng.choice(self.offsets_mps)),
            instruction_noise_std_mps=float(rng.choice(self.instruction_noise_std_mps)),
        )

    def validate(self, traits: DriverTraits) -> DriverTraits:
        """Raise unless every trait value lies in this distribution's sets."""
        if not isinstance(traits, DriverTraits):
            raise TypeError(f"driver_traits must be DriverTraits, got {type(traits).__name__}")
        for name, allowed in (("reaction_time_s", self.reaction_times_s),
                              ("offset_mps", self.offsets_mps),
                              ("instruction_noise_std_mps", self.instruction_noise_std_mps)):
            value = getattr(traits, name)
            if not any(math.isclose(value, a) for a in allowed):
                raise ValueError(
                    f"{name}={value!r} is invalid; allowed: {list(allowed)} "
                    "(pass trait_distribution=TraitDistribution(...) for other values)"
                )
        return traits

    def __len__(self) -> int:  # pragma: no cover - convenience
        return len(self.reaction_times_s) * len(self.offsets_mps)


DEFAULT_TRAITS = TraitDistribution()


def stratified_traits(n: int, reaction_times_s: Sequence[float] = REACTION_TIMES_S,
                      offset_order_mps: Sequence[float] = OFFSET_ORDER_MPS) -> list[DriverTraits]:
    """The traits of a stratified episode list: episode ``i`` has reaction time
    ``reaction_times_s[i % 5]`` and offset ``offset_order_mps[i % 7]`` (5 and 7 are
    coprime, so every 35 consecutive episodes hold each pair once)."""
    return [DriverTraits(reaction_time_s=float(reaction_times_s[i % len(reaction_times_s)]),
                         offset_mps=float(offset_order_mps[i % len(offset_order_mps)]))
            for i in range(int(n))]


def stratified_drivers(n: int, num_advised: int = 1,
                       reaction_times_s: Sequence[float] = REACTION_TIMES_S,
                       offset_order_mps: Sequence[float] = OFFSET_ORDER_MPS
                       ) -> list[list[DriverTraits]]:
    """The traits of ``n`` stratified episodes of ``num_advised`` drivers each: the
    :func:`stratified_traits` sequence over all ``n k`` drivers, advised vehicle ``j`` of
    episode ``i`` its ``(i k + j)``-th entry. One list of ``k`` traits per episode."""
    k = int(num_advised)
    drivers = stratified_traits(int(n) * k, reaction_times_s, offset_order_mps)
    return [drivers[i * k:(i + 1) * k] for i in range(int(n))]


class SimulatedDriver:
    """A batch of ``n`` simulated drivers, each with its traits and its own generator.

    Call :meth:`act` once per simulation step with the drivers' observations
    ``(n, DRIVER_OBS_DIM)`` (or a subset via ``index``); it returns the commanded speeds
    [m/s]. Stateful: each driver remembers the advice it has seen (for its reaction
    time). :meth:`assign` gives drivers new traits and generators and starts them afresh,
    at the start of an episode.
    """

    def __init__(self, scenario: Scenario, n: int, noise_steps: int = _NOISE_BLOCK) -> None:
        self.scenario = scenario
        self.n = int(n)
        self.traits: list[DriverTraits] = [DriverTraits()] * self.n
        self._rngs: list[np.random.Generator | None] = [None] * self.n
        self.lag_steps = np.zeros(self.n, dtype=np.intp)
        self.offset_mps = np.zeros(self.n)
        self.noise_std_mps = np.zeros(self.n)
        width = int(round(max(REACTION_TIMES_S) / scenario.step_s)) + 1
        self._history = np.full((self.n, width), np.nan)
        self._t = np.zeros(self.n, dtype=np.int64)
        #: each driver's next ``noise_steps`` steps of draws (the width changes no number:
        #: a driver's draws are one stream, two a step, whatever the block size)
        self._block = np.zeros((self.n, int(noise_steps), 2))
        self._every = np.arange(self.n)

    def assign(self, index, traits: Sequence[DriverTraits],
               rngs: Sequence[np.random.Generator]) -> None:
        """Give drivers ``index`` these traits and generators, and reset them."""
        index = np.atleast_1d(np.asarray(index, dtype=np.intp))
        if not len(index) == len(traits) == len(rngs):
            raise ValueError("index, traits and rngs must have the same length")
        dt = self.scenario.step_s
        for i, t, rng in zip(index, traits, rngs):
            lag = t.reaction_time_s / dt
            if abs(lag - round(lag)) > 1e-9:
                raise ValueError(f"reaction_time_s={t.reaction_time_s!r} is invalid; allowed:"
                                 f" a multiple of the step ({dt} s)")
            self.traits[i] = t
            self._rngs[i] = rng
            self.lag_steps[i] = int(round(lag))
            self.offset_mps[i] = t.offset_mps
            self.noise_std_mps[i] = t.instruction_noise_std_mps
        width = int(self.lag_steps.max()) + 1
        if width > self._history.shape[1]:
            grown = np.full((self.n, width), np.nan)
            # Only custom reaction times above 6 s get here; all drivers restart memory.
            self._history = grown
            self._t[...] = 0
        self._history[index] = np.nan
        self._t[index] = 0

    def kernel_arrays(self) -> dict[str, np.ndarray]:
        """The drivers' live memory by name, for the compiled execution
        (:class:`~carp_bench.envs.kernel.DriverArrays`), which updates it in place:
        ``history`` (the advice each has seen, ``(n, width)`` [m/s], NaN: none), ``t``
        (steps since :meth:`assign`), ``lag_steps``, ``offset_mps``, ``noise_std_mps``
        ``(n,)`` and ``block``, the next draws ``(n, W, 2)`` (:meth:`refill`)."""
        return {"history": self._history, "t": self._t, "lag_steps": self.lag_steps,
                "offset_mps": self.offset_mps, "noise_std_mps": self.noise_std_mps,
                "block": self._block}

    def refill(self, i: int) -> None:
        """Draw driver ``i``'s next block of standard normals from its generator."""
        self._rngs[i].standard_normal(out=self._block[i])

    def _noise(self, index: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Standard normal draws ``(len(index), 2)``: instruction noise, IDM noise
        (``t``: the drivers' step counts, ``self._t[index]``)."""
        k = t % self._block.shape[1]
        for i in index[k == 0]:
            self.refill(i)
        return self._block[index, k, :]

    def act(self, obs: np.ndarray, index=None, pick: slice | None = None) -> np.ndarray:
        """Commanded speeds [m/s] of drivers ``index`` (all by default) for this step;
        ``pick``: the same drivers as a slice, where they are a contiguous range (what a
        one-driver policy passes: its per-driver reads are then views, not gathers)."""
        sc = self.scenario
        if index is None:  # every driver: slices, not gathers (the same numbers)
            index = self._every if len(self._every) == self.n else np.arange(self.n)
            pick = slice(None)
        else:
            if type(index) is not np.ndarray or index.dtype != np.intp or index.ndim != 1:
                index = np.atleast_1d(np.asarray(index, np.intp))
            if pick is None:
                pick = index
        obs = np.asarray(obs, dtype=float).reshape(len(index), DRIVER_OBS_DIM)
        advice = np.where(obs[:, 4] > 0.5, obs[:, 3] * sc.v_max_mps, np.nan)
        width = self._history.shape[1]
        t = self._t[index]
        lag = self.lag_steps[pick]
        self._history[index, t % width] = advice
        delayed = np.where(t >= lag, self._history[index, (t - lag) % width], np.nan)
        z = self._noise(index, t)
        self._t[pick] += 1
        following = delayed + self.offset_mps[pick] + self.noise_std_mps[pick] * z[:, 0]
        waiting = np.isnan(delayed)  # no advice has reached these drivers yet
        if waiting.any() and sc.advised_following == "idm":
            # version 1: the command is a desired speed; a human's is the humans' own
            following = np.where(waiting, sc.idm.desired_speed_mps, following)
        elif waiting.any():  # only then is the human speed needed (the same numbers)
            speed = obs[:, 0] * sc.v_max_mps
            leader = obs[:, 1] * sc.v_max_mps
            gap = obs[:, 2] * sc.h_max_m
            human = idm_next_speed(speed, leader, gap, sc.idm, sc.step_s,
                                   sc.accel_noise_std_mps2 * z[:, 1])
            following = np.where(waiting, human, following)
        return following.clip(0.0, sc.v_max_mps)  # np.clip, without its wrappers

"""Seeds: from a run seed to episode seeds, and from an episode seed to its random streams.

Three steps, each a pure function of its input, so any view (PettingZoo, Gymnasium,
Gymnasium vector, SB3 vector), the evaluation harness and the leaderboard give the same
episode for the same seed:

1. **Run seed -> episode seeds.** :func:`episode_seeds` expands a run seed into ``n``
   episode seeds with ``numpy.random.SeedSequence(seed).generate_state(n)`` (used by
   ``evaluate`` and the leaderboard protocols).
2. **Reset seeds.** :class:`EpisodeSeeder` turns the ``seed`` argument of each ``reset``
   into the episode's seed: an explicit seed is used as it is and reseeds the generator
   from which later unseeded resets draw theirs, so a run is fixed by its first seed.
3. **Episode seed -> streams.** :func:`episode_streams` splits an episode seed ``s`` with
   ``numpy.random.SeedSequence(s).spawn(4)`` into independent generators: world (initial
   gaps, the queue's tail, the humans' acceleration noise), traits, drivers (one child per
   advised vehicle: instruction noise and human-mode noise) and placement. An episode
   thus depends only on its seed and its arguments, never on which other rings share the
   batch or on global random state.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from carp_bench.validation import nonnegative_int, positive_int

__all__ = ["SEED_SPACE", "MAX_SEED", "check_seed", "episode_seeds", "EpisodeSeeder",
           "EpisodeStreams", "episode_streams"]

#: Unseeded resets draw their episode seed uniformly from ``[0, SEED_SPACE)``.
SEED_SPACE = 2**31 - 1
#: The largest episode seed a view's ``reset(seed=...)`` takes: the core keeps each ring's
#: seed as an int64 (``RingCore.seeds``, ``info["seed"]``).
MAX_SEED = 2**63 - 1


def check_seed(seed, name: str = "seed", *, high: int = MAX_SEED) -> int | None:
    """``seed`` of a ``reset(seed=...)``: None (the next seed is drawn), or an int (a numpy
    integer too, not a bool) in ``[0, high]``, returned as an int. Otherwise a
    ``ValueError`` naming ``name`` and the allowed values."""
    if seed is None:
        return None
    if (isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer))
            or not 0 <= seed <= high):
        limit = f"2**63 - {MAX_SEED + 1 - high}"  # (high: MAX_SEED, or a little less)
        raise ValueError(f"{name}={seed!r} is invalid; allowed: None or an int in [0, {limit}] "
                         "(an episode seed must be a non-negative int64)")
    return int(seed)


def episode_seeds(seed: int, n: int) -> list[int]:
    """``n`` episode seeds derived from the run seed ``seed`` (both ints; ``seed >= 0``,
    ``n >= 1``), each in ``[0, 2**32)``."""
    nonnegative_int(seed, "seed")
    n = positive_int(n, "episodes")
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(n)]


class EpisodeSeeder:
    """Episode seeds for successive ``reset(seed=...)`` calls of one env (or one ring).

    ``seeder(seed)`` returns ``seed`` when it is given, and reseeds the generator with it;
    ``seeder(None)`` (or ``seeder()``) draws a seed in ``[0, SEED_SPACE)`` from the
    generator. ``entropy`` seeds the generator before any explicit seed (``None``: fresh
    OS entropy), e.g. ``EpisodeSeeder((run_seed, ring))``. (A training ring draws
    development seeds instead: :func:`carp_bench.development.training_seeder`.)
    """

    SPACE = SEED_SPACE

    def __init__(self, entropy: int | Sequence[int] | None = None) -> None:
        self.reseed(entropy)

    def reseed(self, entropy: int | Sequence[int] | None) -> None:
        """Restart the generator from ``entropy`` (an int, a sequence of ints or None)."""
        if entropy is not None and not isinstance(entropy, (int, np.integer)):
            entropy = [int(e) for e in entropy]
        self._rng = np.random.default_rng(entropy)

    @property
    def state(self) -> dict:
        """The generator's state: setting it back makes the seeder draw the same seeds again."""
        return self._rng.bit_generator.state

    @state.setter
    def state(self, value: dict) -> None:
        self._rng.bit_generator.state = value

    def peek(self) -> int:
        """The seed the next ``self()`` will give, drawn from a copy (this seeder is left
        as it was)."""
        probe = EpisodeSeeder(0)
        probe.state = self.state
        return probe()

    def __call__(self, seed: int | None = None) -> int:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            return seed
        return int(self._rng.integers(self.SPACE))


class EpisodeStreams(NamedTuple):
    """The independent random streams of one episode (see :func:`episode_streams`)."""

    world: np.random.Generator  #: initial gaps, the queue's tail, human acceleration noise
    traits: np.random.Generator  #: sampled driver traits
    drivers: list[np.random.Generator]  #: one per advised vehicle: the driver's noise
    placement: np.random.Generator  #: which vehicles are advised (``placement="random"``)


def episode_streams(seed: int, num_advised: int) -> EpisodeStreams:
    """The streams of the episode with seed ``seed`` (an int >= 0) and ``num_advised``
    drivers: ``SeedSequence(seed).spawn(4)`` as (world, traits, drivers, placement), the
    drivers' child split again into ``num_advised`` children, each a PCG64 generator."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed={seed!r} is invalid; allowed: an int >= 0")
    world_ss, trait_ss, driver_ss, place_ss = np.random.SeedSequence(seed).spawn(4)
    return EpisodeStreams(
        world=np.random.Generator(np.random.PCG64(world_ss)),
        traits=np.random.Generator(np.random.PCG64(trait_ss)),
        drivers=[np.random.Generator(np.random.PCG64(s)) for s in driver_ss.spawn(num_advised)],
        placement=np.random.Generator(np.random.PCG64(place_ss)),
    )

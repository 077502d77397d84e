"""The development protocol of a scenario: the episodes that training, selection and
recipe choices read.

A board's episodes are the test set: they are read only to score. Everything that steers
a choice (a training run's rings, the validation that picks a seed, the sweeps that find
the OSL speed and the best constant advice, the DTI datasets, recipe searches) draws its
episodes from the scenario's development protocol instead, which is public and has its
own seed root.

Disjoint by construction. A board's episode seeds come from
``SeedSequence(seed_root).generate_state(n)`` and so lie in ``[0, 2**32)``. Every
development seed is ``DEV_SEED_OFFSET + s`` with ``s`` from the same kind of draw, so it
lies in ``[2**32, 2**33)``: no development seed can be a board seed, whatever the roots.

Streams. One scenario's development episodes come in named streams (:data:`STREAMS`), so
that the validation episodes are not the sweep's, and a training run's rings are not
either: stream ``name`` of scenario ``id`` is ``SeedSequence([root, STREAMS[name]])``.
The root of scenario ``id`` is ``zlib.crc32(b"carp-bench/development/" + id)``
(:func:`development_seed_root`): public, and the same on every machine.

Training rings. A training run's rings are not a fixed list: ring ``i`` of run seed ``k``
draws its episodes one after another from :func:`training_seeder`, a generator seeded
``[root, STREAMS["training"], k, i]`` whose every draw is ``DEV_SEED_OFFSET + s`` with
``s`` uniform in ``[0, 2**32)``. Streams that belong to one run (a DTI dataset of run
seed ``k``) are ``SeedSequence([root, STREAMS[name], k])`` (``run=k`` of
:func:`development_seeds`).

Traits are stratified as on a board (:func:`~carp_bench.behaviour.driver.stratified_traits`),
so a development score has the board's design.
"""

from __future__ import annotations

import zlib

import numpy as np

from carp_bench.behaviour.driver import stratified_drivers, stratified_traits
from carp_bench.envs.seeding import EpisodeSeeder
from carp_bench.scenarios import Scenario, get_scenario
from carp_bench.validation import nonnegative_int, positive_int

__all__ = ["DEV_SEED_OFFSET", "STREAMS", "development_seed_root", "development_seeds",
           "development_episodes", "is_development_seed", "DevelopmentSeeder",
           "training_seeder"]

#: Every development seed is at least this; every board seed is below it.
DEV_SEED_OFFSET = 2**32
#: The development protocol's named streams of episodes.
STREAMS: dict[str, int] = {"validation": 0, "sweep": 1, "dti": 2, "training": 3, "search": 4}


def development_seed_root(scenario: str | Scenario) -> int:
    """The development protocol's seed root of ``scenario`` (an id or a Scenario)."""
    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    return zlib.crc32(f"carp-bench/development/{sc.id}".encode())


def _stream(stream: str) -> int:
    if stream not in STREAMS:
        raise ValueError(f"stream={stream!r} is invalid; allowed: {sorted(STREAMS)}")
    return STREAMS[stream]


def _run(run: int | None) -> list[int]:
    return [] if run is None else [nonnegative_int(run, "run")]


def development_seeds(scenario: str | Scenario, n: int, stream: str = "validation", *,
                      run: int | None = None) -> list[int]:
    """``n`` episode seeds of ``scenario``'s development protocol, stream ``stream``
    (each in ``[DEV_SEED_OFFSET, 2 * DEV_SEED_OFFSET)``). ``run`` (an int >= 0) gives
    that run's own episodes of the stream, ``SeedSequence([root, stream, run])`` (a DTI
    dataset of run seed ``run``); ``None``: the stream's shared list."""
    n = positive_int(n, "episodes")
    ss = np.random.SeedSequence([development_seed_root(scenario), _stream(stream), *_run(run)])
    return [DEV_SEED_OFFSET + int(s) for s in ss.generate_state(n)]


def development_episodes(scenario: str | Scenario, n: int, stream: str = "validation"
                         ) -> tuple[list[int], list]:
    """``(seeds, traits)`` of ``n`` development episodes: the seeds of
    :func:`development_seeds`, the traits stratified as on a board (one ``DriverTraits``
    per episode; on a scenario of several advised vehicles a list of ``num_advised`` per
    episode, :func:`~carp_bench.behaviour.driver.stratified_drivers`)."""
    k = get_scenario(scenario).num_advised
    traits = stratified_traits(n) if k == 1 else stratified_drivers(n, k)
    return development_seeds(scenario, n, stream), traits


def is_development_seed(seed: int) -> bool:
    """Whether ``seed`` lies in the development (and training) range."""
    return DEV_SEED_OFFSET <= int(seed) < 2 * DEV_SEED_OFFSET


class DevelopmentSeeder(EpisodeSeeder):
    """An :class:`~carp_bench.envs.seeding.EpisodeSeeder` whose unseeded draws are
    development seeds: ``DEV_SEED_OFFSET + s``, ``s`` uniform in ``[0, 2**32)``. An
    explicit seed is used as it is (and reseeds the generator), as by any seeder;
    :attr:`state` saves and restores it (a resumed training run draws the same seeds)."""

    SPACE = 2**32

    def __call__(self, seed: int | None = None) -> int:
        if seed is not None:
            return super().__call__(seed)
        return DEV_SEED_OFFSET + int(self._rng.integers(self.SPACE))

    def peek(self) -> int:
        probe = DevelopmentSeeder(0)
        probe.state = self.state
        return probe()


def training_seeder(scenario: str | Scenario, run_seed: int, ring: int) -> DevelopmentSeeder:
    """The episode seeds of ring ``ring`` of a training run of run seed ``run_seed`` on
    ``scenario``: stream ``"training"``, a generator seeded
    ``[root, STREAMS["training"], run_seed, ring]`` (the same run seed, the same episodes)."""
    run_seed, ring = nonnegative_int(run_seed, "run_seed"), nonnegative_int(ring, "ring")
    return DevelopmentSeeder([development_seed_root(scenario), STREAMS["training"], run_seed, ring])

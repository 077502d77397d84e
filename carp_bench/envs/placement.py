"""Where the vehicles of a ring start (:func:`initial_queue`), and which of them are
advised: how many (``num_advised`` or ``penetration``) and where (``placement``).

On one lane vehicle ``i`` follows vehicle ``i + 1``; on several, vehicle ``i`` starts in
lane ``i % num_lanes`` behind vehicle ``i + num_lanes`` (``num_lanes - 1`` in both where
the last lane is a merge lane, which nobody starts in).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PLACEMENTS", "validate_placement", "resolve_num_advised", "advised_indices",
           "initial_queue"]

#: Allowed ``placement`` values (see :func:`advised_indices`).
PLACEMENTS = ("even", "random", "platoon")


def initial_queue(scenario, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Positions [m] and lanes ``(N,)`` of the initial queue (SPEC Decision 4), from the
    episode's world stream ``rng``.

    Every lane holds a queue at rest with bumper gaps drawn from
    ``scenario.initial_gap_range_m``; lane ``l``'s tail is at ``l * L / num_lanes`` (so
    the lanes' waves are out of phase and lane changes pay); then the vehicle indices are rotated
    by a random count, so which vehicle (and so which advised vehicle) is a queue's tail is
    random, and the advised vehicles meet the wave at a random phase when the warm-up ends.
    On one lane this is the queue of every carp-bench release, to the bit.
    """
    N, lanes = scenario.num_vehicles, scenario.start_lanes
    gaps = rng.uniform(*scenario.initial_gap_range_m, size=N)
    queue = np.zeros(N)
    for lane in range(lanes):
        members = np.arange(lane, N, lanes)
        queue[members[1:]] = np.cumsum(gaps[members[:-1]] + scenario.vehicle_length_m)
        # the lanes' queues are spread round the ring, so their waves are out of phase
        queue[members] += lane * scenario.ring_length_m / lanes
    tail = int(rng.integers(N))
    return np.roll(queue, tail), np.roll(np.arange(N) % lanes, tail)


def validate_placement(placement) -> str:
    """``placement`` if it is one of :data:`PLACEMENTS`, else a ``ValueError``."""
    if placement not in PLACEMENTS:
        raise ValueError(f"placement={placement!r} is invalid; allowed: {list(PLACEMENTS)}")
    return placement


def resolve_num_advised(num_advised, penetration, num_vehicles: int, default: int = 1) -> int:
    """The number of advised vehicles from ``num_advised`` or ``penetration``.

    ``penetration`` is the fraction of vehicles advised, in ``(0, 1]``; it is rounded to
    the nearest count (halves up) and never below one vehicle: on ``carp/Ring-v0``'s 40
    vehicles 0.025 -> 1, 0.05 -> 2, 0.1 -> 4, 0.25 -> 10, 0.5 -> 20, 1.0 -> 40. Give one of
    the two; with neither, ``default`` vehicles are advised (the road's
    :attr:`~carp_bench.scenarios.Scenario.num_advised`).
    """
    if penetration is None:
        return default if num_advised is None else num_advised
    if num_advised is not None:
        raise ValueError("give num_advised or penetration, not both "
                         f"(num_advised={num_advised!r}, penetration={penetration!r})")
    if (isinstance(penetration, bool) or not isinstance(penetration, (int, float, np.floating))
            or not 0.0 < penetration <= 1.0):
        raise ValueError(f"penetration={penetration!r} is invalid; allowed: a fraction in (0, 1]")
    return max(1, int(math.floor(penetration * num_vehicles + 0.5)))


def advised_indices(placement: str, num_vehicles: int, num_advised: int,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """Indices ``(num_advised,)`` of the advised vehicles, sorted.

    ``even``: ``round(j N / k)``, spread evenly round the ring; ``platoon``: ``0 .. k-1``,
    one behind the other; ``random``: ``k`` distinct vehicles drawn from ``rng`` (the
    episode's placement stream, :func:`carp_bench.envs.seeding.episode_streams`).
    """
    if placement == "even":
        idx = np.floor(np.arange(num_advised) * num_vehicles / num_advised + 0.5)
        return idx.astype(np.intp)
    if placement == "platoon":
        return np.arange(num_advised, dtype=np.intp)
    validate_placement(placement)
    if rng is None:
        raise ValueError("placement='random' needs rng, a numpy Generator")
    return np.sort(rng.choice(num_vehicles, size=num_advised, replace=False)).astype(np.intp)

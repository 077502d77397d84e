"""Roads of several lanes: who leads whom, and MOBIL lane changes, over batches of rings.

The lanes of a ring share one longitudinal coordinate ``x`` in ``[0, L)`` (a periodic
multi-lane road), and a vehicle's lane is an int in ``[0, num_lanes)``. Everything here
is a pure function of ``(B, N)`` arrays, so every backend that keeps positions, speeds
and lanes can use it, and the numpy world does.

Leaders. A vehicle's leader is the nearest vehicle ahead *in its lane* (wrapping round
the ring); a vehicle alone in its lane leads itself at distance ``L``, which gives the
single-lane ring's ``gap = L - vehicle_length`` for a ring of one vehicle.

Lane changes (:func:`mobil_lane_changes`): MOBIL (Kesting, Treiber & Helbing, 2007,
"General lane-changing model MOBIL for car-following models", TRR 1999) with the
scenario's IDM and :class:`~carp_bench.scenarios.LaneChangeParams`; the decisions of one
step are taken on one state, then applied together; a change that would overlap another
change of the same step is undone.
"""

from __future__ import annotations

import numpy as np

from carp_bench.behaviour.idm import idm_acceleration
from carp_bench.scenarios import Scenario

__all__ = ["lane_leaders", "lane_gaps", "mobil_lane_changes", "decision_period_steps"]


def lane_leaders(positions_m: np.ndarray, lanes: np.ndarray,
                 ring_length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's leader in its own lane, and the front-to-front distance to it.

    Returns ``(leader, distance_m)``, both ``(B, N)``: ``leader[b, i]`` indexes ring
    ``b``'s vehicles; ``distance_m`` is ``(x[leader] - x[i]) mod L``, or ``L`` for a
    vehicle alone in its lane (its own leader).
    """
    x = np.asarray(positions_m, dtype=float)
    B, N = x.shape
    order = np.argsort(lanes * (2.0 * ring_length_m) + x, axis=1, kind="stable")
    sorted_lanes = np.take_along_axis(lanes, order, axis=1)
    starts = np.ones((B, N), dtype=bool)
    starts[:, 1:] = sorted_lanes[:, 1:] != sorted_lanes[:, :-1]
    slot = np.broadcast_to(np.arange(N), (B, N))
    first = np.maximum.accumulate(np.where(starts, slot, 0), axis=1)
    last = np.ones((B, N), dtype=bool)
    last[:, :-1] = starts[:, 1:]
    ahead = np.where(last, first, np.minimum(slot + 1, N - 1))  # slot of the leader
    leader = np.empty((B, N), dtype=np.intp)
    np.put_along_axis(leader, order, np.take_along_axis(order, ahead, axis=1), axis=1)
    distance = np.mod(np.take_along_axis(x, leader, axis=1) - x, ring_length_m)
    distance[leader == np.arange(N)] = ring_length_m
    return leader, distance


def lane_gaps(positions_m, lanes, ring_length_m: float,
              vehicle_length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(leader, gap_m)``: the leader in the lane and the bumper-to-bumper gap to it."""
    leader, distance = lane_leaders(positions_m, lanes, ring_length_m)
    return leader, distance - vehicle_length_m


def decision_period_steps(scenario: Scenario) -> int:
    """Steps between two lane-change decisions of one human (at least 1)."""
    return max(1, int(round(scenario.lane_change.decision_interval_s / scenario.step_s)))


def mobil_lane_changes(positions_m: np.ndarray, speeds_mps: np.ndarray, lanes: np.ndarray,
                       deciders: np.ndarray, scenario: Scenario) -> np.ndarray:
    """The lanes after this step's MOBIL decisions of the vehicles ``deciders`` ``(B, N)``.

    A decider looks at both neighbour lanes (those that exist); it moves to the one with
    the larger advantage if that lane's change is safe and pays (see
    :class:`~carp_bench.scenarios.LaneChangeParams`). Returns a new ``(B, N)`` int array;
    the inputs are not changed.
    """
    sc, mobil = scenario, scenario.lane_change
    L, length = sc.ring_length_m, sc.vehicle_length_m
    x, v = positions_m, speeds_mps
    lanes = np.asarray(lanes)
    new_lanes = lanes.copy()
    b, i = np.nonzero(deciders)
    if len(b) == 0 or sc.num_lanes == 1:
        return new_lanes
    leader, gap = lane_gaps(x, lanes, L, length)
    accel = idm_acceleration(v, np.take_along_axis(v, leader, axis=1), gap, sc.idm)
    follower = np.empty_like(leader)
    np.put_along_axis(follower, leader, np.broadcast_to(np.arange(lanes.shape[1]),
                                                        leader.shape), axis=1)
    alone = leader == np.arange(lanes.shape[1])
    follower[alone] = np.nonzero(alone)[1]

    xc, vc, lc = x[b, i], v[b, i], lanes[b, i]
    # The old follower's view once the changer has gone: the changer's leader ahead.
    o = follower[b, i]
    has_o = o != i
    lead_c = leader[b, i]
    o_gap_after = np.where(lead_c == o, L, np.mod(x[b, lead_c] - x[b, o], L)) - length
    o_gain = np.where(has_o, idm_acceleration(v[b, o], v[b, lead_c], o_gap_after, sc.idm)
                      - accel[b, o], 0.0)
    rows_x, rows_v, rows_lane, rows_accel = x[b], v[b], lanes[b], accel[b]
    fwd = np.mod(rows_x - xc[:, None], L)  # (M, N): from the changer forward to each
    bwd = np.mod(xc[:, None] - rows_x, L)
    best_gain = np.full(len(b), -np.inf)
    best_lane = lc.copy()
    for direction in (-1, 1):
        target = lc + direction
        exists = (target >= 0) & (target < sc.num_lanes)
        in_target = rows_lane == target[:, None]
        any_there = in_target.any(axis=1)
        m = np.arange(len(b))
        nl = np.argmin(np.where(in_target, fwd, np.inf), axis=1)
        nf = np.argmin(np.where(in_target, bwd, np.inf), axis=1)
        lead_gap = np.where(any_there, fwd[m, nl] - length, L - length)
        lead_v = np.where(any_there, rows_v[m, nl], vc)
        c_gain = idm_acceleration(vc, lead_v, lead_gap, sc.idm) - accel[b, i]
        n_gap = bwd[m, nf] - length
        n_after = idm_acceleration(rows_v[m, nf], vc, n_gap, sc.idm)
        n_gain = np.where(any_there, n_after - rows_accel[m, nf], 0.0)
        safe = exists & (lead_gap > 0) & (~any_there | ((n_gap > 0) & (
            n_after >= -mobil.max_braking_imposed_mps2)))
        gain = c_gain + mobil.politeness * (n_gain + o_gain)
        take = safe & (gain > mobil.min_accel_gain_mps2) & (gain > best_gain)
        best_gain = np.where(take, gain, best_gain)
        best_lane = np.where(take, target, best_lane)
    moved = best_lane != lc
    new_lanes[b[moved], i[moved]] = best_lane[moved]
    return _undo_overlaps(x, new_lanes, lanes, L, length)


def _undo_overlaps(x, new_lanes, old_lanes, L: float, length: float) -> np.ndarray:
    """Undo the changes of vehicles that overlap a vehicle (or are overlapped) in their
    new lane; repeat until none does (at worst every change of the step is undone)."""
    while True:
        changed = new_lanes != old_lanes
        if not changed.any():
            return new_lanes
        leader, gap = lane_gaps(x, new_lanes, L, length)
        bad = gap <= 0.0  # i overlaps its leader: undo i if it changed, else the leader
        culprit = changed & bad
        hit = np.zeros_like(changed)
        rows, cols = np.nonzero(bad & ~changed)
        hit[rows, leader[rows, cols]] = True
        culprit |= changed & hit
        if not culprit.any():
            return new_lanes
        new_lanes = np.where(culprit, old_lanes, new_lanes)

"""The lane code of the numpy world as it was before the sorted-lane MOBIL search
(commit 7dbeb57): every decider scanned its whole ring, an ``(M, N)`` array per
neighbour lane, and the world computed each state's leaders again after the move.

Kept, unchanged (only renamed ``reference_*``), as the reference the fast
:mod:`carp_bench.behaviour.lanes` and :class:`~carp_bench.world.numpy_world.NumpyRingWorld`
must equal to the bit (``tests/test_lanes_fast.py``) and the baseline of
``benchmarks/bench_lanes.py``; the committed multi-lane leaderboard results were made
with it. :class:`ReferenceNumpyRingWorld` is the numpy world with these functions. No
tests here.
"""

from __future__ import annotations

import numpy as np

from carp_bench.behaviour.idm import idm_acceleration
from carp_bench.scenarios import Scenario
from carp_bench.behaviour.lanes import _in_merge_lane_span, _to_lane_end
from carp_bench.world.numpy_world import NumpyRingWorld

__all__ = ["ReferenceNumpyRingWorld", "reference_lane_gaps", "reference_lane_leaders",
           "reference_mobil_lane_changes", "reference_take_the_ramp",
           "reference_undo_overlaps"]


def reference_lane_leaders(positions_m: np.ndarray, lanes: np.ndarray,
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


def reference_lane_gaps(positions_m, lanes, scenario: Scenario,
                        in_lane: tuple[np.ndarray, np.ndarray] | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(leader, gap_m, at_lane_end)``: the leader in the lane, the bumper-to-bumper gap
    to what is ahead, and where that is the end of a merge lane (a standing obstacle, so
    the leader's speed is 0 there; ``scenario.merge_lane_m``). ``in_lane``: the
    :func:`reference_lane_leaders` of this state, if the caller has them already."""
    leader, distance = (reference_lane_leaders(positions_m, lanes, scenario.ring_length_m)
                        if in_lane is None else in_lane)
    gap = distance - scenario.vehicle_length_m
    if scenario.merge_lane_m is None:
        return leader, gap, np.zeros(gap.shape, dtype=bool)
    x, L, length = positions_m, scenario.ring_length_m, scenario.vehicle_length_m
    to_end = _to_lane_end(x, scenario)
    ramp = lanes == scenario.num_lanes - 1
    at_end = ramp & (to_end < gap)
    gap = np.where(at_end, to_end, gap)
    # Yielding: a human beside the merge lane lets in the nearest merger ahead of it in
    # the last third of the merge lane (it follows that merger), so a merge never waits
    # for ever on a dense main lane.
    start, end = scenario.merge_lane_m
    waiting = ramp & (to_end < (end - start) / 3.0)
    if waiting.any():
        ahead = np.mod(x[:, None, :] - x[:, :, None], L) - length  # [b, i, j]: i to j
        ahead = np.where(waiting[:, None, :] & (ahead > 0), ahead, np.inf)
        merger = np.argmin(ahead, axis=2)
        yield_gap = np.take_along_axis(ahead, merger[:, :, None], axis=2)[:, :, 0]
        yields = (lanes == scenario.num_lanes - 2) & (yield_gap < gap)
        leader = np.where(yields, merger, leader)
        gap = np.where(yields, yield_gap, gap)
    return leader, gap, at_end


def reference_mobil_lane_changes(positions_m: np.ndarray, speeds_mps: np.ndarray,
                                 lanes: np.ndarray, deciders: np.ndarray,
                                 scenario: Scenario) -> np.ndarray:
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
    moving = v >= mobil.min_speed_mps
    if sc.merge_lane_m is not None:  # a merger must leave, even from rest
        moving |= lanes == sc.num_lanes - 1
    b, i = np.nonzero(deciders & moving)
    if len(b) == 0 or sc.num_lanes == 1:
        return new_lanes
    # The order within each lane, a permutation: who follows whom; and what each vehicle
    # reacts to now (that leader, a merge lane's end, a merger it yields to).
    in_lane = reference_lane_leaders(x, lanes, L)
    leader = in_lane[0]
    ahead, gap, at_end = reference_lane_gaps(x, lanes, sc, in_lane)
    accel = idm_acceleration(v, np.where(at_end, 0.0, np.take_along_axis(v, ahead, axis=1)),
                             gap, sc.idm)
    follower = np.empty_like(leader)
    np.put_along_axis(follower, leader, np.broadcast_to(np.arange(lanes.shape[1]),
                                                        leader.shape), axis=1)

    xc, vc, lc = x[b, i], v[b, i], lanes[b, i]
    # The old follower's view once the changer has gone: the changer's leader ahead.
    o = follower[b, i]
    has_o = o != i
    lead_c = leader[b, i]
    o_gap_after = np.where(lead_c == o, L, np.mod(x[b, lead_c] - x[b, o], L)) - length
    o_lead_v = v[b, lead_c]
    if sc.merge_lane_m is not None:  # an old follower in the merge lane may see its end
        o_end = np.where(lc == sc.num_lanes - 1, _to_lane_end(x[b, o], sc), np.inf)
        o_lead_v = np.where(o_end < o_gap_after, 0.0, o_lead_v)
        o_gap_after = np.minimum(o_gap_after, o_end)
    o_gain = np.where(has_o, idm_acceleration(v[b, o], o_lead_v, o_gap_after, sc.idm)
                      - accel[b, o], 0.0)
    rows_x, rows_v, rows_lane, rows_accel = x[b], v[b], lanes[b], accel[b]
    fwd = np.mod(rows_x - xc[:, None], L)  # (M, N): from the changer forward to each
    bwd = np.mod(xc[:, None] - rows_x, L)
    best_gain = np.full(len(b), -np.inf)
    best_lane = lc.copy()
    for direction in (-1, 1):
        target = lc + direction
        exists = (target >= 0) & (target < sc.num_lanes)
        if sc.merge_lane_m is not None:  # the merge lane is there only on its span
            exists &= (target != sc.num_lanes - 1) | _in_merge_lane_span(xc, sc)
        in_target = rows_lane == target[:, None]
        any_there = in_target.any(axis=1)
        m = np.arange(len(b))
        nl = np.argmin(np.where(in_target, fwd, np.inf), axis=1)
        nf = np.argmin(np.where(in_target, bwd, np.inf), axis=1)
        lead_gap = np.where(any_there, fwd[m, nl] - length, L - length)
        lead_v = np.where(any_there, rows_v[m, nl], vc)
        if sc.merge_lane_m is not None:  # into the merge lane: its end is ahead
            end = np.where(target == sc.num_lanes - 1, _to_lane_end(xc, sc), np.inf)
            lead_v = np.where(end < lead_gap, 0.0, lead_v)
            lead_gap = np.minimum(lead_gap, end)
        c_gain = idm_acceleration(vc, lead_v, lead_gap, sc.idm) - accel[b, i]
        n_gap = bwd[m, nf] - length
        n_after = idm_acceleration(rows_v[m, nf], vc, n_gap, sc.idm)
        n_gain = np.where(any_there, n_after - rows_accel[m, nf], 0.0)
        # a new follower that yields to the changer already follows it: it has let it in
        accepted = (n_after >= -mobil.max_braking_imposed_mps2) | (ahead[b, nf] == i)
        safe = exists & (lead_gap > 0) & (~any_there | ((n_gap > 0) & accepted))
        gain = c_gain + mobil.politeness * (n_gain + o_gain)
        take = safe & (gain > mobil.min_accel_gain_mps2) & (gain > best_gain)
        best_gain = np.where(take, gain, best_gain)
        best_lane = np.where(take, target, best_lane)
    moved = best_lane != lc
    new_lanes[b[moved], i[moved]] = best_lane[moved]
    return reference_undo_overlaps(x, new_lanes, lanes, sc)


def reference_undo_overlaps(x, new_lanes, old_lanes, scenario: Scenario) -> np.ndarray:
    """Undo the changes of vehicles that overlap a vehicle (or are overlapped) in their
    new lane; repeat until none does (at worst every change of the step is undone)."""
    while True:
        changed = new_lanes != old_lanes
        if not changed.any():
            return new_lanes
        leader, gap, _ = reference_lane_gaps(x, new_lanes, scenario)
        bad = gap <= 0.0  # i overlaps its leader: undo i if it changed, else the leader
        culprit = changed & bad
        hit = np.zeros_like(changed)
        rows, cols = np.nonzero(bad & ~changed)
        hit[rows, leader[rows, cols]] = True
        culprit |= changed & hit
        if not culprit.any():
            return new_lanes
        new_lanes = np.where(culprit, old_lanes, new_lanes)


def reference_take_the_ramp(before_m: np.ndarray, positions_m: np.ndarray,
                            lanes: np.ndarray, users: np.ndarray,
                            scenario: Scenario) -> np.ndarray:
    """The lanes after ramp users in the lane beside the merge lane that passed its start
    this step (from ``before_m`` to ``positions_m``) moved into it; a move that would
    overlap a vehicle there is skipped (that user goes round once more)."""
    start = scenario.merge_lane_m[0]
    ramp, main = scenario.num_lanes - 1, scenario.num_lanes - 2
    passed = np.mod(positions_m - start, scenario.ring_length_m) < np.mod(
        positions_m - before_m, scenario.ring_length_m)
    movers = users & passed & (lanes == main)
    if not movers.any():
        return lanes
    new = np.where(movers, ramp, lanes)
    return reference_undo_overlaps(positions_m, new, lanes, scenario)


class ReferenceNumpyRingWorld(NumpyRingWorld):
    """The numpy world with the lane code of commit 7dbeb57: :func:`reference_lane_gaps`
    for the IDM, :func:`reference_take_the_ramp` and :func:`reference_mobil_lane_changes`
    after the move, which computes the leaders again (pass it to ``RingCore(world=...)``)."""

    name = "numpy-reference"

    def _lane_leaders(self):
        return self._cached("lane_leaders", lambda: reference_lane_gaps(
            self.positions_m, self.lanes, self.scenario))

    def _change_lanes(self, active: np.ndarray, before: np.ndarray | None) -> None:
        # The step of 7dbeb57 forgot the derived arrays after its lane changes; today's
        # step forgets them before, so this forgets them after, and nothing is reused.
        if before is not None:
            new = reference_take_the_ramp(before, self._x, self._lane,
                                          self._ramp & active[:, None], self.scenario)
            self.lane_changes += (new != self._lane).sum(axis=1)
            self._lane[...] = new
        self._steps[active] += 1
        turn = (self._steps[:, None] + self._turn[None, :]) % self._period == 0
        deciders = turn & active[:, None] & ~self._keep
        if not deciders.any():
            return self._state_changed()
        new = reference_mobil_lane_changes(self._x, self._v, self._lane, deciders,
                                           self.scenario)
        self.lane_changes += (new != self._lane).sum(axis=1)
        self._lane[...] = new
        self._state_changed()

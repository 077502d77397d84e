"""Roads of several lanes: who leads whom, and MOBIL lane changes, over batches of rings.

The lanes of a ring share one longitudinal coordinate ``x`` in ``[0, L)`` (a periodic
multi-lane road), and a vehicle's lane is an int in ``[0, num_lanes)``. Everything here
is a pure function of ``(B, N)`` arrays, so every backend that keeps positions, speeds
and lanes can use it, and the numpy world does.

Leaders. A vehicle's leader is the nearest vehicle ahead *in its lane* (wrapping round
the ring); a vehicle alone in its lane leads itself at distance ``L``, which gives the
single-lane ring's ``gap = L - vehicle_length`` for a ring of one vehicle.

A merge lane (``scenario.merge_lane_m``): the last lane exists only on ``[start, end)``;
its vehicles see its end as a standing obstacle, and nobody changes into it elsewhere.
Vehicles in the lane beside it yield: each follows the nearest vehicle ahead of it in the
last third of the merge lane when that is nearer than its own leader (a courtesy gap,
as in zipper merging), so merges do not deadlock when the main lane is dense.

Lane changes (:func:`mobil_lane_changes`): MOBIL (Kesting, Treiber & Helbing, 2007,
"General lane-changing model MOBIL for car-following models", TRR 1999) with the
scenario's IDM and :class:`~carp_bench.scenarios.LaneChangeParams`; the decisions of one
step are taken on one state, then applied together; a change that would overlap another
change of the same step is undone.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from carp_bench.behaviour.idm import _MIN_GAP_FOR_IDM_M, idm_acceleration
from carp_bench.scenarios import IDMParams, Scenario

__all__ = ["lane_leaders", "lane_gaps", "mobil_lane_changes", "decision_period_steps",
           "ramp_users", "take_the_ramp", "undo_overlaps"]


def lane_leaders(positions_m: np.ndarray, lanes: np.ndarray,
                 ring_length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's leader in its own lane, and the front-to-front distance to it.

    Returns ``(leader, distance_m)``, both ``(B, N)``: ``leader[b, i]`` indexes ring
    ``b``'s vehicles; ``distance_m`` is ``(x[leader] - x[i]) mod L``, or ``L`` for a
    vehicle alone in its lane (its own leader).
    """
    x = np.asarray(positions_m, dtype=float)
    lanes = np.asarray(lanes)
    B, N = x.shape
    key = lanes * (2.0 * ring_length_m) + x
    one = B == 1  # (then flat indices are the ring's: no offsets to add)
    row0 = 0 if one else np.arange(B)[:, None] * N  # flat index of each ring's vehicle 0
    # Sorted by lane, then position, then index (a stable sort). Where no two keys of a
    # ring are equal the order is unique, so the faster unstable sort finds the same
    # (on few vehicles the stable sort costs less than looking for equal keys).
    if x.size <= _STABLE_SORT_SIZE:
        order = np.argsort(key, axis=1, kind="stable")
    else:
        order = np.argsort(key, axis=1)
        sorted_key = key.ravel()[order + row0]
        if (sorted_key[:, 1:] == sorted_key[:, :-1]).any():
            order = np.argsort(key, axis=1, kind="stable")
    flat = order if one else order + row0
    sorted_lanes = lanes.ravel()[flat]
    starts = np.empty((B, N), dtype=bool)  # the first slot of each lane
    starts[:, 0] = True
    np.not_equal(sorted_lanes[:, 1:], sorted_lanes[:, :-1], out=starts[:, 1:])
    slot, next_slot = _slots(N)
    first = np.maximum.accumulate(np.where(starts, slot, 0), axis=1)
    last = np.concatenate((starts[:, 1:], starts[:, :1]), axis=1)  # each lane's last
    ahead = np.where(last, first, next_slot)  # slot of the leader
    leader = np.empty(B * N, dtype=np.intp)
    leader[flat] = order.ravel()[ahead if one else ahead + row0]
    leader = leader.reshape(B, N)
    distance = _mod_ring(x.ravel()[leader if one else leader + row0] - x, ring_length_m,
                         x.size >= _MOD_PASSES_SIZE and _on_ring(x, ring_length_m))
    distance[leader == slot] = ring_length_m
    return leader, distance


#: Batches of at most this many vehicles are sorted stably at once in
#: :func:`lane_leaders` (a speed choice only: the order is the stable sort's either way).
_STABLE_SORT_SIZE = 1024


@functools.lru_cache(maxsize=16)
def _slots(N: int) -> tuple[np.ndarray, np.ndarray]:
    """``(arange(N), minimum(arange(N) + 1, N - 1))``, read-only: the slots of a ring's
    sorted order and the slot after each (the last one's own)."""
    slot = np.arange(N)
    next_slot = np.minimum(slot + 1, N - 1)
    slot.flags.writeable = next_slot.flags.writeable = False
    return slot, next_slot


def lane_gaps(positions_m, lanes, scenario: Scenario,
              in_lane: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(leader, gap_m, at_lane_end)``: the leader in the lane, the bumper-to-bumper gap
    to what is ahead, and where that is the end of a merge lane (a standing obstacle, so
    the leader's speed is 0 there; ``scenario.merge_lane_m``). ``in_lane``: the
    :func:`lane_leaders` of this state, if the caller has them already."""
    leader, distance = (lane_leaders(positions_m, lanes, scenario.ring_length_m)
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
        # Each ring's waiting mergers, in index order (so argmin's lowest-index rule picks
        # the same merger), padded to the most any ring has: [b, i, w] is i to merger w.
        B, N = x.shape
        if B == 1:  # one ring: no padding
            wait = np.flatnonzero(waiting)[None, :]
            x_wait = x[:, wait[0]]
        else:
            count = waiting.sum(axis=1)
            wait = np.argsort(~waiting, axis=1, kind="stable")[:, :count.max()]
            x_wait = x.ravel()[wait + np.arange(B)[:, None] * N]
        d = x_wait[:, None, :] - x[:, :, None]
        ahead = _mod_ring(d, L, d.size >= _MOD_PASSES_SIZE and _on_ring(x, L)) - length
        valid = ahead > 0
        if B > 1:
            valid &= (np.arange(wait.shape[1]) < count[:, None])[:, None, :]
        ahead = np.where(valid, ahead, np.inf)
        nearest = ahead.argmin(axis=2)
        # the value at argmin (where a row holds a NaN, both are NaN: then nobody yields)
        yield_gap = np.minimum.reduce(ahead, axis=2)
        merger = (wait[0][nearest] if B == 1
                  else wait.ravel()[nearest + np.arange(B)[:, None] * wait.shape[1]])
        yields = (lanes == scenario.num_lanes - 2) & (yield_gap < gap)
        leader = np.where(yields, merger, leader)
        gap = np.where(yields, yield_gap, gap)
    return leader, gap, at_end


def _on_ring(positions_m: np.ndarray, ring_length_m: float) -> bool:
    """Whether every position [m] lies in ``[0, ring_length_m)`` (see :func:`_mod_ring`)."""
    return bool(positions_m.min() >= 0.0) and bool(positions_m.max() < ring_length_m)


#: Below this many elements one ``np.mod`` costs less than :func:`_mod_ring`'s three
#: passes without division (a speed choice only: the two are equal to the bit).
_MOD_PASSES_SIZE = 256


def _mod_ring(d: np.ndarray, ring_length_m: float, on_ring: bool,
              zero_sign: bool = True) -> np.ndarray:
    """``np.mod(d, L)`` to the bit for differences ``d`` [m] of two positions, without its
    division where the positions are all in ``[0, L)`` (``on_ring``, :func:`_on_ring`):
    then ``-L < d < L``, and the remainder is ``d`` (``+0.0`` for ``-0.0``) or, below 0,
    ``d + L`` rounded once, as ``np.mod`` rounds it. Otherwise, or for a small ``d``
    (fewer than ``_MOD_PASSES_SIZE`` elements), ``np.mod`` itself. Without
    ``zero_sign`` a remainder 0 may be ``-0.0`` (equal as a number: for a caller that
    only compares the remainders, or adds ``0.0`` to those it keeps)."""
    if on_ring and d.size >= _MOD_PASSES_SIZE:
        r = np.where(d < 0.0, d + ring_length_m, d)
        return r + 0.0 if zero_sign else r
    return np.mod(d, ring_length_m)


def _to_lane_end(positions_m, scenario: Scenario) -> np.ndarray:
    """Distance from each position forward to the merge lane's end [m]."""
    return np.mod(scenario.merge_lane_m[1] - positions_m, scenario.ring_length_m)


def _in_merge_lane_span(positions_m, scenario: Scenario) -> np.ndarray:
    start, end = scenario.merge_lane_m
    return (positions_m >= start) & (positions_m < end)


def decision_period_steps(scenario: Scenario) -> int:
    """Steps between two lane-change decisions of one human (at least 1)."""
    return max(1, int(round(scenario.lane_change.decision_interval_s / scenario.step_s)))


def mobil_lane_changes(positions_m: np.ndarray, speeds_mps: np.ndarray, lanes: np.ndarray,
                       deciders: np.ndarray, scenario: Scenario,
                       in_lane: tuple[np.ndarray, np.ndarray] | None = None,
                       gaps: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                       ) -> np.ndarray:
    """The lanes after this step's MOBIL decisions of the vehicles ``deciders`` ``(B, N)``.

    ``positions_m`` ``(B, N)`` [m] in ``[0, ring_length_m)``, ``speeds_mps`` ``(B, N)``
    [m/s], ``lanes`` ``(B, N)`` int, ``deciders`` ``(B, N)`` bool: whose turn it is;
    ``in_lane`` and ``gaps``: the :func:`lane_leaders` and :func:`lane_gaps` of this
    state, if the caller has them already. A decider looks at both neighbour lanes (those
    that exist); it moves to the one with the larger advantage if that lane's change is
    safe and pays (see :class:`~carp_bench.scenarios.LaneChangeParams`). Returns a new
    ``(B, N)`` int array; the inputs are not changed.

    A decider's new leader and follower in a neighbour lane are found by binary search
    in its ring's vehicles sorted by lane and position (:class:`_LaneIndex`), or, where
    the deciders' rows and their rings are few (``_SCAN_CELLS``), by that scan of the
    whole ring (:func:`_scan_nearest`), both neighbour lanes of every decider in one set
    of array operations, and IDM accelerations are computed, in one call, for the
    vehicles the decisions weigh only (at politeness 0 not the followers' gains, where
    they are provably finite, :func:`_gains_finite`: then ``0 * gain`` changes no
    decision); the decisions and every float they compare are those of the scan of the
    whole ring per decider that this replaces (``tests/test_lanes_fast.py`` holds them
    equal).
    """
    new = _mobil_lane_changes(positions_m, speeds_mps, lanes, deciders, scenario,
                              in_lane, gaps)[0]
    return new.copy() if new is lanes else new


def _mobil_lane_changes(positions_m, speeds_mps, lanes, deciders, scenario: Scenario,
                        in_lane=None, gaps=None):
    """:func:`mobil_lane_changes`, and ``(in_lane, gaps)`` of the lanes it returns where
    it computed them (see :func:`_undo_overlaps`). Where no vehicle changes lanes, the
    lanes returned are ``lanes`` itself (not a copy), with ``None``."""
    sc, mobil = scenario, scenario.lane_change
    L, length, top = sc.ring_length_m, sc.vehicle_length_m, sc.num_lanes - 1
    merge = sc.merge_lane_m is not None
    x, v = positions_m, speeds_mps
    lanes = np.asarray(lanes)
    moving = v >= mobil.min_speed_mps
    if merge:  # a merger must leave, even from rest
        moving |= lanes == top
    me = np.flatnonzero(deciders & moving)  # the deciders, as flat indices b * N + i
    if len(me) == 0 or top == 0:
        return lanes, None
    # The order within each lane, a permutation: who follows whom; and what each vehicle
    # reacts to now (that leader, a merge lane's end, a merger it yields to). Vehicles
    # are flat indices ring * N + vehicle from here on (the same values, faster gathers).
    if in_lane is None:
        in_lane = lane_leaders(x, lanes, L)
    ahead, gap, at_end = lane_gaps(x, lanes, sc, in_lane) if gaps is None else gaps
    B, N = lanes.shape
    xf, vf, lf, gap, at_end = x.ravel(), v.ravel(), lanes.ravel(), gap.ravel(), at_end.ravel()
    if B == 1:
        leader, ahead = in_lane[0].ravel(), ahead.ravel()
    else:
        row0 = np.arange(B)[:, None] * N
        leader, ahead = (in_lane[0] + row0).ravel(), (ahead + row0).ravel()
    on_ring = _on_ring(x, L)
    # At politeness 0 the followers' gains change no decision where they are finite
    # (0 * a finite gain is +-0, and the gains are only compared): then they are skipped.
    polite = not (mobil.politeness == 0.0 and on_ring and _gains_finite(vf, sc.idm))
    M = len(me)
    xc, vc, lc = xf[me], vf[me], lf[me]
    if polite:
        # The old follower's view once the changer has gone: the changer's leader ahead.
        follower = np.empty_like(leader)
        follower[leader] = np.arange(B * N)
        o = follower[me]
        lead_c = leader[me]
        xo = xf[o]
        o_gap_after = np.where(lead_c == o, L,
                               _mod_ring(xf[lead_c] - xo, L, on_ring)) - length
        o_lead_v = vf[lead_c]
        if merge:  # an old follower in the merge lane may see its end
            o_end = np.where(lc == top, _to_lane_end(xo, sc), np.inf)
            o_lead_v = np.where(o_end < o_gap_after, 0.0, o_lead_v)
            o_gap_after = np.minimum(o_gap_after, o_end)
    # Both neighbour lanes at once: row k < M is decider k's lane to the left (-1), row
    # M + k the same decider's lane to the right (+1); only rows of lanes that are
    # there are worked out (a lane that is not there is never taken).
    target = np.concatenate((lc - 1, lc + 1))
    exists = (target >= 0) & (target <= top)
    if merge:  # the merge lane is there only on its span
        span = _in_merge_lane_span(xc, sc)
        exists &= (target != top) | np.concatenate((span, span))
    rows = np.flatnonzero(exists)
    k = rows % M  # the decider of each row
    rme, rx, rv, target = me[k], xc[k], vc[k], target[rows]
    R = len(rows)
    if R * N <= _SCAN_CELLS:  # few: each row scans its ring, as the old code did
        any_there, nl, nf, lead_gap, n_gap = _scan_nearest(x, lanes, rme, rx, target, L,
                                                           on_ring)
    else:
        any_there, nl, nf, lead_gap, n_gap = _LaneIndex(x, lanes, sc.num_lanes, L,
                                                        on_ring).nearest(rme, target)
    lead_gap = np.where(any_there, lead_gap - length, L - length)
    lead_v = np.where(any_there, vf[nl], rv)
    if merge:  # into the merge lane: its end is ahead
        end = np.where(target == top, _to_lane_end(rx, sc), np.inf)
        lead_v = np.where(end < lead_gap, 0.0, lead_v)
        lead_gap = np.minimum(lead_gap, end)
    n_gap = n_gap - length
    # IDM accelerations, elementwise, in one call: now (changers [, old and new
    # followers]), and after the change ([old follower,] changer, new follower)
    v_nf = vf[nf]
    now = np.concatenate((me, o, nf)) if polite else me
    a = idm_acceleration(
        np.concatenate((vf[now], vf[o], rv, v_nf) if polite else (vc, rv, v_nf)),
        np.concatenate((np.where(at_end[now], 0.0, vf[ahead[now]]),)
                       + ((o_lead_v,) if polite else ()) + (lead_v, rv)),
        np.concatenate((gap[now],) + ((o_gap_after,) if polite else ()) + (lead_gap, n_gap)),
        sc.idm)
    c_accel, a = a[:M], a[M:]
    if polite:
        o_accel, n_accel, o_after, a = a[:M], a[M:M + R], a[M + R:2 * M + R], a[2 * M + R:]
    c_after, n_after = a[:R], a[R:]
    gain_rows = c_after - c_accel[k]
    if polite:
        o_gain = np.where(o != me, o_after - o_accel, 0.0)
        n_gain = np.where(any_there, n_after - n_accel, 0.0)
        gain_rows = gain_rows + mobil.politeness * (n_gain + o_gain[k])
    # a new follower that yields to the changer already follows it: it has let it in
    accepted = (n_after >= -mobil.max_braking_imposed_mps2) | (ahead[nf] == rme)
    safe = (lead_gap > 0) & (~any_there | ((n_gap > 0) & accepted))
    pays_rows = safe & (gain_rows > mobil.min_accel_gain_mps2)
    if not pays_rows.any():
        return lanes, None
    gain = np.full(2 * M, -np.inf)
    gain[rows] = gain_rows
    pays = np.zeros(2 * M, dtype=bool)
    pays[rows] = pays_rows
    # Left first; right where it pays more than left (or left does not pay at all).
    left = pays[:M]
    right = pays[M:] & (gain[M:] > np.where(left, gain[:M], -np.inf))
    moved = left | right
    new_lanes = lanes.copy()
    new_lanes.reshape(-1)[me[moved]] = (lc + np.where(right, 1, -1))[moved]
    return _undo_overlaps(x, new_lanes, lanes, sc)


def _gains_finite(speeds_mps: np.ndarray, idm: IDMParams) -> bool:
    """Whether every IDM acceleration :func:`_mobil_lane_changes` weighs is finite, and
    so every gain (a difference of two) and every sum of two gains: the speeds
    ``speeds_mps`` [m/s] (of the followers, and of their leaders, or 0) lie in ``[0,
    hi]``, the gaps are finite or ``inf`` (below ``_MIN_GAP_FOR_IDM_M`` they are that),
    so ``|a| <= a_max (1 + (hi / v0)^delta + (s*_max / _MIN_GAP_FOR_IDM_M)^2)``, and
    that bound is below ``1e300`` (a sum of four such stays below the largest float).
    False where a speed is NaN."""
    lo = float(np.minimum.reduce(speeds_mps))
    hi = float(np.maximum.reduce(speeds_mps))
    if not (lo >= 0.0 and hi < 1e100):
        return False
    ratio = hi / idm.desired_speed_mps
    if ratio > 1.0 and idm.exponent * math.log(ratio) > 600.0:
        return False
    free = max(ratio, 1.0) ** idm.exponent
    root = 2.0 * math.sqrt(idm.max_accel_mps2 * idm.comfort_decel_mps2)
    if not root > 0.0:  # (a product of two tiny parameters that underflows)
        return False
    desired = idm.min_gap_m + hi * idm.time_headway_s + hi * hi / root
    interaction = desired / _MIN_GAP_FOR_IDM_M
    return idm.max_accel_mps2 * (1.0 + free + interaction * interaction) < 1e300


#: The most (rows x vehicles of a ring) cells that :func:`_mobil_lane_changes` scans
#: whole rings for rather than building a :class:`_LaneIndex` (a speed choice only:
#: both find the same vehicles and distances, to the bit).
_SCAN_CELLS = 8192


def _scan_nearest(x, lanes, me, xc, target, L, on_ring):
    """:meth:`_LaneIndex.nearest` by the whole-ring scan of the old code, for few rows:
    vehicles ``me`` ``(R,)`` (flat indices) at ``xc`` ``(R,)`` [m], lanes ``target``
    ``(R,)``; ``x``, ``lanes`` ``(B, N)``. The same ``(any_there, leader, follower,
    ahead_m, behind_m)`` (the lowest index on a tie, by ``argmin``); where the lane is
    empty: the ring's vehicle 0 and distances ``inf``."""
    B, N = x.shape
    if B == 1:  # (1, N) broadcasts against the rows
        rows_x, rows_lane = x, lanes
    else:
        ring = me // N
        rows_x, rows_lane, ring0 = x[ring], lanes[ring], ring * N
    in_target = rows_lane == target[:, None]
    # (a distance 0 may be -0.0 here: argmin takes it as 0, and the two kept get + 0.0)
    fwd = np.where(in_target, _mod_ring(rows_x - xc[:, None], L, on_ring, False), np.inf)
    bwd = np.where(in_target, _mod_ring(xc[:, None] - rows_x, L, on_ring, False), np.inf)
    lead, follow = fwd.argmin(axis=1), bwd.argmin(axis=1)
    r = np.arange(len(me))
    ahead_m, behind_m = fwd[r, lead] + 0.0, bwd[r, follow] + 0.0
    if B > 1:
        lead += ring0
        follow += ring0
    return in_target.any(axis=1), lead, follow, ahead_m, behind_m


class _LaneIndex:
    """The vehicles of a batch of rings in the order (ring, lane, position), to find the
    nearest vehicles of a lane ahead of and behind a point by binary search.

    ``positions_m`` ``(B, N)`` [m], ``lanes`` ``(B, N)`` ints in ``[0, num_lanes)``,
    ``on_ring``: :func:`_on_ring` of the positions. Vehicles are flat indices ``ring * N
    + vehicle``. Slot ``s`` of the order holds vehicle ``perm[s]`` with the int key
    ``keys[s] = (ring * num_lanes + lane) * N + rank``, ``rank`` the dense rank of the
    vehicle's position in its ring (equal positions, equal ranks): ``keys`` is sorted and
    orders positions exactly as their floats compare. Lane ``l`` of ring ``r`` fills
    slots ``start[r * num_lanes + l]`` up to ``start[r * num_lanes + l + 1]``.
    """

    def __init__(self, positions_m: np.ndarray, lanes: np.ndarray, num_lanes: int,
                 ring_length_m: float, on_ring: bool) -> None:
        x = positions_m
        B, N = x.shape
        row0 = np.arange(B)[:, None] * N  # flat index of each ring's vehicle 0
        by_x = np.argsort(x, axis=1) + row0
        x_sorted = x.ravel()[by_x]
        dense = np.zeros((B, N), dtype=np.intp)
        np.cumsum(x_sorted[:, 1:] != x_sorted[:, :-1], axis=1, out=dense[:, 1:])
        self.rank = np.empty(B * N, dtype=np.intp)
        self.rank[by_x] = dense
        # (equal keys are equal positions in one lane: their order does not matter)
        within = np.asarray(lanes, dtype=np.intp) * N + self.rank.reshape(B, N)
        order = np.argsort(within, axis=1) + row0
        self.keys = (within + row0 * num_lanes).ravel()[order.ravel()]
        self.perm = order.ravel()
        self.start = np.zeros(B * num_lanes + 1, dtype=np.intp)
        np.cumsum(np.bincount((lanes + row0 // N * num_lanes).ravel(),
                              minlength=B * num_lanes), out=self.start[1:])
        self.x, self.lanes = x.ravel(), lanes
        self.num_lanes, self.L, self.on_ring = num_lanes, ring_length_m, on_ring

    def nearest(self, me: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(any_there, leader, follower, ahead_m, behind_m)`` ``(M,)`` of vehicles
        ``me`` ``(M,)`` in lanes ``target`` ``(M,)`` (in ``[0, num_lanes)``): whether
        that lane of the vehicle's ring holds a vehicle; the one that minimises ``(x_j -
        x_i) mod L`` (ahead) and the one that minimises ``(x_i - x_j) mod L`` (behind),
        the lowest index on a tie, as an ``argmin`` over the ring finds them (the ring's
        vehicle 0 where the lane is empty); and those two minima [m] (meaningless where
        the lane is empty)."""
        x, L, N = self.x, self.L, self.lanes.shape[1]
        ring0 = me - me % N
        segment = ring0 // N * self.num_lanes + target
        lo, hi = self.start[segment], self.start[segment + 1]
        any_there = hi > lo
        query = segment * N + self.rank[me]
        # Ahead: the first at or after x_i in the lane, else (wrapping) the lane's first;
        # behind: the last at or before x_i, else the lane's last (keys are ints: the
        # last <= q is the one before the first >= q + 1).
        a, p = np.split(np.searchsorted(self.keys, np.concatenate((query, query + 1))), 2)
        p = p - 1
        a = np.where(a == hi, lo, a)
        p = np.where(p < lo, hi - 1, p)
        # and the slots after (before) those in the lane's cyclic order
        a2 = np.where(a + 1 == hi, lo, a + 1)
        p2 = np.where(p == lo, hi - 1, p - 1)
        slots = np.where(any_there, np.stack((a, p, a2, p2)), 0)
        lead, follow, lead2, follow2 = np.where(any_there, self.perm[slots], ring0)
        # (x_j - x_i) mod L does not decrease along the lane's cyclic order from x_i on
        # (nor (x_i - x_j) mod L backwards), so the first slot holds the minimum; where
        # the next slot holds it too (equal positions, or rounding at the wrap) argmin's
        # lowest-index rule decides: those rows scan their ring.
        xc = x[me]
        ahead_m, behind_m, ahead2, behind2 = _mod_ring(
            np.stack((x[lead] - xc, xc - x[follow], x[lead2] - xc, xc - x[follow2])), L,
            self.on_ring)
        tie = any_there & (hi - lo > 1) & ((ahead2 == ahead_m) | (behind2 == behind_m))
        if tie.any():
            rings, xt = me[tie] // N, xc[tie, None]
            rows_x = x.reshape(-1, N)[rings]
            in_target = self.lanes[rings] == target[tie, None]
            lead[tie] = ring0[tie] + np.argmin(
                np.where(in_target, np.mod(rows_x - xt, L), np.inf), axis=1)
            follow[tie] = ring0[tie] + np.argmin(
                np.where(in_target, np.mod(xt - rows_x, L), np.inf), axis=1)
            ahead_m[tie] = np.mod(x[lead[tie]] - xc[tie], L)
            behind_m[tie] = np.mod(xc[tie] - x[follow[tie]], L)
        return any_there, lead, follow, ahead_m, behind_m


def undo_overlaps(x, new_lanes, old_lanes, scenario: Scenario) -> np.ndarray:
    """Undo the changes of vehicles that overlap a vehicle (or are overlapped) in their
    new lane; repeat until none does (at worst every change of the step is undone).
    ``x`` ``(B, N)`` positions [m], ``new_lanes`` and ``old_lanes`` ``(B, N)`` ints."""
    return _undo_overlaps(x, new_lanes, old_lanes, scenario)[0]


def _undo_overlaps(x, new_lanes, old_lanes, scenario: Scenario):
    """:func:`undo_overlaps`, and ``(in_lane, gaps)``, the :func:`lane_leaders` and
    :func:`lane_gaps` of the lanes it returns where it computed them (``None`` where it
    returns ``old_lanes``' values)."""
    while True:
        changed = new_lanes != old_lanes
        if not changed.any():
            return new_lanes, None
        in_lane = lane_leaders(x, new_lanes, scenario.ring_length_m)
        gaps = lane_gaps(x, new_lanes, scenario, in_lane)
        leader, gap, _ = gaps
        bad = gap <= 0.0  # i overlaps its leader: undo i if it changed, else the leader
        culprit = changed & bad
        hit = np.zeros_like(changed)
        rows, cols = np.nonzero(bad & ~changed)
        hit[rows, leader[rows, cols]] = True
        culprit |= changed & hit
        if not culprit.any():
            return new_lanes, (in_lane, gaps)
        new_lanes = np.where(culprit, old_lanes, new_lanes)


def ramp_users(scenario: Scenario, lane_keeping: np.ndarray) -> np.ndarray:
    """Which vehicles ``(R, N)`` take the merge lane every lap: every
    ``round(1 / ramp_share)``-th by index, never one that keeps its lane."""
    users = np.zeros(lane_keeping.shape, dtype=bool)
    if scenario.merge_lane_m is not None and scenario.ramp_share > 0:
        users[:, ::max(1, int(round(1.0 / scenario.ramp_share)))] = True
    return users & ~lane_keeping


def take_the_ramp(before_m: np.ndarray, positions_m: np.ndarray, lanes: np.ndarray,
                  users: np.ndarray, scenario: Scenario) -> np.ndarray:
    """The lanes after ramp users in the lane beside the merge lane that passed its start
    this step (from ``before_m`` to ``positions_m``) moved into it; a move that would
    overlap a vehicle there is skipped (that user goes round once more).

    ``before_m`` and ``positions_m`` ``(B, N)`` [m], ``lanes`` ``(B, N)`` ints, ``users``
    ``(B, N)`` bool: who may take the merge lane now."""
    return _take_the_ramp(before_m, positions_m, lanes, users, scenario)[0]


def _take_the_ramp(before_m, positions_m, lanes, users, scenario: Scenario):
    """:func:`take_the_ramp`, and ``(in_lane, gaps)`` of the lanes it returns where it
    computed them (see :func:`_undo_overlaps`)."""
    start = scenario.merge_lane_m[0]
    ramp, main = scenario.num_lanes - 1, scenario.num_lanes - 2
    passed = np.mod(positions_m - start, scenario.ring_length_m) < np.mod(
        positions_m - before_m, scenario.ring_length_m)
    movers = users & passed & (lanes == main)
    if not movers.any():
        return lanes, None
    new = np.where(movers, ramp, lanes)
    return _undo_overlaps(positions_m, new, lanes, scenario)

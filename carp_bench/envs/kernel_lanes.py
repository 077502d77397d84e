"""The compiled execution of a road of several lanes: leaders, merge lane, MOBIL.

These are the scalar loops that :mod:`carp_bench.envs.kernel` calls for one ring of a
road with ``num_lanes > 1``. Each is the compiled twin of a numpy function of
:mod:`carp_bench.behaviour.lanes` and computes the same floats in the same order, so the
lanes, the leaders and every gap are the numpy execution's to the bit
(``tests/test_conformance.py`` holds the two together, term by term, on every road):

============================  ====================================================
here                          numpy execution
============================  ====================================================
:func:`_lane_leaders`         :func:`~carp_bench.behaviour.lanes.lane_leaders`
:func:`_lane_gaps`            :func:`~carp_bench.behaviour.lanes.lane_gaps`
:func:`_mobil`                :func:`~carp_bench.behaviour.lanes.mobil_lane_changes`
:func:`_undo_overlaps`        :func:`~carp_bench.behaviour.lanes.undo_overlaps`
:func:`_take_the_ramp`        :func:`~carp_bench.behaviour.lanes.take_the_ramp`
:func:`_change_lanes`         ``NumpyRingWorld.step``'s lane changes
============================  ====================================================

Arrays are one ring's: ``x``, ``v`` ``(N,)`` float64, ``lane`` ``(N,)`` int64. A
scratch record (:func:`lane_scratch`) holds the per-vehicle work arrays, so nothing is
allocated per step. ``p`` is the kernel's :class:`~carp_bench.envs.kernel.KernelParams`.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

__all__ = ["LaneScratch", "lane_scratch", "FUNCTIONS"]

#: The per-vehicle work arrays of one ring (``N`` each): the sorted order and its keys,
#: in-lane leaders and distances, the leaders, gaps and lane-end flags that IDM reads,
#: leader speeds, followers, candidate lanes, two flag arrays, and where each lane's
#: vehicles begin in the order (``N + 1``: lane ``l`` fills ``lane_start[l]`` up to
#: ``lane_start[l + 1]``).
LaneScratch = namedtuple("LaneScratch", ["order", "key", "in_leader", "dist", "leader", "gap",
                                         "at_end", "lead_v", "follower", "new_lane",
                                         "before", "flag", "hit", "lane_start"])


def lane_scratch(N: int) -> LaneScratch:
    """Fresh work arrays for rings of ``N`` vehicles."""
    i8, f8, b1 = np.int64, np.float64, np.bool_
    return LaneScratch(np.arange(N, dtype=i8), np.zeros(N, f8), np.zeros(N, i8),
                       np.zeros(N, f8), np.zeros(N, i8), np.zeros(N, f8), np.zeros(N, b1),
                       np.zeros(N, f8), np.zeros(N, i8), np.zeros(N, i8), np.zeros(N, f8),
                       np.zeros(N, b1), np.zeros(N, b1), np.zeros(N + 1, i8))


def _npmod(a, b):
    # numpy's float remainder (npy_divmod): the result takes the divisor's sign.
    m = np.fmod(a, b)
    if m != 0.0:
        if (b < 0.0) != (m < 0.0):
            m += b
    else:
        m = math.copysign(0.0, b)
    return m


def _ring_mod(d, L):
    # np.mod(d, L) to the bit: for the difference of two positions in [0, L) fmod is d
    # itself, and numpy adds L to a negative remainder
    if 0.0 < d < L:
        return d
    if -L < d < 0.0:
        return d + L
    return _npmod(d, L)


def _idm_accel(v, lead, gap, p, quartic):
    # carp_bench.behaviour.idm.idm_acceleration, term by term in numpy's order.
    # p: v0, T, a, s0, exponent, two_sqrt_ab, dt, min_gap (IDMConsts); quartic: exponent 4
    dv = v - lead
    extra = v * p.T + (v * dv) / p.two_sqrt_ab
    if extra < 0.0:
        extra = 0.0
    desired = p.s0 + extra
    if gap < p.min_gap:
        gap = p.min_gap
    ratio = v / p.v0
    if quartic:  # the usual exponent, 4: two multiplications, as the numpy path
        r2 = ratio * ratio
        free = r2 * r2
    else:
        free = ratio ** p.exponent
    inter = desired / gap
    return p.a * (1.0 - free - inter * inter)


def _after(key, i, j):
    # does vehicle i sort after vehicle j (keys, then index: numpy's stable sort)?
    return key[i] > key[j] or (key[i] == key[j] and i > j)


def _lane_leaders(x, lane, p, s):
    """Fill ``s.in_leader`` and ``s.dist``: each vehicle's nearest vehicle ahead in its
    lane and the distance to it [m] (``L`` for one alone in its lane, its own leader).
    ``s.order`` is kept sorted by (lane, position, index) by insertion sort, from the
    last call's order: the same order as numpy's stable argsort of the same keys."""
    N = x.shape[0]
    L = p.ring_length_m
    two_L = 2.0 * L
    order, key = s.order, s.key
    for i in range(N):
        key[i] = lane[i] * two_L + x[i]
    for t in range(1, N):
        j = order[t]
        u = t - 1
        while u >= 0 and _after(key, order[u], j):
            order[u + 1] = order[u]
            u -= 1
        order[u + 1] = j
    starts = s.lane_start
    for ln in range(p.num_lanes + 1):
        starts[ln] = N
    start = 0
    while start < N:
        ln = lane[order[start]]
        starts[ln] = start
        end = start
        while end + 1 < N and lane[order[end + 1]] == ln:
            end += 1
        for t in range(start, end + 1):
            i = order[t]
            j = order[t + 1] if t < end else order[start]
            s.in_leader[i] = j
            s.dist[i] = L if j == i else _ring_mod(x[j] - x[i], L)
        start = end + 1
    for ln in range(p.num_lanes - 1, -1, -1):  # an empty lane starts where the next does
        if starts[ln] > starts[ln + 1]:
            starts[ln] = starts[ln + 1]


def _lane_gaps(x, v, lane, p, s):
    """From ``s.in_leader`` / ``s.dist``: ``s.leader``, ``s.gap`` [m], ``s.at_end`` and
    ``s.lead_v`` [m/s] (0 where the merge lane's end is ahead): what IDM reads, with the
    merge lane's end and the yielding to waiting mergers of
    :func:`~carp_bench.behaviour.lanes.lane_gaps`."""
    N = x.shape[0]
    L, length = p.ring_length_m, p.vehicle_length_m
    top = p.num_lanes - 1
    waiting = s.flag
    any_waiting = False
    for i in range(N):
        s.leader[i] = s.in_leader[i]
        g = s.dist[i] - length
        s.at_end[i] = False
        waiting[i] = False
        if p.merge:
            to_end = _ring_mod(p.merge_end - x[i], L)
            if lane[i] == top:
                if to_end < g:
                    s.at_end[i] = True
                    g = to_end
                if to_end < (p.merge_end - p.merge_start) / 3.0:
                    waiting[i] = True
                    any_waiting = True
        s.gap[i] = g
    if any_waiting:
        for i in range(N):
            if lane[i] != top - 1:
                continue
            best = np.inf
            merger = -1
            for w in range(N):
                if waiting[w]:
                    a = _ring_mod(x[w] - x[i], L) - length
                    if a > 0.0 and a < best:
                        best = a
                        merger = w
            if merger >= 0 and best < s.gap[i]:
                s.leader[i] = merger
                s.gap[i] = best
    for i in range(N):
        s.lead_v[i] = 0.0 if s.at_end[i] else v[s.leader[i]]


def _leaders(x, v, lane, p, s):
    _lane_leaders(x, lane, p, s)
    _lane_gaps(x, v, lane, p, s)


def _undo_overlaps(x, v, new, old, p, s):
    """Undo the changes (``new`` against ``old``) that overlap, until none does; leaves
    ``new`` the lanes taken and ``s`` their leaders and gaps. Returns whether any change
    is left."""
    N = x.shape[0]
    while True:
        changed = False
        for i in range(N):
            if new[i] != old[i]:
                changed = True
                break
        _leaders(x, v, new, p, s)
        if not changed:
            return False
        hit = s.hit
        for i in range(N):
            hit[i] = False
        for i in range(N):
            if s.gap[i] <= 0.0 and new[i] == old[i]:
                hit[s.leader[i]] = True
        undo = False
        for i in range(N):
            if new[i] != old[i] and (s.gap[i] <= 0.0 or hit[i]):
                new[i] = old[i]
                undo = True
        if not undo:
            return True


def _gains_finite(v, pi):
    # carp_bench.behaviour.lanes._gains_finite of one ring's speeds: is every IDM
    # acceleration MOBIL weighs finite? (then, at politeness 0, the followers' gains,
    # 0 * a finite gain, change no decision, and are not computed, as in numpy)
    lo, hi = np.inf, -np.inf
    for i in range(v.shape[0]):
        if v[i] != v[i]:  # a NaN speed (numpy's min and max are NaN then)
            return False
        lo = min(lo, v[i])
        hi = max(hi, v[i])
    if not (lo >= 0.0 and hi < 1e100):
        return False
    ratio = hi / pi.v0
    if ratio > 1.0 and pi.exponent * math.log(ratio) > 600.0:
        return False
    free = max(ratio, 1.0) ** pi.exponent
    if not pi.two_sqrt_ab > 0.0:
        return False
    desired = pi.s0 + hi * pi.T + hi * hi / pi.two_sqrt_ab
    interaction = desired / pi.min_gap
    return pi.a * (1.0 + free + interaction * interaction) < 1e300


def _mobil(x, v, lane, keep, first, p, s, pi, quartic):
    """The lanes after this step's MOBIL decisions into ``s.new_lane``, from the leaders
    and gaps in ``s`` (of ``lane``); returns whether any decider moves. The deciders are
    the vehicles ``first, first + period, ...`` (whose turn it is) that do not keep their
    lane. Left first; right where it pays more than left (or left does not pay)."""
    N = x.shape[0]
    L, length = p.ring_length_m, p.vehicle_length_m
    top = p.num_lanes - 1
    new, follower = s.new_lane, s.follower
    for i in range(N):
        new[i] = lane[i]
    polite = not (p.politeness == 0.0 and _gains_finite(v, pi))
    if polite:
        for j in range(N):
            follower[s.in_leader[j]] = j
    moved = False
    for c in range(first, N, p.period):
        if keep[c]:
            continue
        xc, vc, lc = x[c], v[c], lane[c]
        if not (vc >= p.min_lane_speed or (p.merge and lc == top)):
            continue
        c_accel = _idm_accel(vc, s.lead_v[c], s.gap[c], pi, quartic)
        o_gain = 0.0
        if polite:  # the old follower once the changer has gone: the changer's leader ahead
            o = follower[c]
            lead_c = s.in_leader[c]
            xo = x[o]
            o_gap_after = (L if lead_c == o else _ring_mod(x[lead_c] - xo, L)) - length
            o_lead_v = v[lead_c]
            if p.merge and lc == top:
                o_end = _ring_mod(p.merge_end - xo, L)
                if o_end < o_gap_after:
                    o_lead_v = 0.0
                    o_gap_after = o_end
            if o != c:
                o_gain = (_idm_accel(v[o], o_lead_v, o_gap_after, pi, quartic)
                          - _idm_accel(v[o], s.lead_v[o], s.gap[o], pi, quartic))
        gain_l, gain_r = -np.inf, -np.inf
        pays_l, pays_r = False, False
        for side in range(2):
            target = lc - 1 if side == 0 else lc + 1
            if target < 0 or target > top:
                continue
            if p.merge and target == top and not (p.merge_start <= xc < p.merge_end):
                continue
            any_there, nl, nf, ahead_m, behind_m = _nearest(x, xc, target, p, s)
            if any_there:
                lead_gap, lead_v = ahead_m - length, v[nl]
            else:
                lead_gap, lead_v = L - length, vc
            if p.merge and target == top:
                end = _ring_mod(p.merge_end - xc, L)
                if end < lead_gap:
                    lead_v = 0.0
                    lead_gap = end
            n_gap = behind_m - length
            v_nf = v[nf]
            n_after = _idm_accel(v_nf, vc, n_gap, pi, quartic)
            gain = _idm_accel(vc, lead_v, lead_gap, pi, quartic) - c_accel
            if polite:
                n_gain = 0.0
                if any_there:
                    n_gain = n_after - _idm_accel(v_nf, s.lead_v[nf], s.gap[nf], pi,
                                                  quartic)
                gain = gain + p.politeness * (n_gain + o_gain)
            accepted = n_after >= -p.max_braking_imposed or s.leader[nf] == c
            safe = lead_gap > 0.0 and (not any_there or (n_gap > 0.0 and accepted))
            pays = safe and gain > p.min_accel_gain
            if side == 0:
                gain_l, pays_l = gain, pays
            else:
                gain_r, pays_r = gain, pays
        right = pays_r and gain_r > (gain_l if pays_l else -np.inf)
        if right:
            new[c] = lc + 1
            moved = True
        elif pays_l:
            new[c] = lc - 1
            moved = True
    return moved


def _scan_lane(x, xc, lo, hi, order, L):
    # the whole lane (slots lo..hi of the order): the vehicle that minimises
    # (x_j - x_c) mod L and the one that minimises (x_c - x_j) mod L, the lowest index on
    # a tie (numpy's argmin over the ring), and those minima
    nl, nf = N_NONE, N_NONE
    ahead_m, behind_m = np.inf, np.inf
    for t in range(lo, hi):
        j = order[t]
        f = _ring_mod(x[j] - xc, L)
        if f < ahead_m or (f == ahead_m and j < nl):
            ahead_m, nl = f, j
        r = _ring_mod(xc - x[j], L)
        if r < behind_m or (r == behind_m and j < nf):
            behind_m, nf = r, j
    return nl, nf, ahead_m, behind_m


def _nearest(x, xc, target, p, s):
    """``(any_there, leader, follower, ahead_m, behind_m)`` of a vehicle at ``xc`` in lane
    ``target``: the numpy scan's nearest vehicles ahead and behind (the ring's vehicle 0
    and ``inf`` where the lane is empty), found by binary search in the lane's slots of
    the order (sorted by position); where the slot after the one found (before, behind)
    holds an equal key or distance, the lane is scanned as numpy does (argmin's
    lowest-index rule decides)."""
    L = p.ring_length_m
    order, key = s.order, s.key
    lo, hi = s.lane_start[target], s.lane_start[target + 1]
    if hi <= lo:
        return False, 0, 0, np.inf, np.inf
    q = target * (2.0 * L) + xc
    a, b = lo, hi
    while a < b:  # the first slot whose key is >= q
        m = (a + b) // 2
        if key[order[m]] < q:
            a = m + 1
        else:
            b = m
    ca = a if a < hi else lo
    cb = a - 1 if a > lo else hi - 1
    nl, nf = order[ca], order[cb]
    ahead_m, behind_m = _ring_mod(x[nl] - xc, L), _ring_mod(xc - x[nf], L)
    if hi - lo > 1:
        na = order[ca + 1 if ca + 1 < hi else lo]
        nb = order[cb - 1 if cb > lo else hi - 1]
        if ((a < hi and key[order[a]] == q) or key[na] == key[nl] or key[nb] == key[nf]
                or _ring_mod(x[na] - xc, L) == ahead_m
                or _ring_mod(xc - x[nb], L) == behind_m):
            nl, nf, ahead_m, behind_m = _scan_lane(x, xc, lo, hi, order, L)
    return True, nl, nf, ahead_m, behind_m


#: (an index above every vehicle's, for the scan's lowest-index rule)
N_NONE = 1 << 62


def _take_the_ramp(x, before, lane, ramp, p, s):
    """Ramp users beside the merge lane that passed its start this step move into it
    (into ``s.new_lane``); returns whether any does."""
    N = x.shape[0]
    L = p.ring_length_m
    top = p.num_lanes - 1
    new = s.new_lane
    any_move = False
    for i in range(N):
        new[i] = lane[i]
        if ramp[i] and lane[i] == top - 1:
            if _npmod(x[i] - p.merge_start, L) < _npmod(x[i] - before[i], L):
                new[i] = top
                any_move = True
    return any_move


def _set_lanes(lane, new, N):
    # take the lanes ``new``; the number of changes
    changes = 0
    for i in range(N):
        if new[i] != lane[i]:
            changes += 1
            lane[i] = new[i]
    return changes


def _change_lanes(x, v, lane, keep, ramp, step, p, s, pi, quartic):
    """The lane changes after a ring's move (its ``step``-th since reset, counted
    already): ramp users first, then MOBIL for the humans whose turn it is; leaves ``s``
    the leaders and gaps of the lanes taken. Returns the number of lane changes."""
    N = x.shape[0]
    changes = 0
    _leaders(x, v, lane, p, s)
    if p.ramp_on and _take_the_ramp(x, s.before, lane, ramp, p, s):
        _undo_overlaps(x, v, s.new_lane, lane, p, s)
        changes += _set_lanes(lane, s.new_lane, N)
    # whose turn it is: vehicle i where (step + i) % period == 0
    first = (p.period - step % p.period) % p.period
    if first < N:
        if _mobil(x, v, lane, keep, first, p, s, pi, quartic):
            _undo_overlaps(x, v, s.new_lane, lane, p, s)  # (s: the leaders of its lanes)
            changes += _set_lanes(lane, s.new_lane, N)
    return changes


#: The functions the kernel compiles, in the order they call each other.
FUNCTIONS = ("_npmod", "_ring_mod", "_idm_accel", "_gains_finite", "_after", "_lane_leaders", "_scan_lane",
             "_nearest", "_lane_gaps", "_leaders", "_undo_overlaps", "_mobil", "_take_the_ramp", "_set_lanes",
             "_change_lanes")

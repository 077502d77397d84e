"""The compiled execution of the model: one call runs many steps of a batch of rings.

The model (what the world does in a step) has two executions: the numpy reference
(:mod:`carp_bench.behaviour`, :class:`~carp_bench.world.numpy_world.NumpyRingWorld`,
:class:`~carp_bench.scoring.accumulator.EpisodeAccumulator` and the order of a step in
:class:`~carp_bench.envs.core.RingCore`), and this one, which numba compiles. A world
that declares ``fused_hold = True`` (the ``numba`` backend, the default) has all its
steps run here: :meth:`RingCore.reset`'s warm-up, :meth:`RingCore.run_hold` and
:meth:`RingCore.step` (with the drivers' commands given: the PettingZoo view's driver
agents), with the trajectories and the advisors' history recorded here when the core
records them. Within one call, for each ring and step, it does what the numpy execution
does with a dozen array calls, term by term:

==============================  ===========================================  ========================================
term                            numpy execution                              here
==============================  ===========================================  ========================================
simulated driver                ``behaviour.driver.SimulatedDriver.act``     ``_driver_command``
IDM + noise (humans)            ``behaviour.idm.idm_next_speed``             ``_idm_next``
advised vehicles (v0, v1)       ``behaviour.safety.advised_next_speed``      ``_advised_next``, ``_advised_next_idm``
Euler update, gaps, collisions  ``world.numpy_world.NumpyRingWorld.step``    ``_hold_kernel``
leaders, merge lane, MOBIL      ``behaviour.lanes``                          ``_change_lanes``
running sums                    ``scoring.accumulator.EpisodeAccumulator``   ``_hold_kernel``
reward terms                    ``envs.core.RingCore.step``                  ``_hold_kernel``
history, recorded trajectories  ``envs.core.RingCore._log_history/_record``  ``_hold_kernel``
==============================  ===========================================  ========================================

Every elementwise operation is the numpy execution's, in the same order, so positions,
speeds, lanes, lane changes, the speed log, the history and the recorded trajectories
are the same numbers; only the sums over vehicles (the metrics' running sums, the
reward's mean speed and headway) add in index order where numpy adds pairwise, so those
may differ in the last bits (``tests/test_conformance.py`` holds the two executions
together on every road: the state to the bit, sums, rewards and metrics to 1e-12
relative; ``tests/conformance_mutations.py`` shows that it catches a planted change to any
single term of either). Board protocols name ``numpy``, the reference, and score there.

The constants are one named record (:class:`KernelParams`, :func:`kernel_params`, derived
from the Scenario), the arrays named records of their owners' live arrays
(:class:`WorldArrays`, :class:`DriverArrays`, :class:`SumArrays`, each from the owner's
public ``kernel_arrays()``), gathered once per reset by :class:`FusedState`.

Random numbers are still drawn in Python, by the same generators in the same order: the
kernel stops a ring when its next step needs a fresh block of noise (every 256 steps, or
``RingCore(noise_steps=...)``), the caller draws it, and the kernel goes on
(:func:`run_fused_hold`); for a batch of one ring with a second thread to use, the block
is drawn ahead, in the background, while the kernel runs on the one before
(:class:`NoiseAhead`).

Rings are independent (each has its own arrays' rows and its own generators), so a hold
with enough work is split into contiguous ranges of rings, each run (kernel and draws) in
its own thread: the kernel is compiled ``nogil`` and numpy's generators release the GIL
while they fill an array, so the threads use as many cores, with the same numbers as one
thread (:func:`ring_ranges`, :func:`default_threads`, ``$CARP_BENCH_THREADS``).

Compilation: on first use in a process the kernel is compiled, or loaded from numba's
cache (``__pycache__`` beside this module, or ``$NUMBA_CACHE_DIR``): the first run on a
machine compiles for a few seconds (a one-lane ring compiles no lane code), later runs
load it in well under a second.
"""

from __future__ import annotations

import math
import os
import weakref
from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from carp_bench.behaviour.idm import _MIN_GAP_FOR_IDM_M
from carp_bench.behaviour.safety import HARD_MIN_GAP_M, MIN_DESIRED_SPEED_MPS
from carp_bench.validation import positive_int
from carp_bench.behaviour.lanes import decision_period_steps

__all__ = ["run_fused_hold", "FusedState", "kernel_params", "KernelParams",
           "IDMConsts", "WorldArrays", "DriverArrays", "SumArrays", "EpisodeArrays", "RecordArrays",
           "default_threads", "ring_ranges", "THREADS_ENV", "NoiseAhead"]


#: The reward terms in the kernel's ``sums``, in RingCore.HOLD_TERMS' order.
TERMS = ("reward", "ego_speed", "speed_term", "headway_term", "action_term")
#: Steps per noise block by default; the same as the numpy path's (core and driver). The
#: kernel reads the width from the blocks' arrays (``RingCore(noise_steps=...)``).
NOISE_BLOCK = 256


# ------------------------------------------------------------------------ named records
#: The IDM constants of the humans' loop, a tuple of scalars (in a loop the compiler then
#: knows the stores to the new speeds cannot change them, and vectorizes it).
IDMConsts = namedtuple("IDMConsts", ["v0", "T", "a", "s0", "exponent", "two_sqrt_ab", "dt",
                                     "min_gap"])
#: Every constant the kernel reads, by name, derived from the Scenario, the reward
#: weights and the reward (:func:`kernel_params`).
KernelParams = namedtuple("KernelParams", [
    "ring_length_m", "vehicle_length_m", "step_s", "accel_noise_std_mps2", "v_max_mps",
    "inv_v_max", "inv_h_max", "h_max_m", "ego_decel_dt", "ego_accel_dt", "neg_b_tau",
    "b_tau_sq", "two_b", "safety_margin_m", "hard_gap_m", "w_speed", "neg_w_headway_over_n",
    "w_action", "reward_rp", "horizon_steps", "idm_following", "min_desired_speed",
    # roads of several lanes (the lanes section below)
    "num_lanes", "merge", "merge_start", "merge_end", "ramp_on", "politeness",
    "min_accel_gain", "max_braking_imposed", "min_lane_speed", "period"])
#: A world's state as the kernel reads and writes it: positions, speeds ``(B, N)``; on
#: several lanes each vehicle's lane, lane keeping and ramp use ``(B, N)``, and each
#: ring's steps since reset and lane changes ``(B,)`` (``RingSimulation.kernel_arrays``).
WorldArrays = namedtuple("WorldArrays", ["x", "v", "lane", "keep", "ramp", "lane_steps",
                                         "lane_changes"])
#: The simulated drivers' memory (``SimulatedDriver.kernel_arrays``): the advice each has
#: seen ``(n, width)``, steps since reset ``(n,)``, lag [steps], offset [m/s], noise std
#: [m/s] ``(n,)``, and the next block of draws ``(n, W, 2)``.
DriverArrays = namedtuple("DriverArrays", ["history", "t", "lag_steps", "offset_mps",
                                           "noise_std_mps", "block"])
#: The episode's running sums (``EpisodeAccumulator.kernel_arrays``).
SumArrays = namedtuple("SumArrays", ["ego_speed_log", "sum_v", "sum_v2", "sum_spread"])
#: What RingCore keeps of its episodes: advised vehicles ``(B, k)``, horizon step, done
#: and collided ``(B,)``, the advice before this hold, in force, and before it ``(B, k)``.
EpisodeArrays = namedtuple("EpisodeArrays", ["ego_idx", "t", "done", "collided",
                                             "advice_before", "advice", "prev_advice"])
#: The humans' noise blocks ``(B, W, N)`` and cursors ``(B,)``, and the flags by which the
#: kernel and its caller hand blocks over (rings ``(B,)``, drivers ``(B k,)``).
NoiseArrays = namedtuple("NoiseArrays", ["block", "t", "fresh", "need", "drv_fresh",
                                         "drv_need"])
#: What RingCore records per step, when it does: the advised vehicles' last hold of PC
#: states and advice ``(B, k, hold_steps, 4)`` (``observe_history``), and positions and
#: speeds ``(T + 1, B, N)`` and advice ``(H, B, k)`` as float32 (``record``); a record
#: that is off is an empty array (``history_on`` / ``record_on`` False).
RecordArrays = namedtuple("RecordArrays", ["history_on", "history", "record_on", "positions",
                                           "speeds", "advice", "warmup_steps"])
#: One call's work and results: steps left and taken ``(B,)``, the reward terms' sums
#: ``(5, B, k)``, the gaps ``(B, N)`` and PC states ``(B, k, 3)`` after it, the given
#: commands ``(B, k)``.
HoldArrays = namedtuple("HoldArrays", ["steps_left", "taken", "sums", "gaps", "pc",
                                       "commands"])


def kernel_params(scenario, weights, reward: str) -> tuple:
    """``(KernelParams, IDMConsts)`` of a scenario, reward weights and reward name."""
    sc, p = scenario, scenario.idm
    b, tau = sc.ego_max_decel_mps2, sc.ego_safety_tau_s
    merge = sc.merge_lane_m is not None
    mobil = sc.lane_change
    params = KernelParams(
        ring_length_m=sc.ring_length_m, vehicle_length_m=sc.vehicle_length_m,
        step_s=sc.step_s, accel_noise_std_mps2=sc.accel_noise_std_mps2,
        v_max_mps=sc.v_max_mps, inv_v_max=1.0 / sc.v_max_mps, inv_h_max=1.0 / sc.h_max_m,
        h_max_m=sc.h_max_m, ego_decel_dt=sc.ego_max_decel_mps2 * sc.step_s,
        ego_accel_dt=sc.ego_max_accel_mps2 * sc.step_s, neg_b_tau=-b * tau,
        b_tau_sq=(b * tau) ** 2, two_b=2.0 * b, safety_margin_m=sc.ego_safety_margin_m,
        hard_gap_m=HARD_MIN_GAP_M, w_speed=weights.speed,
        neg_w_headway_over_n=-weights.headway / sc.num_vehicles, w_action=weights.action,
        reward_rp=reward == "rp", horizon_steps=sc.horizon_steps,
        idm_following=sc.advised_following == "idm", min_desired_speed=MIN_DESIRED_SPEED_MPS,
        num_lanes=sc.num_lanes, merge=merge,
        merge_start=float(sc.merge_lane_m[0]) if merge else 0.0,
        merge_end=float(sc.merge_lane_m[1]) if merge else 0.0,
        ramp_on=sc.num_lanes > 1 and sc.ramp_share > 0,
        politeness=mobil.politeness, min_accel_gain=mobil.min_accel_gain_mps2,
        max_braking_imposed=mobil.max_braking_imposed_mps2,
        min_lane_speed=mobil.min_speed_mps, period=decision_period_steps(sc))
    idm = IDMConsts(p.desired_speed_mps, p.time_headway_s, p.max_accel_mps2, p.min_gap_m,
                    float(p.exponent), 2.0 * math.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2),
                    sc.step_s, _MIN_GAP_FOR_IDM_M)
    return params, idm


# ------------------------------------------------------------------------ several lanes
# The compiled twins of carp_bench.behaviour.lanes, for one ring of a road with
# num_lanes > 1: the same floats in the same order, so the lanes, the leaders and every
# gap are the numpy execution's to the bit. Arrays are one ring's: x, v (N,) float64,
# lane (N,) int64; a scratch record (lane_scratch) holds the per-vehicle work arrays, so
# nothing is allocated per step; p is the kernel's KernelParams, pi its IDMConsts.
#
#   here              numpy execution (carp_bench.behaviour.lanes)
#   _lane_leaders     lane_leaders
#   _lane_gaps        lane_gaps
#   _mobil            mobil_lane_changes
#   _undo_overlaps    undo_overlaps
#   _take_the_ramp    take_the_ramp
#   _change_lanes     NumpyRingWorld.step's lane changes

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
    return _idm_accel_to(v, lead, gap, p, p.v0, quartic)


def _idm_accel_to(v, lead, gap, p, v0, quartic):
    # _idm_accel with the desired speed v0 (idm_acceleration's desired_speed_mps)
    dv = v - lead
    extra = v * p.T + (v * dv) / p.two_sqrt_ab
    if extra < 0.0:
        extra = 0.0
    desired = p.s0 + extra
    if gap < p.min_gap:
        gap = p.min_gap
    ratio = v / v0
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
        c_accel = np.nan  # computed once a side is safe (an unsafe side's gain is not read)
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
            # safe: room ahead, and behind a new follower that is not forced to brake
            # harder than b_safe (or that yields to the changer already); the floats of
            # an unsafe side are not worked out (it does not pay, its gain is not read)
            if not lead_gap > 0.0:
                continue
            n_gain = 0.0
            if any_there:
                n_gap = behind_m - length
                if not n_gap > 0.0:
                    continue
                v_nf = v[nf]
                n_after = _idm_accel(v_nf, vc, n_gap, pi, quartic)
                if not (n_after >= -p.max_braking_imposed or s.leader[nf] == c):
                    continue
                if polite:
                    n_gain = n_after - _idm_accel(v_nf, s.lead_v[nf], s.gap[nf], pi,
                                                  quartic)
            if c_accel != c_accel:
                c_accel = _idm_accel(vc, s.lead_v[c], s.gap[c], pi, quartic)
            gain = _idm_accel(vc, lead_v, lead_gap, pi, quartic) - c_accel
            if polite:
                gain = gain + p.politeness * (n_gain + o_gain)
            pays = gain > p.min_accel_gain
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


# ------------------------------------------------------------------------ scalar model
def _wrap_position(y, L):
    # np.mod(y, L) for a position moved forward by less than a lap (0 <= y < 2L): there
    # fmod is y or y - L, both exact (Sterbenz), so no library call is needed
    if 0.0 <= y < L:
        return y
    if L <= y < 2.0 * L:
        return y - L
    return _npmod(y, L)


def _clip(x, lo, hi):
    # np.clip on floats: min(max(x, lo), hi), NaN propagates.
    if x != x:
        return x
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    return x


def _idm_next(v, lead, gap, p, noise, quartic):
    # carp_bench.behaviour.idm.idm_next_speed: max(0, v + (a_IDM + noise) dt), NaN kept.
    # quartic (exponent 4) is passed as a constant where the call is in a loop, so that
    # the loop has no branch to a power (then it vectorizes)
    nv = v + (_idm_accel(v, lead, gap, p, quartic) + noise) * p.dt
    return nv if nv > 0.0 or nv != nv else 0.0


def _advised_next(command, v, lead_v, gap, p):
    # carp_bench.behaviour.safety.advised_next_speed: toward the command within the
    # acceleration limits, never above the Krauss safe speed nor the hard bound
    lo = v - p.ego_decel_dt
    if lo < 0.0:
        lo = 0.0
    tracked = _clip(command, lo, v + p.ego_accel_dt)
    room = gap - p.safety_margin_m
    if room < 0.0:
        room = 0.0
    krauss = p.neg_b_tau + math.sqrt(p.b_tau_sq + lead_v * lead_v + p.two_b * room)
    hard = (gap - p.hard_gap_m) / p.step_s
    safe = krauss if krauss < hard else hard
    if safe < 0.0:
        safe = 0.0
    return tracked if tracked < safe else safe


def _advised_next_idm(command, v, lead_v, gap, p, pi, noise, quartic):
    # carp_bench.behaviour.safety.advised_next_speed on version 1 ("idm"): an IDM vehicle
    # whose desired speed is the command, braking at most at b, never above the hard bound
    lo = v - p.ego_decel_dt
    if lo < 0.0:
        lo = 0.0
    v0 = command if command > p.min_desired_speed or command != command else p.min_desired_speed
    moved = v + (_idm_accel_to(v, lead_v, gap, pi, v0, quartic) + noise) * p.step_s
    if moved < lo:  # np.maximum: NaN kept
        moved = lo
    bound = (gap - p.hard_gap_m) / p.step_s  # the hard bound
    if bound < moved or bound != bound:  # np.minimum: NaN kept
        moved = bound
    return moved if moved > 0.0 or moved != moved else 0.0


def _driver_command(di, e_v, lead_v, gap, a_seen, drv, ctl, p, pi):
    # carp_bench.behaviour.driver.SimulatedDriver.act for driver di, from the float32
    # observation the PettingZoo view would hand out
    o0 = np.float64(np.float32(_clip(e_v * p.inv_v_max, 0.0, 1.0)))
    o1 = np.float64(np.float32(_clip(lead_v * p.inv_v_max, 0.0, 1.0)))
    o2 = np.float64(np.float32(_clip(gap * p.inv_h_max, 0.0, 1.0)))
    if a_seen == a_seen:
        seen = np.float64(np.float32(_clip(a_seen / p.v_max_mps, 0.0, 1.0))) * p.v_max_mps
    else:
        seen = np.nan
    width, WD = drv.history.shape[1], drv.block.shape[1]
    tt = drv.t[di]
    if tt % WD == 0:
        ctl.drv_fresh[di] = False
    lag = drv.lag_steps[di]
    drv.history[di, tt % width] = seen
    delayed = drv.history[di, (tt - lag) % width] if tt >= lag else np.nan
    z0 = drv.block[di, tt % WD, 0]
    z1 = drv.block[di, tt % WD, 1]
    drv.t[di] = tt + 1
    if delayed != delayed and p.idm_following:  # version 1: a human's desired speed
        c = pi.v0
    elif delayed != delayed:  # no advice has reached the driver: it drives as a human
        c = _idm_next(o0 * p.v_max_mps, o1 * p.v_max_mps, o2 * p.h_max_m, pi,
                      p.accel_noise_std_mps2 * z1, pi.exponent == 4.0)
    else:
        c = delayed + drv.offset_mps[di] + drv.noise_std_mps[di] * z0
    return _clip(c, 0.0, p.v_max_mps)


def _hold_kernel(b0, b1, w, ep, ctl, drv, acc, hold, rec, p, pi, warmup, external, s):
    # rings b0 <= b < b1 only (each ring's arrays are its own: two calls on disjoint
    # ranges may run at once, in two threads, each with its own scratch);
    # s: the LaneScratch of a road of several lanes, None on one lane (numba then prunes
    # every lanes branch before it types them: a ring compiles no lane code);
    # warmup: every vehicle on IDM, nothing scored, ``done`` and ``t`` untouched;
    # external: the advised vehicles follow ``hold.commands`` (B, k) [m/s], given by the
    # caller (RingCore.step: the PettingZoo view's driver agents), and the simulated
    # drivers rest. Returns whether a ring stopped for a fresh block of noise.
    x, v = w.x, w.v
    N = x.shape[1]
    k = ep.ego_idx.shape[1]
    W, WD = ctl.block.shape[1], drv.block.shape[1]  # steps of noise drawn at once
    L, dt, astd = p.ring_length_m, p.step_s, p.accel_noise_std_mps2
    vlen = p.vehicle_length_m
    quartic = pi.exponent == 4.0
    blocked = False
    g = np.empty(N)
    nv = np.empty(N)
    cmd = np.empty(k)
    simulated = 0 if warmup or external else k  # the simulated drivers that act
    steps_left, taken, sums = hold.steps_left, hold.taken, hold.sums
    for b in range(b0, b1):
        if s is not None:  # the leaders, gaps and leader speeds of the state the ring is in
            _leaders(x[b], v[b], w.lane[b], p, s)
            for i in range(N):
                g[i] = s.gap[i]
        else:
            for i in range(N):
                g[i] = _ring_mod(x[b, i + 1 if i + 1 < N else 0] - x[b, i], L) - vlen
        while steps_left[b] > 0:
            if ep.done[b] and not warmup:
                steps_left[b] = 0
                break
            # fresh noise needed before this step? (the caller draws it)
            stop = False
            if ctl.t[b] % W == 0 and not ctl.fresh[b]:
                ctl.need[b] = True
                stop = True
            for j in range(simulated):
                di = b * k + j
                if drv.t[di] % WD == 0 and not ctl.drv_fresh[di]:
                    ctl.drv_need[di] = True
                    stop = True
            if stop:
                blocked = True
                break
            if ctl.t[b] % W == 0:
                ctl.fresh[b] = False
            # 1. the drivers' commands, from what they saw before this step
            if external:
                for j in range(k):
                    cmd[j] = hold.commands[b, j]
            for j in range(simulated):
                e = ep.ego_idx[b, j]
                lv = s.lead_v[e] if s is not None else v[b, e + 1 if e + 1 < N else 0]
                a_seen = ep.advice_before[b, j] if taken[b] == 0 else ep.advice[b, j]
                cmd[j] = _driver_command(b * k + j, v[b, e], lv, g[e], a_seen, drv, ctl,
                                         p, pi)
            # 2. humans: IDM + noise (every vehicle draws, as in the numpy path)
            nj = ctl.t[b] % W
            if s is not None and quartic:  # (one loop per exponent case, as on one lane)
                for i in range(N):
                    nv[i] = _idm_next(v[b, i], s.lead_v[i], g[i], pi,
                                      astd * ctl.block[b, nj, i], True)
            elif s is not None:
                for i in range(N):
                    nv[i] = _idm_next(v[b, i], s.lead_v[i], g[i], pi,
                                      astd * ctl.block[b, nj, i], False)
            elif quartic:  # (the leader is the next vehicle but for the last; one loop
                for i in range(N - 1):  # per exponent case)
                    nv[i] = _idm_next(v[b, i], v[b, i + 1], g[i], pi,
                                      astd * ctl.block[b, nj, i], True)
            else:
                for i in range(N - 1):
                    nv[i] = _idm_next(v[b, i], v[b, i + 1], g[i], pi,
                                      astd * ctl.block[b, nj, i], False)
            if s is None:
                nv[N - 1] = _idm_next(v[b, N - 1], v[b, 0], g[N - 1], pi,
                                      astd * ctl.block[b, nj, N - 1], quartic)
            ctl.t[b] += 1
            # 3. advised vehicles: the command carried out by the scenario's rule
            for j in range(0 if warmup else k):
                e = ep.ego_idx[b, j]
                lv = s.lead_v[e] if s is not None else v[b, e + 1 if e + 1 < N else 0]
                if p.idm_following:
                    nv[e] = _advised_next_idm(cmd[j], v[b, e], lv, g[e], p, pi,
                                              astd * ctl.block[b, nj, e], quartic)
                else:
                    nv[e] = _advised_next(cmd[j], v[b, e], lv, g[e], p)
            # 4. the update, the new gaps (on several lanes after the lane changes), the
            # sums: on one lane in one pass (vehicle i's move gives vehicle i - 1's gap)
            hit = False
            gsum = 0.0
            if s is not None:
                s1 = 0.0
                s2 = 0.0
                for i in range(N):
                    vi = nv[i]
                    s.before[i] = x[b, i]
                    v[b, i] = vi
                    x[b, i] = _wrap_position(x[b, i] + vi * dt, L)
                    s1 += vi
                    s2 += vi * vi
                w.lane_steps[b] += 1
                w.lane_changes[b] += _change_lanes(x[b], v[b], w.lane[b], w.keep[b],
                                                   w.ramp[b], w.lane_steps[b], p, s, pi,
                                                   quartic)
                for i in range(N):
                    d = s.gap[i]
                    g[i] = d
                    gsum += d
                    if d <= 0.0:
                        hit = True
            else:
                vi = nv[0]
                v[b, 0] = vi
                x_prev = _wrap_position(x[b, 0] + vi * dt, L)
                x[b, 0] = x_prev
                s1 = 0.0 + vi  # as the sums began at 0 (the same bits, -0.0 included)
                s2 = 0.0 + vi * vi
                for i in range(1, N):
                    vi = nv[i]
                    v[b, i] = vi
                    xi = _wrap_position(x[b, i] + vi * dt, L)
                    x[b, i] = xi
                    s1 += vi
                    s2 += vi * vi
                    d = _ring_mod(xi - x_prev, L) - vlen
                    g[i - 1] = d
                    gsum += d
                    if d <= 0.0:
                        hit = True
                    x_prev = xi
                d = _ring_mod(x[b, 0] - x_prev, L) - vlen
                g[N - 1] = d
                gsum += d
                if d <= 0.0:
                    hit = True
            if warmup:
                if hit:
                    ep.collided[b] = True
                taken[b] += 1
                steps_left[b] -= 1
                if rec.record_on:  # (warm-up step s is row s + 1; taken counts from 0)
                    _record_state(rec, b, taken[b], x, v)
                continue
            t0 = ep.t[b]
            ep.t[b] = t0 + 1
            if rec.record_on:
                _record_state(rec, b, rec.warmup_steps + t0 + 1, x, v)
                for j in range(k):
                    rec.advice[t0, b, j] = ep.advice[b, j]
            if rec.history_on:  # the PC state after the step, the advice during it
                d = rec.history.shape[2]
                for j in range(k):
                    e = ep.ego_idx[b, j]
                    lv = s.lead_v[e] if s is not None else v[b, e + 1 if e + 1 < N else 0]
                    a = ep.advice[b, j]
                    slot = rec.history[b, j, t0 % d]
                    slot[0] = _clip(v[b, e] * p.inv_v_max, 0.0, 1.0)
                    slot[1] = _clip(lv * p.inv_v_max, 0.0, 1.0)
                    slot[2] = _clip(g[e] * p.inv_h_max, 0.0, 1.0)
                    slot[3] = _clip((0.0 if a != a else a) * p.inv_v_max, 0.0, 1.0)
            mean_v = s1 / N
            acc.sum_v[b] += s1
            acc.sum_v2[b] += s2
            spread = s2 / N - mean_v * mean_v
            acc.sum_spread[b] += math.sqrt(spread if spread > 0.0 else 0.0)
            if hit:
                ep.collided[b] = True
            if ep.collided[b] or ep.t[b] >= p.horizon_steps:
                ep.done[b] = True
            speed_term = p.w_speed * mean_v
            headway_term = p.neg_w_headway_over_n * gsum
            for j in range(k):
                ev = v[b, ep.ego_idx[b, j]]
                acc.ego_speed_log[t0, b, j] = ev
                change = abs(ep.advice[b, j] - ep.prev_advice[b, j])
                if change != change:
                    change = 0.0
                action_term = -p.w_action * change
                rp = speed_term + headway_term + action_term
                sums[0, b, j] += rp if p.reward_rp else ev
                sums[1, b, j] += ev
                sums[2, b, j] += speed_term
                sums[3, b, j] += headway_term
                sums[4, b, j] += action_term
            taken[b] += 1
            steps_left[b] -= 1
        # the state the caller reads next: gaps, and the PC state of the advised vehicles
        # (advisor_observation's arithmetic)
        for i in range(N):
            hold.gaps[b, i] = g[i]
        for j in range(k):
            e = ep.ego_idx[b, j]
            lv = s.lead_v[e] if s is not None else v[b, e + 1 if e + 1 < N else 0]
            hold.pc[b, j, 0] = _clip(v[b, e] * p.inv_v_max, 0.0, 1.0)
            hold.pc[b, j, 1] = _clip(lv * p.inv_v_max, 0.0, 1.0)
            hold.pc[b, j, 2] = _clip(g[e] * p.inv_h_max, 0.0, 1.0)
    return blocked


def _record_state(rec, b, row, x, v):
    # RingCore._record: ring b's positions and speeds, as float32, in row ``row``
    for i in range(x.shape[1]):
        rec.positions[row, b, i] = x[b, i]
        rec.speeds[row, b, i] = v[b, i]


_COMPILED = None
#: Every function the kernel calls, callees before callers. They all live in this module:
#: numba's cache of ``_hold_kernel`` holds their compiled code too and is invalidated by
#: a change of this file only (``tests/test_conformance.py`` checks that nothing the
#: kernel calls is defined elsewhere).
_CALLEES = ("_npmod", "_ring_mod", "_idm_accel_to", "_idm_accel", "_gains_finite", "_after", "_lane_leaders",
            "_scan_lane", "_nearest", "_lane_gaps", "_leaders", "_undo_overlaps", "_mobil",
            "_take_the_ramp", "_set_lanes", "_change_lanes", "_wrap_position", "_clip",
            "_idm_next", "_advised_next", "_advised_next_idm", "_driver_command",
            "_record_state")
#: Compiled with IEEE division (see :func:`_kernel`).
_IEEE = ("_idm_accel_to", "_idm_accel", "_idm_next", "_advised_next_idm")


def _kernel():
    """The compiled kernel (numba imported, and the kernel compiled or loaded from its
    cache, on first use: importing carp_bench never imports numba)."""
    global _COMPILED
    if _COMPILED is None:
        import numba

        jit = numba.njit(cache=True, nogil=True)
        # the callees are called from compiled code only: no Python or C entry point of
        # their own (building those took about 0.6 s of the first compile on one lane)
        inner = dict(cache=True, nogil=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
        # IEEE division (no zero check, which numba's default adds and which keeps a loop
        # from vectorizing): the IDM's divisors, v0, 2 sqrt(ab) and the gap (at least
        # 1 mm), are never 0, so it changes no number
        ieee = numba.njit(error_model="numpy", **inner)
        callee = numba.njit(**inner)
        g = globals()
        for name in _CALLEES:  # the callees first: numba binds a global when it compiles
            g[name] = (ieee if name in _IEEE else callee)(g[name])
        _COMPILED = jit(_hold_kernel)
    return _COMPILED


class FusedState:
    """Everything one RingCore hands the kernel, gathered once (the arrays are the
    owners' own, through their public ``kernel_arrays``), and the generators that refill
    noise blocks. ``refill_noise(b)`` and ``refill_driver(i)`` draw ring ``b``'s and
    driver ``i``'s next block in place."""

    def __init__(self, world, episode: EpisodeArrays, noise_block, noise_t, drivers,
                 accumulator, record: RecordArrays, params: tuple, refill_noise,
                 refill_driver) -> None:
        B, k = episode.ego_idx.shape
        N = world.x.shape[1]
        self.world, self.drivers, self.sums = world, drivers, accumulator
        self.episode, self.record = episode, record
        self.noise = NoiseArrays(noise_block, noise_t, np.zeros(B, dtype=bool),
                                 np.zeros(B, dtype=bool), np.zeros(B * k, dtype=bool),
                                 np.zeros(B * k, dtype=bool))
        self.params, self.idm = params
        self.refill_noise, self.refill_driver = refill_noise, refill_driver
        self.batch_size, self.num_advised, self.num_vehicles = B, k, N
        self.term_sums = np.zeros((5, B, k))
        self.taken = np.zeros(B, dtype=np.int64)
        self.no_commands = np.zeros((B, k))

    def with_advice_before(self, advice_before: np.ndarray) -> EpisodeArrays:
        return self.episode._replace(advice_before=advice_before)


def run_fused_hold(state: FusedState, advice_before: np.ndarray, steps: np.ndarray,
                   threads: int = 1, warmup: bool = False,
                   commands: np.ndarray | None = None) -> tuple:
    """Run ``steps[b]`` steps of every ring in compiled code; the advice of the hold is
    already set (``advice_before``: what was in force before it, which the drivers see at
    the hold's first step). Returns ``(terms, gaps, pc)``: the mean of each reward term
    over the hold ``(B, k)`` (None with ``warmup``: every vehicle on IDM, nothing
    scored), and the gaps ``(B, N)`` and PC states ``(B, k, 3)`` of the state reached.
    With ``commands`` ``(B, k)`` [m/s] the advised vehicles follow them instead of the
    simulated drivers (one step, for :meth:`RingCore.step`).

    With ``threads`` > 1 and enough work (:data:`MIN_THREADED_WORK`), the rings are
    split into contiguous ranges of about equal steps, each run (kernel and its rings'
    noise draws) in its own thread (:func:`ring_ranges`); every ring's numbers are the
    same as in one thread, since a ring touches only its own arrays and generators."""
    kernel = _kernel()
    st = state
    sums, taken = st.term_sums, st.taken
    sums[...] = 0.0
    taken[...] = 0
    B, k = st.batch_size, st.num_advised
    hold = HoldArrays(steps.astype(np.int64), taken, sums, np.empty((B, st.num_vehicles)),
                      np.empty((B, k, 3)), st.no_commands if commands is None else commands)
    ep, ctl = st.with_advice_before(advice_before), st.noise
    args = (st.world, ep, ctl, st.drivers, st.sums, hold, st.record, st.params, st.idm,
            warmup, commands is not None)
    lanes = st.params.num_lanes > 1

    def run(b0: int, b1: int) -> None:
        # rings [b0, b1): the kernel until every ring is through, drawing each blocked
        # ring's next blocks with its own generators, in the numpy path's order
        scratch = lane_scratch(st.num_vehicles) if lanes else None
        while kernel(b0, b1, *args, scratch):
            for b in np.flatnonzero(ctl.need[b0:b1]) + b0:
                st.refill_noise(b)
                ctl.fresh[b] = True
            ctl.need[b0:b1] = False
            for i in np.flatnonzero(ctl.drv_need[b0 * k:b1 * k]) + b0 * k:
                st.refill_driver(i)
                ctl.drv_fresh[i] = True
            ctl.drv_need[b0 * k:b1 * k] = False

    ranges = ring_ranges(hold.steps_left, threads, st.num_vehicles)
    if len(ranges) == 1:
        run(0, B)
    else:
        pool = _pool(len(ranges) - 1)
        futures = [pool.submit(run, b0, b1) for b0, b1 in ranges[1:]]
        try:
            run(*ranges[0])
        finally:
            for f in futures:
                f.result()
    hold.gaps.flags.writeable = hold.pc.flags.writeable = False
    if warmup:
        return None, hold.gaps, hold.pc
    divisor = np.maximum(taken, 1)[:, None]
    return {name: sums[i] / divisor for i, name in enumerate(TERMS)}, hold.gaps, hold.pc


# --------------------------------------------------------------------------- threads
#: Work (vehicle-steps: ring-steps times the road's vehicles) a thread must get before a
#: hold is split over threads: below it, handing a range to another thread costs more
#: than it saves (benchmarks/bench_threads.py on 2 cores, quiet, carp/Ring-v0's 40
#: vehicles: 50-step holds on two threads 1.01x one at 300 ring-steps a thread, 1.17x at
#: 400, 1.35x at 500, 1.67x at 1,600; 0.47x at 50). Counted in vehicle-steps, not
#: ring-steps, so that the 8 rings of 180 vehicles of a penetration task's training split
#: too (``benchmarks/bench_threads.py --scenario carp/Highway-v1 --advised 9``: 1.66x
#: one thread at 4 rings, 1.74x at 8).
MIN_THREADED_WORK = 400 * 40
#: The environment variable that sets the default thread count of the compiled hold.
THREADS_ENV = "CARP_BENCH_THREADS"


def default_threads() -> int:
    """Threads of the compiled hold when a core is not told: ``$CARP_BENCH_THREADS`` if
    set (an int >= 1), else ``min(2, os.cpu_count())``."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if not value:
        return max(1, min(2, os.cpu_count() or 1))
    return positive_int(int(value) if value.isdigit() else value, THREADS_ENV)


def ring_ranges(steps: np.ndarray, threads: int, vehicles: int) -> list[tuple[int, int]]:
    """Contiguous ring ranges ``[(b0, b1), ...]`` covering ``0..B``, one per thread, of
    about equal total ``steps``; one range (no threads) when ``threads`` is 1 or there
    is less than :data:`MIN_THREADED_WORK` of work (``steps`` times the rings'
    ``vehicles``: a ring of many vehicles is more work a step) per thread."""
    B = len(steps)
    if threads <= 1 or B <= 1:  # (the usual one ring: no sums to take)
        return [(0, B)]
    total = int(steps.sum())
    n = min(threads, int(np.count_nonzero(steps)), total * vehicles // MIN_THREADED_WORK)
    if n <= 1:
        return [(0, B)]
    cum = np.cumsum(steps)
    # the ring after which each range ends: where the running total passes i/n of it
    cuts = np.searchsorted(cum, total * np.arange(1, n) / n, side="left") + 1
    bounds = [0]
    for c in cuts:
        c = int(min(max(c, bounds[-1] + 1), B - (n - len(bounds))))
        bounds.append(c)
    bounds.append(B)
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


#: name -> (pid, workers, executor): the process's thread pools (see :func:`thread_pool`)
_POOLS: dict[str, tuple[int, int, ThreadPoolExecutor]] = {}


def thread_pool(name: str, workers: int) -> ThreadPoolExecutor:
    """The process's pool ``name`` of at least ``workers`` threads: made on first use,
    made larger if more are asked for, and made anew in a forked child (whose copy of
    the parent's pool has no threads, and would wait forever)."""
    pid = os.getpid()
    owner = _POOLS.get(name)
    if owner is None or owner[0] != pid or owner[1] < workers:
        _POOLS[name] = (pid, workers, ThreadPoolExecutor(
            max_workers=workers, thread_name_prefix=f"carp-{name}"))
        if owner is not None and owner[0] == pid:
            owner[2].shutdown(wait=False)
    return _POOLS[name][2]


def _pool(workers: int) -> ThreadPoolExecutor:
    """The hold's worker threads (:func:`thread_pool` ``"hold"``)."""
    return thread_pool("hold", workers)


# --------------------------------------------------------------------------- noise ahead
class NoiseAhead:
    """One ring's humans' noise drawn a block ahead, in a background thread, while the
    kernel runs on the block before it. A hold of one ring runs in one thread, so without
    this the kernel waits for each block's draws (on ``carp/Highway-v0`` about a quarter
    of an episode) and the second core idles; RingCore uses it for a batch of one compiled
    ring when it may use two threads (``threads``).

    :meth:`next_block` fills the ring's block with its generator's next normals, the
    block drawn ahead when there is one, then starts drawing the block after it: the
    generator draws its blocks in the same order as when each is drawn on demand, and is
    used for nothing else meanwhile, so the numbers are the same. A block drawn ahead for
    a generator is used only with that generator (an episode's; a reset brings another),
    and is waited for before a fork and a pickle (of this object, and of its RingCore,
    which reads the generator's state), so a child or a copy holds a whole one.
    """

    def __init__(self, shape: tuple[int, ...]) -> None:
        self._block = np.empty(shape)
        self._rng = None  # the generator the block ahead is (being) drawn from
        self._future = None
        _AHEAD.add(self)  # (waited for before a fork)

    def next_block(self, rng: np.random.Generator, out: np.ndarray) -> None:
        """Fill ``out`` with ``rng``'s next block of standard normals and start the next."""
        self.wait()
        if self._rng is rng:
            out[...] = self._block
        else:
            rng.standard_normal(out=out)
        self._rng = rng
        self._future = thread_pool("noise", 1).submit(rng.standard_normal, out=self._block)

    def wait(self) -> None:
        """Until the block ahead, if one is being drawn, is there."""
        if self._future is not None:
            self._future.result()
            self._future = None

    def drop(self) -> None:
        """Forget the block ahead (its episode is over)."""
        self.wait()
        self._rng = None

    def __getstate__(self) -> dict:
        self.wait()
        return {**self.__dict__, "_future": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        _AHEAD.add(self)  # a copy's own draws ahead are waited for before a fork too


#: The live NoiseAhead objects (each may have a draw in flight), waited for before a fork.
_AHEAD: "weakref.WeakSet[NoiseAhead]" = weakref.WeakSet()


def _wait_for_draws_ahead() -> None:
    while True:
        try:
            aheads = list(_AHEAD)
            break
        except RuntimeError:  # another thread made a core while the set was read: again
            continue
    for ahead in aheads:
        ahead.wait()


if hasattr(os, "register_at_fork"):  # (POSIX; elsewhere a child starts anew)
    os.register_at_fork(before=_wait_for_draws_ahead)

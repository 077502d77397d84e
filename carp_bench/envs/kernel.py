"""The fused hold: one compiled call runs every step of a hold for a batch of rings.

:meth:`RingCore.run_hold <carp_bench.envs.core.RingCore.run_hold>` takes this path when
its world declares ``fused_hold = True`` (the ``numba`` backend,
:class:`carp_bench.world.numba_world.NumbaRingWorld`) and nothing per step is recorded;
so does :meth:`RingCore.step <carp_bench.envs.core.RingCore.step>` for a step of every
ring, with the drivers' commands given (``commands``: the PettingZoo view's driver
agents) instead of the simulated drivers'.
Within one call, for each ring and each step of the hold, it does what the numpy path does
with a dozen array calls: the simulated drivers' commands (from the float32 observation
the PettingZoo view would hand out, with their advice memory and noise), IDM + noise for
the humans, the safety rule for the advised vehicles, the semi-implicit Euler update, the
gaps, the collision check, the accumulator's running sums and the reward terms.

Every elementwise operation is the numpy path's, in the same order, so the trajectories
(positions, speeds) are the same numbers; only the sums over vehicles (the metrics'
running sums, the reward's mean speed) add in plain order instead of numpy's pairwise
order, so metrics may differ in the last bits (``tests/test_kernel.py`` checks speeds
to 1e-9 m/s and metrics to 1e-9 relative over a whole episode). Hence it is a backend
one opts into (``backend="numba"``); numpy stays the default and the reference.

Random numbers are still drawn in Python, by the same generators in the same order: the
kernel stops a ring when its next step needs a fresh block of noise (every 256 steps, or
``RingCore(noise_steps=...)``), the caller draws it, and the kernel goes on
(:func:`run_fused_hold`).

Rings are independent (each has its own arrays' rows and its own generators), so a hold
with enough work is split into contiguous ranges of rings, each run (kernel and draws) in
its own thread: the kernel is compiled ``nogil`` and numpy's generators release the GIL
while they fill an array, so the threads use as many cores, with the same numbers as one
thread (:func:`ring_ranges`, :func:`default_threads`, ``$CARP_BENCH_THREADS``).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from carp_bench.behaviour.safety import HARD_MIN_GAP_M
from carp_bench.validation import positive_int

__all__ = ["available", "run_fused_hold", "default_threads", "ring_ranges", "THREADS_ENV"]


#: The reward terms in the kernel's ``sums``, in RingCore.HOLD_TERMS' order.
TERMS = ("reward", "ego_speed", "speed_term", "headway_term", "action_term")
#: Steps per noise block by default; the same as the numpy path's (core and driver). The
#: kernel reads the width from the blocks' arrays (``RingCore(noise_steps=...)``).
NOISE_BLOCK = 256


def available() -> bool:
    """Whether numba is installed, so the fused hold can run."""
    import importlib.util
    return importlib.util.find_spec("numba") is not None


def _npmod(a, b):
    # numpy's float remainder (npy_divmod): the result takes the divisor's sign.
    m = np.fmod(a, b)
    if m != 0.0:
        if (b < 0.0) != (m < 0.0):
            m += b
    else:
        m = math.copysign(0.0, b)
    return m


def _wrap_position(y, L):
    # _npmod(y, L) for a position moved forward by less than a lap (0 <= y < 2L): there
    # fmod is y or y - L, both exact (Sterbenz), so no library call is needed
    if 0.0 <= y < L:
        return y
    if L <= y < 2.0 * L:
        return y - L
    return _npmod(y, L)


def _wrap_gap(d, L):
    # _npmod(d, L) for the difference of two positions in [0, L): fmod(d, L) is d, and
    # numpy adds L to a negative remainder
    if 0.0 < d < L:
        return d
    if -L < d < 0.0:
        return d + L
    return _npmod(d, L)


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
    # carp_bench.behaviour.idm.idm_next_speed, term by term in numpy's order.
    # p: v0, T, a, s0, exponent, two_sqrt_ab, dt, min_gap (a tuple); quartic: exponent 4,
    # passed as a constant where the call is in a loop, so that the loop has no branch to
    # a power (then it vectorizes)
    dv = v - lead
    extra = v * p[1] + (v * dv) / p[5]
    if extra < 0.0:
        extra = 0.0
    desired = p[3] + extra
    if gap < p[7]:
        gap = p[7]
    ratio = v / p[0]
    if quartic:  # the usual exponent, 4: two multiplications, as the numpy path
        r2 = ratio * ratio
        free = r2 * r2
    else:
        free = ratio ** p[4]
    inter = desired / gap
    accel = p[2] * (1.0 - free - inter * inter) + noise
    nv = v + accel * p[6]
    return nv if nv > 0.0 or nv != nv else 0.0


def _hold_kernel(b0, b1, x, v, ego_idx, steps_left, taken, advice_before, advice, prev_advice,
                 t, done, collided, horizon, noise, noise_t, noise_fresh, need_noise,
                 hist, drv_t, lag, offset, nstd, block, drv_fresh, need_drv,
                 ego_log, sum_v, sum_v2, sum_spread, sums, idm, q, warmup, gaps_out, pc_out,
                 commands, external):
    # rings b0 <= b < b1 only (each ring's arrays are its own: two calls on disjoint
    # ranges may run at once, in two threads);
    # warmup: every vehicle on IDM, nothing scored, ``done`` and ``t`` untouched;
    # external: the advised vehicles follow ``commands`` (B, k) [m/s], given by the caller
    # (RingCore.step: the PettingZoo view's driver agents), and the simulated drivers rest.
    # q: L, veh_len, dt, accel_std, v_max, inv_vmax, inv_hmax, h_max, ego_decel_dt,
    #    ego_accel_dt, neg_btau, btau2, two_b, margin, hard_gap, w_speed, neg_wh_over_n,
    #    w_action, reward_rp
    N = x.shape[1]
    k = ego_idx.shape[1]
    width = hist.shape[1]
    W, WD = noise.shape[1], block.shape[1]  # steps of noise drawn at once (rings, drivers)
    L, vlen, dt, astd = q[0], q[1], q[2], q[3]
    v_max, inv_vmax, inv_hmax, h_max = q[4], q[5], q[6], q[7]
    # the IDM parameters as a tuple of scalars, not array reads: in the humans' loop the
    # compiler then knows the stores to nv cannot change them (and vectorizes the loop)
    pidm = (idm[0], idm[1], idm[2], idm[3], idm[4], idm[5], idm[6], idm[7])
    quartic = idm[4] == 4.0
    blocked = False
    g = np.empty(N)
    nv = np.empty(N)
    cmd = np.empty(k)
    simulated = 0 if warmup or external else k  # the simulated drivers that act
    for b in range(b0, b1):
        for i in range(N):
            d = _wrap_gap(x[b, i + 1 if i + 1 < N else 0] - x[b, i], L) - vlen
            g[i] = d
        while steps_left[b] > 0:
            if done[b] and not warmup:
                steps_left[b] = 0
                break
            # fresh noise needed before this step? (the caller draws it)
            stop = False
            if noise_t[b] % W == 0 and not noise_fresh[b]:
                need_noise[b] = True
                stop = True
            for j in range(simulated):
                di = b * k + j
                if drv_t[di] % WD == 0 and not drv_fresh[di]:
                    need_drv[di] = True
                    stop = True
            if stop:
                blocked = True
                break
            if noise_t[b] % W == 0:
                noise_fresh[b] = False
            # 1. the drivers' commands, from what they saw before this step
            if external:
                for j in range(k):
                    cmd[j] = commands[b, j]
            for j in range(simulated):
                di = b * k + j
                e = ego_idx[b, j]
                le = e + 1 if e + 1 < N else 0
                a_seen = advice_before[b, j] if taken[b] == 0 else advice[b, j]
                o0 = np.float64(np.float32(_clip(v[b, e] * inv_vmax, 0.0, 1.0)))
                o1 = np.float64(np.float32(_clip(v[b, le] * inv_vmax, 0.0, 1.0)))
                o2 = np.float64(np.float32(_clip(g[e] * inv_hmax, 0.0, 1.0)))
                if a_seen == a_seen:
                    o3 = np.float64(np.float32(_clip(a_seen / v_max, 0.0, 1.0)))
                    seen = o3 * v_max
                else:
                    seen = np.nan
                tt = drv_t[di]
                if tt % WD == 0:
                    drv_fresh[di] = False
                hist[di, tt % width] = seen
                delayed = hist[di, (tt - lag[di]) % width] if tt >= lag[di] else np.nan
                z0 = block[di, tt % WD, 0]
                z1 = block[di, tt % WD, 1]
                drv_t[di] = tt + 1
                if delayed != delayed:
                    c = _idm_next(o0 * v_max, o1 * v_max, o2 * h_max, pidm, astd * z1,
                                  quartic)
                else:
                    c = delayed + offset[di] + nstd[di] * z0
                cmd[j] = _clip(c, 0.0, v_max)
            # 2. humans: IDM + noise (every vehicle draws, as in the numpy path)
            nj = noise_t[b] % W
            # (the leader is the next vehicle, but for the last; one loop per exponent case)
            if quartic:
                for i in range(N - 1):
                    nv[i] = _idm_next(v[b, i], v[b, i + 1], g[i], pidm,
                                      astd * noise[b, nj, i], True)
            else:
                for i in range(N - 1):
                    nv[i] = _idm_next(v[b, i], v[b, i + 1], g[i], pidm,
                                      astd * noise[b, nj, i], False)
            nv[N - 1] = _idm_next(v[b, N - 1], v[b, 0], g[N - 1], pidm,
                                  astd * noise[b, nj, N - 1], quartic)
            noise_t[b] += 1
            # 3. advised vehicles: the safety rule's speed toward the command
            for j in range(0 if warmup else k):
                e = ego_idx[b, j]
                ve = v[b, e]
                lv = v[b, e + 1] if e + 1 < N else v[b, 0]
                ge = g[e]
                lo = ve - q[8]
                if lo < 0.0:
                    lo = 0.0
                hi = ve + q[9]
                tracked = _clip(cmd[j], lo, hi)
                room = ge - q[13]
                if room < 0.0:
                    room = 0.0
                krauss = q[10] + math.sqrt(q[11] + lv * lv + q[12] * room)
                hard = (ge - q[14]) / dt
                safe = krauss if krauss < hard else hard
                if safe < 0.0:
                    safe = 0.0
                nv[e] = tracked if tracked < safe else safe
            # 4. the update, the new gaps, the sums, in one pass: vehicle i's move gives
            # the gap of vehicle i - 1, so the three running sums (each in plain order, as
            # before) advance side by side instead of in two passes one after the other
            vi = nv[0]
            v[b, 0] = vi
            x_prev = _wrap_position(x[b, 0] + vi * dt, L)
            x[b, 0] = x_prev
            s1 = 0.0 + vi  # as the sums began at 0 (the same bits, -0.0 included)
            s2 = 0.0 + vi * vi
            gsum = 0.0
            hit = False
            for i in range(1, N):
                vi = nv[i]
                v[b, i] = vi
                xi = _wrap_position(x[b, i] + vi * dt, L)
                x[b, i] = xi
                s1 += vi
                s2 += vi * vi
                d = _wrap_gap(xi - x_prev, L) - vlen
                g[i - 1] = d
                gsum += d
                if d <= 0.0:
                    hit = True
                x_prev = xi
            d = _wrap_gap(x[b, 0] - x_prev, L) - vlen
            g[N - 1] = d
            gsum += d
            if d <= 0.0:
                hit = True
            if warmup:
                if hit:
                    collided[b] = True
                taken[b] += 1
                steps_left[b] -= 1
                continue
            t0 = t[b]
            t[b] = t0 + 1
            mean_v = s1 / N
            sum_v[b] += s1
            sum_v2[b] += s2
            spread = s2 / N - mean_v * mean_v
            sum_spread[b] += math.sqrt(spread if spread > 0.0 else 0.0)
            if hit:
                collided[b] = True
            if collided[b] or t[b] >= horizon:
                done[b] = True
            speed_term = q[15] * mean_v
            headway_term = q[16] * gsum
            for j in range(k):
                ev = v[b, ego_idx[b, j]]
                ego_log[t0, b, j] = ev
                change = abs(advice[b, j] - prev_advice[b, j])
                if change != change:
                    change = 0.0
                action_term = -q[17] * change
                rp = speed_term + headway_term + action_term
                sums[0, b, j] += rp if q[18] > 0.5 else ev
                sums[1, b, j] += ev
                sums[2, b, j] += speed_term
                sums[3, b, j] += headway_term
                sums[4, b, j] += action_term
            taken[b] += 1
            steps_left[b] -= 1
        # the state the caller reads next: gaps, and the PC state of the advised vehicles
        # (advisor_observation's arithmetic)
        for i in range(N):
            gaps_out[b, i] = g[i]
        for j in range(k):
            e = ego_idx[b, j]
            le = e + 1 if e + 1 < N else 0
            pc_out[b, j, 0] = _clip(v[b, e] * inv_vmax, 0.0, 1.0)
            pc_out[b, j, 1] = _clip(v[b, le] * inv_vmax, 0.0, 1.0)
            pc_out[b, j, 2] = _clip(g[e] * inv_hmax, 0.0, 1.0)
    return blocked


_COMPILED = None


def _kernel():
    """The compiled kernel (numba imported, and the kernel compiled or loaded from its
    cache, on first use: importing carp_bench never imports numba)."""
    global _COMPILED, _npmod, _wrap_position, _wrap_gap, _clip, _idm_next
    if _COMPILED is None:
        try:  # numba is optional: pip install numba (or carp-bench[fast])
            import numba
        except ImportError as exc:
            raise RuntimeError("the fused hold needs numba: pip install numba") from exc
        jit = numba.njit(cache=True, nogil=True)
        _npmod, _clip = jit(_npmod), jit(_clip)
        # IEEE division (no zero check, which numba's default adds and which keeps a loop
        # from vectorizing): its divisors, v0, 2 sqrt(ab) and the gap (at least 1 mm),
        # are never 0, so it changes no number
        _idm_next = numba.njit(cache=True, nogil=True, error_model="numpy")(_idm_next)
        _wrap_position, _wrap_gap = jit(_wrap_position), jit(_wrap_gap)
        _COMPILED = jit(_hold_kernel)
    return _COMPILED


def _params(core) -> tuple[np.ndarray, np.ndarray]:
    sc, w = core.scenario, core.weights
    p = sc.idm
    idm = np.array([p.desired_speed_mps, p.time_headway_s, p.max_accel_mps2, p.min_gap_m,
                    float(p.exponent),
                    2.0 * np.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2),
                    sc.step_s, 1e-3], dtype=np.float64)
    b, tau = sc.ego_max_decel_mps2, sc.ego_safety_tau_s
    q = np.array([sc.ring_length_m, sc.vehicle_length_m, sc.step_s, sc.accel_noise_std_mps2,
                  sc.v_max_mps, 1.0 / sc.v_max_mps, 1.0 / sc.h_max_m, sc.h_max_m,
                  sc.ego_max_decel_mps2 * sc.step_s, sc.ego_max_accel_mps2 * sc.step_s,
                  -b * tau, (b * tau) ** 2, 2.0 * b, sc.ego_safety_margin_m, HARD_MIN_GAP_M,
                  w.speed, -w.headway / sc.num_vehicles, w.action,
                  1.0 if core.reward == "rp" else 0.0], dtype=np.float64)
    return idm, q


def run_fused_hold(core, advice_before: np.ndarray, steps: np.ndarray,
                   warmup: bool = False, commands: np.ndarray | None = None) -> dict | None:
    """Run ``steps[b]`` steps of ``core``'s rings in compiled code; the advice of the hold
    is already set (``advice_before``: what was in force before it, which the drivers see
    at the hold's first step). Returns the mean of each reward term over the hold
    ``(B, k)``, as :meth:`RingCore.run_hold` does. With ``warmup`` the steps are warm-up
    steps (every vehicle on IDM, nothing scored) and it returns None. With ``commands``
    ``(B, k)`` [m/s] the advised vehicles follow them instead of the simulated drivers
    (one step, for :meth:`RingCore.step`).

    With ``core.threads`` > 1 and enough work (:data:`MIN_THREADED_STEPS`), the rings are
    split into contiguous ranges of about equal steps, each run (kernel and its rings'
    noise draws) in its own thread (:func:`ring_ranges`); every ring's numbers are the
    same as in one thread, since a ring touches only its own arrays and generators."""
    kernel = _kernel()
    cache = getattr(core, "_fused_cache", None)
    if cache is None:
        B, k = core.batch_size, core.num_advised
        cache = core._fused_cache = {
            "params": _params(core),
            "noise_fresh": np.zeros(B, dtype=bool),
            "need_noise": np.zeros(B, dtype=bool),
            "drv_fresh": np.zeros(B * k, dtype=bool),
            "need_drv": np.zeros(B * k, dtype=bool),
            "sums": np.zeros((5, B, k)),
            "taken": np.zeros(B, dtype=np.int64),
            "no_commands": np.zeros((B, k)),
        }
    idm, q = cache["params"]
    sums, taken = cache["sums"], cache["taken"]
    sums[...] = 0.0
    taken[...] = 0
    steps_left = steps.astype(np.int64)
    w, drv, acc = core.world, core.drivers, core.accumulator
    noise_fresh, need_noise = cache["noise_fresh"], cache["need_noise"]
    drv_fresh, need_drv = cache["drv_fresh"], cache["need_drv"]
    N, k = core.scenario.num_vehicles, core.num_advised
    gaps = np.empty((core.batch_size, N))
    pc = np.empty((core.batch_size, k, 3))
    args = (w._x, w._v, core.ego_idx, steps_left, taken, advice_before,
            core.advice, core.prev_advice, core.t, core.done, core.collided,
            core.scenario.horizon_steps, core._noise, core._noise_t, noise_fresh,
            need_noise, drv._history, drv._t, drv.lag_steps, drv.offset_mps,
            drv.noise_std_mps, drv._block, drv_fresh, need_drv,
            acc.ego_speed_log, acc._sum_v, acc._sum_v2, acc._sum_spread, sums,
            idm, q, warmup, gaps, pc,
            cache["no_commands"] if commands is None else commands, commands is not None)

    def run(b0: int, b1: int) -> None:
        # rings [b0, b1): the kernel until every ring is through, drawing each blocked
        # ring's next blocks with its own generators, in the numpy path's order
        while kernel(b0, b1, *args):
            for b in np.flatnonzero(need_noise[b0:b1]) + b0:
                core._rngs[b].standard_normal(out=core._noise[b])
                noise_fresh[b] = True
            need_noise[b0:b1] = False
            for i in np.flatnonzero(need_drv[b0 * k:b1 * k]) + b0 * k:
                drv._rngs[i].standard_normal(out=drv._block[i])
                drv_fresh[i] = True
            need_drv[b0 * k:b1 * k] = False

    ranges = ring_ranges(steps_left, getattr(core, "threads", 1))
    if len(ranges) == 1:
        run(0, core.batch_size)
    else:
        pool = _pool(len(ranges) - 1)
        futures = [pool.submit(run, b0, b1) for b0, b1 in ranges[1:]]
        try:
            run(*ranges[0])
        finally:
            for f in futures:
                f.result()
    w._state_changed()
    # what the kernel computed of the new state: the views read it next, for free
    gaps.flags.writeable = pc.flags.writeable = False
    w._derived = {"gaps": gaps, "advisor_obs": pc}
    if warmup:
        return None
    divisor = np.maximum(taken, 1)[:, None]
    return {name: sums[i] / divisor for i, name in enumerate(TERMS)}


# --------------------------------------------------------------------------- threads
#: Ring-steps a thread must get before a hold is split over threads: below it, handing
#: a range to another thread costs more than it saves (benchmarks/bench_threads.py on
#: 2 cores, quiet: 50-step holds on two threads 1.01x one at 300 ring-steps a thread,
#: 1.17x at 400, 1.35x at 500, 1.67x at 1,600; 0.47x at 50).
MIN_THREADED_STEPS = 400
#: The environment variable that sets the default thread count of the compiled hold.
THREADS_ENV = "CARP_BENCH_THREADS"


def default_threads() -> int:
    """Threads of the compiled hold when a core is not told: ``$CARP_BENCH_THREADS`` if
    set (an int >= 1), else ``min(2, os.cpu_count())``."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if not value:
        return max(1, min(2, os.cpu_count() or 1))
    return positive_int(int(value) if value.isdigit() else value, THREADS_ENV)


def ring_ranges(steps: np.ndarray, threads: int) -> list[tuple[int, int]]:
    """Contiguous ring ranges ``[(b0, b1), ...]`` covering ``0..B``, one per thread, of
    about equal total ``steps``; one range (no threads) when ``threads`` is 1 or there
    is less than :data:`MIN_THREADED_STEPS` of work per thread."""
    B = len(steps)
    if threads <= 1 or B <= 1:  # (the usual one ring: no sums to take)
        return [(0, B)]
    total = int(steps.sum())
    n = min(threads, int(np.count_nonzero(steps)), total // MIN_THREADED_STEPS)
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

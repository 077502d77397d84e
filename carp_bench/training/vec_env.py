"""An SB3 ``VecEnv`` over the batched ring engine: B rings, one numpy call per step.

:class:`RingVecEnv` drives :class:`~carp_bench.envs.core.RingCore` directly (not B Python
copies of an env). One ``step`` is one hold for every ring. All rings share the fixed
horizon, so they end together; SB3's auto-reset semantics hold: a finished ring is reset
within the same ``step``, the returned observation is the new episode's first, and
``infos[i]["terminal_observation"]`` the last one of the finished episode (with
``TimeLimit.truncated=True``, since the horizon is a time limit: SB3 then bootstraps from
the terminal observation's value). ``infos[i]["episode"]`` carries ``{"r", "l", "t"}``
like SB3's Monitor, and ``infos[i]["metrics"]`` the finished episode's CF / mu / sigma.

On a compiled backend (``numba``) the next episodes are made ahead (``prefetch``): when
every ring has just started an episode, a second core of rings starts the following ones
(their seeds, the 900-step warm-up and the whole episode's noise) in a background
thread, which runs while SB3 updates the policy on one core; at the next boundary the two
cores swap. The episodes are the same to the bit (each depends only on its seed, and
the seeds are drawn when they would be without it).

Two action heads:

* ``pcp``: ``Discrete(levels)``, action ``i`` advises ``i * A_max / (levels - 1)`` m/s;
  observation the PC state ``Box(0, 1, (3,))``.
* residual (``rp``, ``ta-rp``, ``perp``): ``Discrete(2 n + 1)`` offsets (or one number
  rounded to them, ``action_head="offset"``) over a frozen base
  PCP (:class:`~carp_bench.baselines.ResidualObserver` builds the observation, exactly as
  at evaluation time).
"""

from __future__ import annotations

import os
import time

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from carp_bench.baselines import ResidualObserver, offset_indices, residual_advice
from carp_bench.behaviour.driver import TraitDistribution
from carp_bench.development import training_seeder
from carp_bench.envs.core import RingCore
from carp_bench.envs.kernel import thread_pool
from carp_bench.scenarios import DEFAULT_SCENARIO, get_scenario
from carp_bench.validation import check_bool, positive_int
from carp_bench.world import DEFAULT_BACKEND, backend_class

__all__ = ["RingVecEnv", "IDEAL_DRIVER"]

#: The most memory the noise of one batch's whole episodes may take for ``prefetch`` to be
#: on by default (each ring draws ``(warmup + horizon) x N`` normals at its reset; the
#: training core and its standby each hold one batch: 0.7 GiB for 64 rings of
#: carp/Highway-v0, whose rollouts then draw no noise and whose warm-ups run while SB3
#: updates, 82 % -> 69 % of an RP run's wall time in bench_peers).
PREFETCH_MAX_BYTES = 1 * 2**30

#: A driver that follows the advice at once, exactly: reaction 0 s, no offset, no noise.
IDEAL_DRIVER = TraitDistribution(reaction_times_s=(0.0,), offsets_mps=(0.0,),
                                 instruction_noise_std_mps=(0.0,))


class RingVecEnv(VecEnv):
    """The advisors of ``num_envs`` rings of one scenario for SB3 (see the module docstring).

    Every advised vehicle of every ring is one entry of the VecEnv: with ``k`` advised
    vehicles a ring (``num_advised``, default the scenario's: 1 on the rings, several on
    the penetration tasks) the VecEnv has ``num_envs x k`` entries, entry ``b k + j`` the
    ``j``-th advised vehicle of ring ``b``; they share the policy (a shared advisor) and
    their ring's episode (its rings end together, as every ring does).

    Arguments: ``scenario``, ``hold_steps``, ``reward`` ("pc" | "rp" | "system"), ``observer`` (a
    :class:`ResidualObserver` for residual policies; ``None`` = the PCP head),
    ``advice_levels`` (PCP head), ``n_actions`` / ``eps_mps`` (residual head),
    ``action_head`` (residuals: ``"logits"``, ``Discrete(2 n + 1)``; or ``"offset"``,
    ``Box(-n, n, (1,))``, the residual in units of ``eps_mps`` rounded to the nearest
    integer: the same action set),
    ``trait_distribution`` (``None`` = SPEC's sampled traits; :data:`IDEAL_DRIVER`),
    ``seed`` (the run seed: ring ``i`` draws its episodes from the development protocol's
    stream ``"training"``, :func:`~carp_bench.development.training_seeder` ``(scenario,
    seed, i)``, every seed in ``[2**32, 2**33)`` where no board seed lies),
    ``backend`` (the world: ``"numba"``, the default, runs each hold compiled;
    ``"numpy"``, the reference: the same trajectories, metrics to ~1e-15), ``prefetch``
    (make the next episodes in a background thread, see the module docstring; ``None``:
    on for a compiled backend on a machine of two cores or more whose batch's episode
    noise fits in :data:`PREFETCH_MAX_BYTES`).
    """

    render_mode = None

    def __init__(self, num_envs: int = 64, scenario=DEFAULT_SCENARIO, hold_steps: int = 50,
                 reward: str = "pc", observer: ResidualObserver | None = None,
                 advice_levels: int = 36, n_actions: int = 10, eps_mps: float = 1.0,
                 action_head: str = "logits",
                 trait_distribution: TraitDistribution | None = None, seed: int = 0,
                 backend: str = DEFAULT_BACKEND, prefetch: bool | None = None,
                 num_advised: int | None = None) -> None:
        self.scenario = sc = get_scenario(scenario)
        self.rings = rings = positive_int(num_envs, "num_envs")
        self.num_advised = k = (sc.num_advised if num_advised is None
                                else positive_int(num_advised, "num_advised"))
        episode_steps = sc.warmup_steps + sc.horizon_steps
        if prefetch is None:
            noise_bytes = rings * episode_steps * sc.num_vehicles * 8
            prefetch = (bool(getattr(backend_class(backend), "fused_hold", False))
                        and (os.cpu_count() or 1) > 1 and noise_bytes <= PREFETCH_MAX_BYTES)
        self.prefetch = check_bool(prefetch, "prefetch")  # (None: chosen above)
        args = dict(batch_size=rings, num_advised=k, hold_steps=hold_steps, reward=reward,
                    trait_distribution=trait_distribution, backend=backend)
        if self.prefetch:  # a whole episode's noise at its reset: the rollout draws none
            args["noise_steps"] = episode_steps
        self.core = RingCore(sc, **args)
        #: the core that makes the next episodes (prefetch), and its job: (the pid that
        #: started it, a Future of the episodes' seeds)
        self._standby = RingCore(sc, **args) if self.prefetch else None
        self._pending = None
        self.hold_steps = self.core.hold_steps
        self.observer = observer
        self.n_actions, self.eps_mps = n_actions, eps_mps
        if observer is None:
            self.speeds = np.linspace(0.0, self.scenario.max_advice_mps, advice_levels)
            obs_space = spaces.Box(0.0, 1.0, shape=(3,), dtype=np.float32)
            act_space = spaces.Discrete(advice_levels)
        else:
            obs_space = spaces.Box(-np.inf, np.inf, shape=(observer.obs_dim,), dtype=np.float32)
            if action_head not in ("logits", "offset"):
                raise ValueError(f"action_head={action_head!r} is invalid; allowed: "
                                 "['logits', 'offset']")
            act_space = (spaces.Discrete(2 * n_actions + 1) if action_head == "logits" else
                         spaces.Box(-n_actions, n_actions, shape=(1,), dtype=np.float32))
        self.action_head = action_head
        entries = rings * k
        super().__init__(entries, obs_space, act_space)
        self._seeders = [training_seeder(sc, int(seed), i) for i in range(rings)]
        self._actions = np.zeros(entries, dtype=np.int64)
        self._a_pc = np.zeros(entries)
        self._returns = np.zeros(entries)
        self._lengths = np.zeros(entries, dtype=np.int64)
        # normalised traits per entry, refreshed when its ring resets (not every step)
        self._trait_obs = np.zeros((entries, 2))
        self._t0 = time.time()

    # ------------------------------------------------------------------ helpers
    def _traits(self) -> np.ndarray:
        return self._trait_obs

    def _entries(self, ring_mask: np.ndarray) -> np.ndarray:
        """A bool mask of rings ``(num_envs,)`` as one of entries ``(num_envs x k,)``."""
        return np.repeat(ring_mask, self.num_advised)

    def _observe(self, rings: np.ndarray | None = None) -> np.ndarray:
        """Every entry's observation; ``rings``: a bool mask of the rings whose observers
        advance (default all)."""
        pc = self.core.advisor_obs().reshape(-1, 3).astype(np.float32)
        if self.observer is None:
            return pc
        entries = None if rings is None else self._entries(rings)
        obs, a_pc = self.observer.observe(pc, self._traits(), entries)
        if entries is None:
            self._a_pc = a_pc
        else:
            self._a_pc[entries] = a_pc[entries]
        return obs

    def _reset_rings(self, rings: np.ndarray, seeds=None) -> None:
        if seeds is None:
            seeds = [self._seeders[b]() for b in rings]
        seeds = [int(s) for s in seeds]
        every = len(rings) == self.rings
        if not (every and self._take_prefetched(seeds)):
            self.core.reset(rings, seeds)
        if every and self.prefetch:
            self._prefetch_next()
        traits, k = self.core.traits, self.num_advised
        for b in rings:
            for j in range(k):
                self._trait_obs[b * k + j] = np.clip(traits[b][j].normalised(), 0.0, 1.0)
        if self.observer is not None:
            mask = np.zeros(self.rings, dtype=bool)
            mask[rings] = True
            self.observer.reset(self.num_envs, self._entries(mask))

    def _wait_prefetched(self) -> list[int] | None:
        """The seeds of the episodes the standby core has made (None: none asked for),
        once it is done; the standby is idle afterwards."""
        pending, self._pending = self._pending, None
        if pending is None or pending[0] != os.getpid():
            return None  # none, or a forked child's copy of a job that runs in its parent
        return pending[1].result()

    def _take_prefetched(self, seeds: list[int]) -> bool:
        """Swap in the standby core if it has started exactly these episodes on every
        ring; otherwise (seeds drawn another way since: a partial reset, ``seed()``,
        ``restore_episodes``) leave it, to be made again."""
        if self._wait_prefetched() != seeds:
            return False
        threads = self.core.threads
        self.core, self._standby = self._standby, self.core
        self.core.threads = threads
        return True

    def _prefetch_next(self) -> None:
        """Start the episodes after these on the standby core, in the background: the
        seeds each ring's seeder will give next (drawn from copies; the seeders are
        untouched until those resets)."""
        seeds = [seeder.peek() for seeder in self._seeders]
        standby = self._standby

        def make() -> list[int]:
            standby.threads = 1  # beside the policy update, not against the rollout's two
            standby.reset(np.arange(self.rings), seeds)
            return seeds

        self._pending = (os.getpid(), thread_pool("prefetch", 1).submit(make))

    def advice_for(self, actions: np.ndarray) -> np.ndarray:
        """Advised speeds [m/s] of a batch of actions, given the last observation."""
        if self.observer is not None and self.action_head == "offset":
            a = offset_indices(np.asarray(actions, dtype=float).reshape(-1), self.n_actions)
        else:
            a = np.asarray(actions).reshape(-1).astype(np.int64)
        if self.observer is None:
            return self.speeds[a]
        return residual_advice(self._a_pc, a, self.scenario, self.n_actions, self.eps_mps)

    def _run_hold(self, advice: np.ndarray) -> np.ndarray:
        """Mean reward of one hold per entry (the engine's hold loop, as every env uses)."""
        k = self.num_advised
        return self.core.run_hold(advice.reshape(-1, k))["reward"].reshape(-1)

    # ------------------------------------------------------------------ VecEnv API
    def reset(self):
        return self._start_all()

    def _start_all(self, seeds=None) -> np.ndarray:
        """New episodes on every ring (``seeds``, or drawn from the seeders); the first
        observations."""
        if self.observer is not None:
            self.observer.reset(self.num_envs)
        self._reset_rings(np.arange(self.rings), seeds)
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._observe()

    def episode_state(self) -> dict:
        """What continues this env's episodes exactly after a restart: the seeds of the
        episodes the rings are on and each ring's seeder. Taken at an episode boundary
        (every ring just reset), :meth:`restore_episodes` with it gives the same rings and
        the same seeds afterwards."""
        return {"seeds": [int(s) for s in self.core.seeds],
                "seeders": [seeder.state for seeder in self._seeders]}

    def restore_episodes(self, state: dict) -> np.ndarray:
        """Restart every ring on the episode of :meth:`episode_state` (its seed, from its
        first hold) and put the seeders back; returns the first observations."""
        if len(state["seeds"]) != self.rings:
            raise ValueError(f"state has {len(state['seeds'])} rings; allowed: "
                             f"num_envs={self.rings}")
        for seeder, bits in zip(self._seeders, state["seeders"]):
            seeder.state = bits
        return self._start_all(state["seeds"])

    def step_async(self, actions) -> None:
        self._actions = np.asarray(actions).reshape(-1)

    def step_wait(self):
        advice = self.advice_for(self._actions)
        if self.observer is not None:
            self.observer.record(advice)
        reward = self._run_hold(advice)
        self._returns += reward
        self._lengths += 1
        core, k = self.core, self.num_advised
        ring_done = core.done.copy()
        done = self._entries(ring_done)
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        obs = self._observe()
        if ring_done.any():
            rings = np.flatnonzero(ring_done)
            for b in rings:
                metrics = core.episode_metrics(b)
                for j in range(k):
                    e = b * k + j
                    infos[e]["terminal_observation"] = obs[e].copy()
                    infos[e]["TimeLimit.truncated"] = not bool(core.collided[b])
                    infos[e]["episode"] = {"r": float(self._returns[e]),
                                           "l": int(self._lengths[e]),
                                           "t": round(time.time() - self._t0, 6)}
                    infos[e]["metrics"] = {name: metrics[j][name] for name in (
                        "cf", "mu", "sigma", "system_mean_speed_mps", "system_speed_std_mps")}
            self._returns[done] = 0.0
            self._lengths[done] = 0
            self._reset_rings(rings)
            fresh = self._observe(ring_done)
            obs[done] = fresh[done]
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        if self._pending is not None and not self._pending[1].cancel():
            self._wait_prefetched()  # the standby is closed below: let its job end first
        self._pending = None
        self.core.close()
        if self._standby is not None:
            self._standby.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self, method_name)(*method_args, **method_kwargs)
                for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))

    def seed(self, seed=None):
        if seed is not None:
            self._seeders = [training_seeder(self.scenario, int(seed), i)
                             for i in range(self.rings)]
        return [seed] * self.num_envs

"""SuperSuit pipeline for one shared advisor over all advised vehicles, pitfalls avoided.

``shared_advisor_vec_env`` builds::

    CarpRingAdvisorsParallelEnv --pettingzoo_env_to_vec_env_v1--> vector env over agents
        --concat_vec_envs_v1(copies)--> one vector env --SeededSB3VecEnv--> SB3 VecEnv

Pitfalls of the installed SuperSuit (3.11) that this works around, each caught by a test
in ``tests/test_penetration.py``:

* **Seeding through ``concat_vec_envs_v1``.** The copies are cloudpickled clones of one
  env, so unseeded resets give every copy the *same* episodes; and its SB3 wrapper's
  ``reset(seed)`` calls ``seed()`` on a gymnasium vector env that has none, then resets
  without the seed. ``SeededSB3VecEnv`` keeps the seed itself and passes it to the
  concatenated env's ``reset(seed=...)``, which gives copy ``i`` the seed ``seed + i``;
  later episodes follow from those seeds.
* **Truncation.** SuperSuit's SB3 wrapper folds truncation into ``done`` and drops the
  difference, so SB3 would treat the horizon as a terminal state and not bootstrap.
  ``SeededSB3VecEnv`` sets ``info["TimeLimit.truncated"]`` (SB3's convention) with the
  final observation in ``info["terminal_observation"]``.
* **``black_death_v3``** computes "the env is done" as ``(terminations & truncations).all()``
  (and reports truncation as termination), so an episode that ends by truncation alone
  never ends. The advisors env has no agent death, so the pipeline does not use it.
"""

from __future__ import annotations

import numpy as np

from carp_bench.envs.seeding import check_seed
from carp_bench.validation import positive_int

__all__ = ["shared_advisor_vec_env", "SeededSB3VecEnv"]


def _sb3_wrapper_base():
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

    return SB3VecEnvWrapper


class SeededSB3VecEnv(_sb3_wrapper_base()):  # type: ignore[misc]
    """SuperSuit's SB3 adapter with seeding and truncation done right (see module doc)."""

    def __init__(self, venv, seed: int = 0, seeders=None) -> None:
        super().__init__(venv)
        self._seeders = seeders
        self._next_seed: int | None = None
        self.seed(seed)

    def seed(self, seed: int | None = None):
        """Seed the next reset: copy ``i`` starts on episode seed ``seed + i``; or, with
        ``seeders`` (a function of the run seed giving one EpisodeSeeder per copy), every
        copy draws all its episodes from its seeder of run seed ``seed``."""
        seed = check_seed(seed)
        if self._seeders is not None and seed is not None:
            for copy, seeder in zip(self.venv.vec_envs, self._seeders(seed)):
                copy.par_env._seeder = seeder
            return [seed] * self.num_envs
        self._next_seed = seed
        return [None if seed is None else seed + i for i in range(self.num_envs)]

    def reset(self, seed: int | None = None, options=None):
        if seed is not None:
            self._next_seed = check_seed(seed)
        observations, self.reset_infos = self.venv.reset(seed=self._next_seed)
        self._next_seed = None  # later episodes follow from the seeded generators
        return observations

    def step_wait(self):
        observations, rewards, terminations, truncations, infos = self.venv.step_wait()
        terminations = np.asarray(terminations, dtype=bool)
        truncations = np.asarray(truncations, dtype=bool)
        dones = terminations | truncations
        infos = [dict(info) for info in infos]
        for i, info in enumerate(infos):
            if dones[i]:
                info["TimeLimit.truncated"] = bool(truncations[i] and not terminations[i])
        return observations, np.asarray(rewards, dtype=np.float32), dones, infos


def shared_advisor_vec_env(num_copies: int = 1, seed: int = 0, *, seeders=None,
                           **env_kwargs) -> SeededSB3VecEnv:
    """An SB3 VecEnv with ``num_copies x k`` entries: every advised vehicle of
    ``num_copies`` rings (``env_kwargs`` go to :class:`CarpRingAdvisorsParallelEnv`,
    e.g. ``penetration=0.1``).

    Episodes: copy ``i`` starts on episode seed ``seed + i`` and draws the later ones from
    it; or, with ``seeders`` (a function of a run seed giving one
    :class:`~carp_bench.envs.seeding.EpisodeSeeder` per copy), copy ``i`` draws every
    episode, the first included, from ``seeders(seed)[i]``, and ``seed(k)`` (SB3 calls it
    with the model's seed) restarts them as ``seeders(k)`` (training draws development
    seeds this way).
    """
    num_copies = positive_int(num_copies, "num_copies")  # before the optional import
    import supersuit as ss

    from carp_bench.envs.advisors import CarpRingAdvisorsParallelEnv

    env = CarpRingAdvisorsParallelEnv(**env_kwargs)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, num_copies, num_cpus=0, base_class="gymnasium")
    return SeededSB3VecEnv(vec, seed=seed, seeders=seeders)

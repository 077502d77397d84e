"""Environment views over the batched episode engine (:mod:`carp_bench.envs.core`).

* :mod:`~carp_bench.envs.core` - :class:`~carp_bench.envs.core.RingCore`, the engine;
* :mod:`~carp_bench.envs.placement` - how many vehicles are advised, and which;
* :mod:`~carp_bench.envs.seeding` - run seed -> episode seeds -> per-episode streams;
* :mod:`~carp_bench.envs.observations` - the advisor's and the driver's observation layout;
* :mod:`~carp_bench.envs.spaces` - the spaces and strict action decoding;
* :mod:`~carp_bench.envs.render` - each view's render modes and the ring drawn from above;
* the views: :mod:`~carp_bench.envs.parallel` (PettingZoo, advisors and drivers),
  :mod:`~carp_bench.envs.advisors` (PettingZoo, advisors only),
  :mod:`~carp_bench.envs.gym_env` (Gymnasium single and vector),
  :mod:`~carp_bench.envs.supersuit_compat` (the SuperSuit pipeline).
"""

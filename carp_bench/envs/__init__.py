"""Environment views over the batched episode engine (:mod:`carp_bench.envs.core`)."""

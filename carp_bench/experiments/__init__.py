"""Experiments built on the evaluation harness: the paper's Table 1 and the
penetration-rate sweep.

* :mod:`~carp_bench.experiments.table1` - every baseline at every hold length, beside the
  paper's reference figures (``carp-bench reproduce table1``);
* :mod:`~carp_bench.experiments.penetration` - many advised vehicles, one sweep, a CSV and
  a plot (``carp-bench penetration``).
"""

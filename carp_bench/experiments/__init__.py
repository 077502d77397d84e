"""Experiments built on the evaluation harness: the paper's Table 1 and the
penetration-rate sweep.

* :mod:`~carp_bench.experiments.table1` - every baseline at every hold length, beside the
  paper's reference figures (``carp-bench reproduce table1``);
* :mod:`~carp_bench.experiments.penetration` - many advised vehicles, one sweep, a CSV and
  a plot (``carp-bench penetration``, :func:`~carp_bench.experiments.penetration.run_penetration`);
* :mod:`~carp_bench.experiments.reproduce` - ``carp-bench reproduce TABLE`` as a function
  (:func:`~carp_bench.experiments.reproduce.reproduce`), the report and its numbers;
* :mod:`~carp_bench.experiments.from_scratch`, :mod:`~carp_bench.experiments.targets`,
  :mod:`~carp_bench.experiments.transfer`, :mod:`~carp_bench.experiments.lanes`.
"""

"""``python -m carp_bench`` is the ``carp-bench`` command."""

from carp_bench.cli import console_main

console_main()

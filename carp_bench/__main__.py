"""``python -m carp_bench`` is the ``carp-bench`` command."""

import sys

from carp_bench.cli import main

sys.exit(main())

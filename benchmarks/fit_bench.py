"""The fit benchmark, as `invlight bench` runs it.

    python benchmarks/fit_bench.py [--quick] --out DIR
"""

import sys

from invlight.cli import main

raise SystemExit(main(["bench", *sys.argv[1:]]))

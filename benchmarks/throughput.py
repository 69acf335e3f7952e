"""Throughput benchmark (the same suite as `dcjax bench`).

    python benchmarks/throughput.py [--quick] [--out results/bench.json]

Creates one CPU device per core and enables float64 before JAX starts (a benchmark entry
point, like the CLI, may set global JAX config).
"""

import sys

from dcjax.commands.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))

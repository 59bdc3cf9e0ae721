"""Re-plot a saved ``leafpipe bench quality --json`` report: python benchmarks/plot_quality.py JSON PNG."""

import json
import sys

from leafpipe.bench.quality import plot

if __name__ == "__main__":
    with open(sys.argv[1], encoding="utf-8") as f:
        plot(json.loads(f.read().strip().splitlines()[-1]), sys.argv[2])

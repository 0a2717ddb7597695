"""The unrolled closed-loop gradient against central differences: ``closed_loop_gradient.py``
with the k = 2 re-plans differentiated unrolled, their image term in float64 (J smooth
enough for small difference steps) and the horizon floor at 1.05 s (at 1 s it takes
over exactly at a frame, t = 2 s, where J has a kink). ::

    python benchmarks/closed_loop_gradient_unrolled_float64.py [--frames 30] [--write]
"""

from __future__ import annotations

import sys

import closed_loop_gradient
from report import report

ARGS = [
    "--gradient",
    "unrolled",
    "--no-checkpoint",
    "--image-precision",
    "float64",
    "--min-horizon",
    "1.05",
]
"""What this run adds to ``closed_loop_gradient.py``'s command line."""

if __name__ == "__main__":
    sys.argv[1:1] = ARGS
    with report("closed_loop_gradient_unrolled_float64"):
        closed_loop_gradient.main()

"""The closed-loop gradient of the loop as it flies: ``closed_loop_gradient.py`` with the
default k = 2 real-time re-plans differentiated unrolled, every frame's intermediates
stored (``--gradient unrolled --no-checkpoint --no-fd``). ::

    python benchmarks/closed_loop_gradient_unrolled.py [--frames 30] [--rounds 5] [--write]
"""

from __future__ import annotations

import sys

import closed_loop_gradient
from report import report

ARGS = ["--gradient", "unrolled", "--no-checkpoint", "--no-fd"]
"""What this run adds to ``closed_loop_gradient.py``'s command line."""

if __name__ == "__main__":
    sys.argv[1:1] = ARGS
    with report("closed_loop_gradient_unrolled"):
        closed_loop_gradient.main()

"""The shared test problems: the package's canonical problems
(:mod:`ovs_jax.experiments.problems`, also used by ``ovs demo`` and the benchmarks)."""

from ovs_jax.experiments.problems import (  # noqa: F401
    ExampleProblem,
    example_problems,
    facade_features,
    facade_problem,
)

_CANONICAL = facade_problem(0)
START = _CANONICAL.start
"""The canonical start: (0, 0, 2) m at rest, heading 0."""
GOAL = _CANONICAL.goal
"""The canonical goal: hover at (8, 2, 2) m, heading 0."""
T_F = _CANONICAL.t_f
"""The canonical final time [s]."""

SMALL_DIFFERENTIABLE = dict(num_control_points=12, num_segments=16)
"""A small layout for gradient tests (default solver settings)."""

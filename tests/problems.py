"""The shared test problems: the package's canonical problems
(:mod:`ovs_jax.experiments.problems`, also used by ``ovs demo`` and the benchmarks)."""

from ovs_jax.experiments.problems import (  # noqa: F401
    ExampleProblem,
    example_problems,
    facade_features,
    facade_problem,
)

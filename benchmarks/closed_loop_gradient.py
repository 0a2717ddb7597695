"""The gradient of a whole closed-loop trial: its cost against the trial's forward
run, its memory, and its agreement with central finite differences.

One ideal OVS trial in the default scenario (the sweep's goal-image landmarks, the
paper's n_k = 20, N = 64), ``--frames`` frames (30: a 3 s trial at 10 Hz) with t_f =
3 s, re-planned to convergence (``tight_options``: converged, polished re-plans, so
that the forward run is the function whose gradient the implicit rule returns).

* time: the forward run and ``jax.value_and_grad`` of the closed-loop objective,
  after compilation, interleaved call by call on one pinned core, ``--rounds``
  medians; their ratio;
* memory: XLA's temporary buffers of each compiled program
  (``memory_analysis().temp_size_in_bytes``) and this process's peak RSS;
* agreement: for each parameter (one entry of every weight group, the horizon floor,
  the vehicle's mass), the central difference at steps ``h = r |x|``, r ∈ {1e-2,
  1e-3, 1e-4, 1e-5} (a zero weight: second-order one-sided differences at h = 1e-6
  .. 1e-3); the
  relative error of the best step (J is noisy at ~1e-10 absolute, and large steps
  meet J's curvature; at the two largest steps the Richardson extrapolation
  ``(4 D(h/2) − D(h)) / 3`` cancels the curvature term, step "R h").

With ``--gradient unrolled`` the trial is the loop as it flies instead: the default
options' k = 2 real-time re-plans (``MPCOptions(gradient="unrolled")``, every solve
differentiated through the iterations that ran; ``--image-precision float64`` makes
the warm re-plans' image term float64, so that J is smooth enough for the finite
differences). ``closed_loop_gradient_unrolled.py`` and
``closed_loop_gradient_unrolled_float64.py`` run those two and write their sections.

    python benchmarks/closed_loop_gradient.py [--frames 30] [--rounds 5] [--no-fd] [--goal 100]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

from ovs_jax.experiments.closed_loop import sweep_scene  # noqa: E402
from ovs_jax.simulation import differentiable as dl  # noqa: E402
from ovs_jax.simulation.sensing import SensorErrors  # noqa: E402
from ovs_jax.simulation.types import MPCOptions  # noqa: E402

STEPS = (1e-2, 1e-3, 1e-4, 1e-5)
ZERO_STEPS = (1e-3, 1e-4, 1e-5, 1e-6)
RICHARDSON_STEPS = 2
"""At the two largest steps, also the Richardson extrapolation ``(4 D(h/2) − D(h)) / 3``
of the O(h²) difference D: it cancels the curvature term, so that a step large
enough to stand above J's rounding noise (~1e-10 absolute on J ~ 10³) is also
accurate."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--t-f", type=float, default=3.0)
    parser.add_argument("--no-fd", action="store_true", help="skip the finite differences")
    parser.add_argument("--rtol", type=float, default=None, help="the solves' rtol")
    parser.add_argument("--warm-iterations", type=int, default=None)
    parser.add_argument("--polish", type=int, default=None, help="Newton polishing steps")
    parser.add_argument("--only", nargs="*", default=None, help="parameters to check")
    parser.add_argument("--gradient", choices=("tight", "unrolled"), default="tight")
    parser.add_argument("--image-precision", choices=("float32", "float64"), default=None)
    parser.add_argument("--min-horizon", type=float, default=None, help="the horizon floor [s]")
    parser.add_argument("--no-checkpoint", action="store_true", help="no jax.checkpoint per frame")
    parser.add_argument(
        "--goal",
        type=float,
        default=dl.ClosedLoopObjective().goal,
        help="the objective's arrival weight c_goal [per m]",
    )
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    scenario, fixed = sweep_scene()
    changes = {
        k: v
        for k, v in (
            ("rtol", args.rtol),
            ("warm_iterations", args.warm_iterations),
            ("polish_iterations", args.polish),
            ("warm_image_precision", args.image_precision),
            ("min_horizon", args.min_horizon),
        )
        if v is not None
    }
    if args.gradient == "unrolled":
        options = MPCOptions(gradient="unrolled", **changes)
    else:
        options = dl.tight_options(MPCOptions(**changes))
    weights = scenario.vehicle.default_weights()
    params = dl.LoopParams(
        weights=weights, min_horizon=jnp.asarray(options.min_horizon), vehicle=scenario.vehicle
    )
    key = jax.random.PRNGKey(0)

    def f(p):
        return dl.closed_loop_objective(
            p,
            args.t_f,
            key,
            SensorErrors(),
            fixed,
            method="mpc",
            options=options,
            num_frames=args.frames,
            objective=dl.ClosedLoopObjective(goal=args.goal),
            checkpoint=not args.no_checkpoint,
        )

    t0 = time.perf_counter()
    fwd = jax.jit(f).lower(params).compile()
    t1 = time.perf_counter()
    grad = jax.jit(jax.value_and_grad(f, has_aux=True)).lower(params).compile()
    t2 = time.perf_counter()
    rule = (
        f"unrolled, k = {options.realtime_iterations} real-time re-plans, warm image term "
        f"{options.warm_image_precision}"
        if args.gradient == "unrolled"
        else "implicit, tight re-plans"
    )
    print(
        f"{args.frames} frames, t_f = {args.t_f} s, {fixed.points.shape[0]} landmarks, "
        f"n_k = {options.num_control_points}, N = {options.num_segments}, {rule}, "
        f"horizon floor {options.min_horizon:g} s, checkpointed frames {not args.no_checkpoint}; "
        f"compile: forward {t1 - t0:.0f} s, value-and-grad {t2 - t1:.0f} s"
    )
    value, parts = fwd(params)
    print(
        f"J = {float(value):.4f} (image {float(parts.image_error):.2f} px, effort "
        f"{float(parts.effort):.3f}, final error {float(parts.final_error):.3f} m, c_goal "
        f"{args.goal:g}, failed {bool(parts.failed)}, frames {int(parts.flown)})"
    )
    times = {"forward": [], "value_and_grad": []}
    for _ in range(args.rounds):
        for name, fn in (("forward", fwd), ("value_and_grad", grad)):
            start = time.perf_counter()
            jax.block_until_ready(fn(params))
            times[name].append(time.perf_counter() - start)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"time (median of {args.rounds}, one pinned core): forward {med['forward']:.3f} s, "
        f"value-and-grad {med['value_and_grad']:.3f} s, ratio "
        f"{med['value_and_grad'] / med['forward']:.2f}"
    )
    for name, c in (("forward", fwd), ("value_and_grad", grad)):
        mem = c.memory_analysis()
        print(f"memory {name}: XLA temporaries {mem.temp_size_in_bytes / 2**20:.1f} MiB")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    print(f"peak RSS of the process: {rss:.2f} GiB")
    if args.no_fd:
        return
    (_, _), g = grad(params)

    def weight(name, i):
        def put(p, x):
            arr = np.array(getattr(weights, name), float)
            arr.flat[i] = x
            return p._replace(weights=dataclasses.replace(weights, **{name: arr}))

        return (
            put,
            float(np.asarray(getattr(weights, name)).flat[i]),
            float(np.asarray(getattr(g.weights, name)).flat[i]),
        )

    checks = {f"{n}[0]": weight(n, 0) for n in _weight_groups(weights)}
    checks["control[3]"] = weight("control", 3)
    checks["min_horizon"] = (
        lambda p, x: p._replace(min_horizon=jnp.asarray(x)),
        options.min_horizon,
        float(g.min_horizon),
    )
    checks["vehicle.mass"] = (
        lambda p, x: p._replace(vehicle=dataclasses.replace(p.vehicle, mass=x)),
        float(scenario.vehicle.mass),
        float(g.vehicle.mass),
    )
    if args.only is not None:
        checks = {k: v for k, v in checks.items() if k in args.only}
    print("parameter              x        dJ/dx (AD)    best FD       rel. error  step")
    worst = 0.0
    for label, (put, x, ad) in checks.items():

        def difference(h, put=put, x=x):
            """Central at x, or (a weight cannot go below 0) the second-order one-sided
            difference at x = 0: both O(h²)."""
            if x == 0:
                j1, j2 = float(fwd(put(params, h))[0]), float(fwd(put(params, 2 * h))[0])
                return (-3 * float(value) + 4 * j1 - j2) / (2 * h)
            return (float(fwd(put(params, x + h))[0]) - float(fwd(put(params, x - h))[0])) / (2 * h)

        best = None
        for k, r in enumerate(ZERO_STEPS if x == 0 else STEPS):
            h = r if x == 0 else r * abs(x)
            fd = difference(h)
            candidates = [(fd, f"{r:g}")]
            if k < RICHARDSON_STEPS:  # (4 D(h/2) - D(h)) / 3: O(h⁴) at the large steps
                candidates.append(((4 * difference(h / 2) - fd) / 3, f"R {r:g}"))
            for value_fd, step in candidates:
                err = abs(value_fd - ad) / max(abs(value_fd), 1e-12)
                if best is None or err < best[0]:
                    best = (err, value_fd, step)
        worst = max(worst, best[0])
        print(f"{label:18s} {x:10.4g} {ad:13.6g} {best[1]:13.6g} {best[0]:11.2e}  {best[2]}")
    print(f"worst relative error: {worst:.2e}")


def _weight_groups(weights) -> list[str]:
    return [f.name for f in dataclasses.fields(weights)]


if __name__ == "__main__":
    with report("closed_loop_gradient"):
        main()

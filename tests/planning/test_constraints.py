"""Hard constraints: guarantees on a dense grid, infeasible requests, batches, the
KKT gradient, the constraint protocol (small sizes: n_k = 12, N = 16, M = 20)."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax
from ovs_jax import Weights
from ovs_jax.experiments.problems import facade_problem
from ovs_jax.geometry.camera import world_to_camera
from ovs_jax.planning import (
    Box,
    ConstraintOptions,
    ControlBounds,
    Cylinder,
    FieldOfView,
    MinAltitude,
    SolverStatus,
    bezier,
)
from ovs_jax.planning.augmented import constraint_sample
from ovs_jax.planning.field_of_view import kth_largest, smallest
from ovs_jax.simulation import MPCOptions

SIZE = dict(num_control_points=12, num_segments=16)
PROBLEM = facade_problem(20, t_f=4.0)


def plan(constraints=(), image=0.1, t_f=None, **kw):
    args = list(PROBLEM.arguments())
    if t_f is not None:
        args[5] = t_f
    return ovs_jax.optimize_trajectory(
        *args, weights=Weights(image=image), constraints=constraints, **SIZE, **kw
    )


def dense_states(traj, num=2001):
    return traj.at(np.linspace(0.0, float(traj.t_f), num))


@pytest.fixture(scope="module")
def floor_plans():
    return plan(), plan((MinAltitude(0.5),))


def test_the_ground_holds_between_the_samples(floor_plans):
    free, floor = floor_plans
    assert float(dense_states(free)[0].position[:, 2].min()) < 0.5  # it dips without
    z = np.asarray(dense_states(floor)[0].position[:, 2])
    assert z.min() >= 0.5 - 1e-9
    assert int(floor.info.status) == SolverStatus.CONVERGED
    assert float(floor.info.max_violation) == 0.0  # the hull rows hold exactly
    assert float(floor.info.cost) > float(free.info.cost)  # the floor costs something


def test_unconstrained_plans_report_no_violation(floor_plans):
    free, _ = floor_plans
    assert free.multipliers is None
    assert free.info.constraint_violation.shape == (0,)
    assert float(free.info.max_violation) == 0.0


def test_obstacles_and_control_bounds_hold_on_the_dense_grid():
    cons = (
        Cylinder((4.0, 1.0), 0.5, clearance=0.3),
        ControlBounds(thrust=(3.0, 7.0)),
    )
    traj = plan(cons, image=0.01)
    assert int(traj.info.status) == SolverStatus.CONVERGED
    st, u = dense_states(traj)
    dist = np.linalg.norm(np.asarray(st.position[:, :2]) - [4.0, 1.0], axis=1)
    assert dist.min() >= 0.8 - 1e-6
    thrust = np.asarray(u[:, 3])
    assert thrust.min() >= 3.0 - 1e-6 and thrust.max() <= 7.0 + 1e-6
    assert float(traj.info.max_violation) <= 1e-6


def test_a_plan_no_vehicle_can_fly_is_never_converged():
    traj = plan((ControlBounds(thrust=(1.2, 15.0)),), t_f=1e-6, max_iterations=5)
    assert int(traj.info.status) == SolverStatus.INFEASIBLE
    assert float(traj.info.max_violation) > 1e6
    # 8.2 m in 4 s from rest to rest needs ~2 m/s² of horizontal acceleration: a
    # 0.1 rad tilt gives ~1 m/s²
    traj = plan((ControlBounds(tilt=0.1),), image=0.0, max_iterations=10)
    assert int(traj.info.status) == SolverStatus.INFEASIBLE
    assert float(traj.info.constraint_violation[0]) > 1e-6
    # without constraints the quadrotor refuses a thrust no quadrotor can make
    assert int(plan(t_f=1e-6, max_iterations=5).info.status) == SolverStatus.CONTROL_LIMITS


@pytest.mark.parametrize(
    ("constraint", "where"),
    [
        (MinAltitude(3.0), "MinAltitude is violated at the start"),
        (Box((8.0, 2.0, 2.0), (0.5, 0.5, 0.5)), "Box is violated at the goal"),
        (Cylinder((8.0, 2.0), 0.3), "Cylinder is violated at the goal"),
    ],
)
def test_an_impossible_request_is_refused_naming_the_constraint(constraint, where):
    with pytest.raises(ValueError, match=where):
        plan((constraint,))


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: MinAltitude(float("nan")), "MinAltitude.height"),
        (lambda: Cylinder((0.0, 0.0, 1.0), 1.0), "Cylinder.center_xy"),
        (lambda: Cylinder((0.0, 0.0), -1.0), "Cylinder.radius"),
        (lambda: Box((0.0, 0.0, 0.0), (1.0, 0.0, 1.0)), "Box.half_extents"),
        (lambda: Box((0.0, np.inf, 0.0), (1.0, 1.0, 1.0)), "Box.center"),
        (lambda: FieldOfView(-1.0), "FieldOfView.margin_px"),
        (lambda: FieldOfView(0.0, min_features=0), "FieldOfView.min_features"),
        (lambda: ControlBounds(thrust=(5.0, 3.0)), "ControlBounds.thrust"),
        (lambda: ControlBounds(tilt=2.0), "ControlBounds.tilt"),
        (lambda: ControlBounds(), "ControlBounds needs"),
        (lambda: ConstraintOptions(tolerance=0.0), "ConstraintOptions.tolerance"),
    ],
)
def test_bad_constraint_parameters_are_refused_at_construction(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_a_constraint_that_does_not_apply_to_the_vehicle_is_refused():
    from ovs_jax.planning.constraints import check_constraints
    from ovs_jax.vehicles.car import Car

    with pytest.raises(ValueError, match="MinAltitude needs a vehicle with an altitude"):
        check_constraints((MinAltitude(0.5),), Car())
    with pytest.raises(ValueError, match="ControlBounds.thrust does not apply to Car"):
        check_constraints((ControlBounds(thrust=(1.0, 2.0)),), Car())
    with pytest.raises(TypeError, match="rows"):
        check_constraints((object(),), Car())


def test_a_batch_of_constrained_plans_equals_the_plans_one_at_a_time():
    cons = (MinAltitude(0.5),)
    for fixed in (False, True):
        kw = dict(fixed_iterations=fixed, max_iterations=4 if fixed else 50)
        batch = plan(cons, t_f=np.array([4.0, 3.4]), **kw)
        for i, t_f in enumerate((4.0, 3.4)):
            one = plan(cons, t_f=t_f, **kw)
            np.testing.assert_allclose(
                batch.control_points[i], one.control_points, rtol=1e-9, atol=1e-9
            )
            assert int(batch.info.status[i]) == int(one.info.status)


def test_a_polished_constrained_solve_meets_its_kkt_conditions_and_differentiates():
    """With the floor active, ``polish_iterations`` Newton steps on the KKT conditions
    make the plan a smooth function of its inputs: the stationarity residual
    ‖∇J + Aᵀν‖ is at round-off (the augmented Lagrangian alone stops near 1e-3), and
    ``jax.jacrev`` through the KKT rule of the optimal cost (in the floor's height and
    t_f) and of a quantity of the solution (the plan's mean ‖p‖², in the image weight
    and the height) agrees with central differences, which themselves converge as the
    step shrinks."""
    times = jnp.linspace(0.0, 1.0, 101)

    def solve(image, height, t_f):
        traj = plan(
            (MinAltitude(height),), image=image, t_f=t_f, rtol=1e-10, max_iterations=200,
            polish_iterations=3,
        )  # fmt: skip
        flat = bezier.evaluate(traj.control_points, times * traj.t_f, traj.t_f, 0)[0]
        spread = jnp.mean(jnp.sum(flat[:, :3] ** 2, axis=-1))
        values = jnp.stack([traj.info.cost, spread])
        info = traj.info
        active = jnp.sum(traj.multipliers.hull > 0)
        return values, (values, active, info.status, info.max_violation, info.gradient_norm)

    # one compiled program gives the Jacobian and (its aux) the solve's values and report
    jacobian = jax.jit(jax.jacrev(solve, argnums=(0, 1, 2), has_aux=True))
    x0 = (0.03, 0.5, 4.0)
    jac, (_, active, status, violation, stationarity) = jacobian(*x0)
    assert int(active) > 0  # the floor is active
    assert int(status) == SolverStatus.CONVERGED
    assert float(violation) == 0.0
    assert float(stationarity) < 1e-9
    # (output, input): the optimal cost in the height and t_f, the mean ‖p‖² in H and the height
    for out, i in ((0, 1), (0, 2), (1, 0), (1, 1)):
        fds = []
        for eps in (1e-4, 1e-5):
            hi, lo = list(x0), list(x0)
            hi[i] += eps
            lo[i] -= eps
            fds.append(float((jacobian(*hi)[1][0][out] - jacobian(*lo)[1][0][out]) / (2 * eps)))
        ad = float(jac[i][out])
        assert abs(fds[0] - fds[1]) <= 1e-3 * abs(fds[1]), (out, i, fds)  # differences converge
        assert abs(ad - fds[1]) <= 1e-4 * abs(fds[1]), (out, i, ad, fds)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MaxSpeed:
    """A user's constraint: ``‖v‖ ≤ limit`` (the docs' example)."""

    limit: float

    def rows(self, sample):
        v = sample.state.velocity
        return jnp.reshape(jnp.sqrt(jnp.sum(v * v) + 1e-12) - self.limit, (1,))


def test_a_users_own_constraint_is_kept():
    free = plan(image=0.01)
    st, _ = dense_states(free)
    top = float(np.linalg.norm(np.asarray(st.velocity), axis=1).max())
    traj = plan((MaxSpeed(0.9 * top),), image=0.01)
    assert int(traj.info.status) == SolverStatus.CONVERGED
    st, _ = dense_states(traj)
    assert float(np.linalg.norm(np.asarray(st.velocity), axis=1).max()) <= 0.9 * top + 1e-6


def test_a_constraint_that_is_not_a_pytree_of_numbers_is_refused():
    class Opaque:
        def rows(self, sample):
            return jnp.zeros(1)

        label = "x"

    @jax.tree_util.register_dataclass
    @dataclasses.dataclass(frozen=True)
    class Named:
        name: str

        def rows(self, sample):
            return jnp.zeros(1)

    with pytest.raises(TypeError, match="not a pytree of numbers"):
        plan((Named("a"),))
    # an object JAX treats as one leaf is not a number either
    with pytest.raises(TypeError, match="not a pytree of numbers"):
        plan((Opaque(),))


def test_loop_options_carry_constraints_through_json():
    opts = MPCOptions(constraints=(MinAltitude(0.5), Cylinder((1.0, 2.0), 0.5)))
    assert hash(opts) == hash(MPCOptions(constraints=(MinAltitude(0.5), Cylinder((1.0, 2.0), 0.5))))
    again = MPCOptions.from_dict(opts.to_dict())
    assert again == opts
    assert "constraints" not in MPCOptions().to_dict()  # the paper's options read as before


def test_the_loop_flies_an_infeasible_plan_only_within_its_flight_tolerance(floor_plans):
    from ovs_jax.simulation.mpc import plan_ok

    _, floor = floor_plans

    def infeasible(violation):
        info = dataclasses.replace(
            floor.info,
            status=jnp.asarray(SolverStatus.INFEASIBLE, jnp.int32),
            max_violation=jnp.asarray(violation),
        )
        return dataclasses.replace(floor, info=info)

    assert bool(plan_ok(floor))
    assert not bool(plan_ok(infeasible(1e-3)))
    assert bool(plan_ok(infeasible(1e-3), 0.01))
    assert not bool(plan_ok(infeasible(0.1), 0.01))
    assert MPCOptions.for_fidelity("ideal").flight_tolerance == 0.01
    assert MPCOptions.for_fidelity("rendered").flight_tolerance == 0.0


def test_order_statistics_are_exact():
    rng = np.random.default_rng(0)
    for m in (1, 7, 20):
        top = jax.jit(kth_largest, static_argnums=1)
        for trial in range(6):
            x = rng.normal(size=m) * 10.0 ** rng.integers(-3, 4)
            if trial % 2:
                x = np.round(x)  # ties
            for k in sorted({1, (m + 1) // 2, m}):
                value, index = top(jnp.asarray(x), k)
                assert float(value) == np.sort(x)[m - k] == x[int(index)]
            r = min(4, m)
            np.testing.assert_array_equal(
                smallest(jnp.asarray(x), r)[: len(np.unique(x)[:r])], np.unique(x)[:r]
            )
    keys = jnp.array([-0.0, 0.0, -1e300, 1e300, -5e-324, 5e-324])
    expected = [1e300, 5e-324, -5e-324, -1e300]
    assert [float(kth_largest(keys, k)[0]) for k in (1, 2, 5, 6)] == expected


@pytest.mark.parametrize(
    "fov",
    [FieldOfView(5.0), FieldOfView(5.0, binding=20), FieldOfView(40.0, min_features=7)],
    ids=["smallest 4", "every row", "7 of 20"],
)
def test_the_field_of_view_jacobian_is_exact(floor_plans, fov):
    free, _ = floor_plans
    vehicle = free.vehicle
    start, goal, pts, pix, cam, t_f = PROBLEM.arguments()
    mask = np.ones(len(pts))
    mask[3] = 0.0  # a padded slot
    problem = ovs_jax.planning.PlanningProblem(
        start, None, goal, ovs_jax.planning.Features(pts, pix, mask), cam, t_f, Weights(), vehicle
    )
    times = jnp.linspace(0.2, 3.8, 5)
    flats = jnp.moveaxis(
        bezier.evaluate(free.control_points, times, free.t_f, vehicle.flat_order), 0, 1
    )
    rng = np.random.default_rng(1)
    for flat in flats:
        flat = flat + 0.2 * rng.normal(size=flat.shape)  # some features out of view

        def sample_of(f):
            return constraint_sample(problem, f)

        g, (inner, lift), columns = fov.linearize(sample_of(flat))
        full = jax.jacfwd(lambda f: fov.rows(sample_of(f)))(flat).reshape(g.shape[0], -1)
        np.testing.assert_allclose(g, fov.rows(sample_of(flat)), rtol=1e-12)
        others = np.setdiff1d(np.arange(flat.size), columns)
        np.testing.assert_array_equal(full[:, others], 0.0)
        np.testing.assert_allclose(inner @ lift, full[:, columns], rtol=1e-9, atol=1e-9)


def test_the_features_stay_in_view_between_the_samples():
    _, _, pts, _, cam, _ = PROBLEM.arguments()

    def worst_slack(traj):  # pinhole pixels on 2,001 times, the image's edges
        st, _ = dense_states(traj)
        worst = np.inf
        for p, r in zip(np.asarray(st.position), np.asarray(st.rotation), strict=True):
            pc = np.asarray(world_to_camera(pts, p, r, cam))
            u = cam.fx * pc[:, 0] / pc[:, 2] + cam.cx
            v = cam.fy * pc[:, 1] / pc[:, 2] + cam.cy
            edge = np.minimum(np.minimum(u, cam.width - u), np.minimum(v, cam.height - v))
            worst = min(worst, float(np.min(np.where(pc[:, 2] > 0.05, edge, -np.inf))))
        return worst

    free = plan(image=0.01)
    assert worst_slack(free) < 0.0  # features leave the image without the constraint
    traj = plan((FieldOfView(5.0),), image=0.01)
    assert int(traj.info.status) == SolverStatus.CONVERGED
    assert float(traj.info.max_violation) <= 1e-6
    assert worst_slack(traj) >= 5.0 - 1e-6
    assert float(traj.info.cost) <= 1.05 * float(free.info.cost)


@pytest.fixture(scope="module")
def unrolled_floor():
    """A solution-dependent loss of a plan under an active 0.7 m floor and its
    gradient, the solve differentiated through the iterations and
    augmented-Lagrangian passes that ran (``gradient="unrolled"``): the real-time form
    (one pass of k iterations) and the converging one (the outer passes as a bounded
    loop). One compiled value-and-gradient per form (the differences reuse it)."""
    from ovs_jax.planning.optimize import plan_arguments, prepare, solve

    def make(**settings):
        def loss(height, image):
            args = plan_arguments(
                *PROBLEM.arguments(), weights=Weights(image=image),
                constraints=(MinAltitude(height),), **SIZE, **settings,
            )  # fmt: skip
            problem, config, _ = prepare(*args)
            traj = solve(problem, dataclasses.replace(config, gradient="unrolled"))
            value = 1e-3 * jnp.mean(traj.image_error**2) + jnp.mean(traj.position[:, 2])
            return value, traj.multipliers

        return jax.jit(jax.value_and_grad(loss, (0, 1), has_aux=True))

    return {
        "realtime": make(max_iterations=10, fixed_iterations=True),
        "converging": make(
            max_iterations=30, constraint_options=ConstraintOptions(outer_iterations=4)
        ),
    }


@pytest.mark.parametrize(
    "mode", ["realtime", pytest.param("converging", marks=pytest.mark.slow)]
)  # the converging form: minutes of compilation
def test_unrolled_gradients_of_a_constrained_solve_match_central_differences(unrolled_floor, mode):
    """Through an active floor (positive multipliers), d(loss)/d(floor height) and
    d(loss)/dH agree with central differences of the same solve to 1e-5."""
    value_and_grad = unrolled_floor[mode]
    h0, i0 = 0.7, 0.03
    (_, mult), ad = value_and_grad(h0, i0)
    assert int(jnp.sum(mult.hull > 0)) > 0  # the floor is active
    for k, (x, step) in enumerate(((h0, 1e-6), (i0, 1e-7))):

        def at(v, k=k):
            return float((value_and_grad(v, i0) if k == 0 else value_and_grad(h0, v))[0][0])

        fd = (at(x + step) - at(x - step)) / (2 * step)
        assert abs(float(ad[k]) - fd) <= 1e-5 * max(abs(fd), 1e-3), (mode, k, float(ad[k]), fd)


def test_the_multiplier_update_runs_in_float32_without_overflow():
    """The exempt rows (g = −inf) are clamped to the dtype's own lowest value: in
    float32 (a servo without x64, in a process of its own here) a float64 constant
    overflowed in the cast."""
    import subprocess
    import sys

    code = """
import warnings
warnings.simplefilter("error")
import jax
jax.config.update("jax_enable_x64", False)
import jax.numpy as jnp
from ovs_jax.planning import ConstraintOptions
from ovs_jax.planning.augmented import Multipliers, update_multipliers
z = jnp.zeros(0)
mult = Multipliers(jnp.zeros((3, 1)), jnp.full((3, 1), 10.0), z, z, jnp.zeros(1))
g = jnp.array([[-jnp.inf], [0.5], [-1.0]])
out = jax.jit(update_multipliers, static_argnums=3)(mult, g, z, ConstraintOptions())
print(out.sample.dtype, out.sample[:, 0].tolist(), out.sample_penalty[:, 0].tolist())
"""
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split() == ["float32", "[0.0,", "5.0,", "0.0]", "[10.0,", "100.0,", "10.0]"]

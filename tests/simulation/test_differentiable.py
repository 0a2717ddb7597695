"""Gradients of a whole closed-loop trial (ovs_jax.simulation.differentiable) against
central finite differences of the same trial, on a small problem (3 frames, 20
landmarks, n_k = 12, N = 16) with tight re-plans."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.experiments.problems import facade_features
from ovs_jax.planning.constraints import MinAltitude
from ovs_jax.simulation import differentiable as dl
from ovs_jax.simulation.ideal import ideal_scene
from ovs_jax.simulation.types import check_trial_inputs

FRAMES, M = 3, 20
T_F = 3.0
STEPS = (1e-2, 1e-3, 1e-4)  # relative steps of the central differences
STEPS0 = (1e-3, 1e-4, 1e-5)  # absolute steps at a zero weight


def _scene(points, pixels):
    sc = ov.Scenario.default()
    lm = ov.perception.Landmarks(points, pixels)
    pts, gpix = check_trial_inputs(sc, lm, [])
    return ideal_scene(sc, pts, gpix)


@pytest.fixture(scope="module")
def setup():
    options = dl.tight_options(
        ov.MPCOptions(num_control_points=12, num_segments=16, max_features=M)
    )
    fixed = _scene(*facade_features(M))
    key = jax.random.PRNGKey(0)
    errors = ov.SensorErrors()

    def objective(method):
        def f(params, scene):
            return dl.closed_loop_objective(
                params, T_F, key, errors, scene, method=method, options=options, num_frames=FRAMES
            )

        return jax.jit(jax.value_and_grad(f, has_aux=True))  # its J serves the FD too

    return fixed, objective("mpc"), objective("ibvs")


def _mpc_params(**weights):
    w = ov.Weights(**weights)
    # a horizon floor above t_f - t from frame 1 on: its derivative is not zero
    return dl.LoopParams(weights=w, min_horizon=jnp.asarray(2.95), vehicle=ov.Quadrotor())


def _weight_setter(w, name, i):
    """``put(params, x)``: ``params`` with entry ``i`` of weight group ``name`` = x."""

    def put(p, x):
        arr = np.array(getattr(w, name), float)
        arr.flat[i] = x
        return p._replace(weights=dataclasses.replace(w, **{name: arr}))

    return put


def _mpc_checks(params, g, groups):
    """``(put, x, dJ/dx)`` of entry i of each weight group in ``groups`` ((name, i)
    pairs), the horizon floor and the vehicle's mass."""
    w = params.weights
    checks = [
        (_weight_setter(w, name, i), float(np.asarray(getattr(w, name)).flat[i]),
         float(np.asarray(getattr(g.weights, name)).flat[i]))
        for name, i in groups
    ]  # fmt: skip
    return [
        *checks,
        (lambda p, x: p._replace(min_horizon=jnp.asarray(x)), 2.95, float(g.min_horizon)),
        (
            lambda p, x: p._replace(vehicle=dataclasses.replace(p.vehicle, mass=x)),
            float(params.vehicle.mass),
            float(g.vehicle.mass),
        ),
    ]


def _assert_fd_agrees(j, params, put, x, ad, steps, tol, label):
    """``ad`` agrees with the finite differences of ``j(params) -> J`` to ``tol``
    (relative) at one of the ``steps`` (relative to |x|; absolute at x = 0), tried in
    turn: central, or at x = 0 (a weight cannot go below 0) the second-order one-sided
    ``(-3 J(0) + 4 J(h) - J(2h)) / 2h``. Several steps: the converged solves stop on a
    tolerance, which leaves J noisy at ~1e-9, and large steps meet J's curvature."""

    def at(v):
        return float(j(put(params, v)))

    errors = []
    for r in steps:
        h = r * abs(x) if x else r
        if x:
            fd = (at(x + h) - at(x - h)) / (2 * h)
        else:
            fd = (-3 * at(0.0) + 4 * at(h) - at(2 * h)) / (2 * h)
        errors.append(abs(fd - ad) / max(abs(fd), 1e-9))  # 1e-9: J's noise floor
        if errors[-1] <= tol:
            return
    raise AssertionError(f"{label}: AD {ad} against FD, relative errors {errors} > {tol}")


def test_mpc_trial_gradient_matches_central_differences(setup):
    """The implicit gradient of every re-plan and AD through the flight: a weight, the
    image weight, the horizon floor and the vehicle's mass, each to 1e-4 relative;
    the zero-weight position term has a finite gradient that matches one-sided
    differences."""
    fixed, grad, _ = setup
    params = _mpc_params()
    (value, parts), g = grad(params, fixed)
    assert not bool(parts.failed) and int(parts.flown) == FRAMES and np.isfinite(float(value))
    o = dl.ClosedLoopObjective()  # J is the stated mix of its parts, arrival included
    mix = o.image * parts.image_error + o.effort * parts.effort + o.goal * parts.final_error
    assert float(value) == pytest.approx(float(mix), rel=1e-12) and float(parts.final_error) > 0
    assert np.all(np.isfinite(np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)])))
    checks = _mpc_checks(params, g, (("image", 0), ("control", 3), ("velocity", 2)))
    for put, x, ad in checks:
        _assert_fd_agrees(lambda p: grad(p, fixed)[0][0], params, put, x, ad, STEPS, 1e-4, x)
    # position weight 0: the right derivative (the cost is w e², w >= 0), finite
    ad = float(g.weights.position[0])
    assert np.isfinite(ad)
    put = _weight_setter(params.weights, "position", 0)
    _assert_fd_agrees(lambda p: grad(p, fixed)[0][0], params, put, 0.0, ad, STEPS0, 1e-4, "w=0")


def test_ibvs_trial_gradient_matches_central_differences(setup):
    fixed, _, grad = setup
    gains = ov.servoing.IBVSGains()
    params = dl.LoopParams(gains=gains)
    (value, parts), g = grad(params, fixed)
    assert not bool(parts.failed)
    # (gain_ratio: the command is on its speed envelope for these 3 frames, so its
    # derivative is 0, and AD must say so too)
    for name in ("gain_ratio", "speed_ratio", "acceleration_ratio"):
        x = float(getattr(gains, name))

        def put(p, v, name=name):
            return p._replace(gains=dataclasses.replace(gains, **{name: v}))

        ad = float(getattr(g.gains, name))
        _assert_fd_agrees(lambda p: grad(p, fixed)[0][0], params, put, x, ad, STEPS, 1e-4, name)


def test_failed_trial_has_the_penalty_and_a_zero_gradient(setup):
    """Landmarks behind the camera: the trial fails at frame 0; J is the failure
    penalty and its gradient is finite (zero), never NaN."""
    _, grad, _ = setup
    pts = np.array([[-30.0, y, z] for y in np.linspace(-3, 3, 10) for z in (1.0, 3.0)])
    fixed = _scene(pts, np.full((M, 2), 300.0))
    (value, parts), g = grad(_mpc_params(), fixed)
    assert bool(parts.failed) and float(parts.failure_time) == 0.0
    assert float(value) == dl.ClosedLoopObjective().failure
    leaves = np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)])
    assert np.all(np.isfinite(leaves)) and np.all(leaves == 0.0)


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="ClosedLoopObjective.image"):
        dl.ClosedLoopObjective(image=-1.0)
    fixed = _scene(*facade_features(M))
    for method, match in (("mpc", "LoopParams.weights"), ("track", "method")):
        with pytest.raises(ValueError, match=match):
            dl.closed_loop_objective(
                dl.LoopParams(),
                T_F,
                jax.random.PRNGKey(0),
                ov.SensorErrors(),
                fixed,
                method=method,
                options=ov.MPCOptions(),
                num_frames=2,
            )


MARGINS = dl.FailureMargins(ground=20.0)
"""A ground buffer above the whole flight: the altitude margin is active at every frame."""


@pytest.fixture(scope="module")
def unrolled():
    """The loop as it flies: k = 2 real-time re-plans (not tight), every solve
    differentiated through the iterations that ran; the warm image term in float64 so
    that J is smooth enough for small difference steps; J with the failure margins of
    :data:`MARGINS` (one compiled value-and-grad serves the AD and the differences)."""
    options = ov.MPCOptions(
        num_control_points=12, num_segments=16, max_features=M, gradient="unrolled",
        warm_image_precision="float64",
    )  # fmt: skip
    fixed = _scene(*facade_features(M))
    key = jax.random.PRNGKey(0)

    def f(params):
        return dl.closed_loop_objective(
            params, T_F, key, ov.SensorErrors(), fixed, method="mpc", options=options,
            num_frames=FRAMES, objective=dl.ClosedLoopObjective(margins=MARGINS),
        )  # fmt: skip

    return jax.jit(jax.value_and_grad(f, has_aux=True)), options


def test_unrolled_gradient_of_realtime_replans_matches_central_differences(unrolled):
    """``gradient="unrolled"`` differentiates the k = 2 re-plans (and the cold plan's
    iterations) as they ran, failure margins included: J is the plain mix plus c_m
    times the margin term, and a weight, the image weight, the horizon floor and the
    mass agree with central differences of the same loop to 1e-5 relative (measured
    ~1e-9 at the smallest steps)."""
    grad, options = unrolled
    assert options.realtime_iterations == 2
    params = _mpc_params()
    (value, parts), g = grad(params)
    assert not bool(parts.failed) and int(parts.flown) == FRAMES and float(parts.margin) > 0
    o = dl.ClosedLoopObjective()
    plain = o.image * parts.image_error + o.effort * parts.effort + o.goal * parts.final_error
    assert float(value) == pytest.approx(
        float(plain) + MARGINS.weight * float(parts.margin), rel=1e-12
    )
    checks = _mpc_checks(params, g, (("image", 0), ("control", 3)))
    for put, x, ad in checks:
        _assert_fd_agrees(lambda p: grad(p)[0][0], params, put, x, ad, (1e-4, 1e-5, 1e-6), 1e-5, x)


def test_the_gradient_rule_follows_the_budget_unless_set():
    """Unrolled gradients of constrained plans are there when asked for
    (tests/planning/test_constraints.py checks them; a whole constrained trial below,
    slow); unset, constrained plans keep the implicit rule."""
    floor = (MinAltitude(0.5),)
    asked = ov.MPCOptions(gradient="unrolled", constraints=floor)
    assert asked.planner_config(ov.Quadrotor(), True).gradient == "unrolled"
    with pytest.raises(ValueError, match="gradient must be one of"):
        ov.MPCOptions(gradient="exact")
    assert (
        ov.MPCOptions(constraints=(MinAltitude(0.5),)).planner_config(ov.Quadrotor(), True).gradient
        == "implicit"
    )  # None follows the budget: constrained plans implicit
    assert ov.MPCOptions().planner_config(ov.Quadrotor(), True).gradient == "unrolled"
    assert ov.MPCOptions().planner_config(ov.Quadrotor(), False).gradient == "implicit"


def test_failure_margins_are_zero_away_from_failure_and_point_away_near_it():
    """The surrogate's three margins at one frame: 0 at a level hover 2 m up seeing
    the facade; below the ground buffer, beyond the tilt buffer, or with the facade
    out of view it is positive, and its gradient points away from the failure (up,
    back to level)."""
    fixed = _scene(*facade_features(M))
    options, margins = ov.MPCOptions(), dl.FailureMargins()
    start = fixed.start

    def penalty(z, roll):
        c, s = jnp.cos(roll), jnp.sin(roll)
        rot = start.rotation @ jnp.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
        pos = start.position.at[2].set(z)
        return margins.penalty(dataclasses.replace(start, position=pos, rotation=rot), fixed.points,
                               fixed.camera, options)  # fmt: skip

    z0 = float(start.position[2])
    assert float(penalty(z0, 0.0)) == 0.0
    low, tilted = penalty(0.2, 0.0), penalty(z0, 0.95)
    assert float(low) > 0 and float(tilted) > 0
    assert float(jax.grad(penalty, 0)(0.2, 0.0)) < 0  # a higher altitude lowers it
    assert float(jax.grad(penalty, 1)(z0, 0.95)) > 0  # less roll lowers it
    vis = dl.soft_visibility(fixed.camera, fixed.points, start.position, start.rotation)
    seen = ov.simulation.mpc.landmark_view(
        fixed.camera, fixed.points, fixed.goal_pixels, start.position, start.rotation
    )
    np.testing.assert_allclose(np.asarray(vis) > 0.5, np.asarray(seen.visible))
    turned = start.rotation @ jnp.diag(jnp.array([-1.0, -1.0, 1.0]))  # facing away
    behind = dl.soft_visibility(fixed.camera, fixed.points, start.position, turned)
    assert np.all(np.isfinite(behind)) and float(jnp.max(behind)) < 1e-6
    with pytest.raises(ValueError, match="max_tilt"):
        dl.FailureMargins(max_tilt=2.0)
    with pytest.raises(TypeError, match="margins"):
        dl.ClosedLoopObjective(margins=0.5)


@pytest.mark.slow
def test_unrolled_gradient_of_a_constrained_trial_matches_central_differences():
    """A k = 2 trial of 3 frames whose every plan keeps a 1.9 m floor, differentiated
    through the iterations and augmented-Lagrangian passes that ran: a weight, the
    image weight, the horizon floor and the mass agree with central differences of the
    same loop to 1e-5 (minutes of compilation)."""
    options = ov.MPCOptions(
        num_control_points=12, num_segments=16, max_features=M, gradient="unrolled",
        warm_image_precision="float64", constraints=(MinAltitude(1.9),),
    )  # fmt: skip
    fixed = _scene(*facade_features(M))

    def f(params):
        return dl.closed_loop_objective(
            params, T_F, jax.random.PRNGKey(0), ov.SensorErrors(), fixed, method="mpc",
            options=options, num_frames=FRAMES,
        )  # fmt: skip

    fwd, grad = jax.jit(f), jax.jit(jax.value_and_grad(f, has_aux=True))
    params = _mpc_params()
    (_, parts), g = grad(params)
    assert not bool(parts.failed) and int(parts.flown) == FRAMES
    for put, x, ad in _mpc_checks(params, g, (("image", 0), ("control", 3))):
        _assert_fd_agrees(lambda p: fwd(p)[0], params, put, x, ad, (1e-4, 1e-5, 1e-6), 1e-5, x)

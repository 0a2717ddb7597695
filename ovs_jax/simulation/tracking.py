"""Plan once, then track: the paper's §IV experiment in simulation.

The trajectory is optimized once at the start (goal pose from the start image,
OVS or PBVS) and then tracked at 500 Hz, with the same force noise as the MPC
study, by the vehicle's tracking controller (``vehicle.tracking_control``; for the
quadrotor a velocity controller with position feedback around the plan and a
geometric attitude controller, :mod:`ovs_jax.vehicles.quadrotor.tracking`). The image
error is evaluated at 10 Hz along the flown path (rendered: features + RANSAC as
in the MPC study; ideal: landmark projections); losing the features does not
stop the vehicle here (nothing is re-planned), only hitting the ground does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import jit
from ..perception.landmarks import Landmarks
from ..planning import bezier as bz
from ..planning.problem import Features
from ..planning.trajectory import Trajectory
from ..validation import check_positive
from ..vehicles.state import HoverGoal
from ..world.render import Renderer
from .mpc import landmark_view_jit
from .rendered import pose_in_world, sense_rendered
from .replanner import Replanner
from .types import MPCOptions, Scenario, TrialRecord, check_trial_inputs

__all__ = ["run_tracking_trial"]


@jit(static_argnames=("num_steps", "dt", "noise", "gains"))
def _track(state, plan: Trajectory, key, *, num_steps: int, dt: float, noise: float, gains):
    vehicle = plan.vehicle
    times = dt * jnp.arange(num_steps, dtype=state.position.dtype)
    refs = bz.evaluate_held(plan.control_points, times, plan.t_f, vehicle.flat_order)
    refs = jnp.moveaxis(refs, 0, 1)
    forces = noise * jax.random.normal(key, (num_steps, 3), state.position.dtype)

    def step(x, inputs):
        ref, fk = inputs
        u = vehicle.tracking_control(x, ref, gains)
        x1 = vehicle.step(x, jnp.stack([u, u, u]), dt, fk)
        return x1, (x1.position, x1.rotation, u)

    _, (pos, rot, u) = jax.lax.scan(step, state, (refs, forces))
    return pos, rot, u


def run_tracking_trial(
    scenario: Scenario,
    renderer: Renderer,
    goal_features,
    landmarks: Landmarks,
    t_f: float,
    weights,
    seed: int,
    *,
    fidelity: str = "rendered",
    method: str = "ovs",
    options: MPCOptions | None = None,
    detector: str = "sift",
    max_features: int | None = 1000,
    gains=None,
) -> TrialRecord:
    """One plan-once-and-track trial (paper §IV): see the module doc. ``gains`` go to
    the vehicle's tracking controller (None: its defaults, for the quadrotor
    :class:`~ovs_jax.vehicles.quadrotor.TrackingGains`).

    Returns:
      :class:`~ovs_jax.simulation.TrialRecord` (``plan_positions`` holds the one plan).
    """
    options = MPCOptions() if options is None else options
    check_positive(t_f, "t_f")
    lm_pts, lm_pix = check_trial_inputs(scenario, landmarks, weights)
    if fidelity not in ("rendered", "ideal"):
        raise ValueError(f"fidelity must be 'rendered' or 'ideal', got {fidelity!r}")
    camera, vehicle = scenario.camera, scenario.vehicle
    dtype = jnp.result_type(float)
    state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), scenario.start)
    goal_true = np.asarray(scenario.goal.position, float)

    def sense(p, r, i):
        """(authors' error, inliers, GT view) at a pose."""
        seen = landmark_view_jit(
            camera, lm_pts, lm_pix, jnp.asarray(p, dtype), jnp.asarray(r, dtype)
        )
        if fidelity == "ideal":
            return float(seen.error), int(seen.count), seen, None
        _, pose, err = sense_rendered(
            renderer,
            p,
            r,
            goal_features,
            camera,
            detector=detector,
            max_features=max_features,
            min_inliers=options.min_features,
            seed=int(seed) * 100_003 + i,
        )
        return err, pose.num_inliers, seen, pose

    p0, r0 = np.asarray(state.position), np.asarray(state.rotation)
    err0, n0, seen0, pose0 = sense(p0, r0, 0)
    base = dict(
        method=method,
        fidelity=fidelity,
        t_f=float(t_f),
        s_nom=scenario.distance / float(t_f),
        seed=int(seed),
        goal_position=goal_true,
    )
    if fidelity == "ideal":
        goal_p, goal_yaw = goal_true, float(scenario.goal.yaw)
        pts, gpix, mask = landmarks.points, landmarks.goal_pixels, np.asarray(seen0.visible, float)
    elif pose0.ok:
        goal_p, goal_yaw, pts, gpix = pose_in_world(pose0, state)
        mask = np.ones(len(pts))
    else:
        return TrialRecord(
            **base,
            replan_times=np.zeros(1),
            pixel_error=np.array([err0]),
            gt_pixel_error=np.array([float(seen0.error)]),
            num_matches=np.array([n0]),
            num_inliers=np.array([n0]),
            num_visible=np.array([int(seen0.count)]),
            plan_positions=np.zeros((0, options.num_segments + 1, 3)),
            times=np.zeros(1),
            positions=p0[None],
            controls=np.zeros((0, vehicle.num_controls)),
            failed=True,
            failure_time=0.0,
            replan_failures=0,
            replan_rotations=r0[None],
            effort=vehicle.effort_metrics(np.zeros((0, vehicle.num_controls))),
        )
    replanner = Replanner(vehicle, camera, weights, options, max_features=mask.shape[0], lean=True)
    plan = replanner.plan(state, HoverGoal(goal_p, goal_yaw), Features(pts, gpix, mask), t_f)
    s = options.steps_per_replan
    n_rep = options.num_replans(t_f)
    pos, rot, u = _track(
        state,
        plan,
        jax.random.PRNGKey(int(seed)),
        num_steps=s * (n_rep - 1),
        dt=options.control_period,
        noise=float(options.force_noise_std),
        gains=gains,
    )
    pos, rot, u = np.asarray(pos), np.asarray(rot), np.asarray(u)
    positions = np.concatenate([p0[None], pos])
    rotations = np.concatenate([r0[None], rot])
    low = np.nonzero(positions[:, 2] < options.ground_clearance)[0]
    failed = low.size > 0
    end = int(low[0]) if failed else positions.shape[0] - 1
    rec = dict(t=[], err=[], gt=[], n=[], vis=[])
    for i in range(0, end // s + 1):
        k = i * s
        err, n, seen, _ = (
            (err0, n0, seen0, None) if i == 0 else sense(positions[k], rotations[k], i)
        )
        rec["t"].append(k * options.control_period)
        rec["err"].append(err)
        rec["gt"].append(float(seen.error))
        rec["n"].append(n)
        rec["vis"].append(int(seen.count))
    return TrialRecord(
        **base,
        replan_times=np.asarray(rec["t"]),
        pixel_error=np.asarray(rec["err"]),
        gt_pixel_error=np.asarray(rec["gt"]),
        num_matches=np.asarray(rec["n"], int),
        num_inliers=np.asarray(rec["n"], int),
        num_visible=np.asarray(rec["vis"], int),
        plan_positions=np.asarray(plan.position)[None],
        times=options.control_period * np.arange(end + 1),
        positions=positions[: end + 1],
        controls=u[:end],
        failed=failed,
        failure_time=end * options.control_period if failed else None,
        replan_failures=0,
        replan_rotations=rotations[: end + 1 : s],
        effort=vehicle.effort_metrics(u[:end]),
    )

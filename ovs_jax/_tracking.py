"""Plan once, then track: the paper's §IV experiment in simulation.

The trajectory is optimized once at the start (goal pose from the start image,
OVS or PBVS) and then tracked at 500 Hz, with the same force noise as the MPC
study, by a velocity controller with position feedback around the plan:

    v_cmd = v_r + k_p (p_r - p),        a_cmd = a_r + k_v (v_cmd - v),
    f = m (a_cmd - g),  T = f · R e_3,  R_d = R(f, γ_r)  (the flatness attitude map),
    τ = J (-k_R e_R - k_ω (ω - ω_r)) - Jω × ω,   e_R = ½ vee(R_dᵀ R - Rᵀ R_d),

(a geometric attitude controller; ``ω̇ = -k_R e_R - k_ω (ω - ω_r)``). The image
error is evaluated at 10 Hz along the flown path (rendered: features + RANSAC as
in the MPC study; ideal: landmark projections); losing the features does not
stop the vehicle here (nothing is re-planned), only hitting the ground does.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _bezier as bz
from ._closed_loop import (
    Landmarks,
    MPCOptions,
    Renderer,
    Scenario,
    TrialRecord,
    _landmark_view_jit,
    check_trial_inputs,
    plan_from_host,
    pose_in_world,
    sense_rendered,
)
from ._cost import Weights
from ._quadrotor import flat_to_state_and_controls, rk4_step, rotation_from_flat
from ._rotations import vee
from ._trajectory import FLAT_ORDER, Trajectory
from ._validation import check_positive


@dataclasses.dataclass(frozen=True)
class TrackingGains:
    """Gains of the tracking controller [1/s, 1/s, 1/s², 1/s]."""

    position: float = 2.0
    velocity: float = 4.0
    attitude: float = 150.0
    rate: float = 25.0


def tracking_control(state, ref_flat, params, gains: TrackingGains):
    """Controls ``u = (τ, T)`` ``(4,)`` that track the flat reference ``ref_flat``
    ``(5, 4)`` (derivatives 0..4 of x, y, z, γ at the current time) from ``state``
    (see module doc). Pure and jittable."""
    ref_state, _, _ = flat_to_state_and_controls(ref_flat, params)
    p, v, r, w = state.position, state.velocity, state.rotation, state.angular_velocity
    v_cmd = ref_flat[1, :3] + gains.position * (ref_flat[0, :3] - p)
    a_cmd = ref_flat[2, :3] + gains.velocity * (v_cmd - v)
    f = params.mass * (a_cmd - params.gravity_vector)
    thrust = jnp.maximum(jnp.dot(f, r[:, 2]), 0.0)
    r_d = rotation_from_flat(f / params.mass, ref_flat[0, 3])
    e_r = 0.5 * vee(r_d.T @ r - r.T @ r_d)
    j = jnp.asarray(params.inertia)
    w_dot = -gains.attitude * e_r - gains.rate * (w - ref_state.angular_velocity)
    tau = j @ w_dot - jnp.cross(j @ w, w)
    return jnp.concatenate([tau, thrust[None]])


@functools.partial(jax.jit, static_argnames=("num_steps", "dt", "noise", "gains"))
def _track(state, plan: Trajectory, key, *, num_steps: int, dt: float, noise: float, gains):
    times = dt * jnp.arange(num_steps, dtype=state.position.dtype)
    refs = jnp.moveaxis(bz.evaluate_held(plan.control_points, times, plan.t_f, FLAT_ORDER), 0, 1)
    forces = noise * jax.random.normal(key, (num_steps, 3), state.position.dtype)

    def step(x, inputs):
        ref, fk = inputs
        u = tracking_control(x, ref, plan.params, gains)
        x1 = rk4_step(x, jnp.stack([u, u, u]), dt, plan.params, fk)
        return x1, (x1.position, x1.rotation, u)

    _, (pos, rot, u) = jax.lax.scan(step, state, (refs, forces))
    return pos, rot, u


def run_tracking_trial(
    scenario: Scenario,
    renderer: Renderer,
    goal_features,
    landmarks: Landmarks,
    t_f: float,
    weights: Weights,
    seed: int,
    *,
    fidelity: str = "rendered",
    method: str = "ovs",
    options: MPCOptions | None = None,
    detector: str = "sift",
    max_features: int | None = 1000,
    gains: TrackingGains | None = None,
) -> TrialRecord:
    """One plan-once-and-track trial (paper §IV): see the module doc.

    Returns:
      :class:`~ovs_jax._closed_loop.TrialRecord` (``plan_positions`` holds the one plan).
    """
    options = MPCOptions() if options is None else options
    gains = TrackingGains() if gains is None else gains
    check_positive(t_f, "t_f")
    lm_pts, lm_pix = check_trial_inputs(scenario, landmarks, weights)
    if fidelity not in ("rendered", "ideal"):
        raise ValueError(f"fidelity must be 'rendered' or 'ideal', got {fidelity!r}")
    camera, params = scenario.camera, scenario.params
    dtype = jnp.result_type(float)
    state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), scenario.start)
    goal_true = np.asarray(scenario.goal.position, float)

    def sense(p, r, i):
        """(authors' error, inliers, GT view) at a pose."""
        seen = _landmark_view_jit(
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
            thrust=np.zeros(0),
            torque=np.zeros((0, 3)),
            failed=True,
            failure_time=0.0,
            replan_failures=0,
            replan_rotations=r0[None],
        )
    plan = plan_from_host(
        state,
        goal_p,
        goal_yaw,
        pts,
        gpix,
        mask,
        camera,
        t_f,
        weights,
        params,
        None,
        0.0,
        options,
    )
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
        thrust=u[:end, 3],
        torque=u[:end, :3],
        failed=failed,
        failure_time=end * options.control_period if failed else None,
        replan_failures=0,
        replan_rotations=rotations[: end + 1 : s],
    )

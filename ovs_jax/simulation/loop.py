"""The closed loop, once for every fidelity and controller.

A trial is a sequence of frames at the re-plan rate (10 Hz). At frame ``i`` (time
``t = i Δt``) the vehicle is measured — in ideal fidelity from the landmarks' true
projections (:mod:`.ideal_loop`), in rendered fidelity from a rendered image, OpenCV
features and the RANSAC PnP (:mod:`.rendered`) — and the measurement is packed as a
:class:`Frame`. :func:`loop_step`, one pure and jittable function, then holds every
rule of the loop:

* **stop**: the trial stops when the vehicle is within ``goal_tolerance`` of the goal
  and slower than ``speed_tolerance`` (for controllers that stop at the goal), or at
  ``t_f + margin``;
* **fail**: it fails when fewer than ``min_features`` features are measured (RANSAC
  inliers when rendered, landmarks in view when ideal; for controllers that need
  them), when the altitude drops below ``ground_clearance`` or the state is not
  finite, or when the controller has no plan to fly at all (docs/design.md §6);
* **act**: otherwise the controller (:mod:`.controllers`: the MPC re-planner for OVS
  and PBVS, IBVS, plan-once-and-track) acts for one period; a re-plan that is not ok
  keeps the last good plan (the controller's rule, reported as the frame's ``ok``).

The step returns the next :class:`LoopState` and the frame's :class:`FrameRow`;
:func:`trial_record` builds the :class:`~ovs_jax.simulation.TrialRecord` of a trial
from its rows, whichever fidelity produced them.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..planning.problem import Features
from ..vehicles.state import HoverGoal, State
from .mpc import Sensed, stop_flags, tree_where
from .types import MPCOptions, TrialRecord

__all__ = [
    "STOP_REASONS",
    "Frame",
    "FrameRow",
    "LoopState",
    "TrialScene",
    "TrialTrace",
    "loop_step",
    "start_loop",
    "trial_record",
]

STOP_REASONS = (None, "converged", "timeout", "failed")
"""``FrameRow.stop`` codes: 0 the vehicle flies on, 1 converged at the goal, 2 timed
out at ``t_f + margin``, 3 failed."""


class TrialScene(NamedTuple):
    """What every frame of a trial (and every trial of a batch) shares."""

    start: State
    goal: HoverGoal  # the true goal (stop rule; the controller measures its own)
    points: jax.Array  # (M, 3) goal-image landmarks (world)
    goal_pixels: jax.Array  # (M, 2) their goal-image pixels
    camera: Camera  # the true camera
    vehicle: Any
    # a moving target's true motion (TargetMotion from t = 0; points and goal are where
    # it carries them at t = 0), or None: a static scene. Only the measurement reads it.
    target: Any = None


class Frame(NamedTuple):
    """One frame's measurement, as every controller reads it (no batch dims; K feature
    slots, padded ones masked).

    ``goal``: the estimated goal pose in W; ``features``: the planner's features (points
    in W, goal pixels, mask); ``pixels (K, 2)``, ``depth (K,)``, ``goal_pixels (K, 2)``,
    ``mask (K,)``: the measured current pixels, their depths along the optical axis,
    their goal pixels and which slots hold one (IBVS); ``pose_ok``: a goal pose was
    estimated; ``count``: the features the failure rule counts; ``error``: the measured
    image error ``mean_i |ũ_i - p*_i|`` (NaN without features); ``matches``: ratio-test
    matches (ideal: landmarks in view); ``truth``: the landmarks in the true camera
    (ground-truth error, landmarks in view)."""

    goal: HoverGoal
    features: Features
    pixels: jax.Array
    depth: jax.Array
    goal_pixels: jax.Array
    mask: jax.Array
    pose_ok: jax.Array
    count: jax.Array
    error: jax.Array
    matches: jax.Array
    truth: Sensed


class LoopState(NamedTuple):
    """The loop between frames: frame index, true vehicle state, the controller's carry,
    whether the trial is still flying, whether (and when) it failed."""

    index: jax.Array  # () int32
    state: State
    control: Any
    active: jax.Array  # () bool
    failed: jax.Array  # () bool
    failure_time: jax.Array  # () NaN unless failed


class FrameRow(NamedTuple):
    """What a frame records (leading dims of a stacked trace: trials, frames)."""

    time: jax.Array  # () frame time [s]
    flying: jax.Array  # () the vehicle flew the period after this frame
    error: jax.Array  # () measured image error (NaN past the stop or without features)
    gt_error: jax.Array  # () ground-truth image error (NaN past the stop)
    count: jax.Array  # () features the failure rule counted
    matches: jax.Array  # () ratio-test matches (ideal: landmarks in view)
    visible: jax.Array  # () landmarks in the true view
    positions: jax.Array  # (S, 3) flown positions after each control step
    controls: jax.Array  # (S, n_u) applied controls
    plan: jax.Array  # the controller's row (MPC: the plan's (N+1, 3) positions)
    ok: jax.Array  # () the controller's update succeeded (a re-plan was ok)
    rotation: jax.Array  # (3, 3) attitude at the frame
    stop: jax.Array  # () int32 code of STOP_REASONS
    status: jax.Array  # () int32 the re-plan's SolverStatus (-1: no solve)


class TrialTrace(NamedTuple):
    """A trial's stacked rows (leading dims: trials, frames) and its outcome."""

    rows: FrameRow
    failed: jax.Array
    failure_time: jax.Array
    final_position: jax.Array
    start_position: jax.Array


def start_loop(control, fixed: TrialScene) -> LoopState:
    """The loop at frame 0: the scene's start state and the controller's first carry
    ``control`` (``controller.start``: for the MPC the cold plan from the frame-0
    measurement). Pure and jittable."""
    return LoopState(
        jnp.asarray(0, jnp.int32),
        fixed.start,
        control,
        jnp.asarray(True),
        jnp.asarray(False),
        jnp.full((), jnp.nan, fixed.points.dtype),
    )


def loop_step(
    loop: LoopState,
    frame: Frame,
    controller,
    t_f,
    key,
    fixed: TrialScene,
    camera: Camera,
    options: MPCOptions,
) -> tuple[LoopState, FrameRow]:
    """One frame of the closed loop (module doc): the stop and failure rules on the
    state at ``t = i Δt`` and the measurement ``frame``, then the controller's act
    (``controller.act``) for one period; ``key`` is the trial's seed (the controller
    folds in the frame index). A loop that is no longer active stays where it is (its
    rows keep ``flying`` False). Pure and jittable; ``options`` and the controller's
    static attributes (``fails_without_features``, ``stops_at_goal``) are static.

    Returns:
      ``(next LoopState, FrameRow)``.
    """
    i, state, active = loop.index, loop.state, loop.active
    t = i * options.replan_period
    near, timeout, crashed = stop_flags(state, fixed.goal.position, t, t_f, options)
    if not controller.stops_at_goal:
        near = jnp.zeros_like(near)
    lost = frame.count < options.min_features
    if not controller.fails_without_features:
        lost = jnp.zeros_like(lost)
    control, flight, plan_row, ok, status = controller.act(
        loop.control, state, frame, i, t, t_f, key, fixed, camera
    )
    fail_now = active & (lost | crashed)
    stopping = fail_now | near | timeout
    no_plan = active & ~stopping & ~controller.can_fly(control)
    fail_now = fail_now | no_plan
    flying = active & ~(stopping | no_plan)
    nan = jnp.full((), jnp.nan, frame.error.dtype)
    reason = jnp.where(fail_now, 3, jnp.where(near, 1, jnp.where(timeout, 2, 0)))
    row = FrameRow(
        t,
        flying,
        jnp.where(active, frame.error, nan),
        jnp.where(active, frame.truth.error, nan),
        frame.count.astype(jnp.int32),
        frame.matches.astype(jnp.int32),
        frame.truth.count.astype(jnp.int32),
        flight.positions,
        flight.controls,
        plan_row,
        ok,
        state.rotation,
        jnp.where(active, reason, 0).astype(jnp.int32),
        jnp.asarray(status, jnp.int32),
    )
    nxt = LoopState(
        i + 1,
        tree_where(flying, flight.state, state),
        control,
        flying,
        loop.failed | fail_now,
        jnp.where(fail_now, t, loop.failure_time),
    )
    return nxt, row


def trial_record(
    rows: FrameRow,
    failed: bool,
    failure_time,
    start_position,
    *,
    method: str,
    fidelity: str,
    t_f: float,
    seed: int,
    scenario,
    options: MPCOptions,
    plans: str = "each",
) -> TrialRecord:
    """The :class:`~ovs_jax.simulation.TrialRecord` of one trial from its rows (host
    arrays, leading dim: frames; rows past the stop are dropped). ``plans``: what the
    controller's rows hold (its ``records_plans``): ``"each"`` a plan ``(N+1, 3)`` per
    flown frame (MPC), ``"first"`` one plan flown throughout (plan once and track),
    ``"none"`` nothing planned (IBVS)."""
    flying = np.asarray(rows.flying, bool)
    n_fly = int(flying.sum())  # flying frames are a prefix
    n_rep = min(n_fly + 1, flying.size)  # the flying frames and the one it stopped at
    controls = np.asarray(rows.controls[:n_fly])
    controls = controls.reshape(-1, controls.shape[-1])
    positions = np.concatenate(
        [np.asarray(start_position)[None], np.asarray(rows.positions[:n_fly]).reshape(-1, 3)]
    )
    if plans not in ("each", "first", "none"):
        raise ValueError(f"plans must be 'each', 'first' or 'none', got {plans!r}")
    plan_rows = {
        "each": np.asarray(rows.plan[:n_fly]),
        "first": np.asarray(rows.plan[:1]),
        "none": np.zeros((0, options.num_segments + 1, 3)),
    }[plans]
    return TrialRecord(
        method=method,
        fidelity=fidelity,
        t_f=float(t_f),
        s_nom=scenario.distance / float(t_f),
        seed=int(seed),
        replan_times=np.asarray(rows.time[:n_rep], float),
        pixel_error=np.asarray(rows.error[:n_rep], float),
        gt_pixel_error=np.asarray(rows.gt_error[:n_rep], float),
        num_matches=np.asarray(rows.matches[:n_rep], int),
        num_inliers=np.asarray(rows.count[:n_rep], int),
        num_visible=np.asarray(rows.visible[:n_rep], int),
        plan_positions=plan_rows.reshape(-1, options.num_segments + 1, 3),
        times=options.control_period * np.arange(n_fly * options.steps_per_replan + 1),
        positions=positions,
        controls=controls,
        failed=bool(failed),
        failure_time=float(failure_time) if failed else None,
        replan_failures=int((~np.asarray(rows.ok[:n_fly], bool)).sum()),
        replan_status=np.asarray(rows.status[:n_fly], int),
        replan_ok=np.asarray(rows.ok[:n_fly], bool),
        goal_position=np.asarray(scenario.goal.position, float),
        replan_rotations=np.asarray(rows.rotation[:n_rep]),
        effort=scenario.vehicle.effort_metrics(controls),
    )

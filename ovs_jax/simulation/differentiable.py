"""A whole closed-loop trial as a differentiable function of its parameters.

:func:`closed_loop_objective` runs one ideal-fidelity trial (no batch dims) for a
fixed number of frames — a ``lax.scan`` over :func:`~ovs_jax.simulation.loop.loop_step`,
each frame under ``jax.checkpoint`` so that reverse mode stores one loop state per
frame and recomputes the frame's inside — and returns a scalar objective of the
flight. ``jax.grad`` of it differentiates, with respect to the :class:`LoopParams`
(the cost weights, the horizon floor, the vehicle's parameters, the IBVS gains):

* every re-plan by the rule ``options.gradient`` names (``MPCOptions``): unrolled
  through the iterations that ran (:func:`~ovs_jax.planning.implicit.unrolled_weights`:
  the loop as it flies, real-time re-plans included) or the implicit rule at the
  optimum (:func:`~ovs_jax.planning.implicit.optimal_weights`), through the plan's
  dependence on the state, the measured goal and features, and the previous plan
  (the start derivatives it fixes);
* the flight (RK4 under the trial's fixed force noise), the measurement (the
  landmarks' projections) and the objective by ordinary AD.

The implicit rule is the derivative of the *converged* plan: differentiate a trial
flown with :func:`tight_options` (re-plans to convergence, polished by exact Newton
steps), whose forward value is then the function the gradient belongs to. The
unrolled rule is exact for the loop's own settings.

The objective (:class:`ClosedLoopObjective`) is

    J = c_img · (1/R) Σ_i e_i  +  c_eff · (1/R) Σ_i 1[flying_i] (1/S) Σ_k ‖u_ik − u_rest‖²
        + c_goal · ‖p(R Δt) − p_f‖

with ``e_i`` the ground-truth image error ``mean_{j in view} ‖π(P_j; x_i) − p*_j‖`` [px]
at frame i (0 where no landmark is in view), ``u_ik`` the applied controls,
``u_rest`` the vehicle's controls at rest and ``p(R Δt) − p_f`` the position error
at the end of the R frames (the arrival term: without it a controller that hovers
short of the goal scores well on image error and effort). A trial that fails (the loop's rule) has
``J = c_fail``, a constant: its gradient is zero, and :class:`ClosedLoopValue` says
it failed. The discrete events (a landmark entering or leaving the view, the stop
and failure rules) make J piecewise smooth; the gradient is that of the piece the
trial is on.

**Failure margins** (``ClosedLoopObjective.margins``, :class:`FailureMargins`; off by
default). Near failure, and in a failed trial up to its failing frame, a smooth
surrogate of the failure rules is added to J, success or not:

    J += c_m · (1/R) Σ_i a_i Σ_r h(m_ri / b_r),    h(x) = max(0, 1 − x)²

with ``a_i`` whether the loop is still active at frame i (the failing frame
included) and three margins, each against its buffer ``b_r``: the soft count of
landmarks in view over the failure rule's ``min_features``, ``ñ − n_min`` with
``ñ = Σ_j σ(d_j / s) σ((z_j − z_near) / s_z)`` (``d_j`` the pixel distance of landmark
j's projection inside the image border, ``z_j`` its depth, ``s`` = 2 px, ``s_z`` =
5 cm); the altitude over the ground clearance, ``z − z_clear``; the tilt under
``θ_max``, ``cos θ − cos θ_max`` (``cos θ = R_33``; the tilt is not a failure rule, it
keeps the quadrotor's attitude where its camera keeps the scene). ``h`` is 0 beyond
a buffer (J unchanged away from failure) and C¹, so a trial close to failing — or
failed — has a gradient that points away from it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..geometry.camera import Camera, project_points_smooth, world_to_camera
from ..planning.implicit import DIFFERENTIATION_POLISH
from ..servoing.ibvs import floored_norm
from ..validation import check_int, check_positive
from .controllers import controller_for
from .ideal_loop import first_frame, measure_frame
from .loop import TrialScene, loop_step, start_loop
from .mpc import VIEW_NEAR
from .sensing import image_error, planner_camera
from .types import MPCOptions

__all__ = [
    "DIFFERENTIABLE_METHODS",
    "ClosedLoopObjective",
    "ClosedLoopValue",
    "FailureMargins",
    "LoopParams",
    "closed_loop_objective",
    "rest_controls",
    "tight_options",
]

DIFFERENTIABLE_METHODS = ("mpc", "ibvs")
"""The controllers a differentiable trial flies: the MPC re-planner (OVS, PBVS by
their weights) and IBVS."""


class LoopParams(NamedTuple):
    """What a differentiable trial is differentiated with respect to (a pytree).

    Attributes:
      weights: the MPC's cost weights (OVS, PBVS); ignored by IBVS.
      gains: the IBVS :class:`~ovs_jax.servoing.IBVSGains`; ignored by the MPC.
      min_horizon: the re-plans' horizon floor [s] ``()`` (the MPC option that is
        continuous: ``horizon = max(t_f − t, min_horizon)``); None: the options'.
      vehicle: the vehicle's parameters (its pytree leaves: for the quadrotor mass
        and inertia), planned with and flown; None: the scene's.
    """

    weights: Any = None
    gains: Any = None
    min_horizon: Any = None
    vehicle: Any = None


@dataclasses.dataclass(frozen=True)
class ClosedLoopObjective:
    """The mix of the closed-loop objective J (module doc; static).

    Attributes:
      image: ``c_img`` per px of mean ground-truth image error.
      effort: ``c_eff`` per unit of mean squared control deviation from rest (the
        quadrotor's controls: τ [N·m] and T [N]).
      failure: ``c_fail``, the objective of a failed trial [in J's units].
      goal: ``c_goal`` per m of the position error at the end of the frames flown
        (fly the trial to its t_f for it to measure arrival).
    """

    image: float = 1.0
    effort: float = 1.0
    failure: float = 1000.0
    goal: float = 100.0
    margins: FailureMargins | None = None

    def __post_init__(self):
        for name in ("image", "effort", "failure", "goal"):
            check_positive(getattr(self, name), f"ClosedLoopObjective.{name}", allow_zero=True)
        if self.margins is not None and not isinstance(self.margins, FailureMargins):
            raise TypeError(
                "ClosedLoopObjective.margins must be a FailureMargins or None, got "
                f"{type(self.margins).__name__}"
            )


@dataclasses.dataclass(frozen=True)
class FailureMargins:
    """The failure rules' smooth surrogate in the closed-loop objective (module doc,
    "Failure margins"; static).

    Attributes:
      weight: ``c_m`` per unit of the frames' mean summed hinge penalty [J's units]
        (1000, the default ``c_fail``: a trial flown at the failure boundary from start
        to end costs as much again as failing).
      features: ``b_n``, the buffer of landmarks in view above ``min_features``.
      ground: ``b_z`` [m], the buffer of altitude above the ground clearance.
      max_tilt: ``θ_max`` [rad], the tilt the margin is measured to (0 < θ_max < π/2).
      tilt: ``b_θ`` [rad], the buffer below ``θ_max`` where the tilt margin starts
        (its cosine buffer is ``cos(θ_max − b_θ) − cos θ_max``; 0 < b_θ ≤ θ_max).
    """

    weight: float = 1000.0
    features: float = 8.0
    ground: float = 0.5
    max_tilt: float = math.radians(60.0)
    tilt: float = math.radians(15.0)

    def __post_init__(self):
        check_positive(self.weight, "FailureMargins.weight", allow_zero=True)
        for name in ("features", "ground", "max_tilt", "tilt"):
            check_positive(getattr(self, name), f"FailureMargins.{name}")
        if not self.max_tilt < math.pi / 2 or not self.tilt <= self.max_tilt:
            raise ValueError(
                "FailureMargins needs 0 < tilt <= max_tilt < pi/2 [rad], got max_tilt "
                f"{self.max_tilt}, tilt {self.tilt}"
            )

    def penalty(self, state, points, camera: Camera, options: MPCOptions) -> jax.Array:
        """``Σ_r h(m_r / b_r)`` ``()`` at one frame: the three margins (module doc) of
        ``state`` (position (3,), rotation (3, 3)) seen with ``camera`` looking at the
        landmarks ``points (M, 3)``, the failure rule's ``options.min_features`` and
        ``options.ground_clearance``. Smooth (C¹) and finite for any finite state."""
        soft_count = jnp.sum(soft_visibility(camera, points, state.position, state.rotation))
        cos_tilt = state.rotation[2, 2]
        cos_max = math.cos(self.max_tilt)
        margins = (
            (soft_count - options.min_features) / self.features,
            (state.position[2] - options.ground_clearance) / self.ground,
            (cos_tilt - cos_max) / (math.cos(self.max_tilt - self.tilt) - cos_max),
        )
        return sum(jnp.square(jax.nn.relu(1.0 - m)) for m in margins)


MARGIN_PIXELS, MARGIN_DEPTH = 2.0, 0.05
"""The soft count's scales: ``s`` [px] of the image-border distance and ``s_z`` [m] of
the depth beyond the near plane (:func:`soft_visibility`)."""


def soft_visibility(camera: Camera, points, position, rotation) -> jax.Array:
    """``σ(d_j / s) σ((z_j − z_near) / s_z)`` ``(M,)`` in (0, 1): a smooth in-view
    indicator of the landmarks ``points (M, 3)`` from the body pose (``position (3,)``,
    ``rotation (3, 3)``), ``d_j = min(u + ½, W − ½ − u, v + ½, H − ½ − v)`` the signed
    pixel distance of the projection inside the image border (the guarded projection
    :func:`~ovs_jax.geometry.camera.project_points_smooth`: finite behind the camera),
    ``z_j`` the depth, ``z_near`` the true view's near plane
    (:data:`~ovs_jax.simulation.mpc.VIEW_NEAR`), ``s``, ``s_z`` = :data:`MARGIN_PIXELS`,
    :data:`MARGIN_DEPTH`."""
    pix = project_points_smooth(camera, points, position, rotation)
    depth = world_to_camera(points, position, rotation, camera)[:, 2]
    u, v = pix[:, 0], pix[:, 1]
    inside = jnp.minimum(
        jnp.minimum(u + 0.5, camera.width - 0.5 - u), jnp.minimum(v + 0.5, camera.height - 0.5 - v)
    )
    return jax.nn.sigmoid(inside / MARGIN_PIXELS) * jax.nn.sigmoid(
        (depth - VIEW_NEAR) / MARGIN_DEPTH
    )


class ClosedLoopValue(NamedTuple):
    """The objective's parts (``()`` each): ``image_error`` [px] and ``effort`` (the
    two means of J), ``failed`` and ``failure_time`` [s] (NaN unless failed), the
    ``final_error`` ``‖p(R Δt) − p_f‖`` [m], the frames ``flown`` and the failure
    ``margin`` term ``(1/R) Σ_i a_i Σ_r h(m_ri / b_r)`` before its weight (0 without
    :class:`FailureMargins`)."""

    image_error: jax.Array
    effort: jax.Array
    failed: jax.Array
    failure_time: jax.Array
    final_error: jax.Array
    flown: jax.Array
    margin: jax.Array


def tight_options(options: MPCOptions | None = None) -> MPCOptions:
    """``options`` (default :class:`~ovs_jax.MPCOptions`) with the re-plans of a
    trial whose gradient is checked or followed: every warm re-plan iterates to
    convergence (``realtime_iterations=None``) in float64 (``warm_image_precision``),
    to ``rtol`` ≤ 1e-10 within ≥ 30 iterations, then ≥ 3 exact-Newton steps
    (``polish_iterations``), so that the forward run is the function whose derivative
    the implicit rule returns. With the loop's rtol (1e-3), 10 warm iterations and 2
    Newton steps, the 3 s paper-size trial's gradient missed central differences by
    25–500 % (the solves stop short of the optimum the rule assumes); with these, by
    ≤ 1e-4 (``benchmarks/closed_loop_gradient.py``)."""
    options = MPCOptions() if options is None else options
    return options.replace(
        realtime_iterations=None,
        warm_image_precision="float64",
        rtol=min(options.rtol, TIGHT_RTOL),
        warm_iterations=max(options.warm_iterations, TIGHT_ITERATIONS),
        polish_iterations=max(options.polish_iterations, TIGHT_POLISH, DIFFERENTIATION_POLISH),
    )


TIGHT_RTOL, TIGHT_ITERATIONS, TIGHT_POLISH = 1e-10, 30, 3
""":func:`tight_options`' solver settings: relative tolerance, warm iterations, Newton
polishing steps (≥ the implicit rule's own
:data:`~ovs_jax.planning.implicit.DIFFERENTIATION_POLISH`)."""


def rest_controls(vehicle, dtype=jnp.float64) -> jax.Array:
    """``u_rest (n_u,)``: the vehicle's controls at rest (flat outputs constant; for
    the quadrotor ``(0, 0, 0, m g)``), from its flatness map."""
    flat = jnp.zeros((vehicle.flat_order + 1, vehicle.flat_dim), dtype)
    return vehicle.flat_to_state_and_controls(flat)[1]


def _controller(method: str, params: LoopParams, options: MPCOptions):
    """The loop's controller of ``method`` (:func:`~ovs_jax.simulation.controllers.controller_for`)
    flying ``params``: the MPC with its (possibly traced) horizon floor, or IBVS."""
    if method not in DIFFERENTIABLE_METHODS:
        raise ValueError(f"method must be one of {DIFFERENTIABLE_METHODS}, got {method!r}")
    if method == "ibvs":
        return controller_for("ibvs", params.gains, options)
    if params.weights is None:
        raise ValueError("an MPC trial differentiates its weights: LoopParams.weights is None")
    return controller_for("mpc", params.weights, options)._replace(min_horizon=params.min_horizon)


def closed_loop_objective(
    params: LoopParams,
    t_f,
    key,
    errors,
    fixed: TrialScene,
    *,
    method: str,
    options: MPCOptions,
    num_frames: int,
    objective: ClosedLoopObjective = ClosedLoopObjective(),
    checkpoint: bool = True,
) -> tuple[jax.Array, ClosedLoopValue]:
    """The closed-loop objective J (module doc) of one ideal trial of ``num_frames``
    frames (``t = 0 .. (R−1) Δt``) and its parts: ``(J (), ClosedLoopValue)``. Pure,
    jittable and differentiable in ``params`` (``jax.value_and_grad(...,
    has_aux=True)``) and ``t_f``; ``method``, ``options``, ``num_frames`` and
    ``objective`` are static.

    Args:
      params: :class:`LoopParams`.
      t_f: ``()`` the trial's final time [s].
      key: the trial's PRNG key (force noise; measurement noise from its stream).
      errors: the measurement :class:`~ovs_jax.simulation.SensorErrors`.
      fixed: the :class:`~ovs_jax.simulation.loop.TrialScene` (a static scene).
      method: ``"mpc"`` or ``"ibvs"``.
      options: the loop's :class:`~ovs_jax.MPCOptions` (:func:`tight_options` for
        gradients that match finite differences).
      num_frames: R, the frames flown (the trial may stop earlier: then the state
        stays where it stopped).
      checkpoint: each frame under ``jax.checkpoint`` (reverse mode stores one loop
        state per frame and recomputes the frame); False stores every frame's
        intermediates instead (faster, memory grows with R and the plan size).
    """
    r = check_int(num_frames, "num_frames", minimum=1)
    if fixed.target is not None:
        raise ValueError("closed_loop_objective flies a static scene (TrialScene.target None)")
    if params.vehicle is not None:
        fixed = fixed._replace(vehicle=params.vehicle)
    ctl = _controller(method, params, options)
    camera = planner_camera(fixed.camera, errors)
    period = options.replan_period
    dtype = fixed.points.dtype
    u_rest = rest_controls(fixed.vehicle, dtype)
    carry0 = first_frame(t_f, ctl, key, errors, fixed, period)

    margins = objective.margins

    def frame_cost(loop, _):
        frame = measure_frame(fixed, errors, key, loop.state, loop.index, period)
        seen = frame.truth
        image = image_error(seen.pixels, fixed.goal_pixels, seen.visible, empty=0.0)
        margin = (
            jnp.zeros((), dtype)
            if margins is None
            else jnp.where(
                loop.active, margins.penalty(loop.state, fixed.points, fixed.camera, options), 0.0
            )
        )
        loop, row = loop_step(loop, frame, ctl, t_f, key, fixed, camera, options)
        du = row.controls - u_rest
        effort = jnp.where(row.flying, jnp.mean(jnp.sum(du * du, -1)), 0.0)
        return loop, (image, effort, row.flying, margin)

    body = jax.checkpoint(frame_cost) if checkpoint else frame_cost
    start = start_loop(carry0, fixed)
    loop, (image, effort, flying, margin) = jax.lax.scan(body, start, None, length=r)
    mean_image, mean_effort = jnp.mean(image), jnp.mean(effort)
    final_error = floored_norm(loop.state.position - fixed.goal.position)
    success = (
        objective.image * mean_image + objective.effort * mean_effort + objective.goal * final_error
    )
    value = jnp.where(loop.failed, jnp.asarray(objective.failure, dtype), success)
    mean_margin = jnp.mean(margin)
    if margins is not None:
        value = value + margins.weight * mean_margin
    parts = ClosedLoopValue(
        mean_image,
        mean_effort,
        loop.failed,
        loop.failure_time,
        final_error,
        jnp.sum(flying),
        mean_margin,
    )
    return value, parts

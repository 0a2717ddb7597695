"""Residual blocks of the OVS cost (paper §II-B, DESIGN.md §4).

At every sample k = 0..N (t_k = k t_f / N) the residual stacks

    sqrt(R) (u_k - u_ref)                         control effort, u = (τ_x, τ_y, τ_z, T)
    sqrt(Q_p) (p_k - p_f), sqrt(Q_R) e_R(R_k, R_f) state error to the goal
    sqrt(Q_v) v_k, sqrt(Q_ω) ω_k                   (the goal is at rest)
    sqrt(H w_i) (P(x_k, P_i) - p_i), i = 1..M      image term, w_i = 1/M

and the whole vector is multiplied by sqrt(h), h = t_f/N, so that
``J = ½ hᵀh ≈ ½ ∫ L dt`` (a Riemann sum; the authors multiplied every residual by
the step). PBVS is the same problem with H = 0. ``e_R`` is
:func:`ovs_jax._rotations.rotation_error`. The projection uses the smooth depth
guard of :func:`ovs_jax._camera.smooth_depth`, so points behind or too close to
the camera give a large, finite residual, never inf/NaN.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import Camera, project_points_smooth
from ._quadrotor import QuadrotorParams, _flat_map_single
from ._rotations import rotation_error


def _vec(default):
    return dataclasses.field(default_factory=lambda: np.asarray(default, dtype=float))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
    """Cost weights (all leaves, so they can be traced, vmapped and differentiated).

    Defaults are the authors' values (DESIGN.md §4): R = diag(3e4, 3e4, 3e4, 0.8)
    on (τ_x, τ_y, τ_z, T) with u_ref = 0 (total thrust, not deviation from
    hover); Q on ω = (4, 4, 10) and on v = 0.1; zero on position and attitude
    (the boundary conditions pin the goal); image weight H = 0.01.

    Attributes:
      control: ``(4,)`` diagonal R.
      control_reference: ``(4,)`` u_ref.
      position: ``(3,)`` Q on p - p_f.
      attitude: ``(3,)`` Q on the attitude error.
      velocity: ``(3,)`` Q on v.
      angular_velocity: ``(3,)`` Q on ω.
      image: scalar H (0 gives PBVS).
    """

    control: jax.Array = _vec([3e4, 3e4, 3e4, 0.8])
    control_reference: jax.Array = _vec([0.0, 0.0, 0.0, 0.0])
    position: jax.Array = _vec([0.0, 0.0, 0.0])
    attitude: jax.Array = _vec([0.0, 0.0, 0.0])
    velocity: jax.Array = _vec([0.1, 0.1, 0.1])
    angular_velocity: jax.Array = _vec([4.0, 4.0, 10.0])
    image: float | jax.Array = 0.01

    def __post_init__(self):
        shapes = dict(control=(4,), control_reference=(4,), position=(3,), attitude=(3,),
                      velocity=(3,), angular_velocity=(3,), image=())
        for name, shape in shapes.items():
            val = getattr(self, name)
            if not _is_value(val):
                continue  # tracer or a JAX placeholder
            arr = np.asarray(val, dtype=float)
            if arr.ndim == 0 and shape != ():
                arr = np.full(shape, float(arr))
            if arr.shape != shape:
                raise ValueError(f"Weights.{name} must have shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise ValueError(f"Weights.{name} must be finite and >= 0, got {arr.tolist()}")
            if name == "control" and np.any(arr <= 0):
                raise ValueError(f"Weights.control must be > 0 (R > 0), got {arr.tolist()}")
            object.__setattr__(self, name, arr if shape != () else float(arr))

    def replace(self, **changes) -> Weights:
        """Copy with some weights changed, e.g. ``weights.replace(image=0.05)``."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def pbvs(cls, **changes) -> Weights:
        """The PBVS weights: the defaults with the image term off (H = 0)."""
        return cls(**{"image": 0.0, **changes})


def _is_value(v) -> bool:
    if isinstance(v, jax.core.Tracer):
        return False
    if isinstance(v, jax.Array):
        return True
    return isinstance(v, int | float | list | tuple | np.ndarray | np.number)


def _sqrt(w):
    return jnp.sqrt(jnp.maximum(w, 0.0))


def sample_residual(
    flat,
    weights: Weights,
    params: QuadrotorParams,
    camera: Camera,
    goal_position,
    goal_rotation,
    points_world,
    goal_pixels,
    feature_weights,
    time_step,
):
    """Residual of one sample.

    Args:
      flat: ``(5, 4)`` flat derivatives at t_k.
      weights, params, camera: see :class:`Weights`, :class:`QuadrotorParams`,
        :class:`Camera`.
      goal_position: ``(3,)``; goal_rotation: ``(3, 3)`` (= Rz(γ_f)).
      points_world: ``(M, 3)`` feature points P_i in the planning frame.
      goal_pixels: ``(M, 2)`` their pixels p_i in the goal image.
      feature_weights: ``(M,)`` w_i (1/M for M equal features; 0 masks a slot).
      time_step: h = t_f/N.

    Returns:
      ``(4 + 12 + 2M,)`` residual.
    """
    p, v, r, w, thrust, torque = _flat_map_single(flat, params)
    u = jnp.concatenate([torque, thrust[None]])
    blocks = [
        _sqrt(weights.control) * (u - weights.control_reference),
        _sqrt(weights.position) * (p - goal_position),
        _sqrt(weights.attitude) * rotation_error(r, goal_rotation),
        _sqrt(weights.velocity) * v,
        _sqrt(weights.angular_velocity) * w,
    ]
    if points_world.shape[0] > 0:
        pix = project_points_smooth(camera, points_world, p, r)
        err = (pix - goal_pixels) * _sqrt(weights.image * feature_weights)[:, None]
        blocks.append(err.reshape(-1))
    return jnp.concatenate(blocks) * jnp.sqrt(time_step)


def mean_pixel_error(camera: Camera, points_world, goal_pixels, feature_weights, position,
                     rotation):
    """Weighted mean image distance ``Σ_i w_i ‖P(x, P_i) - p_i‖ / Σ_i w_i`` [px] of one
    pose (guarded projection; 0 when there are no features)."""
    if points_world.shape[0] == 0:
        return jnp.zeros((), position.dtype)
    pix = project_points_smooth(camera, points_world, position, rotation)
    dist = jnp.linalg.norm(pix - goal_pixels, axis=-1)
    total = jnp.sum(feature_weights)
    return jnp.sum(feature_weights * dist) / jnp.where(total > 0, total, 1.0)

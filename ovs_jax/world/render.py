"""A ray-casting renderer of textured quads in JAX (jitted, vmappable over poses).

For every pixel (u, v) the camera ray in W is ``d = R_WB R_BC K⁻¹ (u, v, 1)``
(its camera-z component is 1, so the ray parameter *is* the depth along the
optical axis). Against quad q (plane normal n, corner o, edges e_u, e_v):

    Z = n·(o - p) / n·d,   (a, b) = G⁻¹ [e_u·r, e_v·r],  r = p + Z d - o,

with G the Gram matrix of (e_u, e_v); the pixel sees the nearest quad with
0 ≤ a, b ≤ 1 and Z > near. Quads are one-sided (visible from the side
``e_u × e_v`` points to); back-facing and out-of-frustum quads are culled. The
texture is sampled bilinearly in the nearest level of a mip pyramid: the level
is ``log2`` of the pixel footprint on the surface in texels,
``Z‖d‖ / (f |cos θ|) / texel``, so features stay stable across distances.
Pixels that hit nothing get the sky colour and depth ``inf``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import DEFAULT_NEAR, Camera
from ..validation import as_float_array, check_rotation
from .scene import Scene, combine_scenes

__all__ = [
    "MAX_RENDER_PIXELS",
    "NO_HIT_DEPTH",
    "Render",
    "Renderer",
    "SceneArrays",
    "move_body",
    "render",
    "render_jit",
    "scene_arrays",
]

NO_HIT_DEPTH = np.inf
"""Depth reported where a pixel's ray hits nothing."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SceneArrays:
    """A :class:`~ovs_jax.world.Scene` as a pytree of JAX arrays (see :func:`scene_arrays`)."""

    origins: jax.Array  # (Q, 3)
    edge_u: jax.Array  # (Q, 3)
    edge_v: jax.Array  # (Q, 3)
    normals: jax.Array  # (Q, 3) unit
    gram_inv: jax.Array  # (Q, 2, 2)
    texture_index: jax.Array  # (Q,) int32
    repeat: jax.Array  # (Q, 2)
    texel_size: jax.Array  # (Q,) metres per level-0 texel
    mip_buffer: jax.Array  # (T * total, 12) uint8 2×2 BGR blocks, all levels, flattened
    sky: jax.Array  # (3,)
    level_sizes: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))
    level_offsets: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))
    texels_per_texture: int = dataclasses.field(metadata=dict(static=True))


def scene_arrays(scene: Scene, dtype=None) -> SceneArrays:
    """Pack a loaded scene for :func:`render` (float64 when x64 is on)."""
    dtype = dtype or jnp.result_type(float)
    u, v = scene.u, scene.v
    n = np.cross(u, v)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    gram = np.stack(
        [
            np.stack([np.sum(u * u, -1), np.sum(u * v, -1)], -1),
            np.stack([np.sum(u * v, -1), np.sum(v * v, -1)], -1),
        ],
        -2,
    )
    sizes = tuple(int(lv.shape[1]) for lv in scene.mip_levels)
    offsets = tuple(int(x) for x in np.cumsum([0] + [s * s for s in sizes[:-1]]))
    total = int(sum(s * s for s in sizes))
    num_tex = scene.mip_levels[0].shape[0]
    # Each texel stores its 2×2 bilinear neighbourhood (itself, right, below, below-right,
    # wrapping at the edges), BGR uint8: one 12-byte gather per lookup instead of four.
    blocks = []
    for lv in scene.mip_levels:
        right = np.roll(lv, -1, axis=2)
        below = np.roll(lv, -1, axis=1)
        both = np.roll(right, -1, axis=1)
        blk = np.concatenate([lv, right, below, both], axis=-1)
        blocks.append(
            np.clip(np.rint(blk * 255.0), 0, 255).astype(np.uint8).reshape(num_tex, -1, 12)
        )
    flat = np.concatenate(blocks, axis=1)
    texel = (
        np.sqrt(
            np.linalg.norm(u, axis=-1)
            / scene.repeat[:, 0]
            * np.linalg.norm(v, axis=-1)
            / scene.repeat[:, 1]
        )
        / sizes[0]
    )
    f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    return SceneArrays(
        f(scene.origins),
        f(u),
        f(v),
        f(n),
        f(np.linalg.inv(gram)),
        jnp.asarray(scene.texture_index, jnp.int32),
        f(scene.repeat),
        f(texel),
        jnp.asarray(flat.reshape(-1, 12)),
        f(scene.sky),
        sizes,
        offsets,
        total,
    )


class Render(NamedTuple):
    """One rendered view (OpenCV layout).

    Attributes:
      bgr: ``(H, W, 3)`` uint8.
      gray: ``(H, W)`` uint8 (``0.114 B + 0.587 G + 0.299 R``, as OpenCV).
      depth: ``(H, W)`` depth along the optical axis [m]; ``inf`` where nothing is hit.
      quad: ``(H, W)`` int32 index of the quad seen (-1: sky).
    """

    bgr: jax.Array
    gray: jax.Array
    depth: jax.Array
    quad: jax.Array


def _sample(scene: SceneArrays, tex, a, b, rep, level):
    """Bilinear lookup in the nearest mip level: ``(P,)`` inputs -> ``(P, 3)`` BGR in [0, 1]."""
    num_levels = len(scene.level_sizes)
    nearest = jnp.clip(jnp.round(level), 0, num_levels - 1).astype(jnp.int32)
    sizes = jnp.asarray(scene.level_sizes, jnp.int32)
    offsets = jnp.asarray(scene.level_offsets, jnp.int32)
    base = tex * scene.texels_per_texture

    def bilinear(lvl):
        size = sizes[lvl]
        sz = size.astype(a.dtype)
        x = a * rep[:, 0] * sz - 0.5
        y = (1.0 - b) * rep[:, 1] * sz - 0.5
        x0, y0 = jnp.floor(x), jnp.floor(y)
        wx, wy = (x - x0)[:, None], (y - y0)[:, None]
        x0i, y0i = x0.astype(jnp.int32), y0.astype(jnp.int32)

        col = jnp.mod(x0i, size)
        row = jnp.mod(y0i, size)
        blk = jnp.take(scene.mip_buffer, base + offsets[lvl] + row * size + col, axis=0)
        blk = blk.astype(a.dtype).reshape(-1, 4, 3) / 255.0
        top = blk[:, 0] * (1 - wx) + blk[:, 1] * wx
        bot = blk[:, 2] * (1 - wx) + blk[:, 3] * wx
        return top * (1 - wy) + bot * wy

    return bilinear(nearest)


def _render_core(scene: SceneArrays, camera: Camera, position, rotation) -> Render:
    h, w = camera.height, camera.width
    dtype = scene.origins.dtype
    camera = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), camera)
    position, rotation = position.astype(dtype), rotation.astype(dtype)
    cols, rows = jnp.meshgrid(jnp.arange(w, dtype=dtype), jnp.arange(h, dtype=dtype))
    rays_c = jnp.stack(
        [(cols - camera.cx) / camera.fx, (rows - camera.cy) / camera.fy, jnp.ones_like(cols)], -1
    ).reshape(-1, 3)
    r_wc = (rotation @ camera.body_to_camera).astype(dtype)

    # Per quad, n·d, e_u·d and e_v·d are affine in the pixel (u, v): c·(u, v, 1) with
    # c = K⁻ᵀ R_WCᵀ x. Evaluating them as such keeps each quad one fused pass.
    kinv = jnp.array(
        [
            [1.0 / camera.fx, 0.0, -camera.cx / camera.fx],
            [0.0, 1.0 / camera.fy, -camera.cy / camera.fy],
            [0.0, 0.0, 1.0],
        ],
        dtype,
    )
    m = r_wc @ kinv  # d = m (u, v, 1)
    uu, vv = cols.reshape(-1), rows.reshape(-1)

    def affine(x):
        c = x @ m
        return c[0] * uu + c[1] * vv + c[2]

    dn = jnp.linalg.norm(rays_c, axis=-1)  # |d| (R_WC is a rotation)
    f_geo = jnp.sqrt(camera.fx * camera.fy)

    def test_quad(best, q):
        best_z, best_q, best_a, best_b, best_lvl = best
        o, eu, ev, n = scene.origins[q], scene.edge_u[q], scene.edge_v[q], scene.normals[q]
        denom = affine(n)
        ok_den = jnp.abs(denom) > 1e-12
        z = jnp.dot(o - position, n) / jnp.where(ok_den, denom, 1.0)
        # (a, b) = G⁻¹ [e_u·r, e_v·r] with r = (p - o) + z d: with g_a = G⁻¹ row 0 applied to
        # (e_u, e_v), a = g_a·(p - o) + z g_a·d, one affine form per coordinate.
        gi = scene.gram_inv[q]
        ga = gi[0, 0] * eu + gi[0, 1] * ev
        gb = gi[1, 0] * eu + gi[1, 1] * ev
        rel_p = position - o
        a = jnp.dot(rel_p, ga) + z * affine(ga)
        b = jnp.dot(rel_p, gb) + z * affine(gb)
        inside = ok_den & (z > DEFAULT_NEAR) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        closer = inside & (z < best_z)
        # Pixel footprint on the surface in texels (its log2 is the mip level).
        foot = z / (jnp.maximum(jnp.abs(denom), 0.05 * dn) * scene.texel_size[q])
        pick = lambda new, old: jnp.where(closer, new, old)  # noqa: E731
        return (
            pick(z, best_z),
            pick(q, best_q),
            pick(a, best_a),
            pick(b, best_b),
            pick(foot, best_lvl),
        )

    corners = jnp.stack(
        [
            scene.origins,
            scene.origins + scene.edge_u,
            scene.origins + scene.edge_v,
            scene.origins + scene.edge_u + scene.edge_v,
        ],
        1,
    )  # (Q, 4, 3)
    corners_c = (corners - position) @ r_wc  # camera frame
    xc, yc, zc = corners_c[..., 0], corners_c[..., 1], corners_c[..., 2]
    # Outside one frustum plane with all four corners -> the quad cannot be seen.
    lo_u, hi_u = (-0.5 - camera.cx) / camera.fx, (w - 0.5 - camera.cx) / camera.fx
    lo_v, hi_v = (-0.5 - camera.cy) / camera.fy, (h - 0.5 - camera.cy) / camera.fy
    culled = (
        jnp.all(zc <= DEFAULT_NEAR, -1)
        | jnp.all(xc < lo_u * zc, -1)
        | jnp.all(xc > hi_u * zc, -1)
        | jnp.all(yc < lo_v * zc, -1)
        | jnp.all(yc > hi_v * zc, -1)
    )

    def hit_quad(best, q):
        # Quads are one-sided (seen from the side u × v points to); back-facing and
        # out-of-frustum quads skip their full-image pass (when not under vmap).
        facing = jnp.dot(position - scene.origins[q], scene.normals[q]) > 0
        return jax.lax.cond(facing & ~culled[q], test_quad, lambda b, _: b, best, q), None

    num_q = scene.origins.shape[0]
    p_count = uu.shape[0]
    init = (
        jnp.full(p_count, jnp.inf, dtype),
        jnp.full(p_count, -1, jnp.int32),
        jnp.zeros(p_count, dtype),
        jnp.zeros(p_count, dtype),
        jnp.zeros(p_count, dtype),
    )
    (depth, quad, a, b, level), _ = jax.lax.scan(hit_quad, init, jnp.arange(num_q, dtype=jnp.int32))
    hit = quad >= 0
    qi = jnp.maximum(quad, 0)
    level = jnp.log2(jnp.maximum(level * dn * dn / f_geo, 1.0))
    color = _sample(scene, scene.texture_index[qi], a, b, scene.repeat[qi], level)
    color = jnp.where(hit[:, None], color, scene.sky.astype(color.dtype)[None])
    bgr = jnp.clip(jnp.round(color * 255.0), 0, 255).astype(jnp.uint8).reshape(h, w, 3)
    gray_f = color @ jnp.asarray([0.114, 0.587, 0.299], color.dtype)
    gray = jnp.clip(jnp.round(gray_f * 255.0), 0, 255).astype(jnp.uint8).reshape(h, w)
    depth = jnp.where(hit, depth, NO_HIT_DEPTH).reshape(h, w)
    return Render(bgr, gray, depth, quad.reshape(h, w))


render_jit = jax.jit(_render_core)


def move_body(scene: SceneArrays, body, rotation, offset) -> SceneArrays:
    """The scene with its rigid body's quads moved: quad q with ``body[q]`` goes to
    ``o_q → R o_q + t``, ``e_u → R e_u``, ``e_v → R e_v``, ``n → R n`` (its Gram matrix
    does not change); the others stay. ``body`` ``(Q,)`` bool, ``rotation`` ``(3, 3)``
    R, ``offset`` ``(3,)`` t. Pure and jittable (a moving target drawn per frame)."""
    dtype = scene.origins.dtype
    rotation, offset = jnp.asarray(rotation, dtype), jnp.asarray(offset, dtype)
    mask = jnp.asarray(body, bool)[:, None]
    turn = lambda x: jnp.where(mask, x @ rotation.T, x)  # noqa: E731
    return dataclasses.replace(
        scene,
        origins=jnp.where(mask, scene.origins @ rotation.T + offset, scene.origins),
        edge_u=turn(scene.edge_u),
        edge_v=turn(scene.edge_v),
        normals=turn(scene.normals),
    )


@jax.jit
def _render_moved(scene, body, body_rotation, body_offset, camera, position, rotation) -> Render:
    """:func:`render_jit` of the scene with its body moved (:func:`move_body`)."""
    moved = move_body(scene, body, body_rotation, body_offset)
    return _render_core(moved, camera, position, rotation)


def render(scene: SceneArrays, camera: Camera, position, rotation) -> Render:
    """Render the camera view of a body pose (jitted; vmap over poses for batches).

    Args:
      scene: :class:`SceneArrays` from :func:`scene_arrays`.
      camera: :class:`Camera`.
      position: ``(3,)`` body position [m]; rotation: ``(3, 3)`` R_WB.

    Raises:
      ValueError: a non-finite position, a rotation that is not orthonormal with
        det +1 (to 1e-6), or a camera above :data:`MAX_RENDER_PIXELS`.

    Returns:
      :class:`Render` with image ``(H, W, 3)``/``(H, W)`` uint8, depth ``(H, W)``.
    """
    if not isinstance(scene, SceneArrays):
        raise TypeError(
            "scene must be SceneArrays (ovs_jax.world.scene_arrays(ovs_jax.load_scene()))"
        )
    _check_camera(camera)
    position, rotation = _checked_pose(position, rotation)
    return render_jit(scene, camera, position, rotation)


MAX_RENDER_PIXELS = 4096 * 4096
"""Largest camera the renderer draws (its per-pixel buffers take ~0.2 kB each)."""


def _check_camera(camera) -> None:
    """A :class:`Camera` of at most :data:`MAX_RENDER_PIXELS`."""
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an ovs_jax.Camera, got {type(camera).__name__}")
    if camera.width * camera.height > MAX_RENDER_PIXELS:
        raise ValueError(
            f"the camera is {camera.width}×{camera.height} px; the renderer draws at most "
            f"{MAX_RENDER_PIXELS} pixels (4096²)"
        )


def _checked_pose(position, rotation):
    """A finite ``(3,)`` position and a ``(3, 3)`` rotation (orthonormal, det +1)."""
    position = as_float_array(position, "position", (3,))
    rotation = as_float_array(rotation, "rotation", (3, 3))
    check_rotation(rotation, "rotation")
    return position, rotation


class Renderer:
    """A float32 renderer of one scene for one camera, on host values:
    ``renderer(position (3,), rotation (3, 3))`` → :class:`Render` of NumPy arrays.
    The closed loop's sensor.

    ``body``: a second :class:`~ovs_jax.world.Scene` (a rigid body, e.g. the moving
    target's platform, in its own frame) drawn with the static ``scene``, at the pose
    ``body_pose=(R (3, 3), t (3,))`` of each call (a point P of the body is drawn at
    ``R P + t``; :func:`move_body`)."""

    def __init__(self, scene: Scene, camera: Camera, body: Scene | None = None):
        for name, value in (("scene", scene), ("body", body)):
            if not isinstance(value, Scene) and not (name == "body" and value is None):
                raise TypeError(
                    f"{name} must be an ovs_jax.world.Scene, got {type(value).__name__}"
                )
        _check_camera(camera)
        combined = scene if body is None else combine_scenes(scene, body)
        self._scene = scene_arrays(combined, jnp.float32)
        self._body = None
        if body is not None:
            self._body = jnp.arange(len(combined.names)) >= len(scene.names)
        self._camera = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), camera)

    def __call__(self, position, rotation, body_pose=None) -> Render:
        """Render the view from body pose ``(position (3,), R_WB (3, 3))`` (checked:
        finite, R a rotation), the rigid body (when the renderer has one) at
        ``body_pose = (R (3, 3), t (3,))`` (identity when None); NumPy arrays."""
        position, rotation = _checked_pose(position, rotation)
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        if self._body is None:
            if body_pose is not None:
                raise ValueError("body_pose given, but this renderer has no body")
            out = render_jit(self._scene, self._camera, f32(position), f32(rotation))
        else:
            body_r, body_t = (np.eye(3), np.zeros(3)) if body_pose is None else body_pose
            body_t, body_r = _checked_pose(body_t, body_r)
            out = _render_moved(
                self._scene,
                self._body,
                f32(body_r),
                f32(body_t),
                self._camera,
                f32(position),
                f32(rotation),
            )
        return jax.tree_util.tree_map(np.asarray, out)

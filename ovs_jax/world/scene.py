"""Scene files: textured quads and boxes (file I/O and validation at the edge).

A scene is a JSON file::

    {"sky": [B, G, R],                       # optional background colour
     "textures": {"name": {"package": "skimage", "path": "data/brick.png"}
                          | {"file": "relative/or/absolute.png"}},
     "quads": [{"name", "origin": [x,y,z], "u": [..], "v": [..], "texture",
                "repeat": [ru, rv]}],        # repeat optional, default [1, 1]
     "boxes": [{"name", "min": [..], "max": [..], "front", "sides",
                "side_repeat": [ru, rv]}]}   # optional

A quad covers ``origin + a u + b v`` for a, b ∈ [0, 1] and is seen only from the
side ``u × v`` points to (one-sided, for back-face culling); its texture's column runs
along u and its rows run against v (image up = +v), repeated ``repeat`` times. A
box becomes five quads (no bottom) with outward normals: the ``front`` texture on
its -x face (the one the default camera looks at), ``sides`` on the others.
Textures are loaded with OpenCV, resized to ``TEXTURE_SIZE`` square and stored as
a mip pyramid for :mod:`ovs_jax.world.render`.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "DEFAULT_SCENE",
    "Scene",
    "SceneError",
    "load_scene",
]

TEXTURE_SIZE = 512
"""Textures are resized to this square size (a power of two, for the mip pyramid)."""

DEFAULT_SCENE = "default.json"


@dataclasses.dataclass(frozen=True)
class Scene:
    """A loaded scene (NumPy arrays; see :func:`ovs_jax.world.render.render` for the pytree).

    Attributes:
      names: quad names, Q of them.
      origins, u, v: ``(Q, 3)`` quad corners and edges [m].
      texture_index: ``(Q,)`` int, index into ``texture_names``.
      repeat: ``(Q, 2)`` texture repeats along u and v.
      texture_names: T names.
      mip_levels: list of ``(T, S_l, S_l, 3)`` float32 BGR in [0, 1], S_0 = TEXTURE_SIZE.
      sky: ``(3,)`` BGR background in [0, 1].
    """

    names: tuple[str, ...]
    origins: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture_index: np.ndarray
    repeat: np.ndarray
    texture_names: tuple[str, ...]
    mip_levels: tuple[np.ndarray, ...]
    sky: np.ndarray


class SceneError(ValueError):
    """A malformed scene file; the message names the file and the field."""


def _vec(obj, key, where, n=3):
    if key not in obj:
        raise SceneError(f"{where}: missing field '{key}'")
    try:
        arr = np.asarray(obj[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{where}: field '{key}' must be {n} numbers") from exc
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise SceneError(f"{where}: field '{key}' must be {n} finite numbers, got {obj[key]!r}")
    return arr


def _load_texture(spec, name, base: Path, where) -> np.ndarray:
    if not isinstance(spec, dict):
        raise SceneError(f"{where}: texture '{name}' must be an object")
    if "package" in spec:
        if "path" not in spec:
            raise SceneError(f"{where}: texture '{name}': missing field 'path'")
        try:
            path = Path(str(importlib.resources.files(spec["package"]).joinpath(spec["path"])))
        except ModuleNotFoundError as exc:
            raise SceneError(
                f"{where}: texture '{name}': package '{spec['package']}' is not installed"
            ) from exc
    elif "file" in spec:
        path = Path(spec["file"])
        path = path if path.is_absolute() else base / path
    else:
        raise SceneError(f"{where}: texture '{name}' needs 'file' or 'package' + 'path'")
    if not path.is_file():
        raise SceneError(f"{where}: texture '{name}': file not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SceneError(f"{where}: texture '{name}': cannot read image file {path}")
    img = cv2.resize(img, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA)
    return img.astype(np.float32) / 255.0


def _mip_pyramid(textures: np.ndarray) -> tuple[np.ndarray, ...]:
    levels = [textures]
    while levels[-1].shape[1] > 8:
        prev = levels[-1]
        levels.append(
            0.25
            * (
                prev[:, 0::2, 0::2]
                + prev[:, 1::2, 0::2]
                + prev[:, 0::2, 1::2]
                + prev[:, 1::2, 1::2]
            )
        )
    return tuple(levels)


def _box_quads(box, where):
    lo, hi = _vec(box, "min", where), _vec(box, "max", where)
    if np.any(hi - lo <= 0):
        raise SceneError(f"{where}: 'max' must exceed 'min' in every axis")
    for key in ("front", "sides"):
        if key not in box:
            raise SceneError(f"{where}: missing field '{key}'")
    sr = box.get("side_repeat", [1, 1])
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    lx, ly, lz = hi - lo
    name = box.get("name", where)
    faces = [  # (suffix, origin, u, v, texture key); u × v points outward
        ("front", (x0, y1, z0), (0, -ly, 0), (0, 0, lz), "front"),
        ("back", (x1, y0, z0), (0, ly, 0), (0, 0, lz), "sides"),
        ("left", (x1, y1, z0), (-lx, 0, 0), (0, 0, lz), "sides"),
        ("right", (x0, y0, z0), (lx, 0, 0), (0, 0, lz), "sides"),
        ("top", (x0, y0, z1), (lx, 0, 0), (0, ly, 0), "sides"),
    ]
    return [
        dict(
            name=f"{name}.{suffix}",
            origin=o,
            u=u,
            v=v,
            texture=box[key],
            repeat=[1, 1] if key == "front" else sr,
        )
        for suffix, o, u, v, key in faces
    ]


def load_scene(path: str | Path | None = None) -> Scene:
    """Load and validate a scene file (default: the packaged default scene).

    Raises:
      SceneError (a ValueError): a missing or malformed field, a degenerate quad, or a
        texture that cannot be found or read; the message names the file and field.
    """
    if path is None:
        path = Path(str(importlib.resources.files("ovs_jax").joinpath("scenes", DEFAULT_SCENE)))
    path = Path(path)
    where = str(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise SceneError(f"scene file not found: {path}") from exc
    except json.JSONDecodeError as exc:
        raise SceneError(f"{where}: invalid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise SceneError(f"{where}: the top level must be an object")
    if "textures" not in data or not isinstance(data["textures"], dict) or not data["textures"]:
        raise SceneError(f"{where}: missing field 'textures' (a non-empty object)")
    quads = list(data.get("quads", []))
    for i, box in enumerate(data.get("boxes", [])):
        quads += _box_quads(box, f"{where}: boxes[{i}]")
    if not quads:
        raise SceneError(f"{where}: the scene has no 'quads' or 'boxes'")
    tex_names = tuple(data["textures"])
    used = {}
    names, origins, us, vs, idx, reps = [], [], [], [], [], []
    for i, q in enumerate(quads):
        w = f"{where}: quads[{i}] ({q.get('name', '?')})"
        o, u, v = _vec(q, "origin", w), _vec(q, "u", w), _vec(q, "v", w)
        if np.linalg.norm(np.cross(u, v)) < 1e-9 * max(1.0, np.linalg.norm(u) * np.linalg.norm(v)):
            raise SceneError(f"{w}: degenerate quad (u and v are parallel or zero)")
        if "texture" not in q:
            raise SceneError(f"{w}: missing field 'texture'")
        if q["texture"] not in data["textures"]:
            raise SceneError(f"{w}: texture '{q['texture']}' is not defined in 'textures'")
        rep = _vec(q, "repeat", w, 2) if "repeat" in q else np.ones(2)
        if np.any(rep <= 0):
            raise SceneError(f"{w}: 'repeat' must be positive")
        used[q["texture"]] = True
        names.append(str(q.get("name", f"quad{i}")))
        origins.append(o)
        us.append(u)
        vs.append(v)
        idx.append(tex_names.index(q["texture"]))
        reps.append(rep)
    textures = np.stack(
        [_load_texture(data["textures"][n], n, path.parent, where) for n in tex_names]
    )
    sky = np.asarray(data.get("sky", [235, 206, 170]), dtype=np.float64)
    if sky.shape != (3,):
        raise SceneError(f"{where}: 'sky' must be 3 numbers (B, G, R)")
    return Scene(
        tuple(names),
        np.array(origins),
        np.array(us),
        np.array(vs),
        np.array(idx, dtype=np.int32),
        np.array(reps),
        tex_names,
        _mip_pyramid(textures),
        sky / 255.0,
    )

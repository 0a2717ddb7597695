"""Scene files: textured quads and boxes (file I/O and validation at the edge).

A scene is a JSON file::

    {"sky": [B, G, R],                       # optional background colour
     "textures": {"name": {"package": "skimage", "path": "data/brick.png"}
                          | {"file": "path/relative/to/the/scene/file.png"}},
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

Scene files are meant to be shared, so a scene cannot read the disk at large: a
``"file"`` texture must resolve (symbolic links followed) inside the scene file's own
folder, or inside a folder the caller allows (``allow_paths``, ``ovs --allow-path``);
a ``"package"`` texture must resolve inside that installed package. Every field is
checked for type, shape, finiteness and range (:data:`LIMITS`), and any texture that
cannot be used gets the same message (a missing file, an unreadable one and one
outside the allowed folders are not told apart).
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
    "LIMITS",
    "PACKAGED_SCENES",
    "PLATFORM_SCENE",
    "ROAD_SCENE",
    "STREET_SCENE",
    "Scene",
    "SceneError",
    "combine_scenes",
    "load_scene",
    "packaged_scene_path",
]

TEXTURE_SIZE = 512
"""Textures are resized to this square size (a power of two, for the mip pyramid)."""

DEFAULT_SCENE = "default.json"
"""The quadrotor's packaged scene (docs/design.md §6)."""
STREET_SCENE = "street.json"
"""The car's packaged scene: a street at ground level (docs/design.md §10)."""
ROAD_SCENE = "road.json"
"""The moving-target scenario's static scene: a long road between houses
(docs/design.md §15)."""
PLATFORM_SCENE = "platform.json"
"""The moving target: the textured platform box on the car, in the target's frame
at t = 0 (docs/design.md §15)."""
PACKAGED_SCENES = (DEFAULT_SCENE, STREET_SCENE, ROAD_SCENE, PLATFORM_SCENE)


def packaged_scene_path(name: str = DEFAULT_SCENE) -> Path:
    """The path of a scene file shipped with the package (one of :data:`PACKAGED_SCENES`)."""
    if name not in PACKAGED_SCENES:
        raise ValueError(f"packaged scenes are {PACKAGED_SCENES}, got {name!r}")
    return Path(str(importlib.resources.files("ovs_jax").joinpath("scenes", name)))


LIMITS = dict(
    coordinate=1e5,  # |origin|, |u|, |v|, box corners [m]
    repeat=1e4,  # texture repeats per quad edge
    quads=10_000,  # quads, boxes counting 5 each
    textures=256,
    scene_bytes=16 << 20,  # the scene file
    texture_bytes=64 << 20,  # one texture file
    texture_pixels=1 << 26,  # one decoded texture
)
"""What a scene file may hold (a value outside these limits is a :class:`SceneError`)."""
_TOP_FIELDS = {"description", "sky", "textures", "quads", "boxes"}
_QUAD_FIELDS = {"name", "origin", "u", "v", "texture", "repeat"}
_BOX_FIELDS = {"name", "min", "max", "front", "sides", "side_repeat"}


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


def _vec(obj, key, where, n=3, limit=LIMITS["coordinate"]):
    """``obj[key]`` as ``(n,)`` finite float64 with ``|x| ≤ limit``."""
    if key not in obj:
        raise SceneError(f"{where}: missing field '{key}'")
    val = obj[key]
    ok = (
        isinstance(val, list)
        and len(val) == n
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in val)
    )
    arr = np.asarray(val, dtype=np.float64) if ok else None
    if arr is None or not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > limit):
        raise SceneError(
            f"{where}: field '{key}' must be a list of {n} finite numbers of magnitude "
            f"≤ {limit:g}, got {_short(val)}"
        )
    return arr


def _short(val) -> str:
    text = repr(val)
    return text if len(text) <= 60 else text[:57] + "..."


def _name(obj, key, where) -> str:
    val = obj[key]
    if not isinstance(val, str) or not val:
        raise SceneError(f"{where}: field '{key}' must be a non-empty string, got {_short(val)}")
    return val


def _check_fields(obj, allowed, where):
    if not isinstance(obj, dict):
        raise SceneError(f"{where}: must be an object, got {_short(obj)}")
    unknown = sorted(set(obj) - allowed)
    if unknown:
        raise SceneError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(allowed)}")


def _inside(path: Path, folders) -> bool:
    return any(path.is_relative_to(folder) for folder in folders)


def _texture_path(spec, base: Path, allow_paths) -> Path | None:
    """The resolved file of a texture spec, or None where it may not be used."""
    if "package" in spec:
        package, rel = spec["package"], spec.get("path")
        if (
            not isinstance(package, str)
            or not isinstance(rel, str)
            or set(spec)
            != {
                "package",
                "path",
            }
        ):
            return None
        try:
            root = Path(str(importlib.resources.files(package))).resolve()
        except (ModuleNotFoundError, TypeError, ValueError):
            return None
        folders = [root]
    elif "file" in spec:
        rel = spec["file"]
        if not isinstance(rel, str) or set(spec) != {"file"}:
            return None
        root, folders = base, [base, *allow_paths]
    else:
        return None
    rel_path = Path(rel)
    if rel_path.is_absolute():
        if not allow_paths:
            return None
        path = rel_path.resolve()
    else:
        if ".." in rel_path.parts:
            return None
        path = (root / rel_path).resolve()
    return path if _inside(path, folders) else None


def _load_texture(spec, name, base: Path, allow_paths, where) -> np.ndarray:
    if not isinstance(spec, dict):
        raise SceneError(f"{where}: texture '{name}' must be an object, got {_short(spec)}")
    path = _texture_path(spec, base, allow_paths)
    img = None
    if path is not None and path.is_file() and path.stat().st_size <= LIMITS["texture_bytes"]:
        try:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        except cv2.error:
            img = None
    if img is None or img.size == 0 or img.shape[0] * img.shape[1] > LIMITS["texture_pixels"]:
        allowed = ", ".join(str(p) for p in (base, *allow_paths))
        raise SceneError(
            f"{where}: texture '{name}' {_short(spec)} cannot be used: a texture must be a "
            f"readable image file (≤ {LIMITS['texture_bytes'] >> 20} MB) given as "
            f"{{'file': a path inside the scene's folder or an allowed folder ({allowed})}} "
            "or {'package': an installed package, 'path': a path inside it}"
        )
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


def _repeat(obj, key, where):
    rep = _vec(obj, key, where, 2, LIMITS["repeat"]) if key in obj else np.ones(2)
    if np.any(rep <= 0):
        raise SceneError(f"{where}: field '{key}' must be positive, got {rep.tolist()}")
    return rep.tolist()


def _box_quads(box, where):
    _check_fields(box, _BOX_FIELDS, where)
    lo, hi = _vec(box, "min", where), _vec(box, "max", where)
    if np.any(hi - lo <= 0):
        raise SceneError(f"{where}: 'max' must exceed 'min' in every axis")
    for key in ("front", "sides"):
        if key not in box:
            raise SceneError(f"{where}: missing field '{key}'")
        _name(box, key, where)
    sr = _repeat(box, "side_repeat", where)
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    lx, ly, lz = hi - lo
    name = _name(box, "name", where) if "name" in box else where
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
            origin=[float(x) for x in o],
            u=[float(x) for x in u],
            v=[float(x) for x in v],
            texture=box[key],
            repeat=[1, 1] if key == "front" else sr,
        )
        for suffix, o, u, v, key in faces
    ]


def _read_json(path: Path, where: str):
    try:
        if path.stat().st_size > LIMITS["scene_bytes"]:
            raise SceneError(f"{where}: larger than {LIMITS['scene_bytes'] >> 20} MB")
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise SceneError(f"scene file not found: {path}") from exc
    except IsADirectoryError as exc:
        raise SceneError(f"scene file is a folder: {path}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{where}: cannot read the scene file: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise SceneError(f"{where}: invalid JSON: {exc}") from exc
    except RecursionError as exc:
        raise SceneError(f"{where}: nested too deeply") from exc


def _list(data, key, where) -> list:
    val = data.get(key, [])
    if not isinstance(val, list):
        raise SceneError(f"{where}: field '{key}' must be a list, got {_short(val)}")
    return val


def load_scene(path: str | Path | None = None, *, allow_paths=()) -> Scene:
    """Load and validate a scene file (default: the packaged default scene).

    Args:
      path: the scene JSON file (None: :data:`DEFAULT_SCENE` of the package).
      allow_paths: folders a ``"file"`` texture may also resolve inside (besides the
        scene file's own folder); absolute texture paths are refused without them.

    Returns:
      :class:`Scene`.

    Raises:
      SceneError (a ValueError): a missing, malformed or out-of-range field
        (:data:`LIMITS`), a degenerate quad, or a texture that cannot be used; the
        message names the file and the field.
    """
    if path is None:
        path = packaged_scene_path(DEFAULT_SCENE)
    if not isinstance(path, str | Path):
        raise TypeError(f"path must be a str or Path, got {type(path).__name__}")
    allowed = []
    for folder in (allow_paths,) if isinstance(allow_paths, str | Path) else allow_paths:
        folder = Path(folder).resolve()
        if not folder.is_dir():
            raise SceneError(f"allowed texture folder is not a folder: {folder}")
        allowed.append(folder)
    path = Path(path)
    where = str(path)
    data = _read_json(path, where)
    _check_fields(data, _TOP_FIELDS, f"{where}: the top level")
    textures = data.get("textures")
    if not isinstance(textures, dict) or not textures:
        raise SceneError(f"{where}: missing field 'textures' (a non-empty object)")
    if len(textures) > LIMITS["textures"]:
        raise SceneError(f"{where}: more than {LIMITS['textures']} textures")
    quads = _list(data, "quads", where)
    boxes = _list(data, "boxes", where)
    if len(quads) + 5 * len(boxes) > LIMITS["quads"]:
        raise SceneError(f"{where}: more than {LIMITS['quads']} quads (a box counts 5)")
    quads = list(quads)
    for i, box in enumerate(boxes):
        quads += _box_quads(box, f"{where}: boxes[{i}]")
    if not quads:
        raise SceneError(f"{where}: the scene has no 'quads' or 'boxes'")
    tex_names = tuple(textures)
    names, origins, us, vs, idx, reps = [], [], [], [], [], []
    for i, q in enumerate(quads):
        w = f"{where}: quads[{i}]"
        _check_fields(q, _QUAD_FIELDS, w)
        name = _name(q, "name", w) if "name" in q else f"quad{i}"
        w = f"{w} ({name})"
        o, u, v = _vec(q, "origin", w), _vec(q, "u", w), _vec(q, "v", w)
        if np.linalg.norm(np.cross(u, v)) < 1e-9 * max(1.0, np.linalg.norm(u) * np.linalg.norm(v)):
            raise SceneError(f"{w}: degenerate quad (u and v are parallel or zero)")
        if "texture" not in q:
            raise SceneError(f"{w}: missing field 'texture'")
        if _name(q, "texture", w) not in textures:
            raise SceneError(f"{w}: texture '{q['texture']}' is not defined in 'textures'")
        names.append(name)
        origins.append(o)
        us.append(u)
        vs.append(v)
        idx.append(tex_names.index(q["texture"]))
        reps.append(_repeat(q, "repeat", w))
    images = np.stack(
        [_load_texture(textures[n], n, path.parent.resolve(), allowed, where) for n in tex_names]
    )
    sky = _vec(data, "sky", where, 3, 255.0) if "sky" in data else np.array([235.0, 206, 170])
    if np.any(sky < 0):
        raise SceneError(f"{where}: field 'sky' must be 3 numbers (B, G, R) in [0, 255]")
    return Scene(
        tuple(names),
        np.array(origins),
        np.array(us),
        np.array(vs),
        np.array(idx, dtype=np.int32),
        np.array(reps, dtype=np.float64),
        tex_names,
        _mip_pyramid(images),
        sky / 255.0,
    )


def combine_scenes(*scenes: Scene) -> Scene:
    """One scene holding the quads of ``scenes`` in order (their textures appended, a
    later scene's texture indices shifted by the textures before it; the first
    scene's sky). Quad ``q`` of ``scenes[k]`` becomes quad ``Q_0 + … + Q_{k-1} + q``."""
    if not scenes or not all(isinstance(s, Scene) for s in scenes):
        raise TypeError("combine_scenes takes one or more ovs_jax.world.Scene")
    shifts = np.cumsum([0] + [len(s.texture_names) for s in scenes[:-1]])
    return Scene(
        tuple(n for s in scenes for n in s.names),
        np.concatenate([s.origins for s in scenes]),
        np.concatenate([s.u for s in scenes]),
        np.concatenate([s.v for s in scenes]),
        np.concatenate([s.texture_index + k for s, k in zip(scenes, shifts, strict=True)]),
        np.concatenate([s.repeat for s in scenes]),
        tuple(n for s in scenes for n in s.texture_names),
        tuple(np.concatenate(lv) for lv in zip(*(s.mip_levels for s in scenes), strict=True)),
        scenes[0].sky,
    )

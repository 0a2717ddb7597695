"""The rendered world: scene files (:mod:`.scene`) and the JAX ray-casting renderer
(:mod:`.render`)."""

from . import render as render
from . import scene as scene
from .render import Render as Render
from .render import Renderer as Renderer
from .render import SceneArrays as SceneArrays
from .render import scene_arrays as scene_arrays
from .scene import Scene as Scene
from .scene import SceneError as SceneError
from .scene import combine_scenes as combine_scenes
from .scene import load_scene as load_scene
from .scene import packaged_scene_path as packaged_scene_path

__all__ = [
    "Render",
    "Renderer",
    "Scene",
    "SceneArrays",
    "SceneError",
    "combine_scenes",
    "load_scene",
    "packaged_scene_path",
    "render",
    "scene",
    "scene_arrays",
]

"""Scene files (ovs_jax.world.scene): loading and the errors of malformed files."""

import importlib.resources
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ovs_jax as ov
from ovs_jax.world.scene import LIMITS


def _write(tmp_path, data, name="scene.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_malformed_scene_files_name_the_problem(tmp_path):
    tex = {"t": {"package": "skimage", "path": "data/brick.png"}}
    quad = {"name": "wall", "origin": [0, 0, 0], "u": [1, 0, 0], "v": [0, 0, 1], "texture": "t"}
    with pytest.raises(ov.SceneError, match="'origin'"):
        ov.load_scene(
            _write(
                tmp_path,
                {"textures": tex, "quads": [{k: v for k, v in quad.items() if k != "origin"}]},
            )
        )
    with pytest.raises(ov.SceneError, match="degenerate"):
        ov.load_scene(_write(tmp_path, {"textures": tex, "quads": [{**quad, "v": [2, 0, 0]}]}))
    with pytest.raises(ov.SceneError, match="missing.png"):
        ov.load_scene(
            _write(tmp_path, {"textures": {"t": {"file": "missing.png"}}, "quads": [quad]})
        )
    with pytest.raises(ov.SceneError, match="'nope' is not defined"):
        ov.load_scene(_write(tmp_path, {"textures": tex, "quads": [{**quad, "texture": "nope"}]}))
    with pytest.raises(ov.SceneError, match="textures"):
        ov.load_scene(_write(tmp_path, {"quads": [quad]}))
    with pytest.raises(ov.SceneError, match="boxes\\[0\\].*'max'"):
        ov.load_scene(
            _write(
                tmp_path,
                {"textures": tex, "boxes": [{"min": [0, 0, 0], "front": "t", "sides": "t"}]},
            )
        )
    with pytest.raises(ov.SceneError, match="not found"):
        ov.load_scene(tmp_path / "absent.json")
    ok = ov.load_scene(_write(tmp_path, {"textures": tex, "quads": [quad]}))
    assert ok.names == ("wall",) and ok.mip_levels[0].shape == (1, 512, 512, 3)


# --- What a scene file may reference: its own folder, allowed folders, packages ---

QUAD = {"origin": [0, 0, 0], "u": [1, 0, 0], "v": [0, 0, 1], "texture": "t"}


@pytest.fixture(scope="module")
def outside_image(tmp_path_factory):
    """An image outside every scene's folder."""
    path = tmp_path_factory.mktemp("elsewhere") / "secret.png"
    cv2.imwrite(str(path), np.full((8, 8, 3), 200, np.uint8))
    return path


def _scene_with(tmp_path, texture):
    return _write(tmp_path, {"textures": {"t": texture}, "quads": [QUAD]})


def test_textures_cannot_leave_the_scene_folder_or_the_package(tmp_path, outside_image):
    depth = len(Path(str(importlib.resources.files("skimage"))).resolve().parts)
    escape = "/".join([".."] * depth) + str(outside_image)
    (tmp_path / "link.png").symlink_to(outside_image)
    refused = [
        {"package": "skimage", "path": escape},  # out of the package
        {"package": "skimage", "path": str(outside_image)},  # absolute
        {"file": str(outside_image)},  # absolute
        {"file": f"../{outside_image.parent.name}/{outside_image.name}"},  # up and out
        {"file": "link.png"},  # a link out of the folder
    ]
    for texture in refused:
        with pytest.raises(ov.SceneError, match="cannot be used") as err:
            ov.load_scene(_scene_with(tmp_path, texture))
        assert "secret" not in str(err.value).split("cannot be used")[1]
    # An allowed folder lets the same absolute path and link through.
    for texture in ({"file": str(outside_image)}, {"file": "link.png"}):
        scene = ov.load_scene(_scene_with(tmp_path, texture), allow_paths=[outside_image.parent])
        assert scene.mip_levels[0][0].mean() == pytest.approx(200 / 255, abs=1e-6)


def test_one_message_for_any_texture_that_cannot_be_used(tmp_path):
    (tmp_path / "unreadable.png").write_bytes(b"not an image")
    (tmp_path / "folder.png").mkdir()
    messages = set()
    for name in ("missing.png", "unreadable.png", "folder.png"):
        with pytest.raises(ov.SceneError, match="cannot be used") as err:
            ov.load_scene(_scene_with(tmp_path, {"file": name}))
        messages.add(str(err.value).replace(name, "NAME"))
    assert len(messages) == 1  # a missing file is not told from an unreadable one


@pytest.mark.parametrize(
    "change, field",
    [
        ({"sky": [float("nan"), 0, 0]}, "'sky'"),
        ({"sky": [1e9, 0, 0]}, "'sky'"),
        ({"sky": [-1, 0, 0]}, "'sky'"),
        ({"quads": [{**QUAD, "origin": [1e300, 0, 0]}]}, "'origin'"),
        ({"quads": [{**QUAD, "repeat": [1e12, 1]}]}, "'repeat'"),
        ({"quads": [{**QUAD, "repeat": [0, 1]}]}, "'repeat'"),
        ({"quads": [{**QUAD, "origin": 3}]}, "'origin'"),  # a number where a list belongs
        ({"quads": [{**QUAD, "origin": [[0], 0, 0]}]}, "'origin'"),  # nested
        ({"quads": [{**QUAD, "origin": [True, 0, 0]}]}, "'origin'"),
        ({"quads": [{**QUAD, "name": 7}]}, "'name'"),
        ({"quads": [{**QUAD, "texture": ["t"]}]}, "'texture'"),
        ({"quads": [{**QUAD, "repeats": [2, 2]}]}, "unknown field"),  # a typo
        ({"quads": {"a": QUAD}}, "'quads' must be a list"),
        ({"quads": [5]}, "must be an object"),
        ({"boxes": 5}, "'boxes' must be a list"),
        (
            {
                "boxes": [
                    {
                        "min": [0, 0, 0],
                        "max": [1, 1, 1],
                        "front": "t",
                        "sides": "t",
                        "side_repeat": [float("inf"), 1],
                    }
                ]
            },
            "'side_repeat'",
        ),  # fmt: skip
        ({"textures": {"t": "brick.png"}}, "must be an object"),
        ({"textures": {"t": {"file": 5}}}, "cannot be used"),
    ],
)
def test_every_scene_field_is_checked(tmp_path, change, field):
    data = {"textures": {"t": {"package": "skimage", "path": "data/brick.png"}}}
    data["quads"] = [QUAD]
    data.update(change)
    with pytest.raises(ov.SceneError, match=field):
        ov.load_scene(_write(tmp_path, data))


def test_scene_files_nested_too_deep_or_too_large(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ov.SceneError, match="nested too deeply"):
        ov.load_scene(deep)
    many = {"textures": {"t": {"package": "skimage", "path": "data/brick.png"}}}
    many["quads"] = [QUAD] * (LIMITS["quads"] + 1)
    with pytest.raises(ov.SceneError, match="quads"):
        ov.load_scene(_write(tmp_path, many))


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=12,
)
FIELDS = ("origin", "u", "v", "texture", "repeat", "name", "min", "max", "front", "sides")


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    sky=JSON_VALUES,
    quad=st.dictionaries(st.sampled_from(FIELDS), JSON_VALUES | st.just([1.0, 0.0, 0.0])),
    texture=st.dictionaries(st.sampled_from(("file", "package", "path")), JSON_VALUES),
    top=JSON_VALUES,
)
def test_fuzzed_scene_files_load_or_raise_scene_error(tmp_path_factory, sky, quad, texture, top):
    """No scene file makes the loader raise anything but SceneError (it never reads a
    texture file here: none exists where a fuzzed spec could point)."""
    folder = tmp_path_factory.mktemp("fuzz", numbered=True)
    for data in (
        {"sky": sky, "textures": {"t": texture}, "quads": [quad]},
        {"textures": {"t": {"package": "skimage", "path": "data/brick.png"}}, "boxes": [quad]},
        top,
    ):
        (folder / "scene.json").write_text(json.dumps(data))
        try:
            scene = ov.load_scene(folder / "scene.json")
        except ov.SceneError:
            continue
        assert np.all(np.isfinite(scene.origins)) and np.all(scene.repeat > 0)

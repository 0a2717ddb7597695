"""Scene files (ovs_jax.world.scene): loading and the errors of malformed files."""

import json

import pytest

import ovs_jax as ov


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

"""Recorded camera sources (ovs_jax.robot.cameras): frames played at their own times
(the newest frame due, then the end), a frame folder written and read back, bad
folders named; ``ovs fly --camera`` and ``ovs record --folder`` refuse what does not
apply before any work."""

import json

import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.cli import main
from ovs_jax.robot.bags import FlightFrame
from ovs_jax.robot.cameras import CameraEnded, RecordedCamera, write_frame_folder

CAMERA = ov.Camera(40.0, 40.0, 16.0, 12.0, 32, 24, 0.0)


class _Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def _frames(n):
    rng = np.random.default_rng(0)
    return [
        FlightFrame(
            0.1 * i,
            rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
            np.full((24, 32), 2.0 + i),
            ov.State.at_rest([0.0, 0.0, 1.0], 0.0),
        )
        for i in range(n)
    ]


def test_a_recording_plays_at_its_own_rate_then_ends():
    clock, frames = _Clock(), _frames(4)
    cam = RecordedCamera(CAMERA, frames[0].image, [f.t for f in frames],
                         [(f.image, f.depth) for f in frames], clock=clock)  # fmt: skip
    got = []
    for dt in (0.0, 0.05, 0.21, 0.01, 0.1):  # t = 0, 0.05, 0.26, 0.27, 0.37 (float sums)
        clock.now += dt
        got.append(float(cam(None)[1][0, 0]))
    assert got == [2.0, 2.0, 4.0, 4.0, 5.0]  # the newest frame due; frame 1 skipped
    assert cam.served == [0, 0, 2, 2, 3]
    clock.now += 0.04  # 0.41 > the last frame + one period (0.4)
    with pytest.raises(CameraEnded):
        cam(None)


def test_a_frame_folder_reads_back_what_was_written(tmp_path):
    frames = _frames(3)
    root = write_frame_folder(tmp_path / "f", CAMERA, frames[0].image, frames)
    clock = _Clock()
    cam = RecordedCamera.from_folder(root, clock=clock)
    assert cam.camera == CAMERA and len(cam) == 3
    np.testing.assert_array_equal(cam.goal_image, frames[0].image)
    cam(None)  # time 0: the first frame
    clock.now += 0.25
    image, depth = cam(None)
    np.testing.assert_array_equal(image, frames[2].image)
    np.testing.assert_array_equal(depth, frames[2].depth)
    with pytest.raises(FileExistsError):
        write_frame_folder(root, CAMERA, frames[0].image, frames)


def test_bad_recordings_are_named(tmp_path):
    with pytest.raises(ValueError, match="no camera.json"):
        RecordedCamera.from_folder(tmp_path)
    frames = _frames(2)
    root = write_frame_folder(tmp_path / "f", CAMERA, frames[0].image, frames)
    (root / "000001.npy").unlink()
    clock = _Clock()
    cam = RecordedCamera.from_folder(root, clock=clock)
    cam(None)
    clock.now += 0.15  # the second frame, whose depth is gone
    with pytest.raises(ValueError, match="000001.png: no depth"):
        cam(None)
    spec = json.loads((root / "camera.json").read_text())
    (root / "camera.json").write_text(json.dumps({**spec, "width": 64}))
    with pytest.raises(ValueError, match="goal.png is 32x24, the camera 64x24"):
        RecordedCamera.from_folder(root)
    (root / "times.csv").write_text("0.0\n")
    with pytest.raises(ValueError, match="times"):
        RecordedCamera(CAMERA, None, [0.0, 0.0], [1, 2])
    with pytest.raises(ValueError, match="at least one frame"):
        RecordedCamera(CAMERA, None, [], [])


def test_fly_and_record_refuse_what_does_not_apply(tmp_path, capsys):
    args = ["fly", "--mavlink", "udpout:127.0.0.1:1", "--timeout", "0.1"]
    assert main([*args, "--camera", str(tmp_path / "none")]) == 2
    assert "no such bag or frame folder" in capsys.readouterr().err
    assert main([*args, "--image-topic", "/other"]) == 2
    assert "topics apply to a bag camera" in capsys.readouterr().err
    out = tmp_path / "rec"
    assert main(["record", "--folder", "--storage", "mcap", "--out", str(out)]) == 2
    assert "--storage and the topics do not apply" in capsys.readouterr().err
    assert not out.exists()

"""OpenCV features, matching and depth back-projection (ovs_jax.perception.features)."""

import numpy as np
import pytest

import ovs_jax as ov


def test_backproject_depth_skips_invalid():
    cam = ov.Camera.default()
    depth = np.full((480, 640), 5.0)
    depth[10, 20] = np.nan
    depth[11, 20] = -1.0
    depth[12, 20] = np.inf
    pix = np.array([[20.2, 10.1], [20.0, 11.0], [19.6, 12.4], [-3.0, 5.0], [320.0, 240.0]])
    pts, valid = ov.perception.features.backproject_depth(cam, pix, depth)
    np.testing.assert_array_equal(valid, [False, False, False, False, True])
    np.testing.assert_allclose(
        pts[4], [(320 - cam.cx) * 5 / cam.fx, (240 - cam.cy) * 5 / cam.fy, 5.0]
    )
    assert np.isfinite(pts).all() and np.all(pts[:4] == 0.0)


def test_match_features_bad_input():
    goal = np.zeros((48, 64), np.uint8)
    with pytest.raises(ValueError, match="empty"):
        ov.perception.match_features(np.zeros((0, 0), np.uint8), goal)
    with pytest.raises(ValueError, match="detector"):
        ov.perception.match_features(goal, goal, detector="surf")

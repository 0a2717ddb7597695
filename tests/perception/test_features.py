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


@pytest.mark.parametrize("detector", ["orb", "sift"])
@pytest.mark.parametrize("shape", [(1, 1), (1, 100), (100, 1)])
def test_images_too_small_for_keypoints_have_none(detector, shape):
    """ORB raised a raw cv2.error on a 1×1 image."""
    image = np.full(shape, 128, np.uint8)
    feats = ov.perception.describe_image(image, detector=detector)
    assert feats.pixels.shape == (0, 2) and feats.descriptors is None
    matches = ov.perception.match_features(image, image, detector=detector)
    assert matches.pixels.shape == (0, 2)


def test_images_too_large_and_bad_max_features_are_refused():
    huge = np.broadcast_to(np.zeros(1, np.uint8), (20000, 100))  # a view: no memory
    with pytest.raises(ValueError, match="width and height must be in"):
        ov.perception.describe_image(huge)
    with pytest.raises(ValueError, match="max_features"):
        ov.perception.describe_image(np.zeros((8, 8), np.uint8), max_features=-5)
    with pytest.raises(TypeError, match="max_features"):
        ov.perception.describe_image(np.zeros((8, 8), np.uint8), max_features=2.5)


def test_hamming_two_nearest_is_opencvs_brute_force():
    """The matrix-product Hamming matcher gives OpenCV's knnMatch distances (and its
    nearest index wherever the nearest is unique), in blocks or not."""
    import cv2

    rng = np.random.default_rng(3)
    query = rng.integers(0, 256, (150, 32), dtype=np.uint8)
    goal = rng.integers(0, 256, (120, 32), dtype=np.uint8)
    goal[:10] = query[:10]  # exact matches (distance 0)
    goal[10:20] = query[10:20] ^ np.uint8(1)  # one bit a byte off
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(query, goal, k=2)
    cv_d = np.array([[p[0].distance, p[1].distance] for p in pairs])
    unique = cv_d[:, 0] < cv_d[:, 1]
    for block in (1024, 7):
        best, d1, d2 = ov.perception.features.hamming_two_nearest(query, goal, block=block)
        np.testing.assert_array_equal(np.stack([d1, d2], -1), cv_d)
        np.testing.assert_array_equal(best[unique], [p[0].trainIdx for p in pairs if
                                                     p[0].distance < p[1].distance])  # fmt: skip
    with pytest.raises(ValueError, match="uint8"):
        ov.perception.features.hamming_two_nearest(query.astype(np.float32), goal)
    with pytest.raises(ValueError, match=">= 2 goal rows"):
        ov.perception.features.hamming_two_nearest(query, goal[:1])

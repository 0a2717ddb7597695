"""OpenCV at the edge: image conversion, feature matching, depth back-projection.

Nothing here is jitted; it produces NumPy arrays for the JAX PnP of
:mod:`ovs_jax.perception.pnp`. Images are OpenCV layout: ``(H, W)`` grayscale or
``(H, W, 3)`` BGR (``(H, W, 4)`` BGRA accepted).
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from ..geometry.camera import Camera
from ..validation import check_image_size

__all__ = [
    "DETECTORS",
    "MIN_IMAGE_SIDE",
    "FeatureMatches",
    "ImageFeatures",
    "backproject_depth",
    "check_max_features",
    "describe_image",
    "hamming_two_nearest",
    "make_detector",
    "match_features",
    "to_gray_uint8",
]

DETECTORS = ("sift", "orb")


class FeatureMatches(NamedTuple):
    """Matched keypoints between a current image and a goal image.

    Attributes:
      pixels: ``(M, 2)`` float64 (u, v) of the keypoints in the current image.
      goal_pixels: ``(M, 2)`` float64 (u, v) of their matches in the goal image.
      distance: ``(M,)`` descriptor distance of each match.
      num_keypoints: keypoints detected in the current image.
      num_goal_keypoints: keypoints detected in the goal image.
    """

    pixels: np.ndarray
    goal_pixels: np.ndarray
    distance: np.ndarray
    num_keypoints: int
    num_goal_keypoints: int


def to_gray_uint8(image, name: str = "image") -> np.ndarray:
    """Convert an image to 8-bit grayscale ``(H, W)`` for OpenCV.

    Accepted: ``uint8`` (as is); ``uint16`` (divided by 257); floating point,
    taken as [0, 1] when its maximum is ≤ 1 and as [0, 255] otherwise, then
    clipped and rounded; 1, 3 (BGR) or 4 (BGRA) channels.

    Raises:
      TypeError: not a NumPy array, or an unsupported dtype.
      ValueError: empty, larger than :data:`ovs_jax.validation.MAX_IMAGE_PIXELS`, wrong
        number of dimensions/channels, or NaN/inf pixels.
    """
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ValueError(f"{name} is empty (shape {image.shape})")
    if image.ndim >= 2:
        check_image_size(image.shape[1], image.shape[0], name)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise ValueError(f"{name} must be (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    if image.dtype == np.uint8:
        img = image
    elif image.dtype == np.uint16:
        img = (image // 257).astype(np.uint8)
    elif np.issubdtype(image.dtype, np.floating):
        if not np.all(np.isfinite(image)):
            raise ValueError(f"{name} contains non-finite pixels")
        scale = 255.0 if float(image.max()) <= 1.0 else 1.0
        img = np.clip(np.rint(image * scale), 0, 255).astype(np.uint8)
    else:
        raise TypeError(f"{name} must be uint8, uint16 or floating point, got {image.dtype}")
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img)


class ImageFeatures(NamedTuple):
    """Keypoints and descriptors of one image (see :func:`describe_image`); pass it
    as ``goal_image`` to :func:`match_features` / :func:`ovs_jax.estimate_goal_pose`
    to describe a fixed goal image once instead of at every call.

    Attributes:
      pixels: ``(K, 2)`` keypoint (u, v).
      descriptors: ``(K, D)`` (float32 for SIFT, uint8 for ORB), or None when K = 0.
      detector: ``"sift"`` or ``"orb"``; max_features: the cap used.
      shape: ``(H, W)`` of the image.
    """

    pixels: np.ndarray
    descriptors: np.ndarray | None
    detector: str
    max_features: int | None
    shape: tuple[int, int]


MIN_IMAGE_SIDE = 2
"""Images narrower or lower than this have no keypoints (OpenCV's ORB fails on them)."""


def describe_image(image, *, detector: str = "sift", max_features: int | None = None):
    """Detect and describe keypoints of an image once: :class:`ImageFeatures`.

    An image with a side below :data:`MIN_IMAGE_SIDE` has no keypoints (K = 0).
    """
    check_max_features(max_features)
    gray = to_gray_uint8(image, "image")
    det, _ = make_detector(detector, max_features)
    if min(gray.shape) < MIN_IMAGE_SIDE:
        return ImageFeatures(np.zeros((0, 2)), None, detector, max_features, gray.shape)
    try:
        kps, desc = det.detectAndCompute(gray, None)
    except cv2.error as exc:  # pragma: no cover - OpenCV's own limits beyond the checks
        raise ValueError(
            f"OpenCV {detector} cannot describe the {gray.shape} image: {exc}"
        ) from exc
    pix = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
    return ImageFeatures(pix, desc, detector, max_features, gray.shape)


def check_max_features(max_features):
    """Raise ``ValueError`` unless ``max_features`` is None or an int >= 1."""
    if max_features is None:
        return
    if isinstance(max_features, bool) or not isinstance(max_features, int | np.integer):
        raise TypeError(f"max_features must be an int or None, got {type(max_features).__name__}")
    if int(max_features) < 1:
        raise ValueError(f"max_features must be >= 1 or None, got {max_features}")


def make_detector(kind: str, max_features: int | None):
    """The OpenCV detector ``"sift"`` or ``"orb"`` keeping at most ``max_features``
    keypoints (None: SIFT all, ORB 2000), and its descriptor norm for matching."""
    if kind == "sift":
        return cv2.SIFT_create(nfeatures=int(max_features or 0)), cv2.NORM_L2
    if kind == "orb":
        return cv2.ORB_create(nfeatures=int(max_features or 2000)), cv2.NORM_HAMMING
    raise ValueError(f"detector must be one of {DETECTORS}, got {kind!r}")


def match_features(
    image,
    goal_image,
    *,
    detector: str = "sift",
    ratio: float = 0.85,
    max_features: int | None = None,
) -> FeatureMatches:
    """Detect, describe and match keypoints with Lowe's ratio test.

    For each current keypoint the two nearest goal descriptors (brute force,
    L2 for SIFT, Hamming for ORB) are found; the match is kept when
    ``d_1 < ratio · d_2``. SIFT is the default (SURF, the paper's choice, is
    non-free and not in the pip wheels); ORB is the fast option.

    Args:
      image: current image (see :func:`to_gray_uint8` for accepted formats).
      goal_image: goal image, or its :class:`ImageFeatures` (computed once).
      detector: ``"sift"`` or ``"orb"``.
      ratio: Lowe ratio in (0, 1] (the authors used 0.85).
      max_features: cap on keypoints per image (None: SIFT unlimited, ORB 2000).

    Returns:
      :class:`FeatureMatches` (possibly empty, e.g. for a blank image).
    """
    if not (0.0 < float(ratio) <= 1.0):
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    check_max_features(max_features)
    if isinstance(goal_image, ImageFeatures):
        if (goal_image.detector, goal_image.max_features) != (detector, max_features):
            raise ValueError(
                f"goal features were computed with detector={goal_image.detector!r}, "
                f"max_features={goal_image.max_features}; this call asks for "
                f"detector={detector!r}, max_features={max_features}"
            )
        goal = goal_image
    else:
        goal = describe_image(goal_image, detector=detector, max_features=max_features)
    cur = describe_image(image, detector=detector, max_features=max_features)
    _, norm = make_detector(detector, max_features)
    n1, n2 = len(cur.pixels), len(goal.pixels)
    empty = FeatureMatches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), n1, n2)
    if cur.descriptors is None or goal.descriptors is None or n1 == 0 or n2 < 2:
        return empty
    if norm == cv2.NORM_HAMMING:
        best, d1, d2 = hamming_two_nearest(cur.descriptors, goal.descriptors)
        keep = d1 < ratio * d2
        query, train, dist = np.flatnonzero(keep), best[keep], d1[keep]
    else:
        pairs = cv2.BFMatcher(norm).knnMatch(cur.descriptors, goal.descriptors, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
        query = [m.queryIdx for m in good]
        train = [m.trainIdx for m in good]
        dist = np.array([m.distance for m in good], dtype=np.float64)
    if len(query) == 0:
        return empty
    return FeatureMatches(cur.pixels[query], goal.pixels[train], dist, n1, n2)


def hamming_two_nearest(descriptors, goal_descriptors, *, block: int = 1024):
    """The two nearest goal descriptors of each binary descriptor (brute force, exact).

    Each ``(n, B)`` ``uint8`` row is ``8B`` bits; with bits as signs ``s ∈ {−1, +1}^{8B}``
    the Hamming distance is ``d(a, b) = (8B − s_a · s_b) / 2``, so the distances of
    all pairs are one float32 matrix product (exact: integers ≤ 8B), done in blocks
    of ``block`` rows (memory ``4 · block · m`` bytes). The same distances as OpenCV's
    ``BFMatcher(NORM_HAMMING).knnMatch(k=2)``, several times faster on one core.

    Args:
      descriptors: ``(n, B)`` uint8 (ORB: B = 32).
      goal_descriptors: ``(m, B)`` uint8, ``m >= 2``.

    Returns:
      ``(best (n,) int index into the goal, d1 (n,), d2 (n,))`` float64: the nearest
      and second nearest distances (``d1 <= d2``; where they tie, ``best`` is one of
      the tied indices — a ratio test ``d1 < r d2`` rejects it either way).
    """
    a, g = np.asarray(descriptors), np.asarray(goal_descriptors)
    if a.dtype != np.uint8 or g.dtype != np.uint8 or a.ndim != 2 or g.ndim != 2:
        raise ValueError(
            f"binary descriptors must be (n, B) uint8 arrays, got {a.dtype} {a.shape} and "
            f"{g.dtype} {g.shape}"
        )
    if a.shape[1] != g.shape[1] or g.shape[0] < 2:
        raise ValueError(
            f"need descriptors of one width and >= 2 goal rows, got {a.shape} and {g.shape}"
        )
    bits = 8 * a.shape[1]
    goal_signs = (np.unpackbits(g, axis=1).astype(np.float32) * 2 - 1).T  # a view, no copy
    best = np.empty(a.shape[0], np.int64)
    top = np.empty((2, a.shape[0]))
    for lo in range(0, a.shape[0], block):
        signs = np.unpackbits(a[lo : lo + block], axis=1).astype(np.float32) * 2 - 1
        dot = signs @ goal_signs  # (rows, m): s_a · s_b, larger is nearer (transposed GEMM)
        rows = np.arange(dot.shape[0])
        i1 = np.argmax(dot, axis=1)
        b1 = dot[rows, i1]
        dot[rows, i1] = -np.inf
        best[lo : lo + block] = i1
        top[:, lo : lo + block] = (bits - np.stack([b1, dot.max(axis=1)])) / 2
    return best, top[0], top[1]


def backproject_depth(camera: Camera, pixels, depth_map):
    """Back-project pixels into the camera frame with a metric depth map.

    Depth (along the optical axis) is read at the rounded pixel
    ``depth_map[round(v), round(u)]``; the point is
    ``((u - cx) Z / fx, (v - cy) Z / fy, Z)`` at the keypoint's sub-pixel (u, v).
    Pixels outside the map, and depths ≤ 0, NaN or inf, are marked invalid.

    Args:
      camera: :class:`Camera` (its size must match the depth map).
      pixels: ``(M, 2)`` (u, v).
      depth_map: ``(height, width)`` float depths [m].

    Returns:
      ``(points (M, 3) float64, valid (M,) bool)``; invalid rows are zero.
    """
    depth_map = np.asarray(depth_map)
    if depth_map.shape != (camera.height, camera.width):
        raise ValueError(
            f"depth map must have shape (height, width) = "
            f"{(camera.height, camera.width)}, got {depth_map.shape}"
        )
    if not np.issubdtype(depth_map.dtype, np.floating):
        raise TypeError(f"depth map must be floating point (metres), got {depth_map.dtype}")
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    cols = np.rint(pixels[:, 0]).astype(np.int64)
    rows = np.rint(pixels[:, 1]).astype(np.int64)
    inside = (cols >= 0) & (cols < camera.width) & (rows >= 0) & (rows < camera.height)
    z = np.zeros(len(pixels))
    z[inside] = depth_map[rows[inside], cols[inside]]
    valid = inside & np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    fx, fy, cx, cy = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    pts = np.stack([(pixels[:, 0] - cx) * z / fx, (pixels[:, 1] - cy) * z / fy, z], -1)
    return pts, valid

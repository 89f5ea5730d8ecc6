"""Global positioning on synthetic scenes with known centres and points (up to a similarity)."""

from __future__ import annotations

import numpy as np
import pytest

from glob3r_ns.geometry import project, relative_pose, so3_exp, umeyama
from glob3r_ns.positioning import PositioningConfig, global_positioning
from glob3r_ns.rotation_averaging import average_rotations
from glob3r_ns.types import Cameras, PairMatches, Tracks
from glob3r_ns.view_graph import build_view_graph, initial_rotations, shared_track_counts

PARAMS = np.array(
    [
        [500.0, 500.0, 320.0, 240.0, 0.02, -0.01, 0.0, 0.0],
        [420.0, 430.0, 300.0, 250.0, -0.03, 0.0, 0.001, -0.001],
    ]
)


def _in_view(X_cam: np.ndarray, uv: np.ndarray, w: int, h: int) -> np.ndarray:
    """Points in front, inside the image, and inside the field of view before distortion (far
    outside it the distortion polynomial folds points back into the image)."""
    z = X_cam[:, 2]
    fov = np.abs(X_cam[:, :2]).max(1) < 0.9 * np.maximum(z, 1e-9)
    return (z > 0.1) & fov & (uv[:, 0] > 0) & (uv[:, 0] < w) & (uv[:, 1] > 0) & (uv[:, 1] < h)


def _scene(n: int, num_points: int, seed: int, visibility: float = 0.5):
    """Cameras on a ring looking at a cube of points; two cameras with distortion alternate.

    Returns rotations (n,3,3), centres (n,3), points (P,3), cameras, camera_of_image and noise-free
    tracks (pixels with the +0.5 convention are what ``project`` returns).
    """
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    C = np.stack([4 * np.cos(angle), 4 * np.sin(angle), 0.3 * rng.normal(size=n)], 1)
    R = []
    for c in C:
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R.append(np.stack([x, np.cross(z, x), z]))
    R = np.array(R) @ so3_exp(rng.normal(size=(n, 3)) * 0.05)
    X = rng.uniform(-1.5, 1.5, size=(num_points, 3))
    cameras = Cameras(PARAMS.copy(), np.array([[640, 480], [600, 500]]))
    camera_of_image = np.arange(n) % 2
    images, points, uvs = [], [], []
    for i in range(n):
        X_cam = X @ R[i].T - R[i] @ C[i]
        uv = project(X_cam, PARAMS[camera_of_image[i]])
        w, h = cameras.sizes[camera_of_image[i]]
        seen = _in_view(X_cam, uv, w, h)
        seen &= rng.random(num_points) < visibility
        idx = np.flatnonzero(seen)
        images.append(np.full(idx.shape[0], i))
        points.append(idx)
        uvs.append(uv[idx])
    image_ids = np.concatenate(images).astype(np.int64)
    tracks = Tracks(
        image_ids,
        np.concatenate(points).astype(np.int64),
        np.concatenate(uvs),
        np.ones(image_ids.shape[0]),
        num_points,
    )
    return R, C, X, cameras, camera_of_image, tracks


def _errors(result, C: np.ndarray, X: np.ndarray, images: np.ndarray | None = None):
    """Max centre error and median/max point error after a similarity fit, relative to the extent."""
    images = np.flatnonzero(result.poses.registered) if images is None else images
    s, Ra, ta = umeyama(result.poses.centers[images], C[images])
    extent = np.ptp(C, axis=0).max()
    c_err = np.linalg.norm(s * result.poses.centers[images] @ Ra.T + ta - C[images], axis=1) / extent
    m = result.point_mask
    p_err = np.linalg.norm(s * result.points[m] @ Ra.T + ta - X[m], axis=1) / extent
    return c_err.max(), np.median(p_err), p_err.max()


def test_noise_free_scene_is_recovered_up_to_similarity():
    R, C, X, cameras, cam_of, tracks = _scene(16, 300, seed=0)
    result = global_positioning(R, np.ones(16, dtype=bool), tracks, cameras, cam_of)
    assert result.poses.registered.all()
    assert result.point_mask.all()
    c_err, _, p_max = _errors(result, C, X)
    assert c_err < 1e-6 and p_max < 1e-6
    # rotations are passed through, translations are t = -R c
    np.testing.assert_allclose(result.poses.R, R)
    assert result.inlier_observations.all()
    assert result.depths.min() >= 1.0 - 1e-12  # the depth bound that fixes the scale


def test_pixel_noise_and_outlier_observations():
    R, C, X, cameras, cam_of, tracks = _scene(20, 400, seed=1)
    rng = np.random.default_rng(11)
    uv = tracks.uv + rng.normal(size=tracks.uv.shape) * 0.5
    outlier = rng.random(tracks.num_observations) < 0.05
    uv[outlier] = rng.uniform([0, 0], [600, 480], size=(int(outlier.sum()), 2))
    noisy = Tracks(tracks.image_ids, tracks.point_ids, uv, tracks.confidence, tracks.num_points)
    uv_before = noisy.uv.copy()
    result = global_positioning(R, np.ones(20, dtype=bool), noisy, cameras, cam_of)
    np.testing.assert_array_equal(noisy.uv, uv_before)  # inputs untouched
    c_err, p_med, _ = _errors(result, C, X)
    assert c_err < 5e-3 and p_med < 2e-3
    assert np.mean(~result.inlier_observations[outlier]) > 0.9
    assert np.mean(~result.inlier_observations[~outlier]) < 0.01


def test_confidence_weights_down_weight_bad_observations():
    R, C, X, cameras, cam_of, tracks = _scene(12, 300, seed=2)
    rng = np.random.default_rng(5)
    uv = tracks.uv.copy()
    bad = rng.random(tracks.num_observations) < 0.1
    uv[bad] += rng.normal(size=(int(bad.sum()), 2)) * 8.0  # moderate errors the kernel barely sees
    conf = np.where(bad, 1e-3, 1.0)
    plain = Tracks(tracks.image_ids, tracks.point_ids, uv, np.ones_like(conf), tracks.num_points)
    weighted = Tracks(tracks.image_ids, tracks.point_ids, uv, conf, tracks.num_points)
    config = PositioningConfig(initial_kernel="none", kernel="none")
    err_plain = _errors(global_positioning(R, np.ones(12, bool), plain, cameras, cam_of, config), C, X)[0]
    err_weighted = _errors(global_positioning(R, np.ones(12, bool), weighted, cameras, cam_of, config), C, X)[
        0
    ]
    assert err_weighted < 0.2 * err_plain


def test_unregistered_images_and_weak_points_are_dropped():
    n = 14
    R, C, X, cameras, cam_of, tracks = _scene(n, 300, seed=3)
    registered = np.ones(n, dtype=bool)
    registered[5] = False  # rotation averaging could not place it
    keep = tracks.image_ids != 9  # image 9 has no observations at all
    # point 0 keeps a single observation in a registered image
    obs0 = np.flatnonzero((tracks.point_ids == 0) & keep & (tracks.image_ids != 5))
    keep[obs0[1:]] = False
    sub = Tracks(
        tracks.image_ids[keep],
        tracks.point_ids[keep],
        tracks.uv[keep],
        tracks.confidence[keep],
        tracks.num_points,
    )
    result = global_positioning(R, registered, sub, cameras, cam_of)
    expected = registered.copy()
    expected[9] = False
    np.testing.assert_array_equal(result.poses.registered, expected)
    np.testing.assert_allclose(result.poses.R[[5, 9]], np.tile(np.eye(3), (2, 1, 1)))
    np.testing.assert_allclose(result.poses.t[[5, 9]], 0.0)
    assert not result.point_mask[0]
    np.testing.assert_allclose(result.points[0], 0.0)
    # observations of image 5 were not used
    assert not result.inlier_observations[sub.image_ids == 5].any()
    c_err, _, p_max = _errors(result, C, X)
    assert c_err < 1e-6 and p_max < 1e-6


def test_nothing_to_place_returns_unregistered():
    R, _C, _X, cameras, cam_of, tracks = _scene(6, 50, seed=4)
    registered = np.zeros(6, dtype=bool)
    registered[2] = True
    result = global_positioning(R, registered, tracks, cameras, cam_of)
    assert not result.poses.registered.any() and not result.point_mask.any()


def test_mismatched_inputs_are_rejected():
    R, _C, _X, cameras, cam_of, tracks = _scene(6, 50, seed=5)
    with pytest.raises(ValueError, match="must agree"):
        global_positioning(R[:5], np.ones(6, bool), tracks, cameras, cam_of)


def test_sequence_scene_with_banded_camera_system():
    """A long forward walk (sparse reduced camera system) with pixel noise."""
    rng = np.random.default_rng(6)
    n, P = 60, 1500
    C = np.stack([0.5 * np.arange(n), 0.2 * rng.normal(size=n), 0.2 * rng.normal(size=n)], 1)
    R = so3_exp(rng.normal(size=(n, 3)) * 0.05)
    X = np.stack([rng.uniform(-4, 0.5 * n + 4, P), rng.uniform(-3, 3, P), rng.uniform(4, 9, P)], 1)
    params = PARAMS[0]
    images, points, uvs = [], [], []
    for i in range(n):
        X_cam = X @ R[i].T - R[i] @ C[i]
        uv = project(X_cam, params)
        seen = _in_view(X_cam, uv, 640, 480)
        idx = np.flatnonzero(seen & (rng.random(P) < 0.6))
        images.append(np.full(idx.shape[0], i))
        points.append(idx)
        uvs.append(uv[idx] + rng.normal(size=(idx.shape[0], 2)) * 0.5)
    ids = np.concatenate(images).astype(np.int64)
    tracks = Tracks(
        ids, np.concatenate(points).astype(np.int64), np.concatenate(uvs), np.ones(ids.shape[0]), P
    )
    cameras = Cameras(params[None], np.array([[640, 480]]))
    result = global_positioning(R, np.ones(n, bool), tracks, cameras, np.zeros(n, np.int64))
    assert result.poses.registered.all()
    c_err, p_med, _ = _errors(result, C, X)
    assert c_err < 5e-3 and p_med < 2e-3


def test_view_graph_rotation_averaging_and_positioning_chain():
    """The three global-initialisation stages in order, on relative poses with rotation noise."""
    n = 16
    R, C, X, cameras, cam_of, tracks = _scene(n, 300, seed=7)
    rng = np.random.default_rng(8)
    t = -np.einsum("nij,nj->ni", R, C)
    counts = shared_track_counts(tracks, n).toarray()
    matches = []
    for i in range(n):
        for j in range(i + 1, n):
            if counts[i, j] >= 20:
                R_ji, t_ji = relative_pose(R[i], t[i], R[j], t[j])
                R_ji = so3_exp(rng.normal(size=3) * np.radians(0.3)) @ R_ji
                empty = np.zeros((0, 2))
                kp = np.zeros(0, np.int64)
                matches.append(
                    PairMatches(
                        i, j, kp, kp, empty, empty, np.zeros(0), R_ji, t_ji / np.linalg.norm(t_ji), 50
                    )
                )
    graph = build_view_graph(matches, tracks, n)
    assert graph.component.all()
    rotations = average_rotations(graph, initial_rotations(graph))
    assert rotations.inlier.all()
    result = global_positioning(rotations.rotations, rotations.registered, tracks, cameras, cam_of)
    assert result.poses.registered.all()
    c_err, p_med, _ = _errors(result, C, X)
    assert c_err < 5e-3 and p_med < 2e-3

"""Tests of the synthetic scene generator: shapes, determinism, exact geometry, export."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from glob3r_ns.geometry import pixels_to_rays, project, relative_pose
from glob3r_ns.image_io import detect_ordered, load_image_set
from glob3r_ns.synthetic import SyntheticConfig, look_at, render_scene, write_scene

SMALL = SyntheticConfig(num_images=3, width=96, height=72, focal=84.0, arc_deg=12.0)


@pytest.fixture(scope="module")
def small_scene():
    return render_scene(SMALL)


def _backproject(scene, i, uv):
    """World points (M, 3) seen at pixels uv (M, 2) (+0.5 convention) of view i through its depth."""
    p = scene.cameras.params[0]
    col, row = np.floor(uv).astype(int).T
    z = scene.depths[i][row, col].astype(np.float64)
    rays = pixels_to_rays(uv, p)
    X_cam = rays / rays[:, 2:3] * z[:, None]
    R, t = scene.poses.R[i], scene.poses.t[i]
    return (X_cam - t) @ R, z  # x_world = R^T (x_cam - t)


def _pixel_centres(w, h):
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    return np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], -1)


@pytest.mark.parametrize("trajectory", ["orbit", "walk", "random"])
def test_shapes_names_and_order(trajectory):
    cfg = replace(SMALL, trajectory=trajectory, num_images=4)
    s = render_scene(cfg)
    assert len(s.images) == len(s.depths) == len(s.names) == 4
    for img, d in zip(s.images, s.depths):
        assert img.shape == (72, 96, 3) and img.dtype == np.uint8
        assert d.shape == (72, 96) and d.dtype == np.float32
        assert (d >= 0).all() and (d > 0).mean() > 0.5  # mostly surfaces, some sky
    assert s.poses.R.shape == (4, 3, 3) and s.poses.t.shape == (4, 3) and s.poses.registered.all()
    np.testing.assert_allclose(
        s.poses.R @ np.swapaxes(s.poses.R, 1, 2), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(s.poses.R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(s.cameras.params[0], [84.0, 84.0, 48.0, 36.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(s.cameras.sizes, [[96, 72]])
    assert s.ordered == (trajectory != "random")
    assert detect_ordered(s.names).ordered == s.ordered
    assert len(set(s.names)) == 4


def test_determinism_with_seed(small_scene):
    again = render_scene(SMALL)
    for a, b in zip(small_scene.images, again.images):
        np.testing.assert_array_equal(a, b)
    other = render_scene(replace(SMALL, seed=1))
    diff = np.abs(other.images[0].astype(int) - small_scene.images[0].astype(int)).mean()
    assert diff > 10  # a different seed gives different textures/layout
    noisy = render_scene(replace(SMALL, noise=4.0, num_images=1, arc_deg=0.0))
    clean = render_scene(replace(SMALL, num_images=1, arc_deg=0.0))
    res = noisy.images[0].astype(float) - clean.images[0].astype(float)
    assert 3.0 < res.std() < 5.0


def test_look_at_points_the_optical_axis_at_target():
    c, target = np.array([1.0, -5.0, 2.0]), np.array([0.0, 0.5, 0.5])
    R, t = look_at(c, target, roll=0.1)
    x = R @ target + t
    assert x[2] > 0 and np.allclose(x[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(-R.T @ t, c, atol=1e-12)
    # no roll: the image x axis is horizontal and image rows go down the world z axis
    R0, _ = look_at(c, target)
    assert abs(R0[0, 2]) < 1e-12 and R0[1, 2] < 0


def test_depth_points_lie_on_scene_surfaces(small_scene):
    """Back-projected depth must hit the analytic surfaces exactly (ground z = 0, wall y = 4)."""
    uv = _pixel_centres(96, 72)
    X, z = _backproject(small_scene, 0, uv)
    valid = z > 0
    on_ground = np.abs(X[:, 2]) < 1e-4  # float32 depth: ~1e-7 relative of a ~10 m depth
    on_wall = np.abs(X[:, 1] - 4.0) < 1e-4
    assert (on_ground | on_wall)[valid].mean() > 0.4
    assert (X[valid, 2] > -1e-4).all()  # nothing below the ground
    assert (X[valid, 1] < 4.0 + 1e-4).all()  # nothing behind the wall


@pytest.mark.parametrize("k1", [0.0, -0.12])
def test_depth_reprojects_consistently_between_views(k1):
    """View A's depth, reprojected into view B, matches B's depth and colour where visible."""
    s = render_scene(replace(SMALL, k1=k1))
    p = s.cameras.params[0]
    uv_a = _pixel_centres(96, 72)
    X, z = _backproject(s, 0, uv_a)
    R, t = s.poses.R[2], s.poses.t[2]
    Xb = X @ R.T + t
    uv_b = project(Xb, p)
    inside = (z > 0) & (uv_b[:, 0] >= 0.5) & (uv_b[:, 0] < 95.5) & (uv_b[:, 1] >= 0.5) & (uv_b[:, 1] < 71.5)
    # sample B at the nearest pixel centre when the projection falls within 0.1 px of it
    near = inside & (np.abs(uv_b - np.round(uv_b - 0.5) - 0.5).max(1) < 0.1)
    col, row = np.floor(uv_b[near]).astype(int).T
    zb = s.depths[2][row, col]
    visible = np.abs(zb - Xb[near, 2]) < 0.01 * Xb[near, 2]
    assert near.sum() > 200 and visible.mean() > 0.8
    ca = s.images[0].reshape(-1, 3)[near][visible].astype(float)
    cb = s.images[2][row, col][visible].astype(float)
    assert np.median(np.abs(ca - cb)) < 12.0  # same surface point, same colour (up to sampling)
    # and the exact depth of the ray through B's pixel centre equals that point's z to 1 mm
    # when A's pixel hits it within 0.1 px on a smooth surface
    assert np.median(np.abs(zb[visible] - Xb[near, 2][visible])) < 0.005


@pytest.mark.parametrize("k1", [0.0, 0.15])
def test_world_points_match_depth_maps(k1):
    s = render_scene(replace(SMALL, k1=k1))
    uv = _pixel_centres(96, 72)
    for i in range(3):
        X = s.world_points(i, uv)
        z = (X @ s.poses.R[i].T + s.poses.t[i])[:, 2]
        sky = s.depths[i].ravel() == 0
        np.testing.assert_array_equal(np.isnan(z), sky)
        np.testing.assert_allclose(z[~sky], s.depths[i].ravel()[~sky], rtol=1e-6)  # float32 depth maps
        # and the points project back onto the pixels they came from
        back = project(X[~sky] @ s.poses.R[i].T + s.poses.t[i], s.cameras.params[0])
        np.testing.assert_allclose(back, uv[~sky], atol=1e-8)


def test_distortion_moves_pixels_radially():
    flat = render_scene(replace(SMALL, num_images=1, arc_deg=0.0))
    bent = render_scene(replace(SMALL, num_images=1, arc_deg=0.0, k1=-0.15))
    # the principal point sees the same ray with and without distortion
    assert abs(float(flat.depths[0][36, 48]) - float(bent.depths[0][36, 48])) < 1e-3 * flat.depths[0][36, 48]
    # a corner pixel does not: k1 < 0 (barrel) shows more of the scene there
    assert not np.allclose(flat.depths[0][2:6, 2:6], bent.depths[0][2:6, 2:6], rtol=1e-3)


def test_sift_finds_many_correct_matches_between_neighbours():
    """Texture must be rich enough for SIFT: neighbouring views (5.3 degrees apart, as in the
    20-view default orbit) give hundreds of matches that agree with the exact geometry."""
    cfg = SyntheticConfig(num_images=2, arc_deg=100.0 / 19.0)
    s = render_scene(cfg)
    sift = cv2.SIFT_create()
    kps, descs = zip(*[sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in s.images])
    pairs = cv2.BFMatcher().knnMatch(descs[0], descs[1], k=2)
    good = [a for a, b in pairs if a.distance < 0.8 * b.distance]
    uv0 = np.array([kps[0][m.queryIdx].pt for m in good]) + 0.5  # cv2: pixel centre at 0.0
    uv1 = np.array([kps[1][m.trainIdx].pt for m in good]) + 0.5
    X = s.world_points(0, uv0)  # exact surface points of view 0's keypoints
    R, t = relative_pose(s.poses.R[0], s.poses.t[0], s.poses.R[1], s.poses.t[1])
    Xc0 = X @ s.poses.R[0].T + s.poses.t[0]
    err = np.linalg.norm(project(Xc0 @ R.T + t, s.cameras.params[0]) - uv1, axis=1)
    correct = ~np.isnan(err) & (err < 2.0)
    assert correct.sum() >= 400
    assert correct.mean() > 0.85


def test_write_scene_round_trip(tmp_path, small_scene):
    img_dir = write_scene(small_scene, tmp_path / "scene", write_depths=True)
    assert img_dir == tmp_path / "scene" / "images"
    meta = json.loads((tmp_path / "scene" / "transforms.json").read_text())
    p = small_scene.cameras.params[0]
    assert meta["camera_model"] == "OPENCV"
    assert (meta["w"], meta["h"]) == (96, 72)
    np.testing.assert_allclose([meta[k] for k in ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")], p)
    assert [f["file_path"] for f in meta["frames"]] == [f"images/{n}" for n in small_scene.names]
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL -> OpenCV camera axes
    for i, frame in enumerate(meta["frames"]):
        c2w = np.asarray(frame["transform_matrix"]) @ flip
        R = c2w[:3, :3].T
        t = -R @ c2w[:3, 3]
        np.testing.assert_allclose(R, small_scene.poses.R[i], atol=1e-9)
        np.testing.assert_allclose(t, small_scene.poses.t[i], atol=1e-9)
        img = cv2.cvtColor(cv2.imread(str(tmp_path / "scene" / frame["file_path"])), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(img, small_scene.images[i])
        mm = cv2.imread(str(tmp_path / "scene" / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16
        np.testing.assert_allclose(mm / 1000.0, small_scene.depths[i], atol=0.0005 + 1e-6)
    # the OpenGL camera looks down its -z axis: the scene target is in front of every camera
    centre_gl = np.asarray(meta["frames"][0]["transform_matrix"])
    view_dir = -centre_gl[:3, 2]
    to_target = np.array([0.0, 0.3, 0.6]) - centre_gl[:3, 3]
    assert view_dir @ to_target / np.linalg.norm(to_target) > 0.99
    # and image_io reads the written folder back as the same ordered sequence
    loaded = load_image_set(img_dir, max_size=None)
    assert loaded.names == small_scene.names and loaded.ordered
    for a, b in zip(loaded.images, small_scene.images):
        np.testing.assert_array_equal(a, b)


def test_invalid_config_raises():
    with pytest.raises(ValueError, match="trajectory"):
        render_scene(replace(SMALL, trajectory="spiral"))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        render_scene(replace(SMALL, num_images=0))
    with pytest.raises(ValueError, match="cannot be inverted"):
        render_scene(replace(SMALL, k1=-0.9))


@pytest.mark.parametrize("k1", [0.0, -0.2])
def test_culled_cast_equals_brute_force_reference(k1):
    """The screen-window culling of bounded primitives must not change a single ray."""
    from glob3r_ns import synthetic as syn

    cfg = SyntheticConfig(num_images=6, width=80, height=60, trajectory="random", k1=k1, seed=3)
    rng = np.random.default_rng(cfg.seed)
    prims = syn._build_scene(rng)
    R, t = syn._trajectory(cfg, rng)
    params = np.array([70.0, 70.0, 40.0, 30.0, k1, 0, 0, 0])
    grid = syn._ray_grid(np.ascontiguousarray(np.moveaxis(syn._camera_rays(params, 80, 60, 2), -1, 0)))
    # views from the trajectory plus one from inside a box's bounding sphere and one looking away
    box = prims[2]
    inside_R, inside_t = look_at(box.centre + [0.0, 0.0, box.half[2] + 0.05], box.centre + [3.0, 0.0, 0.0])
    away_R, away_t = look_at(np.array([0.0, -5.0, 1.0]), np.array([0.0, -10.0, 1.0]))
    for Ri, ti in [*zip(R, t), (inside_R, inside_t), (away_R, away_t)]:
        centre = -Ri.T @ ti
        fast_t, fast_rgb = syn._cast(prims, grid, Ri, centre, colour=True, cull=True)
        ref_t, ref_rgb = syn._cast(prims, grid, Ri, centre, colour=True, cull=False)
        # the same ray hits the same surface; the depth may differ in the last bit (a matrix
        # product over a culled subset of rays can round differently on a multi-threaded BLAS)
        np.testing.assert_array_equal(np.isfinite(fast_t), np.isfinite(ref_t))
        np.testing.assert_allclose(fast_t, ref_t, rtol=1e-12, atol=0)
        np.testing.assert_allclose(fast_rgb, ref_rgb, rtol=0, atol=1e-9)


def test_ring_scene_closed_orbit_sees_texture_all_around():
    n = 8
    cfg = SyntheticConfig(num_images=n, width=64, height=48, arc_deg=360.0, scene="ring", supersample=1)
    scene = render_scene(cfg)
    centres = scene.poses.centers
    # closed orbit: equal steps of 45 deg, and the last view is one step before the first
    steps = np.linalg.norm(np.diff(np.vstack([centres, centres[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(steps, steps[0], rtol=1e-9)
    np.testing.assert_allclose(steps[0], 2 * 6.0 * np.sin(np.radians(22.5)), rtol=1e-9)
    for depth in scene.depths:
        assert np.mean(depth > 0) > 0.98  # walls all around: (almost) no sky in any view
    with pytest.raises(ValueError, match="scene"):
        render_scene(SyntheticConfig(num_images=2, scene="nowhere"))

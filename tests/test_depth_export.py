"""Dense depth export: PNG units, .npy and depth_file_path read back by nerfstudio's own depth
loader; dense_pc.ply; the undistorted COLMAP output read as gsplat / 3DGS read it."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from glob3r_ns.export import export_reconstruction, full_resolution_params
from glob3r_ns.geometry import distort, project
from glob3r_ns.types import Cameras, DenseDepth
from tests.test_export import FULL_SIZE, make_synthetic_scene

pycolmap = pytest.importorskip("pycolmap")


def _full(d: np.ndarray) -> np.ndarray:
    return cv2.resize(d, FULL_SIZE, interpolation=cv2.INTER_NEAREST)


def test_depth_round_trip_through_nerfstudio_loader(tmp_path):
    from nerfstudio.data.utils.data_utils import get_depth_image_from_path

    from dataparsers.glob3r_dataparser import read_ascii_ply

    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True, num_images=4)
    res = export_reconstruction(recon, images, tmp_path / "out", num_downscales=1)
    meta = json.loads(res.transforms_path.read_text())
    scale = meta["depth_unit_scale_factor"]
    assert scale == pytest.approx(1e-3)
    w, h = FULL_SIZE
    for frame in meta["frames"]:
        i = frame["colmap_im_id"] - 1
        expected = _full(recon.dense.depth[i])
        png = get_depth_image_from_path(tmp_path / "out" / frame["depth_file_path"], h, w, scale)[..., 0].numpy()
        np.testing.assert_allclose(png, expected, atol=0.5e-3 + 1e-6)  # 1/1000 scene units, rounded
        assert np.all(png[expected == 0] == 0)
        npy = get_depth_image_from_path(tmp_path / "out" / frame["depth_npy_file_path"], h, w, 1.0)[..., 0].numpy()
        np.testing.assert_array_equal(npy, expected)
        half = cv2.imread(str(tmp_path / "out" / "depths_2" / Path(frame["depth_file_path"]).name), -1)
        assert half.shape == (h // 2, w // 2)
    xyz, rgb = read_ascii_ply(tmp_path / "out" / meta["dense_ply_file_path"])
    assert len(xyz) > 100 and rgb.shape == xyz.shape
    # the fused points lie at the depths of the maps: 3..5 scene units from the cameras
    world = np.linalg.solve(np.array(meta["applied_transform"])[:, :3], (xyz - np.array(meta["applied_transform"])[:, 3]).T).T
    dist = np.linalg.norm(world[:, None] - recon.poses.centers[None], axis=2).min(1)
    assert np.percentile(dist, 99) < 5.0 * 1.5


def _read_like_gsplat(root: Path):
    """What gsplat's examples/datasets/colmap.py needs: PINHOLE / SIMPLE_PINHOLE cameras (no
    distortion to undo), every image of the model in images/ at the camera's size."""
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    out = {}
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        assert cam.model.name in ("PINHOLE", "SIMPLE_PINHOLE"), cam.model.name
        p = cam.params
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if cam.model.name == "SIMPLE_PINHOLE" else tuple(p)
        img = cv2.imread(str(root / "images" / image.name))
        assert img is not None and img.shape[:2] == (cam.height, cam.width)
        out[image.name] = (image, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), cam)
    return rec, out


def test_undistorted_output_is_pinhole_and_consistent(tmp_path):
    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True, num_images=4, num_points=200)
    params = recon.cameras.params.copy()
    params[:, 4] = -0.15  # strong enough that undistortion visibly moves pixels
    tr = recon.tracks
    X = np.einsum("oij,oj->oi", recon.poses.R[tr.image_ids], recon.points[tr.point_ids]) + recon.poses.t[tr.image_ids]
    uv = project(X, params[0])  # observations exact under the stronger distortion
    recon = replace(
        recon, cameras=Cameras(params, recon.cameras.sizes, recon.cameras.model), tracks=replace(tr, uv=uv)
    )
    # a depth map that is a known function of the ray: z = 3 + 4 x (x: undistorted normalised)
    from glob3r_ns.geometry import pixels_to_rays

    h, w = recon.dense.depth[0].shape
    vv, uu = np.mgrid[0:h, 0:w]
    rays = pixels_to_rays(np.stack([uu + 0.5, vv + 0.5], -1).astype(np.float64), params[0])
    analytic = (3.0 + 4.0 * rays[..., 0] / rays[..., 2]).astype(np.float32)
    dense = DenseDepth({i: analytic for i in recon.dense.depth}, {i: np.ones_like(analytic) for i in recon.dense.depth})
    res = export_reconstruction(recon, images, tmp_path / "out", depth=dense)
    assert res.undistorted_dir == tmp_path / "out" / "undistorted"
    rec, views = _read_like_gsplat(res.undistorted_dir)
    assert len(views) == recon.num_registered
    for name, (image, K, cam) in views.items():
        # keypoints and points agree under the pinhole camera: images and model are consistent
        for p2d in image.points2D:
            if p2d.has_point3D():
                X = image.cam_from_world() * rec.points3D[p2d.point3D_id].xyz
                uv = (K @ X)[:2] / X[2]
                assert np.linalg.norm(uv - p2d.xy) < 1e-3
        d = np.load(res.undistorted_dir / "depth_npy" / Path(name).with_suffix(".npy").name)
        assert d.shape == (cam.height, cam.width)
        v, u = np.mgrid[0 : cam.height, 0 : cam.width]
        expected = 3.0 + 4.0 * (u + 0.5 - K[0, 2]) / K[0, 0]
        ok = d > 0
        assert ok.mean() > 0.95
        assert np.percentile(np.abs(d[ok] - expected[ok]), 95) < 0.12  # nearest sampling of a coarser map
        # exactly: each undistorted pixel holds the distorted map's value at the pixel on its ray
        full = full_resolution_params(params[0], recon.cameras.sizes[0], np.array(FULL_SIZE))
        xy = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1]], -1)
        xd = distort(xy, full[4:8])
        col = np.floor(full[0] * xd[..., 0] + full[2]).astype(int)
        row = np.floor(full[1] * xd[..., 1] + full[3]).astype(int)
        inside = (col >= 0) & (col < FULL_SIZE[0]) & (row >= 0) & (row < FULL_SIZE[1])
        ref = np.zeros_like(d)
        ref[inside] = _full(analytic)[row[inside], col[inside]]
        assert np.mean(np.abs(ref - d) < 1e-6) > 0.98
        naive = cv2.resize(_full(analytic), (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        assert np.mean(np.abs(ref - naive) < 1e-6) < 0.9  # a plain copy would not pass
        png = cv2.imread(str(res.undistorted_dir / "depth" / Path(name).with_suffix(".png").name), -1)
        np.testing.assert_allclose(png / 1000.0, d, atol=0.5e-3 + 1e-6)


def test_pinhole_camera_writes_no_undistorted_folder(tmp_path):
    from glob3r_ns.types import CameraModel

    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True, num_images=4, model=CameraModel.PINHOLE)
    res = export_reconstruction(recon, images, tmp_path / "out")
    assert res.undistorted_dir is None and not (tmp_path / "out" / "undistorted").exists()

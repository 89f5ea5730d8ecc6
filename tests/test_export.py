"""Export: transforms.json / sparse_pc.ply / sparse/0 / depth exactly as nerfstudio writes them.

The reference is nerfstudio 1.1.5 itself: its ``colmap_to_json`` run on the COLMAP model we
wrote must give the transforms.json we wrote (same cameras to 1e-9), and pycolmap must load
the model with the same cameras and reproject every written keypoint onto its 3D point.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from glob3r_ns import export as export_mod
from glob3r_ns.export import (
    APPLIED_TRANSFORM,
    CONFIDENCE_SCALE,
    camera_to_world_opengl,
    export_reconstruction,
)
from glob3r_ns.geometry import project, so3_exp
from glob3r_ns.types import CameraModel, Cameras, DenseDepth, ImageSet, Poses, Reconstruction, Tracks

FULL_SIZE = (96, 64)  # (width, height) of the files on disk
WORK_SCALE = 0.5


def make_synthetic_scene(
    root: Path,
    *,
    num_images: int = 8,
    num_points: int = 60,
    per_frame_cameras: bool = False,
    model: CameraModel = CameraModel.SIMPLE_RADIAL,
    unregistered: tuple[int, ...] = (),
    with_depth: bool = False,
    seed: int = 0,
) -> tuple[Reconstruction, ImageSet]:
    """A random exact reconstruction: cameras on a ring looking at points in [-1, 1]^3.

    Images are random-noise PNGs of FULL_SIZE written to ``root``; the reconstruction is at
    working resolution (WORK_SCALE). Observations are exact projections (+0.5 pixel convention).
    """
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    names = [f"img_{i:03d}.png" for i in range(num_images)]
    for name in names:
        cv2.imwrite(str(root / name), rng.integers(0, 255, (FULL_SIZE[1], FULL_SIZE[0], 3), dtype=np.uint8))
    work = (int(FULL_SIZE[0] * WORK_SCALE), int(FULL_SIZE[1] * WORK_SCALE))

    num_cams = num_images if per_frame_cameras else 1
    params = np.zeros((num_cams, 8))
    for c in range(num_cams):
        f = 40.0 + 3.0 * c
        fy = (
            f
            if model in (CameraModel.SIMPLE_PINHOLE, CameraModel.SIMPLE_RADIAL, CameraModel.RADIAL)
            else f * 1.05
        )
        params[c, :4] = [f, fy, work[0] / 2 + 0.3 * c, work[1] / 2 - 0.2]
        if model in (CameraModel.SIMPLE_RADIAL, CameraModel.RADIAL, CameraModel.OPENCV):
            params[c, 4] = -0.02
        if model in (CameraModel.RADIAL, CameraModel.OPENCV):
            params[c, 5] = 0.005
        if model == CameraModel.OPENCV:
            params[c, 6:8] = [1e-3, -2e-3]
    cameras = Cameras(params=params, sizes=np.tile(np.array(work), (num_cams, 1)), model=model)
    camera_of_image = np.arange(num_images) if per_frame_cameras else np.zeros(num_images, dtype=np.int64)

    R = np.zeros((num_images, 3, 3))
    t = np.zeros((num_images, 3))
    for i in range(num_images):
        a = 2 * np.pi * i / num_images
        center = np.array([4 * np.cos(a), 0.5 * rng.normal(), 4 * np.sin(a)])
        z = -center / np.linalg.norm(center)
        x = np.cross(np.array([0.0, 1.0, 0.0]), z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        Ri = np.stack([x, y, z]) @ so3_exp(0.02 * rng.normal(size=3))
        R[i], t[i] = Ri, -Ri @ center
    registered = np.ones(num_images, dtype=bool)
    registered[list(unregistered)] = False
    R[~registered] = np.eye(3)
    t[~registered] = 0.0

    points = rng.uniform(-1, 1, (num_points, 3))
    img_ids, pt_ids, uvs = [], [], []
    for i in np.flatnonzero(registered):
        X = points @ R[i].T + t[i]
        uv = project(X, params[camera_of_image[i]])
        ok = (X[:, 2] > 0) & np.all((uv > 0) & (uv < np.array(work)), axis=1)
        img_ids.append(np.full(ok.sum(), i))
        pt_ids.append(np.flatnonzero(ok))
        uvs.append(uv[ok])
    tracks = Tracks(
        image_ids=np.concatenate(img_ids).astype(np.int64),
        point_ids=np.concatenate(pt_ids).astype(np.int64),
        uv=np.concatenate(uvs),
        confidence=np.ones(sum(len(u) for u in uvs)),
        num_points=num_points,
    )
    dense = None
    if with_depth:
        depth, conf = {}, {}
        for i in np.flatnonzero(registered):
            d = 3.0 + rng.uniform(0, 2, (work[1], work[0])).astype(np.float32)
            d[0, :3] = 0.0  # invalid pixels stay invalid
            depth[int(i)] = d
            conf[int(i)] = rng.uniform(0, 1, (work[1], work[0])).astype(np.float32)
        dense = DenseDepth(depth=depth, confidence=conf)
    recon = Reconstruction(
        names=names,
        poses=Poses(R=R, t=t, registered=registered),
        cameras=cameras,
        camera_of_image=camera_of_image,
        points=points,
        colors=rng.integers(0, 255, (num_points, 3), dtype=np.uint8),
        tracks=tracks,
        reprojection_error=np.zeros(tracks.num_observations),
        dense=dense,
    )
    images = ImageSet(
        root=root,
        names=names,
        images=[np.zeros((work[1], work[0], 3), np.uint8) for _ in names],
        original_sizes=np.tile(np.array(FULL_SIZE), (num_images, 1)),
        scales=np.full(num_images, WORK_SCALE),
        ordered=True,
        camera_of_image=camera_of_image,
    )
    return recon, images


def _nerfstudio_json(colmap_dir: Path, out_dir: Path, single_camera: bool) -> dict:
    from nerfstudio.process_data.colmap_utils import colmap_to_json

    out_dir.mkdir(parents=True, exist_ok=True)
    colmap_to_json(colmap_dir, out_dir, use_single_camera_mode=single_camera)
    return json.loads((out_dir / "transforms.json").read_text())


def _read_ascii_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    lines = path.read_text().splitlines()
    end = lines.index("end_header")
    rows = np.array([[float(v) for v in ln.split()] for ln in lines[end + 1 :]]).reshape(-1, 6)
    return rows[:, :3], rows[:, 3:].astype(np.uint8)


INTRINSIC_KEYS = ("w", "h", "fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2", "camera_model")


@pytest.mark.parametrize(
    "model,per_frame",
    [(CameraModel.SIMPLE_RADIAL, False), (CameraModel.OPENCV, False), (CameraModel.PINHOLE, True)],
)
def test_transforms_match_nerfstudio_colmap_to_json(tmp_path, model, per_frame):
    recon, images = make_synthetic_scene(tmp_path / "in", model=model, per_frame_cameras=per_frame)
    out = tmp_path / "out"
    result = export_reconstruction(recon, images, out)
    ours = json.loads((out / "transforms.json").read_text())
    ref = _nerfstudio_json(out / "sparse" / "0", tmp_path / "ref", single_camera=not per_frame)

    assert result.num_registered == len(images)
    assert ours["applied_transform"] == ref["applied_transform"]
    assert ours["ply_file_path"] == ref["ply_file_path"] == "sparse_pc.ply"
    if not per_frame:
        for k in INTRINSIC_KEYS:
            assert ours[k] == pytest.approx(ref[k], abs=1e-9), k
    else:
        assert "fl_x" not in ours and "fl_x" not in ref
    assert [f["file_path"] for f in ours["frames"]] == [f["file_path"] for f in ref["frames"]]
    for a, b in zip(ours["frames"], ref["frames"], strict=True):
        assert a["colmap_im_id"] == b["colmap_im_id"]
        np.testing.assert_allclose(a["transform_matrix"], b["transform_matrix"], atol=1e-9)
        if per_frame:
            for k in INTRINSIC_KEYS:
                assert a[k] == pytest.approx(b[k], abs=1e-9), k

    # sparse_pc.ply: same points and colours as nerfstudio's create_ply_from_colmap
    p_ours, c_ours = _read_ascii_ply(out / "sparse_pc.ply")
    p_ref, c_ref = _read_ascii_ply(tmp_path / "ref" / "sparse_pc.ply")
    np.testing.assert_allclose(p_ours, p_ref, atol=2e-6)
    np.testing.assert_array_equal(c_ours, c_ref)
    np.testing.assert_array_equal(c_ours, recon.colors)


def test_pose_convention_round_trip(tmp_path):
    """transform_matrix undone by hand (applied_transform^-1, flip y/z, invert) = cam_from_world."""
    recon, images = make_synthetic_scene(tmp_path / "in")
    export_reconstruction(recon, images, tmp_path / "out")
    meta = json.loads((tmp_path / "out" / "transforms.json").read_text())
    A = np.eye(4)
    A[:3] = np.array(meta["applied_transform"])
    for frame in meta["frames"]:
        i = frame["colmap_im_id"] - 1
        c2w = np.linalg.inv(A) @ np.array(frame["transform_matrix"])
        c2w[:3, 1:3] *= -1  # OpenGL -> OpenCV camera axes
        w2c = np.linalg.inv(c2w)
        np.testing.assert_allclose(w2c[:3, :3], recon.poses.R[i], atol=1e-12)
        np.testing.assert_allclose(w2c[:3, 3], recon.poses.t[i], atol=1e-12)
        # the camera looks at the scene centre: OpenGL -z axis points at the origin
        center = np.array(frame["transform_matrix"])[:3, 3]
        forward = -np.array(frame["transform_matrix"])[:3, 2]
        assert forward @ (-center / np.linalg.norm(center)) > 0.95


def test_intrinsics_scaled_to_full_resolution(tmp_path):
    recon, images = make_synthetic_scene(tmp_path / "in", model=CameraModel.OPENCV)
    export_reconstruction(recon, images, tmp_path / "out")
    meta = json.loads((tmp_path / "out" / "transforms.json").read_text())
    p = recon.cameras.params[0]
    assert (meta["w"], meta["h"]) == FULL_SIZE
    assert meta["fl_x"] == pytest.approx(p[0] / WORK_SCALE)
    assert meta["fl_y"] == pytest.approx(p[1] / WORK_SCALE)
    # +0.5 convention on both sides: the principal point scales with no half-pixel offset
    assert meta["cx"] == pytest.approx(p[2] / WORK_SCALE)
    assert meta["cy"] == pytest.approx(p[3] / WORK_SCALE)
    assert [meta[k] for k in ("k1", "k2", "p1", "p2")] == pytest.approx(list(p[4:8]))
    # and they match the images actually written
    for frame in meta["frames"]:
        h, w = cv2.imread(str(tmp_path / "out" / frame["file_path"])).shape[:2]
        assert (w, h) == FULL_SIZE


@pytest.mark.parametrize("model", [CameraModel.SIMPLE_RADIAL, CameraModel.OPENCV])
def test_colmap_model_loads_in_pycolmap(tmp_path, model):
    import pycolmap

    recon, images = make_synthetic_scene(tmp_path / "in", model=model, unregistered=(2,))
    result = export_reconstruction(recon, images, tmp_path / "out")
    rec = pycolmap.Reconstruction(str(result.colmap_dir))
    meta = json.loads(result.transforms_path.read_text())

    assert rec.num_cameras() == 1 and rec.num_reg_images() == len(images) - 1
    cam = rec.cameras[1]
    assert cam.model_name == model.value
    assert (cam.width, cam.height) == (meta["w"], meta["h"])
    assert cam.focal_length_x == pytest.approx(meta["fl_x"]) and cam.focal_length_y == pytest.approx(
        meta["fl_y"]
    )
    assert cam.principal_point_x == pytest.approx(meta["cx"])
    assert cam.principal_point_y == pytest.approx(meta["cy"])
    for frame in meta["frames"]:
        image = rec.images[frame["colmap_im_id"]]
        assert "images/" + image.name == frame["file_path"]
        T = np.eye(4)
        T[:3] = image.cam_from_world().matrix()
        R, t = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(camera_to_world_opengl(R, t), frame["transform_matrix"], atol=1e-12)
    # every keypoint (scaled to full resolution) reprojects onto its 3D point: the +0.5
    # convention and the per-axis scaling agree with pycolmap's camera models
    assert rec.num_points3D() == recon.points.shape[0]
    assert rec.compute_mean_reprojection_error() < 1e-6
    assert result.mean_reprojection_error < 1e-6
    obs = sum(rec.images[i].num_points3D for i in rec.reg_image_ids())
    assert obs == recon.tracks.num_observations
    assert result.unregistered == [images.names[2]]


def test_unregistered_images_left_out(tmp_path):
    recon, images = make_synthetic_scene(tmp_path / "in", unregistered=(0, 5))
    result = export_reconstruction(recon, images, tmp_path / "out")
    meta = json.loads(result.transforms_path.read_text())
    paths = [f["file_path"] for f in meta["frames"]]
    assert "images/img_000.png" not in paths and "images/img_005.png" not in paths
    assert len(paths) == len(images) - 2
    assert result.unregistered == ["img_000.png", "img_005.png"]
    assert [f["file_path"] for f in meta["unregistered_frames"]] == [
        "images/img_000.png",
        "images/img_005.png",
    ]
    # the images are still copied (ns-process-data copies every input image)
    assert sorted(p.name for p in (tmp_path / "out" / "images").iterdir()) == images.names


def test_depth_and_confidence_maps(tmp_path):
    from nerfstudio.data.utils.data_utils import get_depth_image_from_path

    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True, unregistered=(3,))
    out = tmp_path / "out"
    result = export_reconstruction(recon, images, out, num_downscales=2)
    meta = json.loads(result.transforms_path.read_text())
    assert meta["depth_unit_scale_factor"] == pytest.approx(1e-3)
    assert len(meta["frames"]) == len(images) - 1
    for frame in meta["frames"]:
        i = frame["colmap_im_id"] - 1
        assert frame["depth_file_path"] == "depth/" + Path(images.names[i]).with_suffix(".png").name
        raw = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == (FULL_SIZE[1], FULL_SIZE[0])
        # nearest upsampling x2: full pixel (2y, 2x) holds working pixel (y, x); 1 mm quantisation
        expected = recon.dense.depth[i]
        loaded = get_depth_image_from_path(out / frame["depth_file_path"], FULL_SIZE[1], FULL_SIZE[0], 1e-3)
        np.testing.assert_allclose(loaded[::2, ::2, 0].numpy(), expected, atol=5e-4 + 1e-6)
        assert loaded[0, 0, 0] == 0.0  # invalid stays invalid
        conf = cv2.imread(str(out / frame["depth_confidence_file_path"]), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(conf[::2, ::2] / CONFIDENCE_SCALE, recon.dense.confidence[i], atol=1e-4)
        for k in (1, 2):
            small = cv2.imread(str(out / f"depths_{2**k}" / Path(frame["depth_file_path"]).name), -1)
            assert small.shape == (FULL_SIZE[1] // 2**k, FULL_SIZE[0] // 2**k) and small.dtype == np.uint16
            img_small = cv2.imread(str(out / f"images_{2**k}" / Path(frame["file_path"]).name))
            assert img_small.shape[:2] == small.shape
    # the unregistered image gets an all-invalid depth map (evaluation splits may include it)
    assert meta["unregistered_frames"][0]["depth_file_path"] == "depth/img_003.png"
    assert not cv2.imread(str(out / "depth" / "img_003.png"), cv2.IMREAD_UNCHANGED).any()


def test_depth_overflow_written_invalid(tmp_path, caplog):
    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True)
    far = dict(recon.dense.depth)
    far[0] = np.full_like(far[0], 70.0)  # 70 scene units * 1000 > 65535
    dense = DenseDepth(depth=far, confidence=recon.dense.confidence)
    result = export_reconstruction(recon, images, tmp_path / "out", depth=dense)
    raw = cv2.imread(str(result.depth_dir / "img_000.png"), cv2.IMREAD_UNCHANGED)
    assert np.all(raw == 0)
    assert "depth_scale_to_integer_factor" in caplog.text


def test_killed_export_leaves_no_transforms_and_keeps_user_files(tmp_path, monkeypatch):
    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True)
    out = tmp_path / "out"
    export_reconstruction(recon, images, out)
    user_file = out / "my_notes.txt"
    user_file.write_text("mine")

    def boom(*args, **kwargs):
        raise KeyboardInterrupt  # what a Ctrl-C half-way looks like

    monkeypatch.setattr(export_mod, "_write_ply", boom)
    with pytest.raises(KeyboardInterrupt):
        export_reconstruction(recon, images, out)
    assert not (out / "transforms.json").exists()
    assert user_file.read_text() == "mine"
    assert not list(out.glob(".glob3r-tmp-*")) and not list((out / "sparse").glob(".glob3r-tmp-*"))

    monkeypatch.undo()
    recon2, images2 = make_synthetic_scene(tmp_path / "in2", with_depth=False, seed=1)
    result = export_reconstruction(recon2, images2, out)
    meta = json.loads(result.transforms_path.read_text())
    assert "depth_file_path" not in meta["frames"][0]
    assert not (out / "depth").exists()  # our stale depth from the first run is gone
    assert user_file.read_text() == "mine"


def test_transforms_json_written_last(tmp_path, monkeypatch):
    """When transforms.json appears, every file it names already exists."""
    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True)
    out = tmp_path / "out"
    seen = {}
    real = export_mod._atomic_write_text

    def spy(path, text):
        if path.name == "transforms.json":
            meta = json.loads(text)
            names = [meta["ply_file_path"]] + [f[k] for f in meta["frames"] for k in f if k.endswith("path")]
            seen["missing"] = [n for n in names if not (out / n).exists()]
            seen["colmap"] = (out / "sparse" / "0" / "images.bin").exists()
        real(path, text)

    monkeypatch.setattr(export_mod, "_atomic_write_text", spy)
    export_reconstruction(recon, images, out)
    assert seen == {"missing": [], "colmap": True}


def test_bad_inputs(tmp_path):
    recon, images = make_synthetic_scene(tmp_path / "in")
    with pytest.raises(ValueError, match="image_paths has"):
        export_reconstruction(recon, images, tmp_path / "out", image_paths=["a.png"])
    none = Poses(R=recon.poses.R, t=recon.poses.t, registered=np.zeros(len(images), bool))
    from dataclasses import replace

    with pytest.raises(ValueError, match="No image is registered"):
        export_reconstruction(replace(recon, poses=none), images, tmp_path / "out")


def test_applied_transform_is_nerfstudios():
    # nerfstudio: eye(4)[:3][[0, 2, 1]] with row 2 negated
    ref = np.eye(4)[:3, :][np.array([0, 2, 1]), :]
    ref[2, :] *= -1
    np.testing.assert_array_equal(APPLIED_TRANSFORM, ref)

"""The PSNR protocol: the temporary dataset it trains on, and (slow) that it discriminates poses."""

import dataclasses
import json

import numpy as np
import pytest

from glob3r_ns.evaluation.ground_truth import load_transforms_json
from glob3r_ns.evaluation.psnr import (
    PsnrConfig,
    load_posed_images,
    posed_images_from_poses,
    run_psnr,
    write_protocol_dataset,
)
from glob3r_ns.evaluation.splits import split_train_test
from glob3r_ns.geometry import so3_exp
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene
from glob3r_ns.types import Poses


def _scene(tmp_path, n=12, w=96, h=72, seed=1, supersample=1):
    config = SyntheticConfig(
        num_images=n, width=w, height=h, arc_deg=60.0, supersample=supersample, seed=seed
    )
    s = render_scene(config)
    return s, write_scene(s, tmp_path / "scene")


def _cams(s):
    n = len(s.names)
    return np.repeat(s.cameras.params, n, 0), np.repeat(s.cameras.sizes, n, 0)


def test_protocol_dataset_split_poses_and_downscale(tmp_path):
    s, image_dir = _scene(tmp_path, n=14, w=160, h=120)
    params, sizes = _cams(s)
    # the method did not register frame 4 (a test image) nor frame 1 (a training image)
    known = [k for k in range(14) if k != 4]
    reg = np.ones(13, bool)
    reg[known.index(1)] = False
    poses = Poses(s.poses.R[known], s.poses.t[known], reg)
    posed = posed_images_from_poses(
        image_dir, [s.names[k] for k in known], poses, params[known], sizes[known]
    )
    assert posed.names == s.names and posed.poses.registered.sum() == 12
    split = split_train_test(posed.names)
    assert split.test == ["frame_00004.png", "frame_00012.png"]
    before = {p.name: p.read_bytes() for p in image_dir.iterdir()}
    summary = write_protocol_dataset(posed, split, tmp_path / "proto", max_image_size=80)
    assert {p.name: p.read_bytes() for p in image_dir.iterdir()} == before  # the user's data is untouched
    assert summary["num_train"] == 12 and summary["num_train_registered"] == 11
    assert summary["num_test"] == 2 and summary["num_test_registered"] == 1

    meta = json.loads((tmp_path / "proto" / "transforms.json").read_text())
    assert meta["test_filenames"] == ["images/frame_00004.png", "images/frame_00012.png"]
    assert "images/frame_00001.png" not in meta["train_filenames"] and len(meta["train_filenames"]) == 11
    frames = {f["file_path"]: f for f in meta["frames"]}
    f4 = frames["images/frame_00004.png"]
    assert (f4["w"], f4["h"]) == (80, 60)
    assert f4["fl_x"] == pytest.approx(s.cameras.params[0, 0] / 2) and f4["cx"] == pytest.approx(40.0)
    import cv2

    assert cv2.imread(str(tmp_path / "proto" / "images" / "frame_00004.png")).shape == (60, 80, 3)

    # normalised poses are one similarity of the method's poses: relative geometry is kept, and the
    # unregistered test image sits at the identity pose of the method's world mapped the same way
    got = load_transforms_json(tmp_path / "proto" / "transforms.json")
    scale = summary["normalisation_scale"]
    rows = {n: k for k, n in enumerate(got.names)}
    a, b = rows["frame_00000.png"], rows["frame_00012.png"]
    d_true = np.linalg.norm(s.poses.centers[0] - s.poses.centers[12])
    assert np.linalg.norm(got.centers[a] - got.centers[b]) == pytest.approx(scale * d_true, rel=1e-6)
    R_rel = got.poses.R[b] @ got.poses.R[a].T
    np.testing.assert_allclose(R_rel, s.poses.R[12] @ s.poses.R[0].T, atol=1e-6)
    c4 = rows["frame_00004.png"]
    # identity cam_from_world: the camera sits at the method's world origin with its axes
    R_w = got.poses.R[a].T @ s.poses.R[0]  # normalised-from-method world rotation
    np.testing.assert_allclose(got.poses.R[c4], R_w.T, atol=1e-6)
    origin = got.centers[a] - scale * R_w @ s.poses.centers[0]
    np.testing.assert_allclose(got.centers[c4], origin, atol=1e-6)
    assert np.abs(got.centers[_train_rows(got, meta)]).max() == pytest.approx(1.0, abs=1e-6)


def _train_rows(got, meta):
    """Rows of ``got`` that are training images of the protocol dataset."""
    names = {p.split("/")[-1] for p in meta["train_filenames"]}
    return [k for k, n in enumerate(got.names) if n in names]


def test_load_posed_images_from_transforms_json(tmp_path):
    s, _ = _scene(tmp_path, n=9)
    meta_path = tmp_path / "scene" / "transforms.json"
    meta = json.loads(meta_path.read_text())
    meta["frames"] = meta["frames"][:7]  # the last two images are not registered
    meta_path.write_text(json.dumps(meta))
    posed = load_posed_images(tmp_path / "scene")  # images/ found from the frames' file paths
    assert posed.names == s.names and posed.poses.registered.tolist() == [True] * 7 + [False] * 2
    np.testing.assert_allclose(posed.poses.R[:7], s.poses.R[:7], atol=1e-9)
    np.testing.assert_allclose(posed.params[8], s.cameras.params[0])  # camera of a registered image
    assert np.allclose(posed.poses.R[8], np.eye(3)) and np.allclose(posed.poses.t[8], 0)


def test_no_registered_training_image_is_an_error(tmp_path):
    s, image_dir = _scene(tmp_path, n=6)
    params, sizes = _cams(s)
    reg = np.zeros(6, bool)
    reg[4] = True  # only the test image
    posed = posed_images_from_poses(image_dir, s.names, Poses(s.poses.R, s.poses.t, reg), params, sizes)
    with pytest.raises(ValueError, match="no training image"):
        write_protocol_dataset(posed, split_train_test(posed.names), tmp_path / "p")
    with pytest.raises(ValueError, match="none of its images"):
        posed_images_from_poses(
            image_dir, ["other.png"], Poses(s.poses.R[:1], s.poses.t[:1], reg[:1]), params[:1], sizes[:1]
        )


@pytest.mark.slow
def test_psnr_discriminates_pose_noise(tmp_path):
    """Ground-truth poses must score clearly higher than the same poses with 2 degrees of noise."""
    import torch

    torch.set_num_threads(1)
    s, image_dir = _scene(tmp_path, n=16, w=96, h=72, supersample=2)  # anti-aliased: sharper test
    params, sizes = _cams(s)
    config = dataclasses.replace(
        PsnrConfig.tiny(200), num_proposal_samples_per_ray=(48, 24), num_nerf_samples_per_ray=16
    )
    rng = np.random.default_rng(0)
    axes = rng.standard_normal((16, 3))
    R_noisy = so3_exp(axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.radians(2.0)) @ s.poses.R
    t_noisy = -np.einsum("nij,nj->ni", R_noisy, s.poses.centers)
    exact = posed_images_from_poses(image_dir, s.names, s.poses, params, sizes)
    noisy = posed_images_from_poses(
        image_dir, s.names, Poses(R_noisy, t_noisy, np.ones(16, bool)), params, sizes
    )

    r_exact = run_psnr(exact, tmp_path / "exact", config)
    r_noisy = run_psnr(noisy, tmp_path / "noisy", config)
    assert [i.name for i in r_exact.images] == ["frame_00004.png", "frame_00012.png"]
    assert r_exact.lpips is None  # no AlexNet weights here, and nothing was downloaded
    assert np.isfinite(r_exact.psnr) and 0.0 < r_exact.ssim <= 1.0
    # measured on this CPU: 19.70 dB / SSIM 0.47 (exact) vs 17.54 dB / 0.18 (noisy); seed noise ~0.4 dB
    assert r_exact.psnr > r_noisy.psnr + 1.0, (r_exact.psnr, r_noisy.psnr)
    assert r_exact.ssim > r_noisy.ssim + 0.1, (r_exact.ssim, r_noisy.ssim)

    # resuming: the finished result is reused; without it, the checkpoint is reloaded
    # (torch >= 2.6 needs weights_only=False for nerfstudio checkpoints) and gives the same scores
    assert run_psnr(exact, tmp_path / "exact", config).psnr == r_exact.psnr
    (tmp_path / "exact" / "psnr.json").unlink()
    again = run_psnr(exact, tmp_path / "exact", config)
    assert again.psnr == pytest.approx(r_exact.psnr, abs=1e-3)


def test_nerfacto_builds_offline_with_protocol_overrides(tmp_path):
    """The model builds without network access (no LPIPS download) and with the camera optimiser off."""
    import torch

    from glob3r_ns.evaluation.nerfacto import load_nerfstudio_checkpoint, nerfacto_trainer_config

    s, image_dir = _scene(tmp_path, n=9, w=48, h=36)
    params, sizes = _cams(s)
    posed = posed_images_from_poses(image_dir, s.names, s.poses, params, sizes)
    write_protocol_dataset(posed, split_train_test(posed.names), tmp_path / "proto")
    config = nerfacto_trainer_config(tmp_path / "proto", tmp_path / "out", PsnrConfig.tiny(10))
    assert config.pipeline.model.camera_optimizer.mode == "off" and config.vis != "viewer"
    assert config.max_num_iterations == 10 and config.machine.device_type == "cpu"
    pipeline = config.pipeline.setup(device="cpu", test_mode="test")
    assert len(pipeline.datamanager.train_dataset) == 8 and len(pipeline.datamanager.eval_dataset) == 1
    assert not isinstance(pipeline.model.lpips, torch.nn.Module)  # the stand-in, nothing downloaded

    # nerfstudio checkpoints hold non-tensor objects: torch >= 2.6 refuses them by default
    ckpt = tmp_path / "step-000000009.ckpt"
    torch.save({"step": 9, "pipeline": pipeline.state_dict(), "meta": tmp_path}, ckpt)
    with pytest.raises(Exception, match="weights_only"):
        torch.load(ckpt)
    state = load_nerfstudio_checkpoint(ckpt)
    pipeline.load_pipeline(state["pipeline"], state["step"])
    assert state["meta"] == tmp_path

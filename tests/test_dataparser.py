"""glob3r-data against nerfstudio's own nerfstudio-data parser on exported synthetic scenes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from glob3r_ns.dataparsers.glob3r_dataparser import (
    Glob3rDataParserConfig,
    glob3r_dataparser,
    read_ascii_ply,
    tanks_and_temples_split,
)
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

from glob3r_ns.export import export_reconstruction
from tests.test_export import FULL_SIZE, make_synthetic_scene

torch.set_num_threads(1)


def _export(tmp_path: Path, **kwargs) -> tuple:
    recon, images = make_synthetic_scene(tmp_path / "in", **kwargs)
    out = tmp_path / "out"
    export_reconstruction(recon, images, out, num_downscales=1)
    return recon, images, out


def _assert_same_cameras(a, b, tol=1e-5):
    for name in ("camera_to_worlds", "fx", "fy", "cx", "cy", "distortion_params"):
        torch.testing.assert_close(getattr(a.cameras, name), getattr(b.cameras, name), atol=tol, rtol=0)
    assert torch.equal(a.cameras.width, b.cameras.width) and torch.equal(a.cameras.height, b.cameras.height)
    assert torch.equal(a.cameras.camera_type, b.cameras.camera_type)


@pytest.mark.parametrize("per_frame", [False, True])
@pytest.mark.parametrize("split", ["train", "test"])
def test_same_cameras_as_nerfstudio_data(tmp_path, per_frame, split):
    _recon, _images, out = _export(tmp_path, per_frame_cameras=per_frame, with_depth=True, num_images=10)
    ns = NerfstudioDataParserConfig(data=out).setup().get_dataparser_outputs(split)
    ours = Glob3rDataParserConfig(data=out).setup().get_dataparser_outputs(split)
    assert ns.image_filenames == ours.image_filenames
    _assert_same_cameras(ns, ours)
    torch.testing.assert_close(ns.dataparser_transform, ours.dataparser_transform, atol=1e-6, rtol=0)
    assert ns.dataparser_scale == pytest.approx(ours.dataparser_scale, rel=1e-6)
    assert ns.metadata["depth_filenames"] == ours.metadata["depth_filenames"]
    assert ns.metadata["depth_unit_scale_factor"] == ours.metadata["depth_unit_scale_factor"] == 1e-3


def test_cameras_are_the_reconstructions(tmp_path):
    """Undoing dataparser_transform and scale gives back our camera centres and intrinsics."""
    recon, images, out = _export(tmp_path, num_images=9)
    dp = Glob3rDataParserConfig(data=out, eval_mode="all").setup().get_dataparser_outputs("train")
    D = dp.dataparser_transform.double().numpy()  # (3, 4): saved COLMAP world -> output
    names = [p.name for p in dp.image_filenames]
    for k, name in enumerate(names):
        i = images.names.index(name)
        expected = dp.dataparser_scale * (D[:, :3] @ recon.poses.centers[i] + D[:, 3])
        np.testing.assert_allclose(dp.cameras.camera_to_worlds[k, :, 3].numpy(), expected, atol=1e-5)
    assert float(dp.cameras.fx[0]) == pytest.approx(recon.cameras.params[0, 0] * FULL_SIZE[0] / 48, rel=1e-6)
    # sparse points follow the same transform (splatfacto initialisation)
    xyz = dp.metadata["points3D_xyz"].double().numpy()
    np.testing.assert_allclose(xyz, dp.dataparser_scale * (recon.points @ D[:, :3].T + D[:, 3]), atol=1e-5)
    np.testing.assert_array_equal(dp.metadata["points3D_rgb"].numpy(), recon.colors)


def test_tanks_and_temples_split(tmp_path):
    # 17 images; image 4 (a test image) and image 1 (a train image) are unregistered
    _recon, images, out = _export(tmp_path, num_images=17, unregistered=(1, 4), with_depth=True)
    parser = Glob3rDataParserConfig(data=out, eval_mode="tnt").setup()
    train = parser.get_dataparser_outputs("train")
    test = parser.get_dataparser_outputs("test")
    names = sorted(images.names)
    assert [p.name for p in test.image_filenames] == names[4::8] == ["img_004.png", "img_012.png"]
    expected_train = [n for k, n in enumerate(names) if k % 8 != 4 and n != "img_001.png"]
    assert [p.name for p in train.image_filenames] == expected_train
    assert test.metadata["registered"].tolist() == [False, True]
    assert bool(train.metadata["registered"].all())
    assert len(test.metadata["depth_filenames"]) == 2

    # registered cameras are the ones nerfstudio-data gives for the same images
    ns = NerfstudioDataParserConfig(data=out, eval_mode="all").setup().get_dataparser_outputs("train")
    ns_by_name = {p.name: k for k, p in enumerate(ns.image_filenames)}
    k = ns_by_name["img_012.png"]
    torch.testing.assert_close(
        test.cameras.camera_to_worlds[1], ns.cameras.camera_to_worlds[k], atol=1e-5, rtol=0
    )
    # the unregistered test image has cam_from_world = I: its centre is the world origin
    D = test.dataparser_transform.double().numpy()
    origin = test.dataparser_scale * D[:, 3]
    np.testing.assert_allclose(test.cameras.camera_to_worlds[0, :, 3].numpy(), origin, atol=1e-5)


def test_tanks_and_temples_indices():
    names = [f"im{i}.png" for i in range(20)]  # natural order: im2 < im10
    shuffled = names[::-1]
    train, test = tanks_and_temples_split(shuffled)
    assert sorted(shuffled[k] for k in test) == ["im12.png", "im4.png"]
    assert sorted(train.tolist() + test.tolist()) == list(range(20))


def test_depth_and_confidence_through_depth_dataset(tmp_path):
    from nerfstudio.data.datasets.depth_dataset import DepthDataset

    recon, images, out = _export(tmp_path, with_depth=True, num_images=8)
    dp = Glob3rDataParserConfig(data=out, eval_mode="all").setup().get_dataparser_outputs("train")
    conf_files = dp.metadata["depth_confidence_filenames"]
    assert [p.name for p in conf_files] == [p.name for p in dp.image_filenames]
    assert all(p.exists() for p in conf_files)
    ds = DepthDataset(dp)
    item = ds.get_metadata({"image_idx": 2})
    i = images.names.index(dp.image_filenames[2].name)
    expected = recon.dense.depth[i] * dp.dataparser_scale  # depth follows the pose scaling
    np.testing.assert_allclose(
        item["depth_image"][::2, ::2, 0].numpy(), expected, atol=6e-4 * dp.dataparser_scale
    )


def test_depth_unit_from_transforms_json(tmp_path):
    recon, images = make_synthetic_scene(tmp_path / "in", with_depth=True)
    out = tmp_path / "out"
    export_reconstruction(recon, images, out, depth_scale_to_integer_factor=100.0)
    dp = Glob3rDataParserConfig(data=out).setup().get_dataparser_outputs("train")
    assert dp.metadata["depth_unit_scale_factor"] == pytest.approx(1e-2)
    dp = Glob3rDataParserConfig(data=out, depth_unit_scale_factor=0.5).setup().get_dataparser_outputs("train")
    assert dp.metadata["depth_unit_scale_factor"] == 0.5


def test_downscale_folders(tmp_path):
    _recon, _images, out = _export(tmp_path, with_depth=True)
    dp = Glob3rDataParserConfig(data=out, downscale_factor=2).setup().get_dataparser_outputs("train")
    assert all(p.parent.name == "images_2" and p.exists() for p in dp.image_filenames)
    assert all(p.parent.name == "depths_2" and p.exists() for p in dp.metadata["depth_filenames"])
    assert int(dp.cameras.width[0]) == FULL_SIZE[0] // 2


def test_ply_reader_and_errors(tmp_path):
    recon, _images, out = _export(tmp_path)
    xyz, rgb = read_ascii_ply(out / "sparse_pc.ply")
    assert xyz.shape == (recon.points.shape[0], 3) and rgb.dtype == np.uint8
    with pytest.raises(FileNotFoundError, match="ns-process-data glob3r"):
        Glob3rDataParserConfig(data=tmp_path / "nope").setup().get_dataparser_outputs("train")
    meta = json.loads((out / "transforms.json").read_text())
    del meta["frames"][0]["transform_matrix"]
    meta["frames"] = []
    (out / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="no registered frames"):
        Glob3rDataParserConfig(data=out).setup().get_dataparser_outputs("train")


def test_specification():
    assert isinstance(glob3r_dataparser.config, Glob3rDataParserConfig)
    assert glob3r_dataparser.description


# ----------------------------------------------------------------------------- training


def tiny_nerfacto(trainer_config, data: Path):
    """A copy of a nerfacto-family TrainerConfig shrunk to run a few CPU steps in seconds, with a
    single-process VanillaDataManager (nerfacto's ParallelDataManager spawns workers)."""
    import copy

    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig

    cfg = copy.deepcopy(trainer_config)
    dm = cfg.pipeline.datamanager
    target = dm._target if type(dm) is VanillaDataManagerConfig else VanillaDataManagerConfig()._target
    cfg.pipeline.datamanager = VanillaDataManagerConfig(
        _target=target,
        dataparser=dm.dataparser,
        data=data,
        train_num_rays_per_batch=64,
        eval_num_rays_per_batch=64,
    )
    m = cfg.pipeline.model
    m.eval_num_rays_per_chunk = 64
    m.num_levels, m.log2_hashmap_size, m.max_res, m.hidden_dim, m.hidden_dim_color = 4, 12, 64, 16, 16
    m.num_proposal_samples_per_ray, m.num_nerf_samples_per_ray = (16, 8), 8
    m.proposal_net_args_list = [
        {"hidden_dim": 8, "log2_hashmap_size": 10, "num_levels": 2, "max_res": 32, "use_linear": False},
        {"hidden_dim": 8, "log2_hashmap_size": 10, "num_levels": 2, "max_res": 64, "use_linear": False},
    ]
    cfg.mixed_precision = False
    return cfg


def train_steps(trainer_config, steps: int = 3) -> list[dict[str, float]]:
    """Build nerfstudio's pipeline (datamanager + model) on CPU and take ``steps`` optimiser steps;
    returns the loss dicts. LPIPS never downloads (our offline guard is applied around setup)."""
    from glob3r_ns.configs.method_configs import _lpips_offline
    from nerfstudio.engine.optimizers import Optimizers

    with _lpips_offline():
        pipe = trainer_config.pipeline.setup(device="cpu", test_mode="val", world_size=1, local_rank=0)
    optimizers = Optimizers(trainer_config.optimizers, pipe.get_param_groups())
    before = [p.detach().clone() for group in pipe.get_param_groups().values() for p in group]
    losses = []
    for step in range(steps):
        optimizers.zero_grad_all()
        _, loss_dict, _ = pipe.get_train_loss_dict(step)
        total = sum(loss_dict.values())
        total.backward()
        optimizers.optimizer_step_all()
        losses.append({k: float(v) for k, v in loss_dict.items()})
    after = [p.detach() for group in pipe.get_param_groups().values() for p in group]
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True)), "no parameter changed"
    return losses


@pytest.mark.slow  # importing nerfstudio's method configs alone takes over a minute on a loaded 2-core CPU
def test_depth_nerfacto_trains_on_glob3r_data(tmp_path):
    """`ns-train depth-nerfacto --data OUT glob3r-data`: nerfstudio's depth-nerfacto with our parser."""
    from nerfstudio.configs.method_configs import method_configs

    _recon, _images, out = _export(tmp_path, with_depth=True)
    cfg = tiny_nerfacto(method_configs["depth-nerfacto"], out)
    cfg.pipeline.datamanager.dataparser = Glob3rDataParserConfig()
    losses = train_steps(cfg)
    assert all(np.isfinite(v) for step in losses for v in step.values())
    assert "depth_loss" in losses[0] and losses[0]["depth_loss"] > 0


@pytest.mark.slow
def test_glob3r_method_configs_train(tmp_path):
    """Our registered methods: offline nerfacto and depth-nerfacto with confidence masking."""
    from glob3r_ns.configs.method_configs import Glob3rDepthDataset, glob3r_depth_nerfacto, glob3r_nerfacto

    _recon, _images, out = _export(tmp_path, with_depth=True)
    assert glob3r_nerfacto.config.method_name == "glob3r-nerfacto"
    assert isinstance(glob3r_nerfacto.config.pipeline.datamanager.dataparser, Glob3rDataParserConfig)
    cfg = tiny_nerfacto(glob3r_depth_nerfacto.config, out)
    cfg.pipeline.datamanager.dataparser.min_depth_confidence = 0.5
    losses = train_steps(cfg, steps=2)
    assert "depth_loss" in losses[0]
    # the confidence mask: depth kept exactly where confidence >= 0.5
    dp = cfg.pipeline.datamanager.dataparser.setup().get_dataparser_outputs("train")
    ds = Glob3rDepthDataset(dp)
    depth = ds.get_metadata({"image_idx": 0})["depth_image"][..., 0].numpy()
    conf = cv2.imread(str(dp.metadata["depth_confidence_filenames"][0]), cv2.IMREAD_UNCHANGED) / 65535.0
    from nerfstudio.data.datasets.depth_dataset import DepthDataset

    plain = DepthDataset(dp).get_metadata({"image_idx": 0})["depth_image"][..., 0].numpy()
    np.testing.assert_array_equal(depth, plain * (conf >= 0.5))
    assert 0 < (depth > 0).sum() < (plain > 0).sum()
    losses = train_steps(tiny_nerfacto(glob3r_nerfacto.config, out), steps=2)
    assert "rgb_loss" in losses[0]


def test_loaded_depth_is_the_sparse_points_depth_in_the_parsers_frame(tmp_path):
    """Units: depth-nerfacto's depth (nerfstudio's DepthDataset on glob3r-data, after the parser
    rotates, centres and rescales the poses) equals the z of our sparse points in the parser's
    cameras at the pixels that observe them, and the distorted ray through such a pixel reaches
    the point at that depth (the depth map is aligned with the distorted image's rays)."""
    from glob3r_ns.configs.method_configs import Glob3rDepthDataset

    recon, images = make_synthetic_scene(tmp_path / "in", num_images=6, num_points=80, with_depth=True)
    # depth maps holding exactly each observed point's z at its pixel (0 elsewhere, and where
    # two points share a pixel)
    tr = recon.tracks
    for i in list(recon.dense.depth):
        d = np.zeros_like(recon.dense.depth[i])
        hits = np.zeros(d.shape, dtype=int)
        for k in np.flatnonzero(tr.image_ids == i):
            X = recon.poses.R[i] @ recon.points[tr.point_ids[k]] + recon.poses.t[i]
            u, v = (tr.uv[k] - 0.5).round().astype(int)  # the work pixel whose centre is nearest
            if 0 <= v < d.shape[0] and 0 <= u < d.shape[1]:
                d[v, u] = X[2]
                hits[v, u] += 1
        d[hits > 1] = 0.0
        recon.dense.depth[i] = d
        recon.dense.confidence[i] = (d > 0).astype(np.float32)
    out = tmp_path / "out"
    export_reconstruction(recon, images, out, num_downscales=1)
    dp = Glob3rDataParserConfig(data=out, eval_mode="all").setup().get_dataparser_outputs("train")
    assert abs(dp.dataparser_scale - 1.0) > 0.3  # a real rescale, which the depth must follow
    dataset = Glob3rDepthDataset(dp)
    D = dp.dataparser_transform.double().numpy()
    full = FULL_SIZE[0] / recon.cameras.sizes[0][0]  # export pixels per work pixel
    ratios, miss = [], []
    for k, path in enumerate(dp.image_filenames):
        i = images.names.index(path.name)
        depth = dataset.get_metadata({"image_idx": k})["depth_image"][..., 0].numpy()
        c2w = dp.cameras.camera_to_worlds[k].double().numpy()
        pts = dp.dataparser_scale * (recon.points @ D[:, :3].T + D[:, 3])
        obs = np.flatnonzero(tr.image_ids == i)
        uv_full = tr.uv[obs] * full  # pixel centres (+0.5) at export resolution
        # the export upsamples each work pixel to full x full pixels: sample their centres
        u, v = ((tr.uv[obs] - 0.5).round() * full + full / 2).astype(int).T
        X = pts[tr.point_ids[obs]]
        z = -((X - c2w[:, 3]) @ c2w[:, :3])[:, 2]  # OpenGL camera looks down -z
        ok = depth[v, u] > 0
        ratios.append(depth[v[ok], u[ok]] / z[ok])
        rays = dp.cameras.generate_rays(camera_indices=k, coords=torch.from_numpy(uv_full[ok][:, ::-1].copy()).float())
        reach = rays.origins.numpy() + rays.directions.numpy() * (z[ok] * rays.metadata["directions_norm"].numpy()[:, 0])[:, None]
        miss.append(np.linalg.norm(reach - X[ok], axis=1) / z[ok])
    ratios, miss = np.concatenate(ratios), np.concatenate(miss)
    assert ratios.size > 100
    # PNG depth is rounded to 1/1000 export units before the parser's rescale
    np.testing.assert_allclose(ratios, 1.0, atol=1e-3)
    assert np.max(miss) < 1e-4


@pytest.mark.slow  # imports nerfstudio's method configs
def test_depth_nerfacto_is_nerfacto_plus_the_depth_loss():
    """glob3r-depth-nerfacto and glob3r-nerfacto differ only by the depth supervision: the same
    nerfacto model settings (nerfstudio's depth-nerfacto starts from average_init_density 1.0,
    nerfacto from 0.01), the same optimisers and schedules, the same ray counts."""
    import dataclasses

    from glob3r_ns.configs.method_configs import glob3r_depth_nerfacto, glob3r_nerfacto
    from nerfstudio.models.nerfacto import NerfactoModelConfig

    depth, plain = glob3r_depth_nerfacto.config, glob3r_nerfacto.config
    for f in dataclasses.fields(NerfactoModelConfig):
        if f.name != "_target":
            assert getattr(depth.pipeline.model, f.name) == getattr(plain.pipeline.model, f.name), f.name
    assert depth.pipeline.model.average_init_density == 0.01
    assert depth.pipeline.model.depth_loss_mult > 0
    assert repr(depth.optimizers) == repr(plain.optimizers)
    for key in ("train_num_rays_per_batch", "eval_num_rays_per_batch"):
        assert getattr(depth.pipeline.datamanager, key) == getattr(plain.pipeline.datamanager, key)
    for key in ("max_num_iterations", "mixed_precision", "steps_per_eval_batch"):
        assert getattr(depth, key) == getattr(plain, key)

"""Matching-head training: exact ground-truth warps, losses, schedule, data, a few CPU steps."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from glob3r_ns.models.matching_head import MatchingHead, MatchingHeadConfig, MatchOutput
from glob3r_ns.models.pi3x import Pi3X, Pi3XConfig
from glob3r_ns.synthetic import SyntheticConfig, render_scene
from glob3r_ns.training.dataset import ArraySource, FrameData, WindowDataset, folder_source
from glob3r_ns.training.losses import LossConfig, build_targets, charbonnier, matching_loss
from glob3r_ns.training.trainer import TrainConfig, cosine_with_warmup, train_matching_head
from glob3r_ns.training.warp_gt import grid_queries, relative_pose, warp_targets

torch.set_num_threads(1)

W, H, FOCAL = 40, 30, 30.0
K = torch.tensor([[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1.0]])


def _plane_depth(centre: np.ndarray) -> np.ndarray:
    """z-depth of a camera at ``centre`` (axes aligned with the world) seeing a background plane at
    z = 10 and a square occluder at z = 4, x in [0.2, 1.2], y in [-0.5, 0.5]."""
    v, u = np.mgrid[0:H, 0:W] + 0.5
    dx, dy = (u - W / 2) / FOCAL, (v - H / 2) / FOCAL
    depth = np.full((H, W), 10.0 - centre[2], np.float32)
    s = 4.0 - centre[2]
    x, y = centre[0] + s * dx, centre[1] + s * dy
    occluded = (x >= 0.2) & (x <= 1.2) & (y >= -0.5) & (y <= 0.5)
    depth[occluded] = s
    return depth


def _pose(centre) -> torch.Tensor:
    T = torch.eye(4)
    T[:3, 3] = -torch.tensor(centre, dtype=torch.float32)
    return T


def test_ground_truth_warp_is_exact_on_a_synthetic_scene() -> None:
    ca, cb = np.zeros(3), np.array([-0.8, 0.0, 0.0])
    da, db = torch.from_numpy(_plane_depth(ca)), torch.from_numpy(_plane_depth(cb))
    da[0, 20] = 0.0  # an invalid reference pixel
    q = grid_queries(H, W, H, W, torch.device("cpu"))  # every pixel centre
    gt = warp_targets(da, db, K, K, relative_pose(_pose(ca), _pose(cb)), q, 0.05)
    # Independent answer: the world point through each reference pixel, projected into b.
    u, v = q[:, 0].double(), q[:, 1].double()
    z = da.double().reshape(-1)
    X = torch.stack([(u - W / 2) / FOCAL * z, (v - H / 2) / FOCAL * z, z], -1) + torch.from_numpy(ca)
    Xb = X - torch.from_numpy(cb)
    ub = FOCAL * Xb[:, 0] / Xb[:, 2] + W / 2
    vb = FOCAL * Xb[:, 1] / Xb[:, 2] + H / 2
    inside = (ub >= 0) & (ub < W) & (vb >= 0) & (vb < H) & (z > 0)
    torch.testing.assert_close(gt.uv[inside].double(), torch.stack([ub, vb], -1)[inside], atol=1e-4, rtol=0)
    torch.testing.assert_close(gt.warp[inside, 0].double(), (2 * ub / W - 1)[inside], atol=1e-5, rtol=0)
    # Background points hidden in b behind the occluder (x in [0.2, 1.2] on z = 4 along b's ray):
    # label 0 but supervised (mask 1).
    background = (z - 10).abs() < 1e-6
    x4, y4 = cb[0] + 4.0 * (ub - W / 2) / FOCAL, cb[1] + 4.0 * (vb - H / 2) / FOCAL
    occluded_in_b = inside & background & (x4 >= 0.2) & (x4 <= 1.2) & (y4.abs() <= 0.5)
    assert occluded_in_b.sum() > 10
    assert not gt.label[occluded_in_b].any() and gt.mask[occluded_in_b].all()
    # Every other point inside b lands on the same surface there: positive label except where the
    # pixel-containing depth lookup straddles the occluder's outline (a few pixels).
    visible = inside & ~occluded_in_b
    assert gt.label[visible].float().mean() > 0.95 and gt.mask[visible].all()
    torch.testing.assert_close(gt.z_proj[visible].double(), z[visible], atol=1e-5, rtol=0)  # pure x shift
    # Out of bounds: supervised with label 0; invalid reference depth: not supervised.
    outside = ~inside & (z > 0)
    assert outside.sum() > 10 and gt.mask[outside].all() and not gt.label[outside].any()
    assert not gt.mask[20] and not gt.label[20]  # pixel (row 0, col 20) has depth 0


def test_ground_truth_behind_camera_and_threshold() -> None:
    depth = torch.full((H, W), 5.0)
    flipped = torch.eye(4)
    flipped[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # b looks backwards
    q = grid_queries(H, W, 3, 4, torch.device("cpu"))
    gt = warp_targets(depth, depth, K, K, flipped, q)
    assert gt.mask.all() and not gt.label.any() and torch.isfinite(gt.uv).all()
    # Same camera, target depth 4 % / 6 % off: inside / outside the 5 % threshold.
    same = torch.eye(4)
    assert warp_targets(depth, depth * 1.04, K, K, same, q).label.all()
    assert not warp_targets(depth, depth * 1.06, K, K, same, q).label.any()


def test_losses_known_values() -> None:
    r = torch.tensor([[3.0, 4.0]])
    assert float(charbonnier(r, alpha=1.0, eps=0.0)) == pytest.approx(5.0)
    assert float(charbonnier(r * 0, alpha=0.5, eps=2.0)) == pytest.approx(2.0**0.5)
    # Perfect prediction on identical frames: warp loss at its floor, NLL ~ 0 for a peaked similarity.
    N, h, w = 2, 2, 3
    depth = torch.full((N, 28, 42), 3.0)
    Ks = torch.tensor([[30.0, 0, 21], [0, 30, 14], [0, 0, 1]]).expand(N, 3, 3)
    T = torch.eye(4).expand(N, 4, 4)
    ref, tgt = torch.tensor([0]), torch.tensor([1])
    levels = [(7, 11), (7, 11), (14, 21), (28, 42)]
    warps = tuple(build_targets(depth, Ks, T, ref, tgt, s, 0.05).warp for s in levels)
    logits = tuple(torch.full((1, 1, *s), 20.0) for s in levels)
    sim = torch.full((1, h * w, h * w), -50.0)
    sim[0, torch.arange(6), torch.arange(6)] = 50.0
    cfg = LossConfig(alpha=1.0, eps=0.0)
    terms = matching_loss(MatchOutput(sim, warps, logits), depth, Ks, T, ref, tgt, (h, w), cfg)
    assert float(terms.nll) < 1e-6 and float(terms.warp) < 1e-4 and float(terms.conf) < 1e-6
    shifted = tuple(wp + torch.tensor([2.0 / s[1], 0.0]).view(1, 2, 1, 1) for wp, s in zip(warps, levels))
    terms = matching_loss(MatchOutput(sim, shifted, logits), depth, Ks, T, ref, tgt, (h, w), cfg)
    assert float(terms.warp) == pytest.approx(4.0, abs=1e-3)  # one level pixel off on 4 levels


def test_cosine_schedule() -> None:
    assert cosine_with_warmup(0, 100, 10) == pytest.approx(0.1)
    assert cosine_with_warmup(9, 100, 10) == pytest.approx(1.0)
    assert cosine_with_warmup(10, 100, 10) == pytest.approx(1.0)
    assert cosine_with_warmup(55, 100, 10) == pytest.approx(0.5)
    assert cosine_with_warmup(100, 100, 10, 0.1) == pytest.approx(0.1)
    values = [cosine_with_warmup(s, 100, 10) for s in range(10, 101)]
    assert all(a >= b for a, b in itertools.pairwise(values))


@pytest.fixture(scope="module")
def scene_source() -> ArraySource:
    scene = render_scene(SyntheticConfig(num_images=4, width=56, height=42, supersample=1, arc_deg=20.0))
    K_np = scene.cameras.K(0)
    frames = []
    for n in range(4):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = scene.poses.R[n], scene.poses.t[n]
        frames.append(FrameData(scene.images[n], scene.depths[n].astype(np.float32), K_np, T))
    return ArraySource(frames)


def test_window_dataset(scene_source: ArraySource, tmp_path: Path) -> None:
    ds = WindowDataset([scene_source], length=5, min_frames=2, max_frames=3, pixel_limit=56 * 42, seed=1)
    a, b = ds[3], ds[3]
    assert torch.equal(a.images, b.images) and 2 <= a.images.shape[0] <= 3
    assert a.images.shape[-2:] == (42, 56) and a.depth.shape[-2:] == (42, 56)
    torch.testing.assert_close(a.K[0], torch.from_numpy(scene_source.frames[0].K).float())
    aug = WindowDataset([scene_source], 5, 2, 3, pixel_limit=56 * 42, seed=1, augment=True)[3]
    assert torch.equal(aug.depth, a.depth) and torch.equal(aug.K, a.K)  # geometry untouched
    assert aug.images.shape == a.images.shape and not torch.equal(aug.images, a.images)
    assert float(aug.images.min()) >= 0 and float(aug.images.max()) <= 1
    with pytest.raises(ValueError, match="at least 2 frames"):
        WindowDataset([scene_source], length=1, min_frames=1)
    with pytest.raises(FileNotFoundError, match="images"):
        folder_source(tmp_path)
    # the on-disk layout round-trips
    from PIL import Image

    seq = tmp_path / "seq"
    (seq / "images").mkdir(parents=True)
    (seq / "depths").mkdir()
    for n, f in enumerate(scene_source.frames):
        Image.fromarray(f.rgb).save(seq / "images" / f"{n:03d}.png")
        np.save(seq / "depths" / f"{n:03d}.npy", f.depth)
    frames = scene_source.frames
    np.savez(
        seq / "cameras.npz",
        K=np.stack([f.K for f in frames]),
        cam_from_world=np.stack([f.cam_from_world for f in frames]),
    )
    loaded = folder_source(seq)
    assert len(loaded) == 4
    g = loaded.load(2)
    assert np.array_equal(g.rgb, frames[2].rgb) and np.array_equal(g.depth, frames[2].depth)
    np.testing.assert_array_equal(g.cam_from_world, frames[2].cam_from_world)


def test_a_few_cpu_steps_lower_the_loss_and_resume(scene_source: ArraySource, tmp_path: Path) -> None:
    torch.manual_seed(0)
    backbone = Pi3X(Pi3XConfig.tiny())
    head = MatchingHead(MatchingHeadConfig.tiny())
    ds = WindowDataset([scene_source], length=1, min_frames=3, max_frames=3, pixel_limit=56 * 42)
    cfg = TrainConfig(steps=8, lr=2e-3, warmup=0, grad_accum=1, stage="joint", checkpoint_every=4)
    frozen = {k: v.clone() for k, v in backbone.state_dict().items()}
    result = train_matching_head(backbone, head, ds, cfg, tmp_path)
    assert len(result.losses) == 8 and all(np.isfinite(result.losses))
    assert np.mean(result.losses[-2:]) < 0.9 * np.mean(result.losses[:2])
    assert all(torch.equal(frozen[k], v) for k, v in backbone.state_dict().items())  # backbone frozen
    assert result.checkpoint is not None and result.checkpoint.is_file()
    more = train_matching_head(backbone, head, ds, TrainConfig(**{**cfg.__dict__, "steps": 10}), tmp_path)
    assert len(more.losses) == 2  # resumed at step 8

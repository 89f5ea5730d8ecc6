"""glob3r-splatfacto: the reference rasteriser against analytic renders, the confidence-weighted
depth loss, dense seeding, and a few CPU training steps on an exported synthetic scene."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from glob3r_ns.splatting import (
    confidence_weighted_depth_loss,
    log_linear_weight,
    normal_smoothness_loss,
    rasterize,
    rasterize_reference,
)

K = torch.tensor([[[50.0, 0.0, 16.0], [0.0, 50.0, 12.0], [0.0, 0.0, 1.0]]])
VIEW = torch.eye(4)[None]


def _gaussians(means, scale, opacity, rgb):
    n = len(means)
    return {
        "means": torch.tensor(means, dtype=torch.float32),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n),
        "scales": torch.full((n, 3), float(scale)),
        "opacities": torch.tensor(opacity, dtype=torch.float32),
        "colors": torch.tensor(rgb, dtype=torch.float32),
    }


def _render(g, **kw):
    return rasterize_reference(
        g["means"], g["quats"], g["scales"], g["opacities"], g["colors"], VIEW, K, 32, 24, **kw
    )


def test_single_gaussian_matches_the_analytic_splat():
    # centre on the pixel (16, 12) centre; isotropic sigma 0.04 m at z = 2 -> 1 px, +0.3 px^2 blur
    g = _gaussians([[0.5 / 50 * 2, 0.5 / 50 * 2, 2.0]], 0.04, [0.8], [[0.2, 0.4, 0.6]])
    render, alpha, meta = _render(g, render_mode="RGB+ED")
    assert render.shape == (1, 24, 32, 4) and alpha.shape == (1, 24, 32, 1)
    var = (50 * 0.04 / 2.0) ** 2 + 0.3
    for du, dv in [(0, 0), (1, 0), (2, 1)]:
        expected = 0.8 * math.exp(-0.5 * (du * du + dv * dv) / var)
        # rel 1e-3: the perspective Jacobian makes the footprint very slightly anisotropic off-axis
        assert alpha[0, 12 + dv, 16 + du, 0].item() == pytest.approx(expected, rel=1e-3)
        assert render[0, 12 + dv, 16 + du, :3].tolist() == pytest.approx([c * expected for c in (0.2, 0.4, 0.6)], rel=1e-3)
    # expected depth = z wherever the Gaussian contributes; nothing where it is below 1/255
    seen = alpha[0, ..., 0] > 0
    assert torch.allclose(render[0, ..., 3][seen], torch.tensor(2.0), atol=1e-5)
    assert alpha[0, 0, 0, 0].item() == 0.0
    assert meta["radii"].shape == (1, 1) and meta["means2d"].shape == (1, 1, 2)


def test_front_to_back_compositing_and_expected_depth():
    # two Gaussians on one pixel: the nearer one (listed second) is composited first
    c = [0.5 / 50 * 2, 0.5 / 50 * 2]
    g = _gaussians([[c[0] * 2, c[1] * 2, 4.0], [c[0], c[1], 2.0]], 0.001, [0.9, 0.6], [[1.0, 0, 0], [0, 0, 1.0]])
    render, alpha, _ = _render(g, render_mode="RGB+ED")
    # on-centre alphas (the 2D blur 0.3 px^2 dominates tiny Gaussians; the pixel is on both centres)
    a_near, a_far = 0.6, 0.9
    w_near, w_far = a_near, (1 - a_near) * a_far
    px = render[0, 12, 16]
    assert alpha[0, 12, 16, 0].item() == pytest.approx(w_near + w_far, rel=1e-4)
    assert px[:3].tolist() == pytest.approx([w_far, 0.0, w_near], rel=1e-4, abs=1e-6)
    assert px[3].item() == pytest.approx((w_near * 2.0 + w_far * 4.0) / (w_near + w_far), rel=1e-4)


def test_reference_gradients_fit_a_depth():
    torch.manual_seed(0)
    g = _gaussians(
        [[x, y, 3.0] for x in np.linspace(-0.8, 0.8, 6) for y in np.linspace(-0.6, 0.6, 5)], 0.15, [0.9] * 30, [[0.5] * 3] * 30
    )
    means = g["means"].clone().requires_grad_(True)
    target = torch.full((24, 32, 1), 2.5)
    conf = torch.ones_like(target)
    opt = torch.optim.Adam([means], lr=0.02)
    errors = []
    for _ in range(25):
        render, alpha, _ = rasterize_reference(
            means, g["quats"], g["scales"], g["opacities"], g["colors"], VIEW, K, 32, 24, render_mode="ED"
        )
        loss = confidence_weighted_depth_loss(render[0], target, conf * (alpha[0] > 0.5))
        errors.append(loss.item())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert errors[0] > 0.4 and errors[-1] < 0.2 * errors[0]


def test_depth_loss_ignores_zero_confidence_pixels():
    torch.manual_seed(1)
    depth = torch.rand(8, 10, 1, requires_grad=True)
    target = torch.rand(8, 10, 1) + 1.0
    conf = torch.rand(8, 10, 1)
    conf[:4] = 0.0
    target[0, 0] = 0.0  # no depth: ignored even with confidence
    conf[0, 0] = 1.0
    loss = confidence_weighted_depth_loss(depth, target, conf)
    loss.backward()
    # zero-confidence pixels: no gradient, and any target there leaves the loss unchanged
    assert torch.all(depth.grad[:4] == 0) and torch.all(depth.grad[4:] != 0)
    changed = torch.where(conf == 0, torch.full_like(target, 100.0), target)
    assert confidence_weighted_depth_loss(depth, changed, conf).item() == pytest.approx(loss.item(), rel=1e-6)
    # the value is the confidence-weighted mean of |residual| over the supervised pixels
    w = conf[4:]
    expected = (w * (depth[4:] - target[4:]).abs()).sum() / w.sum()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    assert confidence_weighted_depth_loss(depth, target, torch.zeros_like(conf)).item() == 0.0


def test_relative_depth_loss_does_not_depend_on_the_scene_scale():
    torch.manual_seed(2)
    target = torch.rand(6, 7, 1) + 0.5
    depth = target * (1 + 0.1 * torch.randn(6, 7, 1))
    conf = torch.rand(6, 7, 1)
    conf[0] = 0.0
    target[1, 1] = 0.0  # no depth: ignored (no division by zero)
    rel = confidence_weighted_depth_loss(depth, target, conf, kind="relative")
    ok = (target > 0) & (conf > 0)
    w = conf * ok
    expected = (w * (depth - target).abs() / torch.where(ok, target, torch.ones_like(target))).sum() / w.sum()
    assert torch.isfinite(rel) and rel.item() == pytest.approx(expected.item(), rel=1e-5)
    # scaling the scene by 7 scales the absolute loss by 7 and leaves the relative one unchanged
    absolute = confidence_weighted_depth_loss(depth, target, conf)
    assert confidence_weighted_depth_loss(7 * depth, 7 * target, conf).item() == pytest.approx(7 * absolute.item(), rel=1e-5)
    assert confidence_weighted_depth_loss(7 * depth, 7 * target, conf, kind="relative").item() == pytest.approx(rel.item(), rel=1e-5)


def test_inverse_depth_loss_against_hand_computed_values():
    depth = torch.tensor([[2.0], [4.0], [0.0], [3.0]])[:, None].requires_grad_(True)  # (4, 1, 1)
    target = torch.tensor([[1.0], [2.0], [1.0], [0.0]])[:, None]
    conf = torch.tensor([[1.0], [3.0], [0.0], [1.0]])[:, None]  # pixel 2: no confidence, 3: no depth
    loss = confidence_weighted_depth_loss(depth, target, conf, kind="inverse")
    # (1 * |1/2 - 1| + 3 * |1/4 - 1/2|) / (1 + 3)
    assert loss.item() == pytest.approx((0.5 + 0.75) / 4, rel=1e-6)
    loss.backward()
    # d/dD |1/D - 1/D*| = sign(1/D - 1/D*) * (-1 / D^2): -(-1/4) / 4 * 1 and -(-1/16) / 4 * 3
    assert depth.grad.flatten().tolist() == pytest.approx([1 / 16, 3 / 64, 0.0, 0.0], rel=1e-6)
    # a pixel that renders nothing (D = 0) is floored at 0.01 D*: finite value, no gradient
    empty = torch.zeros(1, 1, 1, requires_grad=True)
    one = torch.ones(1, 1, 1)
    value = confidence_weighted_depth_loss(empty, one, one, kind="inverse")
    value.backward()
    assert value.item() == pytest.approx(99.0) and empty.grad.item() == 0.0
    # scaling the scene by 7 divides the inverse loss by 7
    torch.manual_seed(3)
    t = torch.rand(5, 6, 1) + 0.5
    d = t * (1 + 0.1 * torch.randn(5, 6, 1))
    c = torch.rand(5, 6, 1)
    inv = confidence_weighted_depth_loss(d, t, c, kind="inverse")
    assert confidence_weighted_depth_loss(7 * d, 7 * t, c, kind="inverse").item() == pytest.approx(inv.item() / 7, rel=1e-5)
    with pytest.raises(ValueError, match="absolute, relative or inverse"):
        confidence_weighted_depth_loss(d, t, c, kind="squared")


def test_log_linear_weight_decays_geometrically():
    # 1.0 -> 0.01 over 300 steps: a factor 10 every 150 steps, held after the end
    assert log_linear_weight(0, 1.0, 0.01, 300) == pytest.approx(1.0)
    assert log_linear_weight(75, 1.0, 0.01, 300) == pytest.approx(10**-0.5, rel=1e-9)
    assert log_linear_weight(150, 1.0, 0.01, 300) == pytest.approx(0.1, rel=1e-9)
    assert log_linear_weight(300, 1.0, 0.01, 300) == pytest.approx(0.01, rel=1e-9)
    assert log_linear_weight(1000, 1.0, 0.01, 300) == pytest.approx(0.01, rel=1e-9)
    assert log_linear_weight(100, 0.5, 0.5, 300) == pytest.approx(0.5)
    # no final weight: constant; initial 0: off
    assert log_linear_weight(250, 0.1, None, 300) == 0.1
    assert log_linear_weight(0, 0.0, 0.01, 300) == 0.0
    # a start step: 0 before it, then the same schedule (the decay counts from step 0)
    assert log_linear_weight(149, 1.0, 0.01, 300, start=150) == 0.0
    assert log_linear_weight(150, 1.0, 0.01, 300, start=150) == pytest.approx(0.1, rel=1e-9)
    assert log_linear_weight(20, 0.1, None, 300, start=50) == 0.0
    assert log_linear_weight(50, 0.1, None, 300, start=50) == 0.1
    with pytest.raises(ValueError):
        log_linear_weight(10, 1.0, 0.0, 300)


def test_normal_smoothness_is_zero_on_a_plane_and_positive_on_a_crease():
    H, W = 20, 24
    ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    Kc = K[0]
    # plane n . X = d seen by the camera: z = d / (n . ray)
    n, d = torch.tensor([0.2, -0.1, 1.0]), 3.0
    rays = torch.stack([(xs - Kc[0, 2]) / Kc[0, 0], (ys - Kc[1, 2]) / Kc[1, 1], torch.ones_like(xs)], -1)
    plane = (d / (rays @ n))[..., None]
    assert normal_smoothness_loss(plane, Kc).item() < 1e-5
    crease = torch.where(xs[..., None] < W / 2, plane, plane + 0.05 * (xs[..., None] - W / 2))
    assert normal_smoothness_loss(crease, Kc).item() > 1e-4


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_rasteriser_matches_the_reference():
    torch.manual_seed(0)
    n = 200
    means = torch.randn(n, 3) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    quats, scales = torch.randn(n, 4), torch.rand(n, 3) * 0.05 + 0.01
    opac, sh = torch.rand(n) * 0.8 + 0.1, torch.randn(n, 4, 3) * 0.3
    args = (means, quats, scales, opac, sh, VIEW, K)
    cuda = [a.cuda() for a in args]
    r_ref, a_ref, _ = rasterize(*args, 32, 24, sh_degree=1, render_mode="RGB+ED", backend="reference")
    r_cu, a_cu, _ = rasterize(*cuda, 32, 24, sh_degree=1, render_mode="RGB+ED", backend="auto")
    assert torch.allclose(a_cu.cpu(), a_ref, atol=1e-3)
    assert torch.allclose(r_cu.cpu()[..., :3], r_ref[..., :3], atol=1e-3)
    seen = a_ref > 0.5
    assert torch.allclose(r_cu.cpu()[..., 3:][seen], r_ref[..., 3:][seen], rtol=1e-3)


# ----------------------------------------------------------------------------- nerfstudio method


@pytest.fixture(scope="module")
def synthetic_out(tmp_path_factory):
    from glob3r_ns.evaluation.splat import export_synthetic
    from glob3r_ns.synthetic import SyntheticConfig, render_scene

    scene = render_scene(SyntheticConfig(num_images=5, width=40, height=32, seed=3, supersample=1, k1=-0.05))
    out = tmp_path_factory.mktemp("splat") / "out"
    return export_synthetic(scene, out, num_points=60, dense_points=400), scene


def test_dataparser_seeds_from_dense_points_in_the_sparse_points_frame(synthetic_out):
    from glob3r_ns.configs.splatfacto import (
        Glob3rSplatDataParser,
        Glob3rSplatDataParserConfig,
        read_ply_points,
    )

    out, _ = synthetic_out
    dense = Glob3rSplatDataParserConfig(data=out, init_points="dense").setup().get_dataparser_outputs("train")
    sparse = Glob3rSplatDataParserConfig(data=out, init_points="sparse").setup().get_dataparser_outputs("train")
    assert dense.metadata["points3D_source"] == "dense_pc.ply"
    assert sparse.metadata["points3D_source"] == "sparse_pc.ply"
    assert dense.metadata["points3D_xyz"].shape[0] == read_ply_points(out / "dense_pc.ply")[0].shape[0]
    # the dense transform applied to sparse_pc.ply reproduces the parent's sparse seed points
    xyz, _ = read_ply_points(out / "sparse_pc.ply")
    again = Glob3rSplatDataParser._to_parser_frame(xyz, sparse, out / "transforms.json")
    assert torch.allclose(again, sparse.metadata["points3D_xyz"], atol=1e-5)
    capped = Glob3rSplatDataParserConfig(data=out, max_init_points=50).setup().get_dataparser_outputs("train")
    assert capped.metadata["points3D_xyz"].shape[0] == 50


def test_dense_seeds_are_completed_with_sparse_points_where_the_dense_cloud_is_empty(synthetic_out, tmp_path):
    import shutil

    from glob3r_ns.configs.splatfacto import Glob3rSplatDataParserConfig, read_ply_points

    from glob3r_ns.evaluation.splat import write_binary_ply

    out, _ = synthetic_out
    cut = tmp_path / "out"
    shutil.copytree(out, cut, symlinks=True)
    xyz, rgb = read_ply_points(out / "dense_pc.ply")
    half = xyz[:, 0] < np.median(xyz[:, 0])  # the dense depth misses one side of the scene
    write_binary_ply(cut / "dense_pc.ply", xyz[half], rgb[half])

    def seeds(**kw):
        return Glob3rSplatDataParserConfig(data=cut, **kw).setup().get_dataparser_outputs("train").metadata

    dense, sparse, both = seeds(init_points="dense"), seeds(init_points="sparse"), seeds()
    D, S, B = (m["points3D_xyz"].numpy() for m in (dense, sparse, both))
    added = B.shape[0] - D.shape[0]
    assert both["points3D_source"] == f"dense_pc.ply + {added} points of sparse_pc.ply"
    assert np.allclose(B[: D.shape[0]], D) and both["points3D_rgb"].shape[0] == B.shape[0]
    # the added points are sparse points, all far from the dense cloud, most of them on the missing side
    extra = B[D.shape[0]:]
    assert np.abs(extra[:, None] - S[None]).sum(-1).min(1).max() < 1e-6
    gap = np.linalg.norm(extra[:, None] - D[None], axis=-1).min(1)
    nn = np.sort(np.linalg.norm(D[:, None] - D[None], axis=-1), 1)[:, 1:4].mean(1)
    assert gap.min() > 2 * np.median(nn) - 1e-6
    far_side = np.linalg.norm(S[:, None] - D[None], axis=-1).min(1) > 4 * np.median(nn)
    assert far_side.sum() >= 5 and added >= far_side.sum()
    # the full dense cloud leaves (almost) nothing to add; a cap holds for the union
    full = Glob3rSplatDataParserConfig(data=out).setup().get_dataparser_outputs("train").metadata
    assert full["points3D_xyz"].shape[0] - read_ply_points(out / "dense_pc.ply")[0].shape[0] <= 0.1 * S.shape[0]
    capped = seeds(max_init_points=60)
    assert capped["points3D_xyz"].shape[0] == 60 and "points of sparse_pc.ply" in capped["points3D_source"]


def test_depth_maps_are_undistorted_like_the_image():
    from glob3r_ns.configs.splatfacto import _undistort_like_image
    from nerfstudio.cameras.cameras import Cameras, CameraType
    from nerfstudio.data.datamanagers.full_images_datamanager import _undistort_image

    W, H = 96, 72
    cam = Cameras(
        camera_to_worlds=torch.eye(4)[None, :3], fx=80.0, fy=80.0, cx=48.0, cy=36.0, width=W, height=H,
        distortion_params=torch.tensor([[-0.3, 0.0, 0.0, 0.0, 0.0, 0.0]]), camera_type=CameraType.PERSPECTIVE,
    )[0]
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    coords = np.stack([xs, ys], -1)  # each pixel holds its own coordinates: errors read in pixels
    K_np = cam.get_intrinsics_matrices().numpy()
    # nerfstudio undistorts the image (bilinear) and crops; the depth maps must land on it
    data = {"depth_image": torch.from_numpy(_undistort_like_image(coords, cam))}
    _, image, _ = _undistort_image(cam, cam.distortion_params.numpy(), data, coords.copy(), K_np.copy())
    mine = data["depth_image"].numpy()
    assert mine.shape == image.shape
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(mine[inner] - image[inner]).max() <= 0.5 + 1e-3  # nearest neighbour vs bilinear
    # nerfstudio alone only crops depth maps: several pixels off near the border
    naive = {"depth_image": torch.from_numpy(coords.copy())}
    _undistort_image(cam, cam.distortion_params.numpy(), naive, coords.copy(), K_np.copy())
    assert np.abs(naive["depth_image"].numpy()[inner] - image[inner]).max() > 3.0


def test_method_is_registered_with_nerfstudio():
    from nerfstudio.plugins.registry import discover_methods

    methods, _ = discover_methods()
    assert "glob3r-splatfacto" in methods
    cfg = methods["glob3r-splatfacto"]
    assert cfg.pipeline.model.depth_loss_mult > 0
    assert type(cfg.pipeline.datamanager.dataparser).__name__ == "Glob3rSplatDataParserConfig"


def test_glob3r_splatfacto_trains_on_cpu_and_its_depth_error_falls(synthetic_out):
    from glob3r_ns.evaluation.splat import splatfacto_config, train_splatfacto, train_view_depth_error

    out, _ = synthetic_out
    cfg = splatfacto_config(out, depth_loss_mult=1.0, steps=16, max_init_points=300, sh_degree=0)
    start = []
    run = train_splatfacto(cfg, before=lambda pipeline: start.append(train_view_depth_error(pipeline)))
    model = run.pipeline.model
    assert next(model.parameters()).device.type == "cpu"
    assert all(np.isfinite(list(loss.values())).all() and "depth_loss" in loss for loss in run.losses)
    # confidence-weighted |D - D*| over all train views, before and after training
    end = train_view_depth_error(run.pipeline)
    assert end < 0.8 * start[0], (start, end)
    # the packed depth batch: exact depth in scene units, confidence 1 on surfaces, 0 on the sky
    packed = run.pipeline.datamanager.cached_train[0]["depth_image"]
    assert packed.shape[-1] == 2 and set(np.unique(packed[..., 1].numpy())) <= {0.0, 1.0}
    assert bool((packed[..., 1] > 0).any()) and bool((packed[..., 1] == 0).any())


def test_decaying_depth_weight_is_applied_at_each_step(synthetic_out):
    from glob3r_ns.evaluation.splat import splatfacto_config, train_splatfacto

    out, _ = synthetic_out
    cfg = splatfacto_config(out, depth_loss_mult=1.0, steps=5, max_init_points=200, sh_degree=0)
    cfg.pipeline.model.depth_loss_mult_final = 0.01
    run = train_splatfacto(cfg)
    assert run.pipeline.model.config.depth_loss_decay_steps == 5  # the decay spans the run
    # the logged depth loss over the unweighted depth error (same render, same absolute form)
    # is the step's weight: 1.0 -> 0.01 log-linearly over 5 steps
    weights = [loss["depth_loss"] / m["depth_error"] for loss, m in zip(run.losses, run.metrics)]
    assert weights == pytest.approx([0.01 ** (k / 5) for k in range(5)], rel=1e-4)


@pytest.mark.parametrize("densifies", [True, False])
def test_depth_loss_in_its_own_pass_leaves_densification_to_the_colour(synthetic_out, densifies):
    """``depth_loss_densifies``: in the colour's pass (True) the depth loss adds to the 2D-mean
    gradient that densification reads; in a pass of its own (False) that gradient is the colour
    loss's alone, while the depth loss still moves the Gaussians (its gradient reaches the means)."""
    from glob3r_ns.evaluation.splat import splatfacto_config, train_splatfacto

    out, _ = synthetic_out
    cfg = splatfacto_config(out, depth_loss_mult=1.0, steps=1, max_init_points=200, sh_degree=0)
    cfg.pipeline.model.depth_loss_densifies = densifies
    pipeline = train_splatfacto(cfg).pipeline
    model = pipeline.model
    model.train()
    camera, batch = pipeline.datamanager.next_train(1)

    def grads(with_depth: bool):
        for p in model.parameters():
            p.grad = None
        losses = model.get_loss_dict(model.get_outputs(camera), batch)
        assert losses["depth_loss"] > 0
        sum(v for k, v in losses.items() if with_depth or k != "depth_loss").backward()
        return model.info["means2d"].grad.clone(), model.means.grad.clone()

    (g2d_all, g3d_all), (g2d_colour, g3d_colour) = grads(True), grads(False)
    assert float(g2d_colour.abs().sum()) > 0
    moved = float((g3d_all - g3d_colour).abs().max())
    assert moved > 1e-3 * float(g3d_colour.abs().max())  # the depth loss reaches the means either way
    if densifies:
        assert not torch.allclose(g2d_all, g2d_colour)
    else:
        torch.testing.assert_close(g2d_all, g2d_colour)


def test_voxel_subsample_keeps_sparse_regions_that_a_random_subset_drops():
    from glob3r_ns.configs.splatfacto import voxel_subsample

    rng = np.random.default_rng(0)
    cluster = rng.normal(0.0, 0.05, (20000, 3))  # a surface seen close up: most of a dense cloud
    spread = np.c_[rng.uniform(2, 12, (200, 2)), np.zeros(200)]  # a wide region with few points
    xyz = np.concatenate([cluster, spread]).astype(np.float32)
    keep = voxel_subsample(xyz, 400)
    assert 300 <= keep.size <= 400 and np.unique(keep).size == keep.size
    assert np.all(np.diff(keep) > 0) and keep.max() < xyz.shape[0]
    # every point of the wide region has a kept point within 1 unit (a random 400 keeps ~4 of them)
    d = np.linalg.norm(spread[:, None] - xyz[keep][None], axis=-1).min(1)
    assert np.mean(d < 1.0) >= 0.95, np.mean(d < 1.0)
    random_keep = rng.permutation(xyz.shape[0])[:400]
    d_random = np.linalg.norm(spread[:, None] - xyz[random_keep][None], axis=-1).min(1)
    assert np.mean(d_random < 1.0) < 0.5
    # the cluster still gets seeds, and nothing is dropped when the cap is not reached
    assert np.sum(keep < cluster.shape[0]) >= 1
    assert np.array_equal(voxel_subsample(xyz[:300], 400), np.arange(300))


def test_area_depth_target_blends_depth_where_the_image_blends_colour():
    """A downscaled pixel's depth target is its footprint's confidence-weighted mean depth, its
    confidence the footprint's mean (pixels without depth count 0): at an occlusion edge the
    target lies between the two surfaces, as the image's area-averaged colour does."""
    from glob3r_ns.configs.splatfacto import area_depth_target

    depth = np.zeros((4, 8), np.float32)
    conf = np.zeros((4, 8), np.float32)
    depth[:, :2], depth[:, 2:4] = 1.0, 3.0  # block 0: an edge between depth 1 and depth 3
    conf[:, :4] = 1.0
    depth[0, 4], conf[0, 4] = 5.0, 0.8  # block 1: one pixel of 16 with depth
    depth[:, 6:] = 7.0  # block 2 has depth but zero confidence; block 3 none
    d, c = area_depth_target(depth, conf, (1, 2))
    assert d.shape == (1, 2) and c.shape == (1, 2)
    # blocks of 4 x 4: (1 + 3) / 2, and the lone pixel's depth at 0.8 / 16
    assert d[0, 0] == pytest.approx(2.0) and c[0, 0] == pytest.approx(1.0)
    assert d[0, 1] == pytest.approx(5.0) and c[0, 1] == pytest.approx(0.05)
    d, c = area_depth_target(depth, conf, (1, 4))  # blocks of 4 x 2
    assert np.allclose(d, [[1.0, 3.0, 5.0, 0.0]]) and np.allclose(c, [[1.0, 1.0, 0.1, 0.0]])
    # at the maps' own size: unchanged, no depth where the confidence is 0
    d, c = area_depth_target(depth, conf, (4, 8))
    assert np.array_equal(c, conf) and np.array_equal(d, np.where(conf > 0, depth, 0.0))


@pytest.fixture(scope="module")
def synthetic_out_2(tmp_path_factory):
    """``synthetic_out``'s scene at 80 x 64 with the images_2 / depths_2 copies."""
    from glob3r_ns.evaluation.splat import export_synthetic
    from glob3r_ns.synthetic import SyntheticConfig, render_scene

    scene = render_scene(SyntheticConfig(num_images=5, width=80, height=64, seed=3, supersample=1, k1=-0.05))
    out = tmp_path_factory.mktemp("splat2") / "out"
    return export_synthetic(scene, out, num_points=60, dense_points=400, num_downscales=1), scene


@pytest.mark.parametrize("resample", ["area", "nearest"])
def test_downscaled_depth_target_follows_depth_resample(synthetic_out_2, resample):
    """At ``--downscale-factor 2``: "area" makes the target from the full-resolution depth/ and
    confidence/ maps (``area_depth_target``), "nearest" reads the depths_2 map."""
    import json
    from pathlib import Path

    import cv2
    from glob3r_ns.configs.splatfacto import _undistort_like_image, area_depth_target

    from glob3r_ns.evaluation.splat import splatfacto_config, train_splatfacto
    from glob3r_ns.export import CONFIDENCE_SCALE

    out, _ = synthetic_out_2
    cfg = splatfacto_config(out, depth_loss_mult=1.0, steps=1, max_init_points=300, sh_degree=0)
    parser = cfg.pipeline.datamanager.dataparser
    parser.downscale_factor, parser.depth_resample = 2, resample
    run = train_splatfacto(cfg, steps=0)
    dm, model = run.pipeline.datamanager, run.pipeline.model
    ds = dm.train_dataset
    meta = json.loads((out / "transforms.json").read_text())
    frame = next(f for f in meta["frames"] if Path(f["file_path"]).name == ds.image_filenames[0].name)
    scale = ds.depth_unit_scale_factor * ds._dataparser_outputs.dataparser_scale
    full = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED).astype(np.float32) * scale
    conf = cv2.imread(str(out / frame["depth_confidence_file_path"]), cv2.IMREAD_UNCHANGED) / CONFIDENCE_SCALE
    h, w = int(ds.cameras[0].height), int(ds.cameras[0].width)
    packed = ds.get_metadata({"image_idx": 0})["depth_image"].numpy()
    if resample == "area":
        d, c = area_depth_target(full, conf.astype(np.float32), (h, w))
    else:
        d = cv2.imread(str(ds.depth_filenames[0]), cv2.IMREAD_UNCHANGED).astype(np.float32) * scale
        c = cv2.resize(conf.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST) * (d > 0)
    ref = _undistort_like_image(np.stack([d, c], -1).astype(np.float32), ds.cameras[0])
    assert packed.shape == (h, w, 2) and np.allclose(packed, ref, atol=1e-6)
    assert "depths_2" in str(ds.depth_filenames[0])
    # splatfacto's resolution schedule (here 1/2 of that at step 0) downscales it the same way
    model.config.num_downscales = 1
    batch = {"depth_image": torch.from_numpy(packed)}
    target, confidence = model._depth_target(batch, (h // 2, w // 2))
    blocks = packed[: h // 2 * 2, : w // 2 * 2].reshape(h // 2, 2, w // 2, 2, 2)
    if resample == "area":
        wsum = blocks[..., 1].sum((1, 3))
        mean = np.where(wsum > 0, (blocks[..., 0] * blocks[..., 1]).sum((1, 3)) / np.maximum(wsum, 1e-12), 0.0)
        assert np.allclose(target[..., 0].numpy(), mean, atol=1e-5)
        assert np.allclose(confidence[..., 0].numpy(), wsum / 4.0, atol=1e-6)
    else:
        assert np.array_equal(target[..., 0].numpy(), packed[1::2, 1::2, 0][: h // 2, : w // 2])


def test_depth_loss_tolerance_is_huber_in_relative_depth():
    """Within the tolerance (h * target for "absolute") the penalty is r^2 / (2 t), beyond it
    r - t / 2; a residual far beyond it costs what the plain loss costs, less t / 2."""
    depth = torch.tensor([[[1.005], [2.1], [4.0]]])  # residuals 0.005, 0.1, 0 (target 0 is no depth)
    target = torch.tensor([[[1.0], [2.0], [0.0]]])
    conf = torch.ones_like(depth)
    h = 0.01  # tolerances 0.01 and 0.02 at targets 1 and 2
    got = confidence_weighted_depth_loss(depth, target, conf, huber=h)
    want = (0.005**2 / (2 * 0.01) + (0.1 - 0.01)) / 2.0
    assert float(got) == pytest.approx(want, rel=1e-5)
    # "relative": the tolerance is h itself; "inverse": h / target
    got = confidence_weighted_depth_loss(depth, target, conf, kind="relative", huber=h)
    assert float(got) == pytest.approx((0.005**2 / 0.02 + (0.05 - 0.005)) / 2.0, rel=1e-5)
    got = confidence_weighted_depth_loss(depth, target, conf, kind="inverse", huber=h)
    r0, r1 = 1.0 - 1.0 / 1.005, 0.5 - 1.0 / 2.1  # tolerances 0.01 and 0.005: r0 within, r1 beyond
    assert float(got) == pytest.approx((r0**2 / 0.02 + (r1 - 0.0025)) / 2.0, rel=1e-4)
    # the gradient within the tolerance is r / t, not the sign's full weight
    d = torch.tensor([[[1.005]]], requires_grad=True)
    confidence_weighted_depth_loss(d, torch.ones_like(d), torch.ones_like(d), huber=h).backward()
    assert float(d.grad) == pytest.approx(0.5, rel=1e-4)
    with pytest.raises(ValueError, match="huber"):
        confidence_weighted_depth_loss(depth, target, conf, huber=0.0)

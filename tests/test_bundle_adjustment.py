"""Bundle adjustment on random synthetic scenes: convergence to the truth, robust loss, gauge,
monotone cost, dtype / device agreement, and the fast paths against plain references
(analytic Jacobians vs autograd, Schur-complement step vs the dense normal equations).

``make_scene`` / ``perturb`` are also used by tests/test_refinement.py and benchmarks/bench_ba.py.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pytest
import torch

import glob3r_ns.bundle_adjustment as ba_module
from glob3r_ns.bundle_adjustment import (
    BAConfig,
    _build_problem,
    _cost,
    _project,
    _skew,
    _solve_step,
    bundle_adjust,
    robust_loss,
)
from glob3r_ns.geometry import project, rotation_angle_deg, so3_exp, umeyama
from glob3r_ns.types import CameraModel, Cameras, Poses, Tracks

torch.set_num_threads(1)

# ----------------------------------------------------------------------------------------------
# Synthetic scenes: cameras on a circle looking at the centre (cam_from_world, OpenCV axes),
# points in front of each camera, each point observed by up to ``views_per_point`` nearby cameras.


@dataclass(frozen=True)
class Scene:
    poses: Poses
    cameras: Cameras
    camera_of_image: np.ndarray
    points: np.ndarray  # (P, 3) true points
    tracks: Tracks  # noisy observations
    extent: float  # diameter of the camera centres


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, 0.0, 1.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: camera axes in world -> cam_from_world rotation


def make_scene(
    num_images: int = 12,
    points_per_image: int = 40,
    views_per_point: int = 8,
    noise_px: float = 0.5,
    k1: float = 0.0,
    model: CameraModel = CameraModel.SIMPLE_RADIAL,
    seed: int = 0,
) -> Scene:
    rng = np.random.default_rng(seed)
    W, H, f = 640, 480, 500.0
    params = np.array([[f, f, W / 2, H / 2, k1, 0.0, 0.0, 0.0]])
    radius = max(6.0, 0.4 * num_images)
    ang = 2 * np.pi * np.arange(num_images) / num_images
    centres = np.stack([radius * np.cos(ang), radius * np.sin(ang), 0.5 * rng.standard_normal(num_images)], 1)
    R = np.stack([_look_at(c, rng.normal(0, 0.5, 3)) for c in centres])
    R = so3_exp(rng.normal(0, 0.03, (num_images, 3))) @ R
    t = -np.einsum("nij,nj->ni", R, centres)
    P = num_images * points_per_image
    home = np.repeat(np.arange(num_images), points_per_image)
    uv0 = np.stack([rng.uniform(40, W - 40, P), rng.uniform(40, H - 40, P)], 1)
    rays = np.stack([(uv0[:, 0] - W / 2) / f, (uv0[:, 1] - H / 2) / f, np.ones(P)], 1)
    depth = rng.uniform(0.3, 0.8, P) * radius
    X = np.einsum("nji,nj->ni", R[home], rays * depth[:, None]) + centres[home]
    # candidate cameras by index distance from the home camera; keep the first visible ones
    offsets = np.r_[0, np.stack([np.arange(1, num_images), -np.arange(1, num_images)], 1).reshape(-1)]
    offsets = offsets[: min(4 * views_per_point, offsets.shape[0])]
    cand = (home[:, None] + offsets[None]) % num_images  # (P, M)
    xc = np.einsum("pmij,pj->pmi", R[cand], X) + t[cand]
    uv = project(xc, params[0])
    visible = (xc[..., 2] > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
    # the same camera can come back through the wrap-around of small rings: keep its first occurrence
    first = np.ones_like(visible)
    for m in range(1, cand.shape[1]):
        first[:, m] = ~(cand[:, :m] == cand[:, m : m + 1]).any(1)
    visible &= first
    visible &= np.cumsum(visible, 1) <= views_per_point
    pid, mid = np.nonzero(visible)
    uv = uv[pid, mid] + rng.normal(0, noise_px, (pid.shape[0], 2))
    tracks = Tracks(cand[pid, mid].astype(np.int64), pid.astype(np.int64), uv, np.ones(pid.shape[0]), P)
    keep = np.flatnonzero(np.bincount(pid, minlength=P) >= 2)
    tracks = tracks.subset(np.ones(tracks.num_observations, bool))
    cams = Cameras(params, np.array([[W, H]]), model)
    extent = float(np.ptp(centres, axis=0).max())
    poses = Poses(R, t, np.ones(num_images, bool))
    return Scene(poses, cams, np.zeros(num_images, np.int64), X[keep], tracks, extent)


def perturb(
    scene: Scene,
    rot_deg: float = 0.5,
    centre_frac: float = 0.01,
    point_frac: float = 0.01,
    focal_frac: float = 0.02,
    seed: int = 1,
) -> tuple[Poses, Cameras, np.ndarray]:
    """Perturbed start: poses, cameras and points."""
    rng = np.random.default_rng(seed)
    n = scene.poses.R.shape[0]
    R = so3_exp(rng.normal(0, np.deg2rad(rot_deg) / np.sqrt(3), (n, 3))) @ scene.poses.R
    c = scene.poses.centers + rng.normal(0, centre_frac * scene.extent / np.sqrt(3), (n, 3))
    t = -np.einsum("nij,nj->ni", R, c)
    params = scene.cameras.params.copy()
    params[:, :2] *= 1 + focal_frac
    params[:, 4] = 0.0
    X = scene.points + rng.normal(0, point_frac * scene.extent / np.sqrt(3), scene.points.shape)
    return (
        Poses(R, t, scene.poses.registered.copy()),
        Cameras(params, scene.cameras.sizes, scene.cameras.model),
        X,
    )


# ----------------------------------------------------------------------------------------------
# helpers


def pose_errors(poses: Poses, truth: Scene) -> tuple[float, float]:
    """(max rotation error deg, max centre error / extent) after similarity alignment."""
    s, R, t = umeyama(poses.centers, truth.poses.centers)
    centres = s * poses.centers @ R.T + t
    centre_err = np.linalg.norm(centres - truth.poses.centers, axis=1).max() / truth.extent
    R_rel = np.einsum("nij,nkj->nik", poses.R @ R.T, truth.poses.R)
    return float(rotation_angle_deg(R_rel).max()), float(centre_err)


def with_outliers(tracks: Tracks, frac: float, seed: int = 3) -> tuple[Tracks, np.ndarray]:
    """Tracks with ``frac`` of the observations moved by 15-40 px; returns the outlier mask."""
    rng = np.random.default_rng(seed)
    bad = rng.random(tracks.num_observations) < frac
    uv = tracks.uv.copy()
    uv[bad] += rng.uniform(15, 40, (bad.sum(), 1)) * np.sign(rng.normal(size=(bad.sum(), 2)))
    return Tracks(tracks.image_ids, tracks.point_ids, uv, tracks.confidence, tracks.num_points), bad


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene(12, 40, noise_px=0.5, k1=-0.05, seed=0)


# ----------------------------------------------------------------------------------------------
# references for the fast paths


def _reference_pixels(R, t, params, X):
    """Plain (O, 2) projection of (O,)-indexed inputs: a reference autograd can differentiate."""
    Xc = (R @ X[..., None])[..., 0] + t
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    fx, fy, cx, cy, k1, k2, p1, p2 = params.unbind(-1)
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return torch.stack([fx * xd + cx, fy * yd + cy], -1)


@pytest.mark.parametrize(
    "model", [CameraModel.PINHOLE, CameraModel.SIMPLE_RADIAL, CameraModel.RADIAL, CameraModel.OPENCV]
)
def test_fused_jacobians_match_autograd(model):
    # the solver's fused (2, 4 + c, O) tensor against autograd of a plain projection, mapped onto
    # the free intrinsics (principal point included); the projection against numpy's reference.
    # Each model takes its own branch of the projection (terms a model lacks are left out)
    k1 = 0.0 if model == CameraModel.PINHOLE else -0.05
    sc = make_scene(4, 6, views_per_point=3, k1=k1, model=model, seed=3)
    poses, cameras, X = perturb(sc)
    if model in (CameraModel.RADIAL, CameraModel.OPENCV):  # non-zero k2 (and p1, p2): every term exercised
        params = cameras.params.copy()
        params[:, 5:8] = [0.02, 0.003, -0.002] if model == CameraModel.OPENCV else [0.02, 0.0, 0.0]
        cameras = Cameras(params, cameras.sizes, model)
    cfg = BAConfig(refine_principal_point=True)
    prob, obs, images, cams = _build_problem(
        poses, cameras, sc.camera_of_image, sc.tracks, cfg, torch.device("cpu"), torch.float64
    )
    R, t, p = (torch.tensor(a) for a in (poses.R[images], poses.t[images], cameras.params[cams]))
    Xt = torch.tensor(X)
    Jr = _project(prob, R, t, p, Xt, jacobians=True)
    k = prob.A.shape[0]
    O = sc.tracks.num_observations
    # the solver keeps observations last: (2 pixel rows, 4 + c columns, O)
    assert Jr.shape == (2, 3 + 1 + 6 + k, O)
    Ro, to, po, Xo = R[prob.img], t[prob.img], p[prob.cam], Xt[prob.pt]

    def per_obs(f, x):
        J = torch.autograd.functional.jacobian(lambda v: f(v).sum(0), x)  # (2, O, d): obs are independent
        return J.permute(1, 0, 2)

    # d/dw exp([w]) at w = 0 is [w]: (I + [w]) R has the same first derivative as exp([w]) R
    eye = torch.eye(3, dtype=torch.float64)
    w0 = torch.zeros(O, 3, dtype=torch.float64)
    uv = _reference_pixels(Ro, to, po, Xo)
    ref = torch.cat(
        [
            per_obs(lambda v: _reference_pixels(Ro, to, po, v), Xo),
            (uv - prob.uv.T)[..., None],
            per_obs(lambda w: _reference_pixels((eye + _skew(w)) @ Ro, to, po, Xo), w0),
            per_obs(lambda v: _reference_pixels(Ro, v, po, Xo), to),
            per_obs(lambda q: _reference_pixels(Ro, to, q, Xo), po) @ prob.A.T,
        ],
        -1,
    )
    np.testing.assert_allclose(Jr.permute(2, 0, 1).numpy(), ref.numpy(), rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(
        _project(prob, R, t, p, Xt, jacobians=False).numpy(), Jr[:, 3].numpy(), atol=1e-12
    )
    Xc = np.einsum("nij,nj->ni", Ro.numpy(), Xo.numpy()) + to.numpy()
    np.testing.assert_allclose(uv.numpy(), project(Xc, po[0].numpy()), rtol=0, atol=1e-9)
    # solver order is a permutation of the input observations
    np.testing.assert_array_equal(np.sort(obs), np.arange(O))
    np.testing.assert_array_equal(prob.pt.numpy(), sc.tracks.point_ids[obs])


def test_thread_count_is_restored(scene):
    poses, cameras, X = perturb(scene, seed=10)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        one = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig(num_threads=1))
        assert torch.get_num_threads() == 2
        kept = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig(num_threads=0))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert abs(one.final_cost / kept.final_cost - 1) < 1e-9


@pytest.mark.parametrize(
    "model, assembly, num_cameras",
    [
        (CameraModel.SIMPLE_RADIAL, "auto", 2),
        (CameraModel.OPENCV, "auto", 2),
        (CameraModel.SIMPLE_RADIAL, "pairs", 2),
        (CameraModel.OPENCV, "pairs", 2),
        (CameraModel.OPENCV, "chunks", 2),
        (CameraModel.SIMPLE_RADIAL, "chunks", 1),
        (CameraModel.OPENCV, "chunks", 1),
        (CameraModel.SIMPLE_RADIAL, "pairs", 1),
    ],
)
def test_schur_step_matches_dense_normal_equations(model, assembly, num_cameras, monkeypatch):
    # the point part of the reduced system is assembled per observation pair or in dense chunks of
    # points (one chunk per first image here), whichever the cost model picks; each must give the
    # step, with the intrinsics per image in the chunks (two cameras) or once per chunk (one camera;
    # OPENCV with the principal point has 8 free intrinsics, two padded blocks of 6)
    if assembly == "pairs":
        monkeypatch.setattr(ba_module, "_plan_dense_chunks", lambda img, pt, N, c, extra=0: None)
    elif assembly == "chunks":

        def per_first_image(img, pt, N, c, extra=0):
            first = np.full(pt.max() + 1, N)
            np.minimum.at(first, pt, img)
            return first

        monkeypatch.setattr(ba_module, "_plan_dense_chunks", per_first_image)
        # small parts, so that the chunks' products are split into their lower triangles here too
        monkeypatch.setattr(ba_module, "_SPLIT_BLOCKS", 2)
    sc = make_scene(5, 8, views_per_point=4, k1=-0.05, model=model, seed=2)
    poses, cameras, X = perturb(sc)
    if num_cameras == 2:  # so that the intrinsics couple across cameras as well
        cam_of_image = np.array([0, 0, 1, 1, 1])
        cameras = Cameras(np.repeat(cameras.params, 2, 0), np.repeat(cameras.sizes, 2, 0), model)
    else:
        cam_of_image = np.zeros(5, np.int64)
    cfg = BAConfig(loss="cauchy", refine_principal_point=True)
    dev, dt = torch.device("cpu"), torch.float64
    prob, _, images, cams = _build_problem(poses, cameras, cam_of_image, sc.tracks, cfg, dev, dt)
    if assembly == "pairs":
        assert prob.dense_chunks is None and prob.pp_buckets
    if assembly == "chunks":
        assert prob.dense_chunks is not None and len(prob.dense_chunks) > 1 and not prob.pp_buckets
        assert (prob.dense_point_rows is not None) == (num_cameras == 1)
        split = max(len(products) for *_, products in prob.dense_chunks) > 1
        assert split == (num_cameras == 1)  # per-image intrinsics do not rise along the columns
    args = [torch.tensor(a) for a in (poses.R[images], poses.t[images], cameras.params[cams], X)]
    Jr = _project(prob, *args, jacobians=True)  # (2, [point 3, residual, pose 6, intrinsics k], O)
    k = prob.A.shape[0]
    np.testing.assert_allclose(Jr[:, 3].numpy(), _project(prob, *args, jacobians=False).numpy(), atol=1e-12)
    _, wt = _cost(prob, Jr[:, 3], cfg)
    assert wt[2].abs().max() > 0  # the robust curvature couples u and v rows for some inliers
    mu = torch.tensor(1e-3, dtype=dt)
    d_pose, d_intr, d_pt, gmax, model_dec, ok = _solve_step(prob, Jr, wt, mu)
    Jo = Jr.permute(2, 0, 1)  # (O, 2, 4 + c) for the reference below
    r, J_pt, J_pose, J_intr = Jo[:, :, 3], Jo[:, :, :3], Jo[:, :, 4:10], Jo[:, :, 10 : 10 + k]
    assert bool(ok)

    # plain reference: the full dense Jacobian and damped normal equations
    N, C, P, k = prob.N, prob.C, prob.P, prob.A.shape[0]
    n = 6 * N + k * C + 3 * P
    O = r.shape[0]
    Jd = torch.zeros(O, 2, n, dtype=dt)
    o = torch.arange(O)
    for j in range(6):
        Jd[o, :, prob.img * 6 + j] = J_pose[:, :, j]
    for j in range(k):
        Jd[o, :, 6 * N + prob.cam * k + j] = J_intr[:, :, j]
    for j in range(3):
        Jd[o, :, 6 * N + k * C + prob.pt * 3 + j] = J_pt[:, :, j]
    # per observation: gradient weight w rho' on the residual, symmetric 2x2 W on the Jacobian
    Wo = torch.stack([wt[1], wt[2], wt[2], wt[3]], -1).reshape(O, 2, 2)
    H = torch.einsum("oan,oab,obm->nm", Jd, Wo, Jd)
    b = -torch.einsum("oan,oa->n", Jd, wt[0][:, None] * r)
    Jd = Jd.reshape(2 * O, n)
    H = H + torch.diag(mu * torch.diagonal(H).clamp(1e-6, 1e32))
    free = torch.cat(
        [prob.pose_free.reshape(-1), prob.intr_free.reshape(-1), prob.pt_free.repeat_interleave(3)]
    )
    delta = torch.zeros(n, dtype=dt)
    delta[free] = torch.linalg.solve(H[free][:, free], b[free])
    ours = torch.cat([d_pose.reshape(-1), d_intr.reshape(-1), d_pt.reshape(-1)])
    np.testing.assert_allclose(ours.numpy(), delta.numpy(), rtol=1e-6, atol=1e-9 * delta.abs().max().item())
    assert ours[~free].abs().max() == 0  # gauge-held entries do not move
    np.testing.assert_allclose(gmax.item(), b[free].abs().max().item(), rtol=1e-10)
    Hu = torch.einsum("oan,oab,obm->nm", Jd.reshape(O, 2, n), Wo, Jd.reshape(O, 2, n))
    np.testing.assert_allclose(model_dec.item(), (b @ delta - 0.5 * delta @ Hu @ delta).item(), rtol=1e-8)


def _chunk_products(img, pt, chunk, c, extra):
    """Entries of the chunks' products (``_plan_dense_chunks``' cost model, split products aside)."""
    N = int(img.max()) + 1
    keys = np.unique(chunk[pt] * N + img)
    widths = np.bincount(keys // N)
    widths = widths[widths > 0]
    return int(((widths * c + extra) ** 2).sum())


def test_long_tracks_share_a_dense_chunk():
    # a sequence whose revisits give many points seen in most images beside the short tracks of
    # neighbouring views (tum_fr1_rpy: tracks up to 163 of 238 images): alone in its chunk, each
    # long track's product is as large as a chunk of every image, and they held ~800 MB there
    rng = np.random.default_rng(0)
    N, short_per_image, num_long = 60, 40, 300
    img_l, pt_l = [], []
    p = 0
    for i in range(N - 2):
        for _ in range(short_per_image):
            img_l += [i, i + 1, i + 2]
            pt_l += [p] * 3
            p += 1
    long_ids = np.arange(p, p + num_long)
    for q in long_ids:
        seen = np.sort(rng.choice(N, size=int(rng.integers(20, 50)), replace=False))
        img_l += seen.tolist()
        pt_l += [int(q)] * seen.shape[0]
    img, pt = np.array(img_l), np.array(pt_l)
    order = np.lexsort((pt, img))
    img, pt = img[order], pt[order]
    c, extra = 6, 6  # one shared camera with a free focal and k1
    chunk = ba_module._plan_dense_chunks(img, pt, N, c, extra)
    assert chunk is not None
    # the long tracks are chunked together, not one chunk each
    assert np.unique(chunk[long_ids]).shape[0] <= 2
    # so the products stay within a few full-width chunks' worth of entries
    assert _chunk_products(img, pt, chunk, c, extra) <= 3 * (N * c + extra) ** 2
    # and the short tracks still get narrow chunks (not one chunk of every image)
    assert np.unique(chunk[: (N - 2) * short_per_image]).shape[0] > 10


def test_robust_losses_match_definitions_and_derivatives():
    s = torch.tensor([0.0, 0.25, 1.0, 4.0, 100.0], dtype=torch.float64, requires_grad=True)
    a = 2.0
    expected = {
        "trivial": s.detach(),
        "huber": torch.where(s <= a * a, s, 2 * a * torch.sqrt(s) - a * a).detach(),
        "soft_l1": 2 * a * a * (torch.sqrt(1 + s / a**2) - 1),
        "cauchy": a * a * torch.log(1 + s / a**2),
    }
    for name, ref in expected.items():
        rho, drho = robust_loss(s, name, a)
        np.testing.assert_allclose(rho.detach().numpy(), ref.detach().numpy(), rtol=1e-12, err_msg=name)
        (grad,) = torch.autograd.grad(rho[1:].sum(), s)
        np.testing.assert_allclose(drho[1:].detach().numpy(), grad[1:].numpy(), rtol=1e-12, err_msg=name)
    with pytest.raises(ValueError, match="loss"):
        robust_loss(s, "l2", 1.0)


# ----------------------------------------------------------------------------------------------
# behaviour on synthetic scenes


@pytest.mark.parametrize("k1", [0.0, -0.05])
def test_converges_to_truth(k1):
    sc = make_scene(12, 40, noise_px=0.5, k1=k1, seed=4)
    poses, cameras, X = perturb(sc, seed=5)
    res = bundle_adjust(poses, cameras, sc.camera_of_image, X, sc.tracks, BAConfig(loss="cauchy"))
    assert res.converged and res.final_cost < 0.1 * res.initial_cost
    rot_err, centre_err = pose_errors(res.poses, sc)
    assert rot_err < 0.05
    assert centre_err < 1e-3
    assert abs(res.cameras.params[0, 0] / sc.cameras.params[0, 0] - 1) < 1e-3
    assert res.cameras.params[0, 0] == res.cameras.params[0, 1]  # SIMPLE_RADIAL: one focal
    assert abs(res.cameras.params[0, 4] - k1) < 2e-3
    np.testing.assert_array_equal(res.cameras.params[0, 2:4], sc.cameras.params[0, 2:4])  # pp held
    # residuals are pixel noise: RMS close to the 0.5 px noise
    rms = np.sqrt(np.mean(res.residuals**2))
    assert 0.4 < rms < 0.55


def test_robust_loss_handles_outliers(scene):
    tracks, bad = with_outliers(scene.tracks, 0.1)
    poses, cameras, X = perturb(scene, seed=6)
    robust = bundle_adjust(poses, cameras, scene.camera_of_image, X, tracks, BAConfig(loss="cauchy"))
    plain = bundle_adjust(poses, cameras, scene.camera_of_image, X, tracks, BAConfig(loss="trivial"))
    rot_r, centre_r = pose_errors(robust.poses, scene)
    _, centre_p = pose_errors(plain.poses, scene)
    assert rot_r < 0.05 and centre_r < 1e-3
    assert centre_r < 0.5 * centre_p
    err = np.linalg.norm(robust.residuals, axis=1)
    # outliers stand out (a few on two-view points are partly absorbed)
    assert np.median(err[~bad]) < 1.0 and np.mean(err[bad] > 5.0) > 0.9


@pytest.mark.parametrize("loss", ["trivial", "huber", "soft_l1", "cauchy"])
@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_robust_curvature_weights(loss, beta):
    # W = w (rho' I + 2 beta rho'' r r^T) for inliers, w rho' I otherwise: positive definite for
    # every residual, plain reweighting at beta = 0 (and for trivial / Huber), the gradient weight
    # always w rho'
    r = torch.tensor(
        [[0.0, 0.3, -0.9, 1.4, 5.0, -30.0], [0.0, -0.6, 0.2, 0.5, 2.0, 40.0]], dtype=torch.float64
    )
    w = torch.tensor([1.0, 0.5, 1.0, 2.0, 1.0, 1.0], dtype=torch.float64)
    cfg = BAConfig(loss=loss, loss_scale_px=1.0, robust_curvature=beta)
    _, wt = _cost(type("P", (), {"w": w})(), r, cfg)
    s = (r * r).sum(0)
    _, d1 = robust_loss(s, loss, 1.0)
    np.testing.assert_allclose(wt[0].numpy(), (w * d1).numpy(), rtol=1e-14)
    W = torch.stack([wt[1], wt[2], wt[2], wt[3]], -1).reshape(-1, 2, 2)
    assert torch.linalg.eigvalsh(W).min() > 0
    iso = (W - (w * d1)[:, None, None] * torch.eye(2, dtype=torch.float64)).abs().amax((1, 2))
    if beta == 0 or loss in ("trivial", "huber"):
        assert iso.max() == 0
    else:
        assert (iso[(s > 0) & (s < 1)] > 0).all() and (iso[s >= 1] == 0).all()
        # along r, the inliers' curvature is w (rho' + 2 beta s rho''): the second derivative of
        # the robust cost along the residual, times beta
        o = 1  # an inlier (s = 0.45)
        rr = r[:, o] / r[:, o].norm()
        h = 1e-4
        f = lambda t: robust_loss(((r[:, o] * (1 + t)) ** 2).sum(), loss, 1.0)[0]
        exact = (f(h) - 2 * f(0.0) + f(-h)) / (h * h) / (2 * s[o])  # d^2/dl^2 of rho(|r + l r^|^2) / 2
        along = (rr @ W[o] @ rr) / w[o]
        np.testing.assert_allclose(
            along.item(), d1[o].item() + beta * (exact.item() - d1[o].item()), rtol=1e-5
        )
    # near the minimum the outliers get the term too, at most half of it: still positive definite
    _, wt_near = _cost(type("P", (), {"w": w})(), r, cfg, near=True)
    W_near = torch.stack([wt_near[1], wt_near[2], wt_near[2], wt_near[3]], -1).reshape(-1, 2, 2)
    assert torch.linalg.eigvalsh(W_near).min() > 0
    np.testing.assert_array_equal(W_near[s < 1].numpy(), W[s < 1].numpy())
    iso_near = (W_near - (w * d1)[:, None, None] * torch.eye(2, dtype=torch.float64)).abs().amax((1, 2))
    assert (iso_near[s >= 1] > 0).all() == (beta > 0 and loss in ("soft_l1", "cauchy"))


def test_robust_curvature_reaches_the_same_minimum_in_fewer_iterations():
    sc = make_scene(20, 30, views_per_point=6, noise_px=0.5, k1=-0.05, seed=11)
    poses, cameras, X = perturb(sc, seed=12)
    runs = {
        beta: bundle_adjust(poses, cameras, sc.camera_of_image, X, sc.tracks, BAConfig(robust_curvature=beta))
        for beta in (0.0, 0.5)
    }
    plain, curved = runs[0.0], runs[0.5]
    assert plain.converged and curved.converged
    assert curved.final_cost < plain.final_cost * (1 + 1e-6)  # the same minimum, or lower
    assert curved.iterations < plain.iterations
    np.testing.assert_allclose(curved.points, plain.points, atol=1e-3 * sc.extent)
    with pytest.raises(ValueError, match="robust_curvature"):
        bundle_adjust(poses, cameras, sc.camera_of_image, X, sc.tracks, BAConfig(robust_curvature=1.5))


def test_buffers_kept_between_calls_do_not_change_results(scene):
    # the per-step buffers of one call are reused by the next (of any size): same results, bit
    # for bit, and nothing returned shares their memory
    poses, cameras, X = perturb(scene, seed=13)
    first = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig())
    kept = dict(ba_module._workspace_cache)
    assert kept, "the buffers of a small adjustment are kept"
    other = make_scene(9, 25, views_per_point=5, k1=-0.05, seed=14)
    p2, c2, X2 = perturb(other, seed=15)
    bundle_adjust(p2, c2, other.camera_of_image, X2, other.tracks, BAConfig())
    again = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig())
    np.testing.assert_array_equal(again.points, first.points)
    np.testing.assert_array_equal(again.residuals, first.residuals)
    assert again.final_cost == first.final_cost and again.iterations == first.iterations
    saved = first.residuals.copy()
    bundle_adjust(p2, c2, other.camera_of_image, X2, other.tracks, BAConfig())
    np.testing.assert_array_equal(first.residuals, saved)


def test_gauge_fixing_keeps_reference_camera(scene):
    poses, cameras, X = perturb(scene, seed=7)
    res = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig())
    np.testing.assert_array_equal(res.poses.R[0], poses.R[0])
    np.testing.assert_array_equal(res.poses.t[0], poses.t[0])
    # exactly one translation coordinate of the farthest camera is held (the scale)
    far = np.argmax(np.linalg.norm(poses.centers - poses.centers[0], axis=1))
    assert np.sum(res.poses.t[far] == poses.t[far]) == 1
    assert (res.poses.t[1:] != poses.t[1:]).any(1).all()  # every other camera moved


def test_cost_never_increases(scene):
    poses, cameras, X = perturb(scene, rot_deg=1.0, seed=8)
    tracks, _ = with_outliers(scene.tracks, 0.05)
    costs = [
        bundle_adjust(poses, cameras, scene.camera_of_image, X, tracks, BAConfig(max_iterations=i)).final_cost
        for i in range(8)
    ]
    assert all(b <= a for a, b in itertools.pairwise(costs)), costs
    assert costs[-1] < 0.25 * costs[0]


def test_float32_agrees_with_float64(scene):
    poses, cameras, X = perturb(scene, seed=9)
    r64 = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig())
    r32 = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig(dtype="float32"))
    assert abs(r32.final_cost / r64.final_cost - 1) < 1e-3
    np.testing.assert_allclose(r32.poses.centers, r64.poses.centers, atol=1e-4 * scene.extent)
    np.testing.assert_allclose(r32.points, r64.points, atol=1e-4 * scene.extent)
    np.testing.assert_allclose(r32.cameras.params, r64.cameras.params, rtol=1e-4, atol=1e-5)


def test_unregistered_images_are_ignored(scene):
    poses, cameras, X = perturb(scene, seed=10)
    registered = poses.registered.copy()
    registered[5] = False
    poses_u = Poses(poses.R, poses.t, registered)
    res = bundle_adjust(poses_u, cameras, scene.camera_of_image, X, scene.tracks, BAConfig())
    in5 = scene.tracks.image_ids == 5
    assert np.isnan(res.residuals[in5]).all() and np.isfinite(res.residuals[~in5]).all()
    np.testing.assert_array_equal(res.poses.R[5], poses.R[5])
    np.testing.assert_array_equal(res.poses.t[5], poses.t[5])
    # same as dropping the image's observations
    keep = ~in5
    tracks = Tracks(
        scene.tracks.image_ids[keep],
        scene.tracks.point_ids[keep],
        scene.tracks.uv[keep],
        scene.tracks.confidence[keep],
        scene.tracks.num_points,
    )
    ref = bundle_adjust(poses_u, cameras, scene.camera_of_image, X, tracks, BAConfig())
    assert abs(res.final_cost - ref.final_cost) <= 1e-9 * ref.final_cost
    np.testing.assert_allclose(res.points, ref.points, atol=1e-9)


def test_confidence_weights_scale_the_cost(scene):
    poses, cameras, X = perturb(scene, seed=11)
    tr = scene.tracks
    half = Tracks(tr.image_ids, tr.point_ids, tr.uv, 0.5 * tr.confidence, tr.num_points)
    cfg = BAConfig(loss="trivial", max_iterations=0)
    full = bundle_adjust(poses, cameras, scene.camera_of_image, X, tr, cfg)
    halved = bundle_adjust(poses, cameras, scene.camera_of_image, X, half, cfg)
    assert halved.initial_cost == pytest.approx(0.5 * full.initial_cost, rel=1e-12)
    # cost definition: 0.5 * sum w * rho(|r|^2)
    assert full.initial_cost == pytest.approx(0.5 * np.sum(full.residuals**2), rel=1e-12)


def test_fixed_points_and_poses(scene):
    poses, cameras, X = perturb(scene, seed=12)
    res = bundle_adjust(
        poses, cameras, scene.camera_of_image, scene.points, scene.tracks, BAConfig(fix_points=True)
    )
    np.testing.assert_array_equal(res.points, scene.points)
    rot_err, centre_err = pose_errors(res.poses, scene)
    assert rot_err < 0.05 and centre_err < 1e-3
    res = bundle_adjust(
        scene.poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig(fix_poses=True)
    )
    np.testing.assert_array_equal(res.poses.R, scene.poses.R)
    np.testing.assert_array_equal(res.poses.t, scene.poses.t)
    assert np.abs(res.points - scene.points).max() < 1e-2 * scene.extent
    assert abs(res.cameras.params[0, 0] / scene.cameras.params[0, 0] - 1) < 1e-3


def test_inputs_not_modified_and_bad_input_rejected(scene):
    poses, cameras, X = perturb(scene, seed=13)
    copies = [a.copy() for a in (poses.R, poses.t, cameras.params, X, scene.tracks.uv)]
    bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig(max_iterations=3))
    for a, b in zip(copies, (poses.R, poses.t, cameras.params, X, scene.tracks.uv)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="points must be"):
        bundle_adjust(poses, cameras, scene.camera_of_image, X[:-1], scene.tracks)
    with pytest.raises(ValueError, match="loss"):
        bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig(loss="l1"))


@pytest.mark.parametrize("check_every", [1, 10])
def test_device_path_without_host_reads_matches(scene, monkeypatch, check_every):
    # the loop CUDA runs (state selected on the device with torch.where, the flag read every
    # check_every iterations), run here on the CPU: the same iterations and result
    poses, cameras, X = perturb(scene, seed=4)
    cfg = BAConfig(check_every=check_every)
    host = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, cfg)
    monkeypatch.setattr(ba_module, "_select_on_host", lambda device: False)
    dev = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, cfg)
    assert dev.iterations == host.iterations and dev.converged == host.converged
    assert dev.final_cost == pytest.approx(host.final_cost, rel=1e-12)
    np.testing.assert_allclose(dev.points, host.points, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dev.poses.t, host.poses.t, rtol=0, atol=1e-9)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(scene):
    poses, cameras, X = perturb(scene, seed=14)
    cpu = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig())
    gpu = bundle_adjust(poses, cameras, scene.camera_of_image, X, scene.tracks, BAConfig(device="cuda"))
    assert gpu.iterations == cpu.iterations
    assert abs(gpu.final_cost / cpu.final_cost - 1) < 1e-9
    np.testing.assert_allclose(gpu.points, cpu.points, atol=1e-8 * scene.extent)
    np.testing.assert_allclose(gpu.poses.t, cpu.poses.t, atol=1e-8 * scene.extent)
    np.testing.assert_allclose(gpu.cameras.params, cpu.cameras.params, rtol=1e-9)

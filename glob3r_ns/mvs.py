"""Multi-view stereo after bundle adjustment: dense depth and confidence for every frame.

DESIGN. A plane sweep in PyTorch (the same code on CPU and CUDA) from the optimised cameras:

1. Source views (``select_sources``): for each registered frame the ``num_sources`` frames that
   share the most well-conditioned tracks with it, each shared point weighted by its
   triangulation angle (COLMAP / MVSNet style: ``exp(-(a - a0)^2 / 2 s^2)`` around a0 = 5 deg),
   frames whose median angle is under ``min_angle_deg`` left out.
2. Depth range (``depth_range``): the 2nd..98th percentile of the z-depths of the frame's own
   sparse points, widened by ``depth_margin``; hypotheses uniform in inverse depth. A frame with
   fewer than ``min_points`` sparse points gets no depth (``DenseDepth.skipped`` says why), so a
   depth is never guessed without scene units.
3. Cost (``cost_volume``): for each hypothesis every source image is warped onto the reference
   grid (per pixel: ray * depth -> source camera -> distortion -> pixel, then ``grid_sample``;
   for constant depths this is the plane-induced homography warp, generalised to distorted
   cameras) and compared with the reference by NCC over (2r+1)^2 windows (box filters). Windows
   that leave a source image score -1. Per hypothesis the best ``top_k`` sources are averaged
   (occlusion robust).
4. Coarse to fine: the full sweep runs at ``coarse_scale`` of the working resolution; at the
   working resolution ``refine_hypotheses`` per-pixel hypotheses around the upsampled coarse
   depth (half a coarse step apart) are scored the same way. Both levels take the best
   hypothesis and refine it by a parabola through its neighbours in inverse depth.
5. Confidence (``consistency_counts`` + ``_finish``): zero where the reference window has no
   texture (grey std under ``min_texture``: sky, blank walls), where the best NCC is under
   ``min_ncc``, or where fewer than ``min_consistent`` source views agree geometrically
   (forward-backward: pixel -> depth -> source pixel -> source depth -> back into the reference;
   the reprojection must land within ``consistency_px`` and the depth within
   ``consistency_depth`` relative). Elsewhere it is the NCC mapped to (0, 1]. Depth is set to 0
   (invalid) wherever the confidence is 0.

With a learned frontend the aligned prior depth replaces steps 3-4 (``prior_confidence``): the same
forward-backward check gives its confidence.

``cost_volume_reference`` is the plain per-pixel loop of step 3 (numpy, float64) that the tests
compare the batched path against. Conventions: poses cam_from_world, OpenCV axes; pixel centres
at +0.5; depth is camera z in scene units (the units of the poses); maps are (H, W) at working
resolution.
"""

from __future__ import annotations

import functools
import logging
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from glob3r_ns.types import Cameras, DenseDepth, Poses, Tracks

__all__ = [
    "MVSConfig",
    "compute_mvs",
    "consistency_counts",
    "cost_volume",
    "cost_volume_reference",
    "depth_range",
    "fuse_point_cloud",
    "prior_confidence",
    "select_sources",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MVSConfig:
    """Plane-sweep stereo settings."""

    num_sources: int = 4
    """Source views per reference frame."""
    num_planes: int = 48
    """Depth hypotheses of the coarse sweep (uniform in inverse depth)."""
    coarse_size: int = 128
    """Longer side of the coarsest pyramid level, where the full sweep runs: the working image
    is halved while its longer side stays >= this; finer levels double back to working size."""
    refine_hypotheses: int = 3
    """Per-pixel hypotheses at each finer level, spaced half the previous level's spacing (< 3:
    no search, the upsampled depth is only scored)."""
    ncc_radius: int = 2
    """NCC window half size in pixels (window (2r+1)^2)."""
    top_k: int = 2
    """Per hypothesis, the mean NCC of the best top_k sources is the score."""
    depth_margin: float = 0.25
    """The sweep covers [p2 / (1 + margin), p98 * (1 + margin)] of the sparse depths."""
    min_points: int = 10
    """Frames with fewer sparse points get no depth."""
    min_angle_deg: float = 1.0
    """Source views whose median triangulation angle with the reference is smaller are not used."""
    min_texture: float = 2.0 / 255.0
    """Pixels whose (2 texture_radius + 1)^2 neighbourhood has a grey std under this (grey in
    [0, 1]) get zero confidence (sky, blank walls)."""
    texture_radius: int = 1
    """Half size of the texture test window (smaller than the NCC window, so that textureless
    pixels next to a textured edge are still rejected)."""
    min_ncc: float = 0.5
    """Best NCC under this gives zero confidence."""
    consistency_px: float = 1.0
    """Forward-backward reprojection tolerance in working-resolution pixels."""
    consistency_depth: float = 0.01
    """Forward-backward relative depth tolerance."""
    min_consistent: int = 2
    """Source views that must agree (capped by the number of sources with a depth map)."""
    chunk_pixels: int = 200_000
    """Pixel-hypotheses warped at once (about 12 floats each). Small enough to stay in the CPU's
    caches: measured 40 % faster than 2M on herz-jesu at 512 px."""
    device: str = "cpu"
    """Torch device ('cpu', 'cuda', ...)."""


# ----------------------------------------------------------------------------- camera helpers


def _distort_t(x: torch.Tensor, y: torch.Tensor, dist: tuple[float, float, float, float]):
    k1, k2, p1, p2 = dist
    if not (k1 or k2 or p1 or p2):
        return x, y
    r2 = x * x + y * y
    radial = (r2 * k2 + k1).mul_(r2).add_(1.0) if k2 else (r2 * k1).add_(1.0)
    if not (p1 or p2):  # radial models (SIMPLE_RADIAL, RADIAL): two products
        return x * radial, y * radial
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def _undistort_t(xd: torch.Tensor, yd: torch.Tensor, dist, iterations: int = 20):
    """Fixed-point inverse of ``_distort_t`` (as ``geometry.undistort``)."""
    if not any(dist):
        return xd, yd
    x, y = xd.clone(), yd.clone()
    for _ in range(iterations):
        dx, dy = _distort_t(x, y, dist)
        ex, ey = dx - xd, dy - yd
        x, y = x - ex, y - ey
        if max(float(ex.abs().max()), float(ey.abs().max())) < 1e-9:  # converged (a few steps)
            break
    return x, y


def _dist(params: np.ndarray) -> tuple[float, float, float, float]:
    return tuple(float(v) for v in params[4:8])  # type: ignore[return-value]


def _pixel_rays(
    params: np.ndarray, size: tuple[int, int], scale: tuple[float, float], device
) -> torch.Tensor:
    """(H, W, 3) rays (z = 1, camera frame) through the pixel centres of a grid of ``size`` (w, h)
    that samples the working image at ``scale`` (sx, sy) = grid size / working size."""
    w, h = size
    u = (torch.arange(w, dtype=torch.float64, device=device) + 0.5) / scale[0]
    v = (torch.arange(h, dtype=torch.float64, device=device) + 0.5) / scale[1]
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    fx, fy, cx, cy = (float(p) for p in params[:4])
    x, y = _undistort_t((uu - cx) / fx, (vv - cy) / fy, _dist(params))
    return torch.stack([x, y, torch.ones_like(x)], -1).float()


def _project(X: torch.Tensor, params: np.ndarray):
    """(..., 3) camera points -> (u, v, z) working-resolution pixels (+0.5), z-depth."""
    z = X[..., 2]
    zs = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    x, y = _distort_t(X[..., 0] / zs, X[..., 1] / zs, _dist(params))
    fx, fy, cx, cy = (float(p) for p in params[:4])
    return fx * x + cx, fy * y + cy, z


def _relative(poses: Poses, i: int, j: int):
    """cam_j_from_cam_i as float64 numpy (R (3, 3), t (3,))."""
    R = poses.R[j] @ poses.R[i].T
    return R, poses.t[j] - R @ poses.t[i]


def _grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W) float32 grey in [0, 1]."""
    return (image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0


# ----------------------------------------------------------------------------- view selection, range


def select_sources(
    poses: Poses, points: np.ndarray, tracks: Tracks, num_sources: int, min_angle_deg: float = 1.0
) -> dict[int, list[int]]:
    """Registered frame -> up to ``num_sources`` source frames, best first.

    Score of (i, j): sum over their shared points of ``exp(-(a - 5)^2 / (2 s^2))`` with a the
    triangulation angle in degrees, s = 1 below 5 deg and 10 above; pairs whose median angle is
    under ``min_angle_deg`` are skipped.
    """
    reg = poses.registered.astype(bool)
    centres = poses.centers
    n = reg.shape[0]
    order = np.argsort(tracks.point_ids, kind="stable")
    pid, iid = tracks.point_ids[order], tracks.image_ids[order]
    starts = np.searchsorted(pid, np.arange(tracks.num_points + 1))
    score = np.zeros((n, n))
    # accumulate per image pair, vectorised per track length
    pairs_i, pairs_j, pairs_p = [], [], []
    lengths = np.diff(starts)
    for L in np.unique(lengths):
        if L < 2:
            continue
        pts = np.flatnonzero(lengths == L)
        ims = iid[starts[pts][:, None] + np.arange(L)[None]]  # (P_L, L)
        a, b = np.triu_indices(L, 1)
        pairs_i.append(ims[:, a].ravel())
        pairs_j.append(ims[:, b].ravel())
        pairs_p.append(np.repeat(pts, len(a)))
    if not pairs_i:
        return {int(i): [] for i in np.flatnonzero(reg)}
    pi, pj, pp = np.concatenate(pairs_i), np.concatenate(pairs_j), np.concatenate(pairs_p)
    ok = reg[pi] & reg[pj]
    pi, pj, pp = pi[ok], pj[ok], pp[ok]
    ri = points[pp] - centres[pi]
    rj = points[pp] - centres[pj]
    cos = np.sum(ri * rj, 1) / np.maximum(np.linalg.norm(ri, axis=1) * np.linalg.norm(rj, axis=1), 1e-12)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    sigma = np.where(ang < 5.0, 1.0, 10.0)
    w = np.exp(-((ang - 5.0) ** 2) / (2.0 * sigma**2))
    np.add.at(score, (pi, pj), w)
    np.add.at(score, (pj, pi), w)
    key = np.minimum(pi, pj) * n + np.maximum(pi, pj)
    order = np.argsort(key, kind="stable")
    key_s, ang_s = key[order], ang[order]
    uniq, first = np.unique(key_s, return_index=True)
    median = np.zeros((n, n))
    for k, s, e in zip(uniq, first, np.r_[first[1:], key_s.shape[0]], strict=True):
        a, b = divmod(int(k), n)
        median[a, b] = median[b, a] = float(np.median(ang_s[s:e]))
    out: dict[int, list[int]] = {}
    for i in np.flatnonzero(reg):
        cand = [int(j) for j in np.argsort(-score[i]) if score[i, j] > 0 and median[i, j] >= min_angle_deg]
        out[int(i)] = cand[:num_sources]
    return out


def depth_range(poses: Poses, points: np.ndarray, tracks: Tracks, i: int, margin: float, min_points: int):
    """(near, far) sweep range of frame ``i`` from its sparse points, or None if too few."""
    obs = tracks.image_ids == i
    if obs.sum() < min_points:
        return None
    z = (points[tracks.point_ids[obs]] @ poses.R[i].T + poses.t[i])[:, 2]
    z = z[z > 0]
    if z.shape[0] < min_points:
        return None
    lo, hi = np.percentile(z, [2.0, 98.0])
    return float(lo / (1.0 + margin)), float(hi * (1.0 + margin))


# ----------------------------------------------------------------------------- cost volume


@dataclass
class _View:
    """One image at one level: grey (1, 1, h, w), rays (h, w, 3), size (w, h), scale (sx, sy)."""

    grey: torch.Tensor
    rays: torch.Tensor
    size: tuple[int, int]
    scale: tuple[float, float]
    params: np.ndarray


def _make_view(image: np.ndarray, params: np.ndarray, scale: float, device, rays: dict | None = None) -> _View:
    """``rays``: optional cache of ray grids keyed by (camera parameters, grid size), shared by
    the images of one camera (the undistortion of a grid is the same for all of them)."""
    h, w = image.shape[:2]
    g = _grey(image)
    if scale != 1.0:
        import cv2

        size = (max(8, round(w * scale)), max(8, round(h * scale)))
        g = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
    else:
        size = (w, h)
    sc = (size[0] / w, size[1] / h)
    key = (np.asarray(params, np.float64).tobytes(), size, (w, h))
    if rays is None or key not in rays:
        grid = _pixel_rays(params, size, sc, device)
        if rays is None:
            return _View(torch.from_numpy(g).to(device)[None, None], grid, size, sc, params)
        if len(rays) >= 64:  # bounded: per-image cameras would otherwise keep every grid
            rays.pop(next(iter(rays)))
        rays[key] = grid
    return _View(torch.from_numpy(g).to(device)[None, None], rays[key], size, sc, params)


def _window_sum(x: torch.Tensor, r: int) -> torch.Tensor:
    """Sum over the (2r+1)^2 window of every pixel of (N, C, h, w), zeros outside the image
    (separable shifted adds: fewer and cheaper ops than avg_pool2d on the CPU)."""
    s = x.clone()
    for d in range(1, r + 1):
        s[..., d:] += x[..., :-d]
        s[..., :-d] += x[..., d:]
    out = s.clone()
    for d in range(1, r + 1):
        out[..., d:, :] += s[..., :-d, :]
        out[..., :-d, :] += s[..., d:, :]
    return out


def _box(x: torch.Tensor, r: int) -> torch.Tensor:
    """Mean over the (2r+1)^2 window clipped to the image (avg_pool2d with
    count_include_pad=False), (N, C, h, w)."""
    count = _window_sum(torch.ones((1, 1) + tuple(x.shape[-2:]), device=x.device, dtype=x.dtype), r)
    return _window_sum(x, r).div_(count)


def _warp_grid(ref: _View, src: _View, R: np.ndarray, t: np.ndarray, inv: torch.Tensor):
    """grid_sample grid (K, h, w, 2) and validity (K, h, w) of the projections into ``src`` of
    the reference pixels at inverse depths ``inv`` (K, h, w) or (K, 1, 1).

    With x_s ~ R (ray / inv) + t = (R ray + inv t) / inv, the source point is R ray + inv t up to
    a positive factor: three multiply-adds per hypothesis, no per-hypothesis matrix product."""
    a = ref.rays @ torch.as_tensor(R, dtype=torch.float32, device=ref.rays.device).T  # (h, w, 3)
    X = torch.add(a[..., 0], inv, alpha=float(t[0]))
    Y = torch.add(a[..., 1], inv, alpha=float(t[1]))
    Z = torch.add(a[..., 2], inv, alpha=float(t[2]))
    front = Z > 1e-6
    Z = torch.where(front, Z, torch.ones_like(Z))
    x, y = _distort_t(X.div_(Z), Y.div_(Z), _dist(src.params))
    fx, fy, cx, cy = (float(p) for p in src.params[:4])
    ws, hs = src.size
    # source pixel u = (fx x + cx) * sx; grid coordinate 2 u / ws - 1 (align_corners=False)
    grid = torch.empty(x.shape + (2,), dtype=x.dtype, device=x.device)  # written in place: no stack
    gx = torch.add(x.mul_(2.0 * fx * src.scale[0] / ws), 2.0 * cx * src.scale[0] / ws - 1.0, out=grid[..., 0])
    gy = torch.add(y.mul_(2.0 * fy * src.scale[1] / hs), 2.0 * cy * src.scale[1] / hs - 1.0, out=grid[..., 1])
    lim_x, lim_y = 1.0 - 1.0 / ws, 1.0 - 1.0 / hs  # pixel centres 0.5 .. w - 0.5
    valid = front & (gx.abs() <= lim_x + 1e-6) & (gy.abs() <= lim_y + 1e-6)
    return grid, valid


def cost_volume(
    ref: _View,
    sources: list[tuple[_View, np.ndarray, np.ndarray]],
    depth: torch.Tensor,
    radius: int,
    chunk: int,
) -> torch.Tensor:
    """(S, K, h, w) NCC of each source against the reference for depth hypotheses (K, h, w)
    (or (K, 1, 1) planes, broadcast); -1 where a window leaves the source. Batched path."""
    h, w = ref.size[1], ref.size[0]
    inv = 1.0 / depth
    g = ref.grey
    mu_r = _box(g, radius)
    var_r = (_box(g * g, radius) - mu_r * mu_r).clamp_min(0.0)
    out = torch.empty((len(sources), depth.shape[0], h, w), device=g.device)
    count = _window_sum(torch.ones_like(g), radius)
    K = depth.shape[0]
    step = max(1, min(K, chunk // (h * w)))
    for s, (src, R, t) in enumerate(sources):
        for k0 in range(0, K, step):
            grid, valid = _warp_grid(ref, src, R, t, inv[k0 : k0 + step])
            n = grid.shape[0]
            warped = F.grid_sample(
                src.grey.expand(n, -1, -1, -1),
                grid,
                mode="bilinear",
                padding_mode="border",
                align_corners=False,
            )
            # one window sum over the four maps: I_s, I_s^2, I_s I_r, invalid samples
            sums = _window_sum(
                torch.cat([warped, warped * warped, warped * g, (~valid)[:, None].float()], 1), radius
            )
            mu_s = sums[:, 0:1] / count
            var_s = (sums[:, 1:2] / count).sub_(mu_s * mu_s).clamp_min_(0.0)
            cov = (sums[:, 2:3] / count).sub_(mu_r * mu_s)
            ncc = cov.div_(torch.sqrt(var_s.mul_(var_r).add_(1e-12))).clamp_(-1.0, 1.0)
            # a window with any sample outside the source scores -1
            out[s, k0 : k0 + n] = ncc[:, 0].masked_fill_(sums[:, 3] > 0.5, -1.0)
    return out


def _bilinear_np(img: np.ndarray, u: float, v: float) -> float:
    h, w = img.shape
    x = min(max(u - 0.5, 0.0), w - 1.0)
    y = min(max(v - 0.5, 0.0), h - 1.0)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    top = img[y0, x0] * (1 - ax) + img[y0, x1] * ax
    bottom = img[y1, x0] * (1 - ax) + img[y1, x1] * ax
    return float(top * (1 - ay) + bottom * ay)


def cost_volume_reference(
    ref: _View, sources: list[tuple[_View, np.ndarray, np.ndarray]], depth: np.ndarray, radius: int
) -> np.ndarray:
    """Plain per-pixel loop of ``cost_volume`` in float64 numpy (for tests; slow).

    depth: (K, h, w). For each pixel, hypothesis and source: every window pixel (window clipped
    to the reference image) is projected at the hypothesis of its own pixel, sampled bilinearly,
    and the NCC of the two patches taken; -1 if any window sample falls outside the source.
    """
    w, h = ref.size
    g = ref.grey[0, 0].double().cpu().numpy()
    rays = ref.rays.double().cpu().numpy()
    K = depth.shape[0]
    out = np.empty((len(sources), K, h, w))
    for s, (src, R, t) in enumerate(sources):
        gs = src.grey[0, 0].double().cpu().numpy()
        fx, fy, cx, cy = src.params[:4]
        dist = src.params[4:8]
        ws, hs = src.size
        for k in range(K):
            for y in range(h):
                for x in range(w):
                    ys, xs = (
                        slice(max(0, y - radius), y + radius + 1),
                        slice(max(0, x - radius), x + radius + 1),
                    )
                    pr, ps, ok = [], [], True
                    for yy in range(ys.start, min(h, ys.stop)):
                        for xx in range(xs.start, min(w, xs.stop)):
                            X = R @ (depth[k, yy, xx] * rays[yy, xx]) + t
                            if X[2] <= 1e-6:
                                ok = False
                                break
                            xn, yn = X[0] / X[2], X[1] / X[2]
                            r2 = xn * xn + yn * yn
                            rad = 1 + dist[0] * r2 + dist[1] * r2 * r2
                            xd = xn * rad + 2 * dist[2] * xn * yn + dist[3] * (r2 + 2 * xn * xn)
                            yd = yn * rad + dist[2] * (r2 + 2 * yn * yn) + 2 * dist[3] * xn * yn
                            u = (fx * xd + cx) * src.scale[0]
                            v = (fy * yd + cy) * src.scale[1]
                            if not (0.5 <= u <= ws - 0.5 and 0.5 <= v <= hs - 0.5):
                                ok = False
                                break
                            pr.append(g[yy, xx])
                            ps.append(_bilinear_np(gs, u, v))
                        if not ok:
                            break
                    if not ok:
                        out[s, k, y, x] = -1.0
                        continue
                    a, b = np.array(pr), np.array(ps)
                    cov = np.mean(a * b) - a.mean() * b.mean()
                    var = max(np.var(a), 0.0) * max(np.var(b), 0.0)
                    out[s, k, y, x] = np.clip(cov / np.sqrt(var + 1e-12), -1.0, 1.0)
    return out


# ----------------------------------------------------------------------------- depth selection


def _aggregate(costs: torch.Tensor, top_k: int) -> torch.Tensor:
    """(S, K, h, w) -> (K, h, w): mean of the best ``top_k`` sources per hypothesis."""
    k = min(top_k, costs.shape[0])
    if k == costs.shape[0]:
        return costs.mean(0)
    if k == 2:  # running best and second best: three elementwise ops per source, no copy
        first = torch.maximum(costs[0], costs[1])
        second = torch.minimum(costs[0], costs[1])
        for c in costs[2:]:
            second = torch.maximum(second, torch.minimum(first, c))
            first = torch.maximum(first, c)
        return (first + second).mul_(0.5)
    work = costs.clone()
    total = torch.zeros_like(costs[0])
    for _ in range(k):  # k passes of a max over the few sources (topk is slow on the CPU)
        best, idx = work.max(0, keepdim=True)
        total += best[0]
        work.scatter_(0, idx, -2.0)
    return total / k


def _best_inverse_depth(score: torch.Tensor, inv: torch.Tensor, step: torch.Tensor):
    """Best hypothesis of (K, h, w) scores at inverse depths (K, h, w) spaced ``step`` (h, w),
    refined by a parabola through its neighbours; returns (inverse depth, score) (h, w)."""
    K = score.shape[0]
    # argmax over hypotheses: a running max (argmax over a leading dim is slow on the CPU)
    best_v, best = score[0].clone(), torch.zeros(score.shape[1:], dtype=torch.long, device=score.device)
    for k in range(1, K):
        better = score[k] > best_v
        best_v = torch.where(better, score[k], best_v)
        best.masked_fill_(better, k)
    best = best[None]
    c0 = score.gather(0, best)[0]
    cm = score.gather(0, (best - 1).clamp_min(0))[0]
    cp = score.gather(0, (best + 1).clamp_max(K - 1))[0]
    interior = (best[0] > 0) & (best[0] < K - 1)
    denom = cm - 2.0 * c0 + cp
    off = torch.where(
        interior & (denom < -1e-9), 0.5 * (cm - cp) / denom.clamp_max(-1e-9), torch.zeros_like(c0)
    )
    off = off.clamp(-0.5, 0.5)
    return inv.gather(0, best)[0] + off * step, c0


# ----------------------------------------------------------------------------- consistency


def consistency_counts(
    depths: dict[int, torch.Tensor],
    rays: dict[int, torch.Tensor],
    poses: Poses,
    params: dict[int, np.ndarray],
    sources: dict[int, list[int]],
    i: int,
    px_tol: float,
    depth_tol: float,
) -> tuple[torch.Tensor, int]:
    """Forward-backward check of frame i's depth (h, w) against its sources' depths.

    Each pixel is lifted with its depth, projected into source j, j's depth bilinearly sampled
    there lifts the source pixel, which is projected back into i: consistent when it lands within
    ``px_tol`` pixels and ``depth_tol`` relative depth. Returns ((h, w) count of consistent
    sources, number of sources checked).
    """
    D = depths[i]
    h, w = D.shape
    dev = D.device
    X = D[..., None] * rays[i]
    u0 = (torch.arange(w, device=dev, dtype=torch.float32) + 0.5)[None].expand(h, w)
    v0 = (torch.arange(h, device=dev, dtype=torch.float32) + 0.5)[:, None].expand(h, w)
    count = torch.zeros((h, w), device=dev)
    checked = 0
    for j in sources.get(i, []):
        if j not in depths:
            continue
        checked += 1
        R, t = _relative(poses, i, j)
        Xj = X @ torch.as_tensor(R, dtype=torch.float32, device=dev).T + torch.as_tensor(
            t, dtype=torch.float32, device=dev
        )
        uj, vj, zj = _project(Xj, params[j])
        Dj = depths[j]
        hj, wj = Dj.shape
        inside = (zj > 1e-6) & (uj >= 0.5) & (uj <= wj - 0.5) & (vj >= 0.5) & (vj <= hj - 0.5)
        grid = torch.stack([2.0 * uj / wj - 1.0, 2.0 * vj / hj - 1.0], -1)[None]
        dj = F.grid_sample(Dj[None, None], grid, mode="bilinear", padding_mode="border", align_corners=False)[
            0, 0
        ]
        # a bilinear depth that mixes a valid and an invalid (0) neighbour is rejected
        vj_ok = F.grid_sample(
            (Dj > 0).float()[None, None], grid, mode="bilinear", padding_mode="border", align_corners=False
        )[0, 0]
        # the source ray at (uj, vj), interpolated in its ray grid (smooth; no undistortion loop)
        ray_j = F.grid_sample(
            rays[j].permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=False
        )
        Xb = ray_j[0].permute(1, 2, 0) * dj[..., None]
        Rb, tb = _relative(poses, j, i)
        Xi = Xb @ torch.as_tensor(Rb, dtype=torch.float32, device=dev).T + torch.as_tensor(
            tb, dtype=torch.float32, device=dev
        )
        ui, vi, zi = _project(Xi, params[i])
        err_px = torch.sqrt((ui - u0) ** 2 + (vi - v0) ** 2)
        err_d = (zi - D).abs() / D.clamp_min(1e-9)
        ok = inside & (vj_ok > 0.999) & (D > 0) & (err_px < px_tol) & (err_d < depth_tol)
        count += ok.float()
    return count, checked


# ----------------------------------------------------------------------------- the stage


def _levels(long_side: int, coarse_size: int) -> list[float]:
    """Pyramid scales, coarsest first, ending at the working resolution (1.0)."""
    out = [1.0]
    while long_side * out[0] / 2.0 >= coarse_size:
        out.insert(0, out[0] / 2.0)
    return out


def _sweep_frame(
    i: int,
    images: list[np.ndarray],
    params: dict[int, np.ndarray],
    poses: Poses,
    srcs: list[int],
    near: float,
    far: float,
    config: MVSConfig,
    reference: bool,
    views,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depth (h, w), best score (h, w) and reference grey std (h, w) of frame i at working res.

    Coarse to fine: ``num_planes`` planes at the coarsest level, then at each finer level
    ``refine_hypotheses`` per-pixel hypotheses around the (nearest-upsampled) previous inverse
    depth, spaced half the previous spacing; a parabola refines the best at every level."""
    dev = torch.device(config.device)
    r = config.ncc_radius

    def volume(ref, srcv, hyp):
        if reference:
            full = hyp.expand(-1, ref.size[1], ref.size[0]).cpu().numpy()
            return torch.from_numpy(cost_volume_reference(ref, srcv, full, r)).float().to(dev)
        return cost_volume(ref, srcv, hyp, r, config.chunk_pixels)

    inv_lo, inv_hi = 1.0 / far, 1.0 / near
    K = config.num_planes
    delta = (inv_hi - inv_lo) / (K - 1)
    inv_d = score = ref = None
    for level, scale in enumerate(_levels(max(images[i].shape[:2]), config.coarse_size)):
        ref = views(i, scale)
        srcv = [(views(j, scale), *_relative(poses, i, j)) for j in srcs]
        if level == 0:
            hyp = torch.linspace(inv_lo, inv_hi, K, device=dev)[:, None, None].expand(
                -1, ref.size[1], ref.size[0]
            )
        else:
            inv_d = F.interpolate(inv_d[None, None], size=(ref.size[1], ref.size[0]), mode="nearest")[0, 0]
            n = config.refine_hypotheses
            if n < 3:  # no search: score the upsampled depth
                score = _aggregate(volume(ref, srcv, (1.0 / inv_d)[None]), config.top_k)[0]
                continue
            delta = 0.5 * delta
            offs = (torch.arange(n, device=dev, dtype=torch.float32) - (n - 1) / 2.0) * delta
            hyp = (inv_d[None] + offs[:, None, None]).clamp_min(0.5 * inv_lo)
        agg = _aggregate(volume(ref, srcv, 1.0 / hyp), config.top_k)
        inv_d, score = _best_inverse_depth(agg, hyp, torch.full_like(agg[0], delta))
    g, rt = ref.grey, config.texture_radius
    mu = _box(g, rt)
    std = torch.sqrt((_box(g * g, rt) - mu * mu).clamp_min(0.0))[0, 0]
    depth = torch.where(inv_d > 0, 1.0 / inv_d.clamp_min(1e-12), torch.zeros_like(inv_d))
    return depth, score, std


def compute_mvs(
    images: list[np.ndarray],
    cameras: Cameras,
    camera_of_image: np.ndarray,
    poses: Poses,
    points: np.ndarray,
    tracks: Tracks,
    config: MVSConfig = MVSConfig(),
    *,
    reference: bool = False,
    frames: list[int] | None = None,
    executor=None,
    on_done=None,
    names: list[str] | None = None,
) -> DenseDepth:
    """Dense depth and confidence of every registered frame (or of ``frames``).

    images: (H, W, 3) uint8 at working resolution, index-aligned with the poses; cameras at the
    same resolution; points (P, 3) and tracks the bundle-adjusted sparse model (view selection,
    depth range). reference: use ``cost_volume_reference`` (tiny images only).
    executor: runs the per-frame sweeps (``glob3r_ns.executor``; each image shared once; None:
    one after another here); on_done(k): k more frames swept; names: image names for errors.
    The consistency check and the confidence (they read every frame's depth) run here.
    Returns maps at working resolution; frames without depth are in ``DenseDepth.skipped``.
    """
    dev = torch.device(config.device)
    reg = poses.registered.astype(bool)
    todo = [int(i) for i in (frames if frames is not None else np.flatnonzero(reg))]
    params = {int(i): cameras.params[int(camera_of_image[i])] for i in range(len(images))}
    sources = select_sources(poses, points, tracks, config.num_sources, config.min_angle_deg)
    views = _view_cache(images, params, config)
    skipped: dict[int, str] = {}
    depths: dict[int, torch.Tensor] = {}
    scores: dict[int, torch.Tensor] = {}
    stds: dict[int, torch.Tensor] = {}
    jobs: list[tuple[int, list[int], float, float]] = []
    for i in todo:
        if not reg[i]:
            skipped[i] = "not registered"
            continue
        rng = depth_range(poses, points, tracks, i, config.depth_margin, config.min_points)
        if rng is None:
            skipped[i] = f"fewer than {config.min_points} sparse points (no depth range / scale)"
            continue
        srcs = sources.get(i, [])
        if not srcs:
            skipped[i] = "no source view with enough baseline"
            continue
        jobs.append((i, srcs, float(rng[0]), float(rng[1])))
    if executor is None:
        for i, srcs, near, far in jobs:
            d, s, std = _sweep_frame(i, images, params, poses, srcs, near, far, config, reference, views)
            depths[i], scores[i], stds[i] = d, s, std
            if on_done is not None:
                on_done(1)
    else:
        shared = {j: executor.share(images[j]) for j in sorted({f for i, s, _, _ in jobs for f in (i, *s)})}
        out = executor.map(
            functools.partial(_sweep_job, params, poses, config, reference),
            [(i, srcs, near, far, {j: shared[j] for j in (i, *srcs)}) for i, srcs, near, far in jobs],
            describe=lambda job: f"dense depth of image {names[job[0]] if names else job[0]}",
            on_done=on_done,
            gpu=dev.type == "cuda",
        )
        for (i, *_), maps in zip(jobs, out, strict=True):
            depths[i], scores[i], stds[i] = (torch.from_numpy(np.array(m)).to(dev) for m in maps)
    rays = _Rays(views)
    return _finish(depths, rays, poses, params, sources, config, skipped, scores, stds)


def _view_cache(images, params: dict[int, np.ndarray], config: MVSConfig):
    """views(j, scale) -> ``_View`` of image j at a pyramid level, prepared once while recent."""
    cache: OrderedDict[tuple[int, float], _View] = OrderedDict()
    capacity = 6 * (config.num_sources + 1)  # recent images and levels (bounded memory)
    dev = torch.device(config.device)
    ray_grids: dict = {}  # per camera and level: shared by every image of the camera

    def views(j: int, scale: float) -> _View:
        key = (j, scale)
        if key in cache:
            cache.move_to_end(key)
        else:
            cache[key] = _make_view(images[j], params[j], scale, dev, ray_grids)
            if len(cache) > capacity:
                cache.popitem(last=False)
        return cache[key]

    return views


def _sweep_job(params, poses: Poses, config: MVSConfig, reference: bool, job) -> tuple[np.ndarray, ...]:
    """One frame's sweep (``_sweep_frame``) as an executor job: (depth, score, std) arrays.
    job: (frame, sources, near, far, {image index: shared image} of the frame and its sources)."""
    i, srcs, near, far, shared = job
    images = {j: h.get() for j, h in shared.items()}
    views = _view_cache(images, params, config)
    maps = _sweep_frame(i, images, params, poses, srcs, near, far, config, reference, views)
    return tuple(m.cpu().numpy() for m in maps)


class _Rays:
    """rays[i]: (h, w, 3) working-resolution rays of image i, from the bounded view cache."""

    def __init__(self, views) -> None:
        self.views = views

    def __getitem__(self, i: int) -> torch.Tensor:
        return self.views(i, 1.0).rays


def _finish(depths, rays, poses, params, sources, config: MVSConfig, skipped, scores, stds) -> DenseDepth:
    """Confidence from NCC, texture and consistency; depth 0 where the confidence is 0."""
    out_d: dict[int, np.ndarray] = {}
    out_c: dict[int, np.ndarray] = {}
    for i in depths:
        count, checked = consistency_counts(
            depths, rays, poses, params, sources, i, config.consistency_px, config.consistency_depth
        )
        need = min(config.min_consistent, checked)
        if checked == 0:
            skipped[i] = "no source view has a depth map to check consistency against"
            continue
        conf = ((scores[i] - config.min_ncc) / (1.0 - config.min_ncc)).clamp(0.0, 1.0)
        conf = torch.where((count >= need) & (stds[i] >= config.min_texture), conf, torch.zeros_like(conf))
        depth = torch.where(conf > 0, depths[i], torch.zeros_like(conf))
        out_d[i] = depth.cpu().numpy().astype(np.float32)
        out_c[i] = conf.cpu().numpy().astype(np.float32)
    return DenseDepth(out_d, out_c, skipped=dict(sorted(skipped.items())))


def prior_confidence(
    dense: DenseDepth,
    images: list[np.ndarray],
    cameras: Cameras,
    camera_of_image: np.ndarray,
    poses: Poses,
    points: np.ndarray,
    tracks: Tracks,
    config: MVSConfig = MVSConfig(),
) -> DenseDepth:
    """Aligned prior depth (a learned frontend's) with confidence from the same forward-backward
    check: the prior's own confidence where enough source views agree, else 0."""
    dev = torch.device(config.device)
    params = {int(i): cameras.params[int(camera_of_image[i])] for i in range(len(images))}
    sources = select_sources(poses, points, tracks, config.num_sources, config.min_angle_deg)
    depths = {
        i: torch.from_numpy(np.ascontiguousarray(d, np.float32)).to(dev) for i, d in dense.depth.items()
    }
    rays = {i: _make_view(images[i], params[i], 1.0, dev).rays for i in depths}
    out_d, out_c = {}, {}
    skipped = dict(dense.skipped)
    for i, depth in depths.items():
        count, checked = consistency_counts(
            depths, rays, poses, params, sources, i, config.consistency_px, config.consistency_depth
        )
        if checked == 0:
            skipped[i] = "no source view has a depth map to check consistency against"
            continue
        prior_c = dense.confidence.get(i)
        c = (
            torch.ones_like(depth)
            if prior_c is None
            else torch.from_numpy(prior_c.astype(np.float32)).to(dev)
        )
        c = torch.where(count >= min(config.min_consistent, checked), c, torch.zeros_like(c))
        out_c[i] = c.cpu().numpy()
        out_d[i] = np.where(out_c[i] > 0, dense.depth[i], 0.0).astype(np.float32)
    return DenseDepth(out_d, out_c, skipped=dict(sorted(skipped.items())))


# ----------------------------------------------------------------------------- fusion


def fuse_point_cloud(
    dense: DenseDepth,
    images: list[np.ndarray],
    cameras: Cameras,
    camera_of_image: np.ndarray,
    poses: Poses,
    voxel_px: float = 1.0,
    max_points: int = 300_000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) world points and (M, 3) uint8 colours of every confident (consistent) pixel,
    merged on a voxel grid of ``voxel_px`` times the median pixel footprint, at most
    ``max_points`` (random subset)."""
    pts, cols, foot = [], [], []
    for i, d in dense.depth.items():
        c = dense.confidence.get(i)
        mask = (d > 0) & (c > 0 if c is not None else True)
        if not mask.any():
            continue
        p = cameras.params[int(camera_of_image[i])]
        h, w = d.shape
        rays = _pixel_rays(p, (w, h), (1.0, 1.0), "cpu").numpy()
        X = rays[mask] * d[mask][:, None]
        pts.append((X - poses.t[i]) @ poses.R[i])  # R^T (X - t)
        cols.append(images[i][mask])
        foot.append(np.median(d[mask]) / p[0])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    P, C = np.concatenate(pts), np.concatenate(cols).astype(np.float64)
    voxel = voxel_px * float(np.median(foot))
    keys = np.floor(P / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    m = counts.shape[0]
    Pm = np.zeros((m, 3))
    Cm = np.zeros((m, 3))
    np.add.at(Pm, inv, P)
    np.add.at(Cm, inv, C)
    Pm /= counts[:, None]
    Cm /= counts[:, None]
    if m > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(m, max_points, replace=False))
        Pm, Cm = Pm[keep], Cm[keep]
    return Pm, np.clip(np.round(Cm), 0, 255).astype(np.uint8)

"""Bundle adjustment: Levenberg-Marquardt with a Schur complement over points, in PyTorch.

Cost (the same definition as Ceres, so the two can be compared number for number)::

    cost = 0.5 * sum_o  w_o * rho(||r_o||^2)

where ``r_o = project(R_i X_p + t_i, params_c) - uv_o`` is the (2,) pixel residual of observation
``o`` (pixel centres at +0.5, COLMAP convention, see ``types``), ``w_o`` its confidence and ``rho``
the robust loss of squared norm ``s`` with scale ``a`` (pixels):

- ``trivial``: ``rho(s) = s``
- ``huber``:   ``rho(s) = s`` if ``s <= a^2`` else ``2 a sqrt(s) - a^2``
- ``soft_l1``: ``rho(s) = 2 a^2 (sqrt(1 + s / a^2) - 1)``
- ``cauchy``:  ``rho(s) = a^2 log(1 + s / a^2)``

The robust loss enters the normal equations through a symmetric 2x2 weight per observation:
the gradient is exact, ``J^T w rho' r``, and the Gauss-Newton Hessian is ``J^T W J`` with

    W = w (rho' I + 2 beta rho'' r r^T),   beta = robust_curvature for inliers (s < a^2), else 0
                                           (min(robust_curvature, 1/2) once near the minimum).

``2 rho'' r r^T`` is the second-order term of the loss (``rho' I + 2 rho'' r r^T`` is the exact
Hessian of ``rho(||r||^2) / 2`` in residual space). Leaving it out (``robust_curvature = 0``) is
iteratively re-weighted least squares, exactly what Ceres' Triggs corrector reduces to for these
losses (``rho'' <= 0``): for ``rho'' < 0`` it overstates the curvature along ``r``, so the last
iterations converge only linearly. Half of it for inliers (the default) keeps ``W`` positive
definite for every loss here (along ``r`` its eigenvalue is ``w (rho' + s rho'')``: for Cauchy
``w / (1 + s / a^2)^2``), where the loss is close to its quadratic model. Outliers keep the plain
reweighting until the solve is near its minimum (an accepted step changed the cost by less than
1 %): taking the term for every residual from the start made the first steps fail, while near the
minimum the local model is good for them too (half of the term keeps W positive definite for any
s). On the bench_ba problems this takes 10 instead of 13 iterations at 20 cameras and 9 instead of
11 at 200, to the same minimum or a lower cost. Huber has ``rho'' = 0`` for inliers and uses
plain reweighting throughout.

Parameters: poses are ``cam_from_world`` (``x_cam = R X + t``) with the local update
``R <- exp([dw]) R``, ``t <- t + dt``; intrinsics use the OpenCV layout ``[fx, fy, cx, cy, k1, k2,
p1, p2]`` and the free entries are chosen by ``CameraModel`` and the ``refine_*`` flags (a
single focal length moves ``fx`` and ``fy`` together); points are world coordinates.

Solver: Ceres' Levenberg-Marquardt trust region (diagonal damping ``diag(J^T J) / radius``,
clamped to [1e-6, 1e32], radius update by the gain ratio). Each step eliminates the points with
closed-form 3x3 Cholesky factors and assembles the reduced camera system in image blocks over
per-image "virtual" camera variables (pose and the image's intrinsics), each block added straight
into the dense system over the true variables through precomputed flat indices (so the shared
intrinsics sum over their images with no folding pass): each image's own block is a few matrix
products over its contiguous observations; the point terms of the image-pair blocks are either one
batched product per bucket of image pairs over the observation pairs that share a point, or one
GEMM per chunk of points seen in the same few images (whichever ``_plan_dense_chunks`` estimates
cheaper). With one shared camera a chunk carries that camera's intrinsics once (per-point sums)
rather than once per image, and since its variables then rise along its columns only the lower
triangle of its product is formed (Cholesky reads no more). Per-point sums are sparse 0/1 (CSR)
matrix products. The system is solved by Cholesky (``torch.linalg.cholesky_ex``, no host sync);
points are back-substituted.
The Jacobians and residuals of all observations are one fused (2, 4 + c, O) tensor with the
observations last ("structure of arrays"): every elementwise product then runs over O contiguous
values, which on the CPU is 5-15x faster than broadcasting over tiny trailing (2, 3) blocks. The
largest per-step tensors live in buffers made once per call (``_ws``), and the Jacobian is taken at
each candidate as its cost is, so an accepted step needs no second projection.
On the CPU the host reads the acceptance flag every iteration (it costs nothing there); on an
accelerator, step acceptance and trust-region updates stay on the device with ``torch.where``,
the host reads one flag every ``check_every`` iterations to stop early, and iterations after
convergence are masked no-ops, so the result does not depend on ``check_every`` (tested on the
CPU against the host loop).
"""

from __future__ import annotations

import logging
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch

from glob3r_ns.types import CameraModel, Cameras, Poses, Tracks

__all__ = ["BAConfig", "BAResult", "bundle_adjust", "free_intrinsics", "robust_loss"]

log = logging.getLogger(__name__)

_LOSSES = ("trivial", "huber", "soft_l1", "cauchy")


@dataclass(frozen=True)
class BAConfig:
    """Options of ``bundle_adjust``."""

    max_iterations: int = 100
    """Maximum number of Levenberg-Marquardt iterations (accepted and rejected steps, as Ceres counts)."""
    loss: str = "cauchy"
    """Robust loss on the squared pixel residual norm: 'cauchy', 'huber', 'soft_l1' or 'trivial'."""
    loss_scale_px: float = 1.0
    """Scale ``a`` of the robust loss in pixels (residuals much larger than ``a`` are down-weighted)."""
    refine_focal: bool = True
    """Refine the focal length(s) (one f for SIMPLE_* / RADIAL models, fx and fy for PINHOLE / OPENCV)."""
    refine_principal_point: bool = False
    """Refine cx, cy (usually poorly constrained; COLMAP's default is off too)."""
    refine_distortion: bool = True
    """Refine the distortion terms of the model (k1; k1, k2; or k1, k2, p1, p2 for OPENCV)."""
    fix_poses: bool = False
    """Hold every camera pose constant (intrinsics and/or points only)."""
    fix_points: bool = False
    """Hold every 3D point constant (pose / intrinsics refinement against known structure)."""
    constant_images: tuple[int, ...] = ()
    """Image indices whose poses are held constant (e.g. a trusted reference)."""
    fix_gauge: bool = True
    """Remove the 7-DoF similarity gauge by holding one pose and one translation coordinate constant."""
    robust_curvature: float = 0.5
    """Fraction beta of the robust loss's second-order term in the Hessian, for inliers (module
    docstring): 0 is plain iteratively re-weighted least squares (as Ceres), 1 the full term (still
    positive definite for inliers); 0.5 converged in the fewest iterations to the same minimum."""
    function_tolerance: float = 1e-6
    """Stop when a computed step (accepted or not, as in Ceres) changes the cost by at most this
    fraction of it (Ceres' function_tolerance)."""
    parameter_tolerance: float = 1e-8
    """Stop when ``|dx| <= tol * (|x| + tol)`` (Ceres' parameter_tolerance)."""
    gradient_tolerance: float = 1e-10
    """Stop when the largest gradient entry is below this (Ceres' gradient_tolerance)."""
    initial_trust_radius: float = 1e4
    """Initial trust-region radius (1 / damping); Ceres' default."""
    check_every: int = 0
    """Read the convergence flag on the host every this many iterations (0: 1 on CPU, 10 on CUDA)."""
    device: str = "cpu"
    """Torch device the solver runs on ('cpu', 'cuda', 'cuda:1', ...)."""
    dtype: str = "float64"
    """Floating point type of the solve: 'float64' (default) or 'float32'."""
    num_threads: int = 1
    """CPU threads torch may use during a CPU solve (restored afterwards); 0 keeps torch's setting. The
    per-observation tensors are small, so one thread is fastest unless the CPU is idle and the problem large."""


@dataclass(frozen=True)
class BAResult:
    """What ``bundle_adjust`` returns (new values; the inputs are not modified).

    poses: refined poses (unregistered images unchanged).
    cameras: refined intrinsics.
    points: (P, 3) float64 refined world points (points without a valid observation unchanged).
    initial_cost, final_cost: the cost defined in the module docstring before and after.
    iterations: LM iterations run (accepted and rejected).
    residuals: (O, 2) float64 pixel residuals ``projected - observed`` of every observation of the
        input tracks at the solution; NaN for observations in unregistered images.
    converged: a tolerance was met before ``max_iterations`` with a finite cost (False, and
        nothing changed, when the initial cost is not finite).
    """

    poses: Poses
    cameras: Cameras
    points: np.ndarray
    initial_cost: float
    final_cost: float
    iterations: int
    residuals: np.ndarray
    converged: bool


# --------------------------------------------------------------------------------------------
# Small pieces (public ones are used by refinement and the tests)


def free_intrinsics(model: CameraModel, config: BAConfig) -> np.ndarray:
    """(k, 8) float64 0/1 matrix mapping the k free intrinsic variables to the 8 OpenCV params.

    A row with two ones (fx and fy) is a single focal length that moves both.
    """
    rows: list[list[int]] = []
    single_f = model in (CameraModel.SIMPLE_PINHOLE, CameraModel.SIMPLE_RADIAL, CameraModel.RADIAL)
    if config.refine_focal:
        rows += [[0, 1]] if single_f else [[0], [1]]
    if config.refine_principal_point:
        rows += [[2], [3]]
    if config.refine_distortion:
        rows += {
            CameraModel.SIMPLE_PINHOLE: [],
            CameraModel.PINHOLE: [],
            CameraModel.SIMPLE_RADIAL: [[4]],
            CameraModel.RADIAL: [[4], [5]],
            CameraModel.OPENCV: [[4], [5], [6], [7]],
        }[CameraModel(model)]
    A = np.zeros((len(rows), 8))
    for i, cols in enumerate(rows):
        A[i, cols] = 1.0
    return A


def robust_loss(s: torch.Tensor, loss: str, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """rho(s) and rho'(s) of squared residual norms ``s`` (any shape); see the module docstring."""
    a2 = scale * scale
    if loss == "trivial":
        return s, torch.ones_like(s)
    if loss == "huber":
        root = torch.sqrt(s.clamp_min(1e-300))
        inlier = s <= a2
        return torch.where(inlier, s, 2.0 * scale * root - a2), torch.where(inlier, 1.0, scale / root)
    if loss == "soft_l1":
        q = torch.sqrt(1.0 + s / a2)
        return 2.0 * a2 * (q - 1.0), 1.0 / q
    if loss == "cauchy":
        q = 1.0 + s / a2
        return a2 * torch.log(q), 1.0 / q
    raise ValueError(f"BAConfig.loss must be one of {_LOSSES}, got {loss!r}")


_NEAR = 1e-2  # relative cost decrease of an accepted step below which the solve is near its minimum


def _robust_curvature(d1: torch.Tensor, loss: str, scale: float) -> torch.Tensor:
    """rho''(s) from rho'(s) (``robust_loss``) for the losses with a curvature term: Cauchy
    ``rho' = 1 / q``, ``rho'' = -rho'^2 / a^2``; soft L1 ``rho' = q^-1/2``, ``rho'' = -rho'^3 / (2 a^2)``
    (``q = 1 + s / a^2``)."""
    a2 = scale * scale
    if loss == "soft_l1":
        return d1 * d1 * d1 * (-0.5 / a2)
    if loss == "cauchy":
        return d1 * d1 * (-1.0 / a2)
    raise ValueError(f"no curvature term for loss {loss!r}")


def _skew(a: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(a[..., 0])
    x, y, w = a.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], -1).reshape(a.shape[:-1] + (3, 3))


def _so3_exp(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3), Rodrigues with a series near 0 (no host sync)."""
    th2 = (w * w).sum(-1, keepdim=True)[..., None]
    th = torch.sqrt(th2)
    small = th2 < 1e-12
    safe = torch.where(small, torch.ones_like(th), th)
    a = torch.where(small, 1.0 - th2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(safe)) / (safe * safe))
    K = _skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a * K + b * (K @ K)


def _cholesky_inverse_factor3(M: torch.Tensor) -> torch.Tensor:
    """``L^-1`` (..., 3, 3), lower triangular, where ``M = L L^T`` is the Cholesky factorisation of
    symmetric positive definite 3x3 blocks (closed form, no host sync; NaN where M is not positive
    definite), so that ``M^-1 = L^-T L^-1``."""
    a00, a10, a11 = M[..., 0, 0], M[..., 1, 0], M[..., 1, 1]
    a20, a21, a22 = M[..., 2, 0], M[..., 2, 1], M[..., 2, 2]
    l00 = torch.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    l11 = torch.sqrt(a11 - l10 * l10)
    l21 = (a21 - l20 * l10) / l11
    l22 = torch.sqrt(a22 - l20 * l20 - l21 * l21)
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    z = torch.zeros_like(a00)
    return torch.stack([i00, z, z, i10, i11, z, i20, i21, i22], -1).reshape(M.shape)


# --------------------------------------------------------------------------------------------
# Problem set-up (numpy, once per call)


def _pairs_within_groups(order: np.ndarray, group_of_sorted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (a, b), a before b, of elements ``order`` sorted by group that share a group."""
    n = order.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, group_of_sorted[1:] != group_of_sorted[:-1]])
    lengths = np.diff(np.r_[starts, n])
    rank = np.arange(n) - np.repeat(starts, lengths)
    count = np.repeat(lengths, lengths) - 1 - rank
    first_pos = np.repeat(np.arange(n), count)
    within = np.arange(first_pos.shape[0]) - np.repeat(np.cumsum(count) - count, count)
    return order[first_pos], order[first_pos + 1 + within]


def _pair_buckets(a: np.ndarray, b: np.ndarray, key: np.ndarray, N: int, pad: int) -> list[tuple]:
    """Group observation pairs by image-pair block; blocks with similar pair counts share a bucket
    (counts rounded up to a power of two) so that each bucket is one batched matrix product."""
    if key.shape[0] == 0:
        return []
    order = np.argsort(key, kind="stable")
    a, b, key = a[order], b[order], key[order]
    blocks, start, count = np.unique(key, return_index=True, return_counts=True)
    size = 2 ** np.ceil(np.log2(np.maximum(count, 4))).astype(np.int64)
    buckets = []
    for m in np.unique(size):
        sel = np.flatnonzero(size == m)
        rows = np.repeat(np.arange(sel.shape[0]), count[sel])
        cols = np.arange(rows.shape[0]) - np.repeat(np.cumsum(count[sel]) - count[sel], count[sel])
        src = np.repeat(start[sel], count[sel]) + cols
        ia = np.full((sel.shape[0], m), pad, np.int64)
        ib = np.full((sel.shape[0], m), pad, np.int64)
        ia[rows, cols], ib[rows, cols] = a[src], b[src]
        buckets.append((blocks[sel] // N, blocks[sel] % N, ia, ib))
    return buckets


# Cost model of the two ways to assemble the point part of the reduced camera system, in seconds
# on one core of the 2-core CI CPU: per float64 moved by a gather, per float64 scattered, per GEMM
# flop, per torch call, per dense chunk (its slice, product and bookkeeping) and per entry of a
# chunk's product added into the system. Only the choice between them depends on it, never the result.
_T_GATHER, _T_SCATTER, _T_FLOP, _T_CALL = 5e-9, 8e-9, 1.0 / 69e9, 1.5e-5
_T_CHUNK, _T_ADD = 2e-5, 1e-9
_DENSE_MAX = 2**25  # entries of the dense chunks' buffer, and of their products (256 MiB each in float64)


def _greedy_chunks(
    masks: list[int], runs: np.ndarray, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points taken in order join the current chunk while the chunk's images (the union of the
    points' image bit masks) stay at most ``width``. ``masks`` are the distinct masks of
    consecutive points in that order and ``runs`` how many points share each (identical points
    never cut a chunk). Returns the chunk of each mask, and each chunk's images w and points K."""
    ids, widths = [], []
    cur, q = 0, 0
    for m in masks:
        u = cur | m
        if cur and u.bit_count() > width:
            widths.append(cur.bit_count())
            q, u = q + 1, m
        cur = u
        ids.append(q)
    widths.append(cur.bit_count())
    ids = np.asarray(ids, np.int64)
    return ids, np.asarray(widths, np.int64), np.bincount(ids, weights=runs).astype(np.int64)


def _plan_dense_chunks(img: np.ndarray, pt: np.ndarray, N: int, c: int, extra: int = 0) -> np.ndarray | None:
    """(P,) chunk of every point for the dense Schur assembly, or None when the per-pair products
    are cheaper (by the cost model above) or no chunking fits the memory bound.

    img, pt: (O,) image and point of each observation, sorted by image. A chunk's dense matrix has
    3 rows per point and ``c`` columns per image that its points are seen in (plus ``extra``
    columns shared by every chunk, see ``_dense_chunks``), and costs ``2 (w c + extra)^2 3 K``
    flops, so chunks should hold points seen in the same few images: points are ordered by
    (first, last) or by (median, first, last) image and cut greedily whenever a chunk would span
    more than ``width`` images. Ordered images (each point seen by a few neighbouring views) give
    narrow chunks; one chunk with every image suits small problems. Tries widths of 1.25, 1.5, 2
    and 3 track lengths and N.

    A point seen in more images than ``width`` would sit alone in a chunk as wide as its track,
    whose product (and its entries in the system) is as large as that of a chunk of many points:
    with many long tracks (revisits, loops) those products alone held ~800 MB on a 238-image
    sequence. So each width is also tried with the points seen in more than ``width`` images
    chunked apart, greedily at width N (in practice one chunk of the images they see). Chunkings
    whose buffer or products exceed ``_DENSE_MAX`` entries are not used."""
    O = img.shape[0]
    P = int(pt.max()) + 1
    by_pt = np.argsort(pt, kind="stable")  # by point, then image (observations are sorted by image)
    used, starts, m = np.unique(pt[by_pt], return_index=True, return_counts=True)
    img_p = img[by_pt]
    # each point's images as a bit mask (a point has at most one observation per image, so the sum
    # of distinct powers of two is their union), 64 images per word
    words = [
        np.add.reduceat(
            np.where(img_p >> 6 == q, np.left_shift(np.uint64(1), (img_p & 63).astype(np.uint64)), 0), starts
        )
        for q in range((N + 63) // 64)
    ]
    words = np.stack(words, 1).astype(np.uint64)  # (points, words)
    pairs = float((m * (m - 1) // 2).sum())
    best_time = 1.3 * pairs * 6 * c * _T_GATHER + 3 * c * O * _T_GATHER + 3 * N * _T_CALL
    best = None
    track = int(np.median(m))
    first, last, median = img_p[starts], np.maximum.reduceat(img_p, starts), img_p[starts + m // 2]
    # two orders: by (first, last) image suits bands of neighbouring views; by the median image
    # first, a point also seen from a few far views (wide-baseline or loop matches) still sits
    # beside the points of its neighbourhood
    widths = sorted({min(N, int(f * track)) for f in (1.25, 1.5, 2, 3)} - {N})

    def ordered(sel: np.ndarray, sort_keys: tuple) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Points ``sel`` (indices into ``used``) in chunking order, the run length of each
        distinct image mask along it and the masks as ints."""
        order = sel[np.lexsort((*words[sel].T, *(k[sel] for k in sort_keys)))]
        wo = words[order]  # points with the same images become neighbours
        new = np.r_[True, (wo[1:] != wo[:-1]).any(1)]
        masks = [int.from_bytes(row.tobytes(), "little") for row in wo[new]]
        return order, np.diff(np.r_[np.flatnonzero(new), order.shape[0]]), masks

    everyone = np.arange(used.shape[0])
    candidates: list = [None]  # one chunk of every image, then greedy chunks in two orders
    for sort_keys in ((last, first), (last, first, median)):
        whole = ordered(everyone, sort_keys)
        for width in widths:
            candidates.append([(whole, width)])
            wide = m > width  # points seen in more images than a chunk may span
            if wide.any() and not wide.all():
                parts = (ordered(np.flatnonzero(~wide), sort_keys), ordered(np.flatnonzero(wide), sort_keys))
                candidates.append([(parts[0], width), (parts[1], N)])
    for cand in candidates:
        if cand is None:
            ids, w, K = np.zeros(1, np.int64), np.array([N]), np.array([used.shape[0]])
        else:
            ids_, w_, K_, orders, runs_ = [], [], [], [], []
            for (order, runs, masks), width in cand:
                i, wq, Kq = _greedy_chunks(masks, runs, width)
                ids_.append(i + sum(x.shape[0] for x in w_))
                w_.append(wq)
                K_.append(Kq)
                orders.append(order)
                runs_.append(runs)
            ids, w, K = np.concatenate(ids_), np.concatenate(w_), np.concatenate(K_)
            order, runs = np.concatenate(orders), np.concatenate(runs_)
        cols = w * c + extra
        size = int((3 * K * cols).sum())
        # split products (``_column_parts``): (q + 1) / (2 q) of the flops and outputs
        q = np.clip((w + extra // 6) // _SPLIT_BLOCKS, 1, 4) if c == 6 else np.ones_like(w)
        frac = (q + 1) / (2.0 * q)
        outputs = float((cols**2 * frac).sum())
        t = float((2.0 * cols**2 * 3 * K * frac).sum()) * _T_FLOP
        t += float((q * (q + 1) / 2).sum()) * _T_CHUNK + outputs * _T_ADD
        t += 3 * c * O * _T_SCATTER
        if size <= _DENSE_MAX and outputs <= _DENSE_MAX and t < best_time:
            best_time = t
            best = np.zeros(P, np.int64)
            if cand is not None:
                best[used[order]] = np.repeat(ids, runs)
    return best


def _dense_chunks(
    img: np.ndarray, pt: np.ndarray, chunk_of_point: np.ndarray, vmap: np.ndarray, n: int, shared_k: int
):
    """Index structures of the dense Schur assembly for a chunking of the points.

    vmap: (N, c) true variable of each image's virtual camera-side variables; n: number of true
    variables; shared_k: 0, or the number k of free intrinsics when all images share one camera.
    A chunk's dense matrix has 3 rows per point (its K points) and one block of ``b`` columns per
    image its points are seen in: ``b = c`` (pose and the image's virtual intrinsics), or with a
    shared camera ``b = 6`` (pose) plus ``e = ceil(k / 6)`` blocks of 6 for the camera's
    intrinsics, whose rows hold each point's terms summed over its observations (the intrinsic
    part of the point's row of E Hd^-1/2, which is the same for every image of one camera). The
    chunk matrix is stored row-major in one flat buffer, a multiple of ``b`` long, as rows of
    ``b``. Returns (rows (3 O,), point_rows (3 U e,), used (U,), num_rows, chunks, targets):
    ``rows[3 o + r]`` is the buffer row of row r of observation o's block, ``point_rows`` those of
    the intrinsic blocks of the used points ``used`` (3 rows, e blocks each); chunks are (first
    flat entry, rows, columns, products): each product (a0, a1, b0, b1, m0) of the column ranges
    [a0, a1) and [b0, b1) of the chunk matrix (``_column_parts``) is stored at ``m0`` of one flat
    output, whose entries ``targets`` adds into the flattened (n, n) system (several entries may add
    into one, e.g. shared intrinsics; padding columns add into entry n n, past it)."""
    N, c = vmap.shape
    b = 6 if shared_k else c
    e = -(-shared_k // 6)
    ch = chunk_of_point[pt]  # (O,)
    keys = np.unique(ch * N + img)
    kc = keys // N
    chunk_ids = np.unique(kc)
    starts = np.searchsorted(kc, chunk_ids)
    w = np.diff(np.r_[starts, keys.shape[0]])
    wb = w + e  # column blocks of each chunk
    li = np.searchsorted(keys, ch * N + img) - starts[np.searchsorted(chunk_ids, ch)]  # local image
    used = np.unique(pt)
    order = used[np.lexsort((used, chunk_of_point[used]))]  # points by chunk, then id
    cj = np.searchsorted(chunk_ids, chunk_of_point[order])
    K = np.bincount(cj, minlength=chunk_ids.shape[0])
    rank = np.empty(int(pt.max()) + 1, np.int64)
    rank[order] = np.arange(order.shape[0]) - np.repeat(np.cumsum(K) - K, K)  # local point
    offsets = np.r_[0, np.cumsum(3 * K * wb)]  # in rows of b
    j = np.searchsorted(chunk_ids, ch)
    rows = (
        offsets[j][:, None] + (rank[pt][:, None] * 3 + np.arange(3)) * wb[j][:, None] + li[:, None]
    )  # (O, 3)
    jp = np.searchsorted(chunk_ids, chunk_of_point[used])
    point_rows = (
        offsets[jp][:, None, None]
        + (rank[used][:, None, None] * 3 + np.arange(3)[:, None]) * wb[jp][:, None, None]
        + w[jp][:, None, None]
        + np.arange(e)
    )  # (U, 3, e)
    pad = n * n  # padding columns: any product with them lands at or past entry n n (clamped there)
    intr = np.where(np.arange(6 * e) < shared_k, 6 * N + np.arange(6 * e), pad)
    monotone = b == 6  # the true variables rise along the columns (poses by image, then intrinsics)
    chunks, targets, m0 = [], [], 0
    for q in range(chunk_ids.shape[0]):
        images = keys[starts[q] : starts[q] + w[q]] % N
        var = vmap[images][:, :b].ravel()  # true variable of each column of the chunk
        if e:
            var = np.concatenate([var, intr])
        # the product is symmetric and Cholesky reads the lower triangle only: with rising
        # variables, the column parts' products P_i^T P_j for i >= j are all that is needed
        parts = _column_parts(int(wb[q]), monotone)
        products = []
        for i in range(len(parts) - 1):
            for j in range(i + 1):
                a, bb = var[parts[i] * b : parts[i + 1] * b], var[parts[j] * b : parts[j + 1] * b]
                t = np.minimum(a[:, None] * n + bb[None, :], pad)
                targets.append(t.ravel())
                products.append((parts[i] * b, parts[i + 1] * b, parts[j] * b, parts[j + 1] * b, m0))
                m0 += t.size
        chunks.append((int(offsets[q]) * b, int(3 * K[q]), int(wb[q]) * b, tuple(products)))
    return rows.reshape(-1), point_rows.reshape(-1), used, int(offsets[-1]), chunks, np.concatenate(targets)


_SPLIT_BLOCKS = 8  # column blocks per part when a chunk's product is split into its lower triangle


def _column_parts(blocks: int, monotone: bool) -> list[int]:
    """Block boundaries of the q column parts of a chunk (q = 1 unless the variables rise along the
    columns): its product costs ``(q + 1) / (2 q)`` of the full one."""
    q = min(4, max(1, blocks // _SPLIT_BLOCKS)) if monotone else 1
    return [(i * blocks + q // 2) // q for i in range(q + 1)]


@dataclass
class _Problem:
    """Index structures of one adjustment (tensors on the solve device).

    Observations are reordered by (image, point) so that each image's are contiguous; the
    camera-side variables of an observation are the ``c = 6 + k`` "virtual" variables of its
    image (pose, then its camera's free intrinsics), folded onto the true variables
    ``[poses (6 N), intrinsics (k C)]`` by ``vmap``."""

    img: torch.Tensor  # (O,) compact image index of each active observation
    cam: torch.Tensor  # (O,) compact camera index
    pt: torch.Tensor  # (O,) point index
    uv: torch.Tensor  # (2, O) observed pixels, observation-last like every per-observation tensor
    w: torch.Tensor  # (O,) confidence weights
    A: torch.Tensor  # (k, 8) free-intrinsics map
    intr_cols: tuple[tuple[int, ...], ...]  # the OpenCV params each free intrinsic moves (rows of A)
    N: int
    C: int
    P: int
    pose_free: torch.Tensor  # (N, 6) bool
    intr_free: torch.Tensor  # (C, k) bool
    pt_free: torch.Tensor  # (P,) bool (points with observations, unless fix_points)
    by_point: torch.Tensor  # (P, O) sparse CSR 0/1: sums over the observations of each point
    vmap: torch.Tensor  # (N c,) true variable of each virtual camera-side variable
    fold: bool  # vmap is not the identity (intrinsics are refined)
    # (N c c,) where each entry of an image's own (c, c) block adds in the flat (n, n) system
    own_targets: torch.Tensor
    held: torch.Tensor  # indices of the held true camera-side variables (pose_free / intr_free False)
    img_counts: list[int]  # (N,) number of observations of each image (they are contiguous)
    # the projection has k1, k2, (p1, p2) terms: the model has them or they are non-zero
    terms: tuple[bool, bool, bool]
    # pairs of observations of one point in two images (oriented img[a] < img[b]), in buckets of
    # image-pair blocks of similar size: (first observations (u, m), second observations (u, m),
    # padded with O; where the entries of each (u, c, c) block product and of its transpose add in
    # the flat (n, n) system (u c c,) each)
    pp_buckets: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]
    # or, when cheaper (``_plan_dense_chunks``), dense chunks instead of the pairs (pp_buckets
    # empty), see ``_dense_chunks``: the buffer row (3 O,) of each observation's three G rows
    # (observation-major); with one shared camera the rows (3 U e,) of the intrinsic blocks of the
    # used points (U,); the buffer of all chunks' matrices (zero outside those rows); per chunk
    # (first flat entry, rows, columns, its products (column ranges of both factors, offset in
    # dense_out)); the products as views (A^T, B, out) of the buffer and of dense_out; and where
    # each entry of dense_out adds in the flattened (n, n) system
    dense_rows: torch.Tensor | None = None
    dense_point_rows: torch.Tensor | None = None
    dense_points: torch.Tensor | None = None
    dense_buffer: torch.Tensor | None = None
    dense_chunks: list[tuple[int, int, int, tuple]] | None = None
    dense_products: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None = None
    dense_out: torch.Tensor | None = None
    dense_targets: torch.Tensor | None = None
    # buffers of the largest per-step tensors, made on first use and reused by every step: steps
    # then allocate little, so the C heap is not trimmed and faulted in again every iteration
    workspace: dict = field(default_factory=dict)


# The buffers of the last adjustment of each (device, dtype), kept for the next one when they are
# small: repeated adjustments (the rounds of ``refinement.refine``) then reuse memory that is
# already mapped instead of faulting fresh pages in (a few ms per call at 10 000 observations).
_workspace_cache: dict = {}
_WORKSPACE_KEEP_BYTES = 64 << 20


def _keep_workspace(prob: _Problem, device: torch.device, dtype: torch.dtype) -> None:
    size = sum(t.numel() * t.element_size() for t in prob.workspace.values())
    if size <= _WORKSPACE_KEEP_BYTES:
        _workspace_cache[(device, dtype)] = prob.workspace
    prob.workspace = {}


def _ws(prob: _Problem, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """A view of this shape of the problem's persistent buffer ``name`` (contents undefined). Uses
    of one name must not overlap in time: "gather" and "gather3" hold one per-observation
    gather at a time, "transposed" one observation-major copy."""
    size = int(np.prod(shape))
    buf = prob.workspace.get(name)
    if buf is None or buf.numel() < size:
        buf = prob.workspace[name] = torch.empty(size, dtype=like.dtype, device=like.device)
    return buf[:size].view(shape)


def _distortion_terms(model: CameraModel, params: np.ndarray) -> tuple[bool, bool, bool]:
    """Whether the projection needs its k1, k2 and (p1, p2) terms: the model has them (they may be
    refined) or the (C, 8) parameters hold non-zero values there."""
    model = CameraModel(model)
    k1 = model in (CameraModel.SIMPLE_RADIAL, CameraModel.RADIAL, CameraModel.OPENCV)
    k2 = model in (CameraModel.RADIAL, CameraModel.OPENCV)
    p = model == CameraModel.OPENCV
    nz = np.any(params[:, 4:8] != 0, axis=0)
    return bool(k1 or nz[0]), bool(k2 or nz[1]), bool(p or nz[2] or nz[3])


def _segment_matrix(group: np.ndarray, n: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(n, O) sparse CSR 0/1 matrix whose product with an (O, d) tensor sums rows by ``group``."""
    order = np.argsort(group, kind="stable")
    crow = np.r_[0, np.cumsum(np.bincount(group, minlength=n))]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "CSR support is in beta"
        return torch.sparse_csr_tensor(
            torch.as_tensor(crow, dtype=torch.long, device=device),
            torch.as_tensor(order, dtype=torch.long, device=device),
            torch.ones(group.shape[0], dtype=dtype, device=device),
            (n, group.shape[0]),
        )


def _build_problem(
    poses: Poses,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    tracks: Tracks,
    config: BAConfig,
    device: torch.device,
    dtype: torch.dtype,
) -> tuple[_Problem, np.ndarray, np.ndarray, np.ndarray]:
    """Returns the problem, the input index (O,) of each solver observation (in solver order),
    the active image ids (N,) and the active camera ids (C,)."""
    registered = np.asarray(poses.registered, bool)
    image_ids = np.asarray(tracks.image_ids, np.int64)
    active = registered[image_ids] & np.isfinite(tracks.uv).all(1)
    pt_all = np.asarray(tracks.point_ids, np.int64)
    obs = np.flatnonzero(active)
    obs = obs[np.lexsort((pt_all[obs], image_ids[obs]))]  # by image, then point
    img_full = image_ids[obs]
    images, img = np.unique(img_full, return_inverse=True)
    cam_full = np.asarray(camera_of_image, np.int64)[img_full]
    cams, cam = np.unique(cam_full, return_inverse=True)
    pt = pt_all[obs]
    N, C, P, O = images.shape[0], cams.shape[0], tracks.num_points, obs.shape[0]
    A = free_intrinsics(cameras.model, config)
    k = A.shape[0]
    c = 6 + k

    pose_free = np.full((N, 6), not config.fix_poses)
    const = np.isin(images, np.asarray(config.constant_images, np.int64))
    pose_free[const] = False
    if config.fix_gauge and not config.fix_poses and not config.fix_points and N >= 2 and const.sum() < 2:
        # The cost is invariant to a similarity of the world (7 DoF: rotation, translation, scale),
        # so the normal equations are singular along it. As COLMAP does, hold the first image's pose
        # (6 DoF) and, for the scale, one translation coordinate of the image whose centre is
        # farthest from it: scaling the world about the reference centre c0 by s maps
        # t_k + R_k c0 = R_k (c0 - c_k) to s times itself, so fixing its largest coordinate fixes s.
        ref = int(np.flatnonzero(const)[0]) if const.any() else 0
        pose_free[ref] = False
        R, t = poses.R[images], poses.t[images]
        centres = -np.einsum("nji,nj->ni", R, t)
        far = int(np.argmax(np.linalg.norm(centres - centres[ref], axis=1)))
        j = int(np.argmax(np.abs(R[far] @ (centres[ref] - centres[far]))))
        pose_free[far, 3 + j] = False
    intr_free = np.full((C, k), True)
    pt_free = np.bincount(pt, minlength=P) > 0
    if config.fix_points:
        pt_free[:] = False

    # virtual camera-side variables (image i, v) -> true variable index
    cam_of_img = np.zeros(N, np.int64)
    cam_of_img[img] = cam
    v = np.arange(c)
    vmap = np.where(v < 6, 6 * np.arange(N)[:, None] + v, 6 * N + k * cam_of_img[:, None] + v - 6)  # (N, c)
    n = 6 * N + k * C
    own_targets = vmap[:, :, None] * n + vmap[:, None, :]  # (N, c, c)

    # one shared camera with free intrinsics: the chunks carry the camera's intrinsics once (see
    # ``_dense_chunks``) instead of once per image
    shared_k = k if (C == 1 and k) else 0
    extra = 6 * -(-shared_k // 6)
    chunk_of_point = _plan_dense_chunks(img, pt, N, 6 if shared_k else c, extra) if O else None
    pp_buckets = []
    if chunk_of_point is None and O:
        # pairs of observations of the same point, oriented so that img[a] <= img[b]
        order = np.argsort(pt, kind="stable")
        a, b = _pairs_within_groups(order, pt[order])
        swap = img[a] > img[b]
        a, b = np.where(swap, b, a), np.where(swap, a, b)
        for bi, bj, ia, ib in _pair_buckets(a, b, img[a] * N + img[b], N, pad=O):
            va, vb = vmap[bi][:, :, None], vmap[bj][:, None, :]  # (u, c, 1), (u, 1, c)
            pp_buckets.append((ia, ib, (va * n + vb).ravel(), (vb * n + va).ravel()))

    def T(x, dt=torch.long):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dt, device=device)

    prob = _Problem(
        img=T(img),
        cam=T(cam),
        pt=T(pt),
        uv=T(tracks.uv[obs].T, dtype),
        w=T(tracks.confidence[obs], dtype),
        A=T(A, dtype),
        intr_cols=tuple(tuple(int(m) for m in np.flatnonzero(row)) for row in A),
        N=N,
        C=C,
        P=P,
        pose_free=T(pose_free, torch.bool),
        intr_free=T(intr_free, torch.bool),
        pt_free=T(pt_free, torch.bool),
        by_point=_segment_matrix(pt, P, device, dtype),
        vmap=T(vmap.reshape(-1)),
        fold=k > 0,
        own_targets=T(own_targets.reshape(-1)),
        held=T(np.flatnonzero(~np.r_[pose_free.reshape(-1), intr_free.reshape(-1)])),
        img_counts=np.bincount(img, minlength=N).tolist(),
        terms=_distortion_terms(cameras.model, cameras.params[cams]),
        pp_buckets=[tuple(T(x) for x in bucket) for bucket in pp_buckets],
        workspace=_workspace_cache.pop((device, dtype), {}),
    )
    like = prob.uv
    if chunk_of_point is not None:
        rows, point_rows, used, num_rows, chunks, targets = _dense_chunks(
            img, pt, chunk_of_point, vmap, n, shared_k
        )
        prob.dense_rows = T(rows)
        if shared_k:
            prob.dense_point_rows, prob.dense_points = T(point_rows), T(used)
        prob.dense_buffer = _ws(prob, "dense", (num_rows, 6 if shared_k else c), like).zero_()
        prob.dense_chunks = chunks
        prob.dense_out = _ws(prob, "dense_out", (targets.shape[0],), like)  # overwritten
        prob.dense_targets = T(targets)
        # the operands and outputs of every product are views of these two persistent buffers:
        # made once here, so each step's products are one call each
        flat, out = prob.dense_buffer.view(-1), prob.dense_out
        prob.dense_products = []
        for f0, rows, cols, products in chunks:
            Gd = flat[f0 : f0 + rows * cols].view(rows, cols)
            for a0, a1, b0, b1, m0 in products:
                o = out[m0 : m0 + (a1 - a0) * (b1 - b0)].view(a1 - a0, b1 - b0)
                prob.dense_products.append((Gd[:, a0:a1].T, Gd[:, b0:b1], o))
    return prob, obs, images, cams


# --------------------------------------------------------------------------------------------
# The solver (torch, on the device)


def _per_obs(x: torch.Tensor, index: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """(n, *s) per-image / per-camera / per-point values -> (prod(s), O) in observation layout
    (into ``out`` when given)."""
    table = x.reshape(x.shape[0], -1).T.contiguous()
    return (
        torch.index_select(table, 1, index) if out is None else torch.index_select(table, 1, index, out=out)
    )


def _sum_by(segments: torch.Tensor, x: torch.Tensor, buf: torch.Tensor | None = None) -> torch.Tensor:
    """(k, O) per-observation values summed by the (n, O) CSR 0/1 matrix ``segments``: (n, k).
    ``buf``: an (O, k) buffer for the transposed copy the sparse product reads."""
    return segments @ (x.T.contiguous() if buf is None else buf.copy_(x.T))


def _project(
    prob: _Problem, R, t, params, X, jacobians: bool, out: torch.Tensor | None = None
) -> torch.Tensor:
    """Residuals ``projected - observed`` (2, O), or with ``jacobians`` the (2, 4 + c, O) tensor:
    for the u and v rows of every observation the columns ``[point (3), residual (1), rotation
    update (3), translation (3), free intrinsics (k)]``. Observation-last ("structure of arrays")
    layout, so that every elementwise operation runs over O contiguous values; every column is
    written in place into one buffer. The derivatives are analytic (checked against autograd in the
    tests)."""
    O = prob.pt.shape[0]
    k = len(prob.intr_cols)
    Xo = _per_obs(X, prob.pt, _ws(prob, "gather3", (3, O), X))  # (3, O)
    Ro = _per_obs(R, prob.img, _ws(prob, "gather", (9, O), X)).view(
        3, 3, O
    )  # R[a, b] of each observation's image
    RX = Ro[:, 0] * Xo[0]
    RX.addcmul_(Ro[:, 1], Xo[1]).addcmul_(Ro[:, 2], Xo[2])
    Xc = RX.add_(_per_obs(t, prob.img)) if not jacobians else RX + _per_obs(t, prob.img)
    z = Xc[2]
    z = torch.where(z.abs() < 1e-12, 1e-12, z)
    iz = 1.0 / z
    x, y = Xc[0] * iz, Xc[1] * iz
    # one camera: its parameters broadcast as 0-d tensors, no per-observation copy
    cam_params = params[0] if prob.C == 1 else _per_obs(params, prob.cam)
    fx, fy, cx, cy, k1, k2, p1, p2 = cam_params.unbind(0)
    # distortion terms that are identically zero (by the camera model, see ``_Problem.terms``) are
    # left out: the same values with fewer passes over the observations
    has_k1, has_k2, has_p = prob.terms
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    if has_k2:
        radial = (k2 * r2).add_(k1).mul_(r2).add_(1.0)  # 1 + k1 r2 + k2 r2^2
    elif has_k1:
        radial = (k1 * r2).add_(1.0)
    else:
        radial = torch.ones_like(r2)
    xd, yd = x * radial, y * radial
    if has_p:
        xd += 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        yd += p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    if not jacobians:
        return torch.stack([fx * xd + cx, fy * yd + cy]) - prob.uv
    J = torch.empty(2, 10 + k, O, dtype=X.dtype, device=X.device) if out is None else out
    torch.sub(fx * xd + cx, prob.uv[0], out=J[0, 3])
    torch.sub(fy * yd + cy, prob.uv[1], out=J[1, 3])
    # d (xd, yd) / d (x, y) = [[dxx, dxy], [dxy, dyy]]
    if has_k2:
        dr = (4.0 * k2 * r2).add_(2.0 * k1)  # d radial / d r2, times 2
    else:
        dr = 2.0 * k1  # a 0-d tensor with one camera (broadcast), else per observation
    dxx, dxy, dyy = torch.addcmul(radial, xx, dr), xy * dr, torch.addcmul(radial, yy, dr)
    if has_p:
        dxx += 2.0 * p1 * y + 6.0 * p2 * x
        dxy += 2.0 * p1 * x + 2.0 * p2 * y
        dyy += 6.0 * p1 * y + 2.0 * p2 * x
    fxz, fyz = fx * iz, fy * iz
    # d pixel / d X_cam (= d pixel / d t), columns 7:10
    J_cam = J[:, 7:10]
    torch.mul(dxx, fxz, out=J_cam[0, 0])
    torch.mul(dxy, fxz, out=J_cam[0, 1])
    torch.mul(dxx * x + dxy * y, -fxz, out=J_cam[0, 2])
    torch.mul(dxy, fyz, out=J_cam[1, 0])
    torch.mul(dyy, fyz, out=J_cam[1, 1])
    torch.mul(dxy * x + dyy * y, -fyz, out=J_cam[1, 2])
    # d pixel / d X = J_cam R (columns 0:3)
    for r in range(2):
        out = J[r, :3]
        torch.mul(Ro[0], J_cam[r, 0], out=out)
        out.addcmul_(Ro[1], J_cam[r, 1]).addcmul_(Ro[2], J_cam[r, 2])
    # rotation update: d pixel / d w = -(J_cam [R X]_x) = (R X) x J_cam per row (columns 4:7)
    a0, a1, a2 = RX.unbind(0)
    for r in range(2):
        j0, j1, j2 = J_cam[r].unbind(0)
        torch.mul(a1, j2, out=J[r, 4]).addcmul_(a2, j1, value=-1.0)
        torch.mul(a2, j0, out=J[r, 5]).addcmul_(a0, j2, value=-1.0)
        torch.mul(a0, j1, out=J[r, 6]).addcmul_(a1, j0, value=-1.0)
    # d pixel / d OpenCV param m (u row, v row); None is an exact zero
    u8 = (
        lambda: xd,
        None,
        lambda: None,
        None,
        lambda: fx * x * r2,
        lambda: fx * x * r2 * r2,
        lambda: fx * 2.0 * xy,
        lambda: fx * (r2 + 2.0 * xx),
    )
    v8 = (
        None,
        lambda: yd,
        None,
        lambda: None,
        lambda: fy * y * r2,
        lambda: fy * y * r2 * r2,
        lambda: fy * (r2 + 2.0 * yy),
        lambda: fy * 2.0 * xy,
    )
    for r, row in enumerate((u8, v8)):
        for j, ms in enumerate(prob.intr_cols):
            out = J[r, 10 + j]
            terms = [row[m]() for m in ms if row[m] is not None]  # None: d pixel / d principal point = 1
            if not terms:
                out.zero_()
            for q, term in enumerate(terms):
                if q == 0:
                    out.copy_(term) if term is not None else out.fill_(1.0)
                else:
                    out.add_(term if term is not None else 1.0)
    return J


def _cost(prob: _Problem, r: torch.Tensor, config: BAConfig, near: torch.Tensor | bool = False):
    """Cost of the (2, O) residuals and the (4, O) weights ``[w rho', W00, W01, W11]``: ``w rho'``
    weighs the residual in the gradient, ``W`` (symmetric 2x2 per observation) the Jacobian in the
    Hessian (module docstring). ``near`` (a 0-d bool tensor or bool): the solve is near its minimum,
    so the outliers get the curvature term too (at most half of it)."""
    r00, r11 = r[0] * r[0], r[1] * r[1]
    s = r00 + r11
    a = config.loss_scale_px
    rho, d1 = robust_loss(s, config.loss, a)
    wt = torch.empty((4,) + s.shape, dtype=s.dtype, device=s.device)
    wd1 = torch.mul(prob.w, d1, out=wt[0])
    if config.robust_curvature > 0 and config.loss in ("soft_l1", "cauchy"):
        d2 = _robust_curvature(d1, config.loss, a).mul_(prob.w)
        beta = config.robust_curvature
        outer = torch.where(torch.as_tensor(near, device=s.device), 2.0 * min(beta, 0.5), 0.0)
        wb = d2.mul_(torch.where(s < a * a, 2.0 * beta, outer))
        torch.addcmul(wd1, wb, r00, out=wt[1])
        torch.mul(wb, r[0], out=wt[2]).mul_(r[1])
        torch.addcmul(wd1, wb, r11, out=wt[3])
    else:
        wt[1], wt[2], wt[3] = wd1, 0.0, wd1
    return 0.5 * torch.dot(prob.w, rho), wt


def _weigh(W: torch.Tensor, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``W x`` per observation into ``out``: W (3, O) symmetric [W00, W01, W11], x (2, ..., O)."""
    torch.mul(x[0], W[0], out=out[0]).addcmul_(x[1], W[1])
    torch.mul(x[0], W[1], out=out[1]).addcmul_(x[1], W[2])
    return out


def _zeros(*shape, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros(shape, dtype=like.dtype, device=like.device)


def _take(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for a 1-D or 2-D index into dim 0 (index_select: much faster on the CPU)."""
    return torch.index_select(x, 0, index.reshape(-1)).reshape(index.shape + x.shape[1:])


def _solve_step(prob: _Problem, J: torch.Tensor, wt: torch.Tensor, mu: torch.Tensor):
    """One damped Gauss-Newton step by the Schur complement over points.

    J: (2, 4 + c, O) from ``_project``; wt: (4, O) weights from ``_cost``; ``mu`` the LM damping
    (1 / trust radius), a 0-d tensor. Returns (d_pose (N, 6), d_intr (C, k), d_pt (P, 3),
    gradient max-norm, model cost decrease, ok flag)."""
    N, C, P, k = prob.N, prob.C, prob.P, prob.A.shape[0]
    c = 6 + k
    O = J.shape[2]
    n = 6 * N + k * C
    # weighted [J_pt (3), r (1), u (1, below), J_c (c)]: u is filled once the points are factored
    WJ = _ws(prob, "WJ", (2, 5 + c, O), J)
    W = wt[1:]
    _weigh(W, J[:, :3], WJ[:, :3])
    torch.mul(J[:, 3], wt[0], out=WJ[:, 3])  # the gradient's residual weight, w rho'
    _weigh(W, J[:, 4:], WJ[:, 5:])
    Jp, Jc = J[:, :3], J[:, 4:]
    ptf = prob.pt_free.to(J.dtype)
    fm = torch.cat([prob.pose_free.reshape(-1), prob.intr_free.reshape(-1)]).to(J.dtype)

    # per observation  J_pt^T W [J_pt, r]  (3, 4, O), summed per point: H_pp and g_p
    T = torch.mul(Jp[0, :, None], WJ[0, None, :4], out=_ws(prob, "T", (3, 4, O), J))
    T.addcmul_(Jp[1, :, None], WJ[1, None, :4])
    Tp = _sum_by(prob.by_point, T.reshape(12, O), _ws(prob, "transposed", (O, 12), J)).reshape(P, 3, 4)
    Hpp, gp = Tp[:, :, :3], Tp[:, :, 3] * ptf[:, None]

    # held points get an identity block and are not eliminated (their step is exactly 0)
    eye3 = torch.eye(3, dtype=J.dtype, device=J.device)
    # LM damping of cameras and points: mu * clamp(diag(J^T W J), 1e-6, 1e32), as Ceres does
    D_p = mu * torch.diagonal(Hpp, dim1=-2, dim2=-1).clamp(1e-6, 1e32)  # (P, 3)
    Hd = Hpp + torch.diag_embed(D_p)
    # Hd = L L^T: with G = L^-1 E^T per observation (3, c, O), where E^T = J_pt^T W J_c is the
    # camera-point coupling, the point terms of the reduced system E Hd^-1 E^T are G_a^T G_b (one
    # factor for both sides of every product); G = (L^-1 J_pt^T) (W J_c), the small factor first
    Linv = _cholesky_inverse_factor3(torch.where(prob.pt_free[:, None, None], Hd, eye3)) * ptf[:, None, None]
    Hinv = Linv.transpose(1, 2) @ Linv
    Linv_o = _per_obs(Linv, prob.pt, _ws(prob, "gather", (9, O), J)).view(3, 3, O)
    LJ = torch.mul(Linv_o[:, 0, None], Jp[:, 0])  # (3, 2, O)
    LJ.addcmul_(Linv_o[:, 1, None], Jp[:, 1]).addcmul_(Linv_o[:, 2, None], Jp[:, 2])
    G = torch.mul(LJ[:, 0, None], WJ[0, None, 5:], out=_ws(prob, "G", (3, c, O), J))
    G.addcmul_(LJ[:, 1, None], WJ[1, None, 5:])
    # the point part of the reduced right-hand side, E Hd^-1 g_p = sum_o J_c^T W u_o per image, with
    # u_o = J_pt Hd^-1 g_p (2,) per observation: one more column of the per-image products below
    h_o = _per_obs((Hinv @ gp[..., None])[..., 0], prob.pt, _ws(prob, "gather3", (3, O), J))  # (3, O)
    u = torch.mul(Jp[:, 0], h_o[0]).addcmul_(Jp[:, 1], h_o[1]).addcmul_(Jp[:, 2], h_o[2])  # (2, O)
    _weigh(W, u, WJ[:, 4])

    # each image's own block (its observations are contiguous): D1 = J_c^T W [r, u, J_c] (the
    # gradient, E Hd^-1 g_p and the camera Hessian) and, unless the dense chunks hold them,
    # D2 = sum_o G_o^T G_o
    # (one batched product of the u and v rows per image, over views from one split)
    D1r = torch.empty(N, 2, c, 2 + c, dtype=J.dtype, device=J.device)
    for i, (a, b) in enumerate(zip(Jc.split(prob.img_counts, 2), WJ[:, 3:].split(prob.img_counts, 2))):
        torch.bmm(a, b.transpose(1, 2), out=D1r[i])
    D1 = D1r.sum(1)
    dense = prob.dense_chunks is not None
    if not dense:
        D2r = torch.empty(N, 3, c, c, dtype=J.dtype, device=J.device)
        for i, a in enumerate(G.split(prob.img_counts, 2)):
            torch.bmm(a, a.transpose(1, 2), out=D2r[i])
        D2 = D2r.sum(1)
    g_img, H_img = D1[:, :, 0], D1[:, :, 2:]
    diag_img = torch.diagonal(H_img, dim1=-2, dim2=-1)
    rhs_img = D1[:, :, 1] - g_img
    if prob.fold:
        diag_c = _zeros(n, like=J).index_add_(0, prob.vmap, diag_img.reshape(-1))
        g_c = _zeros(n, like=J).index_add_(0, prob.vmap, g_img.reshape(-1))
        rhs = _zeros(n, like=J).index_add_(0, prob.vmap, rhs_img.reshape(-1))
    else:
        diag_c, g_c, rhs = diag_img.reshape(-1), g_img.reshape(-1), rhs_img.reshape(-1)
    # gradients of held parameters are zeroed, so the gradient test and the step ignore them
    gmax = torch.maximum((g_c * fm).abs().max(), gp.abs().max())

    # reduced camera system  S = H_cc - E Hpp^-1 E^T,  rhs = b_c - E Hpp^-1 b_p  over the true
    # variables, assembled flat: every image block adds where its virtual variables map (``vmap``)
    S = _zeros(n * n + 1, like=J)  # the last entry collects the chunks' padding
    S.index_add_(0, prob.own_targets, (H_img if dense else H_img - D2).reshape(-1))
    if dense:  # - sum over each chunk's points of G_a^T G_b for all its image pairs: one GEMM each
        buf, out = prob.dense_buffer, prob.dense_out
        b = buf.shape[1]  # c, or 6 (poses) with one shared camera
        Gt = _ws(prob, "transposed", (O, 3, b), J).copy_(G[:, :b].permute(2, 0, 1))  # observation-major rows
        buf.index_copy_(0, prob.dense_rows, Gt.view(3 * O, b))
        if prob.dense_point_rows is not None:  # the camera's intrinsic terms summed per point
            Gi = _sum_by(
                prob.by_point, G[:, 6:].reshape(3 * k, O), _ws(prob, "transposed", (O, 3 * k), J)
            ).view(P, 3, k)
            Gi_pad = _zeros(prob.dense_points.shape[0], 3, 6 * -(-k // 6), like=J)  # blocks of 6
            Gi_pad[:, :, :k] = Gi.index_select(0, prob.dense_points)
            buf.index_copy_(0, prob.dense_point_rows, Gi_pad.reshape(-1, b))
        for a, b_, o in prob.dense_products:
            torch.mm(a, b_, out=o)
        S.index_add_(0, prob.dense_targets, out, alpha=-1.0)
    if prob.pp_buckets:  # blocks of image pairs: - sum G_a^T G_b, gathered per observation pair
        G_pad = _zeros(O + 1, 3, c, like=J)
        G_pad[:O] = G.permute(2, 0, 1)
    for ia, ib, t_ab, t_ba in prob.pp_buckets:
        u_, m = ia.shape
        B = _take(G_pad, ia).reshape(u_, 3 * m, c).transpose(1, 2) @ _take(G_pad, ib).reshape(u_, 3 * m, c)
        S.index_add_(0, t_ab, B.reshape(-1), alpha=-1.0).index_add_(0, t_ba, B.reshape(-1), alpha=-1.0)
    S = S[: n * n].view(n, n)
    # LM damping on the diagonal: mu * clamp(diag(J^T W J), 1e-6, 1e32), as Ceres does
    D_c = mu * diag_c.clamp(1e-6, 1e32)
    S.diagonal().add_(D_c)
    # held camera-side parameters: zero row and column, unit diagonal -> exactly zero step
    S.index_fill_(0, prob.held, 0.0).index_fill_(1, prob.held, 0.0)
    S[prob.held, prob.held] = 1.0
    L, info = torch.linalg.cholesky_ex(S)  # reads the lower triangle only
    dc = torch.cholesky_solve((rhs * fm)[:, None], L)[:, 0] * fm
    d_pose = dc[: 6 * N].reshape(N, 6)
    d_intr = dc[6 * N :].reshape(C, k)
    # back-substitution: d_p = Hpp^-1 (b_p - E^T d_c), b_p = -g_p, with E^T d_c = J_pt^T W (J_c d_c)
    dc_o = _per_obs(
        (dc[prob.vmap] if prob.fold else dc).reshape(N, c), prob.img, _ws(prob, "gather", (c, O), J)
    )
    Jcd = Jc[:, 0] * dc_o[0]  # (2, O)
    for v in range(1, c):
        Jcd.addcmul_(Jc[:, v], dc_o[v])
    Jcd = _weigh(W, Jcd, torch.empty_like(Jcd))
    Etd = torch.mul(Jp[0], Jcd[0]).addcmul_(Jp[1], Jcd[1])  # (3, O)
    d_pt = (Hinv @ (-gp - _sum_by(prob.by_point, Etd, _ws(prob, "transposed", (O, 3), J)))[..., None])[..., 0]

    # model decrease of the undamped quadratic, -g^T d - 0.5 d^T H d; the step solves the damped
    # system (H + D) d = -g exactly (Schur complement and back-substitution), so it equals
    # 0.5 (d^T D d - g^T d) with D the diagonal damping of cameras and points (no per-observation pass)
    dDd = (D_c * dc * dc).sum() + (D_p * d_pt * d_pt).sum()
    gd = (g_c * dc).sum() + (gp * d_pt).sum()
    model_decrease = 0.5 * (dDd - gd)
    ok = (info == 0) & torch.isfinite(dc).all() & torch.isfinite(d_pt).all()
    return d_pose, d_intr, d_pt, gmax, model_decrease, ok


def _apply(prob: _Problem, R, t, params, X, d_pose, d_intr, d_pt):
    R_new = _so3_exp(d_pose[:, :3]) @ R
    t_new = t + d_pose[:, 3:]
    params_new = params + d_intr @ prob.A
    return R_new, t_new, params_new, X + d_pt


def bundle_adjust(
    poses: Poses,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    points: np.ndarray,
    tracks: Tracks,
    config: BAConfig = BAConfig(),
) -> BAResult:
    """Jointly refine poses, intrinsics and points by minimising the robust reprojection cost.

    poses: N images (cam_from_world); unregistered images and their observations are ignored.
    cameras: C cameras; camera_of_image (N,) int camera of each image; points (P, 3) world points;
    tracks: O observations of the P points. Returns new values (inputs are not modified).
    Points seen in a single registered image are kept (damped, poorly constrained in depth) as Ceres
    does; ``refinement.refine`` drops them.
    """
    if config.loss not in _LOSSES:
        raise ValueError(f"BAConfig.loss must be one of {_LOSSES}, got {config.loss!r}")
    if not 0.0 <= config.robust_curvature <= 1.0:
        raise ValueError(f"BAConfig.robust_curvature must be in [0, 1], got {config.robust_curvature}")
    if points.shape != (tracks.num_points, 3):
        raise ValueError(f"points must be ({tracks.num_points}, 3) to match tracks, got {points.shape}")
    dtype = {"float64": torch.float64, "float32": torch.float32}[config.dtype]
    device = torch.device(config.device)
    with _threads(config.num_threads if device.type == "cpu" else 0):
        return _bundle_adjust(poses, cameras, camera_of_image, points, tracks, config, dtype, device)


def _select_on_host(device: torch.device) -> bool:
    """Whether the LM loop may read flags on the host every iteration (the CPU, where that costs
    nothing) rather than select between states on the device (accelerators, no sync per step)."""
    return device.type == "cpu"


@contextmanager
def _threads(num: int):
    """Run with ``num`` torch CPU threads (0: unchanged), restoring the previous count."""
    before = torch.get_num_threads()
    if num > 0 and num != before:
        torch.set_num_threads(num)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def _bundle_adjust(poses, cameras, camera_of_image, points, tracks, config, dtype, device) -> BAResult:
    prob, obs, images, cams = _build_problem(poses, cameras, camera_of_image, tracks, config, device, dtype)

    def T(x):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=device)

    R, t = T(poses.R[images]), T(poses.t[images])
    params, X = T(cameras.params[cams]), T(points)
    residuals = np.full((tracks.num_observations, 2), np.nan)
    if obs.shape[0] == 0:
        return BAResult(poses, cameras, np.array(points, np.float64), 0.0, 0.0, 0, residuals, True)

    on_host = _select_on_host(device)
    check_every = config.check_every or (1 if on_host else 10)
    # two Jacobian buffers: the current linearisation and the candidate's (swapped on acceptance)
    J_shape = (2, 10 + prob.A.shape[0], obs.shape[0])
    spare = _ws(prob, "J1", J_shape, X) if on_host else None
    Jr = _project(prob, R, t, params, X, jacobians=True, out=_ws(prob, "J0", J_shape, X))
    cost, wt = _cost(prob, Jr[:, 3], config)
    initial_cost = cost
    if not bool(torch.isfinite(cost)):
        # a NaN or infinite start (a point at infinity, a camera whose distortion overflows):
        # every step would be rejected and the shrinking trust region would end the loop looking
        # "converged"; report it unconverged, unchanged, for the caller to act on
        bad = ~torch.isfinite(Jr[:, 3]).all(0)
        log.warning(
            "bundle adjustment starts from a non-finite cost (%d of %d observations non-finite); nothing done",
            int(bad.sum()),
            bad.shape[0],
        )
        residuals[obs] = Jr[:, 3].T.double().cpu().numpy()
        _keep_workspace(prob, device, dtype)
        pts0 = np.array(points, np.float64)
        return BAResult(poses, cameras, pts0, float(initial_cost), float(initial_cost), 0, residuals, False)
    radius = torch.tensor(config.initial_trust_radius, dtype=dtype, device=device)
    factor = torch.tensor(2.0, dtype=dtype, device=device)
    done = torch.zeros((), dtype=torch.bool, device=device)
    converged = torch.zeros((), dtype=torch.bool, device=device)
    iterations = torch.zeros((), dtype=torch.long, device=device)
    ftol, ptol = config.function_tolerance, config.parameter_tolerance
    near = torch.zeros((), dtype=torch.bool, device=device)  # an accepted step changed the cost < 1 %
    for it in range(config.max_iterations):
        d_pose, d_intr, d_pt, gmax, model_dec, ok = _solve_step(prob, Jr, wt, 1.0 / radius)
        grad_conv = gmax <= config.gradient_tolerance
        x_norm = torch.sqrt((t * t).sum() + (params * params).sum() + (X * X).sum() + 3.0 * prob.N)
        d_norm = torch.sqrt((d_pose * d_pose).sum() + (d_intr * d_intr).sum() + (d_pt * d_pt).sum())
        step_conv = ok & (d_norm <= ptol * (x_norm + ptol))
        cand = _apply(prob, R, t, params, X, d_pose, d_intr, d_pt)
        # linearise at the candidate at once: an accepted step (most of them) then needs no second
        # projection; on the CPU a rejected one costs only this Jacobian, which is dropped
        J_new = _project(prob, *cand, jacobians=True, out=spare if on_host else None)
        new_cost, wt_new = _cost(prob, J_new[:, 3], config, near)
        gain = (cost - new_cost) / model_dec
        accept = ok & (model_dec > 0) & torch.isfinite(new_cost) & (gain > 1e-3) & ~done & ~grad_conv
        # trust-region update (Ceres / Nielsen)
        grown = radius / torch.clamp(1.0 - (2.0 * gain - 1.0) ** 3, min=1.0 / 3.0)
        radius = torch.where(accept, torch.clamp(grown, max=1e16), torch.where(done, radius, radius / factor))
        factor = torch.where(accept, torch.full_like(factor, 2.0), torch.where(done, factor, factor * 2.0))
        # Ceres' rule: the function tolerance is tested on every step computed, accepted or not
        # (a rejected step whose cost change is within it also ends the solve, at the current state)
        func_conv = ok & torch.isfinite(new_cost) & ~done & ((cost - new_cost).abs() <= ftol * cost)
        near = near | (accept & (cost - new_cost < _NEAR * cost))
        cost = torch.where(accept, new_cost, cost)
        iterations = iterations + (~done).long()
        newly = grad_conv | step_conv | func_conv | (radius < 1e-32)
        converged = converged | (newly & ~done)
        done = done | newly
        # keep the linearisation of the accepted point; on the CPU, where reading a flag costs
        # nothing, choose on the host instead of selecting every entry on the device
        if on_host:
            if bool(accept):
                R, t, params, X = cand
                Jr, wt, spare = J_new, wt_new, Jr
            else:
                spare = J_new
        else:
            R, t, params, X = (torch.where(accept, n, o) for n, o in zip(cand, (R, t, params, X)))
            Jr, wt = torch.where(accept, J_new, Jr), torch.where(accept, wt_new, wt)
        if (it + 1) % check_every == 0 and bool(done):
            break

    converged = converged & torch.isfinite(cost)  # a non-finite cost is never a converged solve
    r = Jr[:, 3]  # the residuals at the final state (Jr is always its linearisation)
    residuals[obs] = r.T.double().cpu().numpy()  # copied out: the buffers are kept for the next call
    _keep_workspace(prob, device, dtype)
    R_out, t_out = np.array(poses.R, np.float64), np.array(poses.t, np.float64)
    R_out[images], t_out[images] = R.double().cpu().numpy(), t.double().cpu().numpy()
    cam_params = np.array(cameras.params, np.float64)
    cam_params[cams] = params.double().cpu().numpy()
    pts = np.array(points, np.float64)
    pts = np.where(prob.pt_free.cpu().numpy()[:, None], X.double().cpu().numpy(), pts)
    return BAResult(
        poses=Poses(R_out, t_out, np.array(poses.registered, bool)),
        cameras=Cameras(cam_params, np.array(cameras.sizes), cameras.model),
        points=pts,
        initial_cost=float(initial_cost),
        final_cost=float(cost),
        iterations=int(iterations),
        residuals=residuals,
        converged=bool(converged),
    )

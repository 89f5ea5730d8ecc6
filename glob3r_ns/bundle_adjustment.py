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

The robust loss enters the normal equations by iteratively re-weighted least squares: each
residual and its Jacobian are scaled by ``sqrt(w_o rho'(s))``. This is exactly what Ceres' Triggs
corrector reduces to for these losses (their ``rho'' <= 0``), so the gradient is exact and the
Gauss-Newton Hessian is ``J^T diag(w rho') J``.

Parameters: poses are ``cam_from_world`` (``x_cam = R X + t``) with the local update
``R <- exp([dw]) R``, ``t <- t + dt``; intrinsics use the OpenCV layout ``[fx, fy, cx, cy, k1, k2,
p1, p2]`` and the free entries are chosen by ``CameraModel`` and the ``refine_*`` flags (a
single focal length moves ``fx`` and ``fy`` together); points are world coordinates.

Solver: Ceres' Levenberg-Marquardt trust region (diagonal damping ``diag(J^T J) / radius``,
clamped to [1e-6, 1e32], radius update by the gain ratio). Each step eliminates the points with
batched 3x3 inverses, assembles the reduced camera system densely (block sums over observation
pairs that share a point, with ``index_add_``) and solves it by Cholesky
(``torch.linalg.cholesky_ex``, no host sync); points are back-substituted. Step acceptance and
trust-region updates happen on the device with ``torch.where``; the host reads one flag every
``check_every`` iterations to stop early, and iterations after convergence are masked no-ops, so
the result does not depend on ``check_every``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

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
    function_tolerance: float = 1e-6
    """Stop when an accepted step changes the cost by less than this fraction (Ceres' function_tolerance)."""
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
    converged: a tolerance was met before ``max_iterations``.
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


def _inv3(M: torch.Tensor) -> torch.Tensor:
    """Batched inverse of (..., 3, 3) matrices by the adjugate (no pivoting, no sync)."""
    a, b, c = M[..., 0, 0], M[..., 0, 1], M[..., 0, 2]
    d, e, f = M[..., 1, 0], M[..., 1, 1], M[..., 1, 2]
    g, h, i = M[..., 2, 0], M[..., 2, 1], M[..., 2, 2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    adj = torch.stack(
        [A, c * h - b * i, b * f - c * e, B, a * i - c * g, c * d - a * f, C, b * g - a * h, a * e - b * d],
        -1,
    ).reshape(M.shape)
    return adj / det[..., None, None]


def project_with_jacobians(
    R: torch.Tensor,  # (O, 3, 3) cam_from_world rotation of each observation's image
    t: torch.Tensor,  # (O, 3)
    params: torch.Tensor,  # (O, 8) OpenCV intrinsics of each observation's camera
    X: torch.Tensor,  # (O, 3) world point of each observation
    jacobians: bool = True,
):
    """Pixels (O, 2) and, if asked, the analytic Jacobians of the pixels with respect to the
    rotation update ``dw`` (O, 2, 3), the translation (O, 2, 3), the 8 intrinsics (O, 2, 8) and
    the world point (O, 2, 3)."""
    RX = (R @ X[..., None])[..., 0]
    Xc = RX + t
    z = Xc[:, 2]
    z = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    iz = 1.0 / z
    x, y = Xc[:, 0] * iz, Xc[:, 1] * iz
    fx, fy, cx, cy, k1, k2, p1, p2 = params.unbind(-1)
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    uv = torch.stack([fx * xd + cx, fy * yd + cy], -1)
    if not jacobians:
        return uv
    dr = 2.0 * (k1 + 2.0 * k2 * r2)  # d radial / dx = x * dr
    dxx = radial + xx * dr + 2.0 * p1 * y + 6.0 * p2 * x
    dxy = xy * dr + 2.0 * p1 * x + 2.0 * p2 * y  # = d yd / dx as well
    dyy = radial + yy * dr + 6.0 * p1 * y + 2.0 * p2 * x
    ju = torch.stack([dxx * iz, dxy * iz, -(dxx * x + dxy * y) * iz], -1) * fx[:, None]
    jv = torch.stack([dxy * iz, dyy * iz, -(dxy * x + dyy * y) * iz], -1) * fy[:, None]
    J_cam = torch.stack([ju, jv], -2)  # (O, 2, 3) d uv / d X_cam
    J_rot = -(J_cam @ _skew(RX))  # X_cam = exp([dw]) R X + t  ->  d X_cam / d dw = -[R X]_x
    J_pt = J_cam @ R
    zero, one = torch.zeros_like(x), torch.ones_like(x)
    J8 = torch.stack(
        [
            torch.stack(
                [xd, zero, one, zero, fx * x * r2, fx * x * r2 * r2, fx * 2 * xy, fx * (r2 + 2 * xx)], -1
            ),
            torch.stack(
                [zero, yd, zero, one, fy * y * r2, fy * y * r2 * r2, fy * (r2 + 2 * yy), fy * 2 * xy], -1
            ),
        ],
        -2,
    )
    return uv, J_rot, J_cam, J8, J_pt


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


def _cross_groups(groups_a: np.ndarray, groups_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (a, b) with ``groups_a[a] == groups_b[b]`` (indices into each array)."""
    order_b = np.argsort(groups_b, kind="stable")
    gb = groups_b[order_b]
    lo = np.searchsorted(gb, groups_a, "left")
    cnt = np.searchsorted(gb, groups_a, "right") - lo
    a = np.repeat(np.arange(groups_a.shape[0]), cnt)
    within = np.arange(a.shape[0]) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    return a, order_b[np.repeat(lo, cnt) + within]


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


@dataclass
class _Problem:
    """Index structures of one adjustment (tensors on the solve device)."""

    img: torch.Tensor  # (O,) compact image index of each active observation
    cam: torch.Tensor  # (O,) compact camera index
    pt: torch.Tensor  # (O,) point index
    uv: torch.Tensor  # (O, 2)
    w: torch.Tensor  # (O,) confidence weights
    A: torch.Tensor  # (k, 8) free-intrinsics map
    N: int
    C: int
    P: int
    pose_free: torch.Tensor  # (N, 6) bool
    intr_free: torch.Tensor  # (C, k) bool
    pt_free: torch.Tensor  # (P,) bool (points with observations, unless fix_points)
    # pose-pose pairs (observations of one point in two images), oriented img[a] < img[b]
    # image pair blocks in buckets of similar size: (first images (u,), second images (u,),
    # observation indices of the pairs (u, m) for the first and second image, padded with O)
    pp_buckets: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]
    # (point, camera) groups: q_of_obs (O,), q_pt (Q,), q_cam (Q,)
    q_of_obs: torch.Tensor
    Q: int
    oq_o: torch.Tensor  # pose-intrinsic pairs (observation, group of the same point)
    oq_q: torch.Tensor
    oq_key: torch.Tensor  # index of the (image, camera) block
    pi_i: torch.Tensor
    pi_c: torch.Tensor
    jtj_pi_key: torch.Tensor  # (O,) (image, own camera) block of each observation
    qq_a: torch.Tensor  # intrinsic-intrinsic pairs of groups of the same point (ordered, with diagonal)
    qq_b: torch.Tensor
    qq_key: torch.Tensor
    ii_a: torch.Tensor
    ii_b: torch.Tensor


def _build_problem(
    poses: Poses,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    tracks: Tracks,
    config: BAConfig,
    device: torch.device,
    dtype: torch.dtype,
) -> tuple[_Problem, np.ndarray, np.ndarray, np.ndarray]:
    """Returns the problem, the active observation mask (O,), the active image ids (N,) and the
    active camera ids (C,)."""
    registered = np.asarray(poses.registered, bool)
    image_ids = np.asarray(tracks.image_ids, np.int64)
    active = registered[image_ids] & np.isfinite(tracks.uv).all(1)
    img_full = image_ids[active]
    images, img = np.unique(img_full, return_inverse=True)
    cam_full = np.asarray(camera_of_image, np.int64)[img_full]
    cams, cam = np.unique(cam_full, return_inverse=True)
    pt = np.asarray(tracks.point_ids, np.int64)[active]
    N, C, P = images.shape[0], cams.shape[0], tracks.num_points
    A = free_intrinsics(cameras.model, config)
    k = A.shape[0]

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

    # pose-pose pairs of observations of the same point, oriented so that img[a] < img[b]
    order = np.argsort(pt, kind="stable")
    a, b = _pairs_within_groups(order, pt[order])
    swap = img[a] > img[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    pp_buckets = _pair_buckets(a, b, img[a] * N + img[b], N, pad=img.shape[0])
    # (point, camera) groups and the pairs that couple poses and intrinsics
    groups, q_of_obs = np.unique(pt * C + cam, return_inverse=True)
    q_pt, q_cam = groups // C, groups % C
    oq_o, oq_q = _cross_groups(pt, q_pt)
    pi_keys = np.r_[img[oq_o] * C + q_cam[oq_q], img * C + cam]
    pi_blocks, pi_key = np.unique(pi_keys, return_inverse=True)
    qq_a, qq_b = _cross_groups(q_pt, q_pt)
    ii_blocks, qq_key = np.unique(q_cam[qq_a] * C + q_cam[qq_b], return_inverse=True)

    def T(x, dt=torch.long):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dt, device=device)

    prob = _Problem(
        img=T(img),
        cam=T(cam),
        pt=T(pt),
        uv=T(tracks.uv[active], dtype),
        w=T(tracks.confidence[active], dtype),
        A=T(A, dtype),
        N=N,
        C=C,
        P=P,
        pose_free=T(pose_free, torch.bool),
        intr_free=T(intr_free, torch.bool),
        pt_free=T(pt_free, torch.bool),
        pp_buckets=[tuple(T(x) for x in bucket) for bucket in pp_buckets],
        q_of_obs=T(q_of_obs),
        Q=int(groups.shape[0]),
        oq_o=T(oq_o),
        oq_q=T(oq_q),
        oq_key=T(pi_key[: oq_o.shape[0]]),
        pi_i=T(pi_blocks // C),
        pi_c=T(pi_blocks % C),
        jtj_pi_key=T(pi_key[oq_o.shape[0] :]),
        qq_a=T(qq_a),
        qq_b=T(qq_b),
        qq_key=T(qq_key),
        ii_a=T(ii_blocks // C),
        ii_b=T(ii_blocks % C),
    )
    return prob, active, images, cams


# --------------------------------------------------------------------------------------------
# The solver (torch, on the device)


def _residuals(prob: _Problem, R, t, params, X, jacobians: bool):
    out = project_with_jacobians(R[prob.img], t[prob.img], params[prob.cam], X[prob.pt], jacobians)
    if not jacobians:
        return out - prob.uv
    uv, J_rot, J_t, J8, J_pt = out
    J_pose = torch.cat([J_rot, J_t], -1)  # (O, 2, 6)
    J_intr = J8 @ prob.A.T  # (O, 2, k)
    return uv - prob.uv, J_pose, J_intr, J_pt


def _cost(prob: _Problem, r: torch.Tensor, config: BAConfig):
    rho, drho = robust_loss((r * r).sum(-1), config.loss, config.loss_scale_px)
    return 0.5 * (prob.w * rho).sum(), prob.w * drho


def _zeros(*shape, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros(shape, dtype=like.dtype, device=like.device)


def _solve_step(prob: _Problem, r, J_pose, J_intr, J_pt, wr, mu):
    """One damped Gauss-Newton step by the Schur complement over points.

    Returns (d_pose (N, 6), d_intr (C, k), d_pt (P, 3), gradient max-norm, model cost decrease,
    ok flag). ``mu`` is the LM damping (1 / trust radius), a 0-d tensor."""
    N, C, P, k = prob.N, prob.C, prob.P, prob.A.shape[0]
    c = 6 + k  # camera-side variables of one observation: pose, then its camera's intrinsics
    dev = r.device
    # all per-observation blocks of J^T W J and J^T W r at once, from the two residual rows
    J = torch.cat([J_pose, J_intr, J_pt], -1)  # (O, 2, c + 3)
    WJ = wr[:, None, None] * J
    Wr = wr[:, None] * r  # (O, 2)
    H_o = J[:, 0, :, None] * WJ[:, 0, None, :] + J[:, 1, :, None] * WJ[:, 1, None, :]  # (O, c+3, c+3)
    g_o = J[:, 0] * Wr[:, :1] + J[:, 1] * Wr[:, 1:]  # (O, c + 3)

    pf, itf, ptf = (m.to(r.dtype) for m in (prob.pose_free, prob.intr_free, prob.pt_free))
    Hpp = _zeros(P, 3, 3, like=r).index_add_(0, prob.pt, H_o[:, c:, c:])
    bp = -_zeros(P, 3, like=r).index_add_(0, prob.pt, g_o[:, c:]) * ptf[:, None]
    Hpose = _zeros(N, 6, 6, like=r).index_add_(0, prob.img, H_o[:, :6, :6])
    bpose = -_zeros(N, 6, like=r).index_add_(0, prob.img, g_o[:, :6]) * pf
    Hii = _zeros(C, k, k, like=r).index_add_(0, prob.cam, H_o[:, 6:c, 6:c])
    bi = -_zeros(C, k, like=r).index_add_(0, prob.cam, g_o[:, 6:c]) * itf
    # gradients of held parameters are zeroed above, so the gradient test and the step ignore them
    gmax = torch.cat([bp.abs().reshape(-1), bpose.abs().reshape(-1), bi.abs().reshape(-1)]).max()

    # LM damping on the diagonal: mu * clamp(diag(J^T W J), 1e-6, 1e32), as Ceres does
    def damp(H):
        d = torch.diagonal(H, dim1=-2, dim2=-1)
        return H + torch.diag_embed(mu * d.clamp(1e-6, 1e32))

    # held points get an identity block and are not eliminated (their step is exactly 0)
    eye3 = torch.eye(3, dtype=r.dtype, device=dev)
    Hinv = _inv3(torch.where(prob.pt_free[:, None, None], damp(Hpp), eye3)) * ptf[:, None, None]
    E = H_o[:, :c, c:]  # (O, c, 3) camera-point coupling
    F = E @ Hinv[prob.pt]  # (O, c, 3) = E Hpp^-1
    F_pose, E_pose = F[:, :6], E[:, :6]

    # reduced camera system  S = H_cc - E Hpp^-1 E^T,  rhs = b_c - E Hpp^-1 b_p
    ar = torch.arange(N, device=dev)
    S_pp = _zeros(N, 6, N, 6, like=r)
    S_pp[ar, :, ar, :] = damp(Hpose) - _zeros(N, 6, 6, like=r).index_add_(
        0, prob.img, F_pose @ E_pose.transpose(1, 2)
    )
    # off-diagonal pose blocks: sum over shared points of F_ip E_jp^T, one (6 x 3m)(3m x 6) product
    # per image pair (padding rows are zero)
    FT = torch.cat([F_pose.transpose(1, 2), _zeros(1, 3, 6, like=r)])  # (O + 1, 3, 6)
    ET = torch.cat([E_pose.transpose(1, 2), _zeros(1, 3, 6, like=r)])
    for bi_, bj_, ia, ib in prob.pp_buckets:
        u, m = ia.shape
        B = FT[ia].reshape(u, 3 * m, 6).transpose(1, 2) @ ET[ib].reshape(u, 3 * m, 6)
        S_pp[bi_, :, bj_, :] = -B
        S_pp[bj_, :, bi_, :] = -B.transpose(1, 2)
    Fb = (F @ bp[prob.pt][..., None])[..., 0]  # (O, c)
    rhs_pose = bpose - _zeros(N, 6, like=r).index_add_(0, prob.img, Fb[:, :6])
    S = S_pp.reshape(6 * N, 6 * N)
    rhs = rhs_pose.reshape(-1)
    free = prob.pose_free.reshape(-1)
    if k > 0:
        # per (point, camera) sums of the intrinsic couplings: G_q (Q, k, 3)
        G = _zeros(prob.Q, k, 3, like=r).index_add_(0, prob.q_of_obs, E[:, 6:])
        q_pt = torch.zeros(prob.Q, dtype=torch.long, device=dev).index_put_((prob.q_of_obs,), prob.pt)
        PI = _zeros(prob.pi_i.shape[0], 6, k, like=r)
        PI.index_add_(0, prob.jtj_pi_key, H_o[:, :6, 6:c])
        PI.index_add_(0, prob.oq_key, -torch.einsum("nij,nkj->nik", F_pose[prob.oq_o], G[prob.oq_q]))
        S_pi = _zeros(N, 6, C, k, like=r)
        S_pi[prob.pi_i, :, prob.pi_c, :] = PI
        GH = G @ Hinv[q_pt]  # (Q, k, 3)
        II = _zeros(prob.ii_a.shape[0], k, k, like=r).index_add_(
            0, prob.qq_key, -torch.einsum("nij,nkj->nik", GH[prob.qq_a], G[prob.qq_b])
        )
        S_ii = _zeros(C, k, C, k, like=r)
        S_ii[prob.ii_a, :, prob.ii_b, :] = II
        arc = torch.arange(C, device=dev)
        S_ii[arc, :, arc, :] = S_ii[arc, :, arc, :] + damp(Hii)
        rhs_i = bi - _zeros(C, k, like=r).index_add_(0, prob.cam, Fb[:, 6:])
        n_pose = 6 * N
        S_pi = S_pi.reshape(n_pose, C * k)
        S = torch.cat([torch.cat([S, S_pi], 1), torch.cat([S_pi.T, S_ii.reshape(C * k, C * k)], 1)], 0)
        rhs = torch.cat([rhs, rhs_i.reshape(-1)])
        free = torch.cat([free, prob.intr_free.reshape(-1)])

    # held camera-side parameters: zero row and column, unit diagonal -> exactly zero step
    fm = free.to(r.dtype)
    S = 0.5 * (S + S.T) * fm[:, None] * fm[None, :] + torch.diag(1.0 - fm)
    L, info = torch.linalg.cholesky_ex(S)
    dc = torch.cholesky_solve((rhs * fm)[:, None], L)[:, 0] * fm
    d_pose = dc[: 6 * N].reshape(N, 6)
    d_intr = dc[6 * N :].reshape(C, k)
    # back-substitution: d_p = Hpp^-1 (b_p - E^T d_c)
    dc_o = torch.cat([d_pose[prob.img], d_intr[prob.cam]], 1)  # (O, c)
    Etd = (dc_o[:, None, :] @ E)[:, 0]  # (O, 3)
    d_pt = (Hinv @ (bp - _zeros(P, 3, like=r).index_add_(0, prob.pt, Etd))[..., None])[..., 0]

    # model decrease of the undamped quadratic: -(J d)^T W r - 0.5 (J d)^T W (J d)
    Jd = (J @ torch.cat([dc_o, d_pt[prob.pt]], 1)[..., None])[..., 0]  # (O, 2)
    model_decrease = -(Jd * Wr).sum() - 0.5 * (wr[:, None] * Jd * Jd).sum()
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
    if points.shape != (tracks.num_points, 3):
        raise ValueError(f"points must be ({tracks.num_points}, 3) to match tracks, got {points.shape}")
    dtype = {"float64": torch.float64, "float32": torch.float32}[config.dtype]
    device = torch.device(config.device)
    prob, active, images, cams = _build_problem(
        poses, cameras, camera_of_image, tracks, config, device, dtype
    )

    def T(x):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=device)

    R, t = T(poses.R[images]), T(poses.t[images])
    params, X = T(cameras.params[cams]), T(points)
    residuals = np.full((tracks.num_observations, 2), np.nan)
    if active.sum() == 0:
        return BAResult(poses, cameras, np.array(points, np.float64), 0.0, 0.0, 0, residuals, True)

    check_every = config.check_every or (1 if device.type == "cpu" else 10)
    r, J_pose, J_intr, J_pt = _residuals(prob, R, t, params, X, True)
    cost, wr = _cost(prob, r, config)
    initial_cost = cost
    radius = torch.tensor(config.initial_trust_radius, dtype=dtype, device=device)
    factor = torch.tensor(2.0, dtype=dtype, device=device)
    done = torch.zeros((), dtype=torch.bool, device=device)
    converged = torch.zeros((), dtype=torch.bool, device=device)
    iterations = torch.zeros((), dtype=torch.long, device=device)
    ftol, ptol = config.function_tolerance, config.parameter_tolerance
    for it in range(config.max_iterations):
        d_pose, d_intr, d_pt, gmax, model_dec, ok = _solve_step(
            prob, r, J_pose, J_intr, J_pt, wr, 1.0 / radius
        )
        grad_conv = gmax <= config.gradient_tolerance
        x_norm = torch.sqrt((t * t).sum() + (params * params).sum() + (X * X).sum() + 3.0 * prob.N)
        d_norm = torch.sqrt((d_pose * d_pose).sum() + (d_intr * d_intr).sum() + (d_pt * d_pt).sum())
        step_conv = ok & (d_norm <= ptol * (x_norm + ptol))
        cand = _apply(prob, R, t, params, X, d_pose, d_intr, d_pt)
        new_cost, _ = _cost(prob, _residuals(prob, *cand, jacobians=False), config)
        gain = (cost - new_cost) / model_dec
        accept = ok & (model_dec > 0) & torch.isfinite(new_cost) & (gain > 1e-3) & ~done & ~grad_conv
        # trust-region update (Ceres / Nielsen)
        grown = radius / torch.clamp(1.0 - (2.0 * gain - 1.0) ** 3, min=1.0 / 3.0)
        radius = torch.where(accept, torch.clamp(grown, max=1e16), torch.where(done, radius, radius / factor))
        factor = torch.where(accept, torch.full_like(factor, 2.0), torch.where(done, factor, factor * 2.0))
        func_conv = accept & ((cost - new_cost).abs() <= ftol * cost)
        R, t, params, X = (torch.where(accept, n, o) for n, o in zip(cand, (R, t, params, X)))
        cost = torch.where(accept, new_cost, cost)
        iterations = iterations + (~done).long()
        newly = grad_conv | step_conv | func_conv | (radius < 1e-32)
        converged = converged | (newly & ~done)
        done = done | newly
        # re-linearise at the new point; on the CPU, where reading a flag costs nothing, skip it
        # after a rejected step (the state did not change)
        if it + 1 < config.max_iterations and (device.type != "cpu" or bool(accept)):
            r, J_pose, J_intr, J_pt = _residuals(prob, R, t, params, X, True)
            _, wr = _cost(prob, r, config)
        if (it + 1) % check_every == 0 and bool(done):
            break

    r = _residuals(prob, R, t, params, X, jacobians=False)
    residuals[active] = r.double().cpu().numpy()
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

"""Global positioning: camera centres and points from fixed rotations and multi-view tracks.

The paper's objective (sec. "Motion averaging"): with rotations ``R_i`` fixed, find camera
centres ``c_i``, points ``X_p`` and one depth ``d_o`` per observation o = (i, p) minimising

    sum_o  w_o rho( || X_p - (c_i + d_o u_o) ||^2 ),   u_o = R_i^T v_o,  d_o >= 1,

where ``v_o`` is the unit camera ray of the observed pixel (``geometry.pixels_to_rays``; pixel
centres at +0.5), ``w_o`` the track confidence and ``rho`` a robust kernel. The bound d >= 1
removes the trivial collapse (all centres and points at one spot) and fixes the scale, as
GLOMAP does with its scale variables; one camera centre is held at the origin (translation
gauge).

Solver: for fixed ``c, X`` the best depth is ``d_o = max(1, u_o . (X_p - c_i))``, so the depths
are eliminated in closed form and the remaining problem is convex and piecewise quadratic in
``(c, X)`` (for fixed weights). It is minimised by damped Newton steps on the exact Hessian of
the current piece (projector ``I - u u^T`` for free depths, ``I`` for depths at the bound) with
backtracking, and IRLS weights for the robust kernel on the angle-like residual ``|r_o| / d_o``:
first a Huber stage from the all-zero start (convex, so the start does not matter), then the
non-convex kernel (Cauchy). Points are eliminated by their 3x3 blocks (Schur complement),
leaving one sparse (or, for densely covisible cameras, dense) 3N x 3N camera system per step.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

from glob3r_ns.geometry import pixels_to_rays
from glob3r_ns.types import Cameras, Poses, Tracks

__all__ = ["PositioningConfig", "PositioningResult", "global_positioning"]

logger = logging.getLogger(__name__)

# above this fill ratio the reduced camera system is solved dense (every camera sees every area)
_DENSE_FILL = 0.25


@dataclass(frozen=True)
class PositioningConfig:
    """Settings of global positioning."""

    kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    """Robust kernel rho on the angle-like residual |X_p - c_i - d_o u_o| / d_o."""
    kernel_scale: float = 0.02
    """Kernel scale in radians of ray error (0.02 ~ 1.1 deg)."""
    initial_kernel: Literal["huber", "none"] = "huber"
    """Kernel of the first stage, from the all-zero start: Huber keeps that stage convex (one
    minimum) while already limiting gross outliers; the non-convex kernel follows."""
    initial_kernel_scale: float = 0.1
    """Scale of the first-stage kernel (radians of ray error)."""
    initial_iterations: int = 30
    """Iterations of the first stage."""
    robust_iterations: int = 50
    """Iterations with the kernel after the first stage."""
    tolerance: float = 1e-4
    """Stop a stage when the relative decrease of the cost falls below this."""
    inlier_threshold: float = 0.1
    """Observations with ray error above this (radians) or behind the camera are outliers."""
    min_observations_per_image: int = 4
    """Images with fewer usable observations are left unregistered (too few to place a centre)."""
    initial_damping: float = 1e-6
    """Damping added to the Hessian (relative to its mean diagonal); raised tenfold whenever a
    step fails to lower the cost. Keeps the scale direction and badly observed points solvable."""


@dataclass(frozen=True)
class PositioningResult:
    """Camera poses and points from global positioning.

    poses: cam_from_world with ``R`` the given rotations and ``t = -R c`` (registered images).
    points: (P, 3) world points (``P = tracks.num_points``); zero where ``point_mask`` is false.
    point_mask: (P,) bool, points seen by at least two registered images with inlier observations.
    inlier_observations: (O,) bool, observations consistent with the solution.
    depths: (O,) depth of each observation along its ray (0 for unused observations).
    iterations: Levenberg-Marquardt iterations run.
    """

    poses: Poses
    points: np.ndarray
    point_mask: np.ndarray
    inlier_observations: np.ndarray
    depths: np.ndarray
    iterations: int


def _usable_observations(
    tracks: Tracks, registered: np.ndarray, min_obs_per_image: int
) -> tuple[np.ndarray, np.ndarray]:
    """Mask (O,) of observations to solve with, and (N,) mask of images placed.

    Repeatedly drops observations of unregistered images, points seen by fewer than two of the
    kept images and images with too few observations; then keeps the largest part connected
    through shared points (disconnected parts have their own scale and translation).
    """
    N = registered.shape[0]
    use = registered[tracks.image_ids].copy()
    images = registered.copy()
    while True:
        before = int(use.sum())
        per_point = np.bincount(tracks.point_ids[use], minlength=tracks.num_points)
        use &= per_point[tracks.point_ids] >= 2
        images &= np.bincount(tracks.image_ids[use], minlength=N) >= min_obs_per_image
        use &= images[tracks.image_ids]
        if int(use.sum()) == before:
            break
    if not np.any(use):
        return use, np.zeros(N, dtype=bool)
    # bipartite graph images (0..N-1) + points (N..N+P-1)
    obs = np.flatnonzero(use)
    a, b = tracks.image_ids[obs], N + tracks.point_ids[obs]
    M = N + tracks.num_points
    graph = sp.csr_matrix((np.ones(obs.shape[0]), (a, b)), shape=(M, M))
    _, labels = connected_components(graph, directed=False)
    cam_labels = labels[:N][images]
    best = np.bincount(cam_labels).argmax()
    images = images & (labels[:N] == best)
    use &= images[tracks.image_ids]
    return use, images


def _kernel_weight(e: np.ndarray, kernel: str, scale: float) -> np.ndarray:
    if kernel == "none":
        return np.ones_like(e)
    if kernel == "cauchy":
        return 1.0 / (1.0 + (e / scale) ** 2)
    if kernel == "huber":
        return np.minimum(1.0, scale / np.maximum(e, 1e-300))
    raise ValueError(f"unknown kernel {kernel!r}; use 'cauchy', 'huber' or 'none'")


def _inv3(M: np.ndarray) -> np.ndarray:
    """Inverse of each (K, 3, 3) matrix by its adjugate (much faster than LAPACK for tiny blocks)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    g, h, i = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    adj = np.empty_like(M)
    adj[:, 0, 0], adj[:, 0, 1], adj[:, 0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    adj[:, 1, 0], adj[:, 1, 1], adj[:, 1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    adj[:, 2, 0], adj[:, 2, 1], adj[:, 2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * adj[:, 0, 0] + b * adj[:, 1, 0] + c * adj[:, 2, 0]
    return adj / det[:, None, None]


def _sum_blocks(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(O, ...) values summed per index in [0, n): returns (n, ...)."""
    flat = values.reshape(values.shape[0], -1)
    out = np.stack([np.bincount(index, flat[:, k], n) for k in range(flat.shape[1])], -1)
    return out.reshape((n,) + values.shape[1:])


class _Problem:
    """The depth-eliminated positioning problem over (c, X) for fixed observations and rays.

    Observations must be sorted by (camera, point); each (camera, point) pair occurs once.
    """

    def __init__(self, cam: np.ndarray, pt: np.ndarray, u: np.ndarray, nc: int, npt: int, gauge: int):
        self.cam, self.pt, self.u = cam, pt, u
        self.nc, self.npt, self.gauge = nc, npt, gauge
        self.uu = u[:, :, None] * u[:, None, :]
        # block-sparse layouts of the camera-point coupling: rows by camera, and rows by point
        self.cam_indptr = np.searchsorted(cam, np.arange(nc + 1))
        self.by_pt = np.argsort(pt, kind="stable")
        self.pt_indptr = np.searchsorted(pt[self.by_pt], np.arange(npt + 1))
        free = np.ones(nc, dtype=bool)
        free[gauge] = False
        self.free = np.repeat(free, 3)

    def residuals(self, c: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(O, 3) residuals X - c - d u, (O,) depths d >= 1, (O,) bool depth at the bound."""
        delta = X[self.pt] - c[self.cam]
        s = np.einsum("oi,oi->o", delta, self.u)
        clamped = s < 1.0
        d = np.where(clamped, 1.0, s)
        return delta - d[:, None] * self.u, d, clamped

    def step(
        self, c: np.ndarray, X: np.ndarray, w: np.ndarray, damping: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """LM step (dc, dX) for 0.5 sum w |r|^2 on the current piece; the gauge centre stays.

        Hessian blocks per observation: A_o = w_o (I - u u^T) (free depth) or w_o I (at the bound),
        entering H_pp, H_cc with + and H_cp with -; points are eliminated (Schur complement).
        """
        r, _, clamped = self.residuals(c, X)
        A = np.where(clamped[:, None, None], np.eye(3), np.eye(3) - self.uu) * w[:, None, None]
        g = w[:, None] * r  # gradient wrt delta = X_p - c_i
        Hpp = _sum_blocks(self.pt, A, self.npt)
        Hcc = _sum_blocks(self.cam, A, self.nc)
        gX = _sum_blocks(self.pt, g, self.npt)
        gc = -_sum_blocks(self.cam, g, self.nc)
        # Levenberg-Marquardt damping, relative to the mean diagonal of each block type
        mu_p = damping * max(float(np.mean(np.trace(Hpp, axis1=1, axis2=2))) / 3.0, 1e-300)
        mu_c = damping * max(float(np.mean(np.trace(Hcc, axis1=1, axis2=2))) / 3.0, 1e-300)
        Hpp_inv = _inv3(Hpp + mu_p * np.eye(3))
        T = -np.matmul(A, Hpp_inv[self.pt])  # blocks of H_cp H_pp^-1 at (cam_o, pt_o)
        shape_cp = (3 * self.nc, 3 * self.npt)
        Tm = sp.bsr_matrix((T, self.pt, self.cam_indptr), shape=shape_cp)
        Hpc = sp.bsr_matrix((-A[self.by_pt], self.cam[self.by_pt], self.pt_indptr), shape=shape_cp[::-1])
        coupling = (Tm @ Hpc).tocsr()
        rhs = -gc.reshape(-1) + Tm @ gX.reshape(-1)
        f = self.free
        dc = np.zeros(3 * self.nc)
        n = 3 * self.nc
        if coupling.nnz > _DENSE_FILL * n * n:  # densely coupled cameras: dense Cholesky-class solve
            S = _block_diag_dense(Hcc + mu_c * np.eye(3)) - coupling.toarray()
            dc[f] = np.linalg.solve(S[np.ix_(f, f)], rhs[f])
        else:  # sequences: banded-like sparse reduced system
            S = (sp.block_diag(list(Hcc + mu_c * np.eye(3)), format="csr") - coupling).tocsc()
            dc[f] = spla.spsolve(S[f][:, f], rhs[f])
        dc = dc.reshape(-1, 3)
        # H_pc dc per point: sum_o (-A_o) dc[cam_o]
        Hpc_dc = _sum_blocks(self.pt, -np.einsum("oij,oj->oi", A, dc[self.cam]), self.npt)
        dX = np.einsum("pij,pj->pi", Hpp_inv, -gX - Hpc_dc)
        return dc, dX


def _block_diag_dense(blocks: np.ndarray) -> np.ndarray:
    """(n, 3, 3) blocks -> (3n, 3n) dense block-diagonal matrix."""
    n = blocks.shape[0]
    out = np.zeros((n, 3, n, 3))
    out[np.arange(n), :, np.arange(n), :] = blocks
    return out.reshape(3 * n, 3 * n)


def global_positioning(
    rotations: np.ndarray,
    registered: np.ndarray,
    tracks: Tracks,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    config: PositioningConfig = PositioningConfig(),
) -> PositioningResult:
    """Camera centres and points with rotations held fixed.

    rotations: (N, 3, 3) cam_from_world rotations (e.g. from rotation averaging).
    registered: (N,) bool, images whose rotation is valid; others stay unregistered.
    tracks: observations (pixels, +0.5 convention) of the points to place.
    cameras, camera_of_image: (N,) intrinsics index per image (params in OpenCV layout).

    Images with fewer than ``min_observations_per_image`` usable observations, or not connected
    through shared points to the largest part, come back unregistered; points seen by fewer than
    two placed images are dropped (``point_mask`` false). The scale is set by the depth bound
    d >= 1 (arbitrary units); the best-observed image sits at the origin.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    registered = np.asarray(registered, dtype=bool)
    camera_of_image = np.asarray(camera_of_image, dtype=np.int64)
    N = rotations.shape[0]
    if rotations.shape != (N, 3, 3) or registered.shape != (N,) or camera_of_image.shape != (N,):
        raise ValueError(
            f"rotations (N,3,3), registered (N,) and camera_of_image (N,) must agree; got "
            f"{rotations.shape}, {registered.shape}, {camera_of_image.shape}"
        )
    O = tracks.num_observations
    if O and (tracks.image_ids.min() < 0 or tracks.image_ids.max() >= N):
        raise ValueError(f"Tracks.image_ids must lie in [0, {N})")

    use, placed = _usable_observations(tracks, registered, config.min_observations_per_image)
    empty_points = np.zeros((tracks.num_points, 3))
    if placed.sum() < 2:
        logger.warning("global positioning: fewer than two images share enough points; nothing placed")
        poses = Poses(np.tile(np.eye(3), (N, 1, 1)), np.zeros((N, 3)), np.zeros(N, dtype=bool))
        return PositioningResult(
            poses, empty_points, np.zeros(tracks.num_points, bool), np.zeros(O, bool), np.zeros(O), 0
        )

    obs = np.flatnonzero(use)
    img = tracks.image_ids[obs]
    cam_index = -np.ones(N, dtype=np.int64)
    cam_index[placed] = np.arange(int(placed.sum()))
    pts_used, pt = np.unique(tracks.point_ids[obs], return_inverse=True)
    order = np.lexsort((pt, cam_index[img]))  # the solver wants observations sorted by (camera, point)
    obs, img, pt = obs[order], img[order], pt[order]
    # world rays u = R_i^T v (v: unit camera rays of the pixels, pixel centres at +0.5)
    v = np.empty((obs.shape[0], 3))
    for k in np.unique(camera_of_image[img]):
        sel = camera_of_image[img] == k
        v[sel] = pixels_to_rays(tracks.uv[obs[sel]], cameras.params[k])
    u = np.einsum("oji,oj->oi", rotations[img], v)
    conf = np.asarray(tracks.confidence[obs], dtype=np.float64)
    per_image = np.bincount(cam_index[img], minlength=int(placed.sum()))
    gauge = int(np.argmax(per_image))
    problem = _Problem(cam_index[img], pt, u, int(placed.sum()), pts_used.shape[0], gauge)

    c = np.zeros((problem.nc, 3))
    X = np.zeros((problem.npt, 3))
    iterations = 0
    stages = (
        (config.initial_kernel, config.initial_kernel_scale, config.initial_iterations),
        (config.kernel, config.kernel_scale, config.robust_iterations),
    )
    for kernel, scale, max_iter in stages:
        damping = config.initial_damping
        for _ in range(max_iter):
            r, d, _ = problem.residuals(c, X)
            rn = np.linalg.norm(r, axis=1)
            w = conf * _kernel_weight(rn / d, kernel, scale)
            cost = 0.5 * float(np.sum(w * rn**2))
            improved, full_step = False, False
            for _ in range(6):  # Newton direction, backtracking; raise the damping if that fails
                dc, dX = problem.step(c, X, w, damping)
                for alpha in (1.0, 0.5, 0.25, 0.125, 0.0625):
                    r_new, _, _ = problem.residuals(c + alpha * dc, X + alpha * dX)
                    new_cost = 0.5 * float(np.sum(w * np.sum(r_new**2, 1)))
                    if new_cost <= cost:
                        c, X = c + alpha * dc, X + alpha * dX
                        improved, full_step = True, alpha == 1.0
                        break
                if improved:
                    break
                damping *= 10.0
            iterations += 1
            logger.debug("positioning %s iteration %d: cost %.6g -> %.6g", kernel, iterations, cost, new_cost)
            if not improved or (full_step and cost - new_cost <= config.tolerance * max(cost, 1e-300)):
                break
        logger.debug("positioning stage %s: cost %.4g after %d iterations", kernel, cost, iterations)

    r, d, _ = problem.residuals(c, X)
    delta = X[pt] - c[problem.cam]
    along = np.einsum("oi,oi->o", delta, u)
    ray_error = np.linalg.norm(r, axis=1) / d
    inlier_used = (ray_error <= config.inlier_threshold) & (along > 0)
    inlier = np.zeros(O, dtype=bool)
    inlier[obs] = inlier_used
    depths = np.zeros(O)
    depths[obs] = d
    good_per_point = np.bincount(pt[inlier_used], minlength=problem.npt)
    point_mask = np.zeros(tracks.num_points, dtype=bool)
    point_mask[pts_used] = good_per_point >= 2
    points = empty_points.copy()
    points[pts_used] = X
    points[~point_mask] = 0.0

    R_out = np.tile(np.eye(3), (N, 1, 1))
    t_out = np.zeros((N, 3))
    R_out[placed] = rotations[placed]
    t_out[placed] = -np.einsum("nij,nj->ni", rotations[placed], c)
    logger.info(
        "global positioning: %d images placed, %d of %d points kept, %d of %d observations inliers",
        int(placed.sum()),
        int(point_mask.sum()),
        tracks.num_points,
        int(inlier.sum()),
        O,
    )
    return PositioningResult(Poses(R_out, t_out, placed), points, point_mask, inlier, depths, iterations)

"""Two-view estimators that fail softly, and the relative pose of a planar (homography) pair.

Every estimator here returns ``None`` instead of raising when its input cannot give a model:
fewer points than the minimal sample, non-finite coordinates, too few distinct or non-collinear
points, or an OpenCV error (e.g. USAC's ``!model.empty()`` assertion, raised by
``findFundamentalMat`` on near-degenerate pairs of a dense sequence). One bad pair must only
drop that pair, never the run; the caller logs and moves on.

Conventions: ``uv`` are (M, 2) float64 pixels; ``x`` are (M, 2) normalised image coordinates
(rays divided by z, after undistortion). A relative pose is ``cam_j_from_cam_i``:
``x_j ~ R x_i + t``. ``F``: ``uv_j^T F uv_i = 0``; ``E``: ``x_j^T E x_i = 0``; ``H``:
``uv_j ~ H uv_i``.

Planar pairs (``pose_from_homography``): the homography of a plane ``n^T X_i = d`` (camera i
coordinates, d > 0) is, in normalised coordinates, ``M = K_j^-1 H K_i ~ R + t n^T / d``. Its
decomposition (Faugeras & Lustman; OpenCV ``decomposeHomographyMat``) gives up to four
(R, t/d, n). A solution is physical only when every point lies in front of both cameras; of
those, the one whose epipolar geometry ``E = [t]x R`` is satisfied (Sampson error below the
threshold) by most of the pair's points is taken: off-plane points, where there are any, tell
the two physical solutions apart. With the plane alone both fit every point exactly (supports within noise, 5 %, count as a tie); the tie is
broken towards the plane seen more frontally (the normal closer to the mean viewing ray of
camera i), the usual case of a wall, table or facade that the camera looks at.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from glob3r_ns.geometry import skew

__all__ = [
    "essential",
    "fundamental",
    "homography",
    "pose_from_homography",
    "pose_support",
    "ransac_iterations",
    "recover_pose",
    "sampson_error",
    "well_spread",
]

logger = logging.getLogger(__name__)


def well_spread(p: np.ndarray, minimal: int) -> bool:
    """Whether (M, 2) points can feed a minimal solver of ``minimal`` points: all finite, at
    least ``minimal`` distinct points, and not all on one line (the centred points have rank 2)."""
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < minimal or not np.all(np.isfinite(p)):
        return False
    if np.unique(np.round(p, 9), axis=0).shape[0] < minimal:
        return False
    s = np.linalg.svd(p - p.mean(0), compute_uv=False)
    return bool(s[1] > 1e-9 * max(s[0], 1e-300))


def ransac_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> int:
    """RANSAC iterations that draw, with probability ``confidence``, at least one sample of
    ``sample_size`` inliers when a model explains ``inlier_ratio`` of the points:
    ``log(1 - confidence) / log(1 - inlier_ratio ** sample_size)``, rounded up (at least 1)."""
    p = float(inlier_ratio) ** sample_size
    if p >= 1.0:
        return 1
    if p <= 0.0:
        raise ValueError(f"inlier_ratio must be in (0, 1], got {inlier_ratio}")
    return max(1, int(np.ceil(np.log1p(-confidence) / np.log1p(-p))))


def _valid_model(M: np.ndarray | None, mask: np.ndarray | None, m: int) -> bool:
    return (
        M is not None
        and M.shape == (3, 3)
        and bool(np.all(np.isfinite(M)))
        and np.linalg.norm(M) > 0
        and mask is not None
        and mask.size == m
    )


def _pair_ok(p: np.ndarray, q: np.ndarray, minimal: int) -> bool:
    return p.shape == q.shape and well_spread(p, minimal) and well_spread(q, minimal)


def fundamental(
    uv_i: np.ndarray, uv_j: np.ndarray, threshold: float, confidence: float, max_iters: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """USAC-MAGSAC fundamental matrix: ((3, 3) F, (M,) bool inliers), or None."""
    if not _pair_ok(uv_i, uv_j, 8):
        return None
    try:
        F, mask = cv2.findFundamentalMat(uv_i, uv_j, cv2.USAC_MAGSAC, threshold, confidence, max_iters)
    except cv2.error as exc:
        logger.debug("findFundamentalMat failed on %d matches: %s", uv_i.shape[0], exc)
        return None
    if not _valid_model(F, mask, uv_i.shape[0]):  # OpenCV may stack several 7-point solutions
        return None
    return F, mask.ravel().astype(bool)


def essential(
    x_i: np.ndarray, x_j: np.ndarray, threshold: float, confidence: float, max_iters: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """USAC-MAGSAC essential matrix on normalised coordinates: ((3, 3) E, (M,) bool), or None."""
    if not _pair_ok(x_i, x_j, 5):
        return None
    try:
        E, mask = cv2.findEssentialMat(
            x_i,
            x_j,
            np.eye(3),
            method=cv2.USAC_MAGSAC,
            prob=confidence,
            threshold=threshold,
            maxIters=max_iters,
        )
    except cv2.error as exc:
        logger.debug("findEssentialMat failed on %d matches: %s", x_i.shape[0], exc)
        return None
    if not _valid_model(E, mask, x_i.shape[0]):
        return None
    return E, mask.ravel().astype(bool)


def homography(
    uv_i: np.ndarray, uv_j: np.ndarray, threshold: float, confidence: float = 0.995, max_iters: int = 2000
) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC homography ``uv_j ~ H uv_i``: ((3, 3) H, (M,) bool inliers), or None."""
    if not _pair_ok(uv_i, uv_j, 4):
        return None
    try:
        H, mask = cv2.findHomography(
            uv_i, uv_j, cv2.RANSAC, threshold, maxIters=max_iters, confidence=confidence
        )
    except cv2.error as exc:
        logger.debug("findHomography failed on %d matches: %s", uv_i.shape[0], exc)
        return None
    if not _valid_model(H, mask, uv_i.shape[0]) or abs(np.linalg.det(H)) < 1e-12 * np.linalg.norm(H) ** 3:
        return None
    return H, mask.ravel().astype(bool)


def recover_pose(
    E: np.ndarray, x_i: np.ndarray, x_j: np.ndarray, distance_threshold: float = 1e4
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """OpenCV ``recoverPose`` (cheirality) on normalised coordinates: ((3, 3) R, (3,) unit t,
    (M,) bool points in front of both cameras), or None."""
    E = np.asarray(E, dtype=np.float64)
    if E.shape != (3, 3) or not np.all(np.isfinite(E)) or not _pair_ok(x_i, x_j, 5):
        return None
    try:
        _, R, t, mask, _ = cv2.recoverPose(E, x_i, x_j, np.eye(3), distanceThresh=distance_threshold)
    except cv2.error as exc:
        logger.debug("recoverPose failed on %d matches: %s", x_i.shape[0], exc)
        return None
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).ravel()
    if not (
        np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and mask is not None and mask.size == x_i.shape[0]
    ):
        return None
    return R, t / max(np.linalg.norm(t), 1e-12), mask.ravel() > 0


def sampson_error(E: np.ndarray, x_i: np.ndarray, x_j: np.ndarray) -> np.ndarray:
    """(M,) Sampson distance of normalised points to ``x_j^T E x_i = 0`` (normalised units)."""
    hi = np.concatenate([x_i, np.ones((x_i.shape[0], 1))], 1)
    hj = np.concatenate([x_j, np.ones((x_j.shape[0], 1))], 1)
    Ex = hi @ E.T  # rows E x_i
    Etx = hj @ E  # rows E^T x_j
    num = np.sum(hj * Ex, 1)
    den = Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def _depths(R: np.ndarray, t: np.ndarray, x_i: np.ndarray, x_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depths (z) of the midpoint triangulation in cameras i and j (t at any scale)."""
    ri = np.concatenate([x_i, np.ones((x_i.shape[0], 1))], 1)
    rj = np.concatenate([x_j, np.ones((x_j.shape[0], 1))], 1)
    a = ri @ R.T  # camera-i rays in camera j axes; X_j = s a + t = u rj
    # least squares [a, -rj] [s, u]^T = -t, per point
    aa, bb, ab = np.sum(a * a, 1), np.sum(rj * rj, 1), np.sum(a * rj, 1)
    at, bt = a @ t, rj @ t
    det = aa * bb - ab**2
    s = (-at * bb + ab * bt) / np.maximum(det, 1e-300)
    u = (ab * -at + aa * bt) / np.maximum(det, 1e-300)
    return s, u


def pose_support(
    R: np.ndarray, t: np.ndarray, x_i: np.ndarray, x_j: np.ndarray, threshold: float
) -> np.ndarray:
    """(M,) bool: points with Sampson error of ``E = [t]x R`` at most ``threshold`` (normalised
    units) that triangulate in front of both cameras."""
    E = skew(t) @ R
    ok = sampson_error(E, x_i, x_j) <= threshold
    s, u = _depths(R, t, x_i, x_j)
    return ok & (s > 0) & (u > 0)


def pose_from_homography(
    M: np.ndarray, x_i: np.ndarray, x_j: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Relative pose of a planar pair from its normalised homography ``M = K_j^-1 H K_i``.

    x_i, x_j: (M, 2) normalised coordinates of the pair's matches (plane and off-plane points).
    threshold: Sampson threshold in normalised units for the support of a solution.
    Returns ((3, 3) R, (3,) unit t, (3,) plane normal n in camera i with n^T x_i > 0 in front,
    (M,) bool support), or None when no decomposition puts the points in front of both cameras.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (3, 3) or not np.all(np.isfinite(M)) or not _pair_ok(x_i, x_j, 4):
        return None
    try:
        _, Rs, ts, ns = cv2.decomposeHomographyMat(M, np.eye(3))
    except cv2.error as exc:
        logger.debug("decomposeHomographyMat failed: %s", exc)
        return None
    ri = np.concatenate([x_i, np.ones((x_i.shape[0], 1))], 1)
    mean_ray = ri.mean(0) / np.linalg.norm(ri.mean(0))
    found = []
    for R, t, n in zip(Rs, ts, ns):
        R, t, n = (
            np.asarray(R, np.float64),
            np.asarray(t, np.float64).ravel(),
            np.asarray(n, np.float64).ravel(),
        )
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.all(np.isfinite(n))):
            continue
        zi = ri @ n  # 1 / depth in camera i on the plane n^T X = 1
        if np.median(zi) <= 0:
            continue
        front_i = zi > 0
        Xj = (ri / np.where(front_i, zi, 1.0)[:, None]) @ R.T + t
        front = front_i & (Xj[:, 2] > 0)
        if front.mean() < 0.9:  # a physical solution puts (nearly) every plane point in front
            continue
        norm = np.linalg.norm(t)
        if norm < 1e-12:
            found.append((R, np.zeros(3), n, front))
        else:
            found.append((R, t / norm, n, pose_support(R, t / norm, x_i, x_j, threshold)))
    if not found:
        return None
    # Solutions whose support differs only by noise are a tie: the plane alone cannot tell them
    # apart, so the one seen more frontally is taken.
    most = max(int(f[3].sum()) for f in found)
    ties = [f for f in found if int(f[3].sum()) >= most - max(2, int(0.05 * most))]
    return max(ties, key=lambda f: float(f[2] @ mean_ray))

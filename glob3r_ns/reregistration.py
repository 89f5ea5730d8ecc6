"""Re-registration of images left out of the model, by absolute pose against the final tracks.

An image can miss the model although it overlaps it: on ``tum_fr1_rpy`` a motion-blurred frame
(240 SIFT features of the 2000 budget) was placed by the retrieval pseudo-order among unrelated
frames, so no sequential window held its true neighbours, and its one verified pair, in a loop
window, closed no triangle and was dropped as a loop pair; it stayed out of the view graph,
although it verifies with both its neighbours in the sequence. As in incremental SfM's image
registration, after refinement each unregistered image gets a second chance:

1. partners: the candidate images the caller ranks for it (``reregister``'s ``candidates``:
   pairs it verified in the windows, its most similar images by global descriptor, its
   neighbours in the window plan), at most ``max_partners`` registered ones; then, once some of
   them verify, the ``covisible_partners`` registered images that share the most points with the
   verified ones;
2. 2D-3D matches: each verified pair's correspondences (``Correspondences``) whose partner pixel
   observes a point of the final tracks. An observation is identified by its partner image and
   its pixel position, which the tracks hold exactly as the frontend gave them;
3. absolute pose by RANSAC (OpenCV EPnP samples on rays undistorted with the refined camera,
   threshold the refinement's last one), then a pose-only bundle adjustment (points and
   intrinsics held) on the inliers, repeated once on the inliers of its result;
4. the checks every image passes after refinement (``intrinsics.image_problems``: at least
   ``min_observations`` inliers within the refinement's last threshold, points in front, a
   well-conditioned pose) and, for the 2D-3D matches, at least ``min_inlier_ratio`` of them
   inliers (COLMAP's ``abs_pose_min_inlier_ratio``). An image that fails stays unregistered,
   and why is reported.

An accepted image gains its inlier observations (each point and each pixel at most once);
nothing else moves: the other poses, the points and the intrinsics are the refinement's.
Random correspondences never pass: a pose fitted to a minimal sample of them puts almost no other
match within a few pixels (measured in ``tests/test_reregistration.py``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from glob3r_ns.bundle_adjustment import BAConfig, bundle_adjust
from glob3r_ns.geometry import pixels_to_rays, project
from glob3r_ns.intrinsics import IntrinsicsConfig, image_problems
from glob3r_ns.refinement import RefineResult
from glob3r_ns.types import Poses, Tracks

__all__ = ["Correspondences", "ReregisterConfig", "register_from_tracks", "reregister"]

logger = logging.getLogger(__name__)

Correspondences = Callable[[int, int], "tuple[np.ndarray, np.ndarray, np.ndarray] | None"]
"""(u, j) -> verified correspondences of the pair: (M, 2) pixels in u, (M, 2) pixels in j (+0.5
convention, working resolution), (M,) confidence in [0, 1]; None when the pair does not verify."""


@dataclass(frozen=True)
class ReregisterConfig:
    """Settings of ``reregister``."""

    enabled: bool = True
    """Try to register the images left out after refinement (module docstring)."""
    max_partners: int = 20
    """Registered candidate partners tried per image (in the caller's order)."""
    covisible_partners: int = 10
    """Registered images sharing the most points with the verified partners, tried next."""
    ransac_iterations: int = 2000
    """RANSAC iterations of the absolute pose."""
    ransac_confidence: float = 0.9999
    """RANSAC confidence of the absolute pose."""
    min_inlier_ratio: float = 0.25
    """Fewest inliers as a fraction of the image's 2D-3D matches (COLMAP's 0.25)."""


def _point_lookup(tracks: Tracks, j: int) -> dict[tuple[float, float], int]:
    """Pixel (u, v) of each observation of image j -> its point id."""
    obs = np.flatnonzero(tracks.image_ids == j)
    return dict(zip(map(tuple, tracks.uv[obs].tolist()), tracks.point_ids[obs].tolist(), strict=True))


def _errors(R: np.ndarray, t: np.ndarray, params: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M,) reprojection error in pixels; inf behind the camera."""
    Xc = X @ R.T + t
    e = np.linalg.norm(project(Xc, params) - uv, axis=1)
    return np.where(Xc[:, 2] > 1e-9, e, np.inf)


def _absolute_pose(
    X: np.ndarray, uv: np.ndarray, params: np.ndarray, threshold_px: float, config: ReregisterConfig
) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) cam_from_world from 2D-3D matches by RANSAC on undistorted rays, or None."""
    rays = pixels_to_rays(uv, params)
    front = rays[:, 2] > 1e-6
    if front.sum() < 6:
        return None
    xn = rays[front, :2] / rays[front, 2:]
    f = 0.5 * (params[0] + params[1])
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            np.ascontiguousarray(X[front], np.float64),
            np.ascontiguousarray(xn, np.float64),
            np.eye(3),
            None,
            iterationsCount=config.ransac_iterations,
            reprojectionError=threshold_px / f,
            confidence=config.ransac_confidence,
            flags=cv2.SOLVEPNP_EPNP,
        )
    except cv2.error as err:  # degenerate samples (e.g. all points on a line)
        logger.debug("absolute pose: OpenCV failed (%s)", err)
        return None
    if not ok or inliers is None or not np.all(np.isfinite(rvec)) or not np.all(np.isfinite(tvec)):
        return None
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _refine_pose(
    R: np.ndarray,
    t: np.ndarray,
    params_all: np.ndarray,
    cameras,
    cam: int,
    X: np.ndarray,
    uv: np.ndarray,
    conf: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pose-only bundle adjustment (points and intrinsics held) of one image on its matches."""
    n = X.shape[0]
    tracks = Tracks(np.zeros(n, np.int64), np.arange(n, dtype=np.int64), uv, conf, n)
    poses = Poses(R[None], t[None], np.ones(1, bool))
    cams = replace(cameras, params=params_all[cam : cam + 1], sizes=cameras.sizes[cam : cam + 1])
    ba = BAConfig(fix_points=True, refine_focal=False, refine_principal_point=False, refine_distortion=False)
    res = bundle_adjust(poses, cams, np.zeros(1, np.int64), X, tracks, ba)
    return res.poses.R[0], res.poses.t[0]


def _matches_2d3d(
    u: int,
    ranked: Sequence[int],
    registered: np.ndarray,
    tracks: Tracks,
    correspondences: Correspondences,
    lookups: dict[int, dict[tuple[float, float], int]],
    config: ReregisterConfig,
) -> tuple[dict[tuple[tuple[float, float], int], float], list[int]]:
    """(pixel in u, point) -> confidence of u's 2D-3D matches through its verified partners, and
    those partners: the first ``max_partners`` registered images of ``ranked``, then the
    ``covisible_partners`` registered images sharing the most points with the verified ones.
    lookups: per-image ``_point_lookup`` cache (filled here)."""
    seen_by_u = set(tracks.point_ids[tracks.image_ids == u].tolist())
    pairs: dict[tuple[tuple[float, float], int], float] = {}
    verified: list[int] = []
    first = list(dict.fromkeys(int(j) for j in ranked if int(j) != u and registered[int(j)]))
    todo = first[: config.max_partners]
    tried: set[int] = set()
    expanded = False
    while todo:
        j = todo.pop(0)
        tried.add(j)
        got = correspondences(u, j)
        if got is not None:
            verified.append(j)
            if j not in lookups:
                lookups[j] = _point_lookup(tracks, j)
            lookup = lookups[j]
            for a, b, c in zip(got[0].tolist(), got[1].tolist(), np.asarray(got[2]).tolist(), strict=True):
                p = lookup.get(tuple(b))
                if p is not None and p not in seen_by_u:
                    key = (tuple(a), p)
                    pairs[key] = max(pairs.get(key, 0.0), float(c))
        if not todo and verified and not expanded and config.covisible_partners > 0:
            expanded = True
            points = np.unique(tracks.point_ids[np.isin(tracks.image_ids, verified)])
            shared = np.bincount(
                tracks.image_ids[np.isin(tracks.point_ids, points)], minlength=registered.shape[0]
            )
            shared[~registered] = 0
            shared[list(tried | {u})] = 0
            best = np.argsort(-shared, kind="stable")[: config.covisible_partners]
            todo = [int(j) for j in best if shared[j] > 0]
    return pairs, verified


@dataclass
class _Model:
    """The state registrations add to: poses, the observations added so far (one block per
    accepted image, concatenated once at the end) and their reprojection errors."""

    R: np.ndarray
    t: np.ndarray
    registered: np.ndarray
    added: list[Tracks]
    errors: list[np.ndarray]

    @classmethod
    def of(cls, ref: RefineResult) -> _Model:
        return cls(np.array(ref.poses.R), np.array(ref.poses.t), np.array(ref.poses.registered, bool), [], [])

    def result(self, ref: RefineResult) -> RefineResult:
        if not self.added:
            return ref
        t = ref.tracks
        blocks = [t, *self.added]
        tracks = Tracks(
            np.concatenate([b.image_ids for b in blocks]),
            np.concatenate([b.point_ids for b in blocks]),
            np.concatenate([b.uv for b in blocks]),
            np.concatenate([b.confidence for b in blocks]),
            t.num_points,
        )
        poses = Poses(self.R, self.t, self.registered)
        errors = np.concatenate([ref.reprojection_error, *self.errors])
        return replace(ref, poses=poses, tracks=tracks, reprojection_error=errors)


def _register_one(
    u: int,
    uv: np.ndarray,
    pid: np.ndarray,
    conf: np.ndarray,
    ref: RefineResult,
    camera_of_image: np.ndarray,
    model: _Model,
    threshold_px: float,
    config: ReregisterConfig,
    checks: IntrinsicsConfig,
) -> tuple[bool, str]:
    """Register image ``u`` from its 2D-3D matches (M,) pixels ``uv`` (M, 2) of points ``pid`` of
    ``ref.points``, confidences ``conf``: absolute pose by RANSAC, pose-only adjustment, the
    inlier-ratio test and ``image_problems``. On success ``model`` holds the pose and the inlier
    observations (each pixel and each point at most once). Returns (accepted, description)."""
    cam = int(camera_of_image[u])
    params = ref.cameras.params[cam]
    X = ref.points[pid]
    pose = _absolute_pose(X, uv, params, threshold_px, config)
    if pose is None:
        return False, f"no absolute pose from {len(pid)} 2D-3D matches"
    R, t = pose
    for _ in range(2):  # adjust on the inliers, then again on those of the adjusted pose
        inl = _errors(R, t, params, X, uv) <= threshold_px
        if inl.sum() < 6:
            break
        R, t = _refine_pose(R, t, ref.cameras.params, ref.cameras, cam, X[inl], uv[inl], conf[inl])
    e = _errors(R, t, params, X, uv)
    # each pixel and each point at most once: the match with the smallest error
    keep = np.zeros(len(pid), bool)
    used_px: set[tuple[float, float]] = set()
    used_pt: set[int] = set()
    px = [tuple(a) for a in uv.tolist()]
    for k in np.argsort(e, kind="stable"):
        if not e[k] <= threshold_px:
            break
        if px[k] in used_px or int(pid[k]) in used_pt:
            continue
        used_px.add(px[k])
        used_pt.add(int(pid[k]))
        keep[k] = True
    num_px = len(set(px))
    n = int(keep.sum())
    if n < config.min_inlier_ratio * num_px:
        return False, f"{n} of {num_px} 2D-3D matches inliers (< {config.min_inlier_ratio:g})"
    # the checks of every image after refinement, on the image's own inlier observations
    sel = np.flatnonzero(keep)
    mine = Tracks(np.full(n, u, np.int64), pid[sel], uv[sel], conf[sel], ref.tracks.num_points)
    R_try, t_try = model.R.copy(), model.t.copy()
    R_try[u], t_try[u] = R, t
    only_u = np.zeros_like(model.registered)
    only_u[u] = True
    problems = image_problems(
        Poses(R_try, t_try, only_u), ref.cameras, camera_of_image, ref.points, mine, np.ones(n, bool), checks
    )
    if u in problems:
        return False, problems[u]
    model.R[u], model.t[u] = R, t
    model.registered[u] = True
    model.added.append(mine)
    model.errors.append(e[sel])
    return True, f"{n} of {num_px} 2D-3D matches inliers"


def reregister(
    ref: RefineResult,
    camera_of_image: np.ndarray,
    candidates: dict[int, Sequence[int]],
    correspondences: Correspondences,
    threshold_px: float,
    config: ReregisterConfig | None = None,
    checks: IntrinsicsConfig | None = None,
) -> tuple[RefineResult, dict[int, str], dict[int, str]]:
    """Register the unregistered images of ``candidates`` against ``ref`` (module docstring).

    candidates: unregistered image -> candidate partner images, best first (unregistered ones
    are skipped). threshold_px: the refinement's last reprojection threshold (inlier test).
    Returns the result with the accepted images registered and their inlier observations added
    (reprojection errors included), and image -> description for the accepted and for the
    rejected images.
    """
    config = ReregisterConfig() if config is None else config
    checks = IntrinsicsConfig() if checks is None else checks
    model = _Model.of(ref)
    accepted: dict[int, str] = {}
    rejected: dict[int, str] = {}
    lookups: dict[int, dict[tuple[float, float], int]] = {}
    current = ref  # with the observations of the images accepted so far (partners see them)
    for u, ranked in candidates.items():
        u = int(u)
        if model.registered[u]:
            continue
        pairs, verified = _matches_2d3d(
            u, ranked, model.registered, current.tracks, correspondences, lookups, config
        )
        if len(pairs) < checks.min_observations:
            rejected[u] = (
                f"{len(pairs)} 2D-3D matches from {len(verified)} verified pairs with registered "
                f"images (< {checks.min_observations})"
            )
            continue
        keys = list(pairs)
        uv = np.array([k[0] for k in keys], np.float64)
        pid = np.array([k[1] for k in keys], np.int64)
        conf = np.array([pairs[k] for k in keys], np.float64)
        ok, why = _register_one(u, uv, pid, conf, ref, camera_of_image, model, threshold_px, config, checks)
        if ok:
            current = model.result(ref)
            median = float(np.median(model.errors[-1]))
            accepted[u] = f"{why} from {len(verified)} verified pairs, median error {median:.2f} px"
        else:
            rejected[u] = why
    for u, why in accepted.items():
        logger.info("re-registration: image %d registered (%s)", u, why)
    for u, why in rejected.items():
        logger.info("re-registration: image %d left unregistered (%s)", u, why)
    return model.result(ref), accepted, rejected


def register_from_tracks(
    ref: RefineResult,
    camera_of_image: np.ndarray,
    frames: Sequence[int],
    tracks: Tracks,
    point_of: np.ndarray,
    threshold_px: float,
    config: ReregisterConfig | None = None,
    checks: IntrinsicsConfig | None = None,
    advance: Callable[[], object] | None = None,
) -> tuple[RefineResult, dict[int, str], dict[int, str]]:
    """Register the unregistered ``frames`` against ``ref`` from their own track observations.

    tracks: observations in its own point numbering (e.g. the frontend's tracks of every frame,
    of which ``ref`` refined a subset); point_of: (tracks.num_points,) index of each of its
    points in ``ref.points``, -1 where ``ref`` has none. Each frame's observations of points of
    ``ref`` are its 2D-3D matches; then as ``reregister`` (absolute pose, pose-only adjustment,
    the same checks). Nothing registered moves. Returns the result and image -> description for
    the accepted and the rejected frames; ``advance`` is called once per frame.
    """
    config = ReregisterConfig() if config is None else config
    checks = IntrinsicsConfig() if checks is None else checks
    model = _Model.of(ref)
    accepted: dict[int, str] = {}
    rejected: dict[int, str] = {}
    order = np.argsort(tracks.image_ids, kind="stable")
    bounds = np.searchsorted(tracks.image_ids[order], np.arange(len(model.registered) + 1))
    for u in frames:
        u = int(u)
        if model.registered[u]:
            continue
        obs = order[bounds[u] : bounds[u + 1]]
        obs = obs[point_of[tracks.point_ids[obs]] >= 0]
        if obs.shape[0] < checks.min_observations:
            rejected[u] = f"{obs.shape[0]} observations of refined points (< {checks.min_observations})"
        else:
            pid = point_of[tracks.point_ids[obs]]
            uv, conf = tracks.uv[obs], tracks.confidence[obs]
            ok, why = _register_one(u, uv, pid, conf, ref, camera_of_image, model, threshold_px, config, checks)
            (accepted if ok else rejected)[u] = why
        if advance is not None:
            advance()
    logger.info("frame registration: %d registered, %d not", len(accepted), len(rejected))
    return model.result(ref), accepted, rejected

"""Rounds of bundle adjustment, outlier filtering and re-triangulation.

Each round: bundle adjustment; drop observations whose reprojection error exceeds the round's
threshold or whose point lies behind their camera (a point far out along its rays projects to
the same pixel from behind, so the reprojection error alone does not see it; COLMAP's error of
such an observation is infinite); drop points left with fewer than two observations or whose
largest triangulation angle is too small (depth along the ray is then unconstrained);
re-triangulate the points that lost observations linearly from the rest with the refined poses
and intrinsics (the others are kept at their adjusted positions). A final bundle adjustment
follows the last round; observations it leaves behind their camera are dropped after it, with the
points that are then seen once or under too small an angle. The adjustments before filtering
only need to be close enough to classify outliers, so they run with a looser stopping rule; an
adjustment is skipped (the previous result reused) when the filtering before it removed nothing
and the previous adjustment converged. Every step returns new values (``Tracks.subset``); inputs
are not modified.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from glob3r_ns.bundle_adjustment import BAConfig, BAResult, _pairs_within_groups, bundle_adjust
from glob3r_ns.geometry import pixels_to_rays
from glob3r_ns.types import Cameras, Poses, Tracks

__all__ = [
    "RefineConfig",
    "RefineResult",
    "in_front",
    "refine",
    "reprojection_errors",
    "triangulate_tracks",
    "triangulation_angles_deg",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineConfig:
    """Options of ``refine``."""

    ba: BAConfig = field(default_factory=BAConfig)
    """Bundle adjustment options used in every round."""
    max_error_px: tuple[float, ...] = (4.0, 2.0)
    """Reprojection error thresholds (pixels), one per round; observations above are dropped."""
    min_triangulation_angle_deg: float = 1.5
    """Points whose largest angle between two observing rays is below this are dropped."""
    retriangulate: bool = True
    """Re-triangulate kept points linearly (from the refined cameras) after each filtering step."""
    final_ba: bool = True
    """Run a last bundle adjustment after the last filtering round."""
    filter_max_iterations: int = 20
    """Iteration cap of the adjustments before filtering (at most ``ba.max_iterations``; 0: no extra cap)."""
    filter_function_tolerance: float = 1e-4
    """Relative cost-change stopping tolerance of the adjustments before filtering (at least ``ba``'s)."""

    @property
    def last_threshold(self) -> float:
        """The last round's threshold (pixels; inf without rounds): an observation within it is an
        inlier of the refined result."""
        return float(self.max_error_px[-1]) if self.max_error_px else float("inf")


@dataclass(frozen=True)
class RefineResult:
    """Refined reconstruction.

    points: (P, 3) float64, indexed by ``tracks.point_ids``; tracks: the kept observations;
    reprojection_error: (O,) pixels of each kept observation at the result (NaN in unregistered
    images); point_index: (P,) index of each kept point in the input points; rounds: the BA
    result of every round and of the final adjustment, in order (a skipped adjustment repeats
    the previous result object).
    """

    poses: Poses
    cameras: Cameras
    points: np.ndarray
    tracks: Tracks
    reprojection_error: np.ndarray
    point_index: np.ndarray
    rounds: list[BAResult]


def _world_rays(
    poses: Poses, cameras: Cameras, camera_of_image: np.ndarray, tracks: Tracks
) -> tuple[np.ndarray, np.ndarray]:
    """(O, 3) unit observation rays in world coordinates and (O, 3) camera centres."""
    rays = np.zeros((tracks.num_observations, 3))
    cam = np.asarray(camera_of_image)[tracks.image_ids]
    for c in np.unique(cam):
        sel = cam == c
        rays[sel] = pixels_to_rays(tracks.uv[sel], cameras.params[c])
    R = poses.R[tracks.image_ids]
    return np.einsum("oji,oj->oi", R, rays), poses.centers[tracks.image_ids]


def triangulate_tracks(
    poses: Poses, cameras: Cameras, camera_of_image: np.ndarray, tracks: Tracks
) -> np.ndarray:
    """(P, 3) least-squares ray intersection of every point from its observations (vectorised
    ``geometry.triangulate_dlt``; distortion removed through ``pixels_to_rays``)."""
    d, c = _world_rays(poses, cameras, camera_of_image, tracks)
    A = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A_sum = np.zeros((tracks.num_points, 3, 3))
    b_sum = np.zeros((tracks.num_points, 3))
    np.add.at(A_sum, tracks.point_ids, A)
    np.add.at(b_sum, tracks.point_ids, np.einsum("oij,oj->oi", A, c))
    return np.linalg.solve(A_sum + 1e-12 * np.eye(3), b_sum[..., None])[..., 0]


def triangulation_angles_deg(points: np.ndarray, poses: Poses, tracks: Tracks) -> np.ndarray:
    """(P,) largest angle in degrees between the rays from two observing camera centres to a point."""
    v = points[tracks.point_ids] - poses.centers[tracks.image_ids]
    v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-300
    order = np.argsort(tracks.point_ids, kind="stable")
    a, b = _pairs_within_groups(order, tracks.point_ids[order])
    cos = np.clip(np.einsum("oi,oi->o", v[a], v[b]), -1.0, 1.0)
    best = np.zeros(tracks.num_points)
    np.maximum.at(best, tracks.point_ids[a], np.degrees(np.arccos(cos)))
    return best


def refine(
    poses: Poses,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    points: np.ndarray,
    tracks: Tracks,
    config: RefineConfig = RefineConfig(),
) -> RefineResult:
    """Alternate bundle adjustment with outlier filtering and re-triangulation (see module doc).
    ``rounds`` holds one result per round and one for the final adjustment (a skipped adjustment
    repeats the previous result).

    points (P, 3) are indexed by ``tracks.point_ids``; returns new values.
    """
    point_index = np.arange(tracks.num_points)
    rounds: list[BAResult] = []
    registered = np.asarray(poses.registered, bool)
    cap = config.ba.max_iterations
    if config.filter_max_iterations > 0:
        cap = min(cap, config.filter_max_iterations)
    filter_ba = replace(
        config.ba,
        max_iterations=cap,
        function_tolerance=max(config.ba.function_tolerance, config.filter_function_tolerance),
    )
    unchanged = False  # the filtering since the last adjustment removed nothing
    for threshold in config.max_error_px:
        if unchanged and rounds[-1].converged:
            res = rounds[-1]
        else:
            res = bundle_adjust(poses, cameras, camera_of_image, points, tracks, filter_ba)
        rounds.append(res)
        poses, cameras, points = res.poses, res.cameras, res.points
        err = np.linalg.norm(res.residuals, axis=1)
        keep = registered[tracks.image_ids] & (err <= threshold) & in_front(poses, points, tracks)
        num_obs = tracks.num_observations
        lost = np.bincount(tracks.point_ids[~keep], minlength=tracks.num_points) > 0
        tracks, old = tracks.subset_with_index(keep)
        points, point_index, lost = points[old], point_index[old], lost[old]
        angles = triangulation_angles_deg(points, poses, tracks)
        ok = angles >= config.min_triangulation_angle_deg
        tracks, old = tracks.subset_with_index(ok[tracks.point_ids])
        points, point_index, lost = points[old], point_index[old], lost[old]
        unchanged = tracks.num_observations == num_obs
        if config.retriangulate and lost.any():
            points = np.array(points)
            sub, sub_old = tracks.subset_with_index(lost[tracks.point_ids])
            points[sub_old] = triangulate_tracks(poses, cameras, camera_of_image, sub)
        finite = np.isfinite(points).all(1)
        if not finite.all():
            # a ray that cannot be formed (a distortion that does not invert there) or a singular
            # intersection: the point is dropped rather than handed to the next adjustment as NaN
            log.warning(
                "refine: dropped %d points that did not triangulate to finite positions", int((~finite).sum())
            )
            tracks, old = tracks.subset_with_index(finite[tracks.point_ids])
            points, point_index, lost = points[old], point_index[old], lost[old]
        log.info(
            "refine: round at %.2f px kept %d observations of %d points (cost %.4g -> %.4g)",
            threshold,
            tracks.num_observations,
            tracks.num_points,
            res.initial_cost,
            res.final_cost,
        )
    if config.final_ba or not rounds:
        if unchanged and rounds[-1].converged and filter_ba == config.ba:
            res = rounds[-1]  # nothing changed since an adjustment with the same options converged
        else:
            res = bundle_adjust(poses, cameras, camera_of_image, points, tracks, config.ba)
        rounds.append(res)
        poses, cameras, points = res.poses, res.cameras, res.points
        err = np.linalg.norm(res.residuals, axis=1)
    else:
        err = reprojection_errors(poses, cameras, camera_of_image, points, tracks, config.ba)
    front = in_front(poses, points, tracks)
    if not front.all():
        log.info("refine: dropped %d observations behind their camera after the final adjustment",
                 int((~front).sum()))
        tracks, old = tracks.subset_with_index(front)
        points, point_index = points[old], point_index[old]
        ok = triangulation_angles_deg(points, poses, tracks) >= config.min_triangulation_angle_deg
        tracks, old = tracks.subset_with_index(ok[tracks.point_ids])
        points, point_index = points[old], point_index[old]
        err = reprojection_errors(poses, cameras, camera_of_image, points, tracks, config.ba)
    return RefineResult(poses, cameras, points, tracks, err, point_index, rounds)


def in_front(poses: Poses, points: np.ndarray, tracks: Tracks) -> np.ndarray:
    """(O,) bool: the observation's point has a positive depth in its camera."""
    R, t = poses.R[tracks.image_ids], poses.t[tracks.image_ids]
    z = np.einsum("oj,oj->o", R[:, 2], points[tracks.point_ids]) + t[:, 2]
    return z > 0


def reprojection_errors(poses, cameras, camera_of_image, points, tracks, ba: BAConfig) -> np.ndarray:
    """(O,) reprojection errors in pixels without changing anything (a zero-iteration BA)."""
    res = bundle_adjust(poses, cameras, camera_of_image, points, tracks, replace(ba, max_iterations=0))
    return np.linalg.norm(res.residuals, axis=1)

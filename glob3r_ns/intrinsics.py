"""Which intrinsics a capture determines, and whether a reconstruction's cameras are plausible.

Why. Self-calibration from fundamental matrices is ill-posed when the optical axes of the pairs
(nearly) meet or coincide: an orbit around an object, and forward motion, where the epipoles sit
near the image centre (``calibration`` then returns the prior ``1.2 * max(w, h)``). Bundle
adjustment over forward motion does not pin the focal down either: a focal change is traded
against depth along the viewing direction and against k1. Measured on ``kitti_short_straight``
(1024x309, true focal 591 px) with everything free from the prior 1229 px, the focal falls to
836 px while k1 runs to 13.6 (the distortion then no longer inverts, re-triangulation returns NaN
points and the final cost is NaN); with k1 held the focal still drifts (755 px from 1229, 345 px
from 760, lower costs on fewer inlier observations: the truth keeps 9440 observations within 2 px,
the drifted fits about 7000).

What. ``select_intrinsics`` decides per capture, by comparing fits (model selection on the
inliers, not on a constant fitted to a set):

1. the focal prior: when the pairs did not determine the focal, a few focal hypotheses (factors of
   the prior, visited by climbing from the prior: ``IntrinsicsConfig.focal_search``) are each
   placed (the pairs' relative rotations recomputed from their F with that focal,
   ``relative_poses_for_focal``, rotation averaging and global positioning) and adjusted with
   the intrinsics held; the one that keeps the most observations within the refinement's
   final threshold is the prior (``kitti_short_straight``: 614 px of 614-2458 px, truth 591);
2. free against held: the refinement runs with the intrinsics free and with them held at the
   prior. The free fit is taken only when its camera is plausible (``camera_problems``: finite, a
   focal within a broad range, a distortion that keeps the projection monotonic over the image)
   and it keeps at least ``(1 - free_inlier_tolerance)`` of the held fit's inlier observations: a
   parameter the data determine explains more observations when freed, one they do not lets the
   adjustment trade it for structure and loses inliers. When the fully free camera is implausible,
   the focal alone is freed (distortion held at its prior) before falling back to the held fit.
   The distortion must also be determined (``distortion_criterion``, ``distortion_statistic``):
   held at its prior with the rest adjusted again, the fit's cost must rise by more than BIC's
   penalty (ln of the number of residuals per distortion parameter, in residual variances), else
   the focal alone is freed. A spurious k1 trades against the focal over a narrow field of view:
   ``dtu_scan65`` (undistorted images) frees k1 = 0.028 by inliers alone, with a focal 0.37 % off;
   held by BIC (statistic 4.3 against 9.7) the focal is 0.01 % off. Correlated localisation errors
   inflate the statistic (a synthetic pinhole scene: 3.6 on all tracks, 19.5 on a sample of 43 %
   of them; nerf_synthetic_lego 18.7), so the test is made on all tracks and holds only a
   distortion the data clearly leave undetermined.
   From an uninformed prior the freed focal must also be a fixed point: placing the cameras again
   with it and adjusting once more, repeated up to ``max_focal_passes`` times, must bring it back
   within ``max_focal_spread`` of a value it had before (on a synthetic forward drive it drifts
   8 % per pass, one way; on ``kitti_short_straight``, whose slight turns fix it, it lands on the
   true focal at 1024 px, and at 512 px it circles it: from the prior 614 px, 2.1x the truth
   295.3 px, through 226.3 -> 292.5 -> 285.4 -> 294.8 px, where it is back within 2 % of 292.5).
   The fit kept is the one at the value the focal returned to (at a fixed point, the first).

``image_problems`` re-checks every registered image after refinement (enough inlier observations,
a well-conditioned pose) so that an image whose observations were all removed as outliers is
unregistered instead of being reported at a wrong pose.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from glob3r_ns.bundle_adjustment import BAConfig
from glob3r_ns.refinement import RefineConfig, RefineResult, refine
from glob3r_ns.types import Cameras, Poses, Tracks

__all__ = [
    "IntrinsicsConfig",
    "IntrinsicsDecision",
    "camera_problems",
    "corner_radius",
    "decision_sample",
    "distortion_problem",
    "distortion_statistic",
    "focal_only",
    "focal_split",
    "focal_uncertainty",
    "image_problems",
    "kept_observations",
    "per_image_cameras",
    "select_intrinsics",
]

log = logging.getLogger(__name__)

_CHEIRALITY_POINTS = 200
"""About this many of a pair's inliers vote for the cheirality of its relative pose."""


@dataclass(frozen=True)
class IntrinsicsConfig:
    """Options of ``select_intrinsics`` and of the plausibility checks."""

    focal_hypotheses: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    """Factors of the prior focal tried when the pairs do not determine the focal (a factor of 4
    in steps of sqrt(2): the refinement then recovers the focal from within ~20 %, or holds it)."""
    focal_search: Literal["climb", "all"] = "climb"
    """How the focal hypotheses are visited. "climb": the prior's factor (1.0) and its two
    neighbours, then on towards the better neighbour while the score (inlier observations) rises;
    the same choice as scoring all of them wherever the scores are unimodal over the factors (as
    measured on every posed set that tries them: nerf_synthetic_lego, kitti_short_straight,
    dtu_scan65), with one or two placements fewer. "all": every factor."""
    free_inlier_tolerance: float = 0.02
    """The free fit is taken when it keeps at least (1 - this) of the held fit's inlier observations."""
    distortion_criterion: Literal["bic", "inliers"] = "bic"
    """When a fit frees the distortion beside the focal, "bic" also asks the data to determine it:
    the fit's cost must rise by more than the Bayesian information criterion's penalty (ln of the
    number of residuals per distortion parameter, in units of the fit's residual variance) when the
    distortion is put back at its prior and the rest adjusted again (``distortion_statistic``);
    otherwise the focal alone is freed. "inliers": the inlier test alone."""
    max_focal_spread: float = 0.02
    """When the prior focal is an uninformed hypothesis, the focal is freed only if placing the
    cameras again with the freed focal and adjusting once more moves it by less than this
    log-ratio (2 %): a fixed point, not a step along a flat valley (measured on a synthetic forward
    drive: 8 % per pass)."""
    max_focal_passes: int = 4
    """Most placements of the fixed-point check: placing the cameras with the freed focal and
    adjusting again is repeated until the focal returns within ``max_focal_spread`` of a value of
    an earlier pass; a focal that has not after this many passes is not determined (a drift
    along a flat valley keeps going one way: 8 % per pass on the synthetic forward drive)."""
    min_focal_factor: float = 0.05
    """Smallest plausible focal, times max(width, height) (a 170 degree field of view)."""
    max_focal_factor: float = 20.0
    """Largest plausible focal, times max(width, height) (a 3 degree field of view)."""
    max_radial_change: float = 0.5
    """Largest relative change of the radius by radial distortion inside the image (a SIMPLE_RADIAL
    or RADIAL camera bending the corners by more is a fisheye and needs a fisheye model)."""
    exif_focal_tolerance: float = 0.1
    """Where the pairs do not determine a camera's focal but its files' EXIF gives one, a freed
    fit must keep it within this relative distance of the EXIF value (rounded 35 mm equivalents
    and crops make EXIF good to a few per cent; along a direction the data leave flat, as in
    forward motion, adjustment drifts farther)."""
    max_decision_observations: int = 100_000
    """The decision (hypotheses, free against held, the fixed-point check) runs on a random sample
    of whole tracks holding about this many observations when the capture has more than twice as
    many; the chosen intrinsics are then refined once on all of them. The intrinsics are a
    property of the capture, not of each image: a sample spread over every image decides them as
    well, and the decision's cost (three to eight refinements) stops growing with the sequence's
    length. The sample costs that one more refinement on all tracks, so it is drawn only where it
    is at most half of them (a decision of three refinements on a larger sample would cost more
    than on all tracks). 0: no sample."""
    min_observations: int = 15
    """A registered image needs at least this many inlier observations after refinement (COLMAP's
    min_num_matches)."""
    min_pose_condition: float = 1e-3
    """Smallest accepted ratio of the smallest to the largest singular value of an image's pose
    Jacobian (translation scaled by the median depth of its points)."""


@dataclass(frozen=True)
class IntrinsicsDecision:
    """What ``select_intrinsics`` chose and why.

    prior_focal: (C,) focal the held fit used; freed: names of the parameters left free
    ('focal', 'distortion'); kept: inlier observations of each fit tried (name -> count);
    reasons: one line per rejected fit (a sign that the capture is weak: the pipeline warns);
    notes: one line per fit not taken because a simpler one explains the data as well (the
    distortion held by ``distortion_criterion``: normal for an undistorted camera).
    """

    prior_focal: np.ndarray
    freed: tuple[str, ...]
    kept: dict[str, int]
    reasons: tuple[str, ...]
    notes: tuple[str, ...] = ()


def corner_radius(params: np.ndarray, size: np.ndarray) -> float:
    """Largest radius of the four image corners in normalised (distorted) coordinates.

    params: (8,) OpenCV layout; size: (2,) width, height in pixels (corners at 0 and w, h).
    """
    fx, fy, cx, cy = params[:4]
    w, h = float(size[0]), float(size[1])
    x = (np.array([0.0, w]) - cx) / fx
    y = (np.array([0.0, h]) - cy) / fy
    return float(np.sqrt(np.max(x[:, None] ** 2 + y[None, :] ** 2)))


def distortion_problem(params: np.ndarray, size: np.ndarray, max_radial_change: float = 0.5) -> str | None:
    """None when the radial distortion of ``params`` is plausible over the image, else why not.

    Plausible: over undistorted radii up to the one that reaches the image corner, the radial map
    ``g(r) = r (1 + k1 r^2 + k2 r^4)`` keeps rising (``g' > 0``: the projection is monotonic, so
    every pixel has one ray and undistortion converges) and changes the radius by at most
    ``max_radial_change`` of itself.
    """
    k1, k2 = float(params[4]), float(params[5])
    if k1 == 0.0 and k2 == 0.0:
        return None
    rc = corner_radius(params, size)
    r = np.linspace(0.0, rc / (1.0 - max_radial_change), 256)[1:]
    r2 = r * r
    slope = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2
    change = np.abs(k1 * r2 + k2 * r2 * r2)
    # the undistorted radii up to the first that lands on the corner radius (a fold before it
    # means some pixels near the corners see no ray, or two)
    inside = np.cumprod(r * (1.0 + k1 * r2 + k2 * r2 * r2) <= rc).astype(bool)
    inside[: min(2, inside.shape[0])] = True
    if np.any(slope[inside] <= 0.0):
        return f"distortion k1={k1:.4g}, k2={k2:.4g} folds the projection inside the image"
    if np.any(change[inside] > max_radial_change):
        return (
            f"distortion k1={k1:.4g}, k2={k2:.4g} moves the image corners by more than "
            f"{max_radial_change:.0%} of their radius (corner radius {rc:.3f})"
        )
    return None


def camera_problems(cameras: Cameras, config: IntrinsicsConfig = IntrinsicsConfig()) -> list[str]:
    """One line per implausible camera of ``cameras`` (empty when all are plausible): non-finite
    parameters, a focal outside [min, max]_focal_factor * max side, a principal point outside the
    image, or a distortion ``distortion_problem`` rejects."""
    out = []
    for c in range(cameras.num_cameras):
        p, size = cameras.params[c], cameras.sizes[c]
        scale = float(max(size))
        if not np.all(np.isfinite(p)):
            out.append(f"camera {c}: non-finite intrinsics {np.round(p, 4).tolist()}")
            continue
        for f in p[:2]:
            if not config.min_focal_factor * scale <= f <= config.max_focal_factor * scale:
                out.append(
                    f"camera {c}: focal {f:.1f} px outside the plausible range for a {scale:.0f} px image"
                )
                break
        if not (0.0 <= p[2] <= size[0] and 0.0 <= p[3] <= size[1]):
            out.append(f"camera {c}: principal point ({p[2]:.1f}, {p[3]:.1f}) outside the image")
        why = distortion_problem(p, size, config.max_radial_change)
        if why is not None:
            out.append(f"camera {c}: {why}")
    return out


def image_problems(
    poses: Poses,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    points: np.ndarray,
    tracks: Tracks,
    inlier: np.ndarray,
    config: IntrinsicsConfig = IntrinsicsConfig(),
) -> dict[int, str]:
    """Registered images that a refined reconstruction does not support: image -> why.

    inlier: (O,) bool, the observations of ``tracks`` that the refinement kept as inliers. An image
    fails with fewer than ``min_observations`` inliers, with a non-finite pose, or with a pose
    Jacobian (of its inlier observations, points held, translation scaled by their median depth)
    whose singular values span more than 1 / ``min_pose_condition`` (the observations do not fix
    all 6 degrees of freedom, e.g. all on a line or a few pixels apart).
    """
    out: dict[int, str] = {}
    registered = np.flatnonzero(poses.registered)
    counts = np.bincount(tracks.image_ids[inlier], minlength=poses.R.shape[0])
    for i in registered:
        R, t = poses.R[i], poses.t[i]
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            out[int(i)] = "non-finite pose"
            continue
        if counts[i] < config.min_observations:
            out[int(i)] = f"{counts[i]} inlier observations after refinement (< {config.min_observations})"
            continue
        obs = np.flatnonzero(inlier & (tracks.image_ids == i))
        X = points[tracks.point_ids[obs]] @ R.T + t  # (n, 3) camera coordinates
        p = cameras.params[int(camera_of_image[i])]
        z = X[:, 2]
        if np.median(z) <= 0 or not np.all(np.isfinite(X)):
            out[int(i)] = "its points are behind the camera"
            continue
        depth = float(np.median(np.abs(z)))
        x, y = X[:, 0] / z, X[:, 1] / z
        # pinhole Jacobian of the pixel (u, v) wrt camera coordinates, times d Xc / d (w, t)
        Jx = np.zeros((obs.shape[0], 2, 3))
        Jx[:, 0, 0], Jx[:, 0, 2] = p[0] / z, -p[0] * x / z
        Jx[:, 1, 1], Jx[:, 1, 2] = p[1] / z, -p[1] * y / z
        skew = np.zeros((obs.shape[0], 3, 3))  # d Xc / d w = -[Xc]_x
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = X[:, 2], -X[:, 1], X[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = -X[:, 2], X[:, 1], -X[:, 0]
        J = np.concatenate([Jx @ skew, Jx * depth], 2).reshape(-1, 6)
        s = np.linalg.svd(J, compute_uv=False)
        cond = s[-1] / max(s[0], 1e-300)
        if not cond >= config.min_pose_condition:
            out[int(i)] = (
                f"ill-conditioned pose (singular value ratio {cond:.2g} < {config.min_pose_condition:g})"
            )
    return out


def distortion_statistic(
    ref: RefineResult, prior: Cameras, camera_of_image: np.ndarray, ba: BAConfig
) -> tuple[float, float]:
    """(statistic, penalty): does the data determine the distortion that ``ref`` freed?

    ref: a refinement whose bundle adjustment ``ba`` freed the focal and the distortion; prior: the
    cameras it started from (their distortion is the value held). Two adjustments of ``ref``'s
    kept observations, started from ``ref``: ``ba`` as it is (cost C1, n residuals), and with the
    distortion put back at the prior's and held (C0). Statistic: ``n (C0 - C1) / C1``, the cost
    increase in units of the residual variance (the likelihood-ratio statistic for Gaussian noise);
    penalty: BIC's ``k ln n`` for the k distortion variables of all cameras. The data determine
    the distortion when statistic > penalty. A held adjustment that does not reach a finite cost
    gives an infinite statistic (the distortion is then kept free, as without the test).
    """
    from glob3r_ns.bundle_adjustment import bundle_adjust, free_intrinsics

    poses, points, tracks = ref.poses, ref.points, ref.tracks
    only_distortion = replace(ba, refine_focal=False, refine_principal_point=False, refine_distortion=True)
    used = np.unique(np.asarray(camera_of_image)[tracks.image_ids[poses.registered[tracks.image_ids]]])
    k = free_intrinsics(ref.cameras.model, only_distortion).shape[0] * used.size
    if k == 0:  # a model without distortion: nothing to test
        return np.inf, 0.0
    free = bundle_adjust(poses, ref.cameras, camera_of_image, points, tracks, ba)
    held_cams = replace(ref.cameras, params=np.array(free.cameras.params))
    held_cams.params[:, 4:] = prior.params[:, 4:]
    held = bundle_adjust(
        free.poses, held_cams, camera_of_image, free.points, tracks, replace(ba, refine_distortion=False)
    )
    n = 2 * int(np.isfinite(free.residuals).all(1).sum())
    if not (np.isfinite(held.final_cost) and free.final_cost > 0 and n > 0):
        return np.inf, k * np.log(max(n, 2))
    return float(n * (held.final_cost - free.final_cost) / free.final_cost), float(k * np.log(n))


def focal_uncertainty(
    poses: Poses,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    points: np.ndarray,
    tracks: Tracks,
    ba: BAConfig,
    camera: int = 0,
    target: float = 9.0,
    max_step: float = 0.16,
) -> float:
    """Relative standard deviation of one camera's focal, from the profile of the adjustment's cost.

    The focal of ``camera`` is scaled by ``1 +- step`` and held while poses and points are adjusted
    again on the same observations (``ba`` with the intrinsics held; the result's own
    state gives the centre). With n residuals and cost C0 there, the likelihood-ratio statistic
    ``n (C+ + C- - 2 C0) / (2 C0)`` (in residual variances, as ``distortion_statistic``) is
    ``step^2 / sigma^2`` for a quadratic profile. The step starts at 1 % and is rescaled once or
    twice so that the statistic is near ``target`` (3 sigma: the robust loss has not yet flattened
    the profile, nor the adjustment's tolerance blurred it). Returns sigma as a fraction of the
    focal (the formal one: correlated localisation errors make the true spread larger), or inf
    where even ``max_step`` leaves the profile flat (statistic below 1: the data do not determine
    the focal to that). Costs two to six adjustments.
    """
    from glob3r_ns.bundle_adjustment import bundle_adjust

    held = replace(_held(ba), function_tolerance=min(ba.function_tolerance, 1e-9))
    centre = bundle_adjust(poses, cameras, camera_of_image, points, tracks, held)
    n = 2 * int(np.isfinite(centre.residuals).all(1).sum())
    c0 = centre.final_cost
    if not (np.isfinite(c0) and c0 > 0 and n > 0):
        return float("nan")

    def statistic(step: float) -> float:
        sides = []
        for sign in (1.0, -1.0):
            cams = replace(centre.cameras, params=np.array(centre.cameras.params))
            cams.params[camera, :2] *= 1.0 + sign * step
            sides.append(bundle_adjust(centre.poses, cams, camera_of_image, centre.points, tracks, held).final_cost)
        return float(n * (sides[0] + sides[1] - 2.0 * c0) / (2.0 * c0))

    step, stat = 0.01, statistic(0.01)
    for _ in range(2):
        if 0.25 * target <= stat <= 4.0 * target or (step >= max_step and stat < target):
            break
        step = min(max_step, step * np.sqrt(target / stat)) if stat > 0 else max_step
        stat = statistic(step)
    if not stat >= 1.0:
        return float("inf")
    return float(step / np.sqrt(stat))


def per_image_cameras(cameras: Cameras, camera_of_image: np.ndarray) -> Cameras:
    """(N,) cameras, image i's a copy of its camera ``camera_of_image[i]`` (camera index = image index)."""
    cams = np.asarray(camera_of_image)
    return replace(cameras, params=np.array(cameras.params[cams]), sizes=np.array(cameras.sizes[cams]))


def focal_split(ref: RefineResult, camera_of_image: np.ndarray, ba: BAConfig, max_iterations: int = 20):
    """A proposal to split one camera of ``ref`` in two by its images' own focals, or None.

    From ``ref`` each image gets a camera of its own and one adjustment (the focals free, the rest
    of the intrinsics held, at most ``max_iterations`` iterations: it only proposes) gives each
    registered image its own focal. Within each camera the images' log focals are sorted, and the
    widest gap between neighbours is where a zoom (or a second lens of the same image size) would
    split them; the camera with the widest gap is split there. Returns ``(camera_of_image, cameras,
    gap)``: the new (N,) camera index (the upper group gets camera C; unregistered images keep
    their camera), the C + 1 cameras (the new one a copy of the split camera at the ratio of the
    groups' median focals) and the gap as a ratio; None when no camera has two registered images,
    or the widest gap is none (every image at the same focal: pure rotation, a static camera).
    Whether to take the split is the caller's test (``pipeline._focals_differ``): here the
    per-image focals also absorb each image's own systematic errors (a rolling shutter:
    tum_fr1_rpy spreads 0.75-1.13x), so a gap proves nothing by itself.
    """
    from glob3r_ns.bundle_adjustment import bundle_adjust

    cams = np.asarray(camera_of_image)
    reg = np.asarray(ref.poses.registered, bool)
    counts = np.bincount(cams[reg], minlength=ref.cameras.num_cameras)
    if counts.max(initial=0) < 2:
        return None
    own_ba = replace(focal_only(ba), max_iterations=max_iterations)
    own = bundle_adjust(ref.poses, per_image_cameras(ref.cameras, cams), np.arange(cams.size), ref.points,
                        ref.tracks, own_ba)
    log_f = np.log(own.cameras.params[:, 0])
    best = None
    for c in np.flatnonzero(counts >= 2):
        members = np.flatnonzero(reg & (cams == c))
        if not np.isfinite(log_f[members]).all():
            continue
        values = np.sort(log_f[members])
        k = int(np.argmax(np.diff(values)))
        gap = float(values[k + 1] - values[k])
        if best is None or gap > best[1]:
            best = (int(c), gap, 0.5 * (values[k] + values[k + 1]))
    if best is None:
        return None
    c, gap, cut = best
    upper = (cams == c) & reg & (log_f > cut)
    lower = (cams == c) & reg & ~upper
    if not (upper.any() and lower.any()):  # every image at one focal (no gap): nothing to split
        return None
    split = np.array(cams)
    split[upper] = ref.cameras.num_cameras
    params = np.concatenate([ref.cameras.params, ref.cameras.params[c : c + 1]])
    params[-1, :2] *= float(np.exp(np.median(log_f[upper]) - np.median(log_f[lower])))
    sizes = np.concatenate([ref.cameras.sizes, ref.cameras.sizes[c : c + 1]])
    return split, replace(ref.cameras, params=params, sizes=sizes), float(np.expm1(gap))


def _distortion_not_determined(ref: RefineResult, prior: Cameras, camera_of_image: np.ndarray, ba: BAConfig):
    """None when the data determine the distortion ``ref`` freed (``distortion_statistic``), else
    a line saying they do not."""
    stat, penalty = distortion_statistic(ref, prior, camera_of_image, ba)
    if stat > penalty:
        log.info("distortion determined: held, the cost rises by %.1f residual variances (BIC penalty %.1f)",
                 stat, penalty)
        return None
    return (
        f"the data do not determine its distortion (held at the prior, the cost rises by {stat:.1f} residual "
        f"variances, no more than the BIC penalty {penalty:.1f})"
    )


def _held(ba: BAConfig) -> BAConfig:
    return replace(ba, refine_focal=False, refine_principal_point=False, refine_distortion=False)


def focal_only(ba: BAConfig) -> BAConfig:
    """``ba`` with the focals free and the principal point and distortion held (the zoom check:
    ``focal_split`` proposes with it and ``pipeline._focals_differ`` tests the proposal with it)."""
    return replace(ba, refine_focal=True, refine_principal_point=False, refine_distortion=False)


def kept_observations(ref: RefineResult, threshold: float) -> int:
    """Observations of a refinement in registered images within ``threshold`` pixels."""
    e = ref.reprojection_error
    return int(np.sum(np.isfinite(e) & (e <= threshold)))


def decision_sample(tracks: Tracks, max_observations: int, seed: int = 0) -> np.ndarray | None:
    """(P,) bool: whole tracks drawn at random until about ``max_observations`` observations, or
    None when the tracks hold no more than twice that (or ``max_observations`` is 0): decide on
    all (``IntrinsicsConfig.max_decision_observations``)."""
    lengths = tracks.track_lengths()
    if max_observations <= 0 or int(lengths.sum()) <= 2 * max_observations:
        return None
    order = np.random.default_rng(seed).permutation(tracks.num_points)
    take = order[np.cumsum(lengths[order]) <= max_observations]
    mask = np.zeros(tracks.num_points, dtype=bool)
    mask[take] = True
    return mask


def _score_hypotheses(factors: tuple[float, ...], search: str, score: Callable[[float], int]) -> None:
    """Call ``score`` (factor -> inlier count, -1 when it placed nothing) on the focal hypotheses
    that ``focal_search`` visits: "all" (or fewer than three factors) every factor in order;
    "climb" the prior's factor and its two neighbours, then on towards the better one while the
    score rises, and every other factor only when none of those placed anything."""
    if search == "all" or len(factors) < 3:
        for factor in factors:
            score(factor)
        return
    if search != "climb":
        raise ValueError(f"unknown focal_search {search!r}; use 'climb' or 'all'")
    order = sorted(factors)
    done: dict[int, int] = {}

    def at(k: int) -> int:
        if k not in done:
            done[k] = score(order[k])
        return done[k]

    k = int(np.argmin(np.abs(np.log(order))))  # the prior itself
    centre = at(k)
    left = at(k - 1) if k > 0 else -1
    right = at(k + 1) if k + 1 < len(order) else -1
    if max(left, right) > centre:
        step = -1 if left > right else 1
        k += step
        while 0 <= k + step < len(order) and at(k + step) > at(k):
            k += step
    if max(done.values()) < 0:
        for i in range(len(order)):
            at(i)


def select_intrinsics(
    start: Callable[[Cameras], tuple[Poses, np.ndarray, Tracks]],
    cameras: Cameras,
    camera_of_image: np.ndarray,
    refine_config: RefineConfig,
    focal_from_pairs: bool | np.ndarray,
    config: IntrinsicsConfig = IntrinsicsConfig(),
    start_sample: Callable[[Cameras], tuple[Poses, np.ndarray, Tracks]] | None = None,
    informed_prior: np.ndarray | None = None,
) -> tuple[RefineResult, IntrinsicsDecision]:
    """Refine with the intrinsics the capture determines (module docstring).

    start: cameras -> (poses, points (P, 3), tracks) of a global positioning with those cameras
        (the tracks' observations are the positioning's inliers, points indexed by them).
    start_sample: the same on a sample of the tracks (``decision_sample``), or None: the decision
        is then made on ``start``'s tracks and its chosen fit returned; with a sample, the chosen
        intrinsics are refined once more on ``start``'s tracks (held instead if that camera is
        implausible).
    cameras: the prior cameras; focal_from_pairs: the prior focal was estimated from the pairs
        (else it is an uninformed default and hypotheses around it are tried), one bool for all
        cameras or (C,) per camera: the hypotheses then scale, and the fixed-point check of a
        freed focal looks at, only the cameras whose focal the pairs did not determine.
    informed_prior: (C,) bool, the camera's prior focal is informed (its files' EXIF focal) though
        the pairs may not determine it: no hypotheses around it, but a freed focal must still
        pass the fixed-point check where ``focal_from_pairs`` is False; None: no camera's is.
    refine_config: the refinement's options with everything the caller wants free, free.
    Returns the chosen refinement and the decision.
    """
    if config.distortion_criterion not in ("bic", "inliers"):
        raise ValueError(f"unknown distortion_criterion {config.distortion_criterion!r}; use 'bic' or 'inliers'")
    decide = start if start_sample is None else start_sample
    threshold = refine_config.last_threshold
    held_config = replace(refine_config, ba=_held(refine_config.ba))
    kept: dict[str, int] = {}
    reasons: list[str] = []
    notes: list[str] = []
    bic = config.distortion_criterion == "bic"
    best: tuple[int, Cameras, RefineResult, tuple] | None = None
    from_pairs = np.broadcast_to(np.asarray(focal_from_pairs, dtype=bool), (cameras.num_cameras,))
    known = from_pairs | (False if informed_prior is None else np.asarray(informed_prior, dtype=bool))
    factors = (1.0,) if known.all() else config.focal_hypotheses
    # scoring several hypotheses needs their inliers only: the first round's looser adjustment, no
    # final one (the chosen hypothesis is refined again below, held and free). A single one is the
    # held fit itself: refined as the free fits are, so that their counts compare, and written
    # when nothing is freed
    if len(factors) == 1:
        score_config = held_config
    else:
        score_config = replace(held_config, max_error_px=held_config.max_error_px[:1], final_ba=False)

    def score(factor: float) -> int:
        """Place and score one hypothesis (-1: it placed fewer than two images); keeps the best."""
        nonlocal best
        cams = replace(cameras, params=np.array(cameras.params))
        cams.params[~known, :2] *= factor
        poses, points, tracks = decide(cams)
        if poses.registered.sum() < 2:
            return -1
        ref = refine(poses, cams, camera_of_image, points, tracks, score_config)
        n = kept_observations(ref, threshold)
        kept[f"held at {cams.params[0, 0]:.1f} px"] = n
        if best is None or n > best[0]:
            best = (n, cams, ref, (poses, points, tracks))
        return n

    _score_hypotheses(factors, config.focal_search, score)
    if best is None and start_sample is not None:  # the sample placed too little: decide on all
        return select_intrinsics(
            start, cameras, camera_of_image, refine_config, focal_from_pairs, config, None, informed_prior
        )
    if best is None:  # no hypothesis placed two images: let the caller report it
        poses, points, tracks = start(cameras)
        return refine(poses, cameras, camera_of_image, points, tracks, refine_config), IntrinsicsDecision(
            cameras.params[:, 0].copy(), (), kept, ("no focal hypothesis registered two images",)
        )
    n_held, cams, held_ref, (poses, points, tracks) = best
    if len(factors) > 1:  # the hypothesis was scored without its later rounds
        held_ref = refine(poses, cams, camera_of_image, points, tracks, held_config)
        n_held = kept["held"] = kept_observations(held_ref, threshold)
    ba = refine_config.ba
    trials = []
    if ba.refine_focal or ba.refine_distortion or ba.refine_principal_point:
        trials.append(("free", refine_config))
        if ba.refine_distortion and ba.refine_focal:
            trials.append(("focal only", replace(refine_config, ba=replace(ba, refine_distortion=False))))
    chosen, chosen_config, freed = held_ref, held_config, ()
    for name, cfg in trials:
        ref = refine(poses, cams, camera_of_image, points, tracks, cfg)
        n = kept_observations(ref, threshold)
        kept[name] = n
        problems = camera_problems(ref.cameras, config)
        if problems:
            reasons.append(f"{name} fit rejected: " + "; ".join(problems))
            continue
        if n < (1.0 - config.free_inlier_tolerance) * n_held:
            reasons.append(f"{name} fit rejected: {n} inlier observations against {n_held} held")
            continue
        # on a sample the test waits for the refinement on all tracks (below): it is a test of all
        # the observations, and a sample's statistic is not that statistic scaled
        if bic and start_sample is None and cfg.ba.refine_distortion and cfg.ba.refine_focal:
            note = _distortion_not_determined(ref, cams, camera_of_image, cfg.ba)
            if note is not None:
                notes.append(f"{name} fit not taken: {note}")
                continue
        if cfg.ba.refine_focal and not from_pairs.all():
            # an uninformed prior: the focal is determined when it is a fixed point of placing the
            # cameras with it and adjusting again; along a flat direction (forward motion) the
            # adjustment keeps drifting with the bias of the noise instead. A focal far from the
            # prior may need a few passes to get there (the first placement used the prior's
            # rotations), and where each placement moves it by a little more than the tolerance
            # it circles its fixed point: it returns to a value it had before, which a drift never
            # does. So the passes go on until the focal comes back within ``max_focal_spread`` of
            # any earlier pass's (the last pass's included: a fixed point); the fit kept is the
            # one at the value it returned to
            fits, spread = [ref], np.inf
            for _ in range(config.max_focal_passes):
                again = replace(fits[-1].cameras, params=np.array(fits[-1].cameras.params))
                p2, X2, t2 = decide(again)
                other = refine(p2, again, camera_of_image, X2, t2, cfg) if p2.registered.sum() >= 2 else None
                if other is None or camera_problems(other.cameras, config):
                    break
                f = other.cameras.params[:, 0]
                gaps = [float(np.max(np.abs(np.log(f / g.cameras.params[:, 0]))[~from_pairs])) for g in fits]
                fits.append(other)
                spread = min(gaps)
                if spread <= config.max_focal_spread:
                    ref = fits[int(np.argmin(gaps))]
                    break
            path = [g.cameras.params[:, 0] for g in fits]
            if not spread <= config.max_focal_spread:
                reasons.append(
                    f"{name} fit rejected: the focal is not determined (from {cams.params[0, 0]:.1f} px, "
                    f"placed and adjusted again {len(path) - 1} times: "
                    + " -> ".join(f"{f[0]:.1f}" for f in path) + " px)"
                )
                continue
            n = kept[name] = kept_observations(ref, threshold)
            if n < (1.0 - config.free_inlier_tolerance) * n_held:
                reasons.append(f"{name} fit rejected at its fixed point: {n} inlier observations against {n_held} held")
                continue
        if cfg.ba.refine_focal and informed_prior is not None:
            watch = np.asarray(informed_prior, dtype=bool) & ~from_pairs
            drift = np.abs(np.log(ref.cameras.params[:, 0] / cams.params[:, 0]))[watch]
            if drift.size and not np.max(drift) <= np.log1p(config.exif_focal_tolerance):
                reasons.append(
                    f"{name} fit rejected: the focal leaves its EXIF value by {100 * np.expm1(np.max(drift)):.0f} % "
                    "where the pairs do not determine it"
                )
                continue
        chosen, chosen_config = ref, cfg
        freed = tuple(
            x for x, on in (("focal", cfg.ba.refine_focal), ("distortion", cfg.ba.refine_distortion)) if on
        )
        break
    if start_sample is not None:  # decided on the sample: the chosen intrinsics on every track
        poses, points, tracks = start(cams)
        chosen = refine(poses, cams, camera_of_image, points, tracks, chosen_config)
        problems = camera_problems(chosen.cameras, config) if freed else []
        if problems:
            reasons.append("the chosen fit on all tracks rejected: " + "; ".join(problems))
            chosen, freed = refine(poses, cams, camera_of_image, points, tracks, held_config), ()
        elif bic and "distortion" in freed and "focal" in freed:
            # the distortion test on all tracks; where it holds the distortion, the focal alone is
            # refined from the same start (the focal passed the sample's checks with it free)
            note = _distortion_not_determined(chosen, cams, camera_of_image, chosen_config.ba)
            if note is not None:
                focal_config = replace(chosen_config, ba=replace(chosen_config.ba, refine_distortion=False))
                other = refine(poses, cams, camera_of_image, points, tracks, focal_config)
                if not camera_problems(other.cameras, config):
                    notes.append(f"the free fit on all tracks not taken: {note}")
                    chosen, chosen_config, freed = other, focal_config, ("focal",)
        kept["all tracks"] = kept_observations(chosen, threshold)
    decision = IntrinsicsDecision(cams.params[:, 0].copy(), freed, kept, tuple(reasons), tuple(notes))
    log.info(
        "intrinsics: prior focal %s px, freed %s; inlier observations %s%s%s",
        np.round(decision.prior_focal, 1).tolist(),
        list(freed) or "nothing",
        "(decided on a sample of the tracks) " if start_sample is not None else "",
        kept,
        "".join(f"; {r}" for r in reasons + notes),
    )
    return chosen, decision


def relative_poses_for_focal(matches: list, cameras: Cameras, camera_of_image: np.ndarray) -> list:
    """The pairs' relative poses recomputed from their fundamental matrices with ``cameras``
    (``E = K_j^T F K_i``, the cheirality-checked decomposition; a pair whose translation was zero
    (low parallax, the frontend used a homography) gets the rotation of the least-squares
    homography of its inliers). Pairs without F are returned unchanged. Used when the focal a
    frontend assumed is replaced by another hypothesis: the rotations depend on it.
    """
    import cv2

    from glob3r_ns.geometry import project_to_so3

    out = []
    for m in matches:
        if m.F is None:
            out.append(m)
            continue
        Ki, Kj = cameras.K(int(camera_of_image[m.i])), cameras.K(int(camera_of_image[m.j]))
        if not np.any(m.t_ji):
            H, _ = cv2.findHomography(m.uv_i, m.uv_j, 0)
            if H is None:
                out.append(m)
                continue
            M = np.linalg.inv(Kj) @ H @ Ki
            out.append(replace(m, R_ji=project_to_so3(M if np.linalg.det(M) > 0 else -M)))
            continue
        # E's decomposition gives R and t up to the four-fold choice that the cheirality vote of
        # recoverPose makes: an evenly strided subset of the inliers votes the same (its cost is
        # the triangulation of every point it is given, four times)
        step = max(1, m.uv_i.shape[0] // _CHEIRALITY_POINTS)
        uv_i, uv_j = m.uv_i[::step], m.uv_j[::step]
        xi = cv2.undistortPoints(uv_i.reshape(-1, 1, 2), Ki, np.zeros(4)).reshape(-1, 2)
        xj = cv2.undistortPoints(uv_j.reshape(-1, 1, 2), Kj, np.zeros(4)).reshape(-1, 2)
        U, _, Vt = np.linalg.svd(Kj.T @ m.F @ Ki)
        E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt
        _, R, t, _, _ = cv2.recoverPose(E, xi, xj, np.eye(3), distanceThresh=1e4)
        t = np.asarray(t, np.float64).ravel()
        out.append(replace(m, R_ji=np.asarray(R, np.float64), t_ji=t / max(np.linalg.norm(t), 1e-12)))
    return out

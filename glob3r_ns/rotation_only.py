"""Pure rotation: a camera that turned without moving, detected after the reconstruction.

A camera that only rotates sees every image pair related by the infinite homography
``H = K_j R_ji K_i^-1``: the images carry no parallax, so positions and depths cannot be
estimated and whatever baseline the pipeline reports is made up (and the focal length with it).

Detection (``check_pure_rotation``), per image pair with enough shared track points, using the
widest pairs (largest rotation between them), where parallax would show first:
1. the observations are undistorted with the reconstruction's camera and a homography is fitted
   with RANSAC (``inlier_px`` at working resolution); a pair with parallax fails here;
2. a flat scene seen while moving also gives a homography, but ``K^-1 H K`` is then no rotation
   for any focal ``f``: the pair counts as rotation-only when some ``f`` makes
   ``K_f^-1 H K_f`` (normalised to det 1) orthogonal to ``max_orthogonality_error``
   (spread of its singular values), and the pair rotates by at least ``min_angle_deg`` (a near
   identity homography says nothing).
The images are a pure rotation when at least ``min_fraction`` of the tested pairs are; the focal
length is the median of the pairs' ``f``.

``rotation_only_reconstruction`` then writes what can be known: the rotations, every camera at
the origin (t = 0), the homographies' focal length with the principal point at the image centre
and no distortion, and each point as a direction on the unit sphere (mean of its rays).
``handle_pure_rotation`` is the commands' policy: a pure rotation without ``--rotation-only`` is
an error (no made-up baseline is written); with it, the rotation-only result. A camera that did
not move at all (no pair turns by ``min_angle_deg``: a tripod, a static video) triangulates no
point either, and is an error with or without ``--rotation-only``: its focal is unknown.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from glob3r_ns.geometry import pixels_to_rays, rotation_angle_deg
from glob3r_ns.types import Poses, Reconstruction

__all__ = [
    "PureRotationError",
    "RotationCheck",
    "check_pure_rotation",
    "handle_pure_rotation",
    "rotation_only_reconstruction",
]

logger = logging.getLogger(__name__)

_MIN_ANGLE_DEG = 2.0  # a pair turning less says nothing about a rotation (``check_pure_rotation``)


class PureRotationError(RuntimeError):
    """The camera only rotated and no rotation-only result was asked for."""


@dataclass(frozen=True)
class RotationCheck:
    """What ``check_pure_rotation`` found.

    pairs_tested: pairs with enough shared points and rotation; pairs_rotation: of those, the
    ones a rotation homography explains; focal: median focal length (working pixels of camera 0)
    of those pairs, or None; pure_rotation: the verdict.
    """

    pure_rotation: bool
    pairs_tested: int
    pairs_rotation: int
    focal: float | None


def _track_pairs(recon: Reconstruction, min_shared: int, min_angle_deg: float, max_pairs: int):
    """Widest pairs (i, j, uv_i, uv_j) of registered images sharing >= ``min_shared`` track
    points: for each image its partner with the largest rotation, widest first."""
    import scipy.sparse as sp

    tracks, reg = recon.tracks, recon.poses.registered
    keep = reg[tracks.image_ids]
    if not keep.any():
        return []
    n = len(recon.names)
    A = sp.csr_matrix(
        (np.ones(int(keep.sum())), (tracks.image_ids[keep], tracks.point_ids[keep])),
        shape=(n, tracks.num_points),
    )
    A.data[:] = 1.0
    covis = (A @ A.T).toarray()
    R = recon.poses.R
    angles = rotation_angle_deg(np.einsum("aij,bkj->abik", R, R).reshape(-1, 3, 3)).reshape(n, n)
    ok = (covis >= min_shared) & (angles >= min_angle_deg)
    np.fill_diagonal(ok, False)
    chosen = {}
    for i in np.flatnonzero(ok.any(1)):
        j = int(np.flatnonzero(ok[i])[np.argmax(angles[i, ok[i]])])
        chosen[(min(i, j), max(i, j))] = angles[i, j]
    pairs = sorted(chosen, key=lambda ij: -chosen[ij])[:max_pairs]
    used = np.unique(np.array(pairs, dtype=np.int64).reshape(-1))
    obs = np.flatnonzero(keep & np.isin(tracks.image_ids, used))
    x = np.zeros((tracks.image_ids.shape[0], 2))
    x[obs] = _undistorted(recon, tracks.image_ids[obs], tracks.uv[obs])  # once per observation
    out = []
    for i, j in pairs:
        oi, oj = obs[tracks.image_ids[obs] == i], obs[tracks.image_ids[obs] == j]
        _, ai, aj = np.intersect1d(tracks.point_ids[oi], tracks.point_ids[oj], return_indices=True)
        out.append((int(i), int(j), x[oi[ai]], x[oj[aj]]))
    return out


def _undistorted(recon: Reconstruction, image_ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(O, 2) undistorted pixel offsets from the principal point, ``f * (x, y)`` of each ray."""
    out = np.zeros(uv.shape, dtype=np.float64)
    cams = recon.camera_of_image[image_ids]
    for c in np.unique(cams):
        sel = cams == c
        p = recon.cameras.params[c]
        rays = pixels_to_rays(uv[sel], p)
        out[sel] = rays[:, :2] / rays[:, 2:] * p[0]
    return out


def _image_pairs(recon: Reconstruction, images, min_angle_deg: float, max_pairs: int):
    """For a reconstruction whose tracks are too few to test: SIFT matches (ratio test) of the
    widest overlapping pairs of registered images, (i, j, uv_i, uv_j) (+0.5 pixel centres)."""
    import cv2

    reg = np.flatnonzero(recon.poses.registered)
    if reg.size < 2:
        return []
    R = recon.poses.R
    fov = np.degrees(2 * np.arctan(recon.cameras.sizes[:, 0].max() / (2 * recon.cameras.params[:, 0].max())))
    sift = cv2.SIFT_create(nfeatures=1500)
    feats: dict[int, tuple] = {}

    def features(i: int):
        if i not in feats:
            grey = cv2.cvtColor(np.ascontiguousarray(images.images[i]), cv2.COLOR_RGB2GRAY)
            kps, desc = sift.detectAndCompute(grey, None)
            feats[i] = (np.array([k.pt for k in kps], np.float64).reshape(-1, 2) + 0.5, desc)
        return feats[i]

    starts = reg[np.unique(np.linspace(0, reg.size - 1, min(reg.size, max_pairs)).round().astype(int))]
    out = []
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    for i in starts:
        ang = rotation_angle_deg(np.einsum("ij,bkj->bik", R[i], R[reg]))
        ok = (ang >= min_angle_deg) & (ang <= 0.5 * fov)
        if not ok.any():
            continue
        j = int(reg[ok][np.argmax(ang[ok])])
        (ki, di), (kj, dj) = features(int(i)), features(j)
        if di is None or dj is None or len(di) < 2 or len(dj) < 2:
            continue
        knn = matcher.knnMatch(di, dj, k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
        if good:
            uv_i, uv_j = ki[[m.queryIdx for m in good]], kj[[m.trainIdx for m in good]]
            xi = _undistorted(recon, np.full(len(good), int(i)), uv_i)
            xj = _undistorted(recon, np.full(len(good), j), uv_j)
            out.append((int(i), j, xi, xj))
    return out


def _orthogonality(H: np.ndarray, f: float) -> float:
    """Spread of the singular values of K_f^-1 H K_f normalised to det 1 (0 = a rotation)."""
    K = np.diag([f, f, 1.0])
    Kinv = np.diag([1.0 / f, 1.0 / f, 1.0])
    M = Kinv @ H @ K
    det = np.linalg.det(M)
    if not np.isfinite(det) or abs(det) < 1e-12:
        return np.inf
    M = M / np.cbrt(det)
    s = np.linalg.svd(M, compute_uv=False)
    return float((s[0] - s[2]) / s[1])


def _best_focal(H: np.ndarray, f0: float) -> tuple[float, float]:
    """(f, orthogonality error) minimising ``_orthogonality`` over f in [f0 / 4, 4 f0]."""
    from scipy.optimize import minimize_scalar

    grid = f0 * np.exp(np.linspace(np.log(0.25), np.log(4.0), 41))
    errs = [_orthogonality(H, f) for f in grid]
    k = int(np.argmin(errs))
    lo, hi = np.log(grid[max(k - 1, 0)]), np.log(grid[min(k + 1, len(grid) - 1)])
    res = minimize_scalar(lambda lf: _orthogonality(H, float(np.exp(lf))), bounds=(lo, hi), method="bounded")
    f = float(np.exp(res.x))
    return f, _orthogonality(H, f)


def check_pure_rotation(
    recon: Reconstruction,
    images=None,
    *,
    min_shared: int = 30,
    max_pairs: int = 30,
    inlier_px: float = 1.5,
    min_inlier_fraction: float = 0.9,
    min_angle_deg: float = _MIN_ANGLE_DEG,
    max_orthogonality_error: float = 0.01,
    min_fraction: float = 0.8,
) -> RotationCheck:
    """Whether ``recon``'s images are consistent with a camera that only rotated (module doc).

    images: the ``ImageSet`` (working resolution); used to match the widest pairs directly when
    the reconstruction has too few points to test (a pure rotation triangulates almost none).
    """
    import cv2

    pairs = _track_pairs(recon, min_shared, min_angle_deg, max_pairs)
    if len(pairs) < 3 and images is not None:  # too few points to tell (a rotation triangulates none)
        pairs = _image_pairs(recon, images, min_angle_deg, min(max_pairs, 5))
    tested, focals = 0, []
    for i, j, xi, xj in pairs:  # undistorted pixels, centred on the principal point
        ci, cj = int(recon.camera_of_image[i]), int(recon.camera_of_image[j])
        pi = recon.cameras.params[ci]
        if ci != cj or xi.shape[0] < min_shared:
            continue  # one focal per pair: the test assumes a shared camera
        H, mask = cv2.findHomography(xi, xj, cv2.RANSAC, inlier_px)
        tested += 1
        if H is None or mask is None or float(mask.mean()) < min_inlier_fraction:
            continue
        f, err = _best_focal(H, float(pi[0]))
        if err <= max_orthogonality_error:
            focals.append(f)
    pure = tested > 0 and len(focals) >= min_fraction * tested
    focal = float(np.median(focals)) if focals else None
    logger.info("pure rotation check: %d of %d pairs explained by a rotation", len(focals), tested)
    return RotationCheck(pure, tested, len(focals), focal)


def rotation_only_reconstruction(recon: Reconstruction, focal: float) -> Reconstruction:
    """``recon`` with every camera at the origin, focal ``focal`` (working pixels of camera 0,
    scaled to each camera's size), principal point at the image centre, no distortion, and each
    point the unit direction of the mean of its rays (a point at unit distance)."""
    cams = recon.cameras
    params = np.zeros_like(cams.params)
    size0 = float(cams.sizes[0].max())
    for c in range(cams.num_cameras):
        w, h = (float(v) for v in cams.sizes[c])
        f = focal * max(w, h) / size0
        params[c, :4] = (f, f, w / 2.0, h / 2.0)
    cameras = replace(cams, params=params)
    poses = Poses(R=recon.poses.R.copy(), t=np.zeros_like(recon.poses.t), registered=recon.poses.registered)
    tracks = recon.tracks
    p = params[recon.camera_of_image[tracks.image_ids]]
    x = (tracks.uv[:, 0] - p[:, 2]) / p[:, 0]
    y = (tracks.uv[:, 1] - p[:, 3]) / p[:, 1]
    rays = np.stack([x, y, np.ones_like(x)], 1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    world = np.einsum("oji,oj->oi", poses.R[tracks.image_ids], rays)  # R^T ray
    acc = np.zeros((tracks.num_points, 3))
    np.add.at(acc, tracks.point_ids, world)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    points = acc / np.maximum(norm, 1e-12)
    cam_pts = np.einsum("oij,oj->oi", poses.R[tracks.image_ids], points[tracks.point_ids])
    uv = np.stack(
        [
            p[:, 0] * cam_pts[:, 0] / cam_pts[:, 2] + p[:, 2],
            p[:, 1] * cam_pts[:, 1] / cam_pts[:, 2] + p[:, 3],
        ],
        1,
    )
    error = np.linalg.norm(uv - tracks.uv, axis=1)
    return replace(recon, poses=poses, cameras=cameras, points=points, reprojection_error=error, dense=None)


def handle_pure_rotation(result, rotation_only: bool, option: str, console=None):
    """The commands' policy on a ``PipelineResult``: unchanged when the camera moved; a
    PureRotationError (nothing written) for a pure rotation without ``rotation_only``; else the
    rotation-only result (``rotation_only_reconstruction``). A reconstruction without a single
    observation that is no pure rotation (the camera did not move) is a PureRotationError either
    way. ``console`` prints the notes."""
    check = check_pure_rotation(result.reconstruction, result.images)
    rec = result.reconstruction
    if not check.pure_rotation and rec.tracks.num_observations == 0:
        # a static camera (no pair even rotates) or motion too small for any triangulation
        # angle: the poses rest on rotation averaging alone and nothing supports them
        turned = "" if check.pairs_tested else f", and no two of them turn by {_MIN_ANGLE_DEG:g} deg or more"
        raise PureRotationError(
            f"no 3D point could be triangulated from the {rec.num_registered} registered images of "
            f"{result.images.root}: the camera barely moved (no parallax{turned}), so neither positions "
            "nor the focal length can be estimated; capture the scene while moving the camera"
        )
    if not check.pure_rotation:
        if rotation_only and console is not None:
            console.print(
                f"[yellow]{option}: the camera moved ({check.pairs_rotation} of {check.pairs_tested} tested "
                "pairs are a pure rotation); writing the full reconstruction[/yellow]"
            )
        return result
    what = (
        f"the camera only rotated: {check.pairs_rotation} of {check.pairs_tested} image pairs of "
        f"{result.images.root} are related by a rotation about the camera centre, without parallax, "
        "so positions and depths cannot be estimated"
    )
    if not rotation_only:
        raise PureRotationError(
            f"{what}; pass {option} for a rotation-only result (one centre, focal length from the "
            "homographies), or capture the scene while moving the camera"
        )
    recon = rotation_only_reconstruction(result.reconstruction, check.focal)
    if console is not None:
        console.print(
            f"[yellow]warning: {what}; {option}: writing the rotations, one camera centre and focal "
            f"{check.focal:.1f} px (working resolution); points are directions at unit distance[/yellow]"
        )
    return replace(result, reconstruction=recon)

"""Pose accuracy of a reconstruction against ground truth.

Predictions and ground truth are matched by image basename. The prediction's world frame is
unknown up to a similarity, so:

- RRA@k / RTA@k / AUC@k compare *relative* poses of every pair of ground-truth images
  (i < j): the relative rotation error ``angle(R_ji_pred^T R_ji_gt)`` and the angle between the
  relative translation directions ``t_ji`` (``x_j = R_ji x_i + t_ji``), both invariant to a
  similarity of the world. A pair with an image the method did not register gets an infinite
  error, so it counts as a failure at every threshold.
- AUC@k: per pair the error is ``max(rotation error, translation-direction error)``; the AUC is
  the area under the recall curve ``r(d) = P(error < d)`` for ``d`` in [0, k] degrees divided by
  k, i.e. ``mean(max(0, 1 - error / k))`` over all pairs (the exact integral, as SuperGlue /
  LoFTR / pixsfm compute pose AUC, applied to the max-error of VGGSfM / ACE0's "AUC@30"; it
  reproduces the COLMAP anchors in shared/data/README.md). ``pose_auc(..., step_deg=1.0)`` is
  VGGSfM's histogram variant (mean recall at d = 1, 2, ..., k), which reads slightly higher.
- ATE: RMSE of registered camera centres after a Sim(3) Umeyama alignment of predicted to
  ground-truth centres (in ground-truth units), and the same divided by the scene extent (the
  largest distance between two ground-truth camera centres).
- Focal error: mean of ``|f_pred - f_gt| / f_gt`` over registered images, focal lengths in
  pixels of the ground-truth image size.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from glob3r_ns.evaluation.ground_truth import GroundTruth
from glob3r_ns.geometry import angle_between_deg, relative_pose, rotation_angle_deg, umeyama
from glob3r_ns.types import Poses

__all__ = [
    "Alignment",
    "PairErrors",
    "PoseMetrics",
    "align_centers",
    "match_to_ground_truth",
    "pairwise_errors",
    "pose_auc",
    "pose_metrics",
]

THRESHOLDS_DEG = (1.0, 5.0, 15.0)


@dataclass(frozen=True)
class PairErrors:
    """Errors of all ground-truth pairs (P = N (N - 1) / 2 for N ground-truth images).

    i, j: (P,) int rows of the ground truth, i < j.
    rotation_deg, translation_deg: (P,) float, ``inf`` where either image is unregistered.
    """

    i: np.ndarray
    j: np.ndarray
    rotation_deg: np.ndarray
    translation_deg: np.ndarray

    @property
    def max_deg(self) -> np.ndarray:
        """(P,) ``max(rotation, translation)`` error per pair, the quantity AUC is computed on."""
        return np.maximum(self.rotation_deg, self.translation_deg)


@dataclass(frozen=True)
class Alignment:
    """Sim(3) that maps predicted centres onto ground truth: ``c_gt ~ scale * R @ c_pred + t``.

    rows: (M,) ground-truth rows used (registered in the prediction).
    centers_aligned: (M, 3) predicted centres after the alignment; centers_gt: (M, 3).
    """

    scale: float
    R: np.ndarray
    t: np.ndarray
    rows: np.ndarray
    centers_aligned: np.ndarray
    centers_gt: np.ndarray


@dataclass(frozen=True)
class PoseMetrics:
    """Pose accuracy of one reconstruction. Fractions are in [0, 1]; angles in degrees.

    ate_rmse / ate_rmse_relative / focal_error are NaN when they cannot be computed (fewer than
    three registered images, or no focal lengths given / no intrinsics in the ground truth).
    """

    num_images: int
    num_registered: int
    registration_rate: float
    rra1: float
    rra5: float
    rra15: float
    rta1: float
    rta5: float
    rta15: float
    auc5: float
    auc30: float
    ate_rmse: float
    ate_rmse_relative: float
    focal_error: float

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def match_to_ground_truth(
    names_pred: Sequence[str], poses_pred: Poses, gt: GroundTruth
) -> tuple[Poses, np.ndarray]:
    """Reorder predictions to the ground-truth rows by basename.

    Returns (poses, pred_index): ``poses`` has one row per ground-truth image (identity and
    ``registered=False`` where the prediction lacks the image or did not register it), and
    ``pred_index`` (N,) int is the prediction row of each ground-truth row, -1 if absent.
    Predicted names not in the ground truth are ignored.
    """
    names_pred = [Path(n).name for n in names_pred]
    if len(names_pred) != poses_pred.R.shape[0]:
        raise ValueError(f"{len(names_pred)} predicted names but {poses_pred.R.shape[0]} poses")
    if len(set(names_pred)) != len(names_pred):
        raise ValueError("predicted image basenames must be unique to match them to ground truth")
    where = {n: k for k, n in enumerate(names_pred)}
    n = len(gt)
    R = np.tile(np.eye(3), (n, 1, 1))
    t = np.zeros((n, 3))
    registered = np.zeros(n, dtype=bool)
    pred_index = np.full(n, -1, dtype=np.int64)
    for row, name in enumerate(gt.names):
        k = where.get(name)
        if k is None:
            continue
        pred_index[row] = k
        if bool(poses_pred.registered[k]):
            R[row] = poses_pred.R[k]
            t[row] = poses_pred.t[k]
            registered[row] = True
    return Poses(R=R, t=t, registered=registered), pred_index


def pairwise_errors(names_pred: Sequence[str], poses_pred: Poses, gt: GroundTruth) -> PairErrors:
    """Relative rotation and translation-direction errors of every ground-truth pair i < j."""
    poses, _ = match_to_ground_truth(names_pred, poses_pred, gt)
    i, j = np.triu_indices(len(gt), k=1)
    R_ji_gt, t_ji_gt = relative_pose(gt.poses.R[i], gt.poses.t[i], gt.poses.R[j], gt.poses.t[j])
    R_ji, t_ji = relative_pose(poses.R[i], poses.t[i], poses.R[j], poses.t[j])
    rot = rotation_angle_deg(np.swapaxes(R_ji, 1, 2) @ R_ji_gt)
    trans = angle_between_deg(t_ji, t_ji_gt)
    ok = poses.registered[i] & poses.registered[j]
    rot = np.where(ok, rot, np.inf)
    trans = np.where(ok, trans, np.inf)
    return PairErrors(i=i, j=j, rotation_deg=rot, translation_deg=trans)


def pose_auc(errors_deg: np.ndarray, threshold_deg: float, step_deg: float | None = None) -> float:
    """Normalised area under the recall curve of ``errors_deg`` (P,) up to ``threshold_deg``.

    step_deg None: exact integral ``(1 / k) * int_0^k P(error < d) dd = mean(max(0, 1 - e / k))``.
    step_deg s: VGGSfM's discretised version, mean of ``P(error < d)`` at ``d = s, 2 s, ..., k``.
    Infinite errors count as failures. Result in [0, 1]; NaN for no pairs.
    """
    e = np.asarray(errors_deg, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    if step_deg is None:
        return float(np.mean(np.clip(1.0 - e / threshold_deg, 0.0, 1.0)))
    steps = np.arange(1, round(threshold_deg / step_deg) + 1, dtype=np.float64) * step_deg
    return float(np.mean(e[None, :] < steps[:, None]))


def align_centers(names_pred: Sequence[str], poses_pred: Poses, gt: GroundTruth) -> Alignment | None:
    """Umeyama Sim(3) of registered predicted centres onto ground truth; None below 3 images."""
    poses, _ = match_to_ground_truth(names_pred, poses_pred, gt)
    rows = np.flatnonzero(poses.registered)
    if rows.size < 3:
        return None
    src = poses.centers[rows]
    dst = gt.centers[rows]
    s, R, t = umeyama(src, dst, with_scale=True)
    aligned = s * src @ R.T + t
    return Alignment(scale=float(s), R=R, t=t, rows=rows, centers_aligned=aligned, centers_gt=dst)


def _scene_extent(centers: np.ndarray) -> float:
    d = np.linalg.norm(centers[:, None, :] - centers[None, :, :], axis=-1)
    return float(d.max()) if d.size else 0.0


def pose_metrics(
    names_pred: Sequence[str],
    poses_pred: Poses,
    gt: GroundTruth,
    focal_pred: float | np.ndarray | None = None,
) -> PoseMetrics:
    """All pose metrics of a prediction against ground truth (see the module docstring).

    names_pred: (M,) image names of the prediction (matched to ground truth by basename).
    poses_pred: ``cam_from_world`` OpenCV, R (M, 3, 3), t (M, 3), registered (M,).
    focal_pred: focal length in pixels of the ground-truth image size, one for all images or
        (M,) per predicted image; None skips the focal error.
    """
    n = len(gt)
    if n < 2:
        raise ValueError(f"{gt.source}: at least two ground-truth images are needed for pair metrics")
    poses, pred_index = match_to_ground_truth(names_pred, poses_pred, gt)
    errors = pairwise_errors(names_pred, poses_pred, gt)
    rot, trans, worst = errors.rotation_deg, errors.translation_deg, errors.max_deg

    alignment = align_centers(names_pred, poses_pred, gt)
    if alignment is None:
        ate = ate_rel = float("nan")
    else:
        ate = float(np.sqrt(np.mean(np.sum((alignment.centers_aligned - alignment.centers_gt) ** 2, 1))))
        extent = _scene_extent(gt.centers)
        ate_rel = ate / extent if extent > 0 else float("nan")

    focal_error = float("nan")
    if focal_pred is not None and gt.focals is not None and poses.registered.any():
        f = np.broadcast_to(np.asarray(focal_pred, dtype=np.float64), (len(names_pred),))
        rows = np.flatnonzero(poses.registered)
        f_pred = f[pred_index[rows]]
        f_gt = gt.focals[rows]
        focal_error = float(np.mean(np.abs(f_pred - f_gt) / f_gt))

    num_reg = int(poses.registered.sum())
    return PoseMetrics(
        num_images=n,
        num_registered=num_reg,
        registration_rate=num_reg / n,
        rra1=float(np.mean(rot < 1.0)),
        rra5=float(np.mean(rot < 5.0)),
        rra15=float(np.mean(rot < 15.0)),
        rta1=float(np.mean(trans < 1.0)),
        rta5=float(np.mean(trans < 5.0)),
        rta15=float(np.mean(trans < 15.0)),
        auc5=pose_auc(worst, 5.0),
        auc30=pose_auc(worst, 30.0),
        ate_rmse=ate,
        ate_rmse_relative=ate_rel,
        focal_error=focal_error,
    )

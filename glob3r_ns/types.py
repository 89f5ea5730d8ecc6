"""Typed values passed between pipeline stages.

Every stage takes some of these and returns a new one; none is mutated after construction
(numpy arrays inside are treated as read-only by convention).

Conventions (stated once here, converted only at the edges):
- Poses are ``cam_from_world``: ``x_cam = R @ x_world + t``, OpenCV camera axes
  (x right, y down, z forward), as in COLMAP / pycolmap.
- Pixel coordinates follow COLMAP: the centre of the top-left pixel is (0.5, 0.5).
- Image indices are positions in ``ImageSet.names`` (sorted input order).
- Camera parameters are stored in the OpenCV layout ``[fx, fy, cx, cy, k1, k2, p1, p2]``
  (COLMAP ``OPENCV`` model); simpler models are the same array with some entries held at 0
  or tied (see ``CameraModel``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

__all__ = [
    "CameraModel",
    "Cameras",
    "DenseDepth",
    "FramePrior",
    "ImageSet",
    "PairMatches",
    "Poses",
    "Reconstruction",
    "Tracks",
    "ViewGraph",
    "ViewGraphEdge",
    "Window",
    "WindowPlan",
    "WindowPrediction",
]


class CameraModel(str, Enum):
    """Which entries of ``[fx, fy, cx, cy, k1, k2, p1, p2]`` are free.

    Names are COLMAP's, so the exported model is the same one that was optimised.
    """

    SIMPLE_PINHOLE = "SIMPLE_PINHOLE"  # f (fx == fy), cx, cy
    PINHOLE = "PINHOLE"  # fx, fy, cx, cy
    SIMPLE_RADIAL = "SIMPLE_RADIAL"  # f, cx, cy, k1
    RADIAL = "RADIAL"  # f, cx, cy, k1, k2
    OPENCV = "OPENCV"  # fx, fy, cx, cy, k1, k2, p1, p2


@dataclass(frozen=True)
class Cameras:
    """Intrinsics of one or more physical cameras.

    params: (C, 8) float64, OpenCV layout ``[fx, fy, cx, cy, k1, k2, p1, p2]`` in pixels of the
        working resolution (``sizes``).
    sizes: (C, 2) int, ``(width, height)`` of each camera's images.
    model: the camera model (free parameters) shared by all cameras.
    """

    params: np.ndarray
    sizes: np.ndarray
    model: CameraModel = CameraModel.SIMPLE_RADIAL

    def __post_init__(self) -> None:
        if self.params.ndim != 2 or self.params.shape[1] != 8:
            raise ValueError(f"Cameras.params must be (C, 8), got {self.params.shape}")
        if self.sizes.shape != (self.params.shape[0], 2):
            raise ValueError(f"Cameras.sizes must be (C, 2), got {self.sizes.shape}")

    @property
    def num_cameras(self) -> int:
        return int(self.params.shape[0])

    def K(self, c: int) -> np.ndarray:
        """(3, 3) calibration matrix of camera ``c`` (no distortion)."""
        fx, fy, cx, cy = self.params[c, :4]
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ImageSet:
    """The input images at working resolution.

    names: file names relative to ``root`` (sorted; the index of a name is the image id).
    images: sequence of (H, W, 3) uint8 RGB arrays at working resolution: a list, or for long
        sets a ``spill.SpilledImages`` that keeps only the recently used ones in memory.
    original_sizes: (N, 2) int ``(width, height)`` of the files on disk (after EXIF rotation).
    scales: (N,) float, working / original size (same factor on both axes).
    ordered: whether the input is a sequence (video, numbered frames) rather than a set.
    camera_of_image: (N,) int, camera index of each image (all 0 for a shared camera).
    known_cameras: intrinsics given by the user at working resolution, or None (estimate).
    focal_priors: (C,) float focal of each camera from its files' EXIF, in working-resolution
        pixels, NaN for a camera whose files carry none; None when no file does. A start for
        self-calibration, not a known camera (it is refined like any focal).
    """

    root: Path
    names: list[str]
    images: Sequence[np.ndarray]
    original_sizes: np.ndarray
    scales: np.ndarray
    ordered: bool
    camera_of_image: np.ndarray
    known_cameras: Cameras | None = None
    focal_priors: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.names)

    def size(self, i: int) -> tuple[int, int]:
        """(width, height) of image ``i`` at working resolution."""
        shapes = getattr(self.images, "shapes", None)  # spill.SpilledImages: without reading it
        h, w = (shapes[i] if shapes is not None else self.images[i].shape)[:2]
        return w, h


@dataclass(frozen=True)
class Window:
    """A group of frames processed together by the frontend.

    frames: global image indices in the window, in sequence order.
    """

    index: int
    frames: tuple[int, ...]


@dataclass(frozen=True)
class WindowPlan:
    """How images are grouped.

    mode: "sequential" (sliding windows over an ordered sequence) or "exhaustive" (one window
        holding every image; every pair is a candidate).
    """

    mode: str
    windows: list[Window]
    size: int
    stride: int


@dataclass(frozen=True)
class PairMatches:
    """Verified correspondences from keyframe ``i`` to frame ``j`` (global indices).

    kp_i, kp_j: (M,) int64 keypoint ids, unique per image across the whole run, so that
        observations from different windows of the same image are the same feature.
    uv_i, uv_j: (M, 2) float64 pixel coordinates (working resolution, pixel centres at +0.5).
    confidence: (M,) float64 in [0, 1].
    R_ji, t_ji: relative pose ``cam_j_from_cam_i`` (x_j = R_ji x_i + t_ji); t_ji has unit norm
        unless the frontend knows metric scale (``metric``).
    num_inliers: inliers of the two-view geometry.
    metric: t_ji is in metres (learned frontends with metric scale) rather than unit length.
    """

    i: int
    j: int
    kp_i: np.ndarray
    kp_j: np.ndarray
    uv_i: np.ndarray
    uv_j: np.ndarray
    confidence: np.ndarray
    R_ji: np.ndarray
    t_ji: np.ndarray
    num_inliers: int
    metric: bool = False
    F: np.ndarray | None = None  # (3, 3) fundamental matrix, uv_j^T F uv_i = 0, when estimated


@dataclass(frozen=True)
class FramePrior:
    """Per-frame geometry a learned frontend predicts (absent for the classical frontend).

    cam_from_world: (4, 4) pose in the window's frame, or None.
    K: (3, 3) intrinsics at working resolution, or None.
    depth: (H, W) float32 depth along z (metric-scaled when the frontend knows scale), or None.
    depth_confidence: (H, W) float32, or None.
    """

    frame: int
    cam_from_world: np.ndarray | None = None
    K: np.ndarray | None = None
    depth: np.ndarray | None = None
    depth_confidence: np.ndarray | None = None


@dataclass(frozen=True)
class WindowPrediction:
    """What a frontend returns for one window."""

    window: Window
    keyframes: tuple[int, ...]
    matches: list[PairMatches]
    priors: dict[int, FramePrior] = field(default_factory=dict)


@dataclass(frozen=True)
class Tracks:
    """Multi-view tracks as flat observation arrays (O observations of P points).

    image_ids: (O,) int64; point_ids: (O,) int64 in [0, P); uv: (O, 2) float64 pixels
    (+0.5 convention); confidence: (O,) float64 weight of each observation.
    No point is observed twice in one image.
    """

    image_ids: np.ndarray
    point_ids: np.ndarray
    uv: np.ndarray
    confidence: np.ndarray
    num_points: int

    @property
    def num_observations(self) -> int:
        return int(self.image_ids.shape[0])

    def track_lengths(self) -> np.ndarray:
        """(P,) number of observations of each point."""
        return np.bincount(self.point_ids, minlength=self.num_points)

    def subset(self, keep: np.ndarray) -> Tracks:
        """Observations where ``keep`` (O,) bool is true; points re-indexed densely, points with
        fewer than two remaining observations dropped."""
        return self.subset_with_index(keep)[0]

    def subset_with_index(self, keep: np.ndarray) -> tuple[Tracks, np.ndarray]:
        """``subset(keep)`` and the (P_new,) old id of each remaining point (to index point arrays)."""
        image_ids, point_ids = self.image_ids[keep], self.point_ids[keep]
        uv, conf = self.uv[keep], self.confidence[keep]
        counts = np.bincount(point_ids, minlength=self.num_points)
        ok = counts[point_ids] >= 2
        image_ids, point_ids, uv, conf = image_ids[ok], point_ids[ok], uv[ok], conf[ok]
        uniq, new_ids = np.unique(point_ids, return_inverse=True)
        return Tracks(image_ids, new_ids.astype(np.int64), uv, conf, int(uniq.shape[0])), uniq


@dataclass(frozen=True)
class ViewGraphEdge:
    """An edge between images i < j: relative pose cam_j_from_cam_i and its support."""

    i: int
    j: int
    R_ji: np.ndarray
    t_ji: np.ndarray
    weight: float
    num_inliers: int


@dataclass(frozen=True)
class ViewGraph:
    """Images as nodes, verified pairs as edges.

    edges: kept edges (largest connected component only).
    component: (N,) bool, images in the largest connected component.
    dropped_components: other components, each a list of image indices.
    """

    num_images: int
    edges: list[ViewGraphEdge]
    component: np.ndarray
    dropped_components: list[list[int]]


@dataclass(frozen=True)
class Poses:
    """Absolute poses ``cam_from_world`` of N images.

    R: (N, 3, 3); t: (N, 3); registered: (N,) bool (unregistered rows are identity / zero).
    """

    R: np.ndarray
    t: np.ndarray
    registered: np.ndarray

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) camera centres in world coordinates, c = -R^T t."""
        return -np.einsum("nji,nj->ni", self.R, self.t)


@dataclass(frozen=True)
class DenseDepth:
    """Dense depth per image, aligned to the reconstruction's scale.

    depth: image index -> (H, W) float32 z-depth at working resolution (0 = invalid).
    confidence: image index -> (H, W) float32 in [0, 1].
    skipped: image index -> why that image has no depth (too few sparse points for a scale or a
        depth range, no source view, ...); such images get no depth, never one in other units.
    """

    depth: dict[int, np.ndarray]
    confidence: dict[int, np.ndarray]
    skipped: dict[int, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Reconstruction:
    """The result: poses, intrinsics, sparse points with their observations.

    points: (P, 3) float64 world points; colors: (P, 3) uint8; tracks: observations of those
    points (``tracks.num_points == P``); reprojection_error: (O,) pixels of each observation.
    """

    names: list[str]
    poses: Poses
    cameras: Cameras
    camera_of_image: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    tracks: Tracks
    reprojection_error: np.ndarray
    dense: DenseDepth | None = None

    @property
    def num_registered(self) -> int:
        return int(self.poses.registered.sum())

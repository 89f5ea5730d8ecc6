"""Classical frontend: SIFT features, mutual-NN + ratio matching, RANSAC two-view geometry.

Per image (cached for the whole run, so keypoint ids are stable across windows; beyond
``max_resident_features`` images in a temporary folder, ``spill``): OpenCV SIFT
keypoints (in working-resolution pixels) and RootSIFT descriptors. Keypoint id = index into that image's feature list.
Pixel coordinates: OpenCV puts the top-left pixel centre at (0, 0); we add 0.5 at extraction so
everything downstream uses the COLMAP convention (top-left pixel centre at (0.5, 0.5)).

Per pair (cached too): mutual nearest neighbours with Lowe's ratio test (one torch matmul of
descriptors), then a fundamental matrix by USAC-MAGSAC (or, with known intrinsics, an essential
matrix on normalised rays). A pair is kept with at least ``min_inliers`` inliers that are at least
``min_inlier_ratio`` of the putative matches. Match confidence = 1 - (d1 / d2)^2 from the ratio
test (1 for perfectly distinctive matches, 0 at ratio 1).

Intrinsics: with ``ImageSet.known_cameras`` they are used as given. Otherwise one focal per camera
is self-calibrated (``calibration.estimate_shared_focal``) from the F matrices of every verified
pair seen so far between images of that camera (principal point at the image centre); the
estimate is refreshed at each window and returned in ``WindowPrediction.priors[frame].K``.

Every estimator goes through ``two_view``, which returns None instead of raising (degenerate
matches, OpenCV's USAC assertions on near-rotation pairs of dense sequences): such a pair is
dropped, or kept by its homography when F cannot be fitted, never the run.

Relative pose: E = K_j^T F K_i, decomposed with OpenCV ``recoverPose`` (cheirality) on the
inliers; only cheirality-consistent inliers are returned. Planar pairs (a homography explains at
least ``planar_h_ratio`` of the inliers, COLMAP's H/F test): F is not determined by a plane, so the
pose comes from the homography's decomposition (``two_view.pose_from_homography``: cheirality,
then support by the points) unless E's epipolar geometry is clearly better supported; their F is
also left out of self-calibration. Low-parallax / pure-rotation pairs (median
rotation-compensated ray angle below ``min_parallax_deg``, or a plane decomposition with no
translation) are flagged by returning a zero translation ``t_ji = (0, 0, 0)`` (direction unknown)
and a rotation from the homography, R = K_j^-1 H K_i projected to SO(3), which is the exact model
for a rotating camera.

Pairing: in a keyframe window every keyframe is matched to every other frame of the window;
keyframes follow ``windows.select_keyframes`` with this frontend's coverage: the fraction of the
frame's feature-holding grid cells (``coverage_grid`` x ``coverage_grid``) that contain a verified
match into the keyframes chosen so far (a spatial version of "fraction of the frame's features
matched", independent of the number of features). In an exhaustive window every frame is a
keyframe and every pair is *screened*: mutual-NN + ratio matches among the ``screen_features``
strongest features. Only each frame's ``exhaustive_neighbours`` best-screening partners, plus a
maximum spanning tree over the screening counts, are matched in full and verified; a frame left
with fewer than ``min_verified_partners`` verified pairs tries its next best partners. Finally
the pairs whose rotation breaks most of the triangles they close are dropped
(``view_graph.rotation_cycle_filter``, never disconnecting the window): on symmetric objects a
pair can verify with its epipolar geometry fitted to the mirrored structure (~180 deg flips).
A flip on no triangle (often the only pairs joining two groups of views) is caught before and
after that by what it predicts (``view_graph.closure_check``): chained through it, neighbours of
its two images that should look in close directions are matched, and do not verify; when it is
the only link of a group of views and overwhelmingly contradicted (``closure_disconnect_misses``)
it is dropped even so, and the smaller group goes unregistered instead of being merged wrongly.

Speed: SIFT runs on a grey copy of at most ``sift_max_side`` pixels per side, cropped to the box
of non-uniform pixels (a rendered object on a plain background costs only its own area); the
homography is fitted only for low-parallax pairs.

Fine observations (``fine_tracks``, for the final refinement; opt-in, ``fine_min_factor``): the copy cannot hold keypoints
finer than SIFT's finest scale times its downscaling factor, and those are the best localised
ones. Once the poses are refined, SIFT runs on the working-resolution image of each registered
image, its keypoints below that scale are matched between the images that share the most refined
points, and the matches the refined epipolar geometry confirms become new tracks beside the
existing ones. The match graph, hence which images register and how, is left as it is.
"""

from __future__ import annotations

import functools
import logging
import threading
from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np
import torch

from glob3r_ns import two_view
from glob3r_ns.bundle_adjustment import _pairs_within_groups
from glob3r_ns.calibration import calibrate_across_cameras, estimate_shared_focal
from glob3r_ns.geometry import project_to_so3, relative_pose
from glob3r_ns.spill import SpillStore
from glob3r_ns.tracks import build_tracks
from glob3r_ns.types import (
    Cameras,
    FramePrior,
    ImageSet,
    PairMatches,
    Poses,
    Tracks,
    Window,
    WindowPrediction,
)
from glob3r_ns.view_graph import closure_check, epipolar_error_px, rotation_cycle_filter
from glob3r_ns.windows import select_keyframes

__all__ = ["ClassicalFrontend", "ClassicalFrontendConfig", "Features", "PairGeometry"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClassicalFrontendConfig:
    """Settings of the classical (SIFT + RANSAC) frontend."""

    max_features: int = 2000
    """Most SIFT keypoints per image (strongest kept)."""
    sift_max_side: int | None = 512
    """SIFT runs on a grey copy whose longer side is at most this (area-downscaled; None: the
    working resolution). Keypoints are scaled back to working-resolution pixels. SIFT's cost grows
    with the pixel count (OpenCV doubles the image for its first octave), so this bounds the
    extraction time; keypoint accuracy is still sub-pixel at this size."""
    contrast_threshold: float = 0.02
    """SIFT contrast threshold (OpenCV default 0.04; lower finds more features on weak texture)."""
    ratio: float = 0.85
    """Lowe ratio test: keep a match when d1 / d2 is below this."""
    mutual: bool = True
    """Keep only mutual nearest neighbours."""
    match_block: int = 512
    """Rows of the descriptor similarity matrix processed at once (cache-sized blocks)."""
    screen_features: int = 512
    """Pair screening: first match only this many strongest features per image and skip the
    pair when fewer than ``screen_min_matches`` survive (0 disables screening)."""
    screen_min_matches: int = 10
    """Fewest screening matches for a pair to be matched in full."""
    exhaustive_neighbours: int = 12
    """Exhaustive windows: each image is matched in full only with the images it shares the most
    screening matches with (this many), plus the edges of a maximum spanning tree over the
    screening counts so the candidate graph stays connected (0: match every pair in full).
    12 was measured on nerf_synthetic_lego: AUC@30 0.511 against 0.442 with 8."""
    min_verified_partners: int = 3
    """Exhaustive windows: a frame with fewer verified pairs than this among its candidates is
    matched with up to ``exhaustive_neighbours`` further partners (next best screening counts)
    until it has this many (0: never)."""
    max_cycle_error_deg: float | None = 10.0
    """Exhaustive windows: drop pairs whose relative rotation breaks most of the triangles it
    closes by more than this (``view_graph.rotation_cycle_filter``; rejects symmetric flips
    before they reach the tracks). None disables the check."""
    closure_min_misses: int | None = 3
    """Exhaustive windows, before and after the triangle check: a pair on no triangle is tested
    by the pairs its rotation predicts to look in close directions (``view_graph.closure_check``:
    each neighbour of one image, chained through the pair, against each neighbour of the other;
    those predicted closer than the window's median pair are matched and verified now). It is
    dropped when at least this many of them fail to verify and none agrees with the prediction
    (never disconnecting the window); pairs that verify in agreement are kept as new pairs. On
    nerf_synthetic_lego this drops the three flips that joined a group of 9 views (placed
    mirrored) to the others, so that the triangle check keeps the correct, if rough, pair that
    it dropped before (measured AUC@30 0.511 -> 0.795). None disables the test (it needs
    ``max_cycle_error_deg``, its agreement threshold)."""
    closure_disconnect_misses: int | None = 6
    """The closure test drops even a pair that is the only link of a group of views to the others
    when at least this many of the pairs it predicts fail to verify (and none agrees): a wrong
    joining pair would place the whole group wrongly, so the group is left unregistered instead
    of merged (None: such a pair is always kept)."""
    ransac_threshold_px: float = 1.5
    """Epipolar inlier threshold in pixels (of the working resolution)."""
    ransac_confidence: float = 0.999
    """RANSAC confidence."""
    ransac_max_iters: int = 2000
    """RANSAC iteration cap."""
    min_inliers: int = 20
    """Fewest verified inliers to keep a pair."""
    min_inlier_ratio: float = 0.25
    """Fewest inliers as a fraction of the putative matches to keep a pair (rejects pairs whose
    epipolar geometry is fitted to a minority, e.g. symmetric structures)."""
    planar_h_ratio: float = 0.8
    """A pair whose inliers are this fraction or more explained by one homography is planar or
    rotation-like (COLMAP's ``max_H_inlier_ratio``): its pose may come from the homography's
    decomposition, and its F is left out of self-calibration."""
    min_calibration_pairs: int = 3
    """Self-calibration leaves planar pairs (``planar_h_ratio``) out when at least this many other
    pairs of the camera remain; with fewer it uses every pair."""
    min_parallax_deg: float = 1.0
    """Pairs whose median rotation-compensated ray angle is below this are flagged low-parallax
    (rotation from the homography, zero translation)."""
    keyframe_threshold: float = 0.2
    """A frame becomes a keyframe when less than this fraction of it is covered by matches into
    the existing keyframes (the paper's 20 %)."""
    coverage_grid: int = 8
    """Grid cells per side used to measure keyframe coverage."""
    pairing: Literal["auto", "keyframes", "all"] = "auto"
    """"all": match every pair of the window (every frame is a keyframe); "keyframes": keyframe ->
    frame pairs; "auto": "all" when the window holds every image of an unordered set (an
    exhaustive plan), else "keyframes"."""
    focal_min_factor: float = 0.3
    """Smallest focal searched in self-calibration, times max(width, height)."""
    focal_max_factor: float = 5.0
    """Largest focal searched in self-calibration, times max(width, height)."""
    default_focal_factor: float = 1.2
    """Focal prior (times max(width, height), COLMAP's 1.2): used when a camera has no verified pair
    to calibrate from, and as the weak prior of self-calibration (``calibration`` module)."""
    fine_min_factor: float | None = None
    """Fine observations for the final refinement (``fine_tracks``; off by default, 1.5 turns them
    on): where the working resolution
    is at least this many times the SIFT copy (per side), SIFT runs again on the working-resolution
    image, and its features are matched between the images that share the most refined points and
    kept where the refined epipolar geometry agrees. The copy's finest keypoints have a scale of
    0.8 px of the copy (OpenCV doubles it), this factor times that at working resolution: below
    1.5 the second extraction costs more than its finer keypoints give. None: never. Measured on
    the posed sets (README, Benchmarks): focal errors fall on six of them (dtu 0.37 -> 0.15 %), but
    the whole run takes 1.5-2.3x as long where it runs, past half of COLMAP's time on four sets,
    so it is not yet the default."""
    fine_partners: int = 4
    """Fine observations: each image is matched with at most this many partners (those it shares
    the most refined points with, at least ``min_inliers``)."""
    fine_features: int = 1000
    """Fine observations: most fine features per image (strongest kept)."""
    fine_min_views: int = 3
    """Fine observations: a fine track is kept only when it is seen in at least this many images.
    A two-view match is checked by the epipolar line alone, which a wrong match along the line
    (repeated structure) passes and triangulates without a residual; a third view checks it."""
    device: str = "cpu"
    """Torch device for descriptor matching."""
    max_resident_features: int | None = 256
    """Features of at most this many images are held in memory; those of the others (least
    recently used) are kept in a temporary folder and read back when used (``spill``), so
    that a long sequence holds about a window's worth. None: all in memory."""


@dataclass(frozen=True)
class Features:
    """SIFT features of one image.

    uv: (K, 2) float64 pixels (+0.5 convention); desc: (K, 128) float32 RootSIFT (unit L2)
    torch tensor on the matching device.
    """

    uv: np.ndarray
    desc: torch.Tensor


@dataclass(frozen=True)
class PairGeometry:
    """Verified two-view result for images (i, j), i < j, before the pose is decided.

    idx_i, idx_j: (M,) int64 inlier keypoint ids; confidence: (M,) float64;
    F: (3, 3) with uv_j^T F uv_i = 0, or None when no F could be fitted and the pair holds by a
    homography alone; num_putative: matches before verification; H: (3, 3) homography
    uv_j ~ H uv_i fitted to the inliers (at ``ransac_threshold_px``) and ``num_h_inliers`` of them
    it explains, or None.
    """

    i: int
    j: int
    idx_i: np.ndarray
    idx_j: np.ndarray
    confidence: np.ndarray
    F: np.ndarray | None
    num_putative: int
    H: np.ndarray | None = None
    num_h_inliers: int = 0

    @property
    def h_ratio(self) -> float:
        """Fraction of the pair's inliers that one homography explains (COLMAP's H/F inlier
        ratio): near 1 for a plane or a rotating camera, where F is not determined. Exact with
        the RANSAC confidence where it reaches ``planar_h_ratio``, a lower bound below it (the
        RANSAC draws only the samples that test needs)."""
        return self.num_h_inliers / max(self.idx_i.shape[0], 1)


def _rootsift(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    d /= np.maximum(d.sum(1, keepdims=True), 1e-12)
    d = np.sqrt(d)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _textured_box(grey: np.ndarray, margin: int = 16) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) box around every pixel whose grey level differs from a neighbour's, plus
    ``margin``: SIFT finds nothing in a uniform background (e.g. a rendered object on white), so
    only the box is searched. The whole image when it is textured to the borders or uniform."""
    g = grey.astype(np.int16)
    edge = np.zeros(g.shape, dtype=bool)
    edge[:, 1:] |= np.abs(np.diff(g, axis=1)) > 2
    edge[1:, :] |= np.abs(np.diff(g, axis=0)) > 2
    rows, cols = np.flatnonzero(edge.any(1)), np.flatnonzero(edge.any(0))
    h, w = g.shape
    if rows.size == 0:
        return 0, 0, w, h
    x0, x1 = max(int(cols[0]) - margin, 0), min(int(cols[-1]) + 1 + margin, w)
    y0, y1 = max(int(rows[0]) - margin, 0), min(int(rows[-1]) + 1 + margin, h)
    return x0, y0, x1, y1


def _homogeneous(uv: np.ndarray) -> np.ndarray:
    return np.concatenate([uv, np.ones((uv.shape[0], 1))], 1)


def _parallax_deg(R: np.ndarray, xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
    """(M,) rotation-compensated angle in degrees between the rays of normalised points xi, xj
    (cam_j_from_cam_i rotation R)."""
    ri, rj = _homogeneous(xi), _homogeneous(xj)
    ri /= np.linalg.norm(ri, axis=1, keepdims=True)
    rj /= np.linalg.norm(rj, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum((ri @ R.T) * rj, 1), -1.0, 1.0)))


_SIFT = threading.local()
"""Per thread (``Executor.map(threaded=True)`` extracts on several): (max features, contrast
threshold) -> an OpenCV SIFT detector, which is not safe to share between threads."""


def _copy_size(w: int, h: int, side: int) -> tuple[int, int]:
    """(width, height) of the SIFT copy of a w x h image whose longer side is above ``side``."""
    scale = side / max(h, w)
    return round(w * scale), round(h * scale)


def _detect(grey: np.ndarray, config: ClassicalFrontendConfig) -> tuple[list, np.ndarray | None, tuple[int, int]]:
    """OpenCV SIFT keypoints and descriptors of a grey image's textured box (``_textured_box``),
    and the box's offset (x0, y0) in the image."""
    key = (config.max_features, config.contrast_threshold)
    detectors = _SIFT.__dict__.setdefault("detectors", {})
    if key not in detectors:
        detectors[key] = cv2.SIFT_create(nfeatures=key[0], contrastThreshold=key[1])
    x0, y0, x1, y1 = _textured_box(grey)
    kps, desc = detectors[key].detectAndCompute(np.ascontiguousarray(grey[y0:y1, x0:x1]), None)
    return kps, desc, (x0, y0)


def extract_features(image: np.ndarray, config: ClassicalFrontendConfig) -> tuple[np.ndarray, np.ndarray]:
    """SIFT of one (H, W, 3) uint8 RGB image: (K, 2) float64 uv in working-resolution pixels
    (+0.5 convention), strongest first, and (K, 128) float32 RootSIFT. A pure function of the
    image and the config (OpenCV's SIFT is deterministic), so any process can compute it."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    side = config.sift_max_side
    if side is not None and max(h, w) > side:
        grey = cv2.resize(grey, _copy_size(w, h, side), interpolation=cv2.INTER_AREA)
    # per-axis factor from the SIFT copy back to working-resolution pixels
    back = np.array([w / grey.shape[1], h / grey.shape[0]])
    kps, desc, offset = _detect(grey, config)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    order = np.argsort([-k.response for k in kps], kind="stable")  # strongest first
    # OpenCV -> +0.5 centres, then scaled: in the +0.5 convention pixel edges sit at integers,
    # so scaling the image scales coordinates by the same factor.
    pts = np.array([kps[k].pt for k in order], dtype=np.float64) + offset
    return (pts + 0.5) * back, _rootsift(desc[order])


def extract_fine_features(
    image: np.ndarray, config: ClassicalFrontendConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The SIFT features of one (H, W, 3) uint8 RGB image that its SIFT copy (``sift_max_side``)
    cannot hold: SIFT on the working-resolution image, the keypoints whose scale is below the
    finest the copy can have (SIFT's finest scale, the same in pixels of any image it runs on,
    times the copy's downscaling factor), strongest first, at most ``fine_features``. Same layout
    as ``extract_features``; empty when the copy is the working resolution."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    empty = np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    side = config.sift_max_side
    if side is None or max(h, w) <= side:
        return empty
    cw, ch = _copy_size(w, h, side)
    factor = min(w / cw, h / ch)
    kps, desc, offset = _detect(grey, config)
    if desc is None or len(kps) == 0:
        return empty
    size = np.array([k.size for k in kps])
    fine = np.flatnonzero(size < size.min() * factor)
    order = fine[np.argsort([-kps[k].response for k in fine], kind="stable")][: config.fine_features]
    pts = np.array([kps[k].pt for k in order], dtype=np.float64).reshape(-1, 2) + offset
    return pts + 0.5, _rootsift(desc[order])


class ClassicalFrontend:
    """SIFT + RANSAC frontend (see module docstring). Keeps per-image and per-pair caches.

    executor: where the per-image feature extraction and the per-pair verification run
    (``glob3r_ns.executor``; None: on demand in this process, the reference path). With one,
    each window first extracts the features of its frames as one batch of jobs, and every pair
    the window is certain to verify (each keyframe with every frame, as soon as the keyframe is
    chosen; in exhaustive windows the screening of every pair, then the candidate pairs) is
    verified as one batch before the window reads it. Those are the pairs the reference path
    verifies, each a pure function of its two images' features, and they enter the pair cache
    in the order the reference path reads them, so the window's output is bit-identical.
    """

    name = "classical"

    def __init__(self, config: ClassicalFrontendConfig | None = None, executor=None) -> None:
        self.config = config or ClassicalFrontendConfig()
        self.executor = executor
        self._features = SpillStore(self.config.max_resident_features, prefix="glob3r_features_")
        self._pairs: dict[tuple[int, int], PairGeometry | None] = {}
        self._screen: dict[tuple[int, int], int] = {}
        # verified by the executor ahead of use; moved into _pairs when first read (so that
        # _pairs, which self-calibration reads in order, grows as in the reference path)
        self._ready: dict[tuple[int, int], tuple[PairGeometry | None, int | None]] = {}
        self._shared_features: dict[int, object] = {}
        self._shared_images: dict[int, object] = {}
        # camera -> whether its focal is calibrated (pairs or EXIF), from the last ``intrinsics``
        self._calibrated: dict[int, bool] = {}

    # ---- features -------------------------------------------------------------------------
    def features(self, images: ImageSet, i: int) -> Features:
        """SIFT features of image ``i`` (computed once, then cached)."""
        if i not in self._features:
            self._set_features(i, *extract_features(images.images[i], self.config))
        rec = self._features.get(i)
        return Features(rec["uv"], torch.from_numpy(rec["desc"]).to(self.config.device))

    def _set_features(self, i: int, uv: np.ndarray, desc: np.ndarray) -> None:
        desc = desc if desc.flags.writeable else desc.copy()  # e.g. read from Ray's object store
        self._features.put(i, {"uv": uv, "desc": desc})
        if self._keeps_handles():  # into the executor's store once; pair jobs read it there
            self._shared_features[i] = self.executor.share((uv, desc))

    def _keeps_handles(self) -> bool:
        """Whether shared handles are kept: a remote executor's handle refers to its own store
        (stored once, spilled by it); a local one's would hold the value itself, so it is made
        when a job needs it and memory stays bounded by ``max_resident_features``."""
        return self.executor is not None and getattr(self.executor, "kind", "local") != "local"

    def _shared_feature(self, i: int):
        handle = self._shared_features.get(i)
        if handle is None:
            rec = self._features.get(i)
            handle = self.executor.share((rec["uv"], rec["desc"]))
        return handle

    def _shared_image(self, images: ImageSet, f: int):
        handle = self._shared_images.get(f)
        if handle is None:
            handle = self.executor.share(images.images[f])
            if self._keeps_handles():
                self._shared_images[f] = handle
        return handle

    # ---- matching -------------------------------------------------------------------------
    def _putative(
        self, fi: Features, fj: Features, limit: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mutual-NN + ratio matches: (M,) ids in i, (M,) ids in j, (M,) confidence.

        limit: use only the ``limit`` strongest features of each image (pair screening).
        The similarity matrix is processed in row blocks so each block stays in cache.
        """
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
        a, b = fi.desc[:limit], fj.desc[:limit]
        ni, nj = a.shape[0], b.shape[0]
        if ni < 2 or nj < 2:
            return empty
        top = torch.empty(ni, 2, dtype=a.dtype, device=a.device)
        nn = torch.empty(ni, dtype=torch.long, device=a.device)
        col_best = torch.full((nj,), -2.0, dtype=a.dtype, device=a.device)
        col_arg = torch.zeros(nj, dtype=torch.long, device=a.device)
        block = self.config.match_block
        for r in range(0, ni, block):
            sim = a[r : r + block] @ b.T  # (B, nj) cosine similarity of unit descriptors
            v, idx = sim.topk(2, dim=1)
            top[r : r + block], nn[r : r + block] = v, idx[:, 0]
            if self.config.mutual:
                m, am = sim.max(dim=0)
                better = m > col_best
                col_best = torch.where(better, m, col_best)
                col_arg = torch.where(better, am + r, col_arg)
        d = torch.sqrt(torch.clamp(2.0 - 2.0 * top, min=0.0))  # L2 distances of the two best
        ratio = d[:, 0] / torch.clamp(d[:, 1], min=1e-12)
        keep = ratio < self.config.ratio
        if self.config.mutual:
            keep &= col_arg[nn] == torch.arange(ni, device=a.device)
        ids_i = torch.nonzero(keep).squeeze(1)
        conf = 1.0 - ratio[ids_i] ** 2
        return ids_i.cpu().numpy(), nn[ids_i].cpu().numpy(), conf.double().cpu().numpy()

    def screen_count(self, images: ImageSet, i: int, j: int) -> int | None:
        """Mutual-NN + ratio matches among the ``screen_features`` strongest features of i and j
        (cached); None when screening is off or an image has too few features to screen."""
        key = (min(i, j), max(i, j))
        if key not in self._screen:
            count = self._screen_features(self.features(images, key[0]), self.features(images, key[1]))
            if count is None:
                return None
            self._screen[key] = count
        return self._screen[key]

    def _screen_features(self, fi: Features, fj: Features) -> int | None:
        cfg = self.config
        if cfg.screen_features <= 0 or min(fi.desc.shape[0], fj.desc.shape[0]) <= cfg.screen_features:
            return None
        return int(self._putative(fi, fj, cfg.screen_features)[0].shape[0])

    def _verify(self, images: ImageSet, i: int, j: int) -> PairGeometry | None:
        fi, fj = self.features(images, i), self.features(images, j)
        cams = images.camera_of_image
        screened = self.screen_count(images, i, j)
        return self._verify_features(fi, fj, i, j, images.known_cameras, int(cams[i]), int(cams[j]), screened)

    def _verify_features(
        self, fi: Features, fj: Features, i: int, j: int, known, ci: int, cj: int, screened: int | None
    ) -> PairGeometry | None:
        """Verified geometry of (i, j) from their features: a pure function of its arguments and
        the config (USAC / RANSAC in OpenCV reseed per call), run by ``_verify`` or a pair job.
        known: the set's known cameras or None; ci, cj: camera indices of i and j."""
        cfg = self.config
        if screened is not None and screened < cfg.screen_min_matches:
            return None
        ids_i, ids_j, conf = self._putative(fi, fj)
        m = ids_i.shape[0]
        if m < cfg.min_inliers:
            return None
        uv_i, uv_j = fi.uv[ids_i], fj.uv[ids_j]
        thr = cfg.ransac_threshold_px
        # Fundamental matrix first: cheap even when most putative matches are wrong.
        fit = two_view.fundamental(uv_i, uv_j, thr, cfg.ransac_confidence, cfg.ransac_max_iters)
        if fit is None:
            # No F (OpenCV failed, or the matches are degenerate for it): a plane or a rotating
            # camera still holds by a homography, which says everything the pair can tell.
            hfit = two_view.homography(uv_i, uv_j, thr, cfg.ransac_confidence, cfg.ransac_max_iters)
            if hfit is None:
                logger.debug("pair (%d, %d): no fundamental matrix or homography, dropped", i, j)
                return None
            H, inl = hfit
            n = int(inl.sum())
            if n < cfg.min_inliers or n < cfg.min_inlier_ratio * m:
                return None
            logger.debug("pair (%d, %d): no fundamental matrix; kept by its homography", i, j)
            return PairGeometry(i, j, ids_i[inl], ids_j[inl], conf[inl], None, m, H / np.linalg.norm(H), n)
        F, inl = fit
        n = int(inl.sum())
        if n < cfg.min_inliers or n < cfg.min_inlier_ratio * m:
            return None
        if known is not None:
            # Known intrinsics: essential matrix on the F inliers' normalised rays (few outliers left).
            Ki, Kj = known.K(ci), known.K(cj)
            sel = np.flatnonzero(inl)
            xi = cv2.undistortPoints(uv_i[sel].reshape(-1, 1, 2), Ki, known.params[ci, 4:8]).reshape(-1, 2)
            xj = cv2.undistortPoints(uv_j[sel].reshape(-1, 1, 2), Kj, known.params[cj, 4:8]).reshape(-1, 2)
            efit = two_view.essential(
                xi, xj, thr / (0.5 * (Ki[0, 0] + Kj[0, 0])), cfg.ransac_confidence, cfg.ransac_max_iters
            )
            if efit is None:
                logger.debug("pair (%d, %d): no essential matrix, dropped", i, j)
                return None
            E, emask = efit
            inl = np.zeros(m, dtype=bool)
            inl[sel[emask]] = True
            n = int(inl.sum())
            if n < cfg.min_inliers or n < cfg.min_inlier_ratio * m:
                return None
            F = np.linalg.inv(Kj).T @ E @ np.linalg.inv(Ki)
        # How much of the pair one homography explains (H/F inlier ratio): decides in ``_pose``
        # whether the pose may come from the homography's decomposition (planar pairs). Only
        # whether the ratio reaches ``planar_h_ratio`` is asked, so RANSAC draws the samples that
        # find such a homography with the RANSAC confidence (14 at 0.8 and 0.999), not the up to
        # ``ransac_max_iters`` a pair that one plane does not explain would use; below the ratio
        # the count it returns is a lower bound, and nothing reads it but that comparison.
        H, num_h = None, 0
        iters = min(cfg.ransac_max_iters, two_view.ransac_iterations(cfg.planar_h_ratio, 4, cfg.ransac_confidence))
        hfit = two_view.homography(uv_i[inl], uv_j[inl], thr, cfg.ransac_confidence, iters)
        if hfit is not None:
            H, num_h = hfit[0] / np.linalg.norm(hfit[0]), int(hfit[1].sum())
        return PairGeometry(i, j, ids_i[inl], ids_j[inl], conf[inl], F / np.linalg.norm(F), m, H, num_h)

    def pair(self, images: ImageSet, i: int, j: int) -> PairGeometry | None:
        """Verified geometry of the unordered pair (i, j), stored with i < j; None if rejected."""
        key = (min(i, j), max(i, j))
        if key not in self._pairs:
            if key in self._ready:
                geometry, screened = self._ready.pop(key)
                if screened is not None:
                    self._screen.setdefault(key, screened)
                self._pairs[key] = geometry
            else:
                self._pairs[key] = self._verify(images, *key)
        return self._pairs[key]

    # ---- batches of jobs through the executor --------------------------------------------
    def prefetch_features(self, images: ImageSet, frames, window: Window | None = None) -> None:
        """Extract the features of ``frames`` not extracted yet, as one batch of executor jobs."""
        if self.executor is None:
            return
        todo = sorted(f for f in {int(f) for f in frames} if f not in self._features)
        if not todo:
            return
        where = "" if window is None else f" (window {window.index})"
        names = {f: images.names[f] for f in todo}
        out = self.executor.map(
            functools.partial(_features_job, self.config),
            [(f, self._shared_image(images, f)) for f in todo],
            describe=lambda item: f"SIFT features of image {names[item[0]]}{where}",
            threaded=True,  # OpenCV's SIFT releases the GIL; one detector per thread (_SIFT)
        )
        for f, (uv, desc) in zip(todo, out, strict=True):
            self._set_features(f, uv, desc)

    def prefetch_pairs(self, images: ImageSet, pairs, window: Window | None = None) -> None:
        """Verify the pairs of ``pairs`` not verified yet, as one batch of executor jobs (their
        results wait in ``_ready`` until ``pair`` reads them)."""
        if self.executor is None:
            return
        keys = []
        for a, b in pairs:
            key = (min(a, b), max(a, b))
            if key not in self._pairs and key not in self._ready and key not in keys:
                keys.append(key)
        if not keys:
            return
        self.prefetch_features(images, {f for k in keys for f in k}, window)
        cams = images.camera_of_image
        screened = {k: self._screen.get(k) for k in keys}
        items = [
            (
                a,
                b,
                int(cams[a]),
                int(cams[b]),
                self._shared_feature(a),
                self._shared_feature(b),
                screened[(a, b)],
            )
            for a, b in keys
        ]
        where = "" if window is None else f" in window {window.index}"
        names = images.names
        out = self.executor.map(
            functools.partial(_pair_job, self.config, images.known_cameras),
            items,
            describe=lambda it: f"verification of the pair {names[it[0]]} / {names[it[1]]}{where}",
        )
        self._ready.update(zip(keys, out, strict=True))

    def prefetch_screens(self, images: ImageSet, pairs, window: Window | None = None) -> None:
        """Screening counts (``screen_count``) of ``pairs`` not screened yet, as executor jobs."""
        cfg = self.config
        if self.executor is None or cfg.screen_features <= 0:
            return
        keys = sorted({(min(a, b), max(a, b)) for a, b in pairs} - set(self._screen))
        if not keys:
            return
        self.prefetch_features(images, {f for k in keys for f in k}, window)
        where = "" if window is None else f" in window {window.index}"
        names = images.names
        out = self.executor.map(
            functools.partial(_screen_job, self.config),
            [(a, b, self._shared_feature(a), self._shared_feature(b)) for a, b in keys],
            describe=lambda it: f"screening of the pair {names[it[0]]} / {names[it[1]]}{where}",
        )
        for key, count in zip(keys, out, strict=True):
            if count is not None:
                self._screen[key] = count

    # ---- intrinsics -----------------------------------------------------------------------
    def intrinsics(self, images: ImageSet) -> dict[int, np.ndarray]:
        """camera index -> (3, 3) K: the known cameras, else the EXIF focal where the files have
        one (``ImageSet.focal_priors``), else self-calibrated from the verified pairs so far (a
        camera's own pairs, then the pairs between cameras, anchored on the cameras already
        calibrated)."""
        cfg = self.config
        if images.known_cameras is not None:
            return {c: images.known_cameras.K(c) for c in range(images.known_cameras.num_cameras)}
        cams = images.camera_of_image
        cameras = [int(c) for c in np.unique(cams)]
        focal = np.zeros(int(cams.max()) + 1)
        determined = np.zeros(focal.shape[0], dtype=bool)
        sizes = np.zeros((focal.shape[0], 2))
        exif = images.focal_priors if images.focal_priors is not None else np.full(focal.shape[0], np.nan)
        for c in cameras:
            first = int(np.flatnonzero(cams == c)[0])
            w, h = images.size(first)
            sizes[c] = (w, h)
            if np.isfinite(exif[c]):  # the files' EXIF focal: the start, as COLMAP's prior focal
                focal[c], determined[c] = exif[c], True
                continue
            Fs, ws, planar_Fs, planar_ws = [], [], [], []
            for (a, b), g in self._pairs.items():
                if g is not None and g.F is not None and cams[a] == c and cams[b] == c:
                    # a planar / rotation-like pair's F is not determined by its matches
                    planar = g.H is not None and g.h_ratio >= cfg.planar_h_ratio
                    (planar_Fs if planar else Fs).append(g.F)
                    (planar_ws if planar else ws).append(float(g.idx_i.shape[0]))
            if len(Fs) < cfg.min_calibration_pairs:
                Fs, ws = Fs + planar_Fs, ws + planar_ws
            if Fs:
                focal[c], determined[c] = estimate_shared_focal(
                    Fs,
                    ws,
                    w,
                    h,
                    cfg.focal_min_factor,
                    cfg.focal_max_factor,
                    prior_factor=cfg.default_focal_factor,
                )
            else:
                focal[c] = cfg.default_focal_factor * max(w, h)
        # the five-point pose (``_calibrated_pose``) for cameras calibrated by their own pairs or
        # EXIF; across cameras the focals' common scale is weakly determined (on the Sacre Coeur
        # photos 0.7-0.9x COLMAP's), and a calibrated fit with that K moved 7 of 10 views from
        # 0.26-0.50 to 0.66-1.21 deg off COLMAP's
        self._calibrated = {c: bool(determined[c]) for c in cameras}
        if len(cameras) > 1 and not determined[cameras].all():
            # a camera per image size (a photo collection): the pairs between cameras
            pairs = [
                (a, b, g)
                for (a, b), g in self._pairs.items()
                if g is not None and g.F is not None and not (g.H is not None and g.h_ratio >= cfg.planar_h_ratio)
            ]
            if pairs:
                focal, determined = calibrate_across_cameras(
                    focal,
                    determined,
                    sizes,
                    np.array([cams[a] for a, _, _ in pairs]),
                    np.array([cams[b] for _, b, _ in pairs]),
                    [g.F for _, _, g in pairs],
                    [float(g.idx_i.shape[0]) for _, _, g in pairs],
                    cfg.focal_min_factor,
                    cfg.focal_max_factor,
                )
        out: dict[int, np.ndarray] = {}
        for c in cameras:
            w, h = sizes[c]
            f = float(focal[c])
            out[c] = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
        return out

    # ---- relative pose --------------------------------------------------------------------
    def _pose(self, images: ImageSet, g: PairGeometry, Ks: dict[int, np.ndarray]) -> PairMatches | None:
        cfg = self.config
        Ki = Ks[int(images.camera_of_image[g.i])]
        Kj = Ks[int(images.camera_of_image[g.j])]
        uv_i, uv_j = self.features(images, g.i).uv[g.idx_i], self.features(images, g.j).uv[g.idx_j]
        if images.known_cameras is not None:
            ci, cj = int(images.camera_of_image[g.i]), int(images.camera_of_image[g.j])
            dist_i, dist_j = images.known_cameras.params[ci, 4:8], images.known_cameras.params[cj, 4:8]
        else:
            dist_i = dist_j = np.zeros(4)
        xi = cv2.undistortPoints(uv_i.reshape(-1, 1, 2), Ki, dist_i).reshape(-1, 2)
        xj = cv2.undistortPoints(uv_j.reshape(-1, 1, 2), Kj, dist_j).reshape(-1, 2)
        # support of a candidate pose: Sampson error within twice the RANSAC threshold, in front
        support_thr = 2.0 * cfg.ransac_threshold_px / (0.5 * (Ki[0, 0] + Kj[0, 0]))
        pose = None  # (R, t, keep) from the essential matrix
        if g.F is not None:
            E = Kj.T @ g.F @ Ki
            U, _, Vt = np.linalg.svd(E)
            E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt  # nearest essential matrix
            pose = two_view.recover_pose(E, xi, xj)
            cams = (int(images.camera_of_image[g.i]), int(images.camera_of_image[g.j]))
            if images.known_cameras is None and all(self._calibrated.get(c, False) for c in cams):
                pose = self._calibrated_pose(pose, xi, xj, support_thr)
        planar = g.H is not None and g.h_ratio >= cfg.planar_h_ratio
        if pose is None and not planar:
            logger.debug("pair (%d, %d): no relative pose, dropped", g.i, g.j)
            return None
        H = None
        hpose = None
        if planar:
            # A plane (or a rotating camera): F is not determined by the matches, so the pose of
            # its essential matrix is arbitrary; the homography's decomposition is not (COLMAP's
            # planar two-view geometry). It is taken unless the essential matrix's epipolar
            # geometry is clearly supported by more points (off-plane ones).
            hpose = two_view.pose_from_homography(np.linalg.inv(Kj) @ g.H @ Ki, xi, xj, support_thr)
            if hpose is not None and pose is not None:
                n_h = int(hpose[3].sum())
                n_e = int(two_view.pose_support(pose[0], pose[1], xi, xj, support_thr).sum())
                if n_e > n_h + max(2, int(0.05 * n_h)):
                    hpose = None
        if hpose is not None:
            R, t, _, keep = hpose
            if not t.any() or np.median(_parallax_deg(R, xi, xj)) < cfg.min_parallax_deg:
                H = g.H  # the plane at infinity: a rotating camera (rotation from H, below)
            else:
                logger.debug("pair (%d, %d): pose from the homography (H/F %.2f)", g.i, g.j, g.h_ratio)
        elif pose is not None:
            R, t, keep = pose
            if np.median(_parallax_deg(R, xi, xj)) < cfg.min_parallax_deg:
                # only low-parallax pairs need this homography (fitted to the verified inliers)
                hfit = two_view.homography(uv_i, uv_j, 2.0 * cfg.ransac_threshold_px)
                H = None if hfit is None else hfit[0]
        else:
            H = g.H  # no physical decomposition of a homography-only pair: treat it as a rotation
        if H is not None:
            M = np.linalg.inv(Kj) @ H @ Ki
            R = project_to_so3(M if np.linalg.det(M) > 0 else -M)
            t = np.zeros(3)  # direction unknown: low parallax / pure rotation
            keep = np.ones(g.idx_i.shape[0], dtype=bool)
        if int(keep.sum()) < cfg.min_inliers:
            return None
        return PairMatches(
            i=g.i,
            j=g.j,
            kp_i=g.idx_i[keep].astype(np.int64),
            kp_j=g.idx_j[keep].astype(np.int64),
            uv_i=uv_i[keep],
            uv_j=uv_j[keep],
            confidence=g.confidence[keep],
            R_ji=R,
            t_ji=t,
            num_inliers=int(keep.sum()),
            F=g.F,
        )

    def _calibrated_pose(self, pose, xi: np.ndarray, xj: np.ndarray, support_thr: float):
        """The better supported of the pose of ``E = K_j^T F K_i`` (``pose``: (R, t, keep) or None)
        and the pose of a calibrated five-point essential matrix fitted to the same inliers' rays
        ``xi``, ``xj`` (M, 2) with the self-calibrated K, for pairs of cameras whose focal their own
        pairs (or EXIF) determine (with an uninformed prior focal, as on an orbit, the calibrated fit
        would fit the wrong K: on nerf_synthetic_lego it let flipped pairs through, AUC@30 0.798
        -> 0.617). F has seven degrees of freedom and is
        not determined by matches on one plane (a table top, a floor), so projecting it onto the
        essential manifold can give a pose tens of degrees wrong where the five-point estimate,
        which a plane does not make degenerate, is right (COLMAP estimates E whenever the focal
        is known). Support: Sampson error within ``support_thr`` (normalised units), in front.
        Measured on vggt_kitchen against COLMAP's poses: median rotation error of the verified
        pairs 2.0 -> 1.9 deg, pairs beyond 5 deg 11 -> 7 of 31, the worst 91 -> 9 deg."""
        cfg = self.config
        fit = two_view.essential(xi, xj, 0.5 * support_thr, cfg.ransac_confidence, cfg.ransac_max_iters)
        alt = None if fit is None else two_view.recover_pose(fit[0], xi, xj)
        if alt is None:
            return pose
        keep = two_view.pose_support(alt[0], alt[1], xi, xj, support_thr)
        n_alt = int(keep.sum())
        n_pose = -1 if pose is None else int(two_view.pose_support(pose[0], pose[1], xi, xj, support_thr).sum())
        if n_alt <= n_pose + max(2, int(0.05 * n_pose)):  # clearly better, as a homography must be
            return pose
        return alt[0], alt[1], keep

    @staticmethod
    def _swap(m: PairMatches) -> PairMatches:
        """The same matches seen from j: cam_i_from_cam_j, F transposed."""
        R_ij = m.R_ji.T
        return PairMatches(
            i=m.j,
            j=m.i,
            kp_i=m.kp_j,
            kp_j=m.kp_i,
            uv_i=m.uv_j,
            uv_j=m.uv_i,
            confidence=m.confidence,
            R_ji=R_ij,
            t_ji=-R_ij @ m.t_ji,
            num_inliers=m.num_inliers,
            metric=m.metric,
            F=None if m.F is None else m.F.T,
        )

    # ---- exhaustive pair selection ----------------------------------------------------------
    def candidate_pairs(self, images: ImageSet, frames: tuple[int, ...]) -> list[tuple[int, int]]:
        """Pairs (a < b) of ``frames`` to match in full in an exhaustive window.

        Every pair when ``exhaustive_neighbours`` is 0 or covers all other frames. Otherwise every
        pair that cannot be screened, and by screening match count (``screen_count``): each frame's
        ``exhaustive_neighbours`` best partners with at least ``screen_min_matches``, plus a maximum
        spanning tree over the counts (so one candidate graph spans the window where screening can
        connect it). Sorted.
        """
        cfg = self.config
        frames = tuple(sorted(frames))
        every = [(a, b) for n, a in enumerate(frames) for b in frames[n + 1 :]]
        k = cfg.exhaustive_neighbours
        if k <= 0 or len(frames) - 1 <= k:
            return every
        screened = {p: self.screen_count(images, *p) for p in every}
        # a pair that cannot be screened (an image with few features: cheap to match) stays in
        chosen: set[tuple[int, int]] = {p for p, c in screened.items() if c is None}
        counts = {p: (0 if c is None else c) for p, c in screened.items()}
        for f in frames:
            mine = [(counts[(min(f, g), max(f, g))], -g, g) for g in frames if g != f]
            for c, _, g in sorted(mine, reverse=True)[:k]:
                if c >= cfg.screen_min_matches:
                    chosen.add((min(f, g), max(f, g)))
        parent = {f: f for f in frames}

        def find(x: int) -> int:
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        for a, b in sorted(every, key=lambda p: (-counts[p], p)):
            if counts[(a, b)] < cfg.screen_min_matches:
                break
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[ra] = rb
                chosen.add((a, b))
        return sorted(chosen)

    def _extra_pairs(
        self, images: ImageSet, frames: tuple[int, ...], tried: list[tuple[int, int]]
    ) -> list[tuple[int, int]]:
        """More pairs for weakly connected frames of an exhaustive window: a frame with fewer than
        ``min_verified_partners`` verified pairs among ``tried`` is matched with its next best
        screening partners (in screening order, at most ``exhaustive_neighbours`` more) until it
        has that many. A frame on a single verified pair hangs on that one pair's rotation (and
        no triangle can check it), so a few more partners are worth their matching time."""
        cfg = self.config
        want = cfg.min_verified_partners
        if want <= 0 or cfg.exhaustive_neighbours <= 0:
            return []
        done = set(tried)
        degree = dict.fromkeys(frames, 0)
        for a, b in tried:
            if self.pair(images, a, b) is not None:
                degree[a] += 1
                degree[b] += 1
        extra: list[tuple[int, int]] = []
        for f in frames:
            if degree[f] >= want:
                continue
            ranked = sorted(
                (g for g in frames if g != f and (min(f, g), max(f, g)) not in done),
                key=lambda g: (-(self.screen_count(images, f, g) or 0), g),
            )
            for g in ranked[: cfg.exhaustive_neighbours]:
                key = (min(f, g), max(f, g))
                done.add(key)
                extra.append(key)
                if self.pair(images, *key) is not None:
                    degree[f] += 1
                    degree[g] += 1
                    if degree[f] >= want:
                        break
        return extra

    def _closure_check(
        self,
        images: ImageSet,
        matches: list[PairMatches],
        Ks: dict[int, np.ndarray],
        rejected: frozenset[tuple[int, int]] | set[tuple[int, int]] = frozenset(),
    ) -> list[PairMatches]:
        """``matches`` without the pairs ``view_graph.closure_check`` rejects, plus the pairs it
        verified in agreement with the ones it kept (except ``rejected`` ones, which the triangle
        check dropped: they still count as support)."""
        found: dict[tuple[int, int], PairMatches] = {}

        def verify(k: int, l: int) -> np.ndarray | None:
            g = self.pair(images, k, l)
            m = None if g is None else self._pose(images, g, Ks)
            if m is None:
                return None
            found[(k, l)] = m  # g.i = k < l: R_ji is cam_l_from_cam_k
            return m.R_ji

        rotations = {
            (m.i, m.j) if m.i < m.j else (m.j, m.i): m.R_ji if m.i < m.j else m.R_ji.T for m in matches
        }
        drop, added = closure_check(
            rotations,
            verify,
            self.config.max_cycle_error_deg,
            self.config.closure_min_misses,
            disconnect_min_misses=self.config.closure_disconnect_misses,
        )
        if drop or added:
            logger.debug("closure check: dropped %s, added %s", sorted(drop), sorted(added))
        kept = [m for m in matches if (min(m.i, m.j), max(m.i, m.j)) not in drop]
        return kept + [found[k] for k in sorted(added) if k not in rejected]

    # ---- fine observations for the final refinement ----------------------------------------
    def fine_tracks(
        self, images: ImageSet, poses: Poses, cameras: Cameras, camera_of_image: np.ndarray, tracks: Tracks
    ) -> Tracks | None:
        """New tracks of the registered images' fine features (``extract_fine_features``: finer
        than the SIFT copy can hold), matched by the refined geometry; None when the option
        (``fine_min_factor``) is off or some registered image is less than that factor larger
        than its copy, or nothing matched.

        poses, cameras: the refined reconstruction; tracks: its observations, which pick the pairs:
        those of registered images that share at least ``min_inliers`` points (each image's
        ``fine_partners`` best). Each pair is matched (mutual nearest neighbours and ratio test) and
        its matches kept within ``ransac_threshold_px`` (Sampson distance) of the epipolar geometry
        of ``poses`` and ``cameras``. Returned tracks are indexed on their own (points from 0).
        """
        cfg = self.config
        if cfg.fine_min_factor is None or cfg.sift_max_side is None:
            return None
        reg = np.flatnonzero(poses.registered)
        if any(max(images.size(int(i))) < cfg.fine_min_factor * cfg.sift_max_side for i in reg):
            return None
        on = np.asarray(poses.registered, bool)[tracks.image_ids]
        obs_img, obs_pt = tracks.image_ids[on], tracks.point_ids[on]
        order = np.argsort(obs_pt, kind="stable")
        a, b = _pairs_within_groups(order, obs_pt[order])
        ia, ib = obs_img[a], obs_img[b]
        n = len(images)
        key, count = np.unique(np.minimum(ia, ib) * n + np.maximum(ia, ib), return_counts=True)
        ok = count >= cfg.min_inliers
        key, count = key[ok], count[ok]
        chosen: set[int] = set()
        for f in reg:
            mine = np.flatnonzero((key // n == f) | (key % n == f))
            chosen.update(key[mine[np.argsort(-count[mine], kind="stable")[: cfg.fine_partners]]].tolist())
        if not chosen:
            return None
        feats: dict[int, Features] = {}
        for f in sorted({int(k) // n for k in chosen} | {int(k) % n for k in chosen}):
            uv, desc = extract_fine_features(images.images[f], cfg)
            feats[f] = Features(uv, torch.from_numpy(desc).to(cfg.device))
        matches: list[PairMatches] = []
        for k in sorted(chosen):
            i, j = int(k) // n, int(k) % n
            ids_i, ids_j, conf = self._putative(feats[i], feats[j])
            if ids_i.shape[0] < cfg.min_inliers:
                continue
            R_ji, t_ji = relative_pose(poses.R[i], poses.t[i], poses.R[j], poses.t[j])
            m = PairMatches(
                i=i,
                j=j,
                kp_i=ids_i.astype(np.int64),
                kp_j=ids_j.astype(np.int64),
                uv_i=feats[i].uv[ids_i],
                uv_j=feats[j].uv[ids_j],
                confidence=conf,
                R_ji=R_ji,
                t_ji=t_ji / max(np.linalg.norm(t_ji), 1e-12),
                num_inliers=int(ids_i.shape[0]),
            )
            keep = epipolar_error_px(m, poses, cameras, camera_of_image) <= cfg.ransac_threshold_px
            if int(keep.sum()) < cfg.min_inliers:
                continue
            matches.append(
                replace(
                    m,
                    kp_i=m.kp_i[keep],
                    kp_j=m.kp_j[keep],
                    uv_i=m.uv_i[keep],
                    uv_j=m.uv_j[keep],
                    confidence=m.confidence[keep],
                    num_inliers=int(keep.sum()),
                )
            )
        if not matches:
            return None
        logger.debug("fine observations: %d of %d pairs matched", len(matches), len(chosen))
        tracks = build_tracks([WindowPrediction(Window(-1, tuple(int(i) for i in reg)), (), matches)], n)
        return tracks.subset(tracks.track_lengths()[tracks.point_ids] >= cfg.fine_min_views)

    # ---- keyframes ------------------------------------------------------------------------
    def coverage(self, images: ImageSet, frame: int, keyframes: tuple[int, ...]) -> float:
        """Fraction of ``frame``'s feature-holding grid cells that hold a verified match into
        ``keyframes``."""
        g = self.config.coverage_grid
        w, h = images.size(frame)
        uv = self.features(images, frame).uv
        if uv.shape[0] == 0:
            return 0.0

        def cells(pts: np.ndarray) -> np.ndarray:
            cx = np.clip((pts[:, 0] / w * g).astype(int), 0, g - 1)
            cy = np.clip((pts[:, 1] / h * g).astype(int), 0, g - 1)
            return np.unique(cy * g + cx)

        total = cells(uv)
        matched: list[np.ndarray] = []
        for k in keyframes:
            p = self.pair(images, frame, k)
            if p is not None:
                matched.append(p.idx_i if p.i == frame else p.idx_j)
        if not matched:
            return 0.0
        hit = cells(uv[np.unique(np.concatenate(matched))])
        return float(hit.shape[0]) / float(total.shape[0])

    # ---- resumable state (``window_cache``) ------------------------------------------------
    def cache_state(self) -> dict[str, dict]:
        """What later windows read from earlier ones (dicts that only grow): the verified pair
        geometries (self-calibration, coverage) and the screening counts."""
        return {"pairs": self._pairs, "screen": self._screen}

    def restore_state(self, state: dict[str, dict]) -> None:
        """Add entries of an earlier ``cache_state`` (a resumed run's finished windows)."""
        self._pairs.update(state.get("pairs", {}))
        self._screen.update(state.get("screen", {}))

    # ---- the protocol ---------------------------------------------------------------------
    def predict(
        self, images: ImageSet, window: Window, previous_keyframes: tuple[int, ...] = ()
    ) -> WindowPrediction:
        """Keyframes, verified matches (keyframe -> frame) and K priors for ``window``."""
        frames = tuple(window.frames)
        self.prefetch_features(images, frames, window)
        pairing = self.config.pairing
        if pairing == "auto":
            pairing = "all" if (not images.ordered and len(frames) == len(images)) else "keyframes"
        if pairing == "all":
            keyframes = tuple(sorted(frames))
            self.prefetch_screens(
                images, [(a, b) for n, a in enumerate(keyframes) for b in keyframes[n + 1 :]], window
            )
            pairs = self.candidate_pairs(images, keyframes)
            self.prefetch_pairs(images, pairs, window)
        else:
            # Frames shared with the next window: the last (size - stride) frames; we cannot see
            # the plan here, so keep one keyframe in the second half of the window.
            overlap = frames[len(frames) // 2 :] if len(frames) > 2 else ()

            def coverage(f: int, keys: tuple[int, ...]) -> float:
                # every keyframe is paired with every frame below: verify its pairs in one batch
                self.prefetch_pairs(images, [(k, g) for k in keys for g in frames if g != k], window)
                return self.coverage(images, f, keys)

            keyframes = select_keyframes(
                frames,
                coverage,
                self.config.keyframe_threshold,
                previous_keyframes,
                overlap,
            )
            pairs = []
            seen: set[tuple[int, int]] = set()
            for k in keyframes:
                for f in frames:
                    key = (min(k, f), max(k, f))
                    if f != k and key not in seen:
                        seen.add(key)
                        pairs.append((k, f))
            self.prefetch_pairs(images, pairs, window)
        geoms = [(a, b, self.pair(images, a, b)) for a, b in pairs]
        if pairing == "all":
            geoms += [(a, b, self.pair(images, a, b)) for a, b in self._extra_pairs(images, keyframes, pairs)]
        Ks = self.intrinsics(images)
        matches: list[PairMatches] = []
        for a, b, g in geoms:
            if g is None:
                continue
            m = self._pose(images, g, Ks)
            if m is None:
                continue
            matches.append(m if m.i == a else self._swap(m))
        if pairing == "all" and self.config.max_cycle_error_deg is not None:
            closure = self.config.closure_min_misses is not None
            # The closure test runs before the triangle check, so that what the triangle check's
            # "never disconnect" keeps is a pair that passed the closure test rather than a flip
            # it could not judge (a flip on no triangle is what joins the two sides of a symmetric
            # object otherwise), and again after it, for the pairs it left on no triangle.
            if closure:
                matches = self._closure_check(images, matches, Ks)
            rotations = {
                (m.i, m.j) if m.i < m.j else (m.j, m.i): m.R_ji if m.i < m.j else m.R_ji.T for m in matches
            }
            drop = rotation_cycle_filter(rotations, self.config.max_cycle_error_deg)
            matches = [m for m in matches if (min(m.i, m.j), max(m.i, m.j)) not in drop]
            if closure:
                matches = self._closure_check(images, matches, Ks, rejected=drop)
        priors = {f: FramePrior(frame=f, K=Ks[int(images.camera_of_image[f])].copy()) for f in frames}
        logger.debug(
            "window %d: %d frames, %d keyframes, %d/%d pairs verified",
            window.index,
            len(frames),
            len(keyframes),
            len(matches),
            len(pairs),
        )
        return WindowPrediction(window=window, keyframes=keyframes, matches=matches, priors=priors)


# ---- jobs run by an executor (module-level, so any process can run them) ---------------------
_WORKER_FRONTENDS: dict[str, ClassicalFrontend] = {}


def _worker_frontend(config: ClassicalFrontendConfig) -> ClassicalFrontend:
    """A cache-free frontend per process and config, for its pure per-pair methods."""
    key = repr(config)
    if key not in _WORKER_FRONTENDS:
        _WORKER_FRONTENDS[key] = ClassicalFrontend(config)
    return _WORKER_FRONTENDS[key]


def _as_features(shared, device: str) -> Features:
    uv, desc = shared.get()  # read-only when zero-copy from Ray's object store: never written
    return Features(uv, torch.from_numpy(desc if desc.flags.writeable else desc.copy()).to(device))


def _features_job(config: ClassicalFrontendConfig, item) -> tuple[np.ndarray, np.ndarray]:
    _, image = item
    return extract_features(image.get(), config)


def _screen_job(config: ClassicalFrontendConfig, item) -> int | None:
    _, _, si, sj = item
    return _worker_frontend(config)._screen_features(
        _as_features(si, config.device), _as_features(sj, config.device)
    )


def _pair_job(config: ClassicalFrontendConfig, known, item) -> tuple[PairGeometry | None, int | None]:
    """(geometry, screening count) of one pair, exactly as ``ClassicalFrontend._verify``."""
    i, j, ci, cj, si, sj, screened = item
    fe = _worker_frontend(config)
    fi, fj = _as_features(si, config.device), _as_features(sj, config.device)
    if screened is None:
        screened = fe._screen_features(fi, fj)
    return fe._verify_features(fi, fj, i, j, known, ci, cj, screened), screened

"""The only place that orders the stages (see DESIGN.md's data flow).

images -> ImageSet -> retrieval -> windows -> frontend (per window; then loop windows)
       -> tracks -> view graph (+ loop edges)
       -> rotation averaging -> global positioning -> bundle adjustment (rounds)
       -> dense depth -> Reconstruction -> export

Each stage is a function of typed values; this module wires them together, times them and
reports progress through an optional rich ``Progress`` that a caller passes in (the library
itself never prints).
"""

from __future__ import annotations

import itertools
import logging
import resource
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np

from glob3r_ns.bundle_adjustment import BAConfig, bundle_adjust
from glob3r_ns.calibration import calibrate_across_cameras, focal_is_determined
from glob3r_ns.depth import DepthAlignConfig, dense_depth, keyframe_scale_sources
from glob3r_ns.executor import Executor, make_executor
from glob3r_ns.frontends import FrontendConfig, make_frontend
from glob3r_ns.frontends.classical import ClassicalFrontendConfig
from glob3r_ns.image_io import load_image_set
from glob3r_ns.intrinsics import (
    IntrinsicsConfig,
    camera_problems,
    decision_sample,
    focal_only,
    focal_split,
    image_problems,
    kept_observations,
    per_image_cameras,
    relative_poses_for_focal,
    select_intrinsics,
)
from glob3r_ns.loops import LoopConfig, LoopReport, average_rotations_with_loops, filter_loop_predictions
from glob3r_ns.mvs import MVSConfig
from glob3r_ns.positioning import PositioningConfig, global_positioning
from glob3r_ns.refinement import (
    RefineConfig,
    RefineResult,
    refine,
    reprojection_errors,
    triangulate_tracks,
    triangulation_angles_deg,
)
from glob3r_ns.reregistration import ReregisterConfig, register_from_tracks, reregister
from glob3r_ns.retrieval import (
    RetrievalConfig,
    calibrated_similarity,
    global_descriptors,
    rootsift_features,
    similarity,
)
from glob3r_ns.rotation_averaging import RotationAveragingConfig, average_rotations
from glob3r_ns.tracks import build_tracks
from glob3r_ns.types import (
    CameraModel,
    Cameras,
    FramePrior,
    ImageSet,
    Reconstruction,
    Tracks,
    WindowPlan,
    WindowPrediction,
)
from glob3r_ns.view_graph import agreeing_groups, build_view_graph, initial_rotations
from glob3r_ns.window_cache import WindowCache
from glob3r_ns.windows import plan_loop_windows, plan_order, plan_windows

__all__ = ["PipelineConfig", "PipelineResult", "ReconstructionError", "reconstruct", "run_pipeline"]

logger = logging.getLogger(__name__)


class ReconstructionError(RuntimeError):
    """The images could not be reconstructed (the message says why and what to try)."""


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of the whole reconstruction."""

    max_image_size: int | None = 1024
    """Longer image side at working resolution in pixels (None: original size). Outputs are
    always written at the resolution of the input files."""
    ordered: Literal["auto", "yes", "no"] = "auto"
    """Whether the images are a sequence (video, numbered frames); 'auto' guesses from names."""
    window_mode: Literal["auto", "sequential", "exhaustive"] = "auto"
    """'sequential': sliding windows over the sequence; 'exhaustive': every pair is a candidate;
    'auto': sequential for sequences, exhaustive for unordered sets of moderate size."""
    window_size: int = 20
    """Frames per sliding window (paper: N=20)."""
    window_stride: int | None = None
    """Shift between windows (default: window_size // 2, the paper's half-window overlap)."""
    camera_model: CameraModel = CameraModel.SIMPLE_RADIAL
    """Camera model refined by bundle adjustment (COLMAP names)."""
    shared_intrinsics: bool = True
    """One camera for all images of the same size and EXIF focal (True) or one camera per image
    (False). With True the refined reconstruction is checked for images of one camera that do not
    share its focal (a zoom or two lenses of one image size, no EXIF focal: ``_focals_differ``);
    where they do not, the run starts again with them as a camera of their own, and says so."""
    intrinsics: tuple[float, ...] | None = None
    """Known intrinsics of the original images: f cx cy, fx fy cx cy, or fx fy cx cy k1 k2 p1 p2.
    When given they are held fixed; when absent they are estimated."""
    max_exhaustive: int = 80
    """Unordered sets of at most this many images get one exhaustive window ('auto' mode);
    larger ones sequential windows over a retrieval pseudo-order, plus loop windows."""
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    """Global descriptors (VLAD over the set's RootSIFT) for the pseudo-order and loops."""
    loops: LoopConfig = field(default_factory=LoopConfig)
    """Loop association over the keyframes of sequential plans."""
    frontend: FrontendConfig = field(default_factory=ClassicalFrontendConfig)
    """The frontend that turns each window into matches and relative poses."""
    rotation_averaging: RotationAveragingConfig = field(default_factory=RotationAveragingConfig)
    """Robust rotation averaging."""
    positioning: PositioningConfig = field(default_factory=PositioningConfig)
    """Global positioning (camera centres and points from rays)."""
    refinement: RefineConfig = field(default_factory=RefineConfig)
    """Bundle adjustment rounds with outlier filtering and re-triangulation (principal point held
    at the image centre; see ``refine_principal_point``)."""
    refine_principal_point: bool = True
    """After the rounds, free the principal point in one more bundle adjustment and keep the
    result only if it stays within ``principal_point_max_offset`` of the image centre. Measured on
    the posed real sets this raises AUC@30 on every one (TUM 0.960 -> 0.969, fountain 0.989 ->
    0.996, herz-jesu 0.989 -> 0.996, lego 0.442 -> 0.455: their principal points sit several
    pixels off centre); the guard keeps weakly constrained problems (a short orbit of small
    images) from trading focal and principal point for a wrong solution."""
    principal_point_max_offset: float = 0.05
    """Largest accepted principal-point offset from the image centre on each axis, as a fraction of
    the image's size on that axis (the posed sets' true offsets are 0-3.2 %)."""
    depth: bool = True
    """Compute dense depth + confidence for every registered image (multi-view stereo, or the
    learned frontend's depth aligned and checked) and write it (depth/, confidence/, dense_pc.ply)."""
    depth_align: DepthAlignConfig = field(default_factory=DepthAlignConfig)
    """Scale alignment of prior depth to the reconstruction, and the scale check of stereo depth."""
    mvs: MVSConfig = field(default_factory=MVSConfig)
    """Multi-view stereo (plane sweep) after bundle adjustment."""
    cache_dir: Path | None = None
    """Keep each window's frontend output here and reuse it (``window_cache``): a killed run
    started again with the same folder resumes after the last finished window; an entry is
    used only when the window's images and the frontend options are unchanged."""
    max_resident_images: int | None = 256
    """Sets of more images than this keep only the most recently used this many in memory at
    working resolution, the others in a temporary folder (``spill``); None: all in memory."""
    max_global_images: int | None = 300
    """Sequences of more frames than this solve the global stages (view graph, rotation averaging,
    positioning, the intrinsics decision and bundle adjustment) on this many of them: the
    frontend's keyframes, the frames of kept loop pairs, and frames evenly spread along the
    sequence to fill up. Every other frame is then registered against the refined points from its
    own track observations (absolute pose, pose-only adjustment, the checks of every image;
    ``reregistration.register_from_tracks``). The global stages' time and memory are then bounded
    by this number, not by the sequence's length; None: all frames in the global stages."""
    reregistration: ReregisterConfig = field(default_factory=ReregisterConfig)
    """Images left unregistered after refinement get a second chance by absolute pose against the
    final tracks, checked like every image (``reregistration``)."""
    intrinsics_selection: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)
    """Which estimated intrinsics the refinement frees (``intrinsics.select_intrinsics``) and the
    checks every camera and image must pass before a result is returned."""
    executor: Literal["local", "ray"] = "local"
    """Where the frontend's per-image / per-pair jobs and the per-frame dense depth run: 'local'
    in this process, 'ray' as Ray tasks (``pip install glob3r-ns[ray]``; ``glob3r_ns.executor``).
    The result is the same with either; the global stages always run in this process."""
    ray_address: str | None = None
    """With executor 'ray': the cluster to run on ('auto': the one ``ray start --head`` started
    on this network; 'ray://HOST:10001'); None starts a local Ray runtime for the run."""
    ray_num_cpus: int | None = None
    """With executor 'ray' and no ray_address: CPUs of the local runtime (None: all of them)."""


@dataclass(frozen=True)
class PipelineResult:
    """A reconstruction and how it was made.

    timings: stage name -> seconds, in stage order. peak_memory_mb: peak resident memory of the
    process so far (ru_maxrss; run in a fresh process for a per-run figure; CUDA memory excluded).
    """

    reconstruction: Reconstruction
    images: ImageSet
    plan: WindowPlan
    timings: dict[str, float]
    peak_memory_mb: float
    dropped_images: list[str]
    export: object | None = None
    loops: LoopReport | None = None
    """Loop windows and loop pairs (None when loop association did not run)."""
    warnings: list[str] = field(default_factory=list)
    """What the run decided or saw that a user should know (also logged): images unregistered
    after refinement and why, intrinsics held because the capture does not determine them, signs
    of a wrong model (``diagnostics``)."""
    global_frames: int | None = None
    """How many frames the global stages solved where a long sequence solved them on a subset
    (``PipelineConfig.max_global_images``; the others were registered from their tracks); None:
    all frames."""
    diagnostics: dict[str, float] = field(default_factory=dict)
    """Signs of a bad model: ``rotation_outlier_fraction`` (view-graph edges that rotation
    averaging rejects), ``observation_outlier_fraction`` (track observations that global
    positioning rejects), ``unconfirmed_view_fraction`` (registered views outside the largest group
    that the pairs agreeing with the final model connect, ``view_graph.agreeing_groups``);
    ``focal_split_gain``: the relative change of inlier observations when one camera is split
    in two by its images' own focals (``_focals_differ``; NaN where not tried)."""
    focal_from_pairs: np.ndarray | None = None
    """(C,) bool, whether the verified pairs determined each camera's start focal (else it started
    from the best focal hypothesis around the uninformed prior); None where the intrinsics were
    not decided (given)."""
    intrinsics_freed: tuple[str, ...] = ()
    """What the final refinement left free ('focal', 'distortion'); the rest was held."""

    @property
    def mean_reprojection_error(self) -> float:
        e = self.reconstruction.reprojection_error
        return float(np.mean(e)) if e.size else float("nan")


class _Stages:
    """Times stages and drives the optional rich progress display."""

    def __init__(self, progress) -> None:
        self.progress = progress
        self.timings: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[object]:
        task = None
        if self.progress is not None:
            task = self.progress.add_task(name, total=total if total is not None else 1)
        t0 = time.perf_counter()
        try:
            yield (
                (lambda advance=1: self.progress.advance(task, advance))
                if task is not None
                else (lambda advance=1: None)
            )
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
            if task is not None:
                self.progress.update(task, completed=total if total is not None else 1)


def _initial_cameras(images: ImageSet, predictions: list[WindowPrediction], model: CameraModel) -> Cameras:
    """Start intrinsics: the known cameras, else the frontend's K priors (median over windows)."""
    if images.known_cameras is not None:
        return replace(images.known_cameras, model=model)
    num_cams = int(images.camera_of_image.max()) + 1
    params = np.zeros((num_cams, 8))
    sizes = np.zeros((num_cams, 2), dtype=np.int64)
    for c in range(num_cams):
        members = np.flatnonzero(images.camera_of_image == c)
        w, h = images.size(int(members[0]))
        sizes[c] = (w, h)
        Ks = [
            p.K
            for pred in predictions
            for f, p in pred.priors.items()
            if p.K is not None and images.camera_of_image[f] == c
        ]
        if Ks:
            f = float(np.median([0.5 * (K[0, 0] + K[1, 1]) for K in Ks]))
        else:
            f = 1.2 * max(w, h)  # COLMAP's prior when nothing else is known
        params[c, :4] = (f, f, w / 2.0, h / 2.0)
    return Cameras(params, sizes, model)


def _point_colors(images: ImageSet, tracks: Tracks) -> np.ndarray:
    """(P, 3) uint8 mean colour of each point over its observations (nearest pixel)."""
    acc = np.zeros((tracks.num_points, 3))
    for i in np.unique(tracks.image_ids):
        obs = np.flatnonzero(tracks.image_ids == i)
        img = images.images[int(i)]
        h, w = img.shape[:2]
        x = np.clip(np.floor(tracks.uv[obs, 0]).astype(int), 0, w - 1)  # +0.5 centres: floor = pixel
        y = np.clip(np.floor(tracks.uv[obs, 1]).astype(int), 0, h - 1)
        np.add.at(acc, tracks.point_ids[obs], img[y, x].astype(np.float64))
    counts = np.maximum(tracks.track_lengths(), 1)[:, None]
    return np.clip(np.round(acc / counts), 0, 255).astype(np.uint8)


def _with_principal_point(ref: RefineResult, camera_of_image: np.ndarray, ba: BAConfig, max_offset: float):
    """``ref`` after one more BA with the principal point free, if on each axis the principal
    point stays within ``max_offset`` times that axis's image size of the image centre; else
    ``ref`` unchanged.

    Per axis, not per longer side: on a wide image a principal point allowed 5 % of the width
    vertically sits 17 % of the height off centre (1024x309). Over forward motion the principal
    point trades against the cameras' pitch and yaw, which a shared offset turns by the same angle
    (a rotation of the world about the camera, all but a gauge): measured on
    ``kitti_short_straight`` with a 760 px SIFT copy, where k1 = 0.026 was freed, the principal
    point went from the centre (512, 154.5) to (538, 197) (truth (502.6, 152.8)), 4.1 % of the
    width but 14 % of the height, and AUC@5 fell from 0.81 to 0.002."""
    res = bundle_adjust(
        ref.poses,
        ref.cameras,
        camera_of_image,
        ref.points,
        ref.tracks,
        replace(ba, refine_principal_point=True),
    )
    sizes = ref.cameras.sizes.astype(np.float64)
    offset = (np.abs(res.cameras.params[:, 2:4] - sizes / 2.0) / sizes).max(1)  # (C,) largest per axis
    if not (np.all(offset < max_offset) and res.final_cost <= res.initial_cost):
        logger.info("principal point not refined: offset %s of the image size", np.round(offset, 3))
        return ref
    error = np.linalg.norm(res.residuals, axis=1)
    return replace(ref, poses=res.poses, cameras=res.cameras, points=res.points, reprojection_error=error)


def _focals_differ(
    ref: RefineResult,
    images: ImageSet,
    tracks: Tracks,
    points: np.ndarray,
    ref_config: RefineConfig,
    ba: BAConfig,
    config: PipelineConfig,
) -> tuple[float, tuple[ImageSet, str] | None]:
    """``(gain, (images with one camera split in two, why))`` where the images of a camera do not
    share one focal (a zoom, or two lenses of one image size, and no EXIF focal to tell them
    apart), else ``(gain, None)``; gain: the split's relative change of inlier observations (NaN
    when no camera has two registered images).

    ``intrinsics.focal_split`` proposes the split (at the widest gap between the images' own
    focals). It is taken as the intrinsics decision takes a freed parameter: refined with the two
    focals free (from ``ref``'s poses and the positioning's ``tracks`` / ``points``, the distortion
    and principal point held at ``ref``'s), it must keep more than ``1 + free_inlier_tolerance``
    times the inlier observations of ``ref`` (the fit otherwise written) with plausible cameras.
    The two focals must also differ by more than ``max_focal_spread`` (a zoom, not one lens).
    One more focal buys a shared camera nothing: measured on the posed sets the split keeps
    -4.0 to +0.4 % observations (a focal per image would keep up to +2.3 %, tum_fr1_rpy, whose
    rolling shutter each image's focal absorbs); on herz-jesu frames whose every other one was
    zoomed 1.4x, +14 % (4801 against 4201), the second camera at 1.41x the first's focal.
    """
    proposal = focal_split(ref, images.camera_of_image, ba)
    if proposal is None:
        return float("nan"), None
    split, cameras, gap = proposal
    two = refine(ref.poses, cameras, split, points, tracks, replace(ref_config, ba=focal_only(ba)))
    threshold = ref_config.last_threshold
    n_ref, n_two = kept_observations(ref, threshold), kept_observations(two, threshold)
    gain = n_two / max(n_ref, 1) - 1.0
    tolerance = config.intrinsics_selection.free_inlier_tolerance
    new = cameras.num_cameras - 1
    upper = np.flatnonzero(split == new)  # the images split off (never none: ``focal_split``)
    old = int(images.camera_of_image[upper[0]])
    ratio = two.cameras.params[new, 0] / two.cameras.params[old, 0]
    # two focals that agree within the precision a freed focal is resolved to (the fixed-point
    # check's spread) are one lens: the extra observations are the extra freedom's, not a zoom's
    # (measured on kitti_short_straight with a 760 px SIFT copy: 5 of 51 frames at 1.00x, +2.2 %);
    # a non-finite focal (NaN ratio) is no split either
    same = not abs(np.log(ratio)) > config.intrinsics_selection.max_focal_spread
    if same or camera_problems(two.cameras, config.intrinsics_selection) or not n_two > (1.0 + tolerance) * n_ref:
        logger.info("one focal per camera: split at a gap of %.1f %% between the images' own focals, "
                    "two focals (%.3fx) keep %d inlier observations against %d", 100 * gap, ratio, n_two, n_ref)
        return gain, None
    priors = images.focal_priors
    if priors is not None:
        priors = np.append(priors, priors[old])
    why = (
        f"the images of a camera do not share one focal length (a zoom, or two lenses of one image size "
        f"without EXIF focal): {upper.size} of them at {ratio:.2f}x the focal of the other "
        f"{int(np.sum(split == old))} keep {n_two} inlier observations against {n_ref} with one focal, so they "
        "were reconstructed again as a camera of their own (--pipeline.no-shared-intrinsics gives every "
        "image its own)"
    )
    return gain, (replace(images, camera_of_image=split, focal_priors=priors), why)


def _with_fine_tracks(
    ref: RefineResult,
    frontend,
    images: ImageSet,
    ref_config: RefineConfig,
    ba: BAConfig,
    principal_point: bool,
    config: PipelineConfig,
) -> RefineResult:
    """``ref`` refined again with the frontend's fine observations added to its tracks
    (``fine_tracks``: keypoints finer than the SIFT copy holds, matched between the registered
    images by the refined geometry; the images and poses are those of ``ref``), with the
    intrinsics ``ba`` frees (and the principal point as before when ``principal_point``); ``ref``
    unchanged when there are none, or when the result leaves a registered image with fewer
    observations than an image needs or an implausible camera."""
    coi = images.camera_of_image
    new = frontend.fine_tracks(images, ref.poses, ref.cameras, coi, ref.tracks)
    if new is None:
        return ref
    points = triangulate_tracks(ref.poses, ref.cameras, coi, new)
    depth = np.einsum("oij,oj->oi", ref.poses.R[new.image_ids], points[new.point_ids])[:, 2]
    depth += ref.poses.t[new.image_ids, 2]
    ahead = np.isfinite(points).all(1) & (np.bincount(new.point_ids, depth <= 0, new.num_points) == 0)
    new, old = new.subset_with_index(ahead[new.point_ids])
    # the new observations are filtered as the refinement's last round filters (reprojection
    # error, triangulation angle) against the refined cameras, which stay where they are: another
    # round of filtering and re-triangulation of the old tracks moves weakly held views (measured on
    # nerf_synthetic_lego: AUC@30 0.798 -> 0.776 with the old tracks alone)
    if ref_config.max_error_px:
        error = reprojection_errors(ref.poses, ref.cameras, coi, points[old], new, ba)
        new = new.subset(error <= ref_config.max_error_px[-1])
    points = triangulate_tracks(ref.poses, ref.cameras, coi, new)
    wide = triangulation_angles_deg(points, ref.poses, new) >= ref_config.min_triangulation_angle_deg
    new, old = new.subset_with_index(wide[new.point_ids])
    t = ref.tracks
    tracks = Tracks(
        np.r_[t.image_ids, new.image_ids],
        np.r_[t.point_ids, new.point_ids + t.num_points],
        np.r_[t.uv, new.uv],
        np.r_[t.confidence, new.confidence],
        t.num_points + new.num_points,
    )
    points = np.r_[ref.points, points[old]]
    fine = refine(ref.poses, ref.cameras, coi, points, tracks, replace(ref_config, ba=ba, max_error_px=()))
    if principal_point:
        fine = _with_principal_point(fine, coi, ba, config.principal_point_max_offset)
    registered = np.flatnonzero(fine.poses.registered)
    counts = np.bincount(fine.tracks.image_ids, minlength=len(images))[registered]
    problems = camera_problems(fine.cameras, config.intrinsics_selection)
    if problems or counts.size == 0 or counts.min() < config.intrinsics_selection.min_observations:
        logger.info("fine observations not used: %s", problems or f"an image keeps {counts.min()}")
        return ref
    logger.info(
        "fine observations: %d of %d points (were %d of %d)",
        fine.tracks.num_observations,
        fine.tracks.num_points,
        t.num_observations,
        t.num_points,
    )
    return fine


def _predict(frontend, images: ImageSet, window, keyframes: tuple[int, ...], cache: WindowCache | None):
    """``frontend.predict``, read from / written to ``cache`` when there is one (a frontend with
    ``cache_state`` / ``restore_state`` also gets the state its finished windows added)."""
    if cache is None:
        return frontend.predict(images, window, keyframes)
    restore, state = getattr(frontend, "restore_state", None), getattr(frontend, "cache_state", None)
    got = cache.load(window, keyframes)
    if got is not None:
        pred, delta = got
        if restore is not None and delta is not None:
            restore(delta)
            cache.mark_restored(delta)
        return pred
    pred = frontend.predict(images, window, keyframes)
    cache.store(window, keyframes, pred, cache.state_delta(state() if state is not None else None))
    return pred


def _predict_windows(frontend, images: ImageSet, windows, cache: WindowCache | None):
    """The predictions of ``windows`` in order, each given the keyframes of those before it: the
    frontend's own ``predict_windows`` where it has one (a learned frontend keeps the next windows'
    jobs running meanwhile), else ``_predict`` one window after another."""
    many = getattr(frontend, "predict_windows", None)
    if callable(many):
        yield from many(images, windows, (), cache)
        return
    keyframes: tuple[int, ...] = ()
    for window in windows:
        pred = _predict(frontend, images, window, keyframes, cache)
        keyframes = tuple(sorted(set(keyframes) | set(pred.keyframes)))
        yield pred


def _local_descriptors(frontend, images: ImageSet) -> Sequence[np.ndarray]:
    """(K_i, 128) RootSIFT of every image for retrieval: the classical frontend's own features
    (computed once, reused by its windows), else a small extraction of our own."""
    feats = getattr(frontend, "features", None)
    if callable(feats):
        prefetch = getattr(frontend, "prefetch_features", None)
        if callable(prefetch):  # in batches, so that a long sequence's features spill as they come
            batch = getattr(frontend.config, "max_resident_features", None) or len(images)
            for start in range(0, len(images), batch):
                prefetch(images, range(start, min(start + batch, len(images))))
        return _Descriptors(lambda i: feats(images, i).desc.cpu().numpy(), len(images))
    return [rootsift_features(img) for img in images.images]


class _Descriptors(Sequence):
    """Each image's local descriptors, read from the frontend when asked for (not all held)."""

    def __init__(self, get: Callable[[int], np.ndarray], n: int) -> None:
        self._get, self._n = get, n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self._get(k) for k in range(*i.indices(self._n))]
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return self._get(i % self._n)


def _focal_from_pairs(
    images: ImageSet, matches: list, predictions: list[WindowPrediction], cameras: Cameras
) -> np.ndarray:
    """(C,) bool: whether each camera's start focal was determined by the data: the frontend
    predicted intrinsics (a learned frontend's K priors), or the verified pairs' fundamental
    matrices pin it down (``calibration.focal_is_determined`` on the camera's own pairs, else,
    with several cameras, ``calibration.calibrate_across_cameras`` on the pairs between them from
    the start ``cameras``); else it is an uninformed default."""
    if any(p.K is not None for pred in predictions for p in pred.priors.values()) and not any(
        m.F is not None for m in matches
    ):
        return np.ones(cameras.num_cameras, dtype=bool)
    cams = images.camera_of_image
    determined = np.zeros(cameras.num_cameras, dtype=bool)
    for c in np.unique(cams):
        Fs = [m.F for m in matches if m.F is not None and cams[m.i] == c and cams[m.j] == c]
        w, h = images.size(int(np.flatnonzero(cams == c)[0]))
        determined[c] = focal_is_determined(Fs, w, h)
    if determined[np.unique(cams)].all() or cameras.num_cameras == 1:
        return determined
    with_F = [m for m in matches if m.F is not None]
    exif = np.isfinite(images.focal_priors) if images.focal_priors is not None else np.zeros_like(determined)
    _, found = calibrate_across_cameras(
        cameras.params[:, 0],
        determined | exif,  # an EXIF focal anchors the others, but is not determined by the pairs
        cameras.sizes,
        np.array([cams[m.i] for m in with_F], dtype=np.int64),
        np.array([cams[m.j] for m in with_F], dtype=np.int64),
        [m.F for m in with_F],
        [float(m.uv_i.shape[0]) for m in with_F],
    )
    return np.where(exif, determined, found)


def _unregister_unsupported(ref: RefineResult, images: ImageSet, config: PipelineConfig):
    """``ref`` with the registered images that ``intrinsics.image_problems`` rejects unregistered
    (their observations removed, points left with fewer than two dropped); and image -> why."""
    if ref.tracks.num_observations == 0:
        # no point survived (pure rotation: every triangulation angle is below the refinement's
        # minimum): the poses are rotation averaging's alone and there is nothing to check them by
        logger.warning("no 3D point survived refinement: the poses rest on rotation averaging alone")
        return ref, {}
    threshold = config.refinement.last_threshold
    e = ref.reprojection_error
    inlier = np.isfinite(e) & (e <= threshold)
    lost = image_problems(
        ref.poses,
        ref.cameras,
        images.camera_of_image,
        ref.points,
        ref.tracks,
        inlier,
        config.intrinsics_selection,
    )
    if not lost:
        return ref, lost
    registered = np.array(ref.poses.registered)
    registered[list(lost)] = False
    tracks, old = ref.tracks.subset_with_index(registered[ref.tracks.image_ids])
    keep_obs = registered[ref.tracks.image_ids]
    keep_obs &= np.isin(ref.tracks.point_ids, old)
    R, t = np.array(ref.poses.R), np.array(ref.poses.t)
    R[list(lost)], t[list(lost)] = np.eye(3), 0.0  # unregistered rows are identity / zero (types.Poses)
    poses = replace(ref.poses, R=R, t=t, registered=registered)
    return (
        replace(
            ref,
            poses=poses,
            points=ref.points[old],
            tracks=tracks,
            reprojection_error=ref.reprojection_error[keep_obs],
            point_index=ref.point_index[old],
        ),
        lost,
    )


def _global_frames(
    n: int, keyframes: tuple[int, ...], loops: LoopReport | None, plan: WindowPlan, max_images: int | None
) -> np.ndarray | None:
    """(n,) bool: the frames of the global stages (``PipelineConfig.max_global_images``), or None
    for all of them: the frontend's keyframes; then the frames of kept loop pairs, those in the
    most pairs first; then frames evenly spread along the plan's order; at most ``max_images``
    (more only where the keyframes alone are more)."""
    if max_images is None or n <= max_images or plan.mode != "sequential":
        return None
    chosen = np.zeros(n, dtype=bool)
    chosen[list(keyframes)] = True
    if loops is not None and loops.kept:
        count = np.bincount(np.asarray(loops.kept, dtype=np.int64).ravel(), minlength=n)
        count[chosen] = 0
        ranked = np.argsort(-count, kind="stable")[: int((count > 0).sum())]
        chosen[ranked[: max(0, max_images - int(chosen.sum()))]] = True
    order = np.argsort(plan_order(plan, n), kind="stable")
    rest = order[~chosen[order]]
    fill = max_images - int(chosen.sum())
    if fill > 0 and rest.size:
        chosen[rest[np.unique(np.linspace(0, rest.size - 1, min(fill, rest.size)).round().astype(int))]] = True
    return chosen


def _observation_keys(tracks: Tracks) -> np.ndarray:
    """(O,) one opaque key per observation: its image and its exact pixel."""
    rows = np.ascontiguousarray(np.c_[tracks.image_ids.astype(np.float64), tracks.uv.astype(np.float64)])
    return rows.view(np.dtype((np.void, rows.itemsize * 3))).ravel()


def _refined_point_of(ref: RefineResult, sub: Tracks, sub_points: np.ndarray, num_points: int) -> np.ndarray:
    """(num_points,) the point of ``ref`` that each frontend track became, -1 where none.

    sub: the tracks the global stages started from, ``sub_points`` (P_sub,) the frontend track of
    each of its points. The refinement keeps observations exactly as the frontend gave them (image
    and pixel), so a refined point is the track whose observations it holds."""
    keys = _observation_keys(sub)
    order = np.argsort(keys, kind="stable")
    found = _observation_keys(ref.tracks)
    at = np.minimum(np.searchsorted(keys[order], found), len(order) - 1)
    same = keys[order][at] == found
    point_of = np.full(num_points, -1, dtype=np.int64)
    point_of[sub_points[sub.point_ids[order[at[same]]]]] = ref.tracks.point_ids[same]
    return point_of


def _inlier_px(config: PipelineConfig) -> float:
    """The refinement's last reprojection threshold (pixels, working resolution; 2 px without
    rounds): the inlier test of registration against the refined model and of pair agreement."""
    return config.refinement.max_error_px[-1] if config.refinement.max_error_px else 2.0


def _partner_ranking(u: int, position: np.ndarray, sim: np.ndarray | None) -> list[int]:
    """Images ranked as partners of ``u``: by global descriptor similarity (when retrieval ran),
    then by distance in the window plan."""
    ranked = [] if sim is None else [int(j) for j in np.argsort(-sim[u], kind="stable")]
    ranked += [int(j) for j in np.argsort(np.abs(position - position[u]), kind="stable")]
    return [j for j in dict.fromkeys(ranked) if j != u]


def _reregister(
    ref: RefineResult,
    images: ImageSet,
    frontend,
    matches: list,
    plan: WindowPlan,
    descriptors: np.ndarray | None,
    config: PipelineConfig,
):
    """``reregistration.reregister`` for the unregistered images: partners ranked by the pairs
    they verified in the windows, then by global descriptor similarity (when retrieval ran), then
    by distance in the window plan; correspondences from the frontend's pair verification when it
    has one (the classical frontend: cached pairs cost nothing), else from the windows' matches."""
    n = len(images)
    position = plan_order(plan, n)
    sim = similarity(descriptors) if descriptors is not None else None
    known: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for m in matches:
        known[(m.i, m.j)] = (m.uv_i, m.uv_j, m.confidence)
        known[(m.j, m.i)] = (m.uv_j, m.uv_i, m.confidence)
    candidates: dict[int, list[int]] = {}
    for u in np.flatnonzero(~np.asarray(ref.poses.registered, bool)):
        u = int(u)
        ranked = [j for (a, j) in known if a == u] + _partner_ranking(u, position, sim)
        candidates[u] = list(dict.fromkeys(j for j in ranked if j != u))
    pair, features = getattr(frontend, "pair", None), getattr(frontend, "features", None)

    def correspondences(u: int, j: int):
        if callable(pair) and callable(features):
            g = pair(images, u, j)
            if g is None:
                return None
            iu, ij = (g.idx_i, g.idx_j) if g.i == u else (g.idx_j, g.idx_i)
            return features(images, u).uv[iu], features(images, j).uv[ij], g.confidence
        return known.get((u, j))

    threshold = _inlier_px(config)
    return reregister(
        ref,
        images.camera_of_image,
        candidates,
        correspondences,
        threshold,
        config.reregistration,
        config.intrinsics_selection,
    )


def _separate_groups_warning(names: list[str], registered: int, groups: list[list[int]]) -> str:
    """The warning for image groups that share no verified pair with the reconstructed one (two
    scenes in one folder): they are never merged into one model, and their images are listed as
    unregistered. registered: the images the model holds; groups: the still unregistered image
    indices of each other group of the view graph (two or more), largest first."""

    def listed(group: list[int]) -> str:
        shown = ", ".join(names[i] for i in group[:4])
        return shown + (f" and {len(group) - 4} more" if len(group) > 4 else "")

    parts = "; ".join(f"{len(g)} images ({listed(g)})" for g in groups)
    return (
        f"the images form {len(groups) + 1} groups that share no verified image pair: the largest "
        f"was reconstructed ({registered} images registered), the others were left out: {parts}. "
        "Reconstruct each group from a folder of its own"
    )


def _check_result(ref: RefineResult, images: ImageSet, config: PipelineConfig) -> None:
    """Raise ReconstructionError unless every registered camera is finite and plausible (a NaN or
    runaway camera is never returned as a success)."""
    reg = np.asarray(ref.poses.registered, bool)
    if reg.sum() < 2:
        raise ReconstructionError(
            f"only {int(reg.sum())} image(s) of {images.root} are supported by enough inlier observations "
            "after refinement; the images need more overlap (or texture) for structure from motion"
        )
    problems = []
    if not (np.all(np.isfinite(ref.poses.R[reg])) and np.all(np.isfinite(ref.poses.t[reg]))):
        problems.append("non-finite camera poses")
    if not np.all(np.isfinite(ref.points)):
        problems.append(f"{int((~np.isfinite(ref.points).all(1)).sum())} non-finite points")
    used = np.unique(images.camera_of_image[reg])
    cams = replace(ref.cameras, params=ref.cameras.params[used], sizes=ref.cameras.sizes[used])
    if images.known_cameras is None:
        problems += camera_problems(cams, config.intrinsics_selection)
    elif not np.all(np.isfinite(cams.params)):
        problems.append("non-finite intrinsics")
    e = ref.reprojection_error[reg[ref.tracks.image_ids]]
    if not np.all(np.isfinite(e)):
        problems.append("non-finite reprojection errors")
    if problems:
        raise ReconstructionError(
            f"the reconstruction of {images.root} is not plausible ({'; '.join(problems)}); try "
            "--pipeline.intrinsics with the camera's focal length, or more overlapping images"
        )


def _with_shared_intrinsics(images: ImageSet, shared: bool) -> ImageSet:
    """``images`` unchanged when cameras are shared, else with one camera per image: each
    image's camera a copy of the one it had (its EXIF focal prior, its given intrinsics)."""
    if shared:
        return images
    cams = images.camera_of_image
    known = None if images.known_cameras is None else per_image_cameras(images.known_cameras, cams)
    priors = None if images.focal_priors is None else np.array(images.focal_priors[cams])
    return replace(images, camera_of_image=np.arange(len(images)), known_cameras=known, focal_priors=priors)


def _again_with_cameras(
    images: ImageSet, why: str, config: PipelineConfig, progress, executor: Executor, first_s: float
) -> PipelineResult:
    """The pipeline again on ``images`` (one more camera: ``_focals_differ`` said why; that pass may
    split another); its stage table starts with the seconds the pass before took."""
    logger.warning(why)
    before = int(images.camera_of_image.max())  # cameras of the pass before
    result = _run_pipeline(images, config, progress, executor)
    timings = {f"pass with {before} camera{'s' if before > 1 else ''}": first_s, **result.timings}
    return replace(result, warnings=[why, *result.warnings], timings=timings)


def run_pipeline(
    images: ImageSet,
    config: PipelineConfig = PipelineConfig(),
    progress=None,
    executor: Executor | None = None,
) -> PipelineResult:
    """Reconstruct an already loaded ``ImageSet`` (no files are written).

    progress: optional ``rich.progress.Progress``; one task per stage is added to it.
    executor: where the per-window / per-frame jobs run (None: the one ``config.executor``
    names, made for this run and closed after it).
    Raises ReconstructionError when too few images can be registered.
    """
    if executor is not None:
        return _run_pipeline(images, config, progress, executor)
    t0 = time.perf_counter()
    executor = make_executor(config.executor, config.ray_address, config.ray_num_cpus)
    t_start = time.perf_counter() - t0
    try:
        result = _run_pipeline(images, config, progress, executor)
    finally:
        executor.close()
    if config.executor == "local":
        return result
    # connecting to / starting Ray and its workers is part of the run's time
    return replace(result, timings={f"start {config.executor}": t_start, **result.timings})


def _run_pipeline(images: ImageSet, config: PipelineConfig, progress, executor: Executor) -> PipelineResult:
    t_start = time.perf_counter()
    stages = _Stages(progress)
    warnings: list[str] = []
    images = _with_shared_intrinsics(images, config.shared_intrinsics)
    n = len(images)
    frontend = make_frontend(config.frontend, executor)
    sequential = config.window_mode == "sequential" or (
        config.window_mode == "auto" and (images.ordered or n > config.max_exhaustive)
    )
    cache = None
    if config.cache_dir is not None:
        cache = WindowCache(Path(config.cache_dir), images, frontend.name, config.frontend)
    descriptors = None
    # an ordered sequence needs descriptors only for loops, which join frames more than the loop
    # gap apart: none exist in a sequence shorter than that (e.g. 17 frames in windows of 20)
    loop_gap = config.window_size if config.loops.min_gap is None else config.loops.min_gap
    loops_possible = config.loops.enabled and n - 1 > loop_gap
    if sequential and (not images.ordered or loops_possible) and n > 1:
        with stages.stage("retrieval"):
            descriptors = None if cache is None else cache.load_descriptors(config.retrieval)
            if descriptors is None:
                descriptors = global_descriptors(_local_descriptors(frontend, images), config.retrieval)
                if cache is not None:
                    cache.store_descriptors(config.retrieval, descriptors)
    with stages.stage("windows"):
        plan = plan_windows(
            n,
            images.ordered,
            config.window_mode,
            config.window_size,
            config.window_stride,
            config.max_exhaustive,
            descriptors=None if images.ordered else descriptors,
        )
    predictions: list[WindowPrediction] = []
    keyframes: tuple[int, ...] = ()
    with stages.stage(f"frontend ({frontend.name})", total=len(plan.windows)) as advance:
        for pred in _predict_windows(frontend, images, plan.windows, cache):
            predictions.append(pred)
            keyframes = tuple(sorted(set(keyframes) | set(pred.keyframes)))
            advance()
    loop_report = None
    if plan.mode == "sequential" and config.loops.enabled and descriptors is not None:
        lc = config.loops
        position = plan_order(plan, n)
        gap = plan.size if lc.min_gap is None else lc.min_gap
        in_order = sorted(keyframes, key=lambda k: position[k])
        sim = calibrated_similarity(similarity(descriptors), list(itertools.pairwise(in_order)))
        loop_windows = plan_loop_windows(
            keyframes,
            sim,
            position,
            lc.similarity_threshold,
            gap,
            lc.max_per_keyframe,
            lc.neighbours,
            first_index=len(plan.windows),
            near_radius=plan.stride if lc.near_radius is None else lc.near_radius,
            near_pairs=lc.near_pairs,
        )
        with stages.stage("loop windows", total=len(loop_windows)) as advance:
            loop_preds = []
            for window in loop_windows:
                # every frame of a loop window counts as a keyframe, so that all its pairs are
                # matched (its near frames are chosen to overlap across the loop)
                window_keys = tuple(sorted(set(keyframes) | set(window.frames)))
                loop_preds.append(_predict(frontend, images, window, window_keys, cache))
                advance()
            loop_preds, loop_report = filter_loop_predictions(
                predictions, loop_preds, position, gap, lc.max_cycle_error_deg
            )
        predictions += loop_preds
    with stages.stage("tracks"):
        tracks = build_tracks(predictions, n)
        matches = [m for p in predictions for m in p.matches]
    if not matches:
        raise ReconstructionError(
            f"no image pair of {images.root} could be matched and verified: the images may not "
            "overlap, or be too textureless; try more overlapping images or a larger --max-image-size"
        )
    # long sequences: the global stages on a bounded subset of the frames, the rest registered
    # against their result (``max_global_images``); ``tracks`` and ``matches`` are the subset's
    all_tracks, all_matches = tracks, matches
    in_global = _global_frames(n, keyframes, loop_report, plan, config.max_global_images)
    if in_global is not None:
        tracks, global_points = all_tracks.subset_with_index(in_global[all_tracks.image_ids])
        matches = [m for m in all_matches if in_global[m.i] and in_global[m.j]]
        logger.info("global stages on %d of %d frames (max_global_images)", int(in_global.sum()), n)
    with stages.stage("view graph"):
        graph = build_view_graph(matches, tracks, n)
        init = initial_rotations(graph)
    with stages.stage("rotation averaging"):
        if loop_report is not None and loop_report.kept and config.loops.pose_graph_pass:
            rot = average_rotations_with_loops(graph, set(loop_report.kept), config.rotation_averaging)
        else:
            rot = average_rotations(graph, init, config.rotation_averaging)
    cameras = _initial_cameras(images, predictions, config.camera_model)
    with stages.stage("global positioning"):
        pos = global_positioning(
            rot.rotations, rot.registered, tracks, cameras, images.camera_of_image, config.positioning
        )
    if pos.poses.registered.sum() < 2:
        raise ReconstructionError(
            f"only {int(pos.poses.registered.sum())} image(s) of {images.root} could be registered; "
            "the images need more overlap (or texture) for structure from motion"
        )
    with stages.stage("bundle adjustment"):
        ref_config = config.refinement
        if images.known_cameras is not None:  # given intrinsics are held fixed
            ba = replace(
                ref_config.ba, refine_focal=False, refine_principal_point=False, refine_distortion=False
            )
            ref_config = replace(ref_config, ba=ba)
        inlier_tracks, kept = tracks.subset_with_index(pos.inlier_observations)
        decision = focal_from_pairs = None
        split_gain = float("nan")  # the focal split's change of inlier observations (_focals_differ)
        if images.known_cameras is not None:
            ref = refine(
                pos.poses, cameras, images.camera_of_image, pos.points[kept], inlier_tracks, ref_config
            )
        else:
            # long captures decide their intrinsics on a sample of the tracks (select_intrinsics)
            sample = decision_sample(tracks, config.intrinsics_selection.max_decision_observations)

            def start(cams: Cameras, sampled: bool = False):
                if np.array_equal(cams.params, cameras.params):
                    if not sampled:
                        return pos.poses, pos.points[kept], inlier_tracks
                    t, k = inlier_tracks.subset_with_index(sample[kept][inlier_tracks.point_ids])
                    return pos.poses, pos.points[kept][k], t
                # the frontend's relative rotations assumed the prior focal: recompute them
                ms = relative_poses_for_focal(matches, cams, images.camera_of_image)
                g = build_view_graph(ms, tracks, n)
                r = average_rotations(g, initial_rotations(g), config.rotation_averaging)
                use = tracks.subset(sample[tracks.point_ids]) if sampled else tracks
                p = global_positioning(
                    r.rotations, r.registered, use, cams, images.camera_of_image, config.positioning
                )
                t, k = use.subset_with_index(p.inlier_observations)
                return p.poses, p.points[k], t

            focal_from_pairs = _focal_from_pairs(images, matches, predictions, cameras)
            ref, decision = select_intrinsics(
                start,
                cameras,
                images.camera_of_image,
                ref_config,
                focal_from_pairs,
                config.intrinsics_selection,
                None if sample is None else partial(start, sampled=True),
                None if images.focal_priors is None else np.isfinite(images.focal_priors),
            )
            warnings += [f"intrinsics: {r}" for r in decision.reasons]
            # what the capture does not determine stays held; the principal point is freed only
            # beside a determined focal
            ba_pp = replace(
                ref_config.ba,
                refine_focal="focal" in decision.freed,
                refine_distortion="distortion" in decision.freed,
            )
            if config.refine_principal_point and "focal" in decision.freed:
                ref = _with_principal_point(
                    ref, images.camera_of_image, ba_pp, config.principal_point_max_offset
                )
            if config.shared_intrinsics:  # do the images of each camera share its focal?
                split_gain, differ = _focals_differ(
                    ref, images, inlier_tracks, pos.points[kept], ref_config, ba_pp, config
                )
                if differ is not None:
                    return _again_with_cameras(*differ, config, progress, executor, time.perf_counter() - t_start)
        if hasattr(frontend, "fine_tracks"):
            if images.known_cameras is not None:
                ref = _with_fine_tracks(ref, frontend, images, ref_config, ref_config.ba, False, config)
            else:
                pp = config.refine_principal_point and "focal" in decision.freed
                ref = _with_fine_tracks(ref, frontend, images, ref_config, ba_pp, pp, config)
        ref, lost = _unregister_unsupported(ref, images, config)
        warnings += [f"{images.names[i]} unregistered after refinement: {why}" for i, why in lost.items()]
    if in_global is not None:
        rest = [u for u in range(n) if not in_global[u]]
        with stages.stage("frame registration", total=len(rest)) as advance:
            point_of = _refined_point_of(ref, tracks, global_points, all_tracks.num_points)
            ref, _, failed = register_from_tracks(
                ref,
                images.camera_of_image,
                rest,
                all_tracks,
                point_of,
                _inlier_px(config),
                config.reregistration,
                config.intrinsics_selection,
                advance,
            )
        warnings += [f"{images.names[i]} not registered from its tracks: {why}" for i, why in failed.items()]
        if failed and ref.points.shape[0] == 0:
            warnings.append(
                f"{len(failed)} frames outside the global stages could not be registered: no 3D point "
                "survived refinement (a camera that only turns?); --pipeline.max-global-images None "
                "puts every frame in the global stages"
            )
    if config.reregistration.enabled and not np.all(ref.poses.registered):
        with stages.stage("re-registration"):
            ref, found, failed = _reregister(ref, images, frontend, all_matches, plan, descriptors, config)
        warnings += [f"{images.names[i]} re-registered by absolute pose: {why}" for i, why in found.items()]
        warnings += [f"{images.names[i]} not registered: {why}" for i, why in failed.items()]
    # groups of the view graph left out that are still unregistered (re-registration may have
    # placed some of their images): another scene, never merged into this model
    left = [[i for i in g if not ref.poses.registered[i]] for g in graph.dropped_components]
    groups = [g for g in left if len(g) >= 2]
    if groups:
        warnings.append(_separate_groups_warning(images.names, int(ref.poses.registered.sum()), groups))
    for w in warnings:
        logger.warning(w)
    _check_result(ref, images, config)
    priors: dict[int, FramePrior] = {}
    for p in predictions:
        priors.update({f: fp for f, fp in p.priors.items() if fp.depth is not None})
    recon = Reconstruction(
        names=list(images.names),
        poses=ref.poses,
        cameras=ref.cameras,
        camera_of_image=images.camera_of_image,
        points=ref.points,
        colors=_point_colors(images, ref.tracks),
        tracks=ref.tracks,
        reprojection_error=ref.reprojection_error,
    )
    if config.depth:
        with stages.stage("dense depth", total=int(recon.poses.registered.sum())) as advance:
            dense = dense_depth(
                recon,
                images.images,
                priors,
                config.depth_align,
                config.mvs,
                keyframe_scale_sources(predictions),
                executor,
                advance,
                images.names,
            )
            recon = replace(recon, dense=dense)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    dropped = [images.names[i] for i in range(n) if not recon.poses.registered[i]]
    # a pair agrees with the model when its correspondences are within the error the
    # refinement's last round accepts
    groups = agreeing_groups(all_matches, recon.poses, recon.cameras, images.camera_of_image, _inlier_px(config))
    diagnostics, model_warnings = _model_checks(
        rot.outlier, pos.inlier_observations, [g.shape[0] for g in groups]
    )
    diagnostics["focal_split_gain"] = split_gain
    return PipelineResult(
        recon,
        images,
        plan,
        stages.timings,
        peak_mb,
        dropped,
        loops=loop_report,
        warnings=warnings + list(model_warnings),
        global_frames=None if in_global is None else int(in_global.sum()),
        diagnostics=diagnostics,
        focal_from_pairs=focal_from_pairs,
        intrinsics_freed=() if decision is None else decision.freed,
    )


def _model_checks(
    rotation_outliers: np.ndarray, observation_inliers: np.ndarray, group_sizes: list[int] | None = None
) -> tuple[dict[str, float], tuple[str, ...]]:
    """Diagnostics and warnings of a finished model: a view graph whose relative rotations
    disagree with the averaged ones (wrong pairs placed some views), tracks that global
    positioning cannot fit (wrong poses), or registered views that no pair agreeing with the final
    model ties to the others (``view_graph.agreeing_groups``; group_sizes: their sizes,
    largest first; a group of at least two views outside the largest) mean the model is likely
    wrong somewhere."""
    rot_out = float(np.mean(rotation_outliers)) if rotation_outliers.size else 0.0
    obs_out = 1.0 - float(np.mean(observation_inliers)) if observation_inliers.size else 0.0
    sizes = list(group_sizes or [])
    outside_frac = sum(sizes[1:]) / sum(sizes) if sizes else 0.0
    # a view alone outside the largest group may only have poor pairs (its pose rests on its
    # tracks); a group of views that agree among themselves and with none of the others is what
    # wrong joining pairs produce
    hung = [k for k in sizes[1:] if k >= 2]
    warnings = []
    if hung:
        warnings.append(
            f"{sum(hung)} of {sum(sizes)} registered views form {len(hung)} group(s) of "
            f"{', '.join(map(str, hung))} views that agree among themselves and with no image pair "
            f"joining them to the largest group ({sizes[0]} views): they are likely placed wrongly "
            "(repeated or symmetric structure?); with sequential windows, --pipeline.window-mode "
            "exhaustive matches and checks more pairs"
        )
    if rot_out > 0.25:
        warnings.append(
            f"{100 * rot_out:.0f} % of the verified image pairs disagree with the averaged camera "
            "rotations: some views may be placed wrongly (repeated or symmetric structure?)"
        )
    if obs_out > 0.5:
        warnings.append(
            f"{100 * obs_out:.0f} % of the track observations do not fit the camera positions: "
            "the poses may be wrong"
        )
    for w in warnings:
        logger.warning(w)
    diagnostics = {
        "rotation_outlier_fraction": rot_out,
        "observation_outlier_fraction": obs_out,
        "unconfirmed_view_fraction": outside_frac,
    }
    return diagnostics, tuple(warnings)


def load_images(image_dir: Path, config: PipelineConfig) -> ImageSet:
    """Load ``image_dir`` at the working resolution the config asks for."""
    ordered = {"auto": None, "yes": True, "no": False}[config.ordered]
    return load_image_set(
        Path(image_dir),
        config.max_image_size,
        ordered,
        config.intrinsics,
        max_resident=config.max_resident_images,
    )


def reconstruct(
    image_dir: Path,
    output_dir: Path | None,
    config: PipelineConfig = PipelineConfig(),
    progress=None,
    executor: Executor | None = None,
) -> PipelineResult:
    """Load ``image_dir``, reconstruct, and (unless ``output_dir`` is None) export to ``output_dir``:
    transforms.json, sparse_pc.ply, sparse/0 (COLMAP binary), images/ and depth maps if any."""
    from glob3r_ns.export import export_reconstruction

    t0 = time.perf_counter()
    images = load_images(image_dir, config)
    t_load = time.perf_counter() - t0
    result = run_pipeline(images, config, progress, executor)
    timings = {"load images": t_load, **result.timings}
    export = None
    if output_dir is not None:
        t0 = time.perf_counter()
        export = export_reconstruction(
            result.reconstruction, result.images, Path(output_dir), depth=result.reconstruction.dense
        )
        timings["export"] = time.perf_counter() - t0
    return replace(result, timings=timings, export=export)

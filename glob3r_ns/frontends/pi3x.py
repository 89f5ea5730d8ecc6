"""The learned frontend: Pi3X priors with Glob3R dense warps, or Pi3X priors with classical tracks.

Per window, one Pi3X pass on all frames (resized as the official loader does: aspect of the
first frame kept, sides multiples of 14, about 255k pixels) gives every frame's pose, depth and
depth confidence; its geometry tokens and encoder features are reused for every keyframe.

Conventions converted here (and only here):
- Pi3X poses are camera-to-world (OpenCV axes) in an arbitrary window frame; priors are
  ``cam_from_world`` in the frame of the window's first camera (its pose is the identity).
- Model-resolution pixel coordinates map to working resolution by a per-axis scale (COLMAP
  convention, centres at +0.5, so the image edge is 0 at both resolutions); K scales the same way.
- Matching-head warps are normalised target coordinates in [-1, 1] at the image edges:
  ``u = (x + 1) / 2 * W``.
- Keypoint ids of dense matches are the pixel index ``floor(v) * W + floor(u)`` at working
  resolution, so the same pixel seen from different windows is the same feature.

Keyframes follow the paper's coverage rule: a frame becomes a keyframe when fewer than 20 % of
its confident pixels (depth confidence > 0.1) project, depth-consistently, into the keyframes
chosen so far (``glob3r_ns.windows.select_keyframes``). From each keyframe 512 confident pixels
are sampled and warped to every other frame of the window; matches with warp confidence below
0.6 are dropped.
"""

from __future__ import annotations

import logging
from collections import deque
from contextlib import nullcontext
from dataclasses import dataclass, field
from functools import partial
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from glob3r_ns.executor import Ready, Shared
from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.models.checkpoint import PI3X_REPO, load_matching_head, load_pi3x
from glob3r_ns.models.matching_head import MatchFeatures, MatchingHead
from glob3r_ns.models.pi3x import Pi3X, Pi3XOutput
from glob3r_ns.models.preprocess import images_to_tensor, target_size
from glob3r_ns.types import FramePrior, ImageSet, PairMatches, Window, WindowPrediction
from glob3r_ns.windows import select_keyframes

__all__ = [
    "Pi3XClassicalFrontend",
    "Pi3XFrontend",
    "Pi3XFrontendConfig",
    "WindowGeometry",
    "coverage",
    "estimate_intrinsics",
    "make_pi3x_frontend",
    "window_geometry",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Pi3XFrontendConfig:
    """Settings of the learned frontend."""

    mode: Literal["dense", "priors-classical"] = "dense"
    """"dense": Pi3X + Glob3R matching head (two checkpoints); "priors-classical": Pi3X priors with
    tracks from the classical frontend (only the public Pi3X checkpoint)."""
    pi3x_checkpoint: str = PI3X_REPO
    """Pi3X weights: a model.safetensors file, a folder holding it, or a Hugging Face repo id."""
    matching_checkpoint: str | None = None
    """Matching-head checkpoint (.pt from scripts/train_matching_head.py); required in "dense" mode."""
    allow_download: bool = False
    """Download the Pi3X checkpoint through huggingface_hub when it is not local (needs network)."""
    device: str = "auto"
    """Torch device ("auto": CUDA when available, else CPU)."""
    precision: Literal["auto", "float32", "bfloat16", "float16"] = "auto"
    """Autocast dtype on CUDA ("auto": bfloat16 where supported, else float16); CPU runs float32."""
    pixel_limit: int = 255_000
    """Pixel budget of the Pi3X input (official loader: 255000)."""
    depth_confidence: float = 0.1
    """Pixels with sigmoid(confidence) above this are reliable (keyframes, track sampling)."""
    keyframe_threshold: float = 0.2
    """A frame becomes a keyframe when less than this fraction of its confident pixels project into keyframes."""
    coverage_stride: int = 4
    """Pixel stride of the grid on which coverage is evaluated (model resolution)."""
    coverage_depth_tolerance: float = 0.1
    """Relative depth difference under which a projected pixel counts as seen by a keyframe."""
    points_per_keyframe: int = 512
    """Track points sampled per keyframe (paper: 512; 256 for long driving sequences)."""
    warp_confidence: float = 0.6
    """Matches with warp confidence below this are dropped."""
    min_matches: int = 8
    """Pairs with fewer kept matches are not returned."""
    pair_chunk: int = 4
    """(keyframe, frame) pairs decoded at once by the matching head (memory vs speed)."""
    seed: int = 0
    """Seed of the track-point sampling (with the window index and keyframe)."""
    classical: ClassicalFrontendConfig = field(default_factory=ClassicalFrontendConfig)
    """Classical matcher settings for the "priors-classical" mode."""


@dataclass(frozen=True)
class WindowGeometry:
    """Pi3X geometry of one window's N frames at model resolution (h, w).

    cam_from_world: (N, 4, 4) float64 in the frame of the window's first camera, metric.
    K: (N, 3, 3) float64 at model resolution; depth, confidence: (N, h, w) float32.
    """

    frames: tuple[int, ...]
    cam_from_world: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    confidence: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) at model resolution."""
        return int(self.depth.shape[2]), int(self.depth.shape[1])


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _autocast(device: torch.device, precision: str):
    if device.type != "cuda" or precision == "float32":
        return nullcontext()
    if precision == "auto":
        dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    else:
        dtype = getattr(torch, precision)
    return torch.autocast(device_type="cuda", dtype=dtype)


def estimate_intrinsics(local_points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(3, 3) K of an (h, w, 3) camera-frame point map: principal point at the image centre and
    fx, fy by least squares on ``u - cx = fx X/Z``, ``v - cy = fy Y/Z`` over ``valid`` pixels
    (all pixels when fewer than 16 are valid). Pixel centres at +0.5."""
    h, w = local_points.shape[:2]
    cx, cy = w / 2.0, h / 2.0
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    z = local_points[..., 2].astype(np.float64)
    ok = valid & (z > 1e-8)
    if ok.sum() < 16:
        ok = z > 1e-8
    x = local_points[..., 0][ok] / z[ok]
    y = local_points[..., 1][ok] / z[ok]
    fx = float(((u[ok] - cx) * x).sum() / max((x * x).sum(), 1e-12))
    fy = float(((v[ok] - cy) * y).sum() / max((y * y).sum(), 1e-12))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def window_geometry(out: Pi3XOutput, frames: tuple[int, ...], depth_confidence: float) -> WindowGeometry:
    """Convert one window's Pi3X output (B = 1) to numpy priors at model resolution."""
    c2w = out.camera_poses[0].double().cpu().numpy()
    cam_from_world = np.linalg.inv(c2w)
    # Re-express in the first camera's frame: x_i = T_i x_w, x_w = T_0^-1 x_0.
    cam_from_world = cam_from_world @ c2w[0][None]
    local = out.local_points[0].float().cpu().numpy()
    conf = torch.sigmoid(out.conf[0].float()).cpu().numpy()
    K = np.stack([estimate_intrinsics(local[n], conf[n] > depth_confidence) for n in range(len(frames))])
    return WindowGeometry(
        frames, cam_from_world, K, local[..., 2].astype(np.float32), conf.astype(np.float32)
    )


def coverage(geo: WindowGeometry, n: int, keys: list[int], stride: int, conf_min: float, tol: float) -> float:
    """Fraction of frame n's confident pixels (grid with ``stride``) that project into any keyframe
    of ``keys`` (local indices) inside the image, in front, and within ``tol`` relative depth."""
    w, h = geo.size
    v, u = np.mgrid[stride // 2 : h : stride, stride // 2 : w : stride]
    d = geo.depth[n][v, u]
    ok = (geo.confidence[n][v, u] > conf_min) & (d > 0)
    if not ok.any():
        return 0.0
    uv = np.stack([u[ok] + 0.5, v[ok] + 0.5, np.ones(ok.sum())], axis=-1)
    X = (uv @ np.linalg.inv(geo.K[n]).T) * d[ok][:, None]  # camera n
    seen = np.zeros(len(X), dtype=bool)
    for k in keys:
        T = geo.cam_from_world[k] @ np.linalg.inv(geo.cam_from_world[n])
        Xk = X @ T[:3, :3].T + T[:3, 3]
        z = Xk[:, 2]
        front = z > 1e-8
        p = Xk @ geo.K[k].T
        pu = np.where(front, p[:, 0] / np.where(front, z, 1.0), -1.0)
        pv = np.where(front, p[:, 1] / np.where(front, z, 1.0), -1.0)
        inside = front & (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
        col = np.clip(pu.astype(np.int64), 0, w - 1)
        row = np.clip(pv.astype(np.int64), 0, h - 1)
        zk = geo.depth[k][row, col]
        consistent = inside & (zk > 0) & (np.abs(zk - z) < tol * np.maximum(zk, 1e-8))
        seen |= consistent
    return float(seen.mean())


def _priors(geo: WindowGeometry, sizes: dict[int, tuple[int, int]]) -> dict[int, FramePrior]:
    """Per-frame priors at working resolution (``sizes``: frame -> (W, H))."""
    w_m, h_m = geo.size
    priors = {}
    for n, f in enumerate(geo.frames):
        W, H = sizes[f]
        S = np.diag([W / w_m, H / h_m, 1.0])
        depth = cv2.resize(geo.depth[n], (W, H), interpolation=cv2.INTER_NEAREST)
        conf = cv2.resize(geo.confidence[n], (W, H), interpolation=cv2.INTER_LINEAR)
        priors[f] = FramePrior(f, geo.cam_from_world[n].copy(), S @ geo.K[n], depth, np.clip(conf, 0.0, 1.0))
    return priors


def _check_window(images: ImageSet, window: Window) -> tuple[int, ...]:
    frames = tuple(window.frames)
    if len(frames) < 2:
        raise ValueError(
            f"window {window.index} has {len(frames)} frame(s); Pi3X needs at least 2 frames per window"
        )
    for f in frames:
        W, H = images.size(f)
        if W < 14 or H < 14:
            raise ValueError(f"image {images.names[f]} is {W}x{H}, smaller than one 14x14 Pi3X patch")
    return frames


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


# ---- the two steps of a window, as pure functions (run in this process or as executor jobs) ----
def _forward(
    backbone: Pi3X,
    head: MatchingHead | None,
    config: Pi3XFrontendConfig,
    device: torch.device,
    arrays: list[np.ndarray],
    frames: tuple[int, ...],
) -> tuple[WindowGeometry, MatchFeatures | None]:
    """Step 1 of a window (independent of the other windows): one Pi3X pass on the window's
    images (working resolution, HxWx3 uint8) -> its geometry, and the matching head's per-frame
    features (None without a head)."""
    H0, W0 = arrays[0].shape[:2]
    x = images_to_tensor(arrays, target_size(W0, H0, config.pixel_limit)).to(device)
    with torch.no_grad(), _autocast(device, config.precision):
        out = backbone(x[None])
        geo = window_geometry(out, frames, config.depth_confidence)
        feats = None if head is None else head.features(out.tokens, out.encoder_layers, x, out.grid)
    return geo, feats


def select_window_keyframes(
    geo: WindowGeometry, config: Pi3XFrontendConfig, previous_keyframes: tuple[int, ...]
) -> tuple[int, ...]:
    """Keyframes of a window by the coverage rule (global indices, sorted); the only step that
    depends on earlier windows (through ``previous_keyframes``), and a cheap one."""
    c = config
    local = {f: n for n, f in enumerate(geo.frames)}
    overlap = geo.frames[len(geo.frames) // 2 :] if len(geo.frames) > 2 else ()
    return select_keyframes(
        geo.frames,
        lambda f, keys: coverage(
            geo,
            local[f],
            [local[k] for k in keys],
            c.coverage_stride,
            c.depth_confidence,
            c.coverage_depth_tolerance,
        ),
        c.keyframe_threshold,
        previous_keyframes,
        overlap,
    )


def _sample(
    config: Pi3XFrontendConfig, window_index: int, key: int, prior: FramePrior
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ids and centres (M, 2) of the track points of keyframe ``key`` (working resolution),
    seeded by (seed, window, keyframe)."""
    conf = prior.depth_confidence
    _H, W = conf.shape
    candidates = np.flatnonzero((conf > config.depth_confidence).ravel())
    rng = np.random.default_rng([config.seed, window_index, key])
    m = min(config.points_per_keyframe, candidates.size)
    ids = np.sort(rng.choice(candidates, size=m, replace=False)) if m else candidates[:0]
    uv = np.stack([ids % W + 0.5, ids // W + 0.5], axis=-1).astype(np.float64)
    return ids.astype(np.int64), uv


def _match(
    head: MatchingHead,
    config: Pi3XFrontendConfig,
    device: torch.device,
    window_index: int,
    keyframes: tuple[int, ...],
    geo: WindowGeometry,
    feats: MatchFeatures,
    sizes: dict[int, tuple[int, int]],
) -> list[PairMatches]:
    """Step 2 of a window: dense warps from each keyframe to every other window frame, turned
    into matches (keyframe -> frame, metric relative poses from the window's geometry)."""
    c = config
    frames = geo.frames
    priors = _priors(geo, sizes)
    local = {f: n for n, f in enumerate(frames)}
    pairs = [(k, f) for k in keyframes for f in frames if f != k]
    samples = {k: _sample(c, window_index, k, priors[k]) for k in keyframes}
    matches: list[PairMatches] = []
    for start in range(0, len(pairs), c.pair_chunk):
        chunk = pairs[start : start + c.pair_chunk]
        ref = torch.tensor([local[k] for k, _ in chunk], device=device)
        tgt = torch.tensor([local[f] for _, f in chunk], device=device)
        with torch.no_grad(), _autocast(device, c.precision):
            pred = head.match(feats, ref, tgt)
        warp, conf = pred.warp.float(), pred.confidence.float()
        for p, (k, f) in enumerate(chunk):
            m = _pair(c, k, f, samples[k], warp[p], conf[p], geo, local, priors, sizes)
            if m is not None:
                matches.append(m)
    return matches


def _pair(config, k, f, sample, warp, conf, geo, local, priors, sizes) -> PairMatches | None:
    kp_i, uv_i = sample
    if kp_i.size == 0:
        return None
    Wi, Hi = sizes[k]
    Wj, Hj = sizes[f]
    q = torch.from_numpy(np.stack([uv_i[:, 0] * 2 / Wi - 1, uv_i[:, 1] * 2 / Hi - 1], -1)).float()
    grid = q.to(warp.device)[None, None]  # (1, 1, M, 2)
    wq = F.grid_sample(warp[None], grid, mode="bilinear", align_corners=False)[0, :, 0].T.cpu().numpy()
    cq = F.grid_sample(conf[None], grid, mode="bilinear", align_corners=False)[0, 0, 0].cpu().numpy()
    uv_j = np.stack([(wq[:, 0] + 1) * 0.5 * Wj, (wq[:, 1] + 1) * 0.5 * Hj], -1).astype(np.float64)
    keep = (cq >= config.warp_confidence) & (uv_j[:, 0] >= 0) & (uv_j[:, 0] < Wj)
    keep &= (uv_j[:, 1] >= 0) & (uv_j[:, 1] < Hj)
    kp_j = np.floor(uv_j[:, 1]).astype(np.int64) * Wj + np.floor(uv_j[:, 0]).astype(np.int64)
    idx = np.flatnonzero(keep)
    # one observation per target pixel: keep the most confident
    idx = idx[np.argsort(-cq[idx], kind="stable")]
    _, first = np.unique(kp_j[idx], return_index=True)
    idx = np.sort(idx[first])
    if idx.size < config.min_matches:
        return None
    T = geo.cam_from_world[local[f]] @ np.linalg.inv(geo.cam_from_world[local[k]])
    R, t = T[:3, :3].copy(), T[:3, 3].copy()
    Ki, Kj = priors[k].K, priors[f].K
    Fm = np.linalg.inv(Kj).T @ _skew(t) @ R @ np.linalg.inv(Ki)
    return PairMatches(
        i=k,
        j=f,
        kp_i=kp_i[idx],
        kp_j=kp_j[idx],
        uv_i=uv_i[idx],
        uv_j=uv_j[idx],
        confidence=cq[idx].astype(np.float64),
        R_ji=R,
        t_ji=t,
        num_inliers=int(idx.size),
        metric=True,
        F=Fm / max(np.abs(Fm).max(), 1e-300),
    )


# ---- the same steps as executor jobs (module-level, so any process can run them) -------------
_WORKER_MODELS: dict[str, tuple[Pi3X, MatchingHead | None, torch.device]] = {}


def _worker_models(config: Pi3XFrontendConfig, models) -> tuple[Pi3X, MatchingHead | None, torch.device]:
    """The shared (backbone, head) on this process's device, unpacked once per process (one model
    kept: a new one replaces the old). ``config.device`` 'auto' is CUDA where the job got a GPU."""
    key = models.key
    if key not in _WORKER_MODELS:
        _WORKER_MODELS.clear()
        backbone, head = models.get()
        device = _device(config.device)
        _WORKER_MODELS[key] = (
            backbone.to(device).eval(),
            None if head is None else head.to(device).eval(),
            device,
        )
    return _WORKER_MODELS[key]


def _to(feats: MatchFeatures | None, device) -> MatchFeatures | None:
    if feats is None:
        return None
    return MatchFeatures(
        feats.z.to(device),
        tuple(e.to(device) for e in feats.encoder),
        tuple(t.to(device) for t in feats.fine),
        feats.grid,
        feats.image_size,
    )


def _forward_job(config: Pi3XFrontendConfig, models, item) -> tuple[WindowGeometry, MatchFeatures | None]:
    """Step 1 as a job: item = (frames, image handles); the features come back on the CPU (they
    stay in the executor's store for step 2 and never travel through the driver)."""
    frames, handles = item
    backbone, head, device = _worker_models(config, models)
    geo, feats = _forward(backbone, head, config, device, [h.get() for h in handles], frames)
    return geo, _to(feats, "cpu")


def _match_job(config: Pi3XFrontendConfig, models, item) -> list[PairMatches]:
    """Step 2 as a job: item = (window index, keyframes, sizes, geometry handle, features handle)."""
    window_index, keyframes, sizes, geo, feats = item
    _, head, device = _worker_models(config, models)
    return _match(head, config, device, window_index, keyframes, geo.get(), _to(feats.get(), device), sizes)


class Pi3XFrontend:
    """Pi3X + Glob3R matching head: dense warps from each keyframe to every window frame.

    A window is two steps: ``_forward`` (the Pi3X pass and the head's features: nearly all the
    work, independent of the other windows) and ``_match`` (warps from the window's keyframes),
    with the cheap keyframe choice between them, the only link to earlier windows. Without an
    executor (or with the local one) both run here, one window after another (the reference
    path). With a distributed one (``--executor ray``), ``predict_windows`` keeps the forward
    steps of the next windows running as jobs (one GPU each where the cluster has GPUs) while
    it chooses keyframes in window order and sends each window's matching step as a job that
    reads the features from the executor's store; the models go into the store once.
    """

    name = "pi3x"

    def __init__(
        self,
        backbone: Pi3X,
        head: MatchingHead,
        config: Pi3XFrontendConfig = Pi3XFrontendConfig(),
        executor=None,
    ) -> None:
        if head.config.token_dim != 2 * backbone.config.decoder_dim:
            raise ValueError(
                f"matching head expects {head.config.token_dim}-d tokens, Pi3X gives {2 * backbone.config.decoder_dim}"
            )
        self.config = config
        self.executor = None if executor is None or getattr(executor, "kind", "") == "local" else executor
        if self.executor is None:
            self.device = _device(config.device)
            self.backbone = backbone.to(self.device).eval()
            self.head = head.to(self.device).eval()
        else:  # the jobs hold the models, on their own devices
            self._models = self.executor.share((backbone.cpu().eval(), head.cpu().eval()))
            self._images: dict[int, object] = {}

    def predict(
        self, images: ImageSet, window: Window, previous_keyframes: tuple[int, ...] = ()
    ) -> WindowPrediction:
        """Keyframes, dense-warp matches (keyframe -> frame, metric relative poses) and priors."""
        return next(iter(self.predict_windows(images, [window], previous_keyframes)))

    def predict_windows(
        self, images: ImageSet, windows, previous_keyframes: tuple[int, ...] = (), cache=None
    ):
        """Predictions of ``windows`` in order (a generator), each window's keyframes chosen
        given those of the windows before it, as ``predict`` one after another would.

        cache: a ``WindowCache`` (or None): a window found there is read, not computed; a computed
        one is stored there."""
        frames_of = {w.index: _check_window(images, w) for w in windows}
        keyframes = tuple(previous_keyframes)
        todo = list(windows)
        missed = None  # the window whose lookup below missed (not looked up twice)
        # a resumed run: the cached windows first, before any job is started
        while todo and cache is not None:
            got = cache.load(todo[0], keyframes)
            if got is None:
                missed = todo[0].index
                break
            pred = got[0]
            keyframes = tuple(sorted(set(keyframes) | set(pred.keyframes)))
            todo.pop(0)
            yield pred
        steps = (
            _LocalSteps(self, images, frames_of)
            if self.executor is None
            else _JobSteps(self, images, frames_of, todo)
        )
        # matching steps in flight, read in window order (none held back on the local path)
        pending: deque[tuple[Window, tuple[int, ...], WindowGeometry | None, object]] = deque()
        for window in todo:
            got = None if cache is None or window.index == missed else cache.load(window, keyframes)
            if got is not None:
                steps.skip(window)
                pending.append((window, keyframes, None, got[0]))
                keyframes = tuple(sorted(set(keyframes) | set(got[0].keyframes)))
            else:
                geo = steps.geometry(window)
                keys = select_window_keyframes(geo, self.config, keyframes)
                pending.append((window, keyframes, geo, (keys, steps.matches(window, keys))))
                keyframes = tuple(sorted(set(keyframes) | set(keys)))
            while len(pending) > steps.depth:
                yield self._finish(images, cache, *pending.popleft())
        while pending:
            yield self._finish(images, cache, *pending.popleft())

    def _finish(self, images: ImageSet, cache, window, previous, geo, result) -> WindowPrediction:
        if geo is None:  # read from the cache
            return result
        keys, job = result
        matches = job.get()
        pred = WindowPrediction(
            window=window, keyframes=keys, matches=matches, priors=_priors(geo, _sizes(images, geo.frames))
        )
        logger.debug("window %d: %d keyframes, %d pairs kept", window.index, len(keys), len(matches))
        if cache is not None:
            cache.store(window, previous, pred, None)
        return pred


def _pass_name(images: ImageSet, window_index: int, frames: tuple[int, ...]) -> str:
    names = ", ".join(images.names[f] for f in frames[:3]) + (", ..." if len(frames) > 3 else "")
    return f"Pi3X pass of window {window_index} ({names})"


def _sizes(images: ImageSet, frames) -> dict[int, tuple[int, int]]:
    return {f: tuple(int(v) for v in images.size(f)) for f in frames}


class _LocalSteps:
    """Both steps of each window in this process, when asked (the reference path)."""

    depth = 0  # windows whose matching is held back before the next one starts

    def __init__(self, fe: Pi3XFrontend, images: ImageSet, frames_of) -> None:
        self.fe, self.images, self.frames_of = fe, images, frames_of
        self._current: tuple[int, WindowGeometry, MatchFeatures] | None = None

    def skip(self, window: Window) -> None:
        pass

    def geometry(self, window: Window) -> WindowGeometry:
        fe, frames = self.fe, self.frames_of[window.index]
        try:
            geo, feats = _forward(
                fe.backbone, fe.head, fe.config, fe.device, [self.images.images[f] for f in frames], frames
            )
        except Exception as exc:
            exc.add_note(f"while running the {_pass_name(self.images, window.index, frames)}")
            raise
        self._current = (window.index, geo, feats)
        return geo

    def matches(self, window: Window, keyframes: tuple[int, ...]) -> Ready:
        index, geo, feats = self._current
        assert index == window.index
        self._current = None
        fe = self.fe
        return Ready(
            _match(
                fe.head, fe.config, fe.device, index, keyframes, geo, feats, _sizes(self.images, geo.frames)
            )
        )


class _JobSteps:
    """The steps as executor jobs: the forward steps of up to ``lookahead`` windows in flight
    (two per worker), each matching step sent as soon as its keyframes are chosen, the results
    read in window order."""

    def __init__(self, fe: Pi3XFrontend, images: ImageSet, frames_of, todo: list[Window]) -> None:
        self.fe, self.images, self.frames_of = fe, images, frames_of
        ex = fe.executor
        self.lookahead = max(2 * int(getattr(ex, "num_gpus", 0) or getattr(ex, "num_workers", 1)), 2)
        self.depth = self.lookahead  # matching steps in flight before the oldest is read
        self._queue = list(todo)
        self._forward: dict[int, list] = {}  # window index -> [geometry handle, features handle]
        self._fill()

    def _image(self, f: int):
        images = self.fe._images
        if f not in images:  # each image into the executor's store once
            images[f] = self.fe.executor.share(self.images.images[f])
        return images[f]

    def _fill(self) -> None:
        fe = self.fe
        while self._queue and len(self._forward) < self.lookahead:
            window = self._queue.pop(0)
            frames = self.frames_of[window.index]
            name = _pass_name(self.images, window.index, frames)
            self._forward[window.index] = fe.executor.submit(
                partial(_forward_job, fe.config, fe._models),
                (frames, [self._image(f) for f in frames]),
                describe=lambda _item, n=name: n,
                gpu=True,
                returns=2,
            )
        # images no queued window needs leave the store (a submitted job keeps its own alive)
        needed = {f for w in self._queue for f in self.frames_of[w.index]}
        for f in [f for f in fe._images if f not in needed]:
            del fe._images[f]

    def skip(self, window: Window) -> None:
        self._forward.pop(window.index, None)
        self._fill()

    def geometry(self, window: Window) -> WindowGeometry:
        return self._forward[window.index][0].get()

    def matches(self, window: Window, keyframes: tuple[int, ...]) -> Shared:
        fe = self.fe
        geo_h, feats_h = self._forward.pop(window.index)
        frames = self.frames_of[window.index]
        (job,) = fe.executor.submit(
            partial(_match_job, fe.config, fe._models),
            (window.index, keyframes, _sizes(self.images, frames), geo_h, feats_h),
            describe=lambda _item, w=window.index: f"matching of window {w} (keyframes {list(keyframes)})",
            gpu=True,
        )
        self._fill()  # the next forward steps start while this window is matched
        return job


class Pi3XClassicalFrontend:
    """Pi3X priors (pose in window, K, depth, confidence) with the classical frontend's tracks."""

    name = "pi3x-classical"

    def __init__(
        self, backbone: Pi3X, classical: ClassicalFrontend, config: Pi3XFrontendConfig = Pi3XFrontendConfig()
    ) -> None:
        self.config = config
        self.device = _device(config.device)
        self.backbone = backbone.to(self.device).eval()
        self.classical = classical

    def predict(
        self, images: ImageSet, window: Window, previous_keyframes: tuple[int, ...] = ()
    ) -> WindowPrediction:
        """Keyframes and matches of the classical frontend; priors from Pi3X."""
        frames = _check_window(images, window)
        W0, H0 = images.size(frames[0])
        x = images_to_tensor([images.images[f] for f in frames], target_size(W0, H0, self.config.pixel_limit))
        with torch.no_grad(), _autocast(self.device, self.config.precision):
            out = self.backbone(x.to(self.device)[None])
        geo = window_geometry(out, frames, self.config.depth_confidence)
        tracks = self.classical.predict(images, window, previous_keyframes)
        return WindowPrediction(
            window=window,
            keyframes=tracks.keyframes,
            matches=tracks.matches,
            priors=_priors(geo, _sizes(images, frames)),
        )


def make_pi3x_frontend(config: Pi3XFrontendConfig, executor=None) -> Pi3XFrontend | Pi3XClassicalFrontend:
    """Load the checkpoints ``config`` names and build the frontend of its mode (``executor``:
    where the classical tracks of mode 'priors-classical' run their jobs)."""
    device = _device(config.device)
    if config.mode == "dense" and config.matching_checkpoint is None:
        raise ValueError(
            "the dense Pi3X frontend needs --matching-checkpoint (a trained Glob3R matching head); "
            "without one use mode 'priors-classical'"
        )
    backbone = load_pi3x(config.pi3x_checkpoint, device, config.allow_download)
    if config.mode == "dense":
        head = load_matching_head(config.matching_checkpoint, device)
        return Pi3XFrontend(backbone, head, config, executor)
    return Pi3XClassicalFrontend(backbone, ClassicalFrontend(config.classical, executor), config)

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
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.models.checkpoint import PI3X_REPO, load_matching_head, load_pi3x
from glob3r_ns.models.matching_head import MatchingHead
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


def _priors(geo: WindowGeometry, images: ImageSet) -> dict[int, FramePrior]:
    w_m, h_m = geo.size
    priors = {}
    for n, f in enumerate(geo.frames):
        W, H = images.size(f)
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


class Pi3XFrontend:
    """Pi3X + Glob3R matching head: dense warps from each keyframe to every window frame."""

    name = "pi3x"

    def __init__(
        self, backbone: Pi3X, head: MatchingHead, config: Pi3XFrontendConfig = Pi3XFrontendConfig()
    ) -> None:
        if head.config.token_dim != 2 * backbone.config.decoder_dim:
            raise ValueError(
                f"matching head expects {head.config.token_dim}-d tokens, Pi3X gives {2 * backbone.config.decoder_dim}"
            )
        self.config = config
        self.device = _device(config.device)
        self.backbone = backbone.to(self.device).eval()
        self.head = head.to(self.device).eval()

    def _run(self, images: ImageSet, frames: tuple[int, ...]) -> tuple[torch.Tensor, Pi3XOutput]:
        W0, H0 = images.size(frames[0])
        size = target_size(W0, H0, self.config.pixel_limit)
        x = images_to_tensor([images.images[f] for f in frames], size).to(self.device)
        with torch.no_grad(), _autocast(self.device, self.config.precision):
            return x, self.backbone(x[None])

    def keyframes(self, geo: WindowGeometry, previous_keyframes: tuple[int, ...]) -> tuple[int, ...]:
        """Keyframes of the window by the coverage rule (global indices, sorted)."""
        c = self.config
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

    def _sample(self, window: Window, key: int, prior: FramePrior) -> tuple[np.ndarray, np.ndarray]:
        """Pixel ids and centres (M, 2) of the track points of keyframe ``key`` (working resolution)."""
        conf = prior.depth_confidence
        _H, W = conf.shape
        candidates = np.flatnonzero((conf > self.config.depth_confidence).ravel())
        rng = np.random.default_rng([self.config.seed, window.index, key])
        m = min(self.config.points_per_keyframe, candidates.size)
        ids = np.sort(rng.choice(candidates, size=m, replace=False)) if m else candidates[:0]
        uv = np.stack([ids % W + 0.5, ids // W + 0.5], axis=-1).astype(np.float64)
        return ids.astype(np.int64), uv

    def predict(
        self, images: ImageSet, window: Window, previous_keyframes: tuple[int, ...] = ()
    ) -> WindowPrediction:
        """Keyframes, dense-warp matches (keyframe -> frame, metric relative poses) and priors."""
        c = self.config
        frames = _check_window(images, window)
        x, out = self._run(images, frames)
        geo = window_geometry(out, frames, c.depth_confidence)
        priors = _priors(geo, images)
        keyframes = self.keyframes(geo, previous_keyframes)
        local = {f: n for n, f in enumerate(frames)}
        with torch.no_grad(), _autocast(self.device, c.precision):
            feats = self.head.features(out.tokens, out.encoder_layers, x, out.grid)
        pairs = [(k, f) for k in keyframes for f in frames if f != k]
        samples = {k: self._sample(window, k, priors[k]) for k in keyframes}
        matches: list[PairMatches] = []
        for start in range(0, len(pairs), c.pair_chunk):
            chunk = pairs[start : start + c.pair_chunk]
            ref = torch.tensor([local[k] for k, _ in chunk], device=self.device)
            tgt = torch.tensor([local[f] for _, f in chunk], device=self.device)
            with torch.no_grad(), _autocast(self.device, c.precision):
                pred = self.head.match(feats, ref, tgt)
            warp, conf = pred.warp.float(), pred.confidence.float()
            for p, (k, f) in enumerate(chunk):
                m = self._pair(images, k, f, samples[k], warp[p], conf[p], geo, local, priors)
                if m is not None:
                    matches.append(m)
        logger.debug(
            "window %d: %d keyframes, %d/%d pairs kept",
            window.index,
            len(keyframes),
            len(matches),
            len(pairs),
        )
        return WindowPrediction(window=window, keyframes=keyframes, matches=matches, priors=priors)

    def _pair(self, images, k, f, sample, warp, conf, geo, local, priors) -> PairMatches | None:
        kp_i, uv_i = sample
        if kp_i.size == 0:
            return None
        Wi, Hi = images.size(k)
        Wj, Hj = images.size(f)
        q = torch.from_numpy(np.stack([uv_i[:, 0] * 2 / Wi - 1, uv_i[:, 1] * 2 / Hi - 1], -1)).float()
        grid = q.to(warp.device)[None, None]  # (1, 1, M, 2)
        wq = F.grid_sample(warp[None], grid, mode="bilinear", align_corners=False)[0, :, 0].T.cpu().numpy()
        cq = F.grid_sample(conf[None], grid, mode="bilinear", align_corners=False)[0, 0, 0].cpu().numpy()
        uv_j = np.stack([(wq[:, 0] + 1) * 0.5 * Wj, (wq[:, 1] + 1) * 0.5 * Hj], -1).astype(np.float64)
        keep = (cq >= self.config.warp_confidence) & (uv_j[:, 0] >= 0) & (uv_j[:, 0] < Wj)
        keep &= (uv_j[:, 1] >= 0) & (uv_j[:, 1] < Hj)
        kp_j = np.floor(uv_j[:, 1]).astype(np.int64) * Wj + np.floor(uv_j[:, 0]).astype(np.int64)
        idx = np.flatnonzero(keep)
        # one observation per target pixel: keep the most confident
        idx = idx[np.argsort(-cq[idx], kind="stable")]
        _, first = np.unique(kp_j[idx], return_index=True)
        idx = np.sort(idx[first])
        if idx.size < self.config.min_matches:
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
            window=window, keyframes=tracks.keyframes, matches=tracks.matches, priors=_priors(geo, images)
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
        return Pi3XFrontend(backbone, head, config)
    return Pi3XClassicalFrontend(backbone, ClassicalFrontend(config.classical, executor), config)

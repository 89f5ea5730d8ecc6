"""Training windows from any multi-view set with depth and poses.

A ``FrameSource`` knows how to load frame i of a sequence (RGB, depth, K, cam_from_world);
``WindowDataset`` samples windows of 2..max_frames frames from such sequences and resizes them
to a Pi3X input size (sides multiples of 14, aspect kept, pixel budget). ``folder_source``
reads a simple on-disk layout so any dataset can be converted to it:

    SEQ/images/*.png|jpg     RGB frames (sorted)
    SEQ/depths/*.npy         (H, W) float z-depth in metres, 0 = invalid (same stems as images)
    SEQ/cameras.npz          K (n, 3, 3) pixels (+0.5 convention), cam_from_world (n, 4, 4) OpenCV
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from glob3r_ns.models.preprocess import target_size

__all__ = [
    "ArraySource",
    "FrameData",
    "FrameSource",
    "WindowDataset",
    "WindowSample",
    "augment_colors",
    "folder_source",
]


@dataclass(frozen=True)
class FrameData:
    """One frame: rgb (H, W, 3) uint8; depth (H, W) float32 (0 invalid); K (3, 3); cam_from_world (4, 4)."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray


class FrameSource(Protocol):
    """A sequence of frames with depth and poses."""

    def __len__(self) -> int: ...

    def load(self, i: int) -> FrameData: ...


@dataclass(frozen=True)
class WindowSample:
    """A training window of N frames at (H, W): images (N, 3, H, W) in [0, 1]; depth (N, H, W);
    K (N, 3, 3) at (H, W); cam_from_world (N, 4, 4). Frame 0 is the reference."""

    images: Tensor
    depth: Tensor
    K: Tensor
    cam_from_world: Tensor


@dataclass(frozen=True)
class ArraySource:
    """Frames held in memory (lists of FrameData)."""

    frames: list[FrameData]

    def __len__(self) -> int:
        return len(self.frames)

    def load(self, i: int) -> FrameData:
        return self.frames[i]


@dataclass(frozen=True)
class _FolderSource:
    images: list[Path]
    depths: list[Path]
    K: np.ndarray
    cam_from_world: np.ndarray

    def __len__(self) -> int:
        return len(self.images)

    def load(self, i: int) -> FrameData:
        rgb = np.asarray(Image.open(self.images[i]).convert("RGB"))
        depth = np.load(self.depths[i]).astype(np.float32)
        return FrameData(rgb, depth, self.K[i], self.cam_from_world[i])


def folder_source(path: str | Path) -> FrameSource:
    """A ``FrameSource`` over the folder layout described in the module docstring."""
    root = Path(path)
    images = sorted(p for p in (root / "images").glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not images:
        raise FileNotFoundError(f"{root}/images has no .png/.jpg frames")
    depths = [root / "depths" / f"{p.stem}.npy" for p in images]
    missing = [str(d) for d in depths if not d.is_file()]
    if missing:
        raise FileNotFoundError(f"missing depth maps, e.g. {missing[0]} (one .npy per image)")
    cams = np.load(root / "cameras.npz")
    K, T = cams["K"], cams["cam_from_world"]
    if K.shape != (len(images), 3, 3) or T.shape != (len(images), 4, 4):
        raise ValueError(
            f"{root}/cameras.npz must hold K (n, 3, 3) and cam_from_world (n, 4, 4) for n={len(images)}"
        )
    return _FolderSource(images, depths, K, T)


def _resize_frame(f: FrameData, size: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    w, h = size
    H, W = f.depth.shape
    rgb = np.asarray(Image.fromarray(f.rgb).resize((w, h), Image.Resampling.LANCZOS))
    depth = np.asarray(Image.fromarray(f.depth.astype(np.float32)).resize((w, h), Image.Resampling.NEAREST))
    S = np.diag([w / W, h / H, 1.0])  # pixel coordinates scale linearly (edge at 0)
    K = S @ f.K
    return (
        torch.from_numpy(rgb.copy()).permute(2, 0, 1).float() / 255.0,
        torch.from_numpy(depth.copy()),
        torch.from_numpy(K).float(),
    )


class WindowDataset:
    """Windows of random length in [min_frames, max_frames] from a list of sequences.

    Item ``i`` is deterministic (seeded by ``seed`` and ``i``): a sequence, a length, a start and
    a stride are drawn, consecutive frames taken at that stride, all resized to the Pi3X size of
    the first frame within ``pixel_limit``.
    """

    def __init__(
        self,
        sources: list[FrameSource],
        length: int,
        min_frames: int = 2,
        max_frames: int = 24,
        max_stride: int = 3,
        pixel_limit: int = 255_000,
        seed: int = 0,
        augment: bool = False,
    ) -> None:
        if min_frames < 2:
            raise ValueError("a training window needs at least 2 frames (a reference and a target)")
        if not sources or any(len(s) < min_frames for s in sources):
            raise ValueError(f"every sequence needs at least {min_frames} frames")
        self.sources, self.length = sources, length
        self.min_frames, self.max_frames, self.max_stride = min_frames, max_frames, max_stride
        self.pixel_limit, self.seed, self.augment = pixel_limit, seed, augment

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> WindowSample:
        rng = np.random.default_rng([self.seed, i])
        src = self.sources[int(rng.integers(len(self.sources)))]
        n = int(rng.integers(self.min_frames, min(self.max_frames, len(src)) + 1))
        stride = int(rng.integers(1, max(1, min(self.max_stride, (len(src) - 1) // max(n - 1, 1))) + 1))
        start = int(rng.integers(0, len(src) - (n - 1) * stride))
        frames = [src.load(start + k * stride) for k in range(n)]
        H, W = frames[0].depth.shape
        size = target_size(W, H, self.pixel_limit)
        parts = [_resize_frame(f, size) for f in frames]
        T = torch.from_numpy(np.stack([f.cam_from_world for f in frames])).float()
        images = torch.stack([p[0] for p in parts])
        if self.augment:
            images = augment_colors(images, rng)
        return WindowSample(images, torch.stack([p[1] for p in parts]), torch.stack([p[2] for p in parts]), T)


def augment_colors(images: Tensor, rng: np.random.Generator) -> Tensor:
    """Photometric augmentation of (N, 3, H, W) images in [0, 1], one draw per frame: brightness,
    contrast and saturation jitter (+-20 %), random grayscale (p = 0.1), Gaussian blur (p = 0.2).
    Geometry (and so the ground truth) is unchanged."""
    out = []
    for img in images:
        b, c, s = rng.uniform(0.8, 1.2, size=3)
        img = img * b
        mean = img.mean()
        img = (img - mean) * c + mean
        gray = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2])[None]
        img = gray + (img - gray) * s
        if rng.random() < 0.1:
            img = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]).expand(3, -1, -1)
        if rng.random() < 0.2:
            sigma = float(rng.uniform(0.1, 1.5))
            k = torch.exp(-0.5 * (torch.arange(-3, 4, dtype=img.dtype) / sigma) ** 2)
            k = (k / k.sum()).view(1, 1, 1, 7)
            x = F.pad(img[:, None], (3, 3, 0, 0), mode="replicate")
            x = F.pad(F.conv2d(x, k), (0, 0, 3, 3), mode="replicate")
            img = F.conv2d(x, k.transpose(2, 3))[:, 0]
        out.append(img.clamp(0.0, 1.0))
    return torch.stack(out)

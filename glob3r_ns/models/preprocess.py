"""Input preprocessing as the official Pi3X loader does it.

All frames of a window are resized (Lanczos, aspect of the first frame kept) to one size whose
sides are multiples of 14 and whose area stays within a pixel budget (255 000 by default).
Pixel coordinates scale linearly between the working and the model resolution (COLMAP
convention, pixel centres at +0.5, so the image edge is at 0 in both).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from PIL import Image

__all__ = ["PIXEL_LIMIT", "images_to_tensor", "target_size"]

PIXEL_LIMIT = 255_000


def target_size(width: int, height: int, pixel_limit: int = PIXEL_LIMIT, patch: int = 14) -> tuple[int, int]:
    """(width, height) multiples of ``patch`` closest to the aspect of ``width x height`` within the budget.

    Starts from the sides scaled to exactly ``pixel_limit`` pixels rounded to patch multiples and
    shrinks the side that most exceeds the aspect until the area fits.
    """
    if width < patch or height < patch:
        raise ValueError(
            f"image {width}x{height} is smaller than one {patch}x{patch} patch; use larger images"
        )
    scale = math.sqrt(pixel_limit / (width * height))
    w_t, h_t = width * scale, height * scale
    k, m = round(w_t / patch), round(h_t / patch)
    while (k * patch) * (m * patch) > pixel_limit:
        if k / m > w_t / h_t:
            k -= 1
        else:
            m -= 1
    return max(1, k) * patch, max(1, m) * patch


def images_to_tensor(images: list[np.ndarray], size: tuple[int, int]) -> torch.Tensor:
    """List of (H_i, W_i, 3) uint8 RGB -> (N, 3, h, w) float32 in [0, 1] at ``size = (w, h)`` (Lanczos)."""
    out = []
    for img in images:
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"expected (H, W, 3) uint8 RGB images, got {img.shape} {img.dtype}")
        if img.shape[0] < 14 or img.shape[1] < 14:
            raise ValueError(f"image {img.shape[1]}x{img.shape[0]} is smaller than one 14x14 patch")
        resized = np.asarray(Image.fromarray(img).resize(size, Image.Resampling.LANCZOS))
        out.append(torch.from_numpy(resized.copy()).permute(2, 0, 1).float() / 255.0)
    return torch.stack(out)

"""Coarse-to-fine warp refinement at strides 4, 2 and 1 (RoMa-v2 style, our implementation).

Coordinates: warps are normalised target-image coordinates (x right, y down), -1 and +1 at the
image edges (``grid_sample`` with ``align_corners=False``), defined on the reference image's
level grid. A pixel-centre coordinate ``u`` (COLMAP, +0.5) of an image of width W is
``2 u / W - 1``.

At each stride the refiner sees [reference fine features, target fine features sampled at the
current warp, a linear embedding of the displacement (warp - reference position, in level
pixels), a local correlation in a k x k window around the warp (k = 7, 3, 0)] and predicts a
residual (in level pixels) for the warp and a residual for the confidence logit.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["FineEncoder", "LayerNorm2d", "Refiner", "level_grid"]


def level_grid(h: int, w: int, device: torch.device, dtype: torch.dtype = torch.float32) -> Tensor:
    """(2, h, w) normalised coordinates of the pixel centres of an h x w grid."""
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) * (2.0 / h) - 1.0
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) * (2.0 / w) - 1.0
    return torch.stack([xs[None, :].expand(h, w), ys[:, None].expand(h, w)], dim=0)


class LayerNorm2d(nn.Module):
    """LayerNorm over the channels of (B, C, H, W) at each pixel."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(c, eps=1e-6)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class FineEncoder(nn.Module):
    """Normalised image (B, 3, H, W) -> fine features at strides 1, 2, 4 (channels e.g. 12, 48, 192)."""

    def __init__(self, channels: tuple[int, int, int] = (192, 48, 12)) -> None:
        super().__init__()
        c4, c2, c1 = channels

        def stage(cin: int, cout: int, stride: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(cin, cout, 3, stride=stride, padding=1),
                LayerNorm2d(cout),
                nn.GELU(),
                nn.Conv2d(cout, cout, 3, padding=1),
            )

        self.stride1 = stage(3, c1, 1)
        self.stride2 = stage(c1, c2, 2)
        self.stride4 = stage(c2, c4, 2)

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Returns (phi_4, phi_2, phi_1)."""
        f1 = self.stride1(images)
        f2 = self.stride2(F.gelu(f1))
        f4 = self.stride4(F.gelu(f2))
        return f4, f2, f1


class _ConvBlock(nn.Module):
    """Depthwise 5x5 conv -> channel LayerNorm -> GELU -> pointwise conv, residual."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.dw = nn.Conv2d(c, c, 5, padding=2, groups=c)
        self.norm = LayerNorm2d(c)
        self.pw = nn.Conv2d(c, c, 1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.pw(F.gelu(self.norm(self.dw(x))))


class Refiner(nn.Module):
    """One refinement stage: (warp, confidence logit) at one stride -> refined (warp, logit)."""

    def __init__(self, fine_channels: int, hidden: int, blocks: int, corr_window: int) -> None:
        super().__init__()
        if corr_window < 0 or (corr_window and corr_window % 2 == 0):
            raise ValueError(f"correlation window must be 0 or odd, got {corr_window}")
        self.corr_window = corr_window
        self.proj = nn.Conv2d(fine_channels, fine_channels, 1)
        disp_dim = max(fine_channels // 2, 8)
        self.disp = nn.Conv2d(2, disp_dim, 1)
        cin = 2 * fine_channels + disp_dim + corr_window**2
        self.inp = nn.Conv2d(cin, hidden, 1)
        self.blocks = nn.Sequential(*[_ConvBlock(hidden) for _ in range(blocks)])
        self.out = nn.Conv2d(hidden, 3, 1)
        nn.init.zeros_(self.out.weight)  # start as the identity update
        nn.init.zeros_(self.out.bias)

    def local_correlation(self, fa: Tensor, fb: Tensor, warp: Tensor) -> Tensor:
        """(P, k*k, h, w) scaled dot products of fa with fb sampled at warp + integer pixel offsets."""
        _P, C, _h, _w = fa.shape
        hb, wb = fb.shape[-2:]
        r = self.corr_window // 2
        step = warp.new_tensor([2.0 / wb, 2.0 / hb]).view(1, 2, 1, 1)
        out = []
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                offset = warp.new_tensor([dx, dy]).view(1, 2, 1, 1) * step
                grid = (warp + offset).permute(0, 2, 3, 1)
                sampled = F.grid_sample(fb, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                out.append((fa * sampled).sum(dim=1, keepdim=True) / math.sqrt(C))
        return torch.cat(out, dim=1)

    def forward(self, fa: Tensor, fb: Tensor, warp: Tensor, logit: Tensor) -> tuple[Tensor, Tensor]:
        """fa: (P, C, h, w) reference features; fb: (P, C, hb, wb) target features;
        warp: (P, 2, h, w) normalised target coordinates; logit: (P, 1, h, w)."""
        h, w = fa.shape[-2:]
        hb, wb = fb.shape[-2:]
        fa, fb = self.proj(fa), self.proj(fb)
        grid = warp.permute(0, 2, 3, 1)
        fb_w = F.grid_sample(fb, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        ref = level_grid(h, w, warp.device, warp.dtype)[None]
        pix = warp.new_tensor([wb / 2.0, hb / 2.0]).view(1, 2, 1, 1)
        disp = (warp - ref) * pix  # displacement in target level pixels
        parts = [fa, fb_w, self.disp(disp)]
        if self.corr_window:
            parts.append(self.local_correlation(fa, fb, warp))
        delta = self.out(self.blocks(self.inp(torch.cat(parts, dim=1))))
        return warp + delta[:, :2] / pix, logit + delta[:, 2:3]

"""Dense Prediction Transformer head at stride 4 (scratch 256, reassemble widths [256, 512, 1024, 1024]).

Four token maps on the patch grid (stride 14) are projected (1x1 conv), resampled to strides
4, 8, 16 and 32 of the image (transposed conv x4, x2, identity, strided conv, then resized to
the exact level size), mapped to the scratch width (3x3 conv) and fused coarse-to-fine by
RefineNet-style fusion blocks. The result is decoded at stride 4.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DPTHead", "level_sizes"]


def level_sizes(height: int, width: int, levels: int = 4) -> list[tuple[int, int]]:
    """Sizes at strides 4, 8, 16, 32 (each a stride-2 convolution of the previous: ceil halving)."""
    h, w = height, width
    sizes = []
    for _ in range(2):
        h, w = (h + 1) // 2, (w + 1) // 2
    for _ in range(levels):
        sizes.append((h, w))
        h, w = (h + 1) // 2, (w + 1) // 2
    return sizes


class _ResidualConvUnit(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _FusionBlock(nn.Module):
    def __init__(self, c: int, has_skip: bool) -> None:
        super().__init__()
        self.res1 = _ResidualConvUnit(c) if has_skip else None
        self.res2 = _ResidualConvUnit(c)
        self.out_conv = nn.Conv2d(c, c, 1)

    def forward(self, x: Tensor, skip: Tensor | None, size: tuple[int, int]) -> Tensor:
        if skip is not None and self.res1 is not None:
            x = x + self.res1(skip)
        x = self.res2(x)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class DPTHead(nn.Module):
    """(T, h*w, in_dims[i]) token maps (shallow to deep) -> (T, out_channels, H4, W4)."""

    def __init__(
        self,
        in_dims: tuple[int, int, int, int],
        out_channels: int,
        widths: tuple[int, int, int, int] = (256, 512, 1024, 1024),
        scratch: int = 256,
        hidden: int = 128,
    ) -> None:
        super().__init__()
        self.projects = nn.ModuleList([nn.Conv2d(i, o, 1) for i, o in zip(in_dims, widths)])
        self.resize = nn.ModuleList(
            [
                nn.ConvTranspose2d(widths[0], widths[0], 4, stride=4),
                nn.ConvTranspose2d(widths[1], widths[1], 2, stride=2),
                nn.Identity(),
                nn.Conv2d(widths[3], widths[3], 3, stride=2, padding=1),
            ]
        )
        self.layer_rn = nn.ModuleList([nn.Conv2d(w, scratch, 3, padding=1, bias=False) for w in widths])
        self.fusion = nn.ModuleList([_FusionBlock(scratch, has_skip=i < 3) for i in range(4)])
        self.output = nn.Sequential(
            nn.Conv2d(scratch, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, out_channels, 1)
        )

    def forward(self, tokens: list[Tensor], grid: tuple[int, int], image_size: tuple[int, int]) -> Tensor:
        sizes = level_sizes(*image_size)
        feats = []
        for i, x in enumerate(tokens):
            x = x.transpose(1, 2).reshape(x.shape[0], -1, *grid)
            x = self.resize[i](self.projects[i](x))
            x = F.interpolate(x, size=sizes[i], mode="bilinear", align_corners=False)
            feats.append(self.layer_rn[i](x))
        out = self.fusion[3](feats[3], None, sizes[2])
        out = self.fusion[2](out, feats[2], sizes[1])
        out = self.fusion[1](out, feats[1], sizes[0])
        out = self.fusion[0](out, feats[0], sizes[0])
        return self.output(out)

"""Pi3X prediction heads: token decoders, the convolutional point/confidence head, the camera head.

Names follow the public Pi3X architecture (``projects``, ``blocks``, ``linear_out``,
``upsample_blocks``, ``output_block``, ``res_conv``, ``more_mlps``, ``fc_t``, ``fc_rot``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from glob3r_ns.models.layers import Block, CrossOnlyBlock
from glob3r_ns.models.rope import RoPE2D

__all__ = [
    "CameraHead",
    "ContextDecoder",
    "ConvHead",
    "TokenDecoder",
    "svd_orthogonalize",
    "view_plane_uv",
]


class TokenDecoder(nn.Module):
    """Linear in_dim -> dim, ``depth`` frame-wise RoPE blocks, linear dim -> out_dim on (B, T, in_dim)."""

    def __init__(self, in_dim: int, dim: int, out_dim: int, num_heads: int, depth: int, rope: RoPE2D) -> None:
        super().__init__()
        self.projects = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList([Block(dim, num_heads, rope=rope) for _ in range(depth)])
        self.linear_out = nn.Linear(dim, out_dim)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        x = self.projects(x)
        for block in self.blocks:
            x = block(x, pos)
        return self.linear_out(x)


class ContextDecoder(nn.Module):
    """Query tokens (B, T, in_dim) cross-attend to context (B, S, in_dim) through ``depth`` blocks."""

    def __init__(self, in_dim: int, dim: int, out_dim: int, num_heads: int, depth: int, rope: RoPE2D) -> None:
        super().__init__()
        self.projects_x = nn.Linear(in_dim, dim)
        self.projects_y = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList([CrossOnlyBlock(dim, num_heads, rope=rope) for _ in range(depth)])
        self.linear_out = nn.Linear(dim, out_dim)

    def forward(self, x: Tensor, context: Tensor, xpos: Tensor, ypos: Tensor) -> Tensor:
        x, context = self.projects_x(x), self.projects_y(context)
        for block in self.blocks:
            x = block(x, context, xpos, ypos)
        return self.linear_out(x)


def view_plane_uv(height: int, width: int, aspect: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(2, height, width) normalised view-plane coordinates at cell centres.

    The image rectangle spans [-a, a] x [-b, b] with a = aspect / sqrt(1 + aspect^2) and
    b = 1 / sqrt(1 + aspect^2) (unit half-diagonal); u grows to the right, v downwards.
    """
    span_x = aspect / (1 + aspect**2) ** 0.5
    span_y = 1 / (1 + aspect**2) ** 0.5
    u = torch.linspace(
        -span_x * (width - 1) / width, span_x * (width - 1) / width, width, dtype=dtype, device=device
    )
    v = torch.linspace(
        -span_y * (height - 1) / height, span_y * (height - 1) / height, height, dtype=dtype, device=device
    )
    return torch.stack([u[None, :].expand(height, width), v[:, None].expand(height, width)], dim=0)


class _ResidualConv(nn.Module):
    """GroupNorm -> ReLU -> 3x3 conv -> GroupNorm -> ReLU -> 3x3 conv, plus identity (same width)."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.GroupNorm(1, channels),
            nn.ReLU(),
            nn.Conv2d(channels, hidden, 3, padding=1, padding_mode="replicate"),
            nn.GroupNorm(max(hidden // 32, 1), hidden),
            nn.ReLU(),
            nn.Conv2d(hidden, channels, 3, padding=1, padding_mode="replicate"),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class ConvHead(nn.Module):
    """Patch tokens -> full-resolution maps by three x2 up-samplings, then bilinear to the image size.

    Each stage concatenates the 2-channel view-plane uv to its input; outputs are a list with one
    (B, c, H, W) map per entry of ``out_channels``.
    """

    def __init__(
        self,
        in_dim: int,
        out_channels: tuple[int, ...],
        upsample: tuple[int, ...] = (256, 128, 64),
        res_blocks: int = 2,
        last_channels: int = 32,
        patch_size: int = 14,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.projects = nn.Identity()
        blocks = []
        for cin, cout in zip((in_dim, *upsample[:-1]), upsample):
            up = nn.Sequential(
                nn.ConvTranspose2d(cin + 2, cout, kernel_size=2, stride=2),
                nn.Conv2d(cout, cout, 3, padding=1, padding_mode="replicate"),
            )
            blocks.append(nn.Sequential(up, *[_ResidualConv(cout, 2 * cout) for _ in range(res_blocks)]))
        self.upsample_blocks = nn.ModuleList(blocks)
        self.output_block = nn.ModuleList(
            [
                nn.Sequential(
                    nn.Conv2d(upsample[-1] + 2, last_channels, 3, padding=1, padding_mode="replicate"),
                    nn.ReLU(),
                    nn.Conv2d(last_channels, c, 1),
                )
                for c in out_channels
            ]
        )

    def _with_uv(self, x: Tensor, aspect: float) -> Tensor:
        uv = view_plane_uv(x.shape[-2], x.shape[-1], aspect, x.dtype, x.device)
        return torch.cat([x, uv[None].expand(x.shape[0], -1, -1, -1)], dim=1)

    def forward(self, tokens: Tensor, grid_h: int, grid_w: int) -> list[Tensor]:
        """tokens: (B, grid_h * grid_w, in_dim) patch tokens -> list of (B, c, 14 grid_h, 14 grid_w)."""
        H, W = grid_h * self.patch_size, grid_w * self.patch_size
        aspect = W / H
        x = self.projects(tokens).transpose(1, 2).reshape(tokens.shape[0], -1, grid_h, grid_w)
        for block in self.upsample_blocks:
            x = block(self._with_uv(x, aspect))
        x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)
        x = self._with_uv(x, aspect)
        return [head(x) for head in self.output_block]


class _ResLinear(nn.Module):
    """Three Linear+ReLU layers with an identity skip (width kept)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv1 = nn.Linear(dim, dim)
        self.res_conv2 = nn.Linear(dim, dim)
        self.res_conv3 = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.res_conv3(F.relu(self.res_conv2(F.relu(self.res_conv1(x))))))
        return x + y


def svd_orthogonalize(m: Tensor) -> Tensor:
    """(B, 9) -> (B, 3, 3) nearest rotation (det +1) to the matrix with row-normalised entries.

    Rows of the 3x3 matrix are L2-normalised first; the projection is the SVD one, with the sign
    of the last singular direction flipped when needed so that det = +1. Runs in float32.
    """
    m = F.normalize(m.float().reshape(-1, 3, 3), dim=-1)
    u, _, vh = torch.linalg.svd(m)
    det = torch.det(u @ vh)
    d = torch.ones_like(u[..., 0])
    d[..., -1] = det
    return u @ (d[..., :, None] * vh)


class CameraHead(nn.Module):
    """Patch tokens (B, h*w, dim) -> (B, 4, 4) camera-to-world pose (rotation from 9-D via SVD)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv = nn.ModuleList([_ResLinear(dim), _ResLinear(dim)])
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_rot = nn.Linear(dim, 9)

    def forward(self, tokens: Tensor) -> Tensor:
        x = tokens
        for block in self.res_conv:
            x = block(x)
        x = self.more_mlps(x.mean(dim=1)).float()  # average over patches
        R = svd_orthogonalize(self.fc_rot(x))
        pose = torch.zeros(x.shape[0], 4, 4, dtype=torch.float32, device=x.device)
        pose[:, :3, :3] = R
        pose[:, :3, 3] = self.fc_t(x)
        pose[:, 3, 3] = 1.0
        return pose

"""2D rotary position embedding (RoPE) on patch grids, as used by the Pi3X decoder and heads.

Each attention head's channels are split in two halves: the first half is rotated by the token's
row (y) position, the second by its column (x) position. Within a half, channel ``c`` and
``c + D/2`` form a rotation pair ("rotate half" layout) with frequency ``base ** (-2k / D)``.
Special tokens (registers) sit at position (0, 0); patch (row r, column c) sits at (r + 1, c + 1).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["RoPE2D", "patch_positions"]


class RoPE2D(nn.Module):
    """Applies 2D RoPE to (B, heads, T, D) queries or keys given (B, T, 2) integer (y, x) positions.

    base: the frequency base (Pi3X uses 100). Has no parameters.
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = float(base)

    def _rotate_1d(self, x: Tensor, pos: Tensor) -> Tensor:
        # x: (B, H, T, d) with d even; pos: (B, T) integer positions.
        d = x.shape[-1]
        inv_freq = 1.0 / (self.base ** (torch.arange(0, d, 2, device=x.device, dtype=torch.float32) / d))
        angles = pos.to(torch.float32)[..., None] * inv_freq  # (B, T, d/2)
        angles = torch.cat([angles, angles], dim=-1).to(x.dtype)[:, None]  # (B, 1, T, d)
        x1, x2 = x[..., : d // 2], x[..., d // 2 :]
        rotated = torch.cat([-x2, x1], dim=-1)
        return x * angles.cos() + rotated * angles.sin()

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        if x.shape[-1] % 4 != 0:
            raise ValueError(f"RoPE2D needs a head dimension divisible by 4, got {x.shape[-1]}")
        y, xx = x.chunk(2, dim=-1)
        return torch.cat(
            [self._rotate_1d(y, positions[..., 0]), self._rotate_1d(xx, positions[..., 1])], dim=-1
        )


def patch_positions(batch: int, grid_h: int, grid_w: int, num_special: int, device: torch.device) -> Tensor:
    """(batch, num_special + grid_h * grid_w, 2) int64 (y, x) positions, row-major patches.

    Special tokens get (0, 0); patches get their grid index plus one.
    """
    ys = torch.arange(grid_h, device=device)
    xs = torch.arange(grid_w, device=device)
    grid = torch.cartesian_prod(ys, xs) + 1  # (h*w, 2), row-major (y, x)
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    return torch.cat([special, grid], dim=0)[None].expand(batch, -1, -1)

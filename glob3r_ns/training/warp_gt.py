"""Ground-truth warps, confidence labels and loss masks from depth and poses.

For a reference pixel x^a with depth z^a > 0 (poses cam_from_world, OpenCV axes, K in pixels
with centres at +0.5):

    X_b = R_ba K_a^-1 [u, v, 1]^T z^a + t_ba,    x^{a->b} = pi(K_b X_b),    z^{a->b} = [X_b]_3

label y = 1  iff  x^{a->b} inside image b, z^{a->b} > 0, z^b(x^{a->b}) > 0 and
              |z^b(x^{a->b}) - z^{a->b}| / z^b(x^{a->b}) < tau_z   (tau_z = 0.05)
mask  m = 1  iff  z^a > 0 and ((inside and z^{a->b} > 0 and z^b(x^{a->b}) > 0) or not inside)

Points behind the target camera (z^{a->b} <= 0) count as outside when their projection would be
meaningless; such a pixel is "not inside" and therefore supervised with label 0, matching the
rule that out-of-bound correspondences are supervised with zero confidence.
Depths are sampled with nearest neighbour (the pixel containing the point) so that no
interpolation mixes foreground and background at depth edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["WarpTarget", "grid_queries", "relative_pose", "sample_nearest", "to_normalized", "warp_targets"]


@dataclass(frozen=True)
class WarpTarget:
    """Ground truth for Q query pixels of a reference image warped into a target image.

    uv: (..., Q, 2) target pixel coordinates (+0.5 convention); warp: the same normalised to
    [-1, 1] at the target's edges; z_proj: (..., Q) projected depth z^{a->b}; label, mask: (..., Q) bool.
    """

    uv: Tensor
    warp: Tensor
    z_proj: Tensor
    label: Tensor
    mask: Tensor


def relative_pose(cam_from_world_a: Tensor, cam_from_world_b: Tensor) -> Tensor:
    """(..., 4, 4) cam_b_from_cam_a = T_b T_a^-1."""
    return cam_from_world_b @ torch.linalg.inv(cam_from_world_a)


def sample_nearest(depth: Tensor, uv: Tensor) -> tuple[Tensor, Tensor]:
    """Depth (H, W) at pixel coordinates uv (Q, 2) of the pixel containing each point.

    Returns (values (Q,), inside (Q,) bool) with values 0 outside the image.
    """
    H, W = depth.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) & torch.isfinite(uv).all(-1)
    col = uv[:, 0].floor().clamp(0, W - 1).long()
    row = uv[:, 1].floor().clamp(0, H - 1).long()
    values = torch.where(inside, depth[row, col], torch.zeros_like(depth[row, col]))
    return values, inside


def to_normalized(uv: Tensor, width: int, height: int) -> Tensor:
    """Pixel coordinates (+0.5 convention) -> [-1, 1] at the image edges."""
    return torch.stack([uv[..., 0] * (2.0 / width) - 1.0, uv[..., 1] * (2.0 / height) - 1.0], dim=-1)


def grid_queries(height: int, width: int, grid_h: int, grid_w: int, device: torch.device) -> Tensor:
    """(grid_h * grid_w, 2) pixel coordinates of the cell centres of a grid_h x grid_w grid over the image."""
    ys = (torch.arange(grid_h, device=device, dtype=torch.float32) + 0.5) * (height / grid_h)
    xs = (torch.arange(grid_w, device=device, dtype=torch.float32) + 0.5) * (width / grid_w)
    return torch.stack([xs[None, :].expand(grid_h, grid_w), ys[:, None].expand(grid_h, grid_w)], -1).reshape(
        -1, 2
    )


def warp_targets(
    depth_a: Tensor,
    depth_b: Tensor,
    K_a: Tensor,
    K_b: Tensor,
    b_from_a: Tensor,
    queries: Tensor,
    rel_threshold: float = 0.05,
) -> WarpTarget:
    """Ground truth for query pixels ``queries`` (Q, 2) of image a (depth_a (H, W)) into image b.

    K_a, K_b: (3, 3); b_from_a: (4, 4) cam_b_from_cam_a; depth_b: (H_b, W_b).
    """
    z_a, _ = sample_nearest(depth_a, queries)
    ones = torch.ones_like(queries[:, :1])
    rays = torch.cat([queries, ones], dim=-1) @ torch.linalg.inv(K_a).T  # (Q, 3), z = 1
    X_b = (rays * z_a[:, None]) @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    z_proj = X_b[:, 2]
    front = z_proj > 0
    safe_z = torch.where(front, z_proj, torch.ones_like(z_proj))
    uv_h = X_b @ K_b.T
    uv = uv_h[:, :2] / safe_z[:, None]
    uv = torch.where(front[:, None], uv, torch.full_like(uv, float("inf")))
    z_b, inside = sample_nearest(depth_b, uv)
    inside = inside & front
    valid_a = z_a > 0
    both = inside & (z_b > 0)
    rel = (z_b - z_proj).abs() / torch.where(z_b > 0, z_b, torch.ones_like(z_b))
    label = valid_a & both & (rel < rel_threshold)
    mask = valid_a & (both | ~inside)
    H_b, W_b = depth_b.shape
    finite_uv = torch.where(torch.isfinite(uv), uv, torch.zeros_like(uv))
    return WarpTarget(finite_uv, to_normalized(finite_uv, W_b, H_b), z_proj, label, mask)

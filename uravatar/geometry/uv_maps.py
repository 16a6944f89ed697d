"""Reading per-vertex values from UV maps, and keeping UV-seam duplicates together; shared by
the mesh tracker and the prior's guide mesh."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F


def sample_uv_map(maps: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples [B, V, C] of UV maps [B, C, H, W] (row 0 at v = 0) at uv [V, 2] in [0, 1]."""
    grid = (2.0 * uv.to(maps) - 1.0).view(1, 1, -1, 2).expand(maps.shape[0], -1, -1, -1)
    return F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False)[
        :, :, 0
    ].transpose(1, 2)


def weld_average(values: Tensor, weld: Tensor) -> Tensor:
    """[B, V, C] → [B, V, C] with every vertex replaced by the mean over its weld group."""
    sums = torch.zeros_like(values).index_add_(1, weld, values)
    counts = torch.zeros(values.shape[1], dtype=values.dtype, device=values.device).index_add_(
        0, weld, torch.ones_like(weld, dtype=values.dtype)
    )
    return (sums / counts.clamp_min(1.0)[None, :, None])[:, weld]

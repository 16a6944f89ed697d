"""Shadow maps of the ground-truth renderer (``uravatar.synth.render_gt``): a depth map per light
seen along its direction, and the visibility of points in it with a slope-scaled bias."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.rasterizer import rasterize, rasterize_orthographic

if TYPE_CHECKING:
    from uravatar.synth.render_gt import Lights


# Slope-scaled shadow bias: texels of depth slope tolerated (covers the 3×3 filter's reach
# plus rounding to the nearest texel), and the cosine below which the slope stops growing.
SLOPE_BIAS_TEXELS = 2.0


SLOPE_BIAS_MIN_COS = 0.2


def _frame_looking_along(direction: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] whose rows are x, y, z axes of a view looking along `direction`."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


@dataclass
class ShadowMap:
    depth: torch.Tensor  # [S, S]
    project: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # points → (uv, depth)
    texel_size: Callable[[torch.Tensor], torch.Tensor]  # light-space depth [N] → metres per texel


def shadow_map(
    lights: Lights,
    k: int,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    centre: np.ndarray,
    radius: float,
    size: int,
) -> ShadowMap:
    if lights.kind == "directional":
        rot = torch.as_tensor(_frame_looking_along(-lights.vectors[k]), dtype=vertices.dtype)
        ctr = torch.as_tensor(centre, dtype=vertices.dtype)
        ppu = (size - 1) / (2.0 * radius)

        def project(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            q = (points - ctr) @ rot.T
            uv = q[:, :2] * ppu + (size - 1) / 2.0
            return uv, q[:, 2]

        frag = rasterize_orthographic((vertices - ctr) @ rot.T, faces, size, size, ppu)

        def texel_size(depth: torch.Tensor) -> torch.Tensor:
            return torch.full_like(depth, 1.0 / ppu)
    else:
        eye = lights.vectors[k]
        dist = float(np.linalg.norm(eye - centre))
        half_fov = np.arcsin(min(radius / dist, 0.99))
        focal = (size - 1) / 2.0 / np.tan(half_fov)
        helper = (
            np.array([0.0, 1.0, 0.0]) if abs((centre - eye)[1] / dist) < 0.9 else np.array([0.0, 0.0, 1.0])
        )
        cam = PinholeCamera.look_at(
            torch.as_tensor(eye),
            torch.as_tensor(centre),
            torch.as_tensor(helper),
            focal,
            focal,
            (size - 1) / 2.0,
            (size - 1) / 2.0,
            size,
            size,
            dtype=vertices.dtype,
        )
        frag = rasterize(vertices, faces, cam)

        def project(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return cam.project(points)

        def texel_size(depth: torch.Tensor) -> torch.Tensor:
            return depth / focal

    return ShadowMap(frag.depth.detach(), project, texel_size)


def shadow_visibility(
    smap: ShadowMap, points: torch.Tensor, cos_light: torch.Tensor, bias: float
) -> torch.Tensor:
    """[N] fraction of a 3×3 texel neighbourhood in which `points` are lit.

    The bias grows with the receiver's slope toward the light (slope-scaled depth bias):
    a surface tilted by θ changes depth by tan θ per texel, which the filter's outer texels
    would otherwise read as self-shadowing.
    """
    uv, z = smap.project(points)
    size = smap.depth.shape[0]
    cos = cos_light.clamp(SLOPE_BIAS_MIN_COS, 1.0)
    bias = bias + SLOPE_BIAS_TEXELS * smap.texel_size(z) * torch.sqrt(1.0 - cos**2) / cos
    lit = torch.zeros_like(z)
    cu, cv = torch.round(uv[:, 0]).long(), torch.round(uv[:, 1]).long()
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            u = (cu + du).clamp(0, size - 1)
            v = (cv + dv).clamp(0, size - 1)
            lit += (z <= smap.depth[v, u] + bias).to(z.dtype)
    return lit / 9.0

"""Texel anchors on a mesh: one point of the surface per covered texel of a UV map.

URAvatar (Sec. 3.2.3, after RGCA) anchors one Gaussian per texel of the guide mesh's UV
layout, t_k = t̂_k + δt_k, where t̂_k is the surface point the texel maps to. The texel →
(triangle, barycentrics) assignment depends only on the UV layout, so it is computed once by
rasterizing the mesh in UV space; positions and tangent frames then follow any deformation
of the vertices differentiably.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from uravatar.geometry.rasterizer import rasterize_screen


@dataclass(frozen=True)
class UVAnchors:
    """Fields: size (UV map side in texels); texel [M] flat index row·size + col of each
    covered texel (row 0 at v = 0); triangle [M] face of each; barycentrics [M, 3]."""

    size: int
    texel: Tensor
    triangle: Tensor
    barycentrics: Tensor

    @property
    def count(self) -> int:
        return int(self.texel.shape[0])

    def scatter(self, values: Tensor, fill: float = 0.0) -> Tensor:
        """Per-anchor values [M, C] → UV map [size, size, C]."""
        out = values.new_full((self.size * self.size, values.shape[-1]), fill)
        out[self.texel] = values
        return out.view(self.size, self.size, -1)

    def gather(self, uv_map: Tensor) -> Tensor:
        """UV map [size, size, C] → per-anchor values [M, C]."""
        return uv_map.reshape(self.size * self.size, -1)[self.texel]


def build_uv_anchors(uv: Tensor, faces: Tensor, size: int) -> UVAnchors:
    """Rasterizes the UV layout (uv [V, 2] in [0, 1], faces [F, 3]) at size × size texel
    centres; texels no triangle covers get no anchor."""
    uv64 = uv.to(torch.float64)
    xy = uv64 * size - 0.5  # texel (row i, col j) has its centre at uv = ((j + .5)/S, (i + .5)/S)
    frag = rasterize_screen(
        xy, torch.zeros(uv.shape[0], dtype=torch.float64), faces, size, size, perspective_correct=False
    )
    covered = frag.triangle_id.reshape(-1) >= 0
    texel = torch.nonzero(covered).squeeze(1)
    return UVAnchors(
        size, texel, frag.triangle_id.reshape(-1)[texel], frag.barycentrics.reshape(-1, 3)[texel].detach()
    )


def anchor_positions(anchors: UVAnchors, vertices: Tensor, faces: Tensor) -> Tensor:
    """Surface points [M, 3] (or [B, M, 3] for vertices [B, V, 3]) of the anchors."""
    corners = faces[anchors.triangle]  # [M, 3]
    b = anchors.barycentrics.to(vertices.dtype)
    return (vertices[..., corners, :] * b[..., None]).sum(-2)


def anchor_frames(anchors: UVAnchors, vertices: Tensor, faces: Tensor, uv: Tensor) -> Tensor:
    """Orthonormal tangent frames [M, 3, 3] (columns: tangent along +u, bitangent, normal)
    of each anchor's triangle, so Gaussians can be oriented in the surface."""
    tri = faces[anchors.triangle]
    p0, p1, p2 = (vertices[tri[:, k]] for k in range(3))
    t0, t1, t2 = (uv[tri[:, k]].to(vertices.dtype) for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    d1, d2 = t1 - t0, t2 - t0
    normal = F.normalize(torch.linalg.cross(e1, e2), dim=-1)
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    tangent = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / torch.where(det.abs() < 1e-20, torch.ones_like(det), det)[
        :, None
    ]
    tangent = F.normalize(tangent - (tangent * normal).sum(-1, keepdim=True) * normal, dim=-1)
    bitangent = torch.linalg.cross(normal, tangent)
    return torch.stack([tangent, bitangent, normal], dim=-1)

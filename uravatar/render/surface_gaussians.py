"""Flat Gaussians laid on a mesh surface, one per UV texel anchor.

Used to place Gaussians on a guide mesh before any learning (the anchors t̂ of URAvatar
Sec. 3.2.3) and to check the Gaussian renderer against the mesh ground-truth renderer: each
Gaussian is a disc in the tangent plane whose extent matches its texel's footprint on the
surface, so neighbouring discs overlap into a closed surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from uravatar.geometry.uv_anchors import UVAnchors, anchor_frames, anchor_positions


@dataclass(frozen=True)
class SurfaceGaussianSettings:
    """Fields:
    footprint_scale: standard deviation of a disc in units of its texel's surface
        footprint; 0.6 makes adjacent discs overlap at about their 1σ lines (no holes at
        opacity near 1 without blurring texture detail much).
    thickness: standard deviation along the normal in metres (near-flat discs).
    min_scale: floor on tangent scales in metres, for texels on degenerate triangles.
    """

    footprint_scale: float = 0.6
    thickness: float = 1e-4
    min_scale: float = 1e-5


@dataclass
class SurfaceGaussians:
    """means [M, 3]; quats [M, 4] (w, x, y, z); scales [M, 3] (tangent, bitangent, normal);
    normals [M, 3]."""

    means: Tensor
    quats: Tensor
    scales: Tensor
    normals: Tensor


def rotation_to_quaternion(rot: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] → unit quaternions [..., 4] (w, x, y, z), w ≥ 0.

    Shepperd's method: evaluate the four standard formulas and keep, per matrix, the one
    dividing by the largest component, which stays accurate at every rotation angle.
    """
    m = rot
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    s_w = 2.0 * torch.sqrt((1.0 + m00 + m11 + m22).clamp_min(1e-12))
    s_x = 2.0 * torch.sqrt((1.0 + m00 - m11 - m22).clamp_min(1e-12))
    s_y = 2.0 * torch.sqrt((1.0 - m00 + m11 - m22).clamp_min(1e-12))
    s_z = 2.0 * torch.sqrt((1.0 - m00 - m11 + m22).clamp_min(1e-12))
    a21, a02, a10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    b01, b02, b12 = m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]
    cases = torch.stack(
        [
            torch.stack([s_w / 4, a21 / s_w, a02 / s_w, a10 / s_w], -1),
            torch.stack([a21 / s_x, s_x / 4, b01 / s_x, b02 / s_x], -1),
            torch.stack([a02 / s_y, b01 / s_y, s_y / 4, b12 / s_y], -1),
            torch.stack([a10 / s_z, b02 / s_z, b12 / s_z, s_z / 4], -1),
        ],
        dim=-2,
    )
    best = torch.stack([m00 + m11 + m22, m00, m11, m22], -1).argmax(-1)
    q = cases.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def gaussians_on_mesh(
    anchors: UVAnchors,
    vertices: Tensor,
    faces: Tensor,
    uv: Tensor,
    settings: SurfaceGaussianSettings | None = None,
) -> SurfaceGaussians:
    """One flat Gaussian per anchor of `anchors` on the mesh (vertices [V, 3], faces [F, 3],
    uv [V, 2]); tangent scales from the surface length of one texel along u and v."""
    s = settings or SurfaceGaussianSettings()
    means = anchor_positions(anchors, vertices, faces)
    frames = anchor_frames(anchors, vertices, faces, uv)
    tri = faces[anchors.triangle]
    p = [vertices[tri[:, k]] for k in range(3)]
    t = [uv[tri[:, k]].to(vertices.dtype) for k in range(3)]
    e1, e2 = p[1] - p[0], p[2] - p[0]
    d1, d2 = t[1] - t[0], t[2] - t[0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    safe = torch.where(det.abs() < 1e-20, torch.ones_like(det), det)[:, None]
    dp_du = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / safe
    dp_dv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / safe
    texel = 1.0 / anchors.size
    su = (dp_du.norm(dim=-1) * texel * s.footprint_scale).clamp_min(s.min_scale)
    sv = (dp_dv.norm(dim=-1) * texel * s.footprint_scale).clamp_min(s.min_scale)
    scales = torch.stack([su, sv, torch.full_like(su, s.thickness)], -1)
    return SurfaceGaussians(means, rotation_to_quaternion(frames), scales, frames[..., 2])

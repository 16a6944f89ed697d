"""Decoded UV maps → per-Gaussian parameters anchored on the guide mesh (URAvatar Sec. 3.2.3).

Face Gaussians (one per covered texel of the head UV layout):

    t_k = t̂_k + F_k δt_k        (t̂_k the texel's surface point on the posed guide mesh)
    q_k = q(F_k) ⊗ q_local,k     s_k = s_base,k · scale_factor_k
    n_k = n̂_k + F_k δn_k        (applied in shading, ``uravatar.render.radiance_transfer``)

F_k is the tangent frame (tangent along +u, bitangent, normal n̂_k) at the anchor on the *posed*
guide mesh, so δt, q and δn are local to the surface and follow the neck skinning (the local
frames of Lombardi et al. 2021's primitives); n̂_k is the interpolated smooth vertex normal. Transfer coefficients are the Lambertian transfer of n̂_k plus the decoded residual.
Eye Gaussians sit on the eyeball sphere's anchors with the sphere normal (no δt, no δn).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor

from uravatar.geometry.uv_anchors import UVAnchors, anchor_positions
from uravatar.model.config import ModelConfig
from uravatar.model.decoders import ViewDependentMaps, ViewIndependentMaps
from uravatar.model.eye_model import NUM_EYES, EyeMaps
from uravatar.model.guide_mesh import GuideMesh, vertex_normals
from uravatar.model.identity_encoder import FaceIdentityCode
from uravatar.model.template import PriorTemplate
from uravatar.render.radiance_transfer import GaussianAppearance, lambertian_transfer
from uravatar.render.surface_gaussians import rotation_to_quaternion

_DEGENERATE_UV = 1e-20  # |det| of a triangle's UV edges below this: a zero-area UV triangle
_DEGENERATE_TANGENT = 1e-6  # |∂p/∂u| (metres per UV unit) below this: no usable tangent
_AXIS_SWITCH = 0.9  # fallback tangent axis: x unless the normal is within ~25° of it, then y


@dataclass
class PriorGaussians:
    """Relightable Gaussians of a batch, ready for ``shade_gaussians`` and ``splat``.

    Face Gaussians come first, then the left and the right eye's.

    Fields:
        means: [B, N, 3] centres t (head frame, metres).
        quats: [B, N, 4] unit rotations q (w, x, y, z).
        scales: [B, N, 3] standard deviations s (metres).
        opacities: [B, N] o in (0, 1).
        albedo: [B, N, 3] ρ.
        transfer_color: [B, N, C, 3] per-channel transfer d^c.
        transfer_mono: [B, N, M] monochrome transfer d^m.
        normal_offset: [B, N, 3] δn in the head frame (zero for eyes).
        roughness: [B, N] σ (radians).
        visibility: [B, N] specular visibility v(ω_o).
        mesh_normals: [B, N, 3] unit guide-mesh normals n̂ at the Gaussians.
        is_eye: [N] bool, True for eye Gaussians.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    albedo: Tensor
    transfer_color: Tensor
    transfer_mono: Tensor
    normal_offset: Tensor
    roughness: Tensor
    visibility: Tensor
    mesh_normals: Tensor
    is_eye: Tensor

    @property
    def count(self) -> int:
        """Gaussians per batch element, N."""
        return int(self.means.shape[1])

    def appearance(self, index: int) -> GaussianAppearance:
        """The ``GaussianAppearance`` of batch element ``index``."""
        return GaussianAppearance(
            albedo=self.albedo[index],
            transfer_color=self.transfer_color[index],
            transfer_mono=self.transfer_mono[index],
            normal_offset=self.normal_offset[index],
            roughness=self.roughness[index],
            visibility=self.visibility[index],
        )

    @staticmethod
    def cat(parts: list[PriorGaussians]) -> PriorGaussians:
        """Concatenate along the Gaussian axis (``is_eye`` along its only axis)."""
        return PriorGaussians(
            **{
                f.name: torch.cat([getattr(p, f.name) for p in parts], dim=0 if f.name == "is_eye" else 1)
                for f in fields(PriorGaussians)
            }
        )


def gather_anchors(maps: Tensor, anchors: UVAnchors) -> Tensor:
    """UV maps [B, C, S, S] → per-anchor values [B, M, C]."""
    if maps.shape[-1] != anchors.size:
        raise ValueError(f"maps are {maps.shape[-1]}² but the anchors are on a {anchors.size}² layout")
    return maps.flatten(2)[:, :, anchors.texel].transpose(1, 2)


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a ⊗ b of quaternions [..., 4] (w, x, y, z): the rotation R(a) R(b)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def tangent_frames(
    anchors: UVAnchors, vertices: Tensor, faces: Tensor, uv: Tensor, normals: Tensor
) -> Tensor:
    """Orthonormal frames [B, M, 3, 3] (columns: tangent along +u, bitangent, normal) at the anchors.

    Like ``uv_anchors.anchor_frames`` but batched and with a given unit normal per anchor
    [B, M, 3] (the smooth mesh normal): triangles that are degenerate in 3D while not in UV (at
    the crown and eyeball poles, where a UV row collapses to one point) have no face normal and
    no usable ∂p/∂u, so there the tangent falls back to a fixed axis projected onto the plane.

    Args:
        vertices: [B, V, 3]; faces [F, 3]; uv [V, 2].
    """
    tri = faces[anchors.triangle]
    p0, p1, p2 = (vertices[:, tri[:, k]] for k in range(3))
    t0, t1, t2 = (uv[tri[:, k]].to(vertices) for k in range(3))
    d1, d2 = t1 - t0, t2 - t0
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = torch.where(det.abs() < _DEGENERATE_UV, torch.ones_like(det), det)[:, None]
    dp_du = ((p1 - p0) * d2[:, 1:2] - (p2 - p0) * d1[:, 1:2]) / det
    tangent = dp_du - (dp_du * normals).sum(-1, keepdim=True) * normals
    axis = torch.where(
        normals[..., :1].abs() < _AXIS_SWITCH,
        normals.new_tensor([1.0, 0.0, 0.0]),
        normals.new_tensor([0.0, 1.0, 0.0]),
    )
    fallback = axis - (axis * normals).sum(-1, keepdim=True) * normals
    tangent = torch.where(tangent.norm(dim=-1, keepdim=True) > _DEGENERATE_TANGENT, tangent, fallback)
    tangent = F.normalize(tangent, dim=-1)
    return torch.stack([tangent, torch.linalg.cross(normals, tangent), normals], dim=-1)


def _local_to_head(frames: Tensor, local: Tensor) -> Tensor:
    """Vectors [B, M, 3] in tangent-frame coordinates → head frame."""
    return (frames @ local.unsqueeze(-1)).squeeze(-1)


def _transfer(
    normals: Tensor, color_residual: Tensor, mono_residual: Tensor, config: ModelConfig
) -> tuple[Tensor, Tensor]:
    """Lambertian transfer of normals [B, M, 3] plus residuals [B, M, 3·C] and [B, M, M'] → ([B, M, C, 3], [B, M, M'])."""
    batch, count = normals.shape[:2]
    base_color, base_mono = lambertian_transfer(normals.reshape(-1, 3), config.transfer)
    color = base_color.reshape(batch, count, -1, 3) + color_residual.reshape(batch, count, -1, 3)
    return color, base_mono.reshape(batch, count, -1) + mono_residual


def face_gaussians(
    identity: FaceIdentityCode,
    view_independent: ViewIndependentMaps,
    view_dependent: ViewDependentMaps,
    guide: GuideMesh,
    template: PriorTemplate,
    config: ModelConfig,
) -> PriorGaussians:
    """Face Gaussians on the posed guide mesh from E_id, D_fi and D_fv maps (Eqs. (1), (8), (9))."""
    anchors, faces = template.head_anchors, template.head_faces
    vertices = guide.head_vertices
    smooth = vertex_normals(vertices, faces, template.head_weld)
    mesh_normals = F.normalize(anchor_positions(anchors, smooth, faces), dim=-1)
    frames = tangent_frames(anchors, vertices, faces, template.head_uv, mesh_normals)

    def at(maps: Tensor) -> Tensor:
        return gather_anchors(maps, anchors)

    local_q = F.normalize(at(view_independent.rotation), dim=-1)
    color, mono = _transfer(
        mesh_normals, at(view_independent.transfer_color), at(view_independent.transfer_mono), config
    )
    return PriorGaussians(
        means=anchor_positions(anchors, vertices, faces)
        + _local_to_head(frames, at(view_independent.position_offset)),
        quats=quaternion_multiply(rotation_to_quaternion(frames), local_q),
        scales=template.head_base_scales.to(vertices) * at(view_independent.scale_factor),
        opacities=at(identity.opacity)[..., 0],
        albedo=at(identity.albedo),
        transfer_color=color,
        transfer_mono=mono,
        normal_offset=_local_to_head(frames, at(view_dependent.normal_offset)),
        roughness=at(view_independent.roughness)[..., 0],
        visibility=at(view_dependent.visibility)[..., 0],
        mesh_normals=mesh_normals,
        is_eye=torch.zeros(anchors.count, dtype=torch.bool, device=vertices.device),
    )


def _one_eye(
    eyes: EyeMaps, eye: int, guide: GuideMesh, template: PriorTemplate, config: ModelConfig
) -> PriorGaussians:
    """Gaussians of eyeball ``eye`` (0 left, 1 right)."""
    anchors, faces = template.eye_anchors, template.eye_faces
    vertices = guide.eye_vertices[:, eye]
    means = anchor_positions(anchors, vertices, faces)
    normals = F.normalize(means - guide.eye_centres[:, eye, None], dim=-1)
    frames = tangent_frames(anchors, vertices, faces, template.eye_uv, normals)

    def at(maps: Tensor) -> Tensor:
        return gather_anchors(maps[:, eye], anchors)

    color, mono = _transfer(normals, at(eyes.transfer_color), at(eyes.transfer_mono), config)
    return PriorGaussians(
        means=means,
        quats=quaternion_multiply(rotation_to_quaternion(frames), F.normalize(at(eyes.rotation), dim=-1)),
        scales=template.eye_base_scales.to(vertices) * at(eyes.scale_factor),
        opacities=at(eyes.opacity)[..., 0],
        albedo=at(eyes.albedo),
        transfer_color=color,
        transfer_mono=mono,
        normal_offset=torch.zeros_like(means),
        roughness=at(eyes.roughness)[..., 0],
        visibility=at(eyes.visibility)[..., 0],
        mesh_normals=normals,
        is_eye=torch.ones(anchors.count, dtype=torch.bool, device=vertices.device),
    )


def eye_gaussians(
    eyes: EyeMaps, guide: GuideMesh, template: PriorTemplate, config: ModelConfig
) -> PriorGaussians:
    """Eye Gaussians on the posed eyeball spheres from D_ei, D_ea and D_ev maps (Eqs. (11)–(13))."""
    return PriorGaussians.cat([_one_eye(eyes, eye, guide, template, config) for eye in range(NUM_EYES)])

"""The guide mesh t̂ decoded by D_g and posed by neck skinning (URAvatar Eq. (7), Sec. 3.2.3).

Canonical head vertices are G_mean sampled at their UVs plus D_g's offset map sampled there;
vertices that the UV layout splits (the seam, the crown pole) are averaged so the surface stays
closed. Eyeballs are the template's spheres about the decoded centres, rotated by the gaze.
Then the neck rotation poses everything with the template rig's linear blend skinning.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from uravatar.geometry.uv_maps import sample_uv_map, weld_average
from uravatar.model.decoders import GeometryMaps
from uravatar.model.skinning import gaze_rotation, neck_skinning, rigid_neck
from uravatar.model.template import PriorTemplate


def vertex_normals(vertices: Tensor, faces: Tensor, weld: Tensor | None = None) -> Tensor:
    """Area-weighted unit vertex normals [B, V, 3] of vertices [B, V, 3] and faces [F, 3],
    shared across weld groups when ``weld`` [V] is given."""
    corners = vertices[:, faces]  # [B, F, 3, 3]
    face_normals = torch.linalg.cross(
        corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0]
    )
    normals = torch.zeros_like(vertices)
    for k in range(3):
        normals = normals.index_add(1, faces[:, k], face_normals)
    if weld is not None:
        normals = torch.zeros_like(normals).index_add_(1, weld, normals)[:, weld]
    return F.normalize(normals, dim=-1)


def eyeball_vertices(centres: Tensor, gaze: Tensor, unit_positions: Tensor, radius: float) -> Tensor:
    """Eyeball spheres [B, 2, V_e, 3]: centre + radius · R(gaze) u for centres and gaze [B, 2, 3]."""
    rotation = gaze_rotation(gaze)  # [B, 2, 3, 3]
    local = radius * unit_positions.to(centres)
    return centres[:, :, None] + torch.einsum("beij,vj->bevi", rotation, local)


@dataclass
class GuideMesh:
    """Posed and canonical guide mesh.

    Fields:
        head_vertices: [B, V_h, 3] posed head/neck/shoulder vertices.
        eye_vertices: [B, 2, V_e, 3] posed eyeballs (left, right).
        eye_centres: [B, 2, 3] posed eyeball centres.
        canonical_head_vertices: [B, V_h, 3] before neck skinning.
        canonical_eye_centres: [B, 2, 3] before neck skinning.
    """

    head_vertices: Tensor
    eye_vertices: Tensor
    eye_centres: Tensor
    canonical_head_vertices: Tensor
    canonical_eye_centres: Tensor

    @property
    def vertices(self) -> Tensor:
        """[B, V_h + 2 V_e, 3] in ``HeadTemplate`` vertex order (head, left eye, right eye)."""
        return torch.cat([self.head_vertices, self.eye_vertices.flatten(1, 2)], dim=1)


def build_guide_mesh(
    geometry: GeometryMaps,
    g_mean: Tensor,
    gaze: Tensor,
    neck: Tensor,
    template: PriorTemplate,
    head_offsets: Tensor | None = None,
) -> GuideMesh:
    """Guide mesh from D_g's output (Eq. (7)) posed by the neck rotation.

    Args:
        geometry: D_g maps (position offsets, eye-centre offsets).
        g_mean: [B, 3, H, W] mean geometry map (metres), sampled at the head vertices' UVs.
        gaze: [B, 2, 3] unit gaze directions (canonical head frame).
        neck: [B, 3] axis-angle neck rotation r_n.
        template: topology, weld, skinning weights, eyeball sphere.
        head_offsets: [B, 3, H', W'] a position-offset map from G_mean (any size) to place the
            head by instead of D_g's: the driving ΔG, when the avatar is driven by a tracked
            mesh (``uravatar.model.prior.GUIDE_GEOMETRIES``). D_g still places the eyeballs.
    """
    uv = template.head_uv
    offsets = geometry.offsets if head_offsets is None else head_offsets.to(geometry.offsets)
    canonical = sample_uv_map(g_mean, uv) + sample_uv_map(offsets, uv)
    canonical = weld_average(canonical, template.head_weld)
    centres = template.eye_centres.to(canonical)[None] + geometry.eye_centre_offsets
    eyes = eyeball_vertices(centres, gaze, template.eye_unit_positions, template.eye_radius)
    pivot = template.neck_pivot
    return GuideMesh(
        head_vertices=neck_skinning(canonical, template.skin_weights, pivot, neck),
        eye_vertices=rigid_neck(eyes, pivot, neck),
        eye_centres=rigid_neck(centres, pivot, neck),
        canonical_head_vertices=canonical,
        canonical_eye_centres=centres,
    )

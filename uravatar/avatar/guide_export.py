"""The avatar's guide mesh (URAvatar Sec. 3.2.3, Eq. (7): G_mean plus D_g's offsets, posed by
the neck; the eyeballs rotated by the gaze) as a coloured triangle mesh for DCC tools.

Vertices follow the ``HeadTemplate`` order (head, left eyeball, right eyeball) with its faces,
so the mesh lines up with tracked meshes of the pipeline. Vertex colours are linear albedo, as
glTF's COLOR_0 is linear: head vertices sample T_mean at their prior-layout UVs (the sampler
that samples G_mean for the guide mesh itself); eyeball vertices, whose UVs are the eyeball's
own, take the decoded albedo of the nearest eye Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from uravatar.avatar.avatar import Avatar
from uravatar.geometry.prior_layout import prior_uv
from uravatar.geometry.uv_maps import sample_uv_map
from uravatar.io.meshes import save_mesh


@dataclass
class GuideMeshExport:
    """vertices [V, 3] float32 (body frame, metres), faces [F, 3] int64 (the template's),
    colours [V, 3] float32 linear albedo in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray


@torch.no_grad()
def guide_mesh(avatar: Avatar, z: Tensor, gaze: Tensor, neck: Tensor) -> GuideMeshExport:
    """The decoded guide mesh for (z [D], gaze [2, 3], neck [3]) with vertex colours. D_g is
    view-independent; the decode is run from straight ahead (its Gaussians only colour eyes)."""
    out = avatar.decode_output(z, gaze, neck, torch.tensor([0.0, 0.0, 1.0]))
    vertices = out.guide.vertices[0].numpy().astype(np.float32)
    n_head = avatar.template.num_head_vertices
    t_mean = torch.as_tensor(avatar.t_mean.transpose(2, 0, 1).copy())[None]
    head_uv = torch.as_tensor(prior_uv(avatar.template)[:n_head], dtype=torch.float32)
    head = sample_uv_map(t_mean, head_uv)[0].numpy()
    gaussians = out.gaussians
    eye = gaussians.is_eye.numpy()
    eye_means = gaussians.means[0][gaussians.is_eye].numpy()
    eye_albedo = gaussians.albedo[0][gaussians.is_eye].numpy()
    if eye.any():
        _, nearest = cKDTree(eye_means).query(vertices[n_head:])
        eyes = eye_albedo[nearest]
    else:  # a model without eye Gaussians: grey eyeballs
        eyes = np.full((len(vertices) - n_head, 3), 0.5, np.float32)
    colours = np.clip(np.concatenate([head, eyes]), 0.0, 1.0).astype(np.float32)
    return GuideMeshExport(vertices, np.asarray(avatar.template.faces, np.int64), colours)


def write_guide_mesh(path: Path, mesh: GuideMeshExport) -> Path:
    """Write the mesh (.glb, .ply or .obj by suffix; ``uravatar.io.meshes.save_mesh``), atomically."""
    return save_mesh(path, mesh.vertices, mesh.faces, vertex_colors=mesh.colours)


__all__ = ["GuideMeshExport", "guide_mesh", "write_guide_mesh"]

"""What the prior needs of the template head: topology, UV anchors, skinning weights, eye crops.

``PriorTemplate`` turns a ``uravatar.geometry.head_template.HeadTemplate`` (head + neck +
shoulders grid and two eyeball spheres) into torch buffers, once per model:

* the head's faces, UVs and weld map, and the UV texel anchors of the face Gaussians at
  ``gaussian_map_size`` (one Gaussian per covered texel, URAvatar Sec. 3.2.3);
* the neck skinning weights and pivot of the rig (Sec. 3.2.3, "predefined linear blend skinning");
* the eyeball sphere (unit positions, faces, UVs), its anchors at ``eye_map_size``, the template
  eyeball centres and radius (Sec. 3.2.4);
* base scales of every anchor: the standard deviations of a flat disc covering its texel on the
  template surface (``uravatar.render.surface_gaussians``); decoded scale factors multiply them;
* the UV boxes of the eye crops T_eye, G_eye: the head-UV bounding box of the template vertices
  within ``eye_crop_margin`` eyeball radii of each eyeball centre.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.prior_layout import prior_uv
from uravatar.geometry.uv_anchors import UVAnchors, anchor_positions, build_uv_anchors
from uravatar.headmodel import topology as rig_template
from uravatar.model.config import ModelConfig
from uravatar.render.surface_gaussians import SurfaceGaussianSettings, gaussians_on_mesh

# Base Gaussians: discs at 0.6 texel footprints (surface_gaussians' default), 0.5 mm thick: at
# RGCA's lower scale bound (0.1 mm) the thickness would be penalised from the start.
BASE_SETTINGS = SurfaceGaussianSettings(footprint_scale=0.6, thickness=5e-4, min_scale=1e-4)
_ANCHOR_FIELDS = ("texel", "triangle", "barycentrics")


def _eye_boxes(template: HeadTemplate, margin: float) -> np.ndarray:
    """[2, 4] (u0, v0, u1, v1) head-UV boxes around each eye (left, right)."""
    head = template.vertices[: template.num_head_vertices]
    uv = prior_uv(template)[: template.num_head_vertices]
    boxes = []
    for centre in template.eye_centres:
        near = np.linalg.norm(head - centre, axis=1) < margin * template.eye_radius
        if not near.any():
            raise ValueError("no template head vertex lies near an eyeball centre; increase eye_crop_margin")
        lo, hi = uv[near].min(0), uv[near].max(0)
        boxes.append([lo[0], lo[1], hi[0], hi[1]])
    return np.asarray(boxes)


class PriorTemplate(nn.Module):
    """Template buffers for a given model size (see the module docstring).

    Buffers (float32 unless noted): head_faces [F_h, 3] int64, head_uv [V_h, 2], head_weld [V_h]
    int64, skin_weights [V_h] head-bone weights, neck_pivot [3], eye_unit_positions [V_e, 3],
    eye_faces [F_e, 3] int64, eye_uv [V_e, 2], eye_centres [2, 3], eye_boxes [2, 4],
    head_texel / head_triangle / head_barycentrics and eye_* (the UV anchors), head_base_scales
    [M_h, 3], eye_base_scales [M_e, 3], head_vertices [V_h, 3] (the template's neutral head, a
    fallback G_mean for tests and previews). Attributes: eye_radius (metres), map sizes.
    The buffers are not persistent: they derive from the template and the config, so checkpoints
    hold the networks only.
    """

    def __init__(self, template: HeadTemplate, config: ModelConfig) -> None:
        super().__init__()
        rig = template.rig
        n_head = template.num_head_vertices
        n_eye = rig.eyeball.unit_positions.shape[0]
        self.head_size = config.gaussian_map_size
        self.eye_size = config.eye_map_size
        self.eye_radius = float(template.eye_radius)

        head_faces = torch.as_tensor(rig.topology.faces, dtype=torch.int64)
        head_uv = torch.as_tensor(prior_uv(template)[:n_head], dtype=torch.float64)
        eye_faces = torch.as_tensor(rig.eyeball.faces, dtype=torch.int64)
        eye_uv = torch.as_tensor(rig.eyeball.uv, dtype=torch.float64)
        head_vertices = torch.as_tensor(template.vertices[:n_head], dtype=torch.float64)
        unit_eye = torch.as_tensor(rig.eyeball.unit_positions, dtype=torch.float64)

        self.register_buffer("head_faces", head_faces, persistent=False)
        self.register_buffer("head_uv", head_uv.float(), persistent=False)
        self.register_buffer(
            "head_weld", torch.as_tensor(rig.topology.weld, dtype=torch.int64), persistent=False
        )
        self.register_buffer(
            "skin_weights", torch.as_tensor(rig.head_weight, dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            "neck_pivot", torch.as_tensor(rig_template.NECK_PIVOT, dtype=torch.float32), persistent=False
        )
        self.register_buffer("eye_unit_positions", unit_eye.float(), persistent=False)
        self.register_buffer("eye_faces", eye_faces, persistent=False)
        self.register_buffer("eye_uv", eye_uv.float(), persistent=False)
        self.register_buffer(
            "eye_centres", torch.as_tensor(template.eye_centres, dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            "eye_boxes",
            torch.as_tensor(_eye_boxes(template, config.eye_crop_margin), dtype=torch.float32),
            persistent=False,
        )
        self.register_buffer("head_vertices", head_vertices.float(), persistent=False)

        head_anchors = build_uv_anchors(head_uv, head_faces, self.head_size)
        eye_anchors = build_uv_anchors(eye_uv, eye_faces, self.eye_size)
        for prefix, anchors in (("head", head_anchors), ("eye", eye_anchors)):
            for name in _ANCHOR_FIELDS:
                self.register_buffer(f"{prefix}_{name}", getattr(anchors, name), persistent=False)
        head_discs = gaussians_on_mesh(head_anchors, head_vertices, head_faces, head_uv, BASE_SETTINGS)
        eye_discs = gaussians_on_mesh(
            eye_anchors, unit_eye * self.eye_radius, eye_faces, eye_uv, BASE_SETTINGS
        )
        self.register_buffer("head_base_scales", head_discs.scales.float(), persistent=False)
        self.register_buffer("eye_base_scales", eye_discs.scales.float(), persistent=False)
        self.num_head_vertices = n_head
        self.num_eye_vertices = n_eye

    def _anchors(self, prefix: str, size: int) -> UVAnchors:
        return UVAnchors(size, *(getattr(self, f"{prefix}_{name}") for name in _ANCHOR_FIELDS))

    @property
    def head_anchors(self) -> UVAnchors:
        """Texel anchors of the face Gaussians on the head UV layout (gaussian_map_size²)."""
        return self._anchors("head", self.head_size)

    @property
    def eye_anchors(self) -> UVAnchors:
        """Texel anchors of one eyeball's Gaussians on the sphere UV layout (eye_map_size²)."""
        return self._anchors("eye", self.eye_size)

    def position_map(self, head_vertices: Tensor | None = None) -> Tensor:
        """UV position map [3, S, S] (S = gaussian_map_size) of head vertices [V_h, 3] (default:
        the template's neutral head): each covered texel holds its anchor's surface point,
        uncovered texels 0. A G_mean for tests and previews; the pipeline's comes from uv_unwrap."""
        vertices = self.head_vertices if head_vertices is None else head_vertices
        anchors = self.head_anchors
        return anchors.scatter(anchor_positions(anchors, vertices, self.head_faces)).permute(2, 0, 1)

    @property
    def num_gaussians(self) -> int:
        """Face anchors + 2 × eyeball anchors."""
        return int(self.head_texel.shape[0]) + 2 * int(self.eye_texel.shape[0])

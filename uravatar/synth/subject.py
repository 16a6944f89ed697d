"""A complete synthetic subject: identity, rig, materials, and the helpers captures share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.rasterizer import rasterize
from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import HeadRig, Identity, Pose, build_rig, landmarks_3d, pose_rig
from uravatar.synth.identities import sample_identity
from uravatar.synth.render_gt import SceneMesh
from uravatar.synth.textures import MaterialMaps, build_material_maps

# Landmarks whose projected depth is within this of the z-buffer count as visible.
LANDMARK_DEPTH_TOLERANCE = 0.004


@dataclass(frozen=True)
class Subject:
    identity: Identity
    rig: HeadRig
    maps: MaterialMaps

    def scene(self, pose: Pose) -> tuple[SceneMesh, np.ndarray]:
        """Posed SceneMesh and its 3D landmarks [NUM_LANDMARKS, 3]."""
        vertices, irises = pose_rig(self.rig, pose)
        mesh = SceneMesh(vertices, self.rig.faces, self.rig.uv, self.rig.face_material, self.rig.weld)
        return mesh, landmarks_3d(self.rig, vertices, irises)


def build_subject(seed: int, preset: ScalePreset) -> Subject:
    identity = sample_identity(seed)
    topology = tpl.build_topology(preset.template_columns, preset.template_rows)
    eyeball = tpl.build_eyeball(preset.eye_segments)
    rig = build_rig(identity, topology, eyeball)
    heights = lambda v: tpl.profile_at(v)[:, 0] * identity.head_scale[1]  # noqa: E731
    maps = build_material_maps(identity, preset.texture_size, preset.eye_texture_size, heights)
    return Subject(identity, rig, maps)


def project_landmarks(
    mesh: SceneMesh, landmarks: np.ndarray, camera: PinholeCamera
) -> tuple[np.ndarray, np.ndarray]:
    """2D landmarks [L, 2] in pixels and visibility [L] (in frame and not occluded)."""
    cam = camera.to(torch.float64)
    frag = rasterize(torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces), cam)
    uv, z = cam.project(torch.as_tensor(landmarks))
    uv, z = uv.numpy(), z.numpy()
    cols, rows = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (cols >= 0) & (cols < camera.width) & (rows >= 0) & (rows < camera.height) & (z > 0)
    depth = frag.depth.numpy()
    visible = np.zeros(len(landmarks), bool)
    # A landmark counts as visible where the subject covers its pixel at (about) its depth.
    hit_depth = depth[rows[inside], cols[inside]]
    visible[inside] = np.isfinite(hit_depth) & (z[inside] <= hit_depth + LANDMARK_DEPTH_TOLERANCE)
    return uv.astype(np.float32), visible


def auto_exposure(linear_rgb: np.ndarray, alpha: np.ndarray, target: float) -> float:
    """Scale that maps the median luminance of covered pixels to `target` (camera metering)."""
    lum = linear_rgb @ np.array([0.2126, 0.7152, 0.0722])
    covered = lum[alpha > 0.5]
    median = float(np.median(covered)) if covered.size else float(np.median(lum))
    return target / max(median, 1e-8)

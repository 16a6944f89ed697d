"""Checks the Gaussian rendering core against the ground-truth renderer on a synthetic head.

Gaussians are laid on the subject's ground-truth mesh (one flat disc per UV texel, see
uravatar.render.surface_gaussians) with ground-truth albedo, shaded by the radiance-transfer
appearance with a pure clamped-cosine transfer (no learned shadowing) and a specular lobe
matched to the GT material, then splatted. The GT renderer adds shadows and subsurface
diffusion the discs do not model, so the two should resemble each other, not match.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.uv_anchors import anchor_positions, build_uv_anchors
from uravatar.headmodel.rig import Pose
from uravatar.render.lighting import DistantLights, project_lights_to_sh
from uravatar.render.radiance_transfer import (
    GaussianAppearance,
    RadianceTransferConfig,
    lambertian_transfer,
    shade_gaussians,
)
from uravatar.render.splatting import SplatSettings, splat
from uravatar.render.surface_gaussians import SurfaceGaussianSettings, gaussians_on_mesh
from uravatar.synth.render_gt import GroundTruthRenderer, Lights, RenderSettings, SceneMesh
from uravatar.synth.subject import Subject

OPACITY = 0.99
MIN_SG_ROUGHNESS = 0.1


@dataclass(frozen=True)
class RelightCheck:
    """gaussian [H, W, 3] and truth [H, W, 3] linear images, mask [H, W] (both cover the
    pixel), masked MAE, and the MAE of a flat-grey baseline with the same mean for scale."""

    gaussian: np.ndarray
    truth: np.ndarray
    mask: np.ndarray
    mae: float
    baseline_mae: float
    gaussians: int


def _texel_values(texture: np.ndarray, size: int, texel: torch.Tensor) -> torch.Tensor:
    """Area-averages a [T, T, C] map to size × size and gathers the anchors' texels."""
    small = cv2.resize(np.ascontiguousarray(texture), (size, size), interpolation=cv2.INTER_AREA)
    small = small.reshape(size * size, -1)
    return torch.as_tensor(small, dtype=torch.float64)[texel]


def _surface_gaussians(
    subject: Subject, mesh: SceneMesh, uv_size: int, eye_uv_size: int
) -> tuple[torch.Tensor, ...]:
    """Gaussians on the GT mesh's skin and eyeballs, one per texel: means, quaternions, scales,
    smooth normals, albedo, roughness and F0 from the subject's material maps."""
    rig = subject.rig
    vertices = torch.as_tensor(mesh.vertices, dtype=torch.float64)
    uv = torch.as_tensor(mesh.uv, dtype=torch.float64)
    # Shade with interpolated vertex normals, as the GT renderer does; the discs keep the
    # orientation of their triangles.
    smooth_normals = torch.as_tensor(mesh.vertex_normals(), dtype=torch.float64)
    n_head = rig.num_head_vertices
    n_eye = rig.eyeball.unit_positions.shape[0]
    parts = [
        (
            torch.as_tensor(rig.topology.faces),
            uv_size,
            subject.maps.albedo,
            subject.maps.roughness,
            subject.maps.specular,
        ),
        (
            torch.as_tensor(rig.eyeball.faces + n_head),
            eye_uv_size,
            subject.maps.eye_albedo,
            subject.maps.eye_roughness,
            subject.maps.eye_specular,
        ),
        (
            torch.as_tensor(rig.eyeball.faces + n_head + n_eye),
            eye_uv_size,
            subject.maps.eye_albedo,
            subject.maps.eye_roughness,
            subject.maps.eye_specular,
        ),
    ]
    means, quats, scales, normals, albedo, rough, f0 = [], [], [], [], [], [], []
    for faces, size, alb, rgh, spec in parts:
        anchors = build_uv_anchors(uv, faces, size)
        g = gaussians_on_mesh(anchors, vertices, faces, uv, SurfaceGaussianSettings())
        means.append(g.means)
        quats.append(g.quats)
        scales.append(g.scales)
        normals.append(
            torch.nn.functional.normalize(anchor_positions(anchors, smooth_normals, faces), dim=-1)
        )
        albedo.append(_texel_values(alb, size, anchors.texel))
        rough.append(_texel_values(rgh, size, anchors.texel)[:, 0])
        f0.append(_texel_values(spec, size, anchors.texel)[:, 0])
    means, quats, scales, normals = (torch.cat(x) for x in (means, quats, scales, normals))
    albedo, rough, f0 = torch.cat(albedo), torch.cat(rough), torch.cat(f0)
    return means, quats, scales, normals, albedo, rough, f0


def relight_check(
    subject: Subject,
    camera: PinholeCamera,
    light_direction: np.ndarray,
    irradiance: float,
    uv_size: int,
    eye_uv_size: int,
) -> RelightCheck:
    mesh, _ = subject.scene(Pose.neutral())
    means, quats, scales, normals, albedo, rough, f0 = _surface_gaussians(subject, mesh, uv_size, eye_uv_size)

    config = RadianceTransferConfig()
    color, mono = lambertian_transfer(normals, config)
    # GGX roughness r has lobe width ≈ α = r² (radians); its mirror peak is F0 / (4π α²).
    alpha_ggx = (rough**2).clamp_min(MIN_SG_ROUGHNESS)
    appearance = GaussianAppearance(
        albedo,
        color,
        mono,
        torch.zeros_like(normals),
        alpha_ggx,
        (f0 / (4.0 * np.pi * alpha_ggx**2)).clamp(0.0, 1.0),
    )
    direction = torch.as_tensor(light_direction / np.linalg.norm(light_direction), dtype=torch.float64)[None]
    lights = DistantLights(direction, torch.full((1, 3), float(irradiance), dtype=torch.float64))
    cam = camera.to(torch.float64)
    shaded = shade_gaussians(
        appearance, means, normals, cam.center, lights, project_lights_to_sh(lights, config.sh_degree)
    )
    with torch.no_grad():
        out = splat(
            means,
            quats,
            scales,
            torch.full((means.shape[0],), OPACITY, dtype=torch.float64),
            shaded.total.detach(),
            [cam],
            settings=SplatSettings(backend="torch"),
        )
    gaussian = out.features[0].numpy()
    g_alpha = out.alpha[0].numpy()

    renderer = GroundTruthRenderer(subject.maps, RenderSettings(supersample=1, shadow_map_size=512))
    truth = renderer.render(
        renderer.light(mesh, Lights("directional", direction.numpy(), np.full((1, 3), irradiance))), camera
    )
    mask = (truth.alpha > 0.99) & (g_alpha > 0.99)
    mae = float(np.abs(gaussian - truth.rgb)[mask].mean())
    baseline = float(np.abs(truth.rgb[mask] - truth.rgb[mask].mean()).mean())
    return RelightCheck(gaussian, truth.rgb, mask, mae, baseline, int(means.shape[0]))

"""Render the prior's Gaussians with the rendering core: shade (Eqs. (2)–(4)) then splat.

Each batch element was decoded for its own camera (D_fv, D_ea and D_ev take the view direction),
so ``render_prior`` takes one camera per batch element and renders element b with camera b.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.model.assembly import PriorGaussians
from uravatar.render.lighting import DistantLights
from uravatar.render.prefiltered_environment import PrefilteredEnvironment
from uravatar.render.radiance_transfer import shade_gaussians
from uravatar.render.splatting import SplatSettings, splat

Lighting = DistantLights | PrefilteredEnvironment


@dataclass
class PriorRender:
    """Rendered batch.

    Fields:
        image: [B, H, W, 3] linear radiance (plus (1 − alpha) · background).
        alpha: [B, H, W] accumulated opacity.
        depth: [B, H, W] alpha-weighted camera depth (``SplatOutput.depth``).
        diffuse: [B, N, 3] per-Gaussian diffuse colour c_diffuse (Eq. (2), unclamped; for L_neg).
        specular: [B, N, 3] per-Gaussian specular colour (Eq. (3)).
    """

    image: Tensor
    alpha: Tensor
    depth: Tensor
    diffuse: Tensor
    specular: Tensor


def render_prior(
    gaussians: PriorGaussians,
    cameras: Sequence[PinholeCamera],
    lighting: Lighting | Sequence[Lighting],
    background: Tensor | None = None,
    settings: SplatSettings | None = None,
) -> PriorRender:
    """Shade the Gaussians under distant lighting and splat them (URAvatar Sec. 3.1).

    Args:
        gaussians: ``PriorOutput.gaussians`` ([B, N, ...], head frame).
        cameras: B cameras (head frame), equal image sizes; camera b renders element b.
        lighting: ``DistantLights`` (exact point-light specular) or a ``PrefilteredEnvironment``,
            one for the batch or one per element (head frame).
        background: [3] colour behind the avatar; None for black.
        settings: splatting settings.

    Returns:
        ``PriorRender``. Colours are clamped at 0 before splatting (as RGCA); the returned
        diffuse term is not, so the negative-colour regulariser sees it.
    """
    batch = gaussians.means.shape[0]
    if len(cameras) != batch:
        raise ValueError(f"render_prior needs one camera per batch element ({batch}), got {len(cameras)}")
    lights = list(lighting) if isinstance(lighting, Sequence) else [lighting] * batch
    images, alphas, depths, diffuse, specular = [], [], [], [], []
    for b, camera in enumerate(cameras):
        means = gaussians.means[b]
        cam = camera.to(dtype=means.dtype, device=means.device)
        shaded = shade_gaussians(
            gaussians.appearance(b), means, gaussians.mesh_normals[b], cam.center, lights[b]
        )
        colour = shaded.diffuse.clamp_min(0.0) + shaded.specular
        out = splat(
            means,
            gaussians.quats[b],
            gaussians.scales[b],
            gaussians.opacities[b],
            colour,
            [cam],
            background,
            settings,
        )
        images.append(out.features[0])
        alphas.append(out.alpha[0])
        depths.append(out.depth[0])
        diffuse.append(shaded.diffuse)
        specular.append(shaded.specular)
    return PriorRender(*(torch.stack(x) for x in (images, alphas, depths, diffuse, specular)))

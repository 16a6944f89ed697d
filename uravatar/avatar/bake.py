"""Bake one state of the avatar into a standard 3DGS PLY (Kerbl et al. 2023) that any 3DGS
viewer opens.

URAvatar's Gaussians are relightable: their colour comes from the learnt radiance transfer and
specular lobes under a given environment and view (Eqs. (2)–(4)). A standard PLY has no such
appearance model, so we fix everything: expression, gaze, neck, environment and view, shade
every Gaussian exactly as ``uravatar.model.render.render_prior`` does (diffuse clamped at 0, plus
specular) and store that colour as degree-0 SH (f_dc). Splatting the baked PLY from the baked
view therefore reproduces the avatar's own render up to float32 storage of the file; from other
views it shows the baked (view-frozen) shading.

Colours are linear radiance (``colour_space="linear"``, what our renders and the round-trip
check use) or sRGB-encoded per Gaussian (``"srgb"``, for viewers that show f_dc as display
values, as 3DGS captures trained on sRGB photos do). Viewers clamp SH_C0 · f_dc + 0.5 at 0, as
``render_ply`` does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from uravatar.avatar.avatar import Avatar
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.color import linear_to_srgb
from uravatar.io.ply import GaussianPly, read_gaussian_ply, rgb_to_sh_dc, sh_dc_to_rgb, write_gaussian_ply
from uravatar.model.render import Lighting
from uravatar.render.radiance_transfer import shade_gaussians
from uravatar.render.splatting import SplatOutput, SplatSettings, splat

COLOUR_SPACES = ("linear", "srgb")


@dataclass
class BakedGaussians:
    """One avatar state with its appearance frozen to colours, float32 tensors.

    Fields:
        means: [N, 3] centres (body frame, metres).
        quats: [N, 4] unit rotations (w, x, y, z).
        scales: [N, 3] standard deviations (metres).
        opacities: [N] in (0, 1).
        colours: [N, 3] linear radiance toward the baked view, ≥ 0.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colours: Tensor

    @property
    def count(self) -> int:
        return int(self.means.shape[0])


@torch.no_grad()
def bake_gaussians(
    avatar: Avatar,
    z: Tensor,
    gaze: Tensor,
    neck: Tensor,
    camera: PinholeCamera,
    lighting: Lighting | None = None,
) -> BakedGaussians:
    """Decode the avatar for (z [D], gaze [2, 3], neck [3]) seen from ``camera`` and shade each
    Gaussian under ``lighting`` (body frame; default the fitted lights), as ``Avatar.render``."""
    gaussians = avatar.decode(z, gaze, neck, camera)
    light = avatar.fitted_environment() if lighting is None else lighting
    means = gaussians.means[0]
    centre = camera.to(dtype=means.dtype).center
    shaded = shade_gaussians(gaussians.appearance(0), means, gaussians.mesh_normals[0], centre, light)
    colours = shaded.diffuse.clamp_min(0.0) + shaded.specular  # render_prior's colour
    return BakedGaussians(means, gaussians.quats[0], gaussians.scales[0], gaussians.opacities[0], colours)


def write_baked_ply(path: Path, baked: BakedGaussians, colour_space: str = "linear") -> Path:
    """Write baked Gaussians as a degree-0 3DGS PLY (``uravatar.io.ply``), atomically.

    ``colour_space``: "linear" stores the radiance as is; "srgb" stores its sRGB encoding
    (clipped to [0, 1]) for display-referred viewers.
    """
    if colour_space not in COLOUR_SPACES:
        raise ValueError(f"colour_space must be one of {COLOUR_SPACES}, got {colour_space!r}")
    colours = baked.colours.detach().cpu().numpy().astype(np.float64)
    if colour_space == "srgb":
        colours = linear_to_srgb(np.clip(colours, 0.0, 1.0))
    return write_gaussian_ply(
        path, baked.means, baked.quats, baked.scales, baked.opacities, rgb_to_sh_dc(colours)
    )


def render_ply(
    ply: GaussianPly,
    camera: PinholeCamera,
    background: Tensor | None = None,
    settings: SplatSettings | None = None,
) -> SplatOutput:
    """Splat a degree-0 3DGS PLY with our splatter (batch of one camera), colour
    max(SH_C0 · f_dc + 0.5, 0) as 3DGS viewers clamp it."""
    if ply.sh_degree != 0:
        raise ValueError(
            f"render_ply renders degree-0 PLYs (view-independent colour); this one has degree {ply.sh_degree}"
        )
    as_tensor = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    colours = sh_dc_to_rgb(as_tensor(ply.sh_dc)).clamp_min(0.0)
    return splat(
        as_tensor(ply.means),
        as_tensor(ply.quats),
        as_tensor(ply.scales),
        as_tensor(ply.opacities),
        colours,
        [camera.to(dtype=torch.float32)],
        background,
        settings,
    )


def baked_ply_error(
    avatar: Avatar,
    path: Path,
    z: Tensor,
    gaze: Tensor,
    neck: Tensor,
    camera: PinholeCamera,
    lighting: Lighting | None = None,
) -> float:
    """Max |render_ply(the linear PLY at ``path``) − avatar.render| over pixels and channels for the
    state and view it was baked for: the check that the file is the avatar (float32 storage
    alone leaves ~1e-6)."""
    expected = avatar.render(z, gaze, neck, camera, lighting).image
    got = render_ply(read_gaussian_ply(path), camera).features[0]
    return float((got - expected).abs().max())


__all__ = [
    "COLOUR_SPACES",
    "baked_ply_error",
    "BakedGaussians",
    "bake_gaussians",
    "render_ply",
    "write_baked_ply",
]

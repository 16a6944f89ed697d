"""Learnable radiance transfer appearance of relightable Gaussians (RGCA; URAvatar Sec. 3.1).

Each Gaussian k carries (decoded per frame by the avatar network):
  * albedo ρ_k [3] and a radiance-transfer vector d_k over the SH basis up to degree n: the first
    bands 0..``color_degree`` have one coefficient per RGB channel (colour bleeding, subsurface
    scattering tint), the remaining bands one monochrome coefficient shared by the channels;
  * a normal offset δn_k, a specular roughness σ_k and a view-dependent specular visibility v_k.

Diffuse, URAvatar Eq. (2) (after RGCA Sec. 3):  c_diffuse = ρ ⊙ Σ_i L_i ⊙ d_i,
with L_i the SH coefficients of the distant lighting (``uravatar.render.lighting``).

Specular, URAvatar Eq. (3)–(4) (after RGCA Sec. 3):
  c_spec = v(ω_o) ∫ L(ω) G_s(ω; a, σ) dω,   a = 2(ω_o·n) n − ω_o,   n = normalize(n_mesh + δn),
with ω_o the unit direction from the Gaussian to the camera and G_s the spherical Gaussian of
``uravatar.render.lighting`` (G = exp(−(1 − ω·a)/σ²)). For distant point lights the integral is
the exact sum Σ_k I_k G_s(ω_k; a, σ); for environment maps it is looked up in a pre-filtered
environment (``prefilter_environment``).

Everything is torch and differentiable with autograd.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from uravatar.render.lighting import (
    DistantLights,
    project_lights_to_sh,
    sg_point_lights,
    sg_sharpness_from_roughness,
)
from uravatar.render.prefiltered_environment import PrefilteredEnvironment, prefiltered_lookup
from uravatar.render.sh import MAX_SH_DEGREE, lambert_zonal, sh_basis, sh_count

_NORMALIZE_EPS = 1e-12  # guards normalize() against zero vectors without biasing unit ones


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class RadianceTransferConfig:
    """Layout of the per-Gaussian radiance-transfer vector (URAvatar Sec. 3.1, after RGCA).

    Fields:
        sh_degree: 8. Highest SH band of the transfer and lighting, (8+1)² = 81 coefficients,
            as in RGCA/URAvatar: high enough for sharp self-shadowing from point lights.
        color_degree: 3. Bands 0..3 ((3+1)² = 16 coefficients) get per-channel (RGB) transfer,
            the remaining 81 − 16 = 65 are monochrome: colour effects of skin (subsurface
            scattering, bleeding) are low-frequency, so RGCA spends colour only there.
    """

    sh_degree: int = 8
    color_degree: int = 3

    def __post_init__(self) -> None:
        if not 0 <= self.sh_degree <= MAX_SH_DEGREE:
            raise ValueError(f"sh_degree must be in 0..{MAX_SH_DEGREE}, got {self.sh_degree}")
        if not 0 <= self.color_degree <= self.sh_degree:
            raise ValueError(
                f"color_degree must be in 0..sh_degree={self.sh_degree}, got {self.color_degree}"
            )

    @property
    def num_coefficients(self) -> int:
        """(sh_degree + 1)²."""
        return sh_count(self.sh_degree)

    @property
    def num_color(self) -> int:
        """Per-channel coefficients: (color_degree + 1)²."""
        return sh_count(self.color_degree)

    @property
    def num_mono(self) -> int:
        """Monochrome coefficients: num_coefficients − num_color."""
        return self.num_coefficients - self.num_color


# --------------------------------------------------------------------------- small helpers


def normalize(vectors: torch.Tensor) -> torch.Tensor:
    """[..., 3] → unit [..., 3] (zero vectors stay ~0 instead of NaN)."""
    return vectors / torch.sqrt((vectors * vectors).sum(-1, keepdim=True) + _NORMALIZE_EPS)


def view_directions(means: torch.Tensor, camera_center: torch.Tensor) -> torch.Tensor:
    """ω_o [N, 3]: unit directions from Gaussian centres [N, 3] to the camera centre [3]."""
    return normalize(camera_center.reshape(1, 3).to(means) - means)


def specular_normals(mesh_normals: torch.Tensor, normal_offsets: torch.Tensor) -> torch.Tensor:
    """n = normalize(n_mesh + δn) [N, 3], URAvatar Eq. (4): the decoder refines mesh normals."""
    return normalize(mesh_normals + normal_offsets)


def reflect(view_dirs: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Mirror direction a = 2(ω_o·n) n − ω_o [N, 3] of unit ω_o about unit n (URAvatar Eq. (4))."""
    return 2.0 * (view_dirs * normals).sum(-1, keepdim=True) * normals - view_dirs


def _per_gaussian_column(values: torch.Tensor, count: int) -> torch.Tensor:
    """[N], [N, 1] or [N, 3] → [N, 1|3] for broadcasting against [N, 3] radiance."""
    return values.reshape(count, -1)


# --------------------------------------------------------------------------- diffuse


def diffuse_radiance(
    albedo: torch.Tensor,
    transfer_color: torch.Tensor,
    transfer_mono: torch.Tensor,
    light_sh: torch.Tensor,
) -> torch.Tensor:
    """c_diffuse = ρ ⊙ Σ_i L_i ⊙ d_i, URAvatar Eq. (2), Sec. 3.1: diffuse radiance transfer.

    Args:
        albedo: [N, 3] ρ.
        transfer_color: [N, C, 3] per-channel transfer d_i for the first C = (color_degree+1)²
            coefficients.
        transfer_mono: [N, M] monochrome transfer for the remaining coefficients, shared by RGB.
        light_sh: [C + M, 3] SH coefficients of the lighting (C + M = (n+1)²).

    Returns:
        [N, 3] diffuse outgoing radiance.
    """
    num_color, num_mono = transfer_color.shape[1], transfer_mono.shape[1]
    if num_color + num_mono != light_sh.shape[0]:
        raise ValueError(
            f"transfer has {num_color} colour + {num_mono} mono coefficients but the lighting has "
            f"{light_sh.shape[0]}"
        )
    colour_part = torch.einsum("nci,ci->ni", transfer_color, light_sh[:num_color])
    mono_part = transfer_mono @ light_sh[num_color:]
    return albedo * (colour_part + mono_part)


def lambertian_transfer(
    normals: torch.Tensor, config: RadianceTransferConfig = RadianceTransferConfig()
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unshadowed Lambertian transfer d_i = Â_l/π · Y_i(n) (the SH of max(0, n·ω)/π).

    With this transfer ``diffuse_radiance`` is ρ/π · E(n), Lambertian shading up to the SH band
    limit (Ramamoorthi & Hanrahan 2001); a natural initialisation / reference for the learnt d.

    Args:
        normals: [N, 3] unit normals.

    Returns:
        (transfer_color [N, num_color, 3], transfer_mono [N, num_mono]).
    """
    zonal = lambert_zonal(config.sh_degree, per_coefficient=True, dtype=normals.dtype).to(normals.device)
    transfer = sh_basis(normals, config.sh_degree) * zonal / math.pi  # [N, (n+1)²]
    colour = transfer[:, : config.num_color, None].expand(-1, -1, 3)
    return colour, transfer[:, config.num_color :]


# --------------------------------------------------------------------------- prefiltered environments


# --------------------------------------------------------------------------- specular


def specular_radiance_point_lights(
    lights: DistantLights,
    view_dirs: torch.Tensor,
    normals: torch.Tensor,
    roughness: torch.Tensor,
    visibility: torch.Tensor,
) -> torch.Tensor:
    """c_spec = v Σ_k I_k G_s(ω_k; a, σ), URAvatar Eq. (3) in closed form for distant lights.

    Args:
        view_dirs: [N, 3] unit ω_o (Gaussian → camera).
        normals: [N, 3] unit specular normals n (already including δn).
        roughness: [N] σ (radians).
        visibility: [N] (or [N, 1] / [N, 3]) specular visibility v(ω_o).

    Returns:
        [N, 3] specular radiance.
    """
    axes = reflect(view_dirs, normals)
    sharpness = sg_sharpness_from_roughness(roughness.reshape(-1))
    integral = sg_point_lights(lights.to(device=axes.device, dtype=axes.dtype), axes, sharpness)
    return _per_gaussian_column(visibility, axes.shape[0]) * integral


def specular_radiance_prefiltered(
    prefiltered: PrefilteredEnvironment,
    view_dirs: torch.Tensor,
    normals: torch.Tensor,
    roughness: torch.Tensor,
    visibility: torch.Tensor,
) -> torch.Tensor:
    """c_spec = v ∫ L G_s(·; a, σ) dω, URAvatar Eq. (3) via ``prefiltered_lookup`` (env maps).

    Arguments and result as ``specular_radiance_point_lights``.
    """
    axes = reflect(view_dirs, normals)
    return _per_gaussian_column(visibility, axes.shape[0]) * prefiltered_lookup(prefiltered, axes, roughness)


# --------------------------------------------------------------------------- full shading


@dataclass(frozen=True)
class GaussianAppearance:
    """Per-Gaussian appearance parameters (decoder outputs, URAvatar Sec. 3.1).

    Fields:
        albedo: [N, 3] diffuse albedo ρ.
        transfer_color: [N, num_color, 3] per-channel radiance transfer.
        transfer_mono: [N, num_mono] monochrome radiance transfer.
        normal_offset: [N, 3] δn added to the mesh normal before normalisation.
        roughness: [N] specular lobe roughness σ (radians).
        visibility: [N] specular visibility v(ω_o) (or [N, 1] / [N, 3]).
    """

    albedo: torch.Tensor
    transfer_color: torch.Tensor
    transfer_mono: torch.Tensor
    normal_offset: torch.Tensor
    roughness: torch.Tensor
    visibility: torch.Tensor


@dataclass(frozen=True)
class AppearanceOutput:
    """Shaded colour of each Gaussian.

    Fields:
        diffuse: [N, 3] c_diffuse (Eq. 2).
        specular: [N, 3] c_spec (Eq. 3).
        total: [N, 3] diffuse + specular.
    """

    diffuse: torch.Tensor
    specular: torch.Tensor
    total: torch.Tensor


def shade_gaussians(
    appearance: GaussianAppearance,
    means: torch.Tensor,
    mesh_normals: torch.Tensor,
    camera_center: torch.Tensor,
    lighting: DistantLights | PrefilteredEnvironment,
    light_sh: torch.Tensor | None = None,
) -> AppearanceOutput:
    """Diffuse + specular colour of every Gaussian under distant lighting (URAvatar Eq. (2)–(4)).

    Args:
        appearance: per-Gaussian parameters.
        means: [N, 3] Gaussian centres (same frame as the lights and camera).
        mesh_normals: [N, 3] unit normals of the tracked mesh at the Gaussians.
        camera_center: [3] camera position.
        lighting: point lights (exact specular) or a prefiltered environment.
        light_sh: [(n+1)², 3] lighting SH for the diffuse term; default from ``lighting``
            (projected lights, or the environment's stored SH truncated to the transfer's size).

    Returns:
        ``AppearanceOutput`` of [N, 3] tensors.
    """
    num_coefficients = appearance.transfer_color.shape[1] + appearance.transfer_mono.shape[1]
    if light_sh is None:
        degree = math.isqrt(num_coefficients) - 1
        if isinstance(lighting, DistantLights):
            light_sh = project_lights_to_sh(lighting.to(device=means.device, dtype=means.dtype), degree)
        else:
            if lighting.sh.shape[0] < num_coefficients:
                raise ValueError(
                    f"prefiltered environment stores {lighting.sh.shape[0]} SH coefficients, transfer needs {num_coefficients}"
                )
            light_sh = lighting.sh[:num_coefficients].to(means)
    diffuse = diffuse_radiance(
        appearance.albedo, appearance.transfer_color, appearance.transfer_mono, light_sh
    )
    view_dirs = view_directions(means, camera_center)
    normals = specular_normals(mesh_normals, appearance.normal_offset)
    if isinstance(lighting, DistantLights):
        specular = specular_radiance_point_lights(
            lighting, view_dirs, normals, appearance.roughness, appearance.visibility
        )
    else:
        specular = specular_radiance_prefiltered(
            lighting, view_dirs, normals, appearance.roughness, appearance.visibility
        )
    return AppearanceOutput(diffuse=diffuse, specular=specular, total=diffuse + specular)

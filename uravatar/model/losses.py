"""Training losses of the universal prior (URAvatar Eq. (14), Sec. 3.2.7).

    L = L_rec + L_reg + λ_kl L_kl
    L_rec = λ_l1 L1(I, Î) + λ_ssim (1 − SSIM(I, Î)) + λ_geo L2(t̂, tracked mesh)
    L_reg = λ_scale L_scale + λ_neg L_neg + λ_eye_scale L_eye_scale + λ_eye_opacity L_eye_opacity
            + λ_eye_visibility L_eye_visibility

URAvatar gives the terms and λ_geo = 0.1 and defers every other weight and form to RGCA. The
defaults below come from RGCA's released training configuration (goliath, config/rgca_example.yml
and ca_code/loss): rgb_l1 10, rgb_ssim 0.2, kl 2e-3, bound_primscale 1e-2 with bounds 0.1–20 mm,
negcolor 1e-2. RGCA's data are in millimetres, so lengths here are converted with
``length_unit`` = 1 mm before the geometry and scale terms. The eye regularisers' forms and
weights are not given in either source we have; ours (documented at each function) are our choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class LossWeights:
    """Weights and constants of the prior's loss.

    Fields:
        l1: 10.0. Image L1 (RGCA rgb_l1).
        ssim: 0.2. Image 1 − SSIM (RGCA rgb_ssim).
        geometry: 0.1. L2 of guide-mesh vertices to the tracked mesh in length_unit² (URAvatar
            Sec. 3.2.7: "the relative weight of 0.1").
        kl: 2e-3. KL of the expression code (RGCA kl).
        scale: 1e-2. Gaussian scale bounds (RGCA bound_primscale).
        negative_color: 1e-2. Negative diffuse colour (RGCA negcolor).
        eye_scale: 1e-2. Eye Gaussians larger than eye_max_scale (ours).
        eye_opacity: 1e-2. Eye Gaussians not opaque (ours).
        eye_visibility: 1e-3. Eye specular visibility below 1 (ours).
        length_unit: 1e-3 m. Lengths are measured in this unit (mm, as RGCA's data) in the
            geometry and scale terms.
        min_scale: 0.1 (length units). Below it L_scale = 1/s (RGCA).
        max_scale: 20.0 (length units). Above it L_scale = (s − max)² (RGCA).
        eye_max_scale: 1.0 (length units). Eye Gaussians above it pay (s − max)²: they must
            stay sharp enough to carry a glint on a 12 mm eyeball.
        ssim_window: 11. Gaussian SSIM window (pixels), σ = ssim_sigma (Wang et al. 2004; RGCA).
        ssim_sigma: 1.5.
    """

    l1: float = 10.0
    ssim: float = 0.2
    geometry: float = 0.1
    kl: float = 2e-3
    scale: float = 1e-2
    negative_color: float = 1e-2
    eye_scale: float = 1e-2
    eye_opacity: float = 1e-2
    eye_visibility: float = 1e-3
    length_unit: float = 1e-3
    min_scale: float = 0.1
    max_scale: float = 20.0
    eye_max_scale: float = 1.0
    ssim_window: int = 11
    ssim_sigma: float = 1.5


SSIM_C1 = 0.01**2  # (K1 L)² with K1 = 0.01, dynamic range L = 1 (Wang et al. 2004)
SSIM_C2 = 0.03**2  # (K2 L)² with K2 = 0.03
_SCALE_FLOOR = 1e-7  # guards 1/s of RGCA's scale bound


# --------------------------------------------------------------------------- image terms


def _masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of values [B, H, W, C] over pixels where mask [B, H, W] (weights) is set."""
    if mask is None:
        return values.mean()
    weights = mask[..., None].to(values).expand_as(values)
    return (values * weights).sum() / weights.sum().clamp_min(1.0)


def l1_loss(image: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean |I − Î| of images [B, H, W, C] (optionally weighted by mask [B, H, W])."""
    return _masked_mean((image - target).abs(), mask)


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    offsets = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    weights = torch.exp(-(offsets**2) / (2 * sigma**2))
    return weights / weights.sum()


def ssim_statistics(
    image: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Local means μ_x, μ_y, variances σ_x², σ_y² and covariance σ_xy [B, C, H, W] of images
    [B, H, W, C] under SSIM's separable Gaussian window (borders replicate-padded)."""
    x = image.permute(0, 3, 1, 2)
    y = target.permute(0, 3, 1, 2)
    channels = x.shape[1]
    kernel = _gaussian_window(window, sigma, x.dtype, x.device)
    pad = window // 2

    def blur(t: Tensor) -> Tensor:
        t = F.pad(t, (pad, pad, pad, pad), mode="replicate")
        t = F.conv2d(t, kernel.view(1, 1, 1, -1).expand(channels, 1, 1, window), groups=channels)
        return F.conv2d(t, kernel.view(1, 1, -1, 1).expand(channels, 1, window, 1), groups=channels)

    mu_x, mu_y = blur(x), blur(y)
    return mu_x, mu_y, blur(x * x) - mu_x**2, blur(y * y) - mu_y**2, blur(x * y) - mu_x * mu_y


def ssim_map(image: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Per-pixel SSIM [B, H, W, C] of images [B, H, W, C] (Wang et al. 2004).

    Local means, variances and covariance use a separable Gaussian window; borders are
    replicate-padded, so a constant image has constant statistics everywhere. For constant
    images a, b it equals (2ab + C1) / (a² + b² + C1) exactly.
    """
    mu_x, mu_y, var_x, var_y, cov = ssim_statistics(image, target, window, sigma)
    value = ((2 * mu_x * mu_y + SSIM_C1) * (2 * cov + SSIM_C2)) / (
        (mu_x**2 + mu_y**2 + SSIM_C1) * (var_x + var_y + SSIM_C2)
    )
    return value.permute(0, 2, 3, 1)


def ssim_loss(
    image: Tensor, target: Tensor, mask: Tensor | None = None, window: int = 11, sigma: float = 1.5
) -> Tensor:
    """1 − mean SSIM of images [B, H, W, C] (mean over mask [B, H, W] when given, as RGCA)."""
    return 1.0 - _masked_mean(ssim_map(image, target, window, sigma), mask)


# --------------------------------------------------------------------------- geometry and latent


def geometry_loss(vertices: Tensor, tracked: Tensor, length_unit: float = 1e-3) -> Tensor:
    """Mean squared distance (in length_unit², per coordinate) of guide vertices [B, V, 3] to
    the tracked mesh [B, V, 3] (URAvatar Sec. 3.2.5: the HRGeo supervision of t̂)."""
    return ((vertices - tracked) / length_unit).pow(2).mean()


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(μ, σ²) ‖ N(0, 1)) averaged over batch and entries: −½ mean(1 + log σ² − μ² − σ²)."""
    return -0.5 * torch.mean(1.0 + logvar - mu**2 - torch.exp(logvar))


# --------------------------------------------------------------------------- regularisers


def scale_bound_loss(scales: Tensor, min_scale: float, max_scale: float) -> Tensor:
    """RGCA's bound on Gaussian scales (in length units): mean of 1/s below min, (s − max)² above, else 0."""
    small = 1.0 / scales.clamp_min(_SCALE_FLOOR)
    large = (scales - max_scale) ** 2
    return torch.where(
        scales < min_scale, small, torch.where(scales > max_scale, large, torch.zeros_like(scales))
    ).mean()


def total_variation(texture: Tensor) -> Tensor:
    """Mean absolute difference of neighbouring texels of [..., H, W] maps, along each axis, summed."""
    return (texture[..., 1:, :] - texture[..., :-1, :]).abs().mean() + (
        texture[..., :, 1:] - texture[..., :, :-1]
    ).abs().mean()


def negative_color_loss(diffuse: Tensor) -> Tensor:
    """Mean of min(c, 0)² over diffuse colours [..., 3] (RGCA negcolor)."""
    return diffuse.clamp_max(0.0).pow(2).mean()


def eye_scale_loss(scales: Tensor, max_scale: float) -> Tensor:
    """Mean of max(s − max, 0)² over eye Gaussian scales (length units) (ours)."""
    return F.relu(scales - max_scale).pow(2).mean()


def eye_opacity_loss(opacities: Tensor) -> Tensor:
    """Mean (1 − o)² of eye Gaussians: the eyeball is a closed opaque surface (ours)."""
    return (1.0 - opacities).pow(2).mean()


def eye_visibility_loss(visibility: Tensor) -> Tensor:
    """Mean (1 − v)² of eye Gaussians: keeps the cornea's glints from being explained away
    by a vanishing visibility (the failure URAvatar's unified D_ev addresses; ours)."""
    return (1.0 - visibility).pow(2).mean()


# --------------------------------------------------------------------------- total


@dataclass
class LossTerms:
    """Unweighted terms and the weighted total (all scalars). Fields: l1, ssim, geometry, kl,
    scale, negative_color, eye_scale, eye_opacity, eye_visibility, total."""

    l1: Tensor
    ssim: Tensor
    geometry: Tensor
    kl: Tensor
    scale: Tensor
    negative_color: Tensor
    eye_scale: Tensor
    eye_opacity: Tensor
    eye_visibility: Tensor
    total: Tensor


def prior_loss(
    image: Tensor,
    target: Tensor,
    guide_vertices: Tensor,
    tracked_vertices: Tensor,
    scales: Tensor,
    opacities: Tensor,
    visibility: Tensor,
    is_eye: Tensor,
    diffuse: Tensor,
    mu: Tensor,
    logvar: Tensor,
    weights: LossWeights = LossWeights(),
    mask: Tensor | None = None,
) -> LossTerms:
    """L = L_rec + L_reg + λ_kl L_kl (URAvatar Eq. (14)).

    Args:
        image, target: [B, H, W, 3] rendered and captured images (linear).
        guide_vertices, tracked_vertices: [B, V, 3] guide mesh and tracked mesh (metres).
        scales: [B, N, 3] Gaussian scales (metres); opacities [B, N]; visibility [B, N].
        is_eye: [N] bool, eye Gaussians.
        diffuse: [B, N, 3] diffuse colours c_diffuse (before clamping).
        mu, logvar: [B, D] expression posterior.
        weights: ``LossWeights``.
        mask: optional [B, H, W] pixel weights for the image terms.
    """
    unit = weights.length_unit
    eye_scales = scales[:, is_eye] / unit
    terms = dict(
        l1=l1_loss(image, target, mask),
        ssim=ssim_loss(image, target, mask, weights.ssim_window, weights.ssim_sigma),
        geometry=geometry_loss(guide_vertices, tracked_vertices, unit),
        kl=kl_divergence(mu, logvar),
        scale=scale_bound_loss(scales[:, ~is_eye] / unit, weights.min_scale, weights.max_scale),
        negative_color=negative_color_loss(diffuse),
        eye_scale=eye_scale_loss(eye_scales, weights.eye_max_scale)
        if eye_scales.numel()
        else scales.new_zeros(()),
        eye_opacity=eye_opacity_loss(opacities[:, is_eye]) if bool(is_eye.any()) else scales.new_zeros(()),
        eye_visibility=eye_visibility_loss(visibility[:, is_eye])
        if bool(is_eye.any())
        else scales.new_zeros(()),
    )
    total = sum(getattr(weights, name) * value for name, value in terms.items())
    return LossTerms(**terms, total=total)


__all__ = [
    "LossTerms",
    "LossWeights",
    "eye_opacity_loss",
    "eye_scale_loss",
    "eye_visibility_loss",
    "geometry_loss",
    "kl_divergence",
    "l1_loss",
    "negative_color_loss",
    "prior_loss",
    "scale_bound_loss",
    "ssim_loss",
    "ssim_map",
    "ssim_statistics",
    "total_variation",
]

"""Expression encoder E_exp: a VAE over geometry deltas only (URAvatar Eqs. (5)–(6), Sec. 3.2.2).

    μ, σ = E_exp(ΔG_exp; Φ_exp),   ΔG_exp = G_exp − G_mean,   z = μ + σ · N(0, 1)

Only the position-map difference is encoded (no texture), so studio and phone captures share
the input domain. Downsampling blocks take the map to the latent side (4×4, Fig. 5), where two
1×1 convolutions give μ and log σ² as latent maps, flattened to z ∈ R^{latent_dim} (256).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from uravatar.model.blocks import DownBlock, resize_map
from uravatar.model.config import ModelConfig


@dataclass
class ExpressionCode:
    """Fields: mu [B, D] μ; logvar [B, D] log σ²; z [B, D] the code used for decoding."""

    mu: Tensor
    logvar: Tensor
    z: Tensor


def reparameterize(
    mu: Tensor,
    logvar: Tensor,
    sample: bool = True,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
) -> Tensor:
    """z = μ + σ ε with σ = exp(½ log σ²), ε ~ N(0, I) (Eq. (6)); z = μ when not sampling.

    Args:
        mu, logvar: [B, D].
        sample: draw ε (training) or return μ (evaluation, driving).
        generator: optional torch generator for ε (reproducible draws).
        noise: optional ε [B, D] itself (e.g. drawn per sample, so data-parallel training draws
            the same ε for a sample whichever process holds it).
    """
    if not sample:
        return mu
    if noise is None:
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
    return mu + torch.exp(0.5 * logvar) * noise


class ExpressionEncoder(nn.Module):
    """E_exp (Eq. (5)): ΔG_exp [B, 3, H, W] → μ, log σ² [B, latent_dim] and z.

    μ and log σ² are multiplied by ``mu_scale`` and ``logvar_scale`` (RGCA's encoder), so an
    untrained encoder starts near the prior N(0, I).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        widths = (3, *config.expression_channels)
        self.downs = nn.Sequential(
            *(DownBlock(widths[k], widths[k + 1], config.leaky_slope) for k in range(len(widths) - 1))
        )
        self.mu_head = nn.Conv2d(widths[-1], config.latent_channels, 1)
        self.logvar_head = nn.Conv2d(widths[-1], config.latent_channels, 1)

    def forward(
        self,
        delta_g: Tensor,
        sample: bool | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> ExpressionCode:
        """Encode ΔG_exp.

        Args:
            delta_g: [B, 3, H, W] position deltas G_exp − G_mean in metres (head UV layout);
                resampled to ``expression_input_size`` if needed.
            sample: reparameterise (True) or use μ (False); default ``self.training``.
            generator: optional generator for the reparameterisation noise.
            noise: optional ε [B, latent_dim] (``reparameterize``).
        """
        features = self.downs(
            resize_map(delta_g, self.config.expression_input_size) * self.config.delta_g_scale
        )
        mu = self.mu_head(features).flatten(1) * self.config.mu_scale
        logvar = self.logvar_head(features).flatten(1) * self.config.logvar_scale
        do_sample = self.training if sample is None else sample
        return ExpressionCode(mu=mu, logvar=logvar, z=reparameterize(mu, logvar, do_sample, generator, noise))

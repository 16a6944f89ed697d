"""Face decoders D_g, D_fi, D_fv of the universal prior (URAvatar Eqs. (7)–(9), Sec. 3.2.3).

Each is a ``ConvDecoder`` (fully connected stem + upsampling blocks) whose every level gets the
identity's untied bias map Θ from E_id. Conditioning vectors:

* D_g  (Eq. (7)): z, gaze e_l, e_r, neck r_n           → guide-mesh position offsets (UV map)
* D_fi (Eq. (8)): z, e_l, e_r, r_n                     → δt, q, s, d^c, d^m, σ per texel
* D_fv (Eq. (9)): z, e_l, e_r, r_n, view direction ω_o → δn, v per texel

Outputs are UV maps [B, C, S, S] with activations applied; they become per-Gaussian values in
``uravatar.model.assembly``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from uravatar.model.blocks import ConvDecoder, split_channels
from uravatar.model.config import ModelConfig

# Roughness σ = max(ROUGHNESS_MIN, ROUGHNESS_UNIT · exp(raw)): RGCA's PrimDecoder parameterisation.
ROUGHNESS_UNIT = 0.1
ROUGHNESS_MIN = 0.01
# softplus(0) = ln 2: scale factors are softplus(raw) / ln 2, so raw = 0 keeps the anchor's base scale.
LN2 = 0.6931471805599453
IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)


def scale_factor(raw: Tensor) -> Tensor:
    """Positive multiplier softplus(raw) / ln 2 of a Gaussian's base scale (1 at raw = 0)."""
    return torch.nn.functional.softplus(raw) / LN2


def roughness(raw: Tensor) -> Tensor:
    """σ = max(0.01, 0.1 · exp(raw)) (RGCA)."""
    return (ROUGHNESS_UNIT * torch.exp(raw)).clamp_min(ROUGHNESS_MIN)


def rotation_offset(raw: Tensor) -> Tensor:
    """[B, 4, H, W] raw → unnormalised quaternion (w, x, y, z) near identity at raw = 0."""
    identity = raw.new_tensor(IDENTITY_QUATERNION).view(1, 4, 1, 1)
    return raw + identity


def head_state(gaze: Tensor, neck: Tensor) -> Tensor:
    """[B, 9] conditioning e_l, e_r, r_n from gaze [B, 2, 3] (unit directions) and neck [B, 3]."""
    return torch.cat([gaze.flatten(1), neck], dim=1)


@dataclass
class GeometryMaps:
    """D_g output. Fields: offsets [B, 3, S_g, S_g] guide-mesh position offsets (metres) from
    G_mean in the head UV layout; eye_centre_offsets [B, 2, 3] (metres) from the template's
    eyeball centres (left, right)."""

    offsets: Tensor
    eye_centre_offsets: Tensor


class GeometryDecoder(nn.Module):
    """D_g (Eq. (7)): z, e_{l,r}, r_n; Θ_g → canonical guide-mesh geometry.

    The guide mesh (head, neck, shoulders, eyeballs) is produced in the canonical frame; the neck
    rotation is applied afterwards by the template's linear blend skinning
    (``uravatar.model.skinning``). The eyeballs' centres come from a linear head on the pooled
    level-0 features, so they too depend on the identity through Θ_g.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.decoder = ConvDecoder(
            config.latent_dim + config.head_state_dim,
            config.decoder_base_size,
            config.geometry_channels,
            3,
            config.leaky_slope,
        )
        self.eye_head = nn.Linear(config.geometry_channels[0], 6)

    @property
    def level_shapes(self) -> tuple[tuple[int, int], ...]:
        return self.decoder.level_shapes

    def forward(self, z: Tensor, gaze: Tensor, neck: Tensor, biases: list[Tensor]) -> GeometryMaps:
        """z [B, D], gaze [B, 2, 3], neck [B, 3] axis-angle, biases Θ_g → ``GeometryMaps``."""
        stem = self.decoder.start(torch.cat([z, head_state(gaze, neck)], dim=1), biases)
        offsets = self.decoder.finish(stem, biases) * self.config.guide_offset_scale
        eyes = self.eye_head(stem.mean(dim=(2, 3))).view(-1, 2, 3) * self.config.guide_offset_scale
        return GeometryMaps(offsets=offsets, eye_centre_offsets=eyes)


@dataclass
class ViewIndependentMaps:
    """D_fi output (Eq. (8)): UV maps [B, C, S, S], C given per field.

    Fields:
        position_offset: C = 3, δt in metres, in the anchor's tangent frame (tangent, bitangent,
            normal), so it follows the skinned guide mesh.
        rotation: C = 4, unnormalised local quaternion q (w, x, y, z) relative to the tangent frame.
        scale_factor: C = 3, positive multiplier of the anchor's base scales.
        transfer_color: C = 3·(c+1)², per-channel transfer d^c (channel = coefficient · 3 + rgb),
            a residual added to the Lambertian transfer.
        transfer_mono: C = (n+1)² − (c+1)², monochrome transfer d^m residual.
        roughness: C = 1, σ (radians).
    """

    position_offset: Tensor
    rotation: Tensor
    scale_factor: Tensor
    transfer_color: Tensor
    transfer_mono: Tensor
    roughness: Tensor


def transfer_channels(config: ModelConfig) -> dict[str, int]:
    """Channel counts of the colour and monochrome transfer (RadianceTransferConfig layout)."""
    return {"transfer_color": 3 * config.transfer.num_color, "transfer_mono": config.transfer.num_mono}


class ViewIndependentDecoder(nn.Module):
    """D_fi (Eq. (8)): z, e_{l,r}, r_n; Θ_fi → {δt, q, s, d^c, d^m, σ} maps."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.channels = {
            "position_offset": 3,
            "rotation": 4,
            "scale_factor": 3,
            **transfer_channels(config),
            "roughness": 1,
        }
        self.decoder = ConvDecoder(
            config.latent_dim + config.head_state_dim,
            config.decoder_base_size,
            config.decoder_channels,
            config.view_independent_channels,
            config.leaky_slope,
        )

    @property
    def level_shapes(self) -> tuple[tuple[int, int], ...]:
        return self.decoder.level_shapes

    def forward(self, z: Tensor, gaze: Tensor, neck: Tensor, biases: list[Tensor]) -> ViewIndependentMaps:
        """z [B, D], gaze [B, 2, 3], neck [B, 3], biases Θ_fi → ``ViewIndependentMaps``."""
        raw = split_channels(
            self.decoder(torch.cat([z, head_state(gaze, neck)], dim=1), biases), self.channels
        )
        scale = self.config.transfer_residual_scale
        return ViewIndependentMaps(
            position_offset=raw["position_offset"] * self.config.gaussian_offset_scale,
            rotation=rotation_offset(raw["rotation"]),
            scale_factor=scale_factor(raw["scale_factor"]),
            transfer_color=raw["transfer_color"] * scale,
            transfer_mono=raw["transfer_mono"] * scale,
            roughness=roughness(raw["roughness"]),
        )


@dataclass
class ViewDependentMaps:
    """D_fv output (Eq. (9)). Fields: normal_offset [B, 3, S, S] δn in the tangent frame;
    visibility [B, 1, S, S] specular visibility v in (0, 1)."""

    normal_offset: Tensor
    visibility: Tensor


class ViewDependentDecoder(nn.Module):
    """D_fv (Eq. (9)): z, e_{l,r}, r_n, ω_o; Θ_fv → {δn, v} maps.

    ω_o is the unit direction from the head centre (the head frame's origin) to the camera.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.decoder = ConvDecoder(
            config.latent_dim + config.head_state_dim + 3,
            config.decoder_base_size,
            config.decoder_channels,
            4,
            config.leaky_slope,
        )

    @property
    def level_shapes(self) -> tuple[tuple[int, int], ...]:
        return self.decoder.level_shapes

    def forward(
        self, z: Tensor, gaze: Tensor, neck: Tensor, view_dir: Tensor, biases: list[Tensor]
    ) -> ViewDependentMaps:
        """z [B, D], gaze [B, 2, 3], neck [B, 3], view_dir [B, 3], biases Θ_fv → ``ViewDependentMaps``."""
        raw = self.decoder(torch.cat([z, head_state(gaze, neck), view_dir], dim=1), biases)
        return ViewDependentMaps(normal_offset=raw[:, :3], visibility=torch.sigmoid(raw[:, 3:]))

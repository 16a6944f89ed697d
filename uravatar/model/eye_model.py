"""Universal relightable explicit eye model (URAvatar Eqs. (10)–(13), Sec. 3.2.4).

    Θ_ei, Θ_ea            = E_eye(T_eye, G_eye; Φ_eye)
    {q, s, o, d^c, d^m, σ} = D_ei(e_{l,r}; Θ_ei, Φ_ei)
    {ρ}                    = D_ea(e_{l,r}, ω_o; Θ_ea, Φ_ea)
    {v}                    = D_ev(e_{l,r}, ω_o; Φ_ev)        ← no identity input

Each eyeball is an explicit sphere of the template, rotated by its gaze; its Gaussians sit on
the sphere's UV texel anchors. E_eye has E_id's architecture (a bias U-Net) and reads crops of
T_mean and G_mean around each eye (``crop_eye_regions``). The two eyes share weights: they are
folded into the batch, and each decoder's conditioning holds both gaze vectors plus a one-hot
flag saying which eye it decodes. The unified specular visibility decoder D_ev has no identity
bias maps (its untied biases are its own parameters), so every identity gets the same eye glint
model, which is what keeps glints after phone fine-tuning.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uravatar.model.blocks import ConvDecoder, resize_map, split_channels
from uravatar.model.config import ModelConfig
from uravatar.model.decoders import rotation_offset, roughness, scale_factor, transfer_channels
from uravatar.model.identity_encoder import TEXTURE_CENTRE
from uravatar.model.unet import BiasPyramidEncoder

NUM_EYES = 2  # left (+x, index 0), right (index 1)
EYE_CONDITION_DIM = 3 * NUM_EYES + NUM_EYES  # both gaze vectors and the eye's one-hot flag


def crop_eye_regions(maps: Tensor, boxes: Tensor, size: int) -> Tensor:
    """Bilinear crops of UV maps [B, C, H, W] over UV boxes [2, 4] (u0, v0, u1, v1) → [B, 2, C, size, size].

    Output texel (i, j) samples uv = (u0 + (j + ½)/size · (u1 − u0), v0 + (i + ½)/size · (v1 − v0)).
    """
    steps = (torch.arange(size, dtype=maps.dtype, device=maps.device) + 0.5) / size
    boxes = boxes.to(maps)
    crops = []
    for u0, v0, u1, v1 in boxes:
        u = u0 + steps * (u1 - u0)
        v = v0 + steps * (v1 - v0)
        grid = torch.stack(
            torch.meshgrid(2 * u - 1, 2 * v - 1, indexing="xy"), dim=-1
        )  # [size, size, 2] (x=u, y=v)
        grid = grid.unsqueeze(0).expand(maps.shape[0], -1, -1, -1)
        crops.append(F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False))
    return torch.stack(crops, dim=1)


def eye_conditions(gaze: Tensor) -> Tensor:
    """[B·2, 8] per-eye conditioning (e_l, e_r, one-hot eye) from gaze [B, 2, 3]; eye-major in batch order."""
    batch = gaze.shape[0]
    flags = torch.eye(NUM_EYES, dtype=gaze.dtype, device=gaze.device)
    both = gaze.flatten(1).unsqueeze(1).expand(batch, NUM_EYES, -1)
    return torch.cat([both, flags.unsqueeze(0).expand(batch, -1, -1)], dim=-1).reshape(batch * NUM_EYES, -1)


def _per_eye(view_dir: Tensor) -> Tensor:
    """[B, 3] → [B·2, 3] (the same direction for both eyes)."""
    return view_dir.repeat_interleave(NUM_EYES, dim=0)


def _unfold(maps: Tensor) -> Tensor:
    """[B·2, C, S, S] → [B, 2, C, S, S]."""
    return maps.view(-1, NUM_EYES, *maps.shape[1:])


@dataclass
class EyeMaps:
    """Eye decoder outputs: UV maps [B, 2, C, S_e, S_e] (eye 0 left, 1 right), C per field.

    Fields:
        rotation: C = 4, unnormalised quaternion relative to the eyeball's tangent frame (D_ei).
        scale_factor: C = 3, multiplier of the anchor base scales (D_ei).
        opacity: C = 1, o in (0, 1) (D_ei).
        transfer_color: C = 3·(c+1)², transfer d^c residual (D_ei).
        transfer_mono: C = (n+1)² − (c+1)², transfer d^m residual (D_ei).
        roughness: C = 1, σ (D_ei).
        albedo: C = 3, ρ in (0, 1) (D_ea).
        visibility: C = 1, specular visibility v in (0, 1) (D_ev).
    """

    rotation: Tensor
    scale_factor: Tensor
    opacity: Tensor
    transfer_color: Tensor
    transfer_mono: Tensor
    roughness: Tensor
    albedo: Tensor
    visibility: Tensor


class EyeIndependentDecoder(nn.Module):
    """D_ei (Eq. (11)): e_{l,r}; Θ_ei → {q, s, o, d^c, d^m, σ} eye maps."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.channels = {
            "rotation": 4,
            "scale_factor": 3,
            "opacity": 1,
            **transfer_channels(config),
            "roughness": 1,
        }
        self.decoder = ConvDecoder(
            EYE_CONDITION_DIM,
            config.decoder_base_size,
            config.eye_decoder_channels,
            config.eye_independent_channels,
            config.leaky_slope,
        )

    def forward(self, conditions: Tensor, biases: list[Tensor]) -> dict[str, Tensor]:
        """conditions [B·2, 8], biases Θ_ei (per level, [B·2, C, S, S]) → activated maps by name."""
        raw = split_channels(self.decoder(conditions, biases), self.channels)
        scale = self.config.transfer_residual_scale
        return {
            "rotation": rotation_offset(raw["rotation"]),
            "scale_factor": scale_factor(raw["scale_factor"]),
            "opacity": torch.sigmoid(raw["opacity"]),
            "transfer_color": raw["transfer_color"] * scale,
            "transfer_mono": raw["transfer_mono"] * scale,
            "roughness": roughness(raw["roughness"]),
        }


class EyeAlbedoDecoder(nn.Module):
    """D_ea (Eq. (12)): e_{l,r}, ω_o; Θ_ea → ρ (view-dependent: refraction through the cornea)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.decoder = ConvDecoder(
            EYE_CONDITION_DIM + 3,
            config.decoder_base_size,
            config.eye_decoder_channels,
            3,
            config.leaky_slope,
        )

    def forward(self, conditions: Tensor, view_dir: Tensor, biases: list[Tensor]) -> Tensor:
        """conditions [B·2, 8], view_dir [B·2, 3], biases Θ_ea → albedo [B·2, 3, S_e, S_e]."""
        return torch.sigmoid(self.decoder(torch.cat([conditions, view_dir], dim=1), biases))


class EyeVisibilityDecoder(nn.Module):
    """D_ev (Eq. (13)): the unified eye specular visibility decoder, e_{l,r}, ω_o → v.

    Takes no identity conditioning: its forward has no bias-map argument and its untied biases
    are its own parameters.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.decoder = ConvDecoder(
            EYE_CONDITION_DIM + 3,
            config.decoder_base_size,
            config.eye_decoder_channels,
            1,
            config.leaky_slope,
            learnt_bias=True,
        )

    def forward(self, conditions: Tensor, view_dir: Tensor) -> Tensor:
        """conditions [B·2, 8], view_dir [B·2, 3] → visibility [B·2, 1, S_e, S_e]."""
        return torch.sigmoid(self.decoder(torch.cat([conditions, view_dir], dim=1)))


class EyeModel(nn.Module):
    """E_eye, D_ei, D_ea and D_ev together (Sec. 3.2.4)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.independent_decoder = EyeIndependentDecoder(config)
        self.albedo_decoder = EyeAlbedoDecoder(config)
        self.visibility_decoder = EyeVisibilityDecoder(config)
        targets = {
            "eye_independent": self.independent_decoder.decoder.level_shapes,
            "eye_albedo": self.albedo_decoder.decoder.level_shapes,
        }
        self.encoder = BiasPyramidEncoder(
            6, config.eye_map_size, config.eye_identity_channels, targets, config.leaky_slope
        )

    def encode(self, t_eye: Tensor, g_eye: Tensor) -> dict[str, list[Tensor]]:
        """E_eye (Eq. (10)): eye crops t_eye, g_eye [B, 2, 3, H, W] → {"eye_independent": Θ_ei,
        "eye_albedo": Θ_ea}, one [B·2, C, S, S] map per decoder level."""
        size = self.config.eye_map_size
        texture = resize_map(t_eye.flatten(0, 1), size) - TEXTURE_CENTRE
        geometry = resize_map(g_eye.flatten(0, 1), size) * self.config.g_mean_scale
        _, biases = self.encoder(torch.cat([texture, geometry], dim=1))
        return biases

    def decode(self, biases: dict[str, list[Tensor]], gaze: Tensor, view_dir: Tensor) -> EyeMaps:
        """Eye maps for gaze [B, 2, 3] and view_dir [B, 3] (unit, head centre → camera)."""
        conditions = eye_conditions(gaze)
        views = _per_eye(view_dir)
        fields = self.independent_decoder(conditions, biases["eye_independent"])
        albedo = self.albedo_decoder(conditions, views, biases["eye_albedo"])
        visibility = self.visibility_decoder(conditions, views)
        return EyeMaps(
            **{k: _unfold(v) for k, v in fields.items()},
            albedo=_unfold(albedo),
            visibility=_unfold(visibility),
        )

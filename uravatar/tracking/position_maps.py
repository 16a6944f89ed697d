"""UV position-map geometry of the tracked guide mesh (after PiCA, Ma et al. 2021, as used by
URAvatar Sec. 3.2.5 for phone-scan tracking).

The mesh of frame k is the template plus offsets read from UV maps at the vertices' UVs:

    offsets_k = sample(identity_map + D(z_k) − D(0), uv)

``identity_map`` is one coarse map shared by all frames (the subject's neutral shape),
``D`` a small convolutional decoder of the per-frame expression code ``z_k`` (4×4 latent,
transposed convolutions k4 s2, like the paper's Fig. 5 blocks). Subtracting ``D(0)`` makes the
zero code exactly neutral, so frames of a neutral segment can be pinned to it. Vertices that
the UV seams duplicate (the template's weld) take the mean offset of their group, so the
mesh never cracks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from uravatar.geometry.uv_maps import sample_uv_map, weld_average


@dataclass(frozen=True)
class PositionMapSettings:
    """Sizes of the position-map geometry.

    Fields:
        code_size: 16; length of the per-frame expression code z_k.
        map_size: 64; UV resolution of the decoded expression offset maps (power of two ≥ 8).
        identity_size: 24; UV resolution of the identity offset map; coarse on purpose, it is
            upsampled bilinearly, which keeps the neutral shape smooth where no loss reaches.
        channels: 32; width of the decoder's feature maps.
        offset_scale_m: 0.01; metres per unit of network output, so parameters stay O(1).
        leaky_slope: 0.2; slope of the leaky ReLUs (as in the paper's decoders).
    """

    code_size: int = 16
    map_size: int = 64
    identity_size: int = 24
    channels: int = 32
    offset_scale_m: float = 0.01
    leaky_slope: float = 0.2


class ExpressionDecoder(nn.Module):
    """D: z ``[B, code_size]`` → expression offset maps ``[B, 3, map_size, map_size]`` (metres)."""

    def __init__(self, settings: PositionMapSettings) -> None:
        super().__init__()
        blocks = int(round(math.log2(settings.map_size / 4)))
        if 4 * 2**blocks != settings.map_size:
            raise ValueError(f"map_size must be 4·2^n, got {settings.map_size}")
        self.settings = settings
        c = settings.channels
        self.latent = nn.Linear(settings.code_size, c * 16)
        layers: list[nn.Module] = []
        for _ in range(blocks):
            layers += [nn.ConvTranspose2d(c, c, 4, stride=2, padding=1), nn.LeakyReLU(settings.leaky_slope)]
        self.upsample = nn.Sequential(*layers)
        self.head = nn.Conv2d(c, 3, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, codes: Tensor) -> Tensor:
        x = F.leaky_relu(self.latent(codes), self.settings.leaky_slope).view(
            codes.shape[0], self.settings.channels, 4, 4
        )
        return self.head(self.upsample(x)) * self.settings.offset_scale_m


class PositionMapGeometry(nn.Module):
    """Identity offset map + expression decoder, read at the head vertices' UVs.

    ``forward(codes [B, code_size])`` → head-vertex offsets ``[B, V_head, 3]`` (metres, head
    frame). ``identity_offsets()`` → ``[V_head, 3]`` (the neutral shape's offsets).
    """

    def __init__(self, head_uv: np.ndarray, head_weld: np.ndarray, settings: PositionMapSettings) -> None:
        super().__init__()
        self.settings = settings
        self.identity_map = nn.Parameter(torch.zeros(1, 3, settings.identity_size, settings.identity_size))
        self.decoder = ExpressionDecoder(settings)
        self.register_buffer("uv", torch.as_tensor(np.asarray(head_uv, np.float32)), persistent=False)
        self.register_buffer("weld", torch.as_tensor(np.asarray(head_weld, np.int64)), persistent=False)

    def identity_full(self) -> Tensor:
        """The identity map upsampled to the decoder's resolution, ``[1, 3, S, S]`` metres."""
        size = self.settings.map_size
        return (
            F.interpolate(self.identity_map, size=(size, size), mode="bilinear", align_corners=False)
            * self.settings.offset_scale_m
        )

    def expression_maps(self, codes: Tensor) -> Tensor:
        """D(z) − D(0): ``[B, 3, S, S]`` metres; exactly zero for a zero code."""
        both = self.decoder(torch.cat([codes, codes.new_zeros((1, codes.shape[1]))]))
        return both[:-1] - both[-1:]

    def at_vertices(self, maps: Tensor) -> Tensor:
        """Offset maps ``[B, 3, S, S]`` → head-vertex offsets ``[B, V_head, 3]``, seams closed."""
        return weld_average(sample_uv_map(maps, self.uv), self.weld)

    def identity_offsets(self) -> Tensor:
        return self.at_vertices(self.identity_full())[0]

    def forward(self, codes: Tensor, with_expression: bool = True) -> Tensor:
        maps = self.identity_full()
        if with_expression:
            maps = maps + self.expression_maps(codes)
        else:
            maps = maps.expand(codes.shape[0], -1, -1, -1)
        return self.at_vertices(maps)

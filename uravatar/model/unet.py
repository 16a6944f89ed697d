"""U-Net that turns conditioning UV maps into untied bias maps for decoders (Fig. 5, Sec. 3.3).

"The ID encoder consists of a series of convolutional networks that encode the identity
conditional data into a set of feature maps, which are then added to each layer's output in the
decoder" (URAvatar Sec. 3.3, after Cao et al. 2022). The same architecture serves E_id and E_eye.

Levels are indexed from the input side: level l has side input_size / 2^l and
``channels[l]`` channels. The contracting path is a 3×3 convolution at level 0 followed by
downsampling blocks; the expanding path runs upsampling blocks back to level 0 and adds the
contracting path's map of the same level (an additive skip). A 1×1 convolution per requested
(decoder, level) reads the expanding path at that level's side and outputs that level's bias map.
"""

from __future__ import annotations

import math

import torch.nn.functional as F
from torch import Tensor, nn

from uravatar.model.blocks import DownBlock, UpBlock


class BiasPyramidEncoder(nn.Module):
    """Conditioning maps → a feature pyramid → untied bias maps for several decoders.

    Args:
        in_channels: channels of the input maps (6: albedo texture and position map).
        input_size: side of the input maps (level 0).
        channels: widths of levels 0 .. L; the coarsest level has side input_size / 2^L.
        targets: {decoder name: ((channels, side) per decoder level)} (``ConvDecoder.level_shapes``);
            every side must be a level of this U-Net.
        slope: leaky ReLU slope.
    """

    def __init__(
        self,
        in_channels: int,
        input_size: int,
        channels: tuple[int, ...],
        targets: dict[str, tuple[tuple[int, int], ...]],
        slope: float,
    ) -> None:
        super().__init__()
        self.input_size = input_size
        self.channels = channels
        self.slope = slope
        self.inlet = nn.Conv2d(in_channels, channels[0], 3, 1, 1)
        self.downs = nn.ModuleList(
            DownBlock(channels[l - 1], channels[l], slope) for l in range(1, len(channels))
        )
        self.ups = nn.ModuleList(
            UpBlock(channels[l + 1], channels[l], slope) for l in range(len(channels) - 1)
        )
        self.heads = nn.ModuleDict()
        for name, shapes in targets.items():
            self.heads[name] = nn.ModuleList(
                nn.Conv2d(channels[self.level_of(side)], c, 1) for c, side in shapes
            )
        self._head_levels = {
            name: tuple(self.level_of(side) for _, side in shapes) for name, shapes in targets.items()
        }

    def level_of(self, side: int) -> int:
        """U-Net level whose maps have this side."""
        level = int(round(math.log2(self.input_size / side)))
        if not 0 <= level < len(self.channels) or self.input_size != side * 2**level:
            raise ValueError(
                f"side {side} is not a level of a U-Net from {self.input_size} with {len(self.channels)} levels"
            )
        return level

    def features(self, maps: Tensor) -> list[Tensor]:
        """Expanding-path features, one [B, channels[l], side_l, side_l] per level l."""
        if maps.shape[-1] != self.input_size or maps.shape[-2] != self.input_size:
            raise ValueError(f"expected {self.input_size}² input maps, got {tuple(maps.shape[-2:])}")
        skips = [F.leaky_relu(self.inlet(maps), self.slope)]
        for down in self.downs:
            skips.append(down(skips[-1]))
        expanding = [skips[-1]]
        for level in range(len(self.channels) - 2, -1, -1):
            expanding.append(self.ups[level](expanding[-1]) + skips[level])
        return expanding[::-1]

    def forward(self, maps: Tensor) -> tuple[list[Tensor], dict[str, list[Tensor]]]:
        """maps [B, in_channels, S, S] → (features per level, {decoder: bias map per decoder level})."""
        feats = self.features(maps)
        biases = {
            name: [head(feats[level]) for head, level in zip(self.heads[name], self._head_levels[name])]
            for name in self.heads
        }
        return feats, biases

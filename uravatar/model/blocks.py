"""Building blocks of the prior's networks (URAvatar Fig. 5).

* Downsampling block: 4×4 convolution with stride 2, then leaky ReLU.
* Upsampling block: 4×4 transposed convolution with stride 2, then leaky ReLU.
* `ConvDecoder`: a fully connected stem to a `base × base` map followed by upsampling blocks, with
  an "untied" bias map added to every level's pre-activation (a bias per channel *and texel*,
  Cao et al. 2022). The bias maps come from an identity encoder (the hypernetwork of Sec. 3.2.1)
  or, for decoders without identity conditioning, are learnt parameters.

Feature maps are [B, C, H, W]; UV maps have row 0 at v = 0 (the ``UVAnchors`` convention).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

KERNEL = 4  # Fig. 5: kernel size 4 ...
STRIDE = 2  # ... and stride 2 in both block kinds
PADDING = 1  # keeps exact halving / doubling of the map side


class DownBlock(nn.Sequential):
    """Conv k4 s2 + leaky ReLU (Fig. 5): [B, C_in, H, W] → [B, C_out, H/2, W/2]."""

    def __init__(self, in_channels: int, out_channels: int, slope: float) -> None:
        super().__init__(nn.Conv2d(in_channels, out_channels, KERNEL, STRIDE, PADDING), nn.LeakyReLU(slope))


class UpBlock(nn.Sequential):
    """Transposed conv k4 s2 + leaky ReLU (Fig. 5): [B, C_in, H, W] → [B, C_out, 2H, 2W]."""

    def __init__(self, in_channels: int, out_channels: int, slope: float) -> None:
        super().__init__(
            nn.ConvTranspose2d(in_channels, out_channels, KERNEL, STRIDE, PADDING), nn.LeakyReLU(slope)
        )


def resize_map(maps: Tensor, size: int) -> Tensor:
    """[B, C, H, W] → [B, C, size, size]: area average when shrinking, bilinear when growing."""
    if maps.shape[-2:] == (size, size):
        return maps
    if maps.shape[-1] > size:
        return F.interpolate(maps, size=(size, size), mode="area")
    return F.interpolate(maps, size=(size, size), mode="bilinear", align_corners=False)


def split_channels(maps: Tensor, sizes: dict[str, int]) -> dict[str, Tensor]:
    """[B, ΣC, H, W] → {name: [B, C_name, H, W]} in the order of ``sizes``."""
    if maps.shape[1] != sum(sizes.values()):
        raise ValueError(f"expected {sum(sizes.values())} channels, got {maps.shape[1]}")
    return dict(zip(sizes, torch.split(maps, list(sizes.values()), dim=1)))


class ConvDecoder(nn.Module):
    """Conditioning vector → parameter maps by a stem and upsampling blocks with untied biases.

    Level 0 is the stem's [C_0, base, base] map (a fully connected layer from the conditioning,
    as RGCA's decoder); level k ≥ 1 is the output of upsampling block k. Every level's
    pre-activation gets a bias map of its full shape added: the identity encoder's Θ maps
    (Eq. (1), Sec. 3.2.1) when given, else the decoder's own learnt untied biases. The last level
    is the output (no activation).

    Args:
        cond_dim: entries of the conditioning vector.
        base_size: side of the level-0 map.
        channels: channels of levels 0 .. K−1 (K = len(channels) upsampling blocks).
        out_channels: channels of the output map (level K, side base_size · 2^K).
        slope: leaky ReLU slope.
        learnt_bias: True for decoders without identity conditioning (the unified eye
            visibility decoder D_ev): the untied bias maps are parameters of the decoder.
    """

    def __init__(
        self,
        cond_dim: int,
        base_size: int,
        channels: tuple[int, ...],
        out_channels: int,
        slope: float,
        learnt_bias: bool = False,
    ) -> None:
        super().__init__()
        self.base_size = base_size
        self.slope = slope
        widths = (*channels, out_channels)
        # No layer biases: every level gets a full untied bias map instead.
        self.stem = nn.Linear(cond_dim, channels[0] * base_size * base_size, bias=False)
        self.ups = nn.ModuleList(
            nn.ConvTranspose2d(widths[k], widths[k + 1], KERNEL, STRIDE, PADDING, bias=False)
            for k in range(len(channels))
        )
        self.level_shapes: tuple[tuple[int, int], ...] = tuple(
            (w, base_size * 2**k) for k, w in enumerate(widths)
        )
        self.learnt_biases = (
            nn.ParameterList(nn.Parameter(torch.zeros(c, s, s)) for c, s in self.level_shapes)
            if learnt_bias
            else None
        )

    def _bias(self, level: int, biases: list[Tensor] | None) -> Tensor:
        if biases is not None:
            return biases[level]
        if self.learnt_biases is None:
            raise ValueError("this decoder is identity-conditioned: pass the bias maps of every level")
        return self.learnt_biases[level]

    def start(self, cond: Tensor, biases: list[Tensor] | None = None) -> Tensor:
        """Level-0 features [B, C_0, base, base] (after bias and activation) of cond [B, cond_dim]."""
        channels, size = self.level_shapes[0]
        x = self.stem(cond).view(cond.shape[0], channels, size, size)
        return F.leaky_relu(x + self._bias(0, biases), self.slope)

    def finish(self, x: Tensor, biases: list[Tensor] | None = None) -> Tensor:
        """Upsampling blocks from level-0 features to the output map [B, C_out, S, S]."""
        last = len(self.ups)
        for k, up in enumerate(self.ups, start=1):
            x = up(x) + self._bias(k, biases)
            if k < last:
                x = F.leaky_relu(x, self.slope)
        return x

    def forward(self, cond: Tensor, biases: list[Tensor] | None = None) -> Tensor:
        """Output map [B, C_out, S, S] of cond [B, cond_dim]; biases: one [B, C_k, S_k, S_k] per level."""
        if biases is not None and len(biases) != len(self.level_shapes):
            raise ValueError(f"expected {len(self.level_shapes)} bias maps, got {len(biases)}")
        return self.finish(self.start(cond, biases), biases)

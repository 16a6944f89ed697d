"""Sizes of the universal relightable prior (URAvatar Sec. 3.2, Fig. 5) at each scale preset.

One `ModelConfig` fixes every size of the networks; `from_preset_name` returns the tiny, small
or paper sizes. Nothing in uravatar.model hard-codes a size.

The decoder start size. Fig. 5 says the decoder has "7 upsampling blocks that take a map with
a size of 4x4 as input and output 1024x1024 Gaussian parameter maps", but 4 · 2⁷ = 512: one
doubling is missing. RGCA's released decoder (the architecture URAvatar builds on and defers to)
maps the 256-d expression code with a fully connected layer to a 256 × 8 × 8 map and then runs 7
transposed-convolution blocks to 1024². We do the same: the 4 × 4 map is the expression
encoder's latent map (z = latent_channels × 4 × 4 = 16 × 16 = 256 values at paper scale), a
fully connected stem maps z and the head state to the decoders' first map at
`decoder_base_size` = 8, and log2(1024 / 8) = 7 upsampling blocks follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from uravatar.render.radiance_transfer import RadianceTransferConfig


def _is_power_of_two(value: int) -> bool:
    return value > 0 and value & (value - 1) == 0


def _levels(size: int, base: int) -> int:
    """Doublings from base to size (both powers of two, size ≥ base)."""
    return int(round(math.log2(size // base)))


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and fixed constants of the universal prior. Paper values in brackets.

    Fields:
        name: preset name (tiny, small, paper) or "custom".
        gaussian_map_size: [1024] side S of the face Gaussian parameter maps; one Gaussian per
            covered texel of the guide mesh's UV layout (≈1M Gaussians at paper scale). T_mean and
            G_mean are resampled to this size before E_id.
        decoder_base_size: [8] side of the first decoder map, produced from the conditioning
            vector by a fully connected stem (RGCA's decoder; see the module docstring). The
            decoders then have log2(S / decoder_base_size) upsampling blocks [7].
        decoder_channels: [256, 256, 128, 128, 64, 32, 16] output channels of the stem and of every
            upsampling block but the last of D_fi and D_fv (the last block outputs the parameter
            maps); one entry per upsampling block. RGCA's PrimDecoder widths.
        geometry_map_size: [256] side of D_g's UV position-offset map; the guide mesh's vertices
            sample it at their UVs. The guide mesh is smooth, so a quarter of S suffices.
        geometry_channels: [256, 256, 128, 128, 64] as decoder_channels, for D_g; one entry per
            upsampling block from decoder_base_size to geometry_map_size.
        identity_channels: [16, 32, 32, 64, 64, 128, 128, 256] widths of E_id's U-Net levels from
            S (index 0) down to decoder_base_size (last); one entry per level, log2(S/base) + 1.
        expression_input_size: [1024] side of the ΔG_exp position-delta map E_exp reads (Fig. 5).
        expression_channels: [32, 32, 64, 64, 128, 128, 256, 256] widths of E_exp's downsampling
            blocks from expression_input_size down to latent_size (RGCA's encoder widths).
        latent_size: [4] side of the expression latent map (Fig. 5).
        latent_channels: [16] channels of the latent map; z has latent_channels · latent_size²
            entries [256].
        eye_map_size: [256] side of each eyeball's Gaussian parameter maps (the paper gives no
            size; 256² ≈ 65k Gaussians per eye, ~0.3 mm texels on a 12 mm eyeball).
        eye_decoder_channels: [128, 128, 64, 64, 32] as decoder_channels, for D_ei, D_ea and D_ev.
        eye_identity_channels: [16, 32, 32, 64, 64, 128] widths of E_eye's U-Net levels from
            eye_map_size down to decoder_base_size (E_eye has E_id's architecture, Sec. 3.2.4).
            Its inputs are crops of T_mean and G_mean around each eye, resampled to eye_map_size.
        transfer: radiance-transfer layout (SH degree 8, RGB bands 0..3; Sec. 3.1, RGCA).
        leaky_slope: [0.2] negative slope of every leaky ReLU (RGCA, Fig. 5).
        mu_scale: [0.1] E_exp's μ head output multiplier (RGCA's encoder): starts the latent near 0.
        logvar_scale: [0.01] E_exp's log σ² head output multiplier (RGCA): starts σ near 1.
        g_mean_scale: [10 /m] G_mean positions (metres, head frame) are multiplied by this before
            the encoders, so a head (~0.2 m) spans about ±1.
        delta_g_scale: [100 /m] ΔG_exp (metres) multiplier before E_exp: 1 cm of expression
            motion becomes 1.
        guide_offset_scale: [0.01 m] metres per unit of D_g's offset maps and eye-centre offsets.
        gaussian_offset_scale: [0.005 m] metres per unit of D_fi's δt (in the anchor's tangent
            frame).
        transfer_residual_scale: [0.1] multiplier of the decoded transfer, added to the
            unshadowed Lambertian transfer of the mesh normal (so an untrained prior already
            shades like a diffuse surface; the learnt part adds shadowing and scattering).
        eye_crop_margin: [2.5] radius of the eye crops in eyeball radii: the crop box in head UV
            covers the template head vertices within this distance of each eyeball centre.
    """

    name: str = "paper"
    gaussian_map_size: int = 1024
    decoder_base_size: int = 8
    decoder_channels: tuple[int, ...] = (256, 256, 128, 128, 64, 32, 16)
    geometry_map_size: int = 256
    geometry_channels: tuple[int, ...] = (256, 256, 128, 128, 64)
    identity_channels: tuple[int, ...] = (16, 32, 32, 64, 64, 128, 128, 256)
    expression_input_size: int = 1024
    expression_channels: tuple[int, ...] = (32, 32, 64, 64, 128, 128, 256, 256)
    latent_size: int = 4
    latent_channels: int = 16
    eye_map_size: int = 256
    eye_decoder_channels: tuple[int, ...] = (128, 128, 64, 64, 32)
    eye_identity_channels: tuple[int, ...] = (16, 32, 32, 64, 64, 128)
    transfer: RadianceTransferConfig = field(default_factory=RadianceTransferConfig)
    leaky_slope: float = 0.2
    mu_scale: float = 0.1
    logvar_scale: float = 0.01
    g_mean_scale: float = 10.0
    delta_g_scale: float = 100.0
    guide_offset_scale: float = 0.01
    gaussian_offset_scale: float = 0.005
    transfer_residual_scale: float = 0.1
    eye_crop_margin: float = 2.5

    def __post_init__(self) -> None:
        sizes = (
            self.gaussian_map_size,
            self.decoder_base_size,
            self.geometry_map_size,
            self.expression_input_size,
            self.latent_size,
            self.eye_map_size,
        )
        if not all(_is_power_of_two(s) for s in sizes):
            raise ValueError(f"ModelConfig sizes must be powers of two, got {sizes}")
        for size_name in ("gaussian_map_size", "geometry_map_size", "eye_map_size"):
            if getattr(self, size_name) <= self.decoder_base_size:
                raise ValueError(f"{size_name} must exceed decoder_base_size={self.decoder_base_size}")
        if self.expression_input_size <= self.latent_size:
            raise ValueError("expression_input_size must exceed latent_size")
        expected = {
            "decoder_channels": self.upsampling_blocks,
            "geometry_channels": _levels(self.geometry_map_size, self.decoder_base_size),
            "identity_channels": self.upsampling_blocks + 1,
            "expression_channels": _levels(self.expression_input_size, self.latent_size),
            "eye_decoder_channels": _levels(self.eye_map_size, self.decoder_base_size),
            "eye_identity_channels": _levels(self.eye_map_size, self.decoder_base_size) + 1,
        }
        for list_name, length in expected.items():
            if len(getattr(self, list_name)) != length:
                raise ValueError(
                    f"ModelConfig.{list_name} needs {length} entries, got {len(getattr(self, list_name))}"
                )

    def with_gaussian_map_size(self, size: int) -> ModelConfig:
        """This configuration with face Gaussian maps of side ``size`` (a power of two above
        decoder_base_size): one upsampling block of D_fi / D_fv and one E_id level per doubling.
        A larger map repeats the last decoder width and the first E_id width (the levels
        closest to the maps), a smaller one drops them; every other size is unchanged."""
        if size == self.gaussian_map_size:
            return self
        if not _is_power_of_two(size) or size <= self.decoder_base_size:
            raise ValueError(
                f"gaussian_map_size must be a power of two above decoder_base_size={self.decoder_base_size}, got {size}"
            )
        blocks = _levels(size, self.decoder_base_size)
        extra = blocks - self.upsampling_blocks
        if extra > 0:
            decoder = (*self.decoder_channels, *(self.decoder_channels[-1],) * extra)
            identity = (self.identity_channels[0],) * extra + self.identity_channels
        else:
            decoder, identity = self.decoder_channels[:blocks], self.identity_channels[-extra:]
        return replace(
            self, name="custom", gaussian_map_size=size, decoder_channels=decoder, identity_channels=identity
        )

    @property
    def upsampling_blocks(self) -> int:
        """Upsampling blocks of D_fi / D_fv: log2(S / decoder_base_size) [7]."""
        return _levels(self.gaussian_map_size, self.decoder_base_size)

    @property
    def latent_dim(self) -> int:
        """Entries of z: latent_channels · latent_size² [256]."""
        return self.latent_channels * self.latent_size**2

    @property
    def head_state_dim(self) -> int:
        """Conditioning of D_g / D_fi besides z: gaze e_l, e_r (3 + 3) and neck r_n (3)."""
        return 9

    @property
    def view_independent_channels(self) -> int:
        """D_fi output channels, Eq. (7): δt 3, q 4, s 3, d^c 3·(c+1)², d^m, σ 1 [124]."""
        return 3 + 4 + 3 + 3 * self.transfer.num_color + self.transfer.num_mono + 1

    @property
    def eye_independent_channels(self) -> int:
        """D_ei output channels, Eq. (11): q 4, s 3, o 1, d^c, d^m, σ 1 [122]."""
        return 4 + 3 + 1 + 3 * self.transfer.num_color + self.transfer.num_mono + 1


TINY = ModelConfig(
    name="tiny",
    gaussian_map_size=64,
    decoder_channels=(32, 16, 8),
    geometry_map_size=32,
    geometry_channels=(32, 16),
    identity_channels=(8, 16, 16, 32),
    expression_input_size=64,
    expression_channels=(8, 16, 16, 32),
    latent_channels=4,
    eye_map_size=16,
    eye_decoder_channels=(16,),
    eye_identity_channels=(8, 16),
)

SMALL = ModelConfig(
    name="small",
    gaussian_map_size=256,
    decoder_channels=(128, 128, 64, 32, 16),
    geometry_map_size=64,
    geometry_channels=(128, 64, 32),
    identity_channels=(16, 32, 32, 64, 64, 128),
    expression_input_size=256,
    expression_channels=(16, 32, 32, 64, 64, 128),
    latent_channels=16,
    eye_map_size=64,
    eye_decoder_channels=(64, 32, 16),
    eye_identity_channels=(8, 16, 32, 64),
)

PAPER = ModelConfig(name="paper")

PRESETS: dict[str, ModelConfig] = {"tiny": TINY, "small": SMALL, "paper": PAPER}


def from_preset_name(name: str, gaussian_map_size: int | None = None, **overrides: object) -> ModelConfig:
    """The `ModelConfig` of a scale preset (tiny, small, paper), optionally with another face
    Gaussian map size (``ModelConfig.with_gaussian_map_size``) and fields replaced."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; expected one of {', '.join(PRESETS)}")
    config = (
        PRESETS[name]
        if gaussian_map_size is None
        else PRESETS[name].with_gaussian_map_size(gaussian_map_size)
    )
    return replace(config, **overrides) if overrides else config

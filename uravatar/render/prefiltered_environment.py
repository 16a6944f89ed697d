"""Environment lighting prefiltered for the specular lobes (``uravatar.render.radiance_transfer``):
an environment map blurred into a pyramid of spherical-Gaussian sharpness levels, looked up per
reflected direction with a bicubic filter, and reduced to distant lights of lat-long blocks."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from uravatar.render.latlong import latlong_directions, latlong_solid_angles
from uravatar.render.lighting import (
    DistantLights,
    project_envmap_to_sh,
    project_lights_to_sh,
    sg_sharpness_from_roughness,
)

# Log-radiance floor of prefiltered maps: exp(−80) ≈ 2e−35 is "black" in float32 and float64,
# yet finite, so colour channels with no light keep finite logs and gradients.
_LOG_FLOOR = -80.0


_POLE_EPS = 1e-24  # x² + z² below this counts as a lat-long pole (azimuth undefined)


_CUBIC_TAPS = (-1, 0, 1, 2)  # texel offsets of a 4-tap cubic filter around floor(position)


@dataclass(frozen=True)
class PrefilterConfig:
    """Resolution and ladder of ``prefilter_environment``.

    Fields:
        height: 128. Rows of each prefiltered lat-long map (width = 2·height). A pixel is
            π/128 ≈ 0.025 rad; bicubic lookup (in log radiance) stays within ~2% of the exact
            lobe integral down to σ ≈ 4 pixels ≈ 0.1 rad.
        min_roughness: 0.1 rad. Sharpest lobe of the default ladder (4 map pixels, the ~2%
            limit above); sharper σ are clamped to it. Sharper lobes need a larger ``height``
            (the worst-case error grows quickly once σ is under ~4 pixels).
        max_roughness: 1.0 rad. Broadest lobe; G is then already nearly a cosine lobe.
        levels: 11. Ladder rungs, geometric in σ (ratio ≈ 1.26): with cubic Hermite
            interpolation in log σ the ladder contributes < 0.5% error.
        source_width: 64. An environment *map* source is area-reduced to this lat-long width and
            each block becomes one light at its luminance-weighted mean direction (keeps a sun's
            position exact); bounds the O(pixels × lights × levels) cost. Ignored for
            ``DistantLights`` sources, which are used as they are.
        sh_degree: 8. Degree of the lighting SH stored alongside for the diffuse term.
        chunk_pixels: 512. Output directions per block, bounding the [chunk, K] work matrix (on CPU
            512 keeps it in cache: 3-4x faster than 4096, benchmarks/bench_prefilter.py).
    """

    height: int = 128
    min_roughness: float = 0.1
    max_roughness: float = 1.0
    levels: int = 11
    source_width: int = 64
    sh_degree: int = 8
    chunk_pixels: int = 512

    def roughness_ladder(self) -> np.ndarray:
        """[levels] float64 geometric σ ladder from min_roughness to max_roughness."""
        return np.geomspace(self.min_roughness, self.max_roughness, self.levels)


@dataclass(frozen=True)
class PrefilteredEnvironment:
    """An environment convolved with the specular SG lobe for a ladder of roughness values.

    Fields:
        roughness: [R] ascending σ ladder (radians).
        log_radiance: [R, H, W, 3] log ∫ L(ω) G(ω; a, σ_r) dω for lobe axes a at the lat-long
            pixel centres (project convention, W = 2H). Stored as logs because the integral of
            a sharp lobe varies over orders of magnitude with a and σ; floored at −80.
        log_slope: [R, H, W, 3] ∂ log_radiance / ∂ log σ (exact, closed form), for cubic
            Hermite interpolation between rungs.
        sh: [(d+1)², 3] SH coefficients of the same lighting, for the diffuse term.
    """

    roughness: torch.Tensor
    log_radiance: torch.Tensor
    log_slope: torch.Tensor
    sh: torch.Tensor

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> PrefilteredEnvironment:
        """All fields moved/cast together."""
        return PrefilteredEnvironment(
            *(
                field.to(device=device, dtype=dtype)
                for field in (self.roughness, self.log_radiance, self.log_slope, self.sh)
            )
        )

    def radiance_maps(self) -> torch.Tensor:
        """[R, H, W, 3] linear prefiltered maps (previews, debugging)."""
        return torch.exp(self.log_radiance)


def latlong_block_lights(env: np.ndarray, width: int) -> DistantLights:
    """Area-reduce a lat-long map to ≤ ``width`` columns; one light per block.

    Each block's light carries Σ radiance × solid angle of its pixels (energy exact) and sits at
    the block's luminance-weighted mean direction, so a small bright source keeps its position.
    """
    height_in, width_in = env.shape[:2]
    factor = max(1, width_in // width)
    if height_in % factor or width_in % factor:
        raise ValueError(f"environment {width_in}×{height_in} is not divisible into {factor}×{factor} blocks")
    power = env.astype(np.float64) * latlong_solid_angles(height_in, width_in)[..., None]
    weights = power.sum(-1, keepdims=True)
    directions = latlong_directions(height_in, width_in)

    def blocks(array: np.ndarray) -> np.ndarray:
        shape = (height_in // factor, factor, width_in // factor, factor, array.shape[-1])
        return array.reshape(shape).sum((1, 3)).reshape(-1, array.shape[-1])

    centroid = blocks(directions * weights)
    centre = blocks(directions)  # fallback for black blocks
    lengths = np.linalg.norm(centroid, axis=1, keepdims=True)
    use_centroid = lengths > 0
    block_dirs = np.where(use_centroid, centroid / np.where(use_centroid, lengths, 1.0), centre)
    block_dirs /= np.linalg.norm(block_dirs, axis=1, keepdims=True)
    return DistantLights(torch.from_numpy(block_dirs), torch.from_numpy(blocks(power)))


def _prefilter_level(
    lights: DistantLights, axes: torch.Tensor, roughness: float, chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """log F and ∂ log F / ∂ log σ at [P, 3] axes, F(a) = Σ_k I_k exp(λ(a·ω_k − 1)), λ = 1/σ².

    Each exponent is shifted by its row maximum (the nearest light) before the matmul, so F is
    accurate for any sharpness without underflow. ∂ log F/∂ log σ = −2λ Σ_k w_k (a·ω_k − 1)
    with w_k the lights' shares of F. Σ_k lobe_k (a·ω_k) I_k is a · (Σ_k lobe_k ω_k I_kᵀ), so one
    matmul against [I | ω ⊗ I] gives both sums and the [P, K] work matrix is built once, in place.
    """
    sharpness = float(sg_sharpness_from_roughness(roughness))
    directions, intensities = lights.directions, lights.intensities
    moments = torch.cat(
        [intensities, (directions[:, :, None] * intensities[:, None, :]).reshape(-1, 9)], 1
    )  # [K, 12]
    log_values, log_slopes = [], []
    for start in range(0, axes.shape[0], chunk):
        block = axes[start : start + chunk]
        lobes = torch.mm(block, directions.T).mul_(sharpness)  # λ a·ω, [P, K]
        shift = lobes.max(dim=1, keepdim=True).values
        sums = torch.mm(lobes.sub_(shift).exp_(), moments)
        total = sums[:, :3]
        weighted_gap = torch.einsum("pj,pjc->pc", block, sums[:, 3:].reshape(-1, 3, 3)) - total
        lit = total > 0
        safe_total = torch.where(lit, total, torch.ones_like(total))
        log_values.append(
            torch.where(lit, torch.log(safe_total) + (shift - sharpness), torch.full_like(total, _LOG_FLOOR))
        )
        log_slopes.append(
            torch.where(lit, -2.0 * sharpness * weighted_gap / safe_total, torch.zeros_like(total))
        )
    log_value = torch.cat(log_values).clamp_min(_LOG_FLOOR)
    return log_value, torch.cat(log_slopes)


def prefilter_environment(
    source: np.ndarray | torch.Tensor | DistantLights,
    roughness_levels: Sequence[float] | np.ndarray | torch.Tensor | None = None,
    config: PrefilterConfig = PrefilterConfig(),
) -> PrefilteredEnvironment:
    """Pre-convolve an environment with the specular SG lobe, URAvatar Eq. (3) for env maps.

    The integral ∫ L(ω) G_s(ω; a, σ) dω is evaluated exactly by the point-light closed form over
    the source's lights (a ``DistantLights``, or the blocks of an env map, see
    ``PrefilterConfig.source_width``), for every lat-long axis a and every σ of the ladder.

    Args:
        source: [H, W, 3] lat-long radiance (numpy or torch) or ``DistantLights`` (non-negative).
        roughness_levels: ascending σ ladder; default ``config.roughness_ladder()``.
        config: resolution, default ladder and SH degree.

    Returns:
        ``PrefilteredEnvironment`` in float64 (``.to`` to cast), on the lights' device (CPU for
        map sources), detached: it is a fixed table for the model's lookups.
    """
    if isinstance(source, DistantLights):
        lights = source.to(dtype=torch.float64)  # stays on its device: a GPU prefilters fast
        sh = project_lights_to_sh(lights, config.sh_degree)
    else:
        env = source.detach().cpu().numpy() if isinstance(source, torch.Tensor) else np.asarray(source)
        lights = latlong_block_lights(env, config.source_width)
        # The diffuse SH comes from the full-resolution map, not from its blocks.
        sh = torch.from_numpy(project_envmap_to_sh(env, config.sh_degree))
    if bool((lights.intensities < 0).any()):
        raise ValueError("prefilter_environment needs non-negative radiance (log-domain maps)")
    if isinstance(roughness_levels, torch.Tensor):
        roughness_levels = roughness_levels.detach().cpu().numpy()
    ladder = (
        config.roughness_ladder()
        if roughness_levels is None
        else np.asarray(roughness_levels, dtype=np.float64)
    )
    if ladder.ndim != 1 or ladder.size < 2 or np.any(np.diff(ladder) <= 0) or ladder[0] <= 0:
        raise ValueError(f"roughness_levels must be ≥ 2 positive, strictly ascending values, got {ladder}")
    height, width = config.height, 2 * config.height
    axes = torch.from_numpy(latlong_directions(height, width).reshape(-1, 3)).to(lights.directions.device)
    with torch.no_grad():  # a fixed lookup table; gradients flow through the lookup, not the build
        levels = [_prefilter_level(lights, axes, float(sigma), config.chunk_pixels) for sigma in ladder]
    shape = (len(ladder), height, width, 3)
    return PrefilteredEnvironment(
        roughness=torch.from_numpy(ladder).to(axes.device),
        log_radiance=torch.stack([value for value, _ in levels]).reshape(shape),
        log_slope=torch.stack([slope for _, slope in levels]).reshape(shape),
        sh=sh.detach().to(axes.device),
    )


def _latlong_coordinates(
    directions: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Torch twin of ``latlong.direction_to_latlong``: unit [N, 3] → continuous (column, row) [N].

    At the poles the azimuth is undefined; the masked branches keep atan2/sqrt finite there so
    autograd never sees 0/0.
    """
    x, y, z = directions.unbind(-1)
    radial_sq = x * x + z * z
    at_pole = radial_sq < _POLE_EPS
    radial = torch.sqrt(torch.where(at_pole, torch.ones_like(radial_sq), radial_sq))
    polar = torch.atan2(torch.where(at_pole, torch.zeros_like(radial), radial), y)
    azimuth = torch.atan2(
        torch.where(at_pole, torch.zeros_like(x), x), torch.where(at_pole, torch.ones_like(z), z)
    )
    column = (azimuth + math.pi) / (2.0 * math.pi) * width - 0.5
    row = polar / math.pi * height - 0.5
    return column, row


def _catmull_rom_weights(fraction: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Weights of the 4 taps at offsets −1, 0, 1, 2 for a fractional position in [0, 1).

    Catmull–Rom (Keys cubic convolution, a = −1/2): interpolating and exact for quadratics,
    which is what the log of an SG lobe is near its peak.
    """
    f2 = fraction * fraction
    f3 = f2 * fraction
    return (
        (-f3 + 2 * f2 - fraction) / 2,
        (3 * f3 - 5 * f2 + 2) / 2,
        (-3 * f3 + 4 * f2 + fraction) / 2,
        (f3 - f2) / 2,
    )


def _bicubic_lookup(
    maps: torch.Tensor, level: torch.Tensor, column: torch.Tensor, row: torch.Tensor
) -> torch.Tensor:
    """Catmull–Rom sample of maps [R, H, W, C] at per-query level [N] (int), column/row [N] → [N, C].

    Columns wrap around (azimuth is periodic). Taps beyond a pole continue over it on the sphere:
    row −1 − r is row r seen from the opposite azimuth (column + W/2), so lobes at the poles are
    interpolated as well as anywhere else.
    """
    _, height, width, channels = maps.shape
    column0, row0 = torch.floor(column), torch.floor(row)
    weights_x = _catmull_rom_weights((column - column0)[:, None])
    weights_y = _catmull_rom_weights((row - row0)[:, None])
    column0, row0 = column0.long(), row0.long()
    flat = maps.reshape(-1, channels)
    base = level * (height * width)
    result = torch.zeros(column.shape[0], channels, dtype=maps.dtype, device=maps.device)
    for weight_y, offset_y in zip(weights_y, _CUBIC_TAPS):
        tap_row = row0 + offset_y
        over_pole = (tap_row < 0) | (tap_row >= height)
        tap_row = torch.where(
            tap_row < 0, -1 - tap_row, torch.where(tap_row >= height, 2 * height - 1 - tap_row, tap_row)
        )
        column_shift = torch.where(over_pole, width // 2, 0)
        texel_row = base + tap_row.clamp(0, height - 1) * width
        along_row = sum(
            weight_x * flat[texel_row + (column0 + offset_x + column_shift) % width]
            for weight_x, offset_x in zip(weights_x, _CUBIC_TAPS)
        )
        result = result + weight_y * along_row
    return result


def prefiltered_lookup(
    prefiltered: PrefilteredEnvironment, axes: torch.Tensor, roughness: torch.Tensor
) -> torch.Tensor:
    """∫ L(ω) G(ω; a, σ) dω [N, 3] from a prefiltered environment at unit axes [N, 3], σ [N].

    Bicubic (Catmull–Rom) in the map on log radiance and its σ-slope, cubic Hermite in log σ
    between the two bracketing rungs using the stored exact slopes; σ outside the ladder is
    clamped to it. With the default ``PrefilterConfig`` the worst case over random axes and σ in
    the ladder is ~1.3% (median ~2e−5) for a sky with a sun.
    """
    ladder = prefiltered.roughness.to(axes)
    log_ladder = torch.log(ladder)
    log_sigma = torch.log(roughness.reshape(-1).to(axes)).clamp(log_ladder[0], log_ladder[-1])
    lower = torch.searchsorted(log_ladder.detach(), log_sigma.detach(), right=True) - 1
    lower = lower.clamp(0, ladder.shape[0] - 2)
    step = (log_ladder[lower + 1] - log_ladder[lower])[:, None]
    t = ((log_sigma - log_ladder[lower])[:, None]) / step
    height, width = prefiltered.log_radiance.shape[1:3]
    column, row = _latlong_coordinates(axes, height, width)
    log_radiance = prefiltered.log_radiance.to(axes)
    log_slope = prefiltered.log_slope.to(axes)
    value0 = _bicubic_lookup(log_radiance, lower, column, row)
    value1 = _bicubic_lookup(log_radiance, lower + 1, column, row)
    slope0 = _bicubic_lookup(log_slope, lower, column, row) * step
    slope1 = _bicubic_lookup(log_slope, lower + 1, column, row) * step
    t2, t3 = t * t, t * t * t
    log_value = (
        (2 * t3 - 3 * t2 + 1) * value0
        + (t3 - 2 * t2 + t) * slope0
        + (-2 * t3 + 3 * t2) * value1
        + (t3 - t2) * slope1
    )
    return torch.exp(log_value)

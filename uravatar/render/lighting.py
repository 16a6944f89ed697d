"""Distant lighting: light layouts, environment maps ↔ lights, SH projection, spherical Gaussians.

Directions follow the project's lat-long convention (``uravatar.render.latlong``: y up, row 0 at
the top, the centre column looking along +z) and always point *toward* the light. Radiance is
linear. A distant light carries an *integrated intensity*: the radiance of its region of the
sphere times that region's solid angle, i.e. the irradiance it delivers at normal incidence, so a
Lambertian surface of albedo ρ facing it reflects ρ/π · I.

Offline conversions (layouts, env map ↔ lights) are numpy float64; everything the model
differentiates through (SH projection of lights, SH evaluation, spherical Gaussians) is torch.

Spherical Gaussian (SG) convention — the one place it is defined:
    G(ω; a, λ) = exp(λ (ω·a − 1)),   λ = 1/σ²   (``sg_sharpness_from_roughness``)
so G(ω; a, σ) = exp(−(1 − ω·a)/σ²) ≈ exp(−θ²/(2σ²)) for small angles θ between ω and a: the
roughness σ is the lobe's angular standard deviation in radians. This parameterises the specular
lobe G_s(ω; a, σ) of RGCA (Saito et al. 2024) / URAvatar Eq. (4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from uravatar.io.images import read_linear_image
from uravatar.render.latlong import direction_to_latlong, latlong_directions, latlong_solid_angles
from uravatar.render.sh import lambert_zonal, sh_basis, sh_degree_of

# Goliath / URAvatar capture-light layout: the centres of a 16 × 32 lat-long grid (512 lights).
GOLIATH_LIGHT_ROWS = 16
GOLIATH_LIGHT_COLS = 32
# Pixels per block when assigning env-map pixels to their nearest light: bounds the [P, K] dot
# product matrix to ~16k × K floats (67 MB for 512 lights in float64).
_ASSIGN_CHUNK_PIXELS = 16384
_LATLONG_ASPECT = 2  # width = 2 · height for every lat-long map of the project


# --------------------------------------------------------------------------- layouts


def fibonacci_sphere(count: int) -> np.ndarray:
    """[count, 3] float64 near-uniform unit directions (golden-angle spiral about +y).

    Point i sits at height y = 1 − (2i+1)/count, so every point owns an equal-area band; the
    azimuth advances by the golden angle π(3 − √5) so neighbouring bands never line up.
    """
    if count < 1:
        raise ValueError(f"need at least one direction, got {count}")
    index = np.arange(count, dtype=np.float64)
    y = 1.0 - (2.0 * index + 1.0) / count
    radius = np.sqrt(np.clip(1.0 - y * y, 0.0, None))
    azimuth = index * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([radius * np.sin(azimuth), y, radius * np.cos(azimuth)], axis=-1)


def latlong_light_grid(rows: int = GOLIATH_LIGHT_ROWS, cols: int = GOLIATH_LIGHT_COLS) -> np.ndarray:
    """[rows·cols, 3] float64 directions at the pixel centres of a rows × cols lat-long grid.

    The default 16 × 32 = 512 is the Goliath light layout; the order is row-major (row 0 at the
    top, columns in increasing azimuth), matching ``latlong_directions``.
    """
    return latlong_directions(rows, cols).reshape(-1, 3)


def latlong_light_grid_solid_angles(
    rows: int = GOLIATH_LIGHT_ROWS, cols: int = GOLIATH_LIGHT_COLS
) -> np.ndarray:
    """[rows·cols] float64 exact solid angle of each cell of ``latlong_light_grid`` (sums to 4π).

    Cell (i, j) spans polar angles [π i/rows, π (i+1)/rows], so its solid angle is
    (2π/cols)(cos θ_i − cos θ_{i+1}). ``latlong_solid_angles`` uses the midpoint value
    (2π/cols)(π/rows) sin θ_centre instead, fine for maps but 0.3% off at 16 rows.
    """
    edges = np.cos(np.pi * np.arange(rows + 1) / rows)
    per_row = (2.0 * np.pi / cols) * (edges[:-1] - edges[1:])
    return np.repeat(per_row, cols)


# --------------------------------------------------------------------------- lights


@dataclass(frozen=True)
class DistantLights:
    """A set of K distant (directional) lights, as torch tensors.

    Fields:
        directions: [K, 3] unit vectors toward each light.
        intensities: [K, 3] linear RGB radiance integrated over the light's cell of the sphere
            (irradiance at normal incidence).

    numpy arrays are accepted and converted (dtype kept); ``to`` moves both fields together.
    """

    directions: torch.Tensor
    intensities: torch.Tensor

    def __post_init__(self) -> None:
        directions = torch.as_tensor(self.directions)
        intensities = torch.as_tensor(self.intensities, dtype=directions.dtype, device=directions.device)
        if directions.ndim != 2 or directions.shape[1] != 3 or intensities.shape != directions.shape:
            raise ValueError(
                f"DistantLights needs directions and intensities of shape [K, 3], got "
                f"{tuple(directions.shape)} and {tuple(intensities.shape)}"
            )
        object.__setattr__(self, "directions", directions)
        object.__setattr__(self, "intensities", intensities)

    @property
    def count(self) -> int:
        """Number of lights K."""
        return int(self.directions.shape[0])

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> DistantLights:
        """Both fields moved/cast together."""
        return DistantLights(
            self.directions.to(device=device, dtype=dtype), self.intensities.to(device=device, dtype=dtype)
        )

    def total_intensity(self) -> torch.Tensor:
        """[3] Σ_k I_k: the total integrated radiance ∫ L dω of the lighting."""
        return self.intensities.sum(0)


def _as_numpy_env(env: np.ndarray | torch.Tensor) -> np.ndarray:
    """[H, W, 3] float64 numpy copy of a lat-long map, shape-checked."""
    array = env.detach().cpu().numpy() if isinstance(env, torch.Tensor) else np.asarray(env)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"expected an [H, W, 3] lat-long map, got shape {array.shape}")
    return array.astype(np.float64)


def _nearest_light(pixel_directions: np.ndarray, light_directions: np.ndarray) -> np.ndarray:
    """[P] index of the light with the largest dot product for each of [P, 3] directions.

    Ties (a pixel equidistant to two lights) go to the lower index, so the result is deterministic.
    """
    nearest = np.empty(pixel_directions.shape[0], dtype=np.int64)
    for start in range(0, pixel_directions.shape[0], _ASSIGN_CHUNK_PIXELS):
        block = pixel_directions[start : start + _ASSIGN_CHUNK_PIXELS]
        nearest[start : start + block.shape[0]] = np.argmax(block @ light_directions.T, axis=1)
    return nearest


def _unit_rows(directions: np.ndarray | torch.Tensor) -> np.ndarray:
    array = (
        directions.detach().cpu().numpy() if isinstance(directions, torch.Tensor) else np.asarray(directions)
    )
    array = array.astype(np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"expected [K, 3] directions, got shape {array.shape}")
    return array / np.linalg.norm(array, axis=1, keepdims=True)


def envmap_to_lights(env: np.ndarray | torch.Tensor, directions: np.ndarray | torch.Tensor) -> DistantLights:
    """Reduce a lat-long environment map to distant lights at fixed directions.

    Every pixel goes to its nearest light (largest ω_pixel · ω_k, i.e. the light's Voronoi cell on
    the sphere) and contributes radiance × pixel solid angle, so Σ_k I_k equals the map's
    quadrature ∫ L dω exactly (up to float64 rounding). A light whose cell holds no pixel gets 0.

    Args:
        env: [H, W, 3] linear radiance, project lat-long convention.
        directions: [K, 3] light directions (normalised here), e.g. ``latlong_light_grid()``.

    Returns:
        ``DistantLights`` in float64 with the given (normalised) directions.
    """
    radiance = _as_numpy_env(env)
    light_directions = _unit_rows(directions)
    height, width = radiance.shape[:2]
    power = (radiance * latlong_solid_angles(height, width)[..., None]).reshape(-1, 3)
    nearest = _nearest_light(latlong_directions(height, width).reshape(-1, 3), light_directions)
    intensities = np.zeros_like(light_directions)
    np.add.at(intensities, nearest, power)
    return DistantLights(torch.from_numpy(light_directions), torch.from_numpy(intensities))


def lights_to_envmap(lights: DistantLights, height: int, width: int) -> np.ndarray:
    """[H, W, 3] float64 preview map: each pixel shows its nearest light's intensity divided by
    that light's cell solid angle (measured on this H × W grid).

    The map integrates to Σ_k I_k exactly, and reproduces any map that is constant over each
    light's cell at this resolution (``envmap_to_lights`` then ``lights_to_envmap`` is the
    identity there). A light too close to a neighbour to own a pixel at this resolution is
    spread over the pixel containing its direction, so no energy is lost.
    """
    light_directions = _unit_rows(lights.directions)
    intensities = lights.intensities.detach().cpu().numpy().astype(np.float64)
    pixel_solid_angles = latlong_solid_angles(height, width).reshape(-1)
    nearest = _nearest_light(latlong_directions(height, width).reshape(-1, 3), light_directions)
    cell_solid_angles = np.bincount(nearest, weights=pixel_solid_angles, minlength=lights.count)
    owns_pixels = cell_solid_angles > 0
    cell_radiance = np.zeros_like(intensities)
    cell_radiance[owns_pixels] = intensities[owns_pixels] / cell_solid_angles[owns_pixels, None]
    env = cell_radiance[nearest]
    for light in np.flatnonzero(~owns_pixels):
        column, row = np.rint(direction_to_latlong(light_directions[light], height, width)).astype(int)
        pixel = int(np.clip(row, 0, height - 1)) * width + int(column % width)
        env[pixel] += intensities[light] / pixel_solid_angles[pixel]
    return env.reshape(height, width, 3)


def read_envmap(path: str | Path) -> np.ndarray:
    """Read a lat-long environment map (EXR/HDR, or sRGB PNG) as linear float32 [H, W, 3].

    The map must be 2:1 (width = 2·height) in the project's lat-long convention.
    """
    env = read_linear_image(path)
    if env.shape[1] != _LATLONG_ASPECT * env.shape[0]:
        raise ValueError(
            f"environment map {path} is {env.shape[1]}×{env.shape[0]}; a lat-long map must be 2:1"
        )
    return env


def read_envmap_lights(
    path: str | Path, directions: np.ndarray | torch.Tensor | None = None
) -> DistantLights:
    """Read an environment-map file and reduce it to distant lights (``envmap_to_lights``).

    Args:
        directions: [K, 3] light layout; default the 512-light ``latlong_light_grid()``.
    """
    layout = latlong_light_grid() if directions is None else directions
    return envmap_to_lights(read_envmap(path), layout)


# --------------------------------------------------------------------------- SH projection


def project_lights_to_sh(lights: DistantLights, degree: int) -> torch.Tensor:
    """[(degree+1)², 3] SH coefficients of the lighting: L_i = Σ_k I_k Y_i(ω_k).

    Distant lights are treated as Dirac deltas of weight I_k, the limit of their cells' radiance.
    Differentiable in the intensities (and directions).
    """
    basis = sh_basis(lights.directions, degree)  # [K, C]
    return basis.transpose(0, 1) @ lights.intensities


def project_envmap_to_sh(env: np.ndarray | torch.Tensor, degree: int) -> np.ndarray | torch.Tensor:
    """[(degree+1)², 3] SH coefficients of a lat-long map, L_i = Σ_pixels L(ω) Y_i(ω) Δω.

    Midpoint quadrature with the pixels' exact solid angles; numpy in → numpy float64 out, torch in
    → torch out (same dtype/device, differentiable in the map).
    """
    if isinstance(env, torch.Tensor):
        height, width = env.shape[:2]
        directions = torch.from_numpy(latlong_directions(height, width)).to(env)
        weights = torch.from_numpy(latlong_solid_angles(height, width)).to(env)
        basis = sh_basis(directions, degree) * weights[..., None]  # [H, W, C]
        return torch.einsum("hwc,hwk->ck", basis, env)
    radiance = _as_numpy_env(env)
    height, width = radiance.shape[:2]
    basis = (
        sh_basis(latlong_directions(height, width), degree) * latlong_solid_angles(height, width)[..., None]
    )
    return np.einsum("hwc,hwk->ck", basis, radiance)


def sh_to_radiance(sh: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """[..., 3] radiance of SH lighting [(d+1)², 3] evaluated at [..., 3] unit directions."""
    basis = sh_basis(directions, sh_degree_of(sh.shape[0]))
    return basis @ sh


def sh_irradiance(sh: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """[..., 3] irradiance E(n) = ∫ L(ω) max(0, n·ω) dω of SH lighting [(d+1)², 3] at [..., 3] normals.

    Ramamoorthi & Hanrahan (2001): E(n) = Σ_lm Â_l L_lm Y_lm(n) with Â_l from ``lambert_zonal``;
    Lambertian outgoing radiance is ρ/π · E. Band-limited: with degree 2 the error is a few percent
    of the peak away from the terminator (the clamped cosine's kink is not representable).
    """
    degree = sh_degree_of(sh.shape[0])
    zonal = lambert_zonal(degree, per_coefficient=True, dtype=sh.dtype).to(sh.device)
    return sh_basis(normals, degree) @ (zonal[:, None] * sh)


# --------------------------------------------------------------------------- spherical Gaussians


def sg_sharpness_from_roughness(roughness: torch.Tensor | float) -> torch.Tensor | float:
    """λ = 1/σ²: the module's SG convention (σ = angular standard deviation in radians)."""
    return 1.0 / (roughness * roughness)


def sg_roughness_from_sharpness(sharpness: torch.Tensor | float) -> torch.Tensor | float:
    """σ = 1/√λ, inverse of ``sg_sharpness_from_roughness``."""
    return sharpness**-0.5


def sg_eval(directions: torch.Tensor, axis: torch.Tensor, sharpness: torch.Tensor | float) -> torch.Tensor:
    """G(ω; a, λ) = exp(λ (ω·a − 1)), broadcasting [..., 3] directions and axes, [...] sharpness → [...]."""
    return torch.exp(sharpness * ((directions * axis).sum(-1) - 1.0))


def sg_integral(sharpness: torch.Tensor | float) -> torch.Tensor:
    """∫_{S²} G(ω; a, λ) dω = 2π/λ · (1 − e^{−2λ}); expm1 keeps it accurate for small λ."""
    sharpness = torch.as_tensor(sharpness)
    return 2.0 * math.pi / sharpness * -torch.expm1(-2.0 * sharpness)


def sg_point_lights(
    lights: DistantLights, axis: torch.Tensor, sharpness: torch.Tensor | float
) -> torch.Tensor:
    """∫ L(ω) G(ω; a, λ) dω for distant lights in closed form: Σ_k I_k G(ω_k; a, λ).

    Exact for lights that are Dirac deltas (the limit of their cells). Cost and memory O(N·K).

    Args:
        axis: [N, 3] unit lobe axes.
        sharpness: [N] (or scalar) lobe sharpness λ.

    Returns:
        [N, 3] integrated lobe-weighted radiance.
    """
    sharpness = torch.as_tensor(sharpness, dtype=axis.dtype, device=axis.device)
    lobes = torch.exp(sharpness.reshape(-1, 1) * (axis @ lights.directions.to(axis).T - 1.0))  # [N, K]
    return lobes @ lights.intensities.to(axis)

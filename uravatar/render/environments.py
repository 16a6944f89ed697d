"""Procedural HDR environments and their reduction to directional lights for the GT renderer.

Maps follow the lat-long convention of uravatar.render.latlong. Radiance is linear, in
relative units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uravatar.render.latlong import latlong_directions, latlong_solid_angles

PROCEDURAL_ENVIRONMENTS = ("sky_sun", "indoor_window", "studio_colored")


def _spherical(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


def _disc(dirs: np.ndarray, centre: np.ndarray, radius_deg: float, soft_deg: float) -> np.ndarray:
    angle = np.degrees(np.arccos(np.clip(dirs @ centre, -1.0, 1.0)))
    return np.clip((radius_deg - angle) / soft_deg + 0.5, 0.0, 1.0)


def procedural_environment(name: str, width: int, seed: int = 0) -> np.ndarray:
    """[W/2, W, 3] float32 linear radiance of a named procedural environment."""
    height = width // 2
    dirs = latlong_directions(height, width)
    up = dirs[..., 1]
    rng = np.random.default_rng(seed)
    if name == "sky_sun":
        horizon = np.clip(1.0 - np.abs(up), 0, 1) ** 3
        sky = np.array([0.25, 0.45, 0.9]) * (0.6 + 0.8 * horizon[..., None])
        ground = np.array([0.20, 0.17, 0.12]) * 0.6
        env = np.where(up[..., None] > 0, sky, ground)
        sun = _spherical(rng.uniform(20, 70), rng.uniform(30, 50))
        # A sun about 2° across and ~4000× the sky gives crisp cast shadows.
        env = env + np.array([1.0, 0.92, 0.8]) * 3000.0 * _disc(dirs, sun, 1.5, 0.5)[..., None]
    elif name == "indoor_window":
        env = np.array([0.22, 0.18, 0.14]) * (0.7 + 0.3 * up[..., None])
        window_az = rng.uniform(-80, -40)
        az = np.degrees(np.arctan2(dirs[..., 0], dirs[..., 2]))
        el = np.degrees(np.arcsin(np.clip(up, -1, 1)))
        window = (np.abs(az - window_az) < 22) & (el > -5) & (el < 35)
        env = np.where(window[..., None], np.array([6.0, 6.5, 7.5]), env)
        lamp = _spherical(rng.uniform(30, 90), 70.0)
        env = env + np.array([1.0, 0.75, 0.45]) * 60.0 * _disc(dirs, lamp, 4.0, 1.0)[..., None]
    elif name == "studio_colored":
        env = np.full(dirs.shape, 0.02)
        for colour, az_deg, el_deg, size in (
            ([12.0, 5.0, 3.0], rng.uniform(30, 60), 20.0, 14.0),
            ([2.0, 4.0, 12.0], rng.uniform(-70, -40), 5.0, 18.0),
            ([8.0, 8.0, 8.0], 180.0 + rng.uniform(-20, 20), 30.0, 10.0),
        ):
            env = env + np.asarray(colour) * _disc(dirs, _spherical(az_deg, el_deg), size, 2.0)[..., None]
    else:
        raise ValueError(
            f"unknown procedural environment {name!r}; choose one of {', '.join(PROCEDURAL_ENVIRONMENTS)}"
        )
    return env.astype(np.float32)


@dataclass(frozen=True)
class DirectionalLights:
    """Distant lights. directions [K, 3] unit vectors toward the light; irradiance [K, 3]
    (radiance integrated over the light's region, so a Lambertian albedo ρ facing it
    reflects ρ/π · irradiance)."""

    directions: np.ndarray
    irradiance: np.ndarray


def median_cut_lights(env: np.ndarray, count: int) -> DirectionalLights:
    """Median-cut light probe sampling (Debevec 2005): split the map into `count` (a power of
    two) regions of equal energy along their longest solid-angle-corrected side; each region
    becomes one light at its energy centroid carrying its integrated radiance."""
    if count < 1 or count & (count - 1):
        raise ValueError(f"median-cut light count must be a power of two, got {count}")
    height, width = env.shape[:2]
    power = env * latlong_solid_angles(height, width)[..., None]
    energy = power.sum(-1)
    regions = [(0, height, 0, width)]
    while len(regions) < count:
        split = []
        for r0, r1, c0, c1 in regions:
            mid_row_sin = np.sin(np.pi * ((r0 + r1) / 2) / height)
            tall = (r1 - r0) >= (c1 - c0) * mid_row_sin
            block = energy[r0:r1, c0:c1]
            if tall and r1 - r0 > 1 or c1 - c0 <= 1:
                cum = np.cumsum(block.sum(1))
                cut = r0 + int(np.clip(np.searchsorted(cum, cum[-1] / 2) + 1, 1, r1 - r0 - 1))
                split += [(r0, cut, c0, c1), (cut, r1, c0, c1)]
            else:
                cum = np.cumsum(block.sum(0))
                cut = c0 + int(np.clip(np.searchsorted(cum, cum[-1] / 2) + 1, 1, c1 - c0 - 1))
                split += [(r0, r1, c0, cut), (r0, r1, cut, c1)]
        regions = split
    dirs = latlong_directions(height, width)
    directions, irradiance = [], []
    for r0, r1, c0, c1 in regions:
        w = energy[r0:r1, c0:c1]
        d = dirs[r0:r1, c0:c1]
        centroid = (d * w[..., None]).sum((0, 1)) if w.sum() > 0 else d.mean((0, 1))
        directions.append(centroid / max(np.linalg.norm(centroid), 1e-12))
        irradiance.append(power[r0:r1, c0:c1].sum((0, 1)))
    return DirectionalLights(np.asarray(directions, np.float64), np.asarray(irradiance, np.float64))

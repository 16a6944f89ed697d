"""Per-texel ground-truth material maps of a synthetic subject.

Skin albedo carries mottling, pores and freckles at texel scale so that SIFT finds features on
the face; hair, brows, lips, the inner mouth and a patterned shirt are separate regions with
their own roughness and specular level. All maps are linear, row 0 at v = 0 (the crown).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import Identity

LIGHT_SKIN = np.array([0.62, 0.42, 0.33])
DARK_SKIN = np.array([0.16, 0.085, 0.055])
LIP_TINT = np.array([1.0, 0.55, 0.55])
INNER_MOUTH = np.array([0.06, 0.012, 0.012])
BROW_DARKEN = 0.35
SCLERA = np.array([0.72, 0.64, 0.58])
PUPIL_RADIUS = 0.035  # of the eyeball's polar parameter v (0 = pupil centre, 1 = back)
IRIS_RADIUS = 0.125
SHIRT_HEIGHT = -0.215


@dataclass(frozen=True)
class MaterialMaps:
    """Linear material maps.

    Fields: albedo [T, T, 3]; roughness [T, T] (GGX perceptual roughness); specular [T, T]
    (normal-incidence reflectance F0); scatter [T, T] (0..1 weight of subsurface-like
    irradiance diffusion); eye_albedo [Te, Te, 3], eye_roughness [Te, Te], eye_specular
    [Te, Te] for the eyeballs.
    """

    albedo: np.ndarray
    roughness: np.ndarray
    specular: np.ndarray
    scatter: np.ndarray
    eye_albedo: np.ndarray
    eye_roughness: np.ndarray
    eye_specular: np.ndarray


def fractal_noise(
    rng: np.random.Generator, size: int, base_cells: int, octaves: int, persistence: float = 0.5
) -> np.ndarray:
    """[size, size] value noise in about [-1, 1], built by bicubic upsampling of random grids."""
    out = np.zeros((size, size))
    amplitude, total = 1.0, 0.0
    cells = base_cells
    for _ in range(octaves):
        grid = rng.uniform(-1.0, 1.0, size=(cells, cells))
        out += amplitude * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amplitude
        amplitude *= persistence
        cells = min(cells * 2, size)
    return out / total


def _smooth_box(x: np.ndarray, lo: float, hi: float, soft: float) -> np.ndarray:
    return np.clip((x - lo) / soft + 0.5, 0, 1) * np.clip((hi - x) / soft + 0.5, 0, 1)


def _freckle_factor(
    rng: np.random.Generator, identity: Identity, size: int, az: np.ndarray, y: np.ndarray
) -> np.ndarray | None:
    """The albedo multiplier [size, size, 3] of the identity's freckles over the face (None
    without freckles); draws from ``rng`` only when there are some."""
    count = int(identity.freckles * size * size / 150)
    if not count:
        return None
    fy = rng.integers(0, size, count)
    fx = rng.integers(0, size, count)
    strength = rng.uniform(0.15, 0.45, count)
    freckle_map = np.zeros((size, size))
    np.maximum.at(freckle_map, (fy, fx), strength)
    freckle_map = cv2.GaussianBlur(freckle_map, (0, 0), 0.7) * 2.5
    facial = np.exp(-0.5 * ((az / 0.7) ** 2 + ((y + 0.01) / 0.04) ** 2))
    return (1.0 - np.clip(freckle_map * facial, 0, 0.6))[..., None] ** np.array([0.8, 1.0, 1.2])


def _shirt(
    rng: np.random.Generator, identity: Identity, size: int, az: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Where the shirt covers the head layout [size, size] (soft edge) and its woven albedo."""
    shirt = np.clip((SHIRT_HEIGHT - y) / 0.004 + 0.5, 0, 1)
    pattern = np.sin(az * 24.0) * np.sin(y * 180.0)
    weave = fractal_noise(rng, size, size // 2, 2)
    shirt_albedo = np.asarray(identity.shirt_color) * (
        1.0 + 0.35 * np.sign(pattern)[..., None] + 0.15 * weave[..., None]
    )
    return shirt, shirt_albedo


def head_maps(
    identity: Identity, size: int, heights_of_v
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Albedo, roughness, specular, scatter for the head UV layout.

    `heights_of_v` maps the v parameter [N] to the subject's neutral height [N] in metres, so
    regions follow the identity's head shape.
    """
    rng = np.random.default_rng(identity.seed * 7919 + 17)
    texel = (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(texel, texel)
    az = 2.0 * np.pi * (uu - 0.5)
    y = heights_of_v(vv.ravel()).reshape(size, size)

    skin = (1.0 - identity.skin_tone) * LIGHT_SKIN + identity.skin_tone * DARK_SKIN
    albedo = np.broadcast_to(skin, (size, size, 3)).copy()
    mottling = fractal_noise(rng, size, 8, 4)
    pores = fractal_noise(rng, size, size // 4, 2)
    albedo *= (1.0 + 0.10 * mottling + 0.07 * pores)[..., None]
    red = identity.redness * (
        np.exp(-0.5 * (((np.abs(az) - 0.5) / 0.15) ** 2 + ((y + 0.025) / 0.018) ** 2))
        + 0.6 * np.exp(-0.5 * ((az / 0.08) ** 2 + ((y + 0.03) / 0.01) ** 2))
    )
    albedo *= 1.0 + 0.25 * red[..., None] * np.array([0.3, -0.25, -0.2])

    freckles = _freckle_factor(rng, identity, size, az, y)
    if freckles is not None:
        albedo *= freckles

    roughness = 0.48 + 0.04 * mottling
    specular = 0.028 * (1.0 + 0.15 * pores)
    t_zone = np.exp(-0.5 * ((az / 0.12) ** 2 + ((y - 0.02) / 0.05) ** 2))
    roughness -= 0.12 * t_zone
    specular += 0.012 * t_zone
    scatter = np.ones((size, size))

    brow_center = 0.030 + 0.006 * np.sin(np.clip((np.abs(az) - 0.17) / 0.43, 0, 1) * np.pi)
    brow = _smooth_box(np.abs(az), 0.17, 0.60, 0.03) * _smooth_box(y - brow_center, -0.0035, 0.0035, 0.0015)
    strands = 0.5 + 0.5 * fractal_noise(rng, size, size // 2, 1)
    albedo *= (1.0 - (1.0 - BROW_DARKEN) * brow * (0.7 + 0.3 * strands))[..., None]

    lip = np.clip(1.5 - np.sqrt((az / 0.25) ** 2 + ((y - tpl.MOUTH_HEIGHT) / 0.011) ** 2) * 1.5, 0, 1)
    albedo = albedo * (1.0 - 0.45 * lip[..., None] * (1.0 - LIP_TINT))
    roughness -= 0.15 * lip
    specular += 0.008 * lip
    mouth_line = _smooth_box(az, -0.22, 0.22, 0.04) * _smooth_box(
        y - tpl.MOUTH_HEIGHT, -0.0016, 0.0016, 0.001
    )
    albedo = albedo * (1 - mouth_line[..., None]) + INNER_MOUTH * mouth_line[..., None]

    hairline = 0.058 + identity.hairline - 0.11 * (np.abs(az) / np.pi) ** 1.3
    hair_noise = fractal_noise(rng, size, 16, 3)
    hair = np.clip((y - hairline + 0.004 * hair_noise) / 0.006 + 0.5, 0, 1) * (y > -0.15)
    streaks = cv2.resize(
        rng.uniform(-1, 1, (max(size // 8, 2), size)), (size, size), interpolation=cv2.INTER_CUBIC
    )
    hair_albedo = np.asarray(identity.hair_color) * (
        1.0 + 0.35 * streaks[..., None] + 0.2 * hair_noise[..., None]
    )
    albedo = albedo * (1 - hair[..., None]) + hair_albedo * hair[..., None]
    roughness = roughness * (1 - hair) + 0.55 * hair
    specular = specular * (1 - hair) + 0.045 * hair
    scatter = scatter * (1 - 0.8 * hair)

    shirt, shirt_albedo = _shirt(rng, identity, size, az, y)
    albedo = albedo * (1 - shirt[..., None]) + shirt_albedo * shirt[..., None]
    roughness = roughness * (1 - shirt) + 0.85 * shirt
    specular = specular * (1 - shirt) + 0.02 * shirt
    scatter = scatter * (1 - shirt)

    return (
        np.clip(albedo, 0.005, 0.95).astype(np.float32),
        np.clip(roughness, 0.15, 1.0).astype(np.float32),
        np.clip(specular, 0.0, 0.08).astype(np.float32),
        np.clip(scatter, 0.0, 1.0).astype(np.float32),
    )


def eye_maps(identity: Identity, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eyeball albedo (pupil, iris with radial fibres, limbal ring, sclera), roughness, F0."""
    rng = np.random.default_rng(identity.seed * 104729 + 3)
    texel = (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(texel, texel)
    fibres = cv2.resize(
        rng.uniform(-1, 1, (1, max(size // 2, 2))), (size, size), interpolation=cv2.INTER_LINEAR
    )
    iris = np.asarray(identity.iris_color) * (1.0 + 0.5 * fibres[..., None]) * (0.6 + 3.0 * vv[..., None])
    limbus = np.exp(-0.5 * ((vv - IRIS_RADIUS) / 0.012) ** 2)[..., None]
    veins = np.clip(fractal_noise(rng, size, 16, 3), 0, 1)[..., None] * (vv[..., None] > 0.25)
    sclera = SCLERA * (1.0 - 0.25 * veins * np.array([0.0, 1.0, 1.0]))
    albedo = np.where(vv[..., None] < IRIS_RADIUS, iris, sclera) * (1.0 - 0.6 * limbus)
    albedo = np.where(vv[..., None] < PUPIL_RADIUS, 0.01, albedo)
    roughness = np.full((size, size), 0.06, np.float32)
    specular = np.full((size, size), 0.05, np.float32)
    return np.clip(albedo, 0.005, 0.95).astype(np.float32), roughness, specular


def build_material_maps(
    identity: Identity, texture_size: int, eye_texture_size: int, heights_of_v
) -> MaterialMaps:
    albedo, roughness, specular, scatter = head_maps(identity, texture_size, heights_of_v)
    eye_albedo, eye_roughness, eye_specular = eye_maps(identity, eye_texture_size)
    return MaterialMaps(albedo, roughness, specular, scatter, eye_albedo, eye_roughness, eye_specular)

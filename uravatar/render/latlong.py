"""Lat-long (equirectangular) environment maps: the one convention of the project.

Row i has polar angle θ = π (i + 0.5) / H from +y (up), column j has azimuth
φ = 2π (j + 0.5) / W − π, and the direction is (sin θ sin φ, cos θ, sin θ cos φ): the centre
column looks along +z, the direction a head in its own frame faces.
"""

from __future__ import annotations

import numpy as np


def latlong_directions(height: int, width: int) -> np.ndarray:
    """[H, W, 3] unit directions of lat-long pixel centres."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width - np.pi
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(tt) * np.sin(pp), np.cos(tt), np.sin(tt) * np.cos(pp)], axis=-1)


def latlong_solid_angles(height: int, width: int) -> np.ndarray:
    """[H, W] solid angle of each lat-long pixel (sums to 4π)."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    row = (2.0 * np.pi / width) * (np.pi / height) * np.sin(theta)
    return np.repeat(row[:, None], width, axis=1)


def direction_to_latlong(directions: np.ndarray, height: int, width: int) -> np.ndarray:
    """[..., 3] unit directions → [..., 2] continuous (column, row) pixel coordinates."""
    d = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    theta = np.arccos(np.clip(d[..., 1], -1.0, 1.0))
    phi = np.arctan2(d[..., 0], d[..., 2])
    return np.stack([(phi + np.pi) / (2.0 * np.pi) * width - 0.5, theta / np.pi * height - 0.5], axis=-1)


def sample_latlong(env: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Bilinear radiance lookup: env [H, W, 3], directions [..., 3] → [..., 3]."""
    height, width = env.shape[:2]
    xy = direction_to_latlong(directions, height, width)
    x, y = xy[..., 0], np.clip(xy[..., 1], 0, height - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    y1 = np.minimum(y0 + 1, height - 1)
    x0w, x1w = x0 % width, (x0 + 1) % width
    top = env[y0, x0w] * (1 - fx) + env[y0, x1w] * fx
    bottom = env[y1, x0w] * (1 - fx) + env[y1, x1w] * fx
    return top * (1 - fy) + bottom * fy

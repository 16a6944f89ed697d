"""A textured room around the subject, the static background of phone scans.

A box with procedurally painted walls (noise plus posters and furniture-like blocks) gives
SIFT features with real parallax, so the background can anchor structure from motion during
the neutral orbit, as a real room does.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from uravatar.synth.textures import fractal_noise

ROOM_LOW = np.array([-1.8, -1.1, -1.8])
ROOM_HIGH = np.array([1.8, 1.4, 1.8])
SHAPES_PER_WALL = 40


@dataclass(frozen=True)
class Room:
    """walls [6, S, S, 3] linear albedo for the faces -x, +x, -y, +y, -z, +z; brightness [3]
    the radiance of a white wall."""

    walls: np.ndarray
    brightness: np.ndarray

    def radiance(self, origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Radiance seen along rays from `origin` [3] (inside the room), dirs [N, 3] → [N, 3]."""
        d = np.where(np.abs(directions) < 1e-12, 1e-12, directions)
        bound = np.where(d > 0, ROOM_HIGH, ROOM_LOW)
        t = (bound - origin) / d
        axis = np.argmin(t, axis=1)
        t_exit = t[np.arange(len(t)), axis]
        hit = origin + t_exit[:, None] * d
        positive = d[np.arange(len(d)), axis] > 0
        face = 2 * axis + positive
        size = self.walls.shape[1]
        out = np.empty_like(hit)
        for a in range(3):
            others = [b for b in range(3) if b != a]
            sel = axis == a
            span = (hit[sel][:, others] - ROOM_LOW[others]) / (ROOM_HIGH[others] - ROOM_LOW[others])
            px = np.clip((span * size).astype(int), 0, size - 1)
            out[sel] = self.walls[face[sel], px[:, 1], px[:, 0]]
        return out * self.brightness


def build_room(seed: int, size: int, brightness: np.ndarray) -> Room:
    rng = np.random.default_rng(seed * 31337 + 5)
    walls = []
    for _ in range(6):
        base = rng.uniform(0.25, 0.7, 3)
        wall = base * (1.0 + 0.25 * fractal_noise(rng, size, 6, 5))[..., None]
        for _ in range(SHAPES_PER_WALL):
            colour = tuple(float(c) for c in rng.uniform(0.02, 0.9, 3))
            x, y = rng.integers(0, size, 2)
            w, h = rng.integers(size // 40 + 1, size // 6 + 2, 2)
            if rng.uniform() < 0.5:
                cv2.rectangle(wall, (int(x), int(y)), (int(x + w), int(y + h)), colour, -1)
            else:
                cv2.circle(wall, (int(x), int(y)), int(w // 2 + 1), colour, -1)
        walls.append(np.clip(wall, 0.01, 0.95))
    return Room(np.stack(walls).astype(np.float32), np.asarray(brightness, np.float64))

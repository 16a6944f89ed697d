"""Cameras around the avatar's head for exports and previews (body frame: y up, the face looks
down +z, the head centre near the origin; ``uravatar.geometry.head_template``).

A view is an orbit camera: ``distance`` from ``target``, turned by ``yaw`` about +y (positive
yaw moves the camera towards the subject's left, +x) and ``pitch`` (positive looks from above),
always upright (image up = +y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uravatar.geometry.camera import PinholeCamera


@dataclass(frozen=True)
class ViewSettings:
    """Framing of export cameras.

    Fields:
        distance: 0.6 m from the target: the demo's frontal camera (an upright, centred face).
        target: (0, -0.05, 0) m, below the eyes (y ≈ 0.01), so the crown (y ≈ 0.125) and the
            neck both stay in the frame.
        focal_ratio: 1.5, the focal length in image widths (a ~37° field of view: 0.4 m of
            height at 0.6 m, the head with some neck).
    """

    distance: float = 0.6
    target: tuple[float, float, float] = (0.0, -0.05, 0.0)
    focal_ratio: float = 1.5


def orbit_camera(
    yaw_deg: float, size: int, pitch_deg: float = 0.0, settings: ViewSettings | None = None
) -> PinholeCamera:
    """A square ``size``² upright camera on the orbit at ``yaw_deg`` / ``pitch_deg`` (0, 0: frontal)."""
    settings = settings or ViewSettings()
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    offset = settings.distance * np.array(
        [math.sin(yaw) * math.cos(pitch), math.sin(pitch), math.cos(yaw) * math.cos(pitch)]
    )
    target = np.asarray(settings.target, np.float64)
    focal = settings.focal_ratio * size
    centre = (size - 1) / 2.0
    return PinholeCamera.look_at(
        target + offset, target, [0.0, 1.0, 0.0], focal, focal, centre, centre, size, size
    )


def sweep(start: float, stop: float, count: int) -> np.ndarray:
    """``count`` values from ``start`` to ``stop`` inclusive (one value: ``start``)."""
    return np.linspace(start, stop, count) if count > 1 else np.array([float(start)])


__all__ = ["ViewSettings", "orbit_camera", "sweep"]

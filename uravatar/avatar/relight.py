"""Relighting previews: the avatar under library environments and its fitted lights, from a few
views, as one labelled sheet (URAvatar Fig. 1 / Fig. 8: the personalized avatar relit).

Library environments (``uravatar.render.environments``) are lat-long radiance maps taken to be
in the body frame. Their absolute scale is arbitrary (a sun thousands of times brighter than its
sky), so each is scaled to the fitted lights' total power, ∫ L dΩ = Σ_k I_k (mean over RGB,
colour kept): the sheet then compares the light's shape and colour at the exposure the avatar
was fitted at, instead of mostly black or clipped tiles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from uravatar.avatar.avatar import Avatar
from uravatar.avatar.views import orbit_camera
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet
from uravatar.model.render import Lighting
from uravatar.render.environments import procedural_environment
from uravatar.render.latlong import latlong_solid_angles
from uravatar.render.lighting import DistantLights
from uravatar.render.prefiltered_environment import PrefilterConfig, prefilter_environment

FITTED = "fitted"  # the label of the fitted lights among environments
LIBRARY_WIDTH = 256  # lat-long width library maps are built at: a 2° sun covers pixels (1.4° each)
# Library maps are prefiltered from 32 × 16 = 512 block lights, the fitted lights' count, so a
# preview costs what the fitted one does (64 × 32 blocks took ~4x longer); a block light keeps its
# pixels' energy and their luminance-weighted direction, so a sun stays where it is.
LIBRARY_PREFILTER = PrefilterConfig(source_width=32)
THUMBNAIL_MEAN = 0.18  # mid-grey: the exposure of environment thumbnails (mean radiance)


@dataclass
class NamedEnvironment:
    """An environment to relight with: its name, its lighting (body frame) and a lat-long
    radiance map [H, 2H, 3] to show it (the map the lighting came from, or the lights drawn)."""

    name: str
    lighting: Lighting
    latlong: np.ndarray


def environment_power(env: np.ndarray) -> float:
    """∫ L dΩ of a lat-long map [H, W, 3], mean over RGB (the total power of distant lights
    drawn by ``lights_to_envmap``, which integrates to Σ I)."""
    weights = latlong_solid_angles(*env.shape[:2])
    return float((np.asarray(env, np.float64).mean(-1) * weights).sum())


def lights_power(lights: DistantLights) -> float:
    """Σ_k I_k of distant lights, mean over RGB."""
    return float(torch.as_tensor(lights.intensities, dtype=torch.float64).mean(-1).sum())


def library_environment(name: str, power: float, width: int = LIBRARY_WIDTH) -> NamedEnvironment:
    """The procedural environment ``name`` (body frame) at ``width`` × width/2, scaled to
    ``power``, with its lighting prefiltered (``LIBRARY_PREFILTER``)."""
    env = procedural_environment(name, width).astype(np.float64)
    env = (env * (power / max(environment_power(env), np.finfo(np.float64).tiny))).astype(np.float32)
    return NamedEnvironment(
        name, prefilter_environment(env, config=LIBRARY_PREFILTER).to(dtype=torch.float32), env
    )


def environment_thumbnail(env: np.ndarray, width: int | None = None) -> np.ndarray:
    """uint8 sRGB preview [width/2, width, 3] of a lat-long map (default its own size) exposed to
    a mean radiance of 0.18 (solid-angle weighted), so dim and bright maps are equally legible."""
    env = np.asarray(env, np.float64)
    weights = latlong_solid_angles(*env.shape[:2])
    mean = float((env.mean(-1) * weights).sum() / weights.sum())
    image = linear_to_srgb_uint8(env * (THUMBNAIL_MEAN / max(mean, np.finfo(np.float64).tiny)))
    if width is None or width == image.shape[1]:
        return image
    return cv2.resize(image, (width, width // 2), interpolation=cv2.INTER_AREA)


def _square(image: np.ndarray) -> np.ndarray:
    """A [h, w] image centred on a black [w, w] tile (lat-long thumbnails beside square renders)."""
    top = (image.shape[1] - image.shape[0]) // 2
    return np.pad(image, ((top, image.shape[1] - image.shape[0] - top), (0, 0), (0, 0)))


def render_tile(avatar: Avatar, camera: PinholeCamera, lighting: Lighting | None = None) -> np.ndarray:
    """uint8 sRGB render of the neutral face, eyes ahead, neck straight."""
    frame = avatar.render(avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3), camera, lighting)
    return linear_to_srgb_uint8(frame.image.numpy())


def relit_sheet(
    avatar: Avatar, environments: Sequence[NamedEnvironment], yaws_deg: Sequence[float], size: int
) -> np.ndarray:
    """uint8 sheet: one row per environment, its thumbnail then the neutral avatar from each yaw."""
    cameras = [orbit_camera(yaw, size) for yaw in yaws_deg]
    tiles, labels = [], []
    for env in environments:
        tiles.append(_square(environment_thumbnail(env.latlong, size)))
        labels.append(env.name)
        for yaw, camera in zip(yaws_deg, cameras):
            tiles.append(render_tile(avatar, camera, env.lighting))
            labels.append(f"yaw {yaw:+.0f}")
    return contact_sheet(tiles, 1 + len(cameras), labels)


__all__ = [
    "FITTED",
    "NamedEnvironment",
    "environment_power",
    "environment_thumbnail",
    "library_environment",
    "lights_power",
    "relit_sheet",
    "render_tile",
]

"""The synthetic world's two light transports behind one interface: `light(mesh)` once per
frame (its result carries `.mesh`), then `render(frame, camera, background)` per view.

- ``rasterized`` (render_gt.py): Lambert + GGX + shadow maps + a surface diffusion of
  irradiance under the environment's median-cut lights; fast, and nearly the FLARE-style
  baseline's own model.
- ``path_traced`` (path_traced.py, Mitsuba 3): subsurface scattering, interreflection and
  occlusion under the whole environment map; seconds per image at the tiny preset.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera
from uravatar.render.environments import median_cut_lights
from uravatar.synth.render_gt import (
    Background,
    GroundTruthRenderer,
    Lights,
    RenderResult,
    RenderSettings,
    SceneMesh,
)
from uravatar.synth.textures import MaterialMaps

RASTERIZED, PATH_TRACED = "rasterized", "path_traced"
LIGHT_TRANSPORTS = (RASTERIZED, PATH_TRACED)


def environment_lights(env: np.ndarray, count: int) -> Lights:
    lights = median_cut_lights(env, count)
    return Lights("directional", lights.directions, lights.irradiance)


@dataclass(frozen=True)
class LightTransport:
    """Which light transport renders the synthetic captures.

    Fields:
        kind: "rasterized" or "path_traced" (LIGHT_TRANSPORTS).
        samples_per_pixel: the path tracer's Monte Carlo samples per pixel.
        seed: the path tracer's sampler seed (a second seed measures its noise).
    """

    kind: str = RASTERIZED
    samples_per_pixel: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in LIGHT_TRANSPORTS:
            raise ValueError(f"light transport must be one of {LIGHT_TRANSPORTS}, got {self.kind!r}")
        if self.samples_per_pixel < 1:
            raise ValueError(f"samples_per_pixel must be at least 1, got {self.samples_per_pixel}")


class FrameRenderer:
    """One subject under one environment, rendered by the chosen light transport."""

    def __init__(self, maps: MaterialMaps, env: np.ndarray, preset: ScalePreset, transport: LightTransport):
        self.env = env
        if transport.kind == PATH_TRACED:
            from uravatar.synth.path_traced import PathTracedRenderer, PathTracedSettings

            self._traced = PathTracedRenderer(
                maps, PathTracedSettings(samples_per_pixel=transport.samples_per_pixel, seed=transport.seed)
            )
            self._raster = None
        else:
            self._traced = None
            self._raster = GroundTruthRenderer(
                maps, RenderSettings(supersample=preset.supersample, shadow_map_size=preset.shadow_map_size)
            )
            self._lights = environment_lights(env, preset.environment_lights)

    def light(self, mesh: SceneMesh) -> Any:
        if self._traced is not None:
            return self._traced.light(mesh, self.env)
        return self._raster.light(mesh, self._lights)

    def render(self, frame: Any, camera: PinholeCamera, background: Background | None = None) -> RenderResult:
        renderer = self._traced if self._traced is not None else self._raster
        return renderer.render(frame, camera, background)


__all__ = [
    "LIGHT_TRANSPORTS",
    "PATH_TRACED",
    "RASTERIZED",
    "FrameRenderer",
    "LightTransport",
    "environment_lights",
]

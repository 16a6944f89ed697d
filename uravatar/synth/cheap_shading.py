"""Scale-preset changes that make the synthetic world's renders cheap without moving a landmark,
a camera or the geometry: no supersampling, a small shadow map, few environment lights and small
textures. For checks of the geometry stages against truth (tests, benchmarks), applied with
``dataclasses.replace(preset, **CHEAP_SHADING)``."""

from __future__ import annotations

CHEAP_SHADING: dict[str, int] = dict(
    supersample=1,
    shadow_map_size=64,
    environment_lights=4,
    texture_size=128,
    eye_texture_size=64,
    environment_width=64,
)

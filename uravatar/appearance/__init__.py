"""Appearance preprocessing of tracked captures: albedo and illumination (URAvatar Sec. 3.2.6),
UV unwrapping into T_mean / G_mean / ΔG, and the initial environment lights (Sec. 3.3.1).

Modules, one job each:
    screen         per-frame screen-space geometry of the tracked mesh (rasterized once)
    illumination   SH shading basis, non-negative SH fits, rotation, dominant direction
    intrinsic      robust alternating least squares: shared albedo, per-frame SH
    albedo         ``estimate_albedo``: the albedo stage's computation (de-lit frames)
    face_region    the template's face region (vertices, texels)
    uv_atlas       xatlas atlas of the template (cached), texel rasterization, resampling
    uv_bake        projecting screen-space images into the atlas and merging frames
    geometry_maps  G_mean and ΔG position maps
    light_init     SH → N non-negative distant lights, previews
    artifacts      the stage folders' files (docs/appearance_stages.md)
"""

from uravatar.appearance.albedo import estimate_albedo
from uravatar.appearance.albedo_settings import AlbedoEstimate, AlbedoSettings
from uravatar.appearance.face_region import (
    FaceRegionSettings,
    face_region_texels,
    face_region_vertices,
    template_face_region,
)
from uravatar.appearance.geometry_maps import geometry_maps, position_maps
from uravatar.appearance.light_init import LightInitSettings, sh_to_lights
from uravatar.appearance.uv_atlas import (
    UVAtlas,
    UVAtlasSettings,
    atlas_texels,
    build_uv_atlas,
    cached_uv_atlas,
    resample_to_atlas,
)
from uravatar.appearance.uv_bake import BakeSettings, UnwrapResult, unwrap_frames

__all__ = [
    "AlbedoEstimate",
    "AlbedoSettings",
    "estimate_albedo",
    "FaceRegionSettings",
    "face_region_texels",
    "face_region_vertices",
    "template_face_region",
    "geometry_maps",
    "position_maps",
    "LightInitSettings",
    "sh_to_lights",
    "UVAtlas",
    "UVAtlasSettings",
    "atlas_texels",
    "build_uv_atlas",
    "cached_uv_atlas",
    "resample_to_atlas",
    "BakeSettings",
    "UnwrapResult",
    "unwrap_frames",
]

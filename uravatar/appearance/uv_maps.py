"""06_uv's maps of a tracked subject in one atlas layout: T_mean baked from the de-lit frames,
G_mean and ΔG from the tracked geometry (URAvatar Sec. 3.2.1 / 3.2.6)."""

from __future__ import annotations

import numpy as np

from uravatar.appearance.geometry_maps import geometry_maps
from uravatar.appearance.inputs import Tracking
from uravatar.appearance.screen import ScreenGeometry, frame_geometries
from uravatar.appearance.uv_atlas import AtlasTexels
from uravatar.appearance.uv_bake import BakeSettings, UnwrapResult, unwrap_frames


def tracked_geometries(tracked: Tracking, masks: np.ndarray) -> list[ScreenGeometry]:
    """Each tracked frame rasterized once, for every stage of a step that needs its screen
    geometry; ``masks`` [K, H, W] give the frame size."""
    height, width = masks.shape[1:3]
    return frame_geometries(
        tracked.vertices,
        tracked.faces,
        tracked.head_R,
        tracked.head_t,
        tracked.K,
        width,
        height,
        masks,
        tracked.weld,
    )


def bake_subject_maps(
    albedo: np.ndarray,
    confidence: np.ndarray,
    tracked: Tracking,
    texels: AtlasTexels,
    settings: BakeSettings,
    geometries: list[ScreenGeometry],
) -> tuple[UnwrapResult, np.ndarray, np.ndarray]:
    """(T_mean, G_mean [S, S, 3], ΔG [K, S, S, 3]) in ``texels``' layout. G_mean is the mean over
    the neutral orbit (the identity's rest shape), over all frames when there is none."""
    t_mean = unwrap_frames(
        albedo,
        confidence,
        tracked.vertices,
        tracked.faces,
        tracked.head_R,
        tracked.head_t,
        tracked.K,
        texels,
        weld=tracked.weld,
        settings=settings,
        geometries=geometries,
    )
    g_mean, delta_g = geometry_maps(
        tracked.vertices, tracked.faces, texels, mean_frames=tracked.static if tracked.static.any() else None
    )
    return t_mean, g_mean, delta_g

"""Unwrapping screen-space images into the UV atlas and merging frames (T_mean, Sec. 3.2.6).

Every texel is a surface point of the tracked mesh. Per frame it is projected into the image,
kept if the z-buffer sees it (not occluded, in front), and sampled bilinearly; its weight
prefers frontal views ((n·v)^p), pixels away from the silhouette (where masks, tracking and
mixed pixels fail) and confident de-lit pixels. Frames are merged by a weighted mean, then
once more with Cauchy weights against that mean, which rejects view-dependent outliers
(highlights) that only some frames see. Texels no frame saw are filled by push-pull
(Gortler et al. 1996) for a seamless map, and reported in the coverage mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from uravatar.appearance.screen import ScreenGeometry, camera_from_pose, frame_geometries, vertex_normals
from uravatar.appearance.uv_atlas import AtlasTexels, interpolate_texels

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True)
class BakeSettings:
    """Fields:
    view_power: texel weight (n·v)^p; default 2 (foreshortened views are blurry).
    min_view_cos: texels seen more grazing than this get no weight; default 0.1.
    silhouette_ramp_px: weight ramps from 0 at the silhouette to 1 this many pixels
        inside; default 6.
    depth_tolerance_px: z-test tolerance in pixel footprints at the texel's depth, divided
        by max(n·v, 0.2) for slanted surfaces; default 1.5.
    robust_scale: σ of the Cauchy reweighting against the first merge, on the log-luminance
        ratio; default 0.15. None: a plain weighted mean.
    min_weight: a texel is covered when its summed weight reaches this; default 0.05 (about
        one frame at 77° or a frontal view 0.3 px from the outline).
    """

    view_power: float = 2.0
    min_view_cos: float = 0.1
    silhouette_ramp_px: float = 6.0
    depth_tolerance_px: float = 1.5
    robust_scale: float | None = 0.15
    min_weight: float = 0.05


@dataclass
class UnwrapResult:
    """Fields:
    texture: [S, S, C] merged map, unseen texels filled (push-pull).
    weight: [S, S] summed weight of the merge.
    coverage: [S, S] bool, texels some frame saw (weight ≥ ``min_weight``).
    per_frame_weight: [K] summed texel weight each frame contributed.
    """

    texture: np.ndarray
    weight: np.ndarray
    coverage: np.ndarray
    per_frame_weight: np.ndarray


REMAP_WIDTH = 4096  # cv2.remap maps must stay below 32767 columns and rows: sample points go in rows of this


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sample [H, W, C] at float pixel coordinates u, v [M] → [M, C] (0 outside)."""
    count = u.shape[0]
    width = max(1, min(count, REMAP_WIDTH))
    rows = -(-count // width)
    pad = rows * width - count
    mapx = np.ascontiguousarray(
        np.pad(u.astype(np.float32), (0, pad), constant_values=-1.0e4).reshape(rows, width)
    )
    mapy = np.ascontiguousarray(
        np.pad(v.astype(np.float32), (0, pad), constant_values=-1.0e4).reshape(rows, width)
    )
    img = np.ascontiguousarray(image.astype(np.float32))
    out = cv2.remap(
        img, mapx, mapy, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    return out.reshape(rows * width, -1)[:count]


def project_texels(
    image: np.ndarray,
    pixel_weight: np.ndarray | None,
    geo: ScreenGeometry,
    camera,
    points: np.ndarray,
    normals: np.ndarray,
    settings: BakeSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's values and weights at texel surface points.

    Args:
        image: [H, W, C] screen-space values (e.g. de-lit albedo).
        pixel_weight: [H, W] per-pixel confidence in [0, 1], or None.
        geo: the frame's ``ScreenGeometry`` (z-buffer, foreground, silhouette distance).
        camera: head → camera ``PinholeCamera``.
        points: [M, 3] texel surface points, head frame; normals: [M, 3] unit normals.
        settings: ``BakeSettings``.

    Returns:
        (values [M, C], weights [M]); weight 0 where the texel is not seen.
    """
    R, t, K = (x.numpy() for x in (camera.R, camera.t, camera.K))
    cam = points @ R.T + t
    z = cam[:, 2]
    front = z > 1e-6
    safe_z = np.where(front, z, 1.0)
    u = (K[0, 0] * cam[:, 0] + K[0, 1] * cam[:, 1]) / safe_z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / safe_z + K[1, 2]
    height, width = geo.depth.shape
    col, row = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    inside = front & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    centre = -R.T @ t
    view = centre - points
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-20)
    cos = np.clip((normals * view).sum(1), 0.0, 1.0)
    zbuf = np.full(points.shape[0], np.inf)
    zbuf[inside] = geo.depth[row[inside], col[inside]]
    footprint = z / K[0, 0]
    tolerance = settings.depth_tolerance_px * footprint / np.maximum(cos, 0.2)
    visible = inside & (z <= zbuf + tolerance) & (cos >= settings.min_view_cos)

    fg = geo.foreground.astype(np.float32)
    pw = fg if pixel_weight is None else fg * np.asarray(pixel_weight, np.float32)
    stack = np.concatenate(
        [image * pw[..., None], pw[..., None], geo.silhouette_distance[..., None]], axis=-1
    )
    sampled = _bilinear(stack, u, v)
    channels = image.shape[-1]
    mass = sampled[:, channels]
    values = sampled[:, :channels] / np.maximum(mass, 1e-8)[:, None]
    ramp = np.clip(sampled[:, channels + 1] / settings.silhouette_ramp_px, 0.0, 1.0)
    weight = np.where(visible, mass * ramp * cos**settings.view_power, 0.0)
    return values, weight


def push_pull_fill(texture: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fills unknown texels of [S, S, C] from known ones [S, S] by push-pull: average down an
    image pyramid with weights, then fill every level's holes from the coarser level."""
    values = np.asarray(texture, np.float64) * known[..., None]
    weights = known.astype(np.float64)
    levels = [(values, weights)]
    while min(values.shape[:2]) > 1:
        h, w = values.shape[:2]
        hh, ww = (h + 1) // 2, (w + 1) // 2
        pv = np.zeros((hh * 2, ww * 2, values.shape[2]))
        pw = np.zeros((hh * 2, ww * 2))
        pv[:h, :w], pw[:h, :w] = values, weights
        values = pv.reshape(hh, 2, ww, 2, -1).sum((1, 3))
        weights = pw.reshape(hh, 2, ww, 2).sum((1, 3))
        levels.append((values, weights))
    filled = levels[-1][0] / np.maximum(levels[-1][1], 1e-12)[..., None]
    for values, weights in reversed(levels[:-1]):
        h, w = values.shape[:2]
        up = np.repeat(np.repeat(filled, 2, axis=0), 2, axis=1)[:h, :w]
        up = cv2.GaussianBlur(up.astype(np.float64), (3, 3), 0) if min(h, w) >= 3 else up
        own = values / np.maximum(weights, 1e-12)[..., None]
        alpha = np.clip(weights, 0.0, 1.0)[..., None]
        filled = alpha * own + (1.0 - alpha) * up
    out = np.asarray(texture, np.float64).copy()
    out[~known] = filled[~known]
    return out


def unwrap_frames(
    images: np.ndarray,
    pixel_weights: np.ndarray | None,
    vertices: np.ndarray,
    faces: np.ndarray,
    head_R: np.ndarray,
    head_t: np.ndarray,
    K: np.ndarray,
    texels: AtlasTexels,
    masks: np.ndarray | None = None,
    weld: np.ndarray | None = None,
    settings: BakeSettings | None = None,
    geometries: list[ScreenGeometry] | None = None,
) -> UnwrapResult:
    """Bakes K screen-space images into the atlas and merges them (T_mean from de-lit albedo).

    Args:
        images: [K, H, W, C] screen-space values (linear).
        pixel_weights: [K, H, W] confidences (e.g. ``AlbedoEstimate.confidence``), or None.
        vertices: [K, V, 3] tracked head-frame vertices; faces: [F, 3].
        head_R: [K, 3, 3], head_t: [K, 3] head → camera; K: [K, 3, 3] intrinsics.
        texels: ``uv_atlas.atlas_texels`` of the atlas.
        masks: [K, H, W] person masks (used when ``geometries`` is None).
        weld: [V] canonical vertex ids for smooth normals.
        settings: ``BakeSettings``.
        geometries: precomputed ``screen.frame_geometries``.
    """
    st = settings or BakeSettings()
    images = np.asarray(images)
    num_frames, height, width, channels = images.shape
    if geometries is None:
        geometries = frame_geometries(vertices, faces, head_R, head_t, K, width, height, masks, weld)
    covered = texels.covered
    m = int(covered.sum())
    values = np.zeros((num_frames, m, channels))
    weights = np.zeros((num_frames, m))
    for k in range(num_frames):
        cam = camera_from_pose(head_R[k], head_t[k], K[k], width, height)
        points = interpolate_texels(texels, faces, np.asarray(vertices[k], np.float64))[covered]
        normals = interpolate_texels(texels, faces, vertex_normals(vertices[k], faces, weld))[covered]
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)
        pw = None if pixel_weights is None else pixel_weights[k]
        values[k], weights[k] = project_texels(
            np.asarray(images[k], np.float64), pw, geometries[k], cam, points, normals, st
        )

    merged = _weighted_mean(values, weights)
    if st.robust_scale is not None:
        ratio = (
            np.log(np.maximum(_brightness(values), 1e-4))
            - np.log(np.maximum(_brightness(merged), 1e-4))[None]
        )
        weights = weights / (1.0 + (ratio / st.robust_scale) ** 2)
        merged = _weighted_mean(values, weights)
    total = weights.sum(0)
    coverage_flat = total >= st.min_weight
    texture = np.zeros(covered.shape + (channels,))
    texture[covered] = merged
    coverage = np.zeros(covered.shape, bool)
    coverage[covered] = coverage_flat
    weight_map = np.zeros(covered.shape)
    weight_map[covered] = total
    return UnwrapResult(
        texture=push_pull_fill(texture, coverage),
        weight=weight_map,
        coverage=coverage,
        per_frame_weight=weights.sum(1),
    )


def _brightness(values: np.ndarray) -> np.ndarray:
    """Luminance of RGB values [..., 3], the channel mean otherwise."""
    return values @ LUMINANCE if values.shape[-1] == 3 else values.mean(-1)


def _weighted_mean(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    total = weights.sum(0)
    return (weights[..., None] * values).sum(0) / np.maximum(total, 1e-12)[:, None]

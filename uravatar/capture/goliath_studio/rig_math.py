"""Pure functions of the camera rig and its images: KRT parsing, intrinsics rescaling, sensor scale, linearisation, where the subject is, which cameras and frames to keep, masks and detection images."""

from __future__ import annotations

import cv2
import numpy as np

from uravatar.capture.goliath_studio.assumptions import (
    GOLIATH_STUDIO,
    MASK_FOREGROUND,
    MAX_CONDITION,
    TINY,
    GoliathStudioAssumptions,
    StudioImportSettings,
)
from uravatar.io.color import linear_to_srgb_uint8


def parse_krt(
    entry: dict, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One KRT entry → (K [3, 3], R [3, 3], t [3]) float64, world→camera, Goliath units.

    K and T are stored transposed (`T.T[:3, :4]` = `[R|t]`). Raises ValueError when the
    shapes are wrong or R is not a rotation."""
    K = np.asarray(entry[assumptions.k_key], dtype=np.float64)
    T = np.asarray(entry[assumptions.t_key], dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K has shape {K.shape} and T {T.shape}; expected 3x3 and 4x4")
    if assumptions.transposed:
        K, T = K.T, T.T
    Rt = T[:3, :4]
    R, t = Rt[:, :3], Rt[:, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise ValueError("T's rotation part is not a rotation (orthonormal, det +1)")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"K {K.tolist()} is not a pinhole intrinsic matrix")
    return K, R, t


def scale_intrinsics(
    K: np.ndarray, sx: float, sy: float, pixel_centre: float = GOLIATH_STUDIO.pixel_centre
) -> np.ndarray:
    """K [3, 3] for an image resized by (sx, sy): f' = f·s, c' = (c + 0.5)·s − 0.5 (pixel
    edges scale, centres at integers; the rule the goliath loader applies with s = 1/2)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + pixel_centre) * sx - pixel_centre
    out[1, 2] = (K[1, 2] + pixel_centre) * sy - pixel_centre
    return out


def sensor_scale(
    width: int, height: int, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO
) -> tuple[float, float] | None:
    """(sx, sy) from the sensor K is given for to a decoded `width`×`height` image, with the
    sensor's orientation matched to the image's; None when the aspect ratios disagree by more
    than `size_tolerance_px`."""
    long_side, short_side = max(assumptions.sensor_size), min(assumptions.sensor_size)
    sensor_w, sensor_h = (long_side, short_side) if width >= height else (short_side, long_side)
    sx, sy = width / sensor_w, height / sensor_h
    if (
        abs(height - sensor_h * sx) > assumptions.size_tolerance_px
        or abs(width - sensor_w * sy) > assumptions.size_tolerance_px
    ):
        return None
    return sx, sy


def to_linear(raw: np.ndarray, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO) -> np.ndarray:
    """Decoded RGB code values [H, W, 3] (uint8, or uint16 brought to 0..255) → scene linear
    float32: (raw − black level) · white balance / code_max, clamped (goliath loader)."""
    scale = assumptions.code_max / 65535.0 if raw.dtype == np.uint16 else 1.0
    values = raw.astype(np.float32) * np.float32(scale)
    values = (values - np.asarray(assumptions.black_level, np.float32)) * np.asarray(
        assumptions.white_balance, np.float32
    )
    low, high = assumptions.linear_range
    return np.clip(values / np.float32(assumptions.code_max), low, high).astype(np.float32)


def rig_focus(centres: np.ndarray, axes: np.ndarray) -> np.ndarray | None:
    """The point [3] nearest all cameras' optical axes (least squares; centres [N, 3], unit
    axes [N, 3]), i.e. where the rig looks: the subject. None when the axes are (nearly)
    parallel or fewer than two."""
    projectors = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    A, b = projectors.sum(axis=0), (projectors @ centres[:, :, None]).sum(axis=0)[:, 0]
    if len(centres) < 2 or np.linalg.cond(A) > MAX_CONDITION:
        return None
    return np.linalg.solve(A, b)


def subject_distance(centres: np.ndarray, axes: np.ndarray) -> float | None:
    """Median distance (unit of `centres`) from the cameras to :func:`rig_focus`, or None."""
    focus = rig_focus(centres, axes)
    return None if focus is None else float(np.median(np.linalg.norm(centres - focus, axis=1)))


def spread_cameras(centres: np.ndarray, count: int, focus: np.ndarray | None = None) -> list[int]:
    """Indices of `count` cameras spread evenly over the rig: farthest-point sampling of the
    unit directions from `focus` (default: the centres' centroid) to the cameras, starting at
    the camera nearest the mean direction (the middle of a rig that covers the front).
    Returned sorted."""
    n = len(centres)
    if count >= n:
        return list(range(n))
    directions = centres - (centres.mean(axis=0) if focus is None else focus)
    directions = directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), TINY)
    chosen = [int(np.argmax(directions @ directions.mean(axis=0)))]
    distance = np.linalg.norm(directions - directions[chosen[0]], axis=1)
    while len(chosen) < count:
        pick = int(np.argmax(distance))
        chosen.append(pick)
        distance = np.minimum(distance, np.linalg.norm(directions - directions[pick], axis=1))
    return sorted(chosen)


def spread_indices(total: int, count: int | None) -> list[int]:
    """`count` indices of 0..total−1 spread evenly (all when count is None or ≥ total)."""
    if count is None or count >= total:
        return list(range(total))
    return sorted(set(np.linspace(0, total - 1, max(count, 1)).round().astype(int).tolist()))


def foreground_mask(
    labels: np.ndarray, width: int, height: int, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO
) -> np.ndarray:
    """Part labels [H', W'] or [H', W', C] → uint8 0/255 [height, width], foreground where a
    label ≠ background_label; resized (area or linear filter, then > 0.5) when sizes differ."""
    labels = np.asarray(labels)
    fg = labels != assumptions.background_label
    if fg.ndim == 3:
        fg = fg.any(axis=2)
    if fg.shape != (height, width):
        shrink = width < fg.shape[1]
        resized = cv2.resize(
            fg.astype(np.float32),
            (width, height),
            interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR,
        )
        fg = resized > 0.5
    return np.where(fg, MASK_FOREGROUND, 0).astype(np.uint8)


def detection_image(linear: np.ndarray, settings: StudioImportSettings) -> np.ndarray:
    """sRGB uint8 [H, W, 3] for the face detector: the view brightened so its
    `detect_percentile` value maps to `detect_white` (gain in [1, detect_max_gain])."""
    level = float(np.percentile(linear, settings.detect_percentile))
    gain = (
        settings.detect_max_gain
        if level <= 0
        else float(np.clip(settings.detect_white / level, 1.0, settings.detect_max_gain))
    )
    return linear_to_srgb_uint8(linear * gain)

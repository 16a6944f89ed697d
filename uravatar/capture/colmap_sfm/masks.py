"""COLMAP's feature masks: the room (static background) or the head, from the person segmentation."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from uravatar.capture.colmap_sfm.settings import (
    MASK_HEAD,
    MASK_IGNORE,
    MASK_KEEP,
    MASK_MODES,
    MASK_NONE,
    MASK_STATIC,
    NEUTRAL_SEGMENTS,
    FrameSet,
)
from uravatar.io.images import write_png


def _margin_kernel(width: int, height: int, margin: float) -> np.ndarray | None:
    radius = int(round(margin * max(width, height)))
    return (
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)) if radius > 0 else None
    )


def colmap_mask(person: np.ndarray, neutral: bool, mode: str, margin: float) -> np.ndarray:
    """One COLMAP mask (uint8 [H, W], 0 = no features there) from a person mask (uint8,
    > 0 = person) for a frame of a neutral segment or not, per mask ``mode`` (module docstring).
    In ``static`` mode the neutral frames lose only a band of ``margin`` either side of the
    silhouette: a feature there mixes head and room, two depths, and is no 3D point (on the
    tiny scan such features bent the orbit by up to 2°)."""
    height, width = person.shape[:2]
    fg = (person > 0).astype(np.uint8)
    kernel = _margin_kernel(width, height, margin)
    if mode == MASK_NONE:
        return np.full((height, width), MASK_KEEP, np.uint8)
    if mode == MASK_STATIC and neutral:
        if kernel is None:
            return np.full((height, width), MASK_KEEP, np.uint8)
        band = (cv2.dilate(fg, kernel) > 0) & ~(cv2.erode(fg, kernel) > 0)
        return np.where(band, MASK_IGNORE, MASK_KEEP).astype(np.uint8)
    if mode == MASK_STATIC:
        grown = cv2.dilate(fg, kernel) if kernel is not None else fg
        return np.where(grown > 0, MASK_IGNORE, MASK_KEEP).astype(np.uint8)
    if mode == MASK_HEAD:
        if not neutral:
            return np.full((height, width), MASK_IGNORE, np.uint8)
        shrunk = cv2.erode(fg, kernel) if kernel is not None else fg
        return np.where(shrunk > 0, MASK_KEEP, MASK_IGNORE).astype(np.uint8)
    raise ValueError(f"unknown mask mode {mode!r}; use one of {MASK_MODES}")


def write_colmap_masks(
    mask_dir: Path,
    frames: FrameSet,
    person_masks: Sequence[np.ndarray],
    mode: str,
    margin: float,
    neutral_segments: Sequence[str] = NEUTRAL_SEGMENTS,
) -> None:
    """COLMAP's mask files ``{image name}.png`` in ``mask_dir`` (COLMAP's naming)."""
    neutral = frames.neutral(neutral_segments)
    for name, person, is_neutral in zip(frames.names, person_masks, neutral):
        write_png(mask_dir / f"{name}.png", colmap_mask(person, bool(is_neutral), mode, margin))

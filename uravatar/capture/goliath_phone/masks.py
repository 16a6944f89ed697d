"""segmentations_fgbg.zip entries → masks: segmentations told apart from visualizations by name and content."""

from __future__ import annotations

import re

import cv2
import numpy as np

from uravatar.capture.goliath_phone.archive import decode_image
from uravatar.capture.goliath_phone.assumptions import GOLIATH_PHONE, GoliathPhoneAssumptions


def classify_segmentation(
    image: np.ndarray, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> tuple[str, str]:
    """A decoded segmentations_fgbg.zip PNG → ("mask" | "visualization" | "unclear", what was
    seen). A mask is grey (one channel, or equal colour channels) with few levels or nearly
    two-valued; a visualization is a colour image with many colours (an overlay). Pixels are
    subsampled to about 65k for speed."""
    step = max(1, int(np.sqrt(image.shape[0] * image.shape[1] / 65536.0)))
    sample = image[::step, ::step]
    if sample.ndim == 3 and sample.shape[2] >= 3:
        colour = sample[:, :, :3].astype(np.int64)
        spread = colour.max(axis=2) - colour.min(axis=2)
        colour_share = float((spread > assumptions.mask_channel_tolerance).mean())
        if colour_share > assumptions.mask_colour_share:
            packed = (colour[..., 0] << 32) | (colour[..., 1] << 16) | colour[..., 2]
            colours = int(np.unique(packed).size)
            if colours > assumptions.mask_max_levels:
                return (
                    "visualization",
                    f"colour, {colour_share:.0%} of pixels with unequal channels, {colours} colours",
                )
            return "unclear", f"colour with only {colours} colours (a colour-coded mask?)"
        grey = sample[:, :, 0]
    else:
        grey = sample if sample.ndim == 2 else sample[:, :, 0]
    _, counts = np.unique(grey, return_counts=True)
    top_two = float(np.sort(counts)[-2:].sum() / grey.size)
    if counts.size <= assumptions.mask_max_levels or top_two >= assumptions.mask_binary_share:
        return "mask", f"grey, {counts.size} levels, two commonest cover {top_two:.0%}"
    return (
        "unclear",
        f"grey with {counts.size} levels, two commonest cover only {top_two:.0%} (not near-binary)",
    )


def named_visualization(name: str, assumptions: GoliathPhoneAssumptions) -> bool:
    return bool(set(re.findall(r"[a-z]+", name.lower())) & set(assumptions.mask_visualization_words))


def mask_from_image(
    image: np.ndarray, width: int, height: int, assumptions: GoliathPhoneAssumptions
) -> np.ndarray:
    if image.ndim == 3:
        image = image[:, :, 0]
    scale = 65535.0 if image.dtype == np.uint16 else 255.0 if image.dtype == np.uint8 else 1.0
    mask = np.where(image.astype(np.float32) / scale > assumptions.mask_foreground, 255, 0).astype(np.uint8)
    if mask.shape != (height, width):
        mask = cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)
    return mask


def parse_mask(
    data: bytes, name: str, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> np.ndarray:
    """One segmentations_fgbg.zip entry → uint8 0/255 [height, width]."""
    return mask_from_image(decode_image(data, name), width, height, assumptions)

"""sRGB <-> linear conversions (IEC 61966-2-1) and integer quantisation.

Both the numpy and the torch paths evaluate the standard's piecewise curve here, with the
constants colour-science uses (tests/test_io.py holds both to colour-science's values). The numpy
path does not call colour-science itself: importing it (its plotting, pandas and matplotlib) took
about 1.6 s on a loaded 2-core machine, and every step process reads or writes sRGB images.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is heavy; only the *_torch functions need it
    import torch

UINT8_MAX = 255
UINT16_MAX = 65535

# IEC 61966-2-1 constants. The encoded-side threshold is derived from the
# linear one exactly as colour-science does, so both implementations switch
# branch at the same value.
SRGB_LINEAR_THRESHOLD = 0.0031308
SRGB_LINEAR_SLOPE = 12.92
SRGB_ENCODED_THRESHOLD = SRGB_LINEAR_THRESHOLD * SRGB_LINEAR_SLOPE
SRGB_GAMMA = 2.4
SRGB_SCALE = 1.055
SRGB_OFFSET = 0.055


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] (clipped) -> linear, float32, same shape."""
    v = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    linear = np.where(
        v <= SRGB_ENCODED_THRESHOLD, v / SRGB_LINEAR_SLOPE, ((v + SRGB_OFFSET) / SRGB_SCALE) ** SRGB_GAMMA
    )
    return linear.astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values (clipped to [0, 1]) -> sRGB-encoded float32, same shape."""
    linear = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    encoded = np.where(
        linear <= SRGB_LINEAR_THRESHOLD,
        linear * SRGB_LINEAR_SLOPE,
        SRGB_SCALE * linear ** (1.0 / SRGB_GAMMA) - SRGB_OFFSET,
    )
    return encoded.astype(np.float32)


def _quantize(x01: np.ndarray, max_value: int, dtype: type[np.integer]) -> np.ndarray:
    # NaN would otherwise cast to an arbitrary integer
    values = np.nan_to_num(np.asarray(x01, dtype=np.float64), nan=0.0)
    return np.clip(np.rint(values * max_value), 0, max_value).astype(dtype)


def to_uint8(x01: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> uint8 (rounded, clipped; NaN -> 0), same shape."""
    return _quantize(x01, UINT8_MAX, np.uint8)


def to_uint16(x01: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> uint16 (rounded, clipped; NaN -> 0), same shape."""
    return _quantize(x01, UINT16_MAX, np.uint16)


def linear_to_srgb_uint8(x: np.ndarray) -> np.ndarray:
    """Linear image [..., C] float -> sRGB uint8 [..., C] (the usual preview conversion)."""
    return to_uint8(linear_to_srgb(x))


def srgb_uint8_to_linear(img_u8: np.ndarray) -> np.ndarray:
    """sRGB uint8 image [..., C] -> linear float32 [..., C] in [0, 1]."""
    img_u8 = np.asarray(img_u8)
    if img_u8.dtype != np.uint8:
        raise TypeError(f"srgb_uint8_to_linear expects uint8, got {img_u8.dtype}")
    return srgb_to_linear(img_u8.astype(np.float32) / UINT8_MAX)


def srgb_to_linear_torch(x: "torch.Tensor") -> "torch.Tensor":
    """Differentiable sRGB -> linear for tensors of any shape (input clamped to [0, 1])."""
    import torch

    x = x.clamp(0.0, 1.0)
    low = x / SRGB_LINEAR_SLOPE
    # clamp inside the power so the unused branch cannot produce NaN gradients
    high = ((x.clamp_min(SRGB_ENCODED_THRESHOLD) + SRGB_OFFSET) / SRGB_SCALE) ** SRGB_GAMMA
    return torch.where(x <= SRGB_ENCODED_THRESHOLD, low, high)


def linear_to_srgb_torch(x: "torch.Tensor") -> "torch.Tensor":
    """Differentiable linear -> sRGB for tensors of any shape (input clamped to [0, 1])."""
    import torch

    x = x.clamp(0.0, 1.0)
    low = x * SRGB_LINEAR_SLOPE
    # pow(0, 1/2.4) has an infinite derivative; keep the unused branch away from 0
    high = SRGB_SCALE * x.clamp_min(SRGB_LINEAR_THRESHOLD) ** (1.0 / SRGB_GAMMA) - SRGB_OFFSET
    return torch.where(x <= SRGB_LINEAR_THRESHOLD, low, high)

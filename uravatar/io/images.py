"""Image file I/O: EXR (OpenEXR 3.x), PNG / Radiance HDR (OpenCV), previews.

All in-memory images are RGB(A) channel order, [H, W] or [H, W, C]; OpenCV's
BGR order never leaks out of this module. Writes are atomic and byte
deterministic for identical input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import OpenEXR

from uravatar.io.atomic import atomic_path, atomic_write_bytes
from uravatar.io.color import linear_to_srgb_uint8, srgb_to_linear, to_uint8

EXR_COMPRESSION = OpenEXR.ZIP_COMPRESSION
EXR_DEFAULT_CHANNELS: dict[int, tuple[str, ...]] = {
    1: ("Y",),
    3: ("R", "G", "B"),
    4: ("R", "G", "B", "A"),
}
# read order for well-known channels; anything else follows, sorted by name
EXR_CANONICAL_ORDER = ("R", "G", "B", "A")

PNG_COMPRESSION_LEVEL = 3  # explicit so bytes do not depend on OpenCV's default
PNG_DTYPES = (np.uint8, np.uint16)
UINT8_MAX = 255
UINT16_MAX = 65535
RGB_CHANNELS = 3
RGBA_CHANNELS = 4

LINEAR_SUFFIXES = (".exr", ".hdr")
SRGB_SUFFIXES = (".png", ".jpg", ".jpeg")

SHEET_BACKGROUND = 0
LABEL_FONT = cv2.FONT_HERSHEY_SIMPLEX
LABEL_FONT_SCALE = 0.4
LABEL_THICKNESS = 1
LABEL_OUTLINE_THICKNESS = 3  # dark halo keeps labels readable on bright tiles
LABEL_MARGIN_PX = 3
LABEL_COLOR = (255, 255, 255)
LABEL_OUTLINE_COLOR = (0, 0, 0)


# --------------------------------------------------------------------- EXR


def _as_hwc(image: np.ndarray) -> np.ndarray:
    """[H, W] -> [H, W, 1]; [H, W, C] unchanged."""
    image = np.asarray(image)
    if image.ndim == 2:
        return image[:, :, None]
    if image.ndim != 3:
        raise ValueError(f"expected an [H, W] or [H, W, C] image, got shape {image.shape}")
    return image


def _exr_channel_names(num_channels: int, channel_names: Sequence[str] | None) -> tuple[str, ...]:
    if channel_names is None:
        if num_channels not in EXR_DEFAULT_CHANNELS:
            raise ValueError(
                f"an image with {num_channels} channels needs explicit channel_names "
                f"(defaults exist for {sorted(EXR_DEFAULT_CHANNELS)} channels)"
            )
        return EXR_DEFAULT_CHANNELS[num_channels]
    names = tuple(channel_names)
    if len(names) != num_channels or len(set(names)) != len(names):
        raise ValueError(f"need {num_channels} unique channel names, got {names}")
    return names


def write_exr(
    path: str | Path,
    image: np.ndarray,
    *,
    half: bool = True,
    channel_names: Sequence[str] | None = None,
) -> Path:
    """Write a scanline, ZIP-compressed EXR.

    Args:
        image: [H, W] or [H, W, C] float. C=1 -> "Y", C=3 -> "R","G","B",
            C=4 -> "R","G","B","A"; other C need ``channel_names``.
        half: store float16 (values beyond +-65504 become inf) instead of float32.
    """
    hwc = _as_hwc(image)
    names = _exr_channel_names(hwc.shape[2], channel_names)
    dtype = np.float16 if half else np.float32
    channels = {name: np.ascontiguousarray(hwc[:, :, index], dtype=dtype) for index, name in enumerate(names)}
    # OpenEXR 3.x writes no timestamp/creator attributes by default, so these
    # header fields alone make the bytes reproducible (checked in tests).
    header = {"compression": EXR_COMPRESSION, "type": OpenEXR.scanlineimage}
    final = Path(path)
    with atomic_path(final) as tmp:
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(tmp))
    return final


def _widen_half(pixels: np.ndarray) -> np.ndarray:
    """Copy of ``pixels``; float16 widened to float32, other dtypes kept."""
    return pixels.astype(np.float32 if pixels.dtype == np.float16 else pixels.dtype, copy=True)


def read_exr_channels(path: str | Path) -> dict[str, np.ndarray]:
    """Read every channel of the first part: name -> [H, W].

    Half channels are widened to float32; float32 and uint32 keep their dtype.
    """
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        # copy out: the pixel buffers belong to the File object
        return {name: _widen_half(channel.pixels) for name, channel in exr.channels().items()}


def exr_channel_order(names: Sequence[str]) -> list[str]:
    """R, G, B, A (those present) first, then the remaining names sorted."""
    canonical = [name for name in EXR_CANONICAL_ORDER if name in names]
    return canonical + sorted(name for name in names if name not in EXR_CANONICAL_ORDER)


def read_exr(path: str | Path) -> np.ndarray:
    """Read an EXR as float32 [H, W, C] in :func:`exr_channel_order` order."""
    channels = read_exr_channels(path)
    order = exr_channel_order(list(channels))
    return np.stack([channels[name].astype(np.float32) for name in order], axis=-1)


# --------------------------------------------------------------------- PNG / HDR


def _rgb_to_bgr(image: np.ndarray) -> np.ndarray:
    """Swap RGB(A) <-> BGR(A) for [H, W, 3|4]; [H, W] passes through."""
    if image.ndim == 2:
        return image
    if image.shape[2] == RGB_CHANNELS:
        return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if image.shape[2] == RGBA_CHANNELS:
        return cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA)
    raise ValueError(f"expected 1, 3 or 4 channels, got shape {image.shape}")


_bgr_to_rgb = _rgb_to_bgr  # the swap is its own inverse


def _squeeze_single_channel(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim not in (2, 3):
        raise ValueError(f"expected an [H, W] or [H, W, C] image, got shape {image.shape}")
    return image


def _encode(extension: str, image: np.ndarray, params: Sequence[int] = ()) -> bytes:
    ok, buffer = cv2.imencode(extension, np.ascontiguousarray(image), list(params))
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.dtype} {image.shape} image as {extension}")
    return buffer.tobytes()


def _decode(path: str | Path, flags: int) -> np.ndarray:
    # imdecode on raw bytes instead of imread: same decoders, but missing files
    # raise FileNotFoundError instead of returning None, and any path works.
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, flags)
    if image is None:
        raise ValueError(f"OpenCV could not decode image file {path}")
    return image


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 or uint16 image, [H, W] (grey) or [H, W, 3|4] RGB(A)."""
    image = _squeeze_single_channel(image)
    if image.dtype not in PNG_DTYPES:
        raise TypeError(f"PNG images must be uint8 or uint16, got {image.dtype}")
    return _encode(".png", _rgb_to_bgr(image), (cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION_LEVEL))


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a PNG atomically.

    Args:
        image: uint8 or uint16, [H, W] (grey) or [H, W, 3|4] RGB(A).
    """
    return atomic_write_bytes(path, encode_png(image))


def read_png(path: str | Path) -> np.ndarray:
    """Read a PNG (or any 8/16-bit OpenCV format): [H, W] or [H, W, 3|4] RGB(A), dtype kept."""
    return _bgr_to_rgb(_decode(path, cv2.IMREAD_UNCHANGED))


def read_hdr(path: str | Path) -> np.ndarray:
    """Read a Radiance .hdr as float32 [H, W, 3] RGB (linear)."""
    image = _decode(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
    return _bgr_to_rgb(image).astype(np.float32, copy=False)


def write_hdr(path: str | Path, image: np.ndarray) -> Path:
    """Write a Radiance .hdr (RGBE, RLE) atomically.

    Args:
        image: float [H, W] or [H, W, 3] RGB linear. Negative values are
            clipped to 0 (RGBE cannot store them); precision is about 1/128 of
            each pixel's largest channel.
    """
    image = _squeeze_single_channel(image)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], RGB_CHANNELS, axis=2)
    if image.shape[2] != RGB_CHANNELS:
        raise ValueError(f"write_hdr expects [H, W] or [H, W, 3], got shape {image.shape}")
    rgb = np.clip(image.astype(np.float32), 0.0, None)
    return atomic_write_bytes(path, _encode(".hdr", _rgb_to_bgr(rgb)))


# --------------------------------------------------------------------- linear loading / previews


def _to_rgb3(image: np.ndarray) -> np.ndarray:
    """[H, W], [H, W, 1] -> grey replicated; [H, W, >=3] -> first three (alpha dropped)."""
    hwc = _as_hwc(image)
    if hwc.shape[2] == 1:
        return np.repeat(hwc, RGB_CHANNELS, axis=2)
    if hwc.shape[2] < RGB_CHANNELS:
        raise ValueError(f"cannot interpret a {hwc.shape[2]}-channel image as RGB")
    return hwc[:, :, :RGB_CHANNELS]


def read_linear_image(path: str | Path) -> np.ndarray:
    """Read any supported image as linear float32 [H, W, 3] RGB.

    .exr / .hdr are taken as already linear; .png / .jpg / .jpeg are sRGB
    decoded (8-bit scaled by 255, 16-bit by 65535). Grey is replicated, alpha dropped.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        return np.ascontiguousarray(_to_rgb3(read_exr(path)), dtype=np.float32)
    if suffix == ".hdr":
        return read_hdr(path)
    if suffix in SRGB_SUFFIXES:
        raw = read_png(path)
        scale = UINT16_MAX if raw.dtype == np.uint16 else UINT8_MAX
        return srgb_to_linear(_to_rgb3(raw).astype(np.float32) / scale)
    raise ValueError(
        f"unsupported image suffix {path.suffix!r} for {path}; "
        f"expected one of {LINEAR_SUFFIXES + SRGB_SUFFIXES}"
    )


def write_preview_png(path: str | Path, linear: np.ndarray, exposure: float = 1.0) -> Path:
    """Linear float [H, W], [H, W, 3] or [H, W, 4] -> exposed, sRGB-encoded uint8 PNG.

    Alpha (4th channel) is neither exposed nor gamma-encoded.
    """
    hwc = _as_hwc(np.asarray(linear, dtype=np.float32))
    colour_part = linear_to_srgb_uint8(hwc[:, :, :RGB_CHANNELS] * exposure)
    if hwc.shape[2] == RGBA_CHANNELS:
        colour_part = np.concatenate([colour_part, to_uint8(hwc[:, :, RGB_CHANNELS:])], axis=2)
    elif hwc.shape[2] not in (1, RGB_CHANNELS):
        raise ValueError(f"write_preview_png expects 1, 3 or 4 channels, got shape {hwc.shape}")
    return write_png(path, colour_part)


def _draw_label(tile: np.ndarray, text: str) -> None:
    """Draw ``text`` in the tile's top-left corner (in place)."""
    (_, text_height), _ = cv2.getTextSize(text, LABEL_FONT, LABEL_FONT_SCALE, LABEL_THICKNESS)
    origin = (LABEL_MARGIN_PX, LABEL_MARGIN_PX + text_height)
    strokes = ((LABEL_OUTLINE_COLOR, LABEL_OUTLINE_THICKNESS), (LABEL_COLOR, LABEL_THICKNESS))
    for color, thickness in strokes:
        cv2.putText(tile, text, origin, LABEL_FONT, LABEL_FONT_SCALE, color, thickness, cv2.LINE_AA)


def _letterbox(tile: np.ndarray, height: int, width: int) -> np.ndarray:
    """Fit ``tile`` [h, w, 3] into [height, width, 3] without distorting it."""
    scale = min(height / tile.shape[0], width / tile.shape[1])
    h, w = max(1, round(tile.shape[0] * scale)), max(1, round(tile.shape[1] * scale))
    resized = cv2.resize(tile, (w, h), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    out = np.full((height, width, tile.shape[2]), SHEET_BACKGROUND, dtype=np.uint8)
    top, left = (height - h) // 2, (width - w) // 2
    out[top : top + h, left : left + w] = resized
    return out


def contact_sheet(
    images: Sequence[np.ndarray],
    columns: int,
    labels: Sequence[str] | None = None,
    pad: int = 2,
) -> np.ndarray:
    """Tile images into one uint8 [rows*H + (rows+1)*pad, cols*W + (cols+1)*pad, 3] sheet.

    Args:
        images: uint8 [H, W, 3] (or [H, W] grey); each is fitted into the first's size
            keeping its aspect ratio (letterboxed on the background colour).
        columns: tiles per row (clamped to the number of images).
        labels: optional text drawn in each tile's top-left corner.
        pad: background gap in pixels between and around tiles.
    """
    if not images:
        raise ValueError("contact_sheet needs at least one image")
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"got {len(labels)} labels for {len(images)} images")
    tiles = [np.ascontiguousarray(_to_rgb3(np.asarray(image, dtype=np.uint8))) for image in images]
    height, width = tiles[0].shape[:2]
    columns = min(columns, len(tiles))
    rows = math.ceil(len(tiles) / columns)
    sheet = np.full(
        (rows * height + (rows + 1) * pad, columns * width + (columns + 1) * pad, RGB_CHANNELS),
        SHEET_BACKGROUND,
        dtype=np.uint8,
    )
    for index, tile in enumerate(tiles):
        if tile.shape[:2] != (height, width):
            tile = _letterbox(tile, height, width)
        tile = tile.copy()
        if labels is not None and labels[index]:
            _draw_label(tile, str(labels[index]))
        row, column = divmod(index, columns)
        top = pad + row * (height + pad)
        left = pad + column * (width + pad)
        sheet[top : top + height, left : left + width] = tile
    return sheet


def outline(
    image_u8: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int] = (255, 255, 0)
) -> np.ndarray:
    """A copy of the uint8 image [H, W, 3] with the outer contours of ``mask`` [H, W] drawn 1 px wide."""
    out = image_u8.copy()
    contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, colour, 1)
    return out

"""Intrinsics of a phone still from its EXIF: the 35 mm-equivalent focal length.

Phones write ``FocalLengthIn35mmFilm`` (tag 0xA405) into JPEG, HEIC and DNG stills: the focal
length of a full-frame lens with the same field of view. CIPA DC-008 defines the equivalence on
the diagonal (a 36×24 mm frame, 43.27 mm across), so for an image of W×H pixels

    f_px = f_35 / 43.27 × sqrt(W² + H²),

with square pixels and the principal point at the centre. Where the 35 mm value is missing, the
true focal length (0x920A) with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit`` gives f in
pixels directly. A value outside 10-200 mm equivalent (wider than any phone's ultra-wide, longer
than its telephoto) is reported but marked implausible, so 03_head_pose estimates the focal
length instead.
"""

from __future__ import annotations

import math
from pathlib import Path

FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
TAG_FOCAL_35MM = 0xA405
TAG_FOCAL = 0x920A
TAG_FOCAL_PLANE_X_RES = 0xA20E
TAG_FOCAL_PLANE_UNIT = 0xA210
EXIF_IFD = 0x8769
PLAUSIBLE_35MM = (10.0, 200.0)
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0}  # inch, cm, mm


def _exif(path: Path) -> dict[int, object]:
    from PIL import Image

    with Image.open(path) as image:
        exif = image.getexif()
        tags = dict(exif)
        try:
            tags.update(exif.get_ifd(EXIF_IFD))
        except (KeyError, AttributeError):
            pass
    return tags


def exif_intrinsics(path: Path, width: int, height: int) -> dict | None:
    """provided_intrinsics (fx, fy, cx, cy at width × height, source "exif", the 35 mm value,
    plausible) of the still at ``path`` (upright size ``width`` × ``height``), or None when its
    EXIF says nothing about the focal length (or cannot be read)."""
    try:
        tags = _exif(Path(path))
    except Exception:  # noqa: BLE001 - any unreadable header: no intrinsics, not an error
        return None
    focal_px = None
    f35 = tags.get(TAG_FOCAL_35MM)
    how = ""
    if f35 and float(f35) > 0:
        f35 = float(f35)
        focal_px = f35 / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)
        how = "FocalLengthIn35mmFilm"
    elif (
        tags.get(TAG_FOCAL)
        and tags.get(TAG_FOCAL_PLANE_X_RES)
        and int(tags.get(TAG_FOCAL_PLANE_UNIT, 2)) in _UNIT_MM
    ):
        # pixels per unit of the sensor plane, at the sensor's full resolution; the image may be
        # a downscaled copy, which this cannot tell, so only the 35 mm value is preferred
        focal_mm = float(tags[TAG_FOCAL])
        per_mm = float(tags[TAG_FOCAL_PLANE_X_RES]) / _UNIT_MM[int(tags.get(TAG_FOCAL_PLANE_UNIT, 2))]
        focal_px = focal_mm * per_mm
        f35 = focal_px / math.hypot(width, height) * FULL_FRAME_DIAGONAL_MM
        how = "FocalLength x FocalPlaneXResolution"
    if focal_px is None:
        return None
    return {
        "fx": focal_px,
        "fy": focal_px,
        "cx": (width - 1) / 2.0,
        "cy": (height - 1) / 2.0,
        "width": width,
        "height": height,
        "source": f"exif ({how})",
        "focal_35mm": f35,
        "plausible": bool(PLAUSIBLE_35MM[0] <= f35 <= PLAUSIBLE_35MM[1]),
    }


__all__ = ["exif_intrinsics", "FULL_FRAME_DIAGONAL_MM"]

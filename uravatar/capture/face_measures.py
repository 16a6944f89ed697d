"""Measures of the face in one frame for the capture checks (uravatar.capture.capture_check):
its box from the Face Mesh points, sharpness (the no-reference blur metric of Crété-Roffet et
al., SPIE 2007), clipping and brightness, which face is the subject when MediaPipe finds two,
and which quarter turn shows the face upright."""

from __future__ import annotations

import cv2
import numpy as np

from uravatar.capture.face_detection import FaceMeshResult, face_height

# MediaPipe's mesh indices of the face box: brows' top (10, forehead centre sits above the brows,
# so the brow line 105/334 is used), chin 152, cheek extremes 234 / 454.
_TOP, _CHIN, _RIGHT, _LEFT = (105, 334), 152, 234, 454


def face_box(result: FaceMeshResult | None) -> np.ndarray:
    """[x0, y0, x1, y1] from brows to chin and cheek to cheek; NaN without a face."""
    if result is None:
        return np.full(4, np.nan)
    p = result.points
    top = min(p[_TOP[0], 1], p[_TOP[1], 1])
    return np.array([p[_RIGHT, 0], top, p[_LEFT, 0], p[_CHIN, 1]], np.float64)


def blur_metric(grey: np.ndarray) -> float:
    """Crété-Roffet et al. 2007 no-reference blur (0 sharp .. 1 flat) of a float image in [0, 255]."""
    image = np.asarray(grey, np.float64)
    kernel = np.ones(9) / 9.0
    values = []
    for axis in (0, 1):
        blurred = cv2.filter2D(
            image, -1, kernel[None, :] if axis == 1 else kernel[:, None], borderType=cv2.BORDER_REFLECT
        )
        d_image = np.abs(np.diff(image, axis=axis))
        d_blur = np.abs(np.diff(blurred, axis=axis))
        lost = np.maximum(0.0, d_image - d_blur)
        total = d_image.sum()
        values.append((total - lost.sum()) / total if total > 0 else 1.0)
    return float(max(values))


def face_quality(image: np.ndarray, box: np.ndarray, blur_height: int) -> tuple[float, float, float]:
    """(blur metric at ``blur_height`` px, clipped fraction, median grey level 0-255) of the face
    box of an sRGB uint8 image."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = [int(round(v)) for v in box]
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return 1.0, 1.0, 0.0
    patch = image[y0:y1, x0:x1]
    clipped = float(((patch <= 4) | (patch >= 251)).any(axis=-1).mean())
    grey = cv2.cvtColor(patch, cv2.COLOR_RGB2GRAY).astype(np.float32)
    level = float(np.median(grey))
    scale = blur_height / grey.shape[0]
    grey = cv2.resize(
        grey,
        (max(4, round(grey.shape[1] * scale)), blur_height),
        interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR,
    )
    return blur_metric(grey), clipped, level


def median_orientation_scores(images: list[np.ndarray], frames: int) -> dict[int, float]:
    """Clockwise quarter turn → median face-detector score over up to ``frames`` of ``images``
    spread evenly."""
    from uravatar.capture.face_detection import QUARTER_TURNS, face_orientation

    picks = np.unique(np.linspace(0, len(images) - 1, min(len(images), frames)).round())
    scores = [face_orientation().scores(images[int(k)]) for k in picks]
    return {turn: float(np.median([s[turn] for s in scores])) for turn in QUARTER_TURNS}


def subject_and_second_face(faces: list[FaceMeshResult]) -> tuple[FaceMeshResult | None, float]:
    """(the subject: the tallest face, as ``FaceMeshDetector.detect`` picks it; the next face's
    height as a fraction of its height; 0 when alone)."""
    if not faces:
        return None, 0.0
    heights = [face_height(f) for f in faces]
    order = np.argsort(heights)[::-1]
    largest = heights[order[0]]
    second = heights[order[1]] / largest if len(faces) > 1 and largest > 0 else 0.0
    return faces[order[0]], second

"""Stage 01_landmarks: 2D face landmarks (uravatar-70) and a person mask for every ingested frame.

Where the capture bundle provided landmarks (carried over by 00_ingest as
`provided_landmarks.npz`) in a layout we can convert, those are used; otherwise MediaPipe Face
Mesh runs on each frame (478 points with irises) and is mapped to uravatar-70
(`uravatar.capture.landmark_layouts`). Masks likewise: `provided_masks.npz` if present, else
MediaPipe Selfie Segmentation thresholded at 0.5. Output layout: docs/phone_stages.md, 01_landmarks.

A frame without a usable face keeps its slot (indices stay aligned with 00_ingest) but gets
`valid=False` and a reason: `no_face` (the detector found none) or `low_confidence` (too few
confident or in-frame points).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.face_detection import (
    FaceDetectionSettings,
    FaceMeshResult,
    as_rgb_uint8,
    face_mesh_detector,
    person_segmenter,
)
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png

STAGE = "landmarks"
SOURCE_PROVIDED = "provided"
SOURCE_MEDIAPIPE = "mediapipe"
REASON_OK = "ok"
REASON_NO_FACE = "no_face"
REASON_LOW_CONFIDENCE = "low_confidence"
FRAME_NAME = "{k:05d}.png"
MASK_FOREGROUND = 255
MASK_BINARY_THRESHOLD = 127  # provided uint8 masks: > 127 (i.e. > 0.5 after /255) is foreground
CSV_COLUMNS = ("output", "face_found", "mean_confidence", "source", "reason")

# overlay colours (RGB)
_SKIN_COLOR = (255, 60, 60)
_IRIS_COLOR = (60, 220, 255)
_MASK_COLOR = (60, 255, 60)


@dataclass(frozen=True)
class LandmarkSettings:
    """Tunables of the landmarks stage.

    Fields:
        detection: MediaPipe settings (FaceDetectionSettings defaults: static images, 1 face,
            irises on, mask threshold 0.5).
        min_point_confidence: 0.1; a point counts as observed above this confidence (the
            threshold Meta's phone-capture loaders use for their keypoints).
        min_confident_fraction: 0.5; a frame is valid when at least this fraction of its 68
            skin points are observed and inside the frame (half a face is still a face; less
            is usually a false detection or a face leaving the frame).
        mediapipe_confidence: 0.9; Face Mesh reports no per-point confidence, so every
            in-frame point of a found face gets this (points outside the frame get 0).
        sheet_frames: 12 frames on the overlay contact sheet, evenly spread over the capture.
        sheet_columns: 4 tiles per row.
        sheet_tile_width: 240 px; tiles are downscaled to this width.
    """

    detection: FaceDetectionSettings = field(default_factory=FaceDetectionSettings)
    min_point_confidence: float = 0.1
    min_confident_fraction: float = 0.5
    mediapipe_confidence: float = 0.9
    sheet_frames: int = 12
    sheet_columns: int = 4
    sheet_tile_width: int = 240


@dataclass
class IngestInputs:
    """What 01_landmarks reads from a 00_ingest folder.

    Fields:
        frames: K paths `frames/{k:05d}.png`, in k order.
        width, height: frame size in pixels (of frame 0).
        capture: the parsed `capture.json` ({} when absent).
        provided_points, provided_confidence: [K, L, 2], [K, L] or None.
        provided_layout: their layout name or None.
        provided_masks: [K, H', W'] or None.
    """

    frames: list[Path]
    width: int
    height: int
    capture: dict
    provided_points: np.ndarray | None = None
    provided_confidence: np.ndarray | None = None
    provided_layout: str | None = None
    provided_masks: np.ndarray | None = None


@dataclass
class FrameLandmarks:
    """Landmarks of one frame: points [70, 2] float32 pixels (NaN when no face), confidence
    [70] float32, valid, reason (REASON_*), and the raw MediaPipe points [478, 2] when it ran."""

    points: np.ndarray
    confidence: np.ndarray
    valid: bool
    reason: str
    mediapipe: np.ndarray | None = None


def _string_value(value: np.ndarray | str | None) -> str | None:
    if value is None:
        return None
    return str(np.asarray(value).reshape(-1)[0]) if np.asarray(value).size else None


def read_ingest(ingest_dir: str | Path, subject: str) -> IngestInputs:
    """Index a 00_ingest folder: frame paths, capture.json and provided annotations.

    Raises StageInputError when frames are missing, not numbered 0..K-1, or the provided
    arrays do not have one entry per frame.
    """
    ingest_dir = Path(ingest_dir)
    frames_dir = ingest_dir / "frames"
    rerun = "rerun the ingest stage (delete results/subjects/{s}/00_ingest)".format(s=subject)
    if not frames_dir.is_dir():
        raise StageInputError(STAGE, subject, f"{frames_dir} does not exist", rerun)
    frames = sorted(frames_dir.glob("*.png"))
    expected = [frames_dir / FRAME_NAME.format(k=k) for k in range(len(frames))]
    if frames != expected:
        raise StageInputError(
            STAGE,
            subject,
            f"{frames_dir} does not hold frames named 00000.png..{len(frames) - 1:05d}.png",
            rerun,
        )
    if not frames:
        raise StageInputError(
            STAGE, subject, f"{frames_dir} holds no frames", "check the capture; ingest selected no frames"
        )
    first = read_png(frames[0])
    capture_path = ingest_dir / "capture.json"
    capture = json.loads(capture_path.read_text()) if capture_path.is_file() else {}
    inputs = IngestInputs(
        frames=frames, width=int(first.shape[1]), height=int(first.shape[0]), capture=capture
    )

    lm_path = ingest_dir / "provided_landmarks.npz"
    if lm_path.is_file():
        arrays = load_npz(lm_path)
        points = np.asarray(arrays["points"], dtype=np.float32)
        confidence = np.asarray(arrays.get("confidence", np.ones(points.shape[:2])), dtype=np.float32)
        if (
            points.ndim != 3
            or points.shape[0] != len(frames)
            or points.shape[2] != 2
            or confidence.shape != points.shape[:2]
        ):
            raise StageInputError(
                STAGE,
                subject,
                f"{lm_path} has points {points.shape} / confidence {confidence.shape} for {len(frames)} frames",
                rerun,
            )
        layout = _string_value(arrays.get("layout")) or layouts.layout_for_count(points.shape[1])
        inputs.provided_points, inputs.provided_confidence, inputs.provided_layout = (
            points,
            confidence,
            layout,
        )

    mask_path = ingest_dir / "provided_masks.npz"
    if mask_path.is_file():
        masks = load_npz(mask_path)["masks"]
        if masks.ndim != 3 or masks.shape[0] != len(frames):
            raise StageInputError(
                STAGE, subject, f"{mask_path} has masks {masks.shape} for {len(frames)} frames", rerun
            )
        inputs.provided_masks = masks
    return inputs


def provided_uravatar70(inputs: IngestInputs) -> tuple[np.ndarray, np.ndarray] | None:
    """The provided landmarks in uravatar-70 ([K, 70, 2], [K, 70]) or None when there are none
    or their layout has no conversion (then MediaPipe runs). uravatar-70 passes through as is."""
    if inputs.provided_points is None or inputs.provided_layout is None:
        return None
    if not layouts.is_convertible(inputs.provided_layout):
        return None
    return layouts.to_uravatar70(inputs.provided_points, inputs.provided_confidence, inputs.provided_layout)


def frame_validity(
    points: np.ndarray, confidence: np.ndarray, width: int, height: int, settings: LandmarkSettings
) -> tuple[bool, str]:
    """(valid, reason) of one frame's uravatar-70 points [70, 2] and confidence [70]."""
    skin = list(layouts.SKIN)
    p, c = points[skin], confidence[skin]
    inside = (
        np.isfinite(p).all(axis=1)
        & (p[:, 0] >= 0)
        & (p[:, 0] <= width)
        & (p[:, 1] >= 0)
        & (p[:, 1] <= height)
    )
    observed = inside & (c > settings.min_point_confidence)
    if observed.mean() >= settings.min_confident_fraction:
        return True, REASON_OK
    return False, REASON_LOW_CONFIDENCE


def provided_frame(
    points70: np.ndarray, confidence70: np.ndarray, width: int, height: int, settings: LandmarkSettings
) -> FrameLandmarks:
    """One frame of provided uravatar-70 landmarks, kept exactly as given."""
    valid, reason = frame_validity(points70, confidence70, width, height, settings)
    return FrameLandmarks(points=points70, confidence=confidence70, valid=valid, reason=reason)


def mediapipe_frame(
    result: FaceMeshResult | None, width: int, height: int, settings: LandmarkSettings
) -> FrameLandmarks:
    """uravatar-70 landmarks of one MediaPipe result (None = no face found)."""
    if result is None:
        return FrameLandmarks(
            points=np.full((layouts.URAVATAR_POINTS, 2), np.nan, np.float32),
            confidence=np.zeros(layouts.URAVATAR_POINTS, np.float32),
            valid=False,
            reason=REASON_NO_FACE,
            mediapipe=np.full((layouts.MEDIAPIPE_POINTS, 2), np.nan, np.float32),
        )
    mp_points = result.points
    inside = (
        (mp_points[:, 0] >= 0)
        & (mp_points[:, 0] <= width)
        & (mp_points[:, 1] >= 0)
        & (mp_points[:, 1] <= height)
    )
    mp_conf = np.where(inside, settings.mediapipe_confidence, 0.0).astype(np.float32)
    points = layouts.mediapipe_to_uravatar70(mp_points).astype(np.float32)
    confidence = layouts.mediapipe_confidence_to_uravatar70(mp_conf).astype(np.float32)
    valid, reason = frame_validity(points, confidence, width, height, settings)
    return FrameLandmarks(
        points=points,
        confidence=confidence,
        valid=valid,
        reason=reason,
        mediapipe=mp_points.astype(np.float32),
    )


def binarize_mask(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    """A provided mask [H', W'] (uint8 0..255, bool or float 0..1) → uint8 0/255 [height, width].

    A mask at another resolution is resized (nearest neighbour) to the frame's."""
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.dtype == bool:
        fg = mask
    elif np.issubdtype(mask.dtype, np.floating):
        fg = mask > 0.5
    else:
        fg = mask > MASK_BINARY_THRESHOLD
    out = np.where(fg, MASK_FOREGROUND, 0).astype(np.uint8)
    if out.shape != (height, width):
        out = cv2.resize(out, (width, height), interpolation=cv2.INTER_NEAREST)
    return out


def read_frame(path: str | Path) -> np.ndarray:
    """An ingested frame as RGB uint8 [H, W, 3]."""
    return as_rgb_uint8(read_png(path))


def yaw_proxy(points70: np.ndarray) -> float:
    """Where the nose tip sits between the jaw ends, in [-1, 1] for a face in view: 0 frontal,
    > 0 when the nose tip is nearer the subject's LEFT jaw end (image right in a non-mirrored
    frame, i.e. the head turned toward the subject's left), < 0 toward the right.

    (x_nose − (x_jaw0 + x_jaw16)/2) / ((x_jaw16 − x_jaw0)/2), uravatar-70 indices.
    """
    right, left = points70[layouts.JAW[0]], points70[layouts.JAW[-1]]
    half = 0.5 * (left[0] - right[0])
    if not np.isfinite(half) or abs(half) < 1e-6:
        return float("nan")
    return float((points70[layouts.NOSE_TIP][0] - 0.5 * (left[0] + right[0])) / half)


def sheet_indices(count: int, settings: LandmarkSettings) -> list[int]:
    """Up to `sheet_frames` frame indices spread evenly over 0..count-1."""
    n = min(settings.sheet_frames, count)
    return sorted(set(np.linspace(0, count - 1, n).round().astype(int).tolist()))


def overlay_tile(
    rgb: np.ndarray, frame: FrameLandmarks, mask: np.ndarray, settings: LandmarkSettings
) -> np.ndarray:
    """Frame downscaled to `sheet_tile_width` with the mask outline and landmarks drawn."""
    height, width = rgb.shape[:2]
    scale = min(1.0, settings.sheet_tile_width / width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    tile = cv2.resize(as_rgb_uint8(rgb), size, interpolation=cv2.INTER_AREA)
    small_mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(
        (small_mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
    )
    cv2.drawContours(tile, contours, -1, _MASK_COLOR, 1, cv2.LINE_AA)
    if np.isfinite(frame.points).all():
        radius = max(1, round(1.5 * size[0] / 240))
        for index, (x, y) in enumerate(frame.points * scale):
            color = _IRIS_COLOR if index >= layouts.IBUG_POINTS else _SKIN_COLOR
            cv2.circle(tile, (int(round(x)), int(round(y))), radius, color, -1, cv2.LINE_AA)
    return tile


def landmark_table(frames: Sequence[FrameLandmarks], source: str) -> pd.DataFrame:
    """landmarks.csv: one row per output frame: output, face_found, mean_confidence, source, reason."""
    return pd.DataFrame(
        {
            "output": [FRAME_NAME.format(k=k) for k in range(len(frames))],
            "face_found": [bool(f.valid) for f in frames],
            "mean_confidence": [float(np.mean(f.confidence)) for f in frames],
            "source": source,
            "reason": [f.reason for f in frames],
        },
        columns=list(CSV_COLUMNS),
    )


def landmark_arrays(frames: Sequence[FrameLandmarks], source: str) -> dict[str, np.ndarray]:
    """landmarks.npz content: points [K, 70, 2], confidence [K, 70], valid [K], source, and
    mediapipe [K, 478, 2] when MediaPipe ran."""
    arrays = {
        "points": np.stack([f.points for f in frames]).astype(np.float32),
        "confidence": np.stack([f.confidence for f in frames]).astype(np.float32),
        "valid": np.array([f.valid for f in frames], dtype=bool),
        "source": np.array(source),
    }
    if source == SOURCE_MEDIAPIPE:
        arrays["mediapipe"] = np.stack([f.mediapipe for f in frames]).astype(np.float32)
    return arrays


def require_frame_count(count: int, min_frames: int, subject: str) -> None:
    """StageInputError when 00_ingest selected fewer than `min_frames` frames at all."""
    if count < min_frames:
        raise StageInputError(
            STAGE,
            subject,
            f"00_ingest holds only {count} frames; at least {min_frames} with a face are needed",
            "record a longer scan, or lower ingest.min_frames in the config",
        )


def require_enough_frames(frames: Sequence[FrameLandmarks], min_frames: int, subject: str) -> None:
    """StageInputError unless at least `min_frames` frames are valid."""
    valid = sum(bool(f.valid) for f in frames)
    if valid >= min_frames:
        return
    reasons = pd.Series([f.reason for f in frames if not f.valid]).value_counts().to_dict()
    summary = ", ".join(f"{n} {r}" for r, n in reasons.items()) or "none dropped"
    raise StageInputError(
        STAGE,
        subject,
        f"only {valid} of {len(frames)} frames show a usable face (dropped: {summary}); at least {min_frames} are needed",
        "capture again with the whole face in view and well lit, or lower ingest.min_frames in the config",
    )


def landmarks_and_mask(
    k: int,
    rgb: np.ndarray,
    inputs: IngestInputs,
    provided70: tuple[np.ndarray, np.ndarray] | None,
    settings: LandmarkSettings,
) -> tuple[FrameLandmarks, np.ndarray]:
    """Landmarks and mask (uint8 0/255 [H, W]) of frame k: provided ones where the bundle has
    them, MediaPipe otherwise (detectors are built once per process and reused)."""
    height, width = rgb.shape[:2]
    if provided70 is not None:
        frame = provided_frame(provided70[0][k], provided70[1][k], width, height, settings)
    else:
        frame = mediapipe_frame(face_mesh_detector(settings.detection).detect(rgb), width, height, settings)
    if inputs.provided_masks is not None:
        mask = binarize_mask(inputs.provided_masks[k], width, height)
    else:
        mask = person_segmenter(settings.detection).mask(rgb)
    return frame, mask

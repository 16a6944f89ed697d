"""The stage's inputs: the ingested frames and the landmarks and masks of 01_landmarks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from uravatar.capture.colmap_sfm.settings import NO_SEGMENT, STAGE, FrameSet
from uravatar.capture.ingest_frames import FRAMES_CSV, read_ingested_frames
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png

SKIN_LANDMARKS = 68  # the uravatar-70 skin points; the last two (irises) move with the gaze


@dataclass
class LandmarkInputs:
    """What 02_colmap reads from 01_landmarks: points [K, 70, 2] (OpenCV pixels), confidence
    [K, 70], valid [K], and the person masks (K uint8 [H, W], at the frame size)."""

    points: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    masks: list[np.ndarray]


def _input_error(subject: str, problem: str, fix: str) -> StageInputError:
    return StageInputError(STAGE, subject, problem, fix)


def read_frame_set(subject: str, ingest_dir: Path) -> FrameSet:
    """The 00_ingest frames and their segments (frames.csv; "" when the capture has none).

    Raises StageInputError when frames are missing or misnumbered, or frames.csv disagrees."""
    ingest_dir = Path(ingest_dir)
    rerun = f"rerun the ingest stage (delete {ingest_dir})"
    frames_dir = ingest_dir / "frames"
    names = sorted(p.name for p in frames_dir.glob("*.png")) if frames_dir.is_dir() else []
    if not names:
        raise _input_error(subject, f"{frames_dir} holds no frames", rerun)
    if names != [f"{k:05d}.png" for k in range(len(names))]:
        raise _input_error(
            subject, f"{frames_dir} does not hold frames named 00000.png..{len(names) - 1:05d}.png", rerun
        )
    segments = [NO_SEGMENT] * len(names)
    ingested = read_ingested_frames(ingest_dir, subject, STAGE)
    if ingested is not None:
        if ingested.count != len(names):
            raise _input_error(
                subject,
                f"{ingest_dir / FRAMES_CSV} lists {ingested.count} written frames but {frames_dir} holds {len(names)}",
                rerun,
            )
        segments = [str(segment) for segment in ingested.segment]
    first = read_png(frames_dir / names[0])
    return FrameSet(names=names, segments=segments, width=int(first.shape[1]), height=int(first.shape[0]))


def read_landmark_inputs(subject: str, landmarks_dir: Path, frames: FrameSet) -> LandmarkInputs:
    """01_landmarks' landmarks.npz and masks/ for the ingested ``frames``.

    Raises StageInputError when they are missing or do not match the frames."""
    landmarks_dir = Path(landmarks_dir)
    rerun = f"rerun the landmarks stage (delete {landmarks_dir})"
    path = landmarks_dir / "landmarks.npz"
    if not path.is_file():
        raise _input_error(subject, f"{path} does not exist", rerun)
    arrays = load_npz(path)
    count = len(frames.names)
    points, confidence, valid = arrays.get("points"), arrays.get("confidence"), arrays.get("valid")
    if (
        points is None
        or points.ndim != 3
        or points.shape[0] != count
        or points.shape[1] < SKIN_LANDMARKS
        or confidence is None
        or confidence.shape != points.shape[:2]
        or valid is None
        or len(valid) != count
    ):
        raise _input_error(
            subject,
            f"{path} does not hold points [{count}, 70, 2], confidence and valid for the {count} ingested frames",
            rerun,
        )
    masks = []
    for name in frames.names:
        mask_path = landmarks_dir / "masks" / name
        if not mask_path.is_file():
            raise _input_error(subject, f"{mask_path} is missing", rerun)
        mask = read_png(mask_path)
        mask = mask[..., 0] if mask.ndim == 3 else mask
        if mask.shape != (frames.height, frames.width):
            mask = cv2.resize(mask, (frames.width, frames.height), interpolation=cv2.INTER_NEAREST)
        masks.append(mask)
    return LandmarkInputs(
        np.asarray(points, np.float64), np.asarray(confidence, np.float64), np.asarray(valid, bool), masks
    )

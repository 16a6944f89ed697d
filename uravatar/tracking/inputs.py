"""What the mesh tracker reads: 00_ingest frames, 01_landmarks points and masks, 03_head_pose
poses, gaze and neck. Every problem is a StageInputError naming the stage to rerun."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uravatar.capture.head_pose_inputs import static_flags
from uravatar.capture.ingest_frames import read_ingested_frames
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError, upstream_error
from uravatar.io.images import read_exr, read_png

STAGE = "mesh_track"


@dataclass
class MeshTrackInputs:
    """Fields: frames [K, H, W, 3] scene-linear float32; masks [K, H, W] bool; points [K, 70, 2]
    pixels, confidence [K, 70], landmark_valid [K]; head_R [K, 3, 3], head_t [K, 3], K [K, 3, 3],
    pose_valid [K], pose_source [K] (colmap / pnp / interpolated); neck [K, 3]; gaze [K, 2, 3],
    gaze_valid [K, 2]; timestamps [K] s; static [K] (a neutral segment: the head is still and
    the face neutral; all False for a capture without segments); code_index [K] or None: the
    expression-code row of each frame. A calibrated multi-view capture folds its views into
    frames (one per camera and time) that share the code of their time; None is one code per
    frame."""

    frames: np.ndarray
    masks: np.ndarray
    points: np.ndarray
    confidence: np.ndarray
    landmark_valid: np.ndarray
    head_R: np.ndarray
    head_t: np.ndarray
    K: np.ndarray
    pose_valid: np.ndarray
    pose_source: np.ndarray
    neck: np.ndarray
    gaze: np.ndarray
    gaze_valid: np.ndarray
    timestamps: np.ndarray
    static: np.ndarray
    code_index: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.frames.shape[0])

    @property
    def height(self) -> int:
        return int(self.frames.shape[1])

    @property
    def width(self) -> int:
        return int(self.frames.shape[2])

    @property
    def code_rows(self) -> np.ndarray:
        """[K] the expression-code row of each frame."""
        return np.arange(self.count) if self.code_index is None else np.asarray(self.code_index, np.int64)

    @property
    def usable(self) -> np.ndarray:
        """[K] frames with a pose and a face."""
        return self.pose_valid & self.landmark_valid


def _load(path: Path, subject: str, stage: str) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise upstream_error(STAGE, subject, f"{path} does not exist", stage)
    try:
        return load_npz(path)
    except (OSError, ValueError) as exc:
        raise upstream_error(STAGE, subject, f"{path} is unreadable ({exc})", stage) from exc


def _static(segment: np.ndarray, pattern: str) -> np.ndarray:
    """[K] frames of a neutral segment. A capture without segments (a plain selfie video) has
    none: its expressions are unknown, so no frame's code is pinned to neutral."""
    if not any(segment):
        return np.zeros(len(segment), bool)
    return static_flags(segment, pattern)


def read_inputs(
    ingest_dir: Path, landmarks_dir: Path, head_pose_dir: Path, subject: str, static_pattern: str = "neutral"
) -> MeshTrackInputs:
    ingest_dir, landmarks_dir, head_pose_dir = Path(ingest_dir), Path(landmarks_dir), Path(head_pose_dir)
    poses = _load(head_pose_dir / "poses.npz", subject, "03_head_pose")
    marks = _load(landmarks_dir / "landmarks.npz", subject, "01_landmarks")
    count = int(marks["points"].shape[0])
    if poses["head_R"].shape[0] != count:
        raise StageInputError(
            STAGE,
            subject,
            f"03_head_pose has {poses['head_R'].shape[0]} frames but 01_landmarks has {count}",
            "rerun 03_head_pose on the current 01_landmarks",
        )

    frames, masks = [], []
    for k in range(count):
        linear, mask = ingest_dir / "linear" / f"{k:05d}.exr", landmarks_dir / "masks" / f"{k:05d}.png"
        if not linear.is_file():
            raise upstream_error(STAGE, subject, f"{linear} does not exist", "00_ingest")
        if not mask.is_file():
            raise upstream_error(STAGE, subject, f"{mask} does not exist", "01_landmarks")
        frames.append(read_exr(linear)[..., :3].astype(np.float32))
        m = read_png(mask)
        masks.append((m if m.ndim == 2 else m[..., 0]) > 127)
    frames_arr, masks_arr = np.stack(frames), np.stack(masks)
    if frames_arr.shape[1:3] != masks_arr.shape[1:]:
        raise upstream_error(
            STAGE,
            subject,
            f"frames are {frames_arr.shape[1:3]} but masks are {masks_arr.shape[1:]}",
            "01_landmarks",
        )
    if not np.all(np.isfinite(frames_arr)):
        raise upstream_error(STAGE, subject, "the linear frames hold NaN or infinite values", "00_ingest")

    timestamps = np.arange(count, dtype=float)
    segment = np.array([""] * count, dtype=object)
    ingested = read_ingested_frames(ingest_dir, subject, STAGE)
    if ingested is not None and ingested.count == count:
        if np.isfinite(ingested.timestamp_s).all():
            timestamps = ingested.timestamp_s
        segment = ingested.segment

    return MeshTrackInputs(
        frames=frames_arr,
        masks=masks_arr,
        points=np.asarray(marks["points"], np.float32),
        confidence=np.asarray(marks.get("confidence", np.ones(marks["points"].shape[:2])), np.float32),
        landmark_valid=np.asarray(marks.get("valid", np.ones(count, bool)), bool),
        head_R=np.asarray(poses["head_R"], np.float64),
        head_t=np.asarray(poses["head_t"], np.float64),
        K=np.asarray(poses["K"], np.float64),
        pose_valid=np.asarray(poses["valid"], bool),
        pose_source=np.asarray(poses["source"]).astype(str),
        neck=np.asarray(poses["neck"], np.float64),
        gaze=np.asarray(poses["gaze"], np.float64),
        gaze_valid=np.asarray(poses.get("gaze_valid", np.ones((count, 2), bool)), bool),
        timestamps=timestamps,
        static=_static(segment.astype(str), static_pattern),
    )

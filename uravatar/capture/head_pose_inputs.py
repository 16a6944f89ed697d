"""What 03_head_pose reads: 00_ingest's frames, 01_landmarks, 02_colmap's mode and cameras, as one
``HeadPoseInputs``; missing or stale inputs are a ``StageInputError`` naming the stage to rerun."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.capture_mode import MODE_FILE, MODE_HANDHELD, MODE_STILL_CAMERA
from uravatar.capture.head_pose_settings import STAGE, HeadPoseSettings
from uravatar.capture.ingest_frames import FRAMES_CSV, read_ingested_frames
from uravatar.capture.pose_geometry import intrinsics_matrix, recorded_camera
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError, rerun_fix


@dataclass
class HeadPoseInputs:
    """What 03_head_pose reads.

    Fields:
        points [K, 70, 2] float64 pixels, confidence [K, 70], valid [K] (01_landmarks).
        width, height: frame size; timestamps [K] seconds; segment [K] names ("" if none).
        static [K] bool: the head is still (a static-head segment).
        provided_intrinsics: capture.json's dict or None.
        colmap: {k: {"K", "dist", "R", "t"}} of registered frames (empty without 02_colmap).
        frames_dir, masks_dir: 00_ingest/frames and 01_landmarks/masks (for the background).
        capture_mode: 02_colmap's capture_mode.json mode ("" without it; uravatar.capture.
            capture_mode): ``still_camera`` keeps one fixed camera as the world.
        rigid [K] bool or None: frames whose face is neutral, so the head is one rigid shape
            (subject landmarks and the focal search use them); None: the static frames.
        principal_point: (cx, cy) in frame pixels where the phone's optical axis meets the
            frames: the centre of the recorded picture, carried through 00_ingest's face crop
            (not the crop's centre). None: the frames' centre.
        source_long_side: the recorded picture's long side in frame pixels (its long side
            times the crop's scale), the unit of the focal search's range. None: the frames'.
    """

    points: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    width: int
    height: int
    timestamps: np.ndarray
    segment: np.ndarray
    static: np.ndarray
    provided_intrinsics: dict | None = None
    colmap: dict[int, dict] = field(default_factory=dict)
    frames_dir: Path | None = None
    masks_dir: Path | None = None
    capture_mode: str = ""
    rigid: np.ndarray | None = None
    principal_point: tuple[float, float] | None = None
    source_long_side: float | None = None

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    @property
    def long_side(self) -> float:
        """The recorded picture's long side in frame pixels (the focal length's unit)."""
        return float(self.source_long_side or max(self.width, self.height))

    def estimated_K(self, focal: float) -> np.ndarray:
        """Square pixels of ``focal`` px, the principal point at ``principal_point``."""
        cx, cy = self.principal_point or ((self.width - 1) / 2.0, (self.height - 1) / 2.0)
        return intrinsics_matrix(focal, focal, cx, cy)

    @property
    def labelled(self) -> bool:
        return any(str(s) for s in self.segment)

    @property
    def rigid_frames(self) -> np.ndarray:
        return self.static if self.rigid is None else self.rigid


def read_colmap_cameras(path: Path, count: int, subject: str) -> dict[int, dict]:
    """02_colmap/cameras.json → {output k: {"K" [3,3], "dist" [n], "R" [3,3], "t" [3]}}."""
    try:
        record = json.loads(Path(path).read_text())
        cams = {}
        for frame in record["frames"]:
            k = int(frame["output"])
            R = np.asarray(frame["R"], float).reshape(3, 3)
            if not 0 <= k < count or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
                raise ValueError(f"frame {k}: index outside 0..{count - 1} or R not a rotation")
            cams[k] = {
                "K": np.asarray(frame["K"], float).reshape(3, 3),
                "dist": np.asarray(frame.get("dist") or [], float).reshape(-1),
                "R": R,
                "t": np.asarray(frame["t"], float).reshape(3),
            }
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise StageInputError(
            STAGE, subject, f"cannot read COLMAP cameras {path} ({exc})", rerun_fix(subject, "02_colmap")
        ) from exc
    return cams


def static_flags(segment: np.ndarray, pattern: str) -> np.ndarray:
    """[K] bool: frames of a segment whose name matches `pattern`; all frames when no frame
    has a segment (the capture is taken as one neutral orbit)."""
    names = np.asarray(segment, dtype=str)
    if not any(names):
        return np.ones(len(names), bool)
    regex = re.compile(pattern, re.IGNORECASE)
    return np.array([bool(regex.search(n)) for n in names])


def _read_landmarks(lm_path: Path, subject: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """01_landmarks' points [K, 70, 2], confidence [K, 70] and valid [K], checked."""
    if not lm_path.is_file():
        raise StageInputError(STAGE, subject, f"{lm_path} does not exist", rerun_fix(subject, "01_landmarks"))
    arrays = load_npz(lm_path)
    points = np.asarray(arrays["points"], np.float64)
    count = points.shape[0]
    confidence = np.asarray(arrays.get("confidence", np.ones(points.shape[:2])), np.float64)
    valid = np.asarray(arrays.get("valid", np.ones(count, bool)), bool)
    if (
        points.ndim != 3
        or points.shape[1:] != (layouts.URAVATAR_POINTS, 2)
        or confidence.shape != points.shape[:2]
        or valid.shape != (count,)
    ):
        raise StageInputError(
            STAGE,
            subject,
            f"{lm_path} holds points {points.shape}, confidence {confidence.shape}, valid {valid.shape}; expected [K, 70, 2], [K, 70], [K]",
            rerun_fix(subject, "01_landmarks"),
        )
    return points, confidence, valid


def _read_capture(capture_path: Path, subject: str) -> tuple[dict, int, int]:
    """00_ingest's capture.json, its frame width and height."""
    if not capture_path.is_file():
        raise StageInputError(
            STAGE, subject, f"{capture_path} does not exist", rerun_fix(subject, "00_ingest")
        )
    try:
        capture = json.loads(capture_path.read_text())
        return capture, int(capture["width"]), int(capture["height"])
    except (ValueError, KeyError, TypeError) as exc:
        raise StageInputError(
            STAGE,
            subject,
            f"{capture_path} is unreadable or lacks width/height ({exc})",
            rerun_fix(subject, "00_ingest"),
        ) from exc


def _frame_times_and_segments(
    ingest_dir: Path, capture: dict, count: int, lm_path: Path, subject: str
) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's timestamp (or index) and segment name, from frames.csv or capture.json."""
    timestamps = np.arange(count, dtype=float)
    segment = np.array([""] * count, dtype=object)
    ingested = read_ingested_frames(ingest_dir, subject, STAGE)
    if ingested is not None:
        if ingested.count != count:
            raise StageInputError(
                STAGE,
                subject,
                f"{ingest_dir / FRAMES_CSV} selects {ingested.count} frames but {lm_path} has {count}",
                "rerun 01_landmarks on the current 00_ingest",
            )
        return ingested.times_or_indices(), ingested.segment
    for seg in capture.get("segments") or []:
        if seg.get("start") is not None:
            segment[int(seg["start"]) : int(seg["end"]) + 1] = str(seg["name"])
    return timestamps, segment


def _read_colmap(colmap_dir: Path | None, count: int, subject: str) -> tuple[dict, str]:
    """02_colmap's cameras and capture mode ("" without a 02_colmap folder or mode file)."""
    if colmap_dir is None:
        return {}, ""
    cam_path = Path(colmap_dir) / "cameras.json"
    if not cam_path.is_file():
        raise StageInputError(
            STAGE,
            subject,
            f"{cam_path} does not exist",
            rerun_fix(subject, "02_colmap") + ", or run without --colmap",
        )
    colmap = read_colmap_cameras(cam_path, count, subject)
    mode_path = Path(colmap_dir) / MODE_FILE
    if not mode_path.is_file():
        return colmap, ""
    try:
        return colmap, str(json.loads(mode_path.read_text())["mode"])
    except (ValueError, KeyError, TypeError) as exc:
        raise StageInputError(
            STAGE, subject, f"{mode_path} is unreadable ({exc})", rerun_fix(subject, "02_colmap")
        ) from exc


def read_inputs(
    ingest_dir: Path, landmarks_dir: Path, colmap_dir: Path | None, subject: str, settings: HeadPoseSettings
) -> HeadPoseInputs:
    """Loads and checks the 00_ingest, 01_landmarks and (optional) 02_colmap folders."""
    ingest_dir, landmarks_dir = Path(ingest_dir), Path(landmarks_dir)
    lm_path = landmarks_dir / "landmarks.npz"
    points, confidence, valid = _read_landmarks(lm_path, subject)
    count = points.shape[0]
    capture, width, height = _read_capture(ingest_dir / "capture.json", subject)
    timestamps, segment = _frame_times_and_segments(ingest_dir, capture, count, lm_path, subject)
    colmap, capture_mode = _read_colmap(colmap_dir, count, subject)
    static = static_flags(segment, settings.static_segment_pattern)
    if capture_mode in (MODE_STILL_CAMERA, MODE_HANDHELD) and not any(segment):
        static = np.zeros(count, bool)  # the head moves in front of the camera: never the world
    masks_dir = landmarks_dir / "masks"
    principal_point, source_long_side = recorded_camera(capture)
    return HeadPoseInputs(
        points=points,
        confidence=confidence,
        valid=valid,
        width=width,
        height=height,
        timestamps=timestamps,
        segment=segment.astype(str),
        static=static,
        provided_intrinsics=capture.get("provided_intrinsics"),
        colmap=colmap,
        frames_dir=ingest_dir / "frames",
        masks_dir=masks_dir if masks_dir.is_dir() else None,
        capture_mode=capture_mode,
        principal_point=principal_point,
        source_long_side=source_long_side,
    )


def require_enough_frames(inputs: HeadPoseInputs, min_frames: int, subject: str) -> None:
    """StageInputError unless at least `min_frames` frames have valid landmarks."""
    valid = int(inputs.valid.sum())
    if valid < min_frames:
        raise StageInputError(
            STAGE,
            subject,
            f"only {valid} of {inputs.count} frames have valid landmarks; head tracking needs at least {min_frames}",
            "capture again with the face in view, or lower ingest.min_frames in the config",
        )

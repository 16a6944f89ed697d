"""Phone video decoding with OpenCV: container metadata, display rotation, frame-by-frame decode.

Rotation: phones store portrait video as landscape pixels plus a display matrix in the
container. OpenCV >= 4.5 rotates FFmpeg-decoded frames by it on its own
(``CAP_PROP_ORIENTATION_AUTO`` is on by default, also in 4.12), and while it does so the
reported frame width/height are swapped too. We switch that off and apply
``CAP_PROP_ORIENTATION_META`` ourselves (:func:`rotate_frame`), so a frame is rotated exactly
once whatever the build's default, and the angle is recorded in the stage's capture.json.
OpenCV reports the angle as the clockwise rotation that makes the picture upright
(it negates FFmpeg's counter-clockwise display-matrix angle).

Frame counts: the container's count (``CAP_PROP_FRAME_COUNT``) is an estimate from duration
and frame rate for many formats, so frames are counted by decoding; the container's number is
only used to notice truncated files (a decode that ends far short of it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from uravatar.io.errors import StageInputError

STAGE = "ingest"
LOG = logging.getLogger(__name__)

FULL_TURN_DEG = 360
ROTATION_STEP_DEG = 90  # display matrices of phone videos are quarter turns; OpenCV handles only these
ROTATE_CODES = {
    90: cv2.ROTATE_90_CLOCKWISE,
    180: cv2.ROTATE_180,
    270: cv2.ROTATE_90_COUNTERCLOCKWISE,
}
FOURCC_BYTES = 4
BITS_PER_BYTE = 8
BYTE_MASK = 0xFF
MS_PER_S = 1000.0

VIDEO_FIX = "re-export the video from the phone (H.264/HEVC .mp4 or .mov) and point the sheet's path at it"


@dataclass(frozen=True)
class VideoSettings:
    """Tunables of video decoding.

    Fields:
        truncation_tolerance_fraction: 0.05. A decode may end this fraction of the container's
            frame count short before the file counts as truncated; containers whose count is
            estimated from duration x fps (mkv, some mov) are off by a few frames, so exact
            equality would reject good files.
        truncation_tolerance_frames: 2. The same allowance in frames, for short clips where
            the fraction is below one frame. The larger of the two applies.
    """

    truncation_tolerance_fraction: float = 0.05
    truncation_tolerance_frames: int = 2


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video (before decoding it).

    Fields:
        path: the file.
        codec: FourCC from ``CAP_PROP_FOURCC`` (e.g. ``h264``, ``hev1``, ``mp4v``).
        fps: the container's frame rate (``CAP_PROP_FPS``).
        coded_width, coded_height: stored pixel size (before the display rotation).
        rotation_deg: clockwise quarter turn (0, 90, 180, 270) that makes frames upright.
        container_frame_count: the container's frame count (may be an estimate).
        backend: the OpenCV backend that opened the file.
    """

    path: Path
    codec: str
    fps: float
    coded_width: int
    coded_height: int
    rotation_deg: int
    container_frame_count: int
    backend: str

    @property
    def width(self) -> int:
        """Frame width after rotation."""
        return self.coded_height if self.rotation_deg in (90, 270) else self.coded_width

    @property
    def height(self) -> int:
        """Frame height after rotation."""
        return self.coded_width if self.rotation_deg in (90, 270) else self.coded_height


@dataclass(frozen=True)
class VideoFrame:
    """One decoded, upright frame.

    Fields:
        index: 0-based decode order.
        timestamp_s: presentation time from ``CAP_PROP_POS_MSEC`` (NaN when not reported).
        rgb: uint8 [H, W, 3] RGB, display-encoded (sRGB/BT.709 transfer).
    """

    index: int
    timestamp_s: float
    rgb: np.ndarray


def fourcc_string(code: float) -> str:
    """``CAP_PROP_FOURCC`` (a float holding four little-endian bytes) -> text such as ``h264``."""
    value = int(code)
    chars = [chr((value >> (BITS_PER_BYTE * i)) & BYTE_MASK) for i in range(FOURCC_BYTES)]
    return "".join(c for c in chars if c.isprintable() and c != "\0").strip()


def normalise_rotation(angle_deg: float) -> int:
    """Any angle -> the nearest quarter turn in [0, 360)."""
    if not math.isfinite(angle_deg):
        return 0
    quarter = round(angle_deg / ROTATION_STEP_DEG) * ROTATION_STEP_DEG
    return int(quarter % FULL_TURN_DEG)


def rotate_frame(image: np.ndarray, rotation_deg: int) -> np.ndarray:
    """Rotate [H, W, ...] clockwise by ``rotation_deg`` (a quarter turn; 0 returns ``image``)."""
    rotation = normalise_rotation(rotation_deg)
    if rotation == 0:
        return image
    return cv2.rotate(image, ROTATE_CODES[rotation])


def _problem(subject: str, path: Path, problem: str, fix: str = VIDEO_FIX) -> StageInputError:
    return StageInputError(STAGE, subject, f"video {path}: {problem}", fix)


def open_video(path: str | Path, subject: str) -> cv2.VideoCapture:
    """Open ``path`` with OpenCV's automatic rotation switched off.

    Raises StageInputError for a missing, empty or unopenable file (not a video, audio only,
    or a codec this OpenCV build cannot decode).
    """
    path = Path(path)
    if not path.is_file():
        raise _problem(subject, path, "file not found", "check the subject sheet's path column")
    if path.stat().st_size == 0:
        raise _problem(subject, path, "the file is empty (0 bytes)")
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not capture.isOpened():
        capture.release()
        raise _problem(
            subject,
            path,
            "OpenCV cannot open it as a video (not a video, audio only, truncated before its "
            "index, or a codec this OpenCV build lacks)",
        )
    # We apply the rotation ourselves; with both on, frames would be turned twice.
    capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)
    return capture


def read_video_info(capture: cv2.VideoCapture, path: Path) -> VideoInfo:
    """Container metadata of an opened capture (see :class:`VideoInfo`)."""
    return VideoInfo(
        path=Path(path),
        codec=fourcc_string(capture.get(cv2.CAP_PROP_FOURCC)),
        fps=float(capture.get(cv2.CAP_PROP_FPS)),
        coded_width=int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
        coded_height=int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        rotation_deg=normalise_rotation(capture.get(cv2.CAP_PROP_ORIENTATION_META)),
        container_frame_count=max(0, int(capture.get(cv2.CAP_PROP_FRAME_COUNT))),
        backend=capture.getBackendName(),
    )


def probe_video(path: str | Path, subject: str) -> VideoInfo:
    """Open, read the metadata, close. Raises StageInputError as :func:`open_video`."""
    capture = open_video(path, subject)
    try:
        return read_video_info(capture, Path(path))
    finally:
        capture.release()


def _decode(
    path: Path, subject: str, rotation_deg: int, wanted: set[int] | None = None
) -> Iterator[VideoFrame]:
    """Frames in decode order; with ``wanted``, only those indices (the others are decoded,
    as a sequential pass must, but neither converted nor copied out: grab without retrieve,
    most of the cost of a 4K frame)."""
    capture = open_video(path, subject)
    try:
        index = 0
        while True:
            if wanted is not None and index not in wanted:
                if not capture.grab():
                    return
                index += 1
                continue
            ok, bgr = capture.read()
            if not ok or bgr is None:
                return
            timestamp_ms = float(capture.get(cv2.CAP_PROP_POS_MSEC))
            rgb = cv2.cvtColor(rotate_frame(bgr, rotation_deg), cv2.COLOR_BGR2RGB)
            timestamp = timestamp_ms / MS_PER_S if math.isfinite(timestamp_ms) else math.nan
            yield VideoFrame(index=index, timestamp_s=timestamp, rgb=rgb)
            index += 1
    finally:
        capture.release()


def decode_video(
    info: VideoInfo, subject: str, settings: VideoSettings = VideoSettings()
) -> Iterator[VideoFrame]:
    """Every frame of the video, upright, in decode order.

    Raises StageInputError (after the last frame) when nothing decodes or the decode ends
    well short of the container's frame count (a truncated or corrupt file); see
    :class:`VideoSettings` for the allowance.
    """
    count = 0
    for frame in _decode(info.path, subject, info.rotation_deg):
        count += 1
        yield frame
    if count == 0:
        raise _problem(subject, info.path, "no frame decodes (corrupt, truncated or audio only)")
    allowance = max(
        settings.truncation_tolerance_frames,
        settings.truncation_tolerance_fraction * info.container_frame_count,
    )
    if info.container_frame_count - count > allowance:
        raise _problem(
            subject,
            info.path,
            f"only {count} of the {info.container_frame_count} frames the container lists "
            "decode (truncated or corrupt file)",
            "copy the complete file from the phone again",
        )


def decode_video_frames(info: VideoInfo, subject: str, indices: Sequence[int]) -> Iterator[VideoFrame]:
    """The frames with the given decode indices (sorted, any order given), decoding sequentially.

    Seeking is avoided on purpose: FFmpeg seeks to key frames and OpenCV's frame positions
    after a seek are approximate for many codecs, so index k would not always be the k-th
    frame of the first pass.
    """
    wanted = sorted(set(int(i) for i in indices))
    if not wanted:
        return
    pending = iter(wanted)
    target = next(pending)
    for frame in _decode(info.path, subject, info.rotation_deg, wanted=set(wanted)):
        if frame.index == target:
            yield frame
            target = next(pending, None)
            if target is None:
                return
    raise _problem(
        subject,
        info.path,
        f"frame {target} no longer decodes (the file changed during ingest)",
        "rerun the stage on an unchanged file",
    )


def regularise_timestamps(timestamps: Sequence[float], fps: float) -> tuple[np.ndarray, str]:
    """Decoder timestamps when usable, else ``index / fps``; returns (seconds [N], origin).

    Usable: all finite and strictly increasing (variable frame rate phone videos keep their
    real times). Otherwise, e.g. a backend that reports 0 for every frame, the nominal rate is
    used. ``origin`` is ``"decoder"``, ``"nominal_fps"`` or ``"unknown"`` (no usable fps either:
    NaN timestamps).
    """
    times = np.asarray(timestamps, dtype=np.float64)
    if times.size and np.all(np.isfinite(times)) and np.all(np.diff(times) > 0):
        return times, "decoder"
    if fps > 0 and math.isfinite(fps):
        return np.arange(times.size, dtype=np.float64) / fps, "nominal_fps"
    return np.full(times.size, math.nan), "unknown"

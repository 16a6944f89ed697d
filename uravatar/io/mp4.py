"""MP4 videos written atomically like every other artefact (previews, the synthetic phone videos).

OpenCV's FFmpeg backend with the ``mp4v`` (MPEG-4 Part 2) codec: it needs no external encoder
and every player and ``cv2`` reads it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from uravatar.io.atomic import atomic_path

VIDEO_FOURCC = "mp4v"


def open_mp4_writer(path: Path, fps: float, width: int, height: int) -> cv2.VideoWriter:
    """An OpenCV writer of ``path`` (an mp4 of BGR uint8 frames); release it when done."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {VIDEO_FOURCC} video; this opencv build lacks FFmpeg")
    return writer


def write_mp4(path: Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Write uint8 RGB frames [H, W, 3] (all the same size) as an mp4 at ``fps``, atomically."""
    if not frames:
        raise ValueError("write_mp4 needs at least one frame")
    height, width = frames[0].shape[:2]
    final = Path(path)
    with atomic_path(final) as tmp:
        writer = open_mp4_writer(tmp, fps, width, height)
        try:
            for frame in frames:
                if frame.shape[:2] != (height, width):
                    raise ValueError(f"frame of shape {frame.shape} in a {height}x{width} video")
                writer.write(cv2.cvtColor(np.ascontiguousarray(frame, np.uint8), cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
    return final


def count_mp4_frames(path: Path) -> int:
    """Frames an mp4 decodes to (by reading them all: container frame counts can lie)."""
    capture = cv2.VideoCapture(str(path))
    count = 0
    try:
        while capture.read()[0]:
            count += 1
    finally:
        capture.release()
    return count


__all__ = ["count_mp4_frames", "write_mp4"]

"""``uravatar check VIDEO|FOLDER``: in seconds, whether a capture can make an avatar and why not.

The same decode, frame selection, capture checks and face crop as 00_ingest
(uravatar.capture.ingest, uravatar.capture.capture_check), then MediaPipe's landmarks and
person masks on the cropped frames and the capture mode of 02_colmap
(uravatar.capture.capture_mode), and the head's yaw range from the landmarks. Nothing is
written; the workflow's ingest stops on the same failed checks with the same messages.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uravatar.capture import capture_check as check
from uravatar.capture import capture_mode as cm
from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.frame_sources import VIDEO, folder_kind
from uravatar.capture.ingest import analyse_capture, select_capture, upright_capture
from uravatar.capture.ingest_sources import open_capture
from uravatar.capture.landmarks import yaw_proxy
from uravatar.capture.selection import SelectionSettings
from uravatar.io.errors import StageInputError

SUBJECT = "check"
STILL_SUFFIXES = (".jpg", ".jpeg", ".png", ".heic", ".dng", ".exr", ".hdr", ".tif", ".tiff")


@dataclass
class Preflight:
    """What ``uravatar check`` found: the checks (with crop), the mode (None when the checks
    failed before it could be measured), the yaw-cue range, or the stage error that stopped it."""

    path: Path
    assessment: check.Assessment | None
    mode: cm.CaptureMode | None
    yaw_cue_range: float | None
    error: str | None = None

    @property
    def usable(self) -> bool:
        return self.error is None and self.assessment is not None and self.assessment.passed

    def lines(self) -> list[str]:
        out = [f"{self.path}:"]
        if self.error:
            out.append(f"  FAIL {self.error}")
        if self.assessment is not None:
            for c in self.assessment.checks:
                out.append(
                    f"  {'ok  ' if c.passed else 'FAIL'} {c.name}: {c.message}"
                    + ("" if c.passed else f". Reshoot: {c.fix}")
                )
            if self.assessment.crop is not None:
                crop = self.assessment.crop
                out.append(f"  crop {crop.box} -> {crop.width}x{crop.height} px (scale {crop.scale:.3f})")
        if self.yaw_cue_range is not None:
            out.append(
                f"  head yaw cue range {self.yaw_cue_range:.2f} (0 = no turn; about 1 = a turn to each side)"
            )
        turn = self.assessment.extra.get("turned_upright_deg") if self.assessment is not None else None
        if turn:
            out.append(
                f"  turned {turn}° clockwise: the face is upright only so (the video's rotation flag is missing or wrong); 00_ingest turns it the same way"
            )
        if self.mode is not None:
            out.append(f"  capture mode: {self.mode.mode}: {self.mode.reason}")
            if self.mode.mode == cm.MODE_ORBIT:
                # The room moving says the phone moved, not that it moved far enough: 02_colmap
                # measures the baseline (capture_mode.after_colmap).
                out.append(
                    f"  (02_colmap keeps {cm.MODE_ORBIT} only if its cameras have a baseline; otherwise the capture is {cm.MODE_HANDHELD}: head poses from the face)"
                )
        out.append("  usable: yes" if self.usable else "  usable: NO")
        return out


def source_kind(path: Path) -> str:
    """video for a file, the folder's stills kind for a directory."""
    if path.is_file():
        return VIDEO
    kind = folder_kind(path) if path.is_dir() else None
    if kind is None:
        raise StageInputError(
            "check",
            SUBJECT,
            f"{path} is neither a video file nor a folder of PNG/JPEG, DNG or EXR frames",
            "pass a video file or a frames folder",
        )
    return kind


def preflight(
    path: Path,
    max_frames: int = 60,
    working_pixels: int = check.CropSettings().working_pixels,
    fps: float | None = None,
) -> Preflight:
    """The checks of the module docstring on the capture at ``path``."""
    from uravatar.capture.face_detection import face_mesh_detector, person_segmenter

    path = Path(path)
    if path.is_file() and path.suffix.lower() in STILL_SUFFIXES:
        return Preflight(
            path,
            None,
            None,
            None,
            f"{path.name} is a single photo; an avatar needs a video (or a folder of stills). Fix: record 5 to 30 seconds of the face: turning slowly left and right, then talking",
        )
    try:
        capture = open_capture(SUBJECT, source_kind(path), path, fps=fps)
        settings = SelectionSettings(max_frames=max_frames, min_frames=8)
        analysis = analyse_capture(capture, settings)
        decisions = select_capture(capture, analysis, settings)
    except StageInputError as error:
        return Preflight(path, None, None, None, f"{error.problem}. Fix: {error.fix}")
    capture, analysis, assessment = upright_capture(
        capture, analysis, decisions, check.CheckSettings(), check.CropSettings(working_pixels=working_pixels)
    )
    if not assessment.passed:
        return Preflight(path, assessment, None, None)
    detector, segmenter = face_mesh_detector(), person_segmenter()
    images, masks, points, valid = [], [], [], []
    for frame in capture.source.frames_at([d.index for d in decisions if d.selected]):
        if frame.srgb is None:
            continue
        image = check.apply_crop(frame.srgb, assessment.crop)
        result = detector.detect(image)
        images.append(image)
        masks.append(segmenter.mask(image))
        points.append(
            layouts.mediapipe_to_uravatar70(result.points)
            if result is not None
            else np.full((layouts.URAVATAR_POINTS, 2), np.nan)
        )
        valid.append(result is not None)
    points_arr, valid_arr = np.stack(points), np.array(valid)
    mode = cm.classify(cm.measure_capture_motion(images, masks, points_arr, valid_arr), labelled_orbit=False)
    yaw = np.array([yaw_proxy(p) for p in points_arr[valid_arr]])
    yaw_range = float(np.nanpercentile(yaw, 95) - np.nanpercentile(yaw, 5)) if len(yaw) else None
    return Preflight(path, assessment, mode, yaw_range)


__all__ = ["Preflight", "preflight", "source_kind"]

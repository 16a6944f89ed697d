"""The ingest stage's library: measure every frame of an opened capture (sharpness, time,
duplicates), select frames over the sweep, assess a plain capture, and carry a bundle's provided
annotations to the selected frames. Opening a capture: :mod:`uravatar.capture.ingest_sources`;
writing 00_ingest (its layout is documented there and in docs/phone_stages.md):
:mod:`uravatar.capture.ingest_writer`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from uravatar.capture import capture_check as check
from uravatar.capture.face_measures import median_orientation_scores, subject_and_second_face
from uravatar.capture.frame_sources import VIDEO, VideoSource
from uravatar.capture.ingest_sources import Capture
from uravatar.capture.selection import (
    REASON_DUPLICATE,
    REASON_SIZE_MISMATCH,
    REASON_UNREADABLE,
    FrameDecision,
    FrameStats,
    SelectionSettings,
    measure_frame,
    reason_counts,
    select_frames,
    unusable_frame,
)
from uravatar.capture.video import STAGE, regularise_timestamps
from uravatar.capture.video_colour import read_colour_description, sdr_check
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError

LOG = logging.getLogger(__name__)


@dataclass
class Analysis:
    """Measurements of every source frame.

    Fields:
        stats: per frame, in time order, timestamps regularised.
        timestamp_origin: ``decoder``, ``nominal_fps`` or ``unknown`` (see
            :func:`uravatar.capture.video.regularise_timestamps`).
        width, height: size of the (upright) frames.
    """

    stats: list[FrameStats]
    timestamp_origin: str
    width: int
    height: int

    @property
    def frame_count(self) -> int:
        return len(self.stats)


# --------------------------------------------------------------------- opening


# --------------------------------------------------------------------- measuring and selecting


def _too_few(
    subject: str, count: int, settings: SelectionSettings, detail: str, repeats: bool = False
) -> StageInputError:
    """``repeats``: most frames were dropped as repeats of the last kept one, so the clip is not
    short but still (a frozen stream, a photo made into a video, a head held motionless)."""
    if repeats:
        return StageInputError(
            STAGE,
            subject,
            f"only {count} usable frames ({detail}): the picture barely changes from frame to frame",
            "the head must move in the clip: turn it slowly left and right and talk, or move the phone around the still head; a photo or a frozen video cannot make an avatar",
        )
    return StageInputError(
        STAGE,
        subject,
        f"only {count} usable frames ({detail}); at least {settings.min_frames} are needed",
        "record a longer clip (5 to 30 seconds of the face: turning slowly left and right, talking; or an orbit of the phone around the still head), or lower ingest.min_frames in the config",
    )


def check_settings(subject: str, settings: SelectionSettings) -> None:
    """StageInputError when the selection settings cannot work."""
    problems = settings.problems()
    if problems:
        raise StageInputError(
            STAGE,
            subject,
            "invalid selection settings: " + "; ".join(problems),
            "fix the ingest block of the config",
        )


def analyse_capture(capture: Capture, settings: SelectionSettings) -> Analysis:
    """Read every frame once and measure it (sharpness, duplicate thumbnail).

    Frames that cannot be read, or whose size differs from the first readable frame, are
    kept as unusable entries so frames.csv still has one row per source frame.
    """
    source_files = capture.source.info.container_frame_count
    if capture.source.info.kind != VIDEO and source_files < settings.min_frames:
        raise _too_few(capture.subject, source_files, settings, f"the folder holds {source_files} files")
    stats: list[FrameStats] = []
    size: tuple[int, int] | None = None
    for frame in capture.source.frames():
        if frame.srgb is None:
            stats.append(unusable_frame(frame.index, frame.timestamp_s, REASON_UNREADABLE))
            continue
        shape = frame.srgb.shape[:2]
        size = size or shape
        if shape != size:
            LOG.warning(
                "%s: frame %d is %dx%d, not %dx%d; skipped",
                capture.subject,
                frame.index,
                shape[1],
                shape[0],
                size[1],
                size[0],
            )
            stats.append(unusable_frame(frame.index, frame.timestamp_s, REASON_SIZE_MISMATCH))
            continue
        stats.append(measure_frame(frame.index, frame.timestamp_s, frame.srgb, settings))
    if size is None:
        raise _too_few(capture.subject, 0, settings, "no frame could be read")
    listed = (capture.bundle or {}).get("frame_count")
    if listed is not None and int(listed) != len(stats):
        LOG.warning("%s: the bundle lists %s frames but %d decode", capture.subject, listed, len(stats))
    times, origin = regularise_timestamps([s.timestamp_s for s in stats], capture.fps or math.nan)
    stats = [replace(s, timestamp_s=float(t)) for s, t in zip(stats, times)]
    return Analysis(stats=stats, timestamp_origin=origin, width=int(size[1]), height=int(size[0]))


def select_capture(capture: Capture, analysis: Analysis, settings: SelectionSettings) -> list[FrameDecision]:
    """:func:`uravatar.capture.selection.select_frames`, failing when fewer than
    ``min_frames`` frames survive."""
    decisions = select_frames(analysis.stats, settings)
    selected = sum(d.selected for d in decisions)
    if selected < settings.min_frames:
        by_reason = reason_counts(decisions)
        counts = ", ".join(f"{n} {reason}" for reason, n in by_reason.items())
        repeats = by_reason.get(REASON_DUPLICATE, 0) > analysis.frame_count / 2
        raise _too_few(
            capture.subject, selected, settings, f"of {analysis.frame_count} frames: {counts}", repeats
        )
    return decisions


# --------------------------------------------------------------------- checks and the face crop


def needs_assessment(capture: Capture) -> bool:
    """Plain captures (a video, a stills folder) are checked and cropped; bundles that carry
    their own landmarks or masks keep their frames as they are (the annotations index them)."""
    return capture.landmarks is None and capture.masks is None and capture.bundle is None


def assess_capture(
    capture: Capture,
    analysis: Analysis,
    decisions: Sequence[FrameDecision],
    check_settings: check.CheckSettings,
    crop_settings: check.CropSettings,
) -> check.Assessment:
    """Face Mesh on the selected frames, the capture checks (uravatar.capture.capture_check)
    and the working crop. The caller decides what a failure means."""
    from uravatar.capture.face_detection import face_mesh_detector

    selected = [d.index for d in decisions if d.selected]
    images, results, second_faces = [], [], []
    detector = face_mesh_detector()
    for frame in capture.source.frames_at(selected):
        if frame.srgb is None:
            continue
        images.append(frame.srgb)
        subject, second = subject_and_second_face(detector.detect_all(frame.srgb))
        results.append(subject)
        second_faces.append(second)
    times = [s.timestamp_s for s in analysis.stats if math.isfinite(s.timestamp_s)]
    duration = (
        (max(times) - min(times) + (1.0 / capture.fps if capture.fps else 0.0)) if len(times) > 1 else None
    )
    orientation = median_orientation_scores(images, check_settings.orientation_frames) if images else None
    assessment = check.assess(
        images,
        results,
        duration,
        capture.fps,
        check_settings,
        np.asarray(second_faces, np.float64),
        orientation,
    )
    if capture.source.info.kind == VIDEO:
        colour = read_colour_description(capture.source.info.path)
        sdr = sdr_check(colour)
        if sdr is not None:
            assessment.checks.insert(0, sdr)
            assessment.extra["colour"] = asdict(colour)
    assessment.crop = check.plan_crop(assessment.boxes, analysis.width, analysis.height, crop_settings)
    return assessment


def upright_capture(
    capture: Capture,
    analysis: Analysis,
    decisions: Sequence[FrameDecision],
    check_settings: check.CheckSettings,
    crop_settings: check.CropSettings,
) -> tuple[Capture, Analysis, check.Assessment]:
    """``assess_capture``; where the face is upright only with the picture turned (a video whose
    rotation flag was lost or is wrong), the video decoded turned and assessed again, so every
    later stage sees it upright. Frame selection stands: sharpness and thumbnail differences do
    not change under a quarter turn. Other sources are left to fail the check."""
    assessment = assess_capture(capture, analysis, decisions, check_settings, crop_settings)
    turn = check.upright_turn(assessment)
    if not turn or not isinstance(capture.source, VideoSource):
        return capture, analysis, assessment
    LOG.warning(
        "%s: the face is upright only with the picture turned %d° clockwise; the video is decoded so",
        capture.subject,
        turn,
    )
    capture = replace(capture, source=capture.source.turned(turn))
    if turn in (90, 270):
        analysis = replace(analysis, width=analysis.height, height=analysis.width)
    turned = assess_capture(capture, analysis, decisions, check_settings, crop_settings)
    turned.extra["turned_upright_deg"] = turn
    return capture, analysis, turned


def require_usable(capture: Capture, assessment: check.Assessment) -> None:
    """StageInputError naming every failed check and what to reshoot."""
    failed = assessment.failures()
    if failed:
        raise StageInputError(
            STAGE,
            capture.subject,
            "this capture cannot make an avatar: " + "; ".join(c.message for c in failed),
            "; ".join(dict.fromkeys(c.fix for c in failed)),
        )


# --------------------------------------------------------------------- annotations and segments


def selected_indices(decisions: Sequence[FrameDecision]) -> np.ndarray:
    return np.array([d.index for d in decisions if d.selected], dtype=np.int64)


def _annotation_error(capture: Capture, problem: str) -> StageInputError:
    return StageInputError(
        STAGE,
        capture.subject,
        problem,
        "re-export the bundle so its annotations have one row per video frame, at the frame size",
    )


def subset_annotations(
    capture: Capture, analysis: Analysis, decisions: Sequence[FrameDecision]
) -> dict[str, dict[str, np.ndarray]]:
    """The bundle's provided landmarks and masks at the selected frames.

    Returns ``{"landmarks": {points [K, L, 2], confidence [K, L], layout, source_index [K]},
    "masks": {masks [K, H, W], source_index [K]}}`` (entries present only when provided).
    Raises StageInputError when their frame count or size does not match the source.
    """
    picks = selected_indices(decisions)
    count = analysis.frame_count
    subsets: dict[str, dict[str, np.ndarray]] = {}
    if capture.landmarks is not None:
        arrays = load_npz(capture.landmarks.file)
        points, confidence = arrays.get("points"), arrays.get("confidence")
        if points is None or points.ndim != 3 or points.shape[0] != count or points.shape[2] != 2:
            shape = None if points is None else points.shape
            raise _annotation_error(
                capture,
                f"{capture.landmarks.file.name} points have shape {shape}, expected [{count}, L, 2] for {count} source frames",
            )
        if confidence is None or confidence.shape != points.shape[:2]:
            raise _annotation_error(
                capture, f"{capture.landmarks.file.name} confidence does not match points {points.shape[:2]}"
            )
        layout = str(capture.landmarks.meta.get("layout", ""))
        subsets["landmarks"] = {
            "points": points[picks].astype(np.float32),
            "confidence": confidence[picks].astype(np.float32),
            "layout": np.array(layout),
            "source_index": picks,
        }
    if capture.masks is not None:
        masks = load_npz(capture.masks.file).get("masks")
        expected = (count, analysis.height, analysis.width)
        if masks is None or masks.shape != expected:
            shape = None if masks is None else masks.shape
            raise _annotation_error(
                capture, f"{capture.masks.file.name} masks have shape {shape}, expected {list(expected)}"
            )
        subsets["masks"] = {"masks": masks[picks].astype(np.uint8), "source_index": picks}
    return subsets


# --------------------------------------------------------------------- writing

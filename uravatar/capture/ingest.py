"""The ingest stage's library: open a capture, measure and select frames, write 00_ingest.

Outputs (docs/phone_stages.md, "00_ingest"):
    frames/{k:05d}.png    selected frames, sRGB uint8, k = 0..K-1 in time order (for COLMAP)
    linear/{k:05d}.exr    the same frames scene-linear (half float), for fitting
    frames.csv            one row per source frame: index, timestamp_s, sharpness, selected,
                          reason, output (k, or -1 when not selected), segment ("" if none)
    capture.json          source, codec, fps, size after rotation, rotation, counts, segments
                          in output indices, the selection settings and carried annotations
    provided_landmarks.npz / provided_masks.npz   a bundle's annotations at the selected frames

Sources: a capture bundle folder (``synthetic``, or ``bundle`` for imported captures), a
video file, or a folder of PNG/JPEG, DNG or EXR/HDR stills (see
:mod:`uravatar.capture.frame_sources`). A bundle's provided landmarks and masks are taken to
be in the coordinates of the upright frames, one row per decoded source frame.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from uravatar.capture import capture_check as check
from uravatar.capture.exif_intrinsics import exif_intrinsics
from uravatar.capture.frame_sources import (
    DNG,
    EXR,
    FRAMES,
    VIDEO,
    FrameSource,
    RawSettings,
    folder_kind,
    open_frame_source,
)
from uravatar.capture.ingest_frames import FRAMES_CSV
from uravatar.capture.selection import (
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
from uravatar.capture.video import STAGE, VideoSettings, regularise_timestamps
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.atomic import atomic_write_json, atomic_write_text
from uravatar.io.capture_format import CAPTURE_FORMAT
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.errors import StageInputError
from uravatar.io.images import write_exr, write_png

LOG = logging.getLogger(__name__)

SYNTHETIC = "synthetic"
BUNDLE = "bundle"
BUNDLE_KINDS = (SYNTHETIC, BUNDLE)
SOURCE_KINDS = (SYNTHETIC, BUNDLE, VIDEO, FRAMES, DNG, EXR)

CAPTURE_JSON = "capture.json"
BUNDLE_VIDEO_KEY = "video"
BUNDLE_FRAMES_KEY = "frames"

INGEST_FORMAT = "uravatar-ingest"
INGEST_VERSION = 1
FRAMES_DIR = "frames"
LINEAR_DIR = "linear"
FRAME_NAME = "{k:05d}"
LANDMARKS_OUT = "provided_landmarks.npz"
MASKS_OUT = "provided_masks.npz"
CSV_FLOAT_FORMAT = "%.6f"
CSV_COLUMNS = ("index", "timestamp_s", "sharpness", "selected", "reason", "output", "segment")
LINEAR_HALF = True  # half float keeps ~3 significant digits: ample for 8-16 bit sources

BUNDLE_FIX = "regenerate the capture bundle (rule synth_phone, or the importer that wrote it)"


@dataclass(frozen=True)
class ProvidedAnnotation:
    """A bundle's provided landmarks or masks.

    Fields:
        file: the bundle's .npz.
        meta: its capture.json entry (``provided``, ``exact``, ``layout``, ``count``...).
    """

    file: Path
    meta: dict


@dataclass
class Capture:
    """An opened capture.

    Fields:
        subject: subject id (for messages and records).
        kind: the source kind given on the command line (see :data:`SOURCE_KINDS`).
        path: the path given on the command line.
        source: the frames.
        segments: ``[{name, start, end}]`` in source frame indices, inclusive (bundles).
        landmarks, masks: provided annotations (bundles that carry them).
        bundle: the bundle's capture.json (bundles only).
    """

    subject: str
    kind: str
    path: Path
    source: FrameSource
    segments: list[dict] = field(default_factory=list)
    landmarks: ProvidedAnnotation | None = None
    masks: ProvidedAnnotation | None = None
    bundle: dict | None = None

    @property
    def fps(self) -> float | None:
        """The source's frame rate, else the bundle's."""
        if self.source.info.fps:
            return self.source.info.fps
        value = (self.bundle or {}).get("fps")
        return float(value) if value else None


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


def _read_bundle_json(subject: str, folder: Path) -> dict:
    path = folder / CAPTURE_JSON
    if not folder.is_dir():
        raise StageInputError(STAGE, subject, f"capture bundle {folder} is not a folder", BUNDLE_FIX)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StageInputError(
            STAGE, subject, f"capture bundle {folder} has no {CAPTURE_JSON}", BUNDLE_FIX
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StageInputError(STAGE, subject, f"{path} is not valid JSON ({exc})", BUNDLE_FIX) from exc
    if not isinstance(record, dict) or record.get("format") != CAPTURE_FORMAT:
        raise StageInputError(STAGE, subject, f"{path} is not a {CAPTURE_FORMAT} record", BUNDLE_FIX)
    return record


def _annotation(subject: str, folder: Path, record: dict, key: str) -> ProvidedAnnotation | None:
    entry = record.get(key)
    if not isinstance(entry, dict) or not entry.get("provided", True) or "file" not in entry:
        return None
    path = folder / entry["file"]
    if not path.is_file():
        raise StageInputError(
            STAGE, subject, f"capture.json lists {key} file {path}, which is missing", BUNDLE_FIX
        )
    return ProvidedAnnotation(file=path, meta=dict(entry))


def _open_bundle(
    subject: str, kind: str, folder: Path, video_settings: VideoSettings, raw_settings: RawSettings
) -> Capture:
    record = _read_bundle_json(subject, folder)
    if record.get(BUNDLE_VIDEO_KEY):
        source = open_frame_source(
            VIDEO, folder / record[BUNDLE_VIDEO_KEY], subject, video_settings=video_settings
        )
    elif record.get(BUNDLE_FRAMES_KEY):
        frames_dir = folder / record[BUNDLE_FRAMES_KEY]
        frames_kind = folder_kind(frames_dir) if frames_dir.is_dir() else None
        if frames_kind is None:
            raise StageInputError(
                STAGE,
                subject,
                f"bundle frames folder {frames_dir} holds no PNG/JPEG/DNG/EXR/HDR files",
                BUNDLE_FIX,
            )
        source = open_frame_source(
            frames_kind, frames_dir, subject, fps=record.get("fps"), raw_settings=raw_settings
        )
    else:
        raise StageInputError(
            STAGE,
            subject,
            f"{folder / CAPTURE_JSON} names neither a 'video' nor a 'frames' folder",
            BUNDLE_FIX,
        )
    segments = [dict(s) for s in record.get("segments") or []]
    for segment in segments:
        if not {"name", "start", "end"} <= set(segment):
            raise StageInputError(STAGE, subject, f"segment {segment} lacks name/start/end", BUNDLE_FIX)
    return Capture(
        subject=subject,
        kind=kind,
        path=folder,
        source=source,
        segments=segments,
        landmarks=_annotation(subject, folder, record, "landmarks"),
        masks=_annotation(subject, folder, record, "masks"),
        bundle=record,
    )


def open_capture(
    subject: str,
    kind: str,
    path: str | Path,
    fps: float | None = None,
    video_settings: VideoSettings = VideoSettings(),
    raw_settings: RawSettings = RawSettings(),
) -> Capture:
    """Open the capture at ``path`` as source ``kind`` (one of :data:`SOURCE_KINDS`).

    Args:
        fps: frame rate of a stills folder (its timestamps); videos and bundles carry their own.

    Raises StageInputError for anything unusable (missing, empty, not a video, no frames).
    """
    path = Path(path)
    if kind not in SOURCE_KINDS:
        raise StageInputError(
            STAGE, subject, f"unknown source kind {kind!r}", f"use one of {', '.join(SOURCE_KINDS)}"
        )
    if not path.exists():
        raise StageInputError(
            STAGE, subject, f"{kind} source {path} does not exist", "check the subject sheet's path column"
        )
    if kind in BUNDLE_KINDS:
        return _open_bundle(subject, kind, path, video_settings, raw_settings)
    source = open_frame_source(
        kind, path, subject, fps=fps, video_settings=video_settings, raw_settings=raw_settings
    )
    return Capture(subject=subject, kind=kind, path=path, source=source)


# --------------------------------------------------------------------- measuring and selecting


def _too_few(subject: str, count: int, settings: SelectionSettings, detail: str) -> StageInputError:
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
        counts = ", ".join(f"{n} {reason}" for reason, n in reason_counts(decisions).items())
        raise _too_few(capture.subject, selected, settings, f"of {analysis.frame_count} frames: {counts}")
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
    images, results = [], []
    detector = face_mesh_detector()
    for frame in capture.source.frames_at(selected):
        if frame.srgb is None:
            continue
        images.append(frame.srgb)
        results.append(detector.detect(frame.srgb))
    times = [s.timestamp_s for s in analysis.stats if math.isfinite(s.timestamp_s)]
    duration = (
        (max(times) - min(times) + (1.0 / capture.fps if capture.fps else 0.0)) if len(times) > 1 else None
    )
    assessment = check.assess(images, results, duration, capture.fps, check_settings)
    assessment.crop = check.plan_crop(assessment.boxes, analysis.width, analysis.height, crop_settings)
    return assessment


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


def _selected_indices(decisions: Sequence[FrameDecision]) -> np.ndarray:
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
    picks = _selected_indices(decisions)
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


def segment_of(index: int, segments: Sequence[dict]) -> str:
    """Name of the first segment whose inclusive [start, end] holds ``index`` ("" if none)."""
    for segment in segments:
        if int(segment["start"]) <= index <= int(segment["end"]):
            return str(segment["name"])
    return ""


def map_segments(segments: Sequence[dict], decisions: Sequence[FrameDecision]) -> list[dict]:
    """Segments in output indices: ``{name, start, end, count, source_start, source_end}``.

    start/end are the first and last output index k inside the segment (inclusive), None
    when no frame of the segment was selected.
    """
    mapped = []
    for segment in segments:
        lo, hi = int(segment["start"]), int(segment["end"])
        outputs = [d.output for d in decisions if d.selected and lo <= d.index <= hi]
        mapped.append(
            {
                "name": str(segment["name"]),
                "start": min(outputs) if outputs else None,
                "end": max(outputs) if outputs else None,
                "count": len(outputs),
                "source_start": lo,
                "source_end": hi,
            }
        )
    return mapped


# --------------------------------------------------------------------- writing


def frames_table(
    analysis: Analysis, decisions: Sequence[FrameDecision], segments: Sequence[dict]
) -> pd.DataFrame:
    """frames.csv: one row per source frame (columns :data:`CSV_COLUMNS`)."""
    rows = [
        {
            "index": stat.index,
            "timestamp_s": stat.timestamp_s,
            "sharpness": stat.sharpness,
            "selected": decision.selected,
            "reason": decision.reason,
            "output": decision.output,
            "segment": segment_of(stat.index, segments),
        }
        for stat, decision in zip(analysis.stats, decisions)
    ]
    return pd.DataFrame(rows, columns=list(CSV_COLUMNS))


def _write_frames(
    out_dir: Path, capture: Capture, decisions: Sequence[FrameDecision], crop: check.CropPlan | None = None
) -> None:
    outputs = {d.index: d.output for d in decisions if d.selected}
    written = 0
    for frame in capture.source.frames_at(sorted(outputs)):
        if frame.srgb is None:
            raise StageInputError(
                STAGE,
                capture.subject,
                f"frame {frame.index} ({frame.name}) became unreadable during ingest",
                "rerun the stage on unchanged input",
            )
        name = FRAME_NAME.format(k=outputs[frame.index])
        linear, srgb = frame.linear_rgb(), frame.srgb
        if crop is not None:
            # resampled in linear light, the PNG encoded from it, so both files hold one image
            linear = check.apply_crop(linear, crop)
            srgb = linear_to_srgb_uint8(linear)
        write_png(out_dir / FRAMES_DIR / f"{name}.png", srgb)
        write_exr(out_dir / LINEAR_DIR / f"{name}.exr", linear, half=LINEAR_HALF)
        written += 1
    if written != len(outputs):
        raise StageInputError(
            STAGE,
            capture.subject,
            f"wrote {written} of {len(outputs)} selected frames",
            "rerun the stage on unchanged input",
        )


def _provided_record(capture: Capture, subsets: dict[str, dict[str, np.ndarray]]) -> dict:
    record: dict[str, dict | None] = {"landmarks": None, "masks": None}
    if "landmarks" in subsets and capture.landmarks is not None:
        meta = capture.landmarks.meta
        record["landmarks"] = {
            "file": LANDMARKS_OUT,
            "source_file": capture.landmarks.file.name,
            "exact": bool(meta.get("exact", False)),
            "layout": meta.get("layout"),
            "count": int(subsets["landmarks"]["points"].shape[1]),
        }
    if "masks" in subsets and capture.masks is not None:
        record["masks"] = {
            "file": MASKS_OUT,
            "source_file": capture.masks.file.name,
            "exact": bool(capture.masks.meta.get("exact", False)),
        }
    return record


def capture_record(
    capture: Capture,
    analysis: Analysis,
    decisions: Sequence[FrameDecision],
    subsets: dict[str, dict[str, np.ndarray]],
    settings: SelectionSettings,
    assessment: check.Assessment | None = None,
) -> dict:
    """The stage's capture.json content (width and height of the written, possibly cropped
    frames; ``source_width`` / ``source_height`` of the decoded ones)."""
    info = capture.source.info
    crop = assessment.crop if assessment is not None else None
    intrinsics = (capture.bundle or {}).get("provided_intrinsics")
    if intrinsics is None and capture.kind in (FRAMES, DNG):
        first = next((d.index for d in decisions if d.selected), None)
        files = capture.source.info.files or ()
        if first is not None and first < len(files):
            intrinsics = exif_intrinsics(
                capture.source.info.path / files[first], analysis.width, analysis.height
            )
    if crop is not None and intrinsics and all(k in intrinsics for k in ("fx", "fy", "cx", "cy")):
        intrinsics = check.crop_intrinsics(intrinsics, crop, analysis.width, analysis.height)
    return {
        "format": INGEST_FORMAT,
        "version": INGEST_VERSION,
        "subject": capture.subject,
        "source_kind": capture.kind,
        "source_path": str(capture.path),
        "source": info.to_record(),
        "codec": info.codec,
        "fps": capture.fps,
        "width": crop.width if crop else analysis.width,
        "height": crop.height if crop else analysis.height,
        "source_width": analysis.width,
        "source_height": analysis.height,
        "crop": crop.record() if crop else None,
        "assessment": assessment.record() if assessment is not None else None,
        "rotation_deg": info.rotation_deg,
        "source_frame_count": analysis.frame_count,
        "container_frame_count": info.container_frame_count,
        "selected_count": int(sum(d.selected for d in decisions)),
        "selected_source_indices": _selected_indices(decisions),
        "timestamps": analysis.timestamp_origin,
        "segments": map_segments(capture.segments, decisions),
        "provided": _provided_record(capture, subsets),
        "reasons": reason_counts(decisions),
        "selection": asdict(settings),
        "frames": f"{FRAMES_DIR}/{FRAME_NAME}.png",
        "linear": f"{LINEAR_DIR}/{FRAME_NAME}.exr",
        "table": FRAMES_CSV,
        # calibration an importer read (e.g. Goliath calib.txt): passed on for COLMAP
        "provided_intrinsics": intrinsics,
    }


def write_ingest(
    out_dir: str | Path,
    capture: Capture,
    analysis: Analysis,
    decisions: Sequence[FrameDecision],
    subsets: dict[str, dict[str, np.ndarray]],
    settings: SelectionSettings,
    assessment: check.Assessment | None = None,
) -> dict:
    """Write the 00_ingest outputs (module docstring) into ``out_dir``; returns capture.json."""
    out_dir = Path(out_dir)
    _write_frames(out_dir, capture, decisions, assessment.crop if assessment is not None else None)
    table = frames_table(analysis, decisions, capture.segments)
    atomic_write_text(out_dir / FRAMES_CSV, table.to_csv(index=False, float_format=CSV_FLOAT_FORMAT))
    if "landmarks" in subsets:
        save_npz(out_dir / LANDMARKS_OUT, **subsets["landmarks"])
    if "masks" in subsets:
        save_npz(out_dir / MASKS_OUT, **subsets["masks"])
    record = capture_record(capture, analysis, decisions, subsets, settings, assessment)
    atomic_write_json(out_dir / CAPTURE_JSON, record)
    return record

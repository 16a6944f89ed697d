"""The ingest stage's sources, opened as one ``Capture`` (``uravatar.capture.ingest``): a capture
bundle folder (``synthetic``, or ``bundle`` for imported captures) with its capture.json and
provided landmarks and masks, a video file, or a folder of PNG/JPEG, DNG or EXR/HDR stills
(:mod:`uravatar.capture.frame_sources`). A bundle's provided landmarks and masks are taken to be
in the coordinates of the upright frames, one row per decoded source frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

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
from uravatar.capture.video import STAGE, VideoSettings
from uravatar.io.capture_format import CAPTURE_FORMAT
from uravatar.io.errors import StageInputError

SYNTHETIC = "synthetic"


BUNDLE = "bundle"


BUNDLE_KINDS = (SYNTHETIC, BUNDLE)


SOURCE_KINDS = (SYNTHETIC, BUNDLE, VIDEO, FRAMES, DNG, EXR)


CAPTURE_JSON = "capture.json"


BUNDLE_VIDEO_KEY = "video"


BUNDLE_FRAMES_KEY = "frames"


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

"""The ingest stage's writer (``uravatar.capture.ingest``). Outputs (docs/phone_stages.md, "00_ingest"):

frames/{k:05d}.png    selected frames, sRGB uint8, k = 0..K-1 in time order (for COLMAP)
linear/{k:05d}.exr    the same frames scene-linear (half float), for fitting
frames.csv            one row per source frame: index, timestamp_s, sharpness, selected,
                      reason, output (k, or -1 when not selected), segment ("" if none)
capture.json          source, codec, fps, size after rotation, rotation, counts, segments
                      in output indices, the selection settings and carried annotations
provided_landmarks.npz / provided_masks.npz   a bundle's annotations at the selected frames
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd

from uravatar.capture import capture_check as check
from uravatar.capture.exif_intrinsics import exif_intrinsics
from uravatar.capture.frame_sources import DNG, FRAMES
from uravatar.capture.ingest import Analysis, selected_indices
from uravatar.capture.ingest_frames import FRAMES_CSV
from uravatar.capture.ingest_sources import CAPTURE_JSON, Capture
from uravatar.capture.selection import (
    FrameDecision,
    SelectionSettings,
    reason_counts,
)
from uravatar.capture.video import STAGE
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_write_json, atomic_write_text
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.errors import StageInputError
from uravatar.io.images import write_exr, write_png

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
        "selected_source_indices": selected_indices(decisions),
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

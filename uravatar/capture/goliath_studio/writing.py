"""Writing the capture bundle: each view's linear image and mask, and capture.json's metadata."""

from __future__ import annotations

import zipfile
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture import landmarks as lm
from uravatar.capture.face_detection import face_mesh_detector
from uravatar.capture.goliath_studio.assumptions import (
    CONVENTION,
    HEAD_POSE_CONVENTION,
    IMAGE_NAME,
    MASK_NAME,
    SOURCE,
    GoliathStudioAssumptions,
    StudioImportSettings,
)
from uravatar.capture.goliath_studio.planning import lights_json
from uravatar.capture.goliath_studio.reading import decode_labels, decode_rgb, read_head_poses
from uravatar.capture.goliath_studio.records import Camera, FramePlan, Lights, View, add_note
from uravatar.capture.goliath_studio.rig_math import (
    detection_image,
    foreground_mask,
    spread_indices,
    to_linear,
)
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_write_json, atomic_write_text
from uravatar.io.capture_format import CAPTURE_FORMAT, CAPTURE_VERSION
from uravatar.io.images import write_exr, write_png


@dataclass
class Written:
    """What the frame loop wrote: the kept frames and, per kept frame, [V, …] arrays."""

    kept: list[FramePlan] = field(default_factory=list)
    points: list[np.ndarray] = field(default_factory=list)
    confidence: list[np.ndarray] = field(default_factory=list)
    valid: list[np.ndarray] = field(default_factory=list)
    present: list[np.ndarray] = field(default_factory=list)
    borrowed_from: list[np.ndarray] = field(default_factory=list)
    reasons: Counter = field(default_factory=Counter)
    tiles: list[np.ndarray] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)


def read_view(
    cam: Camera, view: View, assumptions: GoliathStudioAssumptions
) -> tuple[np.ndarray, np.ndarray]:
    """(linear [h, w, 3] at the written size, mask uint8 0/255 [h, w]) of one view; ValueError
    when an entry does not decode or the image is not the camera's size."""
    try:
        raw = decode_rgb(cam.image_archive.read(view.image))
        labels = decode_labels(cam.mask_archive.read(view.mask))
    except (zipfile.BadZipFile, KeyError) as exc:
        raise ValueError(str(exc)) from None
    if raw.shape[:2] != cam.decoded_size:
        raise ValueError(
            f"image is {raw.shape[1]}x{raw.shape[0]}, not {cam.decoded_size[1]}x{cam.decoded_size[0]} like the camera's others"
        )
    linear = to_linear(raw, assumptions)
    if linear.shape[:2] != (cam.out.height, cam.out.width):
        linear = cv2.resize(linear, (cam.out.width, cam.out.height), interpolation=cv2.INTER_AREA)
    return linear, foreground_mask(labels, cam.out.width, cam.out.height, assumptions)


def write_frames(
    bundle: Path,
    cameras: list[Camera],
    plans: list[FramePlan],
    settings: StudioImportSettings,
    assumptions: GoliathStudioAssumptions,
    notes: list[str],
    note_counts: Counter,
    counts: Counter,
) -> Written:
    """Stream the planned frames' views into `bundle` as EXR + mask PNG, numbering kept
    frames 0..F-1, and detect landmarks on each view (MediaPipe Face Mesh → uravatar-70,
    the landmarks stage's functions). A frame left with fewer than `min_views` readable
    views is removed again."""
    n_views = len(cameras)
    sheet_views = set(spread_indices(n_views, settings.sheet_views))
    detector = face_mesh_detector(settings.landmarks.detection)
    out = Written()
    for plan in plans:
        index = len(out.kept)
        written: list[Path] = []
        points = np.zeros((n_views, layouts.URAVATAR_POINTS, 2), np.float32)
        confidence = np.zeros((n_views, layouts.URAVATAR_POINTS), np.float32)
        valid = np.zeros(n_views, bool)
        present = np.zeros(n_views, bool)
        borrowed_from = np.full(n_views, -1, np.int64)
        reasons: Counter = Counter()
        tiles = []
        for view in plan.views:
            cam = cameras[view.camera]
            try:
                linear, mask = read_view(cam, view, assumptions)
            except ValueError as exc:
                counts["skipped_unreadable"] += 1
                add_note(
                    notes,
                    note_counts,
                    "unreadable",
                    f"frame {plan.frame} camera {cam.id}: {exc}; view skipped",
                )
                continue
            written.append(write_exr(bundle / IMAGE_NAME.format(camera=cam.id, frame=index), linear))
            written.append(write_png(bundle / MASK_NAME.format(camera=cam.id, frame=index), mask))
            detect_rgb = detection_image(linear, settings)
            found = lm.mediapipe_frame(
                detector.detect(detect_rgb), cam.out.width, cam.out.height, settings.landmarks
            )
            reasons[found.reason] += 1
            if found.valid:  # a view without a usable face keeps confidence 0 (and points 0)
                points[view.camera] = np.nan_to_num(found.points, nan=0.0)
                confidence[view.camera] = found.confidence
                valid[view.camera] = True
            present[view.camera] = True
            if view.mask_from != plan.frame:
                borrowed_from[view.camera] = view.mask_from
            if index < settings.sheet_frames and view.camera in sheet_views:
                tiles.append(
                    (
                        lm.overlay_tile(detect_rgb, found, mask, settings.landmarks),
                        f"{index} cam{cam.id}" + ("" if found.valid else f" {found.reason}"),
                    )
                )
        if present.sum() < settings.min_views:
            for path in written:
                path.unlink()
            counts["skipped_few_views"] += 1
            continue
        out.kept.append(plan)
        out.points.append(points)
        out.confidence.append(confidence)
        out.valid.append(valid)
        out.present.append(present)
        out.borrowed_from.append(borrowed_from)
        out.reasons.update(reasons)
        for tile, label in tiles:
            out.tiles.append(tile)
            out.labels.append(label)
    counts["masks_borrowed"] = int(sum((b >= 0).sum() for b in out.borrowed_from))
    counts["views_written"] = int(sum(p.sum() for p in out.present))
    return out


SKIP_COUNTERS = (
    "frames_candidate",
    "frames_outside_splits",
    "frames_not_selected",
    "views_written",
    "skipped_missing_light",
    "skipped_missing_image",
    "skipped_missing_mask",
    "skipped_unreadable",
    "skipped_few_views",
    "masks_borrowed",
    "missing_head_pose",
)


def write_metadata(
    bundle: Path,
    subject: str,
    capture_dir: Path,
    cameras: list[Camera],
    written: Written,
    lights: Lights,
    pose_zip: zipfile.ZipFile | None,
    assumptions: GoliathStudioAssumptions,
    notes: list[str],
    counts: Counter,
) -> dict:
    """calibration.json, lights.json, landmarks.npz, head_pose.npz, views.npz,
    source_frames.csv and capture.json of the written frames; returns capture.json."""
    kept = written.kept
    frames = [p.frame for p in kept]
    present = np.stack(written.present)
    head_R, head_t, head_valid = read_head_poses(pose_zip, frames, assumptions)
    counts["missing_head_pose"] = int((~head_valid).sum())
    atomic_write_json(
        bundle / "calibration.json",
        {"convention": CONVENTION, "cameras": [{"id": cam.id, **cam.out.as_dict()} for cam in cameras]},
    )
    atomic_write_json(bundle / "lights.json", lights_json(lights, [p.pattern for p in kept], assumptions))
    save_npz(
        bundle / "landmarks.npz",
        points=np.stack(written.points),
        confidence=np.stack(written.confidence),
        valid=np.stack(written.valid),
    )
    save_npz(bundle / "head_pose.npz", R=head_R, t=head_t, valid=head_valid)
    borrowed_from = np.stack(written.borrowed_from)
    save_npz(
        bundle / "views.npz", present=present, mask_borrowed=borrowed_from >= 0, mask_from_frame=borrowed_from
    )
    table = pd.DataFrame(
        {
            "index": range(len(kept)),
            "goliath_frame": frames,
            "split": [p.split for p in kept],
            "pattern": [p.pattern for p in kept],
            "lights_on": [len(lights.patterns[p.pattern]) for p in kept],
            "views": present.sum(axis=1),
        }
    )
    atomic_write_text(bundle / "source_frames.csv", table.to_csv(index=False))
    capture = {
        "format": CAPTURE_FORMAT,
        "version": CAPTURE_VERSION,
        "subject": subject,
        "source": SOURCE,
        "kind": "studio",
        "views": len(cameras),
        "frames": len(kept),
        "exposure": assumptions.exposure,
        "images": IMAGE_NAME,
        "masks": MASK_NAME,
        "landmarks": {
            "file": "landmarks.npz",
            "provided": True,
            "exact": False,
            "layout": layouts.URAVATAR_70,
            "count": layouts.URAVATAR_POINTS,
            "detector": lm.SOURCE_MEDIAPIPE,
        },
        "head_pose": {"file": "head_pose.npz", "convention": HEAD_POSE_CONVENTION},
        "view_presence": {"file": "views.npz", "complete": bool(present.all())},
        "source_frames": "source_frames.csv",
        "goliath": {
            "capture_dir": str(capture_dir),
            "cameras": [cam.id for cam in cameras],
            "counts": {k: int(counts[k]) for k in SKIP_COUNTERS},
            "notes": notes,
            "assumptions": asdict(assumptions),
        },
    }
    atomic_write_json(bundle / "capture.json", capture)
    return capture

"""Which cameras and frames to import: usable cameras, the frames each light pattern gives, each camera's image size, and the notes the plan records."""

from __future__ import annotations

import bisect
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from uravatar.capture.goliath_studio.assumptions import (
    FIT_ATTEMPTS,
    MAX_NOTES,
    STAGE,
    GoliathStudioAssumptions,
    StudioImportSettings,
)
from uravatar.capture.goliath_studio.reading import decode_rgb
from uravatar.capture.goliath_studio.records import Camera, FramePlan, Lights, View
from uravatar.capture.goliath_studio.rig_math import scale_intrinsics, sensor_scale, subject_distance
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.errors import StageInputError


def usable_cameras(
    capture_dir: Path,
    calibration: dict,
    subject: str,
    assumptions: GoliathStudioAssumptions,
    notes: list[str],
    figures: dict,
) -> list[Camera]:
    """The calibrated cameras with an image zip and a segmentation zip, in id order (those
    without segmentation are noted: they would have no masks). StageInputError when none."""
    image_dir, mask_dir = (
        capture_dir / assumptions.image_folder,
        capture_dir / assumptions.segmentation_folder,
    )
    with_images = [
        cid for cid in sorted(calibration) if (image_dir / assumptions.image_zip.format(camera=cid)).is_file()
    ]
    figures.update(cameras_in_calibration=len(calibration), cameras_with_images=len(with_images))
    if not with_images:
        raise StageInputError(
            STAGE,
            subject,
            f"none of the {len(calibration)} calibrated cameras has an image zip in {image_dir}",
            f"expected {assumptions.image_folder}/{assumptions.image_zip.format(camera='<cameraId>')} for the cameraIds of {assumptions.calibration}",
        )
    usable, unsegmented = [], []
    for cid in with_images:
        mask_zip = mask_dir / assumptions.segmentation_zip.format(camera=cid)
        if not mask_zip.is_file():
            unsegmented.append(cid)
            continue
        K, R, t = calibration[cid]
        usable.append(Camera(cid, K, R, t, image_dir / assumptions.image_zip.format(camera=cid), mask_zip))
    figures["cameras_without_segmentation"] = len(unsegmented)
    if unsegmented:
        notes.append(
            f"cameras without {assumptions.segmentation_folder} skipped (no masks): {', '.join(unsegmented[:MAX_NOTES])}{' …' if len(unsegmented) > MAX_NOTES else ''}"
        )
    if not usable:
        raise StageInputError(
            STAGE,
            subject,
            f"none of the {len(with_images)} cameras with images has a {assumptions.segmentation_folder}/{assumptions.segmentation_zip.format(camera='<cameraId>')}",
            "masks come only from the capture's part segmentation; re-extract segmentation_parts/",
        )
    return usable


def nearest_mask(frame: int, mask_frames: list[int], max_gap: int) -> int | None:
    """The frame id nearest `frame` among sorted `mask_frames` within `max_gap` (earlier wins
    ties), or None."""
    at = bisect.bisect_left(mask_frames, frame)
    candidates = [mask_frames[i] for i in (at - 1, at) if 0 <= i < len(mask_frames)]
    candidates = [c for c in candidates if abs(c - frame) <= max_gap]
    return min(candidates, key=lambda c: (abs(c - frame), c)) if candidates else None


def plan_frames(
    cameras: list[Camera],
    lights: Lights,
    splits: dict[int, str] | None,
    settings: StudioImportSettings,
    counts: Counter,
) -> list[FramePlan]:
    """The frames to import with their views, from the zip listings alone; counts what is
    skipped (docs/studio_capture.md lists the counters). Candidates are the frames with an
    image in at least one of `cameras`."""
    mask_frames = [sorted(cam.masks) for cam in cameras]
    candidates = sorted(set().union(*(cam.images for cam in cameras)))
    plans = []
    for frame in candidates:
        split = splits.get(frame, "") if splits is not None else ""
        if settings.splits is not None and split not in settings.splits:
            counts["frames_outside_splits"] += 1
            continue
        counts["frames_candidate"] += 1
        pattern = lights.per_frame.get(frame)
        if pattern is None or not 0 <= pattern < len(lights.patterns):
            counts["skipped_missing_light"] += 1
            continue
        views = []
        for v, cam in enumerate(cameras):
            if frame not in cam.images:
                counts["skipped_missing_image"] += 1
                continue
            mask_from = (
                frame
                if frame in cam.masks
                else nearest_mask(frame, mask_frames[v], settings.mask_max_frame_gap)
            )
            if mask_from is None:
                counts["skipped_missing_mask"] += 1
                continue
            views.append(View(v, cam.images[frame], cam.masks[mask_from], mask_from))
        if len(views) < settings.min_views:
            counts["skipped_few_views"] += 1
            continue
        plans.append(FramePlan(frame, pattern, split, views))
    return plans


def fit_camera(
    cam: Camera, settings: StudioImportSettings, assumptions: GoliathStudioAssumptions, notes: list[str]
) -> bool:
    """Fill in `cam.decoded_size`, `release_scale` and `out` (our camera: metres, K for the
    written size) from its first decodable image (of the first FIT_ATTEMPTS); False (with a
    note) when none decodes or the size or K do not fit the image."""
    for frame in sorted(cam.images)[:FIT_ATTEMPTS]:
        try:
            height, width = decode_rgb(cam.image_archive.read(cam.images[frame])).shape[:2]
            break
        except (ValueError, zipfile.BadZipFile, KeyError):
            continue
    else:
        notes.append(f"camera {cam.id}: no image decodes; skipped")
        return False
    scale = sensor_scale(width, height, assumptions)
    if scale is None:
        notes.append(
            f"camera {cam.id}: images are {width}x{height}, not the {assumptions.sensor_size[0]}x{assumptions.sensor_size[1]} sensor's aspect; skipped"
        )
        return False
    K = scale_intrinsics(cam.K, *scale, assumptions.pixel_centre)
    if not (0 < K[0, 2] < width and 0 < K[1, 2] < height):
        notes.append(
            f"camera {cam.id}: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside its {width}x{height} images; skipped"
        )
        return False
    out_w, out_h = width, height
    if settings.max_size is not None and max(width, height) > settings.max_size:
        factor = settings.max_size / max(width, height)
        out_w, out_h = max(1, round(width * factor)), max(1, round(height * factor))
        K = scale_intrinsics(K, out_w / width, out_h / height, assumptions.pixel_centre)
    cam.decoded_size, cam.release_scale = (height, width), float(scale[0])
    cam.out = PinholeCamera(
        K=torch.as_tensor(K),
        R=torch.as_tensor(cam.R),
        t=torch.as_tensor(cam.t * assumptions.length_scale),
        width=int(out_w),
        height=int(out_h),
    )
    return True


def lights_json(lights: Lights, frame_patterns: list[int], assumptions: GoliathStudioAssumptions) -> dict:
    """lights.json: each light's intensity from the full-on pattern (else the first pattern
    listing it); each pattern also carries its own per-light intensities (durations vary)."""
    base = np.zeros(len(lights.positions))
    seen = np.zeros(len(lights.positions), bool)
    order = [assumptions.full_on_pattern] + [
        i for i in range(len(lights.patterns)) if i != assumptions.full_on_pattern
    ]
    for i in order:
        if 0 <= i < len(lights.patterns):
            for light, intensity in lights.patterns[i]:
                if not seen[light]:
                    base[light], seen[light] = intensity, True
    return {
        "units": f"metres; intensity is light-on duration / {assumptions.duration_unit:g} (Goliath), grey RGB, relative units; patterns list their own per-light intensities",
        "lights": [
            {"id": i, "position": p.tolist(), "intensity": [float(base[i])] * 3}
            for i, p in enumerate(lights.positions)
        ],
        "patterns": [
            {"id": k, "lights": [light for light, _ in p], "intensities": [[float(x)] * 3 for _, x in p]}
            for k, p in enumerate(lights.patterns)
        ],
        "frames": [{"frame": f, "pattern": int(p)} for f, p in enumerate(frame_patterns)],
    }


def describe_rig(cameras: list[Camera], assumptions: GoliathStudioAssumptions) -> str | None:
    """A note when the converted cameras do not stand a head rig's distance from the subject."""
    centres = np.stack([cam.out.center.numpy() for cam in cameras])
    axes = np.stack([cam.out.R.numpy()[2] for cam in cameras])
    distance = subject_distance(centres, axes)
    low, high = assumptions.subject_distance_m
    if distance is not None and not low <= distance <= high:
        return f"cameras stand {distance:.3g} m from the point they look at after scaling by {assumptions.length_scale:g}; expected {low}-{high} m: the millimetre guess (length_scale) may be wrong"
    return None

"""Reader of Goliath relightable head captures (`m--…--Head/`) → our studio capture bundle.

Goliath (Meta Codec Avatars, CC BY-NC 4.0) releases multi-view head captures under
time-multiplexed point lights (all lights on every third frame, groups of 5 otherwise), the
kind of studio capture URAvatar's universal prior is trained on. ../shared/GOLIATH.md ("Relightable
head capture") lists the layout, read from the public goliath loader
(`ca_code/utils/dataloader.py`); every value this module relies on — file names, the transposed
KRT, the 2× released downsampling, black level and gains, the duration normalisation, the units —
is collected in :data:`GOLIATH_STUDIO` below; nothing else in this module hard-codes one.
Tunables of the import itself (camera and frame subsets, image size, landmark detection) are in
:class:`StudioImportSettings`.

Output (docs/studio_capture.md, "Goliath relightable captures"): `<out>/capture/` in the studio
capture layout (``uravatar.studio.capture``; the synthetic world writes the same) — `images/cam{id}/{i:06d}.exr` (scene
linear), `masks/cam{id}/{i:06d}.png`, `calibration.json` (metres), `lights.json` (metres),
`landmarks.npz` (MediaPipe, uravatar-70), `capture.json` (kind `studio`) — plus
`head_pose.npz`, `views.npz` (which views each frame has) and `source_frames.csv` (output
index → Goliath frame id); `<out>/contact_sheet.png` and `<out>/manifest.json`. Frames are
numbered 0..F-1 in Goliath frame order; a frame is kept when it has a light pattern and at
least `min_views` views with an image and a mask. Images stream to disk one view at a time.
"""

from __future__ import annotations

import zipfile
from collections import Counter
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from uravatar.capture.goliath_studio.assumptions import (
    GOLIATH_STUDIO,
    MAX_NOTES,
    STAGE,
    GoliathStudioAssumptions,
    StudioImportSettings,
)
from uravatar.capture.goliath_studio.planning import (
    describe_rig,
    fit_camera,
    plan_frames,
    usable_cameras,
)
from uravatar.capture.goliath_studio.reading import frame_entries, read_calibration, read_lights, read_splits
from uravatar.capture.goliath_studio.records import Camera, FramePlan, Lights
from uravatar.capture.goliath_studio.rig_math import rig_focus, spread_cameras, spread_indices
from uravatar.capture.goliath_studio.writing import SKIP_COUNTERS, Written, write_frames, write_metadata
from uravatar.io.atomic import atomic_directory
from uravatar.io.errors import StageInputError
from uravatar.io.images import contact_sheet, write_png
from uravatar.io.manifest import StageRun


def _open_archives(
    stack: ExitStack,
    cameras: list[Camera],
    pose_path: Path,
    capture_dir: Path,
    subject: str,
    assumptions: GoliathStudioAssumptions,
) -> zipfile.ZipFile | None:
    """Every camera's image and mask zips opened on ``stack`` with their frame entries listed;
    the head-pose zip, when there is one."""
    try:
        for cam in cameras:
            cam.image_archive = stack.enter_context(zipfile.ZipFile(cam.image_zip))
            cam.mask_archive = stack.enter_context(zipfile.ZipFile(cam.mask_zip))
            cam.images = frame_entries(cam.image_archive, assumptions.image_suffixes, assumptions)
            cam.masks = frame_entries(cam.mask_archive, assumptions.mask_suffixes, assumptions)
        pose_zip = stack.enter_context(zipfile.ZipFile(pose_path)) if pose_path.is_file() else None
    except (zipfile.BadZipFile, OSError) as exc:
        raise StageInputError(
            STAGE,
            subject,
            f"a zip of {capture_dir} cannot be opened ({exc})",
            "re-download the capture; the zip is truncated or corrupt",
        ) from exc
    return pose_zip


def _fitting_cameras(
    cameras: list[Camera],
    capture_dir: Path,
    subject: str,
    settings: StudioImportSettings,
    assumptions: GoliathStudioAssumptions,
    notes: list[str],
) -> list[Camera]:
    """The cameras whose images fit their calibration, with notes on odd release scales and the
    rig; none is a ``StageInputError``."""
    cameras = [cam for cam in cameras if fit_camera(cam, settings, assumptions, notes)]
    if not cameras:
        raise StageInputError(
            STAGE,
            subject,
            f"no camera of {capture_dir} has images that fit its calibration ({'; '.join(notes[-3:])})",
            f"check {assumptions.image_folder}/ and {assumptions.calibration} (sensor assumed {assumptions.sensor_size[0]}x{assumptions.sensor_size[1]}, see --sensor-size)",
        )
    odd = [cam.id for cam in cameras if abs(cam.release_scale - 1.0 / assumptions.release_downsample) > 1e-6]
    if odd:
        notes.append(
            f"cameras {', '.join(odd[:MAX_NOTES])}: images are {cameras[0].release_scale:g} of the sensor size, not 1/{assumptions.release_downsample:g} as released; K scaled to the decoded size"
        )
    rig_note = describe_rig(cameras, assumptions)
    if rig_note:
        notes.append(rig_note)
    return cameras


def _record(
    run: StageRun,
    tmp: Path,
    figures: dict,
    cameras: list[Camera],
    written: Written,
    lights: Lights,
    assumptions: GoliathStudioAssumptions,
    counts: Counter,
    notes: list[str],
) -> None:
    """The import's figures (the skip counters among them) and its manifest."""
    run.figures.update(
        figures,
        cameras=[cam.id for cam in cameras],
        views=len(cameras),
        frames=len(written.kept),
        full_on_frames=sum(p.pattern == assumptions.full_on_pattern for p in written.kept),
        lights=len(lights.positions),
        patterns=len(lights.patterns),
        image_sizes=sorted({f"{cam.out.width}x{cam.out.height}" for cam in cameras}),
        release_scale=sorted({cam.release_scale for cam in cameras}),
        landmark_views=dict(written.reasons),
        **{k: int(counts[k]) for k in SKIP_COUNTERS},
        notes=notes,
    )
    run.add_output("capture", tmp / "capture")
    run.write(tmp / "manifest.json")


def _spread_subset(cameras: list[Camera], count: int) -> list[Camera]:
    """``count`` cameras spread over the rig around the point they look at."""
    centres = np.stack([-cam.R.T @ cam.t for cam in cameras])
    axes = np.stack([cam.R[2] for cam in cameras])
    return [cameras[i] for i in spread_cameras(centres, count, rig_focus(centres, axes))]


def _chosen_plans(
    cameras: list[Camera],
    lights: Lights,
    splits: dict[int, str] | None,
    settings: StudioImportSettings,
    counts: Counter,
    capture_dir: Path,
    subject: str,
) -> list[FramePlan]:
    """The frames to import (a light pattern and enough views each), spread over the capture."""
    plans = plan_frames(cameras, lights, splits, settings, counts)
    chosen = spread_indices(len(plans), settings.frames)
    counts["frames_not_selected"] = len(plans) - len(chosen)
    plans = [plans[i] for i in chosen]
    if not plans:
        raise StageInputError(
            STAGE,
            subject,
            f"no frame of {capture_dir} has a light pattern and an image and mask in at least {settings.min_views} of the {len(cameras)} cameras ({dict(counts)})",
            "check the capture's image/, segmentation_parts/ and lights/ folders, or import more cameras",
        )
    return plans


def _write_bundle(
    tmp: Path,
    cameras: list[Camera],
    plans: list[FramePlan],
    lights: Lights,
    pose_zip: zipfile.ZipFile | None,
    capture_dir: Path,
    subject: str,
    settings: StudioImportSettings,
    assumptions: GoliathStudioAssumptions,
    notes: list[str],
    counts: Counter,
) -> tuple[Written, dict]:
    """The bundle under ``tmp``/capture and its contact sheet; (what was written, capture.json)."""
    note_counts: Counter = Counter()
    written = write_frames(tmp / "capture", cameras, plans, settings, assumptions, notes, note_counts, counts)
    if not written.kept:
        raise StageInputError(
            STAGE,
            subject,
            f"no frame of {capture_dir} has {settings.min_views} readable views ({dict(counts)})",
            "re-download the capture's image/ and segmentation_parts/ zips",
        )
    if note_counts["unreadable"] > MAX_NOTES:
        notes.append(f"… and {note_counts['unreadable'] - MAX_NOTES} more unreadable views")
    capture = write_metadata(
        tmp / "capture",
        subject,
        capture_dir,
        cameras,
        written,
        lights,
        pose_zip,
        assumptions,
        notes,
        counts,
    )
    if written.tiles:
        write_png(
            tmp / "contact_sheet.png",
            contact_sheet(written.tiles, min(len(written.tiles), settings.sheet_views), written.labels),
        )
    return written, capture


def import_goliath_studio(
    capture_dir: str | Path,
    out_dir: str | Path,
    subject: str,
    settings: StudioImportSettings = StudioImportSettings(),
    assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO,
    run: StageRun | None = None,
) -> dict:
    """Turn a Goliath relightable head capture into a studio capture bundle (atomic).

    Args:
        capture_dir: the `m--…--Head/` folder.
        out_dir: the folder to write (replaced if it exists): `<out>/capture/` is the bundle
            (the layout of `write_studio_capture`, so `<out>` stands where a synthetic
            `results/synthetic/studio/<subject>` does), `<out>/contact_sheet.png`, and
            `<out>/manifest.json` when `run` is given.
        subject: our subject id (recorded; named in error messages).
        settings: camera/frame subsets, image size, detection (StudioImportSettings()).
        assumptions: the layout assumptions (GOLIATH_STUDIO).
        run: when given, its figures (the skip counters among them) and output digest are
            filled in and its manifest.json is written before the folder appears.

    Returns the capture.json content. Raises StageInputError for unusable input (no
    calibration, unreadable JSON, no usable camera, no usable frame); nothing is written then.
    """
    capture_dir = Path(capture_dir)
    if not capture_dir.is_dir():
        raise StageInputError(
            STAGE,
            subject,
            f"Goliath capture folder {capture_dir} does not exist",
            "point --capture at a m--…--Head folder",
        )
    notes: list[str] = []
    figures: dict = {}
    counts: Counter = Counter()
    calibration = read_calibration(capture_dir, subject, assumptions, notes)
    lights = read_lights(capture_dir, subject, assumptions)
    splits = read_splits(capture_dir, subject, assumptions)
    if settings.splits is not None and splits is None:
        raise StageInputError(
            STAGE,
            subject,
            f"splits {list(settings.splits)} were asked for but {capture_dir / assumptions.frame_splits} does not exist",
            "leave out --split to import every frame",
        )
    cameras = usable_cameras(capture_dir, calibration, subject, assumptions, notes, figures)
    if settings.cameras is not None:
        cameras = _spread_subset(cameras, settings.cameras)
    pose_path = capture_dir / assumptions.head_pose_zip
    if not pose_path.is_file():
        notes.append(f"no {assumptions.head_pose_zip}: every head pose is invalid")

    with ExitStack() as stack:
        pose_zip = _open_archives(stack, cameras, pose_path, capture_dir, subject, assumptions)

        cameras = _fitting_cameras(cameras, capture_dir, subject, settings, assumptions, notes)

        plans = _chosen_plans(cameras, lights, splits, settings, counts, capture_dir, subject)

        with atomic_directory(out_dir) as tmp:
            written, capture = _write_bundle(
                tmp,
                cameras,
                plans,
                lights,
                pose_zip,
                capture_dir,
                subject,
                settings,
                assumptions,
                notes,
                counts,
            )
            if run is not None:
                _record(run, tmp, figures, cameras, written, lights, assumptions, counts, notes)
    return capture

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

import bisect
import io
import json
import re
import zipfile
from collections import Counter
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch
from PIL import Image, UnidentifiedImageError

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture import landmarks as lm
from uravatar.capture.face_detection import face_mesh_detector
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_directory, atomic_write_json, atomic_write_text
from uravatar.io.capture_format import CAPTURE_FORMAT, CAPTURE_VERSION
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.errors import StageInputError
from uravatar.io.images import contact_sheet, write_exr, write_png
from uravatar.io.manifest import StageRun

STAGE = "import_goliath_studio"
SOURCE = "goliath_studio"
CONVENTION = "opencv world->camera, x_cam = R x + t"
HEAD_POSE_CONVENTION = "head->world, x_world = R x_head + t (Goliath head_pose), metres"
IMAGE_NAME = "images/cam{camera}/{frame:06d}.exr"
MASK_NAME = "masks/cam{camera}/{frame:06d}.png"
MASK_FOREGROUND = 255
MAX_NOTES = 20  # per-item notes kept in capture.json; the rest are counted
FIT_ATTEMPTS = 5  # images tried per camera to learn its size before giving the camera up
_MAX_CONDITION = 1e6  # optical axes this close to parallel do not locate the subject
_TINY = 1e-12


# ----------------------------------------------------------------------------- assumptions
@dataclass(frozen=True)
class GoliathStudioAssumptions:
    """Everything this reader takes from the Goliath head layout.

    Sources: ../shared/GOLIATH.md, "Relightable head capture" (from the public goliath loader
    `ca_code/utils/dataloader.py` and the datasheet). "loader" below means that file.

    Fields:
        calibration: "camera_calibration.json"; `{"KRT": [{"cameraId", "K", "T", …}]}`
            (loader). krt_key, camera_key, k_key, t_key: its keys.
        transposed: True; K (3×3) and T (4×4) are stored transposed, `T.T[:3, :4]` is the
            world→camera `[R|t]` (loader).
        sensor_size: (4096, 2668), long × short side of the sensor K is given for
            (GOLIATH.md). The orientation is taken from the decoded image: GOLIATH.md reads the
            release as 2048×1334 W×H, while the loader's RGCA example config says
            image_height 2048, image_width 1334; either works here.
        release_downsample: 2.0; the released images are the sensor halved, K mapping as
            f' = f/2, c' = (c + 0.5)/2 − 0.5 (loader). K is scaled to the size actually decoded
            (sx = width / sensor width, same for y), so this value is only checked, and a
            capture at another size is noted, not refused.
        size_tolerance_px: 1.0; the decoded image may differ from sensor × scale by this much
            on its short side (rounding of odd sizes).
        pixel_centre: 0.5; pixel edges, not centres, scale (c' = (c + 0.5)·s − 0.5).
        image_folder, image_zip: `image/cam{camera}.zip`; usable cameras are those in the
            calibration that have one (loader). image_suffixes: `.avif` entries
            `cam{camera}/{frame:06d}.avif` (loader); PNG/JPEG entries are read the same way.
        segmentation_folder, segmentation_zip: `segmentation_parts/cam{camera}.zip` with
            `cam{camera}/{frame:06d}.png` part labels; mask_suffixes: `.png`.
            background_label: 0; foreground is label ≠ 0 (loader). Label maps at another size
            than the image (the loader upsamples 1024-high maps 2×) are resized to it.
        head_pose_zip: `head_pose/head_pose.zip` with `{frame:06d}.txt`: 3 lines × 4 floats,
            head→world `[R|t]` (loader).
        light_pattern_per_frame: `lights/light_pattern_per_frame.json`, a list of
            `[frame, pattern_index]` (loader). light_pattern_metadata:
            `lights/light_pattern_metadata.json` with `light_positions` (N×3, world frame) and
            `light_patterns[i].light_index_durations` = `[[light, duration], …]` (loader).
        full_on_pattern: 0; the pattern with all lights on (GOLIATH.md).
        duration_unit: 5555.0; a light's intensity is duration / 5555, one grey value
            (loader: `light_intensity = duration / 5555.0`).
        frame_splits: `frame_splits_list.csv`, columns `frame`, `split` (loader); optional.
        frame_number_pattern: the frame number is the last run of digits in an entry's stem.
        code_max: 255.0; 8-bit code values (16-bit decodes are brought to this range).
        black_level: (2, 1, 2) RGB code values subtracted first (loader, "black level
            subtraction").
        white_balance: (1.4, 1.1, 1.6) RGB gains applied after it (loader, "white balance").
        linear_range: (0.0, 1.0); after `/ code_max` the values are clamped to this range and
            treated as scene linear (loader clamps the same way; GOLIATH.md: "treated as
            linear").
        length_scale: 0.001; translations, light positions and head-pose translations look
            like millimetres (GOLIATH.md: units are not stated) and are multiplied by this to
            give metres.
        subject_distance_m: (0.3, 5.0); after conversion the cameras are expected this far (median,
            metres) from the point their optical axes meet (:func:`subject_distance`); outside
            it a note says the unit guess looks wrong.
        exposure: 1.0; the released images carry no exposure value; images are written as the
            loader normalises them (capture.json `exposure`).
    """

    calibration: str = "camera_calibration.json"
    krt_key: str = "KRT"
    camera_key: str = "cameraId"
    k_key: str = "K"
    t_key: str = "T"
    transposed: bool = True
    sensor_size: tuple[int, int] = (4096, 2668)
    release_downsample: float = 2.0
    size_tolerance_px: float = 1.0
    pixel_centre: float = 0.5
    image_folder: str = "image"
    image_zip: str = "cam{camera}.zip"
    image_suffixes: tuple[str, ...] = (".avif", ".png", ".jpg", ".jpeg")
    segmentation_folder: str = "segmentation_parts"
    segmentation_zip: str = "cam{camera}.zip"
    mask_suffixes: tuple[str, ...] = (".png",)
    background_label: int = 0
    head_pose_zip: str = "head_pose/head_pose.zip"
    light_pattern_per_frame: str = "lights/light_pattern_per_frame.json"
    light_pattern_metadata: str = "lights/light_pattern_metadata.json"
    full_on_pattern: int = 0
    duration_unit: float = 5555.0
    frame_splits: str = "frame_splits_list.csv"
    frame_number_pattern: str = r"(\d+)(?!.*\d)"
    code_max: float = 255.0
    black_level: tuple[float, float, float] = (2.0, 1.0, 2.0)
    white_balance: tuple[float, float, float] = (1.4, 1.1, 1.6)
    linear_range: tuple[float, float] = (0.0, 1.0)
    length_scale: float = 0.001
    subject_distance_m: tuple[float, float] = (0.3, 5.0)
    exposure: float = 1.0


GOLIATH_STUDIO = GoliathStudioAssumptions()


@dataclass(frozen=True)
class StudioImportSettings:
    """Tunables of the import (not properties of the data).

    Fields:
        cameras: None (all usable cameras) or how many to keep, spread evenly over the rig
            (:func:`spread_cameras`); a full capture has ~172.
        frames: None (all usable frames) or how many to keep, spread evenly over the usable
            frames in frame order.
        max_size: None or the longest image side in pixels; larger images are downscaled
            (area filter), K scaled with them.
        splits: None (all frames) or the `frame_splits_list.csv` splits to keep, e.g.
            ("train",); frames the file does not list are then dropped.
        min_views: 2; a frame is kept only with an image and a mask in at least this many
            cameras (one view gives no multi-view constraint).
        mask_max_frame_gap: 2; a view whose own mask is missing borrows the same camera's
            mask of the nearest frame at most this many frame ids away (the head barely moves
            in 2/30 s; Goliath's partially lit frames sit between fully lit ones), flagged in
            views.npz; 0 disables borrowing. Views with no mask in reach are skipped.
        landmarks: the landmark stage's settings (MediaPipe detection, point confidence,
            validity); reused as is so studio and phone landmarks agree.
        detect_percentile, detect_white, detect_max_gain: 99.0, 0.9, 64.0; before detection
            a view is brightened so its 99th-percentile value maps to 0.9 (gain ≥ 1, at most
            64): partially lit frames (5 lights) are too dark for the detector otherwise. The
            written images are not changed.
        sheet_frames, sheet_views: 2, 4; the contact sheet shows this many views (spread over
            the cameras) of the first frames.
    """

    cameras: int | None = None
    frames: int | None = None
    max_size: int | None = None
    splits: tuple[str, ...] | None = None
    min_views: int = 2
    mask_max_frame_gap: int = 2
    landmarks: lm.LandmarkSettings = field(default_factory=lm.LandmarkSettings)
    detect_percentile: float = 99.0
    detect_white: float = 0.9
    detect_max_gain: float = 64.0
    sheet_frames: int = 2
    sheet_views: int = 4


# ----------------------------------------------------------------------------- records
@dataclass
class _Camera:
    """One usable camera: Goliath id, native K, world→camera R and t (Goliath units), its
    zips; once opened, their archives and frame → entry tables; once its first image is
    decoded, that size (height, width), the sensor → release scale and our camera."""

    id: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_zip: Path
    mask_zip: Path
    image_archive: zipfile.ZipFile | None = None
    mask_archive: zipfile.ZipFile | None = None
    images: dict[int, str] = field(default_factory=dict)
    masks: dict[int, str] = field(default_factory=dict)
    decoded_size: tuple[int, int] | None = None
    release_scale: float | None = None
    out: PinholeCamera | None = None


@dataclass
class _View:
    """A camera of a kept frame: zip entry names, and the frame id a borrowed mask is from."""

    camera: int
    image: str
    mask: str
    mask_from: int


@dataclass
class _FramePlan:
    frame: int
    pattern: int
    split: str
    views: list[_View]


@dataclass
class _Lights:
    positions: np.ndarray  # [N, 3] metres
    patterns: list[list[tuple[int, float]]]  # per pattern: (light, intensity)
    per_frame: dict[int, int]  # goliath frame → pattern index


def _note(notes: list[str], counter: Counter, kind: str, text: str) -> None:
    """Append a per-item note, keeping at most MAX_NOTES of each kind (the rest are counted)."""
    counter[kind] += 1
    if counter[kind] <= MAX_NOTES:
        notes.append(text)


# ----------------------------------------------------------------------------- pure math
def parse_krt(
    entry: dict, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One KRT entry → (K [3, 3], R [3, 3], t [3]) float64, world→camera, Goliath units.

    K and T are stored transposed (`T.T[:3, :4]` = `[R|t]`). Raises ValueError when the
    shapes are wrong or R is not a rotation."""
    K = np.asarray(entry[assumptions.k_key], dtype=np.float64)
    T = np.asarray(entry[assumptions.t_key], dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K has shape {K.shape} and T {T.shape}; expected 3x3 and 4x4")
    if assumptions.transposed:
        K, T = K.T, T.T
    Rt = T[:3, :4]
    R, t = Rt[:, :3], Rt[:, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise ValueError("T's rotation part is not a rotation (orthonormal, det +1)")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"K {K.tolist()} is not a pinhole intrinsic matrix")
    return K, R, t


def scale_intrinsics(
    K: np.ndarray, sx: float, sy: float, pixel_centre: float = GOLIATH_STUDIO.pixel_centre
) -> np.ndarray:
    """K [3, 3] for an image resized by (sx, sy): f' = f·s, c' = (c + 0.5)·s − 0.5 (pixel
    edges scale, centres at integers; the rule the goliath loader applies with s = 1/2)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + pixel_centre) * sx - pixel_centre
    out[1, 2] = (K[1, 2] + pixel_centre) * sy - pixel_centre
    return out


def sensor_scale(
    width: int, height: int, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO
) -> tuple[float, float] | None:
    """(sx, sy) from the sensor K is given for to a decoded `width`×`height` image, with the
    sensor's orientation matched to the image's; None when the aspect ratios disagree by more
    than `size_tolerance_px`."""
    long_side, short_side = max(assumptions.sensor_size), min(assumptions.sensor_size)
    sensor_w, sensor_h = (long_side, short_side) if width >= height else (short_side, long_side)
    sx, sy = width / sensor_w, height / sensor_h
    if (
        abs(height - sensor_h * sx) > assumptions.size_tolerance_px
        or abs(width - sensor_w * sy) > assumptions.size_tolerance_px
    ):
        return None
    return sx, sy


def to_linear(raw: np.ndarray, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO) -> np.ndarray:
    """Decoded RGB code values [H, W, 3] (uint8, or uint16 brought to 0..255) → scene linear
    float32: (raw − black level) · white balance / code_max, clamped (goliath loader)."""
    scale = assumptions.code_max / 65535.0 if raw.dtype == np.uint16 else 1.0
    values = raw.astype(np.float32) * np.float32(scale)
    values = (values - np.asarray(assumptions.black_level, np.float32)) * np.asarray(
        assumptions.white_balance, np.float32
    )
    low, high = assumptions.linear_range
    return np.clip(values / np.float32(assumptions.code_max), low, high).astype(np.float32)


def rig_focus(centres: np.ndarray, axes: np.ndarray) -> np.ndarray | None:
    """The point [3] nearest all cameras' optical axes (least squares; centres [N, 3], unit
    axes [N, 3]), i.e. where the rig looks: the subject. None when the axes are (nearly)
    parallel or fewer than two."""
    projectors = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    A, b = projectors.sum(axis=0), (projectors @ centres[:, :, None]).sum(axis=0)[:, 0]
    if len(centres) < 2 or np.linalg.cond(A) > _MAX_CONDITION:
        return None
    return np.linalg.solve(A, b)


def subject_distance(centres: np.ndarray, axes: np.ndarray) -> float | None:
    """Median distance (unit of `centres`) from the cameras to :func:`rig_focus`, or None."""
    focus = rig_focus(centres, axes)
    return None if focus is None else float(np.median(np.linalg.norm(centres - focus, axis=1)))


def spread_cameras(centres: np.ndarray, count: int, focus: np.ndarray | None = None) -> list[int]:
    """Indices of `count` cameras spread evenly over the rig: farthest-point sampling of the
    unit directions from `focus` (default: the centres' centroid) to the cameras, starting at
    the camera nearest the mean direction (the middle of a rig that covers the front).
    Returned sorted."""
    n = len(centres)
    if count >= n:
        return list(range(n))
    directions = centres - (centres.mean(axis=0) if focus is None else focus)
    directions = directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), _TINY)
    chosen = [int(np.argmax(directions @ directions.mean(axis=0)))]
    distance = np.linalg.norm(directions - directions[chosen[0]], axis=1)
    while len(chosen) < count:
        pick = int(np.argmax(distance))
        chosen.append(pick)
        distance = np.minimum(distance, np.linalg.norm(directions - directions[pick], axis=1))
    return sorted(chosen)


def spread_indices(total: int, count: int | None) -> list[int]:
    """`count` indices of 0..total−1 spread evenly (all when count is None or ≥ total)."""
    if count is None or count >= total:
        return list(range(total))
    return sorted(set(np.linspace(0, total - 1, max(count, 1)).round().astype(int).tolist()))


def foreground_mask(
    labels: np.ndarray, width: int, height: int, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO
) -> np.ndarray:
    """Part labels [H', W'] or [H', W', C] → uint8 0/255 [height, width], foreground where a
    label ≠ background_label; resized (area or linear filter, then > 0.5) when sizes differ."""
    labels = np.asarray(labels)
    fg = labels != assumptions.background_label
    if fg.ndim == 3:
        fg = fg.any(axis=2)
    if fg.shape != (height, width):
        shrink = width < fg.shape[1]
        resized = cv2.resize(
            fg.astype(np.float32),
            (width, height),
            interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR,
        )
        fg = resized > 0.5
    return np.where(fg, MASK_FOREGROUND, 0).astype(np.uint8)


def detection_image(linear: np.ndarray, settings: StudioImportSettings) -> np.ndarray:
    """sRGB uint8 [H, W, 3] for the face detector: the view brightened so its
    `detect_percentile` value maps to `detect_white` (gain in [1, detect_max_gain])."""
    level = float(np.percentile(linear, settings.detect_percentile))
    gain = (
        settings.detect_max_gain
        if level <= 0
        else float(np.clip(settings.detect_white / level, 1.0, settings.detect_max_gain))
    )
    return linear_to_srgb_uint8(linear * gain)


# ----------------------------------------------------------------------------- reading
def frame_number(name: str, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO) -> int | None:
    """The frame number of a zip entry name (last run of digits in its stem), or None."""
    match = re.search(assumptions.frame_number_pattern, Path(name).stem)
    return int(match.group(1)) if match else None


def _frame_entries(
    archive: zipfile.ZipFile, suffixes: tuple[str, ...], assumptions: GoliathStudioAssumptions
) -> dict[int, str]:
    """frame id → entry name of the files with one of `suffixes` (no folders, hidden files)."""
    entries: dict[int, str] = {}
    for info in archive.infolist():
        path = Path(info.filename)
        if (
            info.is_dir()
            or any(part.startswith((".", "__MACOSX")) for part in path.parts)
            or path.suffix.lower() not in suffixes
        ):
            continue
        number = frame_number(info.filename, assumptions)
        if number is not None:
            entries.setdefault(number, info.filename)
    return entries


def _read_json(path: Path, subject: str, what: str):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StageInputError(
            STAGE,
            subject,
            f"cannot read {what} {path} ({exc})",
            "re-download or re-extract the Goliath capture; the file must be valid JSON",
        ) from exc


def read_calibration(
    capture_dir: Path, subject: str, assumptions: GoliathStudioAssumptions, notes: list[str]
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """camera id → (K, R, t) of every well-formed KRT entry (malformed ones are noted).
    Raises StageInputError when the file is missing, unreadable or has no entry."""
    path = capture_dir / assumptions.calibration
    if not path.is_file():
        raise StageInputError(
            STAGE,
            subject,
            f"{path} does not exist",
            f"point --capture at a Goliath …--Head folder holding {assumptions.calibration}",
        )
    content = _read_json(path, subject, "the camera calibration")
    entries = content.get(assumptions.krt_key) if isinstance(content, dict) else None
    if not isinstance(entries, list) or not entries:
        raise StageInputError(
            STAGE,
            subject,
            f"{path} has no {assumptions.krt_key!r} list of cameras",
            f'expected {{"{assumptions.krt_key}": [{{"{assumptions.camera_key}", "K", "T"}}, …]}}',
        )
    cameras = {}
    for entry in entries:
        try:
            cid = str(entry[assumptions.camera_key])
            cameras[cid] = parse_krt(entry, assumptions)
        except (KeyError, TypeError, ValueError) as exc:
            notes.append(
                f"calibration entry {entry.get(assumptions.camera_key, '?') if isinstance(entry, dict) else '?'} skipped ({exc})"
            )
    if not cameras:
        raise StageInputError(
            STAGE,
            subject,
            f"no camera in {path} has a usable K and T",
            "re-download the capture's camera_calibration.json",
        )
    return cameras


def read_lights(capture_dir: Path, subject: str, assumptions: GoliathStudioAssumptions) -> _Lights:
    """Light positions (metres), patterns (light, duration / duration_unit) and the
    frame → pattern table. Raises StageInputError when the files are missing or malformed."""
    per_frame_path = capture_dir / assumptions.light_pattern_per_frame
    meta_path = capture_dir / assumptions.light_pattern_metadata
    for path in (per_frame_path, meta_path):
        if not path.is_file():
            raise StageInputError(
                STAGE,
                subject,
                f"{path} does not exist; without light patterns no frame can be relit",
                "re-extract the capture's lights/ folder",
            )
    per_frame = _read_json(per_frame_path, subject, "the per-frame light patterns")
    meta = _read_json(meta_path, subject, "the light pattern metadata")
    fix = f"{assumptions.light_pattern_metadata} needs light_positions (N×3) and light_patterns[i].light_index_durations; {assumptions.light_pattern_per_frame} a list of [frame, pattern]"
    try:
        positions = (
            np.asarray(meta["light_positions"], dtype=np.float64).reshape(-1, 3) * assumptions.length_scale
        )
        patterns = [
            [
                (int(light), float(duration) / assumptions.duration_unit)
                for light, duration in p["light_index_durations"]
            ]
            for p in meta["light_patterns"]
        ]
        table = {int(frame): int(pattern) for frame, pattern in per_frame}
    except (KeyError, TypeError, ValueError) as exc:
        raise StageInputError(
            STAGE, subject, f"the light files in {meta_path.parent} are malformed ({exc!r})", fix
        ) from exc
    bad = [i for i, p in enumerate(patterns) if any(not 0 <= light < len(positions) for light, _ in p)]
    if bad or not patterns:
        raise StageInputError(
            STAGE,
            subject,
            f"light patterns {bad[:5]} name lights outside the {len(positions)} light positions"
            if bad
            else "no light pattern is listed",
            fix,
        )
    return _Lights(positions=positions, patterns=patterns, per_frame=table)


def read_splits(
    capture_dir: Path, subject: str, assumptions: GoliathStudioAssumptions
) -> dict[int, str] | None:
    """frame id → split from frame_splits_list.csv, or None when the file is absent."""
    path = capture_dir / assumptions.frame_splits
    if not path.is_file():
        return None
    try:
        table = pd.read_csv(path, dtype={"split": str})
        return {int(f): str(s) for f, s in zip(table["frame"], table["split"])}
    except (OSError, KeyError, ValueError, pd.errors.ParserError) as exc:
        raise StageInputError(
            STAGE,
            subject,
            f"cannot read {path} ({exc!r})",
            "the file needs columns frame, split; delete it to import every frame",
        ) from exc


def read_head_poses(
    archive: zipfile.ZipFile | None, frames: list[int], assumptions: GoliathStudioAssumptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R [F, 3, 3], t [F, 3] metres, valid [F]) head→world per frame id; missing or
    unreadable entries are invalid (R = I, t = 0)."""
    R = np.tile(np.eye(3, dtype=np.float32), (len(frames), 1, 1))
    t = np.zeros((len(frames), 3), np.float32)
    valid = np.zeros(len(frames), bool)
    if archive is None:
        return R, t, valid
    entries = _frame_entries(archive, (".txt",), assumptions)
    for i, frame in enumerate(frames):
        if frame not in entries:
            continue
        try:
            Rt = np.loadtxt(
                io.StringIO(archive.read(entries[frame]).decode("utf-8")), dtype=np.float64, ndmin=2
            )
        except (ValueError, UnicodeDecodeError):
            continue
        if Rt.shape != (3, 4) or not np.isfinite(Rt).all():
            continue
        R[i], t[i], valid[i] = Rt[:, :3], Rt[:, 3] * assumptions.length_scale, True
    return R, t, valid


def _decode_rgb(data: bytes) -> np.ndarray:
    """An image entry → RGB [H, W, 3] uint8/uint16, with Pillow (built-in AVIF since 11.3,
    the decoder the goliath loader uses), OpenCV as a fallback."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            if image.mode not in ("RGB", "I;16"):
                image = image.convert("RGB")
            array = np.asarray(image)
    except (UnidentifiedImageError, OSError, ValueError):
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if bgr is None:
            raise ValueError("neither Pillow nor OpenCV can decode it") from None
        array = cv2.cvtColor(
            bgr,
            cv2.COLOR_GRAY2RGB
            if bgr.ndim == 2
            else cv2.COLOR_BGRA2RGB
            if bgr.shape[2] == 4
            else cv2.COLOR_BGR2RGB,
        )
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    return np.ascontiguousarray(array[:, :, :3])


def _decode_labels(data: bytes) -> np.ndarray:
    """A segmentation entry → its label array (palette PNGs keep their indices, as Pillow
    reads them in the goliath loader)."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            return np.asarray(image)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ValueError(f"cannot decode the label map ({exc})") from None


# ----------------------------------------------------------------------------- planning
def _usable_cameras(
    capture_dir: Path,
    calibration: dict,
    subject: str,
    assumptions: GoliathStudioAssumptions,
    notes: list[str],
    figures: dict,
) -> list[_Camera]:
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
        usable.append(_Camera(cid, K, R, t, image_dir / assumptions.image_zip.format(camera=cid), mask_zip))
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


def _nearest_mask(frame: int, mask_frames: list[int], max_gap: int) -> int | None:
    """The frame id nearest `frame` among sorted `mask_frames` within `max_gap` (earlier wins
    ties), or None."""
    at = bisect.bisect_left(mask_frames, frame)
    candidates = [mask_frames[i] for i in (at - 1, at) if 0 <= i < len(mask_frames)]
    candidates = [c for c in candidates if abs(c - frame) <= max_gap]
    return min(candidates, key=lambda c: (abs(c - frame), c)) if candidates else None


def _plan_frames(
    cameras: list[_Camera],
    lights: _Lights,
    splits: dict[int, str] | None,
    settings: StudioImportSettings,
    counts: Counter,
) -> list[_FramePlan]:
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
                else _nearest_mask(frame, mask_frames[v], settings.mask_max_frame_gap)
            )
            if mask_from is None:
                counts["skipped_missing_mask"] += 1
                continue
            views.append(_View(v, cam.images[frame], cam.masks[mask_from], mask_from))
        if len(views) < settings.min_views:
            counts["skipped_few_views"] += 1
            continue
        plans.append(_FramePlan(frame, pattern, split, views))
    return plans


def _fit_camera(
    cam: _Camera, settings: StudioImportSettings, assumptions: GoliathStudioAssumptions, notes: list[str]
) -> bool:
    """Fill in `cam.decoded_size`, `release_scale` and `out` (our camera: metres, K for the
    written size) from its first decodable image (of the first FIT_ATTEMPTS); False (with a
    note) when none decodes or the size or K do not fit the image."""
    for frame in sorted(cam.images)[:FIT_ATTEMPTS]:
        try:
            height, width = _decode_rgb(cam.image_archive.read(cam.images[frame])).shape[:2]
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


def _lights_json(lights: _Lights, frame_patterns: list[int], assumptions: GoliathStudioAssumptions) -> dict:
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


def _rig_note(cameras: list[_Camera], assumptions: GoliathStudioAssumptions) -> str | None:
    """A note when the converted cameras do not stand a head rig's distance from the subject."""
    centres = np.stack([cam.out.center.numpy() for cam in cameras])
    axes = np.stack([cam.out.R.numpy()[2] for cam in cameras])
    distance = subject_distance(centres, axes)
    low, high = assumptions.subject_distance_m
    if distance is not None and not low <= distance <= high:
        return f"cameras stand {distance:.3g} m from the point they look at after scaling by {assumptions.length_scale:g}; expected {low}-{high} m: the millimetre guess (length_scale) may be wrong"
    return None


# ----------------------------------------------------------------------------- writing
@dataclass
class _Written:
    """What the frame loop wrote: the kept frames and, per kept frame, [V, …] arrays."""

    kept: list[_FramePlan] = field(default_factory=list)
    points: list[np.ndarray] = field(default_factory=list)
    confidence: list[np.ndarray] = field(default_factory=list)
    valid: list[np.ndarray] = field(default_factory=list)
    present: list[np.ndarray] = field(default_factory=list)
    borrowed_from: list[np.ndarray] = field(default_factory=list)
    reasons: Counter = field(default_factory=Counter)
    tiles: list[np.ndarray] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)


def _read_view(
    cam: _Camera, view: _View, assumptions: GoliathStudioAssumptions
) -> tuple[np.ndarray, np.ndarray]:
    """(linear [h, w, 3] at the written size, mask uint8 0/255 [h, w]) of one view; ValueError
    when an entry does not decode or the image is not the camera's size."""
    try:
        raw = _decode_rgb(cam.image_archive.read(view.image))
        labels = _decode_labels(cam.mask_archive.read(view.mask))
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


def _write_frames(
    bundle: Path,
    cameras: list[_Camera],
    plans: list[_FramePlan],
    settings: StudioImportSettings,
    assumptions: GoliathStudioAssumptions,
    notes: list[str],
    note_counts: Counter,
    counts: Counter,
) -> _Written:
    """Stream the planned frames' views into `bundle` as EXR + mask PNG, numbering kept
    frames 0..F-1, and detect landmarks on each view (MediaPipe Face Mesh → uravatar-70,
    the landmarks stage's functions). A frame left with fewer than `min_views` readable
    views is removed again."""
    n_views = len(cameras)
    sheet_views = set(spread_indices(n_views, settings.sheet_views))
    detector = face_mesh_detector(settings.landmarks.detection)
    out = _Written()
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
                linear, mask = _read_view(cam, view, assumptions)
            except ValueError as exc:
                counts["skipped_unreadable"] += 1
                _note(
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


def _write_metadata(
    bundle: Path,
    subject: str,
    capture_dir: Path,
    cameras: list[_Camera],
    written: _Written,
    lights: _Lights,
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
    atomic_write_json(bundle / "lights.json", _lights_json(lights, [p.pattern for p in kept], assumptions))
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


# ----------------------------------------------------------------------------- entry point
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
    note_counts: Counter = Counter()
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
    cameras = _usable_cameras(capture_dir, calibration, subject, assumptions, notes, figures)
    if settings.cameras is not None:
        centres = np.stack([-cam.R.T @ cam.t for cam in cameras])
        axes = np.stack([cam.R[2] for cam in cameras])
        cameras = [cameras[i] for i in spread_cameras(centres, settings.cameras, rig_focus(centres, axes))]
    pose_path = capture_dir / assumptions.head_pose_zip
    if not pose_path.is_file():
        notes.append(f"no {assumptions.head_pose_zip}: every head pose is invalid")

    with ExitStack() as stack:
        try:
            for cam in cameras:
                cam.image_archive = stack.enter_context(zipfile.ZipFile(cam.image_zip))
                cam.mask_archive = stack.enter_context(zipfile.ZipFile(cam.mask_zip))
                cam.images = _frame_entries(cam.image_archive, assumptions.image_suffixes, assumptions)
                cam.masks = _frame_entries(cam.mask_archive, assumptions.mask_suffixes, assumptions)
            pose_zip = stack.enter_context(zipfile.ZipFile(pose_path)) if pose_path.is_file() else None
        except (zipfile.BadZipFile, OSError) as exc:
            raise StageInputError(
                STAGE,
                subject,
                f"a zip of {capture_dir} cannot be opened ({exc})",
                "re-download the capture; the zip is truncated or corrupt",
            ) from exc

        cameras = [cam for cam in cameras if _fit_camera(cam, settings, assumptions, notes)]
        if not cameras:
            raise StageInputError(
                STAGE,
                subject,
                f"no camera of {capture_dir} has images that fit its calibration ({'; '.join(notes[-3:])})",
                f"check {assumptions.image_folder}/ and {assumptions.calibration} (sensor assumed {assumptions.sensor_size[0]}x{assumptions.sensor_size[1]}, see --sensor-size)",
            )
        odd = [
            cam.id for cam in cameras if abs(cam.release_scale - 1.0 / assumptions.release_downsample) > 1e-6
        ]
        if odd:
            notes.append(
                f"cameras {', '.join(odd[:MAX_NOTES])}: images are {cameras[0].release_scale:g} of the sensor size, not 1/{assumptions.release_downsample:g} as released; K scaled to the decoded size"
            )
        rig_note = _rig_note(cameras, assumptions)
        if rig_note:
            notes.append(rig_note)

        plans = _plan_frames(cameras, lights, splits, settings, counts)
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

        with atomic_directory(out_dir) as tmp:
            written = _write_frames(
                tmp / "capture", cameras, plans, settings, assumptions, notes, note_counts, counts
            )
            if not written.kept:
                raise StageInputError(
                    STAGE,
                    subject,
                    f"no frame of {capture_dir} has {settings.min_views} readable views ({dict(counts)})",
                    "re-download the capture's image/ and segmentation_parts/ zips",
                )
            if note_counts["unreadable"] > MAX_NOTES:
                notes.append(f"… and {note_counts['unreadable'] - MAX_NOTES} more unreadable views")
            capture = _write_metadata(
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
                    contact_sheet(
                        written.tiles, min(len(written.tiles), settings.sheet_views), written.labels
                    ),
                )
            if run is not None:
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
    return capture

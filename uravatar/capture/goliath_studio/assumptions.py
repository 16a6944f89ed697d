"""Every undocumented detail of Goliath's studio captures the importer relies on (GoliathStudioAssumptions), the import's settings, and the bundle's names."""

from __future__ import annotations

from dataclasses import dataclass, field

from uravatar.capture import landmarks as lm

STAGE = "import_goliath_studio"


SOURCE = "goliath_studio"


CONVENTION = "opencv world->camera, x_cam = R x + t"


HEAD_POSE_CONVENTION = "head->world, x_world = R x_head + t (Goliath head_pose), metres"


IMAGE_NAME = "images/cam{camera}/{frame:06d}.exr"


MASK_NAME = "masks/cam{camera}/{frame:06d}.png"


MASK_FOREGROUND = 255


MAX_NOTES = 20  # per-item notes kept in capture.json; the rest are counted


FIT_ATTEMPTS = 5  # images tried per camera to learn its size before giving the camera up


MAX_CONDITION = 1e6  # optical axes this close to parallel do not locate the subject


TINY = 1e-12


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

"""Every undocumented detail of Goliath's phone head captures the reader relies on (GoliathPhoneAssumptions), and the stage's names."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from uravatar.capture import landmark_layouts as layouts

STAGE = "import_goliath_phone"


SOURCE = "goliath_phone"


FRAME_NAME = "{i:06d}.png"


DEFAULT_SEGMENTS = ("NeutralScan", "Expression")


LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class GoliathPhoneAssumptions:
    """Everything about the Goliath phone head layout that nothing public documents.

    Sources: ../shared/GOLIATH.md, "Phone head capture" (read from the datasheet and the
    release's file list; no public loader exists). "hand loader" below means Meta's public
    loader of the same dataset's phone *hand* captures, which GOLIATH.md says the head
    captures likely follow.

    Fields:
        heads_folder: "Heads"; a path to the `…--iPhone/` folder is accepted too (documented
            name).
        known_segments: the segment folders GOLIATH.md lists (documented names).
        rgb_zip, rgb_video, keypoints_zip, masks_zip, calib: per-segment file names
            (documented names).
        image_suffixes: frame files inside rgb.zip. UNDOCUMENTED: the studio images are AVIF,
            so AVIF is accepted next to PNG/JPEG.
        frame_number_pattern: the frame number is the last run of digits in an entry's stem
            ("000123.png", "rgb/frame_123.jpg"). UNDOCUMENTED; the studio captures name frames
            `{frame:06d}`. Entries sort by that number. Keypoints are matched to frames by it,
            and by order when the numbers do not match but the counts do; masks only by it
            (frames read from rgb.mov are numbered 0, 1, … in video order).
        keypoint_dtype, keypoint_stride, keypoint_raw_suffixes: `keypoints_2d/{frame:06d}.bin`
            entries are float32 (x, y, confidence) triples, one entry per frame (hand loader).
            `.npy`, `.txt`/`.csv` and `.json` entries are read as arrays of rows
            (x, y[, confidence]); an entry with any other suffix is refused (or skipped with a
            warning when the readable entries cover every frame), never read as raw floats.
            One single entry holding every frame is split evenly.
        keypoint_min_confidence: 0.1; a keypoint is valid above it (hand loader). Invalid
            keypoints are stored with confidence 0.
        keypoints_normalised_max: 1.5; when every valid coordinate is at most this, keypoints
            are taken as normalised to [0, 1] and scaled by the frame size. UNDOCUMENTED
            (pixels are assumed otherwise).
        keypoint_layouts: the point count → layout guess: 478 MediaPipe, 68 iBUG, 70 ours.
            UNDOCUMENTED; any other count is kept raw as layout `goliath-unknown`. A 70-point
            file is taken as iBUG-68 + irises only when it looks so (check_ibug70_layout) on
            at least `keypoint_layout_min_pass` of the frames where all its points are valid,
            the irises within `keypoint_eye_box_margin` eye widths of their eye's corner box;
            else it is kept raw as `goliath-unknown`, with a warning.
        mask_suffixes, mask_foreground: segmentation entries are PNGs, foreground where
            value / max > 0.5 (hand loader: "/255"; 16-bit PNGs are divided by 65535).
            Multi-channel masks use their first channel. UNDOCUMENTED: masks at another size
            than the frames are resized to them (same field of view assumed).
        mask_visualization_words, mask_channel_tolerance, mask_colour_share, mask_max_levels,
            mask_binary_share: the datasheet says segmentations_fgbg.zip holds segmentations
            *and visualizations*, without naming either. A PNG whose path has one of the words
            is a visualization; else by content (classify_segmentation): colour (more than
            `mask_colour_share` of the pixels with channels more than `mask_channel_tolerance`
            apart) with more than `mask_max_levels` colours is a visualization; grey with at
            most `mask_max_levels` levels, or whose two commonest values cover
            `mask_binary_share` of it, is a mask; anything else is unclear and not used.
        calib_formats: calib.txt line layout is UNDOCUMENTED. Accepted, in this order:
            `key: value` / `key = value` pairs (fx, fy, cx, cy, width, height); a 3×3 K
            matrix anywhere among the numbers (9 numbers with last row 0 0 1), the file's two
            remaining integers read as width height; a COLMAP camera line
            (`id MODEL width height fx [fy] cx cy …`); a line of exactly four numbers
            fx fy cx cy (with a line of two integers width height, if any).
        calib_centre_tolerance: when calib.txt lists several image sizes (RGB and depth), the
            intrinsics are for the one whose centre the principal point is within this
            fraction of the size from (and the only one); none or several is a warning and
            the intrinsics are marked implausible.
        calib_pixel_centre: intrinsics given for another image size are rescaled as the
            studio ones are (c' = (c + 0.5)·s − 0.5, GOLIATH.md).
        timestamp_word, timestamp_suffixes, fps_range: frame times that belong to rgb.zip's
            frames (UNDOCUMENTED; none is known to ship): an rgb.zip entry or segment file
            whose name has "timestamp" and one of the suffixes, one time per frame (the last
            number of each line); seconds, ms, µs or ns, whichever puts the rate in fps_range.
        default_fps: 30.0; used when neither timestamps nor rgb.mov tell (Goliath's studio
            rate; phone rate UNDOCUMENTED). rgb.mov's rate is used for rgb.zip's frames with a
            warning when the two frame counts differ; capture.json `goliath.fps` says where
            the rate came from.
    """

    heads_folder: str = "Heads"
    known_segments: tuple[str, ...] = ("Expression", "NeutralScan", "NeutralScanGaze", "Speech")
    rgb_zip: str = "rgb.zip"
    rgb_video: str = "rgb.mov"
    keypoints_zip: str = "keypoints_2d.zip"
    masks_zip: str = "segmentations_fgbg.zip"
    calib: str = "calib.txt"
    image_suffixes: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".avif", ".webp", ".bmp", ".tif", ".tiff")
    frame_number_pattern: str = r"(\d+)(?!.*\d)"
    keypoint_dtype: str = "float32"
    keypoint_stride: int = 3
    keypoint_raw_suffixes: tuple[str, ...] = (".bin",)
    keypoint_min_confidence: float = 0.1
    keypoints_normalised_max: float = 1.5
    keypoint_layouts: tuple[tuple[int, str], ...] = (
        (layouts.MEDIAPIPE_POINTS, layouts.MEDIAPIPE_478),
        (layouts.IBUG_POINTS, layouts.IBUG_68),
        (layouts.URAVATAR_POINTS, layouts.URAVATAR_70),
    )
    unknown_layout: str = layouts.UNKNOWN_LAYOUT_PREFIX
    keypoint_layout_min_pass: float = 0.9
    keypoint_eye_box_margin: float = 0.25
    mask_suffixes: tuple[str, ...] = (".png",)
    mask_foreground: float = 0.5
    mask_visualization_words: tuple[str, ...] = (
        "vis",
        "viz",
        "visual",
        "visuals",
        "visualization",
        "visualizations",
        "visualisation",
        "visualisations",
        "overlay",
        "overlays",
        "preview",
        "previews",
        "debug",
    )
    mask_channel_tolerance: int = 2
    mask_colour_share: float = 0.01
    mask_max_levels: int = 32
    mask_binary_share: float = 0.9
    calib_formats: tuple[str, ...] = ("key_value", "matrix", "colmap", "four_numbers")
    calib_centre_tolerance: float = 0.1
    calib_pixel_centre: float = 0.5
    timestamp_word: str = "timestamp"
    timestamp_suffixes: tuple[str, ...] = (".txt", ".csv", ".json")
    fps_range: tuple[float, float] = (1.0, 1000.0)
    default_fps: float = 30.0


GOLIATH_PHONE = GoliathPhoneAssumptions()

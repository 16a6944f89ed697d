"""Reader of Goliath phone head captures (`m--…--iPhone/Heads/`) → our capture bundle.

Goliath (Meta Codec Avatars, CC BY-NC 4.0) pairs relightable studio captures with phone scans
of the same people; its phone head captures have no public loader. ../shared/GOLIATH.md ("Phone
head capture") lists what is known: per segment (`NeutralScan`, `Expression`, …) the frames as
`rgb.zip` and `rgb.mov`, `keypoints_2d.zip`, `segmentations_fgbg.zip` and `calib.txt`. Every
detail that is *not* documented — file naming inside the zips, the keypoint encoding, the mask
encoding, the calib.txt layout, the frame rate — is an assumption collected in
:data:`GOLIATH_PHONE` below; nothing else in this module hard-codes one.

Output (docs/phone_stages.md, "Capture bundle"): `capture.json` (kind `phone_frames`),
`frames/{i:06d}.png` (sRGB, segments concatenated in the order asked for, `segments` giving each
one's inclusive index range), `landmarks.npz` / `masks.npz` when every frame has them,
`provided_intrinsics` in capture.json when a calib.txt parses, and `source_frames.csv`
(output index → segment, source entry). Frames stream to disk; masks are held in memory until written (N×H×W bytes).

Every guess is checked where the data allows it: segmentation PNGs are told apart from
visualizations by name and content and paired with frames by frame number; keypoint entries
must have a suffix we read; a 70-point file must look like iBUG-68 plus irises; calib.txt's
intrinsics are matched to one of the image sizes it lists; rgb.mov's frame rate is checked
against rgb.zip's frame count. A check that fails is a StageInputError, or a warning (logged,
and kept in capture.json `goliath.warnings`, in the StageInputError message format) where
the import can go on without the guessed part.
"""

from __future__ import annotations

import io
import json
import logging
import re
import zipfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from uravatar.capture import landmark_layouts as layouts
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_directory, atomic_write_json, atomic_write_text
from uravatar.io.capture_format import CAPTURE_FORMAT, CAPTURE_VERSION
from uravatar.io.errors import MESSAGE_FORMAT, StageInputError
from uravatar.io.images import write_png
from uravatar.io.manifest import StageRun

STAGE = "import_goliath_phone"
SOURCE = "goliath_phone"
FRAME_NAME = "{i:06d}.png"
DEFAULT_SEGMENTS = ("NeutralScan", "Expression")
LOG = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- assumptions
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


# ----------------------------------------------------------------------------- helpers
@dataclass
class _Segment:
    """A segment read so far: its folder, frame keys (zip entry names or video frame tags),
    their frame numbers (video frames: their index), where the frames came from, and the
    frame rate with where it came from (`fps` None: not known)."""

    name: str
    folder: Path
    frame_keys: list[str]
    frame_ids: list[int | None]
    frames_from: str
    fps: float | None
    fps_record: dict


def _warn(warnings: list[str], subject: str, problem: str, fix: str) -> None:
    """A checked guess that did not hold but need not stop the import: logged, and kept for
    capture.json in the StageInputError message format."""
    message = MESSAGE_FORMAT.format(stage=STAGE, subject=subject, problem=problem, fix=fix)
    LOG.warning("%s", message)
    warnings.append(message)


def _some(names: list[str], limit: int = 3) -> str:
    """A short list of names for a message: the first `limit`, then how many more."""
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _id_range(ids: list[int | None]) -> str:
    numbers = sorted(i for i in ids if i is not None)
    unnumbered = len(ids) - len(numbers)
    text = f"numbered {numbers[0]}..{numbers[-1]}" if numbers else "not numbered"
    return text + (f", {unnumbered} without a number" if numbers and unnumbered else "")


def frame_number(name: str, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> int | None:
    """The frame number of a zip entry name (last run of digits in its stem), or None."""
    match = re.search(assumptions.frame_number_pattern, Path(name).stem)
    return int(match.group(1)) if match else None


def _zip_entries(
    archive: zipfile.ZipFile, suffixes: tuple[str, ...] | None, assumptions: GoliathPhoneAssumptions
) -> list[str]:
    """File entries (no folders, no macOS/hidden files) with one of `suffixes` (None: any),
    sorted by frame number, then name."""
    names = []
    for info in archive.infolist():
        path = Path(info.filename)
        if info.is_dir() or any(part.startswith((".", "__MACOSX")) for part in path.parts):
            continue
        if suffixes is not None and path.suffix.lower() not in suffixes:
            continue
        names.append(info.filename)
    numbers = {n: frame_number(n, assumptions) for n in names}
    return sorted(names, key=lambda n: (numbers[n] is None, numbers[n] or 0, n))


def _decode_image(data: bytes, name: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"OpenCV cannot decode {name}")
    return image


def _to_rgb8(image: np.ndarray) -> np.ndarray:
    """Decoded BGR(A)/grey, 8 or 16 bit → RGB uint8 [H, W, 3]."""
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _iter_zip_frames(path: Path, assumptions: GoliathPhoneAssumptions) -> Iterator[tuple[str, np.ndarray]]:
    with zipfile.ZipFile(path) as archive:
        for name in _zip_entries(archive, assumptions.image_suffixes, assumptions):
            yield name, _to_rgb8(_decode_image(archive.read(name), f"{path}:{name}"))


def _iter_video_frames(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ValueError(f"OpenCV cannot open {path}")
    try:
        index = 0
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            yield f"{path.name}#{index:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()


def _video_info(path: Path) -> tuple[float | None, int | None]:
    """(frame rate, frame count) of a video as its container states them; None where not."""
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            return None, None
        fps = capture.get(cv2.CAP_PROP_FPS)
        count = capture.get(cv2.CAP_PROP_FRAME_COUNT)
        return (float(fps) if fps and fps > 0 else None), (int(round(count)) if count and count > 0 else None)
    finally:
        capture.release()


def _match(
    frame_keys: list[str], entry_names: list[str], assumptions: GoliathPhoneAssumptions
) -> list[str] | None:
    """For each frame, its keypoint entry: by frame number, else by order; None if neither fits."""
    frame_ids = [frame_number(k, assumptions) for k in frame_keys]
    by_id = {frame_number(n, assumptions): n for n in entry_names}
    if (
        None not in frame_ids
        and len(set(frame_ids)) == len(frame_ids)
        and None not in by_id
        and len(by_id) == len(entry_names)
    ):
        if all(i in by_id for i in frame_ids):
            return [by_id[i] for i in frame_ids]
    if len(entry_names) == len(frame_keys):
        return list(entry_names)
    return None


# ----------------------------------------------------------------------------- keypoints
_KEYPOINT_TEXT_SUFFIXES = (".npy", ".txt", ".csv", ".json")


def keypoint_suffixes(assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> tuple[str, ...]:
    """The keypoints_2d.zip entry suffixes parse_keypoints reads."""
    return tuple(assumptions.keypoint_raw_suffixes) + _KEYPOINT_TEXT_SUFFIXES


def parse_keypoints(
    data: bytes, name: str, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> np.ndarray:
    """One keypoints_2d.zip entry → float32 [L, 3] (x, y, confidence); rows of (x, y) get
    confidence 1. See GoliathPhoneAssumptions.keypoint_dtype for the formats; an entry with
    another suffix is a ValueError (it is never read as raw floats)."""
    suffix = Path(name).suffix.lower()
    if suffix == ".npy":
        array = np.load(io.BytesIO(data), allow_pickle=False)
    elif suffix in (".txt", ".csv"):
        text = data.decode("utf-8").replace(",", " ")
        array = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
    elif suffix == ".json":
        content = json.loads(data.decode("utf-8"))
        if isinstance(content, dict):
            content = next(
                (content[k] for k in ("keypoints", "points", "landmarks") if k in content), content
            )
        array = np.asarray(content, dtype=np.float64)
    elif suffix in assumptions.keypoint_raw_suffixes:
        raw = np.frombuffer(data, dtype=np.dtype(assumptions.keypoint_dtype))
        if raw.size % assumptions.keypoint_stride:
            raise ValueError(f"{name}: {raw.size} values are not (x, y, confidence) triples")
        array = raw.reshape(-1, assumptions.keypoint_stride)
    else:
        raise ValueError(
            f"{name}: suffix {suffix or '(none)'} is not a keypoint format we read ({', '.join(keypoint_suffixes(assumptions))})"
        )
    array = np.asarray(array, dtype=np.float64)
    if array.ndim == 1:
        array = array.reshape(-1, assumptions.keypoint_stride)
    array = array.reshape(-1, array.shape[-1])
    if array.shape[1] == 2:
        array = np.concatenate([array, np.ones((array.shape[0], 1))], axis=1)
    if array.shape[1] < 3:
        raise ValueError(f"{name}: keypoint rows have {array.shape[1]} values, expected (x, y, confidence)")
    return array[:, :3].astype(np.float32)


def check_ibug70_layout(
    points: np.ndarray, confidence: np.ndarray, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> dict:
    """Does a 70-point file look like iBUG-68 followed by the subject's left and right iris
    centres (uravatar-70)? Checked on the frames where all 70 points are valid (a face):

    - `eyes_above_mouth`: all eye points 36-47 lie above (towards the brows of) all mouth
      points 48-67, along the eyes-centre → mouth-centre axis, which points down the image;
    - `nose_below_eye_line`: the nose tip 30 lies between the eye line and the mouth centre;
    - `jaw_sides`: jaw ends 0 and 16 lie on opposite sides of the nose tip across the face,
      0 on the side of eye 36-41 and 16 on that of eye 42-47 (either way round: a mirrored
      frame keeps the layout);
    - `irises_in_eyes`: point 68 inside the corner box of eye 42-47 and 69 inside that of
      eye 36-41, each box widened by keypoint_eye_box_margin eye widths.

    Args: points [N, 70, 2] pixels, confidence [N, 70] (0 = not valid).
    Returns {passed, frames_checked, pass_rates {check: share of frames}, failed [checks],
    irises_swapped (68/69 each inside the other eye's box on most frames)}.
    """
    xy = np.asarray(points, np.float64)
    face = (np.asarray(confidence) > 0).all(axis=1) & np.isfinite(xy).all(axis=(1, 2))
    xy = xy[face]
    out = {
        "passed": False,
        "frames_checked": int(face.sum()),
        "pass_rates": {},
        "failed": [],
        "irises_swapped": False,
    }
    if not len(xy):
        out["failed"] = ["no frame has all 70 points valid"]
        return out
    right_eye, left_eye = xy[:, list(layouts.RIGHT_EYE)], xy[:, list(layouts.LEFT_EYE)]
    eyes = xy[:, list(layouts.RIGHT_EYE) + list(layouts.LEFT_EYE)]
    mouth = xy[:, list(layouts.MOUTH_OUTER) + list(layouts.MOUTH_INNER)]
    eye_r, eye_l = right_eye.mean(1), left_eye.mean(1)
    eye_c, mouth_c, nose = (eye_r + eye_l) / 2, mouth.mean(1), xy[:, layouts.NOSE_TIP]
    down = mouth_c - eye_c
    down_len = np.linalg.norm(down, axis=1)
    down = down / np.maximum(down_len, 1e-9)[:, None]
    across = np.stack([down[:, 1], -down[:, 0]], axis=1)

    def along(p: np.ndarray, axis: np.ndarray) -> np.ndarray:
        return ((p - eye_c[:, None]) * axis[:, None]).sum(-1) if p.ndim == 3 else ((p - eye_c) * axis).sum(-1)

    def side(p: np.ndarray) -> np.ndarray:
        return along(p, across) - along(nose, across)

    checks = {
        "eyes_above_mouth": (down_len > 0)
        & (down[:, 1] > 0)
        & (along(eyes, down).max(1) < along(mouth, down).min(1)),
        "nose_below_eye_line": (along(nose, down) > 0) & (along(nose, down) < along(mouth_c, down)),
        "jaw_sides": (side(xy[:, 0]) * side(xy[:, 16]) < 0)
        & (side(xy[:, 0]) * side(eye_r) > 0)
        & (side(xy[:, 16]) * side(eye_l) > 0),
    }

    def inside(point: np.ndarray, eye: np.ndarray) -> np.ndarray:
        low, high = eye.min(1), eye.max(1)
        margin = assumptions.keypoint_eye_box_margin * np.linalg.norm(eye[:, 3] - eye[:, 0], axis=1)[:, None]
        return ((point >= low - margin) & (point <= high + margin)).all(axis=1)

    left_iris, right_iris = xy[:, layouts.LEFT_IRIS], xy[:, layouts.RIGHT_IRIS]
    checks["irises_in_eyes"] = inside(left_iris, left_eye) & inside(right_iris, right_eye)
    swapped = inside(left_iris, right_eye) & inside(right_iris, left_eye)
    out["pass_rates"] = {name: float(ok.mean()) for name, ok in checks.items()}
    out["failed"] = [
        name for name, rate in out["pass_rates"].items() if rate < assumptions.keypoint_layout_min_pass
    ]
    out["irises_swapped"] = bool(swapped.mean() >= assumptions.keypoint_layout_min_pass)
    out["passed"] = not out["failed"]
    return out


def keypoints_to_bundle(
    keypoints: np.ndarray, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Keypoints [N, L, 3] → (points [N, L', 2] float32, confidence [N, L'] float32, capture.json
    `landmarks` entry). Known counts are mapped to uravatar-70; others stay raw. A 70-point
    file that fails check_ibug70_layout stays raw too (entry `layout_check` says why)."""
    xy = keypoints[..., :2].astype(np.float32).copy()
    conf = keypoints[..., 2].astype(np.float32)
    observed = np.isfinite(conf) & np.isfinite(xy).all(axis=-1) & (conf > assumptions.keypoint_min_confidence)
    conf = np.where(observed, conf, 0.0).astype(np.float32)
    valid = conf > 0
    coordinates = "pixels"
    if valid.any() and np.nanmax(np.abs(xy[valid])) <= assumptions.keypoints_normalised_max:
        xy[..., 0] *= width
        xy[..., 1] *= height
        coordinates = "normalised"
    count = int(keypoints.shape[1])
    source_layout = dict(assumptions.keypoint_layouts).get(count)
    entry = {
        "file": "landmarks.npz",
        "provided": True,
        "exact": False,
        "source_count": count,
        "coordinates": coordinates,
    }
    if source_layout == layouts.URAVATAR_70:
        entry["layout_check"] = check_ibug70_layout(xy, conf, assumptions)
        if not entry["layout_check"]["passed"]:
            source_layout = None
    if source_layout is None:
        entry.update(layout=assumptions.unknown_layout, count=count, usable=False, source_layout=None)
        return xy, conf, entry
    points, confidence = layouts.to_uravatar70(xy, conf, source_layout)
    entry.update(
        layout=layouts.URAVATAR_70, count=layouts.URAVATAR_POINTS, usable=True, source_layout=source_layout
    )
    return points.astype(np.float32), confidence.astype(np.float32), entry


# ----------------------------------------------------------------------------- masks
def classify_segmentation(
    image: np.ndarray, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> tuple[str, str]:
    """A decoded segmentations_fgbg.zip PNG → ("mask" | "visualization" | "unclear", what was
    seen). A mask is grey (one channel, or equal colour channels) with few levels or nearly
    two-valued; a visualization is a colour image with many colours (an overlay). Pixels are
    subsampled to about 65k for speed."""
    step = max(1, int(np.sqrt(image.shape[0] * image.shape[1] / 65536.0)))
    sample = image[::step, ::step]
    if sample.ndim == 3 and sample.shape[2] >= 3:
        colour = sample[:, :, :3].astype(np.int64)
        spread = colour.max(axis=2) - colour.min(axis=2)
        colour_share = float((spread > assumptions.mask_channel_tolerance).mean())
        if colour_share > assumptions.mask_colour_share:
            packed = (colour[..., 0] << 32) | (colour[..., 1] << 16) | colour[..., 2]
            colours = int(np.unique(packed).size)
            if colours > assumptions.mask_max_levels:
                return (
                    "visualization",
                    f"colour, {colour_share:.0%} of pixels with unequal channels, {colours} colours",
                )
            return "unclear", f"colour with only {colours} colours (a colour-coded mask?)"
        grey = sample[:, :, 0]
    else:
        grey = sample if sample.ndim == 2 else sample[:, :, 0]
    _, counts = np.unique(grey, return_counts=True)
    top_two = float(np.sort(counts)[-2:].sum() / grey.size)
    if counts.size <= assumptions.mask_max_levels or top_two >= assumptions.mask_binary_share:
        return "mask", f"grey, {counts.size} levels, two commonest cover {top_two:.0%}"
    return (
        "unclear",
        f"grey with {counts.size} levels, two commonest cover only {top_two:.0%} (not near-binary)",
    )


def _named_visualization(name: str, assumptions: GoliathPhoneAssumptions) -> bool:
    return bool(set(re.findall(r"[a-z]+", name.lower())) & set(assumptions.mask_visualization_words))


def _mask_from_image(
    image: np.ndarray, width: int, height: int, assumptions: GoliathPhoneAssumptions
) -> np.ndarray:
    if image.ndim == 3:
        image = image[:, :, 0]
    scale = 65535.0 if image.dtype == np.uint16 else 255.0 if image.dtype == np.uint8 else 1.0
    mask = np.where(image.astype(np.float32) / scale > assumptions.mask_foreground, 255, 0).astype(np.uint8)
    if mask.shape != (height, width):
        mask = cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)
    return mask


def parse_mask(
    data: bytes, name: str, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> np.ndarray:
    """One segmentations_fgbg.zip entry → uint8 0/255 [height, width]."""
    return _mask_from_image(_decode_image(data, name), width, height, assumptions)


# ----------------------------------------------------------------------------- calib.txt
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_KEYS = {
    "fx": "fx",
    "fy": "fy",
    "cx": "cx",
    "cy": "cy",
    "width": "width",
    "w": "width",
    "image_width": "width",
    "height": "height",
    "h": "height",
    "image_height": "height",
}
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": (0, 0, 1, 2),
    "PINHOLE": (0, 1, 2, 3),
    "SIMPLE_RADIAL": (0, 0, 1, 2),
    "RADIAL": (0, 0, 1, 2),
    "OPENCV": (0, 1, 2, 3),
    "FULL_OPENCV": (0, 1, 2, 3),
}
_SIZE_KEYS = {"width": "width", "w": "width", "height": "height", "h": "height"}
_MIN_SIZE = 8  # a line of two integers under this is not taken for an image size
# words that make a line of two integers something other than an image size
_NOT_SIZE_WORDS = {
    "f",
    "fx",
    "fy",
    "focal",
    "c",
    "cx",
    "cy",
    "pp",
    "principal",
    "center",
    "centre",
    "offset",
    "k",
    "dist",
    "distortion",
    "k1",
    "k2",
    "p1",
    "p2",
}


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(_NUMBER, text)]


def _is_int(value: float) -> bool:
    return float(value).is_integer() and value > 0


def _calib_key_value(text: str) -> dict | None:
    found = {}
    for key, value in re.findall(rf"\b([A-Za-z_]+)\s*[:=]\s*({_NUMBER})", text):
        if key.lower() in _KEYS:
            found.setdefault(_KEYS[key.lower()], float(value))
    if not {"fx", "cx", "cy"} <= found.keys():
        return None
    found.setdefault("fy", found["fx"])
    return found


def _calib_matrix(text: str) -> dict | None:
    values = _numbers(text)
    for start in range(len(values) - 8):
        k = np.array(values[start : start + 9]).reshape(3, 3)
        if np.allclose(k[2], [0, 0, 1]) and abs(k[1, 0]) < 1e-6 and k[0, 0] > 0 and k[1, 1] > 0:
            rest = [v for i, v in enumerate(values) if not start <= i < start + 9 and _is_int(v)]
            out = {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]}
            if len(rest) == 2:
                out["width"], out["height"] = rest
            return out
    return None


def _calib_colmap(text: str) -> dict | None:
    for line in text.splitlines():
        tokens = line.split()
        models = [i for i, t in enumerate(tokens) if t.upper() in _COLMAP_MODELS]
        if not models:
            continue
        at = models[0]
        try:
            width, height, *params = (float(t) for t in tokens[at + 1 :])
        except ValueError:
            continue
        fx, fy, cx, cy = _COLMAP_MODELS[tokens[at].upper()]
        if len(params) <= max(fx, fy, cx, cy):
            continue
        return {
            "fx": params[fx],
            "fy": params[fy],
            "cx": params[cx],
            "cy": params[cy],
            "width": width,
            "height": height,
        }
    return None


def _calib_four_numbers(text: str) -> dict | None:
    rows = [_numbers(line) for line in text.splitlines()]
    fours = [r for r in rows if len(r) == 4 and r[0] > 0 and r[1] > 0]
    if not fours:
        return None
    out = dict(zip(("fx", "fy", "cx", "cy"), fours[0]))
    sizes = [r for r in rows if len(r) == 2 and all(_is_int(v) for v in r)]
    if sizes:
        out["width"], out["height"] = sizes[0]
    return out


_CALIB_PARSERS = {
    "key_value": _calib_key_value,
    "matrix": _calib_matrix,
    "colmap": _calib_colmap,
    "four_numbers": _calib_four_numbers,
}


def calib_sizes(text: str) -> list[dict]:
    """Every image size a calib.txt lists: [{width, height, label}], label being the words
    around it ("rgb", "depth", "" when none); one entry per distinct size. Sizes are
    `…width`/`…height` keys sharing a prefix (`depth_width: 640`), `W x H`, or a line of
    exactly two positive integers (`rgb 1920 1440`)."""
    found: list[dict] = []

    def add(width: float, height: float, label: str) -> None:
        for size in found:
            if (size["width"], size["height"]) == (int(width), int(height)):
                size["label"] = size["label"] or label
                return
        found.append({"width": int(width), "height": int(height), "label": label})

    keyed: dict[str, dict] = {}
    for line in text.splitlines():
        pairs = re.findall(r"(?<![\w.])([A-Za-z][A-Za-z0-9_]*)\s*[:=]\s*(\d+(?:\.0*)?)(?![\w.])", line)
        sized = False
        for key, value in pairs:
            tokens = key.lower().split("_")
            dims = [t for t in tokens if t in _SIZE_KEYS]
            if len(dims) == 1 and _is_int(float(value)):
                label = "_".join(t for t in tokens if t not in _SIZE_KEYS)
                keyed.setdefault(label, {})[_SIZE_KEYS[dims[0]]] = float(value)
                sized = True
        if sized:
            continue
        words = set(re.findall(r"[a-z][a-z0-9]*", line.lower()))
        if words & _NOT_SIZE_WORDS:
            continue
        label = " ".join(
            w
            for w in re.findall(r"[a-z]+", line.lower())
            if w not in ("x", "size", "resolution", "image", "width", "height")
        )
        by_x = re.search(r"(?<![\w.])(\d+)\s*[x×X]\s*(\d+)(?![\w.])", line)
        if by_x and min(int(by_x.group(1)), int(by_x.group(2))) >= _MIN_SIZE:
            add(float(by_x.group(1)), float(by_x.group(2)), label)
            continue
        standalone = [float(v) for v in re.findall(rf"(?<![\w.]){_NUMBER}(?![\w.])", line)]
        if len(standalone) == 2 and all(_is_int(v) and v >= _MIN_SIZE for v in standalone):
            add(standalone[0], standalone[1], label)
    for label, size in keyed.items():
        if {"width", "height"} <= size.keys():
            add(size["width"], size["height"], label)
    return found


def parse_calib(
    text: str, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> dict | None:
    """Pinhole intrinsics for frames of `width`×`height` from a calib.txt, or None.

    Returns {fx, fy, cx, cy, width, height, parsed_as, calib_size ([w, h] or None), scaled,
    plausible, calib_sizes, calib_size_from, problem}; `scaled` when the intrinsics are for
    another image size and were rescaled, `plausible` when the principal point lies inside
    the frame and nothing is in doubt. When calib.txt lists several sizes (RGB and depth),
    the intrinsics are taken as for the one whose centre their principal point is near
    (GoliathPhoneAssumptions.calib_centre_tolerance); when none or several are, nothing is
    rescaled, `problem` says why and `plausible` is false.
    """
    for fmt in assumptions.calib_formats:
        found = _CALIB_PARSERS[fmt](text)
        if found is None:
            continue
        sizes = calib_sizes(text)
        if (
            "width" in found
            and "height" in found
            and not any(
                (s["width"], s["height"]) == (int(found["width"]), int(found["height"])) for s in sizes
            )
        ):
            sizes.append({"width": int(found["width"]), "height": int(found["height"]), "label": ""})
        calib_size, size_from, problem = None, None, None
        if len(sizes) == 1:
            calib_size, size_from = [sizes[0]["width"], sizes[0]["height"]], "the only size listed"
        elif len(sizes) > 1:
            offsets = [
                max(abs(found["cx"] / s["width"] - 0.5), abs(found["cy"] / s["height"] - 0.5)) for s in sizes
            ]
            near = [s for s, off in zip(sizes, offsets) if off <= assumptions.calib_centre_tolerance]
            listed = ", ".join(
                f"{s['width']}x{s['height']}" + (f" ({s['label']})" if s["label"] else "") for s in sizes
            )
            if len(near) == 1:
                calib_size = [near[0]["width"], near[0]["height"]]
                size_from = f"principal point ({found['cx']:g}, {found['cy']:g}) near the centre of {calib_size[0]}x{calib_size[1]} among {listed}"
            else:
                which = "none" if not near else f"{len(near)}"
                problem = (
                    f"calib.txt lists {len(sizes)} image sizes ({listed}) and the principal point ({found['cx']:g}, {found['cy']:g}) is near the centre of {which} of them "
                    f"(offsets {', '.join(f'{o:.2f}' for o in offsets)} of the size, tolerance {assumptions.calib_centre_tolerance:g}); cannot tell which size the intrinsics are for"
                )
        sx = sy = 1.0
        if calib_size is not None and (calib_size[0], calib_size[1]) != (width, height):
            sx, sy = width / calib_size[0], height / calib_size[1]
        c = assumptions.calib_pixel_centre
        out = {
            "fx": found["fx"] * sx,
            "fy": found["fy"] * sy,
            "cx": (found["cx"] + c) * sx - c,
            "cy": (found["cy"] + c) * sy - c,
            "width": width,
            "height": height,
            "parsed_as": fmt,
            "calib_size": calib_size,
            "scaled": bool(sx != 1.0 or sy != 1.0),
            "calib_sizes": sizes,
            "calib_size_from": size_from,
            "problem": problem,
        }
        out["plausible"] = bool(
            problem is None
            and 0 < out["cx"] < width
            and 0 < out["cy"] < height
            and out["fx"] > 0
            and out["fy"] > 0
        )
        return out
    return None


# ----------------------------------------------------------------------------- frame rate
def _parse_timestamps(text: str) -> np.ndarray:
    """Frame times: the last number of each line with numbers (one line of many: all of them)."""
    rows = [_numbers(line) for line in text.replace(",", " ").splitlines()]
    rows = [r for r in rows if r]
    if len(rows) == 1:
        return np.asarray(rows[0], np.float64)
    return np.asarray([r[-1] for r in rows], np.float64)


def _timestamp_sources(folder: Path, assumptions: GoliathPhoneAssumptions) -> Iterator[tuple[str, str]]:
    """(where, text) of every frame-time file: rgb.zip entries, then files in the segment."""
    word, suffixes = assumptions.timestamp_word, assumptions.timestamp_suffixes
    zip_path = folder / assumptions.rgb_zip
    if zip_path.is_file():
        with zipfile.ZipFile(zip_path) as archive:
            for name in _zip_entries(archive, suffixes, assumptions):
                if word in Path(name).stem.lower():
                    yield (
                        f"{assumptions.rgb_zip}:{name}",
                        archive.read(name).decode("utf-8", errors="replace"),
                    )
    for path in sorted(folder.iterdir()):
        if path.is_file() and path.suffix.lower() in suffixes and word in path.stem.lower():
            yield path.name, path.read_text(errors="replace")


def _fps_from_timestamps(times: np.ndarray, assumptions: GoliathPhoneAssumptions) -> tuple[float | None, str]:
    """(frame rate, unit) from frame times, or (None, what is wrong)."""
    steps = np.diff(times)
    if not len(steps) or not np.isfinite(steps).all() or (steps <= 0).any():
        return None, "times are not strictly increasing"
    step = float(np.median(steps))
    low, high = assumptions.fps_range
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)):
        fps = 1.0 / (step * scale)
        if low <= fps < high:
            return fps, unit
    return None, f"a median step of {step:g} gives no rate in {low:g}..{high:g} fps in s, ms, us or ns"


def _segment_fps(
    folder: Path,
    name: str,
    source: str,
    frame_ids: list[int | None],
    subject: str,
    assumptions: GoliathPhoneAssumptions,
    warnings: list[str],
) -> tuple[float | None, dict]:
    """The segment's frame rate and a record of where it came from (capture.json goliath.fps)."""
    video_path = folder / assumptions.rgb_video
    count = len(frame_ids)
    if source == assumptions.rgb_video:
        fps, _ = _video_info(video_path)
        if fps is not None:
            return fps, {"fps": fps, "source": assumptions.rgb_video, "checked": True}
    for where, text in _timestamp_sources(folder, assumptions):
        times = _parse_timestamps(text)
        if times.size != count:
            _warn(
                warnings,
                subject,
                f"segment {name}: {where} has {times.size} frame times for the {count} frames of {source}; not used for the frame rate",
                f"give one time per {source} frame in {where}, or remove it",
            )
            continue
        fps, unit = _fps_from_timestamps(times, assumptions)
        if fps is None:
            _warn(
                warnings,
                subject,
                f"segment {name}: {where}: {unit}; not used for the frame rate",
                f"check {folder / where.split(':')[0]}",
            )
            continue
        return fps, {"fps": fps, "source": where, "unit": unit, "checked": True}
    if video_path.is_file():
        fps, video_frames = _video_info(video_path)
        if fps is not None:
            record = {
                "fps": fps,
                "source": assumptions.rgb_video,
                "video_frames": video_frames,
                "frames": count,
                "checked": video_frames == count,
            }
            if video_frames != count:
                numbers = sorted(i for i in frame_ids if i is not None)
                steps = np.diff(numbers)
                hint = ""
                if len(steps) and (steps == steps[0]).all() and steps[0] > 1:
                    hint = f"; {source}'s frames are numbered in steps of {int(steps[0])}: if they number {assumptions.rgb_video}'s frames, their rate is {fps / steps[0]:g} fps"
                seen = f"{video_frames} frames" if video_frames else "an unknown number of frames"
                _warn(
                    warnings,
                    subject,
                    f"segment {name}: frames come from {source} ({count} frames) but the frame rate {fps:g} fps from {assumptions.rgb_video}, which has {seen}; the rate may not be that of {source}'s frames{hint}",
                    f"check the frame rate of {folder / source} (capture.json fps; goliath.fps records its source), or put one time per frame in a {assumptions.timestamp_word}s.txt beside it",
                )
            return fps, record
    _warn(
        warnings,
        subject,
        f"segment {name}: no frame rate for the {count} frames of {source} (none from {assumptions.rgb_video}, no {assumptions.timestamp_word}s file); {assumptions.default_fps:g} fps assumed",
        f"put one time per frame in {folder / (assumptions.timestamp_word + 's.txt')}, or set GoliathPhoneAssumptions.default_fps",
    )
    return None, {"fps": None, "source": "default", "checked": False}


# ----------------------------------------------------------------------------- segments
def _heads_folder(heads_dir: Path, assumptions: GoliathPhoneAssumptions) -> Path:
    nested = heads_dir / assumptions.heads_folder
    return nested if nested.is_dir() else heads_dir


def _write_segment_frames(
    folder: Path,
    name: str,
    out_frames: Path,
    first_index: int,
    size: tuple[int, int] | None,
    subject: str,
    assumptions: GoliathPhoneAssumptions,
    warnings: list[str],
) -> tuple[_Segment, tuple[int, int]]:
    """Stream one segment's frames to `out_frames/{i:06d}.png` from `first_index` on; returns
    the segment record and the frame size (height, width), which must equal `size` if given."""
    zip_path, video_path = folder / assumptions.rgb_zip, folder / assumptions.rgb_video
    if zip_path.is_file():
        frames, source = _iter_zip_frames(zip_path, assumptions), assumptions.rgb_zip
    else:
        frames, source = _iter_video_frames(video_path), assumptions.rgb_video
    keys = []
    try:
        for key, rgb in frames:
            if size is None:
                size = rgb.shape[:2]
            if rgb.shape[:2] != size:
                raise StageInputError(
                    STAGE,
                    subject,
                    f"frame {key} of segment {name} is {rgb.shape[1]}x{rgb.shape[0]}, not {size[1]}x{size[0]} like the frames before it",
                    "import segments of one capture session only",
                )
            write_png(out_frames / FRAME_NAME.format(i=first_index + len(keys)), rgb)
            keys.append(key)
    except (ValueError, zipfile.BadZipFile, OSError) as exc:
        raise StageInputError(
            STAGE,
            subject,
            f"cannot read the frames of segment {name} ({exc})",
            f"check {folder}; re-extract the capture",
        ) from exc
    if not keys:
        raise StageInputError(
            STAGE, subject, f"segment {name} has no frames in {source}", f"check {folder / source}"
        )
    frame_ids = (
        [frame_number(k, assumptions) for k in keys]
        if source == assumptions.rgb_zip
        else list(range(len(keys)))
    )
    try:
        fps, fps_record = _segment_fps(folder, name, source, frame_ids, subject, assumptions, warnings)
    except (zipfile.BadZipFile, OSError) as exc:
        raise StageInputError(
            STAGE,
            subject,
            f"cannot read the frame times of segment {name} ({exc})",
            f"check {folder}; re-extract the capture",
        ) from exc
    return _Segment(name, folder, keys, frame_ids, source, fps, fps_record), size


def _segment_keypoints(
    seg: _Segment, subject: str, assumptions: GoliathPhoneAssumptions, warnings: list[str]
) -> tuple[np.ndarray | None, str]:
    """[n, L, 3] keypoints of a segment's frames, or None with a note why not (annotations are
    optional: unreadable ones are left out rather than failing the import). Entries with a
    suffix we do not read are a StageInputError unless the readable ones cover every frame
    (then they are skipped with a warning)."""
    path = seg.folder / assumptions.keypoints_zip
    if not path.is_file():
        return None, f"{seg.name}: no {assumptions.keypoints_zip}"
    frames = len(seg.frame_keys)
    understood = keypoint_suffixes(assumptions)
    try:
        with zipfile.ZipFile(path) as archive:
            entries = _zip_entries(archive, None, assumptions)
            names = [n for n in entries if Path(n).suffix.lower() in understood]
            unknown = [n for n in entries if Path(n).suffix.lower() not in understood]
            if unknown:
                suffixes = sorted({Path(n).suffix.lower() or "(none)" for n in unknown})
                found = f"{path} has {len(unknown)} entries with suffixes we do not read ({', '.join(suffixes)}: {_some(unknown)})"
                covered = (len(names) == 1 and frames > 1) or (
                    bool(names) and _match(seg.frame_keys, names, assumptions) is not None
                )
                if not covered:
                    raw = ", ".join(assumptions.keypoint_raw_suffixes)
                    raise StageInputError(
                        STAGE,
                        subject,
                        f"{found}; its {len(names)} readable entries do not cover the {frames} frames of segment {seg.name}; we read {', '.join(understood)} ({raw}: raw {assumptions.keypoint_dtype} (x, y, confidence) triples)",
                        f"convert the entries to one of {', '.join(understood)}; if they are raw {assumptions.keypoint_dtype} (x, y, confidence) triples, add {', '.join(s for s in suffixes if s != '(none)') or 'their suffix'} to GoliathPhoneAssumptions.keypoint_raw_suffixes; or remove {path.name} to have landmarks detected",
                    )
                _warn(
                    warnings,
                    subject,
                    f"segment {seg.name}: skipped {found}; its {len(names)} readable entries cover the {frames} frames",
                    f"nothing, if those entries are not keypoints; else convert them to one of {', '.join(understood)}",
                )
            if len(names) == 1 and frames > 1:
                whole = parse_keypoints(archive.read(names[0]), names[0], assumptions)
                if whole.shape[0] % frames:
                    return (
                        None,
                        f"{seg.name}: one keypoint entry of {whole.shape[0]} points does not split over {frames} frames",
                    )
                return whole.reshape(frames, -1, 3), ""
            matched = _match(seg.frame_keys, names, assumptions)
            if matched is None:
                return None, f"{seg.name}: {len(names)} keypoint entries do not match {frames} frames"
            points = [parse_keypoints(archive.read(n), n, assumptions) for n in matched]
    except (ValueError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        return None, f"{seg.name}: {assumptions.keypoints_zip} unreadable ({exc})"
    counts = {p.shape[0] for p in points}
    if len(counts) != 1:
        return None, f"{seg.name}: keypoint counts differ between frames ({sorted(counts)})"
    return np.stack(points), ""


def _segment_masks(
    seg: _Segment,
    width: int,
    height: int,
    subject: str,
    assumptions: GoliathPhoneAssumptions,
    warnings: list[str],
) -> tuple[list[np.ndarray] | None, str, dict | None]:
    """The segment's masks (uint8 0/255 [height, width] each), or None with a note why not, and
    what segmentations_fgbg.zip held (masks, visualizations, unclear PNGs, how paired).

    PNGs are sorted into masks and visualizations by name and content (classify_segmentation);
    masks are paired with frames by frame number only. When some frame has no mask of its
    number (or more than one), no masks are provided, with a warning."""
    path = seg.folder / assumptions.masks_zip
    if not path.is_file():
        return None, f"{seg.name}: no {assumptions.masks_zip}", None
    masks: dict[str, np.ndarray] = {}
    named_vis, content_vis, unclear = [], [], []
    try:
        with zipfile.ZipFile(path) as archive:
            for name in _zip_entries(archive, assumptions.mask_suffixes, assumptions):
                if _named_visualization(name, assumptions):
                    named_vis.append(name)
                    continue
                image = _decode_image(archive.read(name), f"{path}:{name}")
                kind, why = classify_segmentation(image, assumptions)
                if kind == "mask":
                    masks[name] = _mask_from_image(image, width, height, assumptions)
                elif kind == "visualization":
                    content_vis.append(name)
                else:
                    unclear.append(f"{name} ({why})")
    except (ValueError, zipfile.BadZipFile, cv2.error) as exc:
        return None, f"{seg.name}: {assumptions.masks_zip} unreadable ({exc})", None
    visualizations = named_vis + content_vis
    record = {
        "masks": len(masks),
        "visualizations": len(visualizations),
        "unclear": len(unclear),
        "frames": len(seg.frame_keys),
        "paired_by": None,
    }
    if visualizations:
        how = ", ".join(
            t
            for t in (
                f"{len(named_vis)} by name" if named_vis else "",
                f"{len(content_vis)} by content (colour overlays)" if content_vis else "",
            )
            if t
        )
        _warn(
            warnings,
            subject,
            f"segment {seg.name}: skipped {len(visualizations)} visualization PNGs of {path.name} ({how}: {_some(visualizations)}); {len(masks)} PNGs read as masks",
            "nothing, if these are visualizations; if they are masks, store them as grey PNGs",
        )
    by_id: dict[int, str] = {}
    repeated = set()
    for name in masks:
        number = frame_number(name, assumptions)
        if number is not None and number in by_id:
            repeated.add(number)
        elif number is not None:
            by_id[number] = name
    unpaired = [
        key
        for key, number in zip(seg.frame_keys, seg.frame_ids)
        if number is None or number not in by_id or number in repeated
    ]
    if unpaired:
        found = [
            f"{len(masks)} masks ({_id_range([frame_number(n, assumptions) for n in masks])})",
            f"{len(visualizations)} visualizations",
            f"{len(unclear)} PNGs neither ({_some(unclear, 2)})" if unclear else "",
            f"for {len(seg.frame_keys)} frames of {seg.frames_from} ({_id_range(seg.frame_ids)})",
        ]
        problem = f"segment {seg.name}: cannot pair {path.name} with the frames by frame number: {', '.join(t for t in found if t)}; {len(unpaired)} frames have no mask of their number ({_some(unpaired)})"
        if repeated:
            problem += f"; frame numbers with more than one mask: {sorted(repeated)[:5]}"
        _warn(
            warnings,
            subject,
            problem + "; no masks provided (they are computed instead)",
            f"name each mask by its frame's number in {seg.frames_from} ({{frame:06d}}.png), give visualizations a name with 'vis', or remove {path.name}",
        )
        return None, f"{seg.name}: masks left out, they do not pair with the frames", record
    if unclear:
        _warn(
            warnings,
            subject,
            f"segment {seg.name}: skipped {len(unclear)} PNGs of {path.name} that are neither clearly masks nor visualizations ({_some(unclear, 2)}); the masks cover every frame",
            "nothing, if they are not masks; else store masks as grey PNGs",
        )
    extra = len(masks) - len(seg.frame_keys)
    record["paired_by"] = "frame number"
    return (
        [masks[by_id[number]] for number in seg.frame_ids],
        (f"{seg.name}: {extra} masks for frames not in {seg.frames_from} left out" if extra > 0 else ""),
        record,
    )


# ----------------------------------------------------------------------------- entry point
def import_goliath_phone(
    heads_dir: str | Path,
    out_bundle_dir: str | Path,
    subject: str,
    segments: tuple[str, ...] = DEFAULT_SEGMENTS,
    assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE,
    run: StageRun | None = None,
) -> dict:
    """Turn a Goliath phone `Heads/` folder into a capture bundle at `out_bundle_dir` (atomic).

    Args:
        heads_dir: the `…--iPhone/Heads/` folder (or the `…--iPhone/` folder above it).
        out_bundle_dir: the bundle folder to write (replaced if it exists).
        subject: our subject id (recorded; used in error messages).
        segments: segment folders to read, in output order; missing ones are skipped (noted
            in capture.json), none present is an error.
        assumptions: the layout assumptions (GOLIATH_PHONE).
        run: when given, its figures and output digest are filled in and its manifest.json is
            written inside the bundle before the folder appears.

    Returns the capture.json content. Raises StageInputError for unusable input. Checks of
    the layout guesses that fail without stopping the import are logged as warnings and kept
    in `goliath.warnings`; `goliath.notes` says what was left out.
    """
    heads_dir = Path(heads_dir)
    if not heads_dir.is_dir():
        raise StageInputError(
            STAGE,
            subject,
            f"Goliath phone folder {heads_dir} does not exist",
            "point the subject sheet's path at a …--iPhone/Heads folder",
        )
    root = _heads_folder(heads_dir, assumptions)
    notes: list[str] = []
    warnings: list[str] = []
    present = []
    for name in segments:
        folder = root / name
        if (folder / assumptions.rgb_zip).is_file() or (folder / assumptions.rgb_video).is_file():
            present.append(name)
        else:
            notes.append(f"{name}: skipped, no {assumptions.rgb_zip} or {assumptions.rgb_video}")
    if not present:
        found = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise StageInputError(
            STAGE,
            subject,
            f"none of the segments {list(segments)} has frames under {root} (folders there: {found})",
            f"expected segment folders such as {list(assumptions.known_segments)} each with {assumptions.rgb_zip} or {assumptions.rgb_video}",
        )

    capture = {
        "format": CAPTURE_FORMAT,
        "version": CAPTURE_VERSION,
        "subject": subject,
        "source": SOURCE,
        "kind": "phone_frames",
        "frames": "frames",
    }
    with atomic_directory(out_bundle_dir) as tmp:
        read, size, start = [], None, 0
        for name in present:
            seg, size = _write_segment_frames(
                root / name, name, tmp / "frames", start, size, subject, assumptions, warnings
            )
            read.append(seg)
            start += len(seg.frame_keys)
        height, width = size

        keypoints, masks, segments_out, rows, intrinsics, mask_records = [], [], [], [], {}, {}
        start = 0
        for seg in read:
            kp, note = _segment_keypoints(seg, subject, assumptions, warnings)
            keypoints.append(kp)
            notes.extend([note] if note else [])
            mk, note, record = _segment_masks(seg, width, height, subject, assumptions, warnings)
            masks.append(mk)
            notes.extend([note] if note else [])
            if record is not None:
                mask_records[seg.name] = record
            calib_path = seg.folder / assumptions.calib
            if calib_path.is_file():
                parsed = parse_calib(calib_path.read_text(errors="replace"), width, height, assumptions)
                intrinsics[seg.name] = parsed
                if parsed is None:
                    notes.append(f"{seg.name}: {assumptions.calib} not parseable")
                elif parsed["problem"]:
                    _warn(
                        warnings,
                        subject,
                        f"segment {seg.name}: {parsed['problem']}; intrinsics marked implausible (not used)",
                        f"leave only the size the intrinsics are for in {calib_path}, or label it (rgb: W H)",
                    )
                elif len(parsed["calib_sizes"]) > 1:
                    notes.append(
                        f"{seg.name}: {assumptions.calib} intrinsics taken as for {parsed['calib_size_from']}, rescaled to the {width}x{height} frames"
                    )
            count = len(seg.frame_keys)
            segments_out.append({"name": seg.name, "start": start, "end": start + count - 1})
            rows.extend(
                {"index": start + i, "segment": seg.name, "source": seg.frames_from, "entry": key}
                for i, key in enumerate(seg.frame_keys)
            )
            start += count

        known = [s for s in read if s.fps]
        fps = known[0].fps if known else assumptions.default_fps
        fps_source = f"{known[0].name}: {known[0].fps_record['source']}" if known else "default"
        differing = [
            f"{s.name} {s.fps:g} fps ({s.fps_record['source']})"
            for s in known
            if abs(s.fps - fps) > 0.01 * fps
        ]
        if differing:
            _warn(
                warnings,
                subject,
                f"segments disagree on the frame rate: {fps:g} fps taken from {fps_source}, but {', '.join(differing)}",
                "import segments of one frame rate together (--segments)",
            )
        capture.update(
            fps=float(fps), frame_count=start, width=int(width), height=int(height), segments=segments_out
        )
        parsed_intrinsics = [v for v in intrinsics.values() if v is not None]
        if parsed_intrinsics:
            capture["provided_intrinsics"] = {**parsed_intrinsics[0], "segments": intrinsics}

        kp_counts = {k.shape[1] for k in keypoints if k is not None}
        if len(kp_counts) > 1:
            notes.append(
                f"keypoint counts differ between segments ({sorted(kp_counts)}); no landmarks provided"
            )
        if keypoints and all(k is not None for k in keypoints) and len(kp_counts) == 1:
            points, confidence, entry = keypoints_to_bundle(
                np.concatenate(keypoints), width, height, assumptions
            )
            save_npz(tmp / "landmarks.npz", points=points, confidence=confidence)
            capture["landmarks"] = entry
            check = entry.get("layout_check")
            if check is not None and not check["passed"]:
                rates = ", ".join(f"{k} {v:.0%}" for k, v in check["pass_rates"].items())
                swapped = (
                    "; points 68 and 69 sit in each other's eyes (the irises in the other order, as in OpenPose's face-70?)"
                    if check["irises_swapped"]
                    else ""
                )
                _warn(
                    warnings,
                    subject,
                    f"keypoints have 70 points per frame but do not look like iBUG-68 + irises: {', '.join(check['failed'])} (share of the {check['frames_checked']} frames with all points valid passing: {rates or 'none'}, needed {assumptions.keypoint_layout_min_pass:.0%}){swapped}; kept raw as {assumptions.unknown_layout}",
                    "check the keypoint layout of keypoints_2d.zip; if it is another 70-point layout, convert it to uravatar-70 (iBUG-68, then the subject's left and right iris centres)",
                )
            if not entry["usable"]:
                notes.append(
                    f"keypoints have {entry['count']} points per frame, a layout we do not know; kept raw"
                )
        if masks and all(m is not None for m in masks):
            save_npz(tmp / "masks.npz", masks=np.stack([m for seg_masks in masks for m in seg_masks]))
            capture["masks"] = {"file": "masks.npz", "provided": True, "exact": False}
        atomic_write_text(
            tmp / "source_frames.csv",
            pd.DataFrame(rows, columns=["index", "segment", "source", "entry"]).to_csv(index=False),
        )
        capture["goliath"] = {
            "heads_dir": str(heads_dir),
            "segments_read": present,
            "frames_from": {s.name: s.frames_from for s in read},
            "fps": {"source": fps_source, "segments": {s.name: s.fps_record for s in read}},
            "segmentations": mask_records,
            "notes": notes,
            "warnings": warnings,
            "assumptions": asdict(assumptions),
        }
        atomic_write_json(tmp / "capture.json", capture)
        if run is not None:
            run.figures.update(
                frames=start,
                segments={seg["name"]: seg["end"] - seg["start"] + 1 for seg in segments_out},
                landmarks=capture.get("landmarks", {}).get("layout"),
                masks="masks" in capture,
                intrinsics="provided_intrinsics" in capture,
                fps_source=fps_source,
                notes=notes,
                warnings=warnings,
            )
            run.add_output("capture", tmp)
            run.write(tmp / "manifest.json")
    return capture

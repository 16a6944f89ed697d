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
from uravatar.io.errors import MESSAGE_FORMAT, StageInputError
from uravatar.io.images import write_png
from uravatar.io.manifest import StageRun

STAGE = "import_goliath_phone"
CAPTURE_FORMAT = "uravatar-capture"
CAPTURE_VERSION = 1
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
        "vis", "viz", "visual", "visuals", "visualization", "visualizations", "visualisation", "visualisations",
        "overlay", "overlays", "preview", "previews", "debug",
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
    where the frames came from, and the video frame rate if known."""

    name: str
    folder: Path
    frame_keys: list[str]
    frames_from: str
    fps: float | None


def _fail(subject: str, problem: str, fix: str) -> StageInputError:
    return StageInputError(STAGE, subject, problem, fix)


def frame_number(name: str, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> int | None:
    """The frame number of a zip entry name (last run of digits in its stem), or None."""
    match = re.search(assumptions.frame_number_pattern, Path(name).stem)
    return int(match.group(1)) if match else None


def _zip_entries(archive: zipfile.ZipFile, suffixes: tuple[str, ...] | None, assumptions: GoliathPhoneAssumptions) -> list[str]:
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


def _video_fps(path: Path) -> float | None:
    capture = cv2.VideoCapture(str(path))
    try:
        return (capture.get(cv2.CAP_PROP_FPS) or None) if capture.isOpened() else None
    finally:
        capture.release()


def _match(frame_keys: list[str], entry_names: list[str], assumptions: GoliathPhoneAssumptions) -> list[str] | None:
    """For each frame, its annotation entry: by frame number, else by order; None if neither fits."""
    frame_ids = [frame_number(k, assumptions) for k in frame_keys]
    by_id = {frame_number(n, assumptions): n for n in entry_names}
    if None not in frame_ids and len(set(frame_ids)) == len(frame_ids) and None not in by_id and len(by_id) == len(entry_names):
        if all(i in by_id for i in frame_ids):
            return [by_id[i] for i in frame_ids]
    if len(entry_names) == len(frame_keys):
        return list(entry_names)
    return None


def parse_keypoints(data: bytes, name: str, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> np.ndarray:
    """One keypoints_2d.zip entry → float32 [L, 3] (x, y, confidence); rows of (x, y) get
    confidence 1. See GoliathPhoneAssumptions.keypoint_dtype for the formats."""
    suffix = Path(name).suffix.lower()
    if suffix == ".npy":
        array = np.load(io.BytesIO(data), allow_pickle=False)
    elif suffix in (".txt", ".csv"):
        text = data.decode("utf-8").replace(",", " ")
        array = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
    elif suffix == ".json":
        content = json.loads(data.decode("utf-8"))
        if isinstance(content, dict):
            content = next((content[k] for k in ("keypoints", "points", "landmarks") if k in content), content)
        array = np.asarray(content, dtype=np.float64)
    else:
        raw = np.frombuffer(data, dtype=np.dtype(assumptions.keypoint_dtype))
        if raw.size % assumptions.keypoint_stride:
            raise ValueError(f"{name}: {raw.size} values are not (x, y, confidence) triples")
        array = raw.reshape(-1, assumptions.keypoint_stride)
    array = np.asarray(array, dtype=np.float64)
    if array.ndim == 1:
        array = array.reshape(-1, assumptions.keypoint_stride)
    array = array.reshape(-1, array.shape[-1])
    if array.shape[1] == 2:
        array = np.concatenate([array, np.ones((array.shape[0], 1))], axis=1)
    if array.shape[1] < 3:
        raise ValueError(f"{name}: keypoint rows have {array.shape[1]} values, expected (x, y, confidence)")
    return array[:, :3].astype(np.float32)


def parse_mask(data: bytes, name: str, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> np.ndarray:
    """One segmentations_fgbg.zip entry → uint8 0/255 [height, width]."""
    image = _decode_image(data, name)
    if image.ndim == 3:
        image = image[:, :, 0]
    scale = 65535.0 if image.dtype == np.uint16 else 255.0 if image.dtype == np.uint8 else 1.0
    mask = np.where(image.astype(np.float32) / scale > assumptions.mask_foreground, 255, 0).astype(np.uint8)
    if mask.shape != (height, width):
        mask = cv2.resize(mask, (width, height), interpolation=cv2.INTER_NEAREST)
    return mask


# ----------------------------------------------------------------------------- calib.txt
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_KEYS = {"fx": "fx", "fy": "fy", "cx": "cx", "cy": "cy", "width": "width", "w": "width", "image_width": "width", "height": "height", "h": "height", "image_height": "height"}
_COLMAP_MODELS = {"SIMPLE_PINHOLE": (0, 0, 1, 2), "PINHOLE": (0, 1, 2, 3), "SIMPLE_RADIAL": (0, 0, 1, 2), "RADIAL": (0, 0, 1, 2), "OPENCV": (0, 1, 2, 3), "FULL_OPENCV": (0, 1, 2, 3)}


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
        return {"fx": params[fx], "fy": params[fy], "cx": params[cx], "cy": params[cy], "width": width, "height": height}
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


_CALIB_PARSERS = {"key_value": _calib_key_value, "matrix": _calib_matrix, "colmap": _calib_colmap, "four_numbers": _calib_four_numbers}


def parse_calib(text: str, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> dict | None:
    """Pinhole intrinsics for frames of `width`×`height` from a calib.txt, or None.

    Returns {fx, fy, cx, cy, width, height, parsed_as, calib_size ([w, h] or None), scaled,
    plausible}; `scaled` when calib.txt named another image size and the values were rescaled,
    `plausible` when the principal point lies inside the frame.
    """
    for fmt in assumptions.calib_formats:
        found = _CALIB_PARSERS[fmt](text)
        if found is None:
            continue
        calib_size = [found["width"], found["height"]] if "width" in found and "height" in found else None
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
        }
        out["plausible"] = bool(0 < out["cx"] < width and 0 < out["cy"] < height and out["fx"] > 0 and out["fy"] > 0)
        return out
    return None


# ----------------------------------------------------------------------------- segments
def _heads_folder(heads_dir: Path, assumptions: GoliathPhoneAssumptions) -> Path:
    nested = heads_dir / assumptions.heads_folder
    return nested if nested.is_dir() else heads_dir


def _write_segment_frames(folder: Path, name: str, out_frames: Path, first_index: int, size: tuple[int, int] | None, subject: str, assumptions: GoliathPhoneAssumptions) -> tuple[_Segment, tuple[int, int]]:
    """Stream one segment's frames to `out_frames/{i:06d}.png` from `first_index` on; returns
    the segment record and the frame size (height, width), which must equal `size` if given."""
    zip_path, video_path = folder / assumptions.rgb_zip, folder / assumptions.rgb_video
    fps = _video_fps(video_path) if video_path.is_file() else None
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
                raise _fail(subject, f"frame {key} of segment {name} is {rgb.shape[1]}x{rgb.shape[0]}, not {size[1]}x{size[0]} like the frames before it", "import segments of one capture session only")
            write_png(out_frames / FRAME_NAME.format(i=first_index + len(keys)), rgb)
            keys.append(key)
    except (ValueError, zipfile.BadZipFile, OSError) as exc:
        raise _fail(subject, f"cannot read the frames of segment {name} ({exc})", f"check {folder}; re-extract the capture") from exc
    if not keys:
        raise _fail(subject, f"segment {name} has no frames in {source}", f"check {folder / source}")
    return _Segment(name, folder, keys, source, fps), size


def _segment_keypoints(seg: _Segment, assumptions: GoliathPhoneAssumptions) -> tuple[np.ndarray | None, str]:
    """[n, L, 3] keypoints of a segment's frames, or None with a note why not (annotations are
    optional: unreadable ones are left out rather than failing the import)."""
    path = seg.folder / assumptions.keypoints_zip
    if not path.is_file():
        return None, f"{seg.name}: no {assumptions.keypoints_zip}"
    frames = len(seg.frame_keys)
    try:
        with zipfile.ZipFile(path) as archive:
            names = _zip_entries(archive, None, assumptions)
            if len(names) == 1 and frames > 1:
                whole = parse_keypoints(archive.read(names[0]), names[0], assumptions)
                if whole.shape[0] % frames:
                    return None, f"{seg.name}: one keypoint entry of {whole.shape[0]} points does not split over {frames} frames"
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


def _segment_masks(seg: _Segment, width: int, height: int, assumptions: GoliathPhoneAssumptions) -> tuple[list[np.ndarray] | None, str]:
    """The segment's masks (uint8 0/255 [height, width] each), or None with a note why not."""
    path = seg.folder / assumptions.masks_zip
    if not path.is_file():
        return None, f"{seg.name}: no {assumptions.masks_zip}"
    try:
        with zipfile.ZipFile(path) as archive:
            names = _zip_entries(archive, assumptions.mask_suffixes, assumptions)
            matched = _match(seg.frame_keys, names, assumptions)
            if matched is None:
                return None, f"{seg.name}: {len(names)} mask entries do not match {len(seg.frame_keys)} frames"
            return [parse_mask(archive.read(n), f"{path}:{n}", width, height, assumptions) for n in matched], ""
    except (ValueError, zipfile.BadZipFile) as exc:
        return None, f"{seg.name}: {assumptions.masks_zip} unreadable ({exc})"


def keypoints_to_bundle(keypoints: np.ndarray, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> tuple[np.ndarray, np.ndarray, dict]:
    """Keypoints [N, L, 3] → (points [N, L', 2] float32, confidence [N, L'] float32, capture.json
    `landmarks` entry). Known counts are mapped to uravatar-70; others stay raw."""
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
    entry = {"file": "landmarks.npz", "provided": True, "exact": False, "source_count": count, "coordinates": coordinates}
    if source_layout is None:
        entry.update(layout=assumptions.unknown_layout, count=count, usable=False, source_layout=None)
        return xy, conf, entry
    points, confidence = layouts.to_uravatar70(xy, conf, source_layout)
    entry.update(layout=layouts.URAVATAR_70, count=layouts.URAVATAR_POINTS, usable=True, source_layout=source_layout)
    return points.astype(np.float32), confidence.astype(np.float32), entry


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

    Returns the capture.json content. Raises StageInputError for unusable input.
    """
    heads_dir = Path(heads_dir)
    if not heads_dir.is_dir():
        raise _fail(subject, f"Goliath phone folder {heads_dir} does not exist", "point the subject sheet's path at a …--iPhone/Heads folder")
    root = _heads_folder(heads_dir, assumptions)
    notes: list[str] = []
    present = []
    for name in segments:
        folder = root / name
        if (folder / assumptions.rgb_zip).is_file() or (folder / assumptions.rgb_video).is_file():
            present.append(name)
        else:
            notes.append(f"{name}: skipped, no {assumptions.rgb_zip} or {assumptions.rgb_video}")
    if not present:
        found = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise _fail(subject, f"none of the segments {list(segments)} has frames under {root} (folders there: {found})", f"expected segment folders such as {list(assumptions.known_segments)} each with {assumptions.rgb_zip} or {assumptions.rgb_video}")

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
            seg, size = _write_segment_frames(root / name, name, tmp / "frames", start, size, subject, assumptions)
            read.append(seg)
            start += len(seg.frame_keys)
        height, width = size

        keypoints, masks, segments_out, rows, intrinsics = [], [], [], [], {}
        start = 0
        for seg in read:
            kp, note = _segment_keypoints(seg, assumptions)
            keypoints.append(kp)
            notes.extend([note] if note else [])
            mk, note = _segment_masks(seg, width, height, assumptions)
            masks.append(mk)
            notes.extend([note] if note else [])
            calib_path = seg.folder / assumptions.calib
            if calib_path.is_file():
                parsed = parse_calib(calib_path.read_text(errors="replace"), width, height, assumptions)
                intrinsics[seg.name] = parsed
                if parsed is None:
                    notes.append(f"{seg.name}: {assumptions.calib} not parseable")
            count = len(seg.frame_keys)
            segments_out.append({"name": seg.name, "start": start, "end": start + count - 1})
            rows.extend({"index": start + i, "segment": seg.name, "source": seg.frames_from, "entry": key} for i, key in enumerate(seg.frame_keys))
            start += count

        fps = next((s.fps for s in read if s.fps), None) or assumptions.default_fps
        capture.update(fps=float(fps), frame_count=start, width=int(width), height=int(height), segments=segments_out)
        parsed_intrinsics = [v for v in intrinsics.values() if v is not None]
        if parsed_intrinsics:
            capture["provided_intrinsics"] = {**parsed_intrinsics[0], "segments": intrinsics}

        kp_counts = {k.shape[1] for k in keypoints if k is not None}
        if len(kp_counts) > 1:
            notes.append(f"keypoint counts differ between segments ({sorted(kp_counts)}); no landmarks provided")
        if keypoints and all(k is not None for k in keypoints) and len(kp_counts) == 1:
            points, confidence, entry = keypoints_to_bundle(np.concatenate(keypoints), width, height, assumptions)
            save_npz(tmp / "landmarks.npz", points=points, confidence=confidence)
            capture["landmarks"] = entry
            if not entry["usable"]:
                notes.append(f"keypoints have {entry['count']} points per frame, a layout we do not know; kept raw")
        if masks and all(m is not None for m in masks):
            save_npz(tmp / "masks.npz", masks=np.stack([m for seg_masks in masks for m in seg_masks]))
            capture["masks"] = {"file": "masks.npz", "provided": True, "exact": False}
        atomic_write_text(tmp / "source_frames.csv", pd.DataFrame(rows, columns=["index", "segment", "source", "entry"]).to_csv(index=False))
        capture["goliath"] = {
            "heads_dir": str(heads_dir),
            "segments_read": present,
            "frames_from": {s.name: s.frames_from for s in read},
            "notes": notes,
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
                notes=notes,
            )
            run.add_output("capture", tmp)
            run.write(tmp / "manifest.json")
    return capture

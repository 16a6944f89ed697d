"""Reading a Goliath studio capture's files: calibration, lights, splits, head poses, and the zipped images and segmentation labels."""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from PIL import Image, UnidentifiedImageError

from uravatar.capture.goliath_studio.assumptions import GOLIATH_STUDIO, STAGE, GoliathStudioAssumptions
from uravatar.capture.goliath_studio.records import Lights
from uravatar.capture.goliath_studio.rig_math import parse_krt
from uravatar.io.errors import StageInputError


def frame_number(name: str, assumptions: GoliathStudioAssumptions = GOLIATH_STUDIO) -> int | None:
    """The frame number of a zip entry name (last run of digits in its stem), or None."""
    match = re.search(assumptions.frame_number_pattern, Path(name).stem)
    return int(match.group(1)) if match else None


def frame_entries(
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


def read_json(path: Path, subject: str, what: str):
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
    content = read_json(path, subject, "the camera calibration")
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


def read_lights(capture_dir: Path, subject: str, assumptions: GoliathStudioAssumptions) -> Lights:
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
    per_frame = read_json(per_frame_path, subject, "the per-frame light patterns")
    meta = read_json(meta_path, subject, "the light pattern metadata")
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
    return Lights(positions=positions, patterns=patterns, per_frame=table)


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
    entries = frame_entries(archive, (".txt",), assumptions)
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


def decode_rgb(data: bytes) -> np.ndarray:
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


def decode_labels(data: bytes) -> np.ndarray:
    """A segmentation entry → its label array (palette PNGs keep their indices, as Pillow
    reads them in the goliath loader)."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            return np.asarray(image)
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise ValueError(f"cannot decode the label map ({exc})") from None

"""Reading a Goliath phone segment's files: zip entries in frame order, decoded frames from rgb.zip or rgb.mov, the container's frame rate, pairing entries with frames, and the warnings the import collects."""

from __future__ import annotations

import re
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from uravatar.capture.goliath_phone.assumptions import GOLIATH_PHONE, LOG, STAGE, GoliathPhoneAssumptions
from uravatar.io.errors import MESSAGE_FORMAT


@dataclass
class Segment:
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


def warn_guess(warnings: list[str], subject: str, problem: str, fix: str) -> None:
    """A checked guess that did not hold but need not stop the import: logged, and kept for
    capture.json in the StageInputError message format."""
    message = MESSAGE_FORMAT.format(stage=STAGE, subject=subject, problem=problem, fix=fix)
    LOG.warning("%s", message)
    warnings.append(message)


def some_names(names: list[str], limit: int = 3) -> str:
    """A short list of names for a message: the first `limit`, then how many more."""
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def id_range(ids: list[int | None]) -> str:
    numbers = sorted(i for i in ids if i is not None)
    unnumbered = len(ids) - len(numbers)
    text = f"numbered {numbers[0]}..{numbers[-1]}" if numbers else "not numbered"
    return text + (f", {unnumbered} without a number" if numbers and unnumbered else "")


def frame_number(name: str, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> int | None:
    """The frame number of a zip entry name (last run of digits in its stem), or None."""
    match = re.search(assumptions.frame_number_pattern, Path(name).stem)
    return int(match.group(1)) if match else None


def zip_entries(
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


def decode_image(data: bytes, name: str) -> np.ndarray:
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


def iter_zip_frames(path: Path, assumptions: GoliathPhoneAssumptions) -> Iterator[tuple[str, np.ndarray]]:
    with zipfile.ZipFile(path) as archive:
        for name in zip_entries(archive, assumptions.image_suffixes, assumptions):
            yield name, _to_rgb8(decode_image(archive.read(name), f"{path}:{name}"))


def iter_video_frames(path: Path) -> Iterator[tuple[str, np.ndarray]]:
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


def video_info(path: Path) -> tuple[float | None, int | None]:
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


def match_entries(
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

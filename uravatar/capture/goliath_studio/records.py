"""What the importer carries between reading, planning and writing: cameras, views, the frame plan, the lights."""

from __future__ import annotations

import zipfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uravatar.capture.goliath_studio.assumptions import MAX_NOTES
from uravatar.geometry.camera import PinholeCamera


@dataclass
class Camera:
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
class View:
    """A camera of a kept frame: zip entry names, and the frame id a borrowed mask is from."""

    camera: int
    image: str
    mask: str
    mask_from: int


@dataclass
class FramePlan:
    frame: int
    pattern: int
    split: str
    views: list[View]


@dataclass
class Lights:
    positions: np.ndarray  # [N, 3] metres
    patterns: list[list[tuple[int, float]]]  # per pattern: (light, intensity)
    per_frame: dict[int, int]  # goliath frame → pattern index


def add_note(notes: list[str], counter: Counter, kind: str, text: str) -> None:
    """Append a per-item note, keeping at most MAX_NOTES of each kind (the rest are counted)."""
    counter[kind] += 1
    if counter[kind] <= MAX_NOTES:
        notes.append(text)

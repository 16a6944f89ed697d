"""Frame selection for a phone scan: sharp, distinct frames spread over the whole sweep.

1. Sharpness of each frame: variance of the Laplacian of its grey image (Pech-Pacheco et al.,
   "Diatom autofocusing in brightfield microscopy: a comparative study", ICPR 2000). The grey
   image (values in [0, 1]) is first resampled so its longer side is
   ``SelectionSettings.sharpness_long_side`` pixels: the Laplacian of the same scene grows
   as the picture is magnified, so without this a 4K and a 720p capture of one scene would
   score very differently and no threshold could serve both.
2. Frames far below the capture's median sharpness are ``blurry`` (motion blur, focus
   hunting) and never selected. The threshold is relative, so it adapts to scene texture.
3. Time is split into ``max_frames`` equal bins and the sharpest usable frame of each bin is
   kept. In an orbit scan the head yaw seen by the camera changes with time, so spanning the
   time range keeps coverage of the yaw range without knowing the pose yet.
4. A bin's candidate is a ``near_duplicate`` (phone held still, frozen or repeated frames)
   when its small grey thumbnail differs from the previously kept frame's by less than
   ``duplicate_threshold``; the next sharpest candidate of the bin is tried instead. The
   difference is taken relative to the thumbnails' grey range where that range is narrow (a
   dark or flat clip), so a head moving in a dim room is not mistaken for a phone held still.

Every frame gets a reason (:data:`REASONS`), selected ones ``sharpest_in_bin``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

REASON_SELECTED = "sharpest_in_bin"
REASON_OUTRANKED = "not_sharpest_in_bin"
REASON_BLURRY = "blurry"
REASON_DUPLICATE = "near_duplicate"
REASON_UNREADABLE = "unreadable"
REASON_SIZE_MISMATCH = "size_mismatch"
REASONS = (
    REASON_SELECTED,
    REASON_OUTRANKED,
    REASON_BLURRY,
    REASON_DUPLICATE,
    REASON_UNREADABLE,
    REASON_SIZE_MISMATCH,
)
NOT_SELECTED = -1  # output index of frames that are not written
UINT8_MAX = 255
LAPLACIAN_KSIZE = 1  # the 3x3 4-neighbour Laplacian, the classic focus measure


@dataclass(frozen=True)
class SelectionSettings:
    """Tunables of frame selection (the stage's CLI fills them; config sets the counts).

    Fields:
        max_frames: 60. Cap on selected frames, and the number of time bins (at most one
            frame per bin). COLMAP and fitting cost grow with it.
        min_frames: 8. Fewer selected frames than this fail the stage: structure from motion
            and the avatar fit need views from many directions.
        sharpness_long_side: 640 px. Longer side of the grey image the Laplacian is taken on
            (see the module docstring: makes sharpness independent of the capture resolution).
            Large enough that motion blur which matters at full resolution survives the
            resampling (3 px of blur in a 1920 px frame is still 1 px here); frames smaller
            than this are upsampled and so score lower, as they hold less detail.
        blur_fraction: 0.3. A frame whose sharpness is below this fraction of the capture's
            median is blurry. Motion blur of a few pixels lowers the Laplacian variance several
            fold, while pose changes in a sharp sweep vary it far less.
        thumbnail_long_side: 64 px. Longer side of the grey thumbnail compared for duplicates;
            small enough that sensor noise averages out.
        duplicate_percentile: 99. Percentile of the per-pixel absolute thumbnail difference
            used as the distance: a high percentile still sees a local change (a blink, the
            mouth opening) that a mean over the frame would dilute.
        duplicate_threshold: 0.02 (about 5 grey levels of 255). Distance below which a
            candidate repeats the previously kept frame.
        duplicate_min_contrast: 0.25. Grey range (1st to 99th percentile) below which two
            thumbnails' difference is scaled up as if they spanned this range: a clip filmed
            at an eighth of the usual exposure (grey range about 0.06 instead of the real
            clips' 0.5-0.75) moves by an eighth of the grey levels. Clips with the usual range
            are compared as they are.
    """

    max_frames: int = 60
    min_frames: int = 8
    sharpness_long_side: int = 640
    blur_fraction: float = 0.3
    thumbnail_long_side: int = 64
    duplicate_percentile: float = 99.0
    duplicate_threshold: float = 0.02
    duplicate_min_contrast: float = 0.25

    def problems(self) -> list[str]:
        """Human-readable reasons these settings cannot work (empty when they can)."""
        found = []
        if self.max_frames < 1:
            found.append(f"max_frames is {self.max_frames}, needs >= 1")
        if self.min_frames < 1:
            found.append(f"min_frames is {self.min_frames}, needs >= 1")
        if self.min_frames > self.max_frames:
            found.append(f"min_frames ({self.min_frames}) exceeds max_frames ({self.max_frames})")
        if not 0.0 <= self.blur_fraction < 1.0:
            found.append(f"blur_fraction is {self.blur_fraction}, needs 0 <= f < 1")
        if self.duplicate_threshold < 0.0:
            found.append(f"duplicate_threshold is {self.duplicate_threshold}, needs >= 0")
        if not 0.0 < self.duplicate_min_contrast <= 1.0:
            found.append(f"duplicate_min_contrast is {self.duplicate_min_contrast}, needs 0 < c <= 1")
        return found


@dataclass(frozen=True)
class FrameStats:
    """Measurements of one source frame.

    Fields:
        index: source frame index.
        timestamp_s: seconds (NaN when unknown: bins then use frame order).
        sharpness: variance of the Laplacian (see the module docstring); NaN if unreadable.
        thumbnail: float32 grey thumbnail for duplicate checks; None if unreadable.
        problem: a reason code when the frame cannot be used (``unreadable``,
            ``size_mismatch``), else "".
    """

    index: int
    timestamp_s: float
    sharpness: float
    thumbnail: np.ndarray | None
    problem: str = ""


@dataclass(frozen=True)
class FrameDecision:
    """Whether a frame was selected, and why (or why not).

    Fields:
        index: source frame index.
        selected: written to the stage outputs.
        reason: one of :data:`REASONS`.
        time_bin: the time bin of the frame (0..max_frames-1).
        output: output index k of selected frames, :data:`NOT_SELECTED` otherwise.
    """

    index: int
    selected: bool
    reason: str
    time_bin: int
    output: int = NOT_SELECTED


def grey_image(srgb: np.ndarray) -> np.ndarray:
    """uint8 RGB [H, W, 3] (or grey [H, W]) -> float32 grey [H, W] in [0, 1]."""
    image = np.asarray(srgb)
    if image.ndim == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image[:, :, :3]), cv2.COLOR_RGB2GRAY)
    return image.astype(np.float32) / UINT8_MAX


def resample_long_side(image: np.ndarray, long_side: int) -> np.ndarray:
    """Resize [H, W] so max(H, W) == ``long_side`` keeping the aspect ratio (area filter
    when shrinking, so no aliasing adds false detail)."""
    height, width = image.shape[:2]
    scale = long_side / max(height, width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    interpolation = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    return cv2.resize(image, size, interpolation=interpolation)


def laplacian_sharpness(grey: np.ndarray, long_side: int) -> float:
    """Variance of the Laplacian of ``grey`` [H, W] in [0, 1] after resampling to ``long_side``."""
    resized = resample_long_side(np.asarray(grey, dtype=np.float32), long_side)
    return float(cv2.Laplacian(resized, cv2.CV_32F, ksize=LAPLACIAN_KSIZE).astype(np.float64).var())


def thumbnail(grey: np.ndarray, long_side: int) -> np.ndarray:
    """float32 grey thumbnail whose longer side is ``long_side``."""
    return resample_long_side(np.asarray(grey, dtype=np.float32), long_side)


def grey_range(image: np.ndarray) -> float:
    """1st to 99th percentile of a grey image's values."""
    low, high = np.percentile(image, (1.0, 99.0))
    return float(high - low)


def thumbnail_distance(a: np.ndarray, b: np.ndarray, percentile: float, min_contrast: float = 0.0) -> float:
    """``percentile`` of |a - b| over the pixels of two thumbnails of one size, divided by
    their grey range / ``min_contrast`` where the wider of the two ranges is below ``min_contrast``."""
    distance = float(np.percentile(np.abs(a.astype(np.float32) - b.astype(np.float32)), percentile))
    contrast = max(grey_range(a), grey_range(b))
    if min_contrast > 0.0 and contrast < min_contrast:
        distance *= min_contrast / max(contrast, 1e-3)
    return distance


def measure_frame(
    index: int, timestamp_s: float, srgb: np.ndarray, settings: SelectionSettings
) -> FrameStats:
    """Sharpness and duplicate thumbnail of one readable frame."""
    grey = grey_image(srgb)
    return FrameStats(
        index=index,
        timestamp_s=timestamp_s,
        sharpness=laplacian_sharpness(grey, settings.sharpness_long_side),
        thumbnail=thumbnail(grey, settings.thumbnail_long_side),
    )


def unusable_frame(index: int, timestamp_s: float, problem: str) -> FrameStats:
    """Stats of a frame that cannot be used (``problem`` is a reason code)."""
    return FrameStats(
        index=index, timestamp_s=timestamp_s, sharpness=math.nan, thumbnail=None, problem=problem
    )


def time_bins(times: Sequence[float], n_bins: int) -> np.ndarray:
    """Bin of each time when [first, last] is split into ``n_bins`` equal bins: int [N].

    The last time falls in the last bin; a single instant gives bin 0 for all.
    """
    values = np.asarray(times, dtype=np.float64)
    if values.size == 0:
        return np.zeros(0, dtype=np.int64)
    start, end = float(values.min()), float(values.max())
    if end <= start:
        return np.zeros(values.size, dtype=np.int64)
    bins = np.floor((values - start) / (end - start) * n_bins).astype(np.int64)
    return np.clip(bins, 0, n_bins - 1)


def _bin_times(stats: Sequence[FrameStats]) -> np.ndarray:
    times = np.array([s.timestamp_s for s in stats], dtype=np.float64)
    if times.size and np.all(np.isfinite(times)):
        return times
    return np.array([s.index for s in stats], dtype=np.float64)  # no clock: frame order


def blur_threshold(stats: Sequence[FrameStats], settings: SelectionSettings) -> float:
    """Sharpness below which a frame is blurry: ``blur_fraction`` x median of usable frames."""
    values = [s.sharpness for s in stats if not s.problem]
    return settings.blur_fraction * float(np.median(values)) if values else math.inf


def select_frames(stats: Sequence[FrameStats], settings: SelectionSettings) -> list[FrameDecision]:
    """Decide every frame (see the module docstring); returns decisions in ``stats`` order.

    ``stats`` must be in time order. Output indices k count selected frames in time order.
    """
    bins = time_bins(_bin_times(stats), settings.max_frames)
    threshold = blur_threshold(stats, settings)
    reasons: dict[int, str] = {}
    candidates: dict[int, list[int]] = {}
    for position, frame in enumerate(stats):
        if frame.problem:
            reasons[position] = frame.problem
        elif frame.sharpness < threshold:
            reasons[position] = REASON_BLURRY
        else:
            candidates.setdefault(int(bins[position]), []).append(position)

    def distance(a: int, b: int) -> float:
        return thumbnail_distance(
            stats[a].thumbnail,
            stats[b].thumbnail,
            settings.duplicate_percentile,
            settings.duplicate_min_contrast,
        )

    last_kept: int | None = None
    for time_bin in sorted(candidates):
        ranked = sorted(candidates[time_bin], key=lambda p: (-stats[p].sharpness, stats[p].index))
        kept: int | None = None
        for position in ranked:
            if kept is None:
                if last_kept is not None and distance(position, last_kept) < settings.duplicate_threshold:
                    reasons[position] = REASON_DUPLICATE
                    continue
                kept = last_kept = position
                reasons[position] = REASON_SELECTED
            else:
                duplicate = distance(position, kept) < settings.duplicate_threshold
                reasons[position] = REASON_DUPLICATE if duplicate else REASON_OUTRANKED

    decisions = []
    output = 0
    for position, frame in enumerate(stats):
        selected = reasons[position] == REASON_SELECTED
        decisions.append(
            FrameDecision(
                index=frame.index,
                selected=selected,
                reason=reasons[position],
                time_bin=int(bins[position]),
                output=output if selected else NOT_SELECTED,
            )
        )
        output += int(selected)
    return decisions


def reason_counts(decisions: Sequence[FrameDecision]) -> dict[str, int]:
    """Number of frames per reason (only reasons that occur)."""
    counts: dict[str, int] = {}
    for decision in decisions:
        counts[decision.reason] = counts.get(decision.reason, 0) + 1
    return dict(sorted(counts.items()))

"""A segment's frame rate: from timestamp files, rgb.mov's container, or the assumed default, checked against each other."""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from uravatar.capture.goliath_phone.archive import video_info, warn_guess, zip_entries
from uravatar.capture.goliath_phone.assumptions import GoliathPhoneAssumptions
from uravatar.capture.goliath_phone.calib import numbers_in


def _parse_timestamps(text: str) -> np.ndarray:
    """Frame times: the last number of each line with numbers (one line of many: all of them)."""
    rows = [numbers_in(line) for line in text.replace(",", " ").splitlines()]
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
            for name in zip_entries(archive, suffixes, assumptions):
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


def segment_fps(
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
        fps, _ = video_info(video_path)
        if fps is not None:
            return fps, {"fps": fps, "source": assumptions.rgb_video, "checked": True}
    for where, text in _timestamp_sources(folder, assumptions):
        times = _parse_timestamps(text)
        if times.size != count:
            warn_guess(
                warnings,
                subject,
                f"segment {name}: {where} has {times.size} frame times for the {count} frames of {source}; not used for the frame rate",
                f"give one time per {source} frame in {where}, or remove it",
            )
            continue
        fps, unit = _fps_from_timestamps(times, assumptions)
        if fps is None:
            warn_guess(
                warnings,
                subject,
                f"segment {name}: {where}: {unit}; not used for the frame rate",
                f"check {folder / where.split(':')[0]}",
            )
            continue
        return fps, {"fps": fps, "source": where, "unit": unit, "checked": True}
    if video_path.is_file():
        fps, video_frames = video_info(video_path)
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
                warn_guess(
                    warnings,
                    subject,
                    f"segment {name}: frames come from {source} ({count} frames) but the frame rate {fps:g} fps from {assumptions.rgb_video}, which has {seen}; the rate may not be that of {source}'s frames{hint}",
                    f"check the frame rate of {folder / source} (capture.json fps; goliath.fps records its source), or put one time per frame in a {assumptions.timestamp_word}s.txt beside it",
                )
            return fps, record
    warn_guess(
        warnings,
        subject,
        f"segment {name}: no frame rate for the {count} frames of {source} (none from {assumptions.rgb_video}, no {assumptions.timestamp_word}s file); {assumptions.default_fps:g} fps assumed",
        f"put one time per frame in {folder / (assumptions.timestamp_word + 's.txt')}, or set GoliathPhoneAssumptions.default_fps",
    )
    return None, {"fps": None, "source": "default", "checked": False}

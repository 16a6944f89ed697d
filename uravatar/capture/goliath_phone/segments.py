"""One segment of a Goliath phone capture → frames, keypoints and masks on disk and in memory."""

from __future__ import annotations

import zipfile
from pathlib import Path

import cv2
import numpy as np

from uravatar.capture.goliath_phone.archive import (
    Segment,
    decode_image,
    frame_number,
    id_range,
    iter_video_frames,
    iter_zip_frames,
    match_entries,
    some_names,
    warn_guess,
    zip_entries,
)
from uravatar.capture.goliath_phone.assumptions import FRAME_NAME, STAGE, GoliathPhoneAssumptions
from uravatar.capture.goliath_phone.frame_rate import segment_fps
from uravatar.capture.goliath_phone.keypoints import keypoint_suffixes, parse_keypoints
from uravatar.capture.goliath_phone.masks import classify_segmentation, mask_from_image, named_visualization
from uravatar.io.errors import StageInputError
from uravatar.io.images import write_png


def heads_folder(heads_dir: Path, assumptions: GoliathPhoneAssumptions) -> Path:
    nested = heads_dir / assumptions.heads_folder
    return nested if nested.is_dir() else heads_dir


def write_segment_frames(
    folder: Path,
    name: str,
    out_frames: Path,
    first_index: int,
    size: tuple[int, int] | None,
    subject: str,
    assumptions: GoliathPhoneAssumptions,
    warnings: list[str],
) -> tuple[Segment, tuple[int, int]]:
    """Stream one segment's frames to `out_frames/{i:06d}.png` from `first_index` on; returns
    the segment record and the frame size (height, width), which must equal `size` if given."""
    zip_path, video_path = folder / assumptions.rgb_zip, folder / assumptions.rgb_video
    if zip_path.is_file():
        frames, source = iter_zip_frames(zip_path, assumptions), assumptions.rgb_zip
    else:
        frames, source = iter_video_frames(video_path), assumptions.rgb_video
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
        fps, fps_record = segment_fps(folder, name, source, frame_ids, subject, assumptions, warnings)
    except (zipfile.BadZipFile, OSError) as exc:
        raise StageInputError(
            STAGE,
            subject,
            f"cannot read the frame times of segment {name} ({exc})",
            f"check {folder}; re-extract the capture",
        ) from exc
    return Segment(name, folder, keys, frame_ids, source, fps, fps_record), size


def segment_keypoints(
    seg: Segment, subject: str, assumptions: GoliathPhoneAssumptions, warnings: list[str]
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
            entries = zip_entries(archive, None, assumptions)
            names = [n for n in entries if Path(n).suffix.lower() in understood]
            unknown = [n for n in entries if Path(n).suffix.lower() not in understood]
            if unknown:
                suffixes = sorted({Path(n).suffix.lower() or "(none)" for n in unknown})
                found = f"{path} has {len(unknown)} entries with suffixes we do not read ({', '.join(suffixes)}: {some_names(unknown)})"
                covered = (len(names) == 1 and frames > 1) or (
                    bool(names) and match_entries(seg.frame_keys, names, assumptions) is not None
                )
                if not covered:
                    raw = ", ".join(assumptions.keypoint_raw_suffixes)
                    raise StageInputError(
                        STAGE,
                        subject,
                        f"{found}; its {len(names)} readable entries do not cover the {frames} frames of segment {seg.name}; we read {', '.join(understood)} ({raw}: raw {assumptions.keypoint_dtype} (x, y, confidence) triples)",
                        f"convert the entries to one of {', '.join(understood)}; if they are raw {assumptions.keypoint_dtype} (x, y, confidence) triples, add {', '.join(s for s in suffixes if s != '(none)') or 'their suffix'} to GoliathPhoneAssumptions.keypoint_raw_suffixes; or remove {path.name} to have landmarks detected",
                    )
                warn_guess(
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
            matched = match_entries(seg.frame_keys, names, assumptions)
            if matched is None:
                return None, f"{seg.name}: {len(names)} keypoint entries do not match {frames} frames"
            points = [parse_keypoints(archive.read(n), n, assumptions) for n in matched]
    except (ValueError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        return None, f"{seg.name}: {assumptions.keypoints_zip} unreadable ({exc})"
    counts = {p.shape[0] for p in points}
    if len(counts) != 1:
        return None, f"{seg.name}: keypoint counts differ between frames ({sorted(counts)})"
    return np.stack(points), ""


def _sorted_segmentations(
    path: Path, width: int, height: int, assumptions: GoliathPhoneAssumptions
) -> tuple[dict[str, np.ndarray], list[str], list[str], list[str]]:
    """segmentations_fgbg.zip's PNGs sorted by name and content: (masks by entry name,
    visualizations by name, visualizations by content, entries that are neither, with why)."""
    masks: dict[str, np.ndarray] = {}
    named_vis, content_vis, unclear = [], [], []
    with zipfile.ZipFile(path) as archive:
        for name in zip_entries(archive, assumptions.mask_suffixes, assumptions):
            if named_visualization(name, assumptions):
                named_vis.append(name)
                continue
            image = decode_image(archive.read(name), f"{path}:{name}")
            kind, why = classify_segmentation(image, assumptions)
            if kind == "mask":
                masks[name] = mask_from_image(image, width, height, assumptions)
            elif kind == "visualization":
                content_vis.append(name)
            else:
                unclear.append(f"{name} ({why})")
    return masks, named_vis, content_vis, unclear


def _masks_by_frame_number(
    masks: dict[str, np.ndarray], assumptions: GoliathPhoneAssumptions
) -> tuple[dict[int, str], set[int]]:
    """Frame number → mask entry, and the numbers more than one mask claims."""
    by_id: dict[int, str] = {}
    repeated = set()
    for name in masks:
        number = frame_number(name, assumptions)
        if number is not None and number in by_id:
            repeated.add(number)
        elif number is not None:
            by_id[number] = name
    return by_id, repeated


def _warn_visualizations(
    seg: Segment,
    path: Path,
    named_vis: list[str],
    content_vis: list[str],
    mask_count: int,
    subject: str,
    warnings: list[str],
) -> None:
    visualizations = named_vis + content_vis
    how = ", ".join(
        t
        for t in (
            f"{len(named_vis)} by name" if named_vis else "",
            f"{len(content_vis)} by content (colour overlays)" if content_vis else "",
        )
        if t
    )
    warn_guess(
        warnings,
        subject,
        f"segment {seg.name}: skipped {len(visualizations)} visualization PNGs of {path.name} ({how}: {some_names(visualizations)}); {mask_count} PNGs read as masks",
        "nothing, if these are visualizations; if they are masks, store them as grey PNGs",
    )


def segment_masks(
    seg: Segment,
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
    try:
        masks, named_vis, content_vis, unclear = _sorted_segmentations(path, width, height, assumptions)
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
        _warn_visualizations(seg, path, named_vis, content_vis, len(masks), subject, warnings)
    by_id, repeated = _masks_by_frame_number(masks, assumptions)
    unpaired = [
        key
        for key, number in zip(seg.frame_keys, seg.frame_ids)
        if number is None or number not in by_id or number in repeated
    ]
    if unpaired:
        found = [
            f"{len(masks)} masks ({id_range([frame_number(n, assumptions) for n in masks])})",
            f"{len(visualizations)} visualizations",
            f"{len(unclear)} PNGs neither ({some_names(unclear, 2)})" if unclear else "",
            f"for {len(seg.frame_keys)} frames of {seg.frames_from} ({id_range(seg.frame_ids)})",
        ]
        problem = f"segment {seg.name}: cannot pair {path.name} with the frames by frame number: {', '.join(t for t in found if t)}; {len(unpaired)} frames have no mask of their number ({some_names(unpaired)})"
        if repeated:
            problem += f"; frame numbers with more than one mask: {sorted(repeated)[:5]}"
        warn_guess(
            warnings,
            subject,
            problem + "; no masks provided (they are computed instead)",
            f"name each mask by its frame's number in {seg.frames_from} ({{frame:06d}}.png), give visualizations a name with 'vis', or remove {path.name}",
        )
        return None, f"{seg.name}: masks left out, they do not pair with the frames", record
    if unclear:
        warn_guess(
            warnings,
            subject,
            f"segment {seg.name}: skipped {len(unclear)} PNGs of {path.name} that are neither clearly masks nor visualizations ({some_names(unclear, 2)}); the masks cover every frame",
            "nothing, if they are not masks; else store masks as grey PNGs",
        )
    extra = len(masks) - len(seg.frame_keys)
    record["paired_by"] = "frame number"
    return (
        [masks[by_id[number]] for number in seg.frame_ids],
        (f"{seg.name}: {extra} masks for frames not in {seg.frames_from} left out" if extra > 0 else ""),
        record,
    )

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

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from uravatar.capture.goliath_phone.archive import warn_guess
from uravatar.capture.goliath_phone.assumptions import (
    DEFAULT_SEGMENTS,
    GOLIATH_PHONE,
    SOURCE,
    STAGE,
    GoliathPhoneAssumptions,
)
from uravatar.capture.goliath_phone.calib import parse_calib
from uravatar.capture.goliath_phone.keypoints import keypoints_to_bundle
from uravatar.capture.goliath_phone.segments import (
    heads_folder,
    segment_keypoints,
    segment_masks,
    write_segment_frames,
)
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_directory, atomic_write_json, atomic_write_text
from uravatar.io.capture_format import CAPTURE_FORMAT, CAPTURE_VERSION
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import StageRun


def _has_frames(folder: Path, assumptions: GoliathPhoneAssumptions) -> bool:
    return (folder / assumptions.rgb_zip).is_file() or (folder / assumptions.rgb_video).is_file()


@dataclass
class _Import:
    """What every part of one import shares: the subject, the layout assumptions, and the notes
    and warnings capture.json will carry."""

    subject: str
    assumptions: GoliathPhoneAssumptions
    notes: list[str]
    warnings: list[str]


def _segment_intrinsics(seg, width: int, height: int, job: _Import) -> dict | None:
    """A segment's calib.txt parsed for the frames' size (None: not parseable), with a note or a
    warning where the guess about which size it describes is not certain."""
    subject, assumptions, notes, warnings = job.subject, job.assumptions, job.notes, job.warnings
    calib_path = seg.folder / assumptions.calib
    parsed = parse_calib(calib_path.read_text(errors="replace"), width, height, assumptions)
    if parsed is None:
        notes.append(f"{seg.name}: {assumptions.calib} not parseable")
    elif parsed["problem"]:
        warn_guess(
            warnings,
            subject,
            f"segment {seg.name}: {parsed['problem']}; intrinsics marked implausible (not used)",
            f"leave only the size the intrinsics are for in {calib_path}, or label it (rgb: W H)",
        )
    elif len(parsed["calib_sizes"]) > 1:
        notes.append(
            f"{seg.name}: {assumptions.calib} intrinsics taken as for {parsed['calib_size_from']}, rescaled to the {width}x{height} frames"
        )
    return parsed


def _capture_fps(read: list, job: _Import) -> tuple[float, str]:
    """The capture's frame rate (the first segment that knows one, else the default) and where it
    came from; warns where segments disagree."""
    subject, assumptions, warnings = job.subject, job.assumptions, job.warnings
    known = [s for s in read if s.fps]
    fps = known[0].fps if known else assumptions.default_fps
    fps_source = f"{known[0].name}: {known[0].fps_record['source']}" if known else "default"
    differing = [
        f"{s.name} {s.fps:g} fps ({s.fps_record['source']})" for s in known if abs(s.fps - fps) > 0.01 * fps
    ]
    if differing:
        warn_guess(
            warnings,
            subject,
            f"segments disagree on the frame rate: {fps:g} fps taken from {fps_source}, but {', '.join(differing)}",
            "import segments of one frame rate together (--segments)",
        )
    return fps, fps_source


def _write_landmarks(tmp: Path, keypoints: list, width: int, height: int, job: _Import) -> dict | None:
    """landmarks.npz from every segment's keypoints where all have them in one point count;
    returns capture.json's landmarks entry (None: no landmarks provided)."""
    subject, assumptions, notes, warnings = job.subject, job.assumptions, job.notes, job.warnings
    kp_counts = {k.shape[1] for k in keypoints if k is not None}
    if len(kp_counts) > 1:
        notes.append(f"keypoint counts differ between segments ({sorted(kp_counts)}); no landmarks provided")
    if keypoints and all(k is not None for k in keypoints) and len(kp_counts) == 1:
        points, confidence, entry = keypoints_to_bundle(np.concatenate(keypoints), width, height, assumptions)
        save_npz(tmp / "landmarks.npz", points=points, confidence=confidence)
        check = entry.get("layout_check")
        if check is not None and not check["passed"]:
            rates = ", ".join(f"{k} {v:.0%}" for k, v in check["pass_rates"].items())
            swapped = (
                "; points 68 and 69 sit in each other's eyes (the irises in the other order, as in OpenPose's face-70?)"
                if check["irises_swapped"]
                else ""
            )
            warn_guess(
                warnings,
                subject,
                f"keypoints have 70 points per frame but do not look like iBUG-68 + irises: {', '.join(check['failed'])} (share of the {check['frames_checked']} frames with all points valid passing: {rates or 'none'}, needed {assumptions.keypoint_layout_min_pass:.0%}){swapped}; kept raw as {assumptions.unknown_layout}",
                "check the keypoint layout of keypoints_2d.zip; if it is another 70-point layout, convert it to uravatar-70 (iBUG-68, then the subject's left and right iris centres)",
            )
        if not entry["usable"]:
            notes.append(
                f"keypoints have {entry['count']} points per frame, a layout we do not know; kept raw"
            )
        return entry
    return None


@dataclass
class _Annotations:
    """Every read segment's keypoints, masks, intrinsics and rows, in output order."""

    keypoints: list = field(default_factory=list)
    masks: list = field(default_factory=list)
    segments: list[dict] = field(default_factory=list)
    rows: list[dict] = field(default_factory=list)
    intrinsics: dict = field(default_factory=dict)
    mask_records: dict = field(default_factory=dict)
    frames: int = 0


def _present_segments(root: Path, segments: tuple[str, ...], job: _Import) -> list[str]:
    """The asked-for segments that have frames (the others noted); none is a ``StageInputError``."""
    assumptions = job.assumptions
    present = [name for name in segments if _has_frames(root / name, assumptions)]
    job.notes.extend(
        f"{name}: skipped, no {assumptions.rgb_zip} or {assumptions.rgb_video}"
        for name in segments
        if name not in present
    )
    if not present:
        found = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise StageInputError(
            STAGE,
            job.subject,
            f"none of the segments {list(segments)} has frames under {root} (folders there: {found})",
            f"expected segment folders such as {list(assumptions.known_segments)} each with {assumptions.rgb_zip} or {assumptions.rgb_video}",
        )
    return present


def _annotations(read: list, width: int, height: int, job: _Import) -> _Annotations:
    """Keypoints, masks and intrinsics of every read segment, checked against the frames' size."""
    out = _Annotations()
    start = 0
    for seg in read:
        kp, note = segment_keypoints(seg, job.subject, job.assumptions, job.warnings)
        out.keypoints.append(kp)
        job.notes.extend([note] if note else [])
        mk, note, record = segment_masks(seg, width, height, job.subject, job.assumptions, job.warnings)
        out.masks.append(mk)
        job.notes.extend([note] if note else [])
        if record is not None:
            out.mask_records[seg.name] = record
        if (seg.folder / job.assumptions.calib).is_file():
            out.intrinsics[seg.name] = _segment_intrinsics(seg, width, height, job)
        count = len(seg.frame_keys)
        out.segments.append({"name": seg.name, "start": start, "end": start + count - 1})
        out.rows.extend(
            {"index": start + i, "segment": seg.name, "source": seg.frames_from, "entry": key}
            for i, key in enumerate(seg.frame_keys)
        )
        start += count
    out.frames = start
    return out


def _record(
    run: StageRun,
    tmp: Path,
    capture: dict,
    segments_out: list[dict],
    frames: int,
    fps_source: str,
    job: _Import,
) -> None:
    """The import's figures and the manifest inside the bundle."""
    run.figures.update(
        frames=frames,
        segments={seg["name"]: seg["end"] - seg["start"] + 1 for seg in segments_out},
        landmarks=capture.get("landmarks", {}).get("layout"),
        masks="masks" in capture,
        intrinsics="provided_intrinsics" in capture,
        fps_source=fps_source,
        notes=job.notes,
        warnings=job.warnings,
    )
    run.add_output("capture", tmp)
    run.write(tmp / "manifest.json")


def _capture_header(subject: str) -> dict:
    """capture.json's first fields: the bundle format and what kind of capture it holds."""
    return {
        "format": CAPTURE_FORMAT,
        "version": CAPTURE_VERSION,
        "subject": subject,
        "source": SOURCE,
        "kind": "phone_frames",
        "frames": "frames",
    }


def _goliath_record(
    heads_dir: Path, present: list[str], read: list, fps_source: str, mask_records: dict, job: _Import
) -> dict:
    """capture.json's ``goliath`` entry: where the frames, frame rate and masks came from, what
    was left out and which layout guesses did not hold."""
    return {
        "heads_dir": str(heads_dir),
        "segments_read": present,
        "frames_from": {s.name: s.frames_from for s in read},
        "fps": {"source": fps_source, "segments": {s.name: s.fps_record for s in read}},
        "segmentations": mask_records,
        "notes": job.notes,
        "warnings": job.warnings,
        "assumptions": asdict(job.assumptions),
    }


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
    root = heads_folder(heads_dir, assumptions)
    notes: list[str] = []
    warnings: list[str] = []
    job = _Import(subject, assumptions, notes, warnings)
    present = _present_segments(root, segments, job)

    capture = _capture_header(subject)
    with atomic_directory(out_bundle_dir) as tmp:
        read, size, start = [], None, 0
        for name in present:
            seg, size = write_segment_frames(
                root / name, name, tmp / "frames", start, size, subject, assumptions, warnings
            )
            read.append(seg)
            start += len(seg.frame_keys)
        height, width = size

        ann = _annotations(read, width, height, job)
        keypoints, masks, segments_out, rows = ann.keypoints, ann.masks, ann.segments, ann.rows
        intrinsics, mask_records, start = ann.intrinsics, ann.mask_records, ann.frames

        fps, fps_source = _capture_fps(read, job)
        capture.update(
            fps=float(fps), frame_count=start, width=int(width), height=int(height), segments=segments_out
        )
        parsed_intrinsics = [v for v in intrinsics.values() if v is not None]
        if parsed_intrinsics:
            capture["provided_intrinsics"] = {**parsed_intrinsics[0], "segments": intrinsics}

        landmarks = _write_landmarks(tmp, keypoints, width, height, job)
        if landmarks is not None:
            capture["landmarks"] = landmarks
        if masks and all(m is not None for m in masks):
            save_npz(tmp / "masks.npz", masks=np.stack([m for seg_masks in masks for m in seg_masks]))
            capture["masks"] = {"file": "masks.npz", "provided": True, "exact": False}
        atomic_write_text(
            tmp / "source_frames.csv",
            pd.DataFrame(rows, columns=["index", "segment", "source", "entry"]).to_csv(index=False),
        )
        capture["goliath"] = _goliath_record(heads_dir, present, read, fps_source, mask_records, job)
        atomic_write_json(tmp / "capture.json", capture)
        if run is not None:
            _record(run, tmp, capture, segments_out, start, fps_source, job)
    return capture

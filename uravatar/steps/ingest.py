"""Step 00_ingest: decode a phone capture, select sharp distinct frames over the sweep.

    python -m uravatar.steps.ingest --subject S --source-kind video --source scan.mp4 \
        --max-frames 60 --min-frames 8 --out results/subjects/S/00_ingest --threads 2

Source kinds: synthetic / bundle (a capture-bundle folder), video (a file), frames (PNG/JPEG
folder), dng (raw stills folder), exr (EXR/HDR folder). Writes <out>/frames/{k:05d}.png,
<out>/linear/{k:05d}.exr, <out>/frames.csv, <out>/capture.json, provided_landmarks.npz /
provided_masks.npz for bundles that carry them, and <out>/manifest.json; the folder appears
atomically and only when the capture is usable (see docs/phone_stages.md).
"""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

import cv2

from uravatar.capture.capture_check import CheckSettings, CropSettings
from uravatar.capture.ingest import (
    STAGE,
    analyse_capture,
    check_settings,
    needs_assessment,
    require_usable,
    select_capture,
    subset_annotations,
    upright_capture,
)
from uravatar.capture.ingest_frames import FRAMES_CSV
from uravatar.capture.ingest_sources import SOURCE_KINDS, open_capture
from uravatar.capture.ingest_writer import CAPTURE_JSON, FRAMES_DIR, LINEAR_DIR, write_ingest
from uravatar.capture.selection import SelectionSettings
from uravatar.io.atomic import atomic_directory
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import base_parser, run_cli, start

DEFAULTS = {f.name: f.default for f in fields(SelectionSettings)}


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--source-kind", required=True, choices=SOURCE_KINDS)
    parser.add_argument(
        "--source", type=Path, required=True, help="bundle folder, video file or stills folder"
    )
    parser.add_argument(
        "--max-frames",
        required=True,
        type=int,
        help="cap on selected frames (= time bins)",
    )
    parser.add_argument(
        "--min-frames",
        required=True,
        type=int,
        help="fewer usable frames fail the stage",
    )
    parser.add_argument(
        "--fps",
        type=float,
        default=None,
        help="frame rate of a stills folder (sets timestamps); videos and bundles carry their own",
    )
    parser.add_argument(
        "--blur-fraction",
        type=float,
        default=DEFAULTS["blur_fraction"],
        help="blurry below this fraction of the median sharpness",
    )
    parser.add_argument(
        "--duplicate-threshold",
        type=float,
        default=DEFAULTS["duplicate_threshold"],
        help="thumbnail distance below which a frame repeats the last kept one",
    )
    parser.add_argument(
        "--working-pixels",
        required=True,
        type=int,
        help="pixel budget of the face-centred crop of a plain capture (the preset's phone_width x phone_height)",
    )
    parser.add_argument(
        "--no-check", action="store_true", help="skip the capture checks and the face crop of a plain capture"
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)
    cv2.setNumThreads(max(1, args.threads))
    settings = SelectionSettings(
        max_frames=args.max_frames,
        min_frames=args.min_frames,
        blur_fraction=args.blur_fraction,
        duplicate_threshold=args.duplicate_threshold,
    )
    check_settings(args.subject, settings)
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "source_kind": args.source_kind,
            "source": str(args.source),
            "fps": args.fps,
            "selection": settings,
        },
    )

    # Everything that can reject the input happens before the output folder exists.
    capture = open_capture(args.subject, args.source_kind, args.source, fps=args.fps)
    analysis = analyse_capture(capture, settings)
    decisions = select_capture(capture, analysis, settings)
    subsets = subset_annotations(capture, analysis, decisions)
    run.add_input("source", args.source)
    assessment = None
    if needs_assessment(capture) and not args.no_check:
        capture, analysis, assessment = upright_capture(
            capture, analysis, decisions, CheckSettings(), CropSettings(working_pixels=args.working_pixels)
        )
        run.params.update(checks=CheckSettings(), crop=CropSettings(working_pixels=args.working_pixels))
        for c in assessment.checks:
            log.info("check %s: %s%s", c.name, c.message, "" if c.passed else " FAILED")
        require_usable(capture, assessment)

    with atomic_directory(args.out) as tmp:
        record = write_ingest(tmp, capture, analysis, decisions, subsets, settings, assessment)
        run.figures.update(
            source_frames=record["source_frame_count"],
            selected=record["selected_count"],
            rotation_deg=record["rotation_deg"],
            codec=record["codec"],
            reasons=record["reasons"],
            crop=record["crop"],
            checks={c.name: c.value for c in assessment.checks} if assessment is not None else None,
        )
        for name in (FRAMES_DIR, LINEAR_DIR, FRAMES_CSV, CAPTURE_JSON):
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d of %d frames (%s, %s, %dx%d, rotation %d)",
        args.out,
        record["selected_count"],
        record["source_frame_count"],
        record["codec"],
        f"{record['fps']:.3f} fps" if record["fps"] else "no fps",
        record["width"],
        record["height"],
        record["rotation_deg"],
    )


if __name__ == "__main__":
    run_cli(main)

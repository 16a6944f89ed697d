"""Step: import a Goliath relightable head capture (`m--…--Head/`) as a studio capture bundle.

    python -m uravatar.steps.import_goliath_studio --subject S \
        --capture /data/m--…--Head --out results/imports/S/studio \
        [--cameras 16] [--frames 300] [--max-size 1024] [--split train] [--sensor-size 4096x2668]

Writes <out>/capture/ (images/, masks/, calibration.json, lights.json, landmarks.npz,
head_pose.npz, views.npz, source_frames.csv, capture.json; docs/studio_capture.md),
<out>/contact_sheet.png and <out>/manifest.json, whose figures count every skipped asset; the
folder appears atomically. The layout assumptions are in
uravatar.capture.goliath_studio.GOLIATH_STUDIO.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2

from uravatar.capture.goliath_studio import GOLIATH_STUDIO, STAGE, StudioImportSettings, import_goliath_studio
from uravatar.io.manifest import StageRun
from uravatar.steps._common import base_parser, run_cli, start


def _size(text: str) -> tuple[int, int]:
    try:
        long_side, short_side = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LONGxSHORT, e.g. 4096x2668, got {text!r}") from None
    return long_side, short_side


def _splits(text: str) -> tuple[str, ...]:
    return tuple(s for s in text.split(",") if s)


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--capture", type=Path, required=True, help="the Goliath m--…--Head folder")
    parser.add_argument(
        "--out", type=Path, required=True, help="the folder to write (<out>/capture is the bundle)"
    )
    parser.add_argument(
        "--cameras", type=int, default=None, help="keep this many cameras, spread over the rig (default: all)"
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="keep this many frames, spread over the capture (default: all)",
    )
    parser.add_argument(
        "--max-size",
        type=int,
        default=None,
        help="downscale images so the long side is at most this (default: as released)",
    )
    parser.add_argument(
        "--split",
        type=_splits,
        default=None,
        help="comma-separated frame_splits_list.csv splits to keep (default: all frames)",
    )
    parser.add_argument(
        "--sensor-size",
        type=_size,
        default=GOLIATH_STUDIO.sensor_size,
        help="sensor size the calibration's K is for, LONGxSHORT (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    log = start(args, STAGE)
    cv2.setNumThreads(max(1, args.threads))
    settings = StudioImportSettings(
        cameras=args.cameras, frames=args.frames, max_size=args.max_size, splits=args.split
    )
    assumptions = replace(GOLIATH_STUDIO, sensor_size=tuple(args.sensor_size))
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={"capture": args.capture, "settings": settings, "assumptions": assumptions},
    )
    capture = import_goliath_studio(args.capture, args.out, args.subject, settings, assumptions, run=run)
    for note in capture["goliath"]["notes"]:
        log.warning("%s", note)
    counts = {k: v for k, v in capture["goliath"]["counts"].items() if v}
    log.info(
        "wrote %s: %d cameras x %d frames (%s)",
        args.out,
        capture["views"],
        capture["frames"],
        ", ".join(f"{k} {v}" for k, v in counts.items()),
    )


if __name__ == "__main__":
    run_cli(main)

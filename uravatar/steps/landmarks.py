"""Step 01_landmarks: 2D face landmarks (uravatar-70) and a person mask per ingested frame.

    python -m uravatar.steps.landmarks --subject S --ingest results/subjects/S/00_ingest \
        --min-frames 20 --out results/subjects/S/01_landmarks --threads 2

Uses the capture's provided landmarks/masks when 00_ingest carried them over, MediaPipe Face
Mesh / Selfie Segmentation otherwise. Writes <out>/landmarks.npz, <out>/masks/{k:05d}.png,
<out>/landmarks.csv, <out>/overlay.png and <out>/manifest.json (docs/phone_stages.md); the
folder appears atomically. Fewer than --min-frames frames with a face: exit status 2, nothing
written.
"""

from __future__ import annotations

from pathlib import Path

import cv2
from tqdm import tqdm

from uravatar.capture import landmarks as lm
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_directory, atomic_write_text
from uravatar.io.images import contact_sheet, write_png
from uravatar.io.manifest import StageRun
from uravatar.steps._common import base_parser, run_cli, start


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--ingest", type=Path, required=True, help="the subject's 00_ingest folder")
    parser.add_argument(
        "--min-frames", type=int, required=True, help="fewer frames with a face than this is an error"
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start(args, lm.STAGE)
    cv2.setNumThreads(max(1, args.threads))
    settings = lm.LandmarkSettings()

    inputs = lm.read_ingest(args.ingest, args.subject)
    provided70 = lm.provided_uravatar70(inputs)
    if inputs.provided_points is not None and provided70 is None:
        log.warning(
            "provided landmarks in layout %r cannot be converted; running MediaPipe", inputs.provided_layout
        )
    source = lm.SOURCE_PROVIDED if provided70 is not None else lm.SOURCE_MEDIAPIPE
    mask_source = lm.SOURCE_PROVIDED if inputs.provided_masks is not None else lm.SOURCE_MEDIAPIPE
    count = len(inputs.frames)
    lm.require_frame_count(count, args.min_frames, args.subject)  # before any detection

    run = StageRun(
        stage=lm.STAGE, subject=args.subject, params={"min_frames": args.min_frames, "settings": settings}
    )
    run.add_input("frames", args.ingest / "frames")
    for name in ("capture.json", "provided_landmarks.npz", "provided_masks.npz"):
        if (args.ingest / name).is_file():
            run.add_input(name, args.ingest / name)

    sheet_ids = set(lm.sheet_indices(count, settings))
    frames, tiles, labels = [], [], []
    with atomic_directory(args.out) as tmp:
        for k, path in enumerate(tqdm(inputs.frames, desc=f"{args.subject} landmarks", mininterval=2.0)):
            rgb = lm.read_frame(path)
            frame, mask = lm.landmarks_and_mask(k, rgb, inputs, provided70, settings)
            frames.append(frame)
            write_png(tmp / "masks" / lm.FRAME_NAME.format(k=k), mask)
            if k in sheet_ids:
                tiles.append(lm.overlay_tile(rgb, frame, mask, settings))
                labels.append(f"{k}" if frame.valid else f"{k} {frame.reason}")
        lm.require_enough_frames(frames, args.min_frames, args.subject)  # raising here removes tmp

        save_npz(tmp / "landmarks.npz", **lm.landmark_arrays(frames, source))
        table = lm.landmark_table(frames, source)
        atomic_write_text(tmp / "landmarks.csv", table.to_csv(index=False, float_format="%.6f"))
        write_png(tmp / "overlay.png", contact_sheet(tiles, settings.sheet_columns, labels))
        valid = int(table["face_found"].sum())
        run.figures.update(
            frames=count,
            valid_frames=valid,
            dropped_frames=count - valid,
            dropped_reasons=table.loc[~table["face_found"], "reason"].value_counts().to_dict(),
            landmark_source=source,
            mask_source=mask_source,
            provided_layout=inputs.provided_layout,
        )
        run.add_output("landmarks", tmp / "landmarks.npz")
        run.add_output("masks", tmp / "masks")
        run.write(tmp / "manifest.json")
    log.info(
        "wrote %s: %d of %d frames with a face (landmarks: %s, masks: %s)",
        args.out,
        valid,
        count,
        source,
        mask_source,
    )


if __name__ == "__main__":
    run_cli(main)

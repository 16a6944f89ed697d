"""Studio step s01_track: head pose from triangulated landmarks, then the phone scans' mesh tracker
on every camera of every frame.

    python -m uravatar.steps.studio_track --subject S --capture results/synthetic/studio/S/capture \
        --template-columns 96 --template-rows 72 --eye-segments 16 \
        --out results/studio/S/s01_track --threads 2 [--iterations-scale 1.0]

The views of one frame are folded into the tracker's frames and share one expression code
(``uravatar.studio.tracking``); the calibration fixes every camera. Writes <out>/tracking.npz
(the 04_mesh_track contract over the folded observations, plus frame_of / view_of),
<out>/poses.npz (per frame: head → world R, t, valid, neck, gaze, gaze_valid, the body's
orientation), <out>/overlay.png, <out>/loss.csv, <out>/loss.png, <out>/report.json and
<out>/manifest.json (docs/studio_capture.md); the folder appears atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from uravatar.geometry.head_template import head_template
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start
from uravatar.studio.capture import read_studio_bundle, read_views
from uravatar.studio.head_pose import StudioPoseSettings, estimate_studio_poses, save_studio_poses
from uravatar.studio.tracking import fold_views, studio_track_settings
from uravatar.tracking import figures
from uravatar.tracking.fitting import track_mesh
from uravatar.tracking.report import save_tracking, tracking_report

STAGE = "studio_track"
OUTPUTS = ("tracking.npz", "poses.npz", "overlay.png", "loss.csv", "loss.png", "report.json")


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument(
        "--capture", type=Path, required=True, help="the studio capture bundle (capture/ folder)"
    )
    add_template_arguments(parser)
    parser.add_argument(
        "--iterations-scale",
        required=True,
        type=float,
        help="multiplies every stage's step count",
    )
    parser.add_argument(
        "--min-frames", type=int, default=3, help="fewer frames with a head pose than this is an error"
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)

    bundle = read_studio_bundle(args.capture, args.subject, STAGE)
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    pose_settings = StudioPoseSettings()
    poses = estimate_studio_poses(bundle, template, pose_settings)
    if int(poses.valid.sum()) < args.min_frames:
        raise StageInputError(
            STAGE,
            args.subject,
            f"only {int(poses.valid.sum())} of {bundle.frames} frames have enough landmarks triangulated for a head pose (need {args.min_frames})",
            "check the capture's landmarks.npz and calibration.json (a wrong calibration leaves nothing triangulated)",
        )
    frames = np.arange(bundle.frames)
    images, masks = read_views(bundle, frames, args.subject, STAGE)
    inputs, folded = fold_views(bundle, poses, frames, images, masks)
    settings = studio_track_settings(args.iterations_scale)

    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "template": [args.template_columns, args.template_rows, args.eye_segments],
            "settings": settings,
            "pose_settings": pose_settings,
            "min_frames": args.min_frames,
        },
    )
    for name in ("capture.json", "calibration.json", "lights.json", "landmarks.npz"):
        run.add_input(name, args.capture / name)
    run.add_input("images", args.capture / "images")
    run.add_input("masks", args.capture / "masks")

    result = track_mesh(inputs, template, settings)
    report = tracking_report(result, template, inputs)
    report["head_pose"] = {
        "frames_with_pose": int(poses.valid.sum()),
        "rigid_fit_rms_mm_median": float(np.nanmedian(poses.rms_m) * 1000),
        "gaze_valid_fraction": float(poses.gaze_valid.mean()),
    }

    with atomic_directory(args.out) as tmp:
        save_tracking(
            tmp / "tracking.npz",
            result,
            template,
            inputs,
            frame_of=folded.frame_of.astype(np.int32),
            view_of=folded.view_of.astype(np.int32),
        )
        save_studio_poses(tmp / "poses.npz", poses)
        labels = [f"f{f} cam{bundle.camera_ids[v]}" for f, v in zip(folded.frame_of, folded.view_of)]
        picks = figures.write_tracking_figures(tmp, result, template, inputs, labels, args.subject)
        atomic_write_json(tmp / "report.json", report)
        run.figures.update(
            frames=bundle.frames,
            views=bundle.views,
            frames_with_pose=int(poses.valid.sum()),
            overlay_frames=picks,
            landmark_reprojection_median_px=report["landmark_reprojection_px"]["median"],
            silhouette_iou_median=report["silhouette_iou"]["median"],
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d frames x %d views, %d with a head pose, landmark reprojection %.2f px median, silhouette IoU %.3f median",
        args.out,
        bundle.frames,
        bundle.views,
        int(poses.valid.sum()),
        report["landmark_reprojection_px"]["median"],
        report["silhouette_iou"]["median"],
    )


if __name__ == "__main__":
    run_cli(main)

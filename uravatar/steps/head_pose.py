"""Step 03_head_pose: head → camera poses, intrinsics, gaze and neck for every ingested frame.

    python -m uravatar.steps.head_pose --subject S \
        --ingest results/subjects/S/00_ingest --landmarks results/subjects/S/01_landmarks \
        [--colmap results/subjects/S/02_colmap] \
        --template-columns 96 --template-rows 72 --eye-segments 16 \
        --out results/subjects/S/03_head_pose --threads 2

PnP with RANSAC of the landmarks against the template, refined by landmark reprojection
against the subject's triangulated landmarks, temporally smoothed, with COLMAP's cameras
taking over the registered neutral frames (uravatar.capture.head_pose); gaze from the iris
landmarks and fitted eyeball centres, and the neck rotation (uravatar.capture.gaze). Writes
<out>/poses.npz, <out>/report.json, <out>/poses.png and <out>/manifest.json
(docs/phone_stages.md, 03_head_pose); the folder appears atomically. Fewer than --min-frames
frames with valid landmarks: exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2

from uravatar.capture.gaze import GazeSettings, measure_gaze_and_neck
from uravatar.capture.head_pose import pose_arrays, track_head
from uravatar.capture.head_pose_inputs import read_inputs, require_enough_frames
from uravatar.capture.head_pose_report import plausibility_warnings, plot_poses, stage_report
from uravatar.capture.head_pose_settings import STAGE, BackgroundSettings, HeadPoseSettings
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--ingest", type=Path, required=True, help="the subject's 00_ingest folder")
    parser.add_argument("--landmarks", type=Path, required=True, help="the subject's 01_landmarks folder")
    parser.add_argument("--colmap", type=Path, default=None, help="the subject's 02_colmap folder (optional)")
    add_template_arguments(parser)
    parser.add_argument(
        "--min-frames",
        required=True,
        type=int,
        help="fewer frames with valid landmarks than this is an error",
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)
    cv2.setNumThreads(max(1, args.threads))
    settings, background, gaze_settings = HeadPoseSettings(), BackgroundSettings(), GazeSettings()
    lm_path = args.landmarks / "landmarks.npz"
    if lm_path.is_file():
        settings = settings.for_landmark_source(str(load_npz(lm_path).get("source", "provided")))

    # Everything that can reject the input happens before the output folder exists.
    inputs = read_inputs(args.ingest, args.landmarks, args.colmap, args.subject, settings)
    require_enough_frames(inputs, args.min_frames, args.subject)
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "template": [args.template_columns, args.template_rows, args.eye_segments],
            "min_frames": args.min_frames,
            "settings": settings,
            "background": background,
            "gaze": gaze_settings,
        },
    )
    run.add_input("landmarks", args.landmarks / "landmarks.npz")
    for name in ("capture.json", "frames.csv"):
        if (args.ingest / name).is_file():
            run.add_input(name, args.ingest / name)
    if args.colmap is not None:
        run.add_input("colmap_cameras", args.colmap / "cameras.json")
    for name, path in (("frames", args.ingest / "frames"), ("masks", args.landmarks / "masks")):
        if path.is_dir():  # the room behind the person locates cameras COLMAP missed
            run.add_input(name, path)

    tracked = track_head(inputs, template, settings, background)
    measured = measure_gaze_and_neck(inputs, tracked, template, gaze_settings, settings)
    report = stage_report(inputs, tracked, measured, template)
    report["warnings"] = plausibility_warnings(report, inputs.width, inputs.height, inputs.labelled)
    for warning in report["warnings"]:
        log.warning("%s: %s", args.subject, warning)

    with atomic_directory(args.out) as tmp:
        save_npz(tmp / "poses.npz", **pose_arrays(tracked, measured))
        atomic_write_json(tmp / "report.json", report)
        plot_poses(tmp / "poses.png", inputs, tracked, measured, args.subject)
        run.figures.update(
            frames=inputs.count,
            valid_frames=report["frames"]["valid"],
            colmap_frames=report["frames"]["colmap_registered"],
            sources=report["frames"]["sources"],
            intrinsics=report["intrinsics"]["source"],
            focal_px=report["intrinsics"]["K"][0][0],
            median_reprojection_px=report["reprojection"]["median_rms_px"],
            consistency=report["consistency"]["subject_pnp_vs_colmap"],
            world_cameras=report["world_cameras"],
            capture_mode=report["capture_mode"],
            found_segments=report["found_segments"],
            head_vs_camera_deg=report["head_vs_camera_deg"],
            gaze_convergence=report["gaze"]["convergence"],
            warnings=report["warnings"],
        )
        for name in ("poses.npz", "report.json", "poses.png"):
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    c = report["consistency"]["subject_pnp_vs_colmap"]
    log.info(
        "wrote %s: %d frames (%s), intrinsics %s (f = %.1f px), median reprojection %.2f px, PnP vs COLMAP %s",
        args.out,
        inputs.count,
        report["frames"]["sources"],
        report["intrinsics"]["source"],
        report["intrinsics"]["K"][0][0],
        report["reprojection"]["median_rms_px"],
        f"{c['rotation_median_deg']:.2f} deg / {c['translation_median_m'] * 1000:.1f} mm over {c['frames']} frames"
        if c["frames"]
        else "n/a",
    )


if __name__ == "__main__":
    run_cli(main)

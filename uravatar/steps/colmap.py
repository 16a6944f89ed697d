"""Step 02_colmap: structure from motion over the ingested frames, aligned to the head frame.

    python -m uravatar.steps.colmap --subject S --ingest results/subjects/S/00_ingest \
        --landmarks results/subjects/S/01_landmarks --mask-mode static \
        --template-columns 96 --template-rows 72 --eye-segments 16 \
        --out results/subjects/S/02_colmap --threads 2

pycolmap SIFT features (masked per --mask-mode: static | head | none), exhaustive or
sequential + loop matching, incremental mapping with one shared, bundle-adjusted camera;
then the neutral-orbit landmarks are triangulated and a robust similarity maps them onto
the template's (uravatar.capture.colmap_sfm). Writes <out>/model/ (COLMAP binary),
<out>/alignment.json, <out>/cameras.json (metric head frame), <out>/report.json,
<out>/preview.png and <out>/manifest.json (docs/phone_stages.md); the folder appears
atomically. Too few registered neutral frames or a failed alignment: exit status 2,
nothing written.

The capture mode (uravatar.capture.capture_mode) is found first, in about a second: a still
camera (the room does not move) skips COLMAP, whose model could have no baseline, and the
folder holds capture_mode.json, an empty cameras.json, report.json and preview.png; so does a
moving camera whose registered cameras spread under a tenth of their distance to the head
(``handheld``), or that COLMAP cannot follow in an unlabelled clip. A labelled orbit without a
baseline is an error.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

from uravatar.capture import capture_mode as cm
from uravatar.capture.colmap_sfm.alignment import AlignmentSettings
from uravatar.capture.colmap_sfm.inputs import SKIN_LANDMARKS, read_frame_set, read_landmark_inputs
from uravatar.capture.colmap_sfm.model import opencv_intrinsics, sparse_points
from uravatar.capture.colmap_sfm.pipeline import SfmInputs, SfmOutcome, reconstruct
from uravatar.capture.colmap_sfm.report import preview_figure
from uravatar.capture.colmap_sfm.settings import (
    CAMERA_MODELS,
    COLMAP_LOG_LEVELS,
    MASK_MODES,
    NEUTRAL_SEGMENTS,
    PAIRINGS,
    STAGE,
    FrameSet,
    SfmSettings,
    set_colmap_log_level,
)
from uravatar.capture.pose_geometry import recorded_camera_intrinsics
from uravatar.geometry.head_template import head_template
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start


def _parser() -> argparse.ArgumentParser:
    defaults = SfmSettings()
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--ingest", type=Path, required=True, help="the subject's 00_ingest folder")
    parser.add_argument("--landmarks", type=Path, required=True, help="the subject's 01_landmarks folder")
    parser.add_argument(
        "--mask-mode",
        required=True,
        choices=MASK_MODES,
        help="static: ignore the person outside the neutral orbit; head: only the person in the neutral orbit; none",
    )
    parser.add_argument("--camera-model", choices=CAMERA_MODELS, default=defaults.camera_model)
    parser.add_argument(
        "--pairing",
        choices=PAIRINGS,
        default=defaults.pairing,
        help="auto: exhaustive up to --exhaustive-max-frames frames, else sequential with loop detection",
    )
    parser.add_argument("--exhaustive-max-frames", type=int, default=defaults.exhaustive_max_frames)
    parser.add_argument(
        "--neutral-segments",
        default=",".join(NEUTRAL_SEGMENTS),
        help="comma-separated names of segments with a still head",
    )
    parser.add_argument(
        "--no-landmark-bundle",
        action="store_true",
        help="skip the bundle adjustment with the neutral orbit's landmark tracks (for captures with poor landmarks)",
    )
    parser.add_argument(
        "--colmap-log",
        choices=tuple(COLMAP_LOG_LEVELS),
        default="warning",
        help="lowest severity of COLMAP's own log lines",
    )
    add_template_arguments(parser)
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _settings(args: argparse.Namespace) -> SfmSettings:
    settings = SfmSettings(
        camera_model=args.camera_model,
        pairing=args.pairing,
        exhaustive_max_frames=args.exhaustive_max_frames,
        landmark_bundle=not args.no_landmark_bundle,
    )
    problems = settings.problems()
    if problems:
        raise StageInputError(
            STAGE,
            args.subject,
            "invalid COLMAP settings: " + "; ".join(problems),
            "fix the colmap block of the config",
        )
    return settings


def _stage_run(
    args: argparse.Namespace,
    settings: SfmSettings,
    align_settings: AlignmentSettings,
    neutral_segments: tuple[str, ...],
) -> StageRun:
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "mask_mode": args.mask_mode,
            "neutral_segments": neutral_segments,
            "sfm": settings,
            "alignment": align_settings,
            "template": {
                "columns": args.template_columns,
                "rows": args.template_rows,
                "eye_segments": args.eye_segments,
            },
        },
    )
    run.add_input("frames", args.ingest / "frames")
    for name in ("frames.csv", "capture.json"):
        if (args.ingest / name).is_file():
            run.add_input(name, args.ingest / name)
    run.add_input("landmarks", args.landmarks / "landmarks.npz")
    run.add_input("masks", args.landmarks / "masks")
    return run


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)
    cv2.setNumThreads(max(1, args.threads))
    set_colmap_log_level(args.colmap_log)
    settings = _settings(args)
    align_settings = AlignmentSettings()
    neutral_segments = tuple(s for s in args.neutral_segments.split(",") if s)

    frames = read_frame_set(args.subject, args.ingest)
    landmarks = read_landmark_inputs(args.subject, args.landmarks, frames)
    neutral = frames.neutral(neutral_segments)
    capture_path = args.ingest / "capture.json"
    capture = json.loads(capture_path.read_text()) if capture_path.is_file() else {}
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)

    run = _stage_run(args, settings, align_settings, neutral_segments)

    images = [read_png(args.ingest / "frames" / name) for name in frames.names]
    labelled = frames.labels_orbit(neutral_segments)
    mode = cm.classify(
        cm.measure_capture_motion(images, landmarks.masks, landmarks.points, landmarks.valid),
        labelled_orbit=labelled,
    )
    run.params["capture_mode"] = mode.settings
    log.info("capture mode %s: %s", mode.mode, mode.reason)
    if mode.mode == cm.MODE_STILL_CAMERA:
        # No baseline can come out of a still camera: COLMAP is not run, the head's poses come
        # from the face (03_head_pose) under one fixed camera.
        _write_without_cameras(
            args.out, run, mode, frames, {"frames": len(frames.names), "registered": 0, "colmap_run": False}
        )
        log.info("wrote %s: %s, COLMAP not run", args.out, mode.mode)
        return

    sfm_inputs = SfmInputs(
        subject=args.subject,
        frames_dir=args.ingest / "frames",
        frames=frames,
        landmarks=landmarks,
        neutral=neutral,
        labelled=labelled,
        neutral_segments=neutral_segments,
        mask_mode=args.mask_mode,
        intrinsics=capture.get("provided_intrinsics")
        or recorded_camera_intrinsics(capture, settings.focal_length_factor),
        template=template,
        settings=settings,
        alignment=align_settings,
    )
    # Everything that can reject the input happens before the output folder exists.
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{args.out.name}.work-", dir=args.out.parent) as scratch:
        outcome = reconstruct(sfm_inputs, mode, Path(scratch), args.threads)
        if not outcome.has_cameras:
            _write_without_cameras(args.out, run, outcome.mode, frames, outcome.report)
            log.info("wrote %s: %s, COLMAP's model not used", args.out, outcome.mode.mode)
            return
        _write_model(args.out, run, outcome, template.landmarks[:SKIN_LANDMARKS], neutral_segments)
    report, mode = outcome.report, outcome.mode
    log.info(
        "wrote %s: %s (baseline %.2f), %d of %d frames registered (%d of %d neutral), reprojection %.2f px, track %.1f, %d points, alignment rms %.1f mm",
        args.out,
        mode.mode,
        mode.baseline_ratio,
        report["registered"],
        report["frames"],
        report["registered_neutral"],
        report["neutral_frames"],
        report["mean_reprojection_error_px"],
        report["mean_track_length"],
        report["points3D"],
        outcome.alignment.rms * 1000,
    )


REPORTED = (  # report.json's figures the manifest repeats
    "frames",
    "registered",
    "registered_neutral",
    "neutral_frames",
    "segments",
    "mean_reprojection_error_px",
    "mean_track_length",
    "points3D",
)


def _write_model(
    out: Path, run: StageRun, outcome: SfmOutcome, target: np.ndarray, neutral_segments: tuple[str, ...]
) -> None:
    """The stage folder of a capture whose cameras are COLMAP's, in the metric head frame."""
    rec, camera, alignment, cameras = (
        outcome.reconstruction,
        outcome.camera,
        outcome.alignment,
        outcome.cameras,
    )
    mode, report, result = outcome.mode, outcome.report, outcome.result
    K, dist = opencv_intrinsics(camera)
    with atomic_directory(out) as tmp:
        (tmp / "model").mkdir()
        rec.write_binary(tmp / "model")
        atomic_write_json(tmp / "alignment.json", alignment.record())
        atomic_write_json(tmp / cm.MODE_FILE, mode.record())
        atomic_write_json(
            tmp / "cameras.json",
            {
                "convention": "opencv world->camera in the metric head frame, x_cam = R x + t (metres)",
                "capture_mode": mode.mode,
                "camera_model": camera.model.name,
                "colmap_params": list(map(float, camera.params)),
                "frames": cameras,
            },
        )
        atomic_write_json(tmp / "report.json", report)
        preview_figure(
            tmp / "preview.png",
            alignment,
            cameras,
            alignment.transform.apply(sparse_points(rec)),
            target,
            neutral_segments,
        )
        run.figures.update(
            capture_mode=mode.mode,
            baseline_ratio=mode.baseline_ratio,
            **{key: report[key] for key in REPORTED},
            focal_px=float(K[0, 0]),
            distortion=dist,
            pairing=result.pairing,
            verified_pairs=result.verified_pairs,
            loop_pairs=result.loop_pairs,
            alignment_residual_rms_m=alignment.rms,
            alignment_scale=alignment.transform.scale,
        )
        for name in ("model", "alignment.json", cm.MODE_FILE, "cameras.json", "report.json", "preview.png"):
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)


def _write_without_cameras(
    out: Path, run: StageRun, mode: cm.CaptureMode, frames: FrameSet, report: dict
) -> None:
    """The stage folder of a capture whose head poses come from the face: the mode and its
    evidence, no cameras (03_head_pose then keeps one fixed camera or the room's rotation)."""
    report = dict(report, capture_mode=mode.record())
    with atomic_directory(out) as tmp:
        atomic_write_json(tmp / cm.MODE_FILE, mode.record())
        atomic_write_json(
            tmp / "cameras.json",
            {
                "convention": "opencv world->camera in the metric head frame, x_cam = R x + t (metres)",
                "capture_mode": mode.mode,
                "frames": [],
            },
        )
        atomic_write_json(tmp / "report.json", report)
        cm.mode_figure(tmp / "preview.png", mode, frames.names)
        run.figures.update(
            capture_mode=mode.mode,
            capture_mode_reason=mode.reason,
            baseline_ratio=mode.baseline_ratio,
            frames=len(frames.names),
            registered=int(report.get("registered", 0)),
            colmap_run=bool(report.get("colmap_run")),
        )
        for name in (cm.MODE_FILE, "cameras.json", "report.json", "preview.png"):
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)


if __name__ == "__main__":
    run_cli(main)

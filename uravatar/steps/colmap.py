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
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from uravatar.capture import colmap_sfm as sfm
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import load_npz
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import base_parser, run_cli, start

SKIN_LANDMARKS = 68  # the uravatar-70 skin points; the last two (irises) move with the gaze


def _fail(subject: str, problem: str, fix: str) -> StageInputError:
    return StageInputError(sfm.STAGE, subject, problem, fix)


def _read_frames(subject: str, ingest: Path) -> sfm.FrameSet:
    """The ingested frames and their segments (frames.csv; "" when the capture has none)."""
    rerun = f"rerun the ingest stage (delete {ingest})"
    frames_dir = ingest / "frames"
    names = sorted(p.name for p in frames_dir.glob("*.png")) if frames_dir.is_dir() else []
    if not names:
        raise _fail(subject, f"{frames_dir} holds no frames", rerun)
    if names != [f"{k:05d}.png" for k in range(len(names))]:
        raise _fail(subject, f"{frames_dir} does not hold frames named 00000.png..{len(names) - 1:05d}.png", rerun)
    segments = [sfm.NO_SEGMENT] * len(names)
    table_path = ingest / "frames.csv"
    if table_path.is_file():
        table = pd.read_csv(table_path, keep_default_na=False, dtype={"segment": str})
        selected = table[table["output"].astype(int) >= 0]
        if sorted(selected["output"].astype(int)) != list(range(len(names))):
            raise _fail(subject, f"{table_path} lists outputs that do not match the {len(names)} frames", rerun)
        for k, segment in zip(selected["output"].astype(int), selected["segment"]):
            segments[k] = str(segment)
    first = read_png(frames_dir / names[0])
    return sfm.FrameSet(names=names, segments=segments, width=int(first.shape[1]), height=int(first.shape[0]))


def _read_landmarks(subject: str, folder: Path, frames: sfm.FrameSet) -> tuple[dict, list[np.ndarray]]:
    rerun = f"rerun the landmarks stage (delete {folder})"
    path = folder / "landmarks.npz"
    if not path.is_file():
        raise _fail(subject, f"{path} does not exist", rerun)
    arrays = load_npz(path)
    count = len(frames.names)
    points, confidence, valid = arrays.get("points"), arrays.get("confidence"), arrays.get("valid")
    if points is None or points.shape[0] != count or points.shape[1] < SKIN_LANDMARKS or confidence is None or valid is None or len(valid) != count:
        raise _fail(subject, f"{path} does not hold points [{count}, 70, 2], confidence and valid for the {count} ingested frames", rerun)
    masks = []
    for name in frames.names:
        mask_path = folder / "masks" / name
        if not mask_path.is_file():
            raise _fail(subject, f"{mask_path} is missing", rerun)
        mask = read_png(mask_path)
        mask = mask[..., 0] if mask.ndim == 3 else mask
        if mask.shape != (frames.height, frames.width):
            mask = cv2.resize(mask, (frames.width, frames.height), interpolation=cv2.INTER_NEAREST)
        masks.append(mask)
    return {"points": np.asarray(points, np.float64), "confidence": np.asarray(confidence, np.float64), "valid": np.asarray(valid, bool)}, masks


def main(argv: list[str] | None = None) -> None:
    defaults = sfm.SfmSettings()
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--ingest", type=Path, required=True, help="the subject's 00_ingest folder")
    parser.add_argument("--landmarks", type=Path, required=True, help="the subject's 01_landmarks folder")
    parser.add_argument("--mask-mode", choices=sfm.MASK_MODES, default=sfm.MASK_STATIC, help="static: ignore the person outside the neutral orbit; head: only the person in the neutral orbit; none")
    parser.add_argument("--camera-model", choices=sfm.CAMERA_MODELS, default=defaults.camera_model)
    parser.add_argument("--pairing", choices=sfm.PAIRINGS, default=defaults.pairing, help="auto: exhaustive up to --exhaustive-max-frames frames, else sequential with loop detection")
    parser.add_argument("--exhaustive-max-frames", type=int, default=defaults.exhaustive_max_frames)
    parser.add_argument("--neutral-segments", default=",".join(sfm.NEUTRAL_SEGMENTS), help="comma-separated names of segments with a still head")
    parser.add_argument("--template-columns", type=int, required=True)
    parser.add_argument("--template-rows", type=int, required=True)
    parser.add_argument("--eye-segments", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start(args, sfm.STAGE)
    cv2.setNumThreads(max(1, args.threads))
    settings = sfm.SfmSettings(camera_model=args.camera_model, pairing=args.pairing, exhaustive_max_frames=args.exhaustive_max_frames)
    align_settings = sfm.AlignmentSettings()
    neutral_segments = tuple(s for s in args.neutral_segments.split(",") if s)
    problems = settings.problems()
    if problems:
        raise _fail(args.subject, "invalid COLMAP settings: " + "; ".join(problems), "fix the colmap block of the config")

    frames = _read_frames(args.subject, args.ingest)
    landmarks, person_masks = _read_landmarks(args.subject, args.landmarks, frames)
    neutral = frames.neutral(neutral_segments)
    capture_path = args.ingest / "capture.json"
    capture = json.loads(capture_path.read_text()) if capture_path.is_file() else {}
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    target = template.landmarks[:SKIN_LANDMARKS]

    run = StageRun(stage=sfm.STAGE, subject=args.subject, params={
        "mask_mode": args.mask_mode, "neutral_segments": neutral_segments, "sfm": settings, "alignment": align_settings,
        "template": {"columns": args.template_columns, "rows": args.template_rows, "eye_segments": args.eye_segments},
    })
    run.add_input("frames", args.ingest / "frames")
    for name in ("frames.csv", "capture.json"):
        if (args.ingest / name).is_file():
            run.add_input(name, args.ingest / name)
    run.add_input("landmarks", args.landmarks / "landmarks.npz")
    run.add_input("masks", args.landmarks / "masks")

    # Everything that can reject the input happens before the output folder exists.
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{args.out.name}.work-", dir=args.out.parent) as scratch:
        work = Path(scratch)
        mask_dir = None
        if args.mask_mode != sfm.MASK_NONE:
            mask_dir = work / "masks"
            sfm.write_colmap_masks(mask_dir, frames, person_masks, args.mask_mode, settings.mask_margin, neutral_segments)
        result = sfm.run_sfm(args.ingest / "frames", frames, mask_dir, work, settings, args.threads, capture.get("provided_intrinsics"))
        registered = sfm.registered_frames(result.reconstruction, frames)
        sfm.require_registration(args.subject, registered, neutral, settings)
        rec = result.reconstruction
        camera = sfm.shared_camera(rec)
        alignment = sfm.align_to_template(
            args.subject, camera, registered, neutral, landmarks["points"], landmarks["confidence"], landmarks["valid"],
            target, template.size, align_settings,
        )
        cameras = sfm.head_frame_cameras(alignment, camera, registered, frames)
        report = sfm.sfm_report(result, registered, frames, neutral)
        report.update(
            mask_mode=args.mask_mode,
            alignment_residual_rms_m=alignment.rms,
            alignment_residual_median_m=alignment.median,
            alignment_residual_rms_head_size=alignment.rms / template.size,
            alignment_scale=alignment.transform.scale,
            landmarks_triangulated=int(alignment.triangulated.sum()),
            template_size_m=template.size,
        )
        K, dist = sfm.opencv_intrinsics(camera)

        with atomic_directory(args.out) as tmp:
            (tmp / "model").mkdir()
            rec.write_binary(tmp / "model")
            atomic_write_json(tmp / "alignment.json", alignment.record())
            atomic_write_json(tmp / "cameras.json", {
                "convention": "opencv world->camera in the metric head frame, x_cam = R x + t (metres)",
                "camera_model": camera.model.name, "colmap_params": list(map(float, camera.params)), "frames": cameras,
            })
            atomic_write_json(tmp / "report.json", report)
            sfm.preview_figure(tmp / "preview.png", alignment, cameras, alignment.transform.apply(sfm.sparse_points(rec)), target, neutral_segments)
            run.figures.update(
                frames=report["frames"],
                registered=report["registered"],
                registered_neutral=report["registered_neutral"],
                neutral_frames=report["neutral_frames"],
                segments=report["segments"],
                mean_reprojection_error_px=report["mean_reprojection_error_px"],
                mean_track_length=report["mean_track_length"],
                points3D=report["points3D"],
                focal_px=float(K[0, 0]),
                distortion=dist,
                pairing=result.pairing,
                alignment_residual_rms_m=alignment.rms,
                alignment_scale=alignment.transform.scale,
            )
            for name in ("model", "alignment.json", "cameras.json", "report.json", "preview.png"):
                run.add_output(name, tmp / name)
            run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d of %d frames registered (%d of %d neutral), reprojection %.2f px, track %.1f, %d points, alignment rms %.1f mm",
        args.out, report["registered"], report["frames"], report["registered_neutral"], report["neutral_frames"],
        report["mean_reprojection_error_px"], report["mean_track_length"], report["points3D"], alignment.rms * 1000,
    )


if __name__ == "__main__":
    run_cli(main)

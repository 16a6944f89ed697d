"""Step 04_mesh_track: PiCA-style tracking of the guide mesh in every ingested frame.

    python -m uravatar.steps.mesh_track --subject S \
        --ingest results/subjects/S/00_ingest --landmarks results/subjects/S/01_landmarks \
        --head-pose results/subjects/S/03_head_pose \
        --template-columns 96 --template-rows 72 --eye-segments 16 \
        --out results/subjects/S/04_mesh_track --threads 2 [--stages rigid,identity,expression]

Per-frame geometry as UV position maps (identity map + decoded expression codes), fitted by
inverse rendering in stages rigid → identity → expression (uravatar.tracking.fitting). Writes
<out>/tracking.npz, <out>/neutral.glb, <out>/texture.png, <out>/overlay.png, <out>/loss.png,
<out>/loss.csv, <out>/report.json, <out>/manifest.json (docs/phone_stages.md, 04_mesh_track);
the folder appears atomically. Too few trackable frames: exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
import shutil
from dataclasses import asdict, replace
from pathlib import Path

from uravatar.geometry.head_template import HeadTemplate, head_template
from uravatar.io.arrays import load_npz
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.errors import StageInputError
from uravatar.io.images import write_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.io.meshes import save_mesh
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start
from uravatar.tracking import figures
from uravatar.tracking.fitting import TrackingResult, track_mesh
from uravatar.tracking.inputs import STAGE, MeshTrackInputs, read_inputs
from uravatar.tracking.report import (
    TrackingGates,
    gate_problems,
    save_tracking,
    tracking_report,
)
from uravatar.tracking.settings import STAGES, MeshTrackSettings


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--ingest", type=Path, required=True, help="the subject's 00_ingest folder")
    parser.add_argument("--landmarks", type=Path, required=True, help="the subject's 01_landmarks folder")
    parser.add_argument("--head-pose", type=Path, required=True, help="the subject's 03_head_pose folder")
    add_template_arguments(parser)
    parser.add_argument("--stages", default=",".join(STAGES), help="a prefix of rigid,identity,expression")
    parser.add_argument(
        "--iterations-scale",
        required=True,
        type=float,
        help="multiplies every stage's step count",
    )
    parser.add_argument(
        "--min-frames",
        required=True,
        type=int,
        help="fewer trackable frames than this is an error",
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _settings(args: argparse.Namespace) -> MeshTrackSettings:
    """The tracker's settings: --stages and --iterations-scale over the defaults, then those of
    the landmarks' source (a detector's landmarks weigh less than provided ones)."""
    defaults = MeshTrackSettings()
    try:
        settings = replace(defaults, stages=tuple(s for s in args.stages.split(",") if s))
    except ValueError as exc:
        raise StageInputError(
            STAGE, args.subject, str(exc), "pass --stages as a prefix of rigid,identity,expression"
        ) from None
    landmark_source = (
        str(load_npz(args.landmarks / "landmarks.npz").get("source", "provided"))
        if (args.landmarks / "landmarks.npz").is_file()
        else "provided"
    )
    return settings.with_iterations_scale(args.iterations_scale).for_landmark_source(landmark_source)


def _reject_if_failing(
    args: argparse.Namespace,
    report: dict,
    result: TrackingResult,
    template: HeadTemplate,
    inputs: MeshTrackInputs,
) -> None:
    """Writes nothing to the stage folder and raises where the tracked mesh fails its gates."""
    problems = gate_problems(report, inputs.width)
    report["gates"] = {"passed": not problems, "problems": problems, "thresholds": asdict(TrackingGates())}
    rejected = args.out.parent / f"{args.out.name}.rejected"
    shutil.rmtree(rejected, ignore_errors=True)
    if problems:
        # The rejected fit's overlay and report go beside the stage folder, for a person to look
        # at; the stage folder itself is not written, so nothing downstream trusts the mesh.
        rejected.mkdir(parents=True, exist_ok=True)
        labels = [str(k) for k in range(inputs.count)]
        figures.write_tracking_figures(rejected, result, template, inputs, labels, args.subject, losses=False)
        atomic_write_json(rejected / "report.json", report)
        raise StageInputError(
            STAGE,
            args.subject,
            "the tracked mesh fails its own checks: "
            + "; ".join(problems)
            + f" (overlay and report in {rejected})",
            "look at the overlay; a face that is small, blurred, turned far from the camera or covered (hands, hair over the eyes) cannot be tracked: capture the face larger and unobstructed",
        )


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)

    settings = _settings(args)
    inputs = read_inputs(args.ingest, args.landmarks, args.head_pose, args.subject)
    if int(inputs.usable.sum()) < args.min_frames:
        raise StageInputError(
            STAGE,
            args.subject,
            f"only {int(inputs.usable.sum())} of {inputs.count} frames have both a head pose and landmarks (need {args.min_frames})",
            "capture a longer scan with the face visible, or lower ingest/min_frames",
        )
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "template": [args.template_columns, args.template_rows, args.eye_segments],
            "settings": settings,
            "min_frames": args.min_frames,
        },
    )
    run.add_input("poses", args.head_pose / "poses.npz")
    run.add_input("landmarks", args.landmarks / "landmarks.npz")
    run.add_input("masks", args.landmarks / "masks")
    run.add_input("linear_frames", args.ingest / "linear")

    result = track_mesh(inputs, template, settings)
    report = tracking_report(result, template, inputs, settings.heldout_landmarks)
    _reject_if_failing(args, report, result, template, inputs)
    with atomic_directory(args.out) as tmp:
        save_tracking(tmp / "tracking.npz", result, template, inputs)
        texture = linear_to_srgb_uint8(result.texture)
        write_png(tmp / "texture.png", texture)
        skin = template.face_material == 0
        save_mesh(tmp / "neutral.glb", result.neutral, template.faces[skin], uv=template.uv, texture=texture)
        labels = [f"{k} neutral" if s else str(k) for k, s in enumerate(inputs.static)]
        picks = figures.write_tracking_figures(tmp, result, template, inputs, labels, args.subject)
        atomic_write_json(tmp / "report.json", report)
        run.figures.update(
            frames=inputs.count,
            tracked=report["frames"]["tracked"],
            overlay_frames=picks,
            landmark_reprojection_median_px=report["landmark_reprojection_px"]["median"],
            silhouette_iou_median=report["silhouette_iou"]["median"],
            heldout_landmark_reprojection_median_px=report["heldout_landmark_reprojection_px"]["median"],
            mask_agreement=report["mask_agreement"],
            expression_offset_median_mm=report["expression_offset_mm"]["median"],
            gates_passed=report["gates"]["passed"],
        )
        for name in (
            "tracking.npz",
            "neutral.glb",
            "texture.png",
            "overlay.png",
            "loss.png",
            "loss.csv",
            "report.json",
        ):
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d of %d frames tracked (%s), landmark reprojection %.2f px median, silhouette IoU %.3f median",
        args.out,
        report["frames"]["tracked"],
        inputs.count,
        "+".join(settings.stages),
        report["landmark_reprojection_px"]["median"],
        report["silhouette_iou"]["median"],
    )


if __name__ == "__main__":
    run_cli(main)

"""Step 05_albedo: shared albedo and per-frame SH illumination of the tracked frames; de-lit frames.

    python -m uravatar.steps.albedo --subject S \
        --ingest results/subjects/S/00_ingest --landmarks results/subjects/S/01_landmarks \
        --mesh-track results/subjects/S/04_mesh_track \
        --template-columns 96 --template-rows 72 --eye-segments 16 \
        --out results/subjects/S/05_albedo [--min-frames 8] [--expression-tie-weight 1.0]

URAvatar Sec. 3.2.6 by inverse rendering (``uravatar.appearance.albedo.estimate_albedo``): one
albedo shared by every valid frame, per-frame SH light in the head frame, tied to one shared SH
on the neutral orbit (the head is still there, so its head-frame light is the same in every
frame) and pulled toward it with ``--expression-tie-weight`` in the expression segment. Writes
<out>/albedo/{k:05d}.exr, <out>/shading/{k:05d}.exr, <out>/lighting.npz, <out>/vertex_albedo.npz,
<out>/albedo_sheet.png, <out>/manifest.json (docs/appearance_stages.md, 05_albedo); the folder
appears atomically. Missing or corrupt inputs, too few valid frames: exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from uravatar.appearance import inputs as appearance_inputs
from uravatar.appearance.albedo import estimate_albedo, pulls_toward_smooth_albedo
from uravatar.appearance.albedo_settings import AlbedoSettings
from uravatar.appearance.artifacts import write_albedo_stage
from uravatar.appearance.face_region import template_face_region
from uravatar.appearance.intrinsic import IntrinsicSettings
from uravatar.appearance.uv_maps import tracked_geometries
from uravatar.geometry.head_template import head_template
from uravatar.io.atomic import atomic_directory
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start_single_threaded

STAGE = "albedo"
OUTPUTS = ("albedo", "shading", "lighting.npz", "vertex_albedo.npz", "albedo_sheet.png")


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument(
        "--ingest", type=Path, required=True, help="the subject's 00_ingest folder (linear/, frames.csv)"
    )
    parser.add_argument(
        "--landmarks", type=Path, required=True, help="the subject's 01_landmarks folder (masks/)"
    )
    parser.add_argument(
        "--mesh-track", type=Path, required=True, help="the subject's 04_mesh_track folder (tracking.npz)"
    )
    add_template_arguments(parser)
    parser.add_argument(
        "--min-frames",
        required=True,
        type=int,
        help="fewer valid (tracked) frames than this is an error",
    )
    parser.add_argument(
        "--expression-tie-weight",
        type=float,
        default=IntrinsicSettings().tie_weight,
        help="pull of expression-segment frames' SH toward the shared SH (neutral-orbit frames use it exactly)",
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start_single_threaded(args, STAGE)

    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    tracking = appearance_inputs.read_tracking(args.mesh_track, args.subject, STAGE)
    appearance_inputs.check_template(tracking, template, args.subject, STAGE)
    appearance_inputs.check_ingest_frames(args.ingest, tracking, args.subject, STAGE)
    frame_ids = appearance_inputs.usable_frames(tracking, args.min_frames, args.subject, STAGE)
    tracked = tracking.select(frame_ids)
    frames = appearance_inputs.read_linear_frames(args.ingest, frame_ids, args.subject, STAGE)
    masks = appearance_inputs.read_masks(args.landmarks, frame_ids, args.subject, STAGE, frames.shape[1:3])
    tie = appearance_inputs.tie_weights(tracked.static, args.expression_tie_weight)
    settings = AlbedoSettings()
    pull = pulls_toward_smooth_albedo(tracked.static)

    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "template": [args.template_columns, args.template_rows, args.eye_segments],
            "min_frames": args.min_frames,
            "expression_tie_weight": args.expression_tie_weight,
            "pull_toward_smooth_albedo": pull,
            "settings": settings,
            "input_paths": {
                "tracking": args.mesh_track / "tracking.npz",
                "frames_table": args.ingest / "frames.csv",
                "linear_frames": args.ingest / "linear",
                "masks": args.landmarks / "masks",
            },
        },
    )
    for name, path in run.params["input_paths"].items():
        run.add_input(name, path)

    geometries = tracked_geometries(tracked, masks)
    estimate = estimate_albedo(
        frames,
        masks,
        tracked.vertices,
        tracked.faces,
        tracked.face_material,
        tracked.num_head_vertices,
        tracked.head_R,
        tracked.head_t,
        tracked.K,
        weld=tracked.weld,
        settings=settings,
        tie_weights=tie,
        geometries=geometries,
        reference_vertices=template_face_region(template),
        pull=pull,
    )

    with atomic_directory(args.out) as tmp:
        figures = write_albedo_stage(tmp, estimate, frames, frame_ids)
        run.figures.update(figures, tracked_frames=tracking.count, neutral_frames=int(tracked.static.sum()))
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d frames (%d neutral, light shared), %d albedo unknowns, inlier fraction %.3f, light direction %s",
        args.out,
        len(frame_ids),
        int(tracked.static.sum()),
        figures["albedo_unknowns"],
        figures["inlier_fraction"] or 0.0,
        [round(v, 3) for v in figures["dominant_direction"]],
    )


if __name__ == "__main__":
    run_cli(main)

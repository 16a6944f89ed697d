"""Step 06_uv: T_mean, coverage, G_mean and per-frame ΔG in the template's UV atlas.

    python -m uravatar.steps.uv_unwrap --subject S \
        --landmarks results/subjects/S/01_landmarks --mesh-track results/subjects/S/04_mesh_track \
        --albedo results/subjects/S/05_albedo --atlas results/resources/uv_atlas_96x72x16_512.npz \
        --template-columns 96 --template-rows 72 --eye-segments 16 --uv-size 512 \
        --out results/subjects/S/06_uv

URAvatar Sec. 3.2.1 / 3.2.6: the de-lit frames of 05_albedo (with their confidence) projected
into the atlas and merged (``uravatar.appearance.uv_bake.unwrap_frames``: z-buffered, (n·v)²,
silhouette ramp, one Cauchy reweighting, push-pull fill of unseen texels); G_mean = the mean
tracked geometry of the neutral frames and ΔG = each frame's position map minus it
(``geometry_maps``). The frames are 05_albedo's (the valid ones). Writes <out>/t_mean.exr,
t_mean.png, coverage.png, weight.exr, face_region.png, g_mean.exr, g_mean.png, delta_g.npz,
delta_g.png, atlas.npz, manifest.json, and with --prior-uv-size the same maps in the prior's UV
layout under prior/ (docs/appearance_stages.md, 06_uv); the folder appears
atomically. Missing, corrupt or stale inputs: exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from uravatar.appearance import inputs as appearance_inputs
from uravatar.appearance.artifacts import UV_MAP_FILES, write_prior_maps, write_uv_stage
from uravatar.appearance.face_region import face_region_texels, template_face_region
from uravatar.appearance.inputs import Tracking
from uravatar.appearance.uv_atlas import UVAtlas, atlas_texels
from uravatar.appearance.uv_bake import BakeSettings
from uravatar.appearance.uv_maps import bake_subject_maps, tracked_geometries
from uravatar.geometry.head_template import HeadTemplate, head_template
from uravatar.io.atomic import atomic_directory
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start_single_threaded
from uravatar.studio.uv_layout import template_uv_atlas

STAGE = "uv_unwrap"
OUTPUTS = UV_MAP_FILES + ("atlas.npz",)
PRIOR_OUTPUTS = ("prior/t_mean.exr", "prior/t_mean.png", "prior/g_mean.exr", "prior/delta_g.npz")


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument(
        "--landmarks", type=Path, required=True, help="the subject's 01_landmarks folder (masks/)"
    )
    parser.add_argument(
        "--mesh-track", type=Path, required=True, help="the subject's 04_mesh_track folder (tracking.npz)"
    )
    parser.add_argument("--albedo", type=Path, required=True, help="the subject's 05_albedo folder")
    parser.add_argument("--atlas", type=Path, required=True, help="the template's UV atlas (uv_atlas rule)")
    add_template_arguments(parser)
    parser.add_argument(
        "--uv-size", type=int, required=True, help="texels per side (the scale preset's texture_size)"
    )
    parser.add_argument(
        "--prior-uv-size",
        type=int,
        default=None,
        help="also write T_mean, G_mean and ΔG in the prior's UV layout at this size (prior/)",
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _read_inputs(args: argparse.Namespace) -> tuple[HeadTemplate, Tracking, dict, np.ndarray, UVAtlas]:
    """(template, 05_albedo's frames' tracking, 05_albedo, their masks, the UV atlas), checked
    against each other."""
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    tracking = appearance_inputs.read_tracking(args.mesh_track, args.subject, STAGE)
    appearance_inputs.check_template(tracking, template, args.subject, STAGE)
    albedo = appearance_inputs.read_albedo(args.albedo, args.subject, STAGE)
    frame_ids = albedo["frame"]
    if not np.isin(frame_ids, tracking.frame[tracking.valid]).all():
        raise StageInputError(
            STAGE,
            args.subject,
            "05_albedo holds frames that 04_mesh_track does not track",
            f"rerun albedo on the current 04_mesh_track (delete results/subjects/{args.subject}/05_albedo)",
        )
    tracked = tracking.select(frame_ids)
    masks = appearance_inputs.read_masks(
        args.landmarks, frame_ids, args.subject, STAGE, albedo["albedo"].shape[1:3]
    )
    atlas = appearance_inputs.read_uv_atlas(args.atlas, template, args.uv_size, args.subject, STAGE)
    return template, tracked, albedo, masks, atlas


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start_single_threaded(args, STAGE)

    template, tracked, albedo, masks, atlas = _read_inputs(args)
    frame_ids = albedo["frame"]
    settings = BakeSettings()
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "template": [args.template_columns, args.template_rows, args.eye_segments],
            "uv_size": args.uv_size,
            "settings": settings,
            "input_paths": {
                "tracking": args.mesh_track / "tracking.npz",
                "albedo": args.albedo / "albedo",
                "lighting": args.albedo / "lighting.npz",
                "masks": args.landmarks / "masks",
                "atlas": args.atlas,
            },
        },
    )
    for name, path in run.params["input_paths"].items():
        run.add_input(name, path)

    texels = atlas_texels(atlas)
    geometries = tracked_geometries(tracked, masks)
    t_mean, g_mean, delta_g = bake_subject_maps(
        albedo["albedo"], albedo["confidence"], tracked, texels, settings, geometries
    )
    face_texels = face_region_texels(
        texels.face, texels.barycentrics, tracked.faces, template_face_region(template)
    )
    prior_maps = None
    if args.prior_uv_size:
        # The prior reads the template grid's own UV layout (docs/studio_capture.md, s02_uv).
        prior_texels = atlas_texels(template_uv_atlas(template, args.prior_uv_size))
        prior_maps = bake_subject_maps(
            albedo["albedo"], albedo["confidence"], tracked, prior_texels, settings, geometries
        )

    with atomic_directory(args.out) as tmp:
        figures = write_uv_stage(tmp, t_mean, g_mean, delta_g, face_texels, texels.covered, atlas, frame_ids)
        run.figures.update(
            figures,
            frames=int(len(frame_ids)),
            g_mean_frames=int(tracked.static.sum()) or int(len(frame_ids)),
        )
        if prior_maps is not None:
            write_prior_maps(tmp / "prior", *prior_maps, frame_ids)
            run.figures.update(prior_uv_size=args.prior_uv_size)
        for name in OUTPUTS + (PRIOR_OUTPUTS if prior_maps is not None else ()):
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d frames into %d² texels, face coverage %.1f%%, chart coverage %.1f%%, max |ΔG| %.1f mm",
        args.out,
        len(frame_ids),
        args.uv_size,
        100 * figures["coverage_face"],
        100 * figures["coverage_charts"],
        1000 * figures["delta_g_max_m"],
    )


if __name__ == "__main__":
    run_cli(main)

"""Studio step s02_uv: albedo of the fully lit frames, then T_mean, G_mean and ΔG in the prior's
UV layout, and the table of training samples.

    python -m uravatar.steps.studio_uv --subject S --capture results/synthetic/studio/S/capture \
        --track results/studio/S/s01_track --template-columns 96 --template-rows 72 --eye-segments 16 \
        --uv-size 64 --out results/studio/S/s02_uv

The albedo is the phone scans' (``uravatar.appearance.albedo``, URAvatar uses one algorithm for
both): one shared albedo and SH illumination over every camera of the frames with all lights on;
the rig is fixed in the world, so their light is one SH in the world frame, turned into each
frame's head frame. T_mean bakes the de-lit views into the template's own UV layout
(``uravatar.studio.uv_layout``), G_mean is the mean tracked geometry and ΔG each frame's offset
from it. Writes <out>/t_mean.exr, t_mean.png, coverage.png, weight.exr, face_region.png,
g_mean.exr, g_mean.png, delta_g.npz, delta_g.png, albedo_sheet.png, lighting.npz, samples.npz
and manifest.json (docs/studio_capture.md); the folder appears atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from uravatar.appearance.albedo import estimate_albedo
from uravatar.appearance.albedo_settings import AlbedoEstimate, AlbedoSettings
from uravatar.appearance.artifacts import UV_MAP_FILES, write_albedo_stage, write_uv_stage
from uravatar.appearance.face_region import face_region_texels, template_face_region
from uravatar.appearance.geometry_maps import geometry_maps
from uravatar.appearance.screen import ScreenGeometry, frame_geometries
from uravatar.appearance.uv_atlas import atlas_texels
from uravatar.appearance.uv_bake import BakeSettings, UnwrapResult, unwrap_frames
from uravatar.geometry.head_template import HeadTemplate, head_template
from uravatar.geometry.prior_layout import PRIOR_LAYOUT
from uravatar.io.arrays import load_npz
from uravatar.io.atomic import atomic_directory
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start_single_threaded
from uravatar.studio.capture import StudioBundle, read_studio_bundle, read_views
from uravatar.studio.samples import write_samples
from uravatar.studio.uv_layout import template_uv_atlas

STAGE = "studio_uv"
OUTPUTS = UV_MAP_FILES + ("albedo_sheet.png", "lighting.npz", "samples.npz")
TRACK_KEYS = ("vertices", "head_R", "head_t", "K", "valid", "faces", "frame_of", "view_of")


def _read_track(folder: Path, subject: str) -> tuple[dict, dict]:
    fix = f"rerun studio_track (delete results/studio/{subject}/s01_track)"
    out = []
    for name, keys in (
        ("tracking.npz", TRACK_KEYS),
        ("poses.npz", ("R", "t", "valid", "neck", "gaze", "gaze_valid")),
    ):
        path = folder / name
        try:
            data = load_npz(path)
        except (OSError, ValueError) as exc:
            raise StageInputError(STAGE, subject, f"{path} is missing or unreadable ({exc})", fix) from exc
        missing = [k for k in keys if k not in data]
        if missing:
            raise StageInputError(STAGE, subject, f"{path} lacks {missing}", fix)
        out.append(data)
    return out[0], out[1]


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--capture", type=Path, required=True, help="the studio capture bundle")
    parser.add_argument("--track", type=Path, required=True, help="the subject's s01_track folder")
    add_template_arguments(parser)
    parser.add_argument(
        "--uv-size", type=int, required=True, help="texels per side of the prior's input maps"
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _lit_views(
    args: argparse.Namespace, bundle: StudioBundle, track: dict, template: HeadTemplate
) -> np.ndarray:
    """The tracked observations (frame × view) lit by every light, checked against the template."""
    if track["vertices"].shape[1] != template.vertices.shape[0]:
        raise StageInputError(
            STAGE,
            args.subject,
            f"s01_track has {track['vertices'].shape[1]} vertices, the template {template.vertices.shape[0]}",
            f"rerun studio_track with the same template sizes (delete results/studio/{args.subject}/s01_track)",
        )
    frame_of, valid = track["frame_of"], track["valid"].astype(bool)
    lit = np.flatnonzero(valid & bundle.lights.full_on[frame_of])
    if lit.size < 2:
        raise StageInputError(
            STAGE,
            args.subject,
            f"only {lit.size} tracked views have all lights on",
            "the capture needs fully lit frames (pattern lighting every light) with a head pose",
        )
    return lit


def _albedo(
    args: argparse.Namespace,
    bundle: StudioBundle,
    track: dict,
    poses: dict,
    template: HeadTemplate,
    lit: np.ndarray,
) -> tuple[AlbedoEstimate, np.ndarray, list[ScreenGeometry]]:
    """The fully lit observations' shared albedo (the rig's light one SH in the world), their
    images and screen geometry."""
    frame_of, view_of = track["frame_of"], track["view_of"]
    frames_lit = np.unique(frame_of[lit])
    images, masks = read_views(bundle, frames_lit, args.subject, STAGE)
    row = {int(f): i for i, f in enumerate(frames_lit)}
    obs_images = np.stack([images[row[int(frame_of[o])], view_of[o]] for o in lit])
    obs_masks = np.stack([masks[row[int(frame_of[o])], view_of[o]] for o in lit])
    vertices = track["vertices"][lit].astype(np.float64)
    faces = np.asarray(track["faces"], np.int64)
    head_R, head_t, K = track["head_R"][lit], track["head_t"][lit], track["K"][lit]
    weld = template.rig.weld
    geometries = frame_geometries(
        vertices, faces, head_R, head_t, K, bundle.width, bundle.height, obs_masks, weld
    )
    # The rig is fixed in the world: one SH there, seen in frame f's head frame through R_f^T.
    world_to_head = np.transpose(poses["R"][frame_of[lit]], (0, 2, 1))
    estimate = estimate_albedo(
        obs_images,
        obs_masks,
        vertices,
        faces,
        template.face_material,
        template.num_head_vertices,
        head_R,
        head_t,
        K,
        weld=weld,
        tie_weights=np.full(lit.size, np.inf),
        reference_rotations=world_to_head,
        geometries=geometries,
        reference_vertices=template_face_region(template),
    )
    return estimate, obs_images, geometries


def _maps(
    args: argparse.Namespace,
    bundle: StudioBundle,
    track: dict,
    poses: dict,
    template: HeadTemplate,
    lit: np.ndarray,
    estimate: AlbedoEstimate,
    geometries: list[ScreenGeometry],
) -> tuple[UnwrapResult, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(T_mean baked from the lit views' albedo, G_mean over the frames with a head pose, ΔG of
    every frame's first view, the face region's texels, the covered texels) in the template grid's
    UV layout."""
    frame_of = track["frame_of"]
    vertices = track["vertices"][lit].astype(np.float64)
    faces = np.asarray(track["faces"], np.int64)
    head_R, head_t, K = track["head_R"][lit], track["head_t"][lit], track["K"][lit]
    texels = atlas_texels(template_uv_atlas(template, args.uv_size))
    t_mean = unwrap_frames(
        estimate.screen_albedo,
        estimate.confidence,
        vertices,
        faces,
        head_R,
        head_t,
        K,
        texels,
        weld=template.rig.weld,
        settings=BakeSettings(),
        geometries=geometries,
    )
    first_view = np.array([np.flatnonzero(frame_of == f)[0] for f in range(bundle.frames)])
    g_mean, delta_g = geometry_maps(
        track["vertices"][first_view], faces, texels, mean_frames=poses["valid"].astype(bool)
    )
    face_texels = face_region_texels(texels.face, texels.barycentrics, faces, template_face_region(template))
    return t_mean, g_mean, delta_g, face_texels, texels.covered


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start_single_threaded(args, STAGE)

    bundle = read_studio_bundle(args.capture, args.subject, STAGE)
    track, poses = _read_track(args.track, args.subject)
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    lit = _lit_views(args, bundle, track, template)
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "template": [args.template_columns, args.template_rows, args.eye_segments],
            "uv_size": args.uv_size,
            "albedo": AlbedoSettings(),
            "bake": BakeSettings(),
        },
    )
    for name in ("capture.json", "calibration.json", "lights.json"):
        run.add_input(name, args.capture / name)
    run.add_input("images", args.capture / "images")
    run.add_input("tracking", args.track / "tracking.npz")
    run.add_input("poses", args.track / "poses.npz")

    estimate, obs_images, geometries = _albedo(args, bundle, track, poses, template, lit)
    t_mean, g_mean, delta_g, face_texels, covered = _maps(
        args, bundle, track, poses, template, lit, estimate, geometries
    )
    valid = track["valid"].astype(bool)

    with atomic_directory(args.out) as tmp:
        albedo_figures = write_albedo_stage(tmp, estimate, obs_images, lit, per_frame=False)
        figures = write_uv_stage(
            tmp,
            t_mean,
            g_mean,
            delta_g,
            face_texels,
            covered,
            None,
            np.arange(bundle.frames),
            PRIOR_LAYOUT.name,
        )
        samples = write_samples(
            tmp / "samples.npz",
            bundle,
            poses,
            valid.reshape(bundle.frames, bundle.views)
            if len(valid) == bundle.frames * bundle.views
            else None,
        )
        run.figures.update(
            figures,
            lit_views=int(lit.size),
            inlier_fraction=albedo_figures.get("inlier_fraction"),
            samples=samples,
            frames=bundle.frames,
            views=bundle.views,
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: albedo from %d fully lit views, maps %d², %d training samples, face coverage %.1f%%",
        args.out,
        lit.size,
        args.uv_size,
        samples,
        100 * figures["coverage_face"],
    )


if __name__ == "__main__":
    run_cli(main)

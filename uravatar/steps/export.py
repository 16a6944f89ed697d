"""Step 10_export: the personalized avatar as a portable bundle plus standard files and previews
(URAvatar Sec. 3.3, Fig. 1: a drivable, relightable avatar).

    python -m uravatar.steps.export --subject S --model results/subjects/S/09_finetune \
        --uv results/subjects/S/06_uv --light-fit results/subjects/S/08_light_fit \
        [--driver-uv results/studio/studio_006/s02_uv] \
        [--preset-environments sky_sun indoor_window studio_colored] --out results/subjects/S/10_export

Writes into <out> (the folder appears atomically; docs/export.md):
bundle/ (``uravatar.avatar.bundle``: weights, identity maps, fitted lights, bundle.json), and from
the bundle as loaded back: avatar.ply and avatar_srgb.ply (the neutral avatar baked for the
frontal view under the fitted lights, 3DGS degree 0, linear / sRGB colours), guide_mesh.glb,
environment.exr (the fitted lights, lat-long), relit.png (the avatar under each environment from
three views), environments.png, turntable.mp4, driving.mp4 + driving.png (expression codes of
--driver-uv's ΔG maps, a gaze sweep, a neck sweep), viewer/ (a static web page that relights and
drives the avatar: ``uravatar.avatar.viewer_data``; ``uravatar view SUBJECT`` serves it) and
manifest.json (figures: gaussians, ply_max_abs_error, frame counts).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from uravatar.appearance.light_init import lights_latlong
from uravatar.avatar.avatar import Avatar
from uravatar.avatar.bake import BakedGaussians, bake_gaussians, baked_ply_error, write_baked_ply
from uravatar.avatar.bundle import BUNDLE_FORMAT, BUNDLE_VERSION, load_bundle, write_bundle
from uravatar.avatar.guide_export import guide_mesh, write_guide_mesh
from uravatar.avatar.relight import (
    FITTED,
    NamedEnvironment,
    environment_thumbnail,
    library_environment,
    lights_power,
    relit_sheet,
)
from uravatar.avatar.sequences import (
    DrivingState,
    SequenceSettings,
    driving_states,
    read_driver_delta_g,
    render_states,
    turntable,
)
from uravatar.avatar.viewer_data import ViewerSettings, write_viewer
from uravatar.avatar.views import ViewSettings, orbit_camera
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.atomic import atomic_directory
from uravatar.io.errors import StageInputError
from uravatar.io.images import contact_sheet, write_exr, write_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.io.mp4 import write_mp4
from uravatar.personalize.light_fit import LIGHTS_FILE
from uravatar.render.environments import PROCEDURAL_ENVIRONMENTS
from uravatar.render.prefiltered_environment import latlong_block_lights
from uravatar.steps._common import base_parser, run_cli, start

STAGE = "export"
OUTPUTS = (
    "bundle",
    "avatar.ply",
    "avatar_srgb.ply",
    "guide_mesh.glb",
    "environment.exr",
    "relit.png",
    "environments.png",
    "turntable.mp4",
    "driving.mp4",
    "driving.png",
    "viewer",
)
ENVIRONMENT_HEIGHT = 64  # lat-long rows of environment.exr (as 08_light_fit's lights.exr)
RELIT_YAWS = (-40.0, 0.0, 40.0)  # the three views of relit.png: both three-quarter views and frontal
STRIP_FRAMES = 10  # frames of driving.png, spread over the driving video


def _environments(avatar: Avatar, names: list[str], subject: str) -> list[NamedEnvironment]:
    unknown = [name for name in names if name not in PROCEDURAL_ENVIRONMENTS]
    if unknown:
        raise StageInputError(
            STAGE,
            subject,
            f"unknown preset environments {unknown}",
            f"choose among {', '.join(PROCEDURAL_ENVIRONMENTS)}",
        )
    power = lights_power(avatar.lights)
    out = [
        NamedEnvironment(
            FITTED, avatar.fitted_environment(), lights_latlong(avatar.lights, ENVIRONMENT_HEIGHT)
        )
    ]
    return out + [library_environment(name, power) for name in names]


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument(
        "--model",
        type=Path,
        required=True,
        help="a model folder (model.pt + model.json): 09_finetune, or results/prior/train for the zero-shot avatar",
    )
    parser.add_argument("--uv", type=Path, required=True, help="the subject's 06_uv folder (prior/ maps)")
    parser.add_argument("--light-fit", type=Path, required=True, help="the subject's 08_light_fit folder")
    parser.add_argument(
        "--driver-uv",
        type=Path,
        default=None,
        help="a studio subject's s02_uv folder whose ΔG maps drive the demo",
    )
    parser.add_argument(
        "--preset-environments",
        required=True,
        nargs="*",
        help="library environments of relit.png",
    )
    parser.add_argument(
        "--size",
        required=True,
        type=int,
        help="render size (square pixels) of the previews and the bake",
    )
    parser.add_argument("--turntable-frames", required=True, type=int)
    parser.add_argument(
        "--sweep-frames",
        required=True,
        type=int,
        help="frames of each of the gaze and neck sweeps",
    )
    parser.add_argument(
        "--viewer-frames",
        required=True,
        type=int,
        help="driving frames the browser viewer can show (about 6.4 MB each)",
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _check_sizes(args: argparse.Namespace) -> None:
    if args.size < 16:
        raise StageInputError(
            STAGE, args.subject, f"--size {args.size} is too small to show a face", "pass --size 64 or more"
        )
    if min(args.turntable_frames, args.sweep_frames, args.viewer_frames) < 1:
        raise StageInputError(
            STAGE,
            args.subject,
            f"--turntable-frames {args.turntable_frames} / --sweep-frames {args.sweep_frames} / "
            f"--viewer-frames {args.viewer_frames} must be at least 1",
            "pass positive frame counts",
        )


def _write_bake(tmp: Path, avatar: Avatar, size: int) -> tuple[BakedGaussians, float]:
    """avatar.ply, avatar_srgb.ply and guide_mesh.glb of the neutral avatar seen from the front;
    the baked PLY's largest error against the render."""
    neutral, ahead, straight = avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3)
    front = orbit_camera(0.0, size)
    baked = bake_gaussians(avatar, neutral, ahead, straight, front)
    write_baked_ply(tmp / "avatar.ply", baked)
    write_baked_ply(tmp / "avatar_srgb.ply", baked, colour_space="srgb")
    ply_error = baked_ply_error(avatar, tmp / "avatar.ply", neutral, ahead, straight, front)
    write_guide_mesh(tmp / "guide_mesh.glb", guide_mesh(avatar, neutral, ahead, straight))
    return baked, ply_error


def _write_relit(tmp: Path, avatar: Avatar, args: argparse.Namespace) -> list[NamedEnvironment]:
    """environment.exr, relit.png and environments.png; the environments, the fitted one first."""
    environments = _environments(avatar, args.preset_environments, args.subject)
    write_exr(tmp / "environment.exr", environments[0].latlong, half=False)
    write_png(tmp / "relit.png", relit_sheet(avatar, environments, RELIT_YAWS, args.size))
    thumbnails = [environment_thumbnail(e.latlong, 2 * args.size) for e in environments]
    write_png(tmp / "environments.png", contact_sheet(thumbnails, 1, [e.name for e in environments]))
    return environments


def _write_driving(
    tmp: Path, avatar: Avatar, driver: np.ndarray | None, settings: SequenceSettings, front: PinholeCamera
) -> tuple[list[DrivingState], list[np.ndarray]]:
    """driving.mp4 and driving.png; the driving states and their frames."""
    states = driving_states(avatar, avatar.expression_code(driver) if driver is not None else None, settings)
    frames = render_states(avatar, states, front)
    write_mp4(tmp / "driving.mp4", frames, settings.fps)
    picks = np.unique(np.linspace(0, len(frames) - 1, min(STRIP_FRAMES, len(frames))).round().astype(int))
    write_png(
        tmp / "driving.png",
        contact_sheet(
            [frames[i] for i in picks], len(picks), [states[i].label or f"frame {i}" for i in picks]
        ),
    )
    return states, frames


def _write_viewer(
    tmp: Path,
    args: argparse.Namespace,
    avatar: Avatar,
    states: list[DrivingState],
    front: PinholeCamera,
    environments: list[NamedEnvironment],
) -> dict:
    viewer_environments = [(FITTED, avatar.lights, environment_thumbnail(environments[0].latlong, 256))] + [
        (e.name, latlong_block_lights(e.latlong, 32), environment_thumbnail(e.latlong, 256))
        for e in environments[1:]
    ]
    return write_viewer(
        tmp / "viewer",
        args.subject,
        avatar,
        states,
        front,
        viewer_environments,
        ViewSettings().target,
        ViewerSettings(frames=args.viewer_frames),
    )


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)
    _check_sizes(args)

    sources = Avatar.from_stages(args.model, args.uv, args.light_fit, args.subject, STAGE)
    driver = read_driver_delta_g(args.driver_uv, args.subject, STAGE) if args.driver_uv else None
    settings = SequenceSettings(
        turntable_frames=args.turntable_frames, gaze_frames=args.sweep_frames, neck_frames=args.sweep_frames
    )
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "size": args.size,
            "preset_environments": args.preset_environments,
            "sequences": settings,
            "bundle": f"{BUNDLE_FORMAT} v{BUNDLE_VERSION}",
        },
    )
    for name, path in (
        ("model", args.model / "model.pt"),
        ("maps", args.uv / "prior"),
        ("lights", args.light_fit / LIGHTS_FILE),
    ):
        run.add_input(name, path)
    if args.driver_uv:
        run.add_input("driver", args.driver_uv / "delta_g.npz")

    with atomic_directory(args.out) as tmp:
        write_bundle(tmp / "bundle", args.subject, args.model, sources.t_mean, sources.g_mean, sources.lights)
        # everything below comes from the bundle as a user loads it
        avatar = load_bundle(tmp / "bundle", STAGE)
        baked, ply_error = _write_bake(tmp, avatar, args.size)
        environments = _write_relit(tmp, avatar, args)
        turntable_frames = turntable(avatar, args.size, settings)
        write_mp4(tmp / "turntable.mp4", turntable_frames, settings.fps)
        front = orbit_camera(0.0, args.size)
        states, frames = _write_driving(tmp, avatar, driver, settings, front)
        viewer = _write_viewer(tmp, args, avatar, states, front, environments)
        run.figures.update(
            gaussians=baked.count,
            ply_max_abs_error=ply_error,
            environments=[e.name for e in environments],
            driver_codes=0 if driver is None else int(len(driver)),
            turntable_frames=len(turntable_frames),
            driving_frames=len(frames),
            viewer_frames=len(viewer["frames"]),
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d Gaussians, baked PLY within %.2g of the render, %d driving frames",
        args.out,
        baked.count,
        ply_error,
        len(frames),
    )


if __name__ == "__main__":
    run_cli(main)

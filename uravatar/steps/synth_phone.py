"""Step: generate a synthetic phone-scan subject with held-out relighting captures.

    python -m uravatar.steps.synth_phone --subject demo --seed 7 \
        --environment sky_sun=results/synthetic/environments/sky_sun.exr \
        --heldout indoor_window=...exr --heldout studio_colored=...exr \
        --preset-json '{...}' --out results/synthetic/phone/demo

Writes <out>/capture (what the phone recorded), <out>/ground_truth (hidden truth),
<out>/heldout/<env> (relighting captures for evaluation), <out>/contact_sheet.png and
<out>/manifest.json. The folder appears atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_linear_image, write_exr
from uravatar.io.manifest import StageRun
from uravatar.steps._common import add_preset_argument, base_parser, preset_from, run_cli, start
from uravatar.synth.light_transport import LIGHT_TRANSPORTS, LightTransport
from uravatar.synth.phone_scan import (
    CAPTURES,
    PhoneScanSettings,
    render_heldout,
    render_phone_scan,
)
from uravatar.synth.subject import build_subject
from uravatar.synth.writers import subject_record, write_contact_sheet, write_heldout, write_phone_capture

STAGE = "synth_phone"


def _named_path(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=PATH, got {text!r}")
    return name, Path(path)


def _load_environment(subject: str, name: str, path: Path):
    try:
        env = read_linear_image(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is the user's file
        raise StageInputError(
            STAGE,
            subject,
            f"cannot read environment {name!r} from {path} ({exc})",
            "point the sheet's environment column at a lat-long EXR or HDR file",
        ) from exc
    if env.ndim != 3 or env.shape[1] != 2 * env.shape[0]:
        raise StageInputError(
            STAGE,
            subject,
            f"environment {path} is {env.shape[1]}x{env.shape[0]}, not a 2:1 lat-long map",
            "supply an equirectangular (lat-long) EXR/HDR",
        )
    bad = int((~np.isfinite(env)).any(axis=-1).sum())
    if bad:
        raise StageInputError(
            STAGE,
            subject,
            f"environment {path} has {bad} pixels that are NaN or infinite",
            "repair or re-export the environment map (every pixel finite, non-negative radiance)",
        )
    return env


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument(
        "--environment", type=_named_path, required=True, help="NAME=PATH of the scan's lighting"
    )
    parser.add_argument(
        "--heldout", type=_named_path, action="append", default=[], help="NAME=PATH, repeatable"
    )
    parser.add_argument(
        "--capture",
        required=True,
        choices=CAPTURES,
        help="orbit: the phone orbits a still head, then expressions; still_camera: a still phone, the head turns and talks (no segment labels)",
    )
    parser.add_argument(
        "--light-transport",
        choices=LIGHT_TRANSPORTS,
        required=True,
        help="rasterized: the fast ground truth; path_traced: Mitsuba 3 with subsurface scattering and interreflection",
    )
    parser.add_argument(
        "--path-traced-spp",
        type=int,
        required=True,
        help="samples per pixel of the path-traced ground truth",
    )
    parser.add_argument("--out", type=Path, required=True)
    add_preset_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)
    preset = preset_from(args)
    transport = LightTransport(args.light_transport, args.path_traced_spp)
    settings = PhoneScanSettings(capture=args.capture, light_transport=transport)
    env_name, env_path = args.environment
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "seed": args.seed,
            "environment": env_name,
            "heldout": [n for n, _ in args.heldout],
            "preset": preset,
            "settings": settings,
        },
    )
    env = _load_environment(args.subject, env_name, env_path)
    heldout = [(name, _load_environment(args.subject, name, path)) for name, path in args.heldout]
    run.add_input("environment", env_path)
    for name, path in args.heldout:
        run.add_input(f"heldout_{name}", path)

    subject = build_subject(args.seed, preset)
    with atomic_directory(args.out) as tmp:
        total = preset.neutral_frames + preset.expression_frames
        frames = tqdm(
            render_phone_scan(subject, env, preset, settings, args.seed),
            total=total,
            desc=f"{args.subject} phone scan",
            mininterval=2.0,
        )
        previews = write_phone_capture(
            tmp / "capture",
            tmp / "ground_truth",
            args.subject,
            subject,
            frames,
            preset.phone_fps,
            preset.phone_width,
            preset.phone_height,
            settings,
            args.seed,
        )
        write_exr(tmp / "ground_truth" / "environment.exr", env, half=False)
        heldout_previews = []
        exposures = {}
        for name, henv in tqdm(heldout, desc=f"{args.subject} held-out relighting", mininterval=2.0):
            frames_h, exposure = render_heldout(subject, henv, preset, settings.exposure_target, transport)
            heldout_previews.append(
                write_heldout(
                    tmp / "heldout" / name,
                    tmp / "ground_truth" / "heldout" / name,
                    name,
                    frames_h,
                    exposure,
                    settings.landmark_noise_px,
                    args.seed,
                )
            )
            write_exr(tmp / "ground_truth" / "heldout" / name / "environment.exr", henv, half=False)
            exposures[name] = exposure
        atomic_write_json(
            tmp / "ground_truth" / "subject.json",
            subject_record(subject, environment=env_name, heldout_exposure=exposures),
        )
        labels = [f"frame {i}" for i in range(len(previews))] + [f"held-out {n}" for n, _ in heldout]
        # Held-out views are square; the sheet resizes tiles to the first frame's size.
        write_contact_sheet(tmp / "contact_sheet.png", previews + heldout_previews, 4, labels)
        run.figures.update(
            frames=total,
            heldout_environments=len(heldout),
            head_vertices=subject.rig.num_head_vertices,
            triangles=int(subject.rig.faces.shape[0]),
        )
        run.add_output("capture", tmp / "capture")
        run.write(tmp / "manifest.json")
    log.info("wrote %s: %d frames, %d held-out environments", args.out, total, len(heldout))


if __name__ == "__main__":
    run_cli(main)

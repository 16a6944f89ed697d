"""Step: write one procedural HDR environment as a lat-long EXR plus a PNG preview.

    python -m uravatar.steps.synth_environment --name sky_sun --seed 0 --width 128 \
        --exr env.exr --preview env.png --manifest manifest.json
"""

from __future__ import annotations

from pathlib import Path

from uravatar.io.images import write_exr, write_preview_png
from uravatar.io.manifest import StageRun
from uravatar.render.environments import PROCEDURAL_ENVIRONMENTS, procedural_environment
from uravatar.steps._common import base_parser, run_cli, start

PREVIEW_EXPOSURE = 1.0


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--name", required=True, choices=PROCEDURAL_ENVIRONMENTS)
    parser.add_argument("--seed", required=True, type=int)
    parser.add_argument("--width", type=int, required=True)
    parser.add_argument("--exr", type=Path, required=True)
    parser.add_argument("--preview", type=Path, required=True)
    parser.add_argument("--manifest", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start(args, "synth_environment")
    run = StageRun(
        stage="synth_environment",
        subject=args.name,
        params={"name": args.name, "seed": args.seed, "width": args.width},
    )
    env = procedural_environment(args.name, args.width, args.seed)
    write_exr(args.exr, env, half=False)
    write_preview_png(args.preview, env / max(float(env.mean()) * 4.0, 1e-6), PREVIEW_EXPOSURE)
    run.figures.update(mean_radiance=float(env.mean()), max_radiance=float(env.max()))
    run.add_output("environment", args.exr)
    run.write(args.manifest)
    log.info("wrote %s (%dx%d, mean radiance %.3f)", args.exr, env.shape[1], env.shape[0], env.mean())


if __name__ == "__main__":
    run_cli(main)

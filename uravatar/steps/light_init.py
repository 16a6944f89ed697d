"""Step 07_light_init: N distant lights initialised from the albedo stage's illumination estimate.

    python -m uravatar.steps.light_init --subject S --albedo results/subjects/S/05_albedo \
        --count 512 --out results/subjects/S/07_light_init \
        [--reference-environment results/synthetic/environments/sky_sun.exr]

URAvatar Sec. 3.3.1: the light fit optimises N = 512 distant lights "uniformly distributed on the
sphere", initialised here from 05_albedo's shared SH (the neutral orbit's head-frame light) by
``uravatar.appearance.light_init.sh_to_lights`` (non-negative, smooth intensities whose SH
matches it). ``--reference-environment`` (optional) is a lat-long map of the light the scan
was taken in, in the neutral orbit's head frame (for the synthetic world: the environment it was
rendered with; its world frame is the neutral head frame), known to the operator; it is drawn
beside the lights in comparison.png and used for nothing else: the lights never depend on it.
Ground truth is never read (a path inside ground_truth/ is refused). Writes <out>/lights_init.npz,
<out>/lights.exr, <out>/comparison.png, <out>/manifest.json (docs/appearance_stages.md,
07_light_init); the folder appears atomically. Missing or corrupt inputs: exit status 2.
"""

from __future__ import annotations

from pathlib import Path

from uravatar.appearance import inputs as appearance_inputs
from uravatar.appearance.artifacts import LIGHTS_FILE, write_light_init_stage
from uravatar.appearance.light_init import LightInitSettings, sh_to_lights
from uravatar.io.atomic import atomic_directory
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import base_parser, run_cli, start_single_threaded

STAGE = "light_init"
OUTPUTS = (LIGHTS_FILE, "lights.exr", "comparison.png")
REFERENCE_LABEL = "capture environment"


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument(
        "--albedo", type=Path, required=True, help="the subject's 05_albedo folder (lighting.npz)"
    )
    parser.add_argument(
        "--count",
        required=True,
        type=int,
        help="number of distant lights (the paper's N = 512)",
    )
    parser.add_argument(
        "--reference-environment",
        type=Path,
        default=None,
        help="lat-long map of the scan's known lighting (head frame of the neutral orbit), for comparison.png only",
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start_single_threaded(args, STAGE)

    if args.count < 1:
        raise StageInputError(
            STAGE,
            args.subject,
            f"--count is {args.count}",
            "ask for at least one light (config.yaml light_init/count)",
        )
    lighting = appearance_inputs.read_albedo(args.albedo, args.subject, STAGE, with_images=False)
    reference = None
    if args.reference_environment is not None:
        reference = appearance_inputs.read_reference_environment(
            args.reference_environment, args.subject, STAGE
        )
    settings = LightInitSettings(count=args.count)

    paths = {"lighting": args.albedo / "lighting.npz"}
    if args.reference_environment is not None:
        paths["reference_environment"] = args.reference_environment
    run = StageRun(stage=STAGE, subject=args.subject, params={"settings": settings, "input_paths": paths})
    for name, path in paths.items():
        run.add_input(name, path)

    lights = sh_to_lights(lighting["shared_sh"], settings)

    with atomic_directory(args.out) as tmp:
        figures = write_light_init_stage(
            tmp, lights, lighting["shared_sh"], reference, settings.preview_height, REFERENCE_LABEL
        )
        run.figures.update(
            figures, source_sh_degree=lighting["degree"], reference_shown=reference is not None
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d lights (%d active), total intensity %s, dominant direction %s%s",
        args.out,
        figures["lights"],
        figures["active_lights"],
        [round(v, 3) for v in figures["total_intensity"]],
        [round(v, 3) for v in figures["dominant_direction"]],
        ", reference environment shown" if reference is not None else "",
    )


if __name__ == "__main__":
    run_cli(main)

"""Step: generate one synthetic studio capture (multi-view, time-multiplexed point lights).

    python -m uravatar.steps.synth_studio --subject studio_000 --seed 1000 \
        --preset-json '{...}' --out results/synthetic/studio/studio_000

Writes <out>/capture (calibration, lights.json, linear EXR frames, masks, landmarks),
<out>/ground_truth, <out>/contact_sheet.png and <out>/manifest.json, atomically.
"""

from __future__ import annotations

from pathlib import Path

from uravatar.io.atomic import atomic_directory
from uravatar.io.manifest import StageRun
from uravatar.steps._common import add_preset_argument, base_parser, preset_from, run_cli, start
from uravatar.synth.studio import StudioSettings, render_studio
from uravatar.synth.subject import build_subject
from uravatar.synth.writers import write_contact_sheet, write_studio_capture

STAGE = "synth_studio"


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    add_preset_argument(parser)
    args = parser.parse_args(argv)
    log = start(args, STAGE)
    preset = preset_from(args)
    settings = StudioSettings()
    run = StageRun(
        stage=STAGE, subject=args.subject, params={"seed": args.seed, "preset": preset, "settings": settings}
    )
    subject = build_subject(args.seed, preset)
    capture = render_studio(subject, preset, settings, args.seed)
    with atomic_directory(args.out) as tmp:
        previews = write_studio_capture(
            tmp / "capture", tmp / "ground_truth", args.subject, subject, capture, args.seed
        )
        n_views = len(capture.cameras)
        labels = [
            f"f{f} cam{v:02d} {'all lights' if capture.frame_patterns[f] == 0 else '5 lights'}"
            for f in range(2)
            for v in range(n_views)
        ]
        write_contact_sheet(tmp / "contact_sheet.png", previews, n_views, labels[: len(previews)])
        run.figures.update(
            views=n_views,
            frames=len(capture.poses),
            lights=len(capture.light_positions),
            patterns=len(capture.patterns),
        )
        run.add_output("capture", tmp / "capture")
        run.write(tmp / "manifest.json")
    log.info("wrote %s: %d views x %d frames", args.out, n_views, len(capture.poses))


if __name__ == "__main__":
    run_cli(main)

"""Step 08_light_fit: the environment of a phone scan as N distant lights, fitted through the
frozen universal prior (URAvatar Sec. 3.3.1).

    python -m uravatar.steps.light_fit --subject S --prior results/prior/train \
        --ingest results/subjects/S/00_ingest --landmarks results/subjects/S/01_landmarks \
        --head-pose results/subjects/S/03_head_pose --mesh-track results/subjects/S/04_mesh_track \
        --uv results/subjects/S/06_uv --light-init results/subjects/S/07_light_init \
        --iterations 300 --frames 16 --out results/subjects/S/08_light_fit \
        [--reference-environment results/synthetic/environments/sky_sun.exr]

The prior is conditioned on the subject's T_mean / G_mean and each frame's ΔG and frozen; only
the lights' RGB intensities move, from 07_light_init's, non-negative, against the face-region L1
of the neutral-orbit frames (``uravatar.personalize.light_fit``). ``--reference-environment``
(synthetic subjects: the environment they were rendered with, an input the operator knows) is
drawn beside the lights, as in 07_light_init; the fit never reads it. Writes <out>/lights.npz
(directions, intensities, initial_intensities, frame), <out>/lights.exr (lat-long),
<out>/comparison.png (initial and fitted lights, the reference), <out>/renders.png (captured,
rendered with the initial and the fitted lights), <out>/loss.csv, <out>/loss.png and
<out>/manifest.json; the folder appears atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from uravatar.appearance import inputs as appearance_inputs  # noqa: E402
from uravatar.appearance.light_init import comparison_image, lights_latlong  # noqa: E402
from uravatar.evaluation.reenactment import tracked_split  # noqa: E402
from uravatar.io.atomic import atomic_directory  # noqa: E402
from uravatar.io.color import linear_to_srgb_uint8  # noqa: E402
from uravatar.io.images import contact_sheet, write_exr, write_png  # noqa: E402
from uravatar.io.manifest import MANIFEST_NAME, StageRun  # noqa: E402
from uravatar.model.checkpoint import load_prior  # noqa: E402
from uravatar.personalize.light_fit import (  # noqa: E402
    LIGHTS_FILE,
    LightFitResult,
    LightFitSettings,
    fit_lights,
    write_fitted_lights,
)
from uravatar.personalize.phone_data import PhoneStages, load_phone_subject  # noqa: E402
from uravatar.render.lighting import DistantLights  # noqa: E402
from uravatar.steps._common import base_parser, run_cli, start  # noqa: E402
from uravatar.training.prior_data import SubjectData  # noqa: E402

STAGE = "light_fit"
# A render must explain the face better than its mean colour does (fraction of that L1).
MAX_FLAT_RATIO = 0.9
OUTPUTS = (LIGHTS_FILE, "lights.exr", "comparison.png", "renders.png", "loss.csv", "loss.png")
PREVIEW_HEIGHT = 64


def _loss_plot(path: Path, history: list[dict], subject: str) -> None:
    fig, ax = plt.subplots(figsize=(5, 3), dpi=120)
    ax.plot([h["step"] for h in history], [h["l1"] for h in history], lw=1)
    ax.set(xlabel="step", ylabel="face-region L1 (batch)", title=f"{subject}: light fit")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--prior", type=Path, required=True, help="the prior_train output folder")
    for name in ("ingest", "landmarks", "head-pose", "mesh-track", "uv", "light-init"):
        parser.add_argument(f"--{name}", type=Path, required=True)
    parser.add_argument("--iterations", required=True, type=int)
    parser.add_argument("--smoothness", required=True, type=float)
    parser.add_argument(
        "--hold-out-reenactment",
        action="store_true",
        help="leave the self-reenactment frames out (uravatar.evaluation.reenactment; eval_real renders them)",
    )
    parser.add_argument(
        "--frames",
        required=True,
        type=int,
        help="neutral-orbit frames fitted (spread over the orbit)",
    )
    parser.add_argument("--reference-environment", type=Path, default=None)
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _write_figures(
    tmp: Path, result: LightFitResult, subject: SubjectData, frames: np.ndarray, reference: np.ndarray | None
) -> None:
    """lights.exr, comparison.png, renders.png, loss.csv and loss.png."""
    env = lights_latlong(DistantLights(result.directions, result.intensities), PREVIEW_HEIGHT)
    write_exr(tmp / "lights.exr", env, half=False)
    initial = DistantLights(result.directions, result.initial_intensities)
    top = comparison_image(lights_latlong(initial, PREVIEW_HEIGHT), reference, ("light init", "reference"))
    bottom = comparison_image(env, reference, ("light fit", "reference"))
    width = max(top.shape[1], bottom.shape[1])
    pad = lambda im: np.pad(im, ((0, 0), (0, width - im.shape[1]), (0, 0)))  # noqa: E731
    write_png(tmp / "comparison.png", np.concatenate([pad(top), pad(bottom)], axis=0))
    picks = np.unique(np.linspace(0, subject.count - 1, min(4, subject.count)).round().astype(int))
    tiles, labels = [], []
    for n in picks:
        tiles += [
            linear_to_srgb_uint8(subject.images[n].numpy()),
            linear_to_srgb_uint8(result.renders_initial[n]),
            linear_to_srgb_uint8(result.renders_final[n]),
        ]
        labels += [f"frame {frames[n]}", "light init", "light fit"]
    write_png(tmp / "renders.png", contact_sheet(tiles, 3, labels))
    pd.DataFrame(result.history).to_csv(tmp / "loss.csv", index=False, float_format="%.6g")
    _loss_plot(tmp / "loss.png", result.history, subject.name)


def _warnings(result: LightFitResult) -> list[str]:
    if result.flat_ratio < MAX_FLAT_RATIO:
        return []
    return [
        f"the fitted renders' face-region L1 {result.l1_final:.4f} is {result.flat_ratio:.2f} of a flat colour's ({result.l1_flat:.4f}; at most {MAX_FLAT_RATIO}): the prior conditioned on this scan does not draw its face (look at renders.png; likely the tracked geometry or 06_uv's maps)"
    ]


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)

    model, template, _ = load_prior(args.prior, args.subject, STAGE)
    reference = (
        appearance_inputs.read_reference_environment(args.reference_environment, args.subject, STAGE)
        if args.reference_environment
        else None
    )
    subject, face_masks, frames = load_phone_subject(
        args.subject,
        PhoneStages.from_args(args),
        template,
        model.config.gaussian_map_size,
        model.config.expression_input_size,
        args.frames,
        STAGE,
        exclude=tracked_split(args.mesh_track) if args.hold_out_reenactment else None,
    )
    settings = LightFitSettings(iterations=args.iterations, smoothness=args.smoothness)
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "settings": settings,
            "frames": args.frames,
            "hold_out_reenactment": args.hold_out_reenactment,
        },
    )
    for name, path in (
        ("prior", args.prior / "model.pt"),
        ("lights_init", args.light_init / "lights_init.npz"),
        ("tracking", args.mesh_track / "tracking.npz"),
        ("maps", args.uv / "prior"),
    ):
        run.add_input(name, path)
    if args.reference_environment is not None:
        run.add_input("reference_environment", args.reference_environment)

    result = fit_lights(model, subject, face_masks, settings)
    with atomic_directory(args.out) as tmp:
        write_fitted_lights(tmp, result, frames)
        _write_figures(tmp, result, subject, frames, reference)
        warnings = _warnings(result)
        for warning in warnings:
            log.warning("%s: %s", args.subject, warning)
        run.figures.update(
            frames=int(subject.count),
            lights=int(len(result.directions)),
            l1_initial=result.l1_initial,
            l1_final=result.l1_final,
            l1_flat=result.l1_flat,
            flat_ratio=result.flat_ratio,
            warnings=warnings,
            reference_shown=reference is not None,
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d lights fitted on %d frames, face-region L1 %.5f -> %.5f",
        args.out,
        len(result.directions),
        subject.count,
        result.l1_initial,
        result.l1_final,
    )


if __name__ == "__main__":
    run_cli(main)

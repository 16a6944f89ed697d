"""Step prior_train: the universal relightable prior trained on the studio corpus.

    python -m uravatar.steps.prior_train --model-preset tiny \
        --subject studio_000 results/synthetic/studio/studio_000/capture results/studio/studio_000/s01_track results/studio/studio_000/s02_uv \
        [--subject ...] --template-columns 96 --template-rows 72 --eye-segments 16 \
        --steps 600 --batch-size 4 --lr 5e-4 --checkpoint-every 50 \
        --work results/cache/prior_train --out results/prior --threads 2

    torchrun --standalone --nproc_per_node 2 -m uravatar.steps.prior_train ...   (data parallel)

Adam over every encoder and decoder (URAvatar Sec. 3.2.7; lr 5e-4 at paper scale), batches that
mix subjects, cameras, frames and light patterns (``uravatar.training.prior_task``). Checkpoints
go to --work every --checkpoint-every steps, outside the output folder, so a killed run resumes
from its last one when rerun (a workflow engine deletes the outputs of a failed job). At the end
<out>/ appears atomically with model.pt (state dict), model.json (what builds the network again),
loss.csv, loss.png, preview.png and manifest.json.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import torch

from uravatar.geometry.head_template import HeadTemplate, head_template
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.manifest import MANIFEST_NAME, StageRun, path_digest
from uravatar.model import LossWeights
from uravatar.model.checkpoint import model_description
from uravatar.model.config import ModelConfig, from_preset_name
from uravatar.steps._common import add_template_arguments, base_parser, run_cli
from uravatar.training import (
    LOSS_CSV_NAME,
    LOSS_PNG_NAME,
    MODEL_NAME,
    TrainSettings,
    block_means,
    cleanup_distributed,
    distributed_context,
    is_monotone_decreasing,
    train,
)
from uravatar.training.prior_data import PriorCorpus, load_subject
from uravatar.training.prior_task import PriorTask
from uravatar.training.task import TrainResult

STAGE = "prior_train"


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--model-preset", required=True, help="tiny, small or paper (uravatar.model.config)")
    parser.add_argument(
        "--gaussian-map-size",
        type=int,
        default=None,
        help="face Gaussian maps of this side instead of the preset's (a power of two; the subjects' s02_uv maps should be at least this size)",
    )
    parser.add_argument(
        "--subject",
        nargs=4,
        action="append",
        required=True,
        metavar=("NAME", "CAPTURE", "TRACK", "UV"),
        help="a training subject: its capture bundle, s01_track and s02_uv",
    )
    add_template_arguments(parser)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--batch-size", type=int, required=True, help="global batch (all processes)")
    parser.add_argument("--lr", type=float, required=True)
    parser.add_argument("--checkpoint-every", type=int, required=True)
    parser.add_argument(
        "--ssim-weight",
        required=True,
        type=float,
        help="weight of 1 - SSIM in L_rec (RGCA's 0.2)",
    )
    parser.add_argument(
        "--lr-final-fraction",
        required=True,
        type=float,
        help="cosine-decay the lr to this fraction over --steps (1: constant)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--work", type=Path, required=True, help="checkpoint folder (kept across failed runs)"
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _corpus(args: argparse.Namespace, config: ModelConfig, template: HeadTemplate) -> PriorCorpus:
    """The training subjects' samples (capture, s01_track, s02_uv), at the model's map sizes."""
    return PriorCorpus(
        [
            load_subject(
                name,
                Path(capture),
                Path(track),
                Path(uv),
                config.gaussian_map_size,
                config.expression_input_size,
                template.num_head_vertices,
            )
            for name, capture, track, uv in args.subject
        ]
    )


def _settings(args: argparse.Namespace, world_size: int) -> TrainSettings:
    return TrainSettings(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        checkpoint_every=args.checkpoint_every,
        seed=args.seed,
        threads=None if world_size > 1 else max(1, args.threads),
        lr_decay_steps=args.steps if args.lr_final_fraction < 1.0 else 0,
        lr_final_fraction=args.lr_final_fraction,
    )


def _write(
    tmp: Path, args: argparse.Namespace, run: StageRun, result: TrainResult, description: dict
) -> None:
    """The trained model and its figures out of --work, model.json and the loss's shape."""
    for name in (MODEL_NAME, LOSS_CSV_NAME, LOSS_PNG_NAME, "preview.png"):
        if (args.work / name).is_file():
            shutil.copy2(args.work / name, tmp / name)
            run.add_output(name, tmp / name)
    atomic_write_json(tmp / "model.json", description)
    losses = [float(row["loss"]) for row in result.history]
    window = max(1, len(losses) // 10)  # ten blocks: the per-step loss swings with the light pattern
    run.figures.update(
        loss_block_means=[round(float(v), 6) for v in block_means(losses, window)],
        loss_falls_monotonically=bool(is_monotone_decreasing(losses, window)),
    )


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.use_deterministic_algorithms(True)
    log = logging.getLogger(STAGE)

    context = distributed_context()
    try:
        config = from_preset_name(args.model_preset, args.gaussian_map_size)
        template = head_template(args.template_columns, args.template_rows, args.eye_segments)
        corpus = _corpus(args, config, template)
        weights = replace(LossWeights(), ssim=args.ssim_weight)
        task = PriorTask(corpus, config, template, weights)
        settings = _settings(args, context.world_size)
        description = model_description(
            args.model_preset,
            args.template_columns,
            args.template_rows,
            args.eye_segments,
            args.gaussian_map_size,
        )
        signature = {
            "model": description,
            "subjects": [s[0] for s in args.subject],
            "loss_weights": asdict(weights),
            # each subject's tracking and UV maps: a corpus re-tracked since a checkpoint was
            # written is another corpus (the captures are not hashed: a studio capture can be large,
            # and a changed capture reruns its tracking anyway)
            "data": {name: [path_digest(track), path_digest(uv)] for name, _, track, uv in args.subject},
        }
        if context.is_main:
            log.info(
                "training on %d subjects, %d samples, %d process(es)",
                len(corpus.subjects),
                corpus.count,
                context.world_size,
            )
        result = train(task, settings, args.work, context=context, signature=signature)
        if not context.is_main:
            return
        run = StageRun(
            stage=STAGE,
            subject="corpus",
            params={
                "model_preset": args.model_preset,
                "gaussian_map_size": config.gaussian_map_size,
                "settings": settings,
                "loss_weights": weights,
                "subjects": [s[0] for s in args.subject],
                "processes": context.world_size,
            },
        )
        for name, capture, track, uv in args.subject:
            run.add_input(f"{name}/samples", Path(uv) / "samples.npz")
            run.add_input(f"{name}/t_mean", Path(uv) / "t_mean.exr")
        with atomic_directory(args.out) as tmp:
            _write(tmp, args, run, result, description)
            run.figures.update(
                **result.figures(),
                samples=corpus.count,
                subjects=len(corpus.subjects),
                processes=context.world_size,
            )
            run.write(tmp / MANIFEST_NAME)
        log.info(
            "wrote %s: %d steps, loss %.4f (smoothed %.4f)%s",
            args.out,
            result.steps,
            result.final_loss,
            result.smoothed_final_loss,
            f", resumed from step {result.resumed_from}" if result.resumed_from else "",
        )
    finally:
        cleanup_distributed()


if __name__ == "__main__":
    run_cli(main)

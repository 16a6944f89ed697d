"""Step 09_finetune: the universal prior finetuned on one phone scan under its fitted lights
(URAvatar Sec. 3.3.2; the paper: lr 1e-4, 10k iterations).

    python -m uravatar.steps.finetune --subject S --prior results/prior/train \
        --ingest results/subjects/S/00_ingest --landmarks results/subjects/S/01_landmarks \
        --head-pose results/subjects/S/03_head_pose --mesh-track results/subjects/S/04_mesh_track \
        --uv results/subjects/S/06_uv --light-init results/subjects/S/07_light_init \
        --light-fit results/subjects/S/08_light_fit \
        --steps 300 --batch-size 2 --lr 1e-4 --checkpoint-every 25 --frames 24 \
        --texture-lr-scale 20 --part-lr-scale geometry_decoder=30 --geometry-weight 1.0 --face-weight 10 --texture-smoothness 1 \
        --light-response-tie 300 \
        --work results/cache/finetune/S --out results/subjects/S/09_finetune [--vgg-weights vgg16.pth]

Every encoder and decoder trains on the scan's frames (neutral orbit and expressions) with the
fitted lights frozen: L_rec + L_reg + λ_kl L_kl + L_alpha + L_perc
(``uravatar.personalize.finetune``; L_perc is a VGG-16 feature loss only with --vgg-weights, a
local file, else a documented substitute, recorded in the manifest). Checkpoints go to --work so
a killed run resumes. With --texture-lr-scale above 0 the subject's T_mean is trained too
(``uravatar.personalize.personal_texture``) and written as <out>/t_mean.exr, which the avatar
reads in place of 06_uv's; --part-lr-scale trains named parts of the prior faster (the
guide-mesh decoder, so held-out expressions' guide mesh follows the tracking) and
--geometry-weight weighs L_geo; --face-weight an L1 over the face region beside L_rec's;
--texture-smoothness the total variation of the change to T_mean; --light-response-tie the tie of
the decoders' light response to the prior's (``uravatar.personalize.light_response_tie``). <out>/ appears atomically with model.pt, model.json, lights.npz (the
frozen lights), [t_mean.exr,] loss.csv, loss.png, preview.png and manifest.json.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from uravatar.evaluation.reenactment import tracked_split  # noqa: E402
from uravatar.geometry.head_template import HeadTemplate
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import MANIFEST_NAME, StageRun, path_digest
from uravatar.model import LossWeights
from uravatar.model.checkpoint import load_prior, with_guide_geometry
from uravatar.model.config import ModelConfig
from uravatar.model.prior import GUIDE_GEOMETRIES
from uravatar.personalize.finetune import (
    FREEZABLE,
    FinetuneTask,
    FinetuneWeights,
    PersonalRates,
    VGG16Features,
    load_vgg,
    parse_part_rates,
)
from uravatar.personalize.light_fit import LIGHTS_FILE, read_fitted_lights
from uravatar.personalize.personal_texture import (
    split_personal_state,
    texture_difference,
    write_personal_texture,
)
from uravatar.personalize.phone_data import PhoneStages, load_phone_subject
from uravatar.steps._common import base_parser, run_cli
from uravatar.training import LOSS_CSV_NAME, LOSS_PNG_NAME, MODEL_NAME, TrainSettings, train
from uravatar.training.distributed import DistributedContext, cleanup_distributed, distributed_context
from uravatar.training.loop import unwrap_model
from uravatar.training.prior_data import PriorCorpus, SubjectData
from uravatar.training.task import TrainResult

STAGE = "finetune"


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--prior", type=Path, required=True)
    for name in ("ingest", "landmarks", "head-pose", "mesh-track", "uv", "light-init", "light-fit"):
        parser.add_argument(f"--{name}", type=Path, required=True)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--batch-size", type=int, required=True)
    parser.add_argument("--lr", type=float, required=True)
    parser.add_argument("--checkpoint-every", type=int, required=True)
    parser.add_argument(
        "--hold-out-reenactment",
        action="store_true",
        help="leave the self-reenactment frames out (uravatar.evaluation.reenactment; eval_real renders them)",
    )
    parser.add_argument("--frames", required=True, type=int, help="frames trained on (spread over the scan)")
    parser.add_argument(
        "--image-scale",
        required=True,
        type=float,
        help="frames are resampled by this for training (0.5: a quarter of the pixels)",
    )
    parser.add_argument(
        "--vgg-weights",
        type=Path,
        default=None,
        help="a local VGG-16 state dict (torchvision names); never downloaded",
    )
    for flag, meaning in (
        ("--ssim-weight", "1 - SSIM in L_rec (prior_train.ssim_weight)"),
        ("--geometry-weight", "L_geo, the guide mesh against the tracked meshes (finetune.geometry_weight)"),
        ("--face-weight", "the L1 over the face region beside L_rec's over the matte (finetune.face_weight)"),
        (
            "--texture-smoothness",
            "the total variation of the finetune's change to T_mean (finetune.texture_smoothness)",
        ),
        (
            "--light-response-tie",
            "the tie of the decoders' light response to the prior's (finetune.light_response_tie)",
        ),
    ):
        parser.add_argument(flag, required=True, type=float, help=f"weight of {meaning}")
    parser.add_argument(
        "--freeze",
        nargs="*",
        default=[],
        choices=FREEZABLE,
        help="parts of the prior kept frozen (default: none, as the paper)",
    )
    parser.add_argument(
        "--texture-lr-scale",
        required=True,
        type=float,
        help="train the subject's T_mean at this multiple of --lr (finetune.texture_lr_scale; 0: T_mean fixed, as the paper)",
    )
    parser.add_argument(
        "--part-lr-scale",
        nargs="*",
        default=None,
        metavar="PART=SCALE",
        help="train a part of the prior at SCALE times --lr (finetune.part_lr_scales)",
    )
    parser.add_argument(
        "--guide-geometry",
        required=True,
        choices=GUIDE_GEOMETRIES,
        help="the guide mesh's head from D_g (decoded, the paper) or from each frame's tracked ΔG (tracked; finetune.guide_geometry)",
    )
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _personal_rates(args: argparse.Namespace) -> PersonalRates:
    """--texture-lr-scale and --part-lr-scale, checked."""
    if args.texture_lr_scale < 0:
        raise StageInputError(
            STAGE,
            args.subject,
            f"--texture-lr-scale {args.texture_lr_scale} is negative",
            "set finetune.texture_lr_scale to 0 (T_mean fixed) or a positive multiple of finetune.lr",
        )
    try:
        parts = PersonalRates().parts if args.part_lr_scale is None else parse_part_rates(args.part_lr_scale)
    except ValueError as exc:
        raise StageInputError(
            STAGE,
            args.subject,
            f"--part-lr-scale {' '.join(args.part_lr_scale or [])}: {exc}",
            f"set finetune.part_lr_scales to positive multiples of lr for parts among {', '.join(FREEZABLE)}",
        ) from None
    return PersonalRates(texture=args.texture_lr_scale, parts=parts)


def _perceptual_network(args: argparse.Namespace) -> VGG16Features | None:
    if args.vgg_weights is None:
        return None
    if not args.vgg_weights.is_file():
        raise StageInputError(
            STAGE,
            args.subject,
            f"--vgg-weights {args.vgg_weights} does not exist",
            "give a local VGG-16 state dict or leave the option out (a substitute loss is used)",
        )
    return load_vgg(args.vgg_weights)


def _scan_under_fitted_lights(
    args: argparse.Namespace, template: HeadTemplate, config: ModelConfig
) -> tuple[SubjectData, np.ndarray, np.ndarray]:
    """The scan's training frames lit by 08_light_fit's lights, their face-region masks [N, H, W]
    and their 00_ingest ids."""
    fitted = read_fitted_lights(args.light_fit, args.subject, STAGE)
    subject, face_masks, frames = load_phone_subject(
        args.subject,
        PhoneStages.from_args(args),
        template,
        config.gaussian_map_size,
        config.expression_input_size,
        args.frames,
        STAGE,
        neutral_only=False,
        image_scale=args.image_scale,
        exclude=tracked_split(args.mesh_track) if args.hold_out_reenactment else None,
    )
    shape = (subject.count, *fitted.intensities.shape)
    subject = replace(
        subject,
        light_directions=torch.as_tensor(
            np.broadcast_to(fitted.directions.numpy(), shape).copy(), dtype=torch.float32
        ),
        light_irradiance=torch.as_tensor(
            np.broadcast_to(fitted.intensities.numpy(), shape).copy(), dtype=torch.float32
        ),
    )
    return subject, face_masks, frames


def _write(
    tmp: Path,
    args: argparse.Namespace,
    run: StageRun,
    result: TrainResult,
    subject: SubjectData,
    description: dict,
) -> None:
    """model.pt (a UniversalPrior state dict; a trained T_mean goes beside it as t_mean.exr),
    the training figures, the frozen lights and model.json."""
    prior_state, personal_t_mean = split_personal_state(unwrap_model(result.model).state_dict())
    torch.save(prior_state, tmp / MODEL_NAME)
    run.add_output(MODEL_NAME, tmp / MODEL_NAME)
    if personal_t_mean is not None:
        run.add_output("t_mean.exr", write_personal_texture(tmp, personal_t_mean))
        run.figures.update(
            t_mean_change=texture_difference(subject.t_mean.numpy().transpose(1, 2, 0), personal_t_mean)
        )
    for name in (LOSS_CSV_NAME, LOSS_PNG_NAME, "preview.png"):
        if (args.work / name).is_file():
            shutil.copy2(args.work / name, tmp / name)
            run.add_output(name, tmp / name)
    shutil.copy2(args.light_fit / LIGHTS_FILE, tmp / LIGHTS_FILE)
    atomic_write_json(tmp / "model.json", with_guide_geometry(description, args.guide_geometry))


def _scan_folders(args: argparse.Namespace) -> dict[str, Path]:
    """The folders the run depends on: the prior it starts from and the stages its samples come from."""
    return {
        "prior": args.prior,
        "ingest": args.ingest,
        "landmarks": args.landmarks,
        "head_pose": args.head_pose,
        "mesh_track": args.mesh_track,
        "uv": args.uv,
        "light_init": args.light_init,
        "light_fit": args.light_fit,
    }


def _stage_run(
    args: argparse.Namespace,
    settings: TrainSettings,
    task: FinetuneTask,
    rates: PersonalRates,
    frames: np.ndarray,
) -> StageRun:
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "image_scale": args.image_scale,
            "settings": settings,
            "loss_weights": task.weights,
            "finetune_weights": task.extra,
            "perceptual": task.perceptual_kind,
            "frozen": list(args.freeze),
            "rates": rates,
            "frames": frames.tolist(),
            "hold_out_reenactment": args.hold_out_reenactment,
            "guide_geometry": args.guide_geometry,
        },
    )
    for name, path in (
        ("prior", args.prior / MODEL_NAME),
        ("lights", args.light_fit / LIGHTS_FILE),
        ("tracking", args.mesh_track / "tracking.npz"),
        ("maps", args.uv / "prior"),
    ):
        run.add_input(name, path)
    return run


def _signature(
    args: argparse.Namespace, description: dict, task: FinetuneTask, rates: PersonalRates, frames: np.ndarray
) -> dict:
    """What a checkpoint in --work must have been trained with to be resumed."""
    return {
        "prior": description,
        "subject": args.subject,
        "frames": frames.tolist(),
        "perceptual": task.perceptual_kind,
        "frozen": list(args.freeze),
        "texture_lr_scale": rates.texture,
        "part_lr_scales": dict(rates.parts),
        "geometry_weight": task.extra.geometry,
        "face_weight": task.extra.face,
        "texture_smoothness": task.extra.texture_smoothness,
        "light_response_tie": task.extra.light_response,
        "guide_geometry": args.guide_geometry,
        "image_scale": args.image_scale,
        "splat_eps2d": task.splat.eps2d,
        "hold_out_reenactment": args.hold_out_reenactment,
        # The scan's data itself: after an upstream stage reruns (a new head pose, tracking or light
        # fit), a checkpoint trained on its old outputs must not be resumed. Before this, a rerun
        # from 02_colmap resumed the old run's step 300 and wrote an avatar of the old tracking.
        "inputs": {name: path_digest(path) for name, path in _scan_folders(args).items()},
    }


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.use_deterministic_algorithms(True)
    context = distributed_context()
    try:
        _finetune(args, context)
    finally:
        cleanup_distributed()


def _finetune(args: argparse.Namespace, context: DistributedContext) -> None:
    """The step on this process: every rank trains its share of each batch (under torchrun);
    the main rank alone measures the frames before and after and writes the stage folder."""
    log = logging.getLogger(STAGE)
    prior, template, description = load_prior(args.prior, args.subject, STAGE)
    subject, face_masks, frames = _scan_under_fitted_lights(args, template, prior.config)
    vgg = _perceptual_network(args)
    weights = replace(LossWeights(), ssim=args.ssim_weight)
    extra = FinetuneWeights(
        geometry=args.geometry_weight,
        face=args.face_weight,
        texture_smoothness=args.texture_smoothness,
        light_response=args.light_response_tie,
    )
    rates = _personal_rates(args)
    task = FinetuneTask(
        PriorCorpus([subject]),
        prior.state_dict(),
        prior.config,
        template,
        weights,
        extra,
        vgg,
        frozen=tuple(args.freeze),
        rates=rates,
        guide_geometry=args.guide_geometry,
        face_masks=torch.as_tensor(face_masks),
        image_scale=args.image_scale,
    )
    settings = TrainSettings(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        checkpoint_every=args.checkpoint_every,
        # under torchrun each worker takes its share of the cores (the loop's default)
        threads=None if context.is_distributed else max(1, args.threads),
    )
    signature = _signature(args, description, task, rates, frames)
    l1_before = task.frame_l1(task.build_model()) if context.is_main else float("nan")
    result = train(task, settings, args.work, context=context, signature=signature)
    if not context.is_main:
        return
    l1_after = task.frame_l1(result.model)

    run = _stage_run(args, settings, task, rates, frames)
    run.params["processes"] = context.world_size
    with atomic_directory(args.out) as tmp:
        _write(tmp, args, run, result, subject, description)
        first, last = result.history[0], result.history[-1]
        run.figures.update(
            frame_l1_prior=l1_before,
            frame_l1_finetuned=l1_after,
            **result.figures(),
            frames=int(subject.count),
            l1_first=first["l1"],
            l1_last=last["l1"],
            perceptual=task.perceptual_kind,
        )
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: %d steps on %d frames, matte L1 over all frames %.5f (prior) -> %.5f (finetuned), perceptual loss: %s",
        args.out,
        result.steps,
        subject.count,
        l1_before,
        l1_after,
        task.perceptual_kind,
    )


if __name__ == "__main__":
    run_cli(main)

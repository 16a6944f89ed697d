"""Step eval_real: self-reenactment of a real capture, ours against the FLARE-style baseline
(uravatar.evaluation.reenactment; docs/evaluate.md).

    python -m uravatar.steps.eval_real --subject S --model results/subjects/S/09_finetune \
        [--zero-shot-model results/prior/train] --baseline results/subjects/S/11_baseline_flare \
        --ingest results/subjects/S/00_ingest --landmarks results/subjects/S/01_landmarks \
        --head-pose results/subjects/S/03_head_pose --mesh-track results/subjects/S/04_mesh_track \
        --uv results/subjects/S/06_uv --light-init results/subjects/S/07_light_init \
        --light-fit results/subjects/S/08_light_fit --out results/subjects/S/12_eval_real

The held-out frames (a contiguous tail and a spread sample) were left out of light_fit,
finetune and baseline_fit (their --hold-out-reenactment); each is rendered here from its own
tracked pose, expression, gaze and neck under the scan's fitted lights and compared with the real
frame on the face region. Reads no ground truth (there is none). Writes <out>/metrics.csv (per
frame and method), <out>/table.csv, <out>/table.md (with the paired per-frame differences and
their 95 % bootstrap intervals, also in <out>/differences.csv), <out>/comparison.png (real | ours |
baseline per held-out frame, face region outlined) and <out>/manifest.json; the folder appears
atomically. No held-out frame (a clip too short to spare any): exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from uravatar.avatar.avatar import Avatar
from uravatar.evaluation import reenactment as re
from uravatar.evaluation.flare_baseline import head_faces, load_flare, mesh_pixels
from uravatar.evaluation.paired_differences import (
    compare_methods,
    differences_figures,
    differences_frame,
    differences_markdown,
)
from uravatar.geometry.prior_layout import prior_uv
from uravatar.io.atomic import atomic_directory, atomic_write_text
from uravatar.io.errors import StageInputError
from uravatar.io.images import contact_sheet, outline, write_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.personalize.light_fit import LIGHTS_FILE
from uravatar.personalize.phone_data import PhoneStages, load_phone_subject, sample_cameras
from uravatar.steps._common import base_parser, run_cli, start

STAGE = "eval_real"
OURS, ZERO_SHOT, BASELINE = "Ours", "Ours (zero-shot prior, no finetune)", "FLARE-style baseline"
TILE_LABELS = {OURS: "ours", ZERO_SHOT: "ours zero-shot", BASELINE: "FLARE-style"}
METHOD_KEYS = {OURS: "ours", ZERO_SHOT: "zero_shot", BASELINE: "baseline"}
OUTPUTS = ("metrics.csv", "table.csv", "table.md", "differences.csv", "comparison.png")
CAPTION = "Self-reenactment of the real capture {subject}: {n} held-out frames ({tail} of the tail, {spread} spread), face region, sRGB, no gain (docs/evaluate.md)."


def render_ours(avatar: Avatar, subject, cameras: list) -> list[np.ndarray]:
    """Each held-out sample from its own ΔG (its code, and its head where the avatar's guide
    geometry is tracked), gaze, neck and camera, under the fitted lights."""
    deltas = subject.delta_g.permute(0, 2, 3, 1).numpy()
    codes = avatar.expression_code(deltas)
    return [
        avatar.render(
            codes[i], subject.gaze[i], subject.neck[i], cam.to(dtype=torch.float32), delta_g=deltas[i]
        )
        .image.numpy()
        .astype(np.float64)
        for i, cam in enumerate(cameras)
    ]


def render_baseline(baseline, subject, template, cameras: list) -> list[np.ndarray]:
    faces, uv = head_faces(template), prior_uv(template)
    return [
        baseline.render(
            mesh_pixels(subject.tracked[i].numpy(), faces, uv, cam, weld=template.rig.weld)
        ).astype(np.float64)
        for i, cam in enumerate(cameras)
    ]


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--model", type=Path, required=True, help="the avatar's model folder (09_finetune)")
    parser.add_argument(
        "--zero-shot-model",
        type=Path,
        default=None,
        help="also evaluate this model folder (the prior) as the zero-shot row",
    )
    parser.add_argument("--baseline", type=Path, required=True, help="the baseline_fit output folder")
    for name in ("ingest", "landmarks", "head-pose", "mesh-track", "uv", "light-init", "light-fit"):
        parser.add_argument(f"--{name}", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _held_out_frames(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray]:
    """(the held-out frames' 00_ingest ids, every frame's split kind)."""
    kind = re.tracked_split_kind(args.mesh_track)
    held = re.is_held_out(kind)
    if not held.any():
        raise StageInputError(
            STAGE,
            args.subject,
            f"the capture has {len(held)} frames, too few to hold any out for self-reenactment",
            "capture a longer clip (at least 20 selected frames)",
        )
    return np.flatnonzero(held), kind


def _per_frame_metrics(
    order: list[str],
    renders: dict,
    targets: list,
    face_masks: np.ndarray,
    frames: np.ndarray,
    kinds: np.ndarray,
) -> pd.DataFrame:
    rows = []
    for name in order:
        for i, k in enumerate(frames):
            rows.append(
                {
                    "frame": int(k),
                    "split": str(kinds[k]),
                    "method": name,
                    **re.frame_metrics(renders[name][i], targets[i], face_masks[i]),
                    "face_pixels": int(face_masks[i].sum()),
                }
            )
    return pd.DataFrame(rows)


def _comparison_sheet(
    order: list[str],
    renders: dict,
    targets: list,
    face_masks: np.ndarray,
    frames: np.ndarray,
    kinds: np.ndarray,
) -> np.ndarray:
    """Per held-out frame: the real frame, then each method, the face region outlined."""
    tiles, labels = [], []
    for i, k in enumerate(frames):
        for name in [None, *order[::-1]]:
            shown = re.to_srgb(targets[i] if name is None else renders[name][i])
            tiles.append(outline((shown * 255).round().astype(np.uint8), face_masks[i]))
            labels.append(f"real {k} ({kinds[k]})" if name is None else TILE_LABELS[name])
    return contact_sheet(tiles, len(order) + 1, labels)


def _stage_run(args: argparse.Namespace, models: list[tuple[str, Path]], frames: np.ndarray) -> StageRun:
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "protocol": "self-reenactment, face region, sRGB [0, 1], no gain",
            "split": re.ReenactmentSettings(),
            "frames": [int(k) for k in frames],
        },
    )
    for name, path in models:
        run.add_input(f"model_{name}", path / "model.pt")
    for name, path in (
        ("baseline", args.baseline / "flare.pt"),
        ("lights", args.light_fit / LIGHTS_FILE),
        ("tracking", args.mesh_track / "tracking.npz"),
        ("poses", args.head_pose / "poses.npz"),
        ("maps", args.uv / "prior"),
    ):
        run.add_input(name, path)
    return run


def _table_figures(table: pd.DataFrame) -> dict[str, float | bool]:
    figures: dict[str, float | bool] = {}
    for _, row in table.iterrows():
        key = METHOD_KEYS[row["Method"]]
        figures.update(
            {
                f"{key}_psnr": float(row["PSNR"]),
                f"{key}_ssim": float(row["SSIM"]),
                f"{key}_l1": float(row["L1"]),
            }
        )
    by_method = table.set_index("Method")
    figures["ours_beats_baseline_psnr"] = bool(by_method.loc[OURS, "PSNR"] > by_method.loc[BASELINE, "PSNR"])
    return figures


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)

    frames, kinds = _held_out_frames(args)
    models = [(OURS, args.model)] + (
        [(ZERO_SHOT, args.zero_shot_model)] if args.zero_shot_model is not None else []
    )
    avatars = {
        name: Avatar.from_stages(path, args.uv, args.light_fit, args.subject, STAGE) for name, path in models
    }
    if ZERO_SHOT in avatars:  # the prior driven as ours is: the row then isolates the finetune
        avatars[ZERO_SHOT].model.guide_geometry = avatars[OURS].guide_geometry
    avatar = avatars[OURS]
    subject, face_masks, frames = load_phone_subject(
        args.subject,
        PhoneStages.from_args(args),
        avatar.template,
        avatar.model.config.gaussian_map_size,
        avatar.model.config.expression_input_size,
        len(frames),
        STAGE,
        frame_ids=frames,
    )
    cameras = sample_cameras(subject)
    renders = {name: render_ours(a, subject, cameras) for name, a in avatars.items()}
    renders[BASELINE] = render_baseline(
        load_flare(args.baseline, STAGE, args.subject), subject, avatar.template, cameras
    )
    targets = [subject.images[i].numpy().astype(np.float64) for i in range(subject.count)]

    order = [BASELINE] + [name for name, _ in models][::-1]
    per_frame = _per_frame_metrics(order, renders, targets, face_masks, frames, kinds)
    table = re.summary(per_frame, order)
    run = _stage_run(args, models, frames)
    with atomic_directory(args.out) as tmp:
        caption = CAPTION.format(
            subject=args.subject,
            n=len(frames),
            tail=int((kinds == "tail").sum()),
            spread=int((kinds == "spread").sum()),
        )
        per_frame.to_csv(tmp / "metrics.csv", index=False, float_format="%.6g")
        table.to_csv(tmp / "table.csv", index=False, float_format="%.6g")
        differences = compare_methods(
            per_frame,
            [(OURS, BASELINE), (ZERO_SHOT, BASELINE), (OURS, ZERO_SHOT)],
            ("PSNR", "SSIM", "L1"),
            ("frame",),
        )
        differences_frame(differences).to_csv(tmp / "differences.csv", index=False, float_format="%.6g")
        atomic_write_text(
            tmp / "table.md", re.markdown(table, caption) + "\n" + differences_markdown(differences)
        )
        write_png(
            tmp / "comparison.png", _comparison_sheet(order, renders, targets, face_masks, frames, kinds)
        )
        warnings = re.reenactment_warnings(
            table, OURS, BASELINE, ZERO_SHOT if args.zero_shot_model is not None else None, args.subject
        )
        for warning in warnings:
            log.warning(warning)
        figures = _table_figures(table)
        run.figures.update({k: v for k, v in figures.items() if k != "ours_beats_baseline_psnr"})
        run.figures.update(differences_figures(differences, METHOD_KEYS))
        run.figures.update(
            frames=len(frames),
            ours_beats_baseline_psnr=figures["ours_beats_baseline_psnr"],
            warnings=warnings,
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info("wrote %s:\n%s", args.out, table.to_string(index=False))


if __name__ == "__main__":
    run_cli(main)

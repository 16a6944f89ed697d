"""Step eval: environment relighting against held-out captures, URAvatar's Table 1 protocol
(``uravatar.evaluation``; docs/evaluate.md).

    python -m uravatar.steps.evaluate --subject S --model results/subjects/S/09_finetune \
        [--zero-shot-model results/prior/train] --baseline results/subjects/S/11_baseline_flare \
        --ingest results/subjects/S/00_ingest --mesh-track results/subjects/S/04_mesh_track \
        --uv results/subjects/S/06_uv --light-fit results/subjects/S/08_light_fit \
        --heldout results/synthetic/phone/S/heldout --truth results/synthetic/phone/S/ground_truth \
        --out results/subjects/S/12_eval

Both methods were built from the phone scan under one environment; here they are relit with each
held-out environment (ground truth, rotated into the body frame) and rendered at the held-out
cameras. Two protocols on the same images:

- full pipeline (the reported one): each held-out capture is tracked by the pipeline's own code
  (``uravatar.evaluation.heldout_tracking``: its landmarks and masks, triangulated head poses,
  the mesh tracker); ours is driven by the tracked ΔG, neck and gaze and placed where the
  tracker put the head, the baseline renders the tracked mesh;
- oracle (labelled so): ours driven by the ground-truth mesh's ΔG and neck with gaze forward,
  the baseline on the ground-truth mesh.

Renders are compared with the captures on the face region after one least-squares gain per
method and channel. Evaluation may read ground truth (the alignment of the world with the body
frame, the environments, meshes, mattes). Writes <out>/metrics.csv (per image and method),
<out>/table.csv, <out>/table.md (both tables, their MAE ratios and the paired differences),
<out>/differences.csv (per pair of methods and metric: the mean per-image difference and its 95 %
bootstrap interval, ``uravatar.evaluation.paired_differences``), <out>/comparison.png (GT, then
every method, per held-out image, face region outlined), <out>/alignment.png (ours as the
pipeline placed it, with the GT matte's outline) and <out>/manifest.json (with the held-out
tracking's own figures); the folder appears atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from uravatar.avatar.avatar import Avatar
from uravatar.evaluation.flare_baseline import load_flare
from uravatar.evaluation.heldout import (
    HeldoutEnvironment,
    HeldoutImage,
    Rigid,
    phone_alignment,
    read_heldout,
)
from uravatar.evaluation.heldout_render import (
    face_mask,
    heldout_tracking_error,
    oracle_state,
    relight_lights,
    render_baseline,
    render_ours,
)
from uravatar.evaluation.heldout_tracking import (
    HeldoutTrackingSettings,
    PlacedState,
    TrackedHeldout,
    place_state,
    track_heldout,
)
from uravatar.evaluation.paired_differences import (
    compare_methods,
    differences_figures,
    differences_frame,
    differences_markdown,
)
from uravatar.evaluation.relighting import (
    BASELINE,
    BASELINE_ORACLE,
    FIGURE_KEYS,
    OURS,
    OURS_ORACLE,
    PAIRS,
    ZERO_SHOT,
    MethodRenders,
    evaluate_methods,
    markdown_table,
    relighting_warnings,
    summary_table,
    to_compared,
)
from uravatar.io.atomic import atomic_directory, atomic_write_text
from uravatar.io.errors import StageInputError
from uravatar.io.images import contact_sheet, outline, write_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import base_parser, run_cli, start

STAGE = "evaluate"
OUTPUTS = ("metrics.csv", "table.csv", "table.md", "differences.csv", "comparison.png", "alignment.png")
TILE_LABELS = {  # fit a 128-px tile
    OURS: "ours",
    ZERO_SHOT: "ours zero-shot",
    BASELINE: "FLARE-style",
    OURS_ORACLE: "ours oracle",
    BASELINE_ORACLE: "FLARE oracle",
}
MAX_TRACKING_ERROR_MM = 5.0  # the held-out tracking's face error above which evaluate warns
CAPTION = "Environment relighting of the phone-captured subject {subject} on held-out environments ({envs}); face region, {n} images (URAvatar Table 1 protocol, docs/evaluate.md). Full pipeline: both methods are driven and placed by the pipeline's own tracking of the held-out captures."
ORACLE_CAPTION = "Oracle (not the pipeline): the same images with both methods driven and placed by the ground-truth meshes; the gap to the table above is what tracking costs."


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    parser.add_argument(
        "--model", type=Path, required=True, help="the avatar's model folder (09_finetune; or prior_train's)"
    )
    parser.add_argument(
        "--zero-shot-model",
        type=Path,
        default=None,
        help="also evaluate this model folder (the prior) as the zero-shot row",
    )
    parser.add_argument("--baseline", type=Path, required=True, help="the baseline_fit output folder")
    for name in ("ingest", "mesh-track", "uv", "light-fit"):
        parser.add_argument(f"--{name}", type=Path, required=True)
    parser.add_argument(
        "--heldout", type=Path, required=True, help="the held-out captures: one folder per environment"
    )
    parser.add_argument(
        "--truth", type=Path, required=True, help="the synthetic subject's ground_truth folder"
    )
    parser.add_argument(
        "--iterations-scale",
        type=float,
        required=True,
        help="scales the held-out tracker's steps (the workflow's mesh_track.iterations_scale)",
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def read_environments(args) -> tuple[Rigid, dict, list[Path], list[HeldoutEnvironment]]:
    """World → body, its figures, and every held-out capture folder with its environment."""
    world_to_body, alignment = phone_alignment(args.mesh_track, args.ingest, args.truth, args.subject, STAGE)
    env_dirs = (
        sorted(p for p in args.heldout.iterdir() if (p / "calibration.json").is_file())
        if args.heldout.is_dir()
        else []
    )
    if not env_dirs:
        raise StageInputError(
            STAGE,
            args.subject,
            f"{args.heldout} holds no held-out capture",
            "generate the synthetic subject with held-out environments",
        )
    environments = [
        read_heldout(d, args.truth / "heldout" / d.name, world_to_body, args.subject, STAGE) for d in env_dirs
    ]
    return world_to_body, alignment, env_dirs, environments


def track_environments(
    env_dirs: list[Path],
    environments: list[HeldoutEnvironment],
    template,
    world_to_body: Rigid,
    args: argparse.Namespace,
    log,
) -> tuple[dict[str, TrackedHeldout], list[PlacedState]]:
    """The pipeline's tracking of every held-out capture (args: the subject, the tracker's
    iterations scale) and each image's placed state; warns where the tracking is far from the
    truth."""
    subject = args.subject
    settings = HeldoutTrackingSettings(iterations_scale=args.iterations_scale)
    tracked = {
        env.name: track_heldout(d, template, subject, STAGE, settings)
        for d, env in zip(env_dirs, environments)
    }
    images = [im for env in environments for im in env.images]
    forward = Avatar.forward_gaze().numpy()
    states = [
        place_state(tracked[im.environment], im.frame, world_to_body, im.camera, forward) for im in images
    ]
    for name, error in heldout_tracking_error(images, states, template).items():
        tracked[name].figures["face_error_mm_median"] = error
        if error > MAX_TRACKING_ERROR_MM:
            log.warning(
                "%s: the pipeline's tracking of held-out capture %s is %.1f mm (median over the face) from "
                "the ground truth, above %.1f mm: the full-pipeline rows measure tracking as much as relighting "
                "(check the capture's landmarks and the mesh tracker)",
                subject,
                name,
                error,
                MAX_TRACKING_ERROR_MM,
            )
    return tracked, states


def render_methods(
    avatars: dict[str, Avatar],
    baseline,
    template,
    environments: list[HeldoutEnvironment],
    states: list[PlacedState],
) -> dict[str, list[np.ndarray]]:
    """Every method's renders of every held-out image, pipeline-driven and oracle."""
    images = [im for env in environments for im in env.images]
    # the capture's recorded exposure scales its environment into its image units
    env_lighting = {
        env.name: Avatar.environment_lighting(env.env * env.exposure, env.env_rotation)
        for env in environments
    }
    neutral_head = {
        env.name: next(im for im in env.images if im.frame == 0).vertices_head for env in environments
    }
    oracle = [oracle_state(im, neutral_head[im.environment]) for im in images]
    renders = {name: render_ours(avatar, images, states, env_lighting) for name, avatar in avatars.items()}
    renders[OURS_ORACLE] = render_ours(avatars[OURS], images, oracle, env_lighting)
    base_lights = {
        env.name: relight_lights(baseline.light_directions.numpy(), env.env * env.exposure, env.env_rotation)
        for env in environments
    }
    renders[BASELINE] = render_baseline(baseline, template, states, images, base_lights)
    renders[BASELINE_ORACLE] = render_baseline(baseline, template, oracle, images, base_lights)
    return renders


def write_tables(
    tmp: Path, per_image, pipeline: list[str], oracle: list[str], caption: str
) -> tuple[pd.DataFrame, list, float, float]:
    """metrics.csv, table.csv, differences.csv and table.md; returns the table, the paired
    differences and both MAE ratios."""
    per_image.to_csv(tmp / "metrics.csv", index=False, float_format="%.6g")
    table = summary_table(per_image, pipeline + oracle)
    table.to_csv(tmp / "table.csv", index=False, float_format="%.6g")
    differences = compare_methods(
        per_image, list(PAIRS), ("MAE", "MSE", "SSIM"), ("environment", "view", "frame")
    )
    differences_frame(differences).to_csv(tmp / "differences.csv", index=False, float_format="%.6g")
    means = table.set_index("Method")
    mae_ratio = float(means.loc[OURS, "MAE"] / means.loc[BASELINE, "MAE"])
    oracle_ratio = float(means.loc[OURS_ORACLE, "MAE"] / means.loc[BASELINE_ORACLE, "MAE"])
    atomic_write_text(
        tmp / "table.md",
        markdown_table(table[table["Method"].isin(pipeline)], caption)
        + f"\nMAE ratio ours / baseline: {mae_ratio:.3f} (the paper's Table 1: 0.42 against FLARE).\n\n"
        + markdown_table(table[table["Method"].isin(oracle)], ORACLE_CAPTION)
        + f"\nMAE ratio with oracle geometry: {oracle_ratio:.3f}.\n\n"
        + differences_markdown(differences),
    )
    return table, differences, mae_ratio, oracle_ratio


def write_sheets(
    tmp: Path,
    images: list[HeldoutImage],
    renders: dict,
    gains: dict,
    targets,
    masks,
    methods: list[str],
    columns: int,
) -> None:
    """comparison.png (GT then each method per image) and alignment.png (ours as placed)."""
    tiles, labels, checks = [], [], []
    for k, im in enumerate(images):
        for name in [None, *methods]:
            shown = (
                to_compared(targets[k])
                if name is None
                else to_compared(renders[name][k], np.asarray(gains[name]))
            )
            tiles.append(outline((shown * 255).round().astype(np.uint8), masks[k]))
            labels.append(
                f"GT {im.environment[:8]} v{im.view}f{im.frame}" if name is None else TILE_LABELS[name]
            )
        ours_u8 = (to_compared(renders[OURS][k], np.asarray(gains[OURS])) * 255).round().astype(np.uint8)
        checks.append(outline(ours_u8, im.alpha > 0.5, (255, 0, 255)))
    write_png(tmp / "comparison.png", contact_sheet(tiles, len(methods) + 1, labels))
    write_png(tmp / "alignment.png", contact_sheet(checks, columns))


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start(args, STAGE)

    world_to_body, alignment, env_dirs, environments = read_environments(args)
    images = [im for env in environments for im in env.images]
    models = [(OURS, args.model)] + (
        [(ZERO_SHOT, args.zero_shot_model)] if args.zero_shot_model is not None else []
    )
    avatars = {
        name: Avatar.from_stages(path, args.uv, args.light_fit, args.subject, STAGE) for name, path in models
    }
    if ZERO_SHOT in avatars:  # the prior driven as ours is: the row then isolates the finetune
        avatars[ZERO_SHOT].model.guide_geometry = avatars[OURS].guide_geometry
    template = next(iter(avatars.values())).template
    baseline = load_flare(args.baseline, STAGE, args.subject)
    masks = [face_mask(im, template) for im in images]
    targets = [im.image.astype(np.float64) for im in images]
    tracked, states = track_environments(env_dirs, environments, template, world_to_body, args, log)
    renders = render_methods(avatars, baseline, template, environments, states)

    pipeline = [BASELINE] + [name for name, _ in models][::-1]
    oracle = [BASELINE_ORACLE, OURS_ORACLE]
    keys = [{"environment": im.environment, "view": im.view, "frame": im.frame} for im in images]
    per_image, gains = evaluate_methods(
        [MethodRenders(name, renders[name]) for name in pipeline + oracle], targets, masks, keys
    )

    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "protocol": "per-method per-channel least-squares gain on the face region (linear), metrics on sRGB-encoded [0, 1]",
            "environments": [e.name for e in environments],
        },
    )
    for name, path in models:
        run.add_input(f"model_{name}", path / "model.pt")
    for name, path in (
        ("baseline", args.baseline / "flare.pt"),
        ("lights", args.light_fit / "lights.npz"),
        ("tracking", args.mesh_track / "tracking.npz"),
        ("maps", args.uv / "prior"),
    ):
        run.add_input(name, path)
    with atomic_directory(args.out) as tmp:
        caption = CAPTION.format(
            subject=args.subject, envs=", ".join(e.name for e in environments), n=len(images)
        )
        table, differences, mae_ratio, oracle_ratio = write_tables(tmp, per_image, pipeline, oracle, caption)
        columns = max(1, len(images) // len(environments))
        write_sheets(tmp, images, renders, gains, targets, masks, pipeline[::-1] + oracle[::-1], columns)
        for _, row in table.iterrows():
            key = FIGURE_KEYS[row["Method"]]
            run.figures.update(
                {f"{key}_{metric.lower()}": float(row[metric]) for metric in ("MAE", "MSE", "SSIM")}
            )
        warnings = relighting_warnings(differences, args.subject)
        for warning in warnings:
            log.warning(warning)
        run.figures.update(
            alignment,
            warnings=warnings,
            images=len(images),
            lpips="unavailable",
            gains=gains,
            mae_ratio_ours_to_baseline=mae_ratio,
            mae_ratio_oracle=oracle_ratio,
            heldout_tracking={name: track.figures for name, track in tracked.items()},
        )
        run.figures.update(differences_figures(differences, FIGURE_KEYS))
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info("wrote %s:\n%s", args.out, table.to_string(index=False))


if __name__ == "__main__":
    run_cli(main)

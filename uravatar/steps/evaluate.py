"""Step eval: environment relighting against held-out captures, URAvatar's Table 1 protocol
(``uravatar.evaluation``; docs/evaluate.md).

    python -m uravatar.steps.evaluate --subject S --model results/subjects/S/09_finetune \
        [--zero-shot-model results/prior/train] --baseline results/subjects/S/baseline_flare \
        --ingest results/subjects/S/00_ingest --mesh-track results/subjects/S/04_mesh_track \
        --uv results/subjects/S/06_uv --light-fit results/subjects/S/08_light_fit \
        --heldout results/synthetic/phone/S/heldout --truth results/synthetic/phone/S/ground_truth \
        --out results/subjects/S/eval

Both methods were built from the phone scan under one environment; here they are relit with each
held-out environment (ground truth, rotated into the body frame) and rendered at the held-out
cameras in the held-out state (the ground-truth mesh's expression as ΔG, the neck rotation, gaze
forward), then compared with the captures on the face region after one least-squares gain per
method and channel. Evaluation may read ground truth (the alignment of the world with the body
frame, the environments, meshes, mattes). Writes <out>/metrics.csv (per image and method),
<out>/table.csv, <out>/table.md (Table 1 shape, the MAE ratio and the paired differences),
<out>/differences.csv (per pair of methods and metric: the mean per-image difference and its 95 %
bootstrap interval, ``uravatar.evaluation.paired_differences``), <out>/comparison.png (GT | ours | baseline per
held-out image, face region outlined), <out>/alignment.png (ours with the GT matte's outline) and
<out>/manifest.json; the folder appears atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from uravatar.appearance.face_region import template_face_region
from uravatar.avatar.avatar import Avatar
from uravatar.evaluation.flare_baseline import head_faces, load_flare, mesh_pixels
from uravatar.evaluation.heldout import HeldoutImage, phone_alignment, prior_delta_g, read_heldout
from uravatar.evaluation.paired_differences import compare_methods, differences_frame, differences_markdown
from uravatar.evaluation.relighting import MethodRenders, evaluate_methods, to_compared, write_tables
from uravatar.io.atomic import atomic_directory, atomic_write_text
from uravatar.io.errors import StageInputError
from uravatar.io.images import contact_sheet, outline, write_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.personalize.phone_data import face_region_mask
from uravatar.render.lighting import DistantLights, envmap_to_lights
from uravatar.steps._common import base_parser, run_cli, start

STAGE = "evaluate"
OUTPUTS = ("metrics.csv", "table.csv", "table.md", "differences.csv", "comparison.png", "alignment.png")
OURS, ZERO_SHOT, BASELINE = "Ours", "Ours (zero-shot prior, no finetune)", "FLARE-style baseline"
TILE_LABELS = {OURS: "ours", ZERO_SHOT: "ours zero-shot", BASELINE: "FLARE-style"}  # fit a 128-px tile
CAPTION = "Environment relighting of the phone-captured subject {subject} on held-out environments ({envs}); face region, {n} images (URAvatar Table 1 protocol, docs/evaluate.md)."


def _figure_key(method: str) -> str:
    return {OURS: "ours", ZERO_SHOT: "zero_shot", BASELINE: "baseline"}[method]


def face_mask(image: HeldoutImage, template) -> np.ndarray:
    """The template face-region triangles of the GT mesh at the held-out camera ∩ the GT matte."""
    region = template_face_region(template)
    faces = template.faces[(template.face_material == 0) & region[template.faces].all(1)]
    cam = image.camera
    vertices_cam = image.vertices @ cam.R.numpy().T + cam.t.numpy()
    return face_region_mask(vertices_cam, faces, cam.K.numpy(), cam.height, cam.width) & (image.alpha > 0.5)


def relight_lights(directions: np.ndarray, env: np.ndarray, world_to_body: np.ndarray) -> DistantLights:
    """A world-frame environment map reduced to lights at body-frame ``directions`` [N, 3]."""
    d = np.asarray(directions, np.float64)
    world = envmap_to_lights(env, d @ np.asarray(world_to_body, np.float64))  # rows: Aᵀ d
    return DistantLights(torch.as_tensor(d, dtype=torch.float32), world.intensities.to(torch.float32))


def render_ours(
    avatar: Avatar, images: list[HeldoutImage], env_lighting: dict, neutral_head: dict
) -> list[np.ndarray]:
    size = avatar.g_mean.shape[0]
    out = []
    for im in images:
        delta = prior_delta_g(im.vertices_head, neutral_head[im.environment], avatar.template, size)
        z = avatar.expression_code(delta[None])[0]
        frame = avatar.render(
            z,
            Avatar.forward_gaze(),
            torch.as_tensor(im.neck, dtype=torch.float32),
            im.camera,
            env_lighting[im.environment],
        )
        out.append(frame.image.numpy().astype(np.float64))
    return out


def main(argv: list[str] | None = None) -> None:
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
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start(args, STAGE)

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
    images = [im for env in environments for im in env.images]
    models = [(OURS, args.model)] + (
        [(ZERO_SHOT, args.zero_shot_model)] if args.zero_shot_model is not None else []
    )
    avatars = {
        name: Avatar.from_stages(path, args.uv, args.light_fit, args.subject, STAGE) for name, path in models
    }
    template = next(iter(avatars.values())).template
    baseline = load_flare(args.baseline, STAGE, args.subject)

    masks = [face_mask(im, template) for im in images]
    targets = [im.image.astype(np.float64) for im in images]
    # the capture's recorded exposure scales its environment into its image units
    env_lighting = {
        env.name: Avatar.environment_lighting(env.env * env.exposure, env.env_rotation)
        for env in environments
    }
    neutral_head = {
        env.name: next(im for im in env.images if im.frame == 0).vertices_head for env in environments
    }
    renders = {
        name: render_ours(avatar, images, env_lighting, neutral_head) for name, avatar in avatars.items()
    }
    faces = head_faces(template)
    base_lights = {
        env.name: relight_lights(baseline.light_directions.numpy(), env.env * env.exposure, env.env_rotation)
        for env in environments
    }
    renders[BASELINE] = [
        baseline.render(
            mesh_pixels(
                im.vertices[: template.num_head_vertices],
                faces,
                template.uv,
                im.camera,
                weld=template.rig.weld,
            ),
            base_lights[im.environment],
        ).astype(np.float64)
        for im in images
    ]

    order = [BASELINE] + [name for name, _ in models][::-1]
    keys = [{"environment": im.environment, "view": im.view, "frame": im.frame} for im in images]
    per_image, gains = evaluate_methods(
        [MethodRenders(name, renders[name]) for name in order], targets, masks, keys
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
        table = write_tables(per_image, order, tmp, caption)
        differences = compare_methods(
            per_image,
            [(OURS, BASELINE), (ZERO_SHOT, BASELINE), (OURS, ZERO_SHOT)],
            ("MAE", "MSE", "SSIM"),
            ("environment", "view", "frame"),
        )
        differences_frame(differences).to_csv(tmp / "differences.csv", index=False, float_format="%.6g")
        means = table.set_index("Method")
        mae_ratio = float(means.loc[OURS, "MAE"] / means.loc[BASELINE, "MAE"])
        atomic_write_text(
            tmp / "table.md",
            (tmp / "table.md").read_text()
            + f"\nMAE ratio ours / baseline: {mae_ratio:.3f} (the paper's Table 1: 0.42 against FLARE).\n\n"
            + differences_markdown(differences),
        )
        tiles, labels, checks = [], [], []
        for k, im in enumerate(images):
            for name in [None, *order[::-1]]:
                shown = (
                    to_compared(targets[k])
                    if name is None
                    else to_compared(renders[name][k], np.asarray(gains[name]))
                )
                tiles.append(outline((shown * 255).round().astype(np.uint8), masks[k]))
                labels.append(
                    f"GT {im.environment[:8]} v{im.view}f{im.frame}" if name is None else TILE_LABELS[name]
                )
            ours_u8 = (
                (to_compared(renders[order[-1]][k], np.asarray(gains[order[-1]])) * 255)
                .round()
                .astype(np.uint8)
            )
            checks.append(outline(ours_u8, im.alpha > 0.5, (255, 0, 255)))
        write_png(tmp / "comparison.png", contact_sheet(tiles, len(order) + 1, labels))
        write_png(tmp / "alignment.png", contact_sheet(checks, max(1, len(images) // len(environments))))
        for _, row in table.iterrows():
            key = row["Method"].split(" (")[0].lower().replace(" ", "_").replace("-", "_") + (
                "_zero_shot" if "zero-shot" in row["Method"] else ""
            )
            run.figures.update(
                {
                    f"{key}_mae": float(row["MAE"]),
                    f"{key}_mse": float(row["MSE"]),
                    f"{key}_ssim": float(row["SSIM"]),
                }
            )
        run.figures.update(
            alignment,
            images=len(images),
            lpips="unavailable",
            gains=gains,
            mae_ratio_ours_to_baseline=mae_ratio,
        )
        run.figures.update(
            {
                f"{_figure_key(d.first)}_minus_{_figure_key(d.second)}_{d.metric.lower()}": {
                    "mean": d.mean,
                    "ci95": [d.low, d.high],
                    "favours": d.verdict,
                }
                for d in differences
            }
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info("wrote %s:\n%s", args.out, table.to_string(index=False))


if __name__ == "__main__":
    run_cli(main)

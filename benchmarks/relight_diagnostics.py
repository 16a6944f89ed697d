"""Where the Table 1 SSIM of each method goes: the evaluation's renders (ours, the zero-shot prior,
the FLARE-style baseline) against the held-out captures, with SSIM split into its luminance,
contrast and structure terms (Wang et al. 2004; C3 = C2 / 2) and the local standard deviation of
prediction and truth, per environment and in all, side by side. Beside them: the ground truth
blurred by a Gaussian of σ = 1 and 2 px (what blur alone costs) and the baseline with its
albedo texture box-filtered to 64² and 32² (what texture resolution buys it).

    .venv/bin/python benchmarks/relight_diagnostics.py [--subject demo] [--results results]

Reads the main job's outputs (09_finetune, results/prior/train, 11_baseline_flare and the synthetic
subject's held-out captures and ground truth); renders as steps.evaluate does (about a minute).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from uravatar.avatar.avatar import Avatar  # noqa: E402
from uravatar.evaluation.flare_baseline import head_faces, load_flare, mesh_pixels  # noqa: E402
from uravatar.evaluation.heldout import phone_alignment, read_heldout  # noqa: E402
from uravatar.evaluation.heldout_render import (  # noqa: E402
    face_mask,
    oracle_state,
    relight_lights,
    render_ours,
)
from uravatar.evaluation.relighting import least_squares_gain, to_compared  # noqa: E402
from uravatar.model.losses import SSIM_C1, SSIM_C2, ssim_map, ssim_statistics  # noqa: E402

STAGE = "relight_diagnostics"
WINDOW, SIGMA = 11, 1.5  # the evaluation's SSIM window


def ssim_terms(prediction: np.ndarray, target: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pixel SSIM, its luminance / contrast / structure terms and both local std [H, W, 3]."""
    x, y = (torch.as_tensor(a, dtype=torch.float64)[None] for a in (prediction, target))
    mx, my, vx, vy, cov = ssim_statistics(x, y, WINDOW, SIGMA)
    sx, sy = vx.clamp_min(0).sqrt(), vy.clamp_min(0).sqrt()
    terms = {
        "SSIM": ssim_map(x, y, WINDOW, SIGMA).permute(0, 3, 1, 2),
        "luminance": (2 * mx * my + SSIM_C1) / (mx**2 + my**2 + SSIM_C1),
        "contrast": (2 * sx * sy + SSIM_C2) / (vx + vy + SSIM_C2),
        "structure": (cov + SSIM_C2 / 2) / (sx * sy + SSIM_C2 / 2),
        "std_pred": sx,
        "std_true": sy,
    }
    return {k: v[0].permute(1, 2, 0).numpy() for k, v in terms.items()}


def summarise(
    name: str,
    renders: list[np.ndarray],
    targets: list[np.ndarray],
    masks: list[np.ndarray],
    environments: list[str],
    gain: bool = True,
) -> list[dict]:
    g = least_squares_gain(renders, targets, masks) if gain else None
    rows = []
    for env in [*sorted(set(environments)), "all"]:
        picks = [k for k, e in enumerate(environments) if env in ("all", e)]
        values: dict[str, list[float]] = {}
        for k in picks:
            zero = ~masks[k][..., None]
            p = np.where(zero, 0.0, to_compared(renders[k], g))
            t = np.where(zero, 0.0, to_compared(targets[k]))
            for term, value in ssim_terms(p, t).items():
                values.setdefault(term, []).append(float(value[masks[k]].mean()))
            values.setdefault("MAE", []).append(float(np.abs(p - t)[masks[k]].mean()))
        rows.append({"method": name, "environment": env, **{k: float(np.mean(v)) for k, v in values.items()}})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--subject", default="demo")
    parser.add_argument("--results", type=Path, default=REPO / "results")
    args = parser.parse_args()
    torch.set_num_threads(2)
    results, subject = args.results, args.subject
    sub = results / "subjects" / subject
    truth = results / "synthetic" / "phone" / subject / "ground_truth"
    world_to_body, _ = phone_alignment(sub / "04_mesh_track", sub / "00_ingest", truth, subject, STAGE)
    heldout = results / "synthetic" / "phone" / subject / "heldout"
    envs = [
        read_heldout(d, truth / "heldout" / d.name, world_to_body, subject, STAGE)
        for d in sorted(heldout.iterdir())
        if (d / "calibration.json").is_file()
    ]
    images = [im for env in envs for im in env.images]
    avatars = {
        "ours": Avatar.from_stages(sub / "09_finetune", sub / "06_uv", sub / "08_light_fit", subject, STAGE),
        "ours zero-shot": Avatar.from_stages(
            results / "prior" / "train", sub / "06_uv", sub / "08_light_fit", subject, STAGE
        ),
    }
    template = avatars["ours"].template
    masks = [face_mask(im, template) for im in images]
    targets = [im.image.astype(np.float64) for im in images]
    environments = [im.environment for im in images]
    lighting = {e.name: Avatar.environment_lighting(e.env * e.exposure, e.env_rotation) for e in envs}
    neutral = {e.name: next(im for im in e.images if im.frame == 0).vertices_head for e in envs}
    states = [oracle_state(im, neutral[im.environment]) for im in images]
    renders = {name: render_ours(avatar, images, states, lighting) for name, avatar in avatars.items()}

    baseline = load_flare(sub / "11_baseline_flare", STAGE, subject)
    faces = head_faces(template)
    lights = {
        e.name: relight_lights(baseline.light_directions.numpy(), e.env * e.exposure, e.env_rotation)
        for e in envs
    }
    full_texture = baseline.albedo_texture
    for label, size in (
        ("FLARE-style baseline", None),
        ("baseline, texture 64²", 64),
        ("baseline, texture 32²", 32),
    ):
        if size is not None:

            def box_filtered(size: int = size) -> torch.Tensor:
                texture = full_texture()
                return F.interpolate(
                    F.interpolate(texture, size=(size, size), mode="area"),
                    size=texture.shape[-2:],
                    mode="nearest",
                )

            baseline.albedo_texture = box_filtered
        with torch.no_grad():
            renders[label] = [
                baseline.render(
                    mesh_pixels(
                        im.vertices[: template.num_head_vertices],
                        faces,
                        template.uv,
                        im.camera,
                        weld=template.rig.weld,
                    ),
                    lights[im.environment],
                ).astype(np.float64)
                for im in images
            ]
        baseline.albedo_texture = full_texture

    rows = []
    for name, method_renders in renders.items():
        rows += summarise(name, method_renders, targets, masks, environments)
    for sigma in (1.0, 2.0):
        blurred = [cv2.GaussianBlur(t.astype(np.float32), (0, 0), sigma).astype(np.float64) for t in targets]
        rows += summarise(
            f"ground truth blurred σ={sigma:g} px", blurred, targets, masks, environments, gain=False
        )
    columns = ("SSIM", "luminance", "contrast", "structure", "std_pred", "std_true", "MAE")
    print(
        f"{subject}: {len(images)} held-out images, face region, sRGB after each method's gain (docs/evaluate.md)"
    )
    print("| method | environment | " + " | ".join(columns) + " |")
    print("|---|---|" + "---:|" * len(columns))
    for row in rows:
        print(
            f"| {row['method']} | {row['environment']} | "
            + " | ".join(f"{row[c]:.4f}" for c in columns)
            + " |"
        )


if __name__ == "__main__":
    main()

"""Evaluation of the universal prior on held-out studio subjects (issue: prior evaluation).

Held-out subjects are never trained on, so every camera, frame and light pattern of theirs is
novel. Each sample is rendered three ways and compared with the capture on the head region (the
capture's person mask):

* ``prior``: the prior conditioned on the subject's T_mean and G_mean, expression from ΔG (the
  posterior mean), the frame's gaze, neck and lights;
* ``lambertian_mesh``: the subject's tracked mesh textured with its T_mean, Lambertian under the
  same lights (radiance ρ/π · Σ E_l max(0, n·l), no shadows) — what the albedo and tracking
  alone give;
* ``prior_no_identity``: the same prior with its identity conditioning zeroed (E_id and E_eye
  run on zero T_mean and G_mean; the guide mesh keeps the subject's G_mean as its base so the
  head stays in place): what the networks contribute without knowing who it is.

Metrics per method: MAE, MSE and PSNR over the masked pixels (linear values), SSIM (the training
loss's 11-tap Gaussian SSIM) averaged over the mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from uravatar.geometry.rasterizer import interpolate, rasterize_screen
from uravatar.geometry.uv_maps import sample_uv_map
from uravatar.model.guide_mesh import vertex_normals
from uravatar.model.losses import ssim_map
from uravatar.model.prior import UniversalPrior
from uravatar.model.render import render_prior
from uravatar.tracking.losses import project
from uravatar.training.prior_data import PriorBatch, PriorCorpus

METHODS = ("prior", "lambertian_mesh", "prior_no_identity")


@torch.no_grad()
def render_lambertian_mesh(batch: PriorBatch, faces: Tensor, uv: Tensor, weld: Tensor) -> Tensor:
    """[B, H, W, 3] tracked mesh with T_mean under the batch's lights (no shadows)."""
    images = []
    normals_all = vertex_normals(batch.tracked, faces, weld)
    for b, camera in enumerate(batch.cameras):
        vertices = batch.tracked[b]
        cam = vertices @ camera.R.T + camera.t
        pixels = project(cam[None], camera.K[None])[0]
        fragments = rasterize_screen(pixels, cam[:, 2], faces, camera.height, camera.width)
        albedo_at_vertex = sample_uv_map(batch.t_mean[b : b + 1], uv)[0]
        albedo = interpolate(albedo_at_vertex, faces, fragments)
        normal = torch.nn.functional.normalize(interpolate(normals_all[b], faces, fragments), dim=-1)
        lights = batch.lights[b]
        cosine = (normal @ lights.directions.T.to(normal)).clamp_min(0.0)  # [H, W, L]
        irradiance = cosine @ lights.intensities.to(normal)  # [H, W, 3]
        image = albedo / torch.pi * irradiance
        images.append(torch.where((fragments.triangle_id >= 0)[..., None], image, torch.zeros_like(image)))
    return torch.stack(images)


@torch.no_grad()
def render_prior_batch(model: UniversalPrior, batch: PriorBatch, zero_identity: bool = False) -> Tensor:
    if zero_identity:
        identity = model.encode_identity(torch.zeros_like(batch.t_mean), torch.zeros_like(batch.g_mean))
        identity.g_mean = batch.g_mean
    else:
        identity = model.encode_identity(batch.t_mean, batch.g_mean)
    expression = model.encode_expression(batch.delta_g, sample=False)
    out = model.decode(identity, expression, batch.gaze, batch.neck, batch.camera_center)
    return render_prior(out.gaussians, batch.cameras, batch.lights).image


def image_metrics(image: Tensor, target: Tensor, mask: Tensor) -> dict[str, float]:
    """MAE, MSE, PSNR (peak 1) and SSIM of one [H, W, 3] image over mask [H, W]."""
    m = mask.bool()
    diff = (image - target)[m]
    mse = float((diff**2).mean())
    ssim = ssim_map(image[None].clamp(0, 1), target[None].clamp(0, 1))[0].mean(-1)[m]
    return {
        "mae": float(diff.abs().mean()),
        "mse": mse,
        "psnr": float(10 * np.log10(1.0 / max(mse, 1e-12))),
        "ssim": float(ssim.mean()),
    }


@dataclass
class EvaluationResult:
    """per_sample: one row per (subject, frame, view, method) with the metrics; summary: the
    mean per method (and per lighting: full_on / partial); images: a few renders for figures."""

    per_sample: pd.DataFrame
    summary: pd.DataFrame
    images: dict[str, np.ndarray]


def evaluate_prior(
    model: UniversalPrior, corpus: PriorCorpus, batch_size: int = 4, preview: int = 4
) -> EvaluationResult:
    model.eval()
    template = model.template
    faces, uv, weld = template.head_faces, template.head_uv, template.head_weld
    rows, shown = [], {name: [] for name in ("target", *METHODS)}
    for start in range(0, corpus.count, batch_size):
        indices = np.arange(start, min(start + batch_size, corpus.count))
        batch = corpus.batch(indices)
        renders = {
            "prior": render_prior_batch(model, batch),
            "lambertian_mesh": render_lambertian_mesh(batch, faces, uv, weld),
            "prior_no_identity": render_prior_batch(model, batch, zero_identity=True),
        }
        for b, index in enumerate(indices):
            subject, n = corpus.locate(int(index))
            f = int(subject.frame[n])
            for method, images in renders.items():
                rows.append(
                    {
                        "subject": subject.name,
                        "frame": f,
                        "view": int(subject.view[n]),
                        "lighting": "full_on" if subject.full_on[f] else "partial",
                        "method": method,
                        **image_metrics(images[b], batch.target[b], batch.mask[b]),
                    }
                )
            if len(shown["target"]) < preview and not subject.full_on[f]:
                shown["target"].append(batch.target[b].numpy())
                for method, images in renders.items():
                    shown[method].append(images[b].clamp(0, 1).numpy())
    per_sample = pd.DataFrame(rows)
    overall = per_sample.groupby("method")[["mae", "mse", "psnr", "ssim"]].mean().assign(lighting="all")
    by_light = (
        per_sample.groupby(["method", "lighting"])[["mae", "mse", "psnr", "ssim"]]
        .mean()
        .reset_index("lighting")
    )
    summary = (
        pd.concat([overall, by_light])
        .reset_index()
        .sort_values(["lighting", "method"])
        .reset_index(drop=True)
    )
    return EvaluationResult(per_sample, summary, {k: np.stack(v) for k, v in shown.items() if v})


def frontal_sample(subject) -> int:
    """The fully lit sample whose camera looks most directly at the face (+z of the body frame)."""
    centres = -torch.einsum("nji,nj->ni", subject.camera_R, subject.camera_t)
    facing = (centres[:, 2] / centres.norm(dim=-1)).numpy()
    facing[~subject.full_on[subject.frame]] = -np.inf
    return int(np.argmax(facing))


@torch.no_grad()
def expression_transfer_grid(model: UniversalPrior, corpus: PriorCorpus, frames: int = 4) -> np.ndarray:
    """[rows·H, cols·W, 3] renders: row i is subject i's identity seen from its most frontal fully
    lit camera; column j decodes subject 0's expression code of one of its frames (its first
    frame, then the ones whose ΔG moves most), with that frame's gaze and no neck turn."""
    model.eval()
    source = corpus.subjects[0]
    motion = source.delta_g.flatten(1).abs().amax(1).numpy()
    picks = np.concatenate(
        [[0], [f for f in np.argsort(-motion, kind="stable") if f != 0][: max(frames - 1, 0)]]
    ).astype(int)
    codes = model.encode_expression(source.delta_g[picks], sample=False)
    rows = []
    for s, subject in enumerate(corpus.subjects):
        base = corpus.batch(np.array([corpus.offsets[s] + frontal_sample(subject)]))
        k = len(picks)
        identity = model.encode_identity(base.t_mean.expand(k, -1, -1, -1), base.g_mean.expand(k, -1, -1, -1))
        out = model.decode(
            identity, codes, source.gaze[picks], torch.zeros(k, 3), base.camera_center.expand(k, -1)
        )
        image = render_prior(out.gaussians, base.cameras * k, base.lights * k).image.clamp(0, 1)
        rows.append(np.concatenate(list(image.numpy()), axis=1))
    return np.concatenate(rows, axis=0)

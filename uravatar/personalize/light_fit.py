"""Light fitting (URAvatar Sec. 3.3.1): the frozen prior, conditioned on the subject, relit by N
distant lights whose RGB intensities alone are optimised to match the captured frames.

Every encoder and decoder is frozen, so each frame's Gaussians (geometry, albedo, radiance
transfer, visibility) are decoded once; a step only shades them under the current lights and
splats them. Intensities start from 07_light_init and stay non-negative (projected after every
Adam step); the loss is the L1 between render and capture over the face region.

Both shading terms are linear in the intensities I [K, 3] (Eqs. (2)–(3)): the diffuse term
through the lights' SH projection, the specular one as c_spec = W I with W_nk = v_n G_s(ω_k;
a_n, σ_n), whose lobe axes and sharpness are fixed while the prior is frozen. So W is built once
per frame (``FrameShading``) and a step costs a matrix product and the splat, not N·K
exponentials and their gradients: the profiled main job spent 224 of light_fit's 398 s in them.
W is N·K floats a frame (32 MB for 16k Gaussians and 512 lights). The splat itself is linear in
the colours and its pairs and weights depend on the frozen geometry alone, so it too is done once
per frame (``uravatar.render.frozen_splat``): a step's render is a sparse product.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from uravatar.appearance.light_init import sphere_neighbour_edges
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.errors import StageInputError
from uravatar.model.assembly import PriorGaussians
from uravatar.model.prior import UniversalPrior
from uravatar.render.frozen_splat import FrozenSplat
from uravatar.render.lighting import DistantLights, project_lights_to_sh, sg_sharpness_from_roughness
from uravatar.render.radiance_transfer import (
    diffuse_radiance,
    reflect,
    specular_normals,
    view_directions,
)
from uravatar.training.prior_data import PriorCorpus, SubjectData

_LOG = logging.getLogger("light_fit")
# 08_light_fit's fitted lights: directions, intensities, initial_intensities [N, 3] (body frame),
# frame [F] (the 00_ingest ids fitted on).
LIGHTS_FILE = "lights.npz"


@dataclass(frozen=True)
class LightFitSettings:
    """Fields: iterations 300 Adam steps (the paper's 3k at its scale); batch_frames 4 frames
    per step; lr 0.05, relative to the mean initial intensity (Adam's steps are in parameter
    units); seed 0 (frame sampling); smoothness 0.02: weight of the mean L1 difference between
    each light and its `neighbours` (6) nearest lights, relative to the mean initial intensity
    (the tie 07_light_init's estimate has); 0 is the paper's plain L1 (config.yaml says why
    0.02)."""

    iterations: int = 300
    batch_frames: int = 4
    lr: float = 0.05
    seed: int = 0
    smoothness: float = 0.02
    neighbours: int = 6


@dataclass
class LightFitResult:
    """directions [N, 3], intensities [N, 3] fitted and initial_intensities [N, 3]; history:
    per step {step, l1}; l1_initial / l1_final: the face-region L1 over all frames before and
    after; renders_initial / renders_final [F, H, W, 3] of every frame."""

    directions: np.ndarray
    intensities: np.ndarray
    initial_intensities: np.ndarray
    history: list[dict[str, float]]
    l1_initial: float
    l1_final: float
    renders_initial: np.ndarray
    renders_final: np.ndarray
    l1_flat: float = float("nan")

    @property
    def flat_ratio(self) -> float:
        """l1_final over the L1 of each frame's face painted in its own mean colour: a render
        that explains the face no better than a flat colour (a blob, a face in the wrong place)
        comes near 1 whatever its L1 fell from."""
        return self.l1_final / self.l1_flat if self.l1_flat > 0 else float("nan")


@torch.no_grad()
def decode_frames(
    model: UniversalPrior, subject: SubjectData
) -> tuple[list[PriorGaussians], list[PinholeCamera]]:
    """Each frame's Gaussians (posterior-mean expression) and body-frame camera, decoded once."""
    model.eval()
    corpus = PriorCorpus([subject])
    gaussians, cameras = [], []
    for n in range(subject.count):
        batch = corpus.batch(np.array([n]))
        identity = model.encode_identity(batch.t_mean, batch.g_mean)
        expression = model.encode_expression(batch.delta_g, sample=False)
        gaussians.append(
            model.decode(identity, expression, batch.gaze, batch.neck, batch.camera_center).gaussians
        )
        cameras.append(batch.cameras[0])
    return gaussians, cameras


def _masked_l1(image: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    weight = mask[..., None].to(image)
    return ((image - target).abs() * weight).sum() / (weight.sum() * 3).clamp_min(1.0)


class _SpecularProduct(torch.autograd.Function):
    """``W @ I`` for the fixed ``W [N, K]``, with the backward ``(grad^T W)^T``: the same numbers as
    autograd's ``W^T grad``, which reads the tall W column-wise and took 3.4x as long here."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, intensities: Tensor, weights: Tensor) -> Tensor:
        ctx.weights = weights
        return weights @ intensities

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad: Tensor) -> tuple[Tensor, None]:
        return (grad.t() @ ctx.weights).t(), None


@dataclass
class FrameShading:
    """One frame's frozen Gaussians with the lighting-independent parts of their shading.

    Fields: gaussians (batch of one), camera (cast to the Gaussians' dtype), specular_weights
    [N, K] W_nk = v_n G_s(ω_k; a_n, σ_n), so c_spec = W I; sh_degree of the diffuse transfer;
    splat: the frame's compositing of the Gaussians (the rasterizer's torch path, once).
    """

    gaussians: PriorGaussians
    camera: PinholeCamera
    specular_weights: Tensor
    sh_degree: int
    splat: FrozenSplat

    @classmethod
    @torch.no_grad()
    def build(cls, gaussians: PriorGaussians, camera: PinholeCamera, directions: Tensor) -> FrameShading:
        means = gaussians.means[0]
        camera = camera.to(dtype=means.dtype, device=means.device)
        appearance = gaussians.appearance(0)
        normals = specular_normals(gaussians.mesh_normals[0], appearance.normal_offset)
        axes = reflect(view_directions(means, camera.center), normals)
        sharpness = sg_sharpness_from_roughness(appearance.roughness.reshape(-1))
        lobes = torch.exp(sharpness.reshape(-1, 1) * (axes @ directions.to(axes).T - 1.0))
        weights = appearance.visibility.reshape(-1, 1) * lobes
        coefficients = appearance.transfer_color.shape[1] + appearance.transfer_mono.shape[1]
        g = gaussians
        splat = FrozenSplat.build(g.means[0], g.quats[0], g.scales[0], g.opacities[0], camera)
        return cls(gaussians, camera, weights, int(round(coefficients**0.5)) - 1, splat)

    def render(self, directions: Tensor, intensities: Tensor) -> Tensor:
        """[H, W, 3] the frame under lights (directions [K, 3], intensities [K, 3]); equal to
        ``render_prior`` of the same Gaussians and lights, differentiable in the intensities."""
        g = self.gaussians
        appearance = g.appearance(0)
        intensities = intensities.to(self.specular_weights)
        light_sh = project_lights_to_sh(
            DistantLights(directions.to(intensities), intensities), self.sh_degree
        )
        diffuse = diffuse_radiance(
            appearance.albedo, appearance.transfer_color, appearance.transfer_mono, light_sh
        )
        colour = diffuse.clamp_min(0.0) + _SpecularProduct.apply(intensities, self.specular_weights)
        return self.splat.render(colour)


def flat_l1(targets: Tensor, masks: Tensor) -> float:
    """Mean over frames of the face-region L1 between each frame and its face's mean colour."""
    losses = []
    for target, mask in zip(targets, masks):
        weight = mask[..., None].to(target)
        mean = (target * weight).sum((0, 1)) / weight.sum().clamp_min(1.0)
        losses.append(float(_masked_l1(mean.expand_as(target), target, mask)))
    return float(np.mean(losses)) if losses else float("nan")


def fit_lights(
    model: UniversalPrior,
    subject: SubjectData,
    face_masks: np.ndarray,
    settings: LightFitSettings = LightFitSettings(),
) -> LightFitResult:
    for p in model.parameters():
        p.requires_grad_(False)
    gaussians, cameras = decode_frames(model, subject)
    targets, masks = subject.images, torch.as_tensor(face_masks)
    directions = subject.light_directions[0]
    frames = [FrameShading.build(g, c, directions) for g, c in zip(gaussians, cameras)]
    del gaussians
    initial = subject.light_irradiance[0].clone()
    intensity = torch.nn.Parameter(initial.clone())
    scale = float(initial.mean().clamp_min(1e-6))
    optimizer = torch.optim.Adam([intensity], lr=settings.lr * scale)
    edges = (
        torch.as_tensor(sphere_neighbour_edges(directions.numpy(), settings.neighbours))
        if settings.smoothness > 0
        else None
    )
    rng = np.random.default_rng(settings.seed)

    def all_l1(values: Tensor) -> tuple[float, np.ndarray]:
        with torch.no_grad():
            renders = torch.stack([frame.render(directions, values) for frame in frames])
            losses = [float(_masked_l1(r, t, m)) for r, t, m in zip(renders, targets, masks)]
        return float(np.mean(losses)), renders.clamp(0, 1).numpy()

    l1_initial, renders_initial = all_l1(initial)
    history = []
    for step in tqdm(range(settings.iterations), desc="light_fit", mininterval=5.0, leave=False):
        batch = rng.choice(subject.count, size=min(settings.batch_frames, subject.count), replace=False)
        optimizer.zero_grad(set_to_none=True)
        loss = torch.stack(
            [_masked_l1(frames[n].render(directions, intensity), targets[n], masks[n]) for n in batch]
        ).mean()
        if edges is not None:
            ties = (intensity[edges[:, 0]] - intensity[edges[:, 1]]).abs().mean() / scale
            (loss + settings.smoothness * ties).backward()
        else:
            loss.backward()
        optimizer.step()
        with torch.no_grad():
            intensity.clamp_(min=0.0)
        history.append({"step": step, "l1": float(loss)})
    l1_final, renders_final = all_l1(intensity)
    _LOG.info("light fit: %d steps, face-region L1 %.5f -> %.5f", settings.iterations, l1_initial, l1_final)
    return LightFitResult(
        directions.numpy(),
        intensity.detach().numpy(),
        initial.numpy(),
        history,
        l1_initial,
        l1_final,
        renders_initial,
        renders_final,
        flat_l1(targets, masks),
    )


def write_fitted_lights(folder: Path, result: LightFitResult, frames: np.ndarray) -> Path:
    """08_light_fit's ``lights.npz`` in ``folder``: the one writer of the artifact."""
    return save_npz(
        Path(folder) / LIGHTS_FILE,
        directions=result.directions,
        intensities=result.intensities,
        initial_intensities=result.initial_intensities,
        frame=frames,
    )


def read_fitted_lights(folder: Path, subject: str, stage: str) -> DistantLights:
    """The fitted lights of an 08_light_fit (or 09_finetune, which copies them) folder, with the
    file's dtype; a missing or unreadable file is a ``StageInputError`` of ``stage``."""
    path = Path(folder) / LIGHTS_FILE
    try:
        fitted = load_npz(path)
        return DistantLights(torch.as_tensor(fitted["directions"]), torch.as_tensor(fitted["intensities"]))
    except (OSError, ValueError, KeyError) as exc:
        raise StageInputError(
            stage,
            subject,
            f"{path} is missing or unreadable ({exc})",
            f"rerun light_fit (delete results/subjects/{subject}/08_light_fit)",
        ) from exc

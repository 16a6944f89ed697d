"""The universal prior's training task (URAvatar Sec. 3.2.7) for ``uravatar.training.train``.

Each step encodes the identity of every sample's subject (T_mean, G_mean) and its frame's
expression (ΔG), decodes Gaussians for the sample's camera, renders them under the frame's
light pattern and takes L = L_rec + L_reg + λ_kl L_kl (``uravatar.model.losses.prior_loss``)
against the captured image. Batches mix subjects, cameras, frames and light patterns because
the sample index runs over all of them.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from uravatar.geometry.head_template import HeadTemplate
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import write_png
from uravatar.model import LossWeights, PriorTemplate, UniversalPrior, prior_loss, render_prior
from uravatar.model.config import ModelConfig
from uravatar.render.splatting import SplatSettings
from uravatar.training.loop import unwrap_model
from uravatar.training.prior_data import PriorBatch, PriorCorpus
from uravatar.training.task import TrainTask

PREVIEW_SAMPLES = 4


def reparameterization_noise(step: int, indices: np.ndarray, dim: int) -> Tensor:
    """ε [B, dim] of the reparameterisation, drawn from (step, sample index): the same for a
    sample whichever process holds it, so 2 processes × B/2 take 1 process × B's step."""
    return torch.stack(
        [
            torch.randn(dim, generator=torch.Generator().manual_seed(int(step) * 1_000_003 + int(i)))
            for i in indices
        ]
    )


def render_batch(
    model: nn.Module,
    batch: PriorBatch,
    sample: bool | None = None,
    noise: Tensor | None = None,
    settings: SplatSettings | None = None,
):
    """Forward (through ``model``, so DDP sees it) and render (``settings``: the splat's, None for
    the defaults); returns (output, render)."""
    out = model(
        batch.t_mean,
        batch.g_mean,
        batch.delta_g,
        batch.gaze,
        batch.neck,
        batch.camera_center,
        sample=sample,
        noise=noise,
    )
    return out, render_prior(out.gaussians, batch.cameras, batch.lights, settings=settings)


def batch_loss(out, render, batch: PriorBatch, weights: LossWeights):
    g = out.gaussians
    return prior_loss(
        render.image,
        batch.target,
        out.geometry_guide.head_vertices,
        batch.tracked,
        g.scales,
        g.opacities,
        g.visibility,
        g.is_eye,
        render.diffuse,
        out.expression.mu,
        out.expression.logvar,
        weights,
    )


class PriorTask(TrainTask):
    """Args: corpus (the training subjects), model config, the head template, loss weights."""

    def __init__(
        self,
        corpus: PriorCorpus,
        config: ModelConfig,
        template: HeadTemplate,
        weights: LossWeights = LossWeights(),
    ) -> None:
        self.corpus, self.config, self.template, self.weights = corpus, config, template, weights
        self.num_samples = corpus.count
        self.step = 0
        rng = np.random.default_rng(0)
        self.preview = np.sort(
            rng.choice(corpus.count, size=min(PREVIEW_SAMPLES, corpus.count), replace=False)
        )

    def build_model(self) -> nn.Module:
        return UniversalPrior(self.config, PriorTemplate(self.template, self.config))

    def begin_step(self, step: int) -> None:
        self.step = step

    def batch(self, indices: np.ndarray, device: torch.device) -> tuple[PriorBatch, Tensor]:
        return self.corpus.batch(indices, device), reparameterization_noise(
            self.step, indices, self.config.latent_dim
        ).to(device)

    def loss(self, model: nn.Module, batch: tuple[PriorBatch, Tensor]) -> tuple[Tensor, dict[str, float]]:
        batch, noise = batch
        out, render = render_batch(model, batch, noise=noise)
        terms = batch_loss(out, render, batch, self.weights)
        names = [k for k in asdict(self.weights) if hasattr(terms, k)]
        return terms.total, {name: float(getattr(terms, name).detach()) for name in names}

    def figures(self, model: nn.Module, out_dir: Path, step: int) -> None:
        """preview.png: captured (top) and rendered (bottom) for a few fixed training samples."""
        batch = self.corpus.batch(self.preview)
        _, render = render_batch(unwrap_model(model), batch, sample=False)
        top = np.concatenate(list(batch.target.numpy()), axis=1)
        bottom = np.concatenate(list(render.image.detach().clamp(0, 1).numpy()), axis=1)
        write_png(Path(out_dir) / "preview.png", linear_to_srgb_uint8(np.concatenate([top, bottom], axis=0)))

"""Finetuning the universal prior on one phone scan (URAvatar Sec. 3.3.2), as a task of the
generic training loop (``uravatar.training.train``: checkpoints, exact resume, loss curves).

The fitted lights are frozen; every encoder and decoder is trained with
L = L_rec + L_reg + λ_kl L_kl (the prior's loss) + L_alpha (rendered alpha against the capture's
matte) + L_perc. URAvatar's L_perc is a VGG loss, whose pretrained weights this pipeline never
downloads: with a local VGG-16 state dict (torchvision's key names) it is the L1 between VGG-16
feature maps; without one, a documented substitute with no learned weights: L1 between image
gradients plus 1 − SSIM at half and quarter resolution (multi-scale structure, edges). The
manifest records which was used. Captured frames are composited on black with their matte, as
the avatar renders on black.

The fitted lights are shaded through the rendering core's prefiltered-environment path,
prefiltered from the 512 lights themselves (``prefilter_environment`` integrates the specular lobe
over them exactly at each rung of its roughness ladder): the same light, at a cost that does not
grow with the light count (measured on the tiny demo: 512 point lights made a training step
about 7 s, most of it in the per-light specular terms and their gradients).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import write_png
from uravatar.model import LossWeights, PriorTemplate, UniversalPrior
from uravatar.model.config import ModelConfig
from uravatar.model.losses import ssim_loss, total_variation
from uravatar.model.prior import GUIDE_DECODED, GUIDE_GEOMETRIES
from uravatar.personalize.light_response_tie import LightResponseTie
from uravatar.personalize.personal_texture import PARAMETER, PersonalizedPrior
from uravatar.render.lighting import DistantLights
from uravatar.render.prefiltered_environment import prefilter_environment
from uravatar.render.splatting import SplatSettings
from uravatar.training.loop import unwrap_model
from uravatar.training.prior_data import PriorBatch, PriorCorpus
from uravatar.training.prior_task import batch_loss, render_batch, reparameterization_noise
from uravatar.training.task import TrainTask

VGG16_LAYERS = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512)  # through relu4_3
# Parts of the prior that can be kept frozen (UniversalPrior's submodules, Sec. 3.2.5's groups Φ).
FREEZABLE = (
    "identity_encoder",
    "expression_encoder",
    "geometry_decoder",
    "view_independent_decoder",
    "view_dependent_decoder",
    "eye_model",
)
SUBSTITUTE = "gradient L1 + (1 - SSIM) at 1/2 and 1/4 resolution (no pretrained weights)"


@dataclass(frozen=True)
class FinetuneWeights:
    """Fields: alpha 1.0 (L1 of rendered alpha against the matte); perceptual 0.1; geometry 1.0,
    L_geo's weight in the finetune in place of the prior's ``LossWeights.geometry`` (0.1), so the
    guide mesh follows the subject's tracked meshes (docs/personalize.md); face 10.0, an L1 over
    the face region (the tracked mesh's face triangles inside the matte, as eval_real measures)
    beside L_rec's over the whole matte, so the face keeps its share of the fit where hair and
    clothes fill the frame (validation: glasses_talking 25.27 -> 25.34 dB, val_a's relighting MAE
    0.0921 -> 0.0819; docs/personalize.md); texture_smoothness 1.0, the total variation of the
    finetune's change to T_mean (``uravatar.personalize.personal_texture``): the face Gaussians
    overlap, so a texel pattern finer than their footprint barely changes a training frame, and
    without a tie Adam's steps leave a coloured checkerboard in the map (validation: glasses_talking
    25.34 -> 25.32 dB, SSIM 0.7863 -> 0.7885; val_a unchanged; a clean map); light_response 300,
    the tie of D_fi's and D_fv's light response to the frozen prior's
    (``uravatar.personalize.light_response_tie``): the smallest weight tried at which the finetuned
    avatar relit val_a's held-out environments better than the zero-shot prior on MAE, MSE and SSIM
    (0 gave 0.0851 / 0.0135 / 0.7847 against the prior's 0.0786 / 0.0118 / 0.7818; 300: 0.0774 /
    0.0113 / 0.8009), at a cost of 0.38 dB on glasses_talking's self-reenactment (validation;
    docs/personalize.md)."""

    alpha: float = 1.0
    perceptual: float = 0.1
    geometry: float = 1.0
    face: float = 10.0
    texture_smoothness: float = 1.0
    light_response: float = 300.0


@dataclass(frozen=True)
class PersonalRates:
    """Learning rates of the subject-specific parts, as multiples of the networks' (finetune.lr).
    The paper finetunes everything at 1e-4 for 10k steps; a budget of a hundred-odd steps moves
    the identity only if its own parts learn faster.

    Fields:
        texture: 20 (chosen on the validation sets, docs/personalize.md). The subject's T_mean
            as a parameter (``uravatar.personalize.personal_texture``); 0 keeps T_mean fixed,
            as the paper.
            (Training E_id itself 10x faster gained nothing on the validation clip:
            docs/personalize.md.)
        parts: (part, multiple) pairs for parts of the prior (``FREEZABLE``'s names); parts not
            named train at 1x. The default trains the guide-mesh decoder at 30x: at 1x,
            the guide mesh of held-out expressions stayed far from the tracked meshes, which the
            FLARE-style baseline renders directly; the expression encoder at 30x too fitted the
            validation clip better still but relit the synthetic validation subject worse
            (docs/personalize.md).
    """

    texture: float = 20.0
    parts: tuple[tuple[str, float], ...] = (("geometry_decoder", 30.0),)

    def __post_init__(self) -> None:
        if self.texture < 0:
            raise ValueError(f"PersonalRates.texture must be >= 0, got {self.texture}")
        for name, scale in self.parts:
            if name not in FREEZABLE or scale <= 0:
                raise ValueError(
                    f"PersonalRates.parts: {name}={scale} (parts: {', '.join(FREEZABLE)}; scale > 0)"
                )

    def part_scale(self, parameter_name: str) -> float:
        """The rate multiple of a network parameter, by the prior part its name starts with."""
        return next((scale for name, scale in self.parts if parameter_name.startswith(name + ".")), 1.0)

    @property
    def trains_texture(self) -> bool:
        return self.texture > 0.0


def parse_part_rates(items: list[str]) -> tuple[tuple[str, float], ...]:
    """``PART=SCALE`` items (the step's --part-lr-scale) as ``PersonalRates.parts``."""
    parts = []
    for item in items:
        name, _, value = item.partition("=")
        try:
            parts.append((name, float(value)))
        except ValueError:  # no "=", or no number after it
            raise ValueError(f"{item!r} is not PART=SCALE") from None
    return tuple(parts)


class VGG16Features(nn.Module):
    """VGG-16's convolutional trunk to relu4_3 with torchvision's parameter names
    (``features.{i}.weight``), for a locally stored state dict; ImageNet normalisation inside."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels = 3
        for entry in VGG16_LAYERS:
            if entry == "M":
                layers.append(nn.MaxPool2d(2))
            else:
                layers += [nn.Conv2d(channels, int(entry), 3, padding=1), nn.ReLU(inplace=False)]
                channels = int(entry)
        self.features = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: Tensor) -> list[Tensor]:
        x = (image.permute(0, 3, 1, 2).clamp(0, 1) - self.mean) / self.std
        out = []
        for layer in self.features:
            x = layer(x)
            if isinstance(layer, nn.ReLU):
                out.append(x)
        return out


def load_vgg(path: Path) -> VGG16Features:
    vgg = VGG16Features()
    state = torch.load(path, map_location="cpu", weights_only=True)
    vgg.load_state_dict(
        {
            k: v
            for k, v in state.items()
            if k.startswith("features.") and int(k.split(".")[1]) < len(vgg.features)
        }
    )
    for p in vgg.parameters():
        p.requires_grad_(False)
    return vgg.eval()


def gradient_l1(image: Tensor, target: Tensor) -> Tensor:
    dx = lambda t: t[:, :, 1:] - t[:, :, :-1]  # noqa: E731
    dy = lambda t: t[:, 1:] - t[:, :-1]  # noqa: E731
    return (dx(image) - dx(target)).abs().mean() + (dy(image) - dy(target)).abs().mean()


def splat_at_scale(image_scale: float) -> SplatSettings:
    """Splat settings for frames resampled by ``image_scale``. 3DGS's low-pass dilation is in
    pixels², so at half resolution it widens each Gaussian four times as much, against its
    footprint, as at the full resolution the avatar is evaluated and exported at, and the layers of
    overlapping Gaussians mix differently. Scaled by image_scale², a training render is the
    full-resolution render area-averaged (on landscape_small_face's finetuned avatar the face was
    0.020 / 0.006 / 0.011 brighter in R / G / B at half resolution; with the scaled dilation, 1e-4)."""
    default = SplatSettings()
    return replace(default, eps2d=default.eps2d * image_scale**2)


def face_region_l1(image: Tensor, target: Tensor, face: Tensor | None) -> Tensor:
    """Mean L1 of [B, H, W, 3] images over the face region [B, H, W] (0 without one or where it is empty)."""
    if face is None:
        return image.new_zeros(())
    weight = face[..., None].to(image.dtype)
    return ((image - target).abs() * weight).sum() / (3.0 * weight.sum()).clamp_min(1.0)


def texture_smoothness(model: nn.Module) -> Tensor:
    """Total variation of the finetune's change to the subject's T_mean (0 where T_mean is fixed)."""
    model = unwrap_model(model)
    if not isinstance(model, PersonalizedPrior):
        return next(model.parameters()).new_zeros(())
    return total_variation(model.texture_change())


def perceptual_substitute(image: Tensor, target: Tensor) -> Tensor:
    """Gradient L1 plus 1 − SSIM at half and quarter resolution of [B, H, W, 3] images."""
    loss = gradient_l1(image, target)
    a, b = image.permute(0, 3, 1, 2), target.permute(0, 3, 1, 2)
    for _ in range(2):
        a, b = F.avg_pool2d(a, 2), F.avg_pool2d(b, 2)
        loss = loss + ssim_loss(a.permute(0, 2, 3, 1), b.permute(0, 2, 3, 1))
    return loss


class FinetuneTask(TrainTask):
    """Args: the subject's frames (one ``SubjectData`` carrying the fitted lights), the prior's
    state dict and config, the template, loss weights, an optional local VGG-16, the parts kept
    frozen, the personal learning rates, where the guide mesh's head comes from
    (``uravatar.model.prior.GUIDE_GEOMETRIES``: tracked, the frames' own ΔG, or decoded by D_g),
    the frames' face-region masks [N, H, W] for ``FinetuneWeights.face`` (None: no face term),
    and the factor the frames were resampled by (``splat_at_scale``)."""

    def __init__(
        self,
        corpus: PriorCorpus,
        prior_state: dict,
        config: ModelConfig,
        template,
        weights: LossWeights = LossWeights(),
        extra: FinetuneWeights = FinetuneWeights(),
        vgg: VGG16Features | None = None,
        frozen: tuple[str, ...] = (),
        rates: PersonalRates = PersonalRates(),
        guide_geometry: str = GUIDE_DECODED,
        face_masks: Tensor | None = None,
        image_scale: float = 1.0,
    ) -> None:
        unknown = [name for name in frozen if name not in FREEZABLE]
        if unknown:
            raise ValueError(f"cannot freeze {unknown}: the prior's parts are {', '.join(FREEZABLE)}")
        if guide_geometry not in GUIDE_GEOMETRIES:
            raise ValueError(f"guide geometry {guide_geometry!r} is none of {', '.join(GUIDE_GEOMETRIES)}")
        self.guide_geometry = guide_geometry
        self.corpus, self.prior_state, self.config, self.template, self.frozen = (
            corpus,
            prior_state,
            config,
            template,
            tuple(frozen),
        )
        self.weights = replace(weights, geometry=extra.geometry)
        self.extra, self.vgg, self.rates = extra, vgg, rates
        if face_masks is not None and tuple(face_masks.shape) != tuple(corpus.subjects[0].masks.shape):
            raise ValueError(
                f"face masks {tuple(face_masks.shape)} do not match the frames' mattes {tuple(corpus.subjects[0].masks.shape)}"
            )
        self.face_masks = None if face_masks is None else face_masks.float()
        self.splat = splat_at_scale(image_scale)
        self.light_tie = (
            LightResponseTie(
                prior_state, config, template, corpus.subjects[0].t_mean, corpus.subjects[0].g_mean
            )
            if extra.light_response > 0
            else None
        )
        self.num_samples = corpus.count
        self.step = 0
        self.preview = np.unique(np.linspace(0, corpus.count - 1, min(4, corpus.count)).round().astype(int))
        subject = corpus.subjects[0]
        lights = DistantLights(subject.light_directions[0].double(), subject.light_irradiance[0].double())
        self.environment = prefilter_environment(lights).to(dtype=torch.float32)

    @property
    def perceptual_kind(self) -> str:
        return "vgg16 (local weights)" if self.vgg is not None else SUBSTITUTE

    def build_model(self) -> nn.Module:
        template = PriorTemplate(self.template, self.config)
        if self.rates.trains_texture:
            model: UniversalPrior = PersonalizedPrior(self.config, template, self.corpus.subjects[0].t_mean)
            result = model.load_state_dict(self.prior_state, strict=False)
            if result.unexpected_keys or set(result.missing_keys) != {PARAMETER}:
                raise RuntimeError(
                    f"the prior's state does not fit the network: missing {result.missing_keys}, unexpected {result.unexpected_keys}"
                )
        else:
            model = UniversalPrior(self.config, template)
            model.load_state_dict(self.prior_state)
        for name in self.frozen:
            for p in getattr(model, name).parameters():
                p.requires_grad_(False)
        model.guide_geometry = self.guide_geometry
        return model

    def parameter_groups(self, model: nn.Module) -> list[dict]:
        """The networks at finetune.lr; the personal T_mean, when trained, at its rate."""
        texture = [p for name, p in model.named_parameters() if name == PARAMETER]
        by_scale: dict[float, list] = {}
        for name, p in model.named_parameters():
            if name != PARAMETER and p.requires_grad:
                by_scale.setdefault(self.rates.part_scale(name), []).append(p)
        groups = [
            {"params": ps} if scale == 1.0 else {"params": ps, "lr_scale": scale}
            for scale, ps in by_scale.items()
        ]
        return groups + ([{"params": texture, "lr_scale": self.rates.texture}] if texture else [])

    def begin_step(self, step: int) -> None:
        self.step = step

    def batch(self, indices: np.ndarray, device: torch.device) -> tuple[PriorBatch, Tensor, Tensor | None]:
        """(the frames, their reparameterisation noise, their face-region masks or None)."""
        batch = self.corpus.batch(indices, device)
        batch.target = batch.target * batch.mask[..., None]  # the avatar renders on black
        batch.lights = [self.environment.to(device=device)] * len(indices)
        noise = reparameterization_noise(self.step, indices, self.config.latent_dim).to(device)
        face = None if self.face_masks is None else self.face_masks[torch.as_tensor(indices)].to(device)
        return batch, noise, face

    def perceptual(self, image: Tensor, target: Tensor) -> Tensor:
        if self.vgg is None:
            return perceptual_substitute(image, target)
        return sum((a - b).abs().mean() for a, b in zip(self.vgg(image), self.vgg(target)))

    def loss(
        self, model: nn.Module, batch: tuple[PriorBatch, Tensor, Tensor | None]
    ) -> tuple[Tensor, dict[str, float]]:
        batch, noise, face = batch
        out, render = render_batch(model, batch, noise=noise, settings=self.splat)
        terms = batch_loss(out, render, batch, self.weights)
        alpha = (render.alpha - batch.mask).abs().mean()
        perceptual = self.perceptual(render.image, batch.target)
        face_l1 = face_region_l1(render.image, batch.target, face)
        total = terms.total + self.extra.alpha * alpha + self.extra.perceptual * perceptual
        total = total + self.extra.face * face_l1
        smoothness = texture_smoothness(model)
        total = total + self.extra.texture_smoothness * smoothness
        tie = total.new_zeros(()) if self.light_tie is None else self.light_tie(out, batch)
        total = total + self.extra.light_response * tie
        logged = {
            name: float(getattr(terms, name).detach())
            for name in ("l1", "ssim", "geometry", "kl", "scale", "negative_color")
        }
        logged.update(
            alpha=float(alpha.detach()),
            perceptual=float(perceptual.detach()),
            face_l1=float(face_l1.detach()),
            texture_tv=float(smoothness.detach()),
            light_response=float(tie.detach()),
        )
        return total, logged

    @torch.no_grad()
    def frame_l1(self, model: nn.Module) -> float:
        """Mean L1 between the avatar (posterior-mean codes) and every training frame inside its
        matte: the headline of the finetune, measured on all frames rather than a step's batch."""
        model = unwrap_model(model).eval()
        errors = []
        for n in range(self.corpus.count):
            batch = self.corpus.batch(np.array([n]))
            batch.lights = [self.environment]
            _, render = render_batch(model, batch, sample=False, settings=self.splat)
            weight = batch.mask[..., None].expand_as(render.image)
            errors.append(
                float(
                    ((render.image - batch.target * weight).abs() * weight).sum()
                    / weight.sum().clamp_min(1.0)
                )
            )
        return float(np.mean(errors))

    def figures(self, model: nn.Module, out_dir: Path, step: int) -> None:
        """preview.png: captured on black (top) and the finetuned avatar (bottom)."""
        batch = self.corpus.batch(self.preview)
        batch.lights = [self.environment] * len(self.preview)
        _, render = render_batch(unwrap_model(model), batch, sample=False, settings=self.splat)
        top = np.concatenate(list((batch.target * batch.mask[..., None]).numpy()), axis=1)
        bottom = np.concatenate(list(render.image.clamp(0, 1).numpy()), axis=1)
        write_png(Path(out_dir) / "preview.png", linear_to_srgb_uint8(np.concatenate([top, bottom], axis=0)))

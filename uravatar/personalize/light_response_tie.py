"""A tie of the finetuned avatar's light response to the universal prior's.

The finetune sees its subject under one light. Trained freely, the networks explain part of that
light's residual (what the fitted lights get wrong) in how each Gaussian answers light: the
transfer residuals and roughness of D_fi, the visibility and normal offsets of D_fv. Relit under
another environment, that baked residual shows. On the synthetic validation subject val_a every
finetune that trained the networks relit held-out environments worse than the zero-shot prior,
while one that trained only the subject's T_mean (an albedo edit) relit them better
(docs/personalize.md, session 19).

The tie leaves albedo, opacity and geometry free and holds the light response at the prior's: at
the finetune's own expression codes, gaze, neck and views, the frozen prior's D_fi and D_fv
(conditioned on the subject's unwrapped T_mean and G_mean) give the reference maps, and the term
is their mean absolute difference from the finetuned decoders' maps.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from uravatar.model import PriorTemplate, UniversalPrior
from uravatar.model.config import ModelConfig
from uravatar.model.decoders import ViewDependentMaps, ViewIndependentMaps
from uravatar.model.prior import PriorOutput, head_view_direction
from uravatar.training.prior_data import PriorBatch

# D_fi's and D_fv's fields that set how a Gaussian answers light rather than where it is or its albedo.
VIEW_INDEPENDENT_FIELDS = ("transfer_color", "transfer_mono", "roughness")
VIEW_DEPENDENT_FIELDS = ("normal_offset", "visibility")


def light_response_difference(
    maps_vi: ViewIndependentMaps,
    maps_vd: ViewDependentMaps,
    reference_vi: ViewIndependentMaps,
    reference_vd: ViewDependentMaps,
) -> Tensor:
    """Mean over the tied fields of the mean absolute difference of two decoders' maps."""
    pairs = [(getattr(maps_vi, f), getattr(reference_vi, f)) for f in VIEW_INDEPENDENT_FIELDS]
    pairs += [(getattr(maps_vd, f), getattr(reference_vd, f)) for f in VIEW_DEPENDENT_FIELDS]
    return torch.stack([(a - b.detach()).abs().mean() for a, b in pairs]).mean()


class LightResponseTie(nn.Module):
    """Args: the prior's state dict, config and template, and the subject's T_mean and G_mean
    ([3, S, S] each, 06_uv's maps); call with the finetune's forward output and its batch. Keeps
    frozen copies of D_fi and D_fv and the prior's bias maps for this subject, nothing else."""

    def __init__(
        self, prior_state: dict, config: ModelConfig, template, t_mean: Tensor, g_mean: Tensor
    ) -> None:
        super().__init__()
        prior = UniversalPrior(config, PriorTemplate(template, config))
        prior.load_state_dict(prior_state)
        prior.requires_grad_(False)
        with torch.no_grad():
            code = prior.identity_encoder(t_mean[None], g_mean[None])
        self.biases = {
            name: [b.detach() for b in code.biases[name]] for name in ("view_independent", "view_dependent")
        }
        self.view_independent_decoder = prior.view_independent_decoder.eval()
        self.view_dependent_decoder = prior.view_dependent_decoder.eval()

    @torch.no_grad()
    def reference_maps(self, z: Tensor, batch: PriorBatch) -> tuple[ViewIndependentMaps, ViewDependentMaps]:
        """The prior's D_fi and D_fv maps at codes z [B, D] and the batch's gaze, neck and views."""
        self.to(z.device)

        def expanded(name: str) -> list[Tensor]:
            return [b.to(z.device).expand(z.shape[0], *b.shape[1:]) for b in self.biases[name]]

        view_dir = head_view_direction(batch.camera_center)
        vi = self.view_independent_decoder(z, batch.gaze, batch.neck, expanded("view_independent"))
        vd = self.view_dependent_decoder(z, batch.gaze, batch.neck, view_dir, expanded("view_dependent"))
        return vi, vd

    def forward(self, out: PriorOutput, batch: PriorBatch) -> Tensor:
        reference_vi, reference_vd = self.reference_maps(out.expression.z.detach(), batch)
        return light_response_difference(
            out.maps.view_independent, out.maps.view_dependent, reference_vi, reference_vd
        )


__all__ = [
    "LightResponseTie",
    "light_response_difference",
    "VIEW_DEPENDENT_FIELDS",
    "VIEW_INDEPENDENT_FIELDS",
]

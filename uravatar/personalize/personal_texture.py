"""The subject's mean albedo texture T_mean as a finetuned parameter.

URAvatar finetunes every encoder and decoder for 10k steps at lr 1e-4 (Sec. 3.3.2); the identity
then moves far from the prior's. A CPU budget of tens of steps at that rate leaves E_id's output
where the prior put it: on real clips the avatar stayed the prior's smooth generic head while the
FLARE-style baseline, whose texture is fitted at lr 5e-3, painted the subject's own (eval_real:
3-7 dB lower PSNR). T_mean is E_id's input and, through its skip connection, the base of the
Gaussians' albedo ρ (``IdentityEncoder``), so making it a parameter with its own learning rate
personalises the albedo per texel (and the bias maps through E_id) within the budget, without
changing the network's architecture: the finetuned model is still a ``UniversalPrior`` state dict
beside a T_mean map, which every consumer reads as it reads 06_uv's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch import Tensor, nn

from uravatar.io.images import read_exr, write_exr
from uravatar.model.config import ModelConfig
from uravatar.model.prior import IdentityCode, UniversalPrior
from uravatar.model.template import PriorTemplate

PARAMETER = "personal_t_mean"
T_MEAN_FILE = "t_mean.exr"


class PersonalizedPrior(UniversalPrior):
    """A ``UniversalPrior`` whose T_mean is a parameter (``personal_t_mean``, [1, 3, S, S])
    initialised from the subject's map; its identity encoding ignores the T_mean it is given."""

    def __init__(self, config: ModelConfig, template: PriorTemplate, t_mean: Tensor) -> None:
        super().__init__(config, template)
        initial = t_mean.detach().clone().reshape(1, *t_mean.shape[-3:])
        self.personal_t_mean = nn.Parameter(initial.clone())
        self.register_buffer("initial_t_mean", initial, persistent=False)

    def texture_change(self) -> Tensor:
        """[1, 3, S, S] how far the finetune has moved T_mean from the subject's map."""
        return self.personal_t_mean - self.initial_t_mean

    def encode_identity(
        self, t_mean: Tensor, g_mean: Tensor, t_eye: Tensor | None = None, g_eye: Tensor | None = None
    ) -> IdentityCode:
        return super().encode_identity(self.personal_t_mean.expand_as(t_mean), g_mean, t_eye, g_eye)


def split_personal_state(state: dict[str, Tensor]) -> tuple[dict[str, Tensor], np.ndarray | None]:
    """(the ``UniversalPrior`` state dict, T_mean [S, S, 3] or None) of a finetuned state dict."""
    state = dict(state)
    t_mean = state.pop(PARAMETER, None)
    return state, None if t_mean is None else t_mean[0].detach().cpu().numpy().transpose(1, 2, 0).astype(
        np.float32
    )


def write_personal_texture(folder: Path, t_mean: np.ndarray) -> Path:
    path = Path(folder) / T_MEAN_FILE
    write_exr(path, np.clip(np.asarray(t_mean, np.float32), 0.0, None), half=False)
    return path


def read_personal_texture(folder: Path) -> np.ndarray | None:
    """The finetuned T_mean [S, S, 3] of a model folder, or None where it has none (a prior)."""
    path = Path(folder) / T_MEAN_FILE
    return read_exr(path)[..., :3] if path.is_file() else None


def texture_difference(before: np.ndarray, after: np.ndarray) -> float:
    """Mean absolute change of the albedo map (linear units), a figure of how far finetuning moved it."""
    return float(np.abs(np.asarray(after, np.float64) - np.asarray(before, np.float64)).mean())


__all__ = [
    "PersonalizedPrior",
    "read_personal_texture",
    "split_personal_state",
    "texture_difference",
    "write_personal_texture",
    "T_MEAN_FILE",
    "PARAMETER",
]

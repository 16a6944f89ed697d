"""A low-order correction of the scan's fitted lights, learnt in the finetune.

08_light_fit fits the 512 light intensities through the frozen prior (URAvatar Sec. 3.3.2), whose
avatar is not yet the subject: on a real clip it renders a generic head, so the lights absorb
part of the difference between that head and the subject's face. The finetune then makes the
avatar the subject's under those lights, frozen, and the shading error that a head turning in
them leaves is not something a texture can absorb. The FLARE-style baseline fits its lights with
its texture and has no such handicap.

The correction is small on purpose: a per-channel gain on the whole environment (diffuse and
specular) and an additive change of its diffuse lighting's spherical harmonics up to degree 2
(the 9 coefficients that carry a Lambertian surface's irradiance), 30 numbers in all, learnt
with the networks. It belongs to the scan's light only: a relit avatar under any other
environment never sees it; the self-reenactment under the scan's light does
(``uravatar.avatar.Avatar.fitted_environment``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from uravatar.io.atomic import atomic_write_json
from uravatar.render.prefiltered_environment import PrefilteredEnvironment

SCAN_LIGHT_FILE = "scan_light.json"
SH_DEGREE = 2
PREFIX = "scan_light."


class ScanLightCorrection(nn.Module):
    """log_gain [3] and sh_delta [(SH_DEGREE+1)², 3], both zero at the start (no change)."""

    def __init__(self) -> None:
        super().__init__()
        self.log_gain = nn.Parameter(torch.zeros(3))
        self.sh_delta = nn.Parameter(torch.zeros((SH_DEGREE + 1) ** 2, 3))

    def forward(self, environment: PrefilteredEnvironment) -> PrefilteredEnvironment:
        return corrected_environment(environment, self.log_gain, self.sh_delta)


def corrected_environment(
    environment: PrefilteredEnvironment, log_gain: Tensor, sh_delta: Tensor
) -> PrefilteredEnvironment:
    """The environment with every radiance scaled by exp(log_gain) per channel and sh_delta
    added to its lowest SH coefficients (differentiable in both)."""
    log_gain = log_gain.to(environment.log_radiance)
    sh = environment.sh.to(log_gain) * torch.exp(log_gain)
    sh_delta = sh_delta.to(sh)
    sh = torch.cat([sh[: len(sh_delta)] + sh_delta, sh[len(sh_delta) :]])
    return PrefilteredEnvironment(
        environment.roughness, environment.log_radiance + log_gain, environment.log_slope, sh
    )


def split_scan_light(state: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict | None]:
    """(the state dict without the correction, the correction as JSON-ready lists or None)."""
    state = dict(state)
    gain, delta = state.pop(PREFIX + "log_gain", None), state.pop(PREFIX + "sh_delta", None)
    if gain is None or delta is None:
        return state, None
    return state, {
        "log_gain": gain.detach().cpu().double().tolist(),
        "sh_delta": delta.detach().cpu().double().tolist(),
        "sh_degree": SH_DEGREE,
    }


def write_scan_light(folder: Path, correction: dict) -> Path:
    path = Path(folder) / SCAN_LIGHT_FILE
    atomic_write_json(path, correction)
    return path


def read_scan_light(folder: Path) -> tuple[Tensor, Tensor] | None:
    """(log_gain [3], sh_delta [9, 3]) of a model folder's correction, or None where it has none."""
    path = Path(folder) / SCAN_LIGHT_FILE
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return (
        torch.as_tensor(np.asarray(data["log_gain"], np.float64)),
        torch.as_tensor(np.asarray(data["sh_delta"], np.float64)),
    )


def scan_light_figures(correction: dict) -> dict[str, object]:
    """Figures for the manifest: the gain per channel and the size of the SH change relative to
    nothing (its norm, in the SH's radiance units)."""
    return {
        "scan_light_gain": [float(np.exp(g)) for g in correction["log_gain"]],
        "scan_light_sh_delta_norm": float(np.linalg.norm(np.asarray(correction["sh_delta"]))),
    }

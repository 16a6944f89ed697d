"""A low-order correction of the scan's fitted lights, learnt in the finetune.

08_light_fit fits the 512 light intensities through the frozen prior (URAvatar Sec. 3.3.2), whose
avatar is not yet the subject: on a real clip it renders a generic head, so the lights absorb
part of the difference between that head and the subject's face. The finetune then makes the
avatar the subject's under those lights, frozen, and the shading error that a head turning in
them leaves is not something a texture can absorb. The FLARE-style baseline fits its lights with
its texture and has no such handicap.

The correction is small on purpose: an additive change of the diffuse lighting's spherical
harmonics of degrees 1 and 2 (with the constant term, the 9 coefficients that carry a Lambertian
surface's irradiance), 24 numbers in all, learnt with the networks. It changes where the light
comes from, not how bright it is: the trained T_mean already sets the brightness, and a free
brightness of the light would trade against it (a darker albedo under a brighter scan light
relights darker everywhere else). It belongs to the scan's light only: a relit avatar under any other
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
    """sh_delta [(SH_DEGREE+1)² − 1, 3]: the change of SH coefficients 1 … 8 (degrees 1 and 2),
    zero at the start (no change)."""

    def __init__(self) -> None:
        super().__init__()
        self.sh_delta = nn.Parameter(torch.zeros((SH_DEGREE + 1) ** 2 - 1, 3))

    def forward(self, environment: PrefilteredEnvironment) -> PrefilteredEnvironment:
        return corrected_environment(environment, self.sh_delta)


def corrected_environment(environment: PrefilteredEnvironment, sh_delta: Tensor) -> PrefilteredEnvironment:
    """The environment with sh_delta added to its SH coefficients 1 … len(sh_delta)
    (differentiable in it); the constant term and the specular tables stay."""
    sh_delta = sh_delta.to(environment.sh)
    sh = environment.sh
    sh = torch.cat([sh[:1], sh[1 : 1 + len(sh_delta)] + sh_delta, sh[1 + len(sh_delta) :]])
    return PrefilteredEnvironment(environment.roughness, environment.log_radiance, environment.log_slope, sh)


def split_scan_light(state: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict | None]:
    """(the state dict without the correction, the correction as JSON-ready lists or None)."""
    state = dict(state)
    delta = state.pop(PREFIX + "sh_delta", None)
    if delta is None:
        return state, None
    return state, {"sh_delta": delta.detach().cpu().double().tolist(), "sh_degree": SH_DEGREE}


def write_scan_light(folder: Path, correction: dict) -> Path:
    path = Path(folder) / SCAN_LIGHT_FILE
    atomic_write_json(path, correction)
    return path


def read_scan_light(folder: Path) -> Tensor | None:
    """sh_delta [8, 3] of a model folder's correction, or None where it has none."""
    path = Path(folder) / SCAN_LIGHT_FILE
    if not path.is_file():
        return None
    return torch.as_tensor(np.asarray(json.loads(path.read_text())["sh_delta"], np.float64))


def scan_light_figures(correction: dict, environment: PrefilteredEnvironment) -> dict[str, float]:
    """Figures for the manifest: the SH change's norm against that of the scan light's own
    coefficients 1 … 8 (0: no change; 1: a change as large as the light's direction-dependent
    part)."""
    delta = np.asarray(correction["sh_delta"], np.float64)
    own = environment.sh[1 : 1 + len(delta)].detach().cpu().double().numpy()
    return {
        "scan_light_sh_change": float(np.linalg.norm(delta)),
        "scan_light_sh_change_relative": float(np.linalg.norm(delta) / max(np.linalg.norm(own), 1e-12)),
    }

"""A personalized avatar: the (finetuned) prior network with this subject's identity conditioning
and fitted lights, driven by an expression code, gaze and neck rotation and rendered for any
camera under any distant lighting (URAvatar Sec. 3.3, Fig. 1).

Everything is in the subject's body frame (docs/personalize.md): the neutral-orbit head frame of
the phone scan, where the fitted lights live. The identity encoders run once, at construction;
``render`` runs the decoders for the requested state and view, shades and splats.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import HeadTemplate
from uravatar.model.assembly import PriorGaussians
from uravatar.model.checkpoint import load_prior
from uravatar.model.expression_encoder import ExpressionCode
from uravatar.model.prior import GUIDE_TRACKED, IdentityCode, PriorOutput, UniversalPrior
from uravatar.model.render import Lighting, render_prior
from uravatar.personalize.light_fit import read_fitted_lights
from uravatar.personalize.personal_texture import read_personal_texture
from uravatar.personalize.phone_data import read_prior_maps
from uravatar.render.lighting import DistantLights
from uravatar.render.prefiltered_environment import PrefilteredEnvironment, prefilter_environment
from uravatar.training.prior_data import resize_map_array

FORWARD_GAZE = (0.0, 0.0, 1.0)  # the head frame's +z: straight ahead (uravatar.capture.gaze)


@dataclass
class AvatarFrame:
    """One render: image [H, W, 3] linear radiance on ``background``; alpha [H, W]; gaussians:
    the decoded Gaussians it was splatted from (a batch of one)."""

    image: Tensor
    alpha: Tensor
    gaussians: PriorGaussians


def _as_chw(image: np.ndarray, size: int) -> Tensor:
    return torch.as_tensor(resize_map_array(np.asarray(image, np.float32), size).transpose(2, 0, 1).copy())[
        None
    ]


def rotate_lighting(lights: DistantLights, rotation: np.ndarray) -> DistantLights:
    """Distant lights with directions turned by ``rotation`` [3, 3] (e.g. world → body frame)."""
    R = torch.as_tensor(np.asarray(rotation), dtype=lights.directions.dtype)
    return DistantLights(lights.directions @ R.T, lights.intensities)


class Avatar:
    """Args: the network (eval mode, frozen), its head template, the identity maps T_mean and
    G_mean [S, S, 3] (prior UV layout, head frame), the fitted lights (body frame)."""

    def __init__(
        self,
        model: UniversalPrior,
        template: HeadTemplate,
        t_mean: np.ndarray,
        g_mean: np.ndarray,
        lights: DistantLights,
    ) -> None:
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.template = template
        self.t_mean, self.g_mean = np.asarray(t_mean, np.float32), np.asarray(g_mean, np.float32)
        self.lights = DistantLights(
            torch.as_tensor(lights.directions, dtype=torch.float32),
            torch.as_tensor(lights.intensities, dtype=torch.float32),
        )
        size = model.config.gaussian_map_size
        with torch.no_grad():
            self.identity: IdentityCode = model.encode_identity(
                _as_chw(self.t_mean, size), _as_chw(self.g_mean, size)
            )
        self._fitted_environment: PrefilteredEnvironment | None = None

    @property
    def latent_dim(self) -> int:
        return self.model.config.latent_dim

    @classmethod
    def from_stages(
        cls, model_dir: Path, uv_dir: Path, light_fit_dir: Path, subject: str, stage: str
    ) -> Avatar:
        """The avatar of a run: a model folder (09_finetune, or prior_train's for the zero-shot
        avatar), 06_uv/prior's maps (T_mean replaced by the model folder's t_mean.exr where
        finetuning trained it) and 08_light_fit's lights. Missing inputs are a
        ``StageInputError`` of ``stage``."""
        model, template, _ = load_prior(model_dir, subject, stage)
        t_mean, g_mean = read_prior_maps(Path(uv_dir), subject, stage)
        personal = read_personal_texture(model_dir)
        t_mean = t_mean if personal is None else personal
        lights = read_fitted_lights(Path(light_fit_dir), subject, stage)
        return cls(model, template, t_mean, g_mean, lights)

    # ------------------------------------------------------------------ driving signals

    @torch.no_grad()
    def expression_code(self, delta_g: np.ndarray | Tensor) -> Tensor:
        """Posterior-mean codes z [K, D] of ΔG maps [K, S, S, 3] (head frame, prior UV layout)."""
        delta = np.asarray(delta_g.detach().cpu() if isinstance(delta_g, Tensor) else delta_g, np.float32)
        size = self.model.config.expression_input_size
        maps = torch.as_tensor(
            np.stack([resize_map_array(d, size) for d in delta]).transpose(0, 3, 1, 2).copy()
        )
        return self.model.encode_expression(maps, sample=False).mu

    def neutral_code(self) -> Tensor:
        """z [D] of the neutral face (ΔG = 0)."""
        size = self.model.config.expression_input_size
        return self.expression_code(np.zeros((1, size, size, 3), np.float32))[0]

    @staticmethod
    def forward_gaze() -> Tensor:
        """[2, 3] both eyes straight ahead."""
        return torch.tensor([FORWARD_GAZE, FORWARD_GAZE], dtype=torch.float32)

    # ------------------------------------------------------------------ lighting

    def fitted_environment(self) -> PrefilteredEnvironment:
        """The fitted lights prefiltered (one lookup per Gaussian whatever the light count)."""
        if self._fitted_environment is None:
            self._fitted_environment = prefilter_environment(self.lights).to(dtype=torch.float32)
        return self._fitted_environment

    @staticmethod
    def environment_lighting(env: np.ndarray, rotation: np.ndarray | None = None) -> PrefilteredEnvironment:
        """A lat-long environment [H, W, 3] (radiance) as lighting; ``rotation`` [3, 3] maps the
        map's frame to the body frame (identity: the map is already in it)."""
        env = np.asarray(env, np.float64)
        if rotation is not None and not np.allclose(rotation, np.eye(3)):
            from uravatar.render.latlong import latlong_directions, sample_latlong

            dirs = latlong_directions(*env.shape[:2])  # body-frame directions of the output pixels
            env = sample_latlong(env, dirs @ np.asarray(rotation, np.float64))  # R^T d, row-vector form
        return prefilter_environment(env).to(dtype=torch.float32)

    # ------------------------------------------------------------------ decoding and rendering

    @property
    def guide_geometry(self) -> str:
        """Where the guide mesh's head comes from when a driving ΔG is given
        (``uravatar.model.prior.GUIDE_GEOMETRIES``, from the model's model.json)."""
        return self.model.guide_geometry

    def _head_offsets(self, delta_g: np.ndarray | Tensor | None) -> Tensor | None:
        """The driving ΔG [S, S, 3] (head frame, prior UV layout) as the guide mesh's head
        offsets [1, 3, S, S], for an avatar finetuned on tracked geometry; else None (D_g's)."""
        if delta_g is None or self.guide_geometry != GUIDE_TRACKED:
            return None
        delta = torch.as_tensor(
            np.asarray(delta_g.detach().cpu() if isinstance(delta_g, Tensor) else delta_g)
        )
        return delta.to(torch.float32).reshape(1, *delta.shape[-3:]).permute(0, 3, 1, 2)

    @torch.no_grad()
    def decode_output(
        self, z: Tensor, gaze: Tensor, neck: Tensor, camera_center: Tensor, delta_g: np.ndarray | None = None
    ) -> PriorOutput:
        """The prior's whole output (Gaussians, guide mesh, maps; batch of one) for code z [D],
        gaze [2, 3], neck [3] axis-angle, seen from ``camera_center`` [3] (body frame). With the
        driving ΔG [S, S, 3] (the tracked mesh z was encoded from) an avatar whose
        ``guide_geometry`` is tracked places its head by it."""
        z = torch.as_tensor(z, dtype=torch.float32).reshape(1, -1)
        expression = ExpressionCode(mu=z, logvar=torch.zeros_like(z), z=z)
        centre = torch.as_tensor(camera_center, dtype=torch.float32).reshape(1, 3)
        return self.model.decode(
            self.identity,
            expression,
            torch.as_tensor(gaze, dtype=torch.float32).reshape(1, 2, 3),
            torch.as_tensor(neck, dtype=torch.float32).reshape(1, 3),
            centre,
            self._head_offsets(delta_g),
        )

    @torch.no_grad()
    def decode(
        self, z: Tensor, gaze: Tensor, neck: Tensor, camera: PinholeCamera, delta_g: np.ndarray | None = None
    ) -> PriorGaussians:
        """Gaussians (batch of one) for code z [D], gaze [2, 3], neck [3] axis-angle, as seen
        from ``camera`` (body frame; the view-dependent decoders take its centre), with the
        driving ΔG as in ``decode_output``."""
        return self.decode_output(z, gaze, neck, camera.to(dtype=torch.float32).center, delta_g).gaussians

    @torch.no_grad()
    def render(
        self,
        z: Tensor,
        gaze: Tensor,
        neck: Tensor,
        camera: PinholeCamera,
        lighting: Lighting | None = None,
        background: Tensor | None = None,
        delta_g: np.ndarray | Tensor | None = None,
    ) -> AvatarFrame:
        """Render the avatar in state (z, gaze, neck) for ``camera`` under ``lighting`` (body frame;
        default: the fitted lights, prefiltered); ``delta_g`` [S, S, 3]: the driving ΔG z was
        encoded from, which places the head of an avatar finetuned on tracked geometry."""
        gaussians = self.decode(z, gaze, neck, camera, delta_g)
        light = self.fitted_environment() if lighting is None else lighting
        out = render_prior(gaussians, [camera.to(dtype=torch.float32)], [light], background)
        return AvatarFrame(out.image[0], out.alpha[0], gaussians)


__all__ = ["Avatar", "AvatarFrame", "FORWARD_GAZE", "rotate_lighting"]

"""A randomly initialised tiny-preset prior on a small template head, decoded for one frontal
camera: the shared scene of the tests that shade or export the prior's Gaussians without a
trained model (tests/test_light_fit.py, tests/test_viewer.py)."""

from __future__ import annotations

import numpy as np
import torch

from uravatar.avatar.avatar import Avatar
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import head_template
from uravatar.model import PriorTemplate, UniversalPrior, from_preset_name
from uravatar.model.assembly import PriorGaussians
from uravatar.render.lighting import DistantLights, fibonacci_sphere

TEMPLATE_GRID = (32, 24, 8)  # columns, rows, eye segments


def frontal_camera(size: int, distance: float = 0.6) -> PinholeCamera:
    focal = size * 1.3
    centre = (size - 1) / 2
    return PinholeCamera.look_at(
        [0.05, 0.02, distance], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], focal, focal, centre, centre, size, size
    )


def tiny_avatar(seed: int = 0) -> Avatar:
    """An ``Avatar`` of an untrained tiny prior with a random albedo and a few lights."""
    torch.manual_seed(seed)
    config = from_preset_name("tiny")
    template = head_template(*TEMPLATE_GRID)
    prior_template = PriorTemplate(template, config)
    model = UniversalPrior(config, prior_template)
    size = config.gaussian_map_size
    rng = np.random.default_rng(seed + 1)
    t_mean = (0.3 + 0.4 * rng.random((size, size, 3))).astype(np.float32)
    g_mean = prior_template.position_map().numpy().transpose(1, 2, 0).astype(np.float32)
    return Avatar(model, template, t_mean, g_mean, random_lights(24, seed + 2))


def random_lights(count: int, seed: int) -> DistantLights:
    generator = torch.Generator().manual_seed(seed)
    directions = torch.as_tensor(fibonacci_sphere(count), dtype=torch.float32)
    return DistantLights(directions, 0.2 + torch.rand(count, 3, generator=generator))


def tiny_frame(size: int = 40) -> tuple[PriorGaussians, PinholeCamera]:
    """The tiny avatar's Gaussians for a slightly open, talking face, and the camera."""
    avatar = tiny_avatar()
    camera = frontal_camera(size)
    generator = torch.Generator().manual_seed(1)
    z = 0.5 * torch.randn(avatar.latent_dim, generator=generator)
    gaze = torch.nn.functional.normalize(torch.tensor([[0.1, 0.05, 1.0], [0.08, 0.05, 1.0]]), dim=-1)
    return avatar.decode(z, gaze, torch.tensor([0.05, 0.2, -0.03]), camera), camera

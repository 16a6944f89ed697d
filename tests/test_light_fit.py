"""Light fitting's per-frame shading cache (uravatar.personalize.light_fit.FrameShading): the same
image as the rendering core, and the same gradient with respect to the light intensities."""

from __future__ import annotations

import pytest
import torch
from tiny_avatar import random_lights, tiny_frame

from uravatar.model import render_prior
from uravatar.personalize.light_fit import FrameShading
from uravatar.render.lighting import DistantLights

IMAGE_SIZE = 40


@pytest.fixture(scope="module")
def frame():
    return tiny_frame(IMAGE_SIZE)


def test_cached_shading_renders_the_rendering_cores_image(frame):
    gaussians, camera = frame
    lights = random_lights(24, 2)
    shading = FrameShading.build(gaussians, camera, lights.directions)
    expected = render_prior(gaussians, [camera], [lights]).image[0]
    image = shading.render(lights.directions, lights.intensities)
    assert float(expected.abs().max()) > 0.05  # the head is in view and lit
    torch.testing.assert_close(image, expected, rtol=1e-4, atol=1e-5)


def test_cached_shading_has_the_rendering_cores_intensity_gradient(frame):
    gaussians, camera = frame
    lights = random_lights(24, 2)
    weights = torch.rand(IMAGE_SIZE, IMAGE_SIZE, 3, generator=torch.Generator().manual_seed(3))
    shading = FrameShading.build(gaussians, camera, lights.directions)

    def gradient(render) -> torch.Tensor:
        intensities = lights.intensities.clone().requires_grad_(True)
        (render(intensities) * weights).sum().backward()
        return intensities.grad

    ours = gradient(lambda i: shading.render(lights.directions, i))
    core = gradient(
        lambda i: render_prior(gaussians, [camera], [DistantLights(lights.directions, i)]).image[0]
    )
    assert float(core.abs().max()) > 0.0
    torch.testing.assert_close(ours, core, rtol=1e-3, atol=1e-6)

"""Light fitting's per-frame shading cache (uravatar.personalize.light_fit.FrameShading): the same
image as the rendering core, and the same gradient with respect to the light intensities."""

from __future__ import annotations

import pytest
import torch

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import head_template
from uravatar.model import PriorTemplate, UniversalPrior, from_preset_name, render_prior
from uravatar.personalize.light_fit import FrameShading
from uravatar.render.lighting import DistantLights, fibonacci_sphere

IMAGE_SIZE = 40


@pytest.fixture(scope="module")
def frame() -> tuple[object, PinholeCamera]:
    torch.manual_seed(0)
    config = from_preset_name("tiny")
    template = PriorTemplate(head_template(32, 24, 8), config)
    model = UniversalPrior(config, template).eval()
    size = config.gaussian_map_size
    generator = torch.Generator().manual_seed(1)
    focal = IMAGE_SIZE * 1.3
    camera = PinholeCamera.look_at(
        [0.05, 0.02, 0.6], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], focal, focal,
        (IMAGE_SIZE - 1) / 2, (IMAGE_SIZE - 1) / 2, IMAGE_SIZE, IMAGE_SIZE,
    )  # fmt: skip
    gaze = torch.nn.functional.normalize(torch.tensor([[[0.1, 0.05, 1.0], [0.08, 0.05, 1.0]]]), dim=-1)
    with torch.no_grad():
        out = model(
            0.3 + 0.4 * torch.rand(1, 3, size, size, generator=generator),
            template.position_map()[None],
            0.003 * torch.randn(1, 3, size, size, generator=generator),
            gaze,
            torch.tensor([[0.05, 0.2, -0.03]]),
            camera.center[None],
            sample=False,
        )
    return out.gaussians, camera


def _lights(count: int = 24, seed: int = 2) -> DistantLights:
    generator = torch.Generator().manual_seed(seed)
    directions = torch.as_tensor(fibonacci_sphere(count), dtype=torch.float32)
    return DistantLights(directions, 0.2 + torch.rand(count, 3, generator=generator))


def test_cached_shading_renders_the_rendering_cores_image(frame):
    gaussians, camera = frame
    lights = _lights()
    shading = FrameShading.build(gaussians, camera, lights.directions)
    expected = render_prior(gaussians, [camera], [lights]).image[0]
    image = shading.render(lights.directions, lights.intensities)
    assert float(expected.abs().max()) > 0.05  # the head is in view and lit
    torch.testing.assert_close(image, expected, rtol=1e-4, atol=1e-5)


def test_cached_shading_has_the_rendering_cores_intensity_gradient(frame):
    gaussians, camera = frame
    lights = _lights()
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

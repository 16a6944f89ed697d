"""Radiance-transfer appearance (URAvatar Eq. 2–4): diffuse SH transfer, SG specular, prefiltering."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from uravatar.render.environments import procedural_environment
from uravatar.render.latlong import latlong_directions, latlong_solid_angles
from uravatar.render.lighting import (
    DistantLights,
    envmap_to_lights,
    fibonacci_sphere,
    latlong_light_grid,
    project_lights_to_sh,
    sg_integral,
    sg_point_lights,
    sg_sharpness_from_roughness,
)
from uravatar.render.prefiltered_environment import PrefilterConfig, prefilter_environment, prefiltered_lookup
from uravatar.render.radiance_transfer import (
    AppearanceOutput,
    GaussianAppearance,
    RadianceTransferConfig,
    diffuse_radiance,
    lambertian_transfer,
    reflect,
    shade_gaussians,
    specular_normals,
    specular_radiance_point_lights,
    specular_radiance_prefiltered,
    view_directions,
)

F64 = torch.float64


def _unit(rng: np.random.Generator, count: int) -> torch.Tensor:
    v = rng.normal(size=(count, 3))
    return torch.from_numpy(v / np.linalg.norm(v, axis=1, keepdims=True))


def _random_lights(rng: np.random.Generator, count: int) -> DistantLights:
    return DistantLights(_unit(rng, count), torch.from_numpy(rng.uniform(0.2, 2.0, size=(count, 3))))


@pytest.fixture(scope="module")
def sky_lights() -> DistantLights:
    return envmap_to_lights(procedural_environment("sky_sun", 256), latlong_light_grid())


@pytest.fixture(scope="module")
def sky_prefiltered(sky_lights: DistantLights):
    return prefilter_environment(sky_lights)


# --------------------------------------------------------------------------- config and diffuse


def test_radiance_transfer_config() -> None:
    config = RadianceTransferConfig()
    assert (config.num_coefficients, config.num_color, config.num_mono) == (81, 16, 65)
    small = RadianceTransferConfig(sh_degree=2, color_degree=0)
    assert (small.num_coefficients, small.num_color, small.num_mono) == (9, 1, 8)
    with pytest.raises(ValueError):
        RadianceTransferConfig(sh_degree=2, color_degree=3)
    with pytest.raises(ValueError):
        RadianceTransferConfig(sh_degree=9)


@pytest.mark.parametrize(("sh_degree", "tolerance"), [(8, 0.035), (2, 0.1)])
def test_lambertian_transfer_reproduces_lambert_shading(sh_degree: int, tolerance: float) -> None:
    rng = np.random.default_rng(0)
    config = RadianceTransferConfig(sh_degree=sh_degree, color_degree=min(3, sh_degree))
    lights = _random_lights(rng, 8)
    normals = torch.from_numpy(fibonacci_sphere(600))
    albedo = torch.from_numpy(rng.uniform(0.2, 0.9, size=(600, 3)))
    transfer_color, transfer_mono = lambertian_transfer(normals, config)
    assert transfer_color.shape == (600, config.num_color, 3) and transfer_mono.shape == (
        600,
        config.num_mono,
    )
    shaded = diffuse_radiance(albedo, transfer_color, transfer_mono, project_lights_to_sh(lights, sh_degree))
    exact = albedo / math.pi * ((normals @ lights.directions.T).clamp_min(0) @ lights.intensities)
    # Band-limit error of the clamped cosine: per light a few % of I (largest at the terminator).
    bound = tolerance * albedo / math.pi * lights.total_intensity()
    assert bool(((shaded - exact).abs() <= bound).all())


def test_diffuse_colour_and_mono_parts() -> None:
    rng = np.random.default_rng(1)
    config = RadianceTransferConfig(sh_degree=3, color_degree=1)
    albedo = torch.from_numpy(rng.uniform(size=(5, 3)))
    transfer_color = torch.from_numpy(rng.normal(size=(5, config.num_color, 3)))
    transfer_mono = torch.from_numpy(rng.normal(size=(5, config.num_mono)))
    light_sh = torch.from_numpy(rng.normal(size=(config.num_coefficients, 3)))
    result = diffuse_radiance(albedo, transfer_color, transfer_mono, light_sh)
    expected = np.zeros((5, 3))
    for n in range(5):
        for c in range(3):
            total = sum(light_sh[i, c] * transfer_color[n, i, c] for i in range(config.num_color))
            total += sum(
                light_sh[config.num_color + i, c] * transfer_mono[n, i] for i in range(config.num_mono)
            )
            expected[n, c] = albedo[n, c] * total
    np.testing.assert_allclose(result.numpy(), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="coefficients"):
        diffuse_radiance(albedo, transfer_color, transfer_mono, light_sh[:9])


# --------------------------------------------------------------------------- specular


def test_reflect_and_normals() -> None:
    rng = np.random.default_rng(2)
    view, normal = _unit(rng, 20), _unit(rng, 20)
    mirrored = reflect(view, normal)
    torch.testing.assert_close(mirrored.norm(dim=-1), torch.ones(20, dtype=F64))
    torch.testing.assert_close((mirrored * normal).sum(-1), (view * normal).sum(-1))
    torch.testing.assert_close(
        torch.linalg.det(torch.stack([view, normal, mirrored], 1)), torch.zeros(20, dtype=F64)
    )
    offset = torch.from_numpy(rng.normal(scale=0.1, size=(20, 3)))
    torch.testing.assert_close(
        specular_normals(normal, offset), (normal + offset) / (normal + offset).norm(dim=-1, keepdim=True)
    )
    means = torch.from_numpy(rng.normal(size=(20, 3)))
    camera = torch.tensor([0.0, 0.0, 5.0], dtype=F64)
    torch.testing.assert_close(
        view_directions(means, camera), (camera - means) / (camera - means).norm(dim=-1, keepdim=True)
    )


def test_specular_point_lights_match_brute_force_integration() -> None:
    """Small discs on a fine lat-long grid, integrated pixel by pixel, vs the closed form."""
    rng = np.random.default_rng(3)
    height, width = 512, 1024
    pixel_dirs = latlong_directions(height, width).reshape(-1, 3)
    pixel_solid = latlong_solid_angles(height, width).reshape(-1)
    centres = _unit(rng, 3).numpy()
    intensities = rng.uniform(0.5, 3.0, size=(3, 3))
    env = np.zeros((pixel_dirs.shape[0], 3))
    light_dirs = []
    for centre, intensity in zip(centres, intensities):
        disc = pixel_dirs @ centre > math.cos(math.radians(1.0))
        env[disc] += intensity / pixel_solid[disc].sum()  # integrates to exactly I_k
        centroid = (pixel_dirs[disc] * pixel_solid[disc, None]).sum(0)
        light_dirs.append(centroid / np.linalg.norm(centroid))
    lights = DistantLights(np.stack(light_dirs), intensities)

    count = 24
    normals = _unit(rng, count)
    # Views chosen so every lobe axis lands near a light: the interesting, non-zero part.
    target = torch.from_numpy(centres[rng.integers(0, 3, count)]) + 0.15 * _unit(rng, count)
    target = target / target.norm(dim=-1, keepdim=True)
    view = reflect(target, normals)
    roughness = torch.from_numpy(rng.uniform(0.1, 0.5, count))
    visibility = torch.from_numpy(rng.uniform(0.3, 1.0, count))
    closed = specular_radiance_point_lights(lights, view, normals, roughness, visibility)

    axes = reflect(view, normals).numpy()
    lobes = np.exp(sg_sharpness_from_roughness(roughness.numpy())[:, None] * (axes @ pixel_dirs.T - 1.0))
    brute = visibility.numpy()[:, None] * ((lobes * pixel_solid) @ env)
    np.testing.assert_allclose(closed.numpy(), brute, rtol=0.01)
    assert brute.max() > 0.1  # the comparison is not between zeros


def test_prefiltered_matches_exact_sum(sky_lights: DistantLights, sky_prefiltered) -> None:
    rng = np.random.default_rng(4)
    count = 20000
    sun = sky_lights.directions[int(sky_lights.intensities.sum(1).argmax())]
    near_sun = sun + 0.2 * _unit(rng, count)
    axes = torch.cat([_unit(rng, count), near_sun / near_sun.norm(dim=-1, keepdim=True)])
    ladder = sky_prefiltered.roughness.numpy()
    roughness = torch.from_numpy(np.exp(rng.uniform(np.log(ladder[0]), np.log(ladder[-1]), 2 * count)))
    exact = sg_point_lights(sky_lights, axes, sg_sharpness_from_roughness(roughness))
    looked_up = prefiltered_lookup(sky_prefiltered, axes, roughness)
    relative = (looked_up - exact).abs() / exact
    assert float(relative.max()) < 0.02
    assert float(relative.median()) < 1e-3
    # The same through the full specular term (reflection + visibility).
    normals, view = _unit(rng, 200), _unit(rng, 200)
    rough, vis = roughness[:200], torch.from_numpy(rng.uniform(size=200))
    torch.testing.assert_close(
        specular_radiance_prefiltered(sky_prefiltered, view, normals, rough, vis),
        specular_radiance_point_lights(sky_lights, view, normals, rough, vis),
        rtol=0.02,
        atol=0.0,
    )


def test_prefiltered_clamps_roughness_to_ladder(sky_prefiltered) -> None:
    axes = torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
    ladder = sky_prefiltered.roughness
    low = prefiltered_lookup(sky_prefiltered, axes, ladder[:1] * 0.5)
    torch.testing.assert_close(low, prefiltered_lookup(sky_prefiltered, axes, ladder[:1]))


def test_prefilter_stores_lighting_sh(sky_lights: DistantLights, sky_prefiltered) -> None:
    torch.testing.assert_close(sky_prefiltered.sh, project_lights_to_sh(sky_lights, 8))
    assert sky_prefiltered.log_radiance.shape == (11, 128, 256, 3)
    assert torch.isfinite(sky_prefiltered.log_slope).all()


def test_prefilter_environment_map_source() -> None:
    config = PrefilterConfig(height=16, source_width=32, sh_degree=2)
    uniform = prefilter_environment(np.full((32, 64, 3), 0.5), [0.3, 0.6, 1.0], config)
    for level, sigma in enumerate((0.3, 0.6, 1.0)):
        expected = 0.5 * float(sg_integral(sg_sharpness_from_roughness(sigma)))
        np.testing.assert_allclose(uniform.radiance_maps()[level].numpy(), expected, rtol=0.01)
    # A sun keeps its position through the block reduction: the sharpest map peaks there.
    env = procedural_environment("sky_sun", 128)
    sun = latlong_directions(64, 128)[np.unravel_index(np.argmax(env.sum(-1)), env.shape[:2])]
    sharp = prefilter_environment(env, [0.1, 0.2], PrefilterConfig(height=32, source_width=32, sh_degree=0))
    peak = np.unravel_index(int(sharp.log_radiance[0].sum(-1).argmax()), (32, 64))
    assert latlong_directions(32, 64)[peak] @ sun > math.cos(math.radians(6))  # within ~1 map pixel
    with pytest.raises(ValueError):
        prefilter_environment(-np.ones((32, 64, 3)), [0.3, 0.6], config)
    with pytest.raises(ValueError):
        prefilter_environment(np.ones((32, 64, 3)), [0.6, 0.3], config)


def test_prefiltered_black_channel_is_finite() -> None:
    lights = DistantLights(
        torch.tensor([[0.0, 1.0, 0.0]], dtype=F64), torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)
    )
    pre = prefilter_environment(lights, [0.2, 0.5], PrefilterConfig(height=16, sh_degree=1))
    value = prefiltered_lookup(
        pre, torch.tensor([[0.0, 1.0, 0.0]], dtype=F64), torch.tensor([0.3], dtype=F64)
    )
    assert float(value[0, 0]) == pytest.approx(1.0, rel=0.02) and float(value[0, 1:].max()) < 1e-30


# --------------------------------------------------------------------------- full shading and gradients


def _appearance(rng: np.random.Generator, count: int, config: RadianceTransferConfig) -> GaussianAppearance:
    return GaussianAppearance(
        albedo=torch.from_numpy(rng.uniform(0.2, 0.9, size=(count, 3))),
        transfer_color=torch.from_numpy(rng.normal(scale=0.3, size=(count, config.num_color, 3))),
        transfer_mono=torch.from_numpy(rng.normal(scale=0.3, size=(count, config.num_mono))),
        normal_offset=torch.from_numpy(rng.normal(scale=0.1, size=(count, 3))),
        roughness=torch.from_numpy(rng.uniform(0.15, 0.6, size=count)),
        visibility=torch.from_numpy(rng.uniform(0.2, 1.0, size=count)),
    )


def test_shade_gaussians_point_lights_vs_prefiltered(sky_lights: DistantLights, sky_prefiltered) -> None:
    rng = np.random.default_rng(5)
    count = 64
    appearance = _appearance(rng, count, RadianceTransferConfig())
    means = torch.from_numpy(rng.normal(scale=0.1, size=(count, 3)))
    normals = _unit(rng, count)
    camera = torch.tensor([0.0, 0.0, 1.5], dtype=F64)
    exact = shade_gaussians(appearance, means, normals, camera, sky_lights)
    approx = shade_gaussians(appearance, means, normals, camera, sky_prefiltered)
    assert isinstance(exact, AppearanceOutput) and exact.total.shape == (count, 3)
    torch.testing.assert_close(exact.total, exact.diffuse + exact.specular)
    torch.testing.assert_close(approx.diffuse, exact.diffuse)
    torch.testing.assert_close(approx.specular, exact.specular, rtol=0.02, atol=0.0)
    dark = GaussianAppearance(**{**appearance.__dict__, "visibility": torch.zeros(count, dtype=F64)})
    assert float(shade_gaussians(dark, means, normals, camera, sky_lights).specular.abs().max()) == 0.0


def test_shade_gaussians_gradcheck_point_lights() -> None:
    rng = np.random.default_rng(6)
    config = RadianceTransferConfig(sh_degree=2, color_degree=1)
    base = _appearance(rng, 3, config)
    fields = [t.clone().requires_grad_(True) for t in base.__dict__.values()]
    means = torch.from_numpy(rng.normal(scale=0.1, size=(3, 3))).requires_grad_(True)
    normals = _unit(rng, 3)
    camera = torch.tensor([0.2, 0.1, 2.0], dtype=F64)
    directions = _unit(rng, 4)
    intensities = torch.from_numpy(rng.uniform(0.5, 2.0, size=(4, 3))).requires_grad_(True)

    def total(*inputs: torch.Tensor) -> torch.Tensor:
        appearance = GaussianAppearance(*inputs[:6])
        lights = DistantLights(directions, inputs[7])
        return shade_gaussians(appearance, inputs[6], normals, camera, lights).total

    assert torch.autograd.gradcheck(total, (*fields, means, intensities))


def test_shade_gaussians_gradcheck_prefiltered() -> None:
    rng = np.random.default_rng(7)
    config = RadianceTransferConfig(sh_degree=2, color_degree=1)
    lights = _random_lights(rng, 6)
    prefiltered = prefilter_environment(
        lights, [0.15, 0.3, 0.6, 1.0], PrefilterConfig(height=16, sh_degree=2)
    )
    base = _appearance(rng, 3, config)
    fields = [t.clone().requires_grad_(True) for t in base.__dict__.values()]
    means = torch.from_numpy(rng.normal(scale=0.1, size=(3, 3))).requires_grad_(True)
    normals = _unit(rng, 3)
    camera = torch.tensor([0.2, 0.1, 2.0], dtype=F64)

    def total(*inputs: torch.Tensor) -> torch.Tensor:
        return shade_gaussians(GaussianAppearance(*inputs[:6]), inputs[6], normals, camera, prefiltered).total

    assert torch.autograd.gradcheck(total, (*fields, means))


def test_float32_shading_runs(sky_lights: DistantLights, sky_prefiltered) -> None:
    rng = np.random.default_rng(8)
    appearance = GaussianAppearance(
        *(t.float() for t in _appearance(rng, 16, RadianceTransferConfig()).__dict__.values())
    )
    means, normals = torch.zeros(16, 3), _unit(rng, 16).float()
    camera = torch.tensor([0.0, 0.0, 2.0])
    for lighting in (sky_lights, sky_prefiltered.to(dtype=torch.float32)):
        out = shade_gaussians(appearance, means, normals, camera, lighting)
        assert out.total.dtype == torch.float32 and torch.isfinite(out.total).all()

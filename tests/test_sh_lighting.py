"""Real SH basis, Lambertian zonal coefficients, lights ↔ environment maps, SH projection, SGs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.special import eval_legendre, sph_harm_y

from uravatar.io.images import write_exr
from uravatar.render.environments import procedural_environment
from uravatar.render.latlong import latlong_directions, latlong_solid_angles
from uravatar.render.lighting import (
    DistantLights,
    envmap_to_lights,
    fibonacci_sphere,
    latlong_light_grid,
    latlong_light_grid_solid_angles,
    lights_to_envmap,
    project_envmap_to_sh,
    project_lights_to_sh,
    read_envmap,
    read_envmap_lights,
    sg_eval,
    sg_integral,
    sg_point_lights,
    sg_roughness_from_sharpness,
    sg_sharpness_from_roughness,
    sh_irradiance,
    sh_to_radiance,
)
from uravatar.render.sh import MAX_SH_DEGREE, lambert_zonal, sh_basis, sh_count, sh_index

GL_NODES = 24  # Gauss–Legendre in cos θ: exact for polynomials of degree ≤ 47 > 2·8
PHI_NODES = 48  # uniform φ: exact for trigonometric products up to frequency 47 > 2·8


def _unit(rng: np.random.Generator, count: int) -> np.ndarray:
    v = rng.normal(size=(count, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _gauss_legendre_sphere() -> tuple[np.ndarray, np.ndarray]:
    """[P, 3] directions and [P] weights integrating band-limited functions exactly."""
    z, wz = np.polynomial.legendre.leggauss(GL_NODES)
    phi = 2 * np.pi * np.arange(PHI_NODES) / PHI_NODES
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1 - zz**2)
    dirs = np.stack([r * np.cos(pp), r * np.sin(pp), zz], -1).reshape(-1, 3)
    weights = np.repeat(wz, PHI_NODES) * (2 * np.pi / PHI_NODES)
    return dirs, weights


def _scipy_real_sh(directions: np.ndarray, l: int, m: int) -> np.ndarray:  # noqa: E741
    """Real SH with the Condon–Shortley phase, from SciPy's complex Y_l^m (which carries it)."""
    theta = np.arccos(np.clip(directions[:, 2], -1, 1))
    phi = np.mod(np.arctan2(directions[:, 1], directions[:, 0]), 2 * np.pi)
    y = sph_harm_y(l, abs(m), theta, phi)
    if m == 0:
        return y.real
    return math.sqrt(2) * (y.real if m > 0 else y.imag)


# --------------------------------------------------------------------------- SH basis


@pytest.mark.parametrize("degree", range(MAX_SH_DEGREE + 1))
def test_sh_basis_orthonormal_by_quadrature(degree: int) -> None:
    dirs, weights = _gauss_legendre_sphere()
    basis = sh_basis(dirs, degree)
    assert basis.shape == (dirs.shape[0], sh_count(degree)) and basis.dtype == np.float64
    gram = basis.T @ (basis * weights[:, None])
    np.testing.assert_allclose(gram, np.eye(sh_count(degree)), atol=1e-6)


def test_sh_basis_orthonormal_on_latlong_grid() -> None:
    height = 512
    dirs = latlong_directions(height, 2 * height).reshape(-1, 3)
    weights = latlong_solid_angles(height, 2 * height).reshape(-1)
    basis = sh_basis(dirs, MAX_SH_DEGREE)
    gram = basis.T @ (basis * weights[:, None])
    np.testing.assert_allclose(gram, np.eye(sh_count(MAX_SH_DEGREE)), atol=1e-3)  # midpoint-rule error


def test_sh_basis_matches_scipy() -> None:
    dirs = _unit(np.random.default_rng(0), 500)
    dirs = np.concatenate([dirs, [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]]])
    basis = sh_basis(dirs, MAX_SH_DEGREE)
    for l in range(MAX_SH_DEGREE + 1):  # noqa: E741
        for m in range(-l, l + 1):
            np.testing.assert_allclose(
                basis[:, sh_index(l, m)], _scipy_real_sh(dirs, l, m), atol=1e-10, err_msg=f"l={l} m={m}"
            )


def test_sh_basis_matches_3dgs_constants() -> None:
    """Degrees 1–3 equal the hard-coded polynomials of 3D Gaussian Splatting (same sign convention)."""
    dirs = _unit(np.random.default_rng(1), 100)
    x, y, z = dirs.T
    c1 = 0.4886025119029199
    c2 = [
        1.0925484305920792,
        -1.0925484305920792,
        0.31539156525252005,
        -1.0925484305920792,
        0.5462742152960396,
    ]
    c3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435]  # fmt: skip
    expected = np.stack([
        np.full_like(x, 0.28209479177387814),
        -c1 * y, c1 * z, -c1 * x,
        c2[0] * x * y, c2[1] * y * z, c2[2] * (2 * z * z - x * x - y * y), c2[3] * x * z, c2[4] * (x * x - y * y),
        c3[0] * y * (3 * x * x - y * y), c3[1] * x * y * z, c3[2] * y * (4 * z * z - x * x - y * y),
        c3[3] * z * (2 * z * z - 3 * x * x - 3 * y * y), c3[4] * x * (4 * z * z - x * x - y * y),
        c3[5] * z * (x * x - y * y), c3[6] * x * (x * x - 3 * y * y),
    ], -1)  # fmt: skip
    np.testing.assert_allclose(sh_basis(dirs, 3), expected, atol=1e-12)


def test_sh_basis_float32_and_torch() -> None:
    dirs = _unit(np.random.default_rng(2), 200)
    ref = sh_basis(dirs, MAX_SH_DEGREE)
    single = sh_basis(torch.tensor(dirs, dtype=torch.float32), MAX_SH_DEGREE)
    assert isinstance(single, torch.Tensor) and single.dtype == torch.float32
    np.testing.assert_allclose(single.double().numpy(), ref, atol=1e-5)
    batched = sh_basis(torch.from_numpy(dirs.reshape(10, 20, 3)), 4)
    assert batched.shape == (10, 20, 25)


def test_sh_basis_gradcheck() -> None:
    dirs = torch.from_numpy(_unit(np.random.default_rng(3), 4)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: sh_basis(d, MAX_SH_DEGREE), (dirs,))
    poles = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64, requires_grad=True)
    sh_basis(poles, MAX_SH_DEGREE).sum().backward()
    assert torch.isfinite(poles.grad).all()


def test_sh_degree_validation() -> None:
    assert [sh_count(d) for d in range(MAX_SH_DEGREE + 1)] == [(d + 1) ** 2 for d in range(9)]
    with pytest.raises(ValueError):
        sh_count(MAX_SH_DEGREE + 1)
    with pytest.raises(ValueError):
        sh_basis(np.zeros((2, 3)), -1)


# --------------------------------------------------------------------------- Lambertian zonal


def test_lambert_zonal_analytic_values() -> None:
    expected = [math.pi, 2 * math.pi / 3, math.pi / 4, 0, -math.pi / 24, 0, math.pi / 64, 0, -math.pi / 128]
    np.testing.assert_allclose(lambert_zonal(8).numpy(), expected, rtol=0, atol=1e-15)
    # Funk–Hecke: Â_l = 2π ∫_0^1 t P_l(t) dt.
    t, w = np.polynomial.legendre.leggauss(32)
    t, w = 0.5 * (t + 1), 0.5 * w
    numeric = [2 * math.pi * np.sum(w * t * eval_legendre(l, t)) for l in range(9)]
    np.testing.assert_allclose(lambert_zonal(8).numpy(), numeric, atol=1e-13)
    per_coefficient = lambert_zonal(2, per_coefficient=True)
    assert per_coefficient.shape == (9,) and per_coefficient[4] == per_coefficient[8] == lambert_zonal(2)[2]


def test_irradiance_of_single_light_order2() -> None:
    light = torch.tensor([[0.3, 0.8, 0.52]], dtype=torch.float64)
    light = light / light.norm()
    lights = DistantLights(light, torch.tensor([[2.0, 1.0, 0.5]], dtype=torch.float64))
    normals = torch.from_numpy(fibonacci_sphere(4000))
    exact = (normals @ light.T).clamp_min(0) * lights.intensities
    cosine = (normals @ light.T)[:, 0]
    for degree, band_limit_error in ((2, 0.07), (8, 0.015)):
        irradiance = sh_irradiance(project_lights_to_sh(lights, degree), normals)
        error = (irradiance - exact).abs() / lights.intensities
        assert error.max() < 0.1  # everywhere, terminator included
        assert error[cosine.abs() > 0.2].max() < band_limit_error  # away from the terminator


def test_irradiance_of_uniform_environment() -> None:
    sh = project_envmap_to_sh(np.full((64, 128, 3), 0.7), 8)
    normals = torch.from_numpy(fibonacci_sphere(50))
    np.testing.assert_allclose(sh_irradiance(torch.from_numpy(sh), normals).numpy(), math.pi * 0.7, rtol=1e-3)


# --------------------------------------------------------------------------- layouts


def test_fibonacci_sphere() -> None:
    dirs = fibonacci_sphere(1000)
    assert dirs.shape == (1000, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    assert np.abs(dirs.mean(0)).max() < 2e-3  # near-uniform: centroid at the origin


def test_latlong_light_grid() -> None:
    dirs, solid = latlong_light_grid(), latlong_light_grid_solid_angles()
    assert dirs.shape == (512, 3) and solid.shape == (512,)
    np.testing.assert_allclose(dirs.reshape(16, 32, 3), latlong_directions(16, 32))
    assert dirs[0, 1] > 0.99 and dirs[-1, 1] < -0.99  # row 0 at the top (y up)
    np.testing.assert_allclose(solid.sum(), 4 * math.pi)
    np.testing.assert_allclose(solid.reshape(16, 32), latlong_solid_angles(16, 32), rtol=0.01)


# --------------------------------------------------------------------------- env ↔ lights ↔ SH


@pytest.fixture(scope="module")
def sky_sun() -> np.ndarray:
    return procedural_environment("sky_sun", 256)


def test_envmap_to_lights_preserves_energy(sky_sun: np.ndarray) -> None:
    lights = envmap_to_lights(sky_sun, latlong_light_grid())
    assert lights.count == 512 and lights.intensities.dtype == torch.float64
    height, width = sky_sun.shape[:2]
    total = (sky_sun * latlong_solid_angles(height, width)[..., None]).sum((0, 1))
    np.testing.assert_allclose(lights.total_intensity().numpy(), total, rtol=1e-10)
    env_sh = project_envmap_to_sh(sky_sun, 8)
    light_sh = project_lights_to_sh(lights, 8).numpy()
    np.testing.assert_allclose(light_sh[0], env_sh[0], rtol=0.01)
    np.testing.assert_allclose(env_sh[0] * 2 * math.sqrt(math.pi), total, rtol=1e-10)  # L_00 = ∫L / (2√π)
    # The sun dominates: its light carries its disc's energy, at the grid cell containing it.
    brightest = int(lights.intensities.sum(1).argmax())
    sun_pixel = np.unravel_index(np.argmax(sky_sun.sum(-1)), sky_sun.shape[:2])
    sun_direction = latlong_directions(height, width)[sun_pixel]
    assert float(lights.directions[brightest].numpy() @ sun_direction) > math.cos(math.radians(12))


def test_lights_to_envmap_energy_and_round_trip() -> None:
    rng = np.random.default_rng(4)
    lights = DistantLights(latlong_light_grid(), rng.uniform(0.1, 2.0, size=(512, 3)))
    height, width = 64, 128
    preview = lights_to_envmap(lights, height, width)
    energy = (preview * latlong_solid_angles(height, width)[..., None]).sum((0, 1))
    np.testing.assert_allclose(energy, lights.total_intensity().numpy(), rtol=1e-10)
    # A map constant over each light's cell round-trips exactly, both ways.
    again = envmap_to_lights(preview, latlong_light_grid())
    np.testing.assert_allclose(again.intensities.numpy(), lights.intensities.numpy(), rtol=1e-10)
    np.testing.assert_allclose(lights_to_envmap(again, height, width), preview, rtol=1e-10)


def test_lights_to_envmap_keeps_lights_without_pixels() -> None:
    close = np.array([[0.0, 0.0, 1.0], [0.001, 0.0, 1.0], [0.0, 1.0, 0.0]])
    lights = DistantLights(close / np.linalg.norm(close, axis=1, keepdims=True), np.ones((3, 3)))
    preview = lights_to_envmap(lights, 8, 16)
    energy = (preview * latlong_solid_angles(8, 16)[..., None]).sum((0, 1))
    np.testing.assert_allclose(energy, 3.0, rtol=1e-12)


def test_project_envmap_to_sh_torch_matches_numpy(sky_sun: np.ndarray) -> None:
    small = sky_sun[::4, ::4]
    env = torch.from_numpy(small.astype(np.float64)).requires_grad_(True)
    sh = project_envmap_to_sh(env, 4)
    np.testing.assert_allclose(sh.detach().numpy(), project_envmap_to_sh(small, 4), rtol=1e-12, atol=1e-14)
    sh.sum().backward()
    assert env.grad is not None


def test_sh_to_radiance_reconstructs_band_limited_map() -> None:
    rng = np.random.default_rng(5)
    coefficients = torch.from_numpy(rng.normal(size=(sh_count(4), 3)))
    height = 256
    dirs = torch.from_numpy(latlong_directions(height, 2 * height))
    env = sh_to_radiance(coefficients, dirs)
    assert env.shape == (height, 2 * height, 3)
    np.testing.assert_allclose(project_envmap_to_sh(env, 4).numpy(), coefficients.numpy(), atol=1e-3)


def test_read_envmap_lights(tmp_path, sky_sun: np.ndarray) -> None:
    small = np.ascontiguousarray(sky_sun[::4, ::4])
    path = write_exr(tmp_path / "env.exr", small, half=False)
    lights = read_envmap_lights(path)
    np.testing.assert_allclose(
        lights.intensities.numpy(),
        envmap_to_lights(small, latlong_light_grid()).intensities.numpy(),
        rtol=1e-6,
    )
    assert read_envmap(path).shape == small.shape
    write_exr(tmp_path / "square.exr", small[:, :32], half=False)
    with pytest.raises(ValueError, match="2:1"):
        read_envmap(tmp_path / "square.exr")


# --------------------------------------------------------------------------- spherical Gaussians


def test_sg_roughness_mapping() -> None:
    assert sg_sharpness_from_roughness(0.5) == pytest.approx(4.0)
    assert sg_roughness_from_sharpness(sg_sharpness_from_roughness(0.3)) == pytest.approx(0.3)
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    # σ is the small-angle standard deviation: G(θ = σ) ≈ exp(−1/2).
    sigma = 0.05
    tilted = torch.tensor([math.sin(sigma), math.cos(sigma), 0.0], dtype=torch.float64)
    value = sg_eval(tilted, axis, sg_sharpness_from_roughness(sigma))
    assert float(value) == pytest.approx(math.exp(-0.5), rel=1e-3)
    assert float(sg_eval(axis, axis, 10.0)) == 1.0


@pytest.mark.parametrize("sharpness", [0.5, 4.0, 20.0])
def test_sg_integral_matches_monte_carlo(sharpness: float) -> None:
    samples = 2_000_000
    rng = np.random.default_rng(6)
    dirs = torch.from_numpy(_unit(rng, samples))
    axis = torch.from_numpy(_unit(rng, 1))
    estimate = 4 * math.pi * sg_eval(dirs, axis, sharpness).mean()
    assert float(estimate) == pytest.approx(float(sg_integral(sharpness)), rel=0.01)
    assert float(sg_integral(1e-9)) == pytest.approx(4 * math.pi, rel=1e-6)  # wide limit: whole sphere


def test_sg_point_lights_closed_form() -> None:
    rng = np.random.default_rng(7)
    lights = DistantLights(_unit(rng, 6), rng.uniform(0, 1, size=(6, 3)))
    axes = torch.from_numpy(_unit(rng, 5))
    sharpness = torch.tensor([1.0, 5.0, 10.0, 50.0, 2.0], dtype=torch.float64)
    result = sg_point_lights(lights, axes, sharpness)
    expected = torch.zeros(5, 3, dtype=torch.float64)
    for k in range(lights.count):
        expected += lights.intensities[k] * sg_eval(lights.directions[k], axes, sharpness)[:, None]
    torch.testing.assert_close(result, expected)

"""Tests for the Gaussian splatting rasterizer (issue 3).

Layers, each against an independent computation:

* covariance / EWA projection math against scipy rotations, numpy eigenvalues
  and finite-difference Jacobians of :meth:`PinholeCamera.project`;
* compositing primitives against a literal per-pixel 3DGS loop;
* the fast rasterizer against the dense brute force (float64) on scenes with
  overlapping, sub-pixel, huge and behind-camera Gaussians, multi-channel and
  per-camera features, backgrounds and batched cameras, and both against a
  per-pixel Python loop on a tiny scene;
* gradients by ``torch.autograd.gradcheck`` and against the brute force's autograd;
* the optional gsplat backend (parity test skipped without CUDA + gsplat).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera, intrinsics_from_fov
from uravatar.render import splatting as splatting_module
from uravatar.render.frozen_splat import FrozenSplat
from uravatar.render.gaussians import (
    RADIUS_SIGMAS,
    conic_from_cov2d,
    covariance_3d,
    perspective_jacobian,
    pixel_box,
    project_gaussians,
    quaternion_to_rotation,
    screen_radius,
)
from uravatar.render.splatting import (
    SplatOutput,
    SplatSettings,
    composite_weights,
    gsplat_available,
    pair_alpha,
    splat,
)
from uravatar.render.splatting_reference import splat_bruteforce

DT = torch.float64
WIDTH, HEIGHT = 40, 30
FOV_Y_DEG = 50.0
MATCH_TOL = 1e-5
# Finite-difference step (world units) and tolerance for Jacobian checks.
FD_STEP = 1e-6
FD_TOL = 1e-6


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """Small-tensor tests run faster single-threaded on the shared 2-core machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# ---------------------------------------------------------------------------
# Scene helpers
# ---------------------------------------------------------------------------


def _camera(
    eye, target=(0.0, 0.0, 0.0), width=WIDTH, height=HEIGHT, dtype=DT, principal_shift=(0.0, 0.0)
) -> PinholeCamera:
    K = intrinsics_from_fov(FOV_Y_DEG, width, height, dtype=torch.float64)
    return PinholeCamera.look_at(
        eye,
        target,
        (0.0, -1.0, 0.0),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]) + principal_shift[0],
        float(K[1, 2]) + principal_shift[1],
        width,
        height,
        dtype=dtype,
    )


def _cameras(dtype=DT) -> list[PinholeCamera]:
    return [
        _camera((0.3, 0.2, -3.0), dtype=dtype),
        _camera((-1.2, -0.4, -2.2), dtype=dtype, principal_shift=(1.5, -2.0)),
    ]


def _random_scene(seed: int, n: int, channels: int = 3, dtype=DT) -> dict[str, Tensor]:
    """Gaussians around the origin of mixed sizes, seen by :func:`_cameras`.

    Mixes overlapping medium Gaussians, sub-pixel ones, a few much larger than
    the image, and some behind / beside the cameras.
    """
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * 0.6
    scales = torch.exp(torch.empty(n, 3, dtype=dtype).uniform_(math.log(0.01), math.log(0.3), generator=g))
    tiny = torch.rand(n, generator=g) < 0.15
    scales[tiny] = scales[tiny] * 0.02
    huge = torch.rand(n, generator=g) < 0.05
    scales[huge] = scales[huge] * 30.0
    behind = torch.rand(n, generator=g) < 0.1
    means[behind] = means[behind] + torch.tensor([0.0, 0.0, -4.0], dtype=dtype)
    return dict(
        means=means,
        quats=torch.randn(n, 4, generator=g, dtype=dtype),
        scales=scales,
        opacities=torch.rand(n, generator=g, dtype=dtype) * 0.98 + 0.01,
        features=torch.rand(n, channels, generator=g, dtype=dtype),
    )


def _max_error(a: SplatOutput, b: SplatOutput) -> float:
    return max(float((getattr(a, k) - getattr(b, k)).abs().max()) for k in ("features", "alpha", "depth"))


# ---------------------------------------------------------------------------
# Covariance and projection math
# ---------------------------------------------------------------------------


def test_quaternion_to_rotation_matches_scipy_and_normalises():
    q = torch.randn(20, 4, dtype=DT, generator=torch.Generator().manual_seed(0))
    ours = quaternion_to_rotation(q * 3.7)  # unnormalised input
    expected = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()  # scipy is scalar-last
    np.testing.assert_allclose(ours.numpy(), expected, atol=1e-12)


def test_covariance_3d_matches_explicit_rsstr():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(15, 4, dtype=DT, generator=g)
    s = torch.rand(15, 3, dtype=DT, generator=g) + 0.1
    rot = Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()
    sc = np.stack([np.diag(x) for x in s.numpy()])
    expected = rot @ sc @ sc.transpose(0, 2, 1) @ rot.transpose(0, 2, 1)
    np.testing.assert_allclose(covariance_3d(q, s).numpy(), expected, atol=1e-12)


def _fd_projection_jacobian(camera: PinholeCamera, point: Tensor) -> Tensor:
    """Central-difference Jacobian ``[2, 3]`` of world point -> pixel."""
    cols = []
    for k in range(3):
        step = torch.zeros(3, dtype=DT)
        step[k] = FD_STEP
        plus, _ = camera.project(point + step)
        minus, _ = camera.project(point - step)
        cols.append((plus - minus) / (2 * FD_STEP))
    return torch.stack(cols, dim=-1)


def test_cov2d_matches_finite_difference_jacobian():
    settings = SplatSettings()
    camera = _cameras()[1]  # off-centre principal point
    g = torch.Generator().manual_seed(2)
    means = torch.randn(10, 3, dtype=DT, generator=g) * 0.3
    quats = torch.randn(10, 4, dtype=DT, generator=g)
    cov3d = covariance_3d(quats, torch.rand(10, 3, dtype=DT, generator=g) * 0.2 + 0.01)
    proj = project_gaussians(means, cov3d, camera, settings)
    assert bool(proj.valid.all())
    for i in range(10):
        jac = _fd_projection_jacobian(camera, means[i])
        expected = jac @ cov3d[i] @ jac.T + settings.eps2d * torch.eye(2, dtype=DT)
        torch.testing.assert_close(proj.cov2d[i], expected, atol=FD_TOL * float(expected.abs().max()), rtol=0)
        uv, z = camera.project(means[i])
        torch.testing.assert_close(proj.means2d[i], uv)
        torch.testing.assert_close(proj.depths[i], z)


def test_jacobian_is_evaluated_at_the_clamped_ray():
    camera = _camera((0.0, 0.0, -3.0))
    settings = SplatSettings()
    tan_x = camera.width / (2.0 * float(camera.K[0, 0]))
    z = 2.0
    far_right = torch.tensor([[4.0 * tan_x * z, 0.1, z]], dtype=DT)  # x/z = 4 tan(fov_x / 2)
    clamped = torch.tensor([[settings.fov_clamp * tan_x * z, 0.1, z]], dtype=DT)
    jac = perspective_jacobian(far_right, camera, settings.fov_clamp)
    identity = PinholeCamera(
        camera.K, torch.eye(3, dtype=DT), torch.zeros(3, dtype=DT), camera.width, camera.height
    )
    torch.testing.assert_close(jac[0], _fd_projection_jacobian(identity, clamped[0]), atol=FD_TOL, rtol=0)
    inside = torch.tensor([[0.2, -0.1, z]], dtype=DT)
    torch.testing.assert_close(
        perspective_jacobian(inside, camera, settings.fov_clamp)[0],
        _fd_projection_jacobian(identity, inside[0]),
        atol=FD_TOL,
        rtol=0,
    )


def test_near_plane_culling_and_radius_and_conic():
    camera = _camera((0.0, 0.0, -1.0))
    settings = SplatSettings(near=0.05)
    # Camera looks along +z from z = -1: camera depth = world z + 1.
    means = torch.tensor([[0.0, 0.0, -0.96], [0.0, 0.0, -0.94], [0.0, 0.0, -2.0], [0.0, 0.0, 0.5]], dtype=DT)
    cov3d = covariance_3d(
        torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 4, dtype=DT), torch.full((4, 3), 1e-3, dtype=DT)
    )
    proj = project_gaussians(means, cov3d, camera, settings)
    assert proj.valid.tolist() == [False, True, False, True]
    assert torch.isfinite(proj.cov2d).all() and torch.isfinite(proj.means2d).all()
    eig = np.linalg.eigvalsh(proj.cov2d.numpy())
    np.testing.assert_allclose(
        screen_radius(proj.cov2d).numpy(), RADIUS_SIGMAS * np.sqrt(eig[:, -1]), rtol=1e-12
    )
    conics, det = conic_from_cov2d(proj.cov2d)
    a, b, c = conics.unbind(-1)
    inverse = torch.stack([torch.stack([a, b], -1), torch.stack([b, c], -1)], -2)
    torch.testing.assert_close(inverse @ proj.cov2d, torch.eye(2, dtype=DT).expand(4, 2, 2))
    assert bool((det > 0).all())


def test_pixel_box_is_inclusive_and_clipped():
    means2d = torch.tensor([[5.0, 5.0], [0.5, 2.2], [-10.0, 3.0], [38.7, 29.1]], dtype=DT)
    radii = torch.tensor([2.0, 1.0, 5.0, 3.0], dtype=DT)
    box = pixel_box(means2d, radii, WIDTH, HEIGHT)
    assert box.tolist() == [[3, 7, 3, 7], [0, 1, 2, 3], [0, -1, 0, 8], [36, 39, 27, 29]]


# ---------------------------------------------------------------------------
# Compositing primitives against a literal 3DGS loop
# ---------------------------------------------------------------------------


def _loop_composite(
    alphas: list[float], t_min: float, t_start: float = 1.0
) -> tuple[list[float], float, bool]:
    """3DGS's per-pixel loop: weights, final T and whether it stopped."""
    t, weights, done = t_start, [], False
    for a in alphas:
        if done or a == 0.0:
            weights.append(0.0)
            continue
        test_t = t * (1.0 - a)
        if test_t < t_min:
            done = True
            weights.append(0.0)
            continue
        weights.append(a * t)
        t = test_t
    return weights, t, done


def test_composite_weights_match_loop_with_stop_rule_and_carry():
    g = torch.Generator().manual_seed(3)
    num_pixels = 12
    counts = torch.randint(0, 40, (num_pixels,), generator=g)
    counts[4] = 0
    pixel = torch.repeat_interleave(torch.arange(num_pixels), counts)
    alpha = torch.rand(len(pixel), generator=g, dtype=DT) * 0.5
    alpha[torch.rand(len(pixel), generator=g) < 0.2] = 0.0
    crow = torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(counts, 0)])
    t_min = 1e-3
    carry = torch.rand(num_pixels, generator=g, dtype=DT) * 0.9 + 0.05
    carry[7] = 0.0  # already stopped
    log_carry = torch.log(carry)
    weight, log_t_after = composite_weights(alpha, pixel, crow, t_min, log_carry)
    for p in range(num_pixels):
        seg = slice(int(crow[p]), int(crow[p + 1]))
        start = float(carry[p])
        if start > 0:
            expected, t_end, done = _loop_composite(alpha[seg].tolist(), t_min, start)
        else:
            expected, t_end, done = [0.0] * (seg.stop - seg.start), 0.0, True
        np.testing.assert_allclose(weight[seg].numpy(), expected, atol=1e-14)
        if done:
            assert math.isinf(float(log_t_after[p]))
        else:
            assert float(log_t_after[p]) == pytest.approx(math.log(t_end), abs=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_keep_at_least_is_an_inclusive_threshold(dtype):
    bound = torch.tensor(1.0 / 255.0, dtype=dtype)
    below = torch.nextafter(bound, torch.tensor(0.0, dtype=dtype))
    above = torch.nextafter(bound, torch.tensor(1.0, dtype=dtype))
    x = torch.stack([below, bound, above, torch.tensor(0.5, dtype=dtype)])
    kept = splatting_module._keep_at_least(x, 1.0 / 255.0, -7.0)
    assert kept.tolist() == [-7.0, *x[1:].tolist()]
    zero = torch.tensor([-0.0, 0.0, -float(torch.finfo(dtype).tiny)], dtype=dtype)
    assert splatting_module._keep_at_least(zero, 0.0, 1.0).tolist() == [0.0, 0.0, 1.0]


def test_pair_alpha_clamps_and_skips():
    settings = SplatSettings()
    log_opacity = torch.log(torch.tensor([1.0, 0.5, 0.5, 0.999, 2.0 / 255.0], dtype=DT))
    power = torch.tensor([0.0, -1.0, -10.0, -0.001, 0.0], dtype=DT)
    alpha = pair_alpha(log_opacity + power, settings)
    expected = [settings.alpha_max, 0.5 * math.exp(-1.0), 0.0, settings.alpha_max, 2.0 / 255.0]
    np.testing.assert_allclose(alpha.numpy(), expected, rtol=1e-12)


# ---------------------------------------------------------------------------
# Fast rasterizer against the references
# ---------------------------------------------------------------------------


def _loop_render(scene: dict[str, Tensor], camera: PinholeCamera, settings: SplatSettings) -> Tensor:
    """Per-pixel Python loop over depth-sorted Gaussians with 3DGS's rules: ``[H, W, C + 2]``."""
    proj = project_gaussians(scene["means"], covariance_3d(scene["quats"], scene["scales"]), camera, settings)
    order = [i for i in torch.argsort(proj.depths, stable=True).tolist() if bool(proj.valid[i])]
    channels = scene["features"].shape[-1]
    out = torch.zeros(camera.height, camera.width, channels + 2, dtype=DT)
    for row in range(camera.height):
        for col in range(camera.width):
            t, acc = 1.0, torch.zeros(channels + 2, dtype=DT)
            for i in order:
                mu, r = proj.means2d[i], float(proj.radii[i])
                if not (mu[0] - r <= col <= mu[0] + r and mu[1] - r <= row <= mu[1] + r):
                    continue
                a, b, c = proj.conics[i].tolist()
                dx, dy = col - float(mu[0]), row - float(mu[1])
                power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
                if power > 0:
                    continue
                alpha = min(settings.alpha_max, float(scene["opacities"][i]) * math.exp(power))
                if alpha < settings.alpha_min:
                    continue
                test_t = t * (1 - alpha)
                if test_t < settings.transmittance_min:
                    break
                f = torch.cat([scene["features"][i], proj.depths[i : i + 1], torch.ones(1, dtype=DT)])
                acc = acc + alpha * t * f
                t = test_t
            out[row, col] = acc
    return out


def test_fast_and_bruteforce_match_a_per_pixel_loop():
    scene = _random_scene(4, 12, channels=2)
    scene["opacities"] = scene["opacities"].clamp_min(0.6)  # exercise the stop rule
    camera = _camera((0.2, 0.1, -2.0), width=14, height=11)
    settings = SplatSettings(transmittance_min=0.05)
    expected = _loop_render(scene, camera, settings)
    for render in (splat, splat_bruteforce):
        out = render(**scene, cameras=[camera], settings=settings)
        got = torch.cat([out.features[0], out.depth[0, ..., None], out.alpha[0, ..., None]], -1)
        torch.testing.assert_close(got, expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_splat_matches_bruteforce_on_mixed_scenes(seed):
    scene = _random_scene(seed, 150, channels=4)
    background = torch.tensor([0.1, 0.5, 0.9, -0.3], dtype=DT)
    cams = _cameras()
    ref = splat_bruteforce(**scene, cameras=cams, background=background)
    # Nearly opaque pixels and far-from-opaque ones both occur.
    assert float(ref.alpha.max()) > 0.999 and float(ref.alpha.min()) < 0.8
    for settings in (
        SplatSettings(slab_pairs_per_pixel=1e9),
        SplatSettings(),
        SplatSettings(max_pairs_per_chunk=200),
    ):
        out = splat(**scene, cameras=cams, background=background, settings=settings)
        assert out.features.shape == (2, HEIGHT, WIDTH, 4) and out.alpha.shape == out.depth.shape == (
            2,
            HEIGHT,
            WIDTH,
        )
        assert _max_error(out, ref) < MATCH_TOL


def test_splat_matches_bruteforce_when_pixels_saturate():
    """Many opaque layers: the transmittance stop fires inside and across slabs."""
    scene = _random_scene(5, 200, channels=3)
    scene["opacities"] = torch.full_like(scene["opacities"], 0.97)
    scene["scales"] = scene["scales"].clamp(0.05, 0.5)
    cams = _cameras()
    ref = splat_bruteforce(**scene, cameras=cams)
    for settings in (SplatSettings(slab_pairs_per_pixel=1e9), SplatSettings(max_pairs_per_chunk=300)):
        out = splat(**scene, cameras=cams, settings=settings)
        assert _max_error(out, ref) < MATCH_TOL


def test_per_camera_features_and_shared_features():
    scene = _random_scene(6, 80, channels=3)
    cams = _cameras()
    per_camera = torch.stack([scene["features"], 1.0 - scene["features"]])
    out = splat(**{**scene, "features": per_camera}, cameras=cams)
    ref = splat_bruteforce(**{**scene, "features": per_camera}, cameras=cams)
    assert _max_error(out, ref) < MATCH_TOL
    single = splat(**{**scene, "features": per_camera[1]}, cameras=cams[1:])
    torch.testing.assert_close(out.features[1], single.features[0])


def test_huge_gaussian_covers_image_and_tiny_gaussian_is_dilated():
    camera = _camera((0.0, 0.0, -3.0))
    means = torch.tensor([[0.0, 0.0, 1.0], [0.05, 0.02, -1.0]], dtype=DT)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.3, 0.1, 0.5, 0.2]], dtype=DT)
    scales = torch.tensor([[20.0, 20.0, 20.0], [1e-6, 1e-6, 1e-6]], dtype=DT)
    opac = torch.tensor([0.3, 0.9], dtype=DT)
    feats = torch.tensor([[1.0], [2.0]], dtype=DT)
    out = splat(means, quats, scales, opac, feats, [camera])
    ref = splat_bruteforce(means, quats, scales, opac, feats, [camera])
    assert _max_error(out, ref) < MATCH_TOL
    assert float(out.alpha.min()) > 0.2  # the huge one reaches every pixel
    # The sub-pixel one is dilated to eps2d: visible at its centre pixel.
    uv, _ = camera.project(means[1])
    col, row = int(round(float(uv[0]))), int(round(float(uv[1])))
    assert float(out.features[0, row, col, 0]) > float(out.features[0, 0, 0, 0]) + 0.1


def test_empty_and_invisible_scenes_give_background():
    camera = _camera((0.0, 0.0, -3.0))
    background = torch.tensor([0.25, 0.5], dtype=DT)
    for n in (0, 3):
        means = torch.zeros(n, 3, dtype=DT) + torch.tensor([0.0, 0.0, -5.0], dtype=DT)  # behind the camera
        quats, scales, opacities = (
            torch.ones(n, 4, dtype=DT),
            torch.full((n, 3), 0.1, dtype=DT),
            torch.full((n,), 0.5),
        )
        out = splat(means, quats, scales, opacities.to(DT), torch.ones(n, 2, dtype=DT), [camera], background)
        assert float(out.alpha.abs().max()) == 0.0
        torch.testing.assert_close(out.features[0], background.expand(HEIGHT, WIDTH, 2))


def test_float32_close_to_float64():
    scene = _random_scene(7, 150, channels=3)
    cams = _cameras()
    ref = splat(**scene, cameras=cams)
    out = splat(**{k: v.float() for k, v in scene.items()}, cameras=[c.to(torch.float32) for c in cams])
    assert out.features.dtype == torch.float32
    # A pair whose alpha sits within float32 rounding of alpha_min may flip; allow a few such pixels.
    diff = (out.features.double() - ref.features).abs()
    assert float((diff > 1e-4).double().mean()) < 0.01 and float(diff.max()) < 0.05


def test_input_validation():
    scene = _random_scene(8, 5)
    cams = _cameras()
    with pytest.raises(ValueError):
        splat(**{**scene, "features": scene["features"][None].expand(3, -1, -1)}, cameras=cams)
    with pytest.raises(ValueError):
        splat(**scene, cameras=[cams[0], _camera((0, 0, -3.0), width=20)])
    with pytest.raises(ValueError):
        splat(**scene, cameras=cams, background=torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError):
        SplatSettings(backend="cuda")


# ---------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------


def _smooth_scene() -> tuple[dict[str, Tensor], list[PinholeCamera]]:
    """Few Gaussians well inside two small images, moderate opacities: away from the alpha clamps and stop rule."""
    means = torch.tensor([[0.05, 0.0, 0.0], [-0.15, 0.1, 0.2], [0.1, -0.12, -0.1]], dtype=DT)
    quats = torch.tensor([[0.9, 0.1, -0.2, 0.3], [0.5, 0.5, 0.1, -0.4], [1.0, 0.0, 0.2, 0.1]], dtype=DT)
    scales = torch.tensor([[0.12, 0.06, 0.09], [0.08, 0.1, 0.05], [0.07, 0.07, 0.1]], dtype=DT)
    opac = torch.tensor([0.55, 0.45, 0.6], dtype=DT)
    feats = torch.tensor([[0.2, 0.9], [0.7, 0.1], [0.4, 0.5]], dtype=DT)
    cams = [_camera((0.1, 0.1, -1.6), width=14, height=12), _camera((-0.6, 0.2, -1.4), width=14, height=12)]
    return dict(means=means, quats=quats, scales=scales, opacities=opac, features=feats), cams


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "features"])
def test_gradcheck(name):
    scene, cams = _smooth_scene()
    background = torch.tensor([0.3, 0.6], dtype=DT)

    def render(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        settings = SplatSettings(max_pairs_per_chunk=60)
        out = splat(**{**scene, name: x}, cameras=cams, background=background, settings=settings)
        return out.features, out.alpha, out.depth

    x = scene[name].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(render, (x,), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_gradcheck_full_jacobian_means():
    """Non-randomised gradcheck (every output) on a smaller image."""
    scene, _ = _smooth_scene()
    cams = [_camera((0.1, 0.1, -1.6), width=8, height=7), _camera((-0.6, 0.2, -1.4), width=8, height=7)]

    def render(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        out = splat(**{**scene, "means": x}, cameras=cams, settings=SplatSettings(max_pairs_per_chunk=20))
        return out.features, out.alpha, out.depth

    x = scene["means"].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(render, (x,), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_per_camera_features_and_background():
    scene, cams = _smooth_scene()
    feats = torch.stack([scene["features"], scene["features"].flip(-1)]).requires_grad_(True)
    background = torch.tensor([0.3, 0.6], dtype=DT, requires_grad=True)

    def render(f: Tensor, bg: Tensor) -> Tensor:
        return splat(**{**scene, "features": f}, cameras=cams, background=bg).features

    assert torch.autograd.gradcheck(render, (feats, background), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradients_match_bruteforce_autograd():
    scene = _random_scene(9, 60, channels=3)
    cams = _cameras()
    g = torch.Generator().manual_seed(10)
    weights = [
        torch.randn(2, HEIGHT, WIDTH, 3, generator=g, dtype=DT),
        torch.randn(2, HEIGHT, WIDTH, generator=g, dtype=DT),
    ]
    grads = []
    for render in (splat, splat_bruteforce):
        inputs = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
        out = render(**inputs, cameras=cams, background=torch.ones(3, dtype=DT))
        loss = (
            (out.features * weights[0]).sum()
            + (out.alpha * weights[1]).sum()
            + (out.depth * weights[1]).sum()
        )
        grads.append(torch.autograd.grad(loss, list(inputs.values())))
    for fast, ref in zip(*grads):
        torch.testing.assert_close(fast, ref, atol=1e-8, rtol=1e-6)


def test_blend_pairs_gradcheck():
    """The one hand-written backward (sparse weighted gather-scatter) against finite differences."""
    g = torch.Generator().manual_seed(11)
    num_pixels, num_sources = 7, 4
    pixel_by_source = torch.tensor([0, 2, 3, 1, 2, 5, 6, 0, 3, 4], dtype=torch.int32)
    source_of = torch.tensor([0, 0, 0, 1, 1, 1, 1, 3, 3, 3], dtype=torch.int32)
    pixel, perm = torch.sort(pixel_by_source, stable=True)
    source = source_of[perm]
    zero = torch.zeros(1, dtype=torch.int32)
    pixel_crow = torch.cat([zero, torch.bincount(pixel, minlength=num_pixels).cumsum(0).int()])
    source_crow = torch.cat([zero, torch.bincount(source_of, minlength=num_sources).cumsum(0).int()])
    weight = torch.rand(10, generator=g, dtype=DT, requires_grad=True)
    values = torch.rand(num_sources, 3, generator=g, dtype=DT, requires_grad=True)

    def blend(w: Tensor, v: Tensor) -> Tensor:
        return splatting_module._BlendPairs.apply(
            w, v, pixel, pixel_crow, source, source_crow, pixel_by_source, perm
        )

    dense = torch.zeros(num_pixels, num_sources, dtype=DT)
    dense = dense.index_put((pixel.long(), source.long()), weight, accumulate=True)
    torch.testing.assert_close(blend(weight, values), dense @ values)
    assert torch.autograd.gradcheck(blend, (weight, values))


# ---------------------------------------------------------------------------
# Backends
# ---------------------------------------------------------------------------


def test_auto_backend_uses_torch_on_cpu_and_gsplat_backend_requires_cuda():
    scene = _random_scene(12, 20)
    cams = _cameras()
    auto = splat(**scene, cameras=cams, settings=SplatSettings(backend="auto"))
    forced = splat(**scene, cameras=cams, settings=SplatSettings(backend="torch"))
    torch.testing.assert_close(auto.features, forced.features, rtol=0, atol=0)
    assert not gsplat_available(torch.device("cpu"))
    scene32 = {k: v.float() for k, v in scene.items()}
    cams32 = [c.to(torch.float32) for c in cams]
    with pytest.raises(RuntimeError):  # not usable on CPU
        splat(**scene32, cameras=cams32, settings=SplatSettings(backend="gsplat"))
    with pytest.raises(ValueError):  # gsplat is float32-only
        splat(**scene, cameras=cams, settings=SplatSettings(backend="gsplat"))
    with pytest.raises(ValueError):  # gsplat's thresholds are compiled in
        splat(**scene32, cameras=cams32, settings=SplatSettings(backend="gsplat", alpha_min=0.01))


def _gsplat_importable() -> bool:
    try:
        import gsplat  # noqa: F401, PLC0415
    except Exception:  # noqa: BLE001 - any import failure means absent
        return False
    return True


@pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat parity needs a CUDA GPU")
@pytest.mark.skipif(not _gsplat_importable(), reason="gsplat is not installed")
def test_gsplat_parity_with_torch_path():
    device = torch.device("cuda")
    assert gsplat_available(device), "gsplat imports but its probe render failed"
    g = torch.Generator().manual_seed(13)
    n = 300
    scene = dict(
        means=torch.randn(n, 3, generator=g) * 0.3,
        quats=torch.randn(n, 4, generator=g),
        scales=torch.rand(n, 3, generator=g) * 0.05 + 0.01,
        # Below 0.35 alpha is < 1/255 at 3 sigma, so gsplat's per-tile footprint test and our
        # per-pixel 3-sigma square select the same contributing pairs.
        opacities=torch.rand(n, generator=g) * 0.3 + 0.02,
        features=torch.rand(n, 3, generator=g),
    )
    scene = {k: v.to(device) for k, v in scene.items()}
    cams = [c.to(device=device) for c in _cameras(dtype=torch.float32)]
    background = torch.tensor([0.2, 0.3, 0.4], device=device)
    ours = splat(**scene, cameras=cams, background=background, settings=SplatSettings(backend="torch"))
    theirs = splat(**scene, cameras=cams, background=background, settings=SplatSettings(backend="gsplat"))
    for key in ("features", "alpha", "depth"):
        torch.testing.assert_close(getattr(theirs, key), getattr(ours, key), atol=2e-3, rtol=1e-3)


def test_a_frozen_splat_is_the_rasterizers_image_and_feature_gradient():
    """Fixed geometry, new features: the compositing recorded once (blend_matrix) renders what
    splat renders, with splat's gradient in the features, in slabs too (a small pair budget)."""
    scene = _random_scene(7, 300, channels=4)
    camera = _cameras()[0]
    settings = SplatSettings(max_pairs_per_chunk=2000)
    geometry = {k: scene[k] for k in ("means", "quats", "scales", "opacities")}
    frozen = FrozenSplat.build(**geometry, camera=camera, settings=settings)
    weights = torch.rand(camera.height, camera.width, 4, generator=torch.Generator().manual_seed(1), dtype=DT)
    for seed in (0, 1):
        features = torch.rand(300, 4, generator=torch.Generator().manual_seed(seed), dtype=DT)
        ours_in, core_in = features.clone().requires_grad_(True), features.clone().requires_grad_(True)
        ours = frozen.render(ours_in)
        core = splat(**geometry, features=core_in, cameras=[camera], settings=settings).features[0]
        assert float(core.detach().abs().max()) > 0.1
        torch.testing.assert_close(ours, core, rtol=1e-10, atol=1e-12)
        (ours * weights).sum().backward()
        (core * weights).sum().backward()
        torch.testing.assert_close(ours_in.grad, core_in.grad, rtol=1e-10, atol=1e-12)

"""Tests for the pinhole camera and the z-buffer rasterizer.

The fast screen-space rasterizer is checked against the brute-force ray caster in
:mod:`uravatar.geometry.rasterizer_reference`, an independent computation.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera, intrinsics_from_fov
from uravatar.geometry.rasterizer import (
    Fragments,
    RasterSettings,
    interpolate,
    rasterize,
    rasterize_orthographic,
    rasterize_screen,
)
from uravatar.geometry.rasterizer_reference import (
    rasterize_bruteforce,
    rasterize_orthographic_bruteforce,
)

DT = torch.float64
WIDTH, HEIGHT = 64, 48
FOV_Y_DEG = 45.0
# Pixels whose reference hit is this close (in barycentric units) to an edge, or
# whose two candidate depths are this close, may legitimately pick either triangle.
EDGE_TOL = 1e-7
MIN_AGREEMENT = 0.999
VALUE_TOL = 1e-6
SEEDS = [0, 1, 2]


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """Run these small-tensor tests single-threaded.

    With the 2 cores shared by other jobs, intra-op threads spin-wait on each
    other and the file went from ~3 s to ~50 s; one thread keeps it at ~3 s.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# ---------------------------------------------------------------------------
# Scene helpers
# ---------------------------------------------------------------------------


def _camera(
    eye, target=(0.0, 0.0, 0.0), up=(0.0, -1.0, 0.0), width=WIDTH, height=HEIGHT, dtype=DT
) -> PinholeCamera:
    K = intrinsics_from_fov(FOV_Y_DEG, width, height, dtype=torch.float64)
    return PinholeCamera.look_at(
        eye,
        target,
        up,
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        width,
        height,
        dtype=dtype,
    )


def _random_camera(gen: torch.Generator, radius: float) -> PinholeCamera:
    direction = torch.randn(3, generator=gen, dtype=DT)
    eye = direction / direction.norm() * radius
    target = torch.randn(3, generator=gen, dtype=DT) * 0.2
    up = torch.randn(3, generator=gen, dtype=DT)
    return _camera(eye, target, up)


def _random_triangles(
    gen: torch.Generator, num_vertices: int = 240, num_faces: int = 160
) -> tuple[Tensor, Tensor]:
    vertices = torch.rand(num_vertices, 3, generator=gen, dtype=DT) * 2.0 - 1.0
    faces = torch.randint(0, num_vertices, (num_faces, 3), generator=gen)
    # Duplicated faces produce exact depth ties, which must go to the smaller id.
    faces = torch.cat([faces, faces[:20]])
    return vertices, faces


def _icosphere(subdivisions: int) -> tuple[Tensor, Tensor]:
    """Unit icosphere with outward (counter-clockwise seen from outside) faces."""
    phi = (1.0 + math.sqrt(5.0)) / 2.0
    vertices = torch.tensor(
        [
            [-1, phi, 0],
            [1, phi, 0],
            [-1, -phi, 0],
            [1, -phi, 0],
            [0, -1, phi],
            [0, 1, phi],
            [0, -1, -phi],
            [0, 1, -phi],
            [phi, 0, -1],
            [phi, 0, 1],
            [-phi, 0, -1],
            [-phi, 0, 1],
        ],
        dtype=DT,
    )
    faces = torch.tensor(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    for _ in range(subdivisions):
        edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).sort(dim=1).values
        unique, inverse = torch.unique(edges, dim=0, return_inverse=True)
        mids = len(vertices) + inverse.reshape(3, -1)  # midpoint of edges 01, 12, 20
        vertices = torch.cat([vertices, vertices[unique].mean(dim=1)])
        a, b, c = faces.T
        m01, m12, m20 = mids
        faces = torch.cat(
            [
                torch.stack([a, m01, m20], 1),
                torch.stack([b, m12, m01], 1),
                torch.stack([c, m20, m12], 1),
                torch.stack([m01, m12, m20], 1),
            ]
        )
    return vertices / vertices.norm(dim=1, keepdim=True), faces


def _two_spheres() -> tuple[Tensor, Tensor]:
    vertices, faces = _icosphere(2)
    second = vertices * 0.7 + torch.tensor([0.6, 0.2, -0.3], dtype=DT)
    return torch.cat([vertices, second]), torch.cat([faces, faces + len(vertices)])


def _folded_grid(n: int = 9) -> tuple[Tensor, Tensor]:
    """A wavy sheet plus a rotated copy through it, so layers overlap and intersect."""
    s = torch.linspace(-1.0, 1.0, n, dtype=DT)
    gx, gy = torch.meshgrid(s, s, indexing="ij")
    sheet = torch.stack([gx, gy, 0.3 * torch.sin(3.0 * gx) * torch.cos(2.0 * gy)], dim=-1).reshape(-1, 3)
    idx = torch.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    faces = torch.cat([torch.stack([a, b, c], -1).reshape(-1, 3), torch.stack([b, d, c], -1).reshape(-1, 3)])
    angle = 0.6
    rot = torch.tensor(
        [[1, 0, 0], [0, math.cos(angle), -math.sin(angle)], [0, math.sin(angle), math.cos(angle)]], dtype=DT
    )
    return torch.cat([sheet, sheet @ rot.T]), torch.cat([faces, faces + n * n])


def _assert_matches_reference(fast: Fragments, ref: Fragments) -> None:
    assert fast.triangle_id.shape == ref.triangle_id.shape
    agree = fast.triangle_id == ref.triangle_id
    assert agree.double().mean() >= MIN_AGREEMENT
    differ = ~agree
    near_edge = (ref.mask & (ref.barycentrics.amin(dim=-1) < EDGE_TOL)) | (
        fast.mask & (fast.barycentrics.amin(dim=-1) < EDGE_TOL)
    )
    depth_tie = fast.mask & ref.mask & ((fast.depth - ref.depth).abs() < EDGE_TOL * ref.depth.abs())
    assert not (differ & ~near_edge & ~depth_tie).any(), "ids differ away from edges and depth ties"

    covered = agree & fast.mask
    assert covered.any()
    assert (fast.barycentrics - ref.barycentrics)[covered].abs().max() < VALUE_TOL
    assert (fast.depth - ref.depth)[covered].abs().max() < VALUE_TOL
    background = agree & ~fast.mask
    assert torch.isinf(fast.depth[background]).all()
    assert (fast.barycentrics[background] == 0).all()


# ---------------------------------------------------------------------------
# Fast path vs brute force
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_random_triangles_match_bruteforce(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    vertices, faces = _random_triangles(gen)
    camera = _random_camera(gen, radius=4.0)
    _assert_matches_reference(
        rasterize(vertices, faces, camera), rasterize_bruteforce(vertices, faces, camera)
    )


@pytest.mark.parametrize("seed", SEEDS)
def test_overlapping_spheres_match_bruteforce(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    vertices, faces = _two_spheres()
    camera = _random_camera(gen, radius=4.5)
    fast = rasterize(vertices, faces, camera)
    _assert_matches_reference(fast, rasterize_bruteforce(vertices, faces, camera))
    # Seen from outside, the nearest surface of closed outward meshes is front-facing.
    culled = rasterize(vertices, faces, camera, RasterSettings(cull_backfaces=True))
    assert torch.equal(culled.triangle_id, fast.triangle_id)


@pytest.mark.parametrize("seed", SEEDS)
def test_folded_grid_matches_bruteforce(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    vertices, faces = _folded_grid()
    camera = _random_camera(gen, radius=4.0)
    _assert_matches_reference(
        rasterize(vertices, faces, camera), rasterize_bruteforce(vertices, faces, camera)
    )


def test_chunking_does_not_change_result() -> None:
    vertices, faces = _two_spheres()
    camera = _camera((0.5, 0.3, -2.2))  # close up: some triangles span many pixels
    full = rasterize(vertices, faces, camera)
    # Smaller than one bounding-box row for some triangles: exercises row banding too.
    tiny = rasterize(vertices, faces, camera, RasterSettings(max_pairs_per_chunk=7))
    assert torch.equal(full.triangle_id, tiny.triangle_id)
    assert torch.equal(full.barycentrics, tiny.barycentrics)
    assert torch.equal(full.depth, tiny.depth)


def test_float32_matches_float64_reference() -> None:
    vertices, faces = _two_spheres()
    camera = _camera((1.0, 2.0, -3.5))
    fast = rasterize(vertices.float(), faces, camera.to(torch.float32))
    ref = rasterize_bruteforce(vertices, faces, camera)
    agree = fast.triangle_id == ref.triangle_id
    assert agree.double().mean() > 0.99
    covered = agree & ref.mask
    assert (fast.barycentrics.double() - ref.barycentrics)[covered].abs().max() < 1e-3
    assert (fast.depth.double() - ref.depth)[covered].abs().max() < 1e-4


def test_deterministic_tie_break_and_repeatability() -> None:
    vertices, faces = _icosphere(1)
    doubled = torch.cat([faces, faces])  # every face twice: exact ties everywhere
    camera = _camera((0.0, 0.0, -3.0))
    first = rasterize(vertices, doubled, camera)
    second = rasterize(vertices, doubled, camera)
    chunked = rasterize(vertices, doubled, camera, RasterSettings(max_pairs_per_chunk=5))
    assert torch.equal(first.triangle_id, second.triangle_id)
    assert torch.equal(first.triangle_id, chunked.triangle_id)
    assert first.mask.any()
    assert (first.triangle_id[first.mask] < len(faces)).all()


# ---------------------------------------------------------------------------
# Culling, near plane, background
# ---------------------------------------------------------------------------


def _single_triangle_camera() -> PinholeCamera:
    return _camera((0.0, 0.0, -3.0), up=(0.0, -1.0, 0.0))  # camera frame == world frame shifted by 3 along z


def test_triangle_partly_behind_camera_is_dropped() -> None:
    camera = _single_triangle_camera()
    vertices = torch.tensor([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.0, 0.5, -3.5]], dtype=DT)
    faces = torch.tensor([[0, 1, 2]])
    fast = rasterize(vertices, faces, camera)
    assert not fast.mask.any()
    assert (fast.triangle_id == -1).all()
    assert torch.isinf(fast.depth).all() and (fast.depth > 0).all()
    assert (fast.barycentrics == 0).all()
    # The ray caster still sees the part in front, which is why the fast path documents dropping.
    assert rasterize_bruteforce(vertices, faces, camera).mask.any()


def test_backface_culling_follows_documented_winding() -> None:
    camera = _single_triangle_camera()
    # Normal (v1 - v0) x (v2 - v0) = -z points towards the camera at z = -3: front-facing.
    front = torch.tensor([[-0.5, -0.5, 0.0], [0.0, 0.5, 0.0], [0.5, -0.5, 0.0]], dtype=DT)
    normal = torch.linalg.cross(front[1] - front[0], front[2] - front[0])
    assert float(normal @ (camera.center - front[0])) > 0
    faces = torch.tensor([[0, 1, 2]])
    settings = RasterSettings(cull_backfaces=True)
    assert rasterize(front, faces, camera, settings).mask.any()
    assert not rasterize(front, faces.flip(1), camera, settings).mask.any()
    assert rasterize(front, faces.flip(1), camera).mask.any()


def test_empty_and_offscreen_inputs() -> None:
    camera = _single_triangle_camera()
    vertices = torch.tensor([[50.0, 50.0, 0.0], [51.0, 50.0, 0.0], [50.0, 51.0, 0.0]], dtype=DT)
    assert not rasterize(vertices, torch.tensor([[0, 1, 2]]), camera).mask.any()
    empty = rasterize(vertices, torch.zeros(0, 3, dtype=torch.long), camera)
    assert empty.triangle_id.shape == (HEIGHT, WIDTH) and not empty.mask.any()


# ---------------------------------------------------------------------------
# Orthographic
# ---------------------------------------------------------------------------

ORTHO_SIZE = 21
ORTHO_PPU = 10.0


def test_orthographic_axis_aligned_triangle() -> None:
    vertices = torch.tensor([[0.0, 0.0, 3.0], [1.0, 0.0, 3.0], [0.0, 1.0, 3.0]], dtype=DT)
    frags = rasterize_orthographic(vertices, torch.tensor([[0, 1, 2]]), ORTHO_SIZE, ORTHO_SIZE, ORTHO_PPU)
    centre = (ORTHO_SIZE - 1) / 2
    v, u = torch.meshgrid(
        torch.arange(ORTHO_SIZE, dtype=DT), torch.arange(ORTHO_SIZE, dtype=DT), indexing="ij"
    )
    x, y = (u - centre) / ORTHO_PPU, (v - centre) / ORTHO_PPU
    expected = (x >= 0) & (y >= 0) & (x + y <= 1 + 1e-12)
    assert torch.equal(frags.mask, expected)
    m = frags.mask
    assert torch.allclose(frags.depth[m], torch.full_like(frags.depth[m], 3.0))
    assert torch.allclose(frags.barycentrics[..., 1][m], x[m], atol=1e-12)
    assert torch.allclose(frags.barycentrics[..., 2][m], y[m], atol=1e-12)


def test_orthographic_sloped_plane_depth_is_linear() -> None:
    half = 1.0
    corners = torch.tensor([[-half, -half], [half, -half], [half, half], [-half, half]], dtype=DT)
    vertices = torch.cat([corners, (2.0 + corners[:, :1] - 0.5 * corners[:, 1:])], dim=1)  # z = 2 + x - y/2
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    frags = rasterize_orthographic(vertices, faces, ORTHO_SIZE, ORTHO_SIZE, ORTHO_PPU)
    assert frags.mask.all()  # the plane spans exactly the pixel centres [-1, 1]^2
    centre = (ORTHO_SIZE - 1) / 2
    v, u = torch.meshgrid(
        torch.arange(ORTHO_SIZE, dtype=DT), torch.arange(ORTHO_SIZE, dtype=DT), indexing="ij"
    )
    expected = 2.0 + (u - centre) / ORTHO_PPU - 0.5 * (v - centre) / ORTHO_PPU
    assert torch.allclose(frags.depth, expected, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_orthographic_random_matches_bruteforce(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    vertices, faces = _random_triangles(gen, num_vertices=90, num_faces=60)
    fast = rasterize_orthographic(vertices, faces, 32, 40, 15.0)
    _assert_matches_reference(fast, rasterize_orthographic_bruteforce(vertices, faces, 32, 40, 15.0))


# ---------------------------------------------------------------------------
# Interpolation and gradients
# ---------------------------------------------------------------------------

GRAD_WIDTH, GRAD_HEIGHT = 12, 10
# Minimum |screen barycentric| of any pixel centre w.r.t. any triangle, so finite
# differences never flip coverage.
COVERAGE_MARGIN = 1e-4


def _gradient_scene() -> tuple[Tensor, Tensor, PinholeCamera]:
    vertices = torch.tensor(
        [
            [-0.61, -0.43, 0.1],
            [0.52, -0.57, 0.3],
            [0.07, 0.58, -0.2],
            [-0.23, -0.17, 0.9],
            [0.81, 0.13, 0.7],
            [-0.05, 0.71, 1.1],
        ],
        dtype=DT,
    )
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    return (
        vertices,
        faces,
        _camera((0.03, 0.02, -2.5), up=(0.0, -1.0, 0.0), width=GRAD_WIDTH, height=GRAD_HEIGHT),
    )


def _min_edge_margin(vertices: Tensor, faces: Tensor, camera: PinholeCamera) -> float:
    uv, _ = camera.project(vertices)
    v, u = torch.meshgrid(
        torch.arange(camera.height, dtype=DT), torch.arange(camera.width, dtype=DT), indexing="ij"
    )
    q = torch.stack([u.reshape(-1), v.reshape(-1)], dim=1)
    margins = []
    for face in faces:  # test-only loop over two triangles
        p = uv[face]
        area = (p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[1, 1] - p[0, 1]) * (p[2, 0] - p[0, 0])
        for i in range(3):
            a, b = p[(i + 1) % 3] - q, p[(i + 2) % 3] - q
            margins.append(((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / area).abs().min())
    return float(torch.stack(margins).min())


def test_interpolate_gradcheck() -> None:
    vertices, faces, camera = _gradient_scene()
    assert _min_edge_margin(vertices, faces, camera) > COVERAGE_MARGIN
    mask = rasterize(vertices, faces, camera).mask
    assert mask.sum() > 10
    attributes = torch.linspace(-1.0, 2.0, 12, dtype=DT).reshape(6, 2)

    def render(verts: Tensor, attrs: Tensor) -> tuple[Tensor, Tensor]:
        frags = rasterize(verts, faces, camera)
        return interpolate(attrs, faces, frags), frags.depth[mask]

    inputs = (vertices.clone().requires_grad_(), attributes.clone().requires_grad_())
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-6)


def test_interpolate_gradcheck_orthographic_depth() -> None:
    vertices, faces, _ = _gradient_scene()
    vertices = vertices + torch.tensor([0.013, 0.021, 3.0], dtype=DT)

    def render(verts: Tensor) -> Tensor:
        frags = rasterize_orthographic(verts, faces, GRAD_HEIGHT, GRAD_WIDTH, 6.1)
        return torch.cat([frags.barycentrics.reshape(-1), frags.depth[frags.mask]])

    assert torch.autograd.gradcheck(render, (vertices.clone().requires_grad_(),), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_interpolated_positions_are_ray_hits(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    vertices, faces = _two_spheres()
    camera = _random_camera(gen, radius=4.0)
    frags = rasterize(vertices, faces, camera)
    ref = rasterize_bruteforce(vertices, faces, camera)
    points = interpolate(vertices, faces, frags)

    v, u = torch.meshgrid(torch.arange(HEIGHT, dtype=DT), torch.arange(WIDTH, dtype=DT), indexing="ij")
    rays = camera.pixel_rays(torch.stack([u, v], dim=-1)) @ camera.R  # world directions, camera z = 1
    hits = camera.center + ref.depth.unsqueeze(-1) * rays
    both = frags.mask & ref.mask
    assert both.double().mean() > 0.15
    assert (points[both] - hits[both]).abs().max() < VALUE_TOL
    assert (points[~frags.mask] == 0).all()


def test_rasterize_screen_validates_shapes() -> None:
    xy = torch.zeros(3, 2, dtype=DT)
    with pytest.raises(ValueError):
        rasterize_screen(xy, torch.ones(4, dtype=DT), torch.tensor([[0, 1, 2]]), 4, 4)
    with pytest.raises(TypeError):
        rasterize_screen(xy, torch.ones(3, dtype=DT), torch.tensor([[0.0, 1.0, 2.0]]), 4, 4)


# ---------------------------------------------------------------------------
# Camera
# ---------------------------------------------------------------------------


def test_camera_round_trips() -> None:
    gen = torch.Generator().manual_seed(7)
    camera = _random_camera(gen, radius=5.0)
    points = torch.randn(50, 3, generator=gen, dtype=DT)
    cam_points = camera.world_to_camera(points)
    assert torch.allclose(camera.camera_to_world(cam_points), points, atol=1e-12)
    uv, z = camera.project(points)
    back = camera.camera_to_world(camera.pixel_rays(uv) * z.unsqueeze(-1))
    assert torch.allclose(back, points, atol=1e-10)
    assert torch.allclose(camera.world_to_camera(camera.center), torch.zeros(3, dtype=DT), atol=1e-12)
    assert torch.allclose(camera.R @ camera.R.T, torch.eye(3, dtype=DT), atol=1e-12)
    assert torch.det(camera.R) > 0
    restored = PinholeCamera.from_dict(camera.as_dict(), dtype=DT)
    assert (
        torch.equal(restored.K, camera.K)
        and torch.equal(restored.R, camera.R)
        and torch.equal(restored.t, camera.t)
    )
    assert (restored.width, restored.height) == (camera.width, camera.height)
    assert camera.to(torch.float32).K.dtype == torch.float32


def test_look_at_centres_target_with_up_towards_negative_v() -> None:
    target = torch.tensor([0.3, -0.2, 0.5], dtype=DT)
    up = torch.tensor([0.1, 0.0, 1.0], dtype=DT)
    camera = _camera((2.0, 3.0, 1.0), target=target, up=up)
    uv, z = camera.project(target)
    assert torch.allclose(uv, camera.K[:2, 2], atol=1e-10)
    assert z > 0
    forward = (target - camera.center) / (target - camera.center).norm()
    up_perp = up - (up @ forward) * forward
    uv_up, _ = camera.project(target + 0.1 * up_perp / up_perp.norm())
    assert uv_up[1] < uv[1] - 1.0
    assert abs(float(uv_up[0] - uv[0])) < 1e-9
    with pytest.raises(ValueError):
        _camera((0.0, 0.0, 2.0), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))


def test_scaled_camera_maps_pixel_edges() -> None:
    camera = _camera((0.0, 1.0, -4.0))
    half = camera.scaled(0.5)
    assert (half.width, half.height) == (WIDTH // 2, HEIGHT // 2)
    assert torch.allclose(half.K[:2, 2], torch.tensor([(WIDTH / 2 - 1) / 2, (HEIGHT / 2 - 1) / 2], dtype=DT))
    points = torch.randn(20, 3, generator=torch.Generator().manual_seed(3), dtype=DT) * 0.5
    uv, _ = camera.project(points)
    uv_half, _ = half.project(points)
    assert torch.allclose(uv_half, (uv + 0.5) * 0.5 - 0.5, atol=1e-10)


def test_intrinsics_from_fov_spans_image_edges() -> None:
    K = intrinsics_from_fov(60.0, 40, 30, dtype=DT)
    assert float(K[0, 2]) == 19.5 and float(K[1, 2]) == 14.5
    edge_v = K[1, 1] * math.tan(math.radians(30.0)) + K[1, 2]
    assert math.isclose(float(edge_v), 30 - 0.5, rel_tol=1e-12)
    assert float(K[0, 0]) == float(K[1, 1])

"""The ground-truth renderer of the synthetic world.

Deliberately not the model's Gaussian renderer: a rasterized triangle mesh shaded per pixel
with Lambertian diffuse plus a GGX specular lobe (Walter et al. 2007, Schlick Fresnel and
Smith–Schlick masking), shadows from one shadow map per light (orthographic for distant
lights, perspective for studio point lights; normal-offset bias and 3×3 percentage-closer
filtering), and a subsurface-like diffusion of irradiance: irradiance computed at the
vertices is diffused over the mesh surface, further in red than in blue, and blended with the
sharp per-pixel irradiance by the scatter map. That gives soft shadow terminators and colour
bleeding that a learned radiance transfer has to reproduce.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
import torch.nn.functional as F

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.rasterizer import interpolate, rasterize
from uravatar.synth.shadow_maps import ShadowMap, shadow_map, shadow_visibility
from uravatar.synth.textures import MaterialMaps


@dataclass(frozen=True)
class RenderSettings:
    """Ground-truth renderer settings.

    Fields:
        supersample: render at this factor and box-filter down (anti-aliasing); default 2.
        shadow_map_size: texels per side of each light's shadow map; default 256.
        shadow_bias: depth bias in metres against shadow acne; default 0.0015.
        normal_offset: metres to move query points along the normal before the shadow test.
        scatter_iterations: surface-diffusion smoothing steps per colour channel (R, G, B):
            red light travels furthest in skin.
        scatter_strength: fraction of diffused irradiance per channel where scatter = 1.
        min_cosine: clamp of n·v against division by zero at grazing angles.
    """

    supersample: int = 2
    shadow_map_size: int = 256
    shadow_bias: float = 0.0015
    normal_offset: float = 0.0008
    scatter_iterations: tuple[int, int, int] = (24, 12, 6)
    scatter_strength: tuple[float, float, float] = (0.6, 0.45, 0.3)
    min_cosine: float = 1e-4


@dataclass(frozen=True)
class Lights:
    """Lights of one frame. kind "directional": vectors [K, 3] point toward the lights and
    power [K, 3] is irradiance at normal incidence. kind "point": vectors are positions and
    power is radiant intensity (irradiance = power · cos / distance²)."""

    kind: str
    vectors: np.ndarray
    power: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in ("directional", "point"):
            raise ValueError(f"light kind must be 'directional' or 'point', got {self.kind!r}")

    def subset(self, index: np.ndarray) -> "Lights":
        return Lights(self.kind, self.vectors[index], self.power[index])


@dataclass
class SceneMesh:
    """A posed mesh with materials: vertices [V, 3] (numpy float64), faces [F, 3],
    uv [V, 2], face_material [F] (0 = skin maps, 1 = eye maps), weld [V] canonical ids."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_material: np.ndarray
    weld: np.ndarray
    _adjacency: sp.csr_matrix | None = field(default=None, repr=False)

    def vertex_normals(self) -> np.ndarray:
        """[V, 3] area-weighted normals, averaged across welded seams."""
        v = self.vertices
        f = self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        acc = np.zeros_like(v)
        for k in range(3):
            np.add.at(acc, self.weld[f[:, k]], fn)
        acc = acc[self.weld]
        return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)

    def adjacency(self) -> sp.csr_matrix:
        """Row-normalized welded vertex adjacency [V, V] for surface diffusion."""
        if self._adjacency is None:
            f = self.weld[self.faces]
            rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
            cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
            n = self.vertices.shape[0]
            a = sp.coo_matrix((np.ones_like(rows, dtype=np.float64), (rows, cols)), shape=(n, n)).tocsr()
            a.data[:] = 1.0
            degree = np.asarray(a.sum(1)).ravel()
            self._adjacency = sp.diags(1.0 / np.maximum(degree, 1.0)) @ a
        return self._adjacency


def _irradiance_terms(lights: Lights, k: int, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit directions toward light k [N, 3] and the irradiance at normal incidence [N, 3]."""
    vec = torch.as_tensor(lights.vectors[k], dtype=points.dtype)
    power = torch.as_tensor(lights.power[k], dtype=points.dtype)
    if lights.kind == "directional":
        return vec.expand_as(points), power.expand_as(points)
    to_light = vec - points
    d2 = (to_light**2).sum(-1, keepdim=True)
    return to_light / d2.sqrt(), power / d2


def _ggx_specular(
    n: torch.Tensor,
    l: torch.Tensor,
    v: torch.Tensor,
    roughness: torch.Tensor,
    f0: torch.Tensor,
    min_cos: float,
) -> torch.Tensor:
    """GGX BRDF × cos(θ_l) for unit n, l, v [N, 3], roughness and F0 [N]: → [N]."""
    h = F.normalize(l + v, dim=-1)
    n_l = (n * l).sum(-1).clamp_min(0.0)
    n_v = (n * v).sum(-1).clamp_min(min_cos)
    n_h = (n * h).sum(-1).clamp_min(0.0)
    v_h = (v * h).sum(-1).clamp_min(0.0)
    alpha2 = (roughness**2) ** 2
    d = alpha2 / (np.pi * (n_h**2 * (alpha2 - 1.0) + 1.0) ** 2)
    k = (roughness + 1.0) ** 2 / 8.0
    g = (n_l / (n_l * (1 - k) + k)) * (n_v / (n_v * (1 - k) + k))
    fresnel = f0 + (1.0 - f0) * (1.0 - v_h) ** 5
    return d * g * fresnel / (4.0 * n_v) * (n_l > 0)


def _sample(texture: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """texture [T, T, C], uv [N, 2] in [0, 1] → [N, C], bilinear, u wraps around the head."""
    grid = (uv * 2.0 - 1.0).view(1, 1, -1, 2)
    img = texture.permute(2, 0, 1).unsqueeze(0)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)[0, :, 0].T


def pixel_ray_directions(camera: PinholeCamera) -> torch.Tensor:
    """[H, W, 3] world-space unit ray directions through pixel centres."""
    dtype = camera.K.dtype
    v, u = torch.meshgrid(
        torch.arange(camera.height, dtype=dtype), torch.arange(camera.width, dtype=dtype), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], -1)
    cam_dirs = pix @ torch.linalg.inv(camera.K).T
    return F.normalize(cam_dirs @ camera.R, dim=-1)


Background = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (origin [3], dirs [N, 3]) → radiance [N, 3]


@dataclass
class RenderResult:
    """rgb [H, W, 3] linear radiance; alpha [H, W] mesh coverage; skin_mask / eye_mask [H, W]
    (supersampled coverage of each material)."""

    rgb: np.ndarray
    alpha: np.ndarray
    eye_alpha: np.ndarray


@dataclass
class LitFrame:
    """Everything about one frame that does not depend on the camera: mesh tensors, shadow
    maps and diffused vertex irradiance, shared by all views of that frame."""

    mesh: SceneMesh
    lights: Lights
    vertices: torch.Tensor
    faces: torch.Tensor
    normals: torch.Tensor
    shadow_maps: list[ShadowMap]
    diffused_irradiance: torch.Tensor


class GroundTruthRenderer:
    """Renders SceneMesh + MaterialMaps under Lights for PinholeCamera views:
    `frame = renderer.light(mesh, lights)` once per frame, then `renderer.render(frame, cam)`
    per view."""

    def __init__(self, maps: MaterialMaps, settings: RenderSettings, dtype: torch.dtype = torch.float32):
        self.settings = settings
        self.dtype = dtype
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)  # noqa: E731
        self.skin = torch.cat(
            [
                t(maps.albedo),
                t(maps.roughness)[..., None],
                t(maps.specular)[..., None],
                t(maps.scatter)[..., None],
            ],
            -1,
        )
        self.eye = torch.cat(
            [
                t(maps.eye_albedo),
                t(maps.eye_roughness)[..., None],
                t(maps.eye_specular)[..., None],
                torch.zeros_like(t(maps.eye_roughness))[..., None],
            ],
            -1,
        )

    def light(self, mesh: SceneMesh, lights: Lights) -> LitFrame:
        s = self.settings
        verts = torch.as_tensor(mesh.vertices, dtype=self.dtype)
        faces = torch.as_tensor(mesh.faces, dtype=torch.long)
        normals_np = mesh.vertex_normals()
        normals = torch.as_tensor(normals_np, dtype=self.dtype)
        centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
        radius = float(np.linalg.norm(mesh.vertices - centre, axis=1).max()) * 1.02
        maps = [
            shadow_map(lights, k, verts, faces, centre, radius, s.shadow_map_size)
            for k in range(len(lights.power))
        ]

        # Vertex irradiance, diffused over the surface per channel.
        offset = verts + s.normal_offset * normals
        e_vert = torch.zeros_like(verts)
        for k, smap in enumerate(maps):
            l, e = _irradiance_terms(lights, k, verts)
            cos = (normals * l).sum(-1).clamp_min(0.0)
            e_vert += e * (cos * shadow_visibility(smap, offset, cos, s.shadow_bias))[:, None]
        e_np = e_vert.numpy().astype(np.float64)
        adj = mesh.adjacency()
        diffused = np.empty_like(e_np)
        for c, steps in enumerate(s.scatter_iterations):
            x = e_np[:, c]
            for _ in range(steps):
                x = 0.5 * x + 0.5 * (adj @ x)
            diffused[:, c] = x
        return LitFrame(
            mesh, lights, verts, faces, normals, maps, torch.as_tensor(diffused, dtype=self.dtype)
        )

    def render(
        self, frame: LitFrame, camera: PinholeCamera, background: Background | None = None
    ) -> RenderResult:
        s = self.settings
        mesh, lights = frame.mesh, frame.lights
        verts, faces, normals, maps, diffused = (
            frame.vertices,
            frame.faces,
            frame.normals,
            frame.shadow_maps,
            frame.diffused_irradiance,
        )
        cam = camera.scaled(float(s.supersample)).to(self.dtype)
        with torch.no_grad():
            frag = rasterize(verts, faces, cam)
            hit = frag.triangle_id >= 0
            flat_hit = hit.reshape(-1)
            attrs = torch.cat([verts, normals, torch.as_tensor(mesh.uv, dtype=self.dtype), diffused], -1)
            interp = interpolate(attrs, faces, frag).reshape(-1, attrs.shape[1])[flat_hit]
            p, n, uv, e_sss = (
                interp[:, :3],
                F.normalize(interp[:, 3:6], dim=-1),
                interp[:, 6:8],
                interp[:, 8:11],
            )
            material = torch.as_tensor(mesh.face_material, dtype=torch.long)[
                frag.triangle_id.reshape(-1)[flat_hit]
            ]
            is_eye = (material == 1)[:, None]
            texels = torch.where(is_eye, _sample(self.eye, uv), _sample(self.skin, uv))
            albedo, rough, f0, scatter = texels[:, :3], texels[:, 3], texels[:, 4], texels[:, 5]

            view = F.normalize(cam.center.to(self.dtype) - p, dim=-1)
            # Interpolated normals can face away at silhouettes; flip them toward the viewer.
            n = torch.where(
                ((n * view).sum(-1, keepdim=True) < 0), n - 2 * (n * view).sum(-1, keepdim=True) * view, n
            )
            n = F.normalize(n, dim=-1)
            query = p + s.normal_offset * n
            e_direct = torch.zeros_like(p)
            spec = torch.zeros_like(p)
            for k, smap in enumerate(maps):
                l, e = _irradiance_terms(lights, k, p)
                cos = (n * l).sum(-1).clamp_min(0.0)
                vis = shadow_visibility(smap, query, cos, s.shadow_bias)
                e_direct += e * (cos * vis)[:, None]
                spec += e * (vis * _ggx_specular(n, l, view, rough, f0, s.min_cosine))[:, None]
            strength = torch.as_tensor(s.scatter_strength, dtype=self.dtype) * scatter[:, None]
            irradiance = (1.0 - strength) * e_direct + strength * e_sss
            radiance = albedo / np.pi * irradiance + spec

            height, width = cam.height, cam.width
            image = torch.zeros(height * width, 3, dtype=self.dtype)
            if background is not None:
                rays = pixel_ray_directions(cam).reshape(-1, 3)[~flat_hit]
                bg = background(cam.center.double().numpy(), rays.double().numpy())
                image[~flat_hit] = torch.as_tensor(bg, dtype=self.dtype)
            image[flat_hit] = radiance
            eye_cov = torch.zeros(height * width, dtype=self.dtype)
            eye_cov[flat_hit] = is_eye[:, 0].to(self.dtype)
            stack = torch.cat([image, flat_hit.to(self.dtype)[:, None], eye_cov[:, None]], -1)
            stack = stack.reshape(height, width, 5).permute(2, 0, 1)[None]
            pooled = F.avg_pool2d(stack, s.supersample)[0].permute(1, 2, 0).numpy()
        return RenderResult(
            pooled[..., :3].astype(np.float32),
            pooled[..., 3].astype(np.float32),
            pooled[..., 4].astype(np.float32),
        )

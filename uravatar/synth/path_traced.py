"""A path-traced ground truth for the synthetic world (Mitsuba 3, CPU ``scalar_rgb``).

The rasterized renderer (render_gt.py) is Lambert + GGX + shadow maps + a surface diffusion of
irradiance under a few median-cut lights: nearly the FLARE-style baseline's own model, so a
BRDF on a mesh is close to it by construction. This renderer gives the same subject light
transport that such a model cannot represent:

- subsurface scattering: where the scatter map says so, most light crosses the skin boundary
  into a scattering medium, random-walks there and leaves elsewhere; the medium's
  single-scattering albedo is inverted from the albedo map, so the multiply scattered light
  keeps the skin's colour while red bleeds furthest;
- interreflection and occlusion: every path bounces on the head and is shadowed by it, under
  the whole environment map rather than median-cut lights;
- eyes under a smooth clear coat (IOR 1.376), which mirror the environment.

Hair is the skin's diffuse layer, not an anisotropic fibre model. Images are unbiased Monte
Carlo estimates: `samples_per_pixel` sets their noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.rasterizer import rasterize
from uravatar.render.latlong import sample_latlong
from uravatar.synth.render_gt import Background, RenderResult, SceneMesh, pixel_ray_directions
from uravatar.synth.textures import MaterialMaps

# barycentric coordinates of the surface samples whose albedo colours the skin's medium
SURFACE_SAMPLES = np.array(
    [[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]]
)
CORNEA_IOR = 1.376


@dataclass(frozen=True)
class PathTracedSettings:
    """Path tracer settings.

    Fields:
        samples_per_pixel: Monte Carlo samples per pixel (noise falls as 1/sqrt).
        max_depth: longest path, in scattering events (subsurface paths need dozens).
        mean_free_path_mm: mean free path of the skin medium in millimetres (one for all
            channels: red still travels furthest, by its higher albedo; a chromatic extinction
            makes the tracer's heterogeneous medium an order of magnitude slower).
        boundary_transmission: fraction of light that crosses the skin boundary where the
            scatter map is 1 (the rest meets its diffuse + specular surface).
        medium_voxel_mm: voxel side of the skin medium's albedo grid, in millimetres.
        environment_height: rows of the lat-long map handed to the tracer (its columns are twice
            that); the environment's own resolution is resampled to it.
        eye_supersample: supersampling of the rasterized eye-coverage mask.
        seed: sampler seed, so a rerun gives the same image.
    """

    samples_per_pixel: int = 64
    max_depth: int = 32
    mean_free_path_mm: float = 2.0
    boundary_transmission: float = 0.8
    medium_voxel_mm: float = 3.0
    environment_height: int = 64
    eye_supersample: int = 2
    seed: int = 0


@dataclass
class TracedFrame:
    """One frame's scene for the tracer (everything but the sensor) and its posed mesh."""

    mesh: SceneMesh
    scene_dict: dict


@lru_cache(maxsize=1)
def _mitsuba_module():
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    return mi


def _mitsuba():
    """Mitsuba in its CPU variant, its thread pool sized as torch's (the step's --threads and
    the suite's cap), so a one-thread step does not take every core."""
    import drjit as dr

    mi = _mitsuba_module()
    if dr.thread_count() != torch.get_num_threads():
        dr.set_thread_count(torch.get_num_threads())
    return mi


def mitsuba_environment(env: np.ndarray, height: int) -> np.ndarray:
    """Our lat-long map (render/latlong.py) resampled onto Mitsuba's envmap grid: its rows
    span the polar angle corner to corner (row r at θ = π r / (H − 1)) and its columns run the
    azimuth the other way round (column c at (φ + π) / 2π = 1 − (c + ½) / W); measured by
    tests/test_path_traced.py against the emitter itself."""
    width = 2 * height
    theta = np.pi * np.arange(height) / (height - 1)
    phi = 2.0 * np.pi * (1.0 - (np.arange(width) + 0.5) / width) - np.pi
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.stack([np.sin(tt) * np.sin(pp), np.cos(tt), np.sin(tt) * np.cos(pp)], -1)
    return np.ascontiguousarray(sample_latlong(env, dirs), dtype=np.float32)


def _texel_albedo(albedo: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[N, 3] albedo at texture coordinates `uv` [N, 2] (v up, as the rasterized renderer's
    grid_sample reads them), nearest texel."""
    size = albedo.shape[0]
    col = np.clip((uv[:, 0] * size).astype(int), 0, size - 1)
    row = np.clip((uv[:, 1] * size).astype(int), 0, size - 1)
    return np.clip(albedo[row, col], 0.0, 1.0)


def _bitmap_texture(mi, image: np.ndarray, raw: bool) -> dict:
    data = np.ascontiguousarray(image, dtype=np.float32)
    return {"type": "bitmap", "bitmap": mi.Bitmap(data), "raw": raw, "filter_type": "bilinear"}


def _mesh(
    mi,
    name: str,
    mesh: SceneMesh,
    face_index: np.ndarray,
    normals: np.ndarray,
    bsdf: dict,
    interior: dict | None = None,
):
    """A Mitsuba triangle mesh of the faces `face_index` of `mesh`, with `interior` as the
    medium inside it (a mesh's media can only be set through its constructor's properties)."""
    faces = mesh.faces[face_index]
    used, compact = np.unique(faces.ravel(), return_inverse=True)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if interior is not None:
        props["interior"] = mi.load_dict(interior)
    shape = mi.Mesh(
        name,
        len(used),
        len(faces),
        props=props,
        has_vertex_normals=True,
        has_vertex_texcoords=True,
    )
    params = mi.traverse(shape)
    params["vertex_positions"] = mesh.vertices[used].astype(np.float32).ravel()
    params["vertex_normals"] = normals[used].astype(np.float32).ravel()
    params["vertex_texcoords"] = mesh.uv[used].astype(np.float32).ravel()
    params["faces"] = compact.astype(np.uint32)
    params.update()
    return shape


# The diffuse reflectance of a thick slab of the skin medium (index-matched boundary,
# isotropic scattering) under a uniform white sky, against its single-scattering albedo:
# measured with this renderer (`measure_slab_reflectance`, 256 samples per pixel, paths up to
# 1024 events; tests/test_path_traced.py re-measures three points). Published fits (e.g.
# Christensen & Burley 2015) are for other boundary conditions and come out 25 % too bright.
SLAB_SINGLE_SCATTERING_ALBEDO = (0.0, 0.3, 0.6, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.998, 0.999)
SLAB_REFLECTANCE = (0.0, 0.0453, 0.1232, 0.2307, 0.3378, 0.4403, 0.5548, 0.6230, 0.6766, 0.7252, 0.7484)


def single_scattering_albedo(diffuse_albedo: np.ndarray) -> np.ndarray:
    """The single-scattering albedo whose thick medium reflects `diffuse_albedo` by multiple
    scattering (the inverse of the measured slab table), so the skin keeps its albedo map's
    colour; albedos above the table's top (0.75) get its top."""
    a = np.asarray(diffuse_albedo, np.float64)
    return np.interp(a, SLAB_REFLECTANCE, SLAB_SINGLE_SCATTERING_ALBEDO)


def _cube(size: float) -> SceneMesh:
    """A closed cube of side `size` centred at the origin, outward-facing triangles."""
    corners = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    v = np.array(corners, np.float64) * size / 2
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int64)
    return SceneMesh(v, faces, np.full((8, 2), 0.5), np.zeros(len(faces), np.int64), np.arange(8))


def measure_slab_reflectance(
    single_scattering_albedos: list[float], settings: PathTracedSettings, size: float = 0.2
) -> list[float]:
    """Radiance seen straight at the face of a cube of the skin medium (null boundary, a side
    of a hundred mean free paths: semi-infinite to the random walk) under a uniform sky of 1,
    which is the slab's diffuse reflectance (the SLAB_* table)."""
    mi = _mitsuba()
    cube = _cube(size)
    camera = PinholeCamera.look_at(
        [0.0, 0.0, 2.5 * size], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 14.4, 14.4, 7.5, 7.5, 16, 16
    )
    out = []
    for albedo in single_scattering_albedos:
        medium = {
            "type": "homogeneous",
            "sigma_t": 1.0,
            "scale": 1000.0 / settings.mean_free_path_mm,
            "albedo": float(albedo),
        }
        skin = _mesh(
            mi, "slab", cube, np.arange(len(cube.faces)), cube.vertex_normals(), {"type": "null"}, medium
        )
        scene_dict = {
            "type": "scene",
            "integrator": {"type": "volpath", "max_depth": settings.max_depth, "hide_emitters": True},
            "environment": {"type": "constant", "radiance": 1.0},
            "skin": skin,
        }
        scene = _scene_with_sensor(mi, scene_dict, camera, settings)
        image = np.array(mi.render(scene, seed=settings.seed, spp=settings.samples_per_pixel))
        out.append(float(image[4:12, 4:12, :3].mean()))
    return out


class PathTracedRenderer:
    """Renders SceneMesh + MaterialMaps under an environment map for PinholeCamera views:
    `frame = renderer.light(mesh, env)` once per frame, then `renderer.render(frame, cam)` per
    view (the same calls as GroundTruthRenderer, with the environment in place of its lights).

    Skin is a partly present surface over a scattering interior: where the scatter map is high,
    most light crosses the boundary into the medium (a null boundary, so next-event estimation
    reaches the medium through it and the image converges under small bright lights), random-
    walks there and leaves elsewhere; the rest meets a two-sided diffuse + GGX layer."""

    def __init__(self, maps: MaterialMaps, settings: PathTracedSettings):
        self.settings = settings
        self.maps = maps
        mi = _mitsuba()
        albedo = np.clip(maps.albedo, 0.0, 1.0)
        # F0 = ((n − 1) / (n + 1))²; the principled BSDF's specular is F0 / 0.08.
        specular = float(np.clip(np.mean(maps.specular) / 0.08, 0.0, 1.0))
        surface = {
            "type": "principled",
            "base_color": _bitmap_texture(mi, albedo, raw=False),
            "roughness": _bitmap_texture(mi, np.clip(maps.roughness, 0.05, 1.0)[..., None], raw=True),
            "specular": specular,
        }
        opacity = 1.0 - settings.boundary_transmission * np.clip(maps.scatter, 0.0, 1.0)
        self._skin_bsdf = {
            "type": "mask",
            "opacity": _bitmap_texture(mi, opacity[..., None], raw=True),
            # seen from inside, the layer sends light back into the medium without loss (as
            # total internal reflection does), so the medium's albedo alone sets the colour
            "bsdf": {"type": "twosided", "front": surface, "back": {"type": "diffuse", "reflectance": 1.0}},
        }
        self._eye_bsdf = {
            "type": "plastic",
            "diffuse_reflectance": _bitmap_texture(mi, np.clip(maps.eye_albedo, 0.0, 1.0), raw=False),
            "int_ior": CORNEA_IOR,
        }

    def _medium(self, mesh: SceneMesh, skin_faces: np.ndarray) -> dict:
        """A medium of constant extinction whose albedo at each point is the single-scattering
        albedo of the nearest skin surface sample's albedo (four samples per face, so texture
        detail finer than the vertices survives; a voxel grid over the skin's box)."""
        mi = _mitsuba()
        s = self.settings
        corners = mesh.faces[skin_faces]
        points = np.einsum("sk,fkc->fsc", SURFACE_SAMPLES, mesh.vertices[corners]).reshape(-1, 3)
        uv = np.einsum("sk,fkc->fsc", SURFACE_SAMPLES, mesh.uv[corners]).reshape(-1, 2)
        texel = _texel_albedo(self.maps.albedo, uv)
        low, high = points.min(0) - 1e-3, points.max(0) + 1e-3
        counts = np.maximum(np.ceil((high - low) / (s.medium_voxel_mm / 1000.0)).astype(int), 2)
        axes = [np.linspace(low[k], high[k], counts[k]) for k in range(3)]
        zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        # voxels deeper than a few diffusion lengths are seldom reached: the skin's median albedo
        # there (and an unbounded nearest-point search through them costs seconds)
        _, nearest = cKDTree(points).query(
            np.stack([xx, yy, zz], -1).reshape(-1, 3), distance_upper_bound=0.02
        )
        colour = np.vstack([texel, np.median(texel, axis=0, keepdims=True)])
        grid = single_scattering_albedo(colour[nearest]).reshape(*zz.shape, 3).astype(np.float32)
        extinction = np.ones((2, 2, 2, 1), np.float32)
        to_world = mi.ScalarTransform4f().translate(low.tolist()).scale((high - low).tolist())
        return {
            "type": "heterogeneous",
            # the extinction is a grid too (of one value): the medium's bounds are its grid's
            "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(extinction), "to_world": to_world},
            "scale": 1000.0 / s.mean_free_path_mm,
            "albedo": {"type": "gridvolume", "grid": mi.VolumeGrid(grid), "to_world": to_world},
        }

    def light(self, mesh: SceneMesh, env: np.ndarray) -> TracedFrame:
        """The frame's scene: the posed mesh (skin with its scattering interior, eyes) under
        the environment map `env` [H, W, 3] (our lat-long convention, linear radiance)."""
        mi = _mitsuba()
        normals = mesh.vertex_normals()
        skin = np.nonzero(mesh.face_material == 0)[0]
        eyes = np.nonzero(mesh.face_material == 1)[0]
        medium = self._medium(mesh, skin)
        scene_dict = {
            "type": "scene",
            "integrator": {
                "type": "volpath",
                "max_depth": self.settings.max_depth,
                "rr_depth": self.settings.max_depth // 2,
                # the environment seen directly is the caller's background; hidden, alpha is
                # the head's coverage
                "hide_emitters": True,
            },
            "environment": {
                "type": "envmap",
                "bitmap": mi.Bitmap(mitsuba_environment(env, self.settings.environment_height)),
            },
            "skin": _mesh(mi, "skin", mesh, skin, normals, self._skin_bsdf, medium),
        }
        if len(eyes):
            scene_dict["eyes"] = _mesh(mi, "eyes", mesh, eyes, normals, self._eye_bsdf)
        return TracedFrame(mesh, scene_dict)

    def render(
        self, frame: TracedFrame, camera: PinholeCamera, background: Background | None = None
    ) -> RenderResult:
        mi = _mitsuba()
        s = self.settings
        scene = _scene_with_sensor(mi, frame.scene_dict, camera, s)
        image = np.array(mi.render(scene, seed=s.seed, spp=s.samples_per_pixel), dtype=np.float32)
        rgb, alpha = image[..., :3], np.clip(image[..., 3], 0.0, 1.0)
        if background is not None:
            cam = camera.to(torch.float64)
            rays = pixel_ray_directions(cam).reshape(-1, 3)
            bg = background(cam.center.numpy(), rays.numpy()).reshape(rgb.shape)
            rgb = rgb + (1.0 - alpha[..., None]) * bg.astype(np.float32)
        eye_alpha = _eye_coverage(frame.mesh, camera, s.eye_supersample)
        return RenderResult(rgb.astype(np.float32), alpha.astype(np.float32), eye_alpha)


def _scene_with_sensor(mi, scene_dict: dict, camera: PinholeCamera, settings: PathTracedSettings):
    """The frame's scene seen by `camera`: Mitsuba's perspective sensor placed at the camera
    centre, looking down its +z with its −y up, field of view and principal point from K
    (OpenCV pixel centres at integers, Mitsuba's film centre at W/2 in corner coordinates, its
    offset positive toward −u; checked by tests/test_path_traced.py)."""
    K = camera.K.double().numpy()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(fx - fy) > 1e-6 * fx:
        raise ValueError(f"the path tracer needs square pixels, got fx {fx:.3f} and fy {fy:.3f}")
    R = camera.R.double().numpy()
    centre = camera.center.double().numpy()
    forward, down = R[2], R[1]
    sensor = {
        "type": "perspective",
        "fov_axis": "x",
        "fov": float(np.degrees(2.0 * np.arctan(camera.width / (2.0 * fx)))),
        "principal_point_offset_x": float((camera.width / 2.0 - cx - 0.5) / camera.width),
        "principal_point_offset_y": float((camera.height / 2.0 - cy - 0.5) / camera.height),
        "near_clip": 0.01,
        "far_clip": 100.0,
        "to_world": mi.ScalarTransform4f().look_at(
            origin=centre.tolist(), target=(centre + forward).tolist(), up=(-down).tolist()
        ),
        "film": {
            "type": "hdrfilm",
            "width": camera.width,
            "height": camera.height,
            "pixel_format": "rgba",
            "rfilter": {"type": "box"},
        },
        "sampler": {"type": "independent", "sample_count": settings.samples_per_pixel},
    }
    return mi.load_dict({**scene_dict, "sensor": sensor})


def _eye_coverage(mesh: SceneMesh, camera: PinholeCamera, supersample: int) -> np.ndarray:
    """[H, W] fraction of each pixel that the eyeballs cover (rasterized, box-filtered)."""
    cam = camera.scaled(float(supersample)).to(torch.float32)
    with torch.no_grad():
        frag = rasterize(
            torch.as_tensor(mesh.vertices, dtype=torch.float32), torch.as_tensor(mesh.faces), cam
        )
        tri = frag.triangle_id
        material = torch.as_tensor(mesh.face_material, dtype=torch.long)
        eye = torch.zeros_like(tri, dtype=torch.float32)
        hit = tri >= 0
        eye[hit] = (material[tri[hit]] == 1).float()
        pooled = F.avg_pool2d(eye[None, None], supersample)[0, 0]
    return pooled.numpy().astype(np.float32)


__all__ = [
    "PathTracedRenderer",
    "PathTracedSettings",
    "measure_slab_reflectance",
    "mitsuba_environment",
    "single_scattering_albedo",
]

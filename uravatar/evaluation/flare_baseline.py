"""A FLARE-style relightable mesh avatar (Bharadwaj et al. 2023, as URAvatar Sec. 4 describes
it): a mesh, a Lambertian diffuse + Cook-Torrance specular BRDF, environment light, first bounce
only — no shadows, no learned radiance transfer.

Geometry is the tracked mesh (04_mesh_track; for relighting, the evaluated frame's mesh); what
is fitted to the phone frames is the appearance and the scan's environment:

- diffuse albedo: a texture in the prior's UV layout (the template grid's UVs with the face
  stretched, ``uravatar.geometry.prior_layout``: the same texels on the face as our Gaussians),
  parameterised as a sum of a 1/16-, 1/4- and full-resolution level (coarse levels fill texels
  few frames see);
- specular: GGX normal distribution (α = roughness²), Smith–Schlick masking (k = α/2) and Schlick
  Fresnel with a global roughness and a global specular reflectance F0;
- environment: N distant lights (07_light_init's directions and initial intensities), the same
  lights shading diffuse (ρ/π Σ_k I_k max(0, n·l_k)) and specular (Σ_k f_s I_k n·l_k).

Fitting: Adam on the face-region L1 between render and capture over random pixel batches of the
neutral-orbit frames, plus a small total-variation term on the texture; intensities and albedo
are projected to ≥ 0 after each step. Relighting replaces the lights by a new environment
reduced to the same directions (``envmap_to_lights``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from uravatar.appearance.screen import screen_geometry, vertex_normals
from uravatar.geometry.camera import PinholeCamera
from uravatar.model.losses import total_variation
from uravatar.render.lighting import DistantLights

CHUNK = 4096  # pixels shaded at once in full-image renders (× N lights temporaries)


@dataclass(frozen=True)
class FlareSettings:
    """Fit settings (the defaults were tuned on the tiny demo: the training L1 levels off)."""

    texture_size: int = 128
    iterations: int = 600
    batch_pixels: int = 8192
    lr_texture: float = 0.005
    lr_lights: float = 0.01  # × the mean initial intensity
    lr_brdf: float = 0.02
    tv_weight: float = 0.02
    roughness_init: float = 0.45
    f0_init: float = 0.04
    albedo_init: float = 0.4
    seed: int = 0
    levels: tuple[int, ...] = field(default=(16, 4, 1))  # texture resolution divisors


@dataclass
class PixelSet:
    """Shading inputs of a set of pixels (body frame): uv [P, 2] in [0, 1], normal [P, 3], view
    [P, 3] (unit, toward the camera); target [P, 3] (training) and flat pixel index [P] with the
    image size, so a render can be put back."""

    uv: Tensor
    normal: Tensor
    view: Tensor
    index: Tensor
    height: int
    width: int
    target: Tensor | None = None

    @staticmethod
    def concat(sets: list[PixelSet]) -> PixelSet:
        cat = lambda name: torch.cat([getattr(s, name) for s in sets])  # noqa: E731
        target = cat("target") if all(s.target is not None for s in sets) else None
        return PixelSet(
            cat("uv"), cat("normal"), cat("view"), cat("index"), sets[0].height, sets[0].width, target
        )


def mesh_pixels(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    camera: PinholeCamera,
    mask: np.ndarray | None = None,
    weld: np.ndarray | None = None,
    image: np.ndarray | None = None,
) -> PixelSet:
    """The pixels of ``camera`` that the mesh covers (∩ ``mask`` [H, W] when given): their UV,
    normal and view direction (``uravatar.appearance.screen.screen_geometry``)."""
    weld = None if weld is None else np.asarray(weld)[: len(vertices)]
    geometry = screen_geometry(vertices, faces, camera, vertex_normals(vertices, faces, weld))
    covered = geometry.triangle >= 0
    if mask is not None:
        covered &= np.asarray(mask, bool)
    corners = np.asarray(faces)[geometry.triangle[covered]]
    pixel_uv = np.einsum("pk,pkc->pc", geometry.barycentrics[covered], np.asarray(uv, np.float64)[corners])
    view = camera.center.numpy()[None] - geometry.position[covered]
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-20)
    f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    target = None if image is None else f32(np.asarray(image)[covered][:, :3])
    return PixelSet(
        f32(pixel_uv),
        f32(geometry.normal[covered]),
        f32(view),
        torch.as_tensor(np.flatnonzero(covered.reshape(-1))),
        camera.height,
        camera.width,
        target,
    )


def cook_torrance(
    normal: Tensor, view: Tensor, light_dirs: Tensor, roughness: Tensor, f0: Tensor
) -> tuple[Tensor, Tensor]:
    """Per pixel and light [P, N]: n·l (clamped ≥ 0) and the specular BRDF × n·l,
    D F G / (4 n·v) (GGX, Smith–Schlick, Schlick Fresnel)."""
    cos_nl = normal @ light_dirs.T
    n_l = cos_nl.clamp_min(0.0)
    cos_nv = (normal * view).sum(-1, keepdim=True)
    n_v = cos_nv.clamp_min(1e-4)
    # h = (v + l) / |v + l|: n·h and v·h from dot products, no [P, N, 3] half vectors
    v_l = view @ light_dirs.T
    inv_len = torch.rsqrt((2.0 + 2.0 * v_l).clamp_min(1e-8))
    n_h = ((n_v + cos_nl) * inv_len).clamp_min(0.0)
    v_h = ((1.0 + v_l) * inv_len).clamp(0.0, 1.0)
    alpha2 = (roughness**2) ** 2
    D = alpha2 / (math.pi * (n_h**2 * (alpha2 - 1.0) + 1.0) ** 2)
    k = roughness**2 / 2.0
    G = (n_l / (n_l * (1.0 - k) + k)) * (n_v / (n_v * (1.0 - k) + k))
    Fr = f0 + (1.0 - f0) * (1.0 - v_h) ** 5
    return n_l, D * Fr * G / (4.0 * n_v) * ((n_l > 0) & (cos_nv > 0))


class FlareModel(torch.nn.Module):
    """Albedo texture (multi-level), global roughness and F0, N distant lights."""

    def __init__(
        self, light_directions: Tensor, light_intensities: Tensor, settings: FlareSettings = FlareSettings()
    ) -> None:
        super().__init__()
        self.settings = settings
        size = settings.texture_size
        self.levels = torch.nn.ParameterList()
        for d in settings.levels:
            init = settings.albedo_init if d == max(settings.levels) else 0.0
            self.levels.append(
                torch.nn.Parameter(torch.full((1, 3, max(size // d, 1), max(size // d, 1)), init))
            )
        self.register_buffer(
            "light_directions", F.normalize(torch.as_tensor(light_directions, dtype=torch.float32), dim=-1)
        )
        self.light_intensities = torch.nn.Parameter(
            torch.as_tensor(light_intensities, dtype=torch.float32).clone()
        )
        self.roughness_logit = torch.nn.Parameter(
            torch.tensor(math.log(settings.roughness_init / (1 - settings.roughness_init)))
        )
        self.f0_logit = torch.nn.Parameter(torch.tensor(math.log(settings.f0_init / (1 - settings.f0_init))))

    @property
    def roughness(self) -> Tensor:
        return 0.05 + 0.95 * torch.sigmoid(self.roughness_logit)

    @property
    def f0(self) -> Tensor:
        return torch.sigmoid(self.f0_logit)

    def albedo_texture(self) -> Tensor:
        """[1, 3, S, S] diffuse albedo (≥ 0)."""
        size = self.settings.texture_size
        total = sum(
            F.interpolate(level, size=(size, size), mode="bilinear", align_corners=False)
            if level.shape[-1] != size
            else level
            for level in self.levels
        )
        return total.clamp_min(0.0)

    def lights(self) -> DistantLights:
        return DistantLights(self.light_directions.detach(), self.light_intensities.detach().clamp_min(0.0))

    def shade(
        self, pixels: PixelSet, lights: DistantLights | None = None, texture: Tensor | None = None
    ) -> Tensor:
        """[P, 3] outgoing radiance of ``pixels`` (default: the fitted lights)."""
        texture = self.albedo_texture() if texture is None else texture
        directions = (
            self.light_directions
            if lights is None
            else torch.as_tensor(lights.directions, dtype=torch.float32)
        )
        intensities = (
            self.light_intensities.clamp_min(0.0)
            if lights is None
            else torch.as_tensor(lights.intensities, dtype=torch.float32)
        )
        grid = (pixels.uv * 2.0 - 1.0).view(1, 1, -1, 2)
        albedo = F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)[
            0, :, 0
        ].T  # [P, 3]
        n_l, spec = cook_torrance(pixels.normal, pixels.view, directions, self.roughness, self.f0)
        return albedo / math.pi * (n_l @ intensities) + spec @ intensities

    @torch.no_grad()
    def render(
        self, pixels: PixelSet, lights: DistantLights | None = None, background: float = 0.0
    ) -> np.ndarray:
        """[H, W, 3] image of ``pixels`` (``background`` elsewhere)."""
        texture = self.albedo_texture()
        out = torch.full((pixels.height * pixels.width, 3), float(background))
        for start in range(0, len(pixels.index), CHUNK):
            part = slice(start, start + CHUNK)
            sub = PixelSet(
                pixels.uv[part],
                pixels.normal[part],
                pixels.view[part],
                pixels.index[part],
                pixels.height,
                pixels.width,
            )
            out[pixels.index[part]] = self.shade(sub, lights, texture)
        return out.reshape(pixels.height, pixels.width, 3).numpy()


@dataclass
class FlareFit:
    model: FlareModel
    history: list[dict]
    l1_initial: float
    l1_final: float


def fit_flare(
    pixels: PixelSet,
    light_directions: Tensor,
    light_intensities: Tensor,
    settings: FlareSettings = FlareSettings(),
    log_every: int = 10,
) -> FlareFit:
    """Fit the model to the training pixels (``pixels.target`` set) by Adam on the L1."""
    if pixels.target is None:
        raise ValueError("training pixels need targets")
    model = FlareModel(light_directions, light_intensities, settings)
    scale = float(model.light_intensities.detach().clamp_min(0).mean()) or 1.0
    optimiser = torch.optim.Adam(
        [
            {"params": list(model.levels), "lr": settings.lr_texture},
            {"params": [model.light_intensities], "lr": settings.lr_lights * scale},
            {"params": [model.roughness_logit, model.f0_logit], "lr": settings.lr_brdf},
        ]
    )
    # cosine decay to 5 % (L1 gradients do not shrink near the optimum)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda k: 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * k / max(settings.iterations, 1)))
    )
    generator = torch.Generator().manual_seed(settings.seed)
    count = len(pixels.index)

    def full_l1() -> float:
        with torch.no_grad():
            total = 0.0
            for start in range(0, count, CHUNK):
                part = slice(start, start + CHUNK)
                sub = PixelSet(
                    pixels.uv[part],
                    pixels.normal[part],
                    pixels.view[part],
                    pixels.index[part],
                    pixels.height,
                    pixels.width,
                )
                total += float((model.shade(sub) - pixels.target[part]).abs().sum())
            return total / (count * 3)

    l1_initial = full_l1()
    history = []
    for step in range(settings.iterations):
        pick = torch.randint(0, count, (min(settings.batch_pixels, count),), generator=generator)
        batch = PixelSet(
            pixels.uv[pick],
            pixels.normal[pick],
            pixels.view[pick],
            pixels.index[pick],
            pixels.height,
            pixels.width,
        )
        texture = model.albedo_texture()
        l1 = (model.shade(batch, texture=texture) - pixels.target[pick]).abs().mean()
        loss = l1 + settings.tv_weight * total_variation(texture)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        with torch.no_grad():
            model.light_intensities.clamp_(min=0.0)
        if step % log_every == 0 or step == settings.iterations - 1:
            history.append(
                {
                    "step": step,
                    "l1": float(l1.detach()),
                    "loss": float(loss.detach()),
                    "roughness": float(model.roughness.detach()),
                    "f0": float(model.f0.detach()),
                }
            )
    return FlareFit(model, history, l1_initial, full_l1())


def settings_dict(settings: FlareSettings) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(settings).items()}


def load_flare(folder, stage: str = "evaluate", subject: str = "") -> FlareModel:
    """The fitted model of a baseline_fit folder (flare.pt, model.json, lights.npz)."""
    import json
    from pathlib import Path

    from uravatar.io.arrays import load_npz
    from uravatar.io.errors import StageInputError

    folder = Path(folder)
    try:
        description = json.loads((folder / "model.json").read_text())
        lights = load_npz(folder / "lights.npz")
        state = torch.load(folder / "flare.pt", map_location="cpu", weights_only=True)
        raw = description["settings"]
        settings = FlareSettings(**{**raw, "levels": tuple(raw["levels"])})
        model = FlareModel(
            torch.as_tensor(lights["directions"]), torch.as_tensor(lights["intensities"]), settings
        )
        model.load_state_dict(state)
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise StageInputError(
            stage,
            subject,
            f"{folder} holds no readable baseline fit ({type(exc).__name__}: {exc})",
            f"rerun baseline_fit (delete {folder})",
        ) from exc
    return model.eval()


def head_faces(template) -> np.ndarray:
    """The template faces among head vertices (the eyeballs are not part of the baseline)."""
    return template.faces[(template.faces < template.num_head_vertices).all(1)]


__all__ = [
    "FlareFit",
    "FlareModel",
    "FlareSettings",
    "PixelSet",
    "cook_torrance",
    "fit_flare",
    "head_faces",
    "load_flare",
    "mesh_pixels",
    "settings_dict",
]

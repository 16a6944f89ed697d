"""Files of the albedo, uv_unwrap and light_init stages (layouts in docs/appearance_stages.md).

Each writer puts one stage's arrays, EXR maps and PNG previews into a folder the step owns
(every file atomic; the step wraps the folder in ``atomic_directory`` and adds the manifest) and
returns the stage's headline figures for the manifest. Readers give the arrays back for the next
stage. Linear data goes to EXR (half for images, float32 for positions), previews to sRGB PNG.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from uravatar.appearance.albedo_settings import AlbedoEstimate
from uravatar.appearance.geometry_maps import position_preview
from uravatar.appearance.illumination import dominant_direction
from uravatar.appearance.light_init import comparison_image, lights_latlong, lights_sh
from uravatar.appearance.uv_atlas import UVAtlas, save_uv_atlas
from uravatar.appearance.uv_bake import UnwrapResult
from uravatar.geometry.prior_layout import PRIOR_LAYOUT
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet, read_exr, write_exr, write_png, write_preview_png
from uravatar.render.lighting import DistantLights

SH_CONVENTION = "real orthonormal SH of incident radiance, index l*l+l+m, Condon-Shortley phase, head frame (uravatar.render.sh)"
PREVIEW_FRAMES = 4
ALBEDO_PREVIEW_LEVEL = 0.4  # preview exposure: median foreground albedo shown at this linear value
LIGHTS_FILE = "lights_init.npz"


def _frame_names(count: int, frame_ids: np.ndarray | None) -> list[str]:
    ids = np.arange(count) if frame_ids is None else np.asarray(frame_ids)
    return [f"{int(k):05d}" for k in ids]


def write_albedo_stage(
    folder: str | Path,
    estimate: AlbedoEstimate,
    frames: np.ndarray | None = None,
    frame_ids: np.ndarray | None = None,
    per_frame: bool = True,
) -> dict:
    """05_albedo: per-frame de-lit albedo and shading, SH lighting, vertex albedo, previews.

    Args:
        folder: the stage folder.
        estimate: ``estimate_albedo`` result.
        frames: [K, H, W, 3] the input frames, for the preview sheet (optional).
        frame_ids: [K] output indices of the frames (file names); default 0..K-1.
        per_frame: also write albedo/, shading/ EXRs and vertex_albedo.npz (a caller that bakes
            T_mean itself keeps only lighting.npz and the preview sheet).
    """
    folder = Path(folder)
    names = _frame_names(len(estimate.screen_albedo), frame_ids)
    for k, name in enumerate(names if per_frame else []):
        rgba = np.concatenate([estimate.screen_albedo[k], estimate.confidence[k][..., None]], axis=-1)
        write_exr(folder / "albedo" / f"{name}.exr", rgba)
        write_exr(folder / "shading" / f"{name}.exr", estimate.shading[k])
    save_npz(
        folder / "lighting.npz",
        sh=estimate.sh,
        shared_sh=estimate.shared_sh,
        degree=np.array(estimate.degree),
        frame=np.asarray([int(n) for n in names]),
        convention=np.array(SH_CONVENTION),
    )
    if per_frame:
        save_npz(
            folder / "vertex_albedo.npz",
            albedo=estimate.vertex_albedo.astype(np.float32),
            observed=estimate.vertex_observed,
        )
    picks = np.unique(np.linspace(0, len(names) - 1, min(PREVIEW_FRAMES, len(names))).round().astype(int))
    fg = estimate.foreground
    level = float(np.median(estimate.screen_albedo[fg].mean(-1))) if fg.any() else 1.0
    shade_level = float(np.median(estimate.shading[fg].mean(-1))) if fg.any() else 1.0
    tiles, labels = [], []
    for k in picks:
        if frames is not None:
            tiles.append(linear_to_srgb_uint8(np.asarray(frames[k], np.float32)))
            labels.append(f"frame {names[k]}")
        tiles.append(
            linear_to_srgb_uint8(estimate.screen_albedo[k] * (ALBEDO_PREVIEW_LEVEL / max(level, 1e-8)))
        )
        tiles.append(
            linear_to_srgb_uint8(estimate.shading[k] * (ALBEDO_PREVIEW_LEVEL / max(shade_level, 1e-8)))
        )
        tiles.append(np.round(estimate.confidence[k] * 255).astype(np.uint8))
        labels += ["albedo", "shading", "confidence"]
    write_png(folder / "albedo_sheet.png", contact_sheet(tiles, 4 if frames is not None else 3, labels))
    figures = {k: v for k, v in estimate.figures.items() if k != "history"}
    figures["frames"] = len(names)
    figures["sh_degree"] = estimate.degree
    figures["dominant_direction"] = dominant_direction(estimate.shared_sh).tolist()
    return figures


def read_albedo_stage(folder: str | Path) -> dict:
    """Arrays of a 05_albedo folder: ``albedo [K,H,W,3]``, ``confidence [K,H,W]``, ``sh``,
    ``shared_sh``, ``degree``, ``frame``."""
    folder = Path(folder)
    light = load_npz(folder / "lighting.npz")
    names = [f"{int(k):05d}" for k in light["frame"]]
    rgba = np.stack([read_exr(folder / "albedo" / f"{n}.exr") for n in names])
    return {
        "albedo": rgba[..., :3],
        "confidence": rgba[..., 3],
        "sh": light["sh"],
        "shared_sh": light["shared_sh"],
        "degree": int(light["degree"]),
        "frame": light["frame"],
    }


# The UV maps 06_uv (and the studio's s02_uv) always write; delta_g.png only when ΔG has frames.
UV_MAP_FILES = (
    "t_mean.exr",
    "t_mean.png",
    "coverage.png",
    "weight.exr",
    "face_region.png",
    "g_mean.exr",
    "g_mean.png",
    "delta_g.npz",
    "delta_g.png",
)


def write_uv_stage(
    folder: str | Path,
    t_mean: UnwrapResult,
    g_mean: np.ndarray,
    delta_g: np.ndarray,
    face_texels: np.ndarray,
    chart_texels: np.ndarray,
    atlas: UVAtlas | None = None,
    frame_ids: np.ndarray | None = None,
    layout: str | None = None,
) -> dict:
    """06_uv: T_mean, coverage, G_mean, ΔG and the face region in the atlas.

    Args:
        folder: the stage folder.
        t_mean: ``unwrap_frames`` of the de-lit albedo.
        g_mean: [S, S, 3] mean position map; delta_g: [K, S, S, 3] per-frame offsets.
        face_texels: [S, S] bool face region; chart_texels: [S, S] bool texels inside charts.
        atlas: the atlas the maps use (a copy is stored, with its key), optional.
        frame_ids: [K] output indices of the ΔG frames.
        layout: the prior layout's name (``uravatar.geometry.prior_layout``) when the maps are in
            it, recorded in delta_g.npz.
    """
    folder = Path(folder)
    write_exr(folder / "t_mean.exr", t_mean.texture.astype(np.float32))
    write_preview_png(folder / "t_mean.png", t_mean.texture.astype(np.float32))
    write_png(folder / "coverage.png", (t_mean.coverage * 255).astype(np.uint8))
    write_exr(folder / "weight.exr", t_mean.weight.astype(np.float32), half=False)
    write_png(folder / "face_region.png", (face_texels * 255).astype(np.uint8))
    write_exr(folder / "g_mean.exr", g_mean.astype(np.float32), half=False)
    write_png(folder / "g_mean.png", linear_to_srgb_uint8(position_preview(g_mean, chart_texels)))
    ids = np.arange(len(delta_g)) if frame_ids is None else np.asarray(frame_ids)
    tag = {} if layout is None else {"layout": np.array(layout)}
    save_npz(folder / "delta_g.npz", delta_g=delta_g.astype(np.float16), frame=ids, **tag)
    if len(delta_g):
        write_png(
            folder / "delta_g.png", delta_g_preview(delta_g, chart_texels, _frame_names(len(delta_g), ids))
        )
    if atlas is not None:
        save_uv_atlas(folder / "atlas.npz", atlas)
    face = face_texels.sum()
    return {
        "uv_size": int(t_mean.texture.shape[0]),
        "coverage_face": float((t_mean.coverage & face_texels).sum() / max(face, 1)),
        "coverage_charts": float((t_mean.coverage & chart_texels).sum() / max(chart_texels.sum(), 1)),
        "delta_g_max_m": float(np.abs(delta_g).max()) if delta_g.size else 0.0,
        "atlas_key": atlas.key if atlas is not None else None,
    }


def write_prior_maps(
    folder: str | Path, t_mean: UnwrapResult, g_mean: np.ndarray, delta_g: np.ndarray, frame_ids: np.ndarray
) -> None:
    """T_mean, G_mean and ΔG in the prior's UV layout: t_mean.exr/png, g_mean.exr, delta_g.npz
    (``delta_g [K, S, S, 3]`` float16, ``frame [K]``), the files prior_train's studio_uv writes."""
    folder = Path(folder)
    write_exr(folder / "t_mean.exr", t_mean.texture.astype(np.float32))
    write_preview_png(folder / "t_mean.png", t_mean.texture.astype(np.float32))
    write_exr(folder / "g_mean.exr", g_mean.astype(np.float32), half=False)
    save_npz(
        folder / "delta_g.npz",
        delta_g=delta_g.astype(np.float16),
        frame=np.asarray(frame_ids),
        layout=np.array(PRIOR_LAYOUT.name),
    )


def delta_g_preview(
    delta_g: np.ndarray, chart_texels: np.ndarray, names: list[str], count: int = PREVIEW_FRAMES
) -> np.ndarray:
    """uint8 sheet of |ΔG| of the ``count`` frames that move most (in frame order), one colour
    scale (inferno, 0 to the largest shown offset) for all tiles; black between charts."""
    magnitude = np.linalg.norm(np.asarray(delta_g, np.float32), axis=-1)  # [K, S, S] metres
    peak = magnitude.reshape(len(magnitude), -1).max(1)
    picks = np.sort(np.argsort(-peak, kind="stable")[: min(count, len(magnitude))])
    scale = max(float(peak[picks].max()), 1e-9)
    tiles, labels = [], []
    for k in picks:
        grey = np.round(np.clip(magnitude[k] / scale, 0.0, 1.0) * 255).astype(np.uint8)
        colour = cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
        tiles.append(np.where(chart_texels[..., None], colour, 0).astype(np.uint8))
        labels.append(f"dG {names[k]}: max {1000 * peak[k]:.1f} mm")
    return contact_sheet(tiles, len(tiles), labels)


def write_light_init_stage(
    folder: str | Path,
    lights: DistantLights,
    source_sh: np.ndarray,
    reference_env: np.ndarray | None = None,
    preview_height: int = 64,
    reference_label: str = "ground truth",
) -> dict:
    """07_light_init: the N distant lights, their lat-long map and a comparison preview.

    Args:
        folder: the stage folder.
        lights: ``sh_to_lights`` result.
        source_sh: [C, 3] the SH they were fitted to.
        reference_env: [H, 2H, 3] a reference environment in the head frame (evaluation only;
            steps never read ground truth), shown beside the lights when given.
        preview_height: rows of the lat-long EXR.
        reference_label: what the reference is, written on its tiles (the light_init step shows
            the capture environment the operator knows, not ground truth).
    """
    folder = Path(folder)
    directions = lights.directions.detach().cpu().numpy()
    intensities = lights.intensities.detach().cpu().numpy()
    save_npz(
        folder / LIGHTS_FILE,
        directions=directions,
        intensities=intensities,
        source_sh=np.asarray(source_sh),
        convention=np.array(SH_CONVENTION),
    )
    env = lights_latlong(lights, preview_height)
    write_exr(folder / "lights.exr", env, half=False)
    write_png(
        folder / "comparison.png",
        comparison_image(env, reference_env, labels=("light init", reference_label)),
    )
    sh = lights_sh(lights, 2)
    return {
        "lights": int(directions.shape[0]),
        "total_intensity": intensities.sum(0).tolist(),
        "active_lights": int((intensities.sum(1) > 1e-6 * max(intensities.sum(1).max(), 1e-30)).sum()),
        "dominant_direction": dominant_direction(sh).tolist(),
    }


def read_lights(folder: str | Path) -> DistantLights:
    """The lights of a 07_light_init folder (float64)."""
    z = load_npz(Path(folder) / LIGHTS_FILE)
    return DistantLights(torch.from_numpy(z["directions"]), torch.from_numpy(z["intensities"]))

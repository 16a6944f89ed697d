"""Figures of the mesh tracker a person can check: the tracked mesh over frames, loss curves."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch

from uravatar.appearance.screen import vertex_normals
from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.rasterizer import rasterize_screen
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet, write_png
from uravatar.tracking.fitting import TrackingResult
from uravatar.tracking.inputs import MeshTrackInputs
from uravatar.tracking.losses import project
from uravatar.tracking.report import camera_vertices, projected_landmarks


def overlay_frame(
    frame_linear: np.ndarray,
    vertices_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    observed: np.ndarray | None = None,
    projected: np.ndarray | None = None,
) -> np.ndarray:
    """The frame (sRGB) with the mesh shaded by n·v blended over it; observed landmarks green,
    the mesh's landmarks red. Returns uint8 [H, W, 3]."""
    h, w = frame_linear.shape[:2]
    v = torch.as_tensor(vertices_cam, dtype=torch.float32)
    pixels = project(v[None], torch.as_tensor(K, dtype=torch.float32)[None])[0]
    fragments = rasterize_screen(pixels, v[:, 2], torch.as_tensor(faces), h, w)
    normals = vertex_normals(vertices_cam, faces)
    tri = fragments.triangle_id.numpy()
    covered = tri >= 0
    bary = fragments.barycentrics.numpy()
    n = (normals[faces[tri.clip(0)]] * bary[..., None]).sum(2)
    shade = np.clip(-(n[..., 2]), 0.0, 1.0) * 0.8 + 0.2
    image = linear_to_srgb_uint8(frame_linear).astype(np.float32)
    mesh = np.stack([shade * 200, shade * 215, shade * 255], -1)
    image[covered] = 0.45 * image[covered] + 0.55 * mesh[covered]
    image = np.clip(image, 0, 255).astype(np.uint8)
    for points, colour in ((observed, (40, 220, 40)), (projected, (230, 40, 40))):
        if points is None:
            continue
        for x, y in points:
            if np.isfinite(x) and np.isfinite(y):
                cv2.circle(image, (int(round(x)), int(round(y))), 1, colour, -1, lineType=cv2.LINE_AA)
    return image


def write_overlays(
    path: Path,
    frames: np.ndarray,
    vertices_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    observed: np.ndarray,
    projected: np.ndarray,
    labels: list[str],
    tiles: int = 12,
    tracked: np.ndarray | None = None,
) -> list[int]:
    """A contact sheet of up to ``tiles`` frames spread over the capture; returns their indices.
    Frames not ``tracked`` [K] (no face, no pose) show the bare frame, labelled so: the mesh
    held there is nobody's fit."""
    picks = np.unique(np.linspace(0, len(frames) - 1, min(tiles, len(frames))).round().astype(int)).tolist()
    fitted = np.ones(len(frames), bool) if tracked is None else np.asarray(tracked, bool)
    images = [
        overlay_frame(frames[k], vertices_cam[k], faces, K[k], observed[k], projected[k])
        if fitted[k]
        else linear_to_srgb_uint8(frames[k])
        for k in picks
    ]
    names = [labels[k] if fitted[k] else f"{labels[k]} not tracked" for k in picks]
    write_png(path, contact_sheet(images, columns=min(6, len(images)), labels=names))
    return picks


def plot_losses(path: Path, history: list[dict], subject: str) -> None:
    """Loss terms over the steps of every stage (log scale), stage boundaries marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({k for h in history for k in h if k not in ("stage", "step")})
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    x = np.arange(len(history))
    for name in names:
        y = np.array([h.get(name, np.nan) for h in history], float)
        if np.isfinite(y).any():
            ax.plot(x, np.where(y > 0, y, np.nan), label=name, lw=1.8 if name == "total" else 1.0)
    stages = [h["stage"] for h in history]
    for i in range(1, len(stages)):
        if stages[i] != stages[i - 1]:
            ax.axvline(i, color="k", ls=":", lw=0.8)
            ax.text(i, ax.get_ylim()[1] if ax.get_yscale() == "linear" else 1, stages[i], fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("step (rigid → identity → expression)")
    ax.set_title(f"{subject}: mesh tracking losses")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_tracking_figures(
    folder: Path,
    result: TrackingResult,
    template: HeadTemplate,
    inputs: MeshTrackInputs,
    labels: list[str],
    subject: str,
    losses: bool = True,
) -> list[int]:
    """overlay.png (the tracked mesh and landmarks on frames spread over the capture) and, with
    ``losses``, loss.png and loss.csv; returns the overlay's frame indices."""
    picks = write_overlays(
        folder / "overlay.png",
        inputs.frames,
        camera_vertices(result),
        template.faces,
        inputs.K,
        inputs.points[:, :68],
        projected_landmarks(result, template, inputs),
        labels,
        tracked=inputs.usable,
    )
    if losses:
        plot_losses(folder / "loss.png", result.history, subject)
        pd.DataFrame(result.history).to_csv(folder / "loss.csv", index=False, float_format="%.6g")
    return picks

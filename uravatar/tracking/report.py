"""Measures of a tracking result against its own inputs (never ground truth): landmark
reprojection against the observed landmarks, silhouette IoU against the masks, offset sizes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.rasterizer import rasterize_screen
from uravatar.io.arrays import save_npz
from uravatar.tracking.fitting import TrackingResult
from uravatar.tracking.inputs import MeshTrackInputs
from uravatar.tracking.losses import project


def save_tracking(path: Path, result: TrackingResult, template: HeadTemplate, inputs: MeshTrackInputs, **extra: np.ndarray) -> None:
    """tracking.npz, the 04_mesh_track contract (docs/phone_stages.md); ``extra`` arrays are
    stored beside it (studio_track adds frame_of / view_of)."""
    save_npz(
        path, vertices=result.vertices, head_R=result.head_R, head_t=result.head_t, K=inputs.K,
        valid=inputs.usable, codes=result.codes, neutral=result.neutral, faces=template.faces.astype(np.int32),
        uv=template.uv.astype(np.float32), face_material=template.face_material.astype(np.int8),
        num_head_vertices=np.array(template.num_head_vertices), weld=template.rig.weld.astype(np.int32),
        landmark_ids=template.landmark_ids.astype(np.int32), static=inputs.static, **extra,
    )


def camera_vertices(result: TrackingResult) -> np.ndarray:
    """[K, V, 3] tracked vertices in each frame's camera frame."""
    return np.einsum("kij,kvj->kvi", result.head_R, result.vertices) + result.head_t[:, None]


def projected_landmarks(result: TrackingResult, template: HeadTemplate, inputs: MeshTrackInputs) -> np.ndarray:
    """[K, 68, 2] pixels of the tracked mesh's skin landmark vertices."""
    cam = torch.as_tensor(camera_vertices(result)[:, template.landmark_ids], dtype=torch.float32)
    return project(cam, torch.as_tensor(inputs.K, dtype=torch.float32)).numpy()


def silhouette_iou(result: TrackingResult, template: HeadTemplate, inputs: MeshTrackInputs) -> np.ndarray:
    """[K] IoU of the rendered mesh with the person mask (NaN for unusable frames)."""
    cams = camera_vertices(result)
    faces = torch.as_tensor(template.faces)
    out = np.full(inputs.count, np.nan)
    for k in np.flatnonzero(inputs.usable):
        v = torch.as_tensor(cams[k], dtype=torch.float32)
        pixels = project(v[None], torch.as_tensor(inputs.K[k : k + 1], dtype=torch.float32))[0]
        rendered = (rasterize_screen(pixels, v[:, 2], faces, inputs.height, inputs.width).triangle_id >= 0).numpy()
        union = (rendered | inputs.masks[k]).sum()
        out[k] = (rendered & inputs.masks[k]).sum() / max(union, 1)
    return out


def tracking_report(result: TrackingResult, template: HeadTemplate, inputs: MeshTrackInputs) -> dict:
    usable = inputs.usable
    projected = projected_landmarks(result, template, inputs)
    observed = inputs.points[:, :68]
    seen = (inputs.confidence[:, :68] >= 0.3) & usable[:, None]
    errors = np.linalg.norm(projected - observed, axis=-1)[seen]
    iou = silhouette_iou(result, template, inputs)
    n_head = template.num_head_vertices
    head = template.rig.head_weight >= 0.999  # the shoulders turn with the neck, not the expression
    offsets = (result.vertices[:, :n_head][:, head] - result.neutral[None, :n_head][:, head]) * 1000
    identity = (result.neutral[:n_head] - template.vertices[:n_head]) * 1000
    last = {}
    for record in result.history:
        last[record["stage"]] = {k: v for k, v in record.items() if k not in ("stage", "step")}
    return {
        "frames": {"total": inputs.count, "tracked": int(usable.sum()), "static": int((inputs.static & usable).sum())},
        "landmark_reprojection_px": {"median": float(np.median(errors)) if errors.size else None, "p90": float(np.percentile(errors, 90)) if errors.size else None},
        "silhouette_iou": {"median": float(np.nanmedian(iou)) if np.isfinite(iou).any() else None, "min": float(np.nanmin(iou)) if np.isfinite(iou).any() else None},
        "identity_offset_mm": {"median": float(np.median(np.linalg.norm(identity, axis=1))), "max": float(np.linalg.norm(identity, axis=1).max())},
        "expression_offset_mm": {"median": float(np.median(np.linalg.norm(offsets, axis=-1))), "p99": float(np.percentile(np.linalg.norm(offsets, axis=-1), 99))},
        "final_losses": last,
    }

"""Measures of a tracking result against its own inputs (never ground truth): landmark
reprojection against the observed landmarks, silhouette IoU against the masks, offset sizes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.rasterizer import rasterize_screen
from uravatar.io.arrays import save_npz
from uravatar.tracking.fitting import TrackingResult
from uravatar.tracking.inputs import MeshTrackInputs
from uravatar.tracking.losses import project


def save_tracking(
    path: Path, result: TrackingResult, template: HeadTemplate, inputs: MeshTrackInputs, **extra: np.ndarray
) -> None:
    """tracking.npz, the 04_mesh_track contract (docs/phone_stages.md); ``extra`` arrays are
    stored beside it (studio_track adds frame_of / view_of)."""
    save_npz(
        path,
        vertices=result.vertices,
        head_R=result.head_R,
        head_t=result.head_t,
        K=inputs.K,
        valid=inputs.usable,
        codes=result.codes,
        neutral=result.neutral,
        faces=template.faces.astype(np.int32),
        uv=template.uv.astype(np.float32),
        face_material=template.face_material.astype(np.int8),
        num_head_vertices=np.array(template.num_head_vertices),
        weld=template.rig.weld.astype(np.int32),
        landmark_ids=template.landmark_ids.astype(np.int32),
        static=inputs.static,
        **extra,
    )


def camera_vertices(result: TrackingResult) -> np.ndarray:
    """[K, V, 3] tracked vertices in each frame's camera frame."""
    return np.einsum("kij,kvj->kvi", result.head_R, result.vertices) + result.head_t[:, None]


def projected_landmarks(
    result: TrackingResult, template: HeadTemplate, inputs: MeshTrackInputs
) -> np.ndarray:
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
        rendered = (
            rasterize_screen(pixels, v[:, 2], faces, inputs.height, inputs.width).triangle_id >= 0
        ).numpy()
        union = (rendered | inputs.masks[k]).sum()
        out[k] = (rendered & inputs.masks[k]).sum() / max(union, 1)
    return out


def mask_agreement(
    result: TrackingResult, template: HeadTemplate, inputs: MeshTrackInputs
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame (NaN where unusable): the fraction of the rendered head outside the person mask
    (a flap or a cone sticks out of the person) and the fraction of the face hull (the convex
    hull of the observed skin landmarks) the rendered mesh covers (a mesh over a strip of the
    face leaves most of it bare). Unlike the IoU with the person mask, neither counts hair or
    shoulders, which the template does not model."""
    cams = camera_vertices(result)
    faces = torch.as_tensor(template.faces)
    outside = np.full(inputs.count, np.nan)
    coverage = np.full(inputs.count, np.nan)
    for k in np.flatnonzero(inputs.usable):
        v = torch.as_tensor(cams[k], dtype=torch.float32)
        pixels = project(v[None], torch.as_tensor(inputs.K[k : k + 1], dtype=torch.float32))[0]
        rendered = (
            rasterize_screen(pixels, v[:, 2], faces, inputs.height, inputs.width).triangle_id >= 0
        ).numpy()
        outside[k] = (rendered & ~inputs.masks[k]).sum() / max(rendered.sum(), 1)
        seen = inputs.confidence[k, :68] >= 0.3
        if seen.sum() >= 3:
            hull = np.zeros((inputs.height, inputs.width), np.uint8)
            cv2.fillConvexPoly(
                hull, cv2.convexHull(np.round(inputs.points[k, :68][seen]).astype(np.int32)), 1
            )
            coverage[k] = (rendered & (hull > 0)).sum() / max(int(hull.sum()), 1)
    return outside, coverage


@dataclass(frozen=True)
class TrackingGates:
    """Thresholds the stage's own figures must meet (no ground truth needed); a crossing fails
    the stage with the figure and its likely cause.

    Fields:
        max_landmark_median: 0.02 of the frame width (3.6 px at 180, 10 px at 512): the mesh's
            landmark vertices against the detector's, median over points and frames.
        max_landmark_p90: 0.05 of the width: a tenth of the points further off than this means
            part of the face is elsewhere (the flapped real mesh: 36 px at 512, 7 %).
        max_outside_median: 0.08: the share of the rendered head outside the person mask.
        min_face_coverage: 0.85: the share of the landmarks' face hull under the mesh.
        max_expression_offset_median_mm: 12 mm: expression moves most of the head by a few mm.
        max_heldout_landmark_median: 0.03 of the width for the landmarks left out of the fit
            (looser than the fitted ones': the template's landmark vertices match a detector's
            points only to a few millimetres).
    """

    max_landmark_median: float = 0.02
    max_landmark_p90: float = 0.05
    max_outside_median: float = 0.08
    min_face_coverage: float = 0.85
    max_expression_offset_median_mm: float = 12.0
    max_heldout_landmark_median: float = 0.03


def gate_problems(report: dict, width: int, gates: TrackingGates = TrackingGates()) -> list[str]:
    """Every gate the report's figures cross, as 'figure (threshold): likely cause'."""
    problems = []
    lm = report["landmark_reprojection_px"]
    if lm["median"] is not None and lm["median"] > gates.max_landmark_median * width:
        problems.append(
            f"landmark reprojection median {lm['median']:.1f} px (at most {gates.max_landmark_median * width:.1f}): the head pose or the template's fit is off"
        )
    if lm["p90"] is not None and lm["p90"] > gates.max_landmark_p90 * width:
        problems.append(
            f"landmark reprojection p90 {lm['p90']:.1f} px (at most {gates.max_landmark_p90 * width:.1f}): part of the mesh left the face it tracks (a fold, a tear or a wrong pose)"
        )
    held = report.get("heldout_landmark_reprojection_px", {}).get("median")
    if held is not None and held > gates.max_heldout_landmark_median * width:
        problems.append(
            f"landmarks left out of the fit reproject {held:.1f} px off (median; at most {gates.max_heldout_landmark_median * width:.1f}): the mesh fits the fitted points but not the face between them (over-fitting, or a wrong shape)"
        )
    agree = report["mask_agreement"]
    if agree["outside_median"] is not None and agree["outside_median"] > gates.max_outside_median:
        problems.append(
            f"{100 * agree['outside_median']:.0f}% of the rendered head lies outside the person mask (at most {100 * gates.max_outside_median:.0f}%): the mesh sticks out of the person (a flap, a cone over the crown)"
        )
    if agree["face_coverage_median"] is not None and agree["face_coverage_median"] < gates.min_face_coverage:
        problems.append(
            f"the mesh covers {100 * agree['face_coverage_median']:.0f}% of the landmarks' face hull (at least {100 * gates.min_face_coverage:.0f}%): it covers only part of the face"
        )
    offsets = report["expression_offset_mm"]["median"]
    if offsets > gates.max_expression_offset_median_mm:
        problems.append(
            f"expression offsets median {offsets:.1f} mm (at most {gates.max_expression_offset_median_mm:.0f}): the expression decoder absorbed pose or hair"
        )
    return problems


def tracking_report(
    result: TrackingResult,
    template: HeadTemplate,
    inputs: MeshTrackInputs,
    settings_heldout: tuple[int, ...] = (),
) -> dict:
    usable = inputs.usable
    projected = projected_landmarks(result, template, inputs)
    observed = inputs.points[:, :68]
    seen = (inputs.confidence[:, :68] >= 0.3) & usable[:, None]
    heldout = np.zeros(68, bool)
    heldout[list(settings_heldout)] = True
    distances = np.linalg.norm(projected - observed, axis=-1)
    errors = distances[seen & ~heldout[None]]
    heldout_errors = distances[seen & heldout[None]]
    iou = silhouette_iou(result, template, inputs)
    outside, coverage = mask_agreement(result, template, inputs)
    n_head = template.num_head_vertices
    head = template.rig.head_weight >= 0.999  # the shoulders turn with the neck, not the expression
    offsets = (result.vertices[:, :n_head][:, head] - result.neutral[None, :n_head][:, head]) * 1000
    identity = (result.neutral[:n_head] - template.vertices[:n_head]) * 1000
    last = {}
    for record in result.history:
        last[record["stage"]] = {k: v for k, v in record.items() if k not in ("stage", "step")}
    return {
        "frames": {
            "total": inputs.count,
            "tracked": int(usable.sum()),
            "static": int((inputs.static & usable).sum()),
        },
        "landmark_reprojection_px": {
            "median": float(np.median(errors)) if errors.size else None,
            "p90": float(np.percentile(errors, 90)) if errors.size else None,
        },
        "heldout_landmark_reprojection_px": {
            "landmarks": list(settings_heldout),
            "median": float(np.median(heldout_errors)) if heldout_errors.size else None,
            "p90": float(np.percentile(heldout_errors, 90)) if heldout_errors.size else None,
        },
        "silhouette_iou": {
            "median": float(np.nanmedian(iou)) if np.isfinite(iou).any() else None,
            "min": float(np.nanmin(iou)) if np.isfinite(iou).any() else None,
        },
        "mask_agreement": {
            "outside_median": float(np.nanmedian(outside)) if np.isfinite(outside).any() else None,
            "outside_max": float(np.nanmax(outside)) if np.isfinite(outside).any() else None,
            "face_coverage_median": float(np.nanmedian(coverage)) if np.isfinite(coverage).any() else None,
            "face_coverage_min": float(np.nanmin(coverage)) if np.isfinite(coverage).any() else None,
        },
        "identity_offset_mm": {
            "median": float(np.median(np.linalg.norm(identity, axis=1))),
            "max": float(np.linalg.norm(identity, axis=1).max()),
        },
        "expression_offset_mm": {
            "median": float(np.median(np.linalg.norm(offsets, axis=-1))),
            "p99": float(np.percentile(np.linalg.norm(offsets, axis=-1), 99)),
        },
        "final_losses": last,
    }

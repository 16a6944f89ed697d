"""The stage's report and preview figure, and the registration checks that stop it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from uravatar.capture import triangulation as tri
from uravatar.capture.colmap_sfm.alignment import Alignment
from uravatar.capture.colmap_sfm.model import RegisteredFrame, shared_camera
from uravatar.capture.colmap_sfm.reconstruction import SfmResult
from uravatar.capture.colmap_sfm.settings import (
    CAPTURE_FIX,
    NEUTRAL_SEGMENTS,
    NO_SEGMENT,
    STAGE,
    FrameSet,
    SfmSettings,
)
from uravatar.io.errors import StageInputError


def sfm_report(
    result: SfmResult, registered: Sequence[RegisteredFrame], frames: FrameSet, neutral: np.ndarray
) -> dict:
    """report.json's SfM part: registered frames (all and per segment), reprojection error,
    track length, points, the shared camera."""
    rec = result.reconstruction
    reg = {f.k for f in registered}
    per_segment: dict[str, dict] = {}
    for k, segment in enumerate(frames.segments):
        entry = per_segment.setdefault(segment or "none", {"frames": 0, "registered": 0})
        entry["frames"] += 1
        entry["registered"] += int(k in reg)
    n_neutral = int(neutral.sum())
    reg_neutral = int(sum(neutral[k] for k in reg))
    report = {
        "frames": len(frames.names),
        "registered": len(reg),
        "registered_fraction": len(reg) / max(len(frames.names), 1),
        "neutral_frames": n_neutral,
        "registered_neutral": reg_neutral,
        "registered_neutral_fraction": reg_neutral / max(n_neutral, 1),
        "segments": per_segment,
        "unregistered": [frames.names[k] for k in range(len(frames.names)) if k not in reg],
        "models": result.models,
        "pairing": result.pairing,
        "matched_pairs": result.matched_pairs,
        "verified_pairs": result.verified_pairs,
        "loop_pairs": result.loop_pairs,
        "features_per_image": result.features_per_image,
    }
    if rec is not None:
        camera = shared_camera(rec)
        report.update(
            mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
            mean_track_length=float(rec.compute_mean_track_length()),
            points3D=int(rec.num_points3D()),
            mean_observations_per_image=float(rec.compute_mean_observations_per_reg_image()),
            camera={
                "model": camera.model.name,
                "params": list(map(float, camera.params)),
                "focal_px": float(camera.mean_focal_length()),
            },
        )
    return report


def enough_registered(
    registered: Sequence[RegisteredFrame], neutral: np.ndarray, settings: SfmSettings
) -> bool:
    """At least ``min_registered_fraction`` of the neutral frames (and two) registered."""
    need = math.ceil(settings.min_registered_fraction * int(neutral.sum()))
    return int(neutral.sum()) > 0 and int(sum(neutral[f.k] for f in registered)) >= max(need, 2)


def require_registration(
    subject: str, registered: Sequence[RegisteredFrame], neutral: np.ndarray, settings: SfmSettings
) -> None:
    """StageInputError when fewer than ``min_registered_fraction`` of the neutral frames registered."""
    n_neutral = int(neutral.sum())
    reg_neutral = int(sum(neutral[f.k] for f in registered))
    need = math.ceil(settings.min_registered_fraction * n_neutral)
    if n_neutral == 0:
        raise StageInputError(
            STAGE,
            subject,
            "00_ingest holds no frame of a neutral segment",
            "ingest a capture with a neutral orbit of the still head",
        )
    if reg_neutral < max(need, 2):
        raise StageInputError(
            STAGE,
            subject,
            f"structure from motion registered only {reg_neutral} of {n_neutral} neutral-orbit frames ({len(registered)} frames in all); at least {need} are needed",
            CAPTURE_FIX,
        )


def preview_figure(
    path: Path,
    alignment: Alignment,
    cameras: Sequence[dict],
    points_head: np.ndarray,
    template_landmarks: np.ndarray,
    neutral_segments: Sequence[str] = NEUTRAL_SEGMENTS,
) -> None:
    """preview.png: top-down (x–z plane of the head frame) camera centres, viewing directions
    and sparse points, with the template's landmarks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    R = np.array([c["R"] for c in cameras]).reshape(-1, 3, 3)
    t = np.array([c["t"] for c in cameras]).reshape(-1, 3)
    centres = tri.camera_centres(R, t)
    neutral = np.array(
        [c["segment"] in neutral_segments or c["segment"] == NO_SEGMENT for c in cameras], bool
    )
    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    if len(points_head):
        radius = 5.0 * float(np.median(np.linalg.norm(centres, axis=1))) if len(centres) else 1.0
        near = np.linalg.norm(points_head, axis=1) < radius
        ax.scatter(
            points_head[near, 0], points_head[near, 2], s=1, c="0.6", label="sparse points", rasterized=True
        )
    ax.scatter(
        template_landmarks[:, 0], template_landmarks[:, 2], s=6, c="tab:red", label="template landmarks"
    )
    for mask, colour, label in (
        (neutral, "tab:blue", "neutral orbit"),
        (~neutral, "tab:orange", "other segments"),
    ):
        if mask.any():
            ax.plot(centres[mask, 0], centres[mask, 2], "o-", ms=3, lw=0.8, c=colour, label=label)
            forward = R[mask, 2, :]  # camera z axis in the head frame
            ax.quiver(
                centres[mask, 0],
                centres[mask, 2],
                forward[:, 0],
                forward[:, 2],
                color=colour,
                scale=25,
                width=0.003,
            )
    ax.set_xlabel("x (m, subject's left)")
    ax.set_ylabel("z (m, out of the face)")
    ax.set_aspect("equal")
    ax.set_title(f"{len(cameras)} registered cameras, alignment rms {alignment.rms * 1000:.1f} mm")
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)

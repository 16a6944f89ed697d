"""Mesh tracking of a studio capture with the phone scans' tracker (``uravatar.tracking``).

A calibrated multi-view capture is folded into the tracker's frames: one per (time, camera),
time-major, with head → camera = camera ∘ head → world. The views of one time share its
expression code (``MeshTrackInputs.code_index``), so every time gets one mesh seen from every
camera. The calibration is exact, so the per-frame pose refinements are off (a per-view
refinement would let the views disagree about one head) and the rigid stage is skipped.

Only the landmark terms (every camera's, which amounts to triangulating them) and the
regularisers drive the studio fit. The photometric term is off: most studio frames are lit by a
few lights, so one texture with per-frame gains cannot explain them. The silhouette terms are
off: the studio masks hold hair and shoulders the guide mesh does not model, and on the tiny
synthetic corpus (studio_000) they made the face worse, 1.05 % of head size median surface error
with them against 0.40 % without (0.53 % for the rigid template).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uravatar.studio.capture import StudioBundle
from uravatar.studio.head_pose import StudioPoses
from uravatar.tracking.inputs import MeshTrackInputs
from uravatar.tracking.settings import MeshTrackSettings


@dataclass(frozen=True)
class FoldedViews:
    """frame_of [O], view_of [O]: the time and camera of each folded observation."""

    frame_of: np.ndarray
    view_of: np.ndarray

    def observation(self, frame: int, view: int) -> int:
        return int(np.flatnonzero((self.frame_of == frame) & (self.view_of == view))[0])


def studio_track_settings(iterations_scale: float = 1.0) -> MeshTrackSettings:
    """The phone tracker's settings with the pose refinement and temporal terms off (studio
    frames are independent expressions, not a video)."""
    return replace(
        MeshTrackSettings(),
        iterations={"rigid": 0, "identity": 80, "expression": 120},
        lr_pose=0.0,
        w_code_temporal=0.0,
        w_pose_temporal=0.0,
        w_photometric=0.0,
        w_contour=0.0,
        w_inside=0.0,
        batch_frames=6,
    ).with_iterations_scale(iterations_scale)


def fold_views(
    bundle: StudioBundle, poses: StudioPoses, frames: np.ndarray, images: np.ndarray, masks: np.ndarray
) -> tuple[MeshTrackInputs, FoldedViews]:
    """Tracker inputs of ``frames`` (time ids) with their ``images [T, V, H, W, 3]`` and
    ``masks [T, V, H, W]``; frames without a pose are folded in but unusable."""
    T, V = len(frames), bundle.views
    frame_of, view_of = np.repeat(np.asarray(frames), V), np.tile(np.arange(V), T)
    time_of = np.repeat(np.arange(T), V)
    R_head, t_head = poses.R[frame_of], poses.t[frame_of]
    R_cam, t_cam = bundle.R[view_of], bundle.t[view_of]
    head_R = R_cam @ R_head
    head_t = (R_cam @ t_head[..., None])[..., 0] + t_cam
    points = bundle.points[frame_of, view_of]
    confidence = bundle.confidence[frame_of, view_of]
    inputs = MeshTrackInputs(
        frames=images.reshape(T * V, *images.shape[2:]),
        masks=masks.reshape(T * V, *masks.shape[2:]),
        points=points.astype(np.float32),
        confidence=confidence.astype(np.float32),
        landmark_valid=(confidence.max(1) > 0) & bundle.present[frame_of, view_of],
        head_R=head_R,
        head_t=head_t,
        K=bundle.K[view_of],
        pose_valid=poses.valid[frame_of],
        pose_source=np.full(T * V, "calibrated"),
        neck=poses.neck[frame_of],
        gaze=poses.gaze[frame_of],
        gaze_valid=poses.gaze_valid[frame_of],
        timestamps=np.arange(T * V, dtype=float),
        static=np.zeros(T * V, bool),
        code_index=time_of,
    )
    return inputs, FoldedViews(frame_of, view_of)

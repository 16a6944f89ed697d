"""Stage 03_head_pose: head → camera rigid transforms and intrinsics for every ingested frame.

The tracking front end of the phone pipeline (URAvatar, Sec. 3.3: a phone scan is tracked with
a generic head before the avatar is fitted to it; docs/phone_stages.md, 03_head_pose):

1. Intrinsics (`choose_intrinsics`): COLMAP's shared refined camera (02_colmap/cameras.json)
   when present; else the capture's `provided_intrinsics` (an importer read a calibration);
   else square pixels, the principal point at the image centre and the focal length that
   best explains the static-head frames (`focal_search`: the profile of the landmark fitting
   cost of step 3 over a log grid of 0.5–1.6 × the long image side, refined by golden
   section; a phone's main camera lies near 0.8–1.2 ×).
2. PnP (`solve_frame_pnp`): per frame, `cv2.solvePnPRansac` of the 2D landmarks against 3D
   landmarks, sampling only points expressions barely move, then `cv2.solvePnPRefineLM` on
   every point consistent with that pose (landmark reprojection refinement).
3. Subject landmarks (`fit_subject_landmarks`): the template is the average head, not the
   subject. The neutral orbit sees the still head from many sides, so the subject's own 3D
   landmarks (and iris centres) are triangulated from the static-head frames, regularised
   toward the template (a MAP estimate with the template as prior). With COLMAP the cameras
   are COLMAP's (metric, head frame); without, PnP and triangulation alternate, each result
   re-aligned to the template by a similarity (the template fixes the head frame and the
   scale, which a single moving camera cannot observe). Every frame is then solved against
   the subject's landmarks.
4. Temporal smoothing (`smooth_poses`): per segment, outliers (far from the interpolation of
   their neighbours) are dropped, then adaptive local-quadratic smoothing with the
   intersection-of-confidence-intervals rule (`ici_smooth`), rotations in the tangent space of
   SO(3) at each frame, each pose weighted by its PnP covariance. Frames without a pose are
   interpolated from their neighbours (`interpolate_poses`).
5. COLMAP fusion (`fuse_colmap`): in the static-head segments the head is the world, so a
   registered frame's COLMAP camera is its head → camera; elsewhere PnP stands.
   `pose_consistency` reports PnP (against the template, and against the subject landmarks)
   versus COLMAP on the frames both cover.
6. The world pose of every camera (`world_cameras`, for the neck in uravatar.capture.gaze):
   COLMAP's camera where registered; in static-head frames the head pose itself; elsewhere
   the rotation from the nearest posed frame found by aligning the room behind the person
   (`align_rotation`, `BackgroundSettings`), with the camera centre held there; where that
   fails the camera is held at the nearest posed frame (the shoulders fixed relative to the
   camera since then). A capture with neither a static head nor COLMAP takes the head's pose
   in its first tracked frame as the rest pose.

Conventions: head frame of the template (metres, y up, z out of the face, x to the subject's
left); x_cam = R x_head + t (OpenCV camera: x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from uravatar.capture import segments as seg
from uravatar.capture.background_alignment import world_cameras
from uravatar.capture.focal_search import Intrinsics, choose_intrinsics
from uravatar.capture.head_pose_inputs import HeadPoseInputs
from uravatar.capture.head_pose_settings import (
    SOURCE_COLMAP,
    SOURCE_INTERPOLATED,
    SOURCE_PNP,
    BackgroundSettings,
    HeadPoseSettings,
)
from uravatar.capture.landmark_pnp import (
    SubjectLandmarks,
    fit_subject_landmarks,
    observed_mask,
    pnp_landmark_ids,
    solve_all,
)
from uravatar.capture.pose_geometry import project, rotation_angle_deg, undistort
from uravatar.capture.pose_smoothing import PoseTrack, interpolate_poses, smooth_poses

if TYPE_CHECKING:  # gaze builds on this module; only its result type is named here
    from uravatar.capture.gaze import GazeAndNeck
    from uravatar.geometry.head_template import HeadTemplate


def pnp_track(
    inputs: HeadPoseInputs,
    model: np.ndarray,
    K: np.ndarray,
    head_size: float,
    settings: HeadPoseSettings,
    points: np.ndarray | None = None,
) -> tuple[PoseTrack, np.ndarray]:
    """PnP of every valid frame against `model` [70, 3], smoothed per segment; frames without
    a pose interpolated. Returns the track and the raw (unsmoothed) PnP success [K]."""
    points = inputs.points if points is None else points
    observed = observed_mask(inputs, settings)
    ids = pnp_landmark_ids(settings)
    threshold = settings.ransac_threshold * min(inputs.width, inputs.height)
    poses = solve_all(
        points, observed, model, K, ids, threshold, settings, frames=np.flatnonzero(inputs.valid)
    )
    have = np.array([p is not None and p.ok for p in poses])
    R = np.stack([p.R if p is not None else np.eye(3) for p in poses])
    t = np.stack([p.t if p is not None else np.zeros(3) for p in poses])
    rms = np.array([p.rms_px if p is not None and p.ok else np.nan for p in poses])
    inl = np.array([int(p.inliers.sum()) if p is not None and p.ok else 0 for p in poses])
    sigma_rot = np.array([p.sigma_rot if p is not None and p.ok else np.inf for p in poses])
    sigma_trans = np.array([p.sigma_trans if p is not None and p.ok else np.inf for p in poses])
    raw_R, raw_t = R.copy(), t.copy()
    R, t, outlier = smooth_poses(
        R, t, have, inputs.timestamps, inputs.segment, head_size, settings, sigma_rot, sigma_trans
    )
    measured = have & ~outlier
    R, t, between = interpolate_poses(R, t, measured, inputs.timestamps)
    source = np.where(measured, SOURCE_PNP, SOURCE_INTERPOLATED).astype(object)
    valid = measured | between
    raw_R[~have], raw_t[~have] = R[~have], t[~have]
    return PoseTrack(R, t, source, valid, rms, inl, raw_R, raw_t), have


def fuse_colmap(track: PoseTrack, inputs: HeadPoseInputs) -> PoseTrack:
    """Registered static-head frames take COLMAP's camera as their head → camera (the head is
    the world there); other frames keep PnP (module docstring, step 5)."""
    R, t, source, valid = track.R.copy(), track.t.copy(), track.source.copy(), track.valid.copy()
    for k, cam in inputs.colmap.items():
        if inputs.static[k]:
            R[k], t[k], source[k], valid[k] = cam["R"], cam["t"], SOURCE_COLMAP, True
    return PoseTrack(R, t, source, valid, track.rms_px, track.inliers, track.raw_R, track.raw_t)


def pose_consistency(track: PoseTrack, have: np.ndarray, inputs: HeadPoseInputs) -> dict:
    """PnP vs COLMAP on static-head frames both cover: median / max rotation difference (deg)
    and median / max translation difference (m)."""
    frames = [k for k in inputs.colmap if inputs.static[k] and have[k]]
    if not frames:
        return {
            "frames": 0,
            "rotation_median_deg": None,
            "rotation_max_deg": None,
            "translation_median_m": None,
            "translation_max_m": None,
        }
    rot = rotation_angle_deg(track.R[frames], np.stack([inputs.colmap[k]["R"] for k in frames]))
    trans = np.linalg.norm(track.t[frames] - np.stack([inputs.colmap[k]["t"] for k in frames]), axis=1)
    return {
        "frames": len(frames),
        "rotation_median_deg": float(np.median(rot)),
        "rotation_max_deg": float(np.max(rot)),
        "translation_median_m": float(np.median(trans)),
        "translation_max_m": float(np.max(trans)),
    }


def find_segments(
    inputs: HeadPoseInputs,
    template_landmarks: np.ndarray,
    settings: HeadPoseSettings,
    segment_settings: seg.SegmentSettings = seg.SegmentSettings(),
) -> np.ndarray:
    """Labels of an unlabelled clip (uravatar.capture.segments): PnP against the template at a
    provisional focal length of the long side (the scores barely depend on it)."""
    K = inputs.estimated_K(inputs.long_side)
    track, have = pnp_track(inputs, template_landmarks, K, 0.2, settings)
    projected = np.stack(
        [project(template_landmarks, track.raw_R[k], track.raw_t[k], K) for k in range(inputs.count)]
    )
    scores = seg.expression_scores(inputs.points, projected, have)
    speed = seg.angular_speed_deg(track.raw_R, inputs.timestamps, have)
    return seg.label_segments(scores, speed, segment_settings)


@dataclass
class TrackedHead:
    """Everything `track_head` found.

    Fields:
        intrinsics: the shared camera; points [K, 70, 2]: landmarks without lens distortion.
        template_track, template_have: PnP against the template (independent of COLMAP).
        subject: the subject landmarks; track, have: PnP against them, fused with COLMAP.
        world_R [K, 3, 3], world_t [K, 3], world_source [K]: world → camera (static head frame).
        consistency: {"template_pnp_vs_colmap", "subject_pnp_vs_colmap"}.
    """

    intrinsics: Intrinsics
    points: np.ndarray
    template_track: PoseTrack
    template_have: np.ndarray
    subject: SubjectLandmarks
    track: PoseTrack
    have: np.ndarray
    world_R: np.ndarray
    world_t: np.ndarray
    world_source: np.ndarray
    consistency: dict
    found_segments: np.ndarray | None = None


def track_head(
    inputs: HeadPoseInputs,
    template: "HeadTemplate",
    settings: HeadPoseSettings,
    background: BackgroundSettings,
) -> TrackedHead:
    """Steps 1–6 of the module docstring on one subject's inputs (an unlabelled clip first gets
    its segments from the data, `find_segments`)."""
    found = None
    if not inputs.labelled:
        found = find_segments(inputs, template.landmarks, settings)
        inputs = replace(inputs, rigid=(found == seg.NEUTRAL) | ((found == "") & inputs.static))
    intrinsics = choose_intrinsics(inputs, template.landmarks, settings)
    K = intrinsics.K
    points = undistort(inputs.points, K, intrinsics.dist)
    template_track, template_have = pnp_track(inputs, template.landmarks, K, template.size, settings, points)
    subject = fit_subject_landmarks(inputs, template.landmarks, K, settings, points)
    track, have = pnp_track(inputs, subject.landmarks, K, template.size, settings, points)
    consistency = {
        "template_pnp_vs_colmap": pose_consistency(template_track, template_have, inputs),
        "subject_pnp_vs_colmap": pose_consistency(track, have, inputs),
    }
    fused = fuse_colmap(track, inputs)
    world_R, world_t, world_source = world_cameras(inputs, fused, K, background)
    return TrackedHead(
        intrinsics,
        points,
        template_track,
        template_have,
        subject,
        fused,
        have,
        world_R,
        world_t,
        world_source,
        consistency,
        found,
    )


def pose_arrays(tracked: TrackedHead, measured: "GazeAndNeck") -> dict[str, np.ndarray]:
    """poses.npz content (docs/phone_stages.md, 03_head_pose), plus diagnostics: dist [5+],
    rms_px [K], world_R / world_t / world_source [K] (camera in the static head frame),
    gaze_valid [K, 2], eye_centres [2, 3], subject_landmarks [70, 3]."""
    count = len(tracked.track.R)
    return {
        "head_R": tracked.track.R.astype(np.float64),
        "head_t": tracked.track.t.astype(np.float64),
        "K": np.tile(tracked.intrinsics.K, (count, 1, 1)),
        "dist": np.asarray(tracked.intrinsics.dist, np.float64),
        "source": tracked.track.source.astype(str),
        "valid": tracked.track.valid.astype(bool),
        "rms_px": tracked.track.rms_px,
        "neck": measured.neck,
        "gaze": measured.gaze,
        "gaze_valid": measured.gaze_valid,
        "eye_centres": measured.eye_centres,
        "subject_landmarks": tracked.subject.landmarks,
        "world_R": tracked.world_R,
        "world_t": tracked.world_t,
        "world_source": tracked.world_source.astype(str),
        "segment": (
            tracked.found_segments if tracked.found_segments is not None else np.array([""] * count)
        ).astype(str),
    }

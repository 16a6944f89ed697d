"""Head pose, neck rotation and gaze of a calibrated multi-view capture, from its landmarks.

Per frame the landmarks of every view are triangulated through the calibration (robust DLT,
``uravatar.capture.triangulation``); the template's landmarks that expressions move least (brows,
eyes, nose; not the mouth and jaw) are aligned to them by a rigid fit, trimmed for outliers (a
raised brow is one): the head → world pose. The body of a seated studio subject stays put while the head
turns, so the body's orientation is the rotation mean of the frames' head rotations and each
frame's neck rotation is the head's rotation relative to it. Gaze is the direction from the
template's eyeball centre to the triangulated iris in the head frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.similarity import robust_similarity, umeyama
from uravatar.capture.triangulation import TriangulationSettings, triangulate_landmarks
from uravatar.geometry.head_template import HeadTemplate
from uravatar.io.arrays import save_npz
from uravatar.studio.capture import StudioBundle

STABLE_LANDMARKS = np.array(
    layouts.RIGHT_BROW
    + layouts.LEFT_BROW
    + layouts.RIGHT_EYE
    + layouts.LEFT_EYE
    + layouts.NOSE_BRIDGE
    + layouts.NOSE_LOWER
)
IRISES = np.array([layouts.LEFT_IRIS, layouts.RIGHT_IRIS])  # eye 0 is the left eye (+x), as in the template


@dataclass(frozen=True)
class StudioPoseSettings:
    """Fields: min_confidence 0.3 (landmarks below it are not observed); min_points 6 stable
    landmarks triangulated for a frame to get a pose (with cameras 45° apart an eye corner is
    often seen by one camera only); min_views 2 cameras agreeing on a landmark (calibrated
    views triangulate from two; the rigid fit's trimming rejects the outliers two views cannot);
    max_gaze_deg 45 (a farther iris is a
    mis-detection: gaze invalid)."""

    min_confidence: float = 0.3
    min_points: int = 6
    min_views: int = 2
    max_gaze_deg: float = 45.0


@dataclass
class StudioPoses:
    """Per frame: head → world R [F, 3, 3], t [F, 3]; valid [F]; neck [F, 3] axis-angle of the
    head relative to the body; gaze [F, 2, 3] head-frame unit directions, gaze_valid [F, 2];
    landmarks_world [F, 70, 3] triangulated (NaN where it failed); rms_m [F] residual of the
    rigid fit; body_R [3, 3] the body's orientation."""

    R: np.ndarray
    t: np.ndarray
    valid: np.ndarray
    neck: np.ndarray
    gaze: np.ndarray
    gaze_valid: np.ndarray
    landmarks_world: np.ndarray
    rms_m: np.ndarray
    body_R: np.ndarray


def normalised_points(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels [V, L, 2] of views with intrinsics K [V, 3, 3] → normalised image coordinates."""
    homogeneous = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], -1)
    rays = homogeneous @ np.linalg.inv(K).transpose(0, 2, 1)
    return rays[..., :2] / rays[..., 2:]


def rotation_mean(rotations: np.ndarray) -> np.ndarray:
    """The chordal L2 mean of rotations [N, 3, 3]."""
    u, _, vt = np.linalg.svd(rotations.sum(0))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def estimate_studio_poses(
    bundle: StudioBundle, template: HeadTemplate, settings: StudioPoseSettings = StudioPoseSettings()
) -> StudioPoses:
    frames = bundle.frames
    R = np.tile(np.eye(3), (frames, 1, 1))
    t = np.zeros((frames, 3))
    valid = np.zeros(frames, bool)
    world = np.full((frames, layouts.URAVATAR_POINTS, 3), np.nan)
    rms = np.full(frames, np.nan)
    triangulation = TriangulationSettings(min_views=settings.min_views)
    for f in range(frames):
        confidence = np.where(bundle.confidence[f] >= settings.min_confidence, bundle.confidence[f], 0.0)
        points = normalised_points(bundle.points[f].astype(np.float64), bundle.K)
        triangulated = triangulate_landmarks(bundle.R, bundle.t, points, confidence, triangulation)
        world[f] = np.stack([p.X for p in triangulated])
        have = np.isfinite(world[f, STABLE_LANDMARKS]).all(1)
        if have.sum() < settings.min_points:
            continue
        src, dst = template.landmarks[STABLE_LANDMARKS][have], world[f, STABLE_LANDMARKS][have]
        kept = robust_similarity(src, dst).weights > 0
        if kept.sum() < settings.min_points:
            continue
        # Rigid, not similarity: the calibration is metric and the subject's head size is
        # identity, which the tracker's identity offsets fit.
        fit = umeyama(src[kept], dst[kept], with_scale=False)
        R[f], t[f], valid[f] = fit.R, fit.t, True
        rms[f] = float(np.sqrt(np.mean(np.sum((src[kept] @ fit.R.T + fit.t - dst[kept]) ** 2, 1))))
    body = rotation_mean(R[valid]) if valid.any() else np.eye(3)
    neck = Rotation.from_matrix(np.einsum("ji,fjk->fik", body, R)).as_rotvec()
    neck[~valid] = 0.0

    gaze = np.tile(np.array([0.0, 0.0, 1.0]), (frames, 2, 1))
    gaze_valid = np.zeros((frames, 2), bool)
    cos_max = np.cos(np.radians(settings.max_gaze_deg))
    for f in np.flatnonzero(valid):
        for e, landmark in enumerate(IRISES):
            iris = world[f, landmark]
            if not np.isfinite(iris).all():
                continue
            local = (iris - t[f]) @ R[f]
            direction = local - template.eye_centres[e]
            direction /= max(np.linalg.norm(direction), 1e-9)
            if direction[2] >= cos_max:
                gaze[f, e], gaze_valid[f, e] = direction, True
    return StudioPoses(R, t, valid, neck, gaze, gaze_valid, world, rms, body)


def save_studio_poses(path: Path, poses: StudioPoses) -> Path:
    """s01_track's poses.npz (docs/studio_capture.md): the one writer of the artifact."""
    return save_npz(
        path,
        R=poses.R,
        t=poses.t,
        valid=poses.valid,
        neck=poses.neck,
        gaze=poses.gaze,
        gaze_valid=poses.gaze_valid,
        body_R=poses.body_R,
        landmarks_world=poses.landmarks_world,
    )

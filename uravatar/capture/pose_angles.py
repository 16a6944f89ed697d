"""Head and gaze angles of the head-pose stage (``uravatar.capture.gaze``): the neck rotation
against the body, smoothed rotation vectors, yaw / pitch / roll of a head and yaw / pitch of a gaze."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from uravatar.capture.pose_smoothing import ici_smooth

# Head → camera of a frontal view: the subject's left (+x) on image right, up (+y) on image
# up (−y_cam), the face (+z) toward the camera (−z_cam).
FRONTAL = np.diag([1.0, -1.0, -1.0])


def neck_rotations(R_head_cam: np.ndarray, R_world_cam: np.ndarray, static: np.ndarray) -> np.ndarray:
    """Axis-angle [K, 3] of head → world (R_world_camᵀ R_head_cam), zero where `static`.

    The rotation part of head → world is the same about any pivot; the skinning applies it
    about the template's neck pivot (uravatar.headmodel.topology.NECK_PIVOT)."""
    rel = np.swapaxes(R_world_cam, -1, -2) @ R_head_cam
    neck = Rotation.from_matrix(rel).as_rotvec()
    neck[static] = 0.0
    return neck


def smooth_rotvecs(
    rotvecs: np.ndarray, times: np.ndarray, groups: np.ndarray, bandwidths: tuple[float, ...], gamma: float
) -> np.ndarray:
    """Adaptive (ICI) smoothing of rotation vectors [K, 3] within groups (small rotations, so
    the vectors themselves are a good chart)."""
    out = rotvecs.copy()
    for g in np.unique(groups):
        f = np.flatnonzero(groups == g)
        if len(f) >= 3:
            out[f], _ = ici_smooth(times[f], rotvecs[f], np.ones(len(f), bool), bandwidths, gamma)
    return out


def yaw_pitch_roll(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] → [..., 3] yaw, pitch, roll (radians) with R = R_y(yaw) R_x(−pitch) R_z(roll),
    the synthetic world's neck convention."""
    euler = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("YXZ")
    out = np.stack([euler[:, 0], -euler[:, 1], euler[:, 2]], axis=1)
    return out.reshape(*R.shape[:-2], 3)


def head_yaw_pitch_roll(R_head_cam: np.ndarray) -> np.ndarray:
    """Yaw, pitch, roll [K, 3] of the head relative to a frontal view of the camera."""
    return yaw_pitch_roll(np.swapaxes(FRONTAL, 0, 1) @ R_head_cam)


def gaze_yaw_pitch(gaze: np.ndarray) -> np.ndarray:
    """Unit directions [..., 3] → yaw, pitch [..., 2] with d = R_y(yaw) R_x(−pitch) e_z."""
    return np.stack(
        [np.arctan2(gaze[..., 0], gaze[..., 2]), np.arcsin(np.clip(gaze[..., 1], -1.0, 1.0))], axis=-1
    )


def gaze_from_yaw_pitch(yaw_pitch: np.ndarray) -> np.ndarray:
    """Inverse of gaze_yaw_pitch: [..., 2] → unit [..., 3]."""
    yaw, pitch = yaw_pitch[..., 0], yaw_pitch[..., 1]
    return np.stack([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)], axis=-1)

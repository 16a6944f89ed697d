"""Does the face agree with COLMAP's cameras? A check of 02_colmap that needs no ground truth.

COLMAP reconstructs the room. Its cameras are the head's poses only if the head stayed still in
that room while the phone moved (an orbit). Each registered frame's face also gives its own pose:
PnP of the frame's landmarks against the template, independent of COLMAP. On the synthetic
orbit of tests/test_colmap.py the two agree to 3.5 degrees (median; the template's face is an
average person's, not the subject's); on a clip whose person moves before a moving camera they
differ by tens of degrees (25.4 on an unseen real clip, `lp_s20`), and COLMAP's cameras would
then pose a head that was never still.
"""

from __future__ import annotations

import numpy as np

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.colmap_sfm.inputs import SKIN_LANDMARKS as SKIN
from uravatar.capture.head_pose_settings import HeadPoseSettings
from uravatar.capture.landmark_pnp import solve_frame_pnp
from uravatar.capture.pose_geometry import rotation_angle_deg, undistort

MIN_CONFIDENCE = 0.3


def face_rotation_disagreement_deg(
    cameras: list[dict],
    points: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    template_landmarks: np.ndarray,
) -> tuple[float, int]:
    """Median angle (degrees) between each registered frame's head-frame camera rotation
    (``cameras``: head_frame_cameras' dicts) and the rotation PnP finds for the frame's own
    landmarks (points [K, 70, 2], confidence [K, 70], valid [K]) against the template's
    [70, 3], and the number of frames compared (NaN, 0 when none could be)."""
    settings = HeadPoseSettings().for_landmark_source("mediapipe")  # jaw contour out, wide inliers
    observed_base = np.ones(SKIN, bool)
    observed_base[list(layouts.JAW)] = False
    stable = np.zeros(SKIN, bool)
    stable[list(settings.stable_landmarks)] = True
    angles = []
    for camera in cameras:
        k = int(camera["output"])
        if not valid[k]:
            continue
        K = np.asarray(camera["K"], np.float64)
        uv = undistort(np.asarray(points[k, :SKIN], np.float64), K, np.asarray(camera["dist"], np.float64))
        observed = observed_base & (confidence[k, :SKIN] > MIN_CONFIDENCE)
        threshold = settings.ransac_threshold * min(camera["width"], camera["height"])
        pose = solve_frame_pnp(uv, observed, template_landmarks[:SKIN], K, threshold, settings, stable)
        if pose.ok:
            angles.append(rotation_angle_deg(pose.R, np.asarray(camera["R"], np.float64)))
    if not angles:
        return float("nan"), 0
    return float(np.median(angles)), len(angles)

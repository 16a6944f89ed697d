"""The training-sample table of one studio subject (s02_uv/samples.npz), read by prior_train.

One sample is one camera of one frame with a head pose. The table carries everything the
trainer needs besides the images: per frame the head → world pose, neck rotation, gaze and light
pattern; per camera the calibration; the light rig with the capture's exposure folded into the
intensities (so a render under these lights matches the stored linear images): pattern_intensity
[P, L, 3] is each light's intensity in each pattern, 0 when unlit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uravatar.io.arrays import save_npz
from uravatar.studio.capture import StudioBundle
from uravatar.studio.head_pose import StudioPoses

SAMPLE_KEYS = (
    "frame",
    "view",
    "head_R",
    "head_t",
    "neck",
    "gaze",
    "gaze_valid",
    "frame_pattern",
    "camera_R",
    "camera_t",
    "camera_K",
    "image_size",
    "light_positions",
    "pattern_intensity",
    "full_on",
)


def write_samples(
    path: Path, bundle: StudioBundle, poses: StudioPoses | dict, tracked: np.ndarray | None = None
) -> int:
    """Writes the table; ``tracked [F, V]`` marks the views the tracker used (default all).
    Returns the number of samples."""
    get = (lambda k: poses[k]) if isinstance(poses, dict) else (lambda k: getattr(poses, k))
    valid = np.asarray(get("valid"), bool)[:, None] & bundle.present & (True if tracked is None else tracked)
    frame, view = np.nonzero(valid)
    save_npz(
        path,
        frame=frame.astype(np.int32),
        view=view.astype(np.int32),
        head_R=np.asarray(get("R"), np.float64),
        head_t=np.asarray(get("t"), np.float64),
        neck=np.asarray(get("neck"), np.float64),
        gaze=np.asarray(get("gaze"), np.float64),
        gaze_valid=np.asarray(get("gaze_valid"), bool),
        frame_pattern=bundle.lights.frame_pattern.astype(np.int32),
        camera_R=bundle.R,
        camera_t=bundle.t,
        camera_K=bundle.K,
        image_size=np.array([bundle.height, bundle.width]),
        light_positions=bundle.lights.positions,
        pattern_intensity=bundle.lights.pattern_intensity * bundle.exposure,
        full_on=bundle.lights.full_on,
        camera_ids=np.array(bundle.camera_ids),
    )
    return int(frame.size)

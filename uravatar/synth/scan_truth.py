"""The hidden ground truth of a synthetic phone scan, per frame that 00_ingest selected: head →
camera rotation, neck rotation, unit gaze per eye and segment. Tests and benchmarks only; no
pipeline step reads it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from uravatar.geometry.head_template import HeadTemplate
from uravatar.headmodel.rig import EXPRESSIONS, Pose, neck_rotation, pose_rig


def selected_frame_truth(truth: Path, frames_csv: Path, template: HeadTemplate) -> dict[str, np.ndarray]:
    """``truth`` is the scan's ground_truth/ folder, ``frames_csv`` 00_ingest's frames table.
    Returns head_R [K, 3, 3] (world → camera composed with the neck, as 03_head_pose's head_R),
    neck [K, 3, 3], gaze [K, 2, 3] (unit, head frame) and segment [K] in 00_ingest's output order."""
    cameras = json.loads((truth / "cameras.json").read_text())["frames"]
    poses = pd.read_csv(truth / "poses.csv")
    table = pd.read_csv(frames_csv, keep_default_na=False)
    out: dict[str, list] = {"head_R": [], "neck": [], "gaze": [], "segment": []}
    for index in table[table["selected"]].sort_values("output")["index"]:
        cam, pose = cameras[int(index)], poses.iloc[int(index)]
        N = neck_rotation(np.array([pose.neck_yaw, pose.neck_pitch, pose.neck_roll]))
        out["head_R"].append(np.array(cam["R"]) @ N)
        out["neck"].append(N)
        gaze = np.array(
            [[pose.gaze_left_yaw, pose.gaze_left_pitch], [pose.gaze_right_yaw, pose.gaze_right_pitch]]
        )
        _, irises = pose_rig(template.rig, Pose(np.zeros(len(EXPRESSIONS)), gaze, np.zeros(3)))
        d = irises - template.rig.eye_centres
        out["gaze"].append(d / np.linalg.norm(d, axis=1, keepdims=True))
        out["segment"].append(str(pose.segment) if isinstance(pose.segment, str) else "")
    return {k: np.array(v) for k, v in out.items()}

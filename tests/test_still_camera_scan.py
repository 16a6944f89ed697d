"""The synthetic still-camera scan (a still phone in front of a head that turns, talks and looks
around, no segment labels, as a selfie video) through 00_ingest → 01_landmarks → 02_colmap →
03_head_pose, against its hidden ground truth: the capture mode is found (the room stays put,
COLMAP is not run), segments are found from the data, and the head pose (≤ 2° median), the gaze
(≤ 5° median per eye) and the neck (≤ 3° median) meet the issue's tolerances. Only this file
reads ground_truth/.

The neck of a still camera is measured against the clip's mean head rotation (03_head_pose's
fixed camera, docs/phone_stages.md); the scan turns by whole periods, so the truth's mean neck
is near zero and the tolerance tests the measurement rather than the choice of rest pose.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from conftest import REPO, synthesize_phone_scan
from uravatar.capture.head_pose_settings import WORLD_FIXED
from uravatar.capture.pose_geometry import rotation_angle_deg
from uravatar.config import ScalePreset
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import load_npz
from uravatar.steps import colmap, head_pose, ingest, landmarks
from uravatar.synth.cheap_shading import CHEAP_SHADING
from uravatar.synth.scan_truth import selected_frame_truth

SUBJECT, SEED = "still1", 11
# tiny's geometry, cameras, landmark noise and frame size; cheaper shading; 60 frames (2 s)
PRESET_CHANGES = dict(neutral_frames=30, expression_frames=30, **CHEAP_SHADING)
TARGETS = dict(rotation_deg=2.0, gaze_deg=5.0, neck_deg=3.0)


@pytest.fixture(scope="module")
def preset() -> ScalePreset:
    return dataclasses.replace(
        ScalePreset.from_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text())),
        **PRESET_CHANGES,
    )


@pytest.fixture(scope="module")
def scan(tmp_path_factory, preset) -> dict:
    root = tmp_path_factory.mktemp("still_camera")
    synthesize_phone_scan(root, SUBJECT, SEED, preset, capture="still_camera")
    s = root / "subjects" / SUBJECT
    template = [
        "--template-columns",
        str(preset.template_columns),
        "--template-rows",
        str(preset.template_rows),
        "--eye-segments",
        str(preset.eye_segments),
    ]
    ingest.main(
        [
            "--subject",
            SUBJECT,
            "--source-kind",
            "synthetic",
            "--source",
            str(root / "phone" / "capture"),
            "--max-frames",
            str(preset.ingest_max_frames),
            "--min-frames",
            "8",
            "--working-pixels",
            "57600",
            "--out",
            str(s / "00_ingest"),
            "--threads",
            "2",
        ]
    )
    landmarks.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(s / "00_ingest"),
            "--min-frames",
            "8",
            "--out",
            str(s / "01_landmarks"),
            "--threads",
            "2",
        ]
    )
    colmap.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(s / "00_ingest"),
            "--landmarks",
            str(s / "01_landmarks"),
            *template,
            "--mask-mode",
            "static",
            "--out",
            str(s / "02_colmap"),
            "--threads",
            "1",
        ]
    )
    head_pose.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(s / "00_ingest"),
            "--landmarks",
            str(s / "01_landmarks"),
            "--colmap",
            str(s / "02_colmap"),
            *template,
            "--min-frames",
            "8",
            "--out",
            str(s / "03_head_pose"),
            "--threads",
            "2",
        ]
    )
    return {"root": root, "subject": s, "truth": root / "phone" / "ground_truth"}


def _truth(scan: dict, template) -> dict[str, np.ndarray]:
    return selected_frame_truth(scan["truth"], scan["subject"] / "00_ingest" / "frames.csv", template)


def test_the_scan_is_unlabelled_and_the_camera_is_found_still(scan):
    capture = json.loads((scan["subject"] / "00_ingest" / "capture.json").read_text())
    assert capture["segments"] == []
    mode = json.loads((scan["subject"] / "02_colmap" / "capture_mode.json").read_text())
    assert mode["mode"] == "still_camera" and mode["motion"]["room_still_fraction"] > 0.9, mode["reason"]
    assert not (scan["subject"] / "02_colmap" / "model").exists()
    report = json.loads((scan["subject"] / "03_head_pose" / "report.json").read_text())
    assert report["capture_mode"] == "still_camera" and set(report["world_cameras"]) == {WORLD_FIXED}
    assert (
        report["found_segments"].get("neutral", 0) >= 8
        and report["neck"]["measured_frames"] == report["frames"]["count"]
    )


def test_head_pose_gaze_and_neck_meet_the_tolerances(scan, preset, capsys):
    template = head_template(preset.template_columns, preset.template_rows, preset.eye_segments)
    truth = _truth(scan, template)
    poses = load_npz(scan["subject"] / "03_head_pose" / "poses.npz")
    rotation = rotation_angle_deg(truth["head_R"], poses["head_R"])
    neck = rotation_angle_deg(truth["neck"], Rotation.from_rotvec(poses["neck"]).as_matrix())
    gaze = np.degrees(np.arccos(np.clip(np.sum(truth["gaze"] * poses["gaze"], axis=-1), -1.0, 1.0)))
    figures = {
        "rotation_median_deg": float(np.median(rotation)),
        "rotation_max_deg": float(rotation.max()),
        "neck_median_deg": float(np.median(neck)),
        "gaze_left_median_deg": float(np.median(gaze[:, 0])),
        "gaze_right_median_deg": float(np.median(gaze[:, 1])),
        "truth_neck_range_deg": float(
            np.degrees(np.linalg.norm(Rotation.from_matrix(truth["neck"]).as_rotvec(), axis=1)).max()
        ),
    }
    with capsys.disabled():
        print(f"\nstill-camera scan against truth: {json.dumps(figures)}")
    assert figures["truth_neck_range_deg"] > 20.0  # the head really turns
    assert figures["rotation_median_deg"] <= TARGETS["rotation_deg"]
    assert figures["neck_median_deg"] <= TARGETS["neck_deg"]
    assert (
        figures["gaze_left_median_deg"] <= TARGETS["gaze_deg"]
        and figures["gaze_right_median_deg"] <= TARGETS["gaze_deg"]
    )

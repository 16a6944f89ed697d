"""Capture-mode detection, unlabelled segments, gaze convergence and the mesh tracker's gates, on
constructed inputs whose answer is known; and the mode of each real clip in ../shared/data/real
(skips where absent)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import REPO
from uravatar.capture import capture_mode as cm
from uravatar.capture import segments as seg
from uravatar.capture.gaze import gaze_convergence
from uravatar.capture.pose_angles import FRONTAL
from uravatar.tracking.report import TrackingGates, gate_problems

REAL = REPO.parent / "shared" / "data" / "real"


def _room(seed: int, size: int = 160) -> np.ndarray:
    """A textured room: random blocks of grey, smoothed a little."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 255, (size // 8, size // 8)).astype(np.uint8)
    return np.kron(blocks, np.ones((8, 8), np.uint8))


def _person(size: int = 160) -> np.ndarray:
    mask = np.zeros((size, size), np.uint8)
    mask[40:, 50:110] = 255
    return mask


def _points(count: int, size: int = 160) -> np.ndarray:
    points = np.zeros((count, 70, 2))
    points[..., 0] = np.linspace(60, 100, 70)
    points[..., 1] = np.linspace(50, 100, 70)
    return points


def test_a_still_room_is_a_still_camera_and_a_moving_room_is_not():
    count = 14
    room = _room(0)
    still = [room.copy() for _ in range(count)]
    moving = [np.roll(room, 6 * k, axis=1) for k in range(count)]
    masks = [_person()] * count
    valid = np.ones(count, bool)
    a = cm.classify(cm.measure_capture_motion(still, masks, _points(count), valid), labelled_orbit=False)
    b = cm.classify(cm.measure_capture_motion(moving, masks, _points(count), valid), labelled_orbit=False)
    assert a.mode == cm.MODE_STILL_CAMERA and a.motion.room_still_fraction > 0.9
    assert b.mode == cm.MODE_ORBIT and b.motion.room_still_fraction < 0.1
    assert "still" in a.reason and "moves" in b.reason


def test_a_plain_wall_does_not_decide_and_the_label_or_the_torso_does():
    count = 14
    wall = [np.full((160, 160), 128, np.uint8)] * count
    masks = [_person()] * count
    motion = cm.measure_capture_motion(wall, masks, _points(count), np.ones(count, bool))
    assert motion.room_still_fraction is None
    assert cm.classify(motion, labelled_orbit=True).mode == cm.MODE_ORBIT
    # The body below the face stays put in every frame: a still camera.
    assert motion.torso_iou_median is not None and motion.torso_iou_median > 0.99
    assert cm.classify(motion, labelled_orbit=False).mode == cm.MODE_STILL_CAMERA


def test_baseline_ratio_separates_an_orbit_from_a_wobble():
    angles = np.radians(np.linspace(-60, 60, 20))
    orbit = 0.5 * np.stack([np.sin(angles), np.zeros_like(angles), np.cos(angles)], 1)
    wobble = np.array([0.0, 0.0, 0.5]) + np.random.default_rng(0).normal(0, 0.01, (20, 3))
    assert cm.baseline_ratio(orbit, np.zeros(3)) > 0.5
    assert cm.baseline_ratio(wobble, np.zeros(3)) < 0.1
    start = cm.CaptureMode(cm.MODE_ORBIT, "the room moves", cm.CaptureMotion(0.0, 1, 1, 10, None, 0.0, 0.0))
    assert cm.after_colmap(start, 0.02).mode == cm.MODE_HANDHELD
    assert cm.after_colmap(start, 0.6).mode == cm.MODE_ORBIT


def test_segments_take_the_least_expressive_still_frames_as_neutral():
    scores = np.concatenate([np.full(12, 0.02), np.full(12, 0.2), np.full(6, 0.03)])
    speed = np.concatenate([np.full(24, 5.0), np.full(6, 200.0)])
    labels = seg.label_segments(scores, speed, seg.SegmentSettings(neutral_quantile=0.4, min_neutral=8))
    assert (labels[:12] == seg.NEUTRAL).all()
    assert (labels[12:24] == seg.EXPRESSION).all()
    assert (labels[24:] == seg.MOVING).all()
    R = Rotation.from_euler("y", np.linspace(0, 90, 10)[:, None], degrees=True).as_matrix()
    speed = seg.angular_speed_deg(R, np.arange(10) / 10.0, np.ones(10, bool))
    assert np.allclose(speed, 100.0)


def test_gaze_convergence_tells_converging_eyes_from_diverging_ones():
    # A frontal head 0.4 m in front of the camera, eyeballs 6 cm apart, both eyes looking at
    # the lens; then both turned 20 degrees outward.
    count = 5
    R = np.tile(FRONTAL, (count, 1, 1))
    t = np.tile([0.0, 0.0, 0.4], (count, 1))
    centres = np.array([[0.03, 0.0, 0.08], [-0.03, 0.0, 0.08]])
    origin = centres @ FRONTAL.T + t[0]
    to_camera = -origin / np.linalg.norm(origin, axis=1, keepdims=True)
    at_lens = np.tile((to_camera @ FRONTAL)[None], (count, 1, 1))  # camera → head frame
    out = Rotation.from_euler("y", [[20.0], [-20.0]], degrees=True)
    diverging = np.stack([out[0].apply(at_lens[:, 0]), out[1].apply(at_lens[:, 1])], 1)
    valid = np.ones((count, 2), bool)
    good = gaze_convergence(at_lens, R, t, centres, valid)
    bad = gaze_convergence(diverging, R, t, centres, valid)
    assert good["to_camera_deg_median"] < 1e-6 and good["converging_fraction"] == 1.0
    assert abs(good["convergence_distance_m_median"] - np.linalg.norm(origin[0])) < 1e-6
    assert good["vergence_deg_median"] > 8.0  # 6 cm apart, 0.4 m away: 2 atan(0.03 / 0.4)
    assert bad["converging_fraction"] == 0.0 and bad["to_camera_deg_median"] > 19.0
    assert bad["vergence_deg_median"] < -20.0


def _report(median: float, p90: float, outside: float, coverage: float, offsets: float) -> dict:
    return {
        "landmark_reprojection_px": {"median": median, "p90": p90},
        "mask_agreement": {"outside_median": outside, "face_coverage_median": coverage},
        "expression_offset_mm": {"median": offsets},
    }


def test_tracking_gates_pass_a_good_fit_and_name_each_crossing():
    assert gate_problems(_report(4.3, 14.8, 0.013, 0.97, 5.7), 512) == []
    # The flapped real mesh of the issue: p90 36 px, expression offsets 22 mm, a strip of face.
    problems = gate_problems(_report(5.2, 36.0, 0.2, 0.4, 22.0), 512, TrackingGates())
    assert len(problems) == 4
    assert any("p90" in p for p in problems) and any("outside the person" in p for p in problems)
    assert any("face hull" in p for p in problems) and any("expression offsets" in p for p in problems)


@pytest.mark.skipif(not REAL.is_dir(), reason=f"{REAL} is absent")
@pytest.mark.parametrize("clip", ["glasses_talking.mp4", "expressions_plain.mp4"])
def test_real_still_clips_are_found_still(tmp_path, clip):
    """Each clip's first 24 decoded frames (ingest's decoder), masks and landmarks from
    MediaPipe, then the mode (the README: still cameras with the head moving)."""
    from uravatar.steps import ingest, landmarks

    source = REAL / clip
    if not source.is_file():
        pytest.skip(f"{source} is absent")
    common = ["--subject", "clip", "--threads", "1"]
    ingest.main(
        [
            *common,
            "--source-kind",
            "video",
            "--source",
            str(source),
            "--max-frames",
            "24",
            "--min-frames",
            "8",
            "--working-pixels",
            "57600",
            "--out",
            str(tmp_path / "00_ingest"),
        ]
    )
    landmarks.main(
        [
            *common,
            "--ingest",
            str(tmp_path / "00_ingest"),
            "--min-frames",
            "8",
            "--out",
            str(tmp_path / "01_landmarks"),
        ]
    )
    from uravatar.capture.colmap_sfm.inputs import read_frame_set, read_landmark_inputs
    from uravatar.io.images import read_png

    frames = read_frame_set("clip", tmp_path / "00_ingest")
    marks = read_landmark_inputs("clip", tmp_path / "01_landmarks", frames)
    images = [read_png(tmp_path / "00_ingest" / "frames" / name) for name in frames.names]
    mode = cm.classify(
        cm.measure_capture_motion(images, marks.masks, marks.points, marks.valid), labelled_orbit=False
    )
    assert mode.mode == cm.MODE_STILL_CAMERA, mode.reason

"""The real selfie video (../shared/data/real/selfie_turns.mp4, a still camera in front of a
woman turning her head and making expressions, plain wall) through the chain the workflow runs:
ingest → landmarks (MediaPipe) → colmap (which finds the capture mode and, for a still
camera, does not run COLMAP) → head_pose (segments found from the landmarks, one fixed
camera) → mesh_track (gated by its own figures) → albedo → uv_unwrap → light_init. No ground
truth exists, so the checks are the ground-truth-free figures and their thresholds: the mode,
the yaw track (turns both ways, agrees with an image-only cue, a few monotone stretches), the
neck measured on every frame, the tracked mesh inside the person and over the face, expression
offsets of millimetres. Skips where the folder is absent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from uravatar.capture import landmarks as lm
from uravatar.io.arrays import load_npz
from uravatar.steps import albedo, colmap, head_pose, ingest, landmarks, light_init, mesh_track, uv_atlas, uv_unwrap

REPO = Path(__file__).resolve().parents[1]
SELFIE = REPO.parent / "shared" / "data" / "real" / "selfie_turns.mp4"
TEMPLATE = ["--template-columns", "96", "--template-rows", "72", "--eye-segments", "16"]
MAX_FRAMES = 40
UV_SIZE = 256

pytestmark = pytest.mark.skipif(not SELFIE.is_file(), reason=f"{SELFIE} is absent")


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("real") / "selfie"
    common = ["--subject", "selfie", "--threads", "2"]
    ingest.main([*common, "--source-kind", "video", "--source", str(SELFIE), "--max-frames", str(MAX_FRAMES), "--min-frames", "8", "--out", str(root / "00_ingest")])
    landmarks.main([*common, "--ingest", str(root / "00_ingest"), "--min-frames", "8", "--out", str(root / "01_landmarks")])
    colmap.main([*common, "--ingest", str(root / "00_ingest"), "--landmarks", str(root / "01_landmarks"), *TEMPLATE, "--out", str(root / "02_colmap")])
    head_pose.main([*common, "--ingest", str(root / "00_ingest"), "--landmarks", str(root / "01_landmarks"), "--colmap", str(root / "02_colmap"), *TEMPLATE, "--out", str(root / "03_head_pose")])
    mesh_track.main([*common, "--ingest", str(root / "00_ingest"), "--landmarks", str(root / "01_landmarks"), "--head-pose", str(root / "03_head_pose"), *TEMPLATE, "--iterations-scale", "0.5", "--out", str(root / "04_mesh_track")])
    atlas = root.parent / "uv_atlas.npz"
    uv_atlas.main(["--threads", "1", *TEMPLATE, "--size", str(UV_SIZE), "--out", str(atlas), "--manifest", str(root.parent / "uv_atlas.manifest.json")])
    albedo.main([*common, "--ingest", str(root / "00_ingest"), "--landmarks", str(root / "01_landmarks"), "--mesh-track", str(root / "04_mesh_track"), *TEMPLATE, "--out", str(root / "05_albedo")])
    uv_unwrap.main([*common, "--landmarks", str(root / "01_landmarks"), "--mesh-track", str(root / "04_mesh_track"), "--albedo", str(root / "05_albedo"), "--atlas", str(atlas), *TEMPLATE, "--uv-size", str(UV_SIZE), "--out", str(root / "06_uv")])
    light_init.main([*common, "--albedo", str(root / "05_albedo"), "--count", "512", "--out", str(root / "07_light_init")])
    return root


def _yaw_deg(head_R: np.ndarray) -> np.ndarray:
    """Yaw of the head about its own vertical axis as the camera sees it (OpenCV camera: the
    head frame's +z, out of the face, points toward the camera, -z_cam, when frontal)."""
    flip = np.diag([1.0, -1.0, -1.0])  # head frame (y up, z out) → camera-facing convention
    return Rotation.from_matrix(np.einsum("ij,kjl->kil", flip, head_R)).as_euler("YXZ", degrees=True)[:, 0]


def test_yaw_track_turns_both_ways_in_a_few_monotone_stretches(chain, capsys):
    poses = load_npz(chain / "03_head_pose" / "poses.npz")
    marks = load_npz(chain / "01_landmarks" / "landmarks.npz")
    valid = poses["valid"] & marks["valid"]
    assert valid.sum() >= 0.8 * len(valid)
    yaw = _yaw_deg(poses["head_R"])[valid]
    cue = np.array([lm.yaw_proxy(p) for p in marks["points"][valid]])
    correlation = float(np.corrcoef(yaw, cue)[0, 1])
    smooth = median_filter(yaw, size=3, mode="nearest")
    steps = np.diff(smooth)
    big = steps[np.abs(steps) > 1.0]
    reversals = int(np.sum(np.diff(np.sign(big)) != 0))
    jitter = float(np.median(np.abs(yaw - smooth)))
    with capsys.disabled():
        print(f"\nreal selfie yaw track ({valid.sum()} frames): {np.round(yaw).astype(int).tolist()}")
        print(f"  range {yaw.min():.1f}..{yaw.max():.1f} deg, |corr| with the nose cue {abs(correlation):.3f}, direction reversals {reversals}, jitter {jitter:.2f} deg")
    assert yaw.max() - yaw.min() > 15.0 and yaw.min() < -3.0 and yaw.max() > 8.0
    assert abs(correlation) > 0.85
    assert reversals <= 8 and jitter < 3.0


def test_still_camera_is_found_and_colmap_is_not_run(chain):
    mode = json.loads((chain / "02_colmap" / "capture_mode.json").read_text())
    assert mode["mode"] == "still_camera", mode["reason"]
    assert not (chain / "02_colmap" / "model").exists()
    assert json.loads((chain / "02_colmap" / "cameras.json").read_text())["frames"] == []
    report = json.loads((chain / "03_head_pose" / "report.json").read_text())
    assert report["capture_mode"] == "still_camera"
    assert report["world_cameras"] == {"fixed_camera": 40}


def test_segments_neck_and_frontal_pose_are_measured_on_every_frame(chain):
    report = json.loads((chain / "03_head_pose" / "report.json").read_text())
    poses = load_npz(chain / "03_head_pose" / "poses.npz")
    found = report["found_segments"]
    assert found.get("neutral", 0) >= 8 and found.get("expression", 0) >= 1, found
    assert set(np.unique(poses["segment"])) <= {"neutral", "expression", "moving", ""}
    neck_deg = np.degrees(np.linalg.norm(poses["neck"], axis=1))
    assert report["neck"]["measured_frames"] == len(neck_deg)
    assert np.count_nonzero(neck_deg > 0.5) >= 0.5 * len(neck_deg)  # no longer 0 by construction
    head = report["head_vs_camera_deg"]
    # She faces the lens most of the clip: the median head pose is near frontal in yaw and roll.
    assert abs(head["yaw_median"]) < 5.0 and abs(head["roll_median"]) < 5.0 and abs(head["pitch_median"]) < 5.0
    # She looks at the phone: gaze near the lens, the eyes not diverging (docs/phone_stages.md).
    assert report["gaze"]["convergence"]["to_camera_deg_median"] < 30.0
    assert report["gaze"]["convergence"]["vergence_deg_median"] > -4.0
    assert report["warnings"] == []


def test_overlays_and_tracking_for_a_person_to_check(chain):
    for path in ("01_landmarks/overlay.png", "03_head_pose/poses.png", "04_mesh_track/overlay.png", "04_mesh_track/loss.png", "05_albedo/albedo_sheet.png", "06_uv/t_mean.png", "06_uv/coverage.png", "07_light_init/comparison.png"):
        assert (chain / path).stat().st_size > 1000, path  # binary masks compress to a few kB
    report = json.loads((chain / "04_mesh_track" / "report.json").read_text())
    assert report["landmark_reprojection_px"]["median"] < 0.02 * json.loads((chain / "00_ingest" / "capture.json").read_text())["width"]
    assert json.loads((chain / "00_ingest" / "capture.json").read_text())["assessment"]["passed"]
    assert report["silhouette_iou"]["median"] > 0.5
    # The gates of the stage itself (a rejected mesh would have stopped the chain), and what
    # they stand for: inside the person, over the face, expressions of millimetres.
    assert report["gates"]["passed"], report["gates"]["problems"]
    assert report["mask_agreement"]["outside_median"] < 0.08
    assert report["mask_agreement"]["face_coverage_median"] > 0.85
    assert report["expression_offset_mm"]["median"] < 12.0
    held = report["heldout_landmark_reprojection_px"]  # landmarks the fit never saw
    assert len(held["landmarks"]) == 10 and held["median"] < 0.03 * json.loads((chain / "00_ingest" / "capture.json").read_text())["width"]
    width = json.loads((chain / "00_ingest" / "capture.json").read_text())["width"]
    assert report["landmark_reprojection_px"]["p90"] < 0.05 * width

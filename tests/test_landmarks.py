"""Tests of stage 01_landmarks: the MediaPipe → uravatar-70 mapping on real faces, the
MediaPipe path, the provided-annotation path and the too-few-frames error."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture import landmarks as lm
from uravatar.capture.face_detection import face_mesh_detector
from uravatar.headmodel import topology as tpl
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.atomic import atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png, write_png
from uravatar.io.manifest import read_manifest
from uravatar.steps import landmarks as landmarks_step

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
PORTRAIT = REAL / "portrait.jpg"
SELFIE = REAL / "selfie_turns.mp4"
# Crops of the portrait (top, left) that all hold the whole face; 240 × 200 px.
CROP_SIZE = (240, 200)
CROPS = ((20, 220), (30, 200), (10, 240), (40, 230))
# Frames of selfie_turns.mp4 spread over its head turns both ways.
SELFIE_FRAMES = (0, 24, 84, 168, 216, 264, 312)

needs_portrait = pytest.mark.skipif(not PORTRAIT.is_file(), reason=f"{PORTRAIT} is absent")
needs_selfie = pytest.mark.skipif(not SELFIE.is_file(), reason=f"{SELFIE} is absent")


def _portrait() -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(PORTRAIT)), cv2.COLOR_BGR2RGB)


def _crop(image: np.ndarray, top: int, left: int) -> np.ndarray:
    return np.ascontiguousarray(image[top : top + CROP_SIZE[0], left : left + CROP_SIZE[1]])


def _write_ingest(
    folder: Path, frames: list[np.ndarray], landmarks: dict | None = None, masks: np.ndarray | None = None
) -> Path:
    for k, frame in enumerate(frames):
        write_png(folder / "frames" / f"{k:05d}.png", frame)
    height, width = frames[0].shape[:2]
    atomic_write_json(
        folder / "capture.json",
        {"kind": "frames", "width": width, "height": height, "selected_count": len(frames)},
    )
    if landmarks is not None:
        save_npz(folder / "provided_landmarks.npz", **landmarks)
    if masks is not None:
        save_npz(folder / "provided_masks.npz", masks=masks)
    return folder


def _run(ingest: Path, out: Path, min_frames: int) -> None:
    landmarks_step.main(
        [
            "--subject",
            "t",
            "--ingest",
            str(ingest),
            "--min-frames",
            str(min_frames),
            "--out",
            str(out),
            "--threads",
            "1",
        ]
    )


def _detect(rgb: np.ndarray) -> lm.FrameLandmarks:
    settings = lm.LandmarkSettings()
    result = face_mesh_detector(settings.detection).detect(rgb)
    return lm.mediapipe_frame(result, rgb.shape[1], rgb.shape[0], settings)


# ----------------------------------------------------------------------------- mapping
def test_mapping_table_is_complete():
    table = layouts.MEDIAPIPE_TO_URAVATAR70
    assert len(table) == tpl.NUM_LANDMARKS == 70
    assert all(0 <= i < layouts.MEDIAPIPE_POINTS for group in table for i in group)
    assert table[layouts.LEFT_IRIS] == (473,) and table[layouts.RIGHT_IRIS] == (468,)
    assert len({group for group in table}) == len(table)  # no point used twice


def test_mapping_means_pairs_and_keeps_dtype():
    points = np.random.default_rng(0).uniform(0, 100, (2, 478, 2)).astype(np.float32)
    mapped = layouts.mediapipe_to_uravatar70(points)
    assert mapped.shape == (2, 70, 2) and mapped.dtype == np.float32
    np.testing.assert_allclose(mapped[:, 3], 0.5 * (points[:, 132] + points[:, 58]), rtol=1e-6)
    np.testing.assert_array_equal(mapped[:, 68], points[:, 473])
    conf = np.ones((478,), np.float32)
    conf[58] = 0.2
    assert layouts.mediapipe_confidence_to_uravatar70(conf)[3] == pytest.approx(0.2)


def test_ibug68_conversion_adds_unobserved_irises():
    rng = np.random.default_rng(1)
    points, conf = rng.uniform(0, 50, (3, 68, 2)), rng.uniform(0.5, 1, (3, 68))
    p70, c70 = layouts.to_uravatar70(points, conf, layouts.IBUG_68)
    np.testing.assert_array_equal(p70[:, :68], points)
    np.testing.assert_allclose(p70[:, layouts.LEFT_IRIS], points[:, 42:48].mean(1))
    assert (c70[:, 68:] == 0).all()
    same = layouts.to_uravatar70(p70, c70, layouts.URAVATAR_70)
    assert same[0] is p70 and same[1] is c70
    with pytest.raises(ValueError):
        layouts.to_uravatar70(points, conf, "goliath-unknown")


@needs_portrait
def test_the_subject_is_the_larger_of_two_faces():
    """A smaller second face in view (a passer-by, a poster) must not take the subject's place,
    whichever order MediaPipe lists them in."""
    subject = _crop(_portrait(), *CROPS[0])
    small = cv2.resize(subject, None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA)
    image = np.zeros((subject.shape[0], subject.shape[1] + small.shape[1], 3), np.uint8)
    image[: small.shape[0], : small.shape[1]] = small
    image[:, small.shape[1] :] = subject
    detector = face_mesh_detector(lm.LandmarkSettings().detection)
    faces = detector.detect_all(image)
    assert len(faces) == 2
    chosen = detector.detect(image)
    assert chosen is not None and chosen.points[:, 0].min() > small.shape[1] - 5
    frame = _detect(image)
    assert frame.valid, frame.reason
    assert frame.points[:, 0].min() > small.shape[1] - 5


@needs_portrait
def test_mapping_is_geometrically_sane_on_the_portrait():
    frame = _detect(_crop(_portrait(), *CROPS[0]))
    assert frame.valid, frame.reason
    p = frame.points
    jaw, mouth = p[list(layouts.JAW)], p[list(layouts.MOUTH_OUTER + layouts.MOUTH_INNER)]
    right_eye, left_eye = p[list(layouts.RIGHT_EYE)], p[list(layouts.LEFT_EYE)]
    eyes = np.concatenate([right_eye, left_eye])
    # jaw below the eyes, chin lowest; brows above the eyes
    assert p[layouts.CHIN, 1] > eyes[:, 1].max() + 20
    assert p[layouts.CHIN, 1] == pytest.approx(jaw[:, 1].max(), abs=3)
    assert p[list(layouts.RIGHT_BROW + layouts.LEFT_BROW), 1].max() < eyes[:, 1].mean()
    # iBUG order from the subject's right (image left) to the subject's left (image right)
    assert jaw[0, 0] < jaw[8, 0] < jaw[16, 0]
    assert right_eye[:, 0].mean() < left_eye[:, 0].mean()
    assert right_eye[0, 0] < right_eye[3, 0] < left_eye[0, 0] < left_eye[3, 0]  # corners
    assert p[48, 0] < p[54, 0]  # mouth corners
    # irises: index 68 is the subject's LEFT (+x, image right) and sits inside its eye
    for iris, ring in ((layouts.LEFT_IRIS, left_eye), (layouts.RIGHT_IRIS, right_eye)):
        assert ring[:, 0].min() < p[iris, 0] < ring[:, 0].max()
        assert ring[:, 1].min() - 3 < p[iris, 1] < ring[:, 1].max() + 3
    assert p[layouts.LEFT_IRIS, 0] > p[layouts.RIGHT_IRIS, 0]
    # mouth inside the jaw, below the nose tip, above the chin
    assert (mouth[:, 0] > jaw[0, 0]).all() and (mouth[:, 0] < jaw[16, 0]).all()
    assert (mouth[:, 1] > p[layouts.NOSE_TIP, 1]).all() and (mouth[:, 1] < p[layouts.CHIN, 1]).all()
    # the whole layout agrees with the template's anchors: x follows sin(azimuth) (+x = image
    # right in a frontal view), image y follows −height
    anchors = np.array(tpl.LANDMARK_ANCHORS)
    assert np.corrcoef(np.sin(anchors[:, 0]), p[:68, 0])[0, 1] > 0.9
    assert np.corrcoef(anchors[:, 1], p[:68, 1])[0, 1] < -0.9
    assert abs(lm.yaw_proxy(p)) < 0.15  # a nearly frontal face


def test_yaw_proxy_sign():
    points = np.zeros((70, 2), np.float32)
    points[0], points[16] = (0, 0), (100, 0)
    points[layouts.NOSE_TIP] = (75, 0)
    assert lm.yaw_proxy(points) == pytest.approx(0.5)
    points[layouts.NOSE_TIP] = (25, 0)
    assert lm.yaw_proxy(points) == pytest.approx(-0.5)


@needs_selfie
def test_selfie_video_landmarks_follow_the_head_turns():
    capture = cv2.VideoCapture(str(SELFIE))
    frames, index = {}, 0
    while index <= max(SELFIE_FRAMES):
        ok, bgr = capture.read()
        if not ok:
            break
        if index in SELFIE_FRAMES:
            frames[index] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        index += 1
    capture.release()
    assert len(frames) == len(SELFIE_FRAMES)
    yaws = []
    for k in SELFIE_FRAMES:
        frame = _detect(frames[k])
        assert frame.valid, f"frame {k}: {frame.reason}"
        assert frame.points[layouts.LEFT_IRIS, 0] > frame.points[layouts.RIGHT_IRIS, 0]
        yaws.append(lm.yaw_proxy(frame.points))
    assert min(yaws) < -0.1 and max(yaws) > 0.1, yaws


# ----------------------------------------------------------------------------- the step
@needs_portrait
def test_step_runs_mediapipe_and_drops_a_frame_without_face(tmp_path):
    image = _portrait()
    frames = [_crop(image, *c) for c in CROPS]
    blank = np.full_like(frames[0], 128)
    frames.insert(2, blank)
    offsets = [np.array(c[::-1], np.float32) for c in CROPS]  # (x, y) of each crop
    offsets.insert(2, None)
    ingest = _write_ingest(tmp_path / "00_ingest", frames)
    out = tmp_path / "01_landmarks"
    _run(ingest, out, min_frames=3)

    arrays = load_npz(out / "landmarks.npz")
    assert set(arrays) == {"points", "confidence", "valid", "source", "mediapipe"}
    assert arrays["points"].shape == (5, 70, 2) and arrays["points"].dtype == np.float32
    assert arrays["confidence"].shape == (5, 70)
    assert arrays["mediapipe"].shape == (5, 478, 2)
    assert str(arrays["source"]) == "mediapipe"
    np.testing.assert_array_equal(arrays["valid"], [True, True, False, True, True])
    assert np.isnan(arrays["points"][2]).all() and (arrays["confidence"][2] == 0).all()
    # the same face in shifted crops lands on the same portrait pixels
    in_portrait = [arrays["points"][k] + offsets[k] for k in (0, 1, 3, 4)]
    for other in in_portrait[1:]:
        assert np.median(np.linalg.norm(other - in_portrait[0], axis=1)) < 2.0

    table = pd.read_csv(out / "landmarks.csv", keep_default_na=False)
    assert list(table.columns) == ["output", "face_found", "mean_confidence", "source", "reason"]
    assert table["output"].tolist() == [f"{k:05d}.png" for k in range(5)]
    assert table["reason"].tolist() == ["ok", "ok", "no_face", "ok", "ok"]
    assert table["face_found"].tolist() == [True, True, False, True, True]

    for k in range(5):
        mask = read_png(out / "masks" / f"{k:05d}.png")
        assert mask.shape == CROP_SIZE and mask.dtype == np.uint8
        assert set(np.unique(mask)) <= {0, 255}
        if arrays["valid"][k]:
            x, y = arrays["points"][k, layouts.NOSE_TIP].round().astype(int)
            assert mask[y, x] == 255  # the selfie segmentation covers the face
    sheet = read_png(out / "overlay.png")
    assert sheet.ndim == 3 and sheet.shape[2] == 3
    manifest = read_manifest(out)
    assert manifest["figures"]["valid_frames"] == 4
    assert manifest["figures"]["dropped_reasons"] == {"no_face": 1}
    assert manifest["figures"]["mask_source"] == "mediapipe"


def test_step_passes_provided_annotations_through(tmp_path, monkeypatch):
    def no_mediapipe(*args, **kwargs):
        raise AssertionError("MediaPipe must not run when the bundle provides annotations")

    monkeypatch.setattr(lm, "face_mesh_detector", no_mediapipe)
    monkeypatch.setattr(lm, "person_segmenter", no_mediapipe)
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (64, 48, 3), dtype=np.uint8) for _ in range(4)]
    points = rng.uniform([0, 0], [48, 64], (4, 70, 2)).astype(np.float32)
    confidence = rng.uniform(0.5, 0.95, (4, 70)).astype(np.float32)
    confidence[3] = 0.05  # this frame's detector saw no face
    masks = np.where(rng.random((4, 64, 48)) > 0.5, 255, 0).astype(np.uint8)
    landmarks = {"points": points, "confidence": confidence, "layout": np.array(layouts.URAVATAR_70)}
    ingest = _write_ingest(tmp_path / "00_ingest", frames, landmarks, masks)
    out = tmp_path / "01_landmarks"
    _run(ingest, out, min_frames=3)

    arrays = load_npz(out / "landmarks.npz")
    assert "mediapipe" not in arrays and str(arrays["source"]) == "provided"
    np.testing.assert_array_equal(arrays["points"], points)
    np.testing.assert_array_equal(arrays["confidence"], confidence)
    np.testing.assert_array_equal(arrays["valid"], [True, True, True, False])
    for k in range(4):
        np.testing.assert_array_equal(read_png(out / "masks" / f"{k:05d}.png"), masks[k])
    table = pd.read_csv(out / "landmarks.csv", keep_default_na=False)
    assert table["reason"].tolist() == ["ok", "ok", "ok", "low_confidence"]
    assert set(table["source"]) == {"provided"}
    assert read_manifest(out)["figures"]["mask_source"] == "provided"


def test_too_few_frames_fail_without_output(tmp_path, monkeypatch):
    monkeypatch.setattr(lm, "face_mesh_detector", lambda *a, **k: pytest.fail("no detection needed"))
    rng = np.random.default_rng(4)
    frames = [rng.integers(0, 256, (32, 24, 3), dtype=np.uint8) for _ in range(3)]
    confidence = np.full((3, 70), 0.9, np.float32)
    confidence[1:] = 0.0
    landmarks = {
        "points": rng.uniform(0, 24, (3, 70, 2)).astype(np.float32),
        "confidence": confidence,
        "layout": np.array("uravatar-70"),
    }
    ingest = _write_ingest(tmp_path / "00_ingest", frames, landmarks, np.zeros((3, 32, 24), np.uint8))
    out = tmp_path / "01_landmarks"
    with pytest.raises(StageInputError) as error:
        _run(ingest, out, min_frames=2)
    assert error.value.stage == "landmarks" and "only 1 of 3 frames" in error.value.problem
    with pytest.raises(StageInputError, match="holds only 3 frames"):
        _run(ingest, out, min_frames=5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["00_ingest"]  # no output, no temp dirs

    # the command line reports it in one line with exit status 2
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [
        sys.executable,
        "-m",
        "uravatar.steps.landmarks",
        "--subject",
        "t",
        "--ingest",
        str(ingest),
        "--min-frames",
        "2",
        "--out",
        str(out),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 2
    assert "error: [landmarks] subject 't': only 1 of 3 frames" in done.stderr
    assert not out.exists()


def test_unconvertible_provided_layout_falls_back_to_mediapipe(tmp_path):
    frames = [np.full((40, 30, 3), 90, np.uint8)] * 2
    landmarks = {
        "points": np.zeros((2, 5, 2), np.float32),
        "confidence": np.ones((2, 5), np.float32),
        "layout": np.array("goliath-unknown"),
    }
    inputs = lm.read_ingest(_write_ingest(tmp_path / "00_ingest", frames, landmarks), "t")
    assert inputs.provided_layout == "goliath-unknown"
    assert lm.provided_uravatar70(inputs) is None


def test_read_ingest_rejects_misnumbered_frames(tmp_path):
    write_png(tmp_path / "frames" / "00001.png", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(StageInputError, match="00000.png"):
        lm.read_ingest(tmp_path, "t")
    with pytest.raises(StageInputError, match="does not exist"):
        lm.read_ingest(tmp_path / "missing", "t")


def test_binarize_mask_resizes_and_thresholds():
    mask = np.array([[0, 100], [128, 255]], np.uint8)
    out = lm.binarize_mask(mask, 4, 4)
    assert out.shape == (4, 4) and set(np.unique(out)) == {0, 255}
    assert out[0, 0] == 0 and out[0, 3] == 0 and out[3, 0] == 255 and out[3, 3] == 255
    assert json.dumps(lm.sheet_indices(3, lm.LandmarkSettings())) == "[0, 1, 2]"

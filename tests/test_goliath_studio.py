"""Tests of the Goliath relightable head capture reader on a small capture written here in that
layout (../shared/GOLIATH.md, "Relightable head capture") from a synthetic studio subject: AVIF
images in zips, transposed KRT for a sensor twice the image size, millimetres, part-label
masks, light patterns with durations, head poses and frame splits, with assets left out on
purpose."""

from __future__ import annotations

import io
import json
import shutil
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
from PIL import Image

from conftest import MICRO_PRESET
from uravatar.capture import goliath_studio as gs
from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.goliath_studio.assumptions import GOLIATH_STUDIO, StudioImportSettings
from uravatar.capture.goliath_studio.rig_math import (
    scale_intrinsics,
    sensor_scale,
    spread_cameras,
    spread_indices,
    subject_distance,
    to_linear,
)
from uravatar.capture.goliath_studio.writing import SKIP_COUNTERS
from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr, read_png
from uravatar.io.manifest import read_manifest
from uravatar.steps import import_goliath_studio as import_step
from uravatar.steps._common import run_cli
from uravatar.synth.studio import StudioSettings, render_studio
from uravatar.synth.subject import build_subject
from uravatar.synth.writers import write_studio_capture

SIZE = 256  # images are SIZE²; the calibration's sensor is twice that
SENSOR = f"{2 * SIZE}x{2 * SIZE}"
SEED = 1000
CAMERAS = ("401645", "401964")  # views 0 and 1 of the synthetic rig
UNIMAGED_CAMERA = "402501"  # calibrated, but no image zip: not usable
FRAME_IDS = (200, 201, 202, 203, 204, 230)  # Goliath ids of synthetic frames 0..5
MM = 1000.0
# assets left out (GOLIATH.md: per-frame assets may be missing for partially lit frames)
NO_IMAGE = {(201, "401964")}  # → 201 has one view: dropped
NO_MASK = {(202, "401645"), (230, "401964")}  # 202 borrows 201's mask; 230 has none in reach: dropped
NO_LIGHT = {204}  # dropped
NO_HEAD_POSE = {203}  # kept, pose invalid
KEPT = (200, 202, 203)
SPLITS = {200: "train", 201: "train", 202: "test", 203: "train", 204: "train", 230: "test"}


def _duration(pattern: int, light: int) -> int:
    """Light-on durations: the full-on pattern dims lights unevenly, groups are on longest."""
    return 2000 + 350 * light if pattern == 0 else 5555


def _raw(linear: np.ndarray) -> np.ndarray:
    """Linear RGB → Goliath code values: the inverse of black level and white balance."""
    a = GOLIATH_STUDIO
    code = np.clip(linear, 0.0, 1.0) * a.code_max / np.asarray(a.white_balance) + np.asarray(a.black_level)
    return np.clip(np.rint(code), 0, 255).astype(np.uint8)


def _avif(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(
        ".avif", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_AVIF_QUALITY, 100]
    )  # lossless
    assert ok
    return data.tobytes()


def _labels_png(alpha: np.ndarray, half: bool) -> bytes:
    """Part labels (0 background, 3 and 5 two parts) as a palette PNG whose colour for label 0
    is not black, so only the indices tell background apart; optionally at half size."""
    labels = np.where(
        alpha > 0.5, np.where(np.arange(alpha.shape[0])[:, None] < alpha.shape[0] // 2, 3, 5), 0
    ).astype(np.uint8)
    if half:
        labels = labels[::2, ::2]
    image = Image.fromarray(labels, mode="P")
    image.putpalette([90, 90, 90] + [255, 0, 0] * 255)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def _write_zip(path: Path, entries: dict[str, bytes]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


def _head_pose(frame: int) -> np.ndarray:
    angle = 0.01 * (frame - 200)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    return np.concatenate([R, np.array([[3.0], [-20.0], [10.0 + frame]])], axis=1)  # mm


def _write_goliath(root: Path, capture) -> Path:
    head = root / "m--20230306--0707--AXE977--pilot--ProjectGoliath--Head"
    head.mkdir(parents=True)
    krt = []
    for cid, cam in zip(CAMERAS + (UNIMAGED_CAMERA,), capture.cameras + [capture.cameras[0]]):
        K = scale_intrinsics(cam.K.numpy(), 2.0, 2.0)  # the native sensor's K
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cam.R.numpy(), cam.t.numpy() * MM
        krt.append({"cameraId": cid, "K": K.T.tolist(), "T": T.T.tolist(), "distortion": [0.0] * 5})
    (head / "camera_calibration.json").write_text(json.dumps({"KRT": krt}))
    for v, cid in enumerate(CAMERAS):
        frames = {FRAME_IDS[fr.frame]: fr for fr in capture.frames if fr.view == v}
        _write_zip(
            head / "image" / f"cam{cid}.zip",
            {
                f"cam{cid}/{g:06d}.avif": _avif(_raw(fr.rgb))
                for g, fr in frames.items()
                if (g, cid) not in NO_IMAGE
            },
        )
        _write_zip(
            head / "segmentation_parts" / f"cam{cid}.zip",
            {
                f"cam{cid}/{g:06d}.png": _labels_png(fr.alpha, half=v == 1)
                for g, fr in frames.items()
                if (g, cid) not in NO_MASK
            },
        )
    _write_zip(
        head / "head_pose" / "head_pose.zip",
        {
            f"{g:06d}.txt": "\n".join(" ".join(f"{x:.9g}" for x in row) for row in _head_pose(g)).encode()
            for g in FRAME_IDS
            if g not in NO_HEAD_POSE
        },
    )
    (head / "lights").mkdir()
    patterns = [
        {"light_index_durations": [[light, _duration(k, light)] for light in pattern]}
        for k, pattern in enumerate(capture.patterns)
    ]
    (head / "lights" / "light_pattern_metadata.json").write_text(
        json.dumps({"light_positions": (capture.light_positions * MM).tolist(), "light_patterns": patterns})
    )
    per_frame = [[g, p] for g, p in zip(FRAME_IDS, capture.frame_patterns) if g not in NO_LIGHT]
    (head / "lights" / "light_pattern_per_frame.json").write_text(json.dumps(per_frame))
    pd.DataFrame({"frame": list(SPLITS), "split": list(SPLITS.values())}).to_csv(
        head / "frame_splits_list.csv", index=False
    )
    return head


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A synthetic subject rendered by 2 cameras over 6 frames at 256², its synthetic studio
    bundle, and the same capture written in the Goliath layout."""
    root = tmp_path_factory.mktemp("goliath_studio")
    preset = ScalePreset.from_dict(
        "goliath",
        {
            **MICRO_PRESET,
            "studio_views": 2,
            "studio_frames": len(FRAME_IDS),
            "studio_width": SIZE,
            "studio_height": SIZE,
        },
    )
    subject = build_subject(SEED, preset)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)  # on shared cores two threads rendered 40x slower (1 s vs 45 s)
    try:
        capture = render_studio(subject, preset, StudioSettings(yaw_range_deg=20.0), SEED)
    finally:
        torch.set_num_threads(previous)
    write_studio_capture(
        root / "synthetic" / "capture",
        root / "synthetic" / "ground_truth",
        "synthetic",
        subject,
        capture,
        SEED,
    )
    return {
        "root": root,
        "capture": capture,
        "head": _write_goliath(root, capture),
        "synthetic": root / "synthetic" / "capture",
    }


@pytest.fixture(scope="module")
def imported(world):
    out = world["root"] / "imports" / "AXE977" / "studio"
    import_step.main(
        ["--subject", "AXE977", "--capture", str(world["head"]), "--out", str(out), "--sensor-size", SENSOR]
    )
    return out


def test_bundle_has_the_synthetic_studio_layout(world, imported):
    bundle, synthetic = imported / "capture", world["synthetic"]
    ours = {p.relative_to(bundle).as_posix() for p in bundle.rglob("*") if p.is_file()}
    theirs = {p.relative_to(synthetic).as_posix() for p in synthetic.rglob("*") if p.is_file()}
    expected_images = {f"images/cam{cid}/{i:06d}.exr" for cid in CAMERAS for i in range(len(KEPT))}
    assert {p for p in ours if p.startswith("images/")} == expected_images
    assert {p for p in ours if p.startswith("masks/")} == {
        p.replace("images/", "masks/").replace(".exr", ".png") for p in expected_images
    }
    top = {p for p in theirs if "/" not in p}
    assert top <= ours and {"head_pose.npz", "views.npz", "source_frames.csv"} <= ours

    capture, reference = (json.loads((d / "capture.json").read_text()) for d in (bundle, synthetic))
    assert set(reference) <= set(capture)
    assert (
        capture["kind"] == "studio"
        and capture["source"] == "goliath_studio"
        and capture["format"] == "uravatar-capture"
    )
    assert (capture["views"], capture["frames"]) == (2, len(KEPT))
    assert capture["images"] == reference["images"] and capture["masks"] == reference["masks"]
    assert capture["landmarks"]["layout"] == reference["landmarks"]["layout"] == "uravatar-70"

    calib, ref_calib = (json.loads((d / "calibration.json").read_text()) for d in (bundle, synthetic))
    assert calib["convention"] == ref_calib["convention"]
    assert [c["id"] for c in calib["cameras"]] == list(CAMERAS)
    assert all(set(c) == set(ref_calib["cameras"][0]) for c in calib["cameras"])
    lights, ref_lights = (json.loads((d / "lights.json").read_text()) for d in (bundle, synthetic))
    assert set(ref_lights) <= set(lights) and set(ref_lights["lights"][0]) <= set(lights["lights"][0])
    assert lights["frames"] == [
        {"frame": i, "pattern": world["capture"].frame_patterns[FRAME_IDS.index(g)]}
        for i, g in enumerate(KEPT)
    ]

    marks, ref_marks = load_npz(bundle / "landmarks.npz"), load_npz(synthetic / "landmarks.npz")
    assert marks["points"].shape == (len(KEPT), 2, 70, 2) and marks["points"].dtype == np.float32
    assert (
        marks["confidence"].shape == (len(KEPT), 2, 70)
        and marks["points"].shape[2:] == ref_marks["points"].shape[2:]
    )
    for i in range(len(KEPT)):
        for cid in CAMERAS:
            image = read_exr(bundle / f"images/cam{cid}/{i:06d}.exr")
            assert image.shape == (SIZE, SIZE, 3) and np.isfinite(image).all()
            mask = read_png(bundle / f"masks/cam{cid}/{i:06d}.png")
            assert mask.shape == (SIZE, SIZE) and mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 255}
    assert (imported / "contact_sheet.png").is_file()


def test_calibration_round_trips_through_goliath_krt(world, imported):
    calib = json.loads((imported / "capture" / "calibration.json").read_text())
    krt = {
        c["cameraId"]: c for c in json.loads((world["head"] / "camera_calibration.json").read_text())["KRT"]
    }
    rng = np.random.default_rng(0)
    points_m = np.array([0.0, -0.02, 0.01]) + rng.uniform(-0.1, 0.1, (20, 3))
    for entry, synthetic_cam in zip(calib["cameras"], world["capture"].cameras):
        ours = PinholeCamera.from_dict(entry, dtype=torch.float64)
        assert (ours.width, ours.height) == (SIZE, SIZE)
        # the goliath loader: K.T halved (f/2, c' = (c + 0.5)/2 − 0.5), T.T[:3, :4], millimetres
        K = np.array(krt[entry["id"]]["K"]).T
        K[:2, :2] /= 2
        K[:2, 2] = (K[:2, 2] + 0.5) / 2 - 0.5
        Rt = np.array(krt[entry["id"]]["T"]).T[:3, :4]
        cam_mm = (points_m * MM) @ Rt[:, :3].T + Rt[:, 3]
        goliath_px = (cam_mm @ K.T)[:, :2] / cam_mm[:, 2:]
        ours_px = ours.project(torch.as_tensor(points_m))[0].numpy()
        np.testing.assert_allclose(ours_px, goliath_px, atol=1e-6)
        np.testing.assert_allclose(
            ours_px, synthetic_cam.project(torch.as_tensor(points_m))[0].numpy(), atol=1e-6
        )
        # metres: the synthetic rig stands 1 m from the head
        assert np.linalg.norm(ours.center.numpy() - np.array([0.0, -0.02, 0.01])) == pytest.approx(
            1.0, abs=1e-6
        )


def test_images_are_linear_after_black_level_and_gains(world, imported):
    capture = world["capture"]
    for i, g in enumerate(KEPT):
        for v, cid in enumerate(CAMERAS):
            truth = next(fr.rgb for fr in capture.frames if fr.frame == FRAME_IDS.index(g) and fr.view == v)
            image = read_exr(imported / "capture" / f"images/cam{cid}/{i:06d}.exr")
            # 8-bit steps × gain (≤ 1.6/255) plus float16
            assert np.abs(image - np.clip(truth, 0, 1)).max() < 0.5 * 1.6 / 255 + 2e-3
    raw = np.array([[[0, 0, 0], [2, 1, 2], [255, 255, 255], [102, 101, 52]]], np.uint8)
    np.testing.assert_allclose(
        to_linear(raw)[0],
        [[0, 0, 0], [0, 0, 0], [1, 1, 1], [1.4 * 100 / 255, 1.1 * 100 / 255, 1.6 * 50 / 255]],
        rtol=1e-6,
    )


def test_lights_and_head_poses_are_in_metres(world, imported):
    capture, bundle = world["capture"], imported / "capture"
    lights = json.loads((bundle / "lights.json").read_text())
    np.testing.assert_allclose(
        [light["position"] for light in lights["lights"]], capture.light_positions, atol=1e-9
    )
    for k, pattern in enumerate(lights["patterns"]):
        assert pattern["lights"] == capture.patterns[k]
        np.testing.assert_allclose(
            pattern["intensities"], [[_duration(k, light) / 5555] * 3 for light in capture.patterns[k]]
        )
    # a light's own intensity is its full-on one
    np.testing.assert_allclose(
        [light["intensity"] for light in lights["lights"]],
        [[_duration(0, i) / 5555] * 3 for i in range(len(capture.light_positions))],
    )

    pose = load_npz(bundle / "head_pose.npz")
    assert pose["valid"].tolist() == [g not in NO_HEAD_POSE for g in KEPT]
    for i, g in enumerate(KEPT):
        if pose["valid"][i]:
            np.testing.assert_allclose(pose["R"][i], _head_pose(g)[:, :3], atol=1e-6)
            np.testing.assert_allclose(pose["t"][i], _head_pose(g)[:, 3] / MM, atol=1e-7)
    table = pd.read_csv(bundle / "source_frames.csv")
    assert table["goliath_frame"].tolist() == list(KEPT) and table["index"].tolist() == [0, 1, 2]
    assert table["split"].tolist() == [SPLITS[g] for g in KEPT]
    assert table["lights_on"].tolist() == [
        len(capture.patterns[capture.frame_patterns[FRAME_IDS.index(g)]]) for g in KEPT
    ]


def test_skipped_assets_are_counted(world, imported):
    figures = read_manifest(imported)["figures"]
    assert figures["cameras_in_calibration"] == 3 and figures["cameras_with_images"] == 2
    assert figures["cameras"] == list(CAMERAS) and figures["frames"] == len(KEPT)
    assert figures["release_scale"] == [0.5] and figures["image_sizes"] == [f"{SIZE}x{SIZE}"]
    assert {k: figures[k] for k in SKIP_COUNTERS} == {
        "frames_candidate": 6,
        "frames_outside_splits": 0,
        "frames_not_selected": 0,
        "views_written": 6,
        "skipped_missing_light": 1,
        "skipped_missing_image": 1,
        "skipped_missing_mask": 1,
        "skipped_unreadable": 0,
        "skipped_few_views": 2,
        "masks_borrowed": 1,
        "missing_head_pose": 1,
    }
    views = load_npz(imported / "capture" / "views.npz")
    assert views["present"].all()
    assert views["mask_from_frame"].tolist() == [
        [-1, -1],
        [201, -1],
        [-1, -1],
    ]  # 202's cam401645 mask is 201's
    assert read_manifest(imported)["stage"] == "import_goliath_studio"


def test_masks_are_part_labels_not_palette_colours(world, imported):
    capture = world["capture"]
    for v, cid in enumerate(CAMERAS):  # cam401964's label maps are at half size
        alpha = next(fr.alpha for fr in capture.frames if fr.frame == 0 and fr.view == v)
        mask = read_png(imported / "capture" / f"masks/cam{cid}/000000.png") > 0
        truth = alpha > 0.5
        assert (mask & truth).sum() / (mask | truth).sum() > (0.999 if v == 0 else 0.95)


def test_landmarks_are_detected_on_the_synthetic_faces(world, imported):
    """MediaPipe finds the synthetic faces (256², ±20° yaw); points land near the projected
    ground-truth landmarks. Faces not found would get confidence 0."""
    marks = load_npz(imported / "capture" / "landmarks.npz")
    figures = read_manifest(imported)["figures"]
    assert sum(figures["landmark_views"].values()) == 6
    assert marks["valid"].sum() >= 5, figures["landmark_views"]
    assert (marks["confidence"][~marks["valid"]] == 0).all()
    skin, irises = [], []
    for i, g in enumerate(KEPT):
        for v in range(len(CAMERAS)):
            if marks["valid"][i, v]:
                truth = next(
                    fr.landmarks
                    for fr in world["capture"].frames
                    if fr.frame == FRAME_IDS.index(g) and fr.view == v
                )
                error = np.linalg.norm(marks["points"][i, v] - truth, axis=1)
                skin.append(np.median(error[list(layouts.SKIN)]))
                irises.append(error[[layouts.LEFT_IRIS, layouts.RIGHT_IRIS]].max())
    # iBUG contours and the synthetic anchors differ by a few pixels (measured ~5 px); irises agree
    assert np.median(skin) < 8.0 and max(irises) < 2.5, (skin, irises)


def test_subsets_and_downscaling_keep_the_calibration_consistent(world, tmp_path):
    out = tmp_path / "small"
    settings = StudioImportSettings(cameras=2, frames=2, max_size=SIZE // 2, splits=("train",))
    capture = gs.import_goliath_studio(
        world["head"], out, "AXE977", settings, replace(GOLIATH_STUDIO, sensor_size=(2 * SIZE, 2 * SIZE))
    )
    counts = capture["goliath"]["counts"]
    # train frames: 200, 201, 203, 204 → 200 and 203 usable; both kept
    assert (
        counts["frames_outside_splits"] == 2 and capture["frames"] == 2 and counts["frames_not_selected"] == 0
    )
    full = json.loads(
        (world["root"] / "imports" / "AXE977" / "studio" / "capture" / "calibration.json").read_text()
    )["cameras"]
    small = json.loads((out / "capture" / "calibration.json").read_text())["cameras"]
    point = torch.tensor([[0.03, 0.0, 0.05]], dtype=torch.float64)
    for a, b in zip(full, small):
        big_cam, small_cam = (
            PinholeCamera.from_dict(a, torch.float64),
            PinholeCamera.from_dict(b, torch.float64),
        )
        assert (small_cam.width, small_cam.height) == (SIZE // 2, SIZE // 2)
        expected = (big_cam.project(point)[0] + 0.5) * 0.5 - 0.5
        torch.testing.assert_close(small_cam.project(point)[0], expected)
    assert read_exr(out / "capture" / f"images/cam{CAMERAS[0]}/000000.exr").shape == (SIZE // 2, SIZE // 2, 3)


def test_unit_guess_is_checked_against_the_rig(world, tmp_path):
    cams = world["capture"].cameras
    centres = np.stack([c.center.numpy() for c in cams])
    axes = np.stack([c.R.numpy()[2] for c in cams])
    assert subject_distance(centres, axes) == pytest.approx(1.0, abs=1e-6)
    assumptions = replace(
        GOLIATH_STUDIO, sensor_size=(2 * SIZE, 2 * SIZE), length_scale=1.0
    )  # "already metres"
    capture = gs.import_goliath_studio(
        world["head"], tmp_path / "out", "s", StudioImportSettings(frames=1), assumptions
    )
    assert capture["frames"] == 1 and any("millimetre guess" in n for n in capture["goliath"]["notes"])


def test_unreadable_image_drops_its_frame_and_the_views_written(world, tmp_path):
    head = tmp_path / world["head"].name
    shutil.copytree(world["head"], head)
    path = head / "image" / f"cam{CAMERAS[1]}.zip"
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    entries[f"cam{CAMERAS[1]}/000203.avif"] = b"not an avif"  # read after cam401645's view of 203
    _write_zip(path, entries)
    capture = gs.import_goliath_studio(
        head, tmp_path / "out", "s", assumptions=replace(GOLIATH_STUDIO, sensor_size=(2 * SIZE, 2 * SIZE))
    )
    assert capture["frames"] == 2 and capture["goliath"]["counts"]["skipped_unreadable"] == 1
    assert capture["goliath"]["counts"]["skipped_few_views"] == 3
    assert any("frame 203 camera 401964" in n for n in capture["goliath"]["notes"])
    assert sorted(
        p.name for p in (tmp_path / "out" / "capture" / "images" / f"cam{CAMERAS[0]}").iterdir()
    ) == ["000000.exr", "000001.exr"]


def test_spread_cameras_covers_the_rig():
    angles = np.radians(np.arange(0, 360, 15))
    ring = np.stack([np.sin(angles), np.zeros_like(angles), np.cos(angles)], axis=1)
    picked = spread_cameras(ring, 4)
    gaps = np.diff(np.sort(np.degrees(angles[picked])))
    assert len(picked) == 4 and np.allclose(gaps, 90.0)
    assert spread_cameras(ring, 100) == list(range(len(ring)))
    assert spread_indices(10, 3) == [0, 4, 9] and spread_indices(3, None) == [0, 1, 2]
    assert sensor_scale(2048, 1334) == (0.5, 0.5) and sensor_scale(1334, 2048) == (0.5, 0.5)
    assert sensor_scale(2048, 2048) is None


def _break_calibration(head: Path) -> str:
    (head / "camera_calibration.json").unlink()
    return "camera_calibration.json does not exist"


def _no_image_zip_matches(head: Path) -> str:
    calib = json.loads((head / "camera_calibration.json").read_text())
    for entry in calib["KRT"]:
        entry["cameraId"] = "9" + entry["cameraId"]
    (head / "camera_calibration.json").write_text(json.dumps(calib))
    return "none of the 3 calibrated cameras has an image zip"


def _unreadable_lights(head: Path) -> str:
    (head / "lights" / "light_pattern_metadata.json").write_text("{not json")
    return "cannot read the light pattern metadata"


@pytest.mark.parametrize(
    "breaks",
    [_break_calibration, _no_image_zip_matches, _unreadable_lights],
    ids=["no_calibration", "no_usable_camera", "unreadable_json"],
)
def test_bad_input_is_a_stage_input_error_and_writes_nothing(world, tmp_path, monkeypatch, breaks):
    head = tmp_path / world["head"].name
    shutil.copytree(world["head"], head)
    expected = breaks(head)
    out = tmp_path / "imports" / "s" / "studio"
    with pytest.raises(StageInputError, match=expected) as error:
        gs.import_goliath_studio(
            head, out, "s", assumptions=replace(GOLIATH_STUDIO, sensor_size=(2 * SIZE, 2 * SIZE))
        )
    assert error.value.stage == "import_goliath_studio" and error.value.subject == "s" and error.value.fix
    assert not out.exists() and (not out.parent.exists() or not any(out.parent.iterdir()))
    # the step: one line, exit status 2
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "import_goliath_studio",
            "--subject",
            "s",
            "--capture",
            str(head),
            "--out",
            str(out),
            "--sensor-size",
            SENSOR,
        ],
    )
    with pytest.raises(SystemExit) as exit_:
        run_cli(import_step.main)
    assert exit_.value.code == 2 and not out.exists()


def test_the_studio_chain_runs_on_the_imported_capture(imported, tmp_path):
    """studio_track and studio_uv on the imported bundle: absent views are skipped, samples are
    the present views of frames with a head pose, and each pattern keeps its own intensities."""
    from uravatar.steps import studio_track, studio_uv

    capture = imported / "capture"
    template = [
        "--template-columns",
        str(MICRO_PRESET["template_columns"]),
        "--template-rows",
        str(MICRO_PRESET["template_rows"]),
        "--eye-segments",
        str(MICRO_PRESET["eye_segments"]),
    ]
    studio_track.main(
        [
            "--subject",
            "AXE977",
            "--capture",
            str(capture),
            *template,
            "--iterations-scale",
            "0.25",
            "--min-frames",
            "2",
            "--out",
            str(tmp_path / "s01_track"),
        ]
    )
    studio_uv.main(
        [
            "--subject",
            "AXE977",
            "--capture",
            str(capture),
            "--track",
            str(tmp_path / "s01_track"),
            *template,
            "--uv-size",
            "32",
            "--out",
            str(tmp_path / "s02_uv"),
        ]
    )
    present = load_npz(capture / "views.npz")["present"]
    poses = load_npz(tmp_path / "s01_track" / "poses.npz")
    table = load_npz(tmp_path / "s02_uv" / "samples.npz")
    assert poses["valid"].sum() >= 2
    expected = np.argwhere(present & poses["valid"][:, None])
    tracked = load_npz(tmp_path / "s01_track" / "tracking.npz")["valid"].reshape(present.shape)
    assert not (tracked & ~present).any(), "an absent view was tracked"
    assert {tuple(x) for x in np.stack([table["frame"], table["view"]], 1)} <= {tuple(x) for x in expected}
    assert table["frame"].size == int((present & poses["valid"][:, None] & tracked).sum())
    lights = json.loads((capture / "lights.json").read_text())
    for k, pattern in enumerate(lights["patterns"]):
        np.testing.assert_allclose(
            table["pattern_intensity"][k][pattern["lights"]], np.asarray(pattern["intensities"])
        )
    for name in ("t_mean.exr", "g_mean.exr", "delta_g.npz", "manifest.json"):
        assert (tmp_path / "s02_uv" / name).is_file(), name
